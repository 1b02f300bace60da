"""Library reloads without downtime, in every worker: the pointer file they all watch.

``hopper-serve`` gives its workers a control directory (setting ``control_dir``) holding
one small JSON file, the *pointer*: ``{"path": <library>, "token": <unique>}``. It names
the library to serve. Each worker polls it (``reload_poll``, 0.25 s) and, when the
token changes, reloads the path it names (:meth:`LibraryHolder.reload`: full validation,
then an atomic swap; refused, the old library keeps serving). A worker that starts later
(the supervisor respawns a dead one) reads the pointer too, so it serves what its
siblings serve. The pointer is rewritten atomically (temporary file, fsync, rename).

Triggers, each of which only rewrites the pointer:

- **SIGHUP** to ``hopper-serve`` (or to any of its workers): the same path, a new token,
  i.e. "re-read the library file". Publish the new file by renaming it over the old.
- **POST /admin/reload** (only with ``admin_token`` set): reloads in the worker that got
  the request first, answers with the outcome (409 problem+json if refused), and, if the
  library was taken, rewrites the pointer (optionally to another path) for the others.

Why a file and not a signal to each worker: uvicorn's supervisor owns the workers (their
pids, their respawns) and answers SIGHUP itself with a rolling restart, which would swap
a good library for a not-ready worker when the new file is bad; and an admin request
reaches only one worker, which cannot signal its siblings. A file reaches every worker,
including one that starts after the reload, and costs one ``stat``-sized read per poll.

The request schema is built from the library's axes when the app is created, so a
library with other axes (names, units or grid bounds) is refused with that reason; a
process that started without a library accepts any library with the schema's axis names.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import anyio
import anyio.to_thread
import orjson

from . import metrics
from .schemas import AxisBounds, axis_bounds
from .state import LibraryHolder, LoadedLibrary, ReloadOutcome

__all__ = [
    "POINTER_NAME",
    "Pointer",
    "read_pointer",
    "write_pointer",
    "trigger",
    "Reloader",
]

log = logging.getLogger("hopper.service")
POINTER_NAME = "library.json"


@dataclass(frozen=True)
class Pointer:
    """The pointer file: the library to serve, and the token of this request to serve it."""

    path: Path
    token: str


def _token() -> str:
    return f"{time.time_ns()}-{os.getpid()}"


def read_pointer(control_dir: Path) -> Pointer | None:
    """The pointer in ``control_dir``, or None if there is none (or it is unreadable)."""
    try:
        data = orjson.loads((Path(control_dir) / POINTER_NAME).read_bytes())
        return Pointer(Path(data["path"]), str(data["token"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def write_pointer(control_dir: Path, path: str | Path) -> Pointer:
    """Point the workers at ``path`` with a fresh token (atomic rename); the new pointer."""
    control_dir = Path(control_dir)
    pointer = Pointer(Path(path).absolute(), _token())
    tmp = control_dir / f".{POINTER_NAME}.{os.getpid()}.tmp"
    with tmp.open("wb") as f:
        f.write(orjson.dumps({"path": str(pointer.path), "token": pointer.token}))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, control_dir / POINTER_NAME)
    return pointer


def trigger(control_dir: Path, fallback: Path | None = None) -> Pointer | None:
    """Ask every worker to re-read the library the pointer names (SIGHUP does this)."""
    current = read_pointer(control_dir)
    path = current.path if current is not None else fallback
    if path is None:
        log.error("reload requested, but no library is named (no pointer, no LIBRARY)")
        return None
    log.warning("reload requested: %s", path)
    return write_pointer(control_dir, path)


class Reloader:
    """The reloads of one worker: its holder, the schema's axes, the pointer it watched.

    Parameters
    ----------
    holder : LibraryHolder
    schema_axes : list of AxisBounds
        The axes the request schema was built from.
    exact_axes : bool
        Whether the schema's bounds are a library's (True) or the placeholder ones of a
        process that started without a library (names only are then compared).
    min_converged : float
    control_dir : Path, optional
    poll : float
        Seconds between looks at the pointer.
    seen : str, optional
        Token of the pointer this worker started from (read before its first load).
    """

    def __init__(
        self,
        holder: LibraryHolder,
        schema_axes: list[AxisBounds],
        *,
        exact_axes: bool,
        min_converged: float,
        control_dir: Path | None,
        poll: float,
        seen: str | None = None,
    ):
        self.holder, self.schema_axes, self.exact_axes = holder, schema_axes, exact_axes
        self.min_converged, self.control_dir, self.poll = min_converged, control_dir, poll
        self.seen = seen  # token of the pointer last acted on
        self._serial = anyio.CapacityLimiter(1)  # one reload thread at a time
        if holder.current is not None:
            metrics.LIBRARY.labels(holder.current.checksum).set(1)

    def incompatibility(self, new: LoadedLibrary) -> str | None:
        """Why ``new`` cannot be served under this app's request schema, or None."""
        theirs = axis_bounds(new.library)
        if not self.exact_axes:
            ours_names = [a.name for a in self.schema_axes]
            if [a.name for a in theirs] != ours_names:
                return (
                    f"its axes {[a.name for a in theirs]} are not those of the request "
                    f"schema {ours_names}; restart the service to serve it"
                )
            return None
        if theirs != self.schema_axes:
            ours = [(a.name, a.units, a.low, a.high) for a in self.schema_axes]
            new_axes = [(a.name, a.units, a.low, a.high) for a in theirs]
            return (
                f"its axes (name, units, low, high) {new_axes} differ from those the request "
                f"schema was built from {ours}; restart the service to serve it"
            )
        return None

    async def reload(self, path: Path, *, via: str) -> ReloadOutcome:
        """Reload ``path`` off the event loop; count, gauge and log the outcome."""
        outcome = await anyio.to_thread.run_sync(
            lambda: self.holder.reload(
                path, min_converged=self.min_converged, compatible=self.incompatibility
            ),
            limiter=self._serial,
        )
        metrics.RELOADS.labels(outcome.outcome).inc()
        fields = {
            "event": "reload",
            "via": via,
            "outcome": outcome.outcome,
            "path": str(outcome.path),
            "checksum": outcome.checksum,
            "previous": outcome.previous,
        }
        if outcome.outcome == "refused":
            fields["reason"] = outcome.reason
            log.error("reload refused: %s", outcome.reason, extra={"fields": fields})
        else:
            log.warning("reload %s: %s", outcome.outcome, path, extra={"fields": fields})
        if outcome.outcome == "swapped":
            if outcome.previous is not None:
                metrics.LIBRARY.labels(outcome.previous).set(0)
            metrics.LIBRARY.labels(outcome.checksum).set(1)
        return outcome

    def point_others(self, path: Path) -> None:
        """After a reload here, point the other workers at ``path`` (no-op alone)."""
        if self.control_dir is not None:
            self.seen = write_pointer(self.control_dir, path).token

    async def watch(self) -> None:
        """Poll the pointer and reload on every new token, until cancelled."""
        if self.control_dir is None:
            return
        while True:
            await anyio.sleep(self.poll)
            pointer = read_pointer(self.control_dir)
            if pointer is None or pointer.token == self.seen:
                continue
            self.seen = pointer.token
            try:
                await self.reload(pointer.path, via="pointer")
            except Exception:  # a reload never takes the watcher down
                log.exception("reload of %s failed unexpectedly", pointer.path)
