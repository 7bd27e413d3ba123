"""Simple fills of the inpaint mask, the yardsticks for the learned fill.

Each is a pure function ``(classes (H, W) uint8, mask (H, W) bool) -> classes (H, W) uint8``:
observed cells (class > 0) are returned unchanged, mask cells that are unobserved are filled,
every other cell stays 0 (unknown outside the hull).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy import ndimage

from perception.labels import NUM_TRAIN

__all__ = [
    "nearest_fill",
    "majority_fill",
    "free_fill",
    "FREE_FILL_CLASS",
    "BASELINES",
]

FREE_FILL_CLASS = 9
"""Train id the unknown-as-free baseline writes into the mask: road (a free class)."""


def _prepare(classes: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    classes = np.asarray(classes)
    mask = np.asarray(mask, dtype=bool)
    if classes.ndim != 2 or mask.shape != classes.shape:
        raise ValueError(f"need (H, W) classes and mask, got {classes.shape} and {mask.shape}")
    classes = classes.astype(np.uint8)
    return classes, mask & (classes == 0)


def nearest_fill(classes: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Each mask cell takes the class of the nearest observed cell (Euclidean, in cells).

    With no observed cell at all the mask stays 0.
    """
    classes, hole = _prepare(classes, mask)
    known = classes > 0
    out = classes.copy()
    if not known.any() or not hole.any():
        return out
    _, (ri, ci) = ndimage.distance_transform_edt(~known, return_indices=True)
    out[hole] = classes[ri[hole], ci[hole]]
    return out


def majority_fill(classes: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Every mask cell takes the map's most frequent observed class (ties: lowest id)."""
    classes, hole = _prepare(classes, mask)
    out = classes.copy()
    counts = np.bincount(classes.ravel(), minlength=NUM_TRAIN)
    counts[0] = 0
    if counts.max() > 0:
        out[hole] = np.uint8(counts.argmax())
    return out


def free_fill(classes: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Unknown-as-free (the optimistic planning baseline): every mask cell becomes road."""
    classes, hole = _prepare(classes, mask)
    out = classes.copy()
    out[hole] = FREE_FILL_CLASS
    return out


BASELINES: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "nearest": nearest_fill,
    "majority": majority_fill,
    "free": free_fill,
}
"""Name -> fill, in the order the evaluation reports them."""
