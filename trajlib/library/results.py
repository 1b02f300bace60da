"""What a lookup returns and raises: the result types and the lookup's exception tree.

Exceptions::

    TrajlibError
    └── LookupFailed (ValueError)
        ├── OutsideGridError       a query point lies outside the grid's box
        ├── UnconvergedCellError   the cell holding the point has a failed corner
        ├── OnlineSolveError       an online solve (``StanceLookup.solve``) did not converge
        └── InfeasibleCellError    (``require_feasible``) the cell has an infeasible
                                   corner, or the served samples miss a margin
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..model.errors import TrajlibError
from ..planning.trajectory import Trajectory

__all__ = [
    "LookupFailed",
    "OutsideGridError",
    "UnconvergedCellError",
    "OnlineSolveError",
    "InfeasibleCellError",
    "InterpolatedSamples",
    "LookupResult",
]


class LookupFailed(TrajlibError, ValueError):
    """A library lookup cannot be answered."""


class OutsideGridError(LookupFailed):
    """A query point lies outside the library's grid (no extrapolation).

    Attributes
    ----------
    axis : str
    value : float
    bounds : tuple of float
    index : int
        Position of the point in the query.
    """

    def __init__(self, message: str, axis: str, value: float, bounds, index: int):
        super().__init__(message)
        self.axis, self.value, self.bounds, self.index = axis, value, tuple(bounds), index


class UnconvergedCellError(LookupFailed):
    """The grid cell holding a query point has a corner whose solve did not converge."""

    def __init__(self, message: str, cell: tuple[int, ...], index: int):
        super().__init__(message)
        self.cell, self.index = cell, index


class OnlineSolveError(LookupFailed):
    """An online solve (:meth:`StanceLookup.solve`) did not converge.

    Attributes
    ----------
    status : SolveStatus
    detail : str
        The solver's message.
    """

    def __init__(self, message: str, status, detail: str):
        super().__init__(message)
        self.status, self.detail = status, detail


class InfeasibleCellError(LookupFailed):
    """``require_feasible``: the cell has an infeasible corner, or the answer misses a margin."""

    def __init__(self, message: str, cell: tuple[int, ...], index: int, margins: dict):
        super().__init__(message)
        self.cell, self.index, self.margins = cell, index, margins


@dataclass(frozen=True)
class InterpolatedSamples:
    """Multilinearly interpolated library samples for m query points (no correction).

    Attributes
    ----------
    duration : ndarray, shape (m,)
        Interpolated stance time T, s.
    flat : ndarray, shape (m, 2, 4, N)
        Interpolated d^k/ds^k of [l, γ], k = 0..3.
    psi : ndarray, shape (m, 3, N)
        Interpolated ψ − ψ0 − ψ̇0·T·s, dψ/ds − ψ̇0·T, d²ψ/ds² (rad).
    cell : ndarray, shape (m, d), int
        Lower-corner index of each point's cell.
    """

    duration: np.ndarray
    flat: np.ndarray
    psi: np.ndarray
    cell: np.ndarray


@dataclass(frozen=True)
class LookupResult:
    """One answered query.

    Attributes
    ----------
    trajectory : Trajectory
        Boundary-exact stance trajectory on a :class:`SampledBackend`.
    cell : tuple of int
        Lower-corner index of the cell.
    error_estimate : dict of str to float or None
        The library's held-out error estimate for the cell, per channel of
        :data:`trajlib.library.ERROR_CHANNELS` (units in ``ERROR_UNITS``); ``None`` where
        the library has no estimate for this cell.
    feasible : bool
        Every corner of the cell is feasible (``records/feasible``) and the trajectory's
        node samples meet every margin.
    margins : dict of str to float
        Per margin of :data:`trajlib.library.MARGIN_NAMES`, the smallest value over the
        cell's corners (units in ``records/margin_<name>``; >= 0 passes).
    sample_margins : dict of str to float
        The same margins of the trajectory itself, on its interior nodes.
    """

    trajectory: Trajectory
    cell: tuple[int, ...]
    error_estimate: dict[str, float | None]
    feasible: bool = True
    margins: dict[str, float] = field(default_factory=dict)
    sample_margins: dict[str, float] = field(default_factory=dict)
