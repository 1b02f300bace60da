"""Exceptions raised by trajlib.

The tree::

    TrajlibError
    ├── ParameterError (ValueError)     a parameter is NaN, out of range or of the wrong shape
    │   ├── ConventionError             an unknown boundary-condition convention
    │   └── IllPosedProblemError        a problem with no finite optimum (free T, no time cost)
    ├── ExtrapolationError (ValueError) a trajectory evaluated outside [0, T]
    └── SolveTimeout (RuntimeError)     a solve ran past its wall-clock limit

Every error carries the offending field name and value in its message. Numerical
non-convergence is *not* an exception: solvers return a result with a status.
"""

from __future__ import annotations

__all__ = [
    "TrajlibError",
    "ParameterError",
    "ConventionError",
    "IllPosedProblemError",
    "ExtrapolationError",
    "SolveTimeout",
]


class TrajlibError(Exception):
    """Base class of every error raised by trajlib."""


class ParameterError(TrajlibError, ValueError):
    """A parameter is invalid.

    Parameters
    ----------
    field : str
        Name of the offending field, e.g. ``"m"`` or ``"cost.rho_t"``.
    value : object
        The rejected value.
    reason : str
        What was expected, e.g. ``"must be > 0"``.
    """

    def __init__(self, field: str, value: object, reason: str):
        self.field = field
        self.value = value
        self.reason = reason
        super().__init__(f"`{field}` {reason}, but got {value!r}.")


class ConventionError(ParameterError):
    """An unknown boundary-condition convention was requested."""


class IllPosedProblemError(ParameterError):
    """The requested optimal-control problem has no finite optimum."""


class ExtrapolationError(TrajlibError, ValueError):
    """A trajectory was evaluated outside its time span without ``extrapolate=True``."""


class SolveTimeout(TrajlibError, RuntimeError):
    """A solve exceeded its wall-clock limit (raised inside the solver's callbacks)."""
