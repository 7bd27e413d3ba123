from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.labels import OBSTACLE_TRAIN, TRAIN_NAMES
from planning.astar import astar, path_cost
from planning.belief import (
    CellSource,
    CostKind,
    Footprint,
    TrustConfig,
    cell_sources,
    disk,
    inflate,
    observed_obstacles,
    trust_costs,
)
from planning.grid import UnknownPolicy, obstacle_grid
from planning.simulate import Outcome, SimConfig, simulate

ROAD = TRAIN_NAMES.index("road")
VEG = TRAIN_NAMES.index("vegetation")
CAR = TRAIN_NAMES.index("car")


def test_cell_sources_tell_observed_from_imagined() -> None:
    before = np.array([[ROAD, CAR, 0, 0, 0]], np.uint8)
    after = np.array([[ROAD, CAR, VEG, ROAD, 0]], np.uint8)
    src = cell_sources(before, after)
    assert src.tolist() == [[CellSource.OBSERVED_FREE, CellSource.OBSERVED_OBSTACLE,
                             CellSource.IMAGINED_OBSTACLE, CellSource.IMAGINED_FREE,
                             CellSource.UNKNOWN]]
    # No completion: nothing is imagined.
    assert not np.isin(cell_sources(before, before), [3, 4]).any()
    with pytest.raises(ValueError, match="differ"):
        cell_sources(before, after[:, :4])


def test_imagined_cells_cost_never_block() -> None:
    src = np.array([[1, 2, 3, 4, 0]], np.uint8)
    p = np.array([[0.0, 1.0, 0.2, 1.0, np.nan]], np.float32)
    lethal, cost = trust_costs(src, p, TrustConfig(lam=10.0))
    assert lethal.tolist() == [[False, True, False, False, False]]
    assert cost[0].tolist() == pytest.approx([1.0, 1.0, 3.0, 11.0, 1.0])
    # A calibrated threshold makes likely imagined obstacles walls, on request only.
    lethal, _ = trust_costs(src, p, TrustConfig(lam=10.0, lethal_p=0.9))
    assert lethal.tolist() == [[False, True, False, True, False]]
    logodds = TrustConfig(lam=1.0, kind=CostKind.LOGODDS)
    assert float(logodds.cost_of(np.array(0.5))) == pytest.approx(1 + np.log(2))
    assert np.isfinite(logodds.cost_of(np.array(1.0)))
    with pytest.raises(ValueError, match="lambda"):
        TrustConfig(lam=-1.0)
    with pytest.raises(ValueError, match="lethal_p"):
        TrustConfig(lethal_p=0.0)


def test_a_wrong_wall_of_imagined_vegetation_does_not_cut_the_goal_off() -> None:
    # Observed road on the left, a band the model filled with vegetation across the whole
    # map (a wrong guess), observed road beyond it: the argmax map has no path, ours does.
    h, w = 20, 30
    before = np.full((h, w), ROAD, np.uint8)
    before[:, 10:14] = 0
    after = before.copy()
    after[:, 10:14] = VEG
    prob = np.where(before == 0, 0.95, OBSTACLE_TRAIN[before]).astype(np.float32)
    start, goal = (10, 2), (10, 27)
    assert astar(obstacle_grid(after), start, goal) is None  # the method's walls
    lethal, cost = trust_costs(cell_sources(before, after), prob, TrustConfig(lam=8.0))
    path = astar(lethal, start, goal, cell_cost=cost)
    assert path is not None and path[-1] == goal
    # ...and if a free gap exists in the belief, the costs steer through it.
    after2 = after.copy()
    after2[2:5, 10:14] = ROAD
    prob2 = prob.copy()
    prob2[2:5, 10:14] = 0.05
    lethal, cost = trust_costs(cell_sources(before, after2), prob2, TrustConfig(lam=8.0))
    path = astar(lethal, start, goal, cell_cost=cost)
    assert path is not None
    assert all(not (10 <= c < 14) or 2 <= r < 5 for r, c in path)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    shape=st.tuples(st.integers(4, 24), st.integers(4, 24)),
    obstacle_share=st.floats(0.0, 0.5),
    hole_share=st.floats(0.0, 0.8),
    lam=st.floats(0.0, 200.0),
    kind=st.sampled_from(list(CostKind)),
)
def test_default_planner_finds_a_path_whenever_the_optimistic_map_has_one(
    seed: int, shape: tuple[int, int], obstacle_share: float, hole_share: float, lam: float,
    kind: CostKind,
) -> None:
    rng = np.random.default_rng(seed)
    # A random observed map: obstacles and free classes, some cells unobserved.
    before = np.where(rng.random(shape) < obstacle_share, VEG, ROAD).astype(np.uint8)
    before[rng.random(shape) < hole_share] = 0
    # A random completion of the unobserved cells with random probabilities.
    after = before.copy()
    holes = before == 0
    after[holes] = np.where(rng.random(int(holes.sum())) < 0.5, CAR, ROAD)
    after[holes & (rng.random(shape) < 0.2)] = 0  # some stay unknown (outside the hull)
    prob = np.where(holes, rng.random(shape), OBSTACLE_TRAIN[before]).astype(np.float32)
    prob[after == 0] = np.nan
    free_cells = np.argwhere(~observed_obstacles(before))
    if len(free_cells) < 2:
        return
    start, goal = (tuple(int(v) for v in free_cells[i])
                   for i in rng.choice(len(free_cells), 2, replace=False))
    optimistic = astar(obstacle_grid(before, UnknownPolicy.FREE), start, goal)
    lethal, cost = trust_costs(cell_sources(before, after), prob, TrustConfig(lam, kind))
    ours = astar(lethal, start, goal, cell_cost=cost)
    assert (ours is None) == (optimistic is None)
    if ours is not None:
        assert ours[0] == start and ours[-1] == goal
        assert not lethal[tuple(np.array(ours).T)].any()
        # Optimal under its costs: never dearer than the optimistic path priced the same way.
        assert path_cost(ours, cost) <= path_cost(optimistic, cost) * (1 + 1e-9) + 1e-9


def test_simulator_on_the_trust_belief_reaches_what_the_baseline_reaches() -> None:
    # The truth has a gap in a hedge; the model imagined the hedge closed.
    h, w = 30, 40
    gt = np.zeros((h, w), bool)
    gt[:, 20] = True
    gt[12:15, 20] = False
    before = np.full((h, w), ROAD, np.uint8)
    before[:, 15:] = 0  # the sensor saw only the left part
    after = before.copy()
    after[:, 15:] = ROAD
    after[:, 20] = VEG  # closed: the gap was guessed wrong
    prob = np.where(before == 0, np.where(after == VEG, 0.9, 0.1), 0.0).astype(np.float32)
    start, goal = (25, 2), (25, 37)
    cfg = SimConfig(sensor_range=10)
    walls = simulate(obstacle_grid(after), gt, start, goal, cfg)
    assert walls.outcome is Outcome.NO_PATH
    lethal, cost = trust_costs(cell_sources(before, after), prob, TrustConfig(lam=8.0))
    ours = simulate(lethal, gt, start, goal, cfg, cell_cost=cost)
    base = simulate(obstacle_grid(before), gt, start, goal, cfg)
    assert ours.outcome is Outcome.REACHED and base.outcome is Outcome.REACHED


def test_footprint_inflation_follows_nav2_semantics() -> None:
    lethal = np.zeros((21, 21), bool)
    lethal[10, 10] = True
    cost = np.ones(lethal.shape)
    fp = Footprint(robot_radius_m=0.4, inflation_radius_m=1.0, cost_scaling=3.0, weight=4.0)
    new_lethal, new_cost = inflate(lethal, cost, fp, resolution=0.2)
    # Within the inscribed radius (2 cells) lethal; beyond it a decaying cost out to 5 cells.
    assert new_lethal[10, 8] and new_lethal[10, 12] and new_lethal[12, 10]
    assert not new_lethal[10, 7]
    assert new_cost[10, 7] == pytest.approx(1 + 4.0 * np.exp(-3.0 * 0.2))
    assert new_cost[10, 6] < new_cost[10, 7]
    assert new_cost[10, 4] == 1.0  # 6 cells: outside the inflation radius
    assert (new_cost >= 1).all() and np.isfinite(new_cost).all()
    # A point robot changes nothing; imagined costs spread over the robot's disk.
    same = inflate(lethal, cost, Footprint(), 0.2)
    assert (same[0] == lethal).all() and (same[1] == cost).all()
    c2 = np.ones((9, 9))
    c2[4, 4] = 7.0
    _, spread = inflate(np.zeros((9, 9), bool), c2, Footprint(robot_radius_m=0.2), 0.2)
    assert spread[4, 5] == 7.0 and spread[5, 5] == 1.0  # the diagonal is sqrt(2) > 1 cell away
    assert disk(1.0).sum() == 5
