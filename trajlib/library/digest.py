"""SHA-256 digests of a library: the per-dataset manifest and the attribute digest."""

from __future__ import annotations

import hashlib

import h5py
import numpy as np

from .container import StanceLibrary
from .schema import NONDETERMINISTIC, RECORD_FIELDS

__all__ = [
    "data_digests",
]

# --- hashing -------------------------------------------------------------------------------


def _digest(arr: np.ndarray) -> str:
    """SHA-256 of dtype, shape and little-endian C-order bytes."""
    a = np.ascontiguousarray(arr)
    if a.dtype.kind in "fiub":
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)
    h = hashlib.sha256()
    h.update(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


ATTRS_KEY = "@attributes"  # manifest entry: SHA-256 of every attribute but these two
_UNHASHED_ROOT_ATTRS = ("manifest", "complete")


def _attrs_digest(f: h5py.File) -> str:
    """SHA-256 of all attributes in the file (strings live in the unchecksummed global heap)."""
    h = hashlib.sha256()
    paths = ["/"]
    f.visit(lambda name: paths.append("/" + name))
    for path in sorted(paths):
        attrs = f[path].attrs
        for name in sorted(attrs):
            if path == "/" and name in _UNHASHED_ROOT_ATTRS:
                continue
            v = attrs[name]
            if isinstance(v, bytes | str):
                enc = b"s:" + (v if isinstance(v, bytes) else v.encode())
            else:
                a = np.asarray(v)
                if a.dtype.kind in "fiub":
                    a = a.astype(a.dtype.newbyteorder("<"), copy=False)
                enc = a.dtype.str.encode() + a.tobytes()
            h.update(f"{path}\0{name}\0{len(enc)}\0".encode())
            h.update(enc)
    return h.hexdigest()


def _datasets(lib: StanceLibrary) -> dict[str, np.ndarray]:
    """HDF5 path (without leading /) → array, in writing order."""
    out: dict[str, np.ndarray] = {f"axes/{a.name}": a.values for a in lib.axes}
    out["time/s"] = np.asarray(lib.s, dtype="f8")
    out["entries/flat"] = np.asarray(lib.flat, dtype="f8")
    out["entries/psi"] = np.asarray(lib.psi, dtype="f8")
    out["entries/duration"] = np.asarray(lib.duration, dtype="f8")
    for name, (dtype, _, _) in RECORD_FIELDS.items():
        out[f"records/{name}"] = np.asarray(lib.records[name], dtype=dtype)
    if lib.heldout is not None:
        h = lib.heldout
        out["heldout/points"] = np.asarray(h.points, dtype="f8")
        out["heldout/kind"] = np.asarray(h.kind, dtype="i1")
        out["heldout/cell"] = np.asarray(h.cell, dtype="i4")
        out["heldout/status"] = np.asarray(h.status, dtype="i1")
        out["heldout/solve_time"] = np.asarray(h.solve_time, dtype="f8")
        out["heldout/error"] = np.asarray(h.error, dtype="f8")
        out["heldout/cell_error"] = np.asarray(h.cell_error, dtype="f8")
    return out


def data_digests(lib: StanceLibrary, *, reproducible_only: bool = True) -> dict[str, str]:
    """SHA-256 of every dataset; with ``reproducible_only`` the wall-clock timings are left out.

    Two builds of one grid spec agree on these digests whatever the worker count, the
    scheduler or the interruptions, which is what the job's tests compare.
    """
    return {
        k: _digest(v)
        for k, v in _datasets(lib).items()
        if not (reproducible_only and k in NONDETERMINISTIC)
    }
