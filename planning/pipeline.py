"""Decoded sensor input -> semantic BEV -> completed BEV -> path: the one pipeline that the HTTP
service, the CLI, the batch tools and the ROS node all call.

Every stage is a library call (the shared stages of ``perception.pipeline``, the inpainter,
``planning.belief``, ``planning.astar``); this module only wires them together, times them, and
turns planning problems the caller caused (start outside the grid, goal inside a wall) into
``perception.errors.InputError``; a model the input needs but that is not loaded is
``ModelUnavailable``; a passed deadline is ``DeadlineExceeded``. Nothing here knows HTTP.

The unknown policies, as the planner sees cells without an observation:

* ``inpaint`` (default): the inpainter fills the cells inside the hull. The result is a belief,
  not an observation (``planning.belief``): only observed obstacles are lethal; an imagined
  cell costs more the likelier it is an obstacle (``DEFAULT_TRUST``), so the planner finds a
  path whenever
  ``unknown=free`` does. Optionally (``lethal_confidence``) imagined cells at least that likely
  to be obstacles are lethal too, which gives that guarantee up. Cells outside the hull are
  free, as the method's planner drove through grey space too.
* ``free``: every unknown cell is free (the optimistic baseline).
* ``occupied``: every unknown cell is an obstacle (the pessimistic one).

A robot footprint (``planning.belief.Footprint``) inflates the lethal cells the same way under
every policy. Cells in user-facing text are ROS (row, col): ``row = floor((y - y_min) / res)``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Any, Literal

import numpy as np

from perception.bev import hull_mask
from perception.errors import DeadlineExceeded, InputError, ModelUnavailable
from perception.geometry import STEREO_DEFAULT_GEOMETRY, GeometryConfig
from perception.grid import DEFAULT_GRID, GridSpec
from perception.io import Calib
from perception.labels import OBSTACLE_TRAIN, TRAIN_NAMES
from perception.pipeline import (
    DisparitySource,
    SemanticPoints,
    StereoMask,
    fuse_lidar_with_image,
    lidar_to_points,
    pixel_labels,
    points_to_bev_map,
    points_to_bev_map_with_geometry,
    stereo_disparity,
    stereo_extent,
    stereo_to_points,
)
from perception.segmentation.segmenter import SegmenterLike
from perception.stereo.confidence import (
    STRICT_CONFIDENCE,
    StereoConfidence,
    confident_disparity,
    segment_with_probability,
)
from planning.astar import astar
from planning.belief import (
    DEFAULT_TRUST,
    CellSource,
    Footprint,
    TrustConfig,
    cell_sources,
    inflate,
    observed_obstacles,
    trust_costs,
)

__all__ = [
    "DEFAULT_TRUST",
    "UnknownMode",
    "StereoInput",
    "LidarInput",
    "BevInput",
    "PlanQuery",
    "PlanOutcome",
    "Models",
    "Timer",
    "DeadlineExceeded",
    "build_bev",
    "plan",
    "path_length_m",
]


class UnknownMode(StrEnum):
    """How cells the sensor did not see are treated (module docstring)."""

    INPAINT = "inpaint"
    FREE = "free"
    OCCUPIED = "occupied"


@dataclass(frozen=True, eq=False)
class StereoInput:
    """A rectified colour pair (H, W, 3) uint8 RGB and optional per-pixel train ids (H, W)."""

    left: np.ndarray
    right: np.ndarray
    pixel_train: np.ndarray | None
    calib: Calib


@dataclass(frozen=True, eq=False)
class LidarInput:
    """A scan (N, 4) float32 with per-point train ids (N,), or a left image to take them from.

    ``pixel_train`` (H, W) are the left image's per-pixel train ids (from the client or from
    the segmentation model); ``image_size`` (W, H) is image_2's, for the camera-FOV filter.
    """

    points: np.ndarray
    point_train: np.ndarray | None
    left: np.ndarray | None
    pixel_train: np.ndarray | None
    calib: Calib
    image_size: tuple[int, int]


@dataclass(frozen=True, eq=False)
class BevInput:
    """A BEV given directly: train ids (H, W) uint8 and the inpaint mask (H, W) bool."""

    classes: np.ndarray
    mask: np.ndarray


SensorInput = StereoInput | LidarInput | BevInput
InputKind = Literal["stereo", "lidar", "bev"]
_INPUT_KINDS: dict[type, InputKind] = {StereoInput: "stereo", LidarInput: "lidar", BevInput: "bev"}


@dataclass(frozen=True)
class PlanQuery:
    """Where and how to plan: metres in the velodyne frame; ``start=None`` means the sensor
    (0, 0). ``trust`` prices imagined cells (unknown=inpaint); ``footprint`` is the robot."""

    goal: tuple[float, float]
    start: tuple[float, float] | None = None
    unknown: UnknownMode = UnknownMode.INPAINT
    trust: TrustConfig = DEFAULT_TRUST
    footprint: Footprint = Footprint()
    corner_cutting: bool = True


@dataclass
class Models:
    """What the service loaded at start-up. A missing model carries the reason it is missing.

    inpainter: callable ``(classes, mask) -> result`` with ``.classes``, ``.obstacle_prob``,
        attributes ``name`` and ``version``.
    segmenter: ``rgb (H, W, 3) uint8 -> train ids (H, W) uint8`` (a ``Segmenter``).
    stereo: how disparity is computed, any ``perception.pipeline.stereo_disparity`` method.
    stereo_confidence: which disparity pixels become points (``perception.stereo.confidence``:
        left-right consistency, depth error, disparity edges, and in the default strict mode
        the segmenter's probability >= 0.7); None keeps every matched pixel. On the synthetic
        test sequence the checks raised the segmenter map's obstacle accuracy and mIoU
        (docs/RESULTS.md, *Stereo confidence*); with the view mask the dropped cells are
        imagined and planning keeps its gain (*Session 8*).
    stereo_mask: the cells a stereo map imagines: "view" (default) the camera's whole field of
        view over the grid, "hull" the method's hull of the observed cells
        (``perception.pipeline.stereo_extent``; docs/RESULTS.md, *Session 8: a stereo map
        imagines the camera's whole view*).
    """

    inpainter: Any | None = None
    inpainter_error: str | None = "not loaded"
    segmenter: SegmenterLike | None = None
    segmenter_error: str | None = "not loaded"
    stereo: DisparitySource | None = None
    stereo_error: str | None = "not loaded"
    stereo_confidence: StereoConfidence | None = STRICT_CONFIDENCE
    stereo_mask: StereoMask = "view"
    geometry: str = "auto"  # "auto" (with segmenter labels), "on" or "off"


class Timer:
    """Wall-clock milliseconds per named stage (``with timer("bev"): ...``).

    With a ``deadline`` (``time.monotonic()`` seconds), a stage that would start after it
    raises ``DeadlineExceeded`` instead: work is abandoned between stages, so a worker is
    free again at most one stage after the deadline (stage sizes are bounded by the input
    limits).
    """

    def __init__(self, deadline: float | None = None) -> None:
        self.ms: dict[str, float] = {}
        self.deadline = deadline

    def check(self, stage: str) -> None:
        if self.deadline is not None and time.monotonic() > self.deadline:
            raise DeadlineExceeded(f"the request's deadline passed before '{stage}'")

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        self.check(stage)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.ms[stage] = self.ms.get(stage, 0.0) + (time.perf_counter() - t0) * 1e3


@dataclass(eq=False)
class PlanOutcome:
    """Everything a response needs. Arrays are on ``grid`` in BEV image order (row 0 = y_max).

    input_classes/input_mask: the BEV before completion. classes: after the unknown policy
    (inpainted cells filled; 0 where still unknown). obstacle_prob: (H, W) float32 in [0, 1].
    source: (H, W) uint8 ``CellSource``. occupied: the lethal grid A* planned on (after the
    footprint). cost: (H, W) float64 >= 1, the per-cell cost it planned with. path: (row, col)
    cells start..goal, None if no path.
    """

    grid: GridSpec
    input_kind: InputKind
    unknown: UnknownMode
    input_classes: np.ndarray
    input_mask: np.ndarray
    classes: np.ndarray
    obstacle_prob: np.ndarray
    source: np.ndarray
    occupied: np.ndarray
    cost: np.ndarray
    start_xy: tuple[float, float]
    goal_xy: tuple[float, float]
    start_cell: tuple[int, int]
    goal_cell: tuple[int, int]
    start_default: bool
    path: list[tuple[int, int]] | None
    length_m: float | None
    model: tuple[str, str] | None
    timings_ms: dict[str, float]
    calib: Calib | None = None
    calib_source: str | None = None
    notes: list[str] = field(default_factory=list)
    trust: TrustConfig | None = None
    footprint: Footprint = Footprint()
    corner_cutting: bool = True
    observed_share: float | None = None

    @property
    def status(self) -> Literal["ok", "no_path"]:
        return "ok" if self.path is not None else "no_path"


def _segment(models: Models, rgb: np.ndarray, field_name: str, timer: Timer) -> np.ndarray:
    if models.segmenter is None:
        raise InputError(
            "labels",
            f"no segmentation model is loaded ({models.segmenter_error}): send per-pixel "
            f"labels for the '{field_name}' image",
        )
    with timer("segmentation"):
        return pixel_labels(rgb, models.segmenter)


def _to_bev(
    sem: SemanticPoints, calib: Calib, size: tuple[int, int], grid: GridSpec,
    geometry: GeometryConfig | None, timer: Timer, notes: list[str] | None,
    extent: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Labelled points -> (classes, mask); with ``geometry`` the ground model decides
    obstacle / free where the classes disagree (``perception.geometry``), and the number of
    such cells goes into ``notes``. ``extent`` widens the mask's hull."""
    if geometry is None:
        with timer("bev"):
            bev = points_to_bev_map(sem, calib, size, grid, extent=extent)
        return bev.classes, bev.mask
    with timer("bev"):
        gb = points_to_bev_map_with_geometry(sem, calib, size, grid, geometry=geometry,
                                             extent=extent)
    if notes is not None:
        notes += conflict_notes(gb.conflicts)
    return gb.bev.classes, gb.bev.mask


def conflict_notes(conflicts: dict[str, int]) -> list[str]:
    """The response notes for ``GeometryBev.conflicts`` (none when labels and geometry
    agreed everywhere)."""
    parts = []
    if conflicts["obstacle_to_free"]:
        parts.append(f"{conflicts['obstacle_to_free']} cell(s) labelled as obstacles with only "
                     "ground-height points (now free)")
    if conflicts["obstacle_to_unknown"]:
        parts.append(f"{conflicts['obstacle_to_unknown']} cell(s) labelled as obstacles with "
                     "only ground-height points (now unknown, left to the inpainting network)")
    if conflicts["free_to_obstacle"]:
        parts.append(f"{conflicts['free_to_obstacle']} cell(s) labelled free with points "
                     "standing above the ground (now obstacles)")
    if not parts:
        return []
    return ["labels and geometry disagreed on " + "; ".join(parts)]


def build_bev(
    inp: SensorInput, models: Models, grid: GridSpec, timer: Timer,
    notes: list[str] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Sensor input -> (train ids (H, W) uint8, inpaint mask (H, W) bool) on ``grid``.

    Geometry (``Models.geometry``: "auto" when labels come from the segmenter, "on", "off")
    decides obstacle / free where labels and the ground model disagree; measured on synthetic
    stereo it helps segmenter labels (obstacle accuracy 86.0 -> 89.5 %) and hurts true labels
    (92.2 -> 89.7 %), hence "auto" (docs/BENCHMARKS.md, *Geometry-first obstacles*)."""
    if isinstance(inp, BevInput):
        return inp.classes, inp.mask
    if isinstance(inp, LidarInput):
        train = inp.point_train
        segmented = False
        if train is None:
            pixel = inp.pixel_train
            if pixel is None:
                # A scan without labels comes with a left image (LidarInput's contract).
                assert inp.left is not None, "LidarInput needs point_train, pixel_train or left"
                pixel = _segment(models, inp.left, "left", timer)
                segmented = True
            with timer("fusion"):
                train = fuse_lidar_with_image(inp.points, pixel, inp.calib)
        sem = lidar_to_points(inp.points, train)
        return _to_bev(sem, inp.calib, inp.image_size, grid,
                       GeometryConfig() if _use_geometry(models, segmented) else None, timer,
                       notes)
    # Stereo: disparity -> labelled points in the velodyne frame -> BEV.
    if models.stereo is None:
        raise ModelUnavailable(
            "left", f"stereo matching is not available in this build ({models.stereo_error})"
        )
    segmented = inp.pixel_train is None
    conf = models.stereo_confidence
    prob = None
    if (conf is not None and conf.min_label_prob > 0 and segmented
            and hasattr(models.segmenter, "logits")):
        with timer("segmentation"):
            pixel, prob = segment_with_probability(models.segmenter, inp.left)
    else:
        pixel = inp.pixel_train if not segmented else _segment(models, inp.left, "left", timer)
    with timer("stereo"):
        if conf is None:
            disparity = stereo_disparity(inp.left, inp.right, models.stereo)
        else:
            # Unreliable pixels (perception.stereo.confidence) become NaN: no point, their
            # cells stay unknown. Client labels carry no probability: the label rule is off.
            if prob is None and conf.min_label_prob > 0:
                conf = replace(conf, min_label_prob=0.0)
            disparity = confident_disparity(
                inp.left, inp.right, models.stereo, inp.calib.focal * inp.calib.baseline, conf,
                label_prob=prob,
            ).disparity
    with timer("points"):
        # Unlabelled pixels (sky, ignored classes) give no points.
        sem = stereo_to_points(inp.left, inp.right, inp.calib, disparity=disparity, labels=pixel)
    h, w = inp.left.shape[:2]
    return _to_bev(sem, inp.calib, (w, h), grid,
                   STEREO_DEFAULT_GEOMETRY if _use_geometry(models, segmented) else None, timer,
                   notes, stereo_extent(models.stereo_mask, inp.calib, (w, h), grid))


def _use_geometry(models: Models, segmented: bool) -> bool:
    return models.geometry == "on" or (models.geometry == "auto" and segmented)


def _cell_of(
    grid: GridSpec, xy: tuple[float, float], field_name: str
) -> tuple[int, int]:
    r, c = grid.xy_to_cell(np.array(xy[0]), np.array(xy[1]))
    if not bool(grid.contains(r, c)):
        raise InputError(
            field_name,
            f"({xy[0]:g}, {xy[1]:g}) m lies outside the grid (x in [{grid.x_min:g}, "
            f"{grid.x_max:g}), y in [{grid.y_min:g}, {grid.y_max:g}) m, velodyne frame)",
        )
    return int(r), int(c)


def _where(xy: tuple[float, float], cell: tuple[int, int], grid: GridSpec) -> str:
    """How messages name a point: metres and its ROS (row, col) cell."""
    return f"({xy[0]:g}, {xy[1]:g}) m, cell {grid.ros_cell(cell)} [row, col]"


def _endpoint(
    name: str,
    cell: tuple[int, int],
    xy: tuple[float, float],
    grid: GridSpec,
    lethal: np.ndarray,
    source: np.ndarray,
    classes: np.ndarray,
    prob: np.ndarray,
    unknown: UnknownMode,
    notes: list[str],
) -> None:
    """Refuse an endpoint that only an observation makes lethal; plan to one that a belief
    would wall off (clearing it in ``lethal``), with a note. Cells are named in ROS order."""
    src = int(source[cell])
    cls = int(classes[cell])
    where = _where(xy, cell, grid)
    imagined = src in (CellSource.IMAGINED_FREE, CellSource.IMAGINED_OBSTACLE)
    if imagined and OBSTACLE_TRAIN[cls]:
        p = float(prob[cell])
        notes.append(
            f"the {name} {where} lies in an obstacle the inpainting model imagined "
            f"({TRAIN_NAMES[cls]}, p = {p:.2f}): planned to it anyway, since an imagined cell is "
            "a belief; check it on arrival"
        )
    if not lethal[cell]:
        return
    if imagined:
        lethal[cell] = False  # a guess never refuses an endpoint
        return
    if src == CellSource.OBSERVED_OBSTACLE:
        what = f"an observed obstacle ({TRAIN_NAMES[cls]})"
    elif src == CellSource.UNKNOWN and unknown is UnknownMode.OCCUPIED:
        what = "unknown space, which unknown=occupied treats as an obstacle"
    else:
        what = "the robot's inflated footprint around an observed obstacle (robot_radius)"
    raise InputError(name, f"{where} lies in {what}")


def path_length_m(path: list[tuple[int, int]], resolution: float) -> float:
    """Length of a cell path in metres: straight moves ``resolution``, diagonals sqrt(2) x."""
    if len(path) < 2:
        return 0.0
    d = np.abs(np.diff(np.asarray(path, dtype=np.int64), axis=0)).sum(axis=1)
    return float(np.where(d == 2, math.sqrt(2.0), 1.0).sum() * resolution)


MIN_OBSERVED_CELLS = 200
"""Fewer observed cells than this (8 m2) is 'almost nothing observed' (a note)."""
MOSTLY_IMAGINED = 0.9
"""A hull more than this share unobserved is 'mostly imagined' (a note; real SemanticKITTI scans
leave 60-75 % of the hull unobserved)."""


def input_notes(
    classes: np.ndarray, mask: np.ndarray, hull: np.ndarray | None = None
) -> tuple[float | None, list[str]]:
    """Observed share of the cells to inpaint (observed / (observed + to inpaint); None
    without any observation) and notes for degenerate but legal maps. ``hull`` (H, W) bool:
    the unknown cells the 'mostly imagined' note counts (default ``mask``; a stereo map
    imagining the camera's view passes the observed cells' own hull, so that the note means
    the same as for a scan)."""
    observed = int(np.count_nonzero(classes))
    hull_cells = observed + int(np.count_nonzero(mask & (classes == 0)))
    notes: list[str] = []
    if observed < MIN_OBSERVED_CELLS:
        notes.append(
            f"almost nothing was observed ({observed} cells of {classes.size}): the map is a "
            "guess; check the input (calibration, labels, point count)"
        )
    share = observed / hull_cells if hull_cells else None
    own = hull_cells if hull is None else observed + int(np.count_nonzero(hull & (classes == 0)))
    if share is not None and own and 1 - observed / own > MOSTLY_IMAGINED:
        notes.append(
            f"the map is mostly imagined: {100 * (1 - observed / own):.0f} % of the observed "
            "area's hull was not seen"
        )
    return share, notes


def plan(
    inp: SensorInput,
    query: PlanQuery,
    models: Models,
    grid: GridSpec = DEFAULT_GRID,
    timer: Timer | None = None,
    notes: list[str] | None = None,
) -> PlanOutcome:
    """Run the pipeline on one decoded input (``timer`` times the stages and carries the
    deadline; a fresh one without a deadline by default). Raises ``InputError`` for input
    problems, ``ModelUnavailable`` when a needed model is not loaded, ``DeadlineExceeded``
    when ``timer``'s deadline passes; ``notes`` (about the input) are carried into the
    outcome."""
    timer = timer if timer is not None else Timer()
    # Check the endpoints before any heavy stage: a goal outside the map fails fast.
    goal_cell = _cell_of(grid, query.goal, "goal")
    start_xy = query.start if query.start is not None else (0.0, 0.0)
    start_cell = _cell_of(grid, start_xy, "start")
    if query.unknown is UnknownMode.INPAINT and models.inpainter is None:
        raise ModelUnavailable(
            "unknown",
            f"the inpainting model is not loaded ({models.inpainter_error}); "
            "use unknown=free or unknown=occupied",
        )

    inpaint = query.unknown is UnknownMode.INPAINT
    if inpaint and query.trust.lethal_p is not None and getattr(
        models.inpainter, "calibration", None
    ) is None:
        raise InputError(
            "lethal_confidence",
            "the loaded inpainting model has no calibrated probabilities (run 'imagine "
            "calibrate'), so a confidence threshold would mean nothing; leave it out",
        )

    notes = list(notes or [])
    input_classes, input_mask = build_bev(inp, models, grid, timer, notes)
    own_hull = (hull_mask(input_classes)
                if isinstance(inp, StereoInput) and models.stereo_mask == "view" else None)
    observed_share, more = input_notes(input_classes, input_mask, own_hull)
    notes += more
    # An endpoint on an observed obstacle fails whatever is imagined: say so before inpainting.
    seen_obstacle = observed_obstacles(input_classes)
    for name, cell, xy in (("start", start_cell, start_xy), ("goal", goal_cell, query.goal)):
        if seen_obstacle[cell] and not (name == "start" and query.start is None):
            raise InputError(name, f"{_where(xy, cell, grid)} lies in an observed obstacle "
                f"({TRAIN_NAMES[int(input_classes[cell])]})"
            )
    model_info: tuple[str, str] | None = None
    trust: TrustConfig | None = None
    if inpaint:
        inpainter = models.inpainter
        assert inpainter is not None  # ModelUnavailable above otherwise
        with timer("inpaint"):
            result = inpainter(input_classes, input_mask)
        classes = np.asarray(result.classes, dtype=np.uint8)
        prob = np.asarray(result.obstacle_prob, dtype=np.float32)
        model_info = (str(inpainter.name), str(inpainter.version))
        trust = query.trust
    else:
        classes = input_classes
        prob = OBSTACLE_TRAIN[classes].astype(np.float32)
        prob[classes == 0] = np.nan  # as the inpainter reports cells it leaves unknown

    with timer("plan"):
        source = cell_sources(input_classes, classes)
        lethal, cost = trust_costs(source, prob, trust or TrustConfig(lam=0.0))
        if query.unknown is UnknownMode.OCCUPIED:
            lethal |= source == CellSource.UNKNOWN
        lethal, cost = inflate(lethal, cost, query.footprint, grid.resolution)
        if query.start is None and lethal[start_cell]:
            # The robot stands at the sensor: its own cell is free whatever the map says.
            lethal[start_cell] = False
            notes.append("the sensor's cell was marked free: the robot stands there")
        for name, cell, xy in (("start", start_cell, start_xy), ("goal", goal_cell, query.goal)):
            _endpoint(name, cell, xy, grid, lethal, source, classes, prob, query.unknown, notes)
        path = astar(
            lethal, start_cell, goal_cell, corner_cutting=query.corner_cutting,
            cell_cost=None if np.all(cost == 1.0) else cost,
        )
    if path is not None and trust is not None:
        on_path = np.array([source[c] == CellSource.IMAGINED_OBSTACLE for c in path])
        if on_path.any():
            notes.append(
                f"the path crosses {int(on_path.sum())} imagined obstacle cell(s): no other way "
                "was cheaper; they are beliefs, drive carefully and replan when they are seen"
            )
    length = path_length_m(path, grid.resolution) if path is not None else None
    calib = inp.calib if isinstance(inp, StereoInput | LidarInput) else None
    return PlanOutcome(
        grid=grid,
        input_kind=_INPUT_KINDS[type(inp)],
        unknown=query.unknown,
        input_classes=input_classes,
        input_mask=input_mask,
        classes=classes,
        obstacle_prob=prob,
        source=source,
        occupied=lethal,
        cost=cost,
        start_xy=start_xy,
        goal_xy=query.goal,
        start_cell=start_cell,
        goal_cell=goal_cell,
        start_default=query.start is None,
        path=path,
        length_m=length,
        model=model_info,
        timings_ms=timer.ms,
        calib=calib,
        notes=notes,
        trust=trust,
        footprint=query.footprint,
        corner_cutting=query.corner_cutting,
        observed_share=observed_share,
    )

