"""D* Lite (Koenig & Likhachev 2002, optimised version): incremental replanning on A*'s grid.

The graph, the move costs and the input checks are exactly those of `planning.astar` (8-connected,
straight 1 / diagonal sqrt(2), the same ``corner_cutting`` rule, optional ``cell_cost`` with a move
u -> v costing ``length * (cell_cost[u] + cell_cost[v]) / 2``, octile heuristic scaled by the
smallest cell cost). D* Lite searches backwards from the fixed goal to the moving robot and keeps
its g / rhs values between plans, so after the belief changes near the robot only the part of the
search those changes affect is redone.

Use, as in the replanning simulator::

    planner = DStarLite(belief, goal)          # belief: (H, W) bool, True = obstacle
    path = planner.plan(robot)                 # first plan: a full backward search
    ...                                        # robot drives, senses; belief changes
    planner.update_belief(belief)              # or update_cells(cells, values)
    planner.update_cost_grid(cost)             # with cell_cost: or update_costs(cells, costs)
    path = planner.plan(robot)                 # replan from where the robot now stands

``plan(cell)`` moves the robot there first (``move_to``); the key modifier km is updated lazily, as
in the paper, so calling ``move_to`` on every step costs nothing. Changes may be batched: any
number of moves and cell changes between two plans give the same cost as planning from scratch.

Results: every plan's cost equals A*'s on the same belief (tested to 1e-9); the path may differ
where several paths have the same cost: D* Lite walks from the robot to the neighbour with the
smallest ``c(u, v) + g(v)`` (first in A*'s neighbour order on ties), while A* returns the path its
tie-break (deeper node first) reaches first.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from typing import Literal

import numpy as np

from planning import _dstar_kernels as _dk
from planning._astar_kernels import BLOCKED, HEURISTIC_OCTILE, _heuristic
from planning.astar import (
    _NO_COST,
    Cell,
    SearchResult,
    _check_cell,
    _check_grid,
    _padded_state,
    _prepare_cost,
)

__all__ = ["DStarLite", "warmup"]

KeyOrder = Literal["deep", "paper"]
_KEY_ORDERS: dict[str, int] = {"deep": _dk.KEYS_DEEP, "paper": _dk.KEYS_PAPER}

# The kernels' leading arguments: state, cost, has_cost, width, g, rhs, hk1, hk2, hnode, pos,
# heap size.
_SearchState = tuple[
    np.ndarray, np.ndarray, bool, int,
    np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
    int,
]


class DStarLite:
    """Incremental planner from a moving robot to a fixed ``goal`` on an obstacle belief.

    occupied: bool (rows, cols), True = obstacle; copied (the planner keeps its own belief,
        changed only through ``update_cells`` / ``update_belief``).
    goal: (row, col). corner_cutting, cell_cost: as in `planning.astar.astar`.
    keys: queue order. ``"deep"`` (default): among cells with equal k1, underconsistent ones
        first, then the one nearest the robot (A*'s tie-break); ``"paper"``: the paper's
        [k1; min(g, rhs)], which expands every cell tied with the robot's k1 (on open ground a
        whole band: many more expansions, the same costs). See `planning._dstar_kernels`.
    Raises ValueError for a bad grid, a goal outside the grid or on an obstacle, or a bad
    ``cell_cost``.

    With ``cell_cost``, costs may change between plans too (``update_costs`` /
    ``update_cost_grid``), as long as none drops below the smallest cost given here.

    Stats: ``last_expansions`` (cells expanded by the latest plan), ``total_expansions``,
    ``plans`` (number of plans so far).
    """

    def __init__(
        self,
        occupied: np.ndarray,
        goal: Sequence[int],
        *,
        corner_cutting: bool = True,
        cell_cost: np.ndarray | None = None,
        keys: KeyOrder = "deep",
    ) -> None:
        if keys not in _KEY_ORDERS:
            raise ValueError(f"keys must be one of {sorted(_KEY_ORDERS)}, got {keys!r}")
        self._mode = _KEY_ORDERS[keys]
        occ = _check_grid(occupied)
        self._goal = _check_cell(goal, "goal", occ)
        cost_flat, self._h_scale = _prepare_cost(cell_cost, occ.shape)
        self._has_cost = cost_flat is not None
        self._cost = cost_flat if cost_flat is not None else _NO_COST
        self._corner_cutting = bool(corner_cutting)
        self._shape: tuple[int, int] = (int(occ.shape[0]), int(occ.shape[1]))
        state, self._width = _padded_state(occ)
        self._state2d = state
        self._belief = occ.copy()  # = state[1:-1, 1:-1] == BLOCKED, kept for fast diffs
        self._state = state.reshape(-1)
        n = self._state.size
        self._g = np.full(n, np.inf)
        self._rhs = np.full(n, np.inf)
        self._hk1 = np.empty(n, np.float64)
        self._hk2 = np.empty(n, np.float64)
        self._hnode = np.empty(n, np.int32)
        self._pos = np.full(n, _dk.NOT_IN_HEAP, np.int32)
        self._mark = np.zeros(n, np.uint8)
        self._goal_flat = self._flat(self._goal)
        self._rhs[self._goal_flat] = 0.0
        # The paper inserts the goal with key [h(start, goal); 0]; the robot is not known yet,
        # and any lower bound is a valid key (a stale key is re-keyed when it reaches the top).
        self._size = 0
        self._size = int(
            _dk._update_vertex(
                self._g,
                self._rhs,
                self._hk1,
                self._hk2,
                self._hnode,
                self._pos,
                self._size,
                self._goal_flat,
                -1,
                0.0,
                self._width,
                self._h_scale,
                self._mode,
            )
        )
        self._km = 0.0
        self._robot: Cell | None = None  # where the robot is (move_to)
        self._last: Cell | None = None  # the paper's s_last: the robot when km was last updated
        self.last_expansions = 0
        self.total_expansions = 0
        self.plans = 0

    # -- properties ---------------------------------------------------------------------------

    @property
    def goal(self) -> Cell:
        return self._goal

    @property
    def shape(self) -> tuple[int, int]:
        return self._shape

    @property
    def occupied(self) -> np.ndarray:
        """The planner's belief, (rows, cols) bool (a copy)."""
        return self._belief.copy()

    @property
    def min_cost(self) -> float:
        """The smallest cell cost allowed (1 without ``cell_cost``): the heuristic's scale."""
        return self._h_scale

    @property
    def cell_cost(self) -> np.ndarray | None:
        """The planner's cell costs, (rows, cols) float64 (a copy); None without ``cell_cost``."""
        if not self._has_cost:
            return None
        return self._cost.reshape(self._shape[0] + 2, self._width)[1:-1, 1:-1].copy()

    # -- robot and belief ---------------------------------------------------------------------

    def move_to(self, cell: Sequence[int]) -> None:
        """The robot now stands on ``cell`` (row, col); any jump is allowed. ValueError if the
        cell is outside the grid (an obstacle under the robot is refused by `plan`)."""
        self._robot = self._check_inside(cell, "robot cell")

    def update_cells(self, cells: np.ndarray | Sequence[Sequence[int]], occupied) -> int:
        """Set belief cells: ``cells`` (k, 2) int (row, col), ``occupied`` a bool or (k,) bools.

        Returns how many cells actually changed. Later entries win for repeated cells.
        ValueError for a cell outside the grid or mismatched shapes.
        """
        arr = np.asarray(cells)
        if arr.size == 0:
            return 0
        if arr.ndim != 2 or arr.shape[1] != 2 or arr.dtype.kind not in "iu":
            raise ValueError(
                f"cells must be a (k, 2) int array of (row, col), got {arr.shape} {arr.dtype}"
            )
        arr = arr.astype(np.int64)
        rows, cols = self._shape
        bad = (arr[:, 0] < 0) | (arr[:, 0] >= rows) | (arr[:, 1] < 0) | (arr[:, 1] >= cols)
        if bad.any():
            cell = tuple(arr[int(np.argmax(bad))].tolist())
            raise ValueError(f"cell {cell} is outside the grid of shape {self._shape}")
        values = np.asarray(occupied)
        if values.dtype != np.bool_:
            raise ValueError(f"occupied must be bool, got dtype {values.dtype}")
        values = np.broadcast_to(values, (len(arr),)) if values.ndim == 0 else values
        if values.shape != (len(arr),):
            raise ValueError(f"occupied has shape {values.shape}, expected ({len(arr)},)")
        flat = (arr[:, 0] + 1) * self._width + arr[:, 1] + 1
        return self._apply(flat, np.ascontiguousarray(values))

    def update_belief(self, occupied: np.ndarray) -> int:
        """Replace the belief by ``occupied`` ((rows, cols) bool); returns the cells changed."""
        occ = _check_grid(occupied)
        if occ.shape != self._shape:
            raise ValueError(f"belief shape {occ.shape} != planner shape {self._shape}")
        changed = np.flatnonzero(occ != self._belief)
        if len(changed) == 0:
            return 0
        r, c = np.divmod(changed, self._shape[1])
        return self._apply(((r + 1) * self._width + c + 1).astype(np.int64), occ.ravel()[changed])

    def update_costs(
        self, cells: np.ndarray | Sequence[Sequence[int]], costs: float | np.ndarray
    ) -> int:
        """Set cell costs: ``cells`` (k, 2) int (row, col), ``costs`` a number or (k,) numbers.

        Only for a planner built with ``cell_cost``. A cost must be finite and no smaller than
        the smallest ``cell_cost`` value the planner was built with (``min_cost``): the heuristic
        is scaled by it, and a cheaper cell would make it overestimate. Returns how many cells
        actually changed; later entries win for repeated cells. ValueError otherwise.
        """
        if not self._has_cost:
            raise ValueError("this D* Lite planner was built without cell_cost; costs are fixed")
        arr = np.asarray(cells)
        if arr.size == 0:
            return 0
        if arr.ndim != 2 or arr.shape[1] != 2 or arr.dtype.kind not in "iu":
            raise ValueError(
                f"cells must be a (k, 2) int array of (row, col), got {arr.shape} {arr.dtype}"
            )
        arr = arr.astype(np.int64)
        rows, cols = self._shape
        bad = (arr[:, 0] < 0) | (arr[:, 0] >= rows) | (arr[:, 1] < 0) | (arr[:, 1] >= cols)
        if bad.any():
            cell = tuple(arr[int(np.argmax(bad))].tolist())
            raise ValueError(f"cell {cell} is outside the grid of shape {self._shape}")
        values = np.asarray(costs)
        if values.dtype == np.bool_ or values.dtype.kind not in "iuf":
            raise ValueError(f"costs must be real numbers, got dtype {values.dtype}")
        values = values.astype(np.float64)
        values = np.broadcast_to(values, (len(arr),)) if values.ndim == 0 else values
        if values.shape != (len(arr),):
            raise ValueError(f"costs has shape {values.shape}, expected ({len(arr)},)")
        if not np.all(np.isfinite(values)):
            raise ValueError("costs must be finite")
        low = values < self._h_scale
        if low.any():
            i = int(np.argmax(low))
            raise ValueError(
                f"cost {values[i]} at {tuple(arr[i].tolist())} is below the planner's smallest "
                f"cell cost {self._h_scale} (its heuristic scale): build a new planner"
            )
        return self._apply_costs(
            (arr[:, 0] + 1) * self._width + arr[:, 1] + 1, np.ascontiguousarray(values)
        )

    def update_cost_grid(self, cell_cost: np.ndarray) -> int:
        """Replace the cell costs by ``cell_cost`` ((rows, cols), as in `update_costs`); returns
        the cells changed."""
        cc = np.asarray(cell_cost)
        if cc.shape != self._shape:
            raise ValueError(f"cell_cost shape {cc.shape} != planner shape {self._shape}")
        if not self._has_cost:
            raise ValueError("this D* Lite planner was built without cell_cost; costs are fixed")
        cc = cc.astype(np.float64, copy=False)
        inner = self._cost.reshape(self._shape[0] + 2, self._width)[1:-1, 1:-1]
        changed = np.flatnonzero(cc != inner)
        if len(changed) == 0:
            return 0
        r, c = np.divmod(changed, self._shape[1])
        return self.update_costs(np.stack([r, c], axis=1), cc.ravel()[changed])

    def copy(self) -> DStarLite:
        """An independent planner in the same state (to branch a search, or to time a replan
        repeatedly from one state)."""
        other = copy.copy(self)
        for name, value in vars(self).items():
            # _cost too: update_costs changes it in place (the 1-element no-cost stand-in is
            # never written).
            if isinstance(value, np.ndarray) and name != "_state" and value is not _NO_COST:
                setattr(other, name, value.copy())
        other._state = other._state2d.reshape(-1)  # a view of the copied 2-D state
        return other

    # -- planning -----------------------------------------------------------------------------

    def plan(self, start: Sequence[int] | None = None) -> list[Cell] | None:
        """Optimal path from the robot (``start``, or the last ``move_to`` cell) to the goal on the
        current belief: cells start..goal inclusive, ``[start]`` at the goal, None if unreachable.

        ValueError if no robot cell is known, or it or the goal is outside the grid or occupied.
        """
        return self.search(start).path

    def search(self, start: Sequence[int] | None = None) -> SearchResult:
        """Like `plan`, with the path cost (``inf`` when unreachable) and this plan's expansions."""
        if start is not None:
            self.move_to(start)
        if self._robot is None:
            raise ValueError("no robot cell: pass start or call move_to first")
        robot = self._robot  # checked against the grid by move_to
        # astar's messages for a start or goal on an obstacle.
        if self._belief[robot]:
            raise ValueError(f"start {robot} is on an obstacle")
        if self._belief[self._goal]:
            raise ValueError(f"goal {self._goal} is on an obstacle")
        self._sync_km()
        s = self._flat(robot)
        self._size, expansions = _dk.compute_shortest_path(
            *self._search_state(),
            s,
            self._goal_flat,
            self._km,
            self._corner_cutting,
            self._h_scale,
            self._mode,
        )
        self._size = int(self._size)
        self.last_expansions = int(expansions)
        self.total_expansions += self.last_expansions
        self.plans += 1
        cost = float(self._rhs[s])
        if not math.isfinite(cost):
            return SearchResult(path=None, cost=math.inf, expansions=self.last_expansions)
        flat = _dk.extract_path(
            self._state,
            self._cost,
            self._has_cost,
            self._width,
            self._g,
            s,
            self._goal_flat,
            self._corner_cutting,
        )
        if flat.size == 0:  # cannot happen after a finished search: a bug, not bad input
            raise RuntimeError(f"D* Lite could not follow its g values from {robot}")
        r, c = np.divmod(flat, self._width)
        path = list(zip((r - 1).tolist(), (c - 1).tolist(), strict=True))
        return SearchResult(path=path, cost=cost, expansions=self.last_expansions)

    # -- internals ----------------------------------------------------------------------------

    def _search_state(self) -> _SearchState:
        """The leading arguments of the search kernels: graph, costs, g / rhs, heap and its size."""
        return (
            self._state,
            self._cost,
            self._has_cost,
            self._width,
            self._g,
            self._rhs,
            self._hk1,
            self._hk2,
            self._hnode,
            self._pos,
            self._size,
        )

    def _flat(self, cell: Cell) -> int:
        return (cell[0] + 1) * self._width + cell[1] + 1

    def _check_inside(self, cell: Sequence[int], name: str) -> Cell:
        # astar's check (type, bounds; same messages) on an all-free grid (a zero-stride view).
        return _check_cell(cell, name, np.broadcast_to(np.False_, self._shape))

    def _sync_km(self) -> None:
        """The paper's km += h(s_last, s_start); s_last = s_start, done before keys are made."""
        if self._robot is None:
            return
        if self._last is not None and self._robot != self._last:
            dr = self._robot[0] - self._last[0]
            dc = self._robot[1] - self._last[1]
            self._km += float(_heuristic(HEURISTIC_OCTILE, self._h_scale, dr, dc))
        self._last = self._robot

    def _apply(self, flat: np.ndarray, blocked: np.ndarray) -> int:
        self._sync_km()
        s = -1 if self._robot is None else self._flat(self._robot)
        self._size, flipped = _dk.update_cells(
            *self._search_state(),
            flat,
            blocked,
            self._mark,
            s,
            self._goal_flat,
            self._km,
            self._corner_cutting,
            self._h_scale,
            self._mode,
        )
        self._size = int(self._size)
        r, c = np.divmod(flat, self._width)
        self._belief[r - 1, c - 1] = self._state2d[r, c] == BLOCKED
        return int(flipped)

    def _apply_costs(self, flat: np.ndarray, values: np.ndarray) -> int:
        self._sync_km()
        s = -1 if self._robot is None else self._flat(self._robot)
        self._size, changed = _dk.update_costs(
            *self._search_state(),
            flat,
            values,
            self._mark,
            s,
            self._goal_flat,
            self._km,
            self._corner_cutting,
            self._h_scale,
            self._mode,
        )
        self._size = int(self._size)
        return int(changed)


def warmup() -> None:
    """Compile (or load from numba's cache) the kernels on a tiny problem."""
    occ = np.zeros((4, 4), dtype=bool)
    occ[1, 1:3] = True
    for cc, cost in ((True, None), (False, np.ones((4, 4), np.float32))):
        planner = DStarLite(occ, (3, 3), corner_cutting=cc, cell_cost=cost)
        planner.plan((0, 0))
        planner.update_cells([(2, 2)], True)
        planner.plan((0, 1))
        if cost is not None:
            planner.update_costs([(3, 2)], 2.0)
            planner.plan((0, 1))
