"""The stance-library schema: its name, version, layout, record fields and errors.

This module owns the format: every constant a writer or reader of the file needs, and
the version check, live here and nowhere else. The roles are split beside it:
:mod:`.container` (in-memory form), :mod:`.write`, :mod:`.read`, :mod:`.validate`,
:mod:`.digest` (SHA-256 manifest) and :mod:`.publish` (crash-safe rename).


A library is one HDF5 file holding converged stance solutions on a rectilinear grid of
problem inputs (touchdown state, liftoff target, ...). Flight is not tabulated: at a fixed
flight time it has an exact closed form (:mod:`trajlib.planning.flight`), computed where needed.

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
        ├── LibraryFormatError (ValueError)   not a valid library of this schema
        │   ├── LibraryCorruptError           damaged: HDF5 metadata or data unreadable,
        │   │   │                             Fletcher32 or SHA-256 mismatch
        │   │   └── LibraryUnreadableError    cannot be opened as HDF5 at all
        │   ├── SchemaVersionError            another schema or an unsupported major version
        │   └── IncompleteLibraryError        the completeness flag is not set
        └── LibraryWriteError (OSError)       the file could not be written (disk full, I/O
                                              error) or did not read back as written

Every error that HDF5 (through h5py) raises while a file is read becomes a
LibraryCorruptError: a reader sees only this tree, never a bare RuntimeError or KeyError.
"""

from __future__ import annotations

import re

from ..model.errors import TrajlibError
from ..planning.constrained import CONSTRAINT_NAMES
from ..planning.trajectory import CHANNEL_UNITS

__all__ = [
    "CONSTRAINED_CODES",
    "MESSAGE_BYTES",
    "HDF5_LIBVER",
    "GZIP_LEVEL",
    "CHUNK_TARGET_BYTES",
    "SCHEMA_NAME",
    "SCHEMA_VERSION",
    "DEFAULT_TIME_SAMPLES",
    "FLAT_OUTPUTS",
    "FLAT_ORDERS",
    "PSI_COMPONENTS",
    "MARGIN_NAMES",
    "BRANCH_CODES",
    "SEED_CODES",
    "METHOD_CODES",
    "HELDOUT_MIDPOINT",
    "HELDOUT_RANDOM",
    "RECORD_FIELDS",
    "ERROR_UNITS",
    "ERROR_CHANNELS",
    "LibraryError",
    "LibraryFormatError",
    "LibraryCorruptError",
    "LibraryUnreadableError",
    "SchemaVersionError",
    "IncompleteLibraryError",
    "LibraryWriteError",
    "SUPPORTED_MAJOR",
    "MARGIN_UNITS",
    "check_schema",
    "NONDETERMINISTIC",
    "RECORD_FIELDS_SINCE",
]

SCHEMA_NAME = "hopper-trajlib/stance-library"
SCHEMA_VERSION = "1.2.0"  # semver: readers accept any 1.x; a new major breaks them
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
# /records/constrained: 0 = an unconstrained library (or a file before 1.2).
CONSTRAINED_CODES = {"": 0, "converged": 1, "infeasible": 2, "failed": 3}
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
    "constrained": (
        "i1",
        "1",
        "constrained solve (problem.constrained): "
        + ", ".join(f"{v} = {k!r}" for k, v in CONSTRAINED_CODES.items())
        + " (added in 1.2)",
    ),
    "active_mask": (
        "u1",
        "1",
        "bit i set: limit CONSTRAINT_NAMES[i] active in the constrained plan, with "
        + ", ".join(f"{i} = {n!r}" for i, n in enumerate(CONSTRAINT_NAMES))
        + " (added in 1.2)",
    ),
    "binding_mask": (
        "u1",
        "1",
        "bit i set: limit CONSTRAINT_NAMES[i] makes the constrained problem infeasible "
        "(added in 1.2)",
    ),
    **{
        f"margin_{m}": ("f8", MARGIN_UNITS[m], f"feasibility margin {m} (>= 0 passes)")
        for m in MARGIN_NAMES
    },
}
NONDETERMINISTIC = ("records/solve_time", "heldout/solve_time")
# Record fields added after 1.0, with the minor version that added them: a reader fills
# them with 0 (unknown) when reading an older 1.x file.
RECORD_FIELDS_SINCE = {
    "seed": 1,
    "method": 1,
    "constrained": 2,
    "active_mask": 2,
    "binding_mask": 2,
}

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
    """A damaged file: HDF5 metadata or data that cannot be read (object headers, B-trees,
    attribute storage, chunks), a Fletcher32 failure or a SHA-256 mismatch."""


class LibraryUnreadableError(LibraryCorruptError):
    """The file cannot be opened as HDF5 at all: not HDF5, or truncated."""


class SchemaVersionError(LibraryFormatError):
    """Another schema name, or a major version this reader does not support."""


class IncompleteLibraryError(LibraryFormatError):
    """The root attribute ``complete`` is not set: the writer did not finish."""


class LibraryWriteError(LibraryError, OSError):
    """The library could not be written: disk full, an I/O error, or a file that does not
    read back as written. The file at the target path, if any, is left as it was, and no
    temporary file is left behind."""


def _one_line(exc: BaseException) -> str:
    """``Type: message`` of an exception on one line (HDF5's messages span several)."""
    return f"{type(exc).__name__}: {' '.join(str(exc).split())}"


def check_schema(schema: object, version: object) -> int:
    """Check a file's schema name and version; return its minor version.

    Raises
    ------
    SchemaVersionError
        Another schema name, a version that is not semver, or another major version.
    """
    if schema != SCHEMA_NAME:
        raise SchemaVersionError(f"`schema` is expected to be {SCHEMA_NAME!r}, but is {schema!r}.")
    major, minor, _ = _parse_version(version)
    if major != SUPPORTED_MAJOR:
        raise SchemaVersionError(
            f"`schema_version` {version!r} is not supported: this reader reads "
            f"{SUPPORTED_MAJOR}.x (and writes {SCHEMA_VERSION})."
        )
    return minor


# ASCII digits, no sign, no leading zeros, no whitespace: int() alone took "1.-1.0", which
# made every record field optional (older minors fill missing ones with 0 = converged).
_SEMVER = re.compile(r"(0|[1-9][0-9]*)\.(0|[1-9][0-9]*)\.(0|[1-9][0-9]*)")


def _parse_version(text: str) -> tuple[int, int, int]:
    match = _SEMVER.fullmatch(str(text))
    if match is None:
        raise SchemaVersionError(
            f"`schema_version` is expected to be semver MAJOR.MINOR.PATCH, but got {text!r}."
        )
    major, minor, patch = (int(x) for x in match.groups())
    return major, minor, patch
