"""The nearest-observed prior: optional extra input channels of the inpainting network.

A CNN propagates labels only as far as its receptive field and what it has learned; the
nearest-observed-label fill is a strong baseline on large, contiguous classes (parking,
terrain, building facades) that a short-trained network under-uses. With
``InpaintConfig.prior`` the network also reads, on every hole cell, the one-hot of the nearest
observed cell's class and the distance to it, so it learns where to copy that label and where
to imagine something else (a residual over the baseline rather than a replacement of it).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import ndimage

from perception.labels import NUM_TRAIN

__all__ = ["nearest_label", "write_prior", "prior_channels", "PRIOR_CHANNELS",
           "PRIOR_DISTANCE_CELLS"]

PRIOR_CHANNELS = NUM_TRAIN
"""19 one-hot channels (train ids 1..19 of the nearest observed cell) + 1 distance channel."""

PRIOR_DISTANCE_CELLS = 32.0
"""The distance channel is min(distance / this, 1), distance in cells of the working grid."""


def nearest_label(classes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Train ids (H, W) -> (class of the nearest observed cell (H, W) uint8, Euclidean distance
    to it in cells (H, W) float32). With no observed cell: all 0 and distance inf."""
    classes = np.asarray(classes)
    known = classes > 0
    if not known.any():
        return np.zeros(classes.shape, np.uint8), np.full(classes.shape, np.inf, np.float32)
    dist, (ri, ci) = ndimage.distance_transform_edt(~known, return_indices=True)
    return classes[ri, ci].astype(np.uint8), dist.astype(np.float32)


def write_prior(classes: np.ndarray, hole: np.ndarray, out: np.ndarray) -> None:
    """The prior of one map into ``out`` (20, H, W) float, zero on entry: train ids (H, W) and
    hole (H, W) bool -> channels 0..18 the one-hot of the nearest observed class, channel 19
    ``min(distance / PRIOR_DISTANCE_CELLS, 1)``, both on hole cells only."""
    near, dist = nearest_label(classes)
    rows, cols = np.nonzero(hole & (near > 0))
    out[near[rows, cols].astype(np.intp) - 1, rows, cols] = 1.0
    out[-1][hole] = np.minimum(dist[hole] / PRIOR_DISTANCE_CELLS, 1.0)


def prior_channels(classes: torch.Tensor, hole: torch.Tensor) -> torch.Tensor:
    """classes (B, H, W) int train ids, hole (B, H, W) bool -> (B, 20, H, W) float.

    Channels 0..18: one-hot of the nearest observed class (train id k + 1 in channel k) on hole
    cells; channel 19: ``min(distance / PRIOR_DISTANCE_CELLS, 1)`` on hole cells. Zero elsewhere.
    """
    c = classes.detach().to("cpu", torch.int64).numpy()
    h = hole.detach().to("cpu", torch.bool).numpy()
    out = np.zeros((c.shape[0], PRIOR_CHANNELS) + c.shape[1:], np.float32)
    for i in range(c.shape[0]):
        write_prior(c[i], h[i], out[i])
    return torch.from_numpy(out).to(classes.device)
