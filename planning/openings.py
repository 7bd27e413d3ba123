"""Openings: free cells of the truth that connect two free regions across a line of obstacles
(a driveway through a hedge, a gate in a fence, a side street between houses), and how many of
them a fill closes.

An opening is found with morphological closings by line segments of ``2 * radius + 1`` cells in
four orientations (rows, columns, both diagonals): each bridges the gaps shorter than the
segment between two obstacle cells on one line, which a disk cannot do for thin lines (a disk
fits beside a one-cell hedge). The cells bridged (free in the truth, obstacle after closing)
form gap components; a component is an **opening** when it touches at least two distinct free
regions of the closed map, i.e. closing it would split free space that the truth connects. A fill **closes** an opening when at least
``closed_share`` of its cells are walls for the planner (default 0.5).

Arrays are (H, W) on one grid; radii in cells.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

__all__ = ["find_openings", "OpeningScore", "score_openings"]

_EIGHT = np.ones((3, 3), bool)


def find_openings(obstacle: np.ndarray, radius: float = 10.0) -> tuple[np.ndarray, int]:
    """Truth obstacles (H, W) bool -> (opening labels (H, W) int32, 0 = none, 1..n; n).

    See the module docstring. The grid border counts as open (no obstacle beyond the map), so
    a gap at the edge of the map is not bridged by the border.
    """
    obstacle = np.asarray(obstacle, bool)
    if obstacle.ndim != 2:
        raise ValueError(f"obstacle grid must be 2-D, got shape {obstacle.shape}")
    k = int(np.floor(max(radius, 1.0)))
    n_line = 2 * k + 1
    lines = (np.ones((1, n_line), bool), np.ones((n_line, 1), bool),
             np.eye(n_line, dtype=bool), np.fliplr(np.eye(n_line, dtype=bool)))
    padded = np.pad(obstacle, k + 1, constant_values=False)
    closed = np.zeros(padded.shape, bool)
    for line in lines:
        closed |= ndimage.binary_closing(padded, structure=line)
    closed = closed[k + 1:-k - 1, k + 1:-k - 1]
    gaps = closed & ~obstacle
    regions, _ = ndimage.label(~closed, structure=_EIGHT)
    gap_lab, n_gaps = ndimage.label(gaps, structure=_EIGHT)
    out = np.zeros(obstacle.shape, np.int32)
    n = 0
    if n_gaps == 0:
        return out, 0
    slices = ndimage.find_objects(gap_lab)
    for i, sl in enumerate(slices, start=1):
        # Grow the slice by one cell to see the neighbouring regions.
        r0, r1 = max(sl[0].start - 1, 0), min(sl[0].stop + 1, obstacle.shape[0])
        c0, c1 = max(sl[1].start - 1, 0), min(sl[1].stop + 1, obstacle.shape[1])
        comp = gap_lab[r0:r1, c0:c1] == i
        ring = ndimage.binary_dilation(comp, structure=_EIGHT) & ~comp
        touched = np.unique(regions[r0:r1, c0:c1][ring])
        if np.count_nonzero(touched) >= 2:
            n += 1
            out[r0:r1, c0:c1][comp] = n
    return out, n


@dataclass(frozen=True)
class OpeningScore:
    """Openings inside a region and how a planner's walls treat them."""

    openings: int  # openings with at least one cell in the region
    cells: int  # their cells in the region
    closed: int  # openings whose region cells are >= closed_share walls
    wall_cells: int  # opening cells in the region that are walls

    @property
    def closed_share(self) -> float:
        return self.closed / self.openings if self.openings else float("nan")

    @property
    def cell_share(self) -> float:
        return self.wall_cells / self.cells if self.cells else float("nan")


def score_openings(
    labels: np.ndarray, walls: np.ndarray, region: np.ndarray, closed_share: float = 0.5
) -> OpeningScore:
    """Opening labels (``find_openings``), a planner's walls (H, W) bool and the region to
    score (H, W) bool (e.g. the inpaint mask) -> ``OpeningScore``."""
    labels = np.asarray(labels)
    walls = np.asarray(walls, bool)
    region = np.asarray(region, bool)
    inside = (labels > 0) & region
    ids = labels[inside]
    if ids.size == 0:
        return OpeningScore(0, 0, 0, 0)
    n = int(labels.max()) + 1
    total = np.bincount(ids, minlength=n)
    blocked = np.bincount(ids, weights=walls[inside].astype(float), minlength=n)
    present = total > 0
    closed = int(np.count_nonzero(blocked[present] >= closed_share * total[present]))
    return OpeningScore(int(np.count_nonzero(present)), int(ids.size), closed,
                        int(walls[inside].sum()))
