from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planning.astar import astar, path_cost
from planning.simulate import (
    Outcome,
    SimConfig,
    default_step_budget,
    sense,
    sensor_rays,
    simulate,
    visible_mask,
)


@pytest.mark.parametrize("radius", [1.5, 5.0, 7.3, 30.0])
def test_rays_cover_exactly_the_disk(radius: float) -> None:
    dr, dc, length = sensor_rays(radius)
    cells = set()
    for i in range(len(length)):
        ray = list(zip(dr[i, : length[i]].tolist(), dc[i, : length[i]].tolist(), strict=True))
        # Each ray starts next to the sensor and moves one cell at a time, outwards.
        assert max(abs(ray[0][0]), abs(ray[0][1])) == 1
        for (a, b), (c, d) in zip(ray, ray[1:], strict=False):
            assert max(abs(a - c), abs(b - d)) == 1
        cells.update(ray)
    r = int(radius)
    disk = {
        (a, b)
        for a in range(-r, r + 1)
        for b in range(-r, r + 1)
        if a * a + b * b <= radius * radius and (a, b) != (0, 0)
    }
    assert cells == disk


def test_wall_hides_cells_behind_it_but_is_seen() -> None:
    gt = np.zeros((21, 30), bool)
    gt[3:18, 10] = True
    seen = visible_mask(gt, (10, 2), 15)
    assert seen[10, 10]  # the wall cell facing the sensor
    assert seen[10, 2] and seen[10, 9] and seen[12, 5]
    assert not seen[10, 11] and not seen[10, 14]  # behind the wall
    assert seen[1, 10]  # past the wall's end, in the open
    assert not seen[10, 20]  # in the open but beyond the 15-cell range
    rr, cc = np.nonzero(seen)
    assert np.all((rr - 10) ** 2 + (cc - 2) ** 2 <= 15**2)


def test_sense_writes_truth_and_reports_flips() -> None:
    gt = np.zeros((9, 9), bool)
    gt[4, 6] = True
    belief = np.ones((9, 9), bool)  # everything believed occupied
    belief[4, 6] = False  # ... except the real obstacle
    discovered = np.zeros((9, 9), bool)
    flips = sense(gt, belief, (4, 4), 3, discovered)
    assert flips == 1 and discovered[4, 6] and discovered.sum() == 1
    assert belief[4, 6] and not belief[4, 5] and not belief[4, 4]
    assert belief[4, 7]  # hidden behind the obstacle: unchanged
    assert belief[0, 0]  # out of range: unchanged
    # Neighbour-only sensing touches the 3x3 block around the robot and nothing else.
    belief2 = np.ones((9, 9), bool)
    sense(gt, belief2, (1, 1), 30, full=False)
    assert not belief2[:3, :3].any() and belief2[3:, :].all() and belief2[:, 3:].all()


def _corridor() -> tuple[np.ndarray, tuple[int, int], tuple[int, int]]:
    """11 x 40 corridor; a wall across it at col 20 leaves a gap at rows 8-9."""
    gt = np.zeros((11, 40), bool)
    gt[0, :] = gt[10, :] = True
    gt[:8, 20] = True
    return gt, (2, 2), (2, 37)


def test_hidden_wall_forces_replan_and_detour() -> None:
    gt, start, goal = _corridor()
    belief = np.zeros_like(gt)
    belief[0, :] = belief[10, :] = True  # the outer walls are known, the inner one is not
    res = simulate(belief, gt, start, goal, SimConfig(sensor_range=5, sense_every=1))
    assert res.outcome is Outcome.REACHED
    assert res.replans >= 1
    assert res.path[0] == start and res.path[-1] == goal
    assert res.moves == len(res.path) - 1 and res.visited == res.moves + 1
    assert any(c == 20 and r in (8, 9) for r, c in res.path)  # through the gap
    assert all(not gt[c] for c in res.path)
    assert res.moves > res.planned_moves  # the detour is longer than the first plan
    assert res.discovered and all(gt[c] for c in res.discovered)
    # The robot can do no better than the optimum on the true map.
    assert path_cost(res.path) > path_cost(astar(gt, start, goal))


def test_ground_truth_belief_never_replans_and_is_optimal() -> None:
    gt, start, goal = _corridor()
    for every in (1, 2, 3):
        res = simulate(gt, gt, start, goal, SimConfig(sensor_range=5, sense_every=every))
        assert res.outcome is Outcome.REACHED and res.replans == 0
        assert res.moves == len(astar(gt, start, goal)) - 1
        assert res.discovered == ()


def test_enclosed_goal_gives_no_path() -> None:
    gt = np.zeros((30, 30), bool)
    gt[18:25, 18] = gt[18:25, 24] = gt[18, 18:25] = gt[24, 18:25] = True
    goal = (21, 21)
    res = simulate(np.zeros_like(gt), gt, (2, 2), goal, SimConfig(sensor_range=4))
    assert res.outcome is Outcome.NO_PATH
    assert res.replans >= 1  # it drove until it had seen enough of the ring
    assert res.path[-1] != goal and all(not gt[c] for c in res.path)
    # Known from the start: no path without moving.
    res0 = simulate(gt, gt, (2, 2), goal)
    assert res0.outcome is Outcome.NO_PATH and res0.moves == 0 and res0.replans == 0
    assert res0.planned_moves is None


def test_step_budget_ends_a_long_drive() -> None:
    gt, start, goal = _corridor()
    res = simulate(gt, gt, start, goal, SimConfig(step_budget=5))
    assert res.outcome is Outcome.BUDGET and res.moves == 5
    assert default_step_budget((175, 145)) == 20 * (175 + 145)


def test_bad_arguments() -> None:
    gt, start, goal = _corridor()
    with pytest.raises(ValueError, match="ground-truth obstacle"):
        simulate(gt, gt, (0, 0), goal)
    with pytest.raises(ValueError, match="outside"):
        simulate(gt, gt, start, (50, 2))
    belief = gt.copy()
    belief[goal] = True
    with pytest.raises(ValueError, match="belief"):
        simulate(belief, gt, start, goal)
    with pytest.raises(ValueError, match="shape"):
        simulate(gt[:5], gt, start, goal)
    with pytest.raises(ValueError):
        SimConfig(sense_every=0)
    with pytest.raises(ValueError):
        SimConfig(sensor_range=0.5)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    density=st.floats(0.05, 0.4),
    belief_mode=st.sampled_from(["free", "noisy", "gt"]),
    sensor_range=st.sampled_from([2.0, 6.0, 30.0]),
    sense_every=st.integers(1, 3),
    corner_cutting=st.booleans(),
)
def test_robot_never_enters_an_obstacle(
    seed: int,
    density: float,
    belief_mode: str,
    sensor_range: float,
    sense_every: int,
    corner_cutting: bool,
) -> None:
    rng = np.random.default_rng(seed)
    gt = rng.random((24, 20)) < density
    free = np.argwhere(~gt)
    if len(free) < 2:
        return
    i, j = rng.choice(len(free), 2, replace=False)
    start, goal = tuple(free[i]), tuple(free[j])
    if belief_mode == "free":
        belief = np.zeros_like(gt)
    elif belief_mode == "noisy":
        belief = gt ^ (rng.random(gt.shape) < 0.2)
    else:
        belief = gt.copy()
    belief[goal] = False
    before = belief.copy()
    cfg = SimConfig(sensor_range, sense_every, corner_cutting=corner_cutting)
    res = simulate(belief, gt, start, goal, cfg)
    assert np.array_equal(belief, before)  # the caller's grid is not touched
    path = np.asarray(res.path)
    assert tuple(path[0]) == start
    assert not gt[path[:, 0], path[:, 1]].any()
    if len(path) > 1:
        step = np.diff(path, axis=0)
        assert np.all(np.abs(step).max(axis=1) == 1)
        if not corner_cutting:  # no diagonal move past a true obstacle corner either
            k = np.flatnonzero(np.abs(step).sum(axis=1) == 2)
            assert not gt[path[k, 0], path[k + 1, 1]].any()
            assert not gt[path[k + 1, 0], path[k, 1]].any()
    assert res.moves == len(path) - 1 <= cfg.budget_for(gt.shape)
    assert (tuple(path[-1]) == goal) == (res.outcome is Outcome.REACHED)
    if res.discovered:
        d = np.asarray(res.discovered)
        assert gt[d[:, 0], d[:, 1]].all() and not before[d[:, 0], d[:, 1]].any()
    truth = astar(gt, start, goal, corner_cutting=corner_cutting)
    if res.reached:
        assert path_cost(res.path) >= path_cost(truth) - 1e-9
    if belief_mode == "gt":
        assert res.replans == 0
        assert res.outcome is (Outcome.REACHED if truth else Outcome.NO_PATH)
    if truth is None:
        assert res.outcome is not Outcome.REACHED
