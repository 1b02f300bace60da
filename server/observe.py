"""ASGI middleware that observes every request: Prometheus metrics and one JSON log line.

For each HTTP request, once its answer is sent: the request counter, the latency
histogram and (for a 4xx or 5xx) the error counter of its endpoint (:mod:`.metrics`),
and one line of JSON on the ``hopper.access`` logger: time, worker pid, method, path,
endpoint, status, duration, bytes sent and the checksum of the library that answered.
Never a payload: neither the request body nor the answer is logged. The answering
library's checksum is also sent as the ``X-Library-Checksum`` header, and while the
process drains (:mod:`server.drain`) every answer carries ``Connection: close``.

The middleware is the outermost one, so the 503s of the concurrency limit and the 413s
of the body limit are counted too.
"""

from __future__ import annotations

import atexit
import logging
import logging.handlers
import os
import queue
import sys
import time
from collections.abc import Collection

import orjson
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from . import metrics
from .drain import DRAINING

__all__ = ["Observe", "CHECKSUM_KEY", "CHECKSUM_HEADER", "configure_logging"]

access_log = logging.getLogger("hopper.access")
CHECKSUM_KEY = "hopper.checksum"  # scope key the library dependency fills in
CHECKSUM_HEADER = b"x-library-checksum"
_CLOSE = (b"connection", b"close")
_MS = 1e3
MAX_LOGGED_PATH = 200  # characters of the request path in a log line
LOG_QUEUE_LINES = 10_000  # access-log lines waiting for stderr before lines are dropped


class _DroppingQueueHandler(logging.handlers.QueueHandler):
    """Hand records to the writer thread; if its queue is full, drop and count them."""

    def enqueue(self, record: logging.LogRecord) -> None:
        try:
            self.queue.put_nowait(record)
        except queue.Full:
            metrics.LOG_DROPPED.inc()


class _JsonLines(logging.Formatter):
    """Access lines as they are (already JSON); any other record as one JSON object.

    A record logged with ``extra={"fields": {...}}`` has those fields in its object.
    """

    def format(self, record: logging.LogRecord) -> str:
        if record.name == access_log.name:
            return record.getMessage()
        line = {
            "ts": record.created,
            "level": record.levelname.lower(),
            "logger": record.name,
            "pid": record.process,
            "message": record.getMessage(),
        }
        line.update(getattr(record, "fields", None) or {})  # structured extras of a record
        return orjson.dumps(line, default=str).decode()


_listener: logging.handlers.QueueListener | None = None


def configure_logging(access: bool) -> None:
    """The service's logs (``hopper.*``) as JSON lines on stderr, set up once per process.

    ``access``: also one line per request (``hopper.access``, level INFO). Nothing
    waits for stderr: records go through a bounded queue to a writer thread, and when the
    reader of stderr falls behind (or never reads, as a pipe nobody drains), records
    past :data:`LOG_QUEUE_LINES` are dropped and counted
    (``hopper_log_dropped_total``) instead of blocking the event loop.
    """
    global _listener
    access_log.setLevel(logging.INFO if access else logging.WARNING)
    if _listener is not None:
        return
    root = logging.getLogger("hopper")
    root.setLevel(logging.INFO)
    root.propagate = False
    lines: queue.Queue = queue.Queue(maxsize=LOG_QUEUE_LINES)
    writer = logging.StreamHandler(sys.stderr)
    writer.setFormatter(_JsonLines())
    _listener = logging.handlers.QueueListener(lines, writer)
    _listener.start()
    atexit.register(_listener.stop)
    root.addHandler(_DroppingQueueHandler(lines))


class Observe:
    """Count, time and log every HTTP request (see the module docstring).

    Parameters
    ----------
    app : ASGI app
    endpoints : collection of str
        The paths of the app's routes (fixed paths, no parameters): a request's label is
        its path if it is one of them, else ``unmatched``.
    """

    def __init__(self, app: ASGIApp, endpoints: Collection[str] = ()):
        self.app, self.endpoints = app, frozenset(endpoints)
        self.pid = os.getpid()

    def _endpoint(self, scope: Scope) -> str:
        path = scope.get("path", "")
        return path if path in self.endpoints else metrics.UNMATCHED

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status, sent = 500, 0

        async def observed_send(message: Message) -> None:
            nonlocal status, sent
            if message["type"] == "http.response.start":
                status = message["status"]
                checksum = scope.get(CHECKSUM_KEY)
                extra = [] if checksum is None else [(CHECKSUM_HEADER, checksum.encode())]
                if DRAINING.is_set():  # shutting down: close after this answer (server.drain)
                    extra.append(_CLOSE)
                if extra:
                    message = {**message, "headers": [*message.get("headers", ()), *extra]}
            elif message["type"] == "http.response.body":
                sent += len(message.get("body", b""))
            await send(message)

        metrics.IN_FLIGHT.inc()
        try:
            await self.app(scope, receive, observed_send)
        finally:
            metrics.IN_FLIGHT.dec()
            elapsed = time.perf_counter() - start
            endpoint = self._endpoint(scope)
            method = scope.get("method", "")
            metrics.REQUESTS.labels(endpoint, method, str(status)).inc()
            metrics.LATENCY.labels(endpoint).observe(elapsed)
            if status >= 400:
                metrics.ERRORS.labels(endpoint, str(status)).inc()
            if access_log.isEnabledFor(logging.INFO):
                access_log.info(
                    orjson.dumps(
                        {
                            "ts": time.time(),
                            "event": "request",
                            "pid": self.pid,
                            "method": method,
                            "path": scope.get("path", "")[:MAX_LOGGED_PATH],
                            "endpoint": endpoint,
                            "status": status,
                            "duration_ms": round(elapsed * _MS, 3),
                            "bytes": sent,
                            "checksum": scope.get(CHECKSUM_KEY),
                        }
                    ).decode()
                )
