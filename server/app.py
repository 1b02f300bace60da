"""The app factory: settings → library (read and validated once) → routers → app.

The library is read in the factory, not at import: uvicorn's workers start by spawn and
each calls the factory itself (``hopper-serve --workers N``). The OpenAPI schema is built
from the library's axes, so the bounds a client sees are the grid's. A missing, corrupt
or wrong-version library leaves the app alive but not ready: /livez answers 200, /readyz
and every /v1 route 503 problem+json with the reason.
"""

from __future__ import annotations

import logging

import anyio
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

import trajlib as tl
from client.protocol import API_PREFIX, PROBLEM_JSON

from .limits import BodySizeLimit
from .problems import install_handlers
from .routes.docs import install_docs
from .routes.flight import flight_router
from .routes.health import router as health_router
from .routes.library import library_router
from .routes.stance import stance_router
from .schemas import Problem, axis_bounds, build_schemas
from .settings import ServiceSettings, get_settings
from .state import LibraryHolder, load_library

__all__ = ["create_app", "app_from_env"]

log = logging.getLogger("hopper.service")


def _holder(settings: ServiceSettings) -> LibraryHolder:
    holder = LibraryHolder()
    if settings.library is None:
        return holder
    try:
        holder.current = load_library(settings.library, min_converged=settings.min_converged)
    except (OSError, tl.TrajlibError) as exc:
        holder.reason = f"{type(exc).__name__}: {exc}"
        log.error("not ready: %s", holder.reason)
    return holder


# Error responses every operation may give, beyond those a route declares.
_ALWAYS = {"500": "internal"}
_V1 = {"503": "not-ready"}
_WITH_BODY = {"413": "body-too-large", "422": "invalid-request (and the route's own types)"}


def _problem_openapi(app: FastAPI) -> None:
    """Declare every error response as problem+json (FastAPI's default 422 is plain JSON)."""

    def openapi() -> dict:
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(
            title=app.title, version=app.version, description=app.description, routes=app.routes
        )
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        components.pop("HTTPValidationError", None)
        components.pop("ValidationError", None)
        components["Problem"] = Problem.model_json_schema(
            ref_template="#/components/schemas/{model}"
        )
        content = {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}}
        for path, operations in schema.get("paths", {}).items():
            for method, op in operations.items():
                responses = op.setdefault("responses", {})
                extra = dict(_ALWAYS)
                if path.startswith(API_PREFIX):
                    extra |= _V1
                if method in ("post", "put", "patch"):
                    extra |= _WITH_BODY
                for code, what in extra.items():
                    responses.setdefault(code, {"description": f"problem+json: {what}"})
                for code, response in responses.items():
                    if code.isdigit() and int(code) >= 400:
                        response["content"] = content
        app.openapi_schema = schema
        return schema

    app.openapi = openapi


def create_app(settings: ServiceSettings | None = None) -> FastAPI:
    """A service app for ``settings`` (default: from the environment).

    Parameters
    ----------
    settings : ServiceSettings, optional
    """
    settings = settings or get_settings()
    holder = _holder(settings)
    lib = holder.current.library if holder.current is not None else None
    schemas = build_schemas(
        axis_bounds(lib), max_batch=settings.max_batch, max_samples=settings.max_samples
    )
    app = FastAPI(
        title="hopper-trajlib trajectory service",
        version=tl.__version__,
        description=(
            "Boundary-exact minimum-jerk stance plans of a planar hopper, looked up in a "
            "precomputed library, and closed-form flight plans. Units are SI and given per "
            "field; errors are RFC 9457 problem+json (docs/service.md)."
        ),
        docs_url=None,
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.holder = holder
    app.state.online_limiter = anyio.CapacityLimiter(settings.online_concurrency)
    install_handlers(app)
    app.include_router(health_router)
    for router in (library_router(schemas), stance_router(schemas), flight_router(schemas)):
        app.include_router(router, prefix=API_PREFIX)
    install_docs(app)
    _problem_openapi(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    return app


def app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory server.app:app_from_env`` (settings from HOPPER_*)."""
    return create_app(ServiceSettings())
