"""The service plans on beliefs: imagined cells cost, observed obstacles block; one cell
convention in responses and errors."""

from __future__ import annotations

import base64
from dataclasses import dataclass

import numpy as np
import pytest

from perception.errors import InputError
from perception.grid import DEFAULT_GRID as G
from perception.labels import OBSTACLE_TRAIN, TRAIN_NAMES
from planning.belief import CellSource, Footprint, TrustConfig
from planning.pipeline import DEFAULT_TRUST, BevInput, Models, PlanQuery, Timer, UnknownMode, plan
from service.render import obstacle_image, render_panel
from service.schemas import build_response

ROAD = TRAIN_NAMES.index("road")
VEG = TRAIN_NAMES.index("vegetation")
BUILDING = TRAIN_NAMES.index("building")


@dataclass
class _Result:
    classes: np.ndarray
    obstacle_prob: np.ndarray


class WallInpainter:
    """Fills every mask cell with vegetation, p = 0.9: a confident, wrong wall."""

    name = "wall"
    version = "test"

    def __init__(self, calibrated: bool = False) -> None:
        self.calibration = object() if calibrated else None

    def __call__(self, classes: np.ndarray, mask: np.ndarray) -> _Result:
        out = classes.copy()
        hole = mask & (classes == 0)
        out[hole] = VEG
        p = OBSTACLE_TRAIN[classes].astype(np.float32)
        p[hole] = 0.9
        p[(classes == 0) & ~hole] = np.nan
        return _Result(out, p)


def corridor() -> BevInput:
    """Observed road from x = 0 to 20 m and from 30 to 51.2 m; between them a band the
    sensor did not see (the mask), across the whole map."""
    classes = np.full(G.shape, ROAD, np.uint8)
    _, c0 = G.xy_to_cell(np.array(20.0), np.array(0.0))
    _, c1 = G.xy_to_cell(np.array(30.0), np.array(0.0))
    classes[:, int(c0):int(c1)] = 0
    return BevInput(classes=classes, mask=classes == 0)


def run(query: PlanQuery, calibrated: bool = False):
    models = Models(inpainter=WallInpainter(calibrated), inpainter_error=None)
    return plan(corridor(), query, models, G, Timer())


def test_a_wrong_imagined_wall_does_not_cut_the_goal_off() -> None:
    out = run(PlanQuery(goal=(40.0, 0.0)))
    assert out.path is not None and out.status == "ok"
    # The planner crossed the imagined band, so it says so.
    assert any("crosses" in n for n in out.notes)
    body = build_response(out, frozenset({"cost"}))
    assert body.planner.imagined == "cost" and body.planner.path_imagined_obstacle_cells > 0
    src = np.frombuffer(base64.b64decode(body.source.data), np.uint8).reshape(G.shape)
    assert set(np.unique(src).tolist()) == {CellSource.OBSERVED_FREE,
                                           CellSource.IMAGINED_OBSTACLE}
    occ = np.array(body.occupancy.data).reshape(G.shape)
    # Imagined cells are costs (1..99 = round(99 p)), never 100.
    assert set(np.unique(occ[src == CellSource.IMAGINED_OBSTACLE]).tolist()) == {89}
    assert (occ[src == CellSource.OBSERVED_FREE] == 0).all()
    cost = np.frombuffer(base64.b64decode(body.cost.data), np.float32).reshape(G.shape)
    assert cost[src == CellSource.IMAGINED_OBSTACLE] == pytest.approx(
        float(DEFAULT_TRUST.cost_of(np.array(0.9))), rel=1e-6)
    # The free policy (the baseline) also reaches it; a goal the baseline reaches is kept.
    assert run(PlanQuery(goal=(40.0, 0.0), unknown=UnknownMode.FREE)).path is not None


def test_goal_in_an_imagined_obstacle_is_planned_to_with_a_note() -> None:
    out = run(PlanQuery(goal=(25.0, 3.0)))
    assert out.path is not None and out.path[-1] == out.goal_cell
    note = next(n for n in out.notes if "imagined" in n and "goal" in n)
    assert "vegetation" in note and "p = 0.90" in note
    # Named in the ROS cell convention: row = floor((y - y_min) / res).
    assert f"({int((3.0 + 25.6) / 0.2)}, {int(25.0 / 0.2)})" in note


def test_lethal_confidence_needs_calibration_then_walls_off() -> None:
    q = PlanQuery(goal=(40.0, 0.0), trust=TrustConfig(lethal_p=0.8))
    with pytest.raises(InputError) as err:
        run(q)
    assert err.value.field == "lethal_confidence"
    out = run(q, calibrated=True)
    assert out.path is None and out.status == "no_path"  # the user asked for walls
    assert (obstacle_image(out)[out.occupied & (out.source == CellSource.IMAGINED_OBSTACLE)]
            == (80, 0, 100)).all()


def test_observed_obstacles_still_refuse_and_errors_use_ros_cells() -> None:
    inp = corridor()
    classes = inp.classes.copy()
    r, c = G.xy_to_cell(np.array(10.0), np.array(-2.0))
    classes[int(r), int(c)] = BUILDING
    models = Models(inpainter=WallInpainter(), inpainter_error=None)
    with pytest.raises(InputError) as err:
        plan(BevInput(classes, inp.mask), PlanQuery(goal=(10.0, -2.0)), models, G, Timer())
    assert err.value.field == "goal"
    ros_row = int(np.floor((-2.0 - G.y_min) / G.resolution))
    assert f"cell ({ros_row}, {int(c)})" in err.value.reason and "observed" in err.value.reason


def test_robot_radius_inflates_observed_obstacles() -> None:
    inp = corridor()
    classes = inp.classes.copy()
    # A wall at x = 10 m with a 0.6 m gap (3 cells) at y = 0: a point robot passes, a robot of
    # 0.4 m radius does not (the wall spans the map, so it has no path).
    _, c = G.xy_to_cell(np.array(10.0), np.array(0.0))
    classes[:, int(c)] = BUILDING
    r0, _ = G.xy_to_cell(np.array(0.0), np.array(0.3))
    classes[int(r0):int(r0) + 3, int(c)] = ROAD
    models = Models(inpainter=WallInpainter(), inpainter_error=None)
    point = plan(BevInput(classes, inp.mask), PlanQuery(goal=(15.0, 0.0),
                                                         unknown=UnknownMode.FREE),
                 models, G, Timer())
    assert point.path is not None
    fat = plan(BevInput(classes, inp.mask),
               PlanQuery(goal=(15.0, 0.0), unknown=UnknownMode.FREE,
                         footprint=Footprint(robot_radius_m=0.4)), models, G, Timer())
    assert fat.path is None
    panel = render_panel(fat)
    assert panel.ndim == 3


def test_planning_options_reach_the_planner_over_http(client, lidar_files) -> None:
    data = {"goal": "30,0", "robot_radius": "0.4", "inflation_radius": "1.0",
            "corner_cutting": "false", "imagined_cost": "5", "include": "cost"}
    r = client.post("/plan", files=lidar_files, data=data)
    assert r.status_code == 200, r.text
    planner = r.json()["planner"]
    assert planner["robot_radius_m"] == 0.4 and planner["inflation_radius_m"] == 1.0
    assert planner["corner_cutting"] is False and planner["imagined_cost"].startswith("1 + 5 *")
    base = client.post("/plan", files=lidar_files, data={"goal": "30,0"}).json()["planner"]
    assert planner["lethal_cells"] > base["lethal_cells"]  # the footprint grew the walls
    bad = client.post("/plan", files=lidar_files, data={"goal": "30,0", "robot_radius": "-1"})
    assert bad.status_code == 422 and bad.json()["error"]["field"] == "robot_radius"
