"""Compiled D* Lite kernels (numba); `planning.dstar_lite` is the public API.

The graph is A*'s (`planning._astar_kernels`): the grid padded by one blocked cell on every side
and flattened row-major (width `cols + 2`), `state[v] == BLOCKED` for obstacles and padding, the
same neighbour order, corner rule and move cost, and the same octile heuristic function. Moves
are symmetric (the corner rule and the cost depend only on the pair of cells), so a cell's
predecessors are its successors and one edge function serves both.

The search runs backwards, from the goal to the robot (`start`), as in Koenig & Likhachev (2002),
"D* Lite", optimised version (their Fig. 4). Per cell: `g` and `rhs` (float64; inf = unknown /
unreachable). The priority queue is an indexed 4-ary min-heap over lexicographic keys
`(k1, k2)` (parallel arrays `hk1`, `hk2`, `hnode`, with `pos[cell]` its slot or -1), so the
paper's U.Update / U.Remove are O(log n) in place and the heap never holds more than one entry
per cell. The heap size is passed in and returned (numba functions cannot mutate a python int).

Two key orders (`mode`), both with k1 = min(g, rhs) + h(robot, s) + km:

- KEYS_PAPER: the paper's key [k1; min(g, rhs)], ties on k1 to the smaller g. On a grid the
  octile heuristic is exact in open space, so a whole band of cells shares the robot's k1; this
  order must expand all of it before it may stop (as A* without a tie-break would).
- KEYS_DEEP (default): one scalar, k2 = 0. Over/consistent cells get k1 - TIE_EPS * min(g, rhs),
  A*'s tie-break (deeper, i.e. nearer the robot, first); underconsistent cells get
  k1 - UNDER_MARGIN * k1, so they come before every over/consistent cell with the same k1. That
  last rule is what the paper's k2 is for: an underconsistent cell (g too low, e.g. just behind a
  new obstacle) whose k1 ties with the robot's may be what the robot's rhs rests on, and must be
  expanded before the loop stops. Among overconsistent cells the order does not matter for
  correctness: if rhs(robot) is above optimal, the optimal path holds an overconsistent cell
  whose k1 is strictly below the robot's. The tie-break biases keys by at most TIE_EPS relative,
  the same bound as A*'s (exact on the unit-cost grid, where distinct costs differ by far more).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from planning._astar_kernels import (
    BLOCKED,
    D_COL,
    D_ROW,
    HEURISTIC_OCTILE,
    SQRT2,
    TIE_EPS,
    _heuristic,
)

ARITY = 4
NOT_IN_HEAP = -1
INF = np.inf

KEYS_PAPER = 0
KEYS_DEEP = 1
# Larger than TIE_EPS (the robot's own key is lowered by TIE_EPS * g <= TIE_EPS * k1) plus float
# rounding, so an underconsistent cell whose k1 equals the robot's always sorts first.
UNDER_MARGIN = 4.0 * TIE_EPS

# KEYS_PAPER: the stopping test of ComputeShortestPath compares the top key with the start's key.
# Costs are sums of floats, so two keys that are equal in exact arithmetic (everywhere on a grid: the
# octile heuristic is exact in open space) can come out one ulp apart, and a cell that must be
# expanded first could be left in the queue with a key an ulp above the start's. The loop
# therefore keeps going while the top k1 is within TOL_REL (relative) of the start's k1. Exact
# D* Lite expands every cell with k1 equal to the start's anyway (their k2 = g is smaller than the
# start's), so this only adds cells whose k1 is a rounding error away; extra expansions never
# break D* Lite's invariants, they only cost time.
TOL_REL = 1e-10

# Functions that never allocate are compiled without numba's reference counting (`_nrt=False`,
# the private option numba uses for its own allocation-free helpers): every call between
# compiled functions otherwise increfs and decrefs each array argument atomically, which took a
# third of the search time (perf) and made an expansion ~4x slower than A*'s single-function loop.
# numba's stub lists only the public options, hence the narrow ignores on those decorators.


@njit(cache=True, inline="always")
def _key_less(a1: float, a2: float, b1: float, b2: float) -> bool:
    return a1 < b1 or (a1 == b1 and a2 < b2)


@njit(cache=True, inline="always")
def edge_cost(
    state: np.ndarray,
    cost: np.ndarray,
    has_cost: bool,
    width: int,
    u: int,
    dr: int,
    dc: int,
    corner_cutting: bool,
) -> float:
    """Cost of the move from `u` by (dr, dc) (one of the 8 neighbour steps); inf if not allowed."""
    v = u + dr * width + dc
    if state[u] == BLOCKED or state[v] == BLOCKED:
        return INF
    if dr == 0 or dc == 0:
        step = 1.0
    else:
        if not corner_cutting and (state[u + dr * width] == BLOCKED or state[u + dc] == BLOCKED):
            return INF
        step = SQRT2
    if has_cost:
        step = step * (0.5 * (cost[u] + cost[v]))
    return step


@njit(cache=True, inline="always")
def _h(start: int, u: int, width: int, h_scale: float) -> float:
    """Heuristic from the robot to `u`; 0 while no start is known (start < 0): a lower bound."""
    if start < 0:
        return 0.0
    sr = start // width
    ur = u // width
    return _heuristic(HEURISTIC_OCTILE, h_scale, ur - sr, (u - ur * width) - (start - sr * width))


@njit(cache=True, _nrt=False)  # type: ignore[call-overload]  # stub lacks _nrt
def _sift_up(hk1, hk2, hnode, pos, i, k1, k2, node):  # pragma: no cover - compiled
    while i > 0:
        p = (i - 1) >> 2  # parent slot for ARITY == 4
        if not _key_less(k1, k2, hk1[p], hk2[p]):
            break
        hk1[i] = hk1[p]
        hk2[i] = hk2[p]
        w = hnode[p]
        hnode[i] = w
        pos[w] = i
        i = p
    hk1[i] = k1
    hk2[i] = k2
    hnode[i] = node
    pos[node] = i


@njit(cache=True, _nrt=False)  # type: ignore[call-overload]  # stub lacks _nrt
def _sift_down(hk1, hk2, hnode, pos, i, k1, k2, node, size):  # pragma: no cover - compiled
    while True:
        first = ARITY * i + 1
        if first >= size:
            break
        c = first
        c1 = hk1[first]
        c2 = hk2[first]
        end = first + ARITY if first + ARITY <= size else size
        for j in range(first + 1, end):
            if _key_less(hk1[j], hk2[j], c1, c2):
                c = j
                c1 = hk1[j]
                c2 = hk2[j]
        if not _key_less(c1, c2, k1, k2):
            break
        hk1[i] = c1
        hk2[i] = c2
        w = hnode[c]
        hnode[i] = w
        pos[w] = i
        i = c
    hk1[i] = k1
    hk2[i] = k2
    hnode[i] = node
    pos[node] = i


@njit(cache=True, _nrt=False)  # type: ignore[call-overload]  # stub lacks _nrt
def _place(hk1, hk2, hnode, pos, i, k1, k2, node, size):  # pragma: no cover - compiled
    """Put `node` with key (k1, k2) into slot `i` (free or its own) and restore heap order."""
    if i > 0 and _key_less(k1, k2, hk1[(i - 1) >> 2], hk2[(i - 1) >> 2]):
        _sift_up(hk1, hk2, hnode, pos, i, k1, k2, node)
    else:
        _sift_down(hk1, hk2, hnode, pos, i, k1, k2, node, size)


@njit(cache=True, _nrt=False)  # type: ignore[call-overload]  # stub lacks _nrt
def _remove(hk1, hk2, hnode, pos, u, size):  # pragma: no cover - compiled
    i = pos[u]
    pos[u] = NOT_IN_HEAP
    size -= 1
    if i != size:
        _place(hk1, hk2, hnode, pos, i, hk1[size], hk2[size], hnode[size], size)
    return size


@njit(cache=True, inline="always")
def calc_key(gu: float, ru: float, h: float, km: float, mode: int) -> tuple[float, float]:
    """The queue key of a cell with values g, rhs and heuristic h (see the module docstring)."""
    m = gu if gu < ru else ru
    k1 = m + h + km
    if mode == KEYS_PAPER:
        return k1, m
    if gu < ru:  # underconsistent: ahead of every over/consistent cell with the same k1
        return k1 - UNDER_MARGIN * (k1 if k1 > 1.0 else 1.0), 0.0
    return k1 - TIE_EPS * m, 0.0


@njit(cache=True, _nrt=False)  # type: ignore[call-overload]  # stub lacks _nrt
def _update_vertex(g, rhs, hk1, hk2, hnode, pos, size, u, start, km, width, h_scale, mode):
    """The paper's UpdateVertex: (re)key an inconsistent cell, drop a consistent one."""
    gu = g[u]
    ru = rhs[u]
    if gu != ru:
        k1, k2 = calc_key(gu, ru, _h(start, u, width, h_scale), km, mode)
        if pos[u] >= 0:
            _place(hk1, hk2, hnode, pos, pos[u], k1, k2, u, size)
        else:
            _sift_up(hk1, hk2, hnode, pos, size, k1, k2, u)
            size += 1
    elif pos[u] >= 0:
        size = _remove(hk1, hk2, hnode, pos, u, size)
    return size


@njit(cache=True, inline="always")
def _best_successor(state, cost, has_cost, width, g, u, corner_cutting):
    """min over moves u -> v of c(u, v) + g(v), and the first v (in neighbour order) reaching it."""
    best = INF
    arg = -1
    for k in range(8):
        c = edge_cost(state, cost, has_cost, width, u, D_ROW[k], D_COL[k], corner_cutting)
        if c == INF:
            continue
        v = u + D_ROW[k] * width + D_COL[k]
        val = c + g[v]
        if val < best:
            best = val
            arg = v
    return best, arg


@njit(cache=True, nogil=True, _nrt=False)  # type: ignore[call-overload]  # stub lacks _nrt
def compute_shortest_path(
    state: np.ndarray,
    cost: np.ndarray,
    has_cost: bool,
    width: int,
    g: np.ndarray,
    rhs: np.ndarray,
    hk1: np.ndarray,
    hk2: np.ndarray,
    hnode: np.ndarray,
    pos: np.ndarray,
    size: int,
    start: int,
    goal: int,
    km: float,
    corner_cutting: bool,
    h_scale: float,
    mode: int,
) -> tuple[int, int]:
    """The paper's ComputeShortestPath for the robot at `start`. Returns (heap size, expansions).

    An expansion is a cell taken off the queue and made consistent (g := rhs) or
    underconsistent-reset (g := inf); re-keying a stale entry is not counted.
    """
    expansions = 0
    while size > 0:
        gs = g[start]
        rs = rhs[start]
        if not rs > gs:  # the start is not underconsistent: compare the top with its key
            if mode == KEYS_PAPER:
                s1 = (gs if gs < rs else rs) + km
                if not hk1[0] <= s1 + TOL_REL * (s1 if s1 > 1.0 else 1.0):
                    break
            else:
                # Over/consistent start: key rs + km - TIE_EPS * rs (inf when unreachable).
                s1 = rs + km - TIE_EPS * rs if rs < INF else INF
                if not hk1[0] < s1:
                    break
        u = hnode[0]
        old1 = hk1[0]
        old2 = hk2[0]
        gu = g[u]
        ru = rhs[u]
        new1, new2 = calc_key(gu, ru, _h(start, u, width, h_scale), km, mode)
        if _key_less(old1, old2, new1, new2):
            # Stale key (the robot moved since it was computed): re-key, it sinks.
            _sift_down(hk1, hk2, hnode, pos, 0, new1, new2, u, size)
        elif gu > ru:
            g[u] = ru
            size = _remove(hk1, hk2, hnode, pos, u, size)
            expansions += 1
            # The hot loop: edge_cost written out (u is free here; the move s -> u passes the
            # same two corner cells as u -> s, and its cost adds the same two cell costs).
            for k in range(8):
                dr = D_ROW[k]
                dc = D_COL[k]
                s = u + dr * width + dc
                if s == goal or state[s] == BLOCKED:
                    continue
                if k < 4:
                    c = 1.0
                else:
                    if not corner_cutting and (
                        state[u + dr * width] == BLOCKED or state[u + dc] == BLOCKED
                    ):
                        continue
                    c = SQRT2
                if has_cost:
                    c = c * (0.5 * (cost[s] + cost[u]))
                cand = c + ru
                if cand < rhs[s]:
                    rhs[s] = cand
                    size = _update_vertex(
                        g, rhs, hk1, hk2, hnode, pos, size, s, start, km, width, h_scale, mode
                    )
        else:
            g_old = gu
            g[u] = INF
            expansions += 1
            for k in range(8):
                c = edge_cost(state, cost, has_cost, width, u, D_ROW[k], D_COL[k], corner_cutting)
                if c == INF:
                    continue
                s = u + D_ROW[k] * width + D_COL[k]
                # rhs(s) is kept exactly equal to min over its moves of c + g, computed with
                # the same float operations, so this equality test is exact.
                if s != goal and rhs[s] == c + g_old:
                    rhs[s] = _best_successor(state, cost, has_cost, width, g, s, corner_cutting)[0]
                    size = _update_vertex(
                        g, rhs, hk1, hk2, hnode, pos, size, s, start, km, width, h_scale, mode
                    )
            size = _update_vertex(
                g, rhs, hk1, hk2, hnode, pos, size, u, start, km, width, h_scale, mode
            )
    return size, expansions


@njit(cache=True, nogil=True)
def _repair(
    state,
    cost,
    has_cost,
    width,
    g,
    rhs,
    hk1,
    hk2,
    hnode,
    pos,
    size,
    todo,
    n_todo,
    mark,
    start,
    goal,
    km,
    corner_cutting,
    h_scale,
    mode,
):  # pragma: no cover - compiled
    """Recompute rhs from all moves for the cells ``todo[:n_todo]`` (and clear their ``mark``);
    re-queue the ones that became inconsistent. Returns the heap size."""
    for j in range(n_todo):
        u = todo[j]
        mark[u] = 0
        if u == goal:
            continue
        # A padding cell is BLOCKED, so its rhs stays inf (it is never queued).
        if state[u] == BLOCKED:
            new_rhs = INF
        else:
            new_rhs = _best_successor(state, cost, has_cost, width, g, u, corner_cutting)[0]
        rhs[u] = new_rhs
        size = _update_vertex(
            g, rhs, hk1, hk2, hnode, pos, size, u, start, km, width, h_scale, mode
        )
    return size


@njit(cache=True, nogil=True)
def update_cells(
    state: np.ndarray,
    cost: np.ndarray,
    has_cost: bool,
    width: int,
    g: np.ndarray,
    rhs: np.ndarray,
    hk1: np.ndarray,
    hk2: np.ndarray,
    hnode: np.ndarray,
    pos: np.ndarray,
    size: int,
    cells: np.ndarray,
    blocked: np.ndarray,
    mark: np.ndarray,
    start: int,
    goal: int,
    km: float,
    corner_cutting: bool,
    h_scale: float,
    mode: int,
) -> tuple[int, int]:
    """Set `state[cells[i]]` to blocked/free per `blocked[i]` and repair rhs where moves changed.

    A cell's flip changes the moves into and out of it and, without corner cutting, the diagonal
    moves that pass it; every one of those has an end in the cell or its 8 neighbours, so those
    cells get their rhs recomputed from all their moves (the paper's lines 40-47 do it edge by
    edge; recomputing the at most 9 x 8 moves is the same result and simpler). `mark` (uint8,
    all 0 on entry and on return) dedups the cells to repair. Returns (heap size, cells flipped).
    """
    flipped = 0
    todo = np.empty(9 * cells.size, np.int64)
    n_todo = 0
    for i in range(cells.size):
        u = cells[i]
        new = BLOCKED if blocked[i] else 0
        if state[u] == new:
            continue
        state[u] = new
        flipped += 1
        for dr in range(-1, 2):
            for dc in range(-1, 2):
                v = u + dr * width + dc
                if mark[v] == 0:
                    mark[v] = 1
                    todo[n_todo] = v
                    n_todo += 1
    size = _repair(
        state,
        cost,
        has_cost,
        width,
        g,
        rhs,
        hk1,
        hk2,
        hnode,
        pos,
        size,
        todo,
        n_todo,
        mark,
        start,
        goal,
        km,
        corner_cutting,
        h_scale,
        mode,
    )
    return size, flipped


@njit(cache=True, nogil=True)
def update_costs(
    state: np.ndarray,
    cost: np.ndarray,
    has_cost: bool,
    width: int,
    g: np.ndarray,
    rhs: np.ndarray,
    hk1: np.ndarray,
    hk2: np.ndarray,
    hnode: np.ndarray,
    pos: np.ndarray,
    size: int,
    cells: np.ndarray,
    values: np.ndarray,
    mark: np.ndarray,
    start: int,
    goal: int,
    km: float,
    corner_cutting: bool,
    h_scale: float,
    mode: int,
) -> tuple[int, int]:
    """Set `cost[cells[i]] = values[i]` and repair rhs where move costs changed.

    A cell's cost enters the cost of every move with an end in it (never of a move that only
    passes its corner), so the cell and its 8 neighbours get their rhs recomputed, as in
    `update_cells`. Values must be >= `h_scale` (the heuristic stays a lower bound); the caller
    checks. Returns (heap size, cells whose cost changed).
    """
    changed = 0
    todo = np.empty(9 * cells.size, np.int64)
    n_todo = 0
    for i in range(cells.size):
        u = cells[i]
        if cost[u] == values[i]:
            continue
        cost[u] = values[i]
        changed += 1
        for dr in range(-1, 2):
            for dc in range(-1, 2):
                v = u + dr * width + dc
                if mark[v] == 0:
                    mark[v] = 1
                    todo[n_todo] = v
                    n_todo += 1
    size = _repair(
        state,
        cost,
        has_cost,
        width,
        g,
        rhs,
        hk1,
        hk2,
        hnode,
        pos,
        size,
        todo,
        n_todo,
        mark,
        start,
        goal,
        km,
        corner_cutting,
        h_scale,
        mode,
    )
    return size, changed


@njit(cache=True, inline="always")
def _walk(state, cost, has_cost, width, g, start, goal, corner_cutting, out):
    """Follow argmin c(u, v) + g(v) from `start`; write the cells to `out` if it is non-empty.

    Returns the number of cells, or 0 when stuck or longer than the grid.
    """
    n = state.size
    write = out.size > 0
    u = start
    length = 1
    if write:
        out[0] = u
    while u != goal:
        best = INF
        arg = -1
        for k in range(8):
            dr = D_ROW[k]
            dc = D_COL[k]
            v = u + dr * width + dc
            gv = g[v]
            if gv == INF or state[v] == BLOCKED:
                continue
            if k < 4:
                c = 1.0
            else:
                if not corner_cutting and (
                    state[u + dr * width] == BLOCKED or state[u + dc] == BLOCKED
                ):
                    continue
                c = SQRT2
            if has_cost:
                c = c * (0.5 * (cost[u] + cost[v]))
            val = c + gv
            if val < best:
                best = val
                arg = v
        if arg < 0 or length >= n:
            return 0
        if write:
            out[length] = arg
        length += 1
        u = arg
    return length


@njit(cache=True, nogil=True)
def extract_path(
    state: np.ndarray,
    cost: np.ndarray,
    has_cost: bool,
    width: int,
    g: np.ndarray,
    start: int,
    goal: int,
    corner_cutting: bool,
) -> np.ndarray:
    """Follow argmin c(u, v) + g(v) from `start` to `goal` (flat padded cells, int64).

    The same move rule and cost as `edge_cost` (written out here: this walk runs on every plan
    and the generic helper made it several times slower). Ties go to the first move in neighbour
    order. Empty when no finite move exists or the walk runs longer than the number of cells
    (neither happens after a finished search). Two passes (count, then fill) so the output is
    allocated once.
    """
    none = np.empty(0, np.int64)
    length = _walk(state, cost, has_cost, width, g, start, goal, corner_cutting, none)
    if length == 0:
        return none
    path = np.empty(length, np.int64)
    _walk(state, cost, has_cost, width, g, start, goal, corner_cutting, path)
    return path
