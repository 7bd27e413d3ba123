"""Geometry decides obstacles: piecewise ground planes, height above ground, and the rule that
combines the geometric obstacle / free decision with the semantic class grid (docs/ARCHITECTURE.md, *Conventions*).

Frames and units: points are (N, 3) metres in the velodyne frame (x forward, y left, z up);
grids follow ``perception.grid.GridSpec`` (``(row, col)``, image order).

**Ground** (``estimate_ground``). The BEV extent is cut into tiles of about
``tile_size_m``; each tile gets its own plane from open3d's RANSAC ``segment_plane``, fitted
only to *ground candidates*: points within ``ground_band_m`` of a robust low point (the
``patch_rank``-th lowest) of their ``patch_size_m`` patch, so walls, cars and crowns above the
ground rarely enter the fit; the RANSAC plane is then refit by least squares on its inliers. A tile plane is rejected, and the global plane (RANSAC over all
candidates) used instead, when the tile has fewer than ``min_tile_points`` candidates or
inliers, or when its normal tilts more than ``max_slope_deg`` from vertical (a wall, a car
side). Points outside the extent use the nearest tile. RANSAC is seeded
(``open3d.utility.random.seed``), runs all its iterations (``probability=1``: the early exit
depends on thread timing, which made seeded runs differ), and its input subsample is drawn by
a seeded numpy generator, so the same cloud gives the same planes.

**Cell decision** (``geometric_state``). With ``h`` the height of a point above its tile's
plane (vertical distance, metres), points with ``h >= robot_height_m`` are overhangs the robot
passes under and are ignored. A cell is

* ``OBSTACLE`` when at least ``min_obstacle_points`` of its points have
  ``obstacle_height_m < h < robot_height_m``,
* ``FREE`` when it has points below the robot height but too few above the obstacle height,
* ``UNKNOWN`` when it has no point below the robot height.

**Combination with the semantic classes** (``combine_with_classes``). The semantic grid (the
cell rule of ``perception.bev``) gives the class; geometry gives obstacle / free where the two
disagree. Cells that geometry calls ``UNKNOWN`` and cells without a class keep their class
(geometry never adds observed cells; it removes some only with ``ground_only_obstacle=
"unknown"``):

* class is an obstacle, geometry says ``FREE`` (only ground-height points: a label bled onto
  the road, a crown the robot drives under, or the foot of a wall, a low shrub or a thin pole
  whose stereo points fell to the ground) -> with ``ground_only_obstacle="unknown"`` the cell
  is left unobserved (class 0): neither side is trusted, and the inpainting network imagines
  it (``STEREO_DEFAULT_GEOMETRY``, the stereo path's setting: on the synthetic test sequence
  these cells are right about half the time either way). With ``"free"`` (the default,
  lidar) geometry wins: the most common free class
  (``perception.labels.FREE_TRAIN``) among the cell's ground-height points
  (``h <= obstacle_height_m``); if none of them carries a free class, the class of the
  nearest cell of the semantic grid holding a free class (scipy's Euclidean distance
  transform); if the grid has no free cell, ``default_free_class`` (road, 9).
* class is free, geometry says ``OBSTACLE`` (something stands there that the labels missed)
  -> the obstacle class of the cell's highest obstacle-height point
  (``obstacle_height_m < h < robot_height_m``) carrying an obstacle class; if none does,
  ``default_obstacle_class`` (building, 13: SemanticKITTI's ``other-structure`` already maps
  there, so it is the project's "some static structure" class).

The counts are returned (``Conflicts``). A cell left unknown leaves the observed set, so
the hull mask is computed on the combined classes.

**Stereo cleaning** (``clean_points``): open3d voxel down-sampling (one point per voxel at the
centroid, labelled by a vote of the original points open3d traces for the voxel),
then open3d's statistical outlier removal; labels stay aligned with the points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy import ndimage

from perception.grid import DEFAULT_GRID, GridSpec
from perception.labels import FREE_TRAIN, NUM_TRAIN, OBSTACLE_TRAIN

__all__ = [
    "GeometryConfig",
    "STEREO_GEOMETRY",
    "STEREO_DEFAULT_GEOMETRY",
    "GroundModel",
    "Conflicts",
    "GeometryResult",
    "UNKNOWN",
    "FREE",
    "OBSTACLE",
    "estimate_ground",
    "height_above_ground",
    "cell_max_height",
    "geometric_state",
    "combine_with_classes",
    "clean_points",
    "apply_geometry",
]

UNKNOWN, FREE, OBSTACLE = 0, 1, 2
"""Values of the (H, W) uint8 geometric state grid."""

GROUND_ONLY_OBSTACLE: tuple[str, ...] = ("free", "unknown")
"""Choices of ``GeometryConfig.ground_only_obstacle``."""

_Z_QUANTUM = 1e-3  # metres; heights are compared at this resolution when packed with a class
_CLASS_BITS = 5  # train ids 0..19 fit in 5 bits


@dataclass(frozen=True)
class GeometryConfig:
    """Parameters of ground estimation, the cell decision and stereo cleaning (metres)."""

    obstacle_height_m: float = 0.3
    """Points higher than this above the ground make their cell an obstacle."""
    robot_height_m: float = 2.0
    """Points at or above this height are overhangs the robot passes under: ignored."""
    min_obstacle_points: int = 1
    """Points above the obstacle height a cell needs to be an obstacle (stereo noise: 2+)."""
    tile_size_m: float = 10.0
    """Target tile edge; the extent is split into ``round(extent / tile_size_m)`` tiles."""
    max_slope_deg: float = 15.0
    """Tile planes whose normal tilts more than this from vertical are rejected."""
    min_tile_points: int = 30
    """A tile needs this many ground candidates and RANSAC inliers for its own plane."""
    distance_threshold_m: float = 0.1
    """RANSAC inlier distance to the plane."""
    ransac_iterations: int = 200
    max_ransac_points: int = 2000
    """Candidates per RANSAC fit are subsampled to this many (seeded) for speed."""
    patch_size_m: float = 2.0
    """Patch edge for the ground-candidate filter."""
    patch_rank: int = 2
    """0-based rank of the patch's reference low point (2: robust to two points under ground)."""
    ground_band_m: float = 0.4
    """Candidates lie at most this far above their patch's reference low point."""
    default_ground_z: float = -1.73
    """Horizontal ground (velodyne z) when a cloud has no usable ground at all (KITTI mount)."""
    default_free_class: int = 9
    """Free class when a cell and the whole grid offer none (road)."""
    default_obstacle_class: int = 13
    """Obstacle class when a cell's obstacle points carry none (building / other-structure)."""
    seed: int = 0
    """Seed of RANSAC and of its input subsample."""
    ground_only_obstacle: str = "free"
    """A cell whose class is an obstacle but whose points all lie at ground height: "free"
    (geometry wins: a free class) or "unknown" (left unobserved, for the network to imagine)."""
    clean: bool = False
    """Run ``clean_points`` (voxel down-sampling + statistical outlier removal) first."""
    voxel_size_m: float = 0.1
    """Voxel edge of the down-sampling (half a default BEV cell); 0 disables it."""
    outlier_neighbors: int = 20
    """Neighbours of the statistical outlier removal; 0 disables it."""
    outlier_std_ratio: float = 2.0
    """Points whose mean neighbour distance exceeds mean + ratio * std are dropped."""

    def __post_init__(self) -> None:
        if not 0 < self.obstacle_height_m < self.robot_height_m:
            raise ValueError(
                f"GeometryConfig: need 0 < obstacle_height_m ({self.obstacle_height_m}) < "
                f"robot_height_m ({self.robot_height_m})"
            )
        if self.min_obstacle_points < 1 or self.min_tile_points < 3:
            raise ValueError("GeometryConfig: min_obstacle_points >= 1, min_tile_points >= 3")
        if self.tile_size_m <= 0 or self.patch_size_m <= 0 or self.distance_threshold_m <= 0:
            raise ValueError("GeometryConfig: tile, patch and distance sizes must be > 0")
        if not 0 <= self.max_slope_deg < 90:
            raise ValueError(f"GeometryConfig.max_slope_deg must be in [0, 90), got "
                             f"{self.max_slope_deg}")
        if not (FREE_TRAIN[self.default_free_class] and OBSTACLE_TRAIN[self.default_obstacle_class]):
            raise ValueError("GeometryConfig: default_free_class must be a free class and "
                             "default_obstacle_class an obstacle class")
        if self.ground_only_obstacle not in GROUND_ONLY_OBSTACLE:
            raise ValueError(f"GeometryConfig.ground_only_obstacle must be one of "
                             f"{', '.join(GROUND_ONLY_OBSTACLE)}, got {self.ground_only_obstacle!r}")
        if self.voxel_size_m < 0 or self.outlier_neighbors < 0 or self.outlier_std_ratio <= 0:
            raise ValueError("GeometryConfig: voxel_size_m, outlier_neighbors >= 0, "
                             "outlier_std_ratio > 0")


STEREO_GEOMETRY = GeometryConfig(min_obstacle_points=2, distance_threshold_m=0.15, clean=True)
"""A starting point for stereo clouds: cleaned first, noisier ground, two points per obstacle."""

STEREO_DEFAULT_GEOMETRY = GeometryConfig(ground_only_obstacle="unknown")
"""What the stereo path uses (service, ``imagine reproduce``, ``imagine stereo-pairs``,
``imagine eval-stereo --geometry``): no cleaning (~1 s a frame), and a cell labelled obstacle
with only ground-height points stays unknown (on the synthetic test sequence, strict
confidence: own-cell mIoU 27.0 -> 30.7, obstacle accuracy 92.4 -> 96.9 %, 8 % fewer cells;
docs/RESULTS.md, *Session 9*)."""


@dataclass(frozen=True, eq=False)
class GroundModel:
    """Piecewise ground: ``planes`` (ty, tx, 4) float64 ``(a, b, c, d)`` with
    ``a x + b y + c z + d = 0`` and ``c > 0`` per tile (rejected tiles hold the global plane),
    ``fitted`` (ty, tx) bool (the tile's own RANSAC plane was kept), ``global_plane`` (4,),
    and the tiling: origin ``(x0, y0)`` metres and tile edges ``(tile_x, tile_y)`` metres."""

    planes: np.ndarray
    fitted: np.ndarray
    global_plane: np.ndarray
    x0: float
    y0: float
    tile_x: float
    tile_y: float

    def tile_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Metres -> (ty, tx) tile indices, clipped so points outside use the nearest tile."""
        ty, tx = self.planes.shape[:2]
        ix = np.clip(np.floor((np.asarray(x, np.float64) - self.x0) / self.tile_x), 0, tx - 1)
        iy = np.clip(np.floor((np.asarray(y, np.float64) - self.y0) / self.tile_y), 0, ty - 1)
        return iy.astype(np.int64), ix.astype(np.int64)

    def ground_z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground height (velodyne z, metres) under (x, y) metres, same shape as ``x``."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        iy, ix = self.tile_of(x, y)
        a, b, c, d = np.moveaxis(self.planes[iy, ix], -1, 0)
        return -(a * x + b * y + d) / c


@dataclass(frozen=True)
class Conflicts:
    """Cells where classes and geometry disagreed and the class was changed."""

    obstacle_to_free: int = 0
    """Class said obstacle, geometry free: given a free class."""
    free_to_obstacle: int = 0
    """Class said free, geometry obstacle: given an obstacle class."""
    obstacle_to_unknown: int = 0
    """Class said obstacle, geometry free, ``ground_only_obstacle="unknown"``: left unknown."""

    @property
    def total(self) -> int:
        return self.obstacle_to_free + self.free_to_obstacle + self.obstacle_to_unknown


@dataclass(frozen=True, eq=False)
class GeometryResult:
    """Output of ``apply_geometry``: ``classes`` (H, W) uint8 combined train ids, ``state``
    (H, W) uint8 (``UNKNOWN`` / ``FREE`` / ``OBSTACLE``), ``height`` (H, W) float32 metres (max
    height above ground of the cell's points below the robot height, NaN where none), the
    ``ground`` model and the ``conflicts``."""

    classes: np.ndarray
    state: np.ndarray
    height: np.ndarray
    ground: GroundModel
    conflicts: Conflicts


def _as_xyz(xyz: np.ndarray) -> np.ndarray:
    a = np.asarray(xyz)
    if a.ndim != 2 or a.shape[1] not in (3, 4):
        raise ValueError(f"points must be (N, 3) or (N, 4), got shape {a.shape}")
    return a[:, :3].astype(np.float64, copy=False)


def _plane_slope_ok(plane: np.ndarray, max_slope_deg: float) -> bool:
    n = plane[:3] / np.linalg.norm(plane[:3])
    return abs(float(n[2])) >= math.cos(math.radians(max_slope_deg))


def _normalised(plane: np.ndarray) -> np.ndarray:
    p = np.asarray(plane, np.float64).reshape(4)
    p = p / np.linalg.norm(p[:3])
    return -p if p[2] < 0 else p


def _ransac(pts: np.ndarray, cfg: GeometryConfig, rng: np.random.Generator
            ) -> tuple[np.ndarray, int] | None:
    """One seeded plane fit: (plane (4,), inlier count) or None when there are too few points."""
    if len(pts) < max(3, cfg.min_tile_points):
        return None
    if len(pts) > cfg.max_ransac_points:
        pts = pts[rng.choice(len(pts), cfg.max_ransac_points, replace=False)]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    # Seeding right before each call makes a fit independent of the fits before it.
    o3d.utility.random.seed(cfg.seed)
    # probability=1 turns off the early exit, whose timing depends on thread scheduling.
    plane, _ = pcd.segment_plane(cfg.distance_threshold_m, 3, cfg.ransac_iterations, 1.0)
    return _refit(pts, _normalised(np.asarray(plane)), cfg.distance_threshold_m)


def _refit(pts: np.ndarray, plane: np.ndarray, threshold: float, rounds: int = 5
           ) -> tuple[np.ndarray, int]:
    """Least-squares refit of a RANSAC plane on its inliers until the inlier set settles:
    a three-point hypothesis tilts with the noise of its three points, the fit to all
    inliers does not. -> (plane (4,), inlier count)."""
    inl = np.abs(pts @ plane[:3] + plane[3]) < threshold
    for _ in range(rounds):
        if inl.sum() < 3:
            break
        sel = pts[inl]
        centre = sel.mean(0)
        normal = np.linalg.svd(sel - centre, full_matrices=False)[2][-1]
        plane = _normalised(np.r_[normal, -normal @ centre])
        new = np.abs(pts @ plane[:3] + plane[3]) < threshold
        if np.array_equal(new, inl):
            break
        inl = new
    return plane, int(inl.sum())


def _ground_candidates(xyz: np.ndarray, cfg: GeometryConfig) -> np.ndarray:
    """(N,) bool: points within ``ground_band_m`` of their patch's ``patch_rank``-th lowest
    point. A local low point follows slopes and steps that a global height cut would not."""
    px = np.floor(xyz[:, 0] / cfg.patch_size_m).astype(np.int64)
    py = np.floor(xyz[:, 1] / cfg.patch_size_m).astype(np.int64)
    px -= px.min()
    py -= py.min()
    # One scalar key per patch: a 1-D unique is far cheaper than a row-wise one.
    _, patch = np.unique(px * (int(py.max()) + 1) + py, return_inverse=True)
    patch = patch.reshape(-1)
    order = np.lexsort((xyz[:, 2], patch))  # by patch, then height
    sorted_patch = patch[order]
    starts = np.flatnonzero(np.r_[True, sorted_patch[1:] != sorted_patch[:-1]])
    counts = np.diff(np.r_[starts, len(order)])
    ref_idx = order[starts + np.minimum(cfg.patch_rank, counts - 1)]
    ref_z = xyz[ref_idx, 2]  # per patch, in the order np.unique numbered them
    return xyz[:, 2] <= ref_z[patch] + cfg.ground_band_m


def estimate_ground(
    xyz: np.ndarray, grid: GridSpec = DEFAULT_GRID, config: GeometryConfig = GeometryConfig()
) -> GroundModel:
    """Piecewise-planar ground (module docstring) of a cloud (N, 3|4) metres, velodyne frame,
    tiled over ``grid``'s extent. Non-finite points are ignored."""
    pts = _as_xyz(xyz)
    pts = pts[np.isfinite(pts).all(1)]
    cfg = config
    nx = max(1, round((grid.x_max - grid.x_min) / cfg.tile_size_m))
    ny = max(1, round((grid.y_max - grid.y_min) / cfg.tile_size_m))
    tile_x, tile_y = (grid.x_max - grid.x_min) / nx, (grid.y_max - grid.y_min) / ny
    rng = np.random.default_rng(cfg.seed)
    cand = pts[_ground_candidates(pts, cfg)] if len(pts) else pts

    fit = _ransac(cand, cfg, rng)
    if fit is not None and _plane_slope_ok(fit[0], cfg.max_slope_deg):
        global_plane = fit[0]
    else:
        z0 = float(np.median(cand[:, 2])) if len(cand) else cfg.default_ground_z
        global_plane = np.array([0.0, 0.0, 1.0, -z0])

    planes = np.broadcast_to(global_plane, (ny, nx, 4)).copy()
    fitted = np.zeros((ny, nx), dtype=bool)
    model = GroundModel(planes, fitted, global_plane, grid.x_min, grid.y_min, tile_x, tile_y)
    if len(cand):
        iy, ix = model.tile_of(cand[:, 0], cand[:, 1])
        tile = iy * nx + ix
        order = np.argsort(tile, kind="stable")
        bounds = np.searchsorted(tile[order], np.arange(ny * nx + 1))
        # One open3d call per tile (a few dozen), never a loop over points.
        for t in range(ny * nx):
            sel = order[bounds[t]:bounds[t + 1]]
            fit = _ransac(cand[sel], cfg, rng)
            if fit is None:
                continue
            plane, n_in = fit
            if n_in >= cfg.min_tile_points and _plane_slope_ok(plane, cfg.max_slope_deg):
                planes[t // nx, t % nx] = plane
                fitted[t // nx, t % nx] = True
    return model


def height_above_ground(xyz: np.ndarray, ground: GroundModel) -> np.ndarray:
    """(N,) float64 metres: each point's z minus the ground height under it (vertical, not
    normal, distance: what a robot of a given height clears). NaN for non-finite points."""
    pts = _as_xyz(xyz)
    return pts[:, 2] - ground.ground_z(pts[:, 0], pts[:, 1])


def _cell_index(xyz: np.ndarray, grid: GridSpec) -> np.ndarray:
    """(N,) int64 flat cell index, -1 outside the grid or for non-finite points."""
    finite = np.isfinite(xyz[:, :2]).all(1)
    x = np.where(finite, xyz[:, 0], grid.x_min - 1.0)
    y = np.where(finite, xyz[:, 1], grid.y_min - 1.0)
    r, c = grid.xy_to_cell(x, y)
    inside = grid.contains(r, c) & finite
    return np.where(inside, r * grid.cols + c, -1)


def cell_max_height(
    xyz: np.ndarray, height: np.ndarray, grid: GridSpec = DEFAULT_GRID,
    below: float = math.inf,
) -> np.ndarray:
    """(H, W) float32 metres: the largest ``height`` (N,) of the points (N, 3) in each cell,
    counting only heights below ``below``; NaN where a cell has none."""
    pts = _as_xyz(xyz)
    h = np.asarray(height, np.float64)
    flat = _cell_index(pts, grid)
    ok = (flat >= 0) & (h < below)  # NaN heights fail the comparison
    best = np.full(grid.rows * grid.cols, -np.inf)
    np.maximum.at(best, flat[ok], h[ok])
    best[np.isneginf(best)] = np.nan
    return best.reshape(grid.shape).astype(np.float32)


def geometric_state(
    xyz: np.ndarray, height: np.ndarray, grid: GridSpec = DEFAULT_GRID,
    config: GeometryConfig = GeometryConfig(),
) -> np.ndarray:
    """(H, W) uint8 ``UNKNOWN`` / ``FREE`` / ``OBSTACLE`` per cell from points (N, 3) and their
    heights above ground (N,) metres (the cell decision of the module docstring)."""
    pts = _as_xyz(xyz)
    h = np.asarray(height, np.float64)
    flat = _cell_index(pts, grid)
    n = grid.rows * grid.cols
    below = (flat >= 0) & (h < config.robot_height_m)
    seen = np.bincount(flat[below], minlength=n) > 0
    tall = below & (h > config.obstacle_height_m)
    n_tall = np.bincount(flat[tall], minlength=n)
    state = np.full(n, UNKNOWN, np.uint8)
    state[seen] = FREE
    state[n_tall >= config.min_obstacle_points] = OBSTACLE
    return state.reshape(grid.shape)


def combine_with_classes(
    classes: np.ndarray,
    state: np.ndarray,
    xyz: np.ndarray,
    train: np.ndarray,
    height: np.ndarray,
    grid: GridSpec = DEFAULT_GRID,
    config: GeometryConfig = GeometryConfig(),
) -> tuple[np.ndarray, Conflicts]:
    """Semantic grid (H, W) uint8 + geometric state (H, W) + the labelled points (N, 3), train
    ids (N,) and heights (N,) metres -> (combined (H, W) uint8 classes, ``Conflicts``) by the
    rule of the module docstring. ``classes`` is not modified."""
    classes = np.asarray(classes, np.uint8)
    state = np.asarray(state)
    if classes.shape != grid.shape or state.shape != grid.shape:
        raise ValueError(f"classes {classes.shape} / state {state.shape} do not match grid "
                         f"{grid.shape}")
    pts = _as_xyz(xyz)
    train = np.asarray(train, np.int64)
    h = np.asarray(height, np.float64)
    if train.shape != (len(pts),) or h.shape != (len(pts),):
        raise ValueError(f"train {train.shape} and height {h.shape} must be ({len(pts)},)")
    out = classes.copy()
    known = classes > 0
    to_free = known & OBSTACLE_TRAIN[classes] & (state == FREE)
    to_obst = known & FREE_TRAIN[classes] & (state == OBSTACLE)
    flat = _cell_index(pts, grid)
    n = grid.rows * grid.cols

    if config.ground_only_obstacle == "unknown":
        out[to_free] = 0
        dropped, to_free = to_free, np.zeros_like(to_free)
    else:
        dropped = np.zeros_like(to_free)

    if to_free.any():
        ground_pts = (flat >= 0) & (h <= config.obstacle_height_m) & FREE_TRAIN[train]
        votes = np.bincount(flat[ground_pts] * NUM_TRAIN + train[ground_pts],
                            minlength=n * NUM_TRAIN).reshape(n, NUM_TRAIN)
        has_vote = votes.sum(1) > 0
        majority = votes.argmax(1).astype(np.uint8)  # ties go to the lower train id
        free_cells = FREE_TRAIN[classes]
        if free_cells.any():
            # Nearest free-class cell of the semantic grid: the road or terrain around the cell.
            _, (ri, ci) = ndimage.distance_transform_edt(~free_cells, return_indices=True)
            nearest = classes[ri, ci].reshape(-1)
        else:
            nearest = np.full(n, config.default_free_class, np.uint8)
        fill = np.where(has_vote, majority, nearest).reshape(grid.shape)
        out[to_free] = fill[to_free]

    if to_obst.any():
        tall = ((flat >= 0) & (h > config.obstacle_height_m) & (h < config.robot_height_m)
                & OBSTACLE_TRAIN[train])
        zq = np.floor((h[tall] - config.obstacle_height_m) / _Z_QUANTUM).astype(np.int64)
        key = (zq << _CLASS_BITS) | train[tall]
        best = np.full(n, -1, np.int64)
        np.maximum.at(best, flat[tall], key)
        fill = np.where(best >= 0, best & ((1 << _CLASS_BITS) - 1),
                        config.default_obstacle_class).astype(np.uint8).reshape(grid.shape)
        out[to_obst] = fill[to_obst]

    return out, Conflicts(int(to_free.sum()), int(to_obst.sum()), int(dropped.sum()))


def clean_points(
    xyz: np.ndarray, train: np.ndarray, config: GeometryConfig = GeometryConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """Stereo cleaning: (N, 3) metres + (N,) train ids -> (M, 3) float32 + (M,) uint8.

    open3d voxel down-sampling (``voxel_size_m``; each output point is its voxel's centroid and
    takes the most common train id among the up to eight original points open3d traces per
    voxel, ``cubic_id``; ties to the lower id), then open3d's
    statistical outlier removal (``outlier_neighbors``, ``outlier_std_ratio``). Non-finite points
    are dropped first. Either step is skipped when its parameter is 0.
    """
    pts = _as_xyz(xyz)
    lab = np.asarray(train)
    if lab.shape != (len(pts),):
        raise ValueError(f"train ids have shape {lab.shape}, expected ({len(pts)},)")
    finite = np.isfinite(pts).all(1)
    pts, lab = pts[finite], lab[finite].astype(np.int64)
    if len(pts) == 0:
        return pts.astype(np.float32), lab.astype(np.uint8)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if config.voxel_size_m > 0:
        pcd, cubic_id, _ = pcd.voxel_down_sample_and_trace(
            config.voxel_size_m, pcd.get_min_bound(), pcd.get_max_bound(), False)
        # cubic_id (M, 8): up to eight original indices per voxel (-1 = none). Voting over
        # them stays in numpy; the full per-voxel index lists are Python lists (~0.5 s/300k).
        ids = np.asarray(cubic_id, np.int64)
        voxel = np.broadcast_to(np.arange(len(ids))[:, None], ids.shape)
        valid = ids >= 0
        votes = np.bincount(voxel[valid] * NUM_TRAIN + lab[ids[valid]],
                            minlength=len(ids) * NUM_TRAIN)
        lab = votes.reshape(len(ids), NUM_TRAIN).argmax(1)
    if config.outlier_neighbors > 0 and len(pcd.points) > config.outlier_neighbors:
        pcd, kept = pcd.remove_statistical_outlier(config.outlier_neighbors,
                                                   config.outlier_std_ratio)
        lab = lab[np.asarray(kept, np.int64)]
    return np.asarray(pcd.points, np.float32), lab.astype(np.uint8)


def apply_geometry(
    xyz: np.ndarray,
    train: np.ndarray,
    classes: np.ndarray,
    grid: GridSpec = DEFAULT_GRID,
    config: GeometryConfig = GeometryConfig(),
) -> GeometryResult:
    """Ground, heights, cell decision and combination in one call: labelled points (N, 3)
    metres + train ids (N,) (the points the semantic grid was built from, before its height
    ceiling) and the semantic grid (H, W) uint8 -> ``GeometryResult``. Cleaning is not applied
    here (``clean_points`` changes the points the semantic grid needs too)."""
    pts = _as_xyz(xyz)
    ground = estimate_ground(pts, grid, config)
    h = height_above_ground(pts, ground)
    state = geometric_state(pts, h, grid, config)
    combined, conflicts = combine_with_classes(classes, state, pts, train, h, grid, config)
    return GeometryResult(
        classes=combined,
        state=state,
        height=cell_max_height(pts, h, grid, below=config.robot_height_m),
        ground=ground,
        conflicts=conflicts,
    )
