"""Liveness, readiness and the Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter
from starlette.responses import Response

from ..deps import HolderDep
from ..drain import DRAINING
from ..metrics import metrics_response
from ..problems import problem_response
from ..schemas import Health, Problem
from ..service import encode

router = APIRouter(tags=["health"])


@router.get("/livez", response_model=Health, summary="The process is up")
async def livez() -> Response:
    return Response(encode({"status": "alive"}), media_type="application/json")


@router.get(
    "/readyz",
    response_model=Health,
    summary="A valid library is loaded",
    responses={503: {"model": Problem, "description": "no valid library; `detail` says why"}},
)
async def readyz(holder: HolderDep) -> Response:
    if DRAINING.is_set():
        return problem_response("not-ready", "shutting down: draining requests", "/readyz")
    if holder.current is None:
        return problem_response("not-ready", holder.reason, "/readyz")
    return Response(
        encode({"status": "ready", "checksum": holder.current.checksum}),
        media_type="application/json",
    )


@router.get("/metrics", include_in_schema=False)
async def prometheus_metrics() -> Response:
    """Prometheus text format, every worker's samples (see server.metrics)."""
    return metrics_response()
