"""Every error becomes one RFC 9457 problem document: the one mapping from errors to HTTP.

Domain errors of trajlib map to problem types here (:data:`DOMAIN_PROBLEMS`), request
validation errors are rewritten without ever echoing a non-finite or oversized value, and
anything unexpected becomes a logged ``internal`` problem: never a bare 500, never a
traceback in the body. The problem types are those of :mod:`client.protocol`.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

import trajlib as tl
from client.protocol import PROBLEM_JSON, PROBLEMS, problem_type

__all__ = [
    "ProblemError",
    "BodyTooLarge",
    "problem_response",
    "install_handlers",
    "DOMAIN_PROBLEMS",
    "overloaded_response",
]

log = logging.getLogger("hopper.service")
MAX_ECHO_CHARS = 80  # longest value repr echoed back in a problem
MAX_ERRORS = 20  # schema violations listed per problem

# Most specific first: the first match decides.
DOMAIN_PROBLEMS: tuple[tuple[type[Exception], str], ...] = (
    (tl.OutsideGridError, "outside-grid"),
    (tl.UnconvergedCellError, "unconverged-cell"),
    (tl.InfeasibleCellError, "infeasible"),
    (tl.OnlineSolveError, "solve-failed"),
    (tl.ParameterError, "invalid-parameter"),
    (tl.ExtrapolationError, "invalid-parameter"),
)
_STATUS_SLUGS = {404: "not-found", 405: "method-not-allowed", 413: "body-too-large"}


class ProblemError(Exception):
    """Raised by the service layer to answer with a problem document."""

    def __init__(self, slug: str, detail: str, headers: dict | None = None, **extra: Any):
        super().__init__(detail)
        self.slug, self.detail, self.headers, self.extra = slug, detail, headers, extra


class BodyTooLarge(StarletteHTTPException):
    """A request body past the limit, found while it streams in (413 body-too-large).

    An ``HTTPException``, so that a route's body reader re-raises it and the app's handler
    answers with :meth:`response`; where no route reads the body (the stance fast path),
    :class:`server.limits.BodySizeLimit` answers with the same document.

    Parameters
    ----------
    size : int
        Bytes seen so far (−1: unknown).
    max_bytes : int
        The limit, bytes.
    """

    def __init__(self, size: int, max_bytes: int):
        what = "of unknown size" if size < 0 else f"of at least {size} bytes"
        super().__init__(413, f"the request body {what} exceeds the limit of {max_bytes} bytes")
        self.max_bytes = max_bytes

    def response(self, instance: str | None) -> Response:
        return problem_response(
            "body-too-large", self.detail, instance, allowed=f"<= {self.max_bytes} bytes"
        )


def safe_value(value: Any) -> Any:
    """A JSON-safe echo of a value: finite numbers as they are, anything else as a short string."""
    if isinstance(value, bool) or value is None:
        return value
    if isinstance(value, int) and abs(value) < 2**53:
        return value
    if isinstance(value, float) and math.isfinite(value):
        return value
    text = repr(value) if not isinstance(value, str) else value
    return text if len(text) <= MAX_ECHO_CHARS else text[: MAX_ECHO_CHARS - 1] + "…"


def problem_response(
    slug: str, detail: str, instance: str | None = None, headers=None, **extra
) -> Response:
    """A problem+json response of type ``slug``."""
    status, title = PROBLEMS[slug]
    kind = problem_type(slug)
    body = {"type": kind, "title": title, "status": status, "detail": detail}
    if instance is not None:
        body["instance"] = instance
    for k, v in extra.items():
        if v is not None:
            body[k] = safe_value(v) if k == "value" else v
    return Response(
        orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS),
        status_code=status,
        media_type=PROBLEM_JSON,
        headers=headers,
    )


def overloaded_response(detail: str, instance: str | None, retry_after: int) -> Response:
    """A 503 overloaded problem with its Retry-After (s)."""
    return problem_response(
        "overloaded", detail, instance, headers={"Retry-After": str(int(retry_after))}
    )


def _domain(exc: Exception) -> tuple[str, dict]:
    slug = next((s for cls, s in DOMAIN_PROBLEMS if isinstance(exc, cls)), "internal")
    if slug == "internal":
        return slug, {}
    extra: dict[str, Any] = {}
    if isinstance(exc, tl.OutsideGridError):
        extra = {
            "field": f"point.{exc.axis}",
            "value": exc.value,
            "allowed": f"[{exc.bounds[0]!r}, {exc.bounds[1]!r}]",
            "index": exc.index,
        }
    elif isinstance(exc, tl.UnconvergedCellError | tl.InfeasibleCellError):
        extra = {"cell": list(exc.cell), "index": exc.index}
    elif isinstance(exc, tl.ParameterError):
        extra = {"field": exc.field, "value": exc.value, "allowed": exc.reason}
    return slug, extra


_RANGE_ERRORS = ("greater_than_equal", "less_than_equal")


def _is_grid_bound(error: dict) -> bool:
    """A library axis of a grid-bounded point out of its range: the outside-grid problem."""
    loc = [x for x in error.get("loc", ()) if x != "body"]
    if error.get("type") not in _RANGE_ERRORS or len(loc) < 2:
        return False
    return loc[-2] == "point" and loc[0] in ("point", "queries")


def _validation_problem(request: Request, exc: RequestValidationError) -> Response:
    errors = []
    for e in exc.errors()[:MAX_ERRORS]:
        loc = [str(x) for x in e.get("loc", ()) if x != "body"]
        if e.get("type") == "json_invalid":
            loc = []
        item = {"field": ".".join(loc) or "body", "message": e.get("msg", "")}
        item["type"] = e.get("type")
        if "input" in e and not isinstance(e["input"], dict | list):
            item["value"] = safe_value(e["input"])
        ctx = {k: v for k, v in (e.get("ctx") or {}).items() if k in ("ge", "gt", "le", "lt")}
        if ctx:
            item["allowed"] = ", ".join(f"{k} {safe_value(v)}" for k, v in ctx.items())
        elif e.get("type") == "literal_error" and e.get("ctx"):
            item["allowed"] = str(e["ctx"].get("expected", ""))[: MAX_ECHO_CHARS * 4]
        errors.append(item)
    first = errors[0] if errors else {"field": "body", "message": "invalid request"}
    slug = (
        "outside-grid" if _is_grid_bound(exc.errors()[0] if errors else {}) else "invalid-request"
    )
    detail = f"`{first['field']}`: {first['message']}"
    if "value" in first:
        detail += f", but got {first['value']!r}"
    if "allowed" in first:
        detail += f" (allowed: {first['allowed']})"
    return problem_response(
        slug,
        detail,
        request.url.path,
        field=first["field"],
        value=first.get("value"),
        allowed=first.get("allowed"),
        errors=errors,
    )


def install_handlers(app: FastAPI) -> None:
    """The one set of exception handlers of the app."""

    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError) -> Response:
        return problem_response(
            exc.slug, exc.detail, request.url.path, headers=exc.headers, **exc.extra
        )

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> Response:
        return _validation_problem(request, exc)

    @app.exception_handler(tl.TrajlibError)
    async def _trajlib(request: Request, exc: tl.TrajlibError) -> Response:
        slug, extra = _domain(exc)
        if slug == "internal":
            log.exception("unmapped trajlib error on %s", request.url.path, exc_info=exc)
            return problem_response("internal", "internal error; see the service log")
        return problem_response(slug, str(exc), request.url.path, **extra)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        if isinstance(exc, BodyTooLarge):
            return exc.response(request.url.path)
        fallback = "invalid-request" if 400 <= exc.status_code < 500 else "internal"
        slug = _STATUS_SLUGS.get(exc.status_code, fallback)
        return problem_response(slug, str(exc.detail), request.url.path, headers=exc.headers)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> Response:
        log.exception("unexpected error on %s", request.url.path, exc_info=exc)
        return problem_response("internal", "internal error; see the service log")
