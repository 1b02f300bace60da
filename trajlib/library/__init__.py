"""The stance library: its HDF5 format (schema, write, read, validate, publish) and lookup.

Imports only :mod:`trajlib.planning` and :mod:`trajlib.model`. :mod:`.schema` owns the
format; the other modules each play one role on it.
"""

from .answer import (
    MAX_SAMPLES,
    MIN_SAMPLES,
    StanceAnswer,
)
from .container import (
    Axis,
    HeldOut,
    StanceLibrary,
    empty_records,
    entry_trajectory,
    psi_drift,
)
from .digest import (
    data_digests,
)
from .inputs import (
    STANCE_INPUTS,
    InputSpec,
    boundary_arrays_from_inputs,
    problem_from_inputs,
)
from .lookup import (
    GRID_EDGE_TOLERANCE,
    InfeasibleCellError,
    InterpolatedSamples,
    LookupFailed,
    LookupResult,
    OnlineSolveError,
    OutsideGridError,
    StanceLookup,
    UnconvergedCellError,
)
from .publish import (
    atomic_publish,
    fsync_dir,
    remove_stale_temporaries,
)
from .read import (
    read_library,
)
from .schema import (
    BRANCH_CODES,
    CHUNK_TARGET_BYTES,
    DEFAULT_TIME_SAMPLES,
    ERROR_CHANNELS,
    ERROR_UNITS,
    FLAT_ORDERS,
    FLAT_OUTPUTS,
    GZIP_LEVEL,
    HDF5_LIBVER,
    HELDOUT_MIDPOINT,
    HELDOUT_RANDOM,
    MARGIN_NAMES,
    MARGIN_UNITS,
    MESSAGE_BYTES,
    METHOD_CODES,
    NONDETERMINISTIC,
    PSI_COMPONENTS,
    RECORD_FIELDS,
    RECORD_FIELDS_SINCE,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    SEED_CODES,
    SUPPORTED_MAJOR,
    IncompleteLibraryError,
    LibraryCorruptError,
    LibraryError,
    LibraryFormatError,
    LibraryUnreadableError,
    SchemaVersionError,
    check_schema,
)
from .validate import (
    ValidationReport,
    validate_library,
)
from .write import (
    write_library,
)

__all__ = [
    "CHUNK_TARGET_BYTES",
    "GZIP_LEVEL",
    "HDF5_LIBVER",
    "MESSAGE_BYTES",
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
    "SUPPORTED_MAJOR",
    "MARGIN_UNITS",
    "check_schema",
    "NONDETERMINISTIC",
    "RECORD_FIELDS_SINCE",
    "Axis",
    "HeldOut",
    "StanceLibrary",
    "empty_records",
    "psi_drift",
    "entry_trajectory",
    "data_digests",
    "fsync_dir",
    "remove_stale_temporaries",
    "atomic_publish",
    "write_library",
    "read_library",
    "ValidationReport",
    "validate_library",
    "LookupFailed",
    "OutsideGridError",
    "UnconvergedCellError",
    "InfeasibleCellError",
    "InterpolatedSamples",
    "LookupResult",
    "StanceLookup",
    "GRID_EDGE_TOLERANCE",
    "StanceAnswer",
    "MAX_SAMPLES",
    "MIN_SAMPLES",
    "InputSpec",
    "STANCE_INPUTS",
    "problem_from_inputs",
    "boundary_arrays_from_inputs",
    "OnlineSolveError",
]
