"""The library validator: what a reader checks, and what a user should know."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..model.errors import ParameterError
from .read import read_library
from .schema import (
    ERROR_CHANNELS,
    LibraryCorruptError,
    LibraryError,
    _one_line,
)

__all__ = [
    "ValidationReport",
    "validate_library",
]

# --- validator ---------------------------------------------------------------------------


def _check_number(name: str, value: object, lo: float, hi: float, reason: str) -> None:
    """Raise ParameterError unless ``value`` is a finite real number (not a bool) with
    ``lo <= value <= hi`` (``lo < value`` if ``lo`` is 0 and ``hi`` infinite)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ParameterError(name, value, reason)
    try:
        v = float(value)
    except OverflowError:  # an int beyond the float range
        raise ParameterError(name, value, reason) from None
    positive = lo == 0 and hi == math.inf
    if not (math.isfinite(v) and lo <= v <= hi) or (positive and v == 0):
        raise ParameterError(name, value, reason)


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
        False if the file is missing, cannot be opened as HDF5, or is damaged (any
        :class:`LibraryCorruptError`: unreadable HDF5 metadata or data, a checksum
        mismatch); then ``problems`` holds that one error. True if it read as a library
        of this schema, whatever else failed.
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
        Largest acceptable collocation residual of a converged entry, > 0 and finite;
        default the solver tolerance recorded in the grid spec.
    require_heldout : bool
        Report a missing or empty held-out check as a problem.

    Returns
    -------
    ValidationReport
        Never raises for a bad file: every failure is a listed problem, on one line.

    Raises
    ------
    ParameterError
        If ``min_converged`` is not a number in [0, 1] or ``max_residual`` is not a
        finite number > 0 (booleans, NaN and infinities included).
    """
    _check_number("min_converged", min_converged, 0.0, 1.0, "must be a fraction in [0, 1]")
    if max_residual is not None:
        _check_number("max_residual", max_residual, 0.0, math.inf, "must be finite and > 0")
    problems: list[str] = []
    summary: dict[str, Any] = {}
    try:
        lib = read_library(path, verify=True)
    except (LibraryCorruptError, OSError) as exc:
        return ValidationReport(str(path), (_one_line(exc),), summary, False)
    except LibraryError as exc:
        return ValidationReport(str(path), (_one_line(exc),), summary)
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
    # The fraction, not min_converged * n: 0.28 * 25 is 7.000000000000001, above 7 of 25.
    if n == 0 or conv.sum() / n < min_converged:
        problems.append(
            f"only {int(conv.sum())} of {n} entries converged (need {min_converged:.0%})."
        )
    if tol is not None and res.size and not res.max() <= tol:  # a NaN residual fails too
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
