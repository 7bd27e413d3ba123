"""Obstacle grids for planning: from a BEV class grid to a bool occupancy grid, and back again
from files.

A BEV class grid holds SemanticKITTI train ids (uint8, 0 = no observation). Obstacles are the
classes of ``perception.labels.OBSTACLE_TRAIN``; unknown cells follow an ``UnknownPolicy``.
Coarsening (``downsample_occupied``) keeps every obstacle: a coarse cell is occupied if any fine
cell under it is, as the method did when it shrank its maps to 25%.
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

import numpy as np

from perception.labels import NUM_TRAIN, OBSTACLE_TRAIN
from perception.render import read_bev_png

__all__ = [
    "UnknownPolicy",
    "obstacle_grid",
    "scale_to_factor",
    "downsample_occupied",
    "load_class_grid",
    "NPZ_KEYS",
]


class UnknownPolicy(StrEnum):
    """What an unobserved cell (train id 0) is for the planner."""

    FREE = "free"  # the optimistic baseline: unknown space is drivable
    OCCUPIED = "occupied"  # the pessimistic one: only observed free space is drivable


def obstacle_grid(
    classes: np.ndarray, unknown: UnknownPolicy | str = UnknownPolicy.FREE
) -> np.ndarray:
    """Train-id grid (H, W) uint8 -> obstacle grid (H, W) bool (True = occupied).

    Train ids outside 0..19 are rejected (they are not BEV classes).
    """
    classes = np.asarray(classes)
    if classes.ndim != 2:
        raise ValueError(f"class grid must be 2-D (rows, cols), got shape {classes.shape}")
    if classes.dtype.kind not in "iu":
        raise ValueError(f"class grid must hold integer train ids, got dtype {classes.dtype}")
    if classes.size and (int(classes.min()) < 0 or int(classes.max()) >= NUM_TRAIN):
        raise ValueError(
            f"class grid holds ids outside 0..{NUM_TRAIN - 1} "
            f"(min {int(classes.min())}, max {int(classes.max())})"
        )
    policy = UnknownPolicy(unknown)
    occ = OBSTACLE_TRAIN[classes.astype(np.intp)]
    if policy is UnknownPolicy.OCCUPIED:
        occ |= classes == 0
    return occ


def scale_to_factor(scale: float) -> int:
    """A scale (a fraction like 0.25, meaning 25% of the size, or an integer factor >= 1 like 4)
    -> the integer pooling factor (0.25 -> 4, 1 -> 1, 4 -> 4).

    Fractions must be 1/k for an integer k (within 1e-6): 0.3 is refused.
    """
    scale = float(scale)
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    value = 1.0 / scale if scale < 1 else scale
    factor = int(round(value))
    if abs(value - factor) > 1e-6 * max(1.0, value):
        raise ValueError(
            f"scale {scale} is not 1/k or k for an integer k (e.g. 0.25 or 4, 0.5 or 2)"
        )
    return factor


def downsample_occupied(occupied: np.ndarray, factor: int) -> np.ndarray:
    """Obstacle grid (H, W) bool -> (ceil(H/f), ceil(W/f)) bool, a coarse cell being occupied if
    any fine cell under it is.

    Sizes not divisible by ``factor`` are padded with free cells at the bottom and right, so the
    last coarse row/column covers the leftover fine cells and no obstacle is dropped (cropping
    would lose them). Every fine cell keeps its place: fine (r, c) lies in coarse (r//f, c//f).
    """
    occupied = np.asarray(occupied, dtype=bool)
    if occupied.ndim != 2:
        raise ValueError(f"obstacle grid must be 2-D, got shape {occupied.shape}")
    if int(factor) != factor or factor < 1:
        raise ValueError(f"downsampling factor must be an integer >= 1, got {factor}")
    f = int(factor)
    if f == 1:
        return occupied.copy()
    h, w = occupied.shape
    hc, wc = -(-h // f), -(-w // f)
    padded = np.zeros((hc * f, wc * f), dtype=bool)
    padded[:h, :w] = occupied
    return np.asarray(padded.reshape(hc, f, wc, f).any(axis=(1, 3)))


# Keys tried, in order, when an .npz file is read without naming one.
NPZ_KEYS: tuple[str, ...] = ("classes", "target", "input")


def _split_npz_key(path: str | Path) -> tuple[Path, str | None]:
    """``file.npz:input`` -> (file.npz, "input"); anything else -> (path, None)."""
    text = str(path)
    head, sep, tail = text.rpartition(":")
    if sep and head.lower().endswith(".npz") and tail and "/" not in tail:
        return Path(head), tail
    return Path(text), None


def load_class_grid(path: str | Path, key: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read a BEV class grid -> (train ids (H, W) uint8, inpaint mask (H, W) bool).

    * ``.png``: a colour BEV in the method's convention (``perception.render.read_bev_png``);
      white cells are the inpaint mask.
    * ``.npz``: the array ``key`` if given (also as ``file.npz:KEY``), else the first present of
      ``classes`` (a completed or single map), ``target`` (a training pair's ground truth),
      ``input`` (its observed input). So a bare training pair reads as its ground truth; say
      ``pair.npz:input`` for the sensor's view. The mask is ``mask`` when present, else empty.
    * ``.npy``: the array itself; the mask is empty (a bare grid carries no hull).
    """
    path, embedded = _split_npz_key(path)
    key = key or embedded
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    suffix = path.suffix.lower()
    mask: np.ndarray | None
    if suffix == ".png":
        classes, mask = read_bev_png(path)
    elif suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            names = list(data.files)
            if key is None:
                key = next((k for k in NPZ_KEYS if k in names), None)
                if key is None:
                    raise ValueError(
                        f"{path}: none of the keys {', '.join(NPZ_KEYS)} present (has: "
                        f"{', '.join(names) or 'nothing'}); name one as {path}:KEY"
                    )
            elif key not in names:
                raise ValueError(f"{path}: no array '{key}' (has: {', '.join(names)})")
            classes = np.asarray(data[key])
            mask = np.asarray(data["mask"], dtype=bool) if "mask" in names else None
    elif suffix == ".npy":
        classes = np.load(path, allow_pickle=False)
        mask = None
    else:
        raise ValueError(f"{path}: unsupported map file type '{suffix}' (use .png, .npz or .npy)")
    classes = np.asarray(classes)
    if classes.ndim != 2:
        raise ValueError(f"{path}: class grid must be 2-D, got shape {classes.shape}")
    if classes.dtype.kind not in "iu" or (
        classes.size and (int(classes.min()) < 0 or int(classes.max()) >= NUM_TRAIN)
    ):
        raise ValueError(f"{path}: not a train-id grid (integers 0..{NUM_TRAIN - 1})")
    if mask is None:
        mask = np.zeros(classes.shape, dtype=bool)
    elif mask.shape != classes.shape:
        raise ValueError(f"{path}: mask shape {mask.shape} != class grid shape {classes.shape}")
    return classes.astype(np.uint8), mask
