"""The stereo map's imagined region: the camera's whole view (default) or the observed cells'
hull, in the pipeline, the response notes and the service settings."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from perception.bev import camera_view_cells, hull_mask
from perception.grid import DEFAULT_GRID
from perception.io import nominal_kitti_calib
from perception.pipeline import stereo_extent, stereo_to_bev
from planning.pipeline import Models, StereoInput, Timer, build_bev, input_notes

H, W = 375, 1242


def _wall(depth_m: float = 18.0) -> tuple[StereoInput, np.ndarray]:
    """A fronto-parallel wall labelled building across the lower image half."""
    calib = nominal_kitti_calib()
    disp = np.full((H, W), np.nan, np.float32)
    disp[H // 2:] = calib.focal * calib.baseline / depth_m
    img = np.zeros((H, W, 3), np.uint8)
    labels = np.full((H, W), 13, np.uint8)
    return StereoInput(img, img, labels, calib), disp


def test_view_mask_imagines_the_camera_view_beyond_the_hull() -> None:
    inp, disp = _wall()
    base = dict(inpainter=None, segmenter=None, stereo=lambda _l, _r: disp, stereo_error=None,
                geometry="off")
    assert Models().stereo_mask == "view"
    cls_v, view = build_bev(inp, Models(**base), DEFAULT_GRID, Timer())
    cls_h, hull = build_bev(inp, Models(**base, stereo_mask="hull"), DEFAULT_GRID, Timer())
    assert np.array_equal(cls_v, cls_h) and (cls_v > 0).sum() > 50  # same observations
    assert np.array_equal(hull, hull_mask(cls_h))
    cam = camera_view_cells(inp.calib, (W, H), DEFAULT_GRID)
    # Every unobserved view cell is imagined; nothing outside the hull of (observed + view).
    assert not (cam & (cls_v == 0) & ~view).any()
    assert not (hull & ~view).any() and view.sum() > 5 * hull.sum()
    assert not (view & (cls_v > 0)).any()
    # Behind the wall (30 m ahead) is imagined with the view, outside the hull without it.
    r, c = DEFAULT_GRID.xy_to_cell(np.array([30.0]), np.array([0.0]))
    assert view[r[0], c[0]] and not hull[r[0], c[0]]


def test_stereo_extent_and_stereo_to_bev() -> None:
    inp, disp = _wall()
    assert stereo_extent("hull", inp.calib, (W, H)) is None
    assert np.array_equal(stereo_extent("view", inp.calib, (W, H)),
                          camera_view_cells(inp.calib, (W, H)))
    with pytest.raises(ValueError, match="'hull' or 'view'"):
        stereo_extent("all", inp.calib, (W, H))  # type: ignore[arg-type]
    labels = np.full((H, W), 13, np.uint8)
    a = stereo_to_bev(inp.left, inp.right, inp.calib, disparity=disp, labels=labels)
    b = stereo_to_bev(inp.left, inp.right, inp.calib, disparity=disp, labels=labels,
                      mask="view")
    assert np.array_equal(a.classes, b.classes) and b.mask.sum() > 5 * a.mask.sum()


def test_mostly_imagined_note_counts_the_observed_hull_only() -> None:
    """A stereo view mask is large by design: the note keeps the meaning it has for a scan."""
    classes = np.zeros((256, 256), np.uint8)
    classes[100:140, 10:60] = 9  # a dense observed patch: its own hull is itself
    mask = np.zeros_like(classes, bool)
    mask[20:240, 0:250] = True
    mask[classes > 0] = False
    share, notes = input_notes(classes, mask)
    assert share == pytest.approx(2000 / (220 * 250)) and any("mostly imagined" in n for n in notes)
    share2, notes2 = input_notes(classes, mask, hull_mask(classes))
    assert share2 == share and notes2 == []


def test_serve_flag_and_environment_set_the_stereo_mask(monkeypatch: pytest.MonkeyPatch) -> None:
    from service.cli_commands import settings_from_args
    from service.settings import ServiceSettings

    assert settings_from_args(argparse.Namespace()).stereo_mask == "view"
    assert settings_from_args(argparse.Namespace(stereo_mask="hull")).stereo_mask == "hull"
    monkeypatch.setenv("IMAGINE_STEREO_MASK", "hull")
    assert ServiceSettings().stereo_mask == "hull"
    monkeypatch.setenv("IMAGINE_STEREO_MASK", "everything")
    with pytest.raises(ValueError, match="stereo_mask"):
        ServiceSettings()


def test_load_models_takes_the_stereo_mask(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    from service.models import load_models
    from service.settings import ServiceSettings

    monkeypatch.setenv("IMAGINE_WEIGHTS_DIR", str(tmp_path))  # no weights: nothing heavy loads
    for mode in ("hull", "view"):
        m = load_models(ServiceSettings(segmenter=False, stereo_mask=mode, warmup=False))
        assert m.stereo_mask == mode and m.inpainter is None
