"""ASGI middleware bounding what a worker takes on: request bodies, and requests at once.

uvicorn has no body limit of its own, and it queues without bound: past its capacity, a
worker would keep accepting work it then answers later and later. :class:`ConcurrencyLimit`
answers 503 overloaded with Retry-After at once instead, without reading the body, so a
refusal costs microseconds and the requests already taken on keep their latency.
"""

from __future__ import annotations

from collections.abc import Collection

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from . import metrics
from .problems import BodyTooLarge, overloaded_response

__all__ = ["BodySizeLimit", "ConcurrencyLimit", "UNLIMITED_PATHS"]

# Probes and the metrics scrape stay answerable under overload: they are cheap, and they
# are how an operator sees the overload.
UNLIMITED_PATHS = frozenset({"/livez", "/readyz", "/metrics"})


class BodySizeLimit:
    """Answer 413 problem+json to bodies over ``max_bytes``, declared or streamed.

    A ``Content-Length`` over the limit is refused before the body is read; a chunked
    body is counted as it arrives and refused as soon as it passes the limit.
    """

    def __init__(self, app: ASGIApp, max_bytes: int):
        self.app, self.max_bytes = app, int(max_bytes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = -1
                if declared > self.max_bytes or declared < 0:
                    refused = BodyTooLarge(declared, self.max_bytes)
                    await refused.response(scope.get("path"))(scope, receive, send)
                    return
        seen = 0
        started = False

        async def counted() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise BodyTooLarge(seen, self.max_bytes)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counted, tracking_send)
        except BodyTooLarge as exc:  # no route's handler answered it (the fast path)
            if not started:
                await exc.response(scope.get("path"))(scope, receive, send)


class ConcurrencyLimit:
    """Answer 503 overloaded (Retry-After) once ``max_requests`` are being handled.

    Counts the HTTP requests inside the app now, per process; the probe and metrics
    paths (:data:`UNLIMITED_PATHS`) are neither counted nor refused.
    """

    def __init__(
        self, app: ASGIApp, max_requests: int, retry_after: int, endpoints: Collection[str] = ()
    ):
        self.app, self.max_requests, self.retry_after = app, int(max_requests), int(retry_after)
        self.endpoints = frozenset(endpoints)  # route templates: the metric's labels
        self.active = 0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") in UNLIMITED_PATHS:
            await self.app(scope, receive, send)
            return
        if self.active >= self.max_requests:
            path = scope.get("path", "")
            endpoint = path if path in self.endpoints else metrics.UNMATCHED
            metrics.OVERLOADED.labels(endpoint, "concurrency").inc()
            response = overloaded_response(
                f"{self.active} requests are being handled, the limit of this worker; "
                f"retry after {self.retry_after} s",
                path,
                self.retry_after,
            )
            await response(scope, receive, send)
            return
        self.active += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.active -= 1
