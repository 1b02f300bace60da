"""The app factory: settings → library (read and validated once) → routers → app.

The library is read in the factory, not at import: uvicorn's workers start by spawn and
each calls the factory itself (``hopper-serve --workers N``). The OpenAPI schema is built
from the library's axes, so the bounds a client sees are the grid's. A missing, corrupt
or wrong-version library leaves the app alive but not ready: /livez answers 200, /readyz
and every /v1 route 503 problem+json with the reason.

Around the routes, outermost first: :class:`~server.observe.Observe` (metrics, one JSON
log line, the checksum header), :class:`~server.limits.ConcurrencyLimit` (503 overloaded
past ``max_concurrency``), :class:`~server.limits.BodySizeLimit` (413) and
:class:`~server.fastpath.StanceFastPath` (valid stance queries answered past FastAPI's
routing; everything else goes on to the routes). The lifespan
runs the reload watcher (:mod:`server.reload`) and, in a worker's main thread, answers
SIGHUP by asking every worker to reload.
"""

from __future__ import annotations

import asyncio
import inspect
import logging
import signal
import threading
from contextlib import asynccontextmanager
from pathlib import Path

import anyio
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

import trajlib as tl
from client.protocol import API_PREFIX, PROBLEM_JSON

from .fastpath import StanceFastPath
from .limits import BodySizeLimit, ConcurrencyLimit
from .observe import Observe, configure_logging
from .problems import install_handlers
from .reload import Reloader, read_pointer, trigger
from .routes.admin import admin_router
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


def _holder(settings: ServiceSettings) -> tuple[LibraryHolder, str | None]:
    """The first library of this process, and the token of the pointer that named it.

    With a control directory the pointer names the library (a worker started after a
    reload serves what its siblings serve); without one, the ``library`` setting does.
    """
    holder = LibraryHolder()
    pointer = read_pointer(settings.control_dir) if settings.control_dir is not None else None
    path: Path | None = pointer.path if pointer is not None else settings.library
    if path is None:
        return holder, None
    try:
        holder.current = load_library(path, min_converged=settings.min_converged)
    except (OSError, tl.TrajlibError) as exc:
        holder.reason = f"{type(exc).__name__}: {exc}"
        log.error("not ready: %s", holder.reason)
    return holder, pointer.token if pointer is not None else None


def _lifespan(reloader: Reloader, fallback: Path | None):
    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # A spawned worker has SIGHUP's default action (terminate): make a SIGHUP sent to
        # it do what hopper-serve does with one. (hopper-serve itself has its handler.)
        hup = (
            reloader.control_dir is not None
            and threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGHUP) == signal.SIG_DFL
        )
        if hup:
            asyncio.get_running_loop().add_signal_handler(
                signal.SIGHUP, trigger, reloader.control_dir, fallback
            )
        async with anyio.create_task_group() as tg:
            tg.start_soon(reloader.watch)
            try:
                yield
            finally:
                tg.cancel_scope.cancel()
                if hup:
                    asyncio.get_running_loop().remove_signal_handler(signal.SIGHUP)

    return lifespan


_UNDOCUMENTED = {"/metrics", "/docs", "/openapi.json"}  # routes outside the OpenAPI paths
# Error responses every operation may give, beyond those a route declares.
_ALWAYS = {"500": "internal"}
_V1 = {"503": "not-ready, or overloaded (with Retry-After)"}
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


def _telemetry(on: bool) -> dict:
    """FastAPI's ``telemetry`` argument, where this FastAPI has native OpenTelemetry."""
    if "telemetry" not in inspect.signature(FastAPI.__init__).parameters:
        return {}
    return {"telemetry": {"tracing": on, "metrics": on, "logs": on}}


def create_app(settings: ServiceSettings | None = None) -> FastAPI:
    """A service app for ``settings`` (default: from the environment).

    Parameters
    ----------
    settings : ServiceSettings, optional
    """
    settings = settings or get_settings()
    configure_logging(access=settings.access_log)
    holder, token = _holder(settings)
    lib = holder.current.library if holder.current is not None else None
    axes = axis_bounds(lib)
    schemas = build_schemas(axes, max_batch=settings.max_batch, max_samples=settings.max_samples)
    reloader = Reloader(
        holder,
        axes,
        exact_axes=lib is not None,
        min_converged=settings.min_converged,
        control_dir=settings.control_dir,
        poll=settings.reload_poll,
        seen=token,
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
        lifespan=_lifespan(reloader, settings.library),
        **_telemetry(settings.otel),
    )
    app.state.settings = settings
    app.state.holder = holder
    app.state.reloader = reloader
    app.state.online_limiter = anyio.CapacityLimiter(settings.online_concurrency)
    install_handlers(app)
    app.include_router(health_router)
    for router in (library_router(schemas), stance_router(schemas), flight_router(schemas)):
        app.include_router(router, prefix=API_PREFIX)
    if settings.admin_token is not None:
        app.include_router(admin_router(settings.admin_token))
    install_docs(app)
    _problem_openapi(app)
    # Every route is a fixed path (no path parameters): a request's path is its label.
    endpoints = set(app.openapi()["paths"]) | _UNDOCUMENTED
    # add_middleware wraps: the last added is the outermost.
    if settings.fast_path:
        app.add_middleware(
            StanceFastPath,
            path=f"{API_PREFIX}/stance",
            model=schemas.StanceQuery,
            holder=holder,
        )
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(
        ConcurrencyLimit,
        max_requests=settings.max_concurrency,
        retry_after=settings.retry_after,
        endpoints=endpoints,
    )
    app.add_middleware(Observe, endpoints=endpoints)
    return app


def app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory server.app:app_from_env`` (settings from HOPPER_*)."""
    return create_app(ServiceSettings())
