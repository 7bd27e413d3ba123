"""Stereo confidence: left-right check on a known occluder, depth-error and range rule, edges,
label probability, and the pipeline leaving unreliable cells unknown."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from perception.grid import DEFAULT_GRID
from perception.io import nominal_kitti_calib
from perception.stereo.confidence import (
    DEFAULT_CONFIDENCE,
    STRICT_CONFIDENCE,
    STRICT_LABEL_PROB,
    StereoConfidence,
    confidence_mode,
    confident_disparity,
    depth_error,
    disparity_edges,
    label_probability,
    lr_difference,
    reliable_mask,
    segment_with_probability,
)
from perception.stereo.sgbm import SgbmConfig, sgbm_disparity, sgbm_pair
from planning.pipeline import Models, StereoInput, Timer, build_bev
from tests.perception.stereo.test_sgbm import _pair

FB = 384.0  # f * B, px m (KITTI colour pair)
SMALL = SgbmConfig(num_disparities=32)


def test_lr_check_rejects_the_occluded_band() -> None:
    left, right, true, occluded = _pair(d_bg=6.0, d_fg=18.0)
    raw, raw_r = sgbm_pair(left, right, SMALL)
    diff = lr_difference(raw, raw_r)
    consistent = diff <= 1.0
    open_bg = (true == 6.0) & ~occluded
    open_bg[:, :40] = False  # the left border no right pixel sees
    assert consistent[occluded].mean() < 0.2  # the band the box hides in the right view
    assert consistent[open_bg].mean() > 0.9
    # Where both match, the difference is the sub-pixel disagreement, not the disparity.
    assert np.median(diff[open_bg & consistent]) < 0.25
    # With the shared pair, the result equals sgbm_disparity's own check, then the mask.
    cd = confident_disparity(left, right, SMALL, FB, StereoConfidence(max_depth_error=1e9,
                                                                      edge_jump=0))
    np.testing.assert_array_equal(np.isnan(cd.raw), np.isnan(sgbm_disparity(left, right, SMALL)))
    assert not cd.reliable[occluded].mean() > 0.2


def test_lr_difference_is_inf_without_a_counterpart() -> None:
    dl = np.array([[0.0, 1.0, 5.0, np.nan]], np.float32)
    dr = np.array([[0.5, 1.0, np.nan, 2.0]], np.float32)
    diff = lr_difference(dl, dr)
    # x=0 -> right x=0 (0.5), x=1 -> right x=0 (0.5), x=2 -> right x=-3 (outside), NaN left.
    np.testing.assert_allclose(diff, [[0.5, 0.5, np.inf, np.inf]])
    with pytest.raises(ValueError, match="disp_right has shape"):
        lr_difference(dl, dr[:, :2])


def test_depth_error_and_range_remove_far_pixels() -> None:
    # z = FB / d: 38.4 m, 29.5 m, 27.4 m, 19.2 m, 0 disparity.
    d = np.array([[10.0, 13.0, 14.0, 20.0, 0.0]], np.float32)
    err = depth_error(d, FB, 0.5)
    np.testing.assert_allclose(err[0, :4], FB * 0.5 / d[0, :4] ** 2, rtol=1e-6)
    assert err[0, 4] == np.inf
    cfg = StereoConfidence(edge_jump=0)
    ok, _ = reliable_mask(d, FB, cfg)
    assert ok.tolist() == [[False, False, True, True, False]]  # 1.92 m, 1.14 m > 1 m limit
    # A 1 px left-right disagreement doubles sigma_d: the 27.4 m pixel goes too.
    lr = np.array([[0.0, 0.0, 1.0, 1.0, 0.0]], np.float32)
    ok, _ = reliable_mask(d, FB, cfg, lr_diff=lr)
    assert ok.tolist() == [[False, False, False, True, False]]
    # The hard range limit applies on its own.
    ok, _ = reliable_mask(d, FB, replace(cfg, max_depth_error=np.inf, max_depth=25.0))
    assert ok.tolist() == [[False, False, False, True, False]]


def test_edges_mark_jumps_not_the_road_ramp() -> None:
    h, w = 40, 60
    ramp = np.tile((np.arange(h, dtype=np.float32) * 0.3 + 10)[:, None], (1, w))
    assert not disparity_edges(ramp, 1.0, 2).any()  # 0.3 px per row: a road, not an edge
    step = ramp.copy()
    step[:, 30:] += 8.0
    edge = disparity_edges(step, 1.0, 2)
    assert edge[:, 27:33].all() and not edge[:, :26].any() and not edge[:, 35:].any()
    hole = ramp.copy()
    hole[10:20, 10:20] = np.nan  # an occlusion hole: its rim counts as an edge
    assert disparity_edges(hole, 1.0, 0)[15, 9] and not disparity_edges(hole, 1.0, 0)[15, 5]
    assert not disparity_edges(step, 0.0, 2).any()


def test_label_probability_and_threshold() -> None:
    logits = torch.zeros(3, 1, 2)
    logits[0, 0, 0] = 10.0  # confident pixel
    prob = label_probability(logits)
    np.testing.assert_allclose(prob, [[np.exp(10) / (np.exp(10) + 2), 1 / 3]], rtol=1e-5)
    d = np.full((1, 2), 30.0, np.float32)
    cfg = StereoConfidence(min_label_prob=0.5, edge_jump=0)
    ok, _ = reliable_mask(d, FB, cfg, label_prob=prob)
    assert ok.tolist() == [[True, False]]
    with pytest.raises(ValueError, match="needs the label probabilities"):
        reliable_mask(d, FB, cfg)


def test_segment_with_probability_matches_the_segmenter() -> None:
    class Fake:
        label_space = "semantic_kitti"

        def logits(self, rgb: np.ndarray) -> torch.Tensor:
            g = torch.as_tensor(rgb[..., 0], dtype=torch.float32)
            return torch.stack([g * 0, g / 10, 25.5 - g / 10])

    rgb = np.zeros((2, 3, 3), np.uint8)
    rgb[0, :, 0] = 250
    ids, prob = segment_with_probability(Fake(), rgb)
    assert ids.tolist() == [[1, 1, 1], [2, 2, 2]] and ids.dtype == np.uint8
    assert prob.shape == (2, 3) and (prob > 0.99).all()
    with pytest.raises(ValueError, match="segmenter with logits"):
        segment_with_probability(lambda x: x, rgb)


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="sigma_disparity"):
        StereoConfidence(sigma_disparity=0)
    with pytest.raises(ValueError, match="min_label_prob"):
        StereoConfidence(min_label_prob=1.5)
    with pytest.raises(ValueError, match="edge_radius"):
        StereoConfidence(edge_radius=-1)


def _wall_input() -> tuple[StereoInput, np.ndarray]:
    """Two fronto-parallel walls labelled building: the left image half at 18 m, the right
    half at 31 m (inside the points' 35 m, but its expected depth error is ~1.25 m)."""
    calib = nominal_kitti_calib()
    h, w = 375, 1242
    fb = calib.focal * calib.baseline
    disp = np.full((h, w), fb / 18.0, np.float32)
    disp[:, w // 2:] = fb / 31.0
    img = np.zeros((h, w, 3), np.uint8)
    labels = np.full((h, w), 13, np.uint8)
    return StereoInput(img, img, labels, calib), disp


def _cells_at(classes: np.ndarray, x0: float, x1: float) -> int:
    g = DEFAULT_GRID
    cols = slice(int(x0 / g.resolution), int(x1 / g.resolution))
    return int((classes[:, cols] > 0).sum())


def test_pipeline_leaves_unreliable_cells_unknown() -> None:
    inp, disp = _wall_input()
    base = dict(inpainter=None, segmenter=None, stereo=lambda _l, _r: disp, stereo_error=None,
                geometry="off")
    # The default (strict) with client labels: they carry no probability, so the checks of "on".
    on, _ = build_bev(inp, Models(**base), DEFAULT_GRID, Timer())
    off, _ = build_bev(inp, Models(**base, stereo_confidence=None), DEFAULT_GRID, Timer())
    assert Models().stereo_confidence == STRICT_CONFIDENCE == confidence_mode("strict")
    assert STRICT_CONFIDENCE.min_label_prob == STRICT_LABEL_PROB
    assert confidence_mode("on") == DEFAULT_CONFIDENCE and confidence_mode("off") is None
    with pytest.raises(ValueError, match="on, off or strict"):
        confidence_mode("maybe")
    plain, _ = build_bev(inp, Models(**base, stereo_confidence=DEFAULT_CONFIDENCE),
                         DEFAULT_GRID, Timer())
    assert np.array_equal(on, plain)
    assert _cells_at(off, 30, 32) > 20 and _cells_at(on, 30, 32) == 0  # the far wall: unknown
    assert _cells_at(on, 17, 19) == _cells_at(off, 17, 19) > 20  # the near wall stays


def test_serve_flag_sets_the_stereo_confidence() -> None:
    import argparse

    from service.cli_commands import settings_from_args

    assert settings_from_args(argparse.Namespace()).stereo_confidence == "strict"
    for value in ("off", "on"):
        ns = argparse.Namespace(stereo_confidence=value)
        assert settings_from_args(ns).stereo_confidence == value
