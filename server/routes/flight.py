"""Flight plans: the closed-form minimum-jerk leg swing from a liftoff state."""

from fastapi import APIRouter
from starlette.responses import Response

from .. import service
from ..deps import LibraryDep
from ..schemas import Schemas
from .stance import ERRORS


def flight_router(schemas: Schemas) -> APIRouter:
    router = APIRouter(tags=["flight"])
    FlightQuery = schemas.FlightQuery

    @router.post(
        "/flight",
        response_model=schemas.FlightAnswer,
        summary="The flight plan from a liftoff state to the gait's touchdown angle",
        responses=ERRORS,
    )
    async def flight(q: FlightQuery, lib: LibraryDep):  # type: ignore[valid-type]
        return Response(service.flight(lib, q), media_type="application/json")

    return router
