"""Pure ASGI middleware: the request-body limit, the concurrency limit, the response counter.

Plain ASGI (no `BaseHTTPMiddleware`, which buffers and adds a task per request). Starlette's
own body limit answers `text/plain` whenever Content-Length is over the limit, even replacing
a JSON error, and our contract is `{"detail": ...}` on every error; hence `BodyLimitMiddleware`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from fastapi import HTTPException
from fastapi.responses import JSONResponse
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.metrics import ServiceMetrics

UNMATCHED_ROUTE = "unmatched"
METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
"""Any other method token is counted as `OTHER` (clients choose it, so it is unbounded)."""


class BodyLimitMiddleware:
    """413 for bodies over `max_body_bytes` (or the path's own limit in `path_limits`, e.g. a
    dataset upload), counted as received (chunked bodies too).

    A declared Content-Length over the limit is refused before the app runs; otherwise the
    bytes are counted as the app reads them, and the read that crosses the limit raises a 413
    `HTTPException`, which FastAPI's handler answers (JSON) before any parsing happens.
    """

    def __init__(
        self, app: ASGIApp, max_body_bytes: int, path_limits: Mapping[str, int] | None = None
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.path_limits = dict(path_limits or {})

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.path_limits.get(scope["path"], self.max_body_bytes)
        too_large = f"request body exceeds {limit} bytes"
        declared = Headers(scope=scope).get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            await JSONResponse({"detail": too_large}, status_code=413)(scope, receive, send)
            return
        received = 0

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise HTTPException(413, too_large)
            return message

        await self.app(scope, counting_receive, send)


@dataclass
class InFlight:
    """Requests being handled now, probes and metrics excepted: what the concurrency limit
    counts, and how a predict route knows that no other request could share its batch."""

    count: int = 0


class ConcurrencyLimitMiddleware:
    """503 + Retry-After, at once, for a request arriving while `max_requests` others are being
    handled; the paths in `exempt` (health probes, metrics) are always answered.

    One event loop runs every request, so a plain counter (`in_flight`, shared with the
    routes) is exact. Unlike uvicorn's `--limit-concurrency` (which counts connections and
    answers text/plain without Retry-After), this answers the API's JSON error with the retry
    hint.
    """

    def __init__(
        self,
        app: ASGIApp,
        max_requests: int,
        retry_after_s: int,
        exempt: frozenset[str],
        in_flight: InFlight,
    ) -> None:
        self.app = app
        self.max_requests = max_requests
        self.retry_after_s = retry_after_s
        self.exempt = exempt
        self.in_flight = in_flight

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in self.exempt:
            await self.app(scope, receive, send)
            return
        in_flight = self.in_flight
        if in_flight.count >= self.max_requests:
            busy = JSONResponse(
                {"detail": f"{in_flight.count} requests in progress, the most this server takes"},
                status_code=503,
                headers={"Retry-After": str(self.retry_after_s)},
            )
            await busy(scope, receive, send)
            return
        in_flight.count += 1
        try:
            await self.app(scope, receive, send)
        finally:
            in_flight.count -= 1


class ResponseCounterMiddleware:
    """Counts responses by route template (`/models/{model_id}`, never the raw path, so the
    series stay bounded) and status code."""

    def __init__(self, app: ASGIApp, metrics: ServiceMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = 500  # what the client sees if the app raises before answering

        async def send_and_record(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_record)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", UNMATCHED_ROUTE)
            method = scope["method"] if scope["method"] in METHODS else "OTHER"
            self.metrics.http_requests.labels(method, template, str(status)).inc()
