"""Optimal 8-connected A* on an occupancy grid, compiled with numba.

Graph (shared with the replanning simulator and a later D* Lite):

- Nodes are the free cells of a 2-D grid, indexed ``(row, col)``; ``occupied[r, c]`` True is an
  obstacle.
- Each cell links to its 8 neighbours. A straight move has length 1, a diagonal move length
  sqrt(2) (in cells).
- Diagonal moves and obstacle corners: a diagonal move from ``(r, c)`` to ``(r + dr, c + dc)``
  passes the two orthogonal neighbours ``(r + dr, c)`` and ``(r, c + dc)``.
  ``corner_cutting=True`` (the published method's behaviour) allows the move whenever the
  target cell is free, even when both of those cells are occupied. ``corner_cutting=False``
  forbids it when either of them is occupied (so a diagonal step never clips an obstacle's
  corner).
  Cells outside the grid count as occupied.
- Move cost: without ``cell_cost``, the move's length. With ``cell_cost`` (float, shape of the
  grid, every value finite and >= 1), a move from u to v costs
  ``length * (cell_cost[u] + cell_cost[v]) / 2``: half the move runs through each cell, as in
  scikit-image's ``MCP_Geometric``. Because every cost is >= 1, a move never costs less than
  its length, so both heuristics stay admissible and consistent (they are scaled by the
  smallest cell cost, which keeps that true and tightens them).

Heuristics: ``"octile"`` (default; the exact distance on an empty 8-connected grid, the tightest
consistent one here), ``"euclidean"`` (the method's; looser, so more expansions) and
``"zero"`` (plain Dijkstra, for comparisons). All give the optimal cost: exactly on the
unit-cost grid, and with ``cell_cost`` to within about 1e-9 relative (the tie-break below may
swap two paths whose costs differ by less than that). Among equal f values the deeper node
(larger g) is expanded first, which on open ground expands little more than the path itself;
neighbours are generated in a fixed order, so results are deterministic.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from planning import _astar_kernels as _k

Cell = tuple[int, int]
HeuristicName = Literal["octile", "euclidean", "zero"]

_HEURISTICS: dict[str, int] = {
    "octile": _k.HEURISTIC_OCTILE,
    "euclidean": _k.HEURISTIC_EUCLIDEAN,
    "zero": _k.HEURISTIC_ZERO,
}
_NO_COST = np.ones(1, np.float64)


@dataclass(frozen=True)
class SearchResult:
    """Outcome of one search.

    path: cells from start to goal inclusive, or None when the goal is unreachable.
    cost: path cost (cells, weighted by ``cell_cost`` when given); ``inf`` when unreachable.
    expansions: nodes taken off the open list and expanded (the goal included when reached;
        0 when start == goal).
    """

    path: list[Cell] | None
    cost: float
    expansions: int

    @property
    def moves(self) -> int:
        """Number of moves (path length in cells minus one); -1 when there is no path."""
        return -1 if self.path is None else len(self.path) - 1


def astar(
    occupied: np.ndarray,
    start: Sequence[int],
    goal: Sequence[int],
    *,
    corner_cutting: bool = True,
    cell_cost: np.ndarray | None = None,
    heuristic: HeuristicName = "octile",
) -> list[Cell] | None:
    """Optimal path from ``start`` to ``goal`` on an 8-connected grid (see the module docstring).

    occupied: bool (rows, cols), True = obstacle.
    start, goal: (row, col) cell indices.
    Returns the cells from start to goal inclusive as python int tuples, ``[start]`` when
    start == goal, or None when the goal cannot be reached. Raises ValueError for a bad grid,
    a start/goal outside the grid or on an obstacle, or a bad ``cell_cost``/``heuristic``.
    """
    return astar_search(
        occupied,
        start,
        goal,
        corner_cutting=corner_cutting,
        cell_cost=cell_cost,
        heuristic=heuristic,
    ).path


def astar_search(
    occupied: np.ndarray,
    start: Sequence[int],
    goal: Sequence[int],
    *,
    corner_cutting: bool = True,
    cell_cost: np.ndarray | None = None,
    heuristic: HeuristicName = "octile",
) -> SearchResult:
    """Like `astar`, but also returns the path cost and the number of node expansions."""
    occ = _check_grid(occupied)
    s = _check_cell(start, "start", occ)
    t = _check_cell(goal, "goal", occ)
    if heuristic not in _HEURISTICS:
        raise ValueError(f"heuristic must be one of {sorted(_HEURISTICS)}, got {heuristic!r}")
    cost_flat, h_scale = _prepare_cost(cell_cost, occ.shape)
    if s == t:
        return SearchResult(path=[s], cost=0.0, expansions=0)

    state, width = _padded_state(occ)
    cost, expansions, flat = _k.search(
        state.reshape(-1),
        cost_flat if cost_flat is not None else _NO_COST,
        cost_flat is not None,
        width,
        (s[0] + 1) * width + s[1] + 1,
        (t[0] + 1) * width + t[1] + 1,
        bool(corner_cutting),
        _HEURISTICS[heuristic],
        h_scale,
    )
    if flat.size == 0:
        return SearchResult(path=None, cost=math.inf, expansions=int(expansions))
    r, c = np.divmod(flat, width)
    path = list(zip((r - 1).tolist(), (c - 1).tolist(), strict=True))
    return SearchResult(path=path, cost=float(cost), expansions=int(expansions))


def path_cost(path: Sequence[Sequence[int]], cell_cost: np.ndarray | None = None) -> float:
    """Cost of a path (list of (row, col) cells) under the A* cost model.

    Each move must join 8-adjacent cells (else ValueError); a straight move costs 1 and a
    diagonal sqrt(2), times ``(cell_cost[u] + cell_cost[v]) / 2`` when ``cell_cost`` is given.
    Obstacles are not checked. An empty or one-cell path costs 0.
    """
    cells = np.asarray(path, dtype=np.int64).reshape(-1, 2) if len(path) else np.zeros((0, 2))
    if len(cells) < 2:
        return 0.0
    d = np.abs(np.diff(cells, axis=0))
    if np.any(d.max(axis=1) != 1):
        i = int(np.flatnonzero(d.max(axis=1) != 1)[0])
        raise ValueError(
            f"path cells {tuple(cells[i].tolist())} and {tuple(cells[i + 1].tolist())} "
            "are not 8-adjacent"
        )
    step = np.where(d.sum(axis=1) == 2, _k.SQRT2, 1.0)
    if cell_cost is not None:
        cc = np.asarray(cell_cost, dtype=np.float64)
        c = cc[cells[:, 0], cells[:, 1]]
        step = step * (0.5 * (c[:-1] + c[1:]))
    total = 0.0
    for x in step.tolist():  # same left-to-right order as the search accumulates g
        total += x
    return total


def warmup() -> None:
    """Compile (or load from numba's cache) the kernels by planning on a tiny grid.

    Call once at start-up so the first real request does not pay the compile time.
    """
    occ = np.zeros((4, 4), dtype=bool)
    occ[1, 1:3] = True
    astar_search(occ, (0, 0), (3, 3))
    astar_search(occ, (0, 0), (3, 3), corner_cutting=False, cell_cost=np.ones((4, 4), np.float32))


def _check_grid(occupied: np.ndarray) -> np.ndarray:
    if not isinstance(occupied, np.ndarray):
        raise ValueError(f"occupied must be a numpy bool array, got {type(occupied).__name__}")
    if occupied.dtype != np.bool_:
        raise ValueError(f"occupied must have dtype bool, got {occupied.dtype}")
    if occupied.ndim != 2:
        raise ValueError(f"occupied must be 2-D (rows, cols), got shape {occupied.shape}")
    if occupied.size == 0:
        raise ValueError(f"occupied must not be empty, got shape {occupied.shape}")
    if occupied.size >= 2**31 - 16:
        raise ValueError(f"grid of shape {occupied.shape} is too large (int32 indices)")
    return occupied


def _check_cell(cell: Sequence[int], name: str, occ: np.ndarray) -> Cell:
    try:
        if len(cell) != 2 or any(isinstance(x, bool | np.bool_) for x in cell):
            raise TypeError
        r, c = operator.index(cell[0]), operator.index(cell[1])
    except TypeError:
        raise ValueError(f"{name} must be a (row, col) pair of ints, got {cell!r}") from None
    rows, cols = occ.shape
    if not (0 <= r < rows and 0 <= c < cols):
        raise ValueError(f"{name} {(r, c)} is outside the grid of shape {(rows, cols)}")
    if occ[r, c]:
        raise ValueError(f"{name} {(r, c)} is on an obstacle")
    return (int(r), int(c))


def _padded_state(occ: np.ndarray) -> tuple[np.ndarray, int]:
    """The kernels' uint8 state, (rows + 2, cols + 2): FREE / BLOCKED cells of ``occ`` inside a
    border of BLOCKED padding; and its width (cols + 2)."""
    rows, cols = occ.shape
    width = cols + 2
    state = np.full((rows + 2, width), _k.BLOCKED, dtype=np.uint8)
    # bool -> uint8 is 0/1, times BLOCKED gives FREE/BLOCKED.
    np.multiply(occ, _k.BLOCKED, out=state[1:-1, 1:-1], dtype=np.uint8, casting="unsafe")
    return state, width


def _prepare_cost(
    cell_cost: np.ndarray | None, shape: tuple[int, int]
) -> tuple[np.ndarray | None, float]:
    """Padded flat float64 costs (or None) and the heuristic scale (the smallest cost)."""
    if cell_cost is None:
        return None, 1.0
    cc = np.asarray(cell_cost)
    if cc.dtype == np.bool_ or not (
        np.issubdtype(cc.dtype, np.floating) or np.issubdtype(cc.dtype, np.integer)
    ):
        raise ValueError(f"cell_cost must be a real (float32) array, got dtype {cc.dtype}")
    if cc.shape != shape:
        raise ValueError(f"cell_cost shape {cc.shape} does not match the grid shape {shape}")
    if not np.all(np.isfinite(cc)):
        r, c = np.argwhere(~np.isfinite(cc))[0].tolist()
        raise ValueError(f"cell_cost must be finite, got {cc[r, c]} at {(r, c)}")
    lo = float(cc.min())
    if lo < 1.0:
        r, c = np.unravel_index(int(np.argmin(cc)), shape)
        raise ValueError(f"cell_cost must be >= 1 everywhere, got {lo} at {(int(r), int(c))}")
    padded = np.ones((shape[0] + 2, shape[1] + 2), np.float64)
    padded[1:-1, 1:-1] = cc
    return padded.reshape(-1), lo
