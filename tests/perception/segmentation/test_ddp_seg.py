"""Data-parallel segmentation training (torchrun, gloo on the CPU).

One torchrun launch runs this module in two processes (``_worker``): a small conv + batch norm
+ dropout network trained by ``step_loss`` through DDP must give the gradients, running
statistics and loss of one process on the global batch (tight: a well-conditioned network),
then ``perception.segmentation.train``'s command line trains DeepLabv3+ for one iteration.

DeepLabv3+ itself cannot be compared weight for weight at test sizes: with 32 x 32 crops its
batch norms see 2 x 2 maps (and the ASPP pooling branch one value per image), so float
rounding is amplified enormously. One process on 1 thread vs 2 threads already differs by
~0.05 in the weights after one SGD step. What must match is what precedes the update: the
first iteration's loss and the batch-norm running statistics (global-batch statistics when
the batch norm is synchronised, per-process ones otherwise), matched here within that
thread-count noise; then the two-process checkpoint resumes in one process.
"""

from __future__ import annotations

import copy
import csv
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from perception.segmentation.train import TrainConfig, train

ROOT = Path(__file__).resolve().parents[3]
TORCHRUN_ENV = ("WORLD_SIZE", "RANK", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "MASTER_ADDR",
                "MASTER_PORT", "TORCHELASTIC_RUN_ID", "GROUP_RANK")  # fmt: skip


def _dataset(root: Path, n: int = 4, h: int = 40, w: int = 48) -> tuple[Path, Path]:
    img_dir, lbl_dir = root / "image_2", root / "semantic_2"
    img_dir.mkdir(parents=True)
    lbl_dir.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        raw = np.full((h, w), 40, np.uint16)  # road
        raw[:, w // 2 + i :] = 50  # building
        raw[: 4 + 6 * i] = 0  # unlabelled, ignored: a different share in every image
        cv2.imwrite(str(img_dir / f"{i:06d}.png"), rgb[:, :, ::-1])
        cv2.imwrite(str(lbl_dir / f"{i:06d}.png"), raw)
    return img_dir, lbl_dir


def _check_layers_match_one_process() -> None:
    """In each of the processes: DDP + synchronised batch norm + global-batch dropout +
    ``step_loss`` on this rank's half of a batch == one process on the whole batch."""
    from torch import nn
    from torch.nn.parallel import DistributedDataParallel

    from perception import distributed
    from perception.segmentation.train import step_loss

    world = distributed.from_env()
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.BatchNorm2d(8), nn.ReLU(),
                        nn.Dropout(0.3), nn.Conv2d(8, 5, 1))  # fmt: skip
    x = torch.randn(4, 3, 6, 6)
    y = torch.randint(0, 5, (4, 6, 6))
    y[0, :4] = 0  # ignored pixels, more in one half than in the other
    one = copy.deepcopy(net)
    torch.manual_seed(1)
    minimised, loss = step_loss(one, x, y, ignore=0)
    minimised.backward()
    part = distributed.global_dropout(distributed.sync_batchnorm(net, torch.device("cpu")))
    ddp = DistributedDataParallel(part)
    mine = slice(2 * world.rank, 2 * world.rank + 2)
    torch.manual_seed(1)
    minimised, shared = step_loss(ddp, x[mine], y[mine], 0, world)
    minimised.backward()
    torch.testing.assert_close(shared, loss, atol=1e-6, rtol=1e-6)
    for (name, a), b in zip(one.named_parameters(), part.parameters(), strict=True):
        torch.testing.assert_close(b.grad, a.grad, atol=1e-6, rtol=1e-5, msg=name)
    for (name, a), b in zip(one.named_buffers(), part.buffers(), strict=True):
        torch.testing.assert_close(b, a, atol=1e-6, rtol=1e-6, msg=name)


def _worker(argv: list[str]) -> None:
    """Under torchrun: the layer check, then ``train``'s command line in the same group."""
    import torch.distributed as dist

    from perception.segmentation.train import main

    dist.init_process_group("gloo")
    try:
        _check_layers_match_one_process()
        assert main(argv) == 0
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_two_processes_follow_one_and_resume_in_one(tmp_path, monkeypatch):
    for name in TORCHRUN_ENV:
        monkeypatch.delenv(name, raising=False)
    img_dir, lbl_dir = _dataset(tmp_path)
    env = {k: v for k, v in os.environ.items() if k not in TORCHRUN_ENV}
    env["OMP_NUM_THREADS"] = "1"
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "tests.perception.segmentation.test_ddp_seg", "--images", str(img_dir),
           "--labels", str(lbl_dir), "--out", str(tmp_path / "two"), "--iters", "1",
           "--batch-size", "4", "--crop", "32", "32", "--save-every", "1", "--no-progress"]  # fmt: skip
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    assert proc.stdout.count("latest.pth") == 1  # rank 0 alone reports

    cfg = TrainConfig(images=img_dir, labels=lbl_dir, out=tmp_path / "one", iters=1,
                      batch_size=4, crop=(32, 32), save_every=1, progress=False, threads=1)
    train(cfg)
    one = torch.load(tmp_path / "one" / "latest.pth", weights_only=True)
    two = torch.load(tmp_path / "two" / "latest.pth", weights_only=True)
    assert one["cur_itrs"] == two["cur_itrs"] == 1
    assert two["train_loss"] == pytest.approx(one["train_loss"], abs=1e-4)  # before any update
    stats = [k for k in one["model_state"] if "running" in k or "num_batches" in k]
    assert len(stats) > 100
    for key in stats:  # the global batch's statistics (a half batch's differ by up to ~1)
        torch.testing.assert_close(
            two["model_state"][key], one["model_state"][key], atol=1e-4, rtol=1e-4, msg=key
        )

    # the two-process checkpoint resumes in one process
    train(TrainConfig(**{**cfg.__dict__, "iters": 2, "out": tmp_path / "two"}))
    two = torch.load(tmp_path / "two" / "latest.pth", weights_only=True)
    assert two["cur_itrs"] == 2
    with open(tmp_path / "two" / "log.csv") as fh:  # rank 0's row of iteration 1, then 2
        assert [row["iter"] for row in csv.DictReader(fh)] == ["1", "2"]


if __name__ == "__main__":
    _worker(sys.argv[1:])
