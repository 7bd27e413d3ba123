"""Operations: request ids, Prometheus metrics and one structured access-log line per request.

``RequestObserver`` is the outermost middleware of the app (``service.app.create_app``). For
every HTTP request it

* takes the request id from an incoming ``X-Request-ID`` header when it is sane (1 to 128
  visible ASCII characters), else makes one (``uuid4().hex``); the id is kept in the ASGI scope
  (``request_id_of(scope)``: the error handlers and the guards put it in every error body as
  ``error.request_id``) and returned in an ``X-Request-ID`` response header on every response,
  the guards' 413 / 503 included;
* records the request in the app's own ``CollectorRegistry`` (``ServiceMetrics``; one per app,
  so ``create_app`` may be called any number of times in a process);
* logs one line on the ``service.access`` logger (``JsonFormatter`` renders it as one JSON
  object; ``configure_logging`` installs it for ``imagine serve --log-format json``).

The input kind of a ``POST /plan`` comes from ``observe_input_kind`` (a router dependency: the
file fields of the already-parsed form); the stage timings from the response (``X-Timings-Ms``
when present, else the ``timings_ms`` object of the JSON body).

Metric names (all prefixed ``imagine_``; ``path`` is the route template, ``other`` for
unrouted paths; ``kind`` is ``stereo|lidar|bev|none``):

========================================  =========  =============================================
name                                      type       labels / meaning
========================================  =========  =============================================
``imagine_requests_total``                counter    method, path, kind, status
``imagine_request_duration_seconds``      histogram  method, path, kind, status: time to the last
                                                     response byte
``imagine_stage_duration_seconds``        histogram  kind, stage (decode, segmentation, fusion,
                                                     stereo, points, bev, inpaint, plan, render,
                                                     total) of the plans answered
``imagine_plans_total``                   counter    kind, plan_status (``X-Plan-Status``: ok,
                                                     no_path, ...)
``imagine_requests_in_progress``          gauge      HTTP requests being served now
``imagine_plan_inflight``                 gauge      POST /plan requests accepted by the in-flight
                                                     guard (being received or run)
``imagine_plan_inflight_limit``           gauge      the guard's limit (``max_parsing``)
``imagine_pool_pending``                  gauge      plans running or queued in the worker pool
``imagine_pool_queued``                   gauge      plans waiting for a worker (queue depth)
``imagine_pool_workers`` / ``_capacity``  gauge      pool size, workers + queue
``imagine_ready``                         gauge      1 once the models are loaded and warm
``imagine_model_info``                    gauge      1 per model: model, loaded, name, version
``imagine_build_info``                    gauge      1: version, api
``process_*``                             various    the process collector (CPU, memory, fds)
========================================  =========  =============================================
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import sys
import time
import uuid
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any, Literal

from fastapi import Request
from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    ProcessCollector,
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.registry import Collector
from starlette.types import ASGIApp, Message, Receive, Scope, Send

if TYPE_CHECKING:
    from service.runtime import Runtime

__all__ = [
    "REQUEST_ID_HEADER",
    "ACCESS_LOGGER",
    "ServiceMetrics",
    "RequestObserver",
    "RequestRecord",
    "JsonFormatter",
    "TextFormatter",
    "configure_logging",
    "observe_input_kind",
    "request_id_of",
    "sane_request_id",
    "parse_timings",
]

REQUEST_ID_HEADER = "X-Request-ID"
ACCESS_LOGGER = "service.access"
_SCOPE_KEY = "imagine.request"
_REQUEST_ID = re.compile(r"[\x21-\x7e]{1,128}")
_STAGE = re.compile(r"[a-z_]{1,32}")
_TIMINGS_KEY = b'"timings_ms":'
_LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
_STAGE_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)

access_log = logging.getLogger(ACCESS_LOGGER)


# -- request ids ---------------------------------------------------------------------------


def sane_request_id(value: str | None) -> str | None:
    """``value`` if it can serve as a request id (1 to 128 visible ASCII characters, no
    spaces), else None."""
    if value is None:
        return None
    value = value.strip()
    return value if _REQUEST_ID.fullmatch(value) else None


@dataclass
class RequestRecord:
    """What the observer learns about one request while it is served (kept in the scope)."""

    request_id: str
    kind: str = "none"
    start: float = field(default_factory=time.perf_counter)


def request_id_of(scope: Scope) -> str | None:
    """The id ``RequestObserver`` gave the request of ``scope`` (None outside of it)."""
    record = scope.get(_SCOPE_KEY)
    return record.request_id if isinstance(record, RequestRecord) else None


async def observe_input_kind(request: Request) -> None:
    """Router dependency of ``POST /plan``: note the request's input kind (``stereo``,
    ``lidar``, ``bev``; ``none`` when its files make no valid input) for the metrics and the
    access log. Never raises: the route's own dependencies refuse bad forms."""
    from service.request import FILE_FIELDS, input_kind

    record = request.scope.get(_SCOPE_KEY)
    if not isinstance(record, RequestRecord):
        return
    try:
        form = await request.form()  # parsed by FastAPI before any dependency: cached
        files = {k for k, v in form.multi_items() if k in FILE_FIELDS and not isinstance(v, str)}
        record.kind = input_kind(files)
    except Exception:  # no kind is a kind ("none"); the route says what is wrong
        record.kind = "none"


# -- metrics -------------------------------------------------------------------------------


class _StateCollector(Collector):
    """Gauges read from the runtime at scrape time: pool depth, readiness, model versions."""

    def __init__(self, runtime: Runtime, api_version: str, version: str) -> None:
        self.runtime = runtime
        self.api_version = api_version
        self.version = version

    def collect(self) -> Iterable[Metric]:
        rt = self.runtime
        pool = rt.pool
        pending = pool.pending
        for name, doc, value in (
            ("imagine_pool_pending", "Plans running or queued in the worker pool.", pending),
            ("imagine_pool_queued", "Plans waiting for a worker (queue depth).",
             max(0, pending - pool.workers)),
            ("imagine_pool_workers", "Plans computed at the same time.", pool.workers),
            ("imagine_pool_capacity", "Plans running or queued at most (workers + queue).",
             pool.capacity),
            ("imagine_plan_inflight_limit", "POST /plan requests accepted at once.",
             rt.settings.inflight_limit),
            ("imagine_ready", "1 once the models are loaded and warm.",
             1 if rt.ready.is_set() else 0),
        ):  # fmt: skip
            yield GaugeMetricFamily(name, doc, value=value)
        models = GaugeMetricFamily(
            "imagine_model_info",
            "The models the service loaded: 1 per model, with its name and version.",
            labels=["model", "loaded", "name", "version"],
        )
        for model, status in rt.model_status().items():
            models.add_metric(
                [model, str(status.loaded).lower(), status.name or "", status.version or ""], 1
            )
        yield models
        build = GaugeMetricFamily(
            "imagine_build_info", "The service's package and API version.",
            labels=["version", "api"],
        )  # fmt: skip
        build.add_metric([self.version, self.api_version], 1)
        yield build


class ServiceMetrics:
    """The Prometheus metrics of one app, in a registry of its own."""

    def __init__(self, runtime: Runtime, api_version: str, version: str) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "imagine_requests", "HTTP requests answered.",
            ["method", "path", "kind", "status"], registry=r,
        )  # fmt: skip
        self.latency = Histogram(
            "imagine_request_duration_seconds", "Time to the last response byte, seconds.",
            ["method", "path", "kind", "status"], buckets=_LATENCY_BUCKETS, registry=r,
        )  # fmt: skip
        self.stages = Histogram(
            "imagine_stage_duration_seconds", "Wall-clock time per stage of a plan, seconds.",
            ["kind", "stage"], buckets=_STAGE_BUCKETS, registry=r,
        )  # fmt: skip
        self.plans = Counter(
            "imagine_plans", "Plans answered, by their X-Plan-Status.",
            ["kind", "plan_status"], registry=r,
        )  # fmt: skip
        self.in_progress = Gauge(
            "imagine_requests_in_progress", "HTTP requests being served now.", registry=r
        )
        self.plan_inflight = Gauge(
            "imagine_plan_inflight",
            "POST /plan requests accepted by the in-flight guard (being received or run).",
            registry=r,
        )
        r.register(_StateCollector(runtime, api_version, version))
        ProcessCollector(registry=r)

    def exposition(self) -> bytes:
        """The registry in the Prometheus text format."""
        return generate_latest(self.registry)

    def observe(
        self,
        method: str,
        path: str,
        kind: str,
        status: int,
        seconds: float,
        stages_ms: dict[str, float],
        plan_status: str | None,
    ) -> None:
        """Record one answered request."""
        labels = (method, path, kind, str(status))
        self.requests.labels(*labels).inc()
        self.latency.labels(*labels).observe(seconds)
        for stage, ms in stages_ms.items():
            self.stages.labels(kind, stage).observe(ms / 1e3)
        if plan_status is not None:
            self.plans.labels(kind, plan_status).inc()


# -- stage timings from the response -------------------------------------------------------


def parse_timings(header: str | None, body: bytes | None) -> dict[str, float]:
    """Stage milliseconds of a plan response: the ``X-Timings-Ms`` header (``decode=1.2,...``)
    when given, else the ``timings_ms`` object of a JSON body. Malformed input gives ``{}``;
    stage names are bounded (``[a-z_]{1,32}``) so a label set cannot grow without limit."""
    raw: dict[str, object] = {}
    if header:
        for item in header.split(","):
            name, _, value = item.partition("=")
            raw[name.strip()] = value.strip()
    elif body:
        at = body.rfind(_TIMINGS_KEY)
        if at >= 0:
            try:
                tail = body[at + len(_TIMINGS_KEY) :].decode("utf-8", "replace")
                value, _ = json.JSONDecoder().raw_decode(tail)
            except ValueError:
                value = None
            if isinstance(value, dict):
                raw = value
    out: dict[str, float] = {}
    for stage, raw_ms in raw.items():
        try:
            ms = float(str(raw_ms))  # any JSON value: numbers parse, the rest is skipped
        except ValueError:
            continue
        if _STAGE.fullmatch(stage) and ms >= 0:
            out[stage] = ms
    return out


# -- the middleware ------------------------------------------------------------------------


def _client_of(scope: Scope) -> str | None:
    client = scope.get("client")
    return str(client[0]) if client else None


def _app_paths(app: object) -> frozenset[str]:
    """The paths of ``app``'s routes: its top-level routes and those of its OpenAPI schema
    (included routers are not listed flat in ``app.routes``)."""
    paths = {
        p for r in getattr(app, "routes", ()) if isinstance(p := getattr(r, "path", None), str)
    }
    openapi = getattr(app, "openapi", None)
    if callable(openapi):
        with contextlib.suppress(Exception):  # a label is no reason to fail a request
            paths |= set(openapi().get("paths", {}))
    return frozenset(paths)


class RequestObserver:
    """ASGI middleware (the outermost): request id, metrics and the access-log line.

    ``metrics`` None records nothing; ``log`` False writes no access line (the request id is
    always given and returned)."""

    def __init__(self, app: ASGIApp, metrics: ServiceMetrics | None, log: bool = True) -> None:
        self.app = app
        self.metrics = metrics
        self.log = log
        self._paths: frozenset[str] | None = None

    def _route_path(self, scope: Scope) -> str:
        """The metrics' ``path`` label: the template of the route that served the request; for
        a request refused before routing (the guards' 413 / 503) the app's route of that exact
        path; ``other`` for anything else (so stray URLs add no label values)."""
        path = getattr(scope.get("route"), "path", None)
        if isinstance(path, str):
            return path
        if self._paths is None:
            self._paths = _app_paths(scope.get("app"))
        raw = scope.get("path")
        return raw if raw in self._paths else "other"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        incoming = None
        for name, value in scope.get("headers", ()):
            if name == b"x-request-id":
                incoming = sane_request_id(value.decode("latin-1"))
                break
        record = RequestRecord(request_id=incoming or uuid.uuid4().hex)
        scope[_SCOPE_KEY] = record
        rid_header = (b"x-request-id", record.request_id.encode("latin-1"))
        # Plan responses are read for their timings only when something records them.
        is_plan = scope.get("path") == "/plan" and (self.metrics is not None or self.log)
        status = 500
        timings_header: str | None = None
        plan_status: str | None = None
        json_body = False
        chunks: list[bytes] = []

        async def observed_send(message: Message) -> None:
            nonlocal status, timings_header, plan_status, json_body
            if message["type"] == "http.response.start":
                status = int(message["status"])
                headers = list(message.get("headers", ()))
                has_id = False
                for name, value in headers:
                    key = name.lower()
                    if key == b"x-request-id":
                        has_id = True
                    elif is_plan and key == b"x-timings-ms":
                        timings_header = value.decode("latin-1")
                    elif is_plan and key == b"x-plan-status":
                        plan_status = value.decode("latin-1")
                    elif is_plan and key == b"content-type":
                        json_body = value.startswith(b"application/json")
                if not has_id:
                    headers.append(rid_header)
                message = {**message, "headers": headers}
            elif (
                message["type"] == "http.response.body"
                and is_plan
                and status == 200
                and json_body
                and timings_header is None
            ):
                chunks.append(message.get("body", b""))
            await send(message)

        if self.metrics is not None:
            self.metrics.in_progress.inc()
        try:
            await self.app(scope, receive, observed_send)
        finally:
            if self.metrics is not None:
                self.metrics.in_progress.dec()
            seconds = time.perf_counter() - record.start
            stages = (
                parse_timings(timings_header, b"".join(chunks) if chunks else None)
                if is_plan and status == 200 else {}
            )  # fmt: skip
            method = str(scope.get("method", ""))
            if self.metrics is not None:
                self.metrics.observe(
                    method,
                    self._route_path(scope),
                    record.kind,
                    status,
                    seconds,
                    stages,
                    plan_status,
                )
            if self.log:
                self._log(scope, method, record, status, seconds, stages, plan_status)

    @staticmethod
    def _log(
        scope: Scope,
        method: str,
        record: RequestRecord,
        status: int,
        seconds: float,
        stages: dict[str, float],
        plan_status: str | None,
    ) -> None:
        if not access_log.isEnabledFor(logging.INFO):
            return
        path = str(scope.get("path", ""))
        ms = round(seconds * 1e3, 3)
        fields: dict[str, Any] = {
            "request_id": record.request_id,
            "method": method,
            "path": path,
            "status": status,
            "kind": record.kind,
            "duration_ms": ms,
            "stages_ms": {k: round(v, 3) for k, v in stages.items()},
            "plan_status": plan_status,
            "client": _client_of(scope),
        }
        access_log.info(
            "%s %s %d %s %.1f ms", method, path, status, record.kind, ms,
            extra={"access": fields},
        )  # fmt: skip


# -- log formats ---------------------------------------------------------------------------


class JsonFormatter(logging.Formatter):
    """One JSON object per record: ``time`` (UTC, ISO 8601), ``level``, ``logger``,
    ``message``; an access record adds its fields (``request_id``, ``method``, ``path``,
    ``status``, ``kind``, ``duration_ms``, ``stages_ms``, ``plan_status``, ``client``) at the
    top level, and
    a record with an exception its traceback as ``exc_info``."""

    def format(self, record: logging.LogRecord) -> str:
        doc: dict[str, Any] = {
            "time": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        access = getattr(record, "access", None)
        if isinstance(access, dict):
            doc.update(access)
        if record.exc_info:
            doc["exc_info"] = self.formatException(record.exc_info)
        return json.dumps(doc, separators=(",", ":"), default=str)


class TextFormatter(logging.Formatter):
    """``LEVEL:     logger: message`` (uvicorn's style); an access record adds
    ``id=... client=... stages=decode=1.2,...``."""

    def __init__(self) -> None:
        super().__init__("%(levelname)s:     %(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        line = super().format(record)
        access = getattr(record, "access", None)
        if isinstance(access, dict):
            stages = ",".join(f"{k}={v:.1f}" for k, v in access.get("stages_ms", {}).items())
            line += f" id={access.get('request_id')} client={access.get('client')}"
            if stages:
                line += f" stages={stages}"
        return line


def configure_logging(
    log_format: Literal["json", "text"], level: str, stream: Any = None
) -> logging.Handler:
    """Send every log record (the service's, uvicorn's, the access lines) to one handler on
    ``stream`` (default stderr) in ``log_format`` at ``level``; returns the handler. Run
    uvicorn with ``log_config=None`` so its loggers propagate here."""
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonFormatter() if log_format == "json" else TextFormatter())
    logging.basicConfig(level=level.upper(), handlers=[handler], force=True)
    return handler
