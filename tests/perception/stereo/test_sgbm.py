"""SGBM on a synthetic pair with known disparity: accuracy, occlusion marking, sub-pixel."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from perception.stereo.sgbm import SgbmConfig, left_right_check, sgbm_disparity, sgbm_raw


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    coarse = rng.uniform(0, 255, (h // 4, w // 4, 3)).astype(np.float32)
    coarse = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    return np.clip(coarse + rng.uniform(-40, 40, (h, w, 3)), 0, 255).astype(np.float32)


def _pair(h: int = 200, w: int = 288, d_bg: float = 6.3, d_fg: float = 15.6,
          rect: tuple[int, int, int, int] = (60, 160, 130, 220), seed: int = 0):
    """Background plane at d_bg, a fronto-parallel box at d_fg (both fractional). Returns
    left, right (uint8), true left disparity, and the mask of left pixels hidden in the right
    image (the strip left of the box that the box covers in the right view)."""
    rng = np.random.default_rng(seed)
    bg, fg = _texture(rng, h, w), _texture(rng, h, w)
    r0, r1, c0, c1 = rect
    inside = np.zeros((h, w), bool)
    inside[r0:r1, c0:c1] = True
    left = np.where(inside[..., None], fg, bg)
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    # Right pixel x shows the left-image point at x + d (x_r = x_l - d).
    bg_r = cv2.remap(bg, xs + d_bg, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    fg_r = cv2.remap(fg, xs + d_fg, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    in_fg = (ys >= r0) & (ys < r1) & (xs + d_fg >= c0) & (xs + d_fg <= c1 - 1)
    right = np.where(in_fg[..., None], fg_r, bg_r)
    true = np.where(inside, d_fg, d_bg).astype(np.float32)
    occluded = np.zeros((h, w), bool)
    occluded[r0:r1, int(np.ceil(c0 - (d_fg - d_bg))):c0] = True
    return left.astype(np.uint8), right.astype(np.uint8), true, occluded


CFG = SgbmConfig(num_disparities=32)


def test_recovers_known_disparity_and_marks_occlusion():
    left, right, true, occluded = _pair()
    disp = sgbm_disparity(left, right, CFG)
    assert disp.shape == true.shape and disp.dtype == np.float32
    valid = np.isfinite(disp)
    err = np.abs(disp - true)
    assert np.median(err[valid]) < 0.5
    assert np.percentile(err[valid], 99) < 1.5
    # Most of the image is matched, including the box and the background.
    assert valid[~occluded].mean() > 0.85
    assert valid[true == 15.6].mean() > 0.85
    # Occluded pixels have no true match: nearly all rejected.
    assert (~valid[occluded]).mean() > 0.8
    # Columns the right camera never sees (x < d_bg) are invalid.
    assert (~valid[:, :6]).mean() > 0.9
    # Sub-pixel: the 1/16 px fixed point gives fractional values near 6.3.
    bg_vals = disp[valid & (true == np.float32(6.3))]
    assert abs(np.median(bg_vals) - 6.3) < 0.25
    assert np.mean(np.abs(bg_vals - np.round(bg_vals)) > 0.01) > 0.5


def test_left_right_check_removes_what_raw_sgbm_keeps():
    left, right, _, occluded = _pair(seed=1)
    raw = sgbm_raw(left, right, CFG)
    checked = sgbm_disparity(left, right, CFG)
    assert np.isfinite(raw[occluded]).sum() > np.isfinite(checked[occluded]).sum()
    # The check only removes pixels, it never changes a value.
    both = np.isfinite(checked)
    assert np.array_equal(checked[both], raw[both])
    unchecked = sgbm_disparity(left, right, SgbmConfig(num_disparities=32, lr_check=False))
    np.testing.assert_array_equal(unchecked, raw)


def test_pad_left_recovers_left_border():
    left, right, true, _ = _pair(seed=2)
    padded = sgbm_disparity(left, right, CFG)
    plain = sgbm_disparity(left, right, SgbmConfig(num_disparities=32, pad_left=False))
    band = np.s_[:, 10:32]  # visible in both views but inside OpenCV's empty border
    assert np.isfinite(plain[band]).mean() < 0.05
    assert np.isfinite(padded[band]).mean() > 0.8
    assert np.median(np.abs(padded[band] - true[band])[np.isfinite(padded[band])]) < 0.5


def test_left_right_check_by_hand():
    dl = np.array([[2.0, 2.0, 2.0, np.nan, 1.0]], dtype=np.float32)
    dr = np.array([[2.0, 5.0, 2.0, 2.0, 2.0]], dtype=np.float32)
    ok = left_right_check(dl, dr, max_diff=1.0)
    # x=0: x-d=-2 outside; x=1: -1 outside; x=2 -> dr[0]=2 ok; x=3 NaN; x=4 -> dr[3]=2, |1-2|<=1
    assert ok.tolist() == [[False, False, True, False, True]]
    assert not left_right_check(dl, dr, max_diff=0.5)[0, 4]


def test_bad_input_errors():
    img = np.zeros((40, 64, 3), np.uint8)
    with pytest.raises(ValueError, match="differ in size"):
        sgbm_disparity(img, np.zeros((40, 63, 3), np.uint8), CFG)
    with pytest.raises(ValueError, match="uint8"):
        sgbm_disparity(img.astype(np.float32), img, CFG)
    with pytest.raises(ValueError, match="multiple of 16"):
        SgbmConfig(num_disparities=40)
    with pytest.raises(ValueError, match="odd"):
        SgbmConfig(block_size=4)
