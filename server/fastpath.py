"""The hot path of ``POST /v1/stance``: a valid library query, past FastAPI's machinery.

A controller asks for one stance plan at every touchdown, and waits for it. FastAPI's
routing, dependency resolution and request parsing cost about as much as the lookup
itself (docs/simulator.md, "Where the query's time goes"). This middleware answers the
common case directly, with the route's own parts:

* the body is validated by the route's own pydantic model (``StanceQuery``, built from
  the library's axes by :mod:`server.schemas`), so what is valid is defined once;
* the answer is the route's: :func:`server.service.stance` and
  :func:`server.service.stance_answer_body`, from the library held now.

Anything else goes on, untouched and with its body replayed, to the FastAPI route, which
owns every error answer and the OpenAPI document: another path or method, a body that is
not ``application/json`` or fails the schema, a library not ready, a point the library
refuses (outside the grid, a failed or infeasible cell, a bad time), and a request for an
online solve. Such a request is validated twice; a valid one, once.
"""

from __future__ import annotations

from pydantic import BaseModel, ValidationError
from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

import trajlib as tl
from client.protocol import JSON

from . import service
from .observe import CHECKSUM_KEY
from .state import LibraryHolder

__all__ = ["StanceFastPath"]


class StanceFastPath:
    """ASGI middleware answering valid ``POST path`` library queries (module docstring).

    Parameters
    ----------
    app : ASGI app
        The FastAPI app (or what wraps it), which gets every request not answered here.
    path : str
        The route's path, ``/v1/stance``.
    model : pydantic model class
        The route's request model.
    holder : LibraryHolder
        The app's library holder (read once per request, as the route's dependency does).
    """

    def __init__(self, app: ASGIApp, path: str, model: type[BaseModel], holder: LibraryHolder):
        self.app, self.path, self.model, self.holder = app, path, model, holder

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if not (scope["type"] == "http" and scope["path"] == self.path):
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        media = headers.get("content-type", "").split(";", 1)[0].strip().lower()
        if scope["method"] != "POST" or media != JSON:
            await self.app(scope, receive, send)
            return
        chunks, more = [], True
        while more:
            message = await receive()
            if message["type"] != "http.request":  # the client left: the route sees it too
                await self.app(scope, _replay(b"".join(chunks), receive, message), send)
                return
            chunks.append(message.get("body", b""))
            more = message.get("more_body", False)
        body = b"".join(chunks)
        answer = self._answer(scope, body, headers.get("accept"))
        if answer is None:
            await self.app(scope, _replay(body, receive), send)
            return
        content, media = answer
        await send(
            {
                "type": "http.response.start",
                "status": 200,
                "headers": [
                    (b"content-type", media.encode()),
                    (b"content-length", str(len(content)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": content})

    def _answer(self, scope: Scope, body: bytes, accept: str | None) -> tuple[bytes, str] | None:
        """The answer's bytes and media type, or None where the route must answer."""
        lib = self.holder.current  # read once: this request is answered from this library
        if lib is None:
            return None
        try:
            q = self.model.model_validate_json(body)
        except ValidationError:
            return None
        if q.solve_online:  # the route's online fallback runs in its bounded thread slots
            return None
        try:
            a = service.stance(lib, q)
        except tl.TrajlibError:  # refused points and bad options: the route's problems
            return None
        scope[CHECKSUM_KEY] = lib.checksum
        return service.render(service.stance_answer_body(lib, a, q.include_nodes), accept)


def _replay(body: bytes, receive: Receive, pending: Message | None = None) -> Receive:
    """A ``receive`` that gives ``body`` once, then ``pending``, then the real receive.

    With a ``pending`` message (a disconnect before the body ended) the body is replayed
    as unfinished (``more_body``), so the route sees what the middleware saw.
    """
    queue: list[Message] = [
        {"type": "http.request", "body": body, "more_body": pending is not None}
    ]
    if pending is not None:
        queue.append(pending)

    async def replayed() -> Message:
        return queue.pop(0) if queue else await receive()

    return replayed
