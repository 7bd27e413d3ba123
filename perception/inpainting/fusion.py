"""Fine-resolution fusion: the network's class probabilities with the nearest observation.

The network works on the 0.4 m grid; the caller's map (0.2 m) holds observations that pooling
blurs: a lidar return's 4-neighbours at 0.2 m are almost always its class, which the 0.4 m
prediction cannot say. ``fuse_nearest`` blends, on every hole cell, the upsampled network
probabilities with the one-hot of the nearest observed cell's class, weighted by
``weight * exp(-distance / scale_cells)`` (distance in cells of the caller's map), so the
observation wins next to itself and the network a few cells away. ``tune_fusion`` picks the
two numbers on validation pairs; ``imagine tune-fusion`` stores them in the weights' meta,
where ``Inpainter`` reads them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from perception.inpainting.data import TargetSource, load_pair
from perception.inpainting.metrics import confusion, mean_iou, obstacle_scores
from perception.inpainting.prior import nearest_label
from perception.labels import OBSTACLE_TRAIN

if TYPE_CHECKING:
    from perception.inpainting.infer import Inpainter

__all__ = ["NearestFusion", "fuse_nearest", "fused_decision", "tune_fusion"]


@dataclass(frozen=True)
class NearestFusion:
    """Blend weight ``weight`` in [0, 1] at distance 0, decaying with ``scale_cells`` (> 0)."""

    weight: float
    scale_cells: float

    def __post_init__(self) -> None:
        if not 0.0 <= self.weight <= 1.0:
            raise ValueError(f"fusion weight must be in [0, 1], got {self.weight}")
        if self.scale_cells <= 0:
            raise ValueError(f"fusion scale_cells must be > 0, got {self.scale_cells}")

    def to_dict(self) -> dict[str, float]:
        return {"weight": float(self.weight), "scale_cells": float(self.scale_cells)}

    @classmethod
    def from_meta(cls, meta: dict[str, Any]) -> NearestFusion | None:
        """The fusion stored in an export's meta (``meta["fusion"]``), or None."""
        d = meta.get("fusion")
        if not isinstance(d, dict):
            return None
        return cls(float(d["weight"]), float(d["scale_cells"]))


def fuse_nearest(
    probs: np.ndarray, classes: np.ndarray, hole: np.ndarray, fusion: NearestFusion
) -> np.ndarray:
    """Blend class probabilities with the nearest observation on hole cells.

    Args:
        probs: (19, H, W) float class probabilities (channel k = train id k + 1).
        classes: (H, W) train ids, 0 = unobserved. hole: (H, W) bool cells to fill.

    Returns: (19, H, W) float32; cells outside ``hole`` are returned unchanged.
    """
    out = np.array(probs, dtype=np.float32, copy=True)
    near, dist = nearest_label(classes)
    sel = hole & (near > 0)
    if not sel.any():
        return out
    rows, cols = np.nonzero(sel)
    w = (fusion.weight * np.exp(-dist[rows, cols] / fusion.scale_cells)).astype(np.float32)
    out[:, rows, cols] *= 1.0 - w
    out[near[rows, cols].astype(np.intp) - 1, rows, cols] += w
    return out


def fused_decision(
    probs_c: np.ndarray,
    factor: int,
    classes: np.ndarray,
    hole: np.ndarray,
    fusion: NearestFusion,
    obstacle_channels: np.ndarray,
    nearest: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The argmax and obstacle probability of ``fuse_nearest`` without building the fused
    (19, H, W) array: the fused argmax is either the nearest class n or the network's argmax a,
    and n wins when ``(1 - w) p_n + w >= (1 - w) p_a``.

    Args:
        probs_c: (19, h, w) probabilities at the working grid (cell = ``factor`` x ``factor``
            caller cells). classes: (H, W) caller's train ids, H <= h * factor (same for W).
        hole: (H, W) bool. obstacle_channels: indices (into the 19) of the obstacle classes.
        nearest: ``nearest_label(classes)`` when the caller already has it.

    Returns: (classes (H, W) uint8 train ids on hole cells, 0 elsewhere; obstacle probability
    (H, W) float32 on hole cells, 0 elsewhere).
    """
    h, w = classes.shape
    arg_c = probs_c.argmax(0)
    pmax_c = probs_c.max(0)
    obst_c = probs_c[obstacle_channels].sum(0)
    is_obst = np.zeros(probs_c.shape[0], bool)
    is_obst[obstacle_channels] = True
    out = np.zeros((h, w), np.uint8)
    obst = np.zeros((h, w), np.float32)
    rows, cols = np.nonzero(hole)
    rc, cc = rows // factor, cols // factor
    out[rows, cols] = arg_c[rc, cc] + 1
    obst[rows, cols] = obst_c[rc, cc]
    near, dist = nearest_label(classes) if nearest is None else nearest
    keep = near[rows, cols] > 0
    rows, cols, rc, cc = rows[keep], cols[keep], rc[keep], cc[keep]
    if rows.size == 0:
        return out, obst
    n = near[rows, cols].astype(np.intp) - 1
    wt = fusion.weight * np.exp(-dist[rows, cols] / fusion.scale_cells)
    p_n = probs_c[n, rc, cc]
    p_a = pmax_c[rc, cc]
    take = (1.0 - wt) * p_n + wt >= (1.0 - wt) * p_a
    out[rows[take], cols[take]] = (n[take] + 1).astype(np.uint8)
    obst[rows, cols] = ((1.0 - wt) * obst_c[rc, cc] + wt * is_obst[n]).astype(np.float32)
    return out, obst


def tune_fusion(
    files: Sequence[Path],
    inpainter: Inpainter,
    weights: Sequence[float] = (0.3, 0.5, 0.7, 0.8, 0.9, 1.0),
    scales: Sequence[float] = (1.0, 1.5, 2.0, 3.0, 4.0, 8.0),
    target: TargetSource = "voxel",
    progress: bool = True,
) -> tuple[NearestFusion | None, list[dict[str, float]]]:
    """Grid-search the fusion on validation pairs by mIoU inside the mask.

    The network runs once per pair (without fusion); every (weight, scale) is scored on the
    same probabilities with ``fused_decision``, the decision ``Inpainter`` makes. Returns (the best fusion, or None when weight 0 wins; one row per
    setting: weight, scale_cells, miou_mask, obstacle_acc, obstacle_iou).
    """
    if not files:
        raise ValueError("no validation pairs to tune the fusion on")
    grid = [(float(w), float(s)) for w in weights for s in scales if w > 0] + [(0.0, 1.0)]
    conf = {g: np.zeros((20, 20), np.int64) for g in grid}
    obstacle = np.flatnonzero(OBSTACLE_TRAIN[1:])
    saved = inpainter.fusion
    inpainter.fusion = None
    try:
        for path in tqdm(files, desc="tune-fusion", disable=not progress):
            inp, mask, tgt = load_pair(path, target)
            hole = mask & (inp == 0)
            res = inpainter(inp, mask, return_probs=True)
            assert res.probs is not None
            probs = np.nan_to_num(res.probs)
            nearest = nearest_label(inp)
            for w, s in grid:
                pred = res.classes
                if w > 0:
                    filled, _ = fused_decision(
                        probs, 1, inp, hole, NearestFusion(w, s), obstacle, nearest
                    )
                    pred = np.where(hole, filled, res.classes)
                conf[(w, s)] += confusion(pred, tgt, hole)
    finally:
        inpainter.fusion = saved
    rows = []
    for (w, s), cf in conf.items():
        o = obstacle_scores(cf)
        rows.append({
            "weight": w, "scale_cells": s, "miou_mask": mean_iou(cf),
            "obstacle_acc": o["accuracy"], "obstacle_iou": o["obstacle_iou"],
        })  # fmt: skip
    best = max(rows, key=lambda r: r["miou_mask"])
    fusion = None if best["weight"] == 0 else NearestFusion(best["weight"], best["scale_cells"])
    return fusion, rows
