"""Between the map resolution (0.2 m) and the network's working resolution (0.4 m by default).

Pooling by ``factor`` k turns each k x k block of fine cells into one coarse cell:

* classes, rule ``"majority"``: the majority train id among the block's *observed* cells
  (ties go to the lowest id); 0 where the block has no observed cell. One observed lidar cell
  is enough to make the coarse cell observed: single scans are sparse and every observation is
  worth keeping. Rule ``"obstacle"``: the same, but a block with any obstacle cell takes the
  majority among its obstacle cells, so a fence one fine cell thick stays a closed line at the
  coarse resolution (the majority rule erases it wherever it covers one cell in four; a
  planner then sees a gap that is not there).
* inpaint mask, rule ``"any"`` (default): an unobserved coarse cell is in the mask when any of
  its fine cells is; rule ``"majority"``: when at least half of them are. With ``"any"`` every
  fine mask cell lies under an observed or a masked coarse cell, so upsampling the completed
  coarse map gives every fine mask cell a prediction.

Upsampling is nearest-neighbour (each coarse cell repeated k x k).
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np

from perception.labels import NUM_TRAIN, OBSTACLE_TRAIN

__all__ = [
    "majority_pool", "class_pool", "pool_map", "block_any", "upsample", "pad_to_multiple",
    "POOL_RULES",
]

MaskRule = Literal["any", "majority"]
PoolRule = Literal["majority", "obstacle"]
POOL_RULES: tuple[str, ...] = get_args(PoolRule)


def _check_factor(shape: tuple[int, ...], factor: int) -> None:
    if factor < 1 or len(shape) != 2 or shape[0] % factor or shape[1] % factor:
        raise ValueError(f"a grid of shape {shape} cannot be pooled by factor {factor}")


def majority_pool(classes: np.ndarray, factor: int) -> np.ndarray:
    """Train ids (H, W) uint8 -> (H/k, W/k) uint8: majority of the nonzero ids per block."""
    return class_pool(classes, factor, "majority")


def class_pool(classes: np.ndarray, factor: int, rule: PoolRule = "majority") -> np.ndarray:
    """Train ids (H, W) uint8 -> (H/k, W/k) uint8 by ``rule`` (see the module docstring)."""
    if rule not in POOL_RULES:
        raise ValueError(f"unknown class pooling rule {rule!r} (use one of {POOL_RULES})")
    classes = np.asarray(classes)
    _check_factor(classes.shape, factor)
    if factor == 1:
        return classes.astype(np.uint8, copy=True)
    if classes.size and int(classes.max()) >= NUM_TRAIN:
        raise ValueError(f"class ids must be < {NUM_TRAIN}, got {int(classes.max())}")
    h, w = classes.shape
    hb, wb = h // factor, w // factor
    block = (np.arange(h)[:, None] // factor) * wb + (np.arange(w)[None, :] // factor)
    idx = block.ravel() * NUM_TRAIN + classes.ravel().astype(np.int64)
    counts = np.bincount(idx, minlength=hb * wb * NUM_TRAIN).reshape(hb * wb, NUM_TRAIN)
    counts[:, 0] = 0
    if rule == "obstacle":
        has_obstacle = counts[:, OBSTACLE_TRAIN].sum(1) > 0
        counts[np.ix_(has_obstacle, ~OBSTACLE_TRAIN)] = 0
    out = counts.argmax(1).astype(np.uint8)  # argmax takes the first maximum: lowest id
    out[counts.max(1) == 0] = 0
    return out.reshape(hb, wb)


def block_any(flags: np.ndarray, factor: int) -> np.ndarray:
    """Bool (H, W) -> (H/k, W/k): True where any cell of the block is True."""
    flags = np.asarray(flags, dtype=bool)
    _check_factor(flags.shape, factor)
    h, w = flags.shape
    return np.asarray(flags.reshape(h // factor, factor, w // factor, factor).any(axis=(1, 3)))


def _block_share(flags: np.ndarray, factor: int) -> np.ndarray:
    h, w = flags.shape
    return flags.reshape(h // factor, factor, w // factor, factor).mean(axis=(1, 3))


def pool_map(
    classes: np.ndarray,
    mask: np.ndarray,
    factor: int,
    rule: MaskRule = "any",
    class_rule: PoolRule = "majority",
) -> tuple[np.ndarray, np.ndarray]:
    """(classes (H, W) uint8, inpaint mask (H, W) bool) -> the same at 1/k resolution.

    Observed fine cells win over the mask (see the module docstring for the rules).
    """
    classes = np.asarray(classes)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != classes.shape:
        raise ValueError(f"mask shape {mask.shape} != classes shape {classes.shape}")
    coarse = class_pool(classes, factor, class_rule)
    holes = mask & (classes == 0)
    if rule == "any":
        cmask = block_any(holes, factor)
    elif rule == "majority":
        cmask = _block_share(holes, factor) >= 0.5
    else:
        raise ValueError(f"unknown mask pooling rule {rule!r} (use 'any' or 'majority')")
    return coarse, cmask & (coarse == 0)


def upsample(arr: np.ndarray, factor: int) -> np.ndarray:
    """Nearest upsampling of the last two axes: (..., h, w) -> (..., h*k, w*k)."""
    arr = np.asarray(arr)
    if factor == 1:
        return arr.copy()
    return np.repeat(np.repeat(arr, factor, axis=-2), factor, axis=-1)


def pad_to_multiple(
    classes: np.ndarray, mask: np.ndarray, multiple: int
) -> tuple[np.ndarray, np.ndarray]:
    """Pad (bottom/right) to multiples of ``multiple`` with unknown cells outside the hull."""
    h, w = classes.shape
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph == 0 and pw == 0:
        return classes, mask
    return (
        np.pad(classes, ((0, ph), (0, pw))),
        np.pad(np.asarray(mask, dtype=bool), ((0, ph), (0, pw))),
    )
