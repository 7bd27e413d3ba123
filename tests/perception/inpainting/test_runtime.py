"""The ONNX runtime computes what the torch network computes: exports, their metadata, and
the Inpainter on either runtime."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from perception.inpainting.checkpoint import save_export
from perception.inpainting.config import InpaintConfig
from perception.inpainting.infer import Inpainter
from perception.inpainting.model import InpaintNet, encode_input

from .conftest import make_pair

pytest.importorskip("onnxruntime", reason="the onnx extra is not installed")

from perception.inpainting.runtime import (  # noqa: E402
    OnnxNetwork,
    export_onnx,
    read_onnx_metadata,
    write_onnx,
)


@pytest.fixture(params=[False, True], ids=["paper-input", "prior"])
def export(tmp_path: Path, request) -> Path:
    torch.manual_seed(0)
    config = InpaintConfig(width=4, refine_width=4, prior=request.param)
    path = tmp_path / "inpaint.pt"
    save_export(path, InpaintNet(config), config, {"pool_factor": 2, "name": "tiny"})
    return path


def _map(size: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    pair = make_pair(size, np.random.default_rng(seed))
    return pair["input"], pair["mask"]


def test_exported_graph_equals_the_torch_network(export: Path, tmp_path: Path) -> None:
    torch_inp = Inpainter.load(export)
    net = torch_inp.model.to(memory_format=torch.contiguous_format)
    onnx_path = write_onnx(
        tmp_path / "inpaint.onnx", export_onnx(net, (32, 32), torch_inp.meta, torch_inp.version)
    )
    config, meta, version, shape = read_onnx_metadata(onnx_path)
    assert config == torch_inp.config and meta == torch_inp.meta
    assert version == torch_inp.version and shape == (32, 32)
    runner = OnnxNetwork.from_file(onnx_path, threads=1)
    for seed in range(3):  # a traced graph must not have frozen one input into constants
        classes, mask = _map(32, seed)
        c = torch.from_numpy(classes.astype(np.int64))[None]
        m = torch.from_numpy(mask)[None]
        x = encode_input(c, m, config.prior)
        with torch.inference_mode():
            want = torch.softmax(net.forward_encoded(x).refined, dim=1)[0].numpy()
        got = runner(x.numpy())
        assert got.shape == want.shape == (19, 32, 32)
        np.testing.assert_allclose(got, want, atol=1e-5)
    with pytest.raises(ValueError, match="32x32 cells, not 16x16"):
        runner(np.zeros((1, config.in_channels, 16, 16), np.float32))


def test_inpainter_on_onnx_matches_torch(export: Path, tmp_path: Path) -> None:
    a = Inpainter.load(export)
    b = Inpainter.load(export, runtime="onnx", threads=1)
    assert b.runtime == "onnx" and a.version == b.version
    for size in (64, 48):  # two working shapes: a graph is exported for each on first use
        classes, mask = _map(size, size)
        ra, rb = a(classes, mask, return_probs=True), b(classes, mask, return_probs=True)
        assert np.array_equal(ra.classes, rb.classes)
        np.testing.assert_allclose(rb.obstacle_prob, ra.obstacle_prob, atol=1e-5)
        np.testing.assert_allclose(rb.probs, ra.probs, atol=1e-5)
    assert set(b.network.sessions) == {(32, 32), (24, 24)}
    # A saved export loads as an Inpainter of its own, calibration and all.
    onnx_path = write_onnx(
        tmp_path / "inpaint.onnx",
        export_onnx(a.model.to(memory_format=torch.contiguous_format), (32, 32), a.meta, a.version),
    )
    c = Inpainter.load(onnx_path)
    classes, mask = _map(64, 64)
    assert np.array_equal(c(classes, mask).classes, a(classes, mask).classes)


def test_bad_runtime_choices_are_refused(export: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="runtime must be one of torch, onnx"):
        Inpainter.load(export, runtime="tensorrt")
    with pytest.raises(ValueError, match="fp32 only"):
        Inpainter.load(export, runtime="onnx", precision="bf16")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="junk.onnx"):
        Inpainter.load(junk)
