"""``POST /plan`` requests: which file combinations are allowed, media checks, decoding, and
the job one worker runs (decode -> plan -> JSON or PNG body).

Inputs (multipart form fields):

* stereo: ``left`` + ``right`` (PNG/JPEG, same size), optional ``labels`` (an id or colour
  image of the left view, see ``labels_format``) and ``calib``;
* lidar: ``scan`` (.bin) + ``labels`` (.label), or ``scan`` + ``left`` (points take the classes
  of the left image's pixels: from ``labels`` if it is an image, else from the segmentation
  model), optional ``calib``;
* ``bev``: a BEV colour PNG in the method's convention, alone.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import StrEnum
from functools import lru_cache

import numpy as np

from perception.errors import InputError, UnsupportedInput
from perception.grid import GridSpec
from perception.io import (
    Calib,
    calib_from_fields,
    kitti_image_size,
    nominal_kitti_calib,
    validate_calib,
)
from perception.io.decode import (
    MAX_IMAGE_PIXELS,
    LabelsFormat,
    check_image_header,
    decode_bev_image,
    decode_calib_fields,
    decode_image,
    decode_label_image,
    decode_point_labels,
    decode_scan,
    sniff_image,
)
from perception.labels import looks_like_train_ids, raw_to_train
from planning.pipeline import (
    BevInput,
    LidarInput,
    Models,
    PlanQuery,
    SensorInput,
    StereoInput,
    Timer,
    plan,
)
from service.render import encode_png, render_panel
from service.schemas import build_response

__all__ = [
    "FILE_FIELDS",
    "VALUE_FIELDS",
    "INCLUDE_CHOICES",
    "OutputFormat",
    "Upload",
    "PlanJob",
    "input_kind",
    "check_media",
    "parse_include",
    "decode_input",
    "run_job",
    "default_calib",
    "DEFAULT_CALIB_NAME",
]

FILE_FIELDS: tuple[str, ...] = ("left", "right", "labels", "calib", "scan", "bev")
VALUE_FIELDS: tuple[str, ...] = (
    "start", "goal", "unknown", "format", "include", "labels_format", "imagined_cost",
    "lethal_confidence", "robot_radius", "inflation_radius", "corner_cutting",
)
INCLUDE_CHOICES: tuple[str, ...] = ("semantic", "probability", "cost", "panel")
DEFAULT_CALIB_NAME = "default: KITTI odometry seq 03 intrinsics, ideal velodyne->camera mount"


class OutputFormat(StrEnum):
    JSON = "json"
    PNG = "png"


@dataclass(frozen=True)
class Upload:
    """One uploaded file: its form field, bytes and the content type the client declared."""

    field: str
    data: bytes
    content_type: str | None = None


@dataclass(frozen=True)
class PlanJob:
    """A checked request, ready for a worker."""

    files: dict[str, Upload]
    query: PlanQuery
    fmt: OutputFormat = OutputFormat.JSON
    include: frozenset[str] = field(default_factory=frozenset)
    labels_format: LabelsFormat = LabelsFormat.KITTI_RAW
    max_stereo_pixels: int = 4_000_000  # per image the stereo matcher / segmenter processes
    deadline: float | None = None  # time.monotonic() after which the work is abandoned


@lru_cache(maxsize=1)
def default_calib() -> Calib:
    """The calibration used when a request has none: the synthetic KITTI-like rig."""
    return nominal_kitti_calib()


def input_kind(present: set[str]) -> str:
    """Which input a set of file fields is ('stereo', 'lidar', 'bev'); 422 for anything else."""
    if "bev" in present:
        extra = sorted(present - {"bev"})
        if extra:
            raise InputError(extra[0], "a 'bev' upload takes no other files")
        return "bev"
    if "scan" in present:
        if "right" in present:
            raise InputError("right", "a scan takes 'labels' or 'left', not a stereo pair")
        if not present & {"labels", "left"}:
            raise InputError(
                "labels",
                "a scan needs per-point classes: send 'labels' (.label) or a 'left' image "
                "to take them from",
            )
        return "lidar"
    if "left" in present or "right" in present:
        missing = "right" if "left" in present else "left"
        if missing not in present:
            raise InputError(missing, "stereo input needs both 'left' and 'right'")
        return "stereo"
    if present:
        first = sorted(present)[0]
        raise InputError(
            first, f"'{first}' alone is no input: send left+right, scan, or bev"
        )
    raise InputError(
        None, "no input: send 'left'+'right' (stereo), 'scan' (lidar) or 'bev' files"
    )


_IMAGE_TYPES = {"image/png", "image/jpeg", "image/jpg", "image/pjpeg"}
_BINARY_TYPES = {"application/octet-stream", "application/x-binary", "binary/octet-stream"}
_TEXT_TYPES = {"text/plain"}


def _allowed_types(field_name: str, kind: str) -> set[str]:
    if field_name in ("left", "right", "bev") or (field_name == "labels" and kind == "stereo"):
        return _IMAGE_TYPES
    if field_name == "calib":
        return _TEXT_TYPES
    if field_name == "labels":  # lidar: a .label or a labels image of the left view
        return _BINARY_TYPES | _IMAGE_TYPES
    return set()  # scan: binary only


def check_media(up: Upload, kind: str) -> None:
    """415 when the declared content type cannot be what the field holds.

    ``application/octet-stream`` (and no type) is accepted everywhere: it is what clients send
    when they do not know; the bytes are checked when decoded.
    """
    ctype = (up.content_type or "").split(";")[0].strip().lower()
    if not ctype or ctype in _BINARY_TYPES:
        return
    allowed = _allowed_types(up.field, kind)
    if ctype not in allowed:
        expect = ", ".join(sorted(allowed | {"application/octet-stream"}))
        raise UnsupportedInput(up.field, f"content type {ctype!r} is not accepted (use {expect})")


def parse_include(text: str | None) -> frozenset[str]:
    items = [t.strip() for t in (text or "").split(",") if t.strip()]
    bad = [t for t in items if t not in INCLUDE_CHOICES]
    if bad:
        raise InputError(
            "include", f"unknown layer {bad[0]!r} (choose from {', '.join(INCLUDE_CHOICES)})"
        )
    return frozenset(items)


def _calib_of(files: dict[str, Upload], kind: str, notes: list[str]) -> tuple[Calib, str]:
    """The request's calibration, validated; a stereo-only request may omit Tr (the nominal
    mount of the default calibration then places its points), a scan may not."""
    if "calib" not in files:
        return default_calib(), DEFAULT_CALIB_NAME
    fields = decode_calib_fields(files["calib"].data)
    has_tr = "Tr" in fields
    if not has_tr and kind != "stereo":
        raise InputError(
            "calib",
            "no velodyne -> camera transform (Tr, Tr_velo_to_cam, or R and T of "
            "calib_velo_to_cam): a scan needs it to meet the image and the grid",
        )
    try:
        calib = calib_from_fields(fields, "calib", default_tr=default_calib().Tr)
        validate_calib(calib, "calib", check_tr=has_tr)
    except ValueError as exc:
        raise InputError("calib", str(exc)) from None
    if not has_tr:
        notes.append(
            "calib has no velodyne -> camera transform (Tr): the stereo points were placed in "
            "the grid with the nominal KITTI camera mount of the default calibration"
        )
    return calib, "upload"


def _check_same_size(a: np.ndarray, b: np.ndarray, field_name: str, other: str) -> None:
    if a.shape[:2] != b.shape[:2]:
        raise InputError(
            field_name,
            f"{field_name} is {b.shape[1]}x{b.shape[0]} px but {other} is "
            f"{a.shape[1]}x{a.shape[0]} px (must be equal)",
        )


def check_image_sizes(files: dict[str, Upload], kind: str, max_stereo_pixels: int) -> None:
    """Every image upload's size from its header, before any decoding: at least
    ``MIN_IMAGE_SIDE`` a side, at most ``max_stereo_pixels`` for the images the stereo matcher
    or the segmenter must process (422 naming the field)."""
    for name in ("left", "right", "labels"):
        up = files.get(name)
        if up is None or (name == "labels" and sniff_image(up.data) is None):
            continue  # a lidar .label is not an image
        limit = max_stereo_pixels if kind in ("stereo", "lidar") else MAX_IMAGE_PIXELS
        check_image_header(up.data, name, max_pixels=limit)


def _labels_note(share_unlabelled: float, what: str, notes: list[str]) -> None:
    if share_unlabelled > 0.5:
        notes.append(
            f"{100 * share_unlabelled:.0f} % of the {what} carry no usable class (unlabelled, "
            "moving or unknown ids) and were dropped"
        )


def decode_input(
    job: PlanJob, grid: GridSpec, notes: list[str] | None = None
) -> tuple[SensorInput, str | None]:
    """Decode the uploads of a checked job -> (sensor input, calib source or None); notes
    about legal but doubtful input are appended to ``notes``."""
    notes = [] if notes is None else notes
    files = job.files
    kind = input_kind(set(files))
    if kind == "bev":
        classes, mask = decode_bev_image(files["bev"].data, grid)
        return BevInput(classes=classes, mask=mask), None
    check_image_sizes(files, kind, job.max_stereo_pixels)
    calib, source = _calib_of(files, kind, notes)
    left = decode_image(files["left"].data, "left") if "left" in files else None
    if kind == "stereo":
        assert left is not None  # input_kind: a stereo pair has both images
        right = decode_image(files["right"].data, "right")
        _check_same_size(left, right, "right", "left")
        pixel = None
        if "labels" in files:
            pixel = decode_label_image(files["labels"].data, "labels", job.labels_format, notes)
            _check_same_size(left, pixel, "labels", "left")
            _labels_note(float(np.mean(pixel == 0)), "labels image's pixels", notes)
        return StereoInput(left=left, right=right, pixel_train=pixel, calib=calib), source
    points = decode_scan(files["scan"].data)
    point_train = pixel = None
    if "labels" in files:
        data = files["labels"].data
        if left is not None and sniff_image(data) is not None:
            pixel = decode_label_image(data, "labels", job.labels_format, notes)
            _check_same_size(left, pixel, "labels", "left")
        elif left is not None:
            raise InputError(
                "labels",
                "with a scan and a left image, labels must be a labels image of the left view "
                "(or leave labels out to segment the image)",
            )
        else:
            raw = decode_point_labels(data, len(points))
            if looks_like_train_ids(raw):
                point_train = (raw & 0xFFFF).astype(np.uint8)
                notes.append(
                    "labels hold learning ids 0..19, not raw SemanticKITTI ids: read them as "
                    "learning (train) ids"
                )
            else:
                point_train = raw_to_train(raw)
            _labels_note(float(np.mean(point_train == 0)), "scan's points", notes)
    size = (left.shape[1], left.shape[0]) if left is not None else kitti_image_size(calib.focal)
    lidar = LidarInput(
        points=points,
        point_train=point_train,
        left=left,
        pixel_train=pixel,
        calib=calib,
        image_size=size,
    )
    return lidar, source


def run_job(job: PlanJob, models: Models, grid: GridSpec) -> tuple[bytes, str, dict[str, str]]:
    """One request's whole CPU work (in a worker thread) -> (body, media type, headers)."""
    t0 = time.perf_counter()
    timer = Timer(deadline=job.deadline)
    notes: list[str] = []
    with timer("decode"):
        inp, calib_source = decode_input(job, grid, notes)
    out = plan(inp, job.query, models, grid, timer, notes)
    out.calib_source = calib_source
    panel = None
    if job.fmt is OutputFormat.PNG or "panel" in job.include:
        with timer("render"):
            panel = encode_png(render_panel(out))
    headers: dict[str, str] = {"X-Plan-Status": out.status}
    if out.length_m is not None:
        headers["X-Path-Length-M"] = f"{out.length_m:.3f}"
    if job.fmt is OutputFormat.PNG:
        timer.ms["total"] = (time.perf_counter() - t0) * 1e3
        headers["X-Timings-Ms"] = ",".join(f"{k}={v:.1f}" for k, v in timer.ms.items())
        assert panel is not None  # rendered above for PNG
        return panel, "image/png", headers
    timer.ms["total"] = (time.perf_counter() - t0) * 1e3
    # The same stage timings as the body's timings_ms, in a header the metrics middleware
    # reads without parsing the body.
    headers["X-Timings-Ms"] = ",".join(f"{k}={v:.1f}" for k, v in timer.ms.items())
    body = build_response(out, job.include, panel if "panel" in job.include else None)
    return body.model_dump_json().encode("utf-8"), "application/json", headers
