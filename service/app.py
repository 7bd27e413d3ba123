"""The FastAPI app: ``POST /plan``, ``/healthz``, ``/readyz``, ``/version``, ``/metrics``, docs.

``create_app(settings)`` builds a stateless app from its parts: the routers in
``service.routes`` (``ops``, ``plan``), the shared ``service.runtime.Runtime`` (models, pool,
readiness, metrics; routes take it as a dependency), the guards in ``service.middleware``, the
error handlers in ``service.errors`` and, outermost, ``service.observability.RequestObserver``
(request ids, Prometheus metrics in a registry of the app's own, the access log). Models load
once, in a background thread started by the lifespan, so ``/healthz`` answers at once and
``/readyz`` is 503 until they are loaded. Plans run in a bounded thread pool
(``service.worker``); a full pool is a 503 with ``Retry-After``. Every error body is
``{"error": {"status", "field", "reason", "request_id"}}``.
"""

from __future__ import annotations

import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI
from fastapi_offline import FastAPIOffline

from perception.grid import DEFAULT_GRID, GridSpec
from service.errors import install_error_handlers
from service.middleware import InflightLimit, UploadLimit
from service.observability import RequestObserver, ServiceMetrics, observe_input_kind
from service.request import FILE_FIELDS
from service.routes import ops, plan
from service.routes.ops import API_VERSION
from service.runtime import Runtime, package_version
from service.settings import MB, ServiceSettings

__all__ = ["create_app", "Runtime", "API_VERSION", "InflightLimit", "UploadLimit"]


def create_app(settings: ServiceSettings | None = None, grid: GridSpec = DEFAULT_GRID) -> FastAPI:
    """A new app. Models load when it starts (lifespan), not here."""
    settings = settings or ServiceSettings()
    runtime = Runtime(settings, grid)
    if settings.metrics:
        runtime.metrics = ServiceMetrics(runtime, API_VERSION, package_version())
    metrics = runtime.metrics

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
        version=package_version(),
        description=(
            "Plan paths through unknown space by imagining what lies there: a stereo pair, a "
            "lidar scan or a BEV image in, an occupancy grid (ROS conventions) and an A* path "
            "out. Errors: `{\"error\": {\"status\", \"field\", \"reason\", "
            "\"request_id\"}}`; every response has an `X-Request-ID` header."
        ),
        lifespan=lifespan,
    )
    app.state.runtime = runtime
    install_error_handlers(app)
    # Six files at most, each within the limit, plus room for the form's small fields.
    app.add_middleware(UploadLimit, limit=len(FILE_FIELDS) * settings.max_upload_bytes + MB)
    # Outermost: refuse before the body is read (added last, so it wraps UploadLimit).
    app.add_middleware(
        InflightLimit,
        limit=settings.inflight_limit,
        retry_after_s=settings.retry_after_s,
        gauge=metrics.plan_inflight if metrics is not None else None,
    )
    # Outside the guards: their 413 / 503 get a request id, are counted and logged too.
    app.add_middleware(RequestObserver, metrics=metrics, log=settings.access_log)

    app.include_router(ops.router)
    # The input kind of each plan request, for the metrics and the access log.
    app.include_router(plan.router, dependencies=[Depends(observe_input_kind)])
    return app
