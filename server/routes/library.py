"""Metadata of the library being served."""

from __future__ import annotations

from fastapi import APIRouter
from starlette.responses import Response

from ..deps import LibraryDep
from ..schemas import Problem, Schemas
from ..service import encode

NOT_READY = {503: {"model": Problem, "description": "no valid library is loaded"}}


def library_router(schemas: Schemas) -> APIRouter:
    router = APIRouter(tags=["library"])

    @router.get(
        "/library",
        response_model=schemas.LibraryInfo,
        summary="Parameters, cost, axes (units, bounds), counts, checksum and provenance",
        responses=NOT_READY,
    )
    async def library(lib: LibraryDep) -> Response:
        return Response(encode(lib.metadata), media_type="application/json")

    return router
