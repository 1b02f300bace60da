"""Graceful shutdown that drops no request already sent: stop accepting, answer, exit.

uvicorn's own shutdown closes every connection that has no request *being handled*,
including one whose next request is already sent and waits, unread, in the socket
buffer while the event loop is busy: under load, such requests fail with a reset. Here
SIGTERM (or SIGINT) instead:

1. closes the listening socket: a new connection is refused, so it was never sent;
2. marks the process as draining (:data:`DRAINING`): /readyz answers 503, and every
   answer carries ``Connection: close``, so each open connection closes right after its
   next answer, with every request already sent on it read and answered;
3. after at most the idle grace (:func:`drain_split`), hands over to uvicorn's shutdown,
   which closes what is left (connections idle since the drain began) and waits for the
   requests still running, up to the rest of the drain time, then runs the lifespan
   shutdown. The process exits 0 within ``drain_timeout`` of the signal.

:class:`DrainServer` is the uvicorn server of ``hopper-serve`` with one worker;
:class:`DrainProcess` gives each worker of a ``--workers N`` supervisor one.
"""

from __future__ import annotations

import asyncio
import threading
from socket import socket

import uvicorn
from uvicorn.supervisors.multiprocess import Process

__all__ = ["DRAINING", "DrainServer", "DrainProcess", "drain_split", "IDLE_GRACE"]

DRAINING = threading.Event()  # set once this process has begun to drain
IDLE_GRACE = 0.5  # s, longest wait for open connections to send their next request
_POLL = 0.02  # s


def drain_split(total: float) -> tuple[float, float]:
    """``(idle grace, uvicorn's graceful-shutdown timeout)`` of a drain time, s."""
    grace = min(IDLE_GRACE, total / 4)
    return grace, total - grace


def _grace_of(rest: float | None) -> float:
    return IDLE_GRACE if rest is None else min(IDLE_GRACE, rest / 3)  # inverse of drain_split


class DrainServer(uvicorn.Server):
    """uvicorn's server with the drain of the module docstring before its shutdown."""

    async def shutdown(self, sockets: list[socket] | None = None) -> None:
        for server in self.servers:
            server.close()
        for sock in sockets or []:
            sock.close()
        DRAINING.set()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + _grace_of(self.config.timeout_graceful_shutdown)
        while self.server_state.connections and loop.time() < deadline:
            await asyncio.sleep(_POLL)
        await super().shutdown(sockets)


class DrainProcess(Process):
    """A worker process of uvicorn's supervisor that runs a :class:`DrainServer`."""

    @property
    def server(self) -> uvicorn.Server:
        if self._server is None:
            self._server = DrainServer(config=self.config)
        return self._server
