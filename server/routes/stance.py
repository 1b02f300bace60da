"""Stance plans: one point, or a batch answered in one vectorised lookup.

(No ``from __future__ import annotations`` here: the request models are built per app,
so FastAPI must see them as objects, not as names to resolve.)
"""

import anyio
import anyio.to_thread
from fastapi import APIRouter, Request
from starlette.responses import Response

import trajlib as tl
from client.arrays import ARRAYS

from .. import metrics, service
from ..deps import LibraryDep, SettingsDep
from ..problems import ProblemError
from ..schemas import Problem, Schemas

ARRAYS_DOC = (
    "with `Accept: application/x-hopper-arrays`: the same answer as a JSON header and raw "
    "little-endian float64 arrays (layout: client/arrays.py, docs/service.md)"
)
# The 200 answer's second media type (client.arrays), besides the JSON of the response model.
ARRAYS_200 = {
    200: {
        "content": {
            ARRAYS: {
                "schema": {"type": "string", "format": "binary"},
                "description": ARRAYS_DOC,
            }
        }
    }
}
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


def _answer(request: Request, body: dict) -> Response:
    """JSON, or the binary layout where the request's Accept header asks for it."""
    content, media = service.render(body, request.headers.get("accept"))
    return Response(content, media_type=media)


def stance_router(schemas: Schemas) -> APIRouter:
    router = APIRouter(tags=["stance"])
    StanceQuery, StanceBatchQuery = schemas.StanceQuery, schemas.StanceBatchQuery
    StanceSolveQuery = schemas.StanceSolveQuery

    @router.post(
        "/stance",
        response_model=schemas.StanceAnswer,
        summary="The stance plan at one touchdown state",
        responses=ERRORS | ARRAYS_200,
    )
    async def stance(q: StanceQuery, lib: LibraryDep, settings: SettingsDep, request: Request):  # type: ignore[valid-type]
        try:
            a = service.stance(lib, q)
        except tl.LookupFailed as exc:
            if not (q.solve_online and service.online_fallback_allowed(exc, q.require_feasible)):
                raise
            a = await _solve_online(request, lib, q, settings)
        return _answer(request, service.stance_answer_body(lib, a, q.include_nodes))

    @router.post(
        "/stance/solve",
        response_model=schemas.StanceAnswer,
        summary="A stance plan solved online, anywhere in the physical domain",
        description="Solves the library's problem at the point under the service's time "
        "limit (`source: solver`), for points outside the grid. Slower than /v1/stance by "
        "two orders of magnitude; the number of solves at once is bounded.",
        responses=ERRORS | ARRAYS_200,
    )
    async def stance_solve(
        q: StanceSolveQuery, lib: LibraryDep, settings: SettingsDep, request: Request
    ):  # type: ignore[valid-type]
        a = await _solve_online(request, lib, q, settings)
        return _answer(request, service.stance_answer_body(lib, a, q.include_nodes))

    @router.post(
        "/stance/batch",
        response_model=schemas.StanceBatchAnswer,
        summary="Stance plans at many touchdown states, answered vectorised",
        responses=ERRORS | ARRAYS_200,
    )
    async def stance_batch(q: StanceBatchQuery, lib: LibraryDep, request: Request):  # type: ignore[valid-type]
        return _answer(request, service.stance_batch(lib, q))

    return router
