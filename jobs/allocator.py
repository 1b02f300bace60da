"""Undo Dask's aggressive ``malloc`` trimming inside a worker process.

Dask's nanny starts every worker with ``MALLOC_TRIM_THRESHOLD_=65536`` (its
``distributed.nanny.pre-spawn-environ``) so that idle workers hand memory back to the
OS. glibc then returns the top of the heap after every free of more than 64 KiB and
stops adapting its mmap threshold, so each of the solver's short-lived NumPy arrays
costs fresh page faults: a shard takes about 20 % more CPU time in such a worker than in
this process (measured in docs/library.md). :func:`relax_malloc_trim` restores
thresholds near glibc's own adaptive steady state, once per process, and only where the
variable is set (anywhere else glibc's default is already right).
"""

from __future__ import annotations

import ctypes
import os

__all__ = ["relax_malloc_trim", "TRIM_THRESHOLD", "MMAP_THRESHOLD"]

# glibc <malloc.h> parameter numbers
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD = 32 * 2**20  # bytes: glibc DEFAULT_MMAP_THRESHOLD_MAX on 64-bit
TRIM_THRESHOLD = 2 * MMAP_THRESHOLD  # bytes: glibc keeps trim = 2 x mmap threshold when adapting

_relaxed = False


def relax_malloc_trim() -> bool:
    """Raise glibc's trim and mmap thresholds if ``MALLOC_TRIM_THRESHOLD_`` is set.

    Idempotent and cheap after the first call. A worker then keeps up to
    :data:`TRIM_THRESHOLD` bytes of freed heap instead of returning it at once.

    Returns
    -------
    bool
        True if the thresholds were raised (now or by an earlier call); False where
        the variable is unset or the C library has no ``mallopt`` (not glibc).
    """
    global _relaxed
    if _relaxed:
        return True
    if "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    _relaxed = bool(
        mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
    return _relaxed
