"""The built-in demo: a small synthetic street scene made in code, what a sensor would see of it,
and a simple fill of the rest, so ``imagine eval-planning --demo`` runs with no files.

The scene (train ids, default 175 x 145 cells of ~0.23 m, the method's planning grid; forward
is to the right, the sensor at the middle of the left edge):

* a main road from the sensor to the right edge, a four-way intersection, a cross street to the
  top and one to the bottom that bends off to the right edge; sidewalks along all of them;
* buildings lining the upper-left block with a narrow alley between them that is closed by a
  wall a few metres in, a backyard behind them reachable only from the cross street: the dead
  end hidden behind a corner that tempts an optimistic planner;
* a park below the main road: terrain, trees (vegetation, trunks) behind a fence with a gate;
* parked cars along the curbs (they hide what is behind them), poles and a traffic sign.

Maps:

* ``gt``: the complete scene.
* ``input``: what the sensor sees. A camera wedge 82 degrees wide opening to the right; a cell
  is seen if a ray from the sensor reaches it before the first obstacle (so only the fronts of
  walls, fences and cars show, with gaps behind them); ground cells also need a lidar ring: a
  64-beam lidar 1.73 m up with beams every 0.4 degrees down to -24.9 degrees hits the ground on
  rings that thin out beyond ~10 m and never nearer than ~3.7 m. Everything else is unknown (0).
* ``nearest``: the input with the unknown cells inside the convex hull of the observed cells
  filled by the nearest observed label (``nearest_label_fill``): a simple baseline, not the
  learned inpainting. Unknown cells outside the hull stay unknown.

Everything is deterministic (no randomness). Geometry is laid out on the 175 x 145 reference
grid and scaled to the requested shape.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from perception.bev import hull_mask
from perception.labels import FREE_TRAIN, OBSTACLE_TRAIN
from planning.simulate import visible_mask

__all__ = ["DemoScene", "make_demo", "nearest_label_fill", "DEMO_SHAPE", "DEMO_CELL_M"]

DEMO_SHAPE = (175, 145)
DEMO_CELL_M = 0.23  # metres per cell at DEMO_SHAPE (the method: 700 x 580 px at 25%)

# Train ids used below.
CAR, ROAD, PARKING, SIDEWALK, OTHER_GROUND = 1, 9, 10, 11, 12
BUILDING, FENCE, VEGETATION, TRUNK, TERRAIN, POLE, SIGN = 13, 14, 15, 16, 17, 18, 19


@dataclass(frozen=True)
class DemoScene:
    """The demo's maps, all (rows, cols) uint8 train ids, and the sensor cell (row, col)."""

    gt: np.ndarray
    input: np.ndarray
    mask: np.ndarray  # (rows, cols) bool: unknown cells of ``input`` inside its hull
    nearest: np.ndarray
    sensor: tuple[int, int]

    def maps(self) -> dict[str, np.ndarray]:
        """The belief maps of the demo table, by column name (GT is separate)."""
        return {"input": self.input, "nearest-fill": self.nearest}


def nearest_label_fill(classes: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Fill the cells of ``mask`` (H, W) bool with the label of the nearest observed cell
    (``classes`` > 0, Euclidean distance in cells) -> (H, W) uint8. Other cells are unchanged."""
    classes = np.asarray(classes)
    observed = classes > 0
    if not observed.any():
        return classes.copy()
    _, (ri, ci) = ndimage.distance_transform_edt(~observed, return_indices=True)
    out = classes.copy()
    out[mask] = classes[ri[mask], ci[mask]]
    return out


class _Canvas:
    """Draws on a train-id grid in reference-grid coordinates (row, col on 175 x 145)."""

    def __init__(self, shape: tuple[int, int]) -> None:
        self.grid = np.full(shape, TERRAIN, np.uint8)
        self.sy = shape[0] / DEMO_SHAPE[0]
        self.sx = shape[1] / DEMO_SHAPE[1]

    def _pts(self, rc: Sequence[tuple[float, float]]) -> np.ndarray:
        # cv2 takes (x, y) = (col, row) integer points; the shift keeps sub-cell precision.
        return np.array([[c * self.sx * 16, r * self.sy * 16] for r, c in rc], np.int32)

    def rect(self, r0: float, r1: float, c0: float, c1: float, label: int) -> None:
        """Cells with r0 <= row < r1 and c0 <= col < c1 (reference coordinates)."""
        rows, cols = self.grid.shape
        a, b = round(r0 * self.sy), round(r1 * self.sy)
        c, d = round(c0 * self.sx), round(c1 * self.sx)
        self.grid[max(a, 0) : min(max(b, a + 1), rows), max(c, 0) : min(max(d, c + 1), cols)] = (
            label
        )

    def street(self, rc: Sequence[tuple[float, float]], width: float, label: int) -> None:
        t = max(1, round(width * (self.sx + self.sy) / 2))
        cv2.polylines(self.grid, [self._pts(rc)], False, int(label), t, cv2.LINE_8, shift=4)

    def disc(self, r: float, c: float, radius: float, label: int) -> None:
        rad = max(1, round(radius * (self.sx + self.sy) / 2 * 16))
        centre = (round(c * self.sx * 16), round(r * self.sy * 16))
        cv2.circle(self.grid, centre, rad, int(label), -1, cv2.LINE_8, shift=4)


# Street centre lines (reference cells) and widths: main road, cross street up, cross street
# down bending right.
_MAIN = [(87, -10), (87, 155)]
_UP = [(87, 108), (-10, 108)]
_DOWN = [(87, 108), (126, 108), (139, 115), (147, 128), (150, 155)]
_ROAD_W, _WALK = 26, 9


def _scene(shape: tuple[int, int]) -> np.ndarray:
    cv = _Canvas(shape)
    # Upper-left block: backyard (terrain, hedge, trees) behind two buildings with an alley.
    cv.rect(0, 4, 0, 84, VEGETATION)  # hedge along the top edge
    for c in (12, 30, 52, 70):
        cv.disc(11, c, 3.5, VEGETATION)
    cv.rect(20, 70, 0, 38, BUILDING)  # B1 (the street clips its front)
    cv.rect(20, 70, 46, 100, BUILDING)  # B2
    cv.rect(34, 37, 38, 46, BUILDING)  # the wall closing the alley: the hidden dead end
    # Upper-right block: a hedge with gaps in front of a building.
    cv.rect(0, 70, 131, 145, BUILDING)
    for r0 in (6, 26, 46):
        cv.rect(r0, r0 + 14, 124, 131, VEGETATION)
    # Between the main road's right arm and the bending street: a building.
    cv.rect(104, 140, 118, 145, BUILDING)
    # Below the bend: buildings along the bottom edge.
    cv.rect(163, 175, 96, 145, BUILDING)
    # Park: fence with a gate along the main road and along the cross street, trees inside.
    cv.rect(110, 112, 0, 86, FENCE)
    cv.rect(110, 112, 50, 60, TERRAIN)  # the gate
    cv.rect(110, 175, 84, 86, FENCE)
    cv.rect(112, 175, 52, 58, OTHER_GROUND)  # a footpath from the gate
    for r, c, rad in ((126, 14, 7), (150, 30, 9), (133, 72, 6), (160, 70, 7), (124, 36, 4)):
        cv.disc(r, c, rad, VEGETATION)
        cv.disc(r, c, 1, TRUNK)
    cv.rect(140, 150, 0, 22, PARKING)  # a car park in the park's corner
    # Sidewalks, then roads over them (streets clip the blocks).
    for line in (_MAIN, _UP, _DOWN):
        cv.street(line, _ROAD_W + 2 * _WALK, SIDEWALK)
    for line in (_MAIN, _UP, _DOWN):
        cv.street(line, _ROAD_W, ROAD)
    # Parked cars (about 1.6 x 4.1 m) along the curbs.
    for c0 in (16, 42, 68):
        cv.rect(93, 99, c0, c0 + 18, CAR)
    cv.rect(75, 81, 56, 74, CAR)
    for r0 in (16, 40):
        cv.rect(r0, r0 + 18, 96, 102, CAR)
    cv.rect(100, 106, 126, 144, CAR)
    # Street furniture at the intersection corners.
    for r, c in ((64, 92), (109, 92), (64, 125)):
        cv.rect(r, r + 1, c, c + 1, POLE)
    cv.rect(109, 110, 126, 127, SIGN)
    return cv.grid


def _lidar_ground_mask(shape: tuple[int, int], sensor: tuple[int, int], cell_m: float):
    """Cells (H, W) bool on a ring where a 64-beam lidar 1.73 m up meets flat ground."""
    height = 1.73
    angles = np.deg2rad(np.arange(1, 63) * 0.4)  # 0.4 .. 24.8 degrees below horizontal
    rings = height / np.tan(angles)  # metres, far to near
    rr, cc = np.indices(shape)
    d = np.hypot(rr - sensor[0], cc - sensor[1]) * cell_m
    gap = np.abs(d[..., None] - rings[None, None, :]).min(-1)
    return (gap <= 0.6 * cell_m) & (d >= rings.min() - 0.6 * cell_m)


def make_demo(shape: tuple[int, int] = DEMO_SHAPE, fov_deg: float = 82.0) -> DemoScene:
    """Build the demo scene at ``shape`` (rows, cols): ground truth, sensor view, nearest fill."""
    rows, cols = int(shape[0]), int(shape[1])
    if rows < 32 or cols < 32:
        raise ValueError(f"demo shape must be at least 32 x 32, got {shape}")
    gt = _scene((rows, cols))
    sensor = (rows // 2, 0)
    cell_m = DEMO_CELL_M * DEMO_SHAPE[1] / cols
    occupied = OBSTACLE_TRAIN[gt]
    reach = math.ceil(math.hypot(rows, cols)) + 1
    seen = visible_mask(occupied, sensor, reach)
    rr, cc = np.indices((rows, cols))
    bearing = np.degrees(np.arctan2(rr - sensor[0], cc - sensor[1]))
    seen &= np.abs(bearing) <= fov_deg / 2
    ground = FREE_TRAIN[gt]
    seen &= ~ground | _lidar_ground_mask((rows, cols), sensor, cell_m)
    inp = np.where(seen, gt, 0).astype(np.uint8)
    mask = hull_mask(inp)
    nearest = nearest_label_fill(inp, mask)
    return DemoScene(gt=gt, input=inp, mask=mask, nearest=nearest, sensor=sensor)
