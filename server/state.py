"""The library a service process serves: read and validated once, then held in memory.

A :class:`LoadedLibrary` is immutable; the service holds one at a time (or none, with
the reason, when the file is missing, corrupt or of another schema version). Requests
never touch the HDF5 file.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import trajlib as tl

__all__ = ["LoadedLibrary", "LibraryHolder", "load_library"]

log = logging.getLogger("hopper.service")
_HASH_CHUNK = 1 << 20  # bytes per read while hashing the file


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


@dataclass
class LibraryHolder:
    """What a process serves now: a library, or the reason it has none."""

    current: LoadedLibrary | None = None
    reason: str = "no library configured (set HOPPER_LIBRARY or pass LIBRARY to hopper-serve)"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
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
    report = tl.validate_library(path, min_converged=min_converged)
    if not report.ok:
        if not path.exists():
            raise FileNotFoundError(f"no library at {str(path)!r}")
        raise tl.LibraryFormatError(
            f"{str(path)!r} failed validation: " + "; ".join(report.problems)
        )
    lib = tl.read_library(path)
    checksum = _sha256(path)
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
