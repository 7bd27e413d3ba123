from __future__ import annotations

import numpy as np
import pytest

from planning.belief import CellSource, TrustConfig, trust_costs
from planning.probabilistic import choose_lambda, lambda_score, pool_cost
from planning.simulate import Outcome, SimConfig, TrialResult, simulate


def test_pool_cost_keeps_obstacles_and_the_worst_cost() -> None:
    blocked = np.zeros((4, 5), bool)
    blocked[0, 0] = True
    cost = np.ones((4, 5))
    cost[3, 1] = 5.0
    cost[2, 4] = 2.0  # the padded last column
    b, c = pool_cost(blocked, cost, 2)
    assert b.shape == (2, 3) and b.tolist() == [[True, False, False], [False, False, False]]
    assert c.tolist() == [[1.0, 1.0, 1.0], [5.0, 1.0, 2.0]]


def _band_scene() -> tuple[np.ndarray, np.ndarray, tuple[int, int], tuple[int, int]]:
    """A free 21 x 21 world, every cell imagined, with a likely-obstacle band across the
    straight line start-goal; the band has a free way round at the top."""
    gt = np.zeros((21, 21), bool)
    prob = np.zeros((21, 21), np.float32)
    prob[4:, 10] = 0.8
    return gt, prob, (15, 2), (15, 18)


def test_simulate_with_costs_detours_unless_the_sensor_sees_the_truth() -> None:
    gt, prob, start, goal = _band_scene()
    source = np.full(gt.shape, CellSource.IMAGINED_FREE, np.uint8)
    blocked, cost = trust_costs(source, prob, TrustConfig(lam=50.0))
    assert not blocked.any()  # an imagined band is a cost, never a wall
    cost_before = cost.copy()
    blind = SimConfig(sensor_range=1.5)  # sees only its neighbours
    r_blind = simulate(blocked, gt, start, goal, blind, cell_cost=cost)
    r_plain = simulate(blocked, gt, start, goal, blind)
    assert r_blind.reached and r_plain.reached
    assert r_plain.moves == 16  # unit costs: the straight line
    assert r_blind.moves > r_plain.moves  # the costly band is avoided
    assert np.array_equal(cost, cost_before)  # the caller's grid is not changed
    # A long-range sensor sees the band is free before the first plan: cost 1 there.
    r_seeing = simulate(blocked, gt, start, goal, SimConfig(sensor_range=30), cell_cost=cost)
    assert r_seeing.moves == 16
    with pytest.raises(ValueError, match="cell_cost shape"):
        simulate(blocked, gt, start, goal, blind, cell_cost=np.ones((3, 3)))


def _r(outcome: Outcome, moves: int) -> TrialResult:
    return TrialResult(outcome, moves, 0, path=(), discovered=())


def test_lambda_score_is_paired_and_choice_prefers_small_lambda_on_ties() -> None:
    ok, fail = Outcome.REACHED, Outcome.NO_PATH
    scores = lambda_score({
        1.0: [_r(ok, 10), _r(ok, 20), _r(fail, 3)],
        2.0: [_r(ok, 12), _r(fail, 5), _r(ok, 30)],
    })
    assert scores == {1.0: 10.0, 2.0: 12.0}  # only trial 0 reached under both
    assert lambda_score({1.0: [_r(fail, 1)], 2.0: [_r(ok, 1)]}) == {1.0: None, 2.0: None}
    best, means = choose_lambda([scores, {1.0: 20.0, 2.0: 10.0}, {1.0: None, 2.0: None}])
    assert means == {1.0: 15.0, 2.0: 11.0} and best == 2.0
    assert choose_lambda([{4.0: 5.0, 0.5: 5.0}])[0] == 0.5
    with pytest.raises(ValueError, match="no training scene"):
        choose_lambda([{1.0: None}])
    with pytest.raises(ValueError, match="same trials"):
        lambda_score({1.0: [_r(ok, 1)], 2.0: []})
    # Labels "kind:lambda" order by lambda within a kind, so ties go to the smaller lambda.
    assert choose_lambda([{"hinge:16": 5.0, "hinge:2": 5.0}])[0] == "hinge:2"
