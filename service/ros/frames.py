"""Frames of synchronised messages -> the pipeline's input -> a plan -> the grids ROS gets.

The node and the bag replay share all of this, so both give the same result for the same
messages:

* ``DecodeConfig`` says which input is used (lidar or stereo), where labels come from and the
  calibration's velodyne -> camera transform; ``roles()`` lists the synchronised roles;
* ``FrameAssembler`` pairs the roles' messages by stamp (``service.ros.sync``) into ``Frame``s;
* ``decode_frame`` turns a frame into ``planning.pipeline.LidarInput`` / ``StereoInput``
  (``FrameError`` naming the role for a bad message);
* ``plan_frame`` calls ``planning.pipeline.plan`` and derives the published layers
  (``grid_layers``): the observed map, the completed map (``service.schemas.occupancy_values``,
  the HTTP ``occupancy``) and the obstacle probability, all (H, W) int8 in ROS order.

Roles: ``cloud`` (PointCloud2), ``left`` / ``right`` (rectified colour Images), ``labels`` (a
per-pixel class-id Image of the left view), ``left_info`` / ``right_info`` (CameraInfo).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

from perception.errors import InputError
from perception.grid import DEFAULT_GRID, GridSpec
from perception.io import Calib, kitti_image_size, nominal_kitti_calib, validate_calib
from perception.labels import NUM_TRAIN, looks_like_train_ids, raw_to_train
from planning.belief import DEFAULT_TRUST, Footprint, TrustConfig, observed_obstacles
from planning.pipeline import (
    LidarInput,
    Models,
    PlanOutcome,
    PlanQuery,
    SensorInput,
    StereoInput,
    Timer,
    UnknownMode,
    plan,
)
from service.ros.messages import (
    calib_from_projections,
    camera_info_projection,
    cloud_to_arrays,
    image_to_ids,
    image_to_rgb,
    stamp_ns,
)
from service.ros.sync import StampMatcher
from service.schemas import occupancy_values, ros_rows

__all__ = [
    "InputKind",
    "LidarLabels",
    "LabelIds",
    "DecodeConfig",
    "Frame",
    "FrameError",
    "FrameAssembler",
    "ids_to_train",
    "decode_frame",
    "PlanSettings",
    "FrameResult",
    "grid_layers",
    "plan_frame",
    "goal_problem",
    "NOMINAL_VELO_TO_CAMERA",
]

NOMINAL_VELO_TO_CAMERA: np.ndarray = np.array(nominal_kitti_calib().Tr, np.float64)
"""The nominal KITTI mount (velodyne -> rectified cam0, 3 x 4), ``perception.io.nominal_kitti_calib``."""


class InputKind(StrEnum):
    LIDAR = "lidar"
    STEREO = "stereo"


class LidarLabels(StrEnum):
    """Where a lidar point's class comes from."""

    FIELD = "field"  # a per-point label field of the PointCloud2
    IMAGE = "image"  # a labels Image of the left camera (fusion by projection)
    SEGMENT = "segment"  # the left colour Image through the segmentation model, then fusion


class LabelIds(StrEnum):
    """What label values are: SemanticKITTI raw ids, train ids 0..19, or guessed."""

    AUTO = "auto"
    RAW = "raw"
    TRAIN = "train"


class FrameError(ValueError):
    """A message of a frame cannot be used; ``role`` says which (cloud, left, right, ...)."""

    def __init__(self, role: str, reason: str) -> None:
        super().__init__(reason)
        self.role = role
        self.reason = reason


@dataclass(frozen=True)
class DecodeConfig:
    """How frames are built and decoded.

    input: ``lidar`` or ``stereo``. lidar_labels: ``field`` (per-point ``label_field``),
    ``image`` (the ``labels`` Image) or ``segment`` (the ``left`` Image and the segmenter).
    stereo_labels: stereo frames carry a ``labels`` Image (else the segmenter labels the left
    image). ids: label values are raw SemanticKITTI ids, train ids or ``auto`` (guessed as the
    HTTP service does). velo_to_camera: (3, 4) velodyne -> the rectified frame that the left
    CameraInfo's P projects from (KITTI: cam0). sync_camera_info: CameraInfo messages are
    matched by stamp like the images (else the latest one received is used).
    """

    input: InputKind = InputKind.LIDAR
    lidar_labels: LidarLabels = LidarLabels.FIELD
    label_field: str = "label"
    ids: LabelIds = LabelIds.AUTO
    stereo_labels: bool = False
    velo_to_camera: np.ndarray = field(default_factory=lambda: NOMINAL_VELO_TO_CAMERA.copy())
    sync_camera_info: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "input", InputKind(self.input))
        object.__setattr__(self, "lidar_labels", LidarLabels(self.lidar_labels))
        object.__setattr__(self, "ids", LabelIds(self.ids))
        tr = np.asarray(self.velo_to_camera, np.float64)
        if tr.size != 12 or not np.all(np.isfinite(tr)):
            raise ValueError(
                f"velo_to_camera must be 12 finite numbers (3 x 4 row-major), got {tr.size}"
            )
        tr = tr.reshape(3, 4)
        r = tr[:, :3]
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-2) or np.linalg.det(r) <= 0:
            raise ValueError("velo_to_camera: its 3 x 3 part is not a rotation")
        object.__setattr__(self, "velo_to_camera", tr)
        if not self.label_field:
            raise ValueError("label_field must not be empty")

    @property
    def trigger(self) -> str:
        """The role whose stamp and frame id a frame's outputs carry."""
        return "cloud" if self.input is InputKind.LIDAR else "left"

    def info_roles(self) -> tuple[str, ...]:
        """The CameraInfo roles a frame needs."""
        if self.input is InputKind.STEREO:
            return ("left_info", "right_info")
        return () if self.lidar_labels is LidarLabels.FIELD else ("left_info",)

    def image_roles(self) -> tuple[str, ...]:
        """The message roles matched by stamp, besides the camera infos."""
        if self.input is InputKind.STEREO:
            return ("left", "right", "labels") if self.stereo_labels else ("left", "right")
        return {
            LidarLabels.FIELD: ("cloud",),
            LidarLabels.IMAGE: ("cloud", "labels"),
            LidarLabels.SEGMENT: ("cloud", "left"),
        }[self.lidar_labels]

    def roles(self) -> tuple[str, ...]:
        """Every role a frame needs (synchronised or latest)."""
        return self.image_roles() + self.info_roles()

    def synced_roles(self) -> tuple[str, ...]:
        return self.image_roles() + (self.info_roles() if self.sync_camera_info else ())


@dataclass(frozen=True)
class Frame:
    """One frame's messages by role; ``stamp_ns`` and ``frame_id`` are the trigger's."""

    stamp_ns: int
    frame_id: str
    msgs: dict[str, Any]


class FrameAssembler:
    """Messages by role in, complete ``Frame``s out (exact or approximate stamps)."""

    def __init__(self, cfg: DecodeConfig, slop_ns: int = 0, queue_size: int = 10) -> None:
        self.cfg = cfg
        self.matcher = StampMatcher(cfg.synced_roles(), slop_ns, queue_size)
        self.latest: dict[str, Any] = {}

    def push(self, role: str, msg: Any) -> list[Frame]:
        """Add one message; return the frames it completed. Camera infos that are not synced
        are kept as the latest and complete nothing."""
        if role in self.cfg.info_roles() and not self.cfg.sync_camera_info:
            self.latest[role] = msg
            return []
        if role not in self.matcher.keys:
            raise KeyError(f"role {role!r} is not part of this input ({', '.join(self.cfg.roles())})")
        frames = []
        for match in self.matcher.push(role, stamp_ns(msg.header), msg):
            msgs = dict(self.latest)
            msgs.update(match)
            trig = msgs[self.cfg.trigger]
            frames.append(Frame(stamp_ns(trig.header), str(trig.header.frame_id), msgs))
        return frames


def ids_to_train(ids: np.ndarray, kind: LabelIds, what: str,
                 notes: list[str] | None = None) -> np.ndarray:
    """Label values (any int array) -> train ids uint8 (0 = none). ``raw``: SemanticKITTI raw
    ids (instance bits stripped, moving classes dropped); ``train``: the lower 16 bits must be
    0..19;
    ``auto``: train ids when ``perception.labels.looks_like_train_ids`` says so (with a note),
    else raw."""
    a = np.asarray(ids)
    if kind is LabelIds.AUTO:
        kind = LabelIds.TRAIN if looks_like_train_ids(a) else LabelIds.RAW
        if kind is LabelIds.TRAIN and notes is not None:
            notes.append(f"{what} hold learning ids 0..19, not raw SemanticKITTI ids: read them "
                         "as learning (train) ids")
    if kind is LabelIds.TRAIN:
        sem = a.astype(np.int64) & 0xFFFF  # the upper 16 bits may carry an instance id
        if sem.size and int(sem.max()) >= NUM_TRAIN:
            raise ValueError(f"{what} hold values up to {int(sem.max())}, not train ids "
                             f"0..{NUM_TRAIN - 1} (set label_ids to raw or auto)")
        return sem.astype(np.uint8)
    return raw_to_train(a.astype(np.uint32))


def _labels_note(train: np.ndarray, what: str, notes: list[str]) -> None:
    share = float(np.mean(train == 0)) if train.size else 1.0
    if share > 0.5:
        notes.append(f"{100 * share:.0f} % of the {what} carry no usable class (unlabelled, "
                     "moving or unknown ids) and were dropped")


def _decode(role: str, fn: Any, *args: Any) -> Any:
    try:
        return fn(*args)
    except (ValueError, InputError) as exc:
        raise FrameError(role, str(exc)) from None


def _camera(frame: Frame, role: str) -> tuple[np.ndarray, tuple[int, int]]:
    msg = frame.msgs.get(role)
    if msg is None:
        raise FrameError(role, "no CameraInfo received yet")
    return _decode(role, camera_info_projection, msg, "CameraInfo")


def decode_frame(frame: Frame, cfg: DecodeConfig,
                 notes: list[str] | None = None) -> SensorInput:
    """A complete frame -> ``LidarInput`` or ``StereoInput`` (``DecodeConfig`` semantics).

    Lidar with a label field uses the nominal KITTI camera (``nominal_kitti_calib``'s P2, P3,
    image size) with ``velo_to_camera`` for the camera-view filter; with a camera, the left
    CameraInfo's P and size. FrameError(role, reason) for a message that cannot be used."""
    notes = [] if notes is None else notes
    if cfg.input is InputKind.STEREO:
        left = _decode("left", image_to_rgb, frame.msgs["left"], "left")
        right = _decode("right", image_to_rgb, frame.msgs["right"], "right")
        if left.shape != right.shape:
            raise FrameError("right", f"right image is {right.shape[1]}x{right.shape[0]} px, "
                                      f"the left one {left.shape[1]}x{left.shape[0]}")
        lp, lsize = _camera(frame, "left_info")
        rp, _ = _camera(frame, "right_info")
        if lsize != (left.shape[1], left.shape[0]):
            raise FrameError("left_info", f"CameraInfo is for {lsize[0]}x{lsize[1]} px images, "
                                          f"the left image is {left.shape[1]}x{left.shape[0]}")
        calib = calib_from_projections(lp, rp, cfg.velo_to_camera)
        _decode("right_info", validate_calib, calib, "camera_info")
        pixel = None
        if cfg.stereo_labels:
            pixel = _pixel_train(frame, cfg, left.shape[:2], notes)
        return StereoInput(left=left, right=right, pixel_train=pixel, calib=calib)

    cloud = frame.msgs["cloud"]
    want = cfg.label_field if cfg.lidar_labels is LidarLabels.FIELD else None
    points, raw, dropped = _decode("cloud", cloud_to_arrays, cloud, want)
    if len(points) == 0:
        raise FrameError("cloud", "PointCloud2 has no points with finite x, y, z")
    if dropped:
        notes.append(f"{dropped} point(s) with NaN or inf coordinates were dropped")
    if cfg.lidar_labels is LidarLabels.FIELD:
        if raw is None:
            have = ", ".join(str(f.name) for f in cloud.fields)
            raise FrameError("cloud", f"PointCloud2 has no '{cfg.label_field}' field (fields: "
                                      f"{have}); set label_field, or take labels from a camera "
                                      "(lidar_labels image or segment)")
        train = _decode("cloud", ids_to_train, raw, cfg.ids, "PointCloud2 labels", notes)
        _labels_note(train, "cloud's points", notes)
        nominal = nominal_kitti_calib()
        calib = Calib(P0=nominal.P0, P1=nominal.P1, P2=nominal.P2, P3=nominal.P3,
                      Tr=cfg.velo_to_camera)
        return LidarInput(points=points, point_train=train, left=None, pixel_train=None,
                          calib=calib, image_size=kitti_image_size(calib.focal))
    lp, size = _camera(frame, "left_info")
    calib = calib_from_projections(lp, None, cfg.velo_to_camera)
    hw = (size[1], size[0])
    left = pixel = None
    if cfg.lidar_labels is LidarLabels.IMAGE:
        pixel = _pixel_train(frame, cfg, hw, notes)
    else:
        left = _decode("left", image_to_rgb, frame.msgs["left"], "left")
        if left.shape[:2] != hw:
            raise FrameError("left", f"left image is {left.shape[1]}x{left.shape[0]} px, its "
                                     f"CameraInfo says {size[0]}x{size[1]}")
    return LidarInput(points=points, point_train=None, left=left, pixel_train=pixel,
                      calib=calib, image_size=size)


def _pixel_train(frame: Frame, cfg: DecodeConfig, hw: tuple[int, int],
                 notes: list[str]) -> np.ndarray:
    ids = _decode("labels", image_to_ids, frame.msgs["labels"], "labels")
    if ids.shape != hw:
        raise FrameError("labels", f"labels image is {ids.shape[1]}x{ids.shape[0]} px, the "
                                   f"camera's images are {hw[1]}x{hw[0]}")
    train = _decode("labels", ids_to_train, ids, cfg.ids, "labels image's pixels", notes)
    _labels_note(train, "labels image's pixels", notes)
    return train


# -- planning ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlanSettings:
    """How every frame is planned (``planning.pipeline.PlanQuery`` less the goal)."""

    unknown: UnknownMode = UnknownMode.INPAINT
    trust: TrustConfig = DEFAULT_TRUST
    footprint: Footprint = Footprint()
    corner_cutting: bool = True
    grid: GridSpec = DEFAULT_GRID


@dataclass(eq=False)
class FrameResult:
    """One frame's plan and its layers, (H, W) int8 in ROS order (row 0 at y_min).

    observed: 100 observed obstacle, 0 observed free, -1 not observed. completed: the HTTP
    ``occupancy`` values (100 lethal, 0 free, 1..99 imagined = round(99 p), -1 unknown).
    probability: round(100 p) of the obstacle probability, -1 where unknown. path_xy: (K, 2)
    cell centres in metres (grid frame) from start to goal, None without a goal or a path.
    has_goal: a goal was asked for (publish a Path, empty when there is none); goal_error: why
    that goal could not be planned to (the maps were then made without it).
    """

    outcome: PlanOutcome
    observed: np.ndarray
    completed: np.ndarray
    probability: np.ndarray
    path_xy: np.ndarray | None
    has_goal: bool
    goal_error: str | None = None


def grid_layers(out: PlanOutcome) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(observed, completed, probability) of a plan, (H, W) int8 in ROS order (``FrameResult``)."""
    observed = np.full(out.grid.shape, -1, np.int8)
    observed[out.input_classes > 0] = 0
    observed[observed_obstacles(out.input_classes)] = 100
    p = np.asarray(out.obstacle_prob, np.float64)
    prob = np.full(out.grid.shape, -1, np.int8)
    ok = np.isfinite(p)
    prob[ok] = np.clip(np.rint(100.0 * p[ok]), 0, 100).astype(np.int8)
    return ros_rows(observed), ros_rows(occupancy_values(out)), ros_rows(prob)


def goal_problem(grid: GridSpec, xy: tuple[float, float]) -> str | None:
    """Why a goal (metres, grid frame) cannot be planned to, or None: outside the grid."""
    if not (math.isfinite(xy[0]) and math.isfinite(xy[1])):
        return f"goal ({xy[0]}, {xy[1]}) is not finite"
    r, c = grid.xy_to_cell(np.array(xy[0]), np.array(xy[1]))
    if not bool(grid.contains(r, c)):
        return (f"goal ({xy[0]:g}, {xy[1]:g}) m lies outside the grid (x in [{grid.x_min:g}, "
                f"{grid.x_max:g}), y in [{grid.y_min:g}, {grid.y_max:g}) m)")
    return None


def plan_frame(inp: SensorInput, goal: tuple[float, float] | None, models: Models,
               settings: PlanSettings, notes: list[str] | None = None,
               timer: Timer | None = None) -> FrameResult:
    """``planning.pipeline.plan`` on one decoded frame and its layers. Without a goal the maps
    are still computed (planned to the sensor's own cell) and ``path_xy`` is None; a goal that
    ``plan`` refuses (outside the grid, on an observed obstacle) gives the maps without it and
    the reason in ``goal_error``. Raises what ``plan`` raises otherwise (``InputError``,
    ``ModelUnavailable``)."""
    notes = list(notes or [])
    goal_error = None
    if goal is not None:
        goal_error = goal_problem(settings.grid, goal)
    try:
        out = _plan(inp, None if goal_error else goal, models, settings, notes, timer)
    except InputError as exc:
        if exc.field != "goal" or goal is None:
            raise
        goal_error = f"goal {exc.reason}"
        out = _plan(inp, None, models, settings, notes, timer)
    observed, completed, prob = grid_layers(out)
    path_xy = None
    if goal is not None and goal_error is None and out.path is not None:
        cells = np.asarray(out.path, np.int64).reshape(-1, 2)
        xs, ys = settings.grid.cell_to_xy(cells[:, 0], cells[:, 1])
        path_xy = np.column_stack([xs, ys])
    return FrameResult(out, observed, completed, prob, path_xy, goal is not None, goal_error)


def _plan(inp: SensorInput, goal: tuple[float, float] | None, models: Models,
          settings: PlanSettings, notes: list[str], timer: Timer | None) -> PlanOutcome:
    query = PlanQuery(goal=goal if goal is not None else (0.0, 0.0), unknown=settings.unknown,
                      trust=settings.trust, footprint=settings.footprint,
                      corner_cutting=settings.corner_cutting)
    more = [] if goal is not None else ["no goal: maps only"]
    return plan(inp, query, models, settings.grid, timer, notes + more)
