"""Disparity error scores against a ground-truth disparity map (KITTI stereo definitions).

Ground truth ``gt`` (H, W) float px, 0 (or NaN) where there is none (sky). A prediction is
NaN where the matcher gives none. Over the ground-truth pixels with a prediction:

* EPE: mean |d - d*| in pixels;
* D1-all: share of outliers, |d - d*| > 3 px **and** > 5 % of d* (KITTI 2015; "all" = occluded
  and non-occluded pixels alike);
* density: share of the ground-truth pixels that have a prediction;
* D1-all (dense): outliers plus missing predictions over all ground-truth pixels, i.e. a
  missing pixel counts as an outlier (KITTI fills holes before scoring; counting them as wrong
  is the strict version, and what the SGBM search minimises).

``DisparityCounts`` holds sums, so frames add up before the ratios are taken.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DisparityCounts", "disparity_counts", "D1_ABS_PX", "D1_REL"]

D1_ABS_PX = 3.0
D1_REL = 0.05


@dataclass(frozen=True)
class DisparityCounts:
    """Sums over pixels: ``n_gt`` with ground truth, ``n_valid`` of those with a prediction,
    ``abs_err`` the summed |d - d*| over the latter, ``outliers`` the D1 outliers among them."""

    n_gt: int = 0
    n_valid: int = 0
    abs_err: float = 0.0
    outliers: int = 0

    def __add__(self, other: DisparityCounts) -> DisparityCounts:
        return DisparityCounts(self.n_gt + other.n_gt, self.n_valid + other.n_valid,
                               self.abs_err + other.abs_err, self.outliers + other.outliers)

    @property
    def epe(self) -> float:
        return self.abs_err / self.n_valid if self.n_valid else float("nan")

    @property
    def d1_all(self) -> float:
        return self.outliers / self.n_valid if self.n_valid else float("nan")

    @property
    def density(self) -> float:
        return self.n_valid / self.n_gt if self.n_gt else float("nan")

    @property
    def d1_all_dense(self) -> float:
        return (self.outliers + self.n_gt - self.n_valid) / self.n_gt if self.n_gt else float(
            "nan")

    def to_dict(self) -> dict[str, float]:
        return {"epe_px": self.epe, "d1_all": self.d1_all, "density": self.density,
                "d1_all_dense": self.d1_all_dense, "n_gt": self.n_gt, "n_valid": self.n_valid}


def disparity_counts(pred: np.ndarray, gt: np.ndarray, region: np.ndarray | None = None
                     ) -> DisparityCounts:
    """Counts of one prediction (H, W) px (NaN = none) against ``gt`` (H, W) px (0 / NaN = no
    ground truth), over ``region`` (H, W) bool when given (e.g. d* >= f B / 35 m)."""
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 2:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} must be the same "
                         "(H, W)")
    with np.errstate(invalid="ignore"):
        has_gt = np.isfinite(gt) & (gt > 0)
    if region is not None:
        region = np.asarray(region, dtype=bool)
        if region.shape != gt.shape:
            raise ValueError(f"region {region.shape} must match the disparity {gt.shape}")
        has_gt &= region
    valid = has_gt & np.isfinite(pred)
    err = np.abs(pred[valid] - gt[valid])
    bad = (err > D1_ABS_PX) & (err > D1_REL * gt[valid])
    return DisparityCounts(int(has_gt.sum()), int(valid.sum()), float(err.sum()), int(bad.sum()))
