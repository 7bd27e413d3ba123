"""A* against scipy's Dijkstra on the same 8-connected graph, path validity and input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from planning.astar import SearchResult, astar, astar_search, path_cost, warmup

SQRT2 = math.sqrt(2.0)
MOVES = [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)]


def reference_costs(
    occ: np.ndarray, start: tuple[int, int], corner_cutting: bool, cell_cost: np.ndarray | None
) -> np.ndarray:
    """Dijkstra distances (rows, cols) from `start`, graph built independently with scipy."""
    rows, cols = occ.shape
    cc = np.ones(occ.shape) if cell_cost is None else cell_cost.astype(np.float64)
    idx = np.arange(rows * cols).reshape(rows, cols)
    src, dst, w = [], [], []
    for dr, dc in MOVES:
        r0, r1 = max(0, -dr), rows - max(0, dr)  # source rows whose target is inside
        c0, c1 = max(0, -dc), cols - max(0, dc)
        if r0 >= r1 or c0 >= c1:
            continue
        ok = ~occ[r0:r1, c0:c1] & ~occ[r0 + dr : r1 + dr, c0 + dc : c1 + dc]
        if dr and dc and not corner_cutting:
            ok &= ~occ[r0 + dr : r1 + dr, c0:c1] & ~occ[r0:r1, c0 + dc : c1 + dc]
        length = SQRT2 if dr and dc else 1.0
        weight = length * 0.5 * (cc[r0:r1, c0:c1] + cc[r0 + dr : r1 + dr, c0 + dc : c1 + dc])
        src.append(idx[r0:r1, c0:c1][ok])
        dst.append(idx[r0 + dr : r1 + dr, c0 + dc : c1 + dc][ok])
        w.append(weight[ok])
    n = rows * cols
    graph = csr_matrix(
        (
            np.concatenate(w or [np.zeros(0)]),
            (np.concatenate(src or [np.zeros(0, int)]), np.concatenate(dst or [np.zeros(0, int)])),
        ),
        shape=(n, n),
    )
    return dijkstra(graph, directed=True, indices=idx[start]).reshape(rows, cols)


def assert_valid_path(
    path: list[tuple[int, int]],
    occ: np.ndarray,
    start: tuple[int, int],
    goal: tuple[int, int],
    corner_cutting: bool,
) -> None:
    assert path[0] == start and path[-1] == goal
    for cell in path:
        assert type(cell) is tuple and all(type(x) is int for x in cell)
        assert 0 <= cell[0] < occ.shape[0] and 0 <= cell[1] < occ.shape[1]
        assert not occ[cell], f"path crosses obstacle {cell}"
    for (r0, c0), (r1, c1) in zip(path[:-1], path[1:], strict=True):
        dr, dc = r1 - r0, c1 - c0
        assert max(abs(dr), abs(dc)) == 1, f"{(r0, c0)} -> {(r1, c1)} is not one move"
        if dr and dc and not corner_cutting:
            assert not occ[r1, c0] and not occ[r0, c1], f"corner cut {(r0, c0)} -> {(r1, c1)}"


@st.composite
def problems(draw: st.DrawFn, max_side: int = 30) -> dict:
    rows = draw(st.integers(1, max_side))
    cols = draw(st.integers(1, max_side))
    density = draw(st.sampled_from([0.0, 0.1, 0.25, 0.4, 0.55]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    occ = rng.random((rows, cols)) < density
    free = np.argwhere(~occ)
    if len(free) == 0:
        occ[0, 0] = False
        free = np.argwhere(~occ)
    start = tuple(int(x) for x in free[draw(st.integers(0, len(free) - 1))])
    goal = tuple(int(x) for x in free[draw(st.integers(0, len(free) - 1))])
    cell_cost = None
    if draw(st.booleans()):
        # Half the cells on a few integer levels, so equal-cost alternatives (ties) occur.
        cell_cost = (1.0 + rng.random((rows, cols)) * 4.0).astype(np.float32)
        levels = rng.random((rows, cols)) < 0.5
        cell_cost[levels] = rng.integers(1, 4, size=int(levels.sum()))
    return {
        "occ": occ,
        "start": start,
        "goal": goal,
        "cell_cost": cell_cost,
        "corner_cutting": draw(st.booleans()),
        "heuristic": draw(st.sampled_from(["octile", "euclidean", "zero"])),
    }


@settings(max_examples=250, deadline=None)
@given(problems())
def test_cost_equals_dijkstra_and_path_is_valid(p: dict) -> None:
    occ, start, goal, cc, cut = p["occ"], p["start"], p["goal"], p["cell_cost"], p["corner_cutting"]
    res = astar_search(occ, start, goal, corner_cutting=cut, cell_cost=cc, heuristic=p["heuristic"])
    best = reference_costs(occ, start, cut, cc)[goal]
    if not np.isfinite(best):
        assert res.path is None and res.cost == math.inf
        return
    assert res.path is not None
    assert res.cost == pytest.approx(best, rel=1e-9, abs=1e-12)
    assert_valid_path(res.path, occ, start, goal, cut)
    assert path_cost(res.path, cc) == pytest.approx(res.cost, rel=1e-12, abs=1e-12)
    assert astar(occ, start, goal, corner_cutting=cut, cell_cost=cc, heuristic=p["heuristic"]) == (
        res.path
    )


@settings(max_examples=100, deadline=None)
@given(problems())
def test_heuristics_give_equal_costs(p: dict) -> None:
    kw = {"corner_cutting": p["corner_cutting"], "cell_cost": p["cell_cost"]}
    costs = [
        astar_search(p["occ"], p["start"], p["goal"], heuristic=h, **kw).cost
        for h in ("octile", "euclidean", "zero")
    ]
    if math.isinf(costs[0]):
        assert all(math.isinf(c) for c in costs)
    else:
        assert costs[1] == pytest.approx(costs[0], rel=1e-9)
        assert costs[2] == pytest.approx(costs[0], rel=1e-9)


@pytest.mark.parametrize("corner_cutting", [True, False])
@pytest.mark.parametrize("with_cost", [False, True])
def test_large_grid_matches_dijkstra(corner_cutting: bool, with_cost: bool) -> None:
    # Big enough for a deep heap and many decrease-key operations.
    rng = np.random.default_rng(7)
    occ = rng.random((160, 190)) < 0.2
    start, goal = (0, 0), (159, 189)
    occ[start] = occ[goal] = False
    cc = (1.0 + 3.0 * rng.random(occ.shape)).astype(np.float32) if with_cost else None
    dist = reference_costs(occ, start, corner_cutting, cc)
    for h in ("octile", "euclidean"):
        res = astar_search(
            occ, start, goal, corner_cutting=corner_cutting, cell_cost=cc, heuristic=h
        )
        assert np.isfinite(dist[goal])
        assert res.cost == pytest.approx(dist[goal], rel=1e-9)
        assert_valid_path(res.path, occ, start, goal, corner_cutting)


def test_octile_tie_breaking_walks_straight_on_an_empty_grid() -> None:
    # Every cell of the 200 x 120 band between the corners lies on some optimal path; the
    # deeper-first tie-break must still expand only the cells of one path.
    occ = np.zeros((200, 120), dtype=bool)
    res = astar_search(occ, (0, 0), (199, 119))
    assert res.cost == pytest.approx(80 + 119 * SQRT2)
    assert res.expansions == len(res.path)
    euclid = astar_search(occ, (0, 0), (199, 119), heuristic="euclidean")
    assert euclid.cost == pytest.approx(res.cost)
    assert euclid.expansions > res.expansions


def test_corner_cutting_semantics() -> None:
    # Goal (0, 0) is reachable from (1, 1) only by squeezing between (0, 1) and (1, 0).
    occ = np.array([[0, 1, 0], [1, 0, 0], [0, 0, 0]], dtype=bool)
    assert astar(occ, (1, 1), (0, 0), corner_cutting=True) == [(1, 1), (0, 0)]
    assert astar(occ, (1, 1), (0, 0), corner_cutting=False) is None
    # One occupied orthogonal neighbour already forbids the diagonal without corner cutting.
    occ = np.array([[0, 0], [1, 0]], dtype=bool)
    assert astar(occ, (0, 0), (1, 1), corner_cutting=True) == [(0, 0), (1, 1)]
    assert astar(occ, (0, 0), (1, 1), corner_cutting=False) == [(0, 0), (0, 1), (1, 1)]


def test_unreachable_goal_returns_none() -> None:
    occ = np.zeros((9, 9), dtype=bool)
    occ[3:6, 3] = occ[3:6, 5] = occ[3, 3:6] = occ[5, 3:6] = True  # closed ring around (4, 4)
    for cut in (True, False):
        res = astar_search(occ, (0, 0), (4, 4), corner_cutting=cut)
        assert res.path is None and res.cost == math.inf and res.moves == -1
        assert res.expansions == int((~occ).sum()) - 1  # everything outside the ring
        assert astar(occ, (0, 0), (4, 4), corner_cutting=cut) is None


def test_start_equals_goal() -> None:
    occ = np.zeros((3, 4), dtype=bool)
    assert astar(occ, (2, 3), (2, 3)) == [(2, 3)]
    assert astar_search(occ, (1, 1), (1, 1)) == SearchResult(path=[(1, 1)], cost=0.0, expansions=0)


def test_numpy_int_cells_and_strided_grid() -> None:
    rng = np.random.default_rng(3)
    base = rng.random((40, 30)) < 0.3
    occ = base.T[:, ::2]  # non-contiguous view
    occ[0, 0] = occ[-1, -1] = False
    start, goal = (np.int64(0), np.int32(0)), (occ.shape[0] - 1, occ.shape[1] - 1)
    res = astar_search(occ, start, goal)
    best = reference_costs(np.ascontiguousarray(occ), (0, 0), True, None)[goal]
    assert np.isfinite(best)  # this seed leaves the corners connected
    assert res.cost == pytest.approx(best)
    assert_valid_path(res.path, occ, (0, 0), goal, True)


@pytest.mark.parametrize(
    ("start", "goal", "message"),
    [
        ((-1, 0), (2, 2), r"start \(-1, 0\) is outside the grid of shape \(4, 5\)"),
        ((0, 5), (2, 2), r"start \(0, 5\) is outside"),
        ((0, 0), (4, 0), r"goal \(4, 0\) is outside"),
        ((1, 1), (2, 2), r"start \(1, 1\) is on an obstacle"),
        ((0, 0), (3, 4), r"goal \(3, 4\) is on an obstacle"),
        ((0,), (2, 2), "start must be a \\(row, col\\) pair"),
        ((0.5, 1), (2, 2), "start must be a \\(row, col\\) pair"),
        ((0, 0), (True, 2), "goal must be a \\(row, col\\) pair"),
    ],
)
def test_bad_cells_raise(start: tuple, goal: tuple, message: str) -> None:
    occ = np.zeros((4, 5), dtype=bool)
    occ[1, 1] = occ[3, 4] = True
    with pytest.raises(ValueError, match=message):
        astar(occ, start, goal)


@pytest.mark.parametrize(
    ("occ", "message"),
    [
        (np.zeros(5, dtype=bool), "must be 2-D"),
        (np.zeros((2, 3, 4), dtype=bool), "must be 2-D"),
        (np.zeros((4, 4), dtype=np.uint8), "dtype bool"),
        (np.zeros((4, 4), dtype=np.float32), "dtype bool"),
        ([[False, False]], "numpy bool array"),
        (np.zeros((0, 4), dtype=bool), "must not be empty"),
    ],
)
def test_bad_grid_raises(occ: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        astar(occ, (0, 0), (0, 1))


@pytest.mark.parametrize(
    ("cost", "message"),
    [
        (
            np.full((3, 3), 0.5, np.float32),
            r"cell_cost must be >= 1 everywhere, got 0.5 at \(0, 0\)",
        ),
        (np.where(np.eye(3, dtype=bool), np.nan, 1.0).astype(np.float32), "must be finite"),
        (np.where(np.eye(3, dtype=bool), np.inf, 1.0).astype(np.float32), "must be finite"),
        (np.ones((3, 4), np.float32), "does not match the grid shape"),
        (np.ones((3, 3), bool), "real"),
    ],
)
def test_bad_cell_cost_raises(cost: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        astar(np.zeros((3, 3), dtype=bool), (0, 0), (2, 2), cell_cost=cost)


def test_bad_heuristic_raises() -> None:
    with pytest.raises(ValueError, match="heuristic must be one of"):
        astar(np.zeros((3, 3), dtype=bool), (0, 0), (2, 2), heuristic="manhattan")  # type: ignore[arg-type]


def test_cell_cost_changes_the_route() -> None:
    # An expensive column in the middle: the path goes round it through the gap at the bottom.
    occ = np.zeros((7, 7), dtype=bool)
    cc = np.ones((7, 7), np.float32)
    cc[:6, 3] = 50.0
    res = astar_search(occ, (0, 0), (0, 6), cell_cost=cc)
    assert all(cc[cell] == 1.0 for cell in res.path)
    assert res.cost == pytest.approx(path_cost(res.path, cc))
    assert res.cost > astar_search(occ, (0, 0), (0, 6)).cost


def test_path_cost() -> None:
    assert path_cost([]) == 0.0
    assert path_cost([(3, 3)]) == 0.0
    assert path_cost([(0, 0), (1, 1), (1, 2)]) == pytest.approx(SQRT2 + 1.0)
    cc = np.array([[1.0, 3.0], [2.0, 5.0]], np.float32)
    assert path_cost([(0, 0), (0, 1), (1, 0)], cc) == pytest.approx(2.0 + SQRT2 * 2.5)
    with pytest.raises(ValueError, match=r"\(0, 0\) and \(0, 2\) are not 8-adjacent"):
        path_cost([(0, 0), (0, 2)])
    with pytest.raises(ValueError, match="not 8-adjacent"):
        path_cost([(0, 0), (0, 0)])


def test_warmup_runs() -> None:
    warmup()
