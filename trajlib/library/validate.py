"""The library validator: what a reader checks, and what a user should know."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from .read import read_library
from .schema import (
    ERROR_CHANNELS,
    LibraryError,
    LibraryUnreadableError,
)

__all__ = [
    "ValidationReport",
    "validate_library",
]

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
