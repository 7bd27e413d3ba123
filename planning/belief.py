"""Beliefs, not facts: where every cell's state came from, and the trust-aware cost model.

A completed map mixes what the sensor saw with what the inpainting network guessed. This
module keeps them apart and turns them into what a planner needs:

* ``CellSource`` per cell: observed free / observed obstacle (the sensor saw it), imagined
  free / imagined obstacle (a mask cell the network filled; its argmax decides which), or
  unknown (outside the hull: nothing seen, nothing imagined).
* ``TrustConfig`` + ``trust_costs``: **only observed obstacles are lethal**. Imagined cells get
  a finite cost that rises with their obstacle probability (``1 + lam * p``, the log-odds
  form ``1 + lam * -log(1 - p)``, or the hinge ``1 + lam * max(0, 2p - 1)``, which leaves
  likely-free cells at 1 as the argmax map does); observed free and unknown cells cost 1. Optionally imagined
  cells whose (calibrated) probability is at least ``lethal_p`` are lethal too, a choice the
  user makes knowingly: without it the planner on ``(lethal, cost)`` finds a path whenever the
  optimistic map (unknown = free, observed obstacles only) has one, because both block exactly
  the same cells.
* ``Footprint`` + ``inflate``: a circular robot with Nav2 inflation-layer semantics. Cells
  within the inscribed radius of a lethal cell are lethal (the robot's centre cannot go
  there); beyond it the cost decays as ``weight * exp(-scaling * (d - inscribed))`` out to the
  inflation radius. Imagined costs are spread over the inscribed disk (a robot centred on a
  cell overlaps every cell within its radius and pays the dearest). The guarantee above then
  holds against the optimistic map inflated by the same footprint.

Arrays are (H, W) on one grid, in the BEV image order of ``perception.grid`` (row 0 = y_max);
distances in metres where a name ends in ``_m``, else cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum, StrEnum

import numpy as np
from scipy import ndimage

from perception.labels import NUM_TRAIN, OBSTACLE_TRAIN

__all__ = [
    "CellSource",
    "SOURCE_NAMES",
    "CostKind",
    "TrustConfig",
    "DEFAULT_TRUST",
    "Footprint",
    "cell_sources",
    "observed_obstacles",
    "trust_costs",
    "inflate",
    "disk",
]


class CellSource(IntEnum):
    """Where a cell's state came from (uint8 values of the ``source`` layer)."""

    UNKNOWN = 0  # outside the hull: not observed and not imagined
    OBSERVED_FREE = 1
    OBSERVED_OBSTACLE = 2
    IMAGINED_FREE = 3  # filled by the network, argmax a free class
    IMAGINED_OBSTACLE = 4  # filled by the network, argmax an obstacle class


SOURCE_NAMES: dict[int, str] = {s.value: s.name.lower() for s in CellSource}


class CostKind(StrEnum):
    LINEAR = "linear"  # 1 + lam * p
    LOGODDS = "logodds"  # 1 + lam * -log(1 - p), p clipped below 1 - 1e-3
    HINGE = "hinge"  # 1 + lam * max(0, 2p - 1): free below p = 0.5, like the argmax map


def _check_classes(name: str, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2 or a.dtype.kind not in "iu":
        raise ValueError(f"{name} must be a 2-D integer train-id grid, got {a.dtype} {a.shape}")
    if a.size and (int(a.min()) < 0 or int(a.max()) >= NUM_TRAIN):
        raise ValueError(f"{name} holds ids outside 0..{NUM_TRAIN - 1}")
    return a.astype(np.intp, copy=False)


def cell_sources(input_classes: np.ndarray, completed_classes: np.ndarray) -> np.ndarray:
    """Train ids before (H, W) and after (H, W) completion -> ``CellSource`` (H, W) uint8.

    A cell with a class in the input is observed; a cell unknown in the input but classed after
    completion is imagined; a cell unknown in both is unknown. ``completed_classes`` equal to
    the input (no inpainting) gives no imagined cells.
    """
    before = _check_classes("input classes", input_classes)
    after = _check_classes("completed classes", completed_classes)
    if before.shape != after.shape:
        raise ValueError(f"input {before.shape} and completed {after.shape} grids differ")
    src = np.zeros(before.shape, np.uint8)
    seen = before > 0
    imagined = ~seen & (after > 0)
    obst_in = OBSTACLE_TRAIN[before]
    obst_out = OBSTACLE_TRAIN[after]
    src[seen & ~obst_in] = CellSource.OBSERVED_FREE
    src[seen & obst_in] = CellSource.OBSERVED_OBSTACLE
    src[imagined & ~obst_out] = CellSource.IMAGINED_FREE
    src[imagined & obst_out] = CellSource.IMAGINED_OBSTACLE
    return src


def observed_obstacles(input_classes: np.ndarray) -> np.ndarray:
    """(H, W) bool: cells the sensor saw as an obstacle class."""
    c = _check_classes("input classes", input_classes)
    return OBSTACLE_TRAIN[c] & (c > 0)


@dataclass(frozen=True)
class TrustConfig:
    """The trust-aware cost model (module docstring).

    lam: extra cost per unit of obstacle probability (linear) or of -log(1 - p) (log-odds).
    kind: ``linear``, ``logodds`` or ``hinge``.
    lethal_p: None (default): imagined cells are never lethal. A number in (0, 1]: imagined
        cells whose obstacle probability is at least this are lethal too (use it only with
        calibrated probabilities; it gives up the reachability guarantee).
    """

    lam: float = 8.0
    kind: CostKind = CostKind.LINEAR
    lethal_p: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lam) and self.lam >= 0):
            raise ValueError(f"lambda must be a finite number >= 0, got {self.lam}")
        object.__setattr__(self, "kind", CostKind(self.kind))
        if self.lethal_p is not None and not (0.0 < float(self.lethal_p) <= 1.0):
            raise ValueError(f"lethal_p must be in (0, 1] or None, got {self.lethal_p}")

    def cost_of(self, p: np.ndarray) -> np.ndarray:
        """Obstacle probability (any shape) in [0, 1] -> cost >= 1 (float64)."""
        p = np.clip(np.asarray(p, np.float64), 0.0, 1.0)
        if self.kind is CostKind.LINEAR:
            return 1.0 + self.lam * p
        if self.kind is CostKind.HINGE:
            return 1.0 + self.lam * np.maximum(0.0, 2.0 * p - 1.0)
        return 1.0 - self.lam * np.log1p(-np.minimum(p, 1.0 - 1e-3))


DEFAULT_TRUST = TrustConfig(lam=2.0, kind=CostKind.LOGODDS)
"""The default cost model of imagined cells (service, benches): ``1 + 2 * -log(1 - p)``. Chosen
on the training scenes of ``imagine reproduce``'s cost-model search under both truths (voxel and
complete world) as the best sum of relative path steps (docs/RESULTS.md, *Trust-aware
planning*): a stronger trust (lambda 8-64) pays on the voxel truth and loses on the world truth."""


def trust_costs(
    source: np.ndarray, obstacle_prob: np.ndarray, config: TrustConfig = TrustConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """Cell sources (H, W) uint8 and obstacle probability (H, W) float (NaN allowed off the
    imagined cells) -> (lethal (H, W) bool, cost (H, W) float64 >= 1, 1 on lethal cells).

    Lethal: observed obstacles, plus imagined cells with ``p >= lethal_p`` when that is set.
    Cost: ``config.cost_of(p)`` on imagined cells (NaN p counts as 0.5), 1 elsewhere.
    """
    src = np.asarray(source)
    p = np.asarray(obstacle_prob, np.float64)
    if src.shape != p.shape or src.ndim != 2:
        raise ValueError(f"source {src.shape} and probability {p.shape} must be equal 2-D grids")
    imagined = (src == CellSource.IMAGINED_FREE) | (src == CellSource.IMAGINED_OBSTACLE)
    pi = np.where(np.isnan(p), 0.5, p)
    if imagined.any():
        lo, hi = float(pi[imagined].min()), float(pi[imagined].max())
        if lo < -1e-6 or hi > 1 + 1e-6:
            raise ValueError(f"obstacle probability must lie in [0, 1], got [{lo:.3g}, {hi:.3g}]")
    lethal = src == CellSource.OBSERVED_OBSTACLE
    if config.lethal_p is not None:
        lethal = lethal | (imagined & (pi >= float(config.lethal_p)))
    cost = np.ones(src.shape, np.float64)
    cost[imagined] = config.cost_of(pi[imagined])
    cost[lethal] = 1.0
    return lethal, cost


def disk(radius_cells: float) -> np.ndarray:
    """Boolean disk footprint (2k+1, 2k+1), k = floor(radius): cells within ``radius_cells``
    (Euclidean, centre to centre) of the middle one."""
    k = int(math.floor(max(0.0, radius_cells) + 1e-9))
    off = np.arange(-k, k + 1)
    return (off[:, None] ** 2 + off[None, :] ** 2) <= radius_cells**2 + 1e-9


@dataclass(frozen=True)
class Footprint:
    """A circular robot and its inflation (Nav2 inflation-layer semantics), metres.

    robot_radius_m: inscribed radius; cells whose centre lies within it of a lethal cell's
        centre become lethal. 0 (default): a point robot, the method's model.
    inflation_radius_m: the decaying cost reaches this far from lethal cells (<= robot radius:
        no decaying cost).
    cost_scaling: Nav2's ``cost_scaling_factor`` (1/m): cost = ``weight * exp(-cost_scaling *
        (d - robot_radius))`` for robot_radius < d <= inflation_radius.
    weight: the extra cost just outside the inscribed radius (Nav2's 252 scaled to our costs,
        which start at 1).
    """

    robot_radius_m: float = 0.0
    inflation_radius_m: float = 0.0
    cost_scaling: float = 3.0
    weight: float = 4.0

    def __post_init__(self) -> None:
        for name in ("robot_radius_m", "inflation_radius_m", "cost_scaling", "weight"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v}")

    @property
    def is_point(self) -> bool:
        return self.robot_radius_m <= 0 and self.inflation_radius_m <= 0


def inflate(
    lethal: np.ndarray, cost: np.ndarray, footprint: Footprint, resolution: float
) -> tuple[np.ndarray, np.ndarray]:
    """Apply ``footprint`` to a (lethal (H, W) bool, cost (H, W) float >= 1) pair on cells of
    ``resolution`` metres -> a new (lethal, cost) pair (see ``Footprint``)."""
    lethal = np.asarray(lethal, bool)
    cost = np.asarray(cost, np.float64)
    if footprint.is_point:
        return lethal.copy(), cost.copy()
    r_in = footprint.robot_radius_m / resolution
    r_out = max(footprint.inflation_radius_m, footprint.robot_radius_m) / resolution
    if lethal.any():
        dist = ndimage.distance_transform_edt(~lethal)  # cells to the nearest lethal centre
    else:
        dist = np.full(lethal.shape, np.inf)
    new_lethal = dist <= r_in + 1e-9
    new_cost = cost
    if r_in >= 1.0:
        # The robot overlaps every cell within its radius: it pays the dearest belief there.
        new_cost = ndimage.grey_dilation(cost, footprint=disk(r_in), mode="nearest")
    band = ~new_lethal & (dist <= r_out + 1e-9)
    if band.any() and footprint.weight > 0:
        extra = footprint.weight * np.exp(
            -footprint.cost_scaling * (dist[band] - r_in) * resolution
        )
        new_cost = new_cost.copy()
        new_cost[band] += extra
    new_cost = np.array(new_cost, np.float64, copy=True)
    new_cost[new_lethal] = 1.0
    return new_lethal, new_cost
