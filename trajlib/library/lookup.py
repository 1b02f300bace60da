"""Multilinear lookup in a stance library, returning :class:`~trajlib.Trajectory`.

The stored samples are s-derivatives on a normalised-time grid, so the lookup interpolates
the samples (at fixed s) and the duration T separately, then rebuilds a trajectory whose
k-th time derivative is the interpolated d^k/ds^k divided by the interpolated T^k. A point
is only answered from a cell whose 2^d corners all converged; anything else raises.
Every answer says whether all the cell's corners are also feasible (``records/feasible``)
and gives the corners' smallest feasibility margins; with ``require_feasible=True`` a cell
with an infeasible corner raises too.

Pure NumPy and vectorised over query points, so the service and the library job's
held-out check share it. ψ is stored relative to the drift ψ0 + ψ̇0·t; the lookup adds the
drift back for the ψ̇0 of the query.

Exceptions::

    TrajlibError
    └── LookupFailed (ValueError)
        ├── OutsideGridError       a query point lies outside the grid's box
        ├── UnconvergedCellError   the cell holding the point has a failed corner
        └── InfeasibleCellError    (``require_feasible=True``) the cell has an infeasible corner
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..model.errors import ParameterError, TrajlibError
from ..planning.trajectory import Trajectory
from .container import StanceLibrary, entry_trajectory
from .schema import ERROR_CHANNELS, MARGIN_NAMES

__all__ = [
    "LookupFailed",
    "OutsideGridError",
    "UnconvergedCellError",
    "InfeasibleCellError",
    "InterpolatedSamples",
    "LookupResult",
    "StanceLookup",
    "GRID_EDGE_TOLERANCE",
]

GRID_EDGE_TOLERANCE = 1e-12  # relative slack on the grid box, for round-off at the edges


class LookupFailed(TrajlibError, ValueError):
    """A library lookup cannot be answered."""


class OutsideGridError(LookupFailed):
    """A query point lies outside the library's grid (no extrapolation)."""


class UnconvergedCellError(LookupFailed):
    """The grid cell holding a query point has a corner whose solve did not converge."""


class InfeasibleCellError(LookupFailed):
    """The grid cell holding a query point has an infeasible corner (``require_feasible``)."""


@dataclass(frozen=True)
class InterpolatedSamples:
    """Interpolated library samples for m query points.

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
        Stance trajectory on a :class:`SampledBackend`.
    cell : tuple of int
        Lower-corner index of the cell.
    error_estimate : dict of str to float or None
        The library's held-out error estimate for the cell, per channel of
        :data:`trajlib.library.ERROR_CHANNELS` (units in ``ERROR_UNITS``); ``None`` where
        the library has no estimate for this cell.
    feasible : bool
        True iff every corner of the cell is feasible (``records/feasible``). The
        interpolated trajectory itself is not re-checked.
    margins : dict of str to float
        Per margin of :data:`trajlib.library.MARGIN_NAMES`, the smallest value over the
        cell's corners (units in ``records/margin_<name>``; >= 0 passes).
    """

    trajectory: Trajectory
    cell: tuple[int, ...]
    error_estimate: dict[str, float | None]
    feasible: bool = True
    margins: dict[str, float] = field(default_factory=dict)


class StanceLookup:
    """Multilinear interpolation over a :class:`StanceLibrary`.

    Parameters
    ----------
    library : StanceLibrary
    require_feasible : bool
        Refuse (:class:`InfeasibleCellError`) points whose cell has an infeasible corner,
        instead of answering with ``feasible=False``.

    Examples
    --------
    >>> look = StanceLookup(read_library("stance.h5"))            # doctest: +SKIP
    >>> r = look.query({"gamma": 0.09, "dx": 0.4, "dl": -2.45})   # doctest: +SKIP
    >>> r.trajectory.evaluate([0.0, 0.1], ("F",))                  # doctest: +SKIP
    """

    def __init__(self, library: StanceLibrary, *, require_feasible: bool = False):
        self.library = library
        self.require_feasible = bool(require_feasible)
        self.names = library.axis_names
        self._axes = [a.values for a in library.axes]
        self._lo = np.array([a[0] for a in self._axes])
        self._hi = np.array([a[-1] for a in self._axes])
        d = len(self._axes)
        # Corner offsets of a d-cube, (2^d, d), in C order of the corners.
        self._offsets = np.array(np.unravel_index(np.arange(2**d), (2,) * d)).T
        # A cell is usable iff all its corners converged, feasible iff all are feasible.
        cshape = tuple(n - 1 for n in library.shape)
        corner_views = [
            tuple(slice(o, o + n - 1) for o, n in zip(off, library.shape, strict=True))
            for off in self._offsets
        ]
        self.cell_ok = np.ones(cshape, dtype=bool)
        self.cell_feasible = np.ones(cshape, dtype=bool)
        margins = {m: np.full(cshape, np.inf) for m in MARGIN_NAMES}
        for view in corner_views:
            self.cell_ok &= library.converged[view]
            self.cell_feasible &= library.feasible[view]
            for m in MARGIN_NAMES:
                # fmin: NaN margins only at failed corners, whose cells are never answered.
                margins[m] = np.fmin(margins[m], library.records[f"margin_{m}"][view])
        self.cell_margins = margins
        self._flat = np.nan_to_num(library.flat)  # NaNs only at failed entries, never weighted
        self._psi = np.nan_to_num(library.psi)
        self._T = np.nan_to_num(library.duration)

    # --- points ---------------------------------------------------------------------------

    def as_points(self, points) -> np.ndarray:
        """Query points as an (m, d) array in axis order.

        Parameters
        ----------
        points : mapping, array_like of shape (d,) or (m, d), or sequence of mappings
            A mapping must name exactly the library's axes (values may be arrays of
            one shape).
        """
        if isinstance(points, Mapping):
            unknown = sorted(set(points) - set(self.names))
            missing = [n for n in self.names if n not in points]
            if unknown or missing:
                raise ParameterError(
                    "point", dict(points), f"must name exactly the axes {self.names}"
                )
            cols = np.broadcast_arrays(*(np.asarray(points[n], dtype=float) for n in self.names))
            arr = np.stack([c.ravel() for c in cols], axis=-1)
        elif isinstance(points, Sequence) and points and isinstance(points[0], Mapping):
            arr = np.concatenate([self.as_points(p) for p in points])
        else:
            arr = np.atleast_2d(np.asarray(points, dtype=float))
        if arr.ndim != 2 or arr.shape[1] != len(self.names):
            raise ParameterError(
                "points", arr.shape, f"is expected to have shape (m, {len(self.names)})"
            )
        if not np.all(np.isfinite(arr)):
            raise ParameterError("points", arr, "must be finite")
        return arr

    def locate(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Cell index (m, d) and fractional position in the cell (m, d), each in [0, 1].

        Raises
        ------
        OutsideGridError
        """
        x = self.as_points(points)
        slack = GRID_EDGE_TOLERANCE * np.maximum(np.abs(self._lo), np.abs(self._hi))
        out = (x < self._lo - slack) | (x > self._hi + slack)
        if np.any(out):
            i, j = np.argwhere(out)[0]
            raise OutsideGridError(
                f"`{self.names[j]}` = {x[i, j]!r} lies outside the library's grid "
                f"[{self._lo[j]!r}, {self._hi[j]!r}]."
            )
        cell = np.empty(x.shape, dtype=np.intp)
        frac = np.empty(x.shape)
        for j, ax in enumerate(self._axes):
            c = np.clip(np.searchsorted(ax, x[:, j], side="right") - 1, 0, ax.size - 2)
            cell[:, j] = c
            frac[:, j] = np.clip((x[:, j] - ax[c]) / (ax[c + 1] - ax[c]), 0.0, 1.0)
        return cell, frac

    # --- interpolation --------------------------------------------------------------------

    def interpolate(self, points) -> InterpolatedSamples:
        """Interpolated samples at m points, vectorised.

        Raises
        ------
        OutsideGridError, UnconvergedCellError
        InfeasibleCellError
            With ``require_feasible=True``.
        """
        cell, frac = self.locate(points)
        bad = ~self.cell_ok[tuple(cell.T)]
        if np.any(bad):
            i = int(np.flatnonzero(bad)[0])
            raise UnconvergedCellError(
                f"the grid cell {tuple(int(c) for c in cell[i])} holding the point "
                f"{dict(zip(self.names, self.as_points(points)[i].tolist(), strict=True))} has a "
                "corner whose solve did not converge; the library cannot answer there."
            )
        if self.require_feasible:
            infeasible = ~self.cell_feasible[tuple(cell.T)]
            if np.any(infeasible):
                i = int(np.flatnonzero(infeasible)[0])
                c = tuple(int(k) for k in cell[i])
                low = {m: float(self.cell_margins[m][c]) for m in MARGIN_NAMES}
                failing = {m: v for m, v in low.items() if not v >= 0}
                raise InfeasibleCellError(
                    f"the grid cell {c} holding the point "
                    f"{dict(zip(self.names, self.as_points(points)[i].tolist(), strict=True))} "
                    f"has an infeasible corner (smallest margins {failing}); "
                    "require_feasible is set."
                )
        corners = cell[:, None, :] + self._offsets[None, :, :]  # (m, 2^d, d)
        w = np.prod(
            np.where(self._offsets[None] == 1, frac[:, None, :], 1.0 - frac[:, None, :]), axis=2
        )
        idx = tuple(np.moveaxis(corners, 2, 0))  # d arrays of shape (m, 2^d)
        T = np.einsum("mc,mc->m", w, self._T[idx])
        flat = np.einsum("mc,mc...->m...", w, self._flat[idx])
        psi = np.einsum("mc,mc...->m...", w, self._psi[idx])
        return InterpolatedSamples(T, flat, psi, cell)

    def _dpsi0(self, point_row: np.ndarray, dpsi0: float | None) -> float:
        if "dpsi0" in self.names:
            value = float(point_row[self.names.index("dpsi0")])
            if dpsi0 is not None and dpsi0 != value:
                raise ParameterError(
                    "dpsi0", dpsi0, "is an axis of this library; give it in the point"
                )
            return value
        stored = float(self.library.constants.get("dpsi0", 0.0))
        if dpsi0 is None:
            return stored
        if self.library.grid_spec.get("problem", {}).get("attitude", False) and dpsi0 != stored:
            # With attitude targets the solution depends on ψ̇0; only the stored one is valid.
            raise ParameterError("dpsi0", dpsi0, f"must equal the library's constant {stored}")
        return float(dpsi0)

    def trajectories(
        self, points, *, dpsi0: float | None = None, psi0: float = 0.0
    ) -> list[Trajectory]:
        """Stance trajectories at m points.

        Parameters
        ----------
        points : see :meth:`as_points`
        dpsi0 : float, optional
            Body rate at touchdown, rad/s; default the library's (axis value or constant).
            Without attitude targets ψ̇0 does not change the stored part, so any value is
            valid.
        psi0 : float
            Body angle at touchdown, rad.
        """
        x = self.as_points(points)
        return self._trajectories(x, self.interpolate(x), dpsi0, psi0)

    def _trajectories(self, x, smp: InterpolatedSamples, dpsi0, psi0) -> list[Trajectory]:
        lib = self.library
        return [
            entry_trajectory(
                lib.s,
                smp.flat[i],
                smp.psi[i],
                float(smp.duration[i]),
                lib.params,
                self._dpsi0(x[i], dpsi0),
                psi0,
            )
            for i in range(x.shape[0])
        ]

    def feasibility(self, points) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Whether each point's cell has only feasible corners, and the corners' smallest margins.

        Returns
        -------
        feasible : ndarray, shape (m,), bool
        margins : dict of str to ndarray, shape (m,)
            Per margin name, the minimum over the cell's corners.
        """
        return self._cell_feasibility(self.locate(points)[0])

    def _cell_feasibility(self, cell: np.ndarray):
        idx = tuple(cell.T)
        return self.cell_feasible[idx], {m: self.cell_margins[m][idx] for m in MARGIN_NAMES}

    def error_estimate(self, points) -> list[dict[str, float | None]]:
        """The library's held-out error estimate of each point's cell (see LookupResult)."""
        return self._cell_errors(self.locate(points)[0])

    def _cell_errors(self, cell: np.ndarray) -> list[dict[str, float | None]]:
        h = self.library.heldout
        out = []
        for c in cell:
            if h is None:
                out.append(dict.fromkeys(ERROR_CHANNELS))
                continue
            est = h.cell_error[tuple(c)]
            out.append(
                {
                    ch: (float(v) if np.isfinite(v) else None)
                    for ch, v in zip(ERROR_CHANNELS, est, strict=True)
                }
            )
        return out

    def query(self, point, *, dpsi0: float | None = None, psi0: float = 0.0) -> LookupResult:
        """Trajectory and error estimate at one point.

        Parameters
        ----------
        point : mapping or array_like, shape (d,)
        dpsi0, psi0 : see :meth:`trajectories`

        Raises
        ------
        OutsideGridError, UnconvergedCellError, ParameterError
        InfeasibleCellError
            With ``require_feasible=True``, if the cell has an infeasible corner.
        """
        x = self.as_points(point)
        if x.shape[0] != 1:
            raise ParameterError("point", x.shape, "is expected to be one point")
        smp = self.interpolate(x)  # locates the cell once, for everything below
        traj = self._trajectories(x, smp, dpsi0, psi0)[0]
        feasible, margins = self._cell_feasibility(smp.cell)
        return LookupResult(
            traj,
            tuple(int(c) for c in smp.cell[0]),
            self._cell_errors(smp.cell)[0],
            feasible=bool(feasible[0]),
            margins={m: float(v[0]) for m, v in margins.items()},
        )
