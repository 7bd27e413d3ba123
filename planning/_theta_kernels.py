"""Compiled Theta* kernels (numba); `planning.theta_star` is the public API.

Grid layout as in `planning._astar_kernels` (padded by one blocked cell, flattened row-major,
width `cols + 2`; the same uint8 `state` codes FREE / OPEN / CLOSED / BLOCKED), the same
neighbour order and corner rule for grid moves, and A*'s 4-ary heap (`planning._heap`) over a
scalar key `g * (1 - TIE_EPS) + h` (deeper node first on f ties, as A*).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from planning._astar_kernels import (
    BLOCKED,
    CLOSED,
    D_COL,
    D_ROW,
    OPEN,
    SQRT2,
    TIE_EPS,
    trace_path,
)
from planning._heap import sift_down, sift_up

# A closed cell is reopened only for a path shorter by more than this (relative): well above
# float rounding, so rounding noise never reopens a cell.
REOPEN_RTOL = 1e-12


@njit(cache=True, nogil=True)
def line_of_sight(state: np.ndarray, width: int, a: int, b: int, corner_cutting: bool) -> bool:
    """Does the segment between the centres of cells `a` and `b` (flat padded) cross only free
    cells?

    Cell (r, c) is the unit square centred on (r, c). The walk visits every cell whose interior
    the segment crosses (a supercover, exact in integers: the next grid line crossed is found by
    comparing (2i + 1) * |dc| with (2j + 1) * |dr|). Where the segment passes exactly through a
    grid corner it goes diagonally; the two cells it only touches there are then checked like
    A*'s diagonal move: ignored with `corner_cutting`, required free without. So between two
    8-adjacent cells this is exactly A*'s move rule. The cells at `a` and `b` are checked too.
    """
    ar = a // width
    ac = a - ar * width
    br = b // width
    bc = b - br * width
    n_r = br - ar if br >= ar else ar - br
    n_c = bc - ac if bc >= ac else ac - bc
    s_r = 1 if br >= ar else -1
    s_c = 1 if bc >= ac else -1
    if state[a] == BLOCKED:
        return False
    r = ar
    c = ac
    i = 0  # row boundaries crossed
    j = 0  # column boundaries crossed
    while i < n_r or j < n_c:
        if i >= n_r:
            c += s_c
            j += 1
        elif j >= n_c:
            r += s_r
            i += 1
        else:
            tr = (2 * i + 1) * n_c  # next row boundary at t = (2i + 1) / (2 n_r), scaled
            tc = (2 * j + 1) * n_r
            if tr < tc:
                r += s_r
                i += 1
            elif tc < tr:
                c += s_c
                j += 1
            else:
                if not corner_cutting and (
                    state[(r + s_r) * width + c] == BLOCKED or state[r * width + c + s_c] == BLOCKED
                ):
                    return False
                r += s_r
                c += s_c
                i += 1
                j += 1
        if state[r * width + c] == BLOCKED:
            return False
    return True


@njit(cache=True, inline="always")
def _dist(width: int, a: int, b: int) -> float:
    ar = a // width
    br = b // width
    dr = float(br - ar)
    dc = float((b - br * width) - (a - ar * width))
    return np.sqrt(dr * dr + dc * dc)


# nogil: the service may plan from several worker threads at once.
@njit(cache=True, nogil=True)
def search(
    state: np.ndarray, width: int, start: int, goal: int, corner_cutting: bool
) -> tuple[float, int, np.ndarray]:
    """Theta* (Nash et al. 2007) from `start` to `goal` over `state` (modified in place).

    Expanding u, each neighbour v gets path 1 (straight from u's parent, if it sees v) or else
    path 2 (the grid move u -> v). Unlike the paper, a closed cell is reopened when a path
    shorter by more than REOPEN_RTOL reaches it: with the Euclidean heuristic (consistent for
    straight segments) this makes the result never longer than the 8-connected optimum, which
    plain Theta* does not promise. Returns (length or inf; expansions; int64 flat waypoints
    start..goal, empty when unreachable).
    """
    n = state.size
    g = np.empty(n, np.float64)
    parent = np.empty(n, np.int32)
    heap_key = np.empty(n, np.float64)
    heap_node = np.empty(n, np.int32)
    pos = np.empty(n, np.int32)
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
        p = parent[u]
        gp = g[p] if p >= 0 else 0.0
        for k in range(8):
            dr = D_ROW[k]
            dc = D_COL[k]
            v = u + dr * width + dc
            sv = state[v]
            if sv == BLOCKED:
                continue
            if k < 4:
                step = 1.0
            else:
                if not corner_cutting and (
                    state[u + dr * width] == BLOCKED or state[u + dc] == BLOCKED
                ):
                    continue
                step = SQRT2
            if sv == CLOSED:
                bound = g[v] * (1.0 - REOPEN_RTOL)
            elif sv == OPEN:
                bound = g[v]
            else:
                bound = np.inf
            # Path 1 is never longer than path 2 (g[u] >= g[p] + |p u|, triangle inequality), so
            # when even path 1 cannot beat g[v], skip the line-of-sight walk.
            if p >= 0:
                d1 = gp + _dist(width, p, v)
                if not d1 < bound:
                    continue
                if line_of_sight(state, width, p, v, corner_cutting):
                    ng = d1
                    par = p
                else:
                    ng = gu + step
                    par = u
            else:
                ng = gu + step
                par = u
            if not ng < bound:
                continue
            if sv == OPEN:
                i = pos[v]
            else:
                i = size
                size += 1
            g[v] = ng
            parent[v] = par
            state[v] = OPEN
            key = ng * keep + _dist(width, v, goal)  # Euclidean heuristic
            sift_up(heap_key, heap_node, pos, i, key, v)

    if not found:
        return np.inf, expansions, np.empty(0, np.int64)
    return g[goal], expansions, trace_path(parent, goal)


@njit(cache=True, nogil=True)
def _drive_segment(state, width, a, b, corner_cutting, out, n):  # pragma: no cover - compiled
    """Append to ``out[n:]`` the cells after `a` up to `b` that a robot moving one 8-connected
    move at a time drives along the segment a-b; returns the new count.

    The supercover walk of `line_of_sight` (cells the segment crosses, in order; consecutive
    cells 4-adjacent, or diagonal where the segment passes exactly through a corner), then, from
    the left, every straight move pair (row step + column step) merged into the diagonal move
    between its ends when A*'s move rule allows it (always with `corner_cutting`; without, the
    other corner cell must be free too). On a clear segment every cell lies on the segment's
    supercover, so all are free, and in the open the count is max(|dr|, |dc|), the fewest moves.
    """
    ar = a // width
    ac = a - ar * width
    br = b // width
    bc = b - br * width
    n_r = br - ar if br >= ar else ar - br
    n_c = bc - ac if bc >= ac else ac - bc
    s_r = 1 if br >= ar else -1
    s_c = 1 if bc >= ac else -1
    r = ar
    c = ac
    i = 0
    j = 0
    pend = -1  # a cell reached by a straight move, held back until we know whether it merges
    prev = a  # the last cell written (or the segment's start)
    while i < n_r or j < n_c:
        if i >= n_r:
            c += s_c
            j += 1
        elif j >= n_c:
            r += s_r
            i += 1
        else:
            tr = (2 * i + 1) * n_c
            tc = (2 * j + 1) * n_r
            if tr < tc:
                r += s_r
                i += 1
            elif tc < tr:
                c += s_c
                j += 1
            else:
                r += s_r
                c += s_c
                i += 1
                j += 1
        v = r * width + c
        if pend >= 0:
            # prev -> pend -> v: two straight moves at right angles merge into prev -> v.
            pr = prev // width
            pc = prev - pr * width
            dr = r - pr
            dc = c - pc
            if (dr == 1 or dr == -1) and (dc == 1 or dc == -1):
                other = pr * width + c if pend == (pr + dr) * width + pc else (pr + dr) * width + pc
                if corner_cutting or state[other] != BLOCKED:
                    out[n] = v
                    n += 1
                    prev = v
                    pend = -1
                    continue
            out[n] = pend
            n += 1
            prev = pend
            pend = -1
        pr = prev // width
        pc = prev - pr * width
        if r != pr and c != pc:  # a diagonal move through a corner: never merged
            out[n] = v
            n += 1
            prev = v
        else:
            pend = v
    if pend >= 0:
        out[n] = pend
        n += 1
    return n


@njit(cache=True, nogil=True)
def drive_cells(
    state: np.ndarray, width: int, waypoints: np.ndarray, corner_cutting: bool
) -> np.ndarray:
    """The 8-connected cells (flat padded, int64) a robot drives along the polyline
    `waypoints` (flat padded, int64, each segment clear): the first waypoint, then
    `_drive_segment` for each segment (every waypoint is on the result)."""
    total = 1
    for k in range(waypoints.size - 1):
        a = waypoints[k]
        b = waypoints[k + 1]
        ar = a // width
        br = b // width
        dr = br - ar
        dc = (b - br * width) - (a - ar * width)
        total += (dr if dr >= 0 else -dr) + (dc if dc >= 0 else -dc)
    out = np.empty(total, np.int64)
    out[0] = waypoints[0]
    n = 1
    for k in range(waypoints.size - 1):
        n = _drive_segment(state, width, waypoints[k], waypoints[k + 1], corner_cutting, out, n)
    return out[:n]
