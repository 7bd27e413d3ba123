"""Response models of the HTTP API (pydantic; they document themselves in /docs).

Grid layout in every response (ROS ``nav_msgs/OccupancyGrid`` order): the map frame is the
velodyne frame (x forward, y left, metres). ``width`` counts cells along x, ``height`` along y;
``origin`` is the corner (x_min, y_min) of cell (0, 0) with identity orientation. Flat ``data``
is row-major with **row 0 at y_min** (the car's right, bottom-up as ROS draws it):
``data[row * width + col]`` is the cell covering x in [x_min + col * res, x_min + (col + 1) *
res) and y in [y_min + row * res, y_min + (row + 1) * res), i.e. ``row = floor((y - y_min) /
res)``, ``col = floor((x - x_min) / res)``; the sensor at y = 0 is in row ``height / 2``. Decoded
layers (``semantic``, ``probability``, ``source``, ``cost``), path cells, endpoint cells and the
cells named in error messages use the same (row, col). This is the BEV image order flipped
vertically: PNG row r is grid row ``height - 1 - r`` (the PNG draws forward to the right with the
car's left at the top).

Beliefs, not facts: ``occupancy.data`` is 100 only where the planner treats a cell as lethal
(an observed obstacle, the robot's inflated footprint around one, or an imagined cell above
``lethal_confidence``), 0 where observed free, ``round(99 * p)`` (0..99) on cells the model
imagined, p their obstacle probability, and -1 unknown. The ``source`` layer says which.
"""

from __future__ import annotations

import base64
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field

from perception.grid import GridSpec
from perception.io import CALIB_KEYS, Calib
from planning.belief import SOURCE_NAMES, CellSource
from planning.pipeline import PlanOutcome

__all__ = [
    "OccupancyGrid",
    "EncodedArray",
    "PathResult",
    "PlanResponse",
    "ErrorResponse",
    "HealthResponse",
    "ReadyResponse",
    "VersionResponse",
    "ModelStatus",
    "ros_rows",
    "encode_array",
    "build_response",
]

OCC_UNKNOWN, OCC_FREE, OCC_OCCUPIED = -1, 0, 100


class Point(BaseModel):
    x: float
    y: float
    z: float = 0.0


class Quaternion(BaseModel):
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    w: float = 1.0


class Pose(BaseModel):
    position: Point
    orientation: Quaternion = Field(default_factory=Quaternion)


class Header(BaseModel):
    frame_id: str = Field(default="velodyne", description="Map frame: the sensor's velodyne frame.")


class MapMetaData(BaseModel):
    resolution: float = Field(description="Cell edge, metres.")
    width: int = Field(description="Cells along x (forward).")
    height: int = Field(description="Cells along y (left).")
    origin: Pose = Field(description="Corner (x_min, y_min, 0) of cell (0, 0); no rotation.")


class OccupancyGrid(BaseModel):
    """``nav_msgs/OccupancyGrid``: row-major int8, row 0 at y_min (see the module notes)."""

    header: Header = Field(default_factory=Header)
    info: MapMetaData
    data: list[int] = Field(
        description=(
            "height x width values, row-major, row 0 = lowest y (ROS order): -1 unknown (no "
            "class after the unknown policy), 0 observed free, 100 lethal (observed obstacle, "
            "inflated footprint, or imagined above lethal_confidence), 1..99 imagined cells: "
            "round(99 * obstacle probability), a cost, never a wall. The planner treated -1 as "
            "`planner_unknown`. Nav2: load it with the static layer's trinary_costmap: false "
            "(and lethal_cost_threshold: 100) so imagined cells become scaled costs."
        )
    )


class EncodedArray(BaseModel):
    """A compact grid layer: base64 of the raw C-order bytes, rows in ROS order (row 0 = y_min).

    Decode: ``np.frombuffer(base64.b64decode(data), dtype).reshape(shape)``.
    """

    dtype: str = Field(description="numpy dtype name, little-endian ('uint8', 'float32').")
    shape: list[int] = Field(description="[height, width].")
    encoding: Literal["base64"] = "base64"
    data: str


class Endpoint(BaseModel):
    x: float = Field(description="Metres, velodyne frame (forward).")
    y: float = Field(description="Metres, velodyne frame (left).")
    cell: tuple[int, int] = Field(description="[row, col] in the response's grid order.")
    default: bool = Field(description="True for the default start (the sensor).")


class PathResult(BaseModel):
    cells: list[tuple[int, int]] = Field(
        description="[row, col] from start to goal inclusive, in the response's grid order."
    )
    points: list[tuple[float, float]] = Field(description="Cell centres [x, y] in metres.")
    length_m: float = Field(description="Sum of the move lengths, metres.")
    moves: int = Field(description="Number of 8-connected moves (cells - 1).")


class ModelInfo(BaseModel):
    name: str
    version: str


class CalibInfo(BaseModel):
    source: str = Field(description="'upload' or the default calibration's name.")
    P0: list[list[float]]
    P1: list[list[float]]
    P2: list[list[float]]
    P3: list[list[float]]
    Tr: list[list[float]]


class GridInfo(BaseModel):
    x_min: float
    x_max: float
    y_min: float
    y_max: float
    resolution: float
    frame: str = "velodyne"


class PlannerInfo(BaseModel):
    imagined: Literal["cost", "none"] = Field(
        description="'cost': imagined cells were priced, not walls (unknown=inpaint)."
    )
    imagined_cost: str | None = Field(
        description="The cost of an imagined cell, e.g. '1 + 2 * -log(1 - p)' (p: obstacle "
        "probability)."
    )
    lethal_confidence: float | None = Field(
        description="Imagined cells at least this likely to be obstacles were lethal (null: none)."
    )
    robot_radius_m: float
    inflation_radius_m: float
    corner_cutting: bool
    lethal_cells: int = Field(description="Cells the planner could not enter.")
    imagined_cells: int = Field(description="Cells the model filled.")
    path_imagined_obstacle_cells: int = Field(
        description="Path cells that are imagined obstacles (0 when the path avoids them all)."
    )


class PlanResponse(BaseModel):
    """Result of ``POST /plan`` with ``format=json``."""

    status: Literal["ok", "no_path"] = Field(description="'no_path': the goal is unreachable.")
    input: Literal["stereo", "lidar", "bev"]
    unknown: Literal["inpaint", "free", "occupied"] = Field(description="Policy requested.")
    planner_unknown: Literal["free", "occupied"] = Field(
        description="How the planner treated cells still unknown (-1) after the policy."
    )
    grid: GridInfo
    occupancy: OccupancyGrid
    semantic: EncodedArray | None = Field(
        default=None,
        description="include=semantic: uint8 SemanticKITTI train ids after completion (0 unknown).",
    )
    semantic_input: EncodedArray | None = Field(
        default=None, description="include=semantic: uint8 train ids before completion."
    )
    source: EncodedArray = Field(
        description=(
            "uint8 per cell, where its state came from: "
            + ", ".join(f"{k} {v}" for k, v in SOURCE_NAMES.items())
            + " (unknown = outside the observed hull; imagined cells were filled by the model, "
            "their argmax class deciding free / obstacle)."
        )
    )
    cost: EncodedArray | None = Field(
        default=None,
        description=(
            "include=cost: float32 per-cell cost the planner used (a move costs its length times "
            "the mean of its two cells' costs); +inf on lethal cells."
        ),
    )
    planner: PlannerInfo = Field(description="How the path was planned.")
    probability: EncodedArray | None = Field(
        default=None,
        description=(
            "include=probability: float32 obstacle probability, NaN where still unknown. From "
            "the inpainting model under unknown=inpaint (observed cells 0/1); otherwise 0/1 "
            "from the classes."
        ),
    )
    panel_png: str | None = Field(
        default=None, description="include=panel: base64 of the PNG panel (as format=png)."
    )
    start: Endpoint
    goal: Endpoint
    path: PathResult | None = Field(description="None when status is 'no_path'.")
    model: ModelInfo | None = Field(description="Inpainting model used (unknown=inpaint).")
    calib: CalibInfo | None = Field(description="Calibration used (stereo and lidar input).")
    timings_ms: dict[str, float] = Field(description="Wall-clock per stage, milliseconds.")
    observed_share: float | None = Field(
        default=None,
        description=(
            "Observed cells / (observed cells + cells to inpaint): how much of the hull the "
            "sensor saw; for stereo with stereo_mask=view the hull takes in the camera's whole "
            "view, so the share is smaller (null when nothing was observed)."
        ),
    )
    notes: list[str] = Field(
        default_factory=list,
        description="Doubtful but legal input, endpoints in imagined obstacles, assumptions made.",
    )


class ErrorDetail(BaseModel):
    status: int
    field: str | None = Field(description="Form field or parameter at fault; null if none.")
    reason: str
    request_id: str | None = Field(
        default=None,
        description=(
            "The request's id, as in the X-Request-ID response header (the client's own "
            "X-Request-ID when it sent a sane one: 1 to 128 visible ASCII characters)."
        ),
    )


class ErrorResponse(BaseModel):
    """Every 4xx/5xx body: ``{"error": {"status", "field", "reason", "request_id"}}``."""

    error: ErrorDetail


class HealthResponse(BaseModel):
    status: Literal["alive"] = "alive"


class ModelStatus(BaseModel):
    loaded: bool
    name: str | None = None
    version: str | None = None
    error: str | None = None


class ReadyResponse(BaseModel):
    status: Literal["ready", "loading", "failed"]
    reason: str | None = None
    models: dict[str, ModelStatus] = Field(default_factory=dict)


class VersionResponse(BaseModel):
    service: str
    version: str
    api: str
    python: str
    torch: str
    models: dict[str, ModelStatus]


def ros_rows(bev: np.ndarray) -> np.ndarray:
    """A (H, W) layer in BEV image order (row 0 = y_max) -> ROS order (row 0 = y_min)."""
    return np.ascontiguousarray(bev[::-1])


def ros_cell(grid: GridSpec, cell: tuple[int, int]) -> tuple[int, int]:
    """BEV (row, col) -> response (row, col)."""
    return grid.ros_cell(cell)


def occupancy_values(out: PlanOutcome) -> np.ndarray:
    """(H, W) int8 in BEV image order: the ``occupancy.data`` values (module notes)."""
    occ = np.full(out.grid.shape, OCC_FREE, np.int8)
    occ[out.classes == 0] = OCC_UNKNOWN
    imagined = (out.source == CellSource.IMAGINED_FREE) | (
        out.source == CellSource.IMAGINED_OBSTACLE)
    p = np.nan_to_num(np.asarray(out.obstacle_prob, np.float64), nan=0.5)
    occ[imagined] = np.clip(np.rint(99.0 * p[imagined]), 0, 99).astype(np.int8)
    occ[out.occupied] = OCC_OCCUPIED
    return occ


def _trust_text(out: PlanOutcome) -> str | None:
    t = out.trust
    if t is None:
        return None
    return f"1 + {t.lam:g} * p" if t.kind.value == "linear" else f"1 + {t.lam:g} * -log(1 - p)"


def encode_array(bev: np.ndarray, dtype: str) -> EncodedArray:
    a = ros_rows(np.asarray(bev)).astype(np.dtype(dtype).newbyteorder("<"), copy=False)
    return EncodedArray(
        dtype=dtype, shape=list(a.shape), data=base64.b64encode(a.tobytes()).decode("ascii")
    )


def _calib_info(calib: Calib, source: str) -> CalibInfo:
    return CalibInfo(source=source, **{k: getattr(calib, k).tolist() for k in CALIB_KEYS})


def build_response(
    out: PlanOutcome, include: frozenset[str], panel_png: bytes | None = None
) -> PlanResponse:
    """``PlanOutcome`` -> ``PlanResponse`` (layers in ROS order; ``include`` picks extras)."""
    g = out.grid
    occ = occupancy_values(out)
    imagined = (out.source == CellSource.IMAGINED_FREE) | (
        out.source == CellSource.IMAGINED_OBSTACLE)
    on_path = 0
    if out.path is not None:
        on_path = int(sum(out.source[c] == CellSource.IMAGINED_OBSTACLE for c in out.path))
    cost = np.where(out.occupied, np.inf, out.cost).astype(np.float32)
    planner = PlannerInfo(
        imagined="cost" if out.trust is not None else "none",
        imagined_cost=_trust_text(out),
        lethal_confidence=None if out.trust is None else out.trust.lethal_p,
        robot_radius_m=out.footprint.robot_radius_m,
        inflation_radius_m=out.footprint.inflation_radius_m,
        corner_cutting=out.corner_cutting,
        lethal_cells=int(out.occupied.sum()),
        imagined_cells=int(imagined.sum()),
        path_imagined_obstacle_cells=on_path,
    )
    planner_unknown: Literal["free", "occupied"] = (
        "occupied" if out.unknown.value == "occupied" else "free"
    )
    path = None
    if out.path is not None:
        rows = np.array([c[0] for c in out.path])
        cols = np.array([c[1] for c in out.path])
        xs, ys = g.cell_to_xy(rows, cols)
        path = PathResult(
            cells=[ros_cell(g, c) for c in out.path],
            points=[(round(float(x), 4), round(float(y), 4)) for x, y in zip(xs, ys, strict=True)],
            length_m=round(float(out.length_m or 0.0), 4),
            moves=len(out.path) - 1,
        )
    return PlanResponse(
        status=out.status,
        input=out.input_kind,
        unknown=out.unknown.value,
        planner_unknown=planner_unknown,
        grid=GridInfo(
            x_min=g.x_min, x_max=g.x_max, y_min=g.y_min, y_max=g.y_max, resolution=g.resolution
        ),
        occupancy=OccupancyGrid(
            info=MapMetaData(
                resolution=g.resolution,
                width=g.cols,
                height=g.rows,
                origin=Pose(position=Point(x=g.x_min, y=g.y_min)),
            ),
            data=ros_rows(occ).reshape(-1).tolist(),
        ),
        source=encode_array(out.source, "uint8"),
        cost=encode_array(cost, "float32") if "cost" in include else None,
        planner=planner,
        semantic=encode_array(out.classes, "uint8") if "semantic" in include else None,
        semantic_input=encode_array(out.input_classes, "uint8") if "semantic" in include else None,
        probability=encode_array(out.obstacle_prob, "float32")
        if "probability" in include
        else None,
        panel_png=base64.b64encode(panel_png).decode("ascii") if panel_png is not None else None,
        start=Endpoint(
            x=out.start_xy[0],
            y=out.start_xy[1],
            cell=ros_cell(g, out.start_cell),
            default=out.start_default,
        ),
        goal=Endpoint(
            x=out.goal_xy[0], y=out.goal_xy[1], cell=ros_cell(g, out.goal_cell), default=False
        ),
        path=path,
        model=ModelInfo(name=out.model[0], version=out.model[1]) if out.model else None,
        calib=_calib_info(out.calib, out.calib_source or "upload") if out.calib else None,
        timings_ms={k: round(v, 3) for k, v in out.timings_ms.items()},
        observed_share=None if out.observed_share is None else round(out.observed_share, 4),
        notes=out.notes,
    )
