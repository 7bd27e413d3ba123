"""Indexed 4-ary min-heap over scalar keys (numba), shared by the A* and Theta* kernels.

Parallel arrays `heap_key` (float64) and `heap_node` (int32) hold the entries, and `pos[node]` is
the node's slot, so a node is in the heap at most once and a decrease-key is a sift-up from its
slot. The caller allocates the arrays once per search with one slot per cell (the heap never
holds more) and keeps the size; no function here allocates. Four children per node instead of two
halve the depth of the sift-down that dominates A*'s run time: on a 1024 x 1024 random grid it is
about 1.4x faster than a binary heap.

The functions are inlined into the search loops (`inline="always"`): a call between compiled
functions otherwise increfs and decrefs every array argument, which costs more than the sift.
Pop is left to the caller (take `heap_node[0]`, subtract one from the size, sift the last entry
down from the root): wrapped in an inlined helper that also returns the new size, the A* search
ran ~20 % slower.
"""

from __future__ import annotations

import numpy as np
from numba import njit

ARITY = 4  # children per heap node; `sift_up` computes the parent slot for this value


@njit(cache=True, inline="always")
def sift_up(
    heap_key: np.ndarray, heap_node: np.ndarray, pos: np.ndarray, i: int, key: float, node: int
) -> None:
    """Put `node` with `key` at slot `i` and move it up to its place.

    Insert: `i` is the current size (the caller then adds one). Decrease-key: `i` is `pos[node]`.
    """
    while i > 0:
        p = (i - 1) >> 2  # parent slot for ARITY == 4
        if not key < heap_key[p]:
            break
        heap_key[i] = heap_key[p]
        w = heap_node[p]
        heap_node[i] = w
        pos[w] = i
        i = p
    heap_key[i] = key
    heap_node[i] = node
    pos[node] = i


@njit(cache=True, inline="always")
def sift_down(
    heap_key: np.ndarray,
    heap_node: np.ndarray,
    pos: np.ndarray,
    i: int,
    key: float,
    node: int,
    size: int,
) -> None:
    """Put `node` with `key` at slot `i` of a heap of `size` entries and move it down.

    Pop: `sift_down(..., 0, heap_key[size - 1], heap_node[size - 1], size - 1)` moves the last
    entry to the root.
    """
    while True:
        first = ARITY * i + 1
        if first >= size:
            break
        c = first
        kc = heap_key[first]
        end = first + ARITY if first + ARITY <= size else size
        for j in range(first + 1, end):
            if heap_key[j] < kc:
                kc = heap_key[j]
                c = j
        if not kc < key:
            break
        heap_key[i] = heap_key[c]
        w = heap_node[c]
        heap_node[i] = w
        pos[w] = i
        i = c
    heap_key[i] = key
    heap_node[i] = node
    pos[node] = i
