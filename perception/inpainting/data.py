"""BEV training pairs on disk, random masks, augmentation and the epoch sampler.

Pairs (docs/ARCHITECTURE.md, *Formats*) are ``DIR/XX/NNNNNN.npz`` (XX = two-digit sequence) with ``input``
(H, W) uint8 train ids (0 = unknown), ``mask`` (H, W) bool (to inpaint), ``target`` (H, W)
uint8 voxel ground truth (0 = none) and optionally ``target_world`` (complete world truth of
the synthetic data, 0 = none).

A training sample at the working resolution (pooled by ``factor``, see ``resample``):

* target: the chosen truth (``target_world`` or ``target``), majority-pooled; where it has no
  value but the input is observed, the observed class (so blanked cells always have a truth).
* random masks (the method blanked random rectangles): rectangles and brush strokes, applied
  to observed cells only; those cells become unknown + in the mask, their target their class.
* augmentation: a vertical flip (rows reversed, i.e. y -> -y) with probability 1/2. A
  left-right flip is not valid: the sensor sits at the left edge and looks right.

Every random choice comes from ``numpy.random.default_rng([seed, epoch, index])``, so a sample
is the same whichever worker makes it and whether or not the run was resumed.

Data-parallel training (``torchrun``): ``EpochBatchSampler(..., rank=, world=)`` yields each
process its slice of the same global batches, so the order of samples, the number of steps
and a checkpoint's (epoch, batch) position do not depend on the number of processes.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from perception.inpainting.resample import PoolRule, class_pool, pool_map
from perception.labels import NUM_TRAIN

__all__ = [
    "TargetSource",
    "MaskConfig",
    "find_pairs",
    "split_pairs",
    "load_pair",
    "random_blank",
    "prepare_sample",
    "PairDataset",
    "EpochBatchSampler",
    "class_counts",
    "pair_meta",
]

TargetSource = Literal["auto", "world", "voxel"]


@dataclass(frozen=True)
class MaskConfig:
    """Random masks over observed cells (sizes as fractions of the grid's side)."""

    p_rect: float = 0.7
    max_rects: int = 2
    rect_min: float = 0.1
    rect_max: float = 0.4
    p_stroke: float = 0.5
    max_strokes: int = 3
    stroke_width: tuple[float, float] = (0.02, 0.08)
    stroke_vertices: tuple[int, int] = (3, 8)
    stroke_step: tuple[float, float] = (0.05, 0.2)


def find_pairs(root: str | Path, sequences: Sequence[str] | None = None) -> list[Path]:
    """Sorted ``root/XX/*.npz`` files, optionally only the given two-digit sequences."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: pair directory not found")
    wanted = None if sequences is None else {f"{int(s):02d}" for s in sequences}
    files = [
        p
        for d in sorted(root.iterdir())
        if d.is_dir() and len(d.name) == 2 and d.name.isdigit()
        and (wanted is None or d.name in wanted)
        for p in sorted(d.glob("*.npz"))
    ]
    return files


def split_pairs(
    root: str | Path | Sequence[str | Path], val_sequences: Sequence[str]
) -> tuple[list[Path], list[Path]]:
    """(train files, validation files): validation = the given sequences, train = the rest.
    ``root`` may be several pair directories (e.g. lidar pairs and stereo pairs of the same
    frames); a sequence number means the same split in each."""
    val = {f"{int(s):02d}" for s in val_sequences}
    roots = [root] if isinstance(root, (str, Path)) else list(root)
    files = [p for r in roots for p in find_pairs(r)]
    return [p for p in files if p.parent.name not in val], [
        p for p in files if p.parent.name in val
    ]


def load_pair(
    path: str | Path, target: TargetSource = "auto"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One pair file -> (input (H, W) uint8, mask (H, W) bool, target (H, W) uint8).

    ``target``: ``"world"`` needs ``target_world``; ``"voxel"`` uses ``target``; ``"auto"``
    takes ``target_world`` when present, else ``target``.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "meta"}
    except Exception as exc:
        raise ValueError(f"{path}: not a readable pair file ({exc})") from exc
    for key in ("input", "mask", "target"):
        if key not in arrays:
            raise ValueError(f"{path}: pair file has no {key!r} array")
    if target == "world" or (target == "auto" and "target_world" in arrays):
        if "target_world" not in arrays:
            raise ValueError(f"{path}: pair file has no 'target_world' array (use target=voxel)")
        tgt = arrays["target_world"]
    elif target in ("auto", "voxel"):
        tgt = arrays["target"]
    else:
        raise ValueError(f"unknown target source {target!r} (auto, world or voxel)")
    inp, mask = arrays["input"], arrays["mask"]
    if inp.ndim != 2 or mask.shape != inp.shape or tgt.shape != inp.shape:
        raise ValueError(
            f"{path}: input {inp.shape}, mask {mask.shape}, target {tgt.shape} must be one (H, W)"
        )
    for name, arr in (("input", inp), ("target", tgt)):
        if arr.size and int(arr.max()) >= NUM_TRAIN:
            raise ValueError(f"{path}: {name} has class id {int(arr.max())} >= {NUM_TRAIN}")
    return inp.astype(np.uint8), mask.astype(bool), tgt.astype(np.uint8)


def pair_meta(path: str | Path) -> dict:
    """The ``meta`` JSON of a pair file ({} when absent or unreadable)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if "meta" not in z.files:
                return {}
            return json.loads(str(z["meta"]))
    except (ValueError, OSError, json.JSONDecodeError):
        return {}


def random_blank(
    shape: tuple[int, int], rng: np.random.Generator, cfg: MaskConfig = MaskConfig()
) -> np.ndarray:
    """Random rectangles and brush strokes -> (H, W) bool."""
    h, w = shape
    side = min(h, w)
    out = np.zeros((h, w), np.uint8)
    if rng.random() < cfg.p_rect:
        for _ in range(int(rng.integers(1, cfg.max_rects + 1))):
            rh = int(rng.uniform(cfg.rect_min, cfg.rect_max) * h)
            rw = int(rng.uniform(cfg.rect_min, cfg.rect_max) * w)
            r0 = int(rng.integers(0, max(1, h - rh + 1)))
            c0 = int(rng.integers(0, max(1, w - rw + 1)))
            out[r0 : r0 + rh, c0 : c0 + rw] = 1
    if rng.random() < cfg.p_stroke:
        for _ in range(int(rng.integers(1, cfg.max_strokes + 1))):
            thick = max(1, int(rng.uniform(*cfg.stroke_width) * side))
            x, y = float(rng.uniform(0, w)), float(rng.uniform(0, h))
            for _ in range(int(rng.integers(cfg.stroke_vertices[0], cfg.stroke_vertices[1] + 1))):
                angle = rng.uniform(0, 2 * np.pi)
                step = rng.uniform(*cfg.stroke_step) * side
                nx = float(np.clip(x + step * np.cos(angle), 0, w - 1))
                ny = float(np.clip(y + step * np.sin(angle), 0, h - 1))
                cv2.line(out, (int(x), int(y)), (int(nx), int(ny)), 1, thick)
                x, y = nx, ny
    return out.astype(bool)


def prepare_sample(
    classes: np.ndarray,
    mask: np.ndarray,
    target: np.ndarray,
    factor: int,
    rng: np.random.Generator | None = None,
    mask_cfg: MaskConfig = MaskConfig(),
    pool: PoolRule = "majority",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pool (class rule ``pool``), blank and flip one pair -> (classes, mask, target) (h, w) at
    the working resolution.

    With ``rng`` None nothing random happens (validation and evaluation).
    """
    c, m = pool_map(classes, mask, factor, class_rule=pool)
    t = class_pool(target, factor, pool)
    t = np.where(t > 0, t, c)
    if rng is not None:
        blank = random_blank(c.shape, rng, mask_cfg) & (c > 0)
        c = np.where(blank, 0, c).astype(np.uint8)
        m = m | blank
        if rng.random() < 0.5:
            c, m, t = c[::-1], m[::-1], t[::-1]
    return np.ascontiguousarray(c), np.ascontiguousarray(m), np.ascontiguousarray(t)


class PairDataset(Dataset):
    """Pair files as working-resolution samples.

    Items are indexed by ``(epoch, index)`` (or a plain index = epoch 0) and are dictionaries of
    tensors: ``classes`` (h, w) int64, ``mask`` (h, w) bool, ``target`` (h, w) int64 (0 = none).
    A key ``(epoch, index, 1)`` is a *padding* sample: the same input, target all 0, so that it
    adds nothing to any loss term or count (``EpochBatchSampler`` gives it to a process whose
    slice of a short last batch is empty).
    """

    def __init__(
        self,
        files: Sequence[Path],
        factor: int,
        target: TargetSource = "auto",
        augment: bool = True,
        seed: int = 0,
        mask_cfg: MaskConfig = MaskConfig(),
        pool: PoolRule = "majority",
    ) -> None:
        self.files = list(files)
        self.factor, self.target, self.augment = factor, target, augment
        self.seed, self.mask_cfg, self.pool = seed, mask_cfg, pool

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, key: int | tuple[int, ...]) -> dict[str, torch.Tensor]:
        epoch, index, *pad = key if isinstance(key, tuple) else (0, key)
        inp, mask, tgt = load_pair(self.files[index], self.target)
        rng = np.random.default_rng([self.seed, epoch, index]) if self.augment else None
        c, m, t = prepare_sample(inp, mask, tgt, self.factor, rng, self.mask_cfg, self.pool)
        if pad and pad[0]:
            t = np.zeros_like(t)
        return {
            "classes": torch.from_numpy(c.astype(np.int64)),
            "mask": torch.from_numpy(m),
            "target": torch.from_numpy(t.astype(np.int64)),
        }


class EpochBatchSampler(Sampler[list[tuple[int, ...]]]):
    """Batches of ``(epoch, index)`` keys for one epoch, shuffled by ``(seed, epoch)``,
    starting at batch ``start`` (to resume mid-epoch without touching the skipped files).

    ``batch`` is the global batch. With ``world`` > 1 processes, process ``rank`` gets its
    slice of every global batch: contiguous, as even as ``numpy.array_split`` makes it (a full
    batch splits exactly when ``world`` divides ``batch``; a short last batch may not). A
    process whose slice is empty gets one padding key ``(epoch, index, 1)`` (``PairDataset``:
    no target, so no loss), so that every process takes part in every step. ``len`` and
    ``start`` count global batches, whatever ``world`` is.
    """

    def __init__(
        self, n: int, batch: int, seed: int, epoch: int, start: int = 0, rank: int = 0,
        world: int = 1,
    ) -> None:  # fmt: skip
        if world < 1 or not 0 <= rank < world:
            raise ValueError(f"rank {rank} of a world of {world}: need 0 <= rank < world")
        self.n, self.batch, self.seed, self.epoch, self.start = n, batch, seed, epoch, start
        self.rank, self.world = rank, world

    def batches(self) -> list[list[tuple[int, int]]]:
        """The global batches of the epoch (all of them, from batch 0)."""
        order = np.random.default_rng([self.seed, self.epoch, 7]).permutation(self.n)
        keys = [(self.epoch, int(i)) for i in order]
        return [keys[i : i + self.batch] for i in range(0, self.n, self.batch)]

    def shard(self, keys: list[tuple[int, int]]) -> list[tuple[int, ...]]:
        """This process's slice of one global batch (a padding key when it is empty)."""
        if self.world == 1:
            return list(keys)
        k, r = divmod(len(keys), self.world)
        lo = self.rank * k + min(self.rank, r)
        part: list[tuple[int, ...]] = list(keys[lo : lo + k + (self.rank < r)])
        return part or [(*keys[0], 1)]

    def __iter__(self) -> Iterator[list[tuple[int, ...]]]:
        for keys in self.batches()[self.start :]:
            yield self.shard(keys)

    def __len__(self) -> int:
        return max(0, -(-self.n // self.batch) - self.start)


def class_counts(
    files: Sequence[Path],
    factor: int,
    target: TargetSource = "auto",
    progress: bool = True,
    pool: PoolRule = "majority",
) -> np.ndarray:
    """Cells per train id (20,) int64 of the training targets at the working resolution."""
    from tqdm import tqdm

    counts = np.zeros(NUM_TRAIN, np.int64)
    for path in tqdm(files, desc="class counts", disable=not progress, leave=False):
        inp, mask, tgt = load_pair(path, target)
        _, _, t = prepare_sample(inp, mask, tgt, factor, pool=pool)
        counts += np.bincount(t.ravel(), minlength=NUM_TRAIN)
    counts[0] = 0
    return counts
