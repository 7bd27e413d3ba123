"""``POST /plan``: a multipart form in, a plan (JSON or the PNG panel) out.

The route is thin: dependencies check the form (``check_form_fields``), read the uploads within
their limits (``read_uploads``) and turn the value fields into a typed ``PlanForm``
(``plan_form``); the CPU work (decode -> ``planning.pipeline.plan`` -> body) runs in the worker
pool (``service.request.run_job``). Library errors become HTTP statuses in
``service.errors``.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import APIRouter, Depends, File, Form, Request, UploadFile
from fastapi.responses import Response
from starlette.datastructures import UploadFile as StarletteUpload

from perception.errors import DeadlineExceeded, InputError
from perception.io.decode import LabelsFormat, parse_xy
from planning.belief import Footprint, TrustConfig
from planning.pipeline import DEFAULT_TRUST, PlanQuery, UnknownMode
from service.errors import ServiceError
from service.request import (
    FILE_FIELDS,
    VALUE_FIELDS,
    OutputFormat,
    PlanJob,
    Upload,
    check_media,
    input_kind,
    parse_include,
    run_job,
)
from service.runtime import Runtime, get_runtime
from service.schemas import ErrorResponse, PlanResponse
from service.worker import PoolFull

__all__ = ["router", "PlanForm", "XY_PATTERN"]

router = APIRouter(tags=["plan"])
RuntimeDep = Annotated[Runtime, Depends(get_runtime)]

_NUM = r"[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?"
XY_PATTERN = rf"^ *{_NUM} *, *{_NUM} *$"
"""'x,y': two decimal numbers and a comma (what ``parse_xy`` accepts, in the OpenAPI schema)."""

_FILE_DOC = {
    "left": "Left colour image (PNG/JPEG): stereo, or a scan's camera view for fusion.",
    "right": "Right colour image (PNG/JPEG), same size as left.",
    "labels": (
        "Stereo: per-pixel labels image of the left view (see labels_format). Lidar: a "
        "SemanticKITTI .label (uint32 per point), or with 'left' a labels image of it."
    ),
    "calib": "KITTI calib.txt (P0..P3, Tr). Default: a KITTI-like rig, named in the response.",
    "scan": "KITTI velodyne .bin: float32 x, y, z, remission per point (metres).",
    "bev": "A BEV colour PNG in the method's convention (grid size), to inpaint and plan.",
}
# FastAPI's ``responses`` type: status code -> OpenAPI response fields.
_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": text}
    for code, text in {
        400: "The multipart body itself is malformed (cannot be parsed).",
        413: "An upload is over the size limit.",
        415: "Not multipart/form-data, or a file of an unsupported type.",
        422: "Bad input: the body's 'field' names it.",
        503: "Busy (Retry-After), or a model the request needs is not loaded.",
        504: "The request's deadline (imagine serve --request-timeout) passed.",
    }.items()
}


@dataclass(frozen=True)
class PlanForm:
    """The form's value fields, checked and typed."""

    query: PlanQuery
    fmt: OutputFormat
    include: frozenset[str]
    labels_format: LabelsFormat


def require_multipart(request: Request) -> None:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "multipart/form-data":
        raise ServiceError(
            415, None, f"POST /plan takes multipart/form-data, got {ctype or 'no content type'!r}"
        )


async def check_form_fields(request: Request) -> None:
    """Every form key is known, given once, and a file where a file belongs (422 naming it)."""
    form = await request.form()  # already parsed by FastAPI; cached on the request
    seen: set[str] = set()
    for key, value in form.multi_items():
        if key not in FILE_FIELDS and key not in VALUE_FIELDS:
            raise InputError(key, "unknown field")
        if key in seen:
            raise InputError(key, "given more than once")
        seen.add(key)
        if key in FILE_FIELDS and not isinstance(value, StarletteUpload):
            raise InputError(key, "must be a file upload, not a text value")


def request_deadline(runtime: RuntimeDep) -> float:
    """``time.monotonic()`` after which the request's work is abandoned (504)."""
    return time.monotonic() + runtime.settings.request_timeout_s


async def read_uploads(
    runtime: RuntimeDep,
    left: Annotated[UploadFile | None, File(description=_FILE_DOC["left"])] = None,
    right: Annotated[UploadFile | None, File(description=_FILE_DOC["right"])] = None,
    labels: Annotated[UploadFile | None, File(description=_FILE_DOC["labels"])] = None,
    calib: Annotated[UploadFile | None, File(description=_FILE_DOC["calib"])] = None,
    scan: Annotated[UploadFile | None, File(description=_FILE_DOC["scan"])] = None,
    bev: Annotated[UploadFile | None, File(description=_FILE_DOC["bev"])] = None,
) -> dict[str, Upload]:
    """The uploaded files by field, each within the size limit (413) and of an accepted media
    type for the input kind the combination makes (415)."""
    given = {
        k: v
        for k, v in zip(FILE_FIELDS, (left, right, labels, calib, scan, bev), strict=True)
        if v is not None
    }
    limit = runtime.settings.max_upload_bytes
    files: dict[str, Upload] = {}
    for name, up in given.items():
        if up.size is not None and up.size > limit:
            raise ServiceError(413, name, f"{up.size} bytes is over the {limit} byte limit")
        data = await up.read()
        if len(data) > limit:
            raise ServiceError(413, name, f"{len(data)} bytes is over the {limit} byte limit")
        files[name] = Upload(name, data, up.content_type)
    kind = input_kind(set(files))
    for upload in files.values():
        check_media(upload, kind)
    return files


def plan_form(
    goal: Annotated[
        str,
        Form(
            pattern=XY_PATTERN,
            description=(
                "Goal 'x,y' in metres, velodyne frame (x forward in [0, 51.2), y left in "
                "[-25.6, 25.6) on the default grid)."
            ),
        ),
    ],
    start: Annotated[
        str | None,
        Form(pattern=XY_PATTERN, description="Start 'x,y' in metres (default: the sensor, 0,0)."),
    ] = None,
    unknown: Annotated[UnknownMode, Form(description="Policy for unseen cells.")] = (
        UnknownMode.INPAINT
    ),
    format: Annotated[OutputFormat, Form(description="json or png.")] = OutputFormat.JSON,
    include: Annotated[
        str | None, Form(description="Extra JSON layers: semantic,probability,cost,panel.")
    ] = None,
    labels_format: Annotated[
        LabelsFormat, Form(description="What a labels image holds.")
    ] = LabelsFormat.KITTI_RAW,
    imagined_cost: Annotated[
        float | None,
        Form(ge=0.0, le=1000.0, description=(
            "unknown=inpaint: lambda of the cost 1 + lambda * -log(1 - p) of an imagined "
            f"cell (p its obstacle probability; default {DEFAULT_TRUST.lam:g}). Imagined "
            "cells are never walls unless lethal_confidence is given."
        )),
    ] = None,
    lethal_confidence: Annotated[
        float | None,
        Form(gt=0.0, le=1.0, description=(
            "unknown=inpaint with calibrated weights only: imagined cells with obstacle "
            "probability >= this are walls too (gives up the guarantee that a path exists "
            "whenever unknown=free has one). Default: none."
        )),
    ] = None,
    robot_radius: Annotated[
        float | None,
        Form(ge=0.0, le=5.0, description=(
            "Robot radius in metres (default 0: a point robot). Cells whose centre lies "
            "within it of an observed obstacle are lethal (Nav2 inscribed radius)."
        )),
    ] = None,
    inflation_radius: Annotated[
        float | None,
        Form(ge=0.0, le=10.0, description=(
            "Metres from lethal cells over which an extra cost decays as 4 * exp(-3 * "
            "(d - robot_radius)) (Nav2 inflation layer; default 0: none)."
        )),
    ] = None,
    corner_cutting: Annotated[
        bool, Form(description="Allow diagonal moves past an obstacle's corner (default true).")
    ] = True,
) -> PlanForm:
    """The value fields -> a ``PlanForm`` (422 naming the field that does not parse)."""
    robot = robot_radius or 0.0
    query = PlanQuery(
        goal=parse_xy(goal, "goal"),
        start=parse_xy(start, "start") if start not in (None, "") else None,
        unknown=unknown,
        trust=TrustConfig(
            lam=DEFAULT_TRUST.lam if imagined_cost is None else imagined_cost,
            kind=DEFAULT_TRUST.kind,
            lethal_p=lethal_confidence,
        ),
        footprint=Footprint(
            robot_radius_m=robot, inflation_radius_m=max(robot, inflation_radius or 0.0)
        ),
        corner_cutting=corner_cutting,
    )
    return PlanForm(
        query=query, fmt=format, include=parse_include(include), labels_format=labels_format
    )


@router.post(
    "/plan",
    response_model=PlanResponse,
    responses={
        200: {
            "content": {"image/png": {}},
            "description": "JSON (format=json) or the PNG panel (format=png).",
        },
        **_ERRORS,
    },
    dependencies=[Depends(require_multipart), Depends(check_form_fields)],
)
async def plan_route(
    runtime: RuntimeDep,
    deadline: Annotated[float, Depends(request_deadline)],
    files: Annotated[dict[str, Upload], Depends(read_uploads)],
    form: Annotated[PlanForm, Depends(plan_form)],
) -> Response:
    """Build the BEV, fill the unknown, plan. See the schema for the grid's row order."""
    settings = runtime.settings
    job = PlanJob(
        files=files,
        query=form.query,
        fmt=form.fmt,
        include=form.include,
        labels_format=form.labels_format,
        max_stereo_pixels=settings.max_stereo_pixels,
        deadline=deadline,
    )
    if not runtime.ready.is_set() or runtime.models is None:
        reason = runtime.failure or "models are still loading"
        raise ServiceError(503, None, reason, {"Retry-After": str(settings.retry_after_s)})
    timeout = ServiceError(
        504, None, f"the request took longer than its {settings.request_timeout_s:g} s "
        "deadline (imagine serve --request-timeout); the work was abandoned"
    )
    try:
        # shield: on timeout the job keeps its pool slot until it stops at its next stage
        # (the pool frees the slot itself), rather than being cancelled mid-kernel.
        task = asyncio.ensure_future(runtime.pool.run(run_job, job, runtime.models, runtime.grid))
        # An abandoned job's late DeadlineExceeded is expected: retrieve it, so asyncio does
        # not log it as lost.
        task.add_done_callback(lambda t: t.cancelled() or t.exception())
        body, media, headers = await asyncio.wait_for(
            asyncio.shield(task), timeout=max(0.0, deadline - time.monotonic())
        )
    except PoolFull as exc:
        raise ServiceError(
            503, None, f"busy: {exc}", {"Retry-After": str(settings.retry_after_s)}
        ) from None
    except (TimeoutError, DeadlineExceeded):
        raise timeout from None
    return Response(content=body, media_type=media, headers=headers)
