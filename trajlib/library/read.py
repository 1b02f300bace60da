"""The library reader: a whole file into memory, verified against its manifest."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ..model.params import HopperParams
from .container import Axis, HeldOut, StanceLibrary
from .digest import ATTRS_KEY, _attrs_digest, _datasets, _digest
from .schema import (
    RECORD_FIELDS,
    RECORD_FIELDS_SINCE,
    IncompleteLibraryError,
    LibraryCorruptError,
    LibraryError,
    LibraryFormatError,
    LibraryUnreadableError,
    _one_line,
    check_schema,
)

__all__ = [
    "read_library",
]

# What h5py and NumPy raise on a damaged file. HDF5's own errors arrive as OSError,
# RuntimeError ("Object visitation failed", "Can't synchronously determine if attribute
# exists") or KeyError (a lookup through a damaged B-tree); damaged names and strings as
# UnicodeError (a ValueError); damaged dataspaces and datatypes as ValueError, TypeError,
# IndexError, OverflowError or MemoryError. Each becomes a LibraryCorruptError.
_DAMAGE = (
    OSError,
    RuntimeError,
    KeyError,
    ValueError,
    TypeError,
    IndexError,
    OverflowError,
    MemoryError,
)


def _attr(f: h5py.File, name: str, *, required: bool = True) -> Any:
    """A root attribute, str-decoded; ``None`` if absent and not ``required``."""
    try:
        present = name in f.attrs
        v = f.attrs[name] if present else None
    except _DAMAGE as exc:
        raise LibraryCorruptError(
            f"root attribute `{name}` cannot be read ({_one_line(exc)}); the file is damaged."
        ) from exc
    if not present:
        if required:
            raise LibraryFormatError(f"root attribute `{name}` is missing.")
        return None
    return v.decode() if isinstance(v, bytes) else v


def _read(f: h5py.File, name: str) -> np.ndarray:
    try:
        if name in f:
            return f[name][()]
    except _DAMAGE as exc:  # Fletcher32, a damaged chunk index or object header
        err = LibraryCorruptError(
            f"dataset `/{name}` cannot be read ({_one_line(exc)}); the file is damaged."
        )
        raise err from exc
    raise LibraryFormatError(f"dataset `/{name}` is missing.")


def read_library(path: str | os.PathLike, *, verify: bool = True) -> StanceLibrary:
    """Read a library file completely into memory.

    Parameters
    ----------
    path : path-like
    verify : bool
        Recompute the SHA-256 manifest (default). Fletcher32 is checked on every read.

    Returns
    -------
    StanceLibrary

    Raises
    ------
    FileNotFoundError
        If there is no file at ``path``.
    LibraryUnreadableError
        The file cannot be opened as HDF5 (not HDF5, truncated).
    LibraryCorruptError
        Damaged HDF5 metadata (object headers, B-trees, attribute storage) or data
        (Fletcher32), or a SHA-256 mismatch: any error HDF5 raises while reading.
    SchemaVersionError
        Another schema, or an unsupported major version.
    IncompleteLibraryError
        The writer did not finish.
    LibraryFormatError
        Anything else that does not fit the schema (missing datasets, wrong shapes).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no library at {str(path)!r}")
    try:
        f = h5py.File(path, "r")
    except _DAMAGE as exc:
        raise LibraryUnreadableError(
            f"{str(path)!r} is not a readable HDF5 file ({_one_line(exc)}); "
            "it may be truncated or damaged."
        ) from exc
    try:
        with f:
            return _read_open(f, verify)
    except LibraryError as exc:
        exc.add_note(f"library file: {path}")
        raise
    except _DAMAGE as exc:
        err = LibraryCorruptError(
            f"{str(path)!r} cannot be read as a library ({_one_line(exc)}); the file is damaged."
        )
        raise err from exc


def _checked_attrs_digest(f: h5py.File) -> str:
    try:
        return _attrs_digest(f)
    except _DAMAGE as exc:  # visiting the objects reads every object header
        raise LibraryCorruptError(
            f"the attributes cannot be read for their SHA-256 check ({_one_line(exc)}); "
            "the file is damaged."
        ) from exc


def _read_open(f: h5py.File, verify: bool) -> StanceLibrary:
    schema = _attr(f, "schema", required=False)
    minor = check_schema(schema, _attr(f, "schema_version"))
    if int(_attr(f, "complete")) != 1:
        raise IncompleteLibraryError(
            "root attribute `complete` is not set: the writer did not finish."
        )
    # Read outside the try: a missing attribute's LibraryFormatError is a ValueError too.
    text = _attr(f, "manifest")
    try:
        manifest = json.loads(text)
    except ValueError as exc:
        raise LibraryCorruptError(
            f"root attribute `manifest` is not valid JSON ({exc}); the file is damaged."
        ) from None
    if verify and manifest.pop(ATTRS_KEY, None) != _checked_attrs_digest(f):
        raise LibraryCorruptError(
            "SHA-256 of the attributes does not match the manifest; the file is damaged."
        )
    names = json.loads(_attr(f, "axis_names"))
    axes = []
    for name in names:
        ds = f[f"axes/{name}"] if f"axes/{name}" in f else None
        if ds is None:
            raise LibraryFormatError(f"dataset `/axes/{name}` is missing.")
        axes.append(
            Axis(
                name,
                _read(f, f"axes/{name}"),
                str(ds.attrs.get("units", "")),
                str(ds.attrs.get("description", "")),
            )
        )
    shape = tuple(a.values.size for a in axes)
    records, filled = {}, set()
    for name, (dtype, _, _) in RECORD_FIELDS.items():
        if f"records/{name}" not in f and minor < RECORD_FIELDS_SINCE.get(name, 0):
            records[name] = np.zeros(shape, dtype=dtype)  # older 1.x file: unknown
            filled.add(f"records/{name}")
        else:
            records[name] = _read(f, f"records/{name}")
    heldout = None
    if "heldout" in f:
        g = f["heldout"]
        heldout = HeldOut(
            points=_read(f, "heldout/points"),
            kind=_read(f, "heldout/kind"),
            cell=_read(f, "heldout/cell"),
            status=_read(f, "heldout/status"),
            solve_time=_read(f, "heldout/solve_time"),
            error=_read(f, "heldout/error"),
            cell_error=_read(f, "heldout/cell_error"),
            safety_factor=float(g.attrs["safety_factor"]),
            seed=int(g.attrs["seed"]),
        )
    attrs = {
        k: (v.decode() if isinstance(v, bytes) else (v.item() if hasattr(v, "item") else v))
        for k, v in f.attrs.items()
    }
    text = _attr(f, "params")
    try:
        params = HopperParams(**json.loads(text))
    except (TypeError, ValueError) as exc:
        raise LibraryFormatError(
            f"root attribute `params` is not a valid HopperParams: {exc}"
        ) from exc
    lib = StanceLibrary(
        axes=tuple(axes),
        s=_read(f, "time/s"),
        flat=_read(f, "entries/flat"),
        psi=_read(f, "entries/psi"),
        duration=_read(f, "entries/duration"),
        records=records,
        params=params,
        cost=json.loads(_attr(f, "cost")),
        convention=str(_attr(f, "convention")),
        constants=json.loads(_attr(f, "constants")),
        grid_spec=json.loads(_attr(f, "grid_spec")),
        heldout=heldout,
        attrs=attrs,
    )
    if verify:
        data = {k: v for k, v in _datasets(lib).items() if k not in filled}
        if set(data) != set(manifest):
            raise LibraryCorruptError(
                f"the manifest and the file disagree on {sorted(set(manifest) ^ set(data))}."
            )
        for name, arr in data.items():
            if _digest(arr) != manifest[name]:
                raise LibraryCorruptError(
                    f"SHA-256 of `/{name}` does not match the manifest; the file is damaged."
                )
    lib.check()
    return lib
