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

import trajlib as tl
from client.protocol import API_PREFIX

from .limits import BodySizeLimit
from .problems import install_handlers
from .routes.docs import install_docs
from .routes.flight import flight_router
from .routes.health import router as health_router
from .routes.library import library_router
from .routes.stance import stance_router
from .schemas import axis_bounds, build_schemas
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
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    return app


def app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory server.app:app_from_env`` (settings from HOPPER_*)."""
    return create_app(ServiceSettings())
