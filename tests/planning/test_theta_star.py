"""Theta*: never longer than 8-connected A*, never through an obstacle; its line-of-sight test
against an exact rational reference."""

from __future__ import annotations

import itertools
import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planning.astar import astar_search
from planning.theta_star import line_of_sight, path_length, theta_star, warmup

Cell = tuple[int, int]
HALF = Fraction(1, 2)


def segment_meets_square(a: Cell, b: Cell, cell: Cell, open_square: bool) -> bool:
    """Does segment a-b (cell centres) meet the (open or closed) unit square of ``cell``?

    Liang-Barsky clipping in exact rationals: the segment p(t) = a + t (b - a), t in [0, 1],
    meets the square iff the t-interval where both coordinates are inside is non-empty (an open
    square needs an interval of positive length, as a segment cannot run along a cell edge).
    """
    lo, hi = Fraction(0), Fraction(1)
    for k in range(2):
        p0, d = Fraction(a[k]), Fraction(b[k] - a[k])
        lo_k, hi_k = cell[k] - HALF, cell[k] + HALF
        if d == 0:
            inside = lo_k < p0 < hi_k if open_square else lo_k <= p0 <= hi_k
            if not inside:
                return False
            continue
        t0, t1 = sorted(((lo_k - p0) / d, (hi_k - p0) / d))
        lo, hi = max(lo, t0), min(hi, t1)
    return lo < hi if open_square else lo <= hi


def reference_los(occ: np.ndarray, a: Cell, b: Cell, cc: bool) -> bool:
    """Clear iff no obstacle's open square meets the segment (with corner cutting), or no
    obstacle's closed square does (without: touching an obstacle corner is not allowed)."""
    for r in range(min(a[0], b[0]), max(a[0], b[0]) + 1):
        for c in range(min(a[1], b[1]), max(a[1], b[1]) + 1):
            if occ[r, c] and segment_meets_square(a, b, (r, c), open_square=cc):
                return False
    return True


def grids(max_side: int = 16) -> st.SearchStrategy:
    @st.composite
    def draw_grid(draw: st.DrawFn) -> tuple[np.ndarray, Cell, Cell, bool]:
        rows = draw(st.integers(1, max_side))
        cols = draw(st.integers(1, max_side))
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        occ = rng.random((rows, cols)) < draw(st.sampled_from([0.0, 0.1, 0.25, 0.4]))
        a = (int(rng.integers(rows)), int(rng.integers(cols)))
        b = (int(rng.integers(rows)), int(rng.integers(cols)))
        occ[a] = occ[b] = False
        return occ, a, b, draw(st.booleans())

    return draw_grid()


def test_warmup() -> None:
    warmup()


def assert_segment_clear_by_sampling(occ: np.ndarray, p: Cell, q: Cell) -> None:
    """Dense points along p-q fall only in free cells (points within 1e-9 of a cell edge are
    skipped: they lie on the boundary of two cells)."""
    t = (np.arange(4000) + 0.5) / 4000
    pts = np.asarray(p, float) + t[:, None] * (np.asarray(q, float) - np.asarray(p, float))
    frac = pts - np.floor(pts)
    keep = (np.abs(frac - 0.5) > 1e-9).all(axis=1)
    cells = np.floor(pts[keep] + 0.5).astype(int)
    hit = occ[cells[:, 0], cells[:, 1]]
    assert not hit.any(), f"segment {p} -> {q} crosses obstacle {tuple(cells[np.argmax(hit)])}"


@settings(max_examples=200, deadline=None)
@given(grids(24))
def test_no_longer_than_astar_and_clear(problem) -> None:
    occ, start, goal, cc = problem
    res = theta_star(occ, start, goal, corner_cutting=cc)
    ref = astar_search(occ, start, goal, corner_cutting=cc)
    assert (res.waypoints is None) == (ref.path is None)
    if ref.path is None:
        assert res.length == math.inf
        return
    wp = res.waypoints
    assert wp[0] == start and wp[-1] == goal
    assert all(type(x) is int for cell in wp for x in cell)
    assert res.length == pytest.approx(path_length(wp), abs=1e-12)
    assert res.length <= ref.cost * (1 + 1e-9) + 1e-12
    assert res.length >= math.dist(start, goal) - 1e-12
    for p, q in itertools.pairwise(wp):
        assert p != q
        assert line_of_sight(occ, p, q, corner_cutting=cc)
        assert_segment_clear_by_sampling(occ, p, q)


@settings(max_examples=300, deadline=None)
@given(grids(9))
def test_line_of_sight_matches_exact_reference(problem) -> None:
    occ, a, b, cc = problem
    occ = occ.copy()
    expected = reference_los(occ, a, b, cc)
    assert line_of_sight(occ, a, b, corner_cutting=cc) == expected
    assert line_of_sight(occ, b, a, corner_cutting=cc) == expected


def test_line_of_sight_between_neighbours_is_the_astar_move_rule() -> None:
    # Every 3x3 neighbourhood: the centre sees a neighbour iff A* may move there in one step.
    for bits in range(256):
        occ = np.zeros((3, 3), dtype=bool)
        ring = [(0, 0), (0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1), (2, 2)]
        for i, cell in enumerate(ring):
            occ[cell] = bool(bits >> i & 1)
        for cc in (True, False):
            for cell in ring:
                if occ[cell]:
                    move = False
                else:
                    res = astar_search(occ, (1, 1), cell, corner_cutting=cc)
                    move = res.path is not None and len(res.path) == 2
                assert line_of_sight(occ, (1, 1), cell, corner_cutting=cc) == move, (bits, cell)


def test_open_grid_gives_the_straight_segment() -> None:
    occ = np.zeros((50, 70), dtype=bool)
    res = theta_star(occ, (3, 2), (45, 61))
    assert res.waypoints == [(3, 2), (45, 61)]
    assert res.length == pytest.approx(math.hypot(42, 59))
    assert res.length < astar_search(occ, (3, 2), (45, 61)).cost


def test_corner_between_diagonal_obstacles() -> None:
    # Two obstacles touching at a corner: the diagonal through it is clear only with corner
    # cutting, for the segment and for the whole search alike.
    occ = np.zeros((5, 5), dtype=bool)
    occ[1, 2] = occ[2, 1] = True
    occ[0, 1:] = True
    occ[1:, 0] = True
    assert line_of_sight(occ, (1, 1), (2, 2), corner_cutting=True)
    assert not line_of_sight(occ, (1, 1), (2, 2), corner_cutting=False)
    assert theta_star(occ, (1, 1), (4, 4), corner_cutting=True).waypoints == [(1, 1), (4, 4)]
    assert theta_star(occ, (1, 1), (4, 4), corner_cutting=False).waypoints is None


def test_start_is_goal_and_unreachable() -> None:
    occ = np.zeros((4, 4), dtype=bool)
    assert theta_star(occ, (2, 2), (2, 2)).waypoints == [(2, 2)]
    occ[:, 2] = True
    res = theta_star(occ, (0, 0), (3, 3))
    assert res.waypoints is None and res.length == math.inf and res.expansions > 0


def test_bad_inputs() -> None:
    occ = np.zeros((5, 5), dtype=bool)
    occ[2, 2] = True
    with pytest.raises(ValueError, match="start .* outside"):
        theta_star(occ, (5, 0), (0, 0))
    with pytest.raises(ValueError, match="goal .* on an obstacle"):
        theta_star(occ, (0, 0), (2, 2))
    with pytest.raises(ValueError, match="dtype bool"):
        theta_star(occ.astype(np.uint8), (0, 0), (1, 1))
    with pytest.raises(ValueError, match="outside"):
        line_of_sight(occ, (0, 0), (0, 7))
    assert not line_of_sight(occ, (2, 2), (0, 0))  # an occupied end cell blocks the view
