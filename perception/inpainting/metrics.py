"""Confusion matrices and the scores computed from them (IoU, obstacle-vs-free)."""

from __future__ import annotations

import numpy as np

from perception.labels import NUM_TRAIN, OBSTACLE_TRAIN

__all__ = ["confusion", "class_iou", "mean_iou", "obstacle_scores"]


def confusion(pred: np.ndarray, gt: np.ndarray, region: np.ndarray | None = None) -> np.ndarray:
    """(20, 20) int64 counts, rows = ground truth, columns = prediction (0 = left unknown),
    over the ``region`` cells (all cells when None) whose ground truth is > 0."""
    pred = np.asarray(pred).astype(np.int64)
    gt = np.asarray(gt).astype(np.int64)
    sel = gt > 0
    if region is not None:
        sel &= np.asarray(region, dtype=bool)
    idx = gt[sel] * NUM_TRAIN + pred[sel]
    return np.bincount(idx, minlength=NUM_TRAIN * NUM_TRAIN).reshape(NUM_TRAIN, NUM_TRAIN)


def class_iou(conf: np.ndarray) -> np.ndarray:
    """IoU per train id 1..19 -> (19,) float64; NaN for a class absent from the ground truth.

    A cell left unknown (prediction 0) counts as a miss of its true class.
    """
    conf = np.asarray(conf, dtype=np.float64)
    tp = np.diag(conf)[1:]
    gt = conf.sum(1)[1:]
    pred = conf.sum(0)[1:]
    union = gt + pred - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = tp / union
    iou[gt == 0] = np.nan
    return iou


def mean_iou(conf: np.ndarray) -> float:
    """Mean IoU over the classes present in the ground truth (NaN if none)."""
    iou = class_iou(conf)
    return float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan")


def obstacle_scores(conf: np.ndarray) -> dict[str, float]:
    """Obstacle-vs-free scores from a class confusion matrix.

    accuracy: share of cells whose predicted class falls on the right side of the split (a cell
    left unknown is wrong); obstacle_iou / free_iou: IoU of each side; mean of the two.
    """
    conf = np.asarray(conf, dtype=np.float64)
    obst = OBSTACLE_TRAIN
    free = ~OBSTACLE_TRAIN
    free[0] = False
    total = conf.sum()
    if total == 0:
        nan = float("nan")
        return {"accuracy": nan, "obstacle_iou": nan, "free_iou": nan, "mean_iou": nan}
    tp_o = conf[np.ix_(obst, obst)].sum()
    tp_f = conf[np.ix_(free, free)].sum()
    gt_o, gt_f = conf[obst].sum(), conf[free].sum()
    pr_o, pr_f = conf[:, obst].sum(), conf[:, free].sum()

    def _iou(tp: float, g: float, p: float) -> float:
        u = g + p - tp
        return float(tp / u) if u > 0 else float("nan")

    o_iou, f_iou = _iou(tp_o, gt_o, pr_o), _iou(tp_f, gt_f, pr_f)
    return {
        "accuracy": float((tp_o + tp_f) / total),
        "obstacle_iou": o_iou,
        "free_iou": f_iou,
        "mean_iou": float(np.nanmean([o_iou, f_iou])),
    }
