"""The library writer: one HDF5 file per library, built in memory, checked, published atomically.

A full disk or an I/O error is a :class:`LibraryWriteError`, raised before anything is
renamed: the library at the target path stays intact and no temporary file is left.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import subprocess
import uuid
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .container import StanceLibrary
from .digest import ATTRS_KEY, _attrs_digest, _datasets, _digest, data_digests
from .publish import atomic_publish
from .read import read_library
from .schema import (
    CHUNK_TARGET_BYTES,
    ERROR_CHANNELS,
    ERROR_UNITS,
    FLAT_OUTPUTS,
    GZIP_LEVEL,
    HDF5_LIBVER,
    PSI_COMPONENTS,
    RECORD_FIELDS,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    LibraryError,
    LibraryWriteError,
    _one_line,
)

__all__ = [
    "write_library",
]

# --- provenance --------------------------------------------------------------------------


def _package_version() -> str:
    try:
        from importlib.metadata import version

        return version("hopper-trajlib")
    except Exception:  # not installed: fall back to the source tree's version
        from .._version import __version__

        return __version__


def _git_revision() -> str:
    """HEAD of the source tree, with ``-dirty`` if it has changes; ``unknown`` without git."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        # Bytes, not text: only whether it is empty matters, and with core.quotePath false
        # git prints changed paths raw, which need not decode.
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here,
            capture_output=True,
            timeout=5,
        ).stdout.strip()
        return rev + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _provenance() -> dict[str, str]:
    import scipy

    return {
        "package_version": _package_version(),
        "git_revision": _git_revision(),
        "python_version": platform.python_version(),
        "numpy_version": np.__version__,
        "scipy_version": scipy.__version__,
        "h5py_version": h5py.__version__,
        "hdf5_version": h5py.version.hdf5_version,
    }


# --- writer ---------------------------------------------------------------------------------


def _chunks(shape: tuple[int, ...], itemsize: int, grid_ndim: int) -> tuple[int, ...] | None:
    """One chunk spans the last grid axis (entries along it are read together)."""
    if not shape or 0 in shape:
        return None
    if grid_ndim == 0:
        return tuple(shape)
    chunk = [1] * (grid_ndim - 1) + list(shape[grid_ndim - 1 :])
    while math.prod(chunk) * itemsize > CHUNK_TARGET_BYTES and chunk[grid_ndim - 1] > 1:
        chunk[grid_ndim - 1] = (chunk[grid_ndim - 1] + 1) // 2
    return tuple(chunk)


def _json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, allow_nan=True, separators=(",", ":"))


def _fill(f: h5py.File, lib: StanceLibrary, data: dict[str, np.ndarray], manifest: dict) -> None:
    """Write every attribute and dataset of ``lib`` into the open, empty file ``f``."""
    grid_ndim = len(lib.shape)
    f.attrs["schema"] = SCHEMA_NAME
    f.attrs["schema_version"] = SCHEMA_VERSION
    f.attrs["complete"] = np.int8(0)
    for k, v in _provenance().items():
        f.attrs[k] = v
    f.attrs["created"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    f.attrs["params"] = _json(lib.params.to_dict())
    f.attrs["cost"] = _json(lib.cost)
    f.attrs["convention"] = lib.convention
    f.attrs["constants"] = _json(lib.constants)
    f.attrs["grid_spec"] = _json(lib.grid_spec)
    f.attrs["axis_names"] = _json(list(lib.axis_names))
    f.attrs["time_samples"] = np.int64(np.size(lib.s))
    f.attrs["time_grid"] = "uniform normalised time s = t/T, linspace(0, 1, time_samples)"
    for name, arr in data.items():
        group = name.split("/")[0]
        nd = {"entries": grid_ndim, "records": grid_ndim, "heldout": 1}.get(group, 0)
        if name == "heldout/cell_error":
            nd = grid_ndim
        ds = f.create_dataset(
            name,
            data=arr,
            chunks=_chunks(arr.shape, arr.dtype.itemsize, nd),
            fletcher32=True,
            shuffle=True,
            compression="gzip",
            compression_opts=GZIP_LEVEL,
        )
        ds.attrs["sha256"] = manifest[name]
    for i, a in enumerate(lib.axes):
        ds = f[f"axes/{a.name}"]
        ds.attrs["units"], ds.attrs["description"], ds.attrs["position"] = (
            a.units,
            a.description,
            i,
        )
    f["time/s"].attrs["units"] = "1"
    f["entries/flat"].attrs["units"] = "m*s^-k*T^k (l), rad*s^-k*T^k (gamma): derivatives w.r.t. s"
    f["entries/flat"].attrs["dims"] = _json(
        list(lib.axis_names) + [f"output[{','.join(FLAT_OUTPUTS)}]", "order[0..3]", "s"]
    )
    f["entries/psi"].attrs["units"] = "rad"
    f["entries/psi"].attrs["dims"] = _json(
        list(lib.axis_names) + ["component" + str(list(PSI_COMPONENTS)), "s"]
    )
    f["entries/duration"].attrs["units"] = "s"
    for name, (_, units, desc) in RECORD_FIELDS.items():
        f[f"records/{name}"].attrs["units"], f[f"records/{name}"].attrs["description"] = (
            units,
            desc,
        )
    if lib.heldout is not None:
        g = f["heldout"]
        g.attrs["channels"] = _json(list(ERROR_CHANNELS))
        g.attrs["units"] = _json([ERROR_UNITS[c] for c in ERROR_CHANNELS])
        g.attrs["norm"] = (
            "per channel: max over the normalised-time samples of |interpolated - direct| "
            "in physical units; T: |interpolated T - direct T|"
        )
        g.attrs["safety_factor"] = float(lib.heldout.safety_factor)
        g.attrs["seed"] = np.int64(lib.heldout.seed)
    f.attrs["manifest"] = _json({**manifest, ATTRS_KEY: _attrs_digest(f)})
    f.attrs["complete"] = np.int8(1)


def _file_image(lib: StanceLibrary, data: dict[str, np.ndarray], manifest: dict) -> bytes:
    """The complete HDF5 file of ``lib``, built in memory.

    HDF5 never touches the disk here (the core driver without a backing store), so a
    full disk cannot fail inside HDF5. There, h5py swallows write errors in its object
    cleanup and ``File.close`` can then crash the process (a segfault, measured on a full
    1 MiB tmpfs); here the disk is written by plain Python I/O, which raises.
    """
    name = f"hopper-trajlib-image-{uuid.uuid4().hex}.h5"  # never created on disk
    with h5py.File(name, "w", driver="core", backing_store=False, libver=HDF5_LIBVER) as f:
        _fill(f, lib, data, manifest)
        f.flush()
        return f.id.get_file_image()


def _write_image(tmp: Path, image: bytes) -> None:
    """Write ``image`` to a new file; OSError (ENOSPC, EIO) propagates from write or close."""
    with open(tmp, "xb") as fh:
        fh.write(image)
        fh.flush()


def _verify_written(tmp: Path, manifest: dict[str, str]) -> None:
    """Read the written file back; raise LibraryWriteError unless it holds what was written."""
    try:
        back = read_library(tmp, verify=True)
    except (LibraryError, OSError) as exc:
        raise LibraryWriteError(
            f"the written library does not read back ({_one_line(exc)})."
        ) from exc
    if data_digests(back, reproducible_only=False) != manifest:
        raise LibraryWriteError("the written library reads back with other data.")


def write_library(path: str | os.PathLike, lib: StanceLibrary) -> Path:
    """Write ``lib`` to ``path`` atomically, and check it before it replaces anything.

    The file is built in memory, written to a temporary file beside ``path``, read back
    and compared (every dataset's SHA-256), fsync'ed and renamed onto ``path``.

    Parameters
    ----------
    path : path-like
        Output file. An existing file there is replaced only once the new one is complete.
    lib : StanceLibrary

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    LibraryFormatError
        If ``lib`` is inconsistent (shapes, or data stored for failed entries).
    LibraryWriteError
        If the file cannot be written (disk full, I/O error, no such directory) or does not
        read back as written. Any file at ``path`` is then unchanged and no temporary file
        is left.
    """
    lib.check()
    path = Path(path)
    data = _datasets(lib)
    manifest = {k: _digest(v) for k, v in data.items()}
    image = _file_image(lib, data, manifest)

    def write(tmp: Path) -> None:
        _write_image(tmp, image)
        _verify_written(tmp, manifest)

    try:
        return atomic_publish(path, write)
    except LibraryWriteError as exc:
        exc.add_note(f"library file: {path}")
        raise
    except OSError as exc:
        raise LibraryWriteError(
            f"cannot write the library ({len(image)} bytes) to {str(path)!r}: "
            f"{_one_line(exc)}; any file there is unchanged."
        ) from exc
