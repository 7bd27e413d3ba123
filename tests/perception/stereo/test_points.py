"""disparity_to_points on planes at known positions, with the seq-00 calibration."""

from __future__ import annotations

import numpy as np
import pytest

from perception.io import Calib
from perception.stereo.points import disparity_to_depth, disparity_to_points

FX, CX, CY = 718.856, 607.1928, 185.2157
K = np.array([[FX, 0, CX], [0, FX, CY], [0, 0, 1.0]])
TR = np.array([
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
])


def _calib() -> Calib:
    """SemanticKITTI sequence 00 (P2/P3 with their small y/z offsets)."""
    p = lambda t: np.hstack([K, np.asarray(t, float)[:, None]])  # noqa: E731
    return Calib(P0=p([0, 0, 0]), P1=p([-386.1448, 0, 0]),
                 P2=p([45.38225, -0.1130887, 3.779761e-3]),
                 P3=p([-337.2877, 2.369057, 4.915215e-3]), Tr=TR)


H, W = 120, 400


def test_fronto_parallel_plane_reprojects_to_its_pixels():
    calib = _calib()
    fb = calib.focal * calib.baseline
    z = 20.0
    disp = np.full((H, W), fb / z, np.float32)
    xyz, idx = disparity_to_points(disp, calib)
    assert xyz.shape == (H * W, 3) and xyz.dtype == np.float32 and idx.dtype == np.int64
    np.testing.assert_array_equal(idx, np.arange(H * W))
    uv, depth = calib.project(xyz.astype(np.float64), cam=2)
    np.testing.assert_allclose(depth, z, atol=1e-3)
    np.testing.assert_allclose(uv[:, 0], idx % W, atol=1e-3)
    np.testing.assert_allclose(uv[:, 1], idx // W, atol=1e-3)
    # In cam2's frame the plane is z = 20; cam0 sits ~6 cm right of cam2 and ~0.3 m behind
    # the lidar, so in the velodyne frame x ~ 20.29 (camera looks along +x).
    cam0 = calib.velo_to_cam0(xyz.astype(np.float64))
    np.testing.assert_allclose(cam0[:, 2], z - calib.P2[2, 3], atol=1e-3)
    assert abs(np.median(xyz[:, 0]) - (z + 0.29)) < 0.05


def test_ground_plane_height():
    """A road 1.65 m below cam2: per-row disparity d = f B (v - cy) / (f h)."""
    calib = _calib()
    fb = calib.focal * calib.baseline
    hgt = 1.65
    v = np.arange(H, dtype=np.float64)[:, None] + 200  # rows below the horizon
    rows = np.broadcast_to((v - CY) * fb / (FX * hgt), (H, W)).astype(np.float32)
    disp = np.zeros((300 + H, W), np.float32)
    disp[200:200 + H] = rows
    xyz, idx = disparity_to_points(disp, calib, max_depth=1e6, min_depth=0.0)
    cam0 = calib.velo_to_cam0(xyz.astype(np.float64))
    # Rows 200.. only (rows above have d=0 -> dropped). cam2 = cam0 + t with t = K^-1 P2[:,3].
    assert idx.min() == 200 * W and idx.max() == (200 + H) * W - 1
    t = np.linalg.solve(K, calib.P2[:, 3])
    np.testing.assert_allclose(cam0[:, 1], hgt - t[1], atol=1e-4)
    np.testing.assert_allclose(cam0[:, 2], FX * hgt / (np.repeat(v[:, 0], W) - CY) - t[2],
                               rtol=1e-5)


def test_depth_limits_nan_and_valid_mask():
    calib = _calib()
    fb = calib.focal * calib.baseline
    depth = np.linspace(0.5, 60.0, H * W).reshape(H, W)
    disp = (fb / depth).astype(np.float32)
    disp[0, :10] = np.nan
    disp[1, :10] = 0.0
    disp[2, :10] = -3.0
    valid = np.ones((H, W), bool)
    valid[5] = False
    xyz, idx = disparity_to_points(disp, calib, max_depth=35.0, min_depth=1.0, valid=valid)
    z = disparity_to_depth(disp, calib).reshape(-1)[idx]
    assert np.all((z >= 1.0) & (z <= 35.0))
    expected = np.isfinite(depth) & (depth >= 1.0 - 1e-3) & (depth <= 35.0 + 1e-3) & valid
    expected[:3, :10] = False
    assert abs(len(idx) - expected.sum()) <= 2  # float32 rounding at the two limits
    assert not np.isin(np.arange(5 * W, 6 * W), idx).any()
    assert not np.isin(np.arange(10), idx).any()
    # Labels gather through the flat index.
    labels = np.arange(H * W).reshape(H, W) % 7
    np.testing.assert_array_equal(labels.reshape(-1)[idx], idx % 7)
    assert len(xyz) == len(idx)


def test_depth_and_errors():
    calib = _calib()
    d = np.array([[calib.focal * calib.baseline / 10.0, 0.0, np.nan]], np.float32)
    z = disparity_to_depth(d, calib)
    assert z[0, 0] == pytest.approx(10.0, rel=1e-5) and np.isnan(z[0, 1:]).all()
    with pytest.raises(ValueError, match="valid"):
        disparity_to_points(np.ones((4, 4)), calib, valid=np.ones((4, 5), bool))
    with pytest.raises(ValueError, match="min_depth"):
        disparity_to_points(np.ones((4, 4)), calib, max_depth=1.0, min_depth=2.0)
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        disparity_to_points(np.ones(4), calib)
    swapped = Calib(P0=calib.P0, P1=calib.P1, P2=calib.P3, P3=calib.P2, Tr=calib.Tr)
    with pytest.raises(ValueError, match="baseline"):
        disparity_to_points(np.ones((4, 4)), swapped)
