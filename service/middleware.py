"""ASGI middleware that guards the service before a request body is parsed: the request size
limit (413) and the limit on plan requests in flight (503 with Retry-After). Their error bodies
carry the request id ``service.observability.RequestObserver`` (the outermost middleware) gave
the request."""

from __future__ import annotations

from prometheus_client import Gauge
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import error_response
from service.observability import request_id_of
from service.settings import MB

__all__ = ["UploadLimit", "InflightLimit"]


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
                    await error_response(413, None, reason, request_id=request_id_of(scope))(
                        scope, receive, send
                    )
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
                        refusal = error_response(413, None, reason, request_id=request_id_of(scope))
                        await refusal(scope, receive, send)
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
    stay under ``limit`` x the request size limit. ``gauge`` (optional) follows ``active``."""

    def __init__(
        self, app: ASGIApp, limit: int, retry_after_s: int, gauge: Gauge | None = None
    ) -> None:
        self.app = app
        self.limit = limit
        self.retry_after_s = retry_after_s
        self.gauge = gauge
        self.active = 0

    def _set_active(self, value: int) -> None:
        self.active = value
        if self.gauge is not None:
            self.gauge.set(value)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") != "/plan" or scope.get(
            "method"
        ) != "POST":
            await self.app(scope, receive, send)
            return
        if self.active >= self.limit:
            reason = f"busy: {self.active} plan requests are being received or run"
            await error_response(
                503, None, reason, {"Retry-After": str(self.retry_after_s)},
                request_id=request_id_of(scope),
            )(scope, receive, send)  # fmt: skip
            return
        self._set_active(self.active + 1)  # one event loop: no lock needed
        try:
            await self.app(scope, receive, send)
        finally:
            self._set_active(self.active - 1)
