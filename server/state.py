"""The library a service process serves: read and validated in full, then held in memory.

A :class:`LoadedLibrary` is immutable; the service holds one at a time (or none, with
the reason, when the file is missing, corrupt or of another schema version). Requests
never touch the HDF5 file.

Invariants:

- A library is served only after it passed :func:`trajlib.validate_library` and was read
  completely. Validation, reading and hashing all go through one open file descriptor,
  so a file renamed over the path meanwhile (the way libraries are published) cannot
  slip in unvalidated.
- A reload (:meth:`LibraryHolder.reload`) builds the new :class:`LoadedLibrary` beside
  the old one and then swaps it in with one attribute store; a request that took
  ``holder.current`` once keeps the library it took until it finishes. Memory therefore
  holds two libraries during a swap. One reload runs at a time per process.
- A library that fails is refused with its reason, and the old one keeps serving.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Literal

import numpy as np

import trajlib as tl

__all__ = ["LoadedLibrary", "LibraryHolder", "ReloadOutcome", "load_library"]

log = logging.getLogger("hopper.service")
_HASH_CHUNK = 1 << 20  # bytes per read while hashing the file
_PROC_FD = Path("/proc/self/fd")  # Linux: a path to an open descriptor's own inode


@dataclass(frozen=True)
class LoadedLibrary:
    """A validated library, its lookups and its metadata."""

    path: Path
    checksum: str  # SHA-256 of the file's bytes
    library: tl.StanceLibrary
    lookup: tl.StanceLookup
    metadata: dict = field(repr=False)

    @property
    def axes(self) -> tuple[tl.Axis, ...]:
        return self.library.axes

    @property
    def constrained(self) -> bool:
        """Whether the library was built with the path limits (``problem.constrained``)."""
        return self.metadata["constrained"]


@dataclass(frozen=True)
class ReloadOutcome:
    """What a reload did: ``swapped``, ``unchanged`` (same checksum) or ``refused``."""

    outcome: Literal["swapped", "unchanged", "refused"]
    path: Path
    checksum: str | None  # of the library served after the reload (None: none served)
    previous: str | None  # of the library served before it
    reason: str = ""  # why a library was refused


@dataclass
class LibraryHolder:
    """What a process serves now: a library, or the reason it has none."""

    current: LoadedLibrary | None = None
    reason: str = "no library configured (set HOPPER_LIBRARY or pass LIBRARY to hopper-serve)"
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def reload(
        self,
        path: str | Path,
        *,
        min_converged: float = 0.9,
        compatible: Callable[[LoadedLibrary], str | None] = lambda _: None,
    ) -> ReloadOutcome:
        """Validate and read ``path`` in full, then swap it in; blocking (run it in a thread).

        Parameters
        ----------
        path : path-like
        min_converged : float
            As in :func:`load_library`.
        compatible : callable
            Given the loaded candidate, the reason it cannot be served by this process
            (e.g. other axes than the request schema's), or None.

        Returns
        -------
        ReloadOutcome
            Never raises for a bad library: a refusal carries its reason, and the
            library served before keeps serving.
        """
        path = Path(path)
        with self._lock:
            previous = self.current.checksum if self.current is not None else None
            try:
                new = load_library(path, min_converged=min_converged)
            except (OSError, tl.TrajlibError) as exc:
                reason = f"{type(exc).__name__}: {exc}"
                return ReloadOutcome("refused", path, previous, previous, reason)
            if new.checksum == previous:
                return ReloadOutcome("unchanged", path, previous, previous)
            reason = compatible(new)
            if reason is not None:
                return ReloadOutcome("refused", path, previous, previous, reason)
            self.current = new  # one store: a request sees the old library or the new one
            return ReloadOutcome("swapped", path, new.checksum, previous)


def _sha256(f: BinaryIO) -> str:
    h = hashlib.sha256()
    f.seek(0)
    while chunk := f.read(_HASH_CHUNK):
        h.update(chunk)
    return h.hexdigest()


def _metadata(path: Path, checksum: str, lib: tl.StanceLibrary) -> dict:
    attrs = lib.attrs
    provenance_keys = (
        "created",
        "package_version",
        "git_revision",
        "python_version",
        "numpy_version",
        "scipy_version",
        "h5py_version",
        "hdf5_version",
    )
    return {
        "checksum": checksum,
        "schema": attrs.get("schema", tl.SCHEMA_NAME),
        "schema_version": attrs.get("schema_version"),
        "file": path.name,
        "params": {
            k: {"value": v, "units": tl.PARAM_UNITS[k]} for k, v in lib.params.to_dict().items()
        },
        "cost": lib.cost,
        "convention": lib.convention,
        "constrained": bool(lib.grid_spec.get("problem", {}).get("constrained", False)),
        "attitude": bool(lib.grid_spec.get("problem", {}).get("attitude", False)),
        "constants": {
            k: {"value": v, "units": tl.STANCE_INPUTS[k].units if k in tl.STANCE_INPUTS else ""}
            for k, v in lib.constants.items()
        },
        "axes": [
            {
                "name": a.name,
                "units": a.units,
                "description": a.description,
                "min": float(a.values[0]),
                "max": float(a.values[-1]),
                "count": int(a.values.size),
                "values": a.values.tolist(),
            }
            for a in lib.axes
        ],
        "entries": int(lib.converged.size),
        "converged": int(lib.converged.sum()),
        "feasible": int(lib.feasible.sum()),
        "time_samples": int(lib.s.size),
        "channels": dict(tl.CHANNEL_UNITS),
        "error_channels": dict(tl.ERROR_UNITS),
        "has_error_estimate": lib.heldout is not None,
        "provenance": {k: attrs[k] for k in provenance_keys if k in attrs},
        "grid_spec": lib.grid_spec,
    }


def load_library(path: str | Path, *, min_converged: float = 0.9) -> LoadedLibrary:
    """Read, validate and index a library file.

    Raises
    ------
    FileNotFoundError
    trajlib.LibraryError
        Unreadable, corrupt, wrong schema or version, or failed validation (the message
        lists the problems).
    """
    path = Path(path)
    try:
        pinned = path.open("rb")
    except FileNotFoundError:
        raise FileNotFoundError(f"no library at {str(path)!r}") from None
    with pinned:
        # Every read below goes to the inode opened here, whatever is renamed over `path`.
        src = _PROC_FD / str(pinned.fileno()) if _PROC_FD.is_dir() else path
        report = tl.validate_library(src, min_converged=min_converged)
        if not report.ok:
            problems = "; ".join(report.problems).replace(str(src), str(path))
            raise tl.LibraryFormatError(f"{str(path)!r} failed validation: {problems}")
        lib = tl.read_library(src)
        checksum = _sha256(pinned)
    loaded = LoadedLibrary(
        path=path,
        checksum=checksum,
        library=lib,
        lookup=tl.StanceLookup(lib),
        metadata=_metadata(path, checksum, lib),
    )
    log.info(
        "loaded library %s (%d entries, %d converged, sha256 %s)",
        path,
        int(np.size(lib.converged)),
        int(lib.converged.sum()),
        checksum[:12],
    )
    return loaded
