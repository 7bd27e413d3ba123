"""DeepLabv3+ MobileNetV2 training loop: RGB images + per-pixel raw SemanticKITTI class images.

    .venv/bin/python -m perception.segmentation.train --images DIR --labels DIR --out DIR \
        [--iters 30000] [--batch-size 8] [--crop 256 512] [--seed 0]

(``imagine train-seg``, ``perception/segmentation/cli.py``, trains on sequences of a data set
root with the same loop.) Pairs are matched by file stem (``image_2/000123.png`` with
``semantic_2/000123.png``, as the synthetic writer lays them out); labels are 8- or 16-bit PNGs
of raw ids, mapped to train ids with ``perception.labels.raw_to_train``. The model predicts the
20 train ids directly. With ``ignore_none`` (the default here) train id 0 is ignored by the
loss; without it 0 is learnt as a class of its own ("sky / nothing to map"), so that a
segmenter can tell the stereo pipeline which pixels to drop. Optimiser and schedule follow the
public Cityscapes recipe (SGD, momentum 0.9, weight decay 1e-4, poly learning rate, power 0.9);
``optimizer="adamw"`` swaps in AdamW for short from-scratch runs (same poly schedule).

``scale`` < 1 resizes every image (area filter) and label (nearest) once at load time, so the
model learns at, and must then be run at, that resolution (``Segmenter(input_scale=...)``).

The checkpoint ``OUT/latest.pth`` is written atomically every ``save_every`` iterations in the
same layout as the public checkpoints (``model_state``, ``optimizer_state``,
``scheduler_state``, ``cur_itrs``, ``best_score``) plus ``train_config`` (the settings that
must not change on resume), so ``load_deeplabv3plus(path, num_classes=20)`` reads it; rerunning
the command resumes from it. ``OUT/log.csv`` gets one row per ``log_every`` iterations
(iteration, loss, learning rate, elapsed seconds).

Data-parallel under ``torchrun --nproc_per_node N`` (``WORLD_SIZE`` > 1; gloo on the CPU, NCCL
with ``device="cuda"``, each process on ``cuda:LOCAL_RANK``; docs/SCALE_OUT.md):
``batch_size`` is the global batch (divisible by N). Every process draws the whole global
batch from the iteration's random stream, exactly as one process does (crops are cheap next
to the network), and trains on its slice; batch normalisation is synchronised over the
processes (``perception.distributed.sync_batchnorm``: ``torch.nn.SyncBatchNorm`` on CUDA, an
all-reduce version on the CPU), the ASPP dropout mask is the global batch's
(``distributed.global_dropout``), and each process's loss is its summed cross-entropy over the
globally all-reduced count of scored pixels, back-propagated N times (DDP averages
gradients), so N processes follow one process on the same global batch up to float rounding.
Rank 0 alone writes ``latest.pth`` and ``log.csv``; the checkpoint holds the plain network,
so a run resumes under any N.
"""

from __future__ import annotations

import argparse
import csv
import time
from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from perception import distributed
from perception.atomic import atomic_path
from perception.checkpoint import load_checkpoint
from perception.distributed import World
from perception.labels import NUM_TRAIN, raw_to_train
from perception.normalize import IMAGENET_MEAN, IMAGENET_STD
from perception.segmentation.augment import randomize
from perception.segmentation.deeplab import (
    CHECKPOINT_SAFE_GLOBALS,
    build_deeplabv3plus,
    load_deeplabv3plus,
)

__all__ = ["TrainConfig", "find_pairs", "load_pairs", "read_pair", "train", "step_loss", "main",
           "LOG_FIELDS"]

_IMAGE_EXTS = (".png", ".jpg", ".jpeg")
_POLY_POWER = 0.9
LOG_FIELDS: tuple[str, ...] = ("iter", "loss", "lr", "seconds")
# Settings a resumed run must share with the run that wrote the checkpoint.
_RESUME_KEYS: tuple[str, ...] = ("batch_size", "crop", "lr", "weight_decay", "output_stride",
                                 "num_classes", "seed", "scale", "ignore_none", "jitter",
                                 "optimizer", "randomize")


@dataclass(frozen=True)
class TrainConfig:
    """Training settings; crop is (height, width) in pixels of the (scaled) images.

    ``images``/``labels`` are the folders ``main`` pairs by stem; ``train(cfg, pairs)`` takes
    the pairs directly instead (then they may be None).
    """

    out: Path
    images: Path | None = None
    labels: Path | None = None
    iters: int = 30000
    batch_size: int = 8
    crop: tuple[int, int] = (256, 512)
    lr: float = 0.01
    weight_decay: float = 1e-4
    output_stride: int = 16
    num_classes: int = NUM_TRAIN
    seed: int = 0
    save_every: int = 500
    device: str = "cpu"
    progress: bool = True
    scale: float = 1.0
    """Images and labels are resized by this factor before cropping (0.5 = half resolution)."""
    ignore_none: bool = True
    """Train id 0 is ignored by the loss; False learns it as a class (sky / nothing)."""
    jitter: float = 0.0
    """Photometric augmentation: per crop, gain in 1 +- jitter and offset in +- 100 * jitter
    grey levels (0 = off)."""
    threads: int | None = None
    """torch CPU threads (None: torch's default)."""
    optimizer: Literal["sgd", "adamw"] = "sgd"
    """``sgd`` (momentum 0.9, the public recipe) or ``adamw`` (converges faster from scratch in
    a short CPU budget; use lr ~1e-3)."""
    log_every: int = 10
    randomize: bool = False
    """Domain randomisation of every crop (``perception.segmentation.augment``): exposure, white
    balance, contrast, saturation, blur, noise, JPEG, vignetting."""
    init: Path | None = None
    """Start from these weights (a segmenter export or a DeepLabv3+ checkpoint) instead of a
    random init; ignored when resuming."""

    def __post_init__(self) -> None:
        if self.iters < 1 or self.batch_size < 1 or self.save_every < 1 or self.log_every < 1:
            raise ValueError("iters, batch_size, save_every and log_every must be >= 1")
        if min(self.crop) < 32:
            raise ValueError(f"crop must be at least 32 x 32, got {self.crop}")
        if not 0 < self.scale <= 1:
            raise ValueError(f"scale must be in (0, 1], got {self.scale}")
        if not 0 <= self.jitter < 1:
            raise ValueError(f"jitter must be in [0, 1), got {self.jitter}")
        if self.optimizer not in ("sgd", "adamw"):
            raise ValueError(f"optimizer must be sgd or adamw, got {self.optimizer!r}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")

    def resume_state(self) -> dict:
        """The settings stored in the checkpoint and checked on resume (JSON-like values)."""
        return {k: (list(v) if isinstance(v, tuple) else v)
                for k in _RESUME_KEYS for v in [getattr(self, k)]}


def find_pairs(images: Path, labels: Path) -> list[tuple[Path, Path]]:
    """(image, label) paths matched by stem; raises ``ValueError`` if none match."""
    if not images.is_dir():
        raise ValueError(f"{images}: images directory not found")
    if not labels.is_dir():
        raise ValueError(f"{labels}: labels directory not found")
    by_stem = {p.stem: p for p in labels.iterdir() if p.suffix.lower() == ".png"}
    pairs = [(p, by_stem[p.stem]) for p in sorted(images.iterdir())
             if p.suffix.lower() in _IMAGE_EXTS and p.stem in by_stem]
    if not pairs:
        raise ValueError(f"no image in {images} has a label PNG of the same name in {labels}")
    return pairs


def read_pair(img_path: Path, lbl_path: Path, scale: float = 1.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """-> (RGB (h, w, 3) uint8, train ids (h, w) int64), resized by ``scale`` (area filter for
    the image, nearest for the labels)."""
    bgr = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
    raw = cv2.imread(str(lbl_path), cv2.IMREAD_UNCHANGED)
    if bgr is None:
        raise ValueError(f"{img_path}: cannot read image")
    if raw is None or raw.ndim != 2:
        raise ValueError(f"{lbl_path}: expected a single-channel label PNG")
    if raw.shape != bgr.shape[:2]:
        raise ValueError(f"{lbl_path}: size {raw.shape} differs from its image {bgr.shape[:2]}")
    train = raw_to_train(raw)
    if scale != 1.0:
        size = (max(1, round(bgr.shape[1] * scale)), max(1, round(bgr.shape[0] * scale)))
        bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)
        train = cv2.resize(train, size, interpolation=cv2.INTER_NEAREST)
    return np.ascontiguousarray(bgr[:, :, ::-1]), train.astype(np.int64)


def load_pairs(pairs: Sequence[tuple[Path, Path]], scale: float = 1.0, progress: bool = False
               ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Read every pair into memory (see ``read_pair``)."""
    return [read_pair(i, lbl, scale) for i, lbl in tqdm(pairs, desc="load images",
                                                         disable=not progress, leave=False)]


def _sample(pairs: list[tuple[np.ndarray, np.ndarray]], rng: np.random.Generator,
            cfg: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch of random crops with random horizontal flips (images padded if smaller)."""
    ch, cw = cfg.crop
    xs, ys = [], []
    for _ in range(cfg.batch_size):
        rgb, lbl = pairs[int(rng.integers(len(pairs)))]
        ph, pw = max(0, ch - rgb.shape[0]), max(0, cw - rgb.shape[1])
        if ph or pw:  # pad with label 0 (ignored unless 0 is learnt; then it is "nothing")
            rgb = np.pad(rgb, ((0, ph), (0, pw), (0, 0)))
            lbl = np.pad(lbl, ((0, ph), (0, pw)))
        r = int(rng.integers(rgb.shape[0] - ch + 1))
        c = int(rng.integers(rgb.shape[1] - cw + 1))
        rgb, lbl = rgb[r:r + ch, c:c + cw], lbl[r:r + ch, c:c + cw]
        if rng.random() < 0.5:
            rgb, lbl = rgb[:, ::-1], lbl[:, ::-1]
        if cfg.randomize:
            rgb = randomize(rgb, rng)
        if cfg.jitter > 0:
            gain = 1.0 + rng.uniform(-cfg.jitter, cfg.jitter)
            offset = rng.uniform(-100 * cfg.jitter, 100 * cfg.jitter)
            rgb = np.clip(rgb.astype(np.float32) * gain + offset, 0, 255).astype(np.uint8)
        xs.append(np.ascontiguousarray(rgb))
        ys.append(np.ascontiguousarray(lbl))
    x = torch.from_numpy(np.stack(xs)).permute(0, 3, 1, 2).float().div_(255.0)
    x = (x - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(
        1, 3, 1, 1)
    return x, torch.from_numpy(np.stack(ys))


def _check_resume(saved: dict | None, cfg: TrainConfig, ckpt: Path) -> None:
    if saved is None:  # a checkpoint from before the settings were stored
        return
    for k, want in cfg.resume_state().items():
        if k in saved and saved[k] != want:
            raise ValueError(f"{ckpt}: was trained with {k}={saved[k]!r}, this run asks for "
                             f"{want!r} (use another --out, or the same settings)")


def _log_rows(path: Path, start: int) -> list[dict[str, str]]:
    """Rows of an existing log up to iteration ``start`` (later ones were never checkpointed)."""
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return [r for r in csv.DictReader(f) if r.get("iter", "").isdigit()
                and int(r["iter"]) <= start]


def step_loss(forward: nn.Module, x: torch.Tensor, y: torch.Tensor, ignore: int,
              world: World = World()) -> tuple[torch.Tensor, torch.Tensor]:
    """-> (the loss to back-propagate, the global batch's mean loss, detached).

    One process: the mean cross-entropy over the pixels not ``ignore``. Several (``x``, ``y``
    this process's slice, ``forward`` the DDP model): the mean over the global batch is a
    ratio, so this process's share is its summed cross-entropy over the all-reduced count of
    scored pixels; the shares add up to the global mean, and ``world.size`` times the share is
    back-propagated because DDP averages the gradients over the processes."""
    if not world.distributed:
        loss = F.cross_entropy(forward(x), y, ignore_index=ignore)
        return loss, loss.detach()
    count = distributed.all_reduce_sum((y != ignore).sum().float(), world)
    share = F.cross_entropy(forward(x), y, ignore_index=ignore, reduction="sum") / count
    return share * world.size, distributed.all_reduce_sum(share.detach(), world)


def train(cfg: TrainConfig, pairs: Sequence[tuple[Path, Path]] | None = None) -> Path:
    """Train (or resume) until ``cfg.iters``; returns the checkpoint path.

    ``pairs`` (image, label) paths; default ``find_pairs(cfg.images, cfg.labels)``.
    Under torchrun this is one of the data-parallel processes (module docstring).
    """
    world = distributed.from_env()
    device = distributed.device_for(cfg.device, world)
    with distributed.session(device, world):
        return _train(cfg, pairs, device, world)


def _train(cfg: TrainConfig, pairs: Sequence[tuple[Path, Path]] | None, device: torch.device,
           world: World) -> Path:
    if pairs is None:
        if cfg.images is None or cfg.labels is None:
            raise ValueError("train: give image and label folders or a list of pairs")
        pairs = find_pairs(cfg.images, cfg.labels)
    if not pairs:
        raise ValueError("train: no training pairs")
    if cfg.batch_size % world.size:
        raise ValueError(f"batch size {cfg.batch_size} is the global batch: it must be divisible "
                         f"by the {world.size} training processes")
    main, show = world.is_main, cfg.progress and world.is_main
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    data = load_pairs(pairs, cfg.scale, show)
    if main:
        cfg.out.mkdir(parents=True, exist_ok=True)
    ckpt = cfg.out / "latest.pth"
    log_path = cfg.out / "log.csv"
    torch.manual_seed(cfg.seed)
    model: nn.Module = build_deeplabv3plus("mobilenet", cfg.num_classes, cfg.output_stride)
    model = model.to(device)
    resuming = ckpt.is_file()
    if cfg.init is not None and not resuming:
        init = load_deeplabv3plus(cfg.init, "mobilenet", num_classes=cfg.num_classes,
                                  output_stride=cfg.output_stride)
        model.load_state_dict({k: v.float() if v.is_floating_point() else v
                               for k, v in init.state_dict().items()})
    if world.distributed:
        model = distributed.global_dropout(distributed.sync_batchnorm(model, device))
    opt: torch.optim.Optimizer
    if cfg.optimizer == "adamw":
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    else:
        opt = torch.optim.SGD(model.parameters(), lr=cfg.lr, momentum=0.9,
                              weight_decay=cfg.weight_decay)
    start, elapsed0 = 0, 0.0
    if resuming:
        state = load_checkpoint(ckpt, map_location=device, safe_globals=CHECKPOINT_SAFE_GLOBALS)
        _check_resume(state.get("train_config"), cfg, ckpt)
        model.load_state_dict(state["model_state"])
        opt.load_state_dict(state["optimizer_state"])
        start = int(state["cur_itrs"])
        elapsed0 = float(state.get("train_seconds", 0.0))
    if main:
        rows = _log_rows(log_path, start)
        with atomic_path(log_path) as tmp, open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=LOG_FIELDS)
            w.writeheader()
            w.writerows({k: r.get(k, "") for k in LOG_FIELDS} for r in rows)
    forward: nn.Module = model
    if world.distributed:
        ids = [device.index] if device.type == "cuda" else None
        forward = DistributedDataParallel(model, device_ids=ids)
    ignore = 0 if cfg.ignore_none else -100
    share = cfg.batch_size // world.size
    mine = slice(world.rank * share, (world.rank + 1) * share)
    model.train()
    loss_value = float("nan")
    t0 = time.perf_counter()
    bar = tqdm(range(start, cfg.iters), initial=start, total=cfg.iters, desc="train seg",
               disable=not show)
    with ExitStack() as files:
        log = files.enter_context(open(log_path, "a", newline="")) if main else None
        writer = csv.writer(log) if log is not None else None
        for it in bar:
            # One random stream per iteration: a resumed run samples what a fresh one would.
            x, y = _sample(data, np.random.default_rng([cfg.seed, it]), cfg)
            # Poly schedule in closed form, so a resumed run with more iterations stretches it.
            lr = cfg.lr * (1.0 - it / cfg.iters) ** _POLY_POWER
            for group in opt.param_groups:
                group["lr"] = lr
            if world.distributed:  # this process's slice of the global batch
                x, y = x[mine], y[mine]
            minimised, loss = step_loss(forward, x.to(device), y.to(device), ignore, world)
            opt.zero_grad(set_to_none=True)
            minimised.backward()
            opt.step()
            loss_value = float(loss)
            bar.set_postfix(loss=f"{loss_value:.3f}")
            done = it + 1
            seconds = elapsed0 + time.perf_counter() - t0
            if log is not None and writer is not None and (done % cfg.log_every == 0
                                                           or done == cfg.iters):
                writer.writerow([done, f"{loss_value:.5f}", f"{lr:.6g}", f"{seconds:.1f}"])
                log.flush()
            if main and (done % cfg.save_every == 0 or done == cfg.iters):
                with atomic_path(ckpt) as tmp:
                    torch.save({"cur_itrs": done, "model_state": model.state_dict(),
                                "optimizer_state": opt.state_dict(),
                                "scheduler_state": {"last_epoch": done, "total_iters": cfg.iters,
                                                    "power": _POLY_POWER, "base_lr": cfg.lr},
                                "best_score": 0.0, "train_loss": loss_value,
                                "train_seconds": seconds, "train_config": cfg.resume_state()},
                               tmp)
    distributed.barrier(world)  # whichever process returns first, the checkpoint is written
    return ckpt


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Train DeepLabv3+ MobileNetV2 on image/label dirs.")
    ap.add_argument("--images", type=Path, required=True, help="directory of RGB images")
    ap.add_argument("--labels", type=Path, required=True,
                    help="directory of raw SemanticKITTI class PNGs, same file names")
    ap.add_argument("--out", type=Path, required=True, help="output dir for latest.pth")
    ap.add_argument("--iters", type=int, default=30000, help="total training iterations")
    ap.add_argument("--batch-size", type=int, default=8, help="images per iteration")
    ap.add_argument("--crop", type=int, nargs=2, default=(256, 512), metavar=("H", "W"),
                    help="random crop size in pixels")
    ap.add_argument("--lr", type=float, default=0.01, help="initial learning rate")
    ap.add_argument("--output-stride", type=int, default=16, choices=(8, 16),
                    help="backbone output stride")
    ap.add_argument("--save-every", type=int, default=500, help="checkpoint interval (iters)")
    ap.add_argument("--seed", type=int, default=0, help="random seed (crops, flips, init)")
    ap.add_argument("--device", default="cpu", help="torch device")
    ap.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    a = ap.parse_args(argv)
    try:
        cfg = TrainConfig(images=a.images, labels=a.labels, out=a.out, iters=a.iters,
                          batch_size=a.batch_size, crop=tuple(a.crop), lr=a.lr,
                          output_stride=a.output_stride, save_every=a.save_every, seed=a.seed,
                          device=a.device, progress=not a.no_progress)
        ckpt = train(cfg)
        if distributed.from_env().is_main:
            print(ckpt)
    except ValueError as e:
        ap.exit(2, f"error: {e}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
