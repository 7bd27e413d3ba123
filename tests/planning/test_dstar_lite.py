"""D* Lite against A* replanning from scratch on the same belief after every change."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planning.astar import astar_search, path_cost
from planning.dstar_lite import DStarLite, warmup

Cell = tuple[int, int]


def assert_valid(path: list[Cell], occ: np.ndarray, start: Cell, goal: Cell, cc: bool) -> None:
    assert path[0] == start and path[-1] == goal
    for cell in path:
        assert type(cell) is tuple and all(type(x) is int for x in cell)
        assert not occ[cell], f"path crosses obstacle {cell}"
    for (r0, c0), (r1, c1) in zip(path[:-1], path[1:], strict=True):
        assert max(abs(r1 - r0), abs(c1 - c0)) == 1, f"{(r0, c0)} -> {(r1, c1)} is not one move"
        if r1 != r0 and c1 != c0 and not cc:
            assert not occ[r1, c0] and not occ[r0, c1], f"corner cut {(r0, c0)} -> {(r1, c1)}"


def check_against_astar(
    planner: DStarLite, belief: np.ndarray, robot: Cell, cc: bool, cost: np.ndarray | None
) -> list[Cell] | None:
    """Plan with D* Lite and A* on ``belief``; same reachability and cost, D* path valid."""
    got = planner.search(robot)
    ref = astar_search(belief, robot, planner.goal, corner_cutting=cc, cell_cost=cost)
    assert (got.path is None) == (ref.path is None)
    if ref.path is None:
        assert got.cost == math.inf
        return None
    tol = 1e-9 * max(1.0, ref.cost)
    assert abs(got.cost - ref.cost) <= tol, (got.cost, ref.cost)
    assert_valid(got.path, belief, robot, planner.goal, cc)
    assert abs(path_cost(got.path, cost) - ref.cost) <= tol
    return got.path


@st.composite
def scenarios(draw: st.DrawFn) -> dict:
    rows = draw(st.integers(1, 14))
    cols = draw(st.integers(1, 14))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    occ = rng.random((rows, cols)) < draw(st.sampled_from([0.0, 0.15, 0.3, 0.45]))
    goal = (int(rng.integers(rows)), int(rng.integers(cols)))
    robot = (int(rng.integers(rows)), int(rng.integers(cols)))
    occ[goal] = occ[robot] = False
    # Discrete cell costs keep distinct path costs well apart (A* is optimal to ~1e-9 relative).
    cost = None
    if draw(st.booleans()):
        cost = rng.choice(np.array([1.0, 1.5, 2.0, 4.0]), size=(rows, cols)).astype(np.float32)
    n_steps = draw(st.integers(1, 10))
    steps = []
    for _ in range(n_steps):
        k = int(rng.integers(1, 6))
        cells = np.stack([rng.integers(0, rows, k), rng.integers(0, cols, k)], axis=1)
        steps.append((cells, rng.random(k) < 0.5, draw(st.sampled_from(["path", "jump", "stay"]))))
    return {
        "occ": occ,
        "goal": goal,
        "robot": robot,
        "cost": cost,
        "steps": steps,
        "cc": draw(st.booleans()),
        "keys": draw(st.sampled_from(["deep", "paper"])),
        "seed": int(rng.integers(2**31)),
    }


def test_warmup() -> None:
    warmup()


@settings(max_examples=150, deadline=None)
@given(scenarios())
def test_same_cost_as_astar_after_every_change(sc: dict) -> None:
    occ, goal, robot, cost, cc = sc["occ"], sc["goal"], sc["robot"], sc["cost"], sc["cc"]
    rng = np.random.default_rng(sc["seed"])
    planner = DStarLite(occ, goal, corner_cutting=cc, cell_cost=cost, keys=sc["keys"])
    belief = occ.copy()
    path = check_against_astar(planner, belief, robot, cc, cost)
    for cells, values, move in sc["steps"]:
        # The robot moves first (along its path, or anywhere free), then the belief changes.
        if move == "path" and path is not None and len(path) > 1:
            robot = path[int(rng.integers(1, min(4, len(path))))]
        elif move == "jump":
            free = np.argwhere(~belief)
            robot = tuple(int(x) for x in free[rng.integers(len(free))])
        planner.move_to(robot)
        values = values.copy()
        values[(cells == robot).all(axis=1) | (cells == goal).all(axis=1)] = False
        for (r, c), v in zip(cells.tolist(), values.tolist(), strict=True):
            belief[r, c] = v
        planner.update_cells(cells, values)
        np.testing.assert_array_equal(planner.occupied, belief)
        path = check_against_astar(planner, belief, robot, cc, cost)


@pytest.mark.parametrize("keys", ["deep", "paper"])
def test_moving_along_the_path_without_changes_expands_nothing(keys: str) -> None:
    rng = np.random.default_rng(3)
    occ = rng.random((40, 50)) < 0.2
    start, goal = (0, 0), (39, 49)
    occ[start] = occ[goal] = False
    planner = DStarLite(occ, goal, keys=keys)
    first = planner.search(start)
    assert first.path is not None and first.expansions > 0
    assert planner.search(start).expansions == 0
    for i, cell in enumerate(first.path[1:], start=1):
        res = planner.search(cell)
        assert res.expansions == 0
        assert res.cost == pytest.approx(path_cost(first.path[i:]), abs=1e-9)


@pytest.mark.parametrize("keys", ["deep", "paper"])
def test_replan_after_a_local_change_is_cheaper_than_from_scratch(keys: str) -> None:
    occ = np.zeros((80, 80), dtype=bool)
    occ[20:60, 40] = True  # a wall between robot and goal
    start, goal = (40, 10), (40, 70)
    planner = DStarLite(occ, goal, keys=keys)
    planner.plan(start)
    # The robot discovers that the wall's lower end continues.
    belief = occ.copy()
    belief[60:65, 40] = True
    planner.update_belief(belief)
    inc = planner.search(start)
    fresh = DStarLite(belief, goal, keys=keys).search(start)
    ref = astar_search(belief, start, goal)
    assert inc.cost == pytest.approx(ref.cost, abs=1e-9)
    assert inc.expansions < fresh.expansions


def test_deep_keys_expand_far_fewer_cells_on_open_ground() -> None:
    # Start and goal not on a line: a wide band of cells ties on k1 with the robot.
    occ = np.zeros((60, 60), dtype=bool)
    deep = DStarLite(occ, (59, 30), keys="deep").search((0, 0))
    paper = DStarLite(occ, (59, 30), keys="paper").search((0, 0))
    ref = astar_search(occ, (0, 0), (59, 30)).cost
    assert deep.cost == pytest.approx(ref, abs=1e-9) and paper.cost == pytest.approx(ref, abs=1e-9)
    assert deep.expansions <= 2 * 60 < paper.expansions


def test_copy_is_independent() -> None:
    occ = np.zeros((20, 20), dtype=bool)
    planner = DStarLite(occ, (19, 19))
    planner.plan((0, 0))
    twin = planner.copy()
    twin.update_cells([(10, 10), (9, 9), (11, 11)], True)
    assert not planner.occupied[10, 10] and twin.occupied[10, 10]
    assert planner.search((0, 0)).expansions == 0  # untouched by the twin's change
    blocked = twin.search((0, 0))
    assert blocked.expansions > 0
    assert blocked.cost == pytest.approx(astar_search(twin.occupied, (0, 0), (19, 19)).cost)


def test_blocked_then_reopened() -> None:
    occ = np.zeros((5, 7), dtype=bool)
    occ[:, 3] = True
    planner = DStarLite(occ, (2, 6))
    assert planner.plan((2, 0)) is None
    assert planner.search((2, 0)).cost == math.inf
    assert planner.update_cells([(4, 3)], False) == 1
    assert planner.update_cells([(4, 3)], False) == 0  # already free
    path = planner.plan((2, 0))
    assert path is not None and (4, 3) in path
    # Without corner cutting the gap at (4, 3) is still usable (straight moves through it).
    planner2 = DStarLite(occ, (2, 6), corner_cutting=False)
    planner2.update_cells(np.array([[4, 3]]), np.array([False]))
    ref = astar_search(planner2.occupied, (2, 0), (2, 6), corner_cutting=False)
    assert planner2.search((2, 0)).cost == pytest.approx(ref.cost)


def test_update_belief_matches_update_cells() -> None:
    rng = np.random.default_rng(5)
    occ = rng.random((30, 30)) < 0.25
    occ[0, 0] = occ[29, 29] = False
    new = occ.copy()
    new[rng.random((30, 30)) < 0.1] ^= True
    new[0, 0] = new[29, 29] = False
    a = DStarLite(occ, (29, 29))
    b = DStarLite(occ, (29, 29))
    a.plan((0, 0))
    b.plan((0, 0))
    changed = np.argwhere(new != occ)
    assert a.update_belief(new) == len(changed)
    assert b.update_cells(changed, new[changed[:, 0], changed[:, 1]]) == len(changed)
    assert a.plan((0, 0)) == b.plan((0, 0))
    assert a.search((0, 0)).cost == pytest.approx(astar_search(new, (0, 0), (29, 29)).cost)


def test_start_at_goal() -> None:
    planner = DStarLite(np.zeros((3, 3), dtype=bool), (1, 1))
    res = planner.search((1, 1))
    assert res.path == [(1, 1)] and res.cost == 0.0


def test_stats_accumulate() -> None:
    planner = DStarLite(np.zeros((10, 10), dtype=bool), (9, 9))
    planner.plan((0, 0))
    planner.update_cells([(5, 5)], True)
    planner.plan((0, 0))
    assert planner.plans == 2
    assert planner.total_expansions >= planner.last_expansions > 0


@pytest.mark.parametrize(
    ("goal", "match"),
    [((5, 0), "outside"), ((0, -1), "outside"), ((1, 1), "on an obstacle"), ((1,), "pair")],
)
def test_bad_goal(goal, match: str) -> None:
    occ = np.zeros((5, 5), dtype=bool)
    occ[1, 1] = True
    with pytest.raises(ValueError, match=match):
        DStarLite(occ, goal)


def test_bad_inputs() -> None:
    occ = np.zeros((5, 5), dtype=bool)
    occ[1, 1] = True
    planner = DStarLite(occ, (4, 4))
    with pytest.raises(ValueError, match="no robot cell"):
        planner.plan()
    with pytest.raises(ValueError, match="start .* on an obstacle"):
        planner.plan((1, 1))
    with pytest.raises(ValueError, match="outside"):
        planner.plan((0, 5))
    with pytest.raises(ValueError, match="outside"):
        planner.update_cells([(5, 0)], True)
    with pytest.raises(ValueError, match="shape"):
        planner.update_cells([(0, 0), (0, 1)], np.array([True, False, True]))
    with pytest.raises(ValueError, match="bool"):
        planner.update_cells([(0, 0)], np.array([1]))
    with pytest.raises(ValueError, match=r"\(k, 2\)"):
        planner.update_cells([0, 1, 2], True)
    with pytest.raises(ValueError, match="shape"):
        planner.update_belief(np.zeros((4, 5), dtype=bool))
    with pytest.raises(ValueError, match="dtype bool"):
        DStarLite(np.zeros((5, 5)), (0, 0))
    with pytest.raises(ValueError, match="cell_cost"):
        DStarLite(occ, (0, 0), cell_cost=np.full((5, 5), 0.5))
    with pytest.raises(ValueError, match="keys"):
        DStarLite(occ, (0, 0), keys="fifo")
    # The goal turning into an obstacle is refused like A* refuses it.
    planner.update_cells([(4, 4)], True)
    with pytest.raises(ValueError, match="goal .* on an obstacle"):
        planner.plan((0, 0))
