"""Stance plans: one point, or a batch answered in one vectorised lookup.

(No ``from __future__ import annotations`` here: the request models are built per app,
so FastAPI must see them as objects, not as names to resolve.)
"""

import anyio
import anyio.to_thread
from fastapi import APIRouter, Request
from starlette.responses import Response

import trajlib as tl

from .. import metrics, service
from ..deps import LibraryDep, SettingsDep
from ..problems import ProblemError
from ..schemas import Problem, Schemas

ERRORS = {
    413: {"model": Problem, "description": "body-too-large"},
    422: {
        "model": Problem,
        "description": "invalid-request, invalid-parameter, outside-grid, unconverged-cell, "
        "infeasible or solve-failed (see `type`)",
    },
    503: {
        "model": Problem,
        "description": "not-ready, or overloaded (Retry-After): the request limit, or every "
        "online-solve slot busy",
    },
}


async def _solve_online(request: Request, lib, q, settings):
    """An online solve in a worker thread, or 503 overloaded at once if every slot is busy.

    Solves run under their own limiter (``online_concurrency`` threads), not anyio's
    default one, and never wait for a slot: a queue of solves would hold requests, and
    their connections, for up to ``online_time_limit`` each.
    """
    limiter: anyio.CapacityLimiter = request.app.state.online_limiter
    if limiter.available_tokens < 1:
        metrics.OVERLOADED.labels(request.url.path, "online").inc()
        raise ProblemError(
            "overloaded",
            f"all {settings.online_concurrency} online-solve slots are busy; "
            f"retry after {settings.retry_after} s",
            headers={"Retry-After": str(settings.retry_after)},
        )
    return await anyio.to_thread.run_sync(
        service.stance_online, lib, q, settings.online_time_limit, limiter=limiter
    )


def stance_router(schemas: Schemas) -> APIRouter:
    router = APIRouter(tags=["stance"])
    StanceQuery, StanceBatchQuery = schemas.StanceQuery, schemas.StanceBatchQuery
    StanceSolveQuery = schemas.StanceSolveQuery

    @router.post(
        "/stance",
        response_model=schemas.StanceAnswer,
        summary="The stance plan at one touchdown state",
        responses=ERRORS,
    )
    async def stance(q: StanceQuery, lib: LibraryDep, settings: SettingsDep, request: Request):  # type: ignore[valid-type]
        try:
            a = service.stance(lib, q)
        except tl.LookupFailed as exc:
            if not (q.solve_online and service.online_fallback_allowed(exc, q.require_feasible)):
                raise
            a = await _solve_online(request, lib, q, settings)
        body = service.stance_answer_body(lib, a, q.include_nodes)
        return Response(service.encode(body), media_type="application/json")

    @router.post(
        "/stance/solve",
        response_model=schemas.StanceAnswer,
        summary="A stance plan solved online, anywhere in the physical domain",
        description="Solves the library's problem at the point under the service's time "
        "limit (`source: solver`), for points outside the grid. Slower than /v1/stance by "
        "two orders of magnitude; the number of solves at once is bounded.",
        responses=ERRORS,
    )
    async def stance_solve(
        q: StanceSolveQuery, lib: LibraryDep, settings: SettingsDep, request: Request
    ):  # type: ignore[valid-type]
        a = await _solve_online(request, lib, q, settings)
        body = service.stance_answer_body(lib, a, q.include_nodes)
        return Response(service.encode(body), media_type="application/json")

    @router.post(
        "/stance/batch",
        response_model=schemas.StanceBatchAnswer,
        summary="Stance plans at many touchdown states, answered vectorised",
        responses=ERRORS,
    )
    async def stance_batch(q: StanceBatchQuery, lib: LibraryDep):  # type: ignore[valid-type]
        return Response(service.stance_batch(lib, q), media_type="application/json")

    return router
