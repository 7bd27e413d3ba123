"""Minimal DeepLabv3+ training loop: RGB images + per-pixel raw SemanticKITTI class images.

    .venv/bin/python -m perception.segmentation.train --images DIR --labels DIR --out DIR \
        [--iters 30000] [--batch-size 8] [--crop 256 512] [--seed 0]

Pairs are matched by file stem (``image_2/000123.png`` with ``semantic_2/000123.png``, as the
synthetic writer lays them out); labels are 8- or 16-bit PNGs of raw ids, mapped to train ids
with ``perception.labels.raw_to_train`` (train id 0 = unknown is ignored by the loss). The
model predicts the 20 train ids directly. Optimiser and schedule follow the public
Cityscapes recipe (SGD, momentum 0.9, weight decay 1e-4, poly learning rate, power 0.9).

The checkpoint ``OUT/latest.pth`` is written atomically every ``--save-every`` iterations in
the same layout as the public checkpoints (``model_state``, ``optimizer_state``,
``scheduler_state``, ``cur_itrs``, ``best_score``), so ``load_deeplabv3plus(path,
num_classes=20)`` reads it; rerunning the command resumes from it.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from perception.atomic import atomic_path
from perception.checkpoint import load_checkpoint
from perception.labels import NUM_TRAIN, raw_to_train
from perception.segmentation.deeplab import (
    CHECKPOINT_SAFE_GLOBALS,
    IMAGENET_MEAN,
    IMAGENET_STD,
    build_deeplabv3plus,
)

__all__ = ["TrainConfig", "find_pairs", "train", "main"]

_IMAGE_EXTS = (".png", ".jpg", ".jpeg")
_POLY_POWER = 0.9


@dataclass(frozen=True)
class TrainConfig:
    """Training settings; crop is (height, width) in pixels."""

    images: Path
    labels: Path
    out: Path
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

    def __post_init__(self) -> None:
        if self.iters < 1 or self.batch_size < 1 or self.save_every < 1:
            raise ValueError("iters, batch_size and save_every must be >= 1")
        if min(self.crop) < 32:
            raise ValueError(f"crop must be at least 32 x 32, got {self.crop}")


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


def _read_pair(img_path: Path, lbl_path: Path) -> tuple[np.ndarray, np.ndarray]:
    bgr = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
    raw = cv2.imread(str(lbl_path), cv2.IMREAD_UNCHANGED)
    if bgr is None:
        raise ValueError(f"{img_path}: cannot read image")
    if raw is None or raw.ndim != 2:
        raise ValueError(f"{lbl_path}: expected a single-channel label PNG")
    if raw.shape != bgr.shape[:2]:
        raise ValueError(f"{lbl_path}: size {raw.shape} differs from its image {bgr.shape[:2]}")
    return bgr[:, :, ::-1], raw_to_train(raw).astype(np.int64)


def _sample(pairs: list[tuple[np.ndarray, np.ndarray]], rng: np.random.Generator,
            cfg: TrainConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch of random crops with random horizontal flips (images padded if smaller)."""
    ch, cw = cfg.crop
    xs, ys = [], []
    for _ in range(cfg.batch_size):
        rgb, lbl = pairs[int(rng.integers(len(pairs)))]
        ph, pw = max(0, ch - rgb.shape[0]), max(0, cw - rgb.shape[1])
        if ph or pw:  # pad with ignored pixels
            rgb = np.pad(rgb, ((0, ph), (0, pw), (0, 0)))
            lbl = np.pad(lbl, ((0, ph), (0, pw)))
        r = int(rng.integers(rgb.shape[0] - ch + 1))
        c = int(rng.integers(rgb.shape[1] - cw + 1))
        rgb, lbl = rgb[r:r + ch, c:c + cw], lbl[r:r + ch, c:c + cw]
        if rng.random() < 0.5:
            rgb, lbl = rgb[:, ::-1], lbl[:, ::-1]
        xs.append(np.ascontiguousarray(rgb))
        ys.append(np.ascontiguousarray(lbl))
    x = torch.from_numpy(np.stack(xs)).permute(0, 3, 1, 2).float().div_(255.0)
    x = (x - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(
        1, 3, 1, 1)
    return x, torch.from_numpy(np.stack(ys))


def train(cfg: TrainConfig) -> Path:
    """Train (or resume) until ``cfg.iters``; returns the checkpoint path."""
    data = [_read_pair(i, lbl) for i, lbl in find_pairs(cfg.images, cfg.labels)]
    cfg.out.mkdir(parents=True, exist_ok=True)
    ckpt = cfg.out / "latest.pth"
    torch.manual_seed(cfg.seed)
    device = torch.device(cfg.device)
    model = build_deeplabv3plus("mobilenet", cfg.num_classes, cfg.output_stride).to(device)
    opt = torch.optim.SGD(model.parameters(), lr=cfg.lr, momentum=0.9,
                          weight_decay=cfg.weight_decay)
    start = 0
    if ckpt.is_file():
        state = load_checkpoint(ckpt, map_location=device, safe_globals=CHECKPOINT_SAFE_GLOBALS)
        model.load_state_dict(state["model_state"])
        opt.load_state_dict(state["optimizer_state"])
        start = int(state["cur_itrs"])
    loss_fn = nn.CrossEntropyLoss(ignore_index=0)
    model.train()
    loss_value = float("nan")
    bar = tqdm(range(start, cfg.iters), initial=start, total=cfg.iters, desc="train seg",
               disable=not cfg.progress)
    for it in bar:
        # One random stream per iteration: a resumed run samples what a fresh one would have.
        x, y = _sample(data, np.random.default_rng([cfg.seed, it]), cfg)
        # Poly schedule in closed form, so a resumed run with more iterations stretches it.
        for group in opt.param_groups:
            group["lr"] = cfg.lr * (1.0 - it / cfg.iters) ** _POLY_POWER
        loss = loss_fn(model(x.to(device)), y.to(device))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        loss_value = float(loss.detach())
        bar.set_postfix(loss=f"{loss_value:.3f}")
        done = it + 1
        if done % cfg.save_every == 0 or done == cfg.iters:
            with atomic_path(ckpt) as tmp:
                torch.save({"cur_itrs": done, "model_state": model.state_dict(),
                            "optimizer_state": opt.state_dict(),
                            "scheduler_state": {"last_epoch": done, "total_iters": cfg.iters,
                                                "power": _POLY_POWER, "base_lr": cfg.lr},
                            "best_score": 0.0, "train_loss": loss_value}, tmp)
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
        print(train(cfg))
    except ValueError as e:
        ap.exit(2, f"error: {e}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
