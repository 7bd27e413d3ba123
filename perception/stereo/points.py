"""Disparity of the left colour camera (image_2) -> 3-D points in the velodyne frame.

Depth along cam2's optical axis is z = f * B / d with f = P2[0,0] and the colour baseline
B = (P2[0,3] - P3[0,3]) / f. A pixel (u, v) with depth z is back-projected by inverting P2
exactly: P2 maps a rectified-cam0 point X to (u z, v z, z) = K X + p (K = P2[:, :3],
p = P2[:, 3], whose x term is cam2's ~6 cm offset from cam0), so X = K^-1 (z (u, v, 1) - p);
``Tr^-1`` then takes X to the velodyne frame. Pixel centres are at integer (u, v) = (col, row),
the convention of ``Calib.project``.

Why a maximum depth (default 35 m): the depth error of a disparity error dd is
dz = z^2 dd / (f B). With f B ~ 383 px m (KITTI colour pair) and dd ~ 0.5 px, dz is ~0.3 m at
15 m, ~0.8 m at 25 m, ~1.6 m at 35 m (8 BEV cells of 0.2 m) and ~3.4 m at 51.2 m (the end of
the BEV map): beyond ~35 m stereo points smear along the viewing rays and pollute the map more
than they inform it. The minimum depth (default 1 m) drops matches on the ego car's bonnet and
the degenerate huge-disparity tail.
"""

from __future__ import annotations

import numpy as np

from perception.io.calib import Calib

__all__ = ["disparity_to_points", "disparity_to_depth", "DEFAULT_MAX_DEPTH", "DEFAULT_MIN_DEPTH"]

DEFAULT_MAX_DEPTH = 35.0
DEFAULT_MIN_DEPTH = 1.0


def _focal_baseline(calib: Calib) -> tuple[float, float]:
    f = float(calib.P2[0, 0])
    baseline = float((calib.P2[0, 3] - calib.P3[0, 3]) / f)
    if not f > 0 or not baseline > 0:
        raise ValueError(f"calib: need f > 0 and a positive P2-P3 baseline, got f={f:.4g}, "
                         f"B={baseline:.4g} m (are P2 and P3 swapped?)")
    return f, baseline


def disparity_to_depth(disparity: np.ndarray, calib: Calib) -> np.ndarray:
    """(H, W) disparity in pixels -> (H, W) float32 depth in metres along cam2's axis;
    NaN where the disparity is NaN or <= 0."""
    d = np.asarray(disparity, dtype=np.float64)
    f, baseline = _focal_baseline(calib)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(d > 0, f * baseline / d, np.nan)
    return z.astype(np.float32)


def disparity_to_points(
    disparity: np.ndarray,
    calib: Calib,
    max_depth: float = DEFAULT_MAX_DEPTH,
    min_depth: float = DEFAULT_MIN_DEPTH,
    valid: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Left-image disparity (H, W) in pixels -> (xyz_velo (N, 3) float32 metres,
    pixel_index (N,) int64, flat row-major indices into H*W).

    Kept: finite disparity > 0, min_depth <= depth <= max_depth (metres along cam2's optical
    axis), and ``valid`` (H, W) bool where given (e.g. ``labels != 0`` to drop unlabelled/sky
    pixels). Gather per-pixel labels with ``labels.reshape(-1)[pixel_index]``.
    """
    d = np.asarray(disparity)
    if d.ndim != 2:
        raise ValueError(f"disparity must be (H, W), got shape {d.shape}")
    if not (0 <= min_depth < max_depth):
        raise ValueError(f"need 0 <= min_depth < max_depth, got {min_depth}, {max_depth}")
    depth = disparity_to_depth(d, calib)
    with np.errstate(invalid="ignore"):
        keep = np.isfinite(depth) & (depth >= min_depth) & (depth <= max_depth)
    if valid is not None:
        valid = np.asarray(valid)
        if valid.shape != d.shape or valid.dtype != np.bool_:
            raise ValueError(f"valid must be a bool array of shape {d.shape}, got "
                             f"{valid.dtype} {valid.shape}")
        keep &= valid
    idx = np.flatnonzero(keep).astype(np.int64)
    w = d.shape[1]
    z = depth.reshape(-1)[idx].astype(np.float64)
    uvz = np.stack([(idx % w) * z, (idx // w) * z, z], axis=1)  # (u z, v z, z)
    k = calib.P2[:, :3]
    cam0 = np.linalg.solve(k, (uvz - calib.P2[:, 3]).T).T
    return calib.cam0_to_velo(cam0).astype(np.float32), idx
