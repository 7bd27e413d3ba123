"""Compiled inner loop of the grid A* (numba); `planning.astar` is the public API.

The grid arrives padded by one blocked cell on every side and flattened (row-major, width
`cols + 2`), so every cell of the original grid has all 8 neighbours inside the array and the
loop needs no bounds checks. One uint8 `state` array carries both the obstacle map and the
search bookkeeping:

    0 = free, not yet reached     1 = open (in the heap)
    2 = closed (expanded)         3 = blocked (obstacle or padding)

Open nodes live in the indexed 4-ary min-heap of `planning._heap` (decrease-key, at most one
entry per node): every array is allocated once per search, never grown (reassigning an array
inside the loop makes numba refcount it on every iteration).

The neighbour tables `D_ROW` / `D_COL`, the heuristics and `trace_path` are shared with the
Theta* and D* Lite kernels.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from planning._heap import sift_down, sift_up

FREE = 0
OPEN = 1
CLOSED = 2
BLOCKED = 3

HEURISTIC_ZERO = 0
HEURISTIC_OCTILE = 1
HEURISTIC_EUCLIDEAN = 2

SQRT2 = float(np.sqrt(2.0))
# The 8 neighbour steps, straight moves first: a fixed order makes tie-breaking deterministic.
D_ROW = (-1, 1, 0, 0, -1, -1, 1, 1)
D_COL = (0, 0, -1, 1, -1, 1, -1, 1)

# Heap key = f - TIE_EPS * g: among equal f the deeper node (larger g) goes first. Exact f ties
# are everywhere on a grid, and float rounding in g splits them at random (a plain (f, g) key
# then expands the whole band of equal-cost cells on open ground). The bias can reorder only
# nodes whose f differ by less than TIE_EPS * g. On the unit-cost grid every path cost is
# a + b*sqrt(2), and two different such costs differ by far more than that (for grids up to ~10^4
# cells a side), so costs there are exactly optimal. With cell costs, paths whose costs differ
# by less than about TIE_EPS relative may swap: the cost is optimal to ~1e-9 relative.
TIE_EPS = 1e-9


@njit(cache=True, inline="always")
def _heuristic(kind: int, scale: float, dr: int, dc: int) -> float:
    if kind == HEURISTIC_ZERO:
        return 0.0
    ar = dr if dr >= 0 else -dr
    ac = dc if dc >= 0 else -dc
    if kind == HEURISTIC_OCTILE:
        lo = ar if ar < ac else ac
        return scale * ((ar + ac) + (SQRT2 - 2.0) * lo)
    return scale * np.sqrt(float(ar * ar + ac * ac))


@njit(cache=True, nogil=True)
def trace_path(parent: np.ndarray, goal: int) -> np.ndarray:
    """The cells from the root of `parent` (-1 ends the chain) to `goal`, as int64 flat indices."""
    length = 0
    v = goal
    while v != -1:
        length += 1
        v = parent[v]
    path = np.empty(length, np.int64)
    v = goal
    for j in range(length - 1, -1, -1):
        path[j] = v
        v = parent[v]
    return path


# nogil: the service may plan from several worker threads at once.
@njit(cache=True, nogil=True)
def search(
    state: np.ndarray,
    cost: np.ndarray,
    has_cost: bool,
    width: int,
    start: int,
    goal: int,
    corner_cutting: bool,
    heuristic: int,
    h_scale: float,
) -> tuple[float, int, np.ndarray]:
    """A* from `start` to `goal` (flat padded indices) over `state` (modified in place).

    state: uint8 (n,) as described in the module docstring, start and goal not blocked.
    cost: float64 (n,) per-cell costs, read only when `has_cost`.
    Returns (path cost or inf; node expansions; int64 flat path start..goal, empty when the goal
    is unreachable).
    """
    n = state.size
    g = np.empty(n, np.float64)
    parent = np.empty(n, np.int32)
    heap_key = np.empty(n, np.float64)
    heap_node = np.empty(n, np.int32)
    pos = np.empty(n, np.int32)
    goal_r = goal // width
    goal_c = goal - goal_r * width
    keep = 1.0 - TIE_EPS

    g[start] = 0.0
    parent[start] = -1
    state[start] = OPEN
    sift_up(heap_key, heap_node, pos, 0, 0.0, start)
    size = 1
    expansions = 0
    found = False

    while size > 0:
        u = heap_node[0]
        size -= 1
        if size > 0:
            sift_down(heap_key, heap_node, pos, 0, heap_key[size], heap_node[size], size)
        state[u] = CLOSED
        expansions += 1
        if u == goal:
            found = True
            break
        gu = g[u]
        ur = u // width
        uc = u - ur * width
        for k in range(8):
            dr = D_ROW[k]
            dc = D_COL[k]
            v = u + dr * width + dc
            sv = state[v]
            if sv >= CLOSED:  # closed or blocked (a consistent heuristic never reopens)
                continue
            if k < 4:
                step = 1.0
            else:
                if not corner_cutting and (
                    state[u + dr * width] == BLOCKED or state[u + dc] == BLOCKED
                ):
                    continue
                step = SQRT2
            if has_cost:
                step = step * (0.5 * (cost[u] + cost[v]))
            ng = gu + step
            if sv == OPEN:
                if ng >= g[v]:
                    continue
                i = pos[v]  # decrease-key: sift up from the node's current slot
            else:
                i = size  # new node: sift up from the end
                size += 1
            g[v] = ng
            parent[v] = u
            state[v] = OPEN
            key = ng * keep + _heuristic(heuristic, h_scale, ur + dr - goal_r, uc + dc - goal_c)
            sift_up(heap_key, heap_node, pos, i, key, v)

    if not found:
        return np.inf, expansions, np.empty(0, np.int64)
    return g[goal], expansions, trace_path(parent, goal)
