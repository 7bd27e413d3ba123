"""Disparity scores (EPE, D1-all, density) on hand-made disparity maps."""

from __future__ import annotations

import numpy as np
import pytest

from perception.stereo.metrics import DisparityCounts, disparity_counts

NAN = np.nan
GT = np.array([
    [0, 0, 0, 0, 0],  # sky: no ground truth
    [10, 10, 10, 10, 10],
    [10, 10, 10, 10, 10],
    [100, 100, 100, 100, 100],
], np.float32)
PRED = np.array([
    [5, 7, NAN, 1, 2],  # ignored (no ground truth)
    [10.5, 9, 14, NAN, 10],  # errors 0.5, 1, 4 (> 3 px and > 5 %: outlier), missing, 0
    [10, 10, 10, 10, 10],
    [104, 96, 106, 100, NAN],  # 4 px is < 5 % of 100: no outlier; 6 px is; missing
], np.float32)


def test_epe_d1_density_by_hand():
    c = disparity_counts(PRED, GT)
    assert (c.n_gt, c.n_valid, c.outliers) == (15, 13, 2)
    assert c.epe == pytest.approx((0.5 + 1 + 4 + 4 + 4 + 6) / 13)
    assert c.d1_all == pytest.approx(2 / 13)
    assert c.density == pytest.approx(13 / 15)
    assert c.d1_all_dense == pytest.approx((2 + 2) / 15)  # outliers + missing


def test_region_nan_ground_truth_and_sums():
    gt = GT.copy()
    gt[1, 0] = np.nan  # NaN ground truth counts as none
    c = disparity_counts(PRED, gt)
    assert c.n_gt == 14 and c.n_valid == 12
    far = np.zeros(GT.shape, bool)
    far[3] = True
    r = disparity_counts(PRED, GT, far)
    assert (r.n_gt, r.n_valid, r.outliers, r.abs_err) == (5, 4, 1, 14.0)
    total = disparity_counts(PRED, GT) + r
    assert (total.n_gt, total.n_valid, total.outliers) == (20, 17, 3)
    empty = DisparityCounts()
    assert np.isnan(empty.epe) and np.isnan(empty.d1_all) and np.isnan(empty.density)
    perfect = disparity_counts(GT, GT)
    assert perfect.epe == 0 and perfect.d1_all == 0 and perfect.density == 1
    with pytest.raises(ValueError, match="same"):
        disparity_counts(PRED[:2], GT)
