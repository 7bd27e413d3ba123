"""``/healthz``, ``/readyz``, ``/version`` and ``/metrics``: what an orchestrator, an operator and
Prometheus ask. The metric names are listed in ``service.observability``."""

from __future__ import annotations

import platform
from importlib import metadata
from typing import Annotated

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST

from service.errors import ServiceError
from service.runtime import Runtime, get_runtime, package_version
from service.schemas import ErrorResponse, HealthResponse, ReadyResponse, VersionResponse

__all__ = ["router", "API_VERSION"]

API_VERSION = "1"

router = APIRouter(tags=["ops"])
RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


@router.get("/healthz", response_model=HealthResponse)
async def healthz() -> HealthResponse:
    """The process is alive (models may still be loading)."""
    return HealthResponse()


@router.get(
    "/readyz",
    response_model=ReadyResponse,
    responses={503: {"model": ReadyResponse, "description": "Loading or failed."}},
)
async def readyz(runtime: RuntimeDep) -> JSONResponse:
    """200 once the models are loaded and warm; 503 (with the reason) until then."""
    if runtime.ready.is_set():
        body = ReadyResponse(status="ready", models=runtime.model_status())
        return JSONResponse(body.model_dump(), status_code=200)
    body = ReadyResponse(
        status="failed" if runtime.failure else "loading",
        reason=runtime.failure or "models are loading",
    )
    return JSONResponse(body.model_dump(), status_code=503)


@router.get("/version", response_model=VersionResponse)
async def version(runtime: RuntimeDep) -> VersionResponse:
    """Package, API and model versions."""
    try:
        torch_version = metadata.version("torch")
    except metadata.PackageNotFoundError:
        torch_version = "absent"
    return VersionResponse(
        service="planning-by-imagining",
        version=package_version(),
        api=API_VERSION,
        python=platform.python_version(),
        torch=torch_version,
        models=runtime.model_status(),
    )


@router.get(
    "/metrics",
    response_class=Response,
    responses={
        200: {
            "content": {"text/plain": {"schema": {"type": "string"}}},
            "description": "Prometheus text exposition format (metric names: README, Operate).",
        },
        404: {"model": ErrorResponse, "description": "Metrics are off (IMAGINE_METRICS=false)."},
    },
)
async def metrics(runtime: RuntimeDep) -> Response:
    """Request counts and latencies by input kind and status, stage timings, queue depth,
    requests in flight and model versions, in the Prometheus text format."""
    if runtime.metrics is None:
        raise ServiceError(404, None, "metrics are off (--no-metrics, IMAGINE_METRICS=false)")
    return Response(runtime.metrics.exposition(), media_type=CONTENT_TYPE_LATEST)
