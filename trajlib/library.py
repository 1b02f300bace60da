"""The stance-library file format: schema, writer, reader and validator, side by side.

A library is one HDF5 file holding converged stance solutions on a rectilinear grid of
problem inputs (touchdown state, liftoff target, ...). Flight is not tabulated: at a fixed
flight time it has an exact closed form (:mod:`trajlib.flight`), computed where needed.

Layout of schema ``hopper-trajlib/stance-library`` version 1.x (``G`` is the grid shape,
one length per axis; ``N`` the number of normalised-time samples, 101 by default)::

    /                       attrs: schema, schema_version, complete, created, versions,
                            params, cost, convention, constants, grid_spec, manifest, ...
    /axes/<name>            (n_i,) float64, attrs units, description, position
    /time/s                 (N,) float64, uniform normalised time s = t/T in [0, 1]
    /entries/flat           G + (2, 4, N) float64: [l, γ] × d^k/ds^k, k = 0..3 (jerk)
    /entries/psi            G + (3, N) float64: ψ−ψ0−ψ̇0·T·s, dψ/ds−ψ̇0·T, d²ψ/ds²
    /entries/duration       G float64: stance time T, s
    /records/<field>        G: status, residuals, cost, iterations, branch, margins,
                            seed and method (since 1.1; read as 0 = unknown from 1.0), ...
    /heldout/...            held-out points, observed errors, per-cell error estimate

Derivatives are with respect to s, so the k-th time derivative is ``flat[..., k, :] /
T**k`` with the entry's own (or an interpolated) T. Entries that did not converge hold NaN
in ``/entries`` and their failure in ``/records/status``: a failure is never stored as
valid data. docs/library.md documents every dataset for readers without this module.

Integrity: every dataset is chunked with Fletcher32 (a flipped byte raises on read), the
file uses HDF5 1.10 object headers (which carry metadata checksums), and the root
attribute ``manifest`` lists the SHA-256 of every dataset's little-endian bytes. Files are
published atomically: written to a temporary file beside the target, fsync'ed, renamed.

Exceptions::

    TrajlibError
    └── LibraryError
        └── LibraryFormatError (ValueError)   not a valid library of this schema
            ├── LibraryCorruptError           truncated, unreadable or checksum mismatch
            │   └── LibraryUnreadableError    cannot be opened as HDF5 at all
            ├── SchemaVersionError            another schema or an unsupported major version
            └── IncompleteLibraryError        the completeness flag is not set
"""

from __future__ import annotations

import datetime as _dt
import glob
import hashlib
import json
import logging
import math
import os
import platform
import re
import subprocess
import threading
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .bvp import SolveStatus
from .errors import TrajlibError
from .params import HopperParams
from .trajectory import CHANNEL_UNITS, SampledBackend, Trajectory

log = logging.getLogger(__name__)

__all__ = [
    "atomic_publish",
    "remove_stale_temporaries",
    "SCHEMA_NAME",
    "SCHEMA_VERSION",
    "DEFAULT_TIME_SAMPLES",
    "FLAT_OUTPUTS",
    "FLAT_ORDERS",
    "PSI_COMPONENTS",
    "MARGIN_NAMES",
    "RECORD_FIELDS",
    "BRANCH_CODES",
    "SEED_CODES",
    "METHOD_CODES",
    "ERROR_CHANNELS",
    "ERROR_UNITS",
    "HELDOUT_MIDPOINT",
    "HELDOUT_RANDOM",
    "LibraryError",
    "LibraryFormatError",
    "LibraryCorruptError",
    "LibraryUnreadableError",
    "SchemaVersionError",
    "IncompleteLibraryError",
    "Axis",
    "HeldOut",
    "StanceLibrary",
    "ValidationReport",
    "write_library",
    "read_library",
    "validate_library",
    "data_digests",
    "empty_records",
    "psi_drift",
    "entry_trajectory",
    "fsync_dir",
]

SCHEMA_NAME = "hopper-trajlib/stance-library"
SCHEMA_VERSION = "1.1.0"  # semver: readers accept any 1.x; a new major breaks them
SUPPORTED_MAJOR = 1
DEFAULT_TIME_SAMPLES = 101  # normalised-time samples per entry, s = linspace(0, 1, 101)
FLAT_OUTPUTS = ("l", "gamma")
FLAT_ORDERS = 4  # value, d/ds, d²/ds², d³/ds³ (jerk)
PSI_COMPONENTS = ("psi_rel", "dpsi_ds_rel", "ddpsi_ds2")
MARGIN_NAMES = ("normal_force", "friction", "leg_force", "hip_torque", "leg_length")
MARGIN_UNITS = {
    "normal_force": "N",
    "friction": "1",
    "leg_force": "N",
    "hip_torque": "N*m",
    "leg_length": "m",
}
MESSAGE_BYTES = 120  # fixed-length ASCII solver messages (h5dump-friendly, no vlen)
BRANCH_CODES = {"": 0, "fixed": 1, "primary": 2, "outside-window": 3}
# StanceSolution.seed / .method → /records/seed, /records/method (schema 1.1); 0 = unknown
# (the solve raised before choosing, or a 1.0 file, which has neither dataset).
SEED_CODES = {"": 0, "warm": 1, "exact": 2, "homotopy": 3}
METHOD_CODES = {"": 0, "collocation": 1, "solve_bvp": 2}
HELDOUT_MIDPOINT = 0  # /heldout/kind: a cell midpoint
HELDOUT_RANDOM = 1  # /heldout/kind: a uniformly random point
HDF5_LIBVER = ("v110", "v110")  # v2 object headers: metadata checksums; h5dump >= 1.10
GZIP_LEVEL = 4
CHUNK_TARGET_BYTES = 1 << 20  # upper bound of one chunk, bytes

# name → (dtype, units, description). Every field has the grid's shape.
RECORD_FIELDS: dict[str, tuple[str, str, str]] = {
    "status": ("i1", "1", "trajlib.SolveStatus value; 0 = converged"),
    "message": (f"S{MESSAGE_BYTES}", "", "solver message, ASCII, truncated"),
    "max_residual": ("f8", "1", "largest relative collocation residual"),
    "bc_residual": ("f8", "1", "largest absolute boundary-condition residual"),
    "cost": ("f8", "m^2/s^5", "optimal cost J (NaN unless converged)"),
    "duration": ("f8", "s", "stance time T reported by the solver (NaN if it failed early)"),
    "iterations": ("i4", "1", "Newton iterations"),
    "branch": (
        "i1",
        "1",
        "local optimum: " + ", ".join(f"{v} = {k!r}" for k, v in BRANCH_CODES.items()),
    ),
    "n_nodes": ("i4", "1", "final mesh size"),
    "solve_time": (
        "f8",
        "s",
        "wall-clock solve time (not reproducible; excluded from data digests)",
    ),
    "warm_from": (
        "i8",
        "1",
        "flat C-order index of the entry whose solution seeded the final attempt; "
        "-1 = not a warm start (see `seed`)",
    ),
    "seed": (
        "i1",
        "1",
        "initial guess of the final attempt: "
        + ", ".join(f"{v} = {k!r}" for k, v in SEED_CODES.items())
        + " (added in 1.1)",
    ),
    "method": (
        "i1",
        "1",
        "method of the final attempt: "
        + ", ".join(f"{v} = {k!r}" for k, v in METHOD_CODES.items())
        + " (added in 1.1)",
    ),
    "feasible": ("i1", "1", "1 if every feasibility margin is >= 0"),
    **{
        f"margin_{m}": ("f8", MARGIN_UNITS[m], f"feasibility margin {m} (>= 0 passes)")
        for m in MARGIN_NAMES
    },
}
NONDETERMINISTIC = ("records/solve_time", "heldout/solve_time")
# Record fields added after 1.0, with the minor version that added them: a reader fills
# them with 0 (unknown) when reading an older 1.x file.
RECORD_FIELDS_SINCE = {"seed": 1, "method": 1}

# Held-out error channels: max over normalised time of |interpolated − direct| in physical
# units, and |ΔT| for the duration.
_ERROR_TRAJECTORY_CHANNELS = (
    "l",
    "dl",
    "ddl",
    "dddl",
    "gamma",
    "dgamma",
    "ddgamma",
    "dddgamma",
    "psi",
    "dpsi",
    "F",
    "tau",
)
ERROR_UNITS = {c: CHANNEL_UNITS[c] for c in _ERROR_TRAJECTORY_CHANNELS} | {"T": "s"}
ERROR_CHANNELS = tuple(ERROR_UNITS)


# --- exceptions ------------------------------------------------------------------------


class LibraryError(TrajlibError):
    """Base class of library-file errors."""


class LibraryFormatError(LibraryError, ValueError):
    """The file (or the data handed to the writer) is not a valid library of this schema."""


class LibraryCorruptError(LibraryFormatError):
    """Truncated or unreadable HDF5, a Fletcher32 failure or a SHA-256 mismatch."""


class LibraryUnreadableError(LibraryCorruptError):
    """The file cannot be opened as HDF5 at all: not HDF5, or truncated."""


class SchemaVersionError(LibraryFormatError):
    """Another schema name, or a major version this reader does not support."""


class IncompleteLibraryError(LibraryFormatError):
    """The root attribute ``complete`` is not set: the writer did not finish."""


# --- in-memory form --------------------------------------------------------------------


@dataclass(frozen=True)
class Axis:
    """One grid axis.

    Attributes
    ----------
    name : str
        Problem input, e.g. ``"gamma"``.
    values : ndarray, shape (n,)
        Strictly increasing grid values, in ``units``.
    units : str
    description : str
    """

    name: str
    values: np.ndarray
    units: str
    description: str = ""

    def __post_init__(self) -> None:
        v = np.asarray(self.values, dtype=np.float64)
        if v.ndim != 1 or v.size < 2:
            raise LibraryFormatError(
                f"axis `{self.name}` is expected to have 2 or more values, but has shape {v.shape}."
            )
        if not np.all(np.isfinite(v)) or np.any(np.diff(v) <= 0):
            raise LibraryFormatError(
                f"axis `{self.name}` must be finite and strictly increasing, but got {v!r}."
            )
        v.setflags(write=False)
        object.__setattr__(self, "values", v)


@dataclass(frozen=True)
class HeldOut:
    """Held-out accuracy check of a library.

    Attributes
    ----------
    points : ndarray, shape (m, d)
        Held-out inputs, in axis order and units.
    kind : ndarray, shape (m,), int8
        :data:`HELDOUT_MIDPOINT` or :data:`HELDOUT_RANDOM`.
    cell : ndarray, shape (m, d), int32
        Lower-corner index of the cell holding each point.
    status : ndarray, shape (m,), int8
        SolveStatus of the direct solve.
    solve_time : ndarray, shape (m,)
        Wall-clock time of the direct solve, s.
    error : ndarray, shape (m, len(ERROR_CHANNELS))
        Observed |interpolated − direct|, max over normalised time, per channel (units in
        :data:`ERROR_UNITS`); NaN where the direct solve failed or the cell has a
        non-converged corner.
    cell_error : ndarray, shape (n_1 − 1, ..., n_d − 1, len(ERROR_CHANNELS))
        The error estimate per cell: ``safety_factor`` × the largest error observed in
        the cell. NaN where the cell has no evaluated point.
    safety_factor : float
    seed : int
        Seed of the random points.
    """

    points: np.ndarray
    kind: np.ndarray
    cell: np.ndarray
    status: np.ndarray
    solve_time: np.ndarray
    error: np.ndarray
    cell_error: np.ndarray
    safety_factor: float
    seed: int


@dataclass(frozen=True)
class StanceLibrary:
    """A stance library in memory, as written by :func:`write_library`.

    Attributes
    ----------
    axes : tuple of Axis
    s : ndarray, shape (N,)
        Normalised time samples.
    flat : ndarray, shape G + (2, 4, N)
        d^k/ds^k of [l, γ], k = 0..3, in m and rad; NaN where not converged.
    psi : ndarray, shape G + (3, N)
        ψ − ψ0 − ψ̇0·T·s (rad), dψ/ds − ψ̇0·T (rad), d²ψ/ds² (rad).
    duration : ndarray, shape G
        T, s; NaN where not converged.
    records : dict of str to ndarray
        Per-entry records, each of shape G (see :data:`RECORD_FIELDS`).
    params : HopperParams
    cost : dict
        StanceCost fields plus ``rho_t_effective`` (m²/s⁶).
    convention : str
    constants : dict
        Problem inputs held constant over the grid.
    grid_spec : dict
        The full, normalised grid specification of the job that built it.
    heldout : HeldOut or None
    attrs : dict
        Provenance root attributes as read (versions, creation time, ...); empty on write.
    """

    axes: tuple[Axis, ...]
    s: np.ndarray
    flat: np.ndarray
    psi: np.ndarray
    duration: np.ndarray
    records: dict[str, np.ndarray]
    params: HopperParams
    cost: dict
    convention: str
    constants: dict
    grid_spec: dict
    heldout: HeldOut | None = None
    attrs: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, ...]:
        """Grid shape G."""
        return tuple(a.values.size for a in self.axes)

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.axes)

    @property
    def converged(self) -> np.ndarray:
        """Boolean mask of shape G."""
        return self.records["status"] == SolveStatus.CONVERGED

    @property
    def feasible(self) -> np.ndarray:
        """Boolean mask of shape G (converged and feasible)."""
        return self.converged & (self.records["feasible"] == 1)

    def check(self) -> None:
        """Check shapes, dtypes and the NaN-iff-failed rule; raise LibraryFormatError."""
        G = self.shape
        n = np.asarray(self.s).size
        s = np.asarray(self.s)
        if s.ndim != 1 or n < 2 or not np.all(np.diff(s) > 0) or s[0] != 0.0 or s[-1] != 1.0:
            raise LibraryFormatError(
                "`s` is expected to increase from 0 to 1 with 2 or more samples, "
                f"but got shape {s.shape}."
            )
        expected = {"flat": G + (2, FLAT_ORDERS, n), "psi": G + (3, n), "duration": G}
        for name, shp in expected.items():
            got = np.shape(getattr(self, name))
            if got != shp:
                raise LibraryFormatError(
                    f"`{name}` is expected to have shape {shp}, but has {got}."
                )
        missing = set(RECORD_FIELDS) - set(self.records)
        extra = set(self.records) - set(RECORD_FIELDS)
        if missing or extra:
            raise LibraryFormatError(
                f"records: missing {sorted(missing)}, unknown {sorted(extra)}."
            )
        for name, arr in self.records.items():
            if np.shape(arr) != G:
                raise LibraryFormatError(
                    f"`records/{name}` is expected to have shape {G}, but has {np.shape(arr)}."
                )
        conv = self.converged
        for name in ("flat", "psi", "duration"):
            a = np.asarray(getattr(self, name))
            finite = np.isfinite(a).reshape(G + (-1,))
            if not np.all(finite[conv]):
                raise LibraryFormatError(f"`{name}` has non-finite values at converged entries.")
            if np.any(finite[~conv]):
                raise LibraryFormatError(
                    f"`{name}` holds data at non-converged entries; failures must be NaN."
                )
        if self.heldout is not None:
            h = self.heldout
            m, d = np.shape(h.points)[0], len(G)
            cells = tuple(k - 1 for k in G) + (len(ERROR_CHANNELS),)
            for name, shp in (
                ("points", (m, d)),
                ("kind", (m,)),
                ("cell", (m, d)),
                ("status", (m,)),
                ("solve_time", (m,)),
                ("error", (m, len(ERROR_CHANNELS))),
                ("cell_error", cells),
            ):
                if np.shape(getattr(h, name)) != shp:
                    raise LibraryFormatError(
                        f"`heldout/{name}` is expected to have shape {shp}, "
                        f"but has {np.shape(getattr(h, name))}."
                    )


def empty_records(shape: tuple[int, ...]) -> dict[str, np.ndarray]:
    """Records of shape ``shape`` initialised as 'not solved' (status ERROR, NaN floats)."""
    out = {}
    for name, (dtype, _, _) in RECORD_FIELDS.items():
        if dtype.startswith("f"):
            out[name] = np.full(shape, np.nan)
        else:
            out[name] = np.zeros(shape, dtype=dtype)
    out["status"][...] = SolveStatus.ERROR  # until a result is filled in
    out["warm_from"][...] = -1
    return out


def psi_drift(s: np.ndarray, duration: float, dpsi0: float) -> np.ndarray:
    """The touchdown drift that ``/entries/psi`` leaves out, shape (3, N).

    The stored ψ rows are the absolute ones minus this: ψ0 + ψ̇0·T·s is removed from ψ
    (up to ψ0, which is never stored), ψ̇0·T from dψ/ds, and nothing from d²ψ/ds².

    Parameters
    ----------
    s : ndarray, shape (N,)
        Normalised time.
    duration : float
        Stance time T, s.
    dpsi0 : float
        Body rate at touchdown, rad/s.
    """
    s = np.asarray(s, dtype=float)
    rate = dpsi0 * duration
    return np.stack([rate * s, np.full_like(s, rate), np.zeros_like(s)])


def entry_trajectory(
    s: np.ndarray,
    flat: np.ndarray,
    psi: np.ndarray,
    duration: float,
    params: HopperParams,
    dpsi0: float = 0.0,
    psi0: float = 0.0,
) -> Trajectory:
    """The stance trajectory of one library entry (stored or interpolated samples).

    Parameters
    ----------
    s : ndarray, shape (N,)
    flat : ndarray, shape (2, 4, N)
        d^k/ds^k of [l, γ], k = 0..3 (the jerk row is not needed by the backend).
    psi : ndarray, shape (3, N)
        Stored ψ rows, without the touchdown drift; :func:`psi_drift` is added back.
    duration : float
        T, s.
    params : HopperParams
    dpsi0 : float
        Body rate at touchdown, rad/s.
    psi0 : float
        Body angle at touchdown, rad.
    """
    absolute = np.asarray(psi) + psi_drift(s, duration, dpsi0)
    backend = SampledBackend(s, np.asarray(flat)[:, :3], absolute)
    return Trajectory(backend, duration, params, "stance", psi0)


# --- provenance --------------------------------------------------------------------------


def _package_version() -> str:
    try:
        from importlib.metadata import version

        return version("hopper-trajlib")
    except Exception:  # not installed: fall back to the source tree's version
        from . import __version__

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
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here,
            capture_output=True,
            text=True,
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


def fsync_dir(directory: str | os.PathLike) -> None:
    """Flush a directory entry (after a rename into it) to disk.

    Used by every atomic publish (the library file, the build job's shard files). A
    directory that cannot be opened (platforms or filesystems without directory file
    descriptors) is skipped; an fsync that fails raises OSError.
    """
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


_TMP_MARK = ".tmp-"  # temporaries are ".<name>.tmp-<pid>-<8 hex>" beside the target
_TMP_TAIL = re.compile(r"([0-9]{1,10})-[0-9a-f]{8}")  # what follows the mark
_IN_FLIGHT: set[str] = set()  # names of this process's temporaries being written
_IN_FLIGHT_LOCK = threading.Lock()


def _pid_alive(pid: int) -> bool:
    """Whether a process with this id exists in this PID namespace (POSIX)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):  # another user's process; or not a real pid
        return True
    return True


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Delete temporaries of ``path`` left by publishers that were killed (SIGKILL, power).

    Only names this module creates (``.<name>.tmp-<pid>-<8 hex digits>``) are considered.
    One is stale when its process no longer exists, or when it carries this process's
    own id but is not one this process is writing (a killed earlier run that had the
    same pid, as PID 1 in a container). A live publisher's temporary is never touched
    **within one PID namespace**: publishers in other containers or on other machines
    sharing the directory look dead, so do not publish one path from two of those at
    once. The sweep is housekeeping: a file it cannot remove is logged and skipped, it
    never fails a publish. On non-POSIX systems, where ``os.kill(pid, 0)`` is not an
    existence test, it does nothing.

    Parameters
    ----------
    path : path-like
        The published file whose temporaries to sweep.

    Returns
    -------
    list of Path
        The files removed.
    """
    if os.name != "posix":
        return []
    path = Path(path)
    removed = []
    prefix = f".{path.name}{_TMP_MARK}"
    me = os.getpid()
    try:
        candidates = list(path.parent.glob(f"{glob.escape(prefix)}*"))
    except OSError as exc:
        log.warning("cannot list %s for stale temporaries: %s", path.parent, exc)
        return []
    for tmp in candidates:
        match = _TMP_TAIL.fullmatch(tmp.name[len(prefix) :])
        if match is None:
            continue
        pid = int(match.group(1))
        with _IN_FLIGHT_LOCK:
            ours = tmp.name in _IN_FLIGHT
        if ours or (pid != me and _pid_alive(pid)):
            continue
        try:
            tmp.unlink(missing_ok=True)
        except OSError as exc:
            log.warning("cannot remove stale temporary %s: %s", tmp, exc)
            continue
        removed.append(tmp)
    if removed:
        log.info("removed %d stale temporary file(s) of %s", len(removed), path)
    return removed


def atomic_publish(path: str | os.PathLike, write) -> Path:
    """Publish a file crash-safely: ``write(tmp)``, fsync, rename onto ``path``, fsync the dir.

    ``path`` holds either its old content or the complete new one at every moment; a
    failed or interrupted ``write`` leaves no temporary file behind, and one left by a
    killed publisher is removed by the next publish (:func:`remove_stale_temporaries`).
    Used by the library writer and by the build job's shard store.

    Parameters
    ----------
    path : path-like
    write : callable
        ``write(tmp: Path)`` creates and fills the temporary file (it may close it).

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    remove_stale_temporaries(path)
    tmp = path.with_name(f".{path.name}{_TMP_MARK}{os.getpid()}-{uuid.uuid4().hex[:8]}")
    with _IN_FLIGHT_LOCK:
        _IN_FLIGHT.add(tmp.name)
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        with _IN_FLIGHT_LOCK:
            _IN_FLIGHT.discard(tmp.name)
    return path


def write_library(path: str | os.PathLike, lib: StanceLibrary) -> Path:
    """Write ``lib`` to ``path`` atomically (temporary file, fsync, rename).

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
    """
    lib.check()
    path = Path(path)
    grid_ndim = len(lib.shape)
    data = _datasets(lib)
    manifest = {k: _digest(v) for k, v in data.items()}

    def write(tmp: Path) -> None:
        with h5py.File(tmp, "w", libver=HDF5_LIBVER) as f:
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
            f["entries/flat"].attrs["units"] = (
                "m*s^-k*T^k (l), rad*s^-k*T^k (gamma): derivatives w.r.t. s"
            )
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
            f.flush()

    return atomic_publish(path, write)


# --- reader ---------------------------------------------------------------------------------


def _parse_version(text: str) -> tuple[int, int, int]:
    try:
        major, minor, patch = (int(x) for x in str(text).split("."))
    except ValueError:
        raise SchemaVersionError(
            f"`schema_version` is expected to be semver MAJOR.MINOR.PATCH, but got {text!r}."
        ) from None
    return major, minor, patch


def _attr(f: h5py.File, name: str) -> Any:
    if name not in f.attrs:
        raise LibraryFormatError(f"root attribute `{name}` is missing.")
    v = f.attrs[name]
    return v.decode() if isinstance(v, bytes) else v


def _read(f: h5py.File, name: str) -> np.ndarray:
    if name not in f:
        raise LibraryFormatError(f"dataset `/{name}` is missing.")
    try:
        return f[name][()]
    except OSError as exc:  # Fletcher32 or a damaged chunk index
        err = LibraryCorruptError(f"dataset `/{name}` cannot be read ({exc}); the file is damaged.")
        raise err from exc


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
        Unreadable datasets, Fletcher32 or SHA-256 mismatch.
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
    except OSError as exc:
        raise LibraryUnreadableError(
            f"{str(path)!r} is not a readable HDF5 file ({exc}); it may be truncated or damaged."
        ) from exc
    try:
        with f:
            return _read_open(f, verify)
    except LibraryError as exc:
        exc.add_note(f"library file: {path}")
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        err = LibraryCorruptError(
            f"{str(path)!r} cannot be read as a library ({type(exc).__name__}: {exc})."
        )
        raise err from exc


def _read_open(f: h5py.File, verify: bool) -> StanceLibrary:
    schema = _attr(f, "schema") if "schema" in f.attrs else None
    if schema != SCHEMA_NAME:
        raise SchemaVersionError(f"`schema` is expected to be {SCHEMA_NAME!r}, but is {schema!r}.")
    version = _attr(f, "schema_version")
    major, minor, _ = _parse_version(version)
    if major != SUPPORTED_MAJOR:
        raise SchemaVersionError(
            f"`schema_version` {version!r} is not supported: this reader reads "
            f"{SUPPORTED_MAJOR}.x (and writes {SCHEMA_VERSION})."
        )
    if int(_attr(f, "complete")) != 1:
        raise IncompleteLibraryError(
            "root attribute `complete` is not set: the writer did not finish."
        )
    try:
        manifest = json.loads(_attr(f, "manifest"))
    except ValueError as exc:
        raise LibraryCorruptError(
            f"root attribute `manifest` is not valid JSON ({exc}); the file is damaged."
        ) from None
    if verify and manifest.pop(ATTRS_KEY, None) != _attrs_digest(f):
        raise LibraryCorruptError(
            "SHA-256 of the attributes does not match the manifest; the file is damaged."
        )
    manifest.pop(ATTRS_KEY, None)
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
    try:
        params = HopperParams(**json.loads(_attr(f, "params")))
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


# --- validator ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ValidationReport:
    """Outcome of :func:`validate_library`.

    Attributes
    ----------
    path : str
    problems : tuple of str
        Empty if the library passed.
    summary : dict
        Coverage and held-out statistics (JSON-able).
    readable : bool
        False if the file is missing or cannot be opened as HDF5 at all (then
        ``problems`` holds that one error); True if it opened, whatever else failed.
    """

    path: str
    problems: tuple[str, ...]
    summary: dict
    readable: bool = True

    @property
    def ok(self) -> bool:
        return not self.problems


def validate_library(
    path: str | os.PathLike,
    *,
    min_converged: float = 0.9,
    max_residual: float | None = None,
    require_heldout: bool = True,
) -> ValidationReport:
    """Check a library file: schema, shapes, checksums, coverage and the held-out summary.

    Parameters
    ----------
    path : path-like
    min_converged : float
        Fraction of entries that must have converged, in [0, 1].
    max_residual : float, optional
        Largest acceptable collocation residual of a converged entry; default the
        solver tolerance recorded in the grid spec.
    require_heldout : bool
        Report a missing or empty held-out check as a problem.

    Returns
    -------
    ValidationReport
        Never raises for a bad file: every failure is a listed problem.
    """
    problems: list[str] = []
    summary: dict[str, Any] = {}
    try:
        lib = read_library(path, verify=True)
    except (LibraryUnreadableError, OSError) as exc:
        return ValidationReport(str(path), (f"{type(exc).__name__}: {exc}",), summary, False)
    except LibraryError as exc:
        return ValidationReport(str(path), (f"{type(exc).__name__}: {exc}",), summary)
    conv = lib.converged
    n = int(conv.size)
    res = lib.records["max_residual"][conv]
    tol = max_residual if max_residual is not None else lib.grid_spec.get("solver", {}).get("tol")
    codes, counts = np.unique(lib.records["status"][~conv], return_counts=True)
    summary.update(
        schema=f"{lib.attrs.get('schema')} {lib.attrs.get('schema_version')}",
        grid_shape=list(lib.shape),
        axes={
            a.name: [float(a.values[0]), float(a.values[-1]), int(a.values.size), a.units]
            for a in lib.axes
        },
        entries=n,
        converged=int(conv.sum()),
        feasible=int(lib.feasible.sum()),
        worst_residual=float(res.max()) if res.size else None,
        worst_bc_residual=float(lib.records["bc_residual"][conv].max()) if res.size else None,
        failures={str(int(k)): int(v) for k, v in zip(codes, counts, strict=True)},
    )
    if n == 0 or conv.sum() < min_converged * n:
        problems.append(
            f"only {int(conv.sum())} of {n} entries converged (need {min_converged:.0%})."
        )
    if tol is not None and res.size and res.max() > tol:
        problems.append(f"worst residual of a converged entry is {res.max():.3g} > {tol:.3g}.")
    h = lib.heldout
    if h is None:
        if require_heldout:
            problems.append("no held-out accuracy check in the file.")
    else:
        est = h.cell_error.reshape(-1, len(ERROR_CHANNELS))
        has = np.all(np.isfinite(est), axis=1)
        ok = np.all(np.isfinite(h.error), axis=1)
        summary["heldout"] = {
            "points": int(h.kind.size),
            "evaluated": int(ok.sum()),
            "cells_with_estimate": int(has.sum()),
            "cells": int(has.size),
            "max_error": {
                c: float(np.nanmax(h.error[:, i])) if ok.any() else None
                for i, c in enumerate(ERROR_CHANNELS)
            },
            "max_estimate": {
                c: float(np.nanmax(est[:, i])) if has.any() else None
                for i, c in enumerate(ERROR_CHANNELS)
            },
        }
        if require_heldout and not has.any():
            problems.append("the held-out check has no cell with an error estimate.")
    return ValidationReport(str(path), tuple(problems), summary)
