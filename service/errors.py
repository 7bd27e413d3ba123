"""One JSON error shape for every 4xx/5xx the service sends, and the handlers that make it.

Body: ``{"error": {"status": 422, "field": "scan", "reason": "...", "request_id": "..."}}``.
``field`` names the form field (or query/path parameter) at fault, or is null when no single
field is; ``request_id`` is the request's id (``service.observability``, also in the
``X-Request-ID`` response header), null only outside the app's middleware.
FastAPI's own validation errors and Starlette's HTTP errors (404, 405) are rewritten to it.

The library's domain errors (``perception.errors``) map to statuses here and only here:
``InputError`` 422, ``UnsupportedInput`` 415, ``ModelUnavailable`` 503, ``DeadlineExceeded``
504. Any other ``ValueError`` the library raises while serving a request is still about the
input it was given, so it is a 422 (logged with its traceback), never a 500.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from perception.errors import DeadlineExceeded, InputError, ModelUnavailable, UnsupportedInput
from service.observability import REQUEST_ID_HEADER, request_id_of

__all__ = ["ServiceError", "error_response", "install_error_handlers"]

log = logging.getLogger("service")


class ServiceError(Exception):
    """A request the service refuses: HTTP ``status``, the ``field`` at fault and why."""

    def __init__(
        self,
        status: int,
        field: str | None,
        reason: str,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(f"{field}: {reason}" if field else reason)
        self.status = status
        self.field = field
        self.reason = reason
        self.headers = headers or {}


def error_response(
    status: int,
    field: str | None,
    reason: str,
    headers: dict[str, str] | None = None,
    request_id: str | None = None,
) -> JSONResponse:
    """The error body (``ErrorResponse``) as a response; with a ``request_id``, also in the
    ``X-Request-ID`` header (so a 500 sent outside the middleware carries it too)."""
    body = {"error": {"status": status, "field": field, "reason": reason, "request_id": request_id}}
    if request_id is not None:
        headers = {**(headers or {}), REQUEST_ID_HEADER: request_id}
    return JSONResponse(body, status_code=status, headers=headers)


def _field_of(loc: tuple | list) -> str | None:
    # FastAPI locations look like ("body", "goal") or ("query", "x"); the first is the source.
    parts = [str(p) for p in loc[1:]] if len(loc) > 1 else [str(p) for p in loc]
    return ".".join(parts) or None


def _rid(request: Request) -> str | None:
    return request_id_of(request.scope)


def install_error_handlers(app: FastAPI) -> None:
    """Route every exception the app can raise to the one JSON error shape."""

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError) -> JSONResponse:
        return error_response(exc.status, exc.field, exc.reason, exc.headers, _rid(request))

    @app.exception_handler(InputError)
    async def _input_error(request: Request, exc: InputError) -> JSONResponse:
        status = 415 if isinstance(exc, UnsupportedInput) else 422
        return error_response(status, exc.field, exc.reason, request_id=_rid(request))

    @app.exception_handler(ModelUnavailable)
    async def _model_unavailable(request: Request, exc: ModelUnavailable) -> JSONResponse:
        return error_response(503, exc.field, exc.reason, request_id=_rid(request))

    @app.exception_handler(DeadlineExceeded)
    async def _deadline(request: Request, exc: DeadlineExceeded) -> JSONResponse:
        return error_response(504, None, str(exc), request_id=_rid(request))

    @app.exception_handler(ValueError)
    async def _value_error(request: Request, exc: ValueError) -> JSONResponse:
        # Not an InputError, yet raised by a library stage on the request's input: a 422 for
        # the client, and a traceback in the log so the stage learns to say which input.
        log.warning("a ValueError that is not an InputError reached the service", exc_info=exc)
        return error_response(422, None, f"invalid input: {exc}", request_id=_rid(request))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        if not errors:
            return error_response(422, None, "invalid request", request_id=_rid(request))
        first = errors[0]
        field = _field_of(first.get("loc", ()))
        msg = str(first.get("msg", "invalid value"))
        if first.get("type") == "missing":
            msg = "required field is missing"
        more = f" (and {len(errors) - 1} more problem(s))" if len(errors) > 1 else ""
        return error_response(422, field, msg + more, request_id=_rid(request))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return error_response(
            exc.status_code, None, str(exc.detail), dict(exc.headers or {}), _rid(request)
        )

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        # A bug, not bad input: log the traceback, answer in the same shape without details.
        log.exception("unhandled error while serving a request")
        return error_response(
            500, None, f"internal error ({type(exc).__name__})", request_id=_rid(request)
        )
