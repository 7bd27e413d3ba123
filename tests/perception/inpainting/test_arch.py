"""The inpainting architectures (``InpaintConfig.arch``): DeepFill (default), the LaMa-style
FFC generator and the U-Net share one input encoding and output contract, train through
``imagine train``, round-trip through checkpoints into ``Inpainter`` and export to ONNX."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from perception.checkpoint import read_checkpoint, torch_save_atomic
from perception.inpainting.checkpoint import load_export, save_export
from perception.inpainting.config import ARCHS, InpaintConfig
from perception.inpainting.ffc import FFC, FFCGenerator, FourierUnit
from perception.inpainting.infer import Inpainter, default_weights
from perception.inpainting.model import InpaintNet, encode_input
from perception.inpainting.train import RunOptions, TrainConfig, train
from perception.inpainting.unet import UNetGenerator
from perception.labels import OBSTACLE_TRAIN
from service.cli import main

from .conftest import make_pair

TINY = {
    "deepfill": InpaintConfig(width=4),
    "lama": InpaintConfig(arch="lama", width=4, blocks=2),
    "unet": InpaintConfig(arch="unet", width=4, levels=4),
}
QUIET = RunOptions(progress=False, threads=1)


def _batch(b: int, h: int, w: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    classes = torch.randint(1, 20, (b, h, w), generator=g)
    unknown = torch.rand(b, h, w, generator=g) < 0.8
    classes[unknown] = 0
    return classes, unknown & (torch.rand(b, h, w, generator=g) < 0.9)


@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize("prior", [False, True])
def test_shapes_and_inputs(arch: str, prior: bool) -> None:
    from dataclasses import replace

    cfg = replace(TINY[arch], prior=prior)
    net = InpaintNet(cfg)
    out = net(*_batch(2, 32, 48))
    assert out.coarse.shape == out.refined.shape == (2, 19, 32, 48)
    assert net.config.in_channels == (42 if prior else 22)
    with pytest.raises(ValueError, match="divisible by"):
        net(*_batch(1, 36, 32))


def test_multiples_follow_the_depth() -> None:
    assert InpaintConfig().multiple == 8
    assert InpaintConfig(arch="unet", levels=5).multiple == 16
    assert InpaintConfig(arch="unet", levels=3).multiple == 8
    assert InpaintConfig(arch="lama", downsamples=4).multiple == 16
    net = InpaintNet(InpaintConfig(arch="unet", width=4, levels=5))
    with pytest.raises(ValueError, match="divisible by 16"):
        net(*_batch(1, 24, 32))
    assert net(*_batch(1, 32, 48)).refined.shape == (1, 19, 32, 48)


def test_config_errors_and_old_dicts() -> None:
    with pytest.raises(ValueError, match="arch must be one of"):
        InpaintConfig(arch="resnet")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="global_ratio"):
        InpaintConfig(arch="lama", global_ratio=1.0)
    with pytest.raises(ValueError, match="levels"):
        InpaintConfig(arch="unet", levels=1)
    # a config written before the arch field existed is the DeepFill network
    old = {k: v for k, v in InpaintConfig(width=8).to_dict().items()
           if k not in ("arch", "downsamples", "blocks", "global_ratio", "levels")}  # fmt: skip
    assert InpaintConfig.from_dict(old) == InpaintConfig(width=8)
    for arch, cfg in TINY.items():
        assert InpaintConfig.from_dict(cfg.to_dict()) == cfg and cfg.arch == arch


def test_deepfill_key_layout_is_unchanged() -> None:
    keys = InpaintNet(TINY["deepfill"]).state_dict().keys()
    assert all(k.startswith(("coarse.", "refine.")) for k in keys)
    for arch in ("lama", "unet"):
        net = InpaintNet(TINY[arch])
        assert all(k.startswith("generator.") for k in net.state_dict())
        assert not hasattr(net, "coarse") and not hasattr(net, "refine")
    assert isinstance(InpaintNet(TINY["lama"]).generator, FFCGenerator)
    assert isinstance(InpaintNet(TINY["unet"]).generator, UNetGenerator)


def test_fourier_unit_sees_the_whole_map() -> None:
    """One FFC layer (3x3 local convs) moves a cell 30 cells away; a 3x3 conv cannot."""
    torch.manual_seed(0)
    ffc = FFC(8, 0.5).eval()
    x = torch.randn(1, 8, 32, 32, requires_grad=True)
    ffc(x)[0, :, 31, 31].sum().backward()
    assert x.grad is not None
    assert x.grad[0, :, 0, 0].abs().sum() > 1e-6  # the opposite corner
    local = torch.nn.Conv2d(8, 8, 3, padding=1)
    x2 = torch.randn(1, 8, 32, 32, requires_grad=True)
    local(x2)[0, :, 31, 31].sum().backward()
    assert x2.grad is not None and x2.grad[0, :, 0, 0].abs().sum() == 0


def test_fourier_unit_runs_fp32_under_bf16_autocast() -> None:
    fu = FourierUnit(4).eval()
    x = torch.randn(1, 4, 16, 12)
    with torch.inference_mode():
        want = fu(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = fu(x.bfloat16())
    assert got.dtype == torch.float32 and got.shape == (1, 4, 16, 12)
    torch.testing.assert_close(got, want, atol=0.05, rtol=0.05)


@pytest.mark.parametrize("arch", ARCHS)
def test_inpainter_keeps_observed_cells(arch: str, tmp_path: Path) -> None:
    """The mask contract on every architecture: observed cells come back unchanged, every
    hole cell gets a class, cells outside the hull stay unknown; the checkpoint round-trips."""
    torch.manual_seed(0)
    cfg = TINY[arch]
    path = tmp_path / "w.pt"
    net = InpaintNet(cfg)
    # non-trivial batch-norm statistics, so that a lost buffer would change the outputs
    net.train()
    with torch.no_grad():
        net(*_batch(4, 32, 32, seed=3))
    save_export(path, net, cfg, {"pool_factor": 2})
    inp = Inpainter.load(path)
    assert inp.config == cfg and inp.config.arch == arch
    assert isinstance(inp.model, InpaintNet)
    pair = make_pair(64, np.random.default_rng(1))
    classes, mask = pair["input"], pair["mask"]
    res = inp(classes, mask, return_probs=True)
    known = classes > 0
    hole = mask & ~known
    assert np.array_equal(res.classes[known], classes[known])
    assert (res.classes[hole] > 0).all() and (res.classes[~known & ~hole] == 0).all()
    assert np.array_equal(res.obstacle_prob[known], OBSTACLE_TRAIN[classes[known]])
    assert res.probs is not None and np.allclose(res.probs[:, hole].sum(0), 1, atol=1e-4)
    # the loaded network computes what the saved one did
    model, _, _ = load_export(path)
    c, m = _batch(1, 32, 32, seed=5)
    with torch.inference_mode():
        torch.testing.assert_close(model.eval()(c, m).refined, net.eval()(c, m).refined)


def test_default_inpainter_names_follow_the_arch(tmp_path: Path) -> None:
    for arch, name in (("lama", "lama-ffc-semantic"), ("unet", "unet-semantic")):
        save_export(tmp_path / f"{arch}.pt", InpaintNet(TINY[arch]), TINY[arch], {})
        assert Inpainter.load(tmp_path / f"{arch}.pt").name == name


def test_checkpoint_without_arch_loads_as_deepfill(tmp_path: Path) -> None:
    """An export written before the architectures existed: no arch in its config."""
    cfg = TINY["deepfill"]
    path = tmp_path / "old.pt"
    save_export(path, InpaintNet(cfg), cfg, {"pool_factor": 2})
    obj = read_checkpoint(path)
    obj["config"] = {k: v for k, v in obj["config"].items()
                     if k not in ("arch", "downsamples", "blocks", "global_ratio", "levels")}  # fmt: skip
    torch_save_atomic(obj, path)
    inp = Inpainter.load(path)
    assert inp.config.arch == "deepfill" and inp.name == "deepfill-v1-semantic"
    assert hasattr(inp.model, "refine") and inp.model.generator is None


def test_shipped_weights_load_as_the_arch_they_record() -> None:
    path = default_weights()
    if not path.is_file():
        pytest.skip("no shipped weights")
    recorded = read_checkpoint(path)["config"].get("arch", "deepfill")  # absent: written before
    inp = Inpainter.load(path)
    assert inp.config.arch == recorded
    assert (inp.model.generator is None) == (recorded == "deepfill")


@pytest.mark.parametrize("arch", ["lama", "unet"])
def test_smoke_train_records_the_arch(arch: str, tiny_pairs: Path, tmp_path: Path) -> None:
    """A few steps of ``train`` learn (the loss falls), and the run's files carry the arch."""
    cfg = TrainConfig(epochs=6, batch=2, size=32, lr=3e-3, model=TINY[arch])
    out = tmp_path / "run"
    result = train(tiny_pairs, out, cfg, QUIET)
    rows = result["rows"]
    assert len(rows) == 6 and rows[-1]["loss_total"] < rows[0]["loss_total"]
    ck = read_checkpoint(out / "checkpoint.pt")
    assert ck["config"]["arch"] == arch and ck["train_config"]["model"]["arch"] == arch
    export = read_checkpoint(out / "inpaint.pt")
    assert export["config"]["arch"] == arch and export["meta"]["arch"] == arch
    inp = Inpainter.load(out / "inpaint.pt")
    assert inp.config == TINY[arch]
    with open(out / "log.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 6
    # resuming rebuilds the same architecture from the checkpoint
    again = train(tiny_pairs, out, TrainConfig(epochs=7, model=InpaintConfig()), QUIET, True)
    assert again["epoch"] == 7
    assert read_checkpoint(out / "checkpoint.pt")["config"]["arch"] == arch


def test_train_cli_arch_options(tiny_pairs: Path, tmp_path: Path, capsys) -> None:
    base = ["train", "--data", str(tiny_pairs), "--size", "32", "--batch", "2", "--width",
            "4", "--epochs", "1", "--max-steps", "1", "--no-progress", "--val-sequences",
            "10"]  # fmt: skip
    assert main([*base, "--out", str(tmp_path / "u"), "--arch", "unet", "--levels", "3"]) == 0
    cfg = read_checkpoint(tmp_path / "u" / "checkpoint.pt")["config"]
    assert (cfg["arch"], cfg["levels"], cfg["width"]) == ("unet", 3, 4)
    assert main([*base, "--out", str(tmp_path / "l"), "--arch", "lama", "--blocks", "1",
                 "--global-ratio", "0.5", "--bf16"]) == 0  # fmt: skip
    cfg = read_checkpoint(tmp_path / "l" / "checkpoint.pt")["config"]
    assert (cfg["arch"], cfg["blocks"], cfg["global_ratio"]) == ("lama", 1, 0.5)
    capsys.readouterr()
    # --init decides the architecture: a different --arch is refused, none follows the file
    init = str(tmp_path / "u" / "checkpoint.pt")
    assert main([*base, "--out", str(tmp_path / "x"), "--init", init, "--arch", "lama"]) == 2
    err = capsys.readouterr().err
    assert "--init" in err and "unet network" in err
    assert main([*base, "--out", str(tmp_path / "y"), "--init", init]) == 0
    assert read_checkpoint(tmp_path / "y" / "checkpoint.pt")["config"]["arch"] == "unet"


@pytest.mark.parametrize("arch", ["lama", "unet"])
def test_onnx_export_matches_torch(arch: str, tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime", reason="the onnx extra is not installed")
    from perception.inpainting.runtime import OnnxNetwork, export_onnx, read_onnx_metadata

    torch.manual_seed(0)
    cfg = TINY[arch]
    net = InpaintNet(cfg).eval()
    path = tmp_path / "w.onnx"
    path.write_bytes(export_onnx(net, (32, 32), {"pool_factor": 2}, "v1"))
    assert read_onnx_metadata(path)[0] == cfg
    runner = OnnxNetwork.from_file(path, threads=1)
    for seed in range(2):
        x = encode_input(*_batch(1, 32, 32, seed=seed))
        with torch.inference_mode():
            want = torch.softmax(net.forward_encoded(x).refined, dim=1)[0].numpy()
        np.testing.assert_allclose(runner(x.numpy()), want, atol=1e-5)


@pytest.mark.parametrize("arch", ["lama", "unet"])
def test_export_cli(arch: str, tmp_path: Path, capsys) -> None:
    pytest.importorskip("onnxruntime", reason="the onnx extra is not installed")
    weights = tmp_path / "w.pt"
    save_export(weights, InpaintNet(TINY[arch]), TINY[arch], {"pool_factor": 2})
    out = tmp_path / "w.onnx"
    assert main(["export", "--weights", str(weights), "--out", str(out), "--map-shape",
                 "64x64"]) == 0  # fmt: skip
    assert "working grid 32x32" in capsys.readouterr().out
    inp = Inpainter.load(out)
    assert inp.runtime == "onnx" and inp.config.arch == arch
    pair = make_pair(64, np.random.default_rng(2))
    res = inp(pair["input"], pair["mask"])
    known = pair["input"] > 0
    assert np.array_equal(res.classes[known], pair["input"][known])


@pytest.mark.slow
@pytest.mark.parametrize("arch", ["lama", "unet"])
def test_two_processes_match_one_with_batch_norm(arch: str, tmp_path: Path, monkeypatch) -> None:
    """Under torchrun the batch norms are synchronised: two processes on global batches of 4
    (two full steps, no padding sample) match one process."""
    from .conftest import write_pairs
    from .test_ddp import TORCHRUN_ENV, _assert_close, _ckpt, _torchrun, _train_here

    for name in TORCHRUN_ENV:
        monkeypatch.delenv(name, raising=False)
    pairs = tmp_path / "pairs"
    write_pairs(pairs, {"00": 9, "10": 2}, size=32)
    extra = ["--arch", arch, "--blocks", "1", "--levels", "3", "--max-steps", "2"]
    _torchrun(pairs, tmp_path / "two", *extra)
    _train_here(pairs, tmp_path / "one", *extra)
    one, two = _ckpt(tmp_path / "one"), _ckpt(tmp_path / "two")
    assert one["config"]["arch"] == two["config"]["arch"] == arch
    assert any("running_mean" in k for k in one["model"])
    _assert_close(one["model"], two["model"])  # weights and batch-norm running statistics


@pytest.mark.parametrize("shape", [(32, 32), (16, 12), (15, 9)])
def test_matmul_dft_equals_torch_fft(shape: tuple[int, int]) -> None:
    from perception.inpainting.ffc import irfft2_matmul, rfft2_matmul, use_matmul_dft

    torch.manual_seed(0)
    x = torch.randn(2, 3, *shape)
    f = torch.fft.rfft2(x, norm="ortho")
    re, im = rfft2_matmul(x)
    torch.testing.assert_close(re, f.real, atol=1e-5, rtol=0)
    torch.testing.assert_close(im, f.imag, atol=1e-5, rtol=0)
    a, b = torch.randn_like(re), torch.randn_like(im)
    want = torch.fft.irfft2(torch.complex(a, b), s=shape, norm="ortho")
    torch.testing.assert_close(irfft2_matmul(a, b, shape[1]), want, atol=1e-5, rtol=0)
    net = InpaintNet(TINY["lama"]).eval()
    c, m = _batch(1, 32, 32)
    with torch.inference_mode():
        want_out = net(c, m).refined
        got = use_matmul_dft(net)(c, m).refined
    torch.testing.assert_close(got, want_out, atol=1e-5, rtol=1e-5)
