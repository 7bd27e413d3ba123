"""Semi-global block matching (Hirschmueller 2008) through OpenCV: the weight-free disparity.

``sgbm_disparity`` runs ``cv2.StereoSGBM`` twice, left->right and (on mirrored images)
right->left, and keeps a pixel only where the two agree (left-right consistency): occluded
pixels, the left border no right pixel sees, and mismatches become NaN. OpenCV's fixed-point
output (1/16 px) gives the sub-pixel part.

Default settings, for KITTI-like 1242x375 rectified colour pairs (f ~ 720 px, B ~ 0.53 m,
f * B ~ 383 px m), tuned by a grid search on synthetic pairs (below):
- ``num_disparities=128``: depths down to f * B / 128 ~ 3.0 m; nearer surfaces are too close
  for the map anyway. Cost grows linearly with it.
- ``block_size=3`` with the smoothness penalties P1 = 8 * 3 * 3^2, P2 = 32 * 3 * 3^2 (the
  OpenCV-documented scaling for 3-channel input): the smallest window keeps thin poles and
  object edges (less foreground fattening); the SGM penalties, not the window, carry the
  weakly textured asphalt.
- ``uniqueness_ratio=5`` (best cost must win by 5 %): the left-right check below already
  removes most ambiguous matches, so a looser ratio keeps more correct pixels.
- ``speckle_window_size=100`` px and ``speckle_range=2`` (x16 inside OpenCV, i.e. 2 px) to
  remove small isolated blobs, ``pre_filter_cap=63`` (OpenCV's maximum, helps on
  textureless regions).
- ``mode="sgbm_3way"``: OpenCV's faster, parallel 4-path variant (it keeps SGBM's quality
  close to the 5-path mode on driving scenes, at a fraction of the time).
- ``lr_max_diff=1.0`` px for the consistency check; ``disp12_max_diff=-1`` disables OpenCV's
  own approximate check (the explicit one replaces it).
- ``pad_left=True``: OpenCV gives no disparity in the first ``num_disparities`` columns (10 %
  of a KITTI image at 128); padding both images with black columns on the left restores them
  for the disparities that stay inside the image (d <= x), at ~10 % more time.

The grid search (``python -m perception.stereo.tune --data data/synth --sequences 00-02
--frames-per-sequence 2``, 6 pairs of training sequences 00-02, LR check on, docs/RESULTS.md
``## Stereo``): num_disparities {96, 128} x block_size {3, 5, 7, 9} x (P1, P2 scale) {(4, 32),
(8, 32), (8, 96)} x uniqueness_ratio {5, 10, 15} = 72 settings, ranked by D1-all dense
(outliers |d - d*| > 3 px and > 5 % plus missing pixels, over all ground-truth pixels). The
winner (128, 3, (8, 32), 5) scores D1-all dense 8.16 % (EPE 0.42 px, D1-all 1.23 % on 93.0 %
density) against 8.67 % (0.45 px, 1.44 %, 92.7 %) for the previous defaults (128, 5, (8, 32),
10, rank 11). Best per value: block 3 / 5 / 7 / 9 -> 8.16 / 8.56 / 8.93 / 9.35 %; P2 scale 96
-> 9.79 % (over-smooths object edges); 96 disparities -> 8.52 % (misses near objects). The
differences are small: the synthetic texture is rich, real images may favour block 5.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

__all__ = ["SgbmConfig", "sgbm_disparity", "sgbm_pair", "sgbm_raw", "left_right_check"]

_MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}


@dataclass(frozen=True)
class SgbmConfig:
    """StereoSGBM settings (pixels unless stated); see the module docstring for the choices."""

    min_disparity: int = 0
    num_disparities: int = 128
    block_size: int = 3
    p1_scale: int = 8
    p2_scale: int = 32
    uniqueness_ratio: int = 5
    speckle_window_size: int = 100
    speckle_range: int = 2
    pre_filter_cap: int = 63
    disp12_max_diff: int = -1
    mode: Literal["sgbm", "hh", "sgbm_3way", "hh4"] = "sgbm_3way"
    lr_check: bool = True
    lr_max_diff: float = 1.0
    pad_left: bool = True

    def __post_init__(self) -> None:
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise ValueError(
                f"num_disparities must be a positive multiple of 16, got {self.num_disparities}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"block_size must be odd and >= 1, got {self.block_size}")
        if self.mode not in _MODES:
            raise ValueError(f"mode must be one of {', '.join(_MODES)}, got {self.mode!r}")
        if self.p2_scale <= self.p1_scale:
            raise ValueError("p2_scale must exceed p1_scale (OpenCV requires P2 > P1)")
        if self.lr_max_diff < 0:
            raise ValueError(f"lr_max_diff must be >= 0, got {self.lr_max_diff}")

    def create(self, channels: int = 3) -> cv2.StereoSGBM:
        """The configured ``cv2.StereoSGBM`` matcher for images with ``channels`` channels."""
        area = channels * self.block_size**2
        return cv2.StereoSGBM.create(
            minDisparity=self.min_disparity,
            numDisparities=self.num_disparities,
            blockSize=self.block_size,
            P1=self.p1_scale * area,
            P2=self.p2_scale * area,
            disp12MaxDiff=self.disp12_max_diff,
            uniquenessRatio=self.uniqueness_ratio,
            speckleWindowSize=self.speckle_window_size,
            speckleRange=self.speckle_range,
            preFilterCap=self.pre_filter_cap,
            mode=_MODES[self.mode],
        )


def _check_pair(left: np.ndarray, right: np.ndarray) -> None:
    for name, img in (("left", left), ("right", right)):
        if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3
                                                              and img.shape[2] != 3):
            raise ValueError(f"{name} image must be (H, W, 3) or (H, W) uint8, got "
                             f"{img.dtype} {img.shape}")
    if left.shape != right.shape:
        raise ValueError(f"left and right images differ in size: {left.shape} vs {right.shape}")


def sgbm_raw(left: np.ndarray, right: np.ndarray, config: SgbmConfig) -> np.ndarray:
    """One SGBM pass: left-image disparity (H, W) float32 in pixels, NaN where OpenCV gives
    none. Channel order does not matter (the cost is symmetric over channels)."""
    matcher = config.create(1 if left.ndim == 2 else 3)
    pad = config.min_disparity + config.num_disparities if config.pad_left else 0
    if pad > 0:
        # OpenCV leaves the first minDisparity + numDisparities columns empty; black columns on
        # the left give those pixels their in-image candidates (d <= x) back.
        left, right = (cv2.copyMakeBorder(im, 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0)
                       for im in (left, right))
    fixed = matcher.compute(np.ascontiguousarray(left), np.ascontiguousarray(right))[:, pad:]
    disp = fixed.astype(np.float32) / 16.0  # CV_16S with 4 fractional bits
    disp[fixed < config.min_disparity * 16] = np.nan  # OpenCV writes (minDisparity - 1) * 16
    return disp


def left_right_check(disp_left: np.ndarray, disp_right: np.ndarray,
                     max_diff: float) -> np.ndarray:
    """Bool (H, W): left pixel x with disparity d sees right pixel round(x - d) whose own
    disparity agrees within ``max_diff`` px. NaN on either side fails."""
    h, w = disp_left.shape
    cols = np.arange(w, dtype=np.float32)[None, :]
    finite = np.isfinite(disp_left)
    xr = np.rint(cols - np.where(finite, disp_left, 0.0)).astype(np.int64)
    inside = finite & (xr >= 0) & (xr < w)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    d_r = disp_right[rows, np.clip(xr, 0, w - 1)]
    with np.errstate(invalid="ignore"):
        return inside & np.isfinite(d_r) & (np.abs(disp_left - d_r) <= max_diff)


def sgbm_pair(left_rgb: np.ndarray, right_rgb: np.ndarray,
              config: SgbmConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Both raw SGBM disparities of a rectified uint8 pair, no consistency check: (left-image
    disparity, right-image disparity), each (H, W) float32 px, NaN where OpenCV gives none.
    The right one is indexed by right-image pixels (a point at x_l in the left image sits at
    x_r = x_l - d in the right one)."""
    config = config or SgbmConfig()
    left_rgb, right_rgb = np.asarray(left_rgb), np.asarray(right_rgb)
    _check_pair(left_rgb, right_rgb)
    disp = sgbm_raw(left_rgb, right_rgb, config)
    # Right-image disparity: mirrored, the right image becomes a left image with the same sign
    # of disparity (x_l' = x_r' - d), so the same matcher applies.
    disp_r = sgbm_raw(right_rgb[:, ::-1], left_rgb[:, ::-1], config)[:, ::-1]
    return disp, np.ascontiguousarray(disp_r)


def sgbm_disparity(left_rgb: np.ndarray, right_rgb: np.ndarray,
                   config: SgbmConfig | None = None) -> np.ndarray:
    """Left-image disparity (H, W) float32 in pixels for a rectified uint8 pair; NaN = invalid
    (no match, occluded, left-right inconsistent, or outside the disparity range)."""
    config = config or SgbmConfig()
    left_rgb, right_rgb = np.asarray(left_rgb), np.asarray(right_rgb)
    _check_pair(left_rgb, right_rgb)
    if not config.lr_check:
        return sgbm_raw(left_rgb, right_rgb, config)
    disp, disp_r = sgbm_pair(left_rgb, right_rgb, config)
    disp[~left_right_check(disp, disp_r, config.lr_max_diff)] = np.nan
    return disp
