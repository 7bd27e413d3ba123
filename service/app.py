"""The FastAPI app: ``POST /plan``, ``/healthz``, ``/readyz``, ``/version`` and the docs.

``create_app(settings)`` builds a stateless app. Models load once, in a background thread
started by the lifespan, so ``/healthz`` answers at once and ``/readyz`` is 503 until they are
loaded. Plans run in a bounded thread pool (``service.worker``); a full pool is a 503 with
``Retry-After``. Every error body is ``{"error": {"status", "field", "reason"}}``.
"""

from __future__ import annotations

import asyncio
import logging
import platform
import threading
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib import metadata
from typing import Annotated

from fastapi import Depends, FastAPI, File, Form, Request, UploadFile
from fastapi.responses import JSONResponse, Response
from fastapi_offline import FastAPIOffline
from starlette.datastructures import UploadFile as StarletteUpload
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from perception.grid import DEFAULT_GRID, GridSpec
from planning.belief import Footprint, TrustConfig
from service.decode import LabelsFormat, parse_xy
from service.errors import ServiceError, error_response, install_error_handlers
from service.models import load_models, warm_up
from service.plan import DEFAULT_TRUST, DeadlineExceeded, Models, PlanQuery, UnknownMode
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
from service.schemas import (
    ErrorResponse,
    HealthResponse,
    ModelStatus,
    PlanResponse,
    ReadyResponse,
    VersionResponse,
)
from service.settings import MB, ServiceSettings
from service.worker import PlanPool, PoolFull

__all__ = ["create_app", "Runtime", "API_VERSION"]

log = logging.getLogger("service")
API_VERSION = "1"


def _package_version() -> str:
    try:
        return metadata.version("planning-by-imagining")
    except metadata.PackageNotFoundError:
        return "0+unknown"


class Runtime:
    """Process state shared by the routes: the loaded models, the pool, readiness."""

    def __init__(self, settings: ServiceSettings, grid: GridSpec) -> None:
        self.settings = settings
        self.grid = grid
        self.models: Models | None = None
        self.failure: str | None = None
        self.ready = threading.Event()
        self.pool = PlanPool(settings.workers, settings.queue)

    def load(self) -> None:
        """Load and warm the models (runs in a thread; never raises)."""
        try:
            if self.settings.torch_threads is not None:
                import torch

                torch.set_num_threads(self.settings.torch_threads)
            models = load_models(self.settings)
            if self.settings.warmup:
                warm_up(models, self.grid)
            self.models = models
            self.ready.set()
            log.info("models loaded; ready")
        except Exception as exc:  # a bad checkpoint must show in /readyz, not kill the thread
            self.failure = f"{type(exc).__name__}: {exc}"
            log.error("model loading failed: %s", self.failure)

    def model_status(self) -> dict[str, ModelStatus]:
        m = self.models
        if m is None:
            return {}
        inp = m.inpainter
        return {
            "inpainter": ModelStatus(
                loaded=inp is not None,
                name=str(inp.name) if inp is not None else None,
                version=str(inp.version) if inp is not None else None,
                error=m.inpainter_error,
            ),
            "segmenter": ModelStatus(loaded=m.segmenter is not None, error=m.segmenter_error),
            "stereo": ModelStatus(
                loaded=m.stereo is not None,
                name=self.settings.stereo,
                version=(self.settings.psmnet.name if self.settings.stereo == "psmnet"
                         and self.settings.psmnet is not None else None),
                error=m.stereo_error,
            ),
        }


class UploadLimit:
    """ASGI middleware: a request body larger than ``limit`` bytes is a 413 (checked on
    Content-Length first, then on the bytes actually streamed)."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        reason = f"request body over the {self.limit / MB:.1f} MB limit for a whole request"
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    too_big = int(value) > self.limit
                except ValueError:
                    too_big = False
                if too_big:
                    await error_response(413, None, reason)(scope, receive, send)
                    return
        seen = 0
        started = refused = False

        async def limited_receive() -> Message:
            nonlocal seen, refused
            if refused:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    # Answer now and tell the app the client went away: it stops reading,
                    # and whatever it still tries to send is dropped below.
                    refused = True
                    if not started:
                        await error_response(413, None, reason)(scope, receive, send)
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal started
            if refused:
                return
            started = started or message["type"] == "http.response.start"
            await send(message)

        await self.app(scope, limited_receive, guarded_send)


class InflightLimit:
    """ASGI middleware: at most ``limit`` POST /plan requests are accepted at once, counted
    from before their body is read until their response is sent; one more is a 503 with
    Retry-After before any byte of its body is parsed, so uploads spooled to temporary files
    stay under ``limit`` x the request size limit."""

    def __init__(self, app: ASGIApp, limit: int, retry_after_s: int) -> None:
        self.app = app
        self.limit = limit
        self.retry_after_s = retry_after_s
        self.active = 0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") != "/plan" or scope.get(
            "method"
        ) != "POST":
            await self.app(scope, receive, send)
            return
        if self.active >= self.limit:
            reason = f"busy: {self.active} plan requests are being received or run"
            await error_response(
                503, None, reason, {"Retry-After": str(self.retry_after_s)}
            )(scope, receive, send)
            return
        self.active += 1  # one event loop: no lock needed
        try:
            await self.app(scope, receive, send)
        finally:
            self.active -= 1


_NUM = r"[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?"
XY_PATTERN = rf"^ *{_NUM} *, *{_NUM} *$"
"""'x,y': two decimal numbers and a comma (what ``parse_xy`` accepts, in the OpenAPI schema)."""


def _require_multipart(request: Request) -> None:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != "multipart/form-data":
        raise ServiceError(
            415, None, f"POST /plan takes multipart/form-data, got {ctype or 'no content type'!r}"
        )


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
_ERRORS = {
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


def create_app(settings: ServiceSettings | None = None, grid: GridSpec = DEFAULT_GRID) -> FastAPI:
    """A new app. Models load when it starts (lifespan), not here."""
    settings = settings or ServiceSettings()
    runtime = Runtime(settings, grid)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        loader = threading.Thread(target=runtime.load, name="model-loader", daemon=True)
        loader.start()
        try:
            yield
        finally:
            runtime.pool.shutdown()

    # FastAPIOffline serves Swagger UI and ReDoc from files in the package: /docs works with no
    # internet (FastAPI's own pages load their scripts from a CDN).
    app = FastAPIOffline(
        title="planning-by-imagining",
        version=_package_version(),
        description=(
            "Plan paths through unknown space by imagining what lies there: a stereo pair, a "
            "lidar scan or a BEV image in, an occupancy grid (ROS conventions) and an A* path "
            "out. Errors: `{\"error\": {\"status\", \"field\", \"reason\"}}`."
        ),
        lifespan=lifespan,
    )
    app.state.runtime = runtime
    install_error_handlers(app)
    # Six files at most, each within the limit, plus room for the form's small fields.
    app.add_middleware(UploadLimit, limit=len(FILE_FIELDS) * settings.max_upload_bytes + MB)
    # Outermost: refuse before the body is read (added last, so it wraps UploadLimit).
    app.add_middleware(
        InflightLimit, limit=settings.inflight_limit, retry_after_s=settings.retry_after_s
    )

    @app.get("/healthz", response_model=HealthResponse, tags=["ops"])
    async def healthz() -> HealthResponse:
        """The process is alive (models may still be loading)."""
        return HealthResponse()

    @app.get(
        "/readyz",
        response_model=ReadyResponse,
        responses={503: {"model": ReadyResponse, "description": "Loading or failed."}},
        tags=["ops"],
    )
    async def readyz() -> JSONResponse:
        """200 once the models are loaded and warm; 503 (with the reason) until then."""
        if runtime.ready.is_set():
            body = ReadyResponse(status="ready", models=runtime.model_status())
            return JSONResponse(body.model_dump(), status_code=200)
        status = "failed" if runtime.failure else "loading"
        body = ReadyResponse(status=status, reason=runtime.failure or "models are loading")
        return JSONResponse(body.model_dump(), status_code=503)

    @app.get("/version", response_model=VersionResponse, tags=["ops"])
    async def version() -> VersionResponse:
        """Package, API and model versions."""
        try:
            torch_version = metadata.version("torch")
        except metadata.PackageNotFoundError:
            torch_version = "absent"
        return VersionResponse(
            service="planning-by-imagining",
            version=_package_version(),
            api=API_VERSION,
            python=platform.python_version(),
            torch=torch_version,
            models=runtime.model_status(),
        )

    @app.post(
        "/plan",
        response_model=PlanResponse,
        responses={
            200: {
                "content": {"image/png": {}},
                "description": "JSON (format=json) or the PNG panel (format=png).",
            },
            **_ERRORS,
        },
        dependencies=[Depends(_require_multipart)],
        tags=["plan"],
    )
    async def plan_route(
        request: Request,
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
            Form(
                pattern=XY_PATTERN,
                description="Start 'x,y' in metres (default: the sensor, 0,0).",
            ),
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
        left: Annotated[UploadFile | None, File(description=_FILE_DOC["left"])] = None,
        right: Annotated[UploadFile | None, File(description=_FILE_DOC["right"])] = None,
        labels: Annotated[UploadFile | None, File(description=_FILE_DOC["labels"])] = None,
        calib: Annotated[UploadFile | None, File(description=_FILE_DOC["calib"])] = None,
        scan: Annotated[UploadFile | None, File(description=_FILE_DOC["scan"])] = None,
        bev: Annotated[UploadFile | None, File(description=_FILE_DOC["bev"])] = None,
    ) -> Response:
        """Build the BEV, fill the unknown, plan. See the schema for the grid's row order."""
        deadline = time.monotonic() + settings.request_timeout_s
        form = await request.form()  # already parsed by FastAPI; cached on the request
        seen: set[str] = set()
        for key, value in form.multi_items():
            if key not in FILE_FIELDS and key not in VALUE_FIELDS:
                raise ServiceError(422, key, "unknown field")
            if key in seen:
                raise ServiceError(422, key, "given more than once")
            seen.add(key)
            if key in FILE_FIELDS and not isinstance(value, StarletteUpload):
                raise ServiceError(422, key, "must be a file upload, not a text value")
        given = {
            k: v
            for k, v in zip(FILE_FIELDS, (left, right, labels, calib, scan, bev), strict=True)
            if v is not None
        }
        limit = settings.max_upload_bytes
        files: dict[str, Upload] = {}
        for name, up in given.items():
            if up.size is not None and up.size > limit:
                raise ServiceError(413, name, f"{up.size} bytes is over the {limit} byte limit")
            data = await up.read()
            if len(data) > limit:
                raise ServiceError(413, name, f"{len(data)} bytes is over the {limit} byte limit")
            files[name] = Upload(name, data, up.content_type)
        kind = input_kind(set(files))
        for up in files.values():
            check_media(up, kind)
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
                robot_radius_m=robot,
                inflation_radius_m=max(robot, inflation_radius or 0.0),
            ),
            corner_cutting=corner_cutting,
        )
        job = PlanJob(
            files=files,
            query=query,
            fmt=format,
            include=parse_include(include),
            labels_format=labels_format,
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
            task = asyncio.ensure_future(runtime.pool.run(run_job, job, runtime.models, grid))
            # An abandoned job's late DeadlineExceeded is expected: retrieve it, so asyncio
            # does not log it as lost.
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

    return app
