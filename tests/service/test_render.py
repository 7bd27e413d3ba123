"""The PNG panel: a fixed legend that tells every colour apart, and a scale bar."""

from __future__ import annotations

import numpy as np

from perception.grid import DEFAULT_GRID as G
from perception.labels import INPAINT_RGB, NUM_TRAIN, TRAIN_RGB, UNKNOWN_RGB
from planning.belief import CellSource
from planning.pipeline import BevInput, Models, PlanQuery, Timer, UnknownMode, plan
from service import render
from service.render import SCALE_BAR_M, legend_entries, render_panel
from tests.service.test_trust import BUILDING, WallInpainter, corridor

TITLE_H, GAP = 26, 8


def _outcomes():  # noqa: ANN202 - two plans of different scenes, same unknown-as-free legend
    models = Models(inpainter=WallInpainter(), inpainter_error=None)
    walled = plan(corridor(), PlanQuery(goal=(40.0, 0.0)), models, G, Timer())
    inp = corridor()
    classes = inp.classes.copy()
    classes[:20, 10:60] = BUILDING  # a class the first scene does not have
    free = plan(BevInput(classes, inp.mask), PlanQuery(goal=(40.0, 0.0), unknown=UnknownMode.FREE),
                models, G, Timer())  # fmt: skip
    return walled, free


def _colours(img: np.ndarray) -> set[tuple[int, int, int]]:
    return {tuple(int(v) for v in c) for c in np.unique(img.reshape(-1, 3), axis=0)}


def _longest_run(row: np.ndarray) -> int:
    best = cur = 0
    for v in row:
        cur = cur + 1 if v else 0
        best = max(best, cur)
    return best


def test_panel_layout_and_a_legend_that_does_not_depend_on_the_scene() -> None:
    walled, free = _outcomes()
    a, b = render_panel(walled), render_panel(free)
    h, w = G.shape
    assert a.shape[1] == 3 * w * 2 + 2 * GAP and a.dtype == np.uint8
    assert a.shape == b.shape  # same legend height, whatever the classes
    legend_a, legend_b = a[TITLE_H + 2 * h:], b[TITLE_H + 2 * h:]
    assert np.array_equal(legend_a, legend_b)  # same entries, same places
    assert legend_entries(walled) == legend_entries(free)
    # Every class (present or not), both BEV unknowns, and every obstacle-map state.
    colours = _colours(legend_a)
    wanted = {tuple(int(v) for v in TRAIN_RGB[c]) for c in range(1, NUM_TRAIN)}
    wanted |= {INPAINT_RGB, UNKNOWN_RGB, render._FREE, render._OBSTACLE, render._IMAGINED,
               render._INFLATED, render._IMAGINED_LETHAL, render._UNKNOWN, render._PATH,
               render._START, render._GOAL}  # fmt: skip
    assert wanted <= colours
    names = [name for _, name in legend_entries(walled)]
    assert "free" in names and "to inpaint" in names
    # Occupied unknown swaps one entry's colour and text, not the order.
    occ = plan(corridor(), PlanQuery(goal=(10.0, 0.0), unknown=UnknownMode.OCCUPIED),
               Models(), G, Timer())  # fmt: skip
    occ_names = [name for _, name in legend_entries(occ)]
    assert len(occ_names) == len(names)
    assert occ_names[names.index("unknown, planned as free")] == "unknown, planned as occupied"


def test_colours_that_mean_different_things_differ() -> None:
    assert render._FREE != INPAINT_RGB  # observed free vs the BEV's "to inpaint"
    start = np.array(render._START, float)
    # The start marker is not mistaken for any class (vegetation and terrain are green).
    assert min(np.linalg.norm(start - TRAIN_RGB[c]) for c in range(1, NUM_TRAIN)) > 60
    walled, _ = _outcomes()
    obstacle_map = render.obstacle_image(walled)
    observed_free = walled.source == CellSource.OBSERVED_FREE
    assert observed_free.any() and (obstacle_map[observed_free] == render._FREE).all()


def test_scale_bar_on_the_obstacle_panel() -> None:
    walled, _ = _outcomes()
    h, w = G.shape
    for scale in (1, 2):
        panel = render_panel(walled, scale=scale)
        x0 = 2 * (w * scale + GAP)
        obst = panel[TITLE_H:TITLE_H + h * scale, x0:x0 + w * scale]
        black = (obst == render._SCALE_BAR).all(axis=2)
        runs = [_longest_run(row) for row in black[-30:]]
        assert max(runs) == round(SCALE_BAR_M / G.resolution * scale)
        # Only the obstacle panel carries it.
        first = panel[TITLE_H:TITLE_H + h * scale, :w * scale]
        assert max(_longest_run(r) for r in (first == 0).all(axis=2)[-30:]) < 20
