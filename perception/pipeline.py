"""The shared stages from sensor input to a semantic BEV (docs/ARCHITECTURE.md, *Data flow*).

One function per arrow; the service, the CLI and the evaluation call these and nothing else::

    stereo_disparity(left, right, method)        -> disparity (H, W) float32 px, NaN invalid
    pixel_labels(left, labels)                   -> train ids (H, W) uint8 per pixel
    stereo_to_points(left, right, calib, ...)    -> SemanticPoints (velodyne frame)
    lidar_to_points(points, train_labels)        -> SemanticPoints
    fuse_lidar_with_image(points, image_labels, calib) -> train ids (N,) per point
    points_to_bev_map(sem_points, calib, image_size, grid, config) -> Bev
    points_to_bev_map_with_geometry(..., geometry) -> GeometryBev (Bev + ground, conflicts)
    stereo_to_bev(left, right, calib, ...)       -> Bev   (the three stereo stages in a row)

Conventions: images are (H, W, 3) uint8 RGB, rectified, left = image_2; points are metres in
the velodyne frame (x forward, y left, z up); labels are SemanticKITTI train ids (0 = none,
dropped by the BEV stage). No stage knows where its input came from: stereo points and lidar
points meet in ``SemanticPoints`` and go through the same ``points_to_bev_map``.

``geometry`` (off by default): a ``perception.geometry.GeometryConfig`` makes height above the
estimated ground decide obstacle / free where points exist, the classes refining it (the rule
is in ``perception.geometry``); ``points_to_bev_map_with_geometry`` also returns the conflicts.

``disparity`` choices: ``"sgbm"`` (OpenCV SGBM with the tuned ``SgbmConfig`` defaults), an
``SgbmConfig``, a loaded ``PSMNet``, any callable ``(left, right) -> disparity``, or a
precomputed (H, W) disparity array. ``labels`` choices: an (H, W) array of per-pixel train ids
(e.g. sent by a client), any segmenter callable (``perception.segmentation.segmenter.Segmenter``
wraps this project's 20-class model or a 19-class Cityscapes one), or None for the shipped
default segmenter (``weights/segmenter.pt``, loaded once; a clear error when it is missing).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, TypeAlias

import numpy as np

from perception.bev import (
    Bev,
    BevConfig,
    camera_view_cells,
    hull_mask,
    points_in_view,
    points_to_bev,
    scan_to_bev,
)
from perception.geometry import GeometryConfig, GeometryResult, apply_geometry, clean_points
from perception.grid import DEFAULT_GRID, GridSpec
from perception.io.calib import Calib
from perception.labels import NUM_TRAIN
from perception.segmentation.segmenter import SegmenterLike, default_segmenter
from perception.stereo.points import DEFAULT_MAX_DEPTH, DEFAULT_MIN_DEPTH, disparity_to_points
from perception.stereo.psmnet import PSMNet, psmnet_disparity
from perception.stereo.sgbm import SgbmConfig, sgbm_disparity

__all__ = [
    "SemanticPoints",
    "DisparitySource",
    "LabelSource",
    "stereo_disparity",
    "pixel_labels",
    "stereo_to_points",
    "lidar_to_points",
    "fuse_lidar_with_image",
    "points_to_bev_map",
    "GeometryBev",
    "points_to_bev_map_with_geometry",
    "stereo_to_bev",
    "StereoMask",
    "stereo_extent",
]

DisparitySource: TypeAlias = (
    Literal["sgbm"] | SgbmConfig | PSMNet | Callable[[np.ndarray, np.ndarray], np.ndarray]
    | np.ndarray
)
LabelSource: TypeAlias = np.ndarray | SegmenterLike | None
StereoMask: TypeAlias = Literal["hull", "view"]


@dataclass(frozen=True, eq=False)
class SemanticPoints:
    """Labelled points: ``xyz`` (N, 3) float32 metres, velodyne frame; ``train`` (N,) uint8
    SemanticKITTI train ids (0 = unlabelled, dropped when the BEV is built)."""

    xyz: np.ndarray
    train: np.ndarray

    def __post_init__(self) -> None:
        xyz = np.asarray(self.xyz)
        train = np.asarray(self.train)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise ValueError(f"SemanticPoints.xyz must be (N, 3), got shape {xyz.shape}")
        if train.shape != (len(xyz),):
            raise ValueError(f"SemanticPoints.train must be ({len(xyz)},), got {train.shape}")
        if train.size and (int(train.min()) < 0 or int(train.max()) >= NUM_TRAIN):
            raise ValueError(f"SemanticPoints.train must hold train ids 0..{NUM_TRAIN - 1}")
        object.__setattr__(self, "xyz", np.ascontiguousarray(xyz, dtype=np.float32))
        object.__setattr__(self, "train", np.ascontiguousarray(train, dtype=np.uint8))

    def __len__(self) -> int:
        return len(self.xyz)


def _check_image(img: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"{name} image must be (H, W, 3) uint8 RGB, got {a.dtype} {a.shape}")
    return a


def stereo_disparity(left: np.ndarray, right: np.ndarray,
                     method: DisparitySource = "sgbm") -> np.ndarray:
    """Left-image disparity (H, W) float32 in pixels (NaN = no match) of a rectified pair
    (H, W, 3) uint8 RGB, by ``method`` (module docstring)."""
    left, right = _check_image(left, "left"), _check_image(right, "right")
    if left.shape != right.shape:
        raise ValueError(f"left and right images differ in size: {left.shape} vs {right.shape}")
    if isinstance(method, np.ndarray):
        disp = method
    elif isinstance(method, str):
        if method != "sgbm":
            raise ValueError(f"disparity must be 'sgbm', an SgbmConfig, a PSMNet, a callable or "
                             f"an array, got {method!r}")
        disp = sgbm_disparity(left, right)
    elif isinstance(method, SgbmConfig):
        disp = sgbm_disparity(left, right, method)
    elif isinstance(method, PSMNet):
        disp = psmnet_disparity(method, left, right)
    elif callable(method):
        disp = method(left, right)
    else:
        raise ValueError(f"disparity: unsupported source {type(method).__name__}")
    disp = np.asarray(disp, dtype=np.float32)
    if disp.shape != left.shape[:2]:
        raise ValueError(f"disparity has shape {disp.shape}, the images are {left.shape[:2]}")
    return disp


def pixel_labels(left: np.ndarray, labels: LabelSource = None) -> np.ndarray:
    """Per-pixel train ids (H, W) uint8 of the left image: ``labels`` as given (an array), or
    from a segmenter (``None`` = the shipped default segmenter)."""
    left = _check_image(left, "left")
    if labels is None:
        labels = default_segmenter()
    if not isinstance(labels, np.ndarray):
        if not callable(labels):
            raise ValueError(f"labels: expected a train-id array or a segmenter, got "
                             f"{type(labels).__name__}")
        labels = labels(left)
    out = np.asarray(labels)
    if out.shape != left.shape[:2]:
        raise ValueError(f"labels have shape {out.shape}, the left image is {left.shape[:2]}")
    if out.size and (int(out.min()) < 0 or int(out.max()) >= NUM_TRAIN):
        raise ValueError(f"labels must be train ids 0..{NUM_TRAIN - 1}, got values up to "
                         f"{int(out.max())}")
    return out.astype(np.uint8, copy=False)


def stereo_to_points(
    left: np.ndarray,
    right: np.ndarray,
    calib: Calib,
    *,
    disparity: DisparitySource = "sgbm",
    labels: LabelSource = None,
    max_depth: float = DEFAULT_MAX_DEPTH,
    min_depth: float = DEFAULT_MIN_DEPTH,
) -> SemanticPoints:
    """A rectified colour pair (image_2, image_3) -> labelled points in the velodyne frame.

    Each left pixel with a valid disparity, a depth in [min_depth, max_depth] m (why 35 m:
    ``perception.stereo.points``) and a non-zero label becomes one point carrying its
    pixel's train id. ``disparity`` / ``labels``: see the module docstring.
    """
    disp = stereo_disparity(left, right, disparity)
    pix = pixel_labels(left, labels)
    xyz, index = disparity_to_points(disp, calib, max_depth=max_depth, min_depth=min_depth,
                                     valid=pix > 0)
    return SemanticPoints(xyz, pix.reshape(-1)[index])


def lidar_to_points(points: np.ndarray, train_labels: np.ndarray) -> SemanticPoints:
    """A scan (N, 3|4) (x, y, z[, remission], metres, velodyne frame) and its per-point train
    ids (N,) -> ``SemanticPoints``. Raw ``.label`` values go through
    ``perception.labels.raw_to_train`` first (which drops moving objects)."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"points must be (N, 3) or (N, 4), got shape {pts.shape}")
    train = np.asarray(train_labels)
    if train.shape != (len(pts),):
        raise ValueError(f"train labels have shape {train.shape}, the scan has {len(pts)} points")
    return SemanticPoints(pts[:, :3], train)


def fuse_lidar_with_image(points: np.ndarray, image_labels: np.ndarray, calib: Calib,
                          cam: int = 2, min_depth: float = 0.1) -> np.ndarray:
    """Camera-lidar fusion: each point (N, 3|4) takes the train id of the pixel of camera
    ``cam``'s label image (H, W) it projects into (``P_cam . Tr . X``, pixel centres at integer
    (u, v), so the pixel is (round(v), round(u))). Points behind the camera (depth <=
    ``min_depth`` m) or outside the image get 0. -> (N,) uint8 train ids."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"points must be (N, 3) or (N, 4), got shape {pts.shape}")
    lab = np.asarray(image_labels)
    if lab.ndim != 2:
        raise ValueError(f"image labels must be (H, W) train ids, got shape {lab.shape}")
    h, w = lab.shape
    uv, depth = calib.project(pts[:, :3], cam=cam)
    ok = depth > min_depth  # uv is NaN exactly where depth <= 0
    u = np.full(len(pts), -1, np.int64)
    v = np.full(len(pts), -1, np.int64)
    u[ok] = np.rint(uv[ok, 0]).astype(np.int64)
    v[ok] = np.rint(uv[ok, 1]).astype(np.int64)
    ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.zeros(len(pts), np.uint8)
    out[ok] = lab[v[ok], u[ok]]
    return out


def points_to_bev_map(
    sem_points: SemanticPoints,
    calib: Calib,
    image_size: tuple[int, int],
    grid: GridSpec = DEFAULT_GRID,
    config: BevConfig = BevConfig(),
    geometry: GeometryConfig | None = None,
    extent: np.ndarray | None = None,
) -> Bev:
    """Labelled points -> ``Bev``: keep the points in image_2's view (``image_size`` = (W, H)),
    bin them by the cell rule of ``perception.bev`` (highest labelled point below the ceiling)
    and mask the unknown cells inside the convex hull (``perception.bev.scan_to_bev``).
    With ``geometry``, ``points_to_bev_map_with_geometry(...).bev``. ``extent`` (H, W) bool
    widens the hull (``perception.bev.hull_mask``; e.g. ``camera_view_cells``)."""
    if geometry is None:
        bev = scan_to_bev(sem_points.xyz, sem_points.train, calib, image_size, grid, config)
        if extent is None:
            return bev
        return Bev(classes=bev.classes, mask=hull_mask(bev.classes, extent), grid=grid)
    return points_to_bev_map_with_geometry(sem_points, calib, image_size, grid, config,
                                           geometry, extent).bev


@dataclass(frozen=True, eq=False)
class GeometryBev:
    """``bev``: the map with geometry applied; ``geometry``: ground model, per-cell state and
    heights, and the class/geometry ``conflicts`` (``perception.geometry.GeometryResult``)."""

    bev: Bev
    geometry: GeometryResult

    @property
    def conflicts(self) -> dict[str, int]:
        c = self.geometry.conflicts
        return {"obstacle_to_free": c.obstacle_to_free, "free_to_obstacle": c.free_to_obstacle,
                "obstacle_to_unknown": c.obstacle_to_unknown}


def points_to_bev_map_with_geometry(
    sem_points: SemanticPoints,
    calib: Calib,
    image_size: tuple[int, int],
    grid: GridSpec = DEFAULT_GRID,
    config: BevConfig = BevConfig(),
    geometry: GeometryConfig = GeometryConfig(),
    extent: np.ndarray | None = None,
) -> GeometryBev:
    """``points_to_bev_map`` with geometry deciding obstacles (``perception.geometry``).

    The points in image_2's view are cleaned first when ``geometry.clean``; the semantic grid
    is the usual cell rule; ground and heights use the same labelled points with the same
    outlier cuts except the height ceiling ``config.z_max`` (the robot height takes its place),
    so geometry never sees a moving object the classes dropped. The hull mask is computed on
    the combined classes (geometry adds no observed cell; with
    ``geometry.ground_only_obstacle="unknown"`` it removes some), widened by ``extent``.
    """
    xyz, train = sem_points.xyz, sem_points.train
    fov = points_in_view(xyz, calib, image_size, config.view)
    xyz, train = xyz[fov], train[fov]
    if geometry.clean:
        xyz, train = clean_points(xyz, train, geometry)
    classes = points_to_bev(xyz, train, grid, config)
    x, y, z = (xyz[:, i].astype(np.float64) for i in range(3))
    rng2 = x * x + y * y + z * z
    keep = ((train > 0) & (z >= config.z_min) & (rng2 >= config.min_range**2)
            & (rng2 <= config.max_range**2))
    result = apply_geometry(xyz[keep], train[keep], classes, grid, geometry)
    bev = Bev(classes=result.classes, mask=hull_mask(result.classes, extent), grid=grid)
    return GeometryBev(bev=bev, geometry=result)


def stereo_to_bev(
    left: np.ndarray,
    right: np.ndarray,
    calib: Calib,
    *,
    disparity: DisparitySource = "sgbm",
    labels: LabelSource = None,
    grid: GridSpec = DEFAULT_GRID,
    config: BevConfig = BevConfig(),
    max_depth: float = DEFAULT_MAX_DEPTH,
    geometry: GeometryConfig | None = None,
    mask: StereoMask = "hull",
) -> Bev:
    """``stereo_to_points`` then ``points_to_bev_map`` with the left image's size (and
    ``geometry``, off by default; ``perception.geometry.STEREO_DEFAULT_GEOMETRY`` is what the
    service uses for stereo).
    ``mask``: "hull" (the method's: the hull of the observed cells) or "view" (that hull
    widened by the camera's field of view, ``stereo_extent``)."""
    pts = stereo_to_points(left, right, calib, disparity=disparity, labels=labels,
                           max_depth=max_depth)
    h, w = np.asarray(left).shape[:2]
    return points_to_bev_map(pts, calib, (w, h), grid, config, geometry,
                             stereo_extent(mask, calib, (w, h), grid))


def stereo_extent(mask: StereoMask, calib: Calib, image_size: tuple[int, int],
                  grid: GridSpec = DEFAULT_GRID) -> np.ndarray | None:
    """The ``extent`` of a stereo map's inpainting mask: None for "hull"; for "view" the
    camera's field of view over the whole grid (``perception.bev.camera_view_cells``).

    Why "view": a camera looks at every cell of its view, but stereo depth is trusted only to
    ~28 m (``perception.stereo.confidence``) and only where it matches, so the hull of the
    trusted points covers a quarter of the view (17 % of the grid on the synthetic test
    sequence, the view 70 %; its mask 9 %, a lidar scan's 34 %). The view's other cells are
    neither observed nor free: they are imagined, beliefs the planner prices rather than walls
    (docs/RESULTS.md, *Session 8: a stereo map imagines the camera's whole view*)."""
    if mask == "hull":
        return None
    if mask == "view":
        return camera_view_cells(calib, image_size, grid)
    raise ValueError(f"stereo mask must be 'hull' or 'view', got {mask!r}")
