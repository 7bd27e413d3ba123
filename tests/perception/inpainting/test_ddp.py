"""Data-parallel ``imagine train`` (torchrun, gloo on the CPU): N processes on a global batch
match one process on it, and a run resumes under another number of processes."""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from perception.distributed import World, device_for, from_env
from perception.inpainting import cli
from perception.inpainting.config import InpaintConfig
from perception.inpainting.data import EpochBatchSampler, PairDataset, find_pairs
from perception.inpainting.losses import inpaint_losses, loss_counts
from perception.inpainting.model import InpaintNet
from perception.inpainting.train import TrainConfig, _check_world

from .conftest import write_pairs

ROOT = Path(__file__).resolve().parents[3]
TORCHRUN_ENV = ("WORLD_SIZE", "RANK", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "MASTER_ADDR",
                "MASTER_PORT", "TORCHELASTIC_RUN_ID", "GROUP_RANK")  # fmt: skip
# 9 training pairs in global batches of 4: batches of 4, 4 and 1 per epoch, so the third step
# gives one of the two processes a padding sample.
ARGS = ["--val-sequences", "10", "--size", "32", "--batch", "4", "--width", "4",
        "--refine-width", "4", "--epochs", "5", "--threads", "1", "--no-progress",
        "--pool", "majority"]  # fmt: skip
ATOL = 1e-5


@pytest.fixture
def pairs(tmp_path: Path) -> Path:
    root = tmp_path / "pairs"
    write_pairs(root, {"00": 9, "10": 2}, size=32)
    return root


@pytest.fixture
def one_process(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in TORCHRUN_ENV:
        monkeypatch.delenv(name, raising=False)


def _train_here(data: Path, out: Path, *extra: str) -> None:
    """``imagine train`` in this process (a world of one)."""
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    args = parser.parse_args(["train", "--data", str(data), "--out", str(out), *ARGS, *extra])
    assert args.func(args) == 0


def _torchrun(data: Path, out: Path, *extra: str, nproc: int = 2) -> str:
    """``torchrun --standalone --nproc_per_node N -m service.cli train ...`` -> its stdout."""
    env = {k: v for k, v in os.environ.items() if k not in TORCHRUN_ENV}
    env["OMP_NUM_THREADS"] = "1"
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
           f"--nproc_per_node={nproc}", "-m", "service.cli", "train", "--data", str(data),
           "--out", str(out), *ARGS, *extra]  # fmt: skip
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return proc.stdout


def _ckpt(run: Path) -> dict:
    return torch.load(run / "checkpoint.pt", weights_only=True)


def _assert_close(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    """Same keys, allclose within ATOL; returns the largest difference."""
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(b[key], a[key], atol=ATOL, rtol=0, msg=key)
    return max(float((a[k].float() - b[k].float()).abs().max()) for k in a)


def _max_change(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    return max(float((a[k].float() - b[k].float()).abs().max()) for k in a)


def _moments(ck: dict) -> dict[str, torch.Tensor]:
    st = ck["optimizer"]["state"]
    return {f"{i}.{m}": st[i][m] for i in st for m in ("exp_avg", "exp_avg_sq")}


def _assert_rows_close(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for ra, rb in zip(a, b, strict=True):
        assert ra.keys() == rb.keys()
        for key in ra:
            if key != "seconds" and isinstance(ra[key], float):
                assert ra[key] == pytest.approx(rb[key], abs=ATOL), key
            elif key != "seconds":
                assert ra[key] == rb[key], key


@pytest.mark.slow
def test_two_processes_match_one_and_resume_in_one(pairs, tmp_path, one_process):
    out = _torchrun(pairs, tmp_path / "two", "--max-steps", "3")
    assert out.count("trained to step 3") == 1  # rank 0 alone reports
    _train_here(pairs, tmp_path / "one", "--max-steps", "3")
    one, two = _ckpt(tmp_path / "one"), _ckpt(tmp_path / "two")
    assert (two["step"], two["epoch"], two["batch"]) == (one["step"], one["epoch"], one["batch"])
    assert (two["step"], two["epoch"], two["batch"]) == (3, 1, 0)
    assert torch.equal(one["class_weights"], two["class_weights"])
    _assert_close(one["model"], two["model"])
    _assert_close(_moments(one), _moments(two))
    _assert_rows_close(two["rows"], one["rows"])  # the logged losses: the global batch's
    export_one = torch.load(tmp_path / "one" / "inpaint.pt", weights_only=True)["model"]
    export_two = torch.load(tmp_path / "two" / "inpaint.pt", weights_only=True)["model"]
    _assert_close(export_one, export_two)
    with open(tmp_path / "two" / "log.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 1

    # the two-process checkpoint resumes in one process: two more steps (mid-epoch 2) match an
    # uninterrupted one-process run of five
    _train_here(pairs, tmp_path / "two", "--max-steps", "5", "--resume")
    _train_here(pairs, tmp_path / "five", "--max-steps", "5")
    resumed, five = _ckpt(tmp_path / "two"), _ckpt(tmp_path / "five")
    assert (resumed["step"], resumed["epoch"], resumed["batch"]) == (5, 1, 2)
    _assert_close(five["model"], resumed["model"])
    # not a vacuous tolerance: two steps move the weights far more than ATOL
    assert _max_change(five["model"], one["model"]) > 20 * ATOL


@pytest.mark.slow
def test_one_process_run_resumes_under_two(pairs, tmp_path, one_process):
    _train_here(pairs, tmp_path / "run", "--max-steps", "1")
    _torchrun(pairs, tmp_path / "run", "--max-steps", "3", "--resume")
    _train_here(pairs, tmp_path / "one", "--max-steps", "3")
    run, one = _ckpt(tmp_path / "run"), _ckpt(tmp_path / "one")
    assert (run["step"], run["epoch"], run["batch"]) == (3, 1, 0)
    _assert_close(one["model"], run["model"])
    _assert_close(_moments(one), _moments(run))


def test_sampler_shards_global_batches():
    full = EpochBatchSampler(9, 4, seed=3, epoch=2)
    batches = list(full)
    assert [len(b) for b in batches] == [4, 4, 1]
    for world in (2, 4):
        shards = [list(EpochBatchSampler(9, 4, 3, 2, rank=r, world=world)) for r in range(world)]
        assert all(len(s) == 3 for s in shards)  # one step per global batch on every rank
        for i, keys in enumerate(batches):
            parts = [s[i] for s in shards]
            real = [k for part in parts for k in part if len(k) == 2]
            assert real == keys  # the slices, in rank order, are the global batch
            assert all(part for part in parts)  # an empty slice gets a padding key
            assert all(len(k) == 3 and k[2] == 1 for part in parts for k in part if len(k) != 2)
    # resuming at a global batch skips the same batches under any world size
    late = [list(EpochBatchSampler(9, 4, 3, 2, start=1, rank=r, world=2)) for r in range(2)]
    assert late[0][0] + late[1][0] == batches[1] and len(late[0]) == len(late[1]) == 2
    with pytest.raises(ValueError, match="rank"):
        EpochBatchSampler(9, 4, 3, 2, rank=2, world=2)


def test_padding_sample_has_no_target(tiny_pairs):
    ds = PairDataset(find_pairs(tiny_pairs, ["00"]), 1)
    real, pad = ds[(1, 2)], ds[(1, 2, 1)]
    assert torch.equal(real["classes"], pad["classes"]) and torch.equal(real["mask"], pad["mask"])
    assert real["target"].any() and not pad["target"].any()


def test_loss_shares_add_up_to_the_global_batch():
    """Per-process shares over the all-reduced counts sum to the one-batch losses, and so do
    the gradients; the mean of per-process means does not."""
    torch.manual_seed(0)
    b, h = 4, 16
    classes = torch.randint(0, 20, (b, h, h)) * (torch.rand(b, h, h) < 0.5)
    mask = torch.rand(b, h, h) < 0.7
    classes[0], mask[0] = 0, True  # unequal holes between the halves: all hole, or part
    target = torch.randint(0, 20, (b, h, h))
    target[3] = 0  # a sample without truth, like a padding sample
    weights = torch.rand(19) + 0.5
    net = InpaintNet(InpaintConfig(width=4, refine_width=4))
    kw = {"known_weight": 0.1, "obstacle_weight": 0.5}

    def grads_of(loss: torch.Tensor) -> list[torch.Tensor]:
        net.zero_grad()
        loss.backward()
        return [p.grad.clone() for p in net.parameters()]

    whole = inpaint_losses(net(classes, mask), classes, mask, target, weights, **kw)
    g_whole = grads_of(whole["total"])
    halves = [slice(0, 1), slice(1, 4)]
    counts = sum(loss_counts(classes[s], mask[s], target[s], weights) for s in halves)
    assert isinstance(counts, torch.Tensor)
    shares = [
        inpaint_losses(net(classes[s], mask[s]), classes[s], mask[s], target[s], weights,
                       **kw, counts=counts)  # fmt: skip
        for s in halves
    ]
    for key, value in whole.items():
        total = float(sum(sh[key].detach() for sh in shares))
        assert total == pytest.approx(float(value.detach()), rel=1e-5), key
    g_shares = grads_of(sum(sh["total"] for sh in shares))  # = N * mean, DDP's average
    for a, g in zip(g_whole, g_shares, strict=True):
        torch.testing.assert_close(g, a, atol=1e-6, rtol=1e-4)
    means = [
        inpaint_losses(net(classes[s], mask[s]), classes[s], mask[s], target[s], weights, **kw)
        for s in halves
    ]
    naive = float(sum(m["total"].detach() for m in means)) / 2
    assert naive != pytest.approx(float(whole["total"].detach()), rel=1e-2)


def test_world_checks(monkeypatch):
    two = World(rank=1, size=2, local_rank=1)
    _check_world(TrainConfig(batch=4), two)
    _check_world(TrainConfig(batch=3, adversarial=True), World())
    with pytest.raises(ValueError, match="divisible"):
        _check_world(TrainConfig(batch=3), two)
    with pytest.raises(ValueError, match="--adversarial"):
        _check_world(TrainConfig(batch=4, adversarial=True), two)
    assert device_for("cuda", two) == torch.device("cuda", 1)
    assert device_for("cpu", two) == torch.device("cpu")
    with pytest.raises(ValueError, match="--device cuda"):
        device_for("cuda:0", two)
    for name in TORCHRUN_ENV:
        monkeypatch.delenv(name, raising=False)
    assert from_env() == World()
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("RANK", "2")
    monkeypatch.setenv("LOCAL_RANK", "0")
    assert from_env() == World(rank=2, size=4, local_rank=0)
    assert not from_env().is_main and from_env().distributed
    monkeypatch.setenv("RANK", "4")
    with pytest.raises(ValueError, match="RANK"):
        from_env()
