"""Theta* (Nash, Daniel, Koenig & Felner 2007): any-angle paths on A*'s occupancy grid.

Theta* is A* on the 8-connected grid of `planning.astar` (same cells, neighbour order and
``corner_cutting`` rule) where a cell may take its parent's parent as its own parent when the two
see each other, so a path is a list of waypoints joined by straight segments between cell centres
rather than a chain of unit moves. Lengths are Euclidean, in cells. There is no ``cell_cost``: a
segment's cost would have to integrate the cost field along it (Field D*-like), which the
occupancy planner does not need.

Line of sight (`line_of_sight`) is an exact supercover walk: a segment is clear when every cell
whose interior it crosses is free; where it passes exactly through a grid corner, the two cells it
only touches there follow A*'s diagonal rule (ignored with ``corner_cutting``, required free
without). Between 8-adjacent cells it is therefore exactly A*'s move rule, and every segment of a
Theta* path passes it.

Driving an any-angle path on the grid (`drive_cells`, used by the replanning simulator): a robot
that moves one 8-connected cell per step follows each segment through the cells the segment
crosses (its supercover, all free on a clear segment), taking the diagonal move wherever a row
step and a column step follow each other and A*'s move rule allows it. On open ground a segment
from a to b then takes max(|dr|, |dc|) moves, the fewest possible; every waypoint is driven.

Heuristic: Euclidean (octile overestimates straight segments). Closed cells are reopened when a
shorter path reaches them, which keeps the length never above the 8-connected A* cost (plain
Theta* does not promise that; the reopening rarely fires).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from planning import _theta_kernels as _tk
from planning.astar import Cell, _check_cell, _check_grid, _padded_state

__all__ = [
    "ThetaStarResult",
    "theta_star",
    "line_of_sight",
    "path_length",
    "drive_cells",
    "warmup",
]


@dataclass(frozen=True)
class ThetaStarResult:
    """Outcome of one Theta* search.

    waypoints: cells start..goal inclusive, consecutive ones joined by a clear straight segment
        between cell centres; None when the goal is unreachable (``[start]`` at the goal).
    length: Euclidean length of the polyline in cells (inf when unreachable).
    expansions: cells taken off the open list (the goal included when reached).
    """

    waypoints: list[Cell] | None
    length: float
    expansions: int


def theta_star(
    occupied: np.ndarray,
    start: Sequence[int],
    goal: Sequence[int],
    *,
    corner_cutting: bool = True,
) -> ThetaStarResult:
    """Any-angle path from ``start`` to ``goal`` (row, col) on ``occupied`` ((rows, cols) bool,
    True = obstacle). ValueError for a bad grid or a start/goal outside it or on an obstacle
    (the messages of `planning.astar.astar`)."""
    occ = _check_grid(occupied)
    s = _check_cell(start, "start", occ)
    t = _check_cell(goal, "goal", occ)
    if s == t:
        return ThetaStarResult(waypoints=[s], length=0.0, expansions=0)
    state, width = _padded_state(occ)
    _, expansions, flat = _tk.search(
        state.reshape(-1),
        width,
        (s[0] + 1) * width + s[1] + 1,
        (t[0] + 1) * width + t[1] + 1,
        bool(corner_cutting),
    )
    if flat.size == 0:
        return ThetaStarResult(waypoints=None, length=math.inf, expansions=int(expansions))
    r, c = np.divmod(flat, width)
    waypoints = list(zip((r - 1).tolist(), (c - 1).tolist(), strict=True))
    return ThetaStarResult(
        waypoints=waypoints, length=path_length(waypoints), expansions=int(expansions)
    )


def path_length(waypoints: Sequence[Sequence[int]]) -> float:
    """Euclidean length (cells) of the polyline through the cell centres ``waypoints``."""
    pts = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
    if len(pts) < 2:
        return 0.0
    total = 0.0
    for x in np.hypot(*np.diff(pts, axis=0).T).tolist():  # left to right, as the search sums g
        total += x
    return total


def drive_cells(
    occupied: np.ndarray, waypoints: Sequence[Sequence[int]], *, corner_cutting: bool = True
) -> list[Cell]:
    """The cells (start..goal, consecutive ones one legal 8-connected move apart) a grid robot
    drives along the polyline ``waypoints`` (a `theta_star` path on ``occupied``): see the module
    docstring. ValueError for a waypoint outside the grid or a segment without line of sight."""
    occ = _check_grid(occupied)
    free = np.broadcast_to(False, occ.shape)
    pts = [_check_cell(w, "waypoint", free) for w in waypoints]
    if not pts:
        return []
    state, width = _padded_state(occ)
    flat_state = state.reshape(-1)
    flat = np.array([(r + 1) * width + c + 1 for r, c in pts], dtype=np.int64)
    for a, b, fa, fb in zip(pts[:-1], pts[1:], flat[:-1], flat[1:], strict=True):
        if not _tk.line_of_sight(flat_state, width, int(fa), int(fb), bool(corner_cutting)):
            raise ValueError(f"waypoints {a} and {b} do not see each other")
    if occ[pts[0]]:
        raise ValueError(f"waypoint {pts[0]} is on an obstacle")
    cells = _tk.drive_cells(flat_state, width, flat, bool(corner_cutting))
    r, c = np.divmod(cells, width)
    return list(zip((r - 1).tolist(), (c - 1).tolist(), strict=True))


def line_of_sight(
    occupied: np.ndarray, a: Sequence[int], b: Sequence[int], *, corner_cutting: bool = True
) -> bool:
    """Is the straight segment between the centres of cells ``a`` and ``b`` clear (see the module
    docstring)? Both end cells must be free too. ValueError for a cell outside the grid."""
    occ = _check_grid(occupied)
    free = np.broadcast_to(False, occ.shape)  # bounds/type check only; obstacles are the answer
    a = _check_cell(a, "a", free)
    b = _check_cell(b, "b", free)
    rows, cols = occ.shape
    # Only the bounding box of the segment matters: pad just that window.
    r0, r1 = min(a[0], b[0]), max(a[0], b[0])
    c0, c1 = min(a[1], b[1]), max(a[1], b[1])
    state, width = _padded_state(occ[r0 : r1 + 1, c0 : c1 + 1])
    fa = (a[0] - r0 + 1) * width + a[1] - c0 + 1
    fb = (b[0] - r0 + 1) * width + b[1] - c0 + 1
    return bool(_tk.line_of_sight(state.reshape(-1), width, fa, fb, bool(corner_cutting)))


def warmup() -> None:
    """Compile (or load from numba's cache) the kernels on a tiny grid."""
    occ = np.zeros((4, 4), dtype=bool)
    occ[1, 1:3] = True
    theta_star(occ, (0, 0), (3, 3))
    theta_star(occ, (0, 0), (3, 3), corner_cutting=False)
    line_of_sight(occ, (0, 0), (3, 3))
    for cc in (True, False):
        waypoints = theta_star(occ, (0, 0), (3, 3), corner_cutting=cc).waypoints
        assert waypoints is not None  # (3, 3) is reachable on this grid
        drive_cells(occ, waypoints, corner_cutting=cc)
