"""Prometheus metrics of the service (prometheus-client), and the /metrics answer.

The metrics are module-level, one set per process, as Prometheus clients expect.

Several workers: ``hopper-serve`` points ``PROMETHEUS_MULTIPROC_DIR`` at a fresh directory
of its own before the workers start (prometheus-client reads it when it is imported), so
every worker writes its samples there, and /metrics, whichever worker answers it,
aggregates them all: counters and histograms summed over the workers, gauges per worker
(a ``pid`` label) or summed, as each gauge says. Without that variable (one process, or
the app in-process) /metrics shows this process's own registry.

Endpoint labels are the paths of the app's routes (``/v1/stance``; none has a path
parameter), so a scan of random URLs cannot grow the label set: any other path is
``unmatched``.
"""

from __future__ import annotations

import os

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    REGISTRY,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
    multiprocess,
)
from starlette.responses import Response

__all__ = [
    "REQUESTS",
    "ERRORS",
    "LATENCY",
    "IN_FLIGHT",
    "OVERLOADED",
    "RELOADS",
    "LIBRARY",
    "UNMATCHED",
    "LOG_DROPPED",
    "metrics_response",
    "multiprocess_dir",
]

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"
UNMATCHED = "unmatched"  # endpoint label of a path no route matches
# s; the library answers take about a millisecond, online solves up to the time limit.
LATENCY_BUCKETS = (
    0.0005,
    0.001,
    0.002,
    0.005,
    0.01,
    0.02,
    0.05,
    0.1,
    0.2,
    0.5,
    1.0,
    2.0,
    5.0,
    10.0,
)

REQUESTS = Counter(
    "hopper_http_requests", "HTTP requests answered", ["endpoint", "method", "status"]
)
ERRORS = Counter(
    "hopper_http_errors", "HTTP answers with a 4xx or 5xx status", ["endpoint", "status"]
)
LATENCY = Histogram(
    "hopper_http_request_duration_seconds",
    "Time from the request's arrival at the app to the end of its answer",
    ["endpoint"],
    buckets=LATENCY_BUCKETS,
)
IN_FLIGHT = Gauge(
    "hopper_http_in_flight", "Requests being handled now", multiprocess_mode="livesum"
)
OVERLOADED = Counter(
    "hopper_overloaded",
    "Requests refused with 503 overloaded (concurrency: the request limit; "
    "online: every online-solve slot busy)",
    ["endpoint", "limit"],
)
RELOADS = Counter(
    "hopper_library_reloads",
    "Library reloads by outcome (swapped, unchanged, refused), summed over workers",
    ["outcome"],
)
LIBRARY = Gauge(
    "hopper_library_info",
    "1 for the library (by SHA-256) a worker serves, 0 for one it served before",
    ["checksum"],
    multiprocess_mode="liveall",
)

LOG_DROPPED = Counter(
    "hopper_log_dropped",
    "Log lines (mostly access lines) dropped because stderr did not keep up",
)


def multiprocess_dir() -> str | None:
    """The multiprocess directory in use, if any."""
    return os.environ.get(MULTIPROC_ENV) or None


def metrics_response() -> Response:
    """The Prometheus text exposition of every worker (or of this process)."""
    if multiprocess_dir() is not None:
        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry)
    else:
        registry = REGISTRY
    return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
