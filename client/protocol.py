"""What the service and its clients agree on: the URL prefix, media types and problem types.

The one place these facts live; the server (:mod:`server`) implements them and the client
(:mod:`client.http`) reads them. Nothing here imports a web framework.

Every error the service returns is an RFC 9457 problem document (media type
``application/problem+json``) whose ``type`` is ``/problems/<slug>`` with a slug of
:data:`PROBLEMS`; ``status`` is the HTTP status, ``title`` the fixed summary below and
``detail`` the specific reason. Problems about a value also carry ``field``, ``value``
(a string where the value is not a finite number) and, where there is one, ``allowed``.
"""

from __future__ import annotations

__all__ = [
    "API_PREFIX",
    "JSON",
    "PROBLEM_JSON",
    "PROBLEMS",
    "problem_type",
    "slug_of",
]

API_PREFIX = "/v1"
JSON = "application/json"
PROBLEM_JSON = "application/problem+json"
_TYPE_PREFIX = "/problems/"

# slug → (HTTP status, title)
PROBLEMS: dict[str, tuple[int, str]] = {
    "invalid-request": (422, "The request does not match its schema"),
    "invalid-parameter": (422, "A parameter is outside its domain"),
    "outside-grid": (422, "The point lies outside the library's grid"),
    "unconverged-cell": (422, "The library has no converged answer in this cell"),
    "infeasible": (422, "The answer would violate a physical limit of the hopper"),
    "solve-failed": (422, "The online solve did not converge"),
    "body-too-large": (413, "The request body is larger than the service accepts"),
    "unsupported-media-type": (415, "The request body is not JSON"),
    "not-found": (404, "No such resource"),
    "method-not-allowed": (405, "Method not allowed on this resource"),
    "not-ready": (503, "The service has no valid library loaded"),
    "overloaded": (503, "The service is at its concurrency limit"),
    "unauthorized": (401, "A valid admin bearer token is required"),
    "reload-refused": (409, "The library offered for reload was refused"),
    "internal": (500, "Internal error"),
}


def problem_type(slug: str) -> str:
    """The ``type`` URI reference of a problem slug."""
    if slug not in PROBLEMS:
        raise KeyError(f"unknown problem slug {slug!r}")
    return _TYPE_PREFIX + slug


def slug_of(type_uri: str) -> str:
    """The slug of a problem ``type`` (``"about:blank"`` and unknown types give ``""``)."""
    if isinstance(type_uri, str) and type_uri.startswith(_TYPE_PREFIX):
        slug = type_uri[len(_TYPE_PREFIX) :]
        return slug if slug in PROBLEMS else ""
    return ""
