"""POST /admin/reload: reload the library now, and answer with the outcome.

Exists only when the ``admin_token`` setting is set; the caller sends it as
``Authorization: Bearer <token>``. The worker that takes the request validates and
swaps the library itself (a refusal is a 409 ``reload-refused`` problem, and nothing
changes anywhere); a library it took is then announced to the other workers through the
pointer file (:mod:`server.reload`), each of which validates it again for itself.
"""

from __future__ import annotations

import hmac
from pathlib import Path
from typing import Literal

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, ConfigDict, Field, SecretStr
from starlette.responses import Response

from ..problems import ProblemError
from ..reload import Reloader, read_pointer
from ..schemas import Problem
from ..service import encode

__all__ = ["admin_router", "ReloadRequest", "ReloadAnswer"]

MAX_PATH_CHARS = 4096


class ReloadRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    path: str | None = Field(
        None,
        min_length=1,
        max_length=MAX_PATH_CHARS,
        description="library file to serve from now on, as the service sees it; default "
        "the one served now (re-read: publish the new file by renaming it over the old)",
    )


class ReloadAnswer(BaseModel):
    outcome: Literal["swapped", "unchanged"]
    path: str
    checksum: str = Field(description="SHA-256 of the library served from now on")
    previous: str | None = Field(description="SHA-256 of the library served before")
    workers_notified: bool = Field(
        description="the other workers were pointed at it (they reload within reload_poll)"
    )


def admin_router(token: SecretStr) -> APIRouter:
    expected = token.get_secret_value().encode()

    def authorized(request: Request) -> None:
        scheme, _, given = request.headers.get("authorization", "").partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(given.encode(), expected):
            raise ProblemError(
                "unauthorized",
                "POST /admin/reload needs the header `Authorization: Bearer <admin token>`",
                headers={"WWW-Authenticate": "Bearer"},
            )

    router = APIRouter(tags=["admin"], dependencies=[Depends(authorized)])

    @router.post(
        "/admin/reload",
        response_model=ReloadAnswer,
        summary="Validate a library in full and swap it in without downtime",
        responses={
            401: {"model": Problem, "description": "unauthorized"},
            409: {"model": Problem, "description": "reload-refused: `detail` says why"},
        },
    )
    async def reload(request: Request, body: ReloadRequest | None = None) -> Response:
        reloader: Reloader = request.app.state.reloader
        path = _path(request, body)
        outcome = await reloader.reload(path, via="admin")
        if outcome.outcome == "refused":
            raise ProblemError(
                "reload-refused",
                f"{path} was refused and the library served before keeps serving: {outcome.reason}",
            )
        notified = outcome.outcome == "swapped" and reloader.control_dir is not None
        if outcome.outcome == "swapped":
            reloader.point_others(path)
        return Response(
            encode(
                {
                    "outcome": outcome.outcome,
                    "path": str(path),
                    "checksum": outcome.checksum,
                    "previous": outcome.previous,
                    "workers_notified": notified,
                }
            ),
            media_type="application/json",
        )

    return router


def _path(request: Request, body: ReloadRequest | None) -> Path:
    if body is not None and body.path is not None:
        return Path(body.path)
    reloader: Reloader = request.app.state.reloader
    if reloader.control_dir is not None and (p := read_pointer(reloader.control_dir)):
        return p.path
    current = reloader.holder.current
    if current is not None:
        return current.path
    configured = request.app.state.settings.library
    if configured is None:
        raise ProblemError("reload-refused", "no library path is configured; send `path`")
    return Path(configured)
