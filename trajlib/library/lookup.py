"""Boundary-exact lookup in a stance library: arrays in, arrays out, vectorised over points.

A query is answered in four steps, all NumPy over the m query points at once:

1. **Locate** each point's grid cell; a point outside the grid, or in a cell with a corner
   that did not converge, is refused (no extrapolation, no NaN passed along).
2. **Interpolate** multilinearly, at fixed normalised time s = t/T, the stored
   s-derivatives of the flat outputs [l, γ] and the duration T (:meth:`interpolate`).
3. **Correct the boundaries.** The corners meet their own boundary conditions, not the
   query's (their derivatives are scaled by their own T), so the interpolant misses the
   queried touchdown state and liftoff target. To each flat output is added the quintic
   in s (:func:`~trajlib.library.sampling.correction_basis`) that removes the difference
   between the query's boundary vector (in s-units, with the interpolated T) and the
   interpolation of the corners' boundary vectors. The answer then meets the query's
   boundary conditions to the corners' own residual (the stored entries meet theirs to
   round-off), so with the consistent convention F = τ = 0 at both ends; at a grid node the
   correction is exactly zero and the stored entry comes back bitwise. A liftoff-angle
   shift δ (γ_lo = −γ_td + δ) is applied the same way, through the liftoff target.
4. **Derive** every other channel from the corrected flat outputs through the flatness
   maps (:func:`trajlib.planning.trajectory.derived_channels`); ψ is integrated twice
   from ψ'' = −(m/I_b)·u2·T² (:func:`~trajlib.library.sampling.integrate_attitude_nodes`).
   Feasibility is re-checked on the samples served (interior samples only).

The held-out error estimate of a library built with this lookup measures the corrected
answer (the build job compares :meth:`StanceLookup.trajectories` with direct solves).

Exceptions: :class:`~trajlib.ParameterError` for a malformed point, time, channel or
option, and the :class:`LookupFailed` tree of :mod:`.results` for what the library
cannot answer.

(About 560 lines: one class, whose precomputation and per-query steps share its arrays;
the answer assembly, online solves and result types already live in :mod:`.answer`,
:mod:`.online` and :mod:`.results`.)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from ..model.errors import ParameterError
from ..model.params import real, real_array
from ..planning.trajectory import (
    CHANNEL_UNITS,
    CHANNELS,
    Trajectory,
    derived_channels,
)
from .answer import StanceAnswer, sample_times, serve_nodes
from .container import StanceLibrary
from .inputs import boundary_arrays_from_inputs
from .online import solve_point
from .results import (
    InfeasibleCellError,
    InterpolatedSamples,
    LookupFailed,
    LookupResult,
    OnlineSolveError,
    OutsideGridError,
    UnconvergedCellError,
)
from .sampling import correction_basis
from .schema import ERROR_CHANNELS, MARGIN_NAMES

__all__ = [
    "LookupFailed",
    "OutsideGridError",
    "UnconvergedCellError",
    "InfeasibleCellError",
    "OnlineSolveError",
    "InterpolatedSamples",
    "LookupResult",
    "StanceAnswer",
    "StanceLookup",
    "GRID_EDGE_TOLERANCE",
]

GRID_EDGE_TOLERANCE = 1e-12  # relative slack on the grid box, for round-off at the edges
GROUP_MIN_POINTS = 32  # from this many points on, interpolate cell by cell (see _interpolate_rows)
NODE_SNAP = 1e-9  # fraction of a cell within which a point is taken to be on the node
_FLAT = 2 * 4  # [l, γ] × d^k/ds^k, k = 0..3
_ORDERS = np.arange(3)[:, None, None]  # derivative orders of the boundary vectors


class StanceLookup:
    """Boundary-exact interpolation over a :class:`StanceLibrary`.

    Parameters
    ----------
    library : StanceLibrary
    require_feasible : bool
        Refuse (:class:`InfeasibleCellError`) points whose cell has an infeasible corner
        or whose answer misses a margin, instead of answering with ``feasible=False``.

    Examples
    --------
    >>> look = StanceLookup(read_library("stance.h5"))            # doctest: +SKIP
    >>> r = look.query({"gamma": 0.09, "dx": 0.4, "dl": -2.45})   # doctest: +SKIP
    >>> r.trajectory.evaluate([0.0, 0.1], ("F",))                  # doctest: +SKIP
    >>> a = look.answer(points, samples=101)                      # m points at once
    """

    def __init__(self, library: StanceLibrary, *, require_feasible: bool = False):
        self.library = library
        self.require_feasible = bool(require_feasible)
        self.names = library.axis_names
        self.params = library.params
        self._axes = [a.values for a in library.axes]
        self._lo = np.array([a[0] for a in self._axes])
        self._hi = np.array([a[-1] for a in self._axes])
        self._slack = GRID_EDGE_TOLERANCE * np.maximum(np.abs(self._lo), np.abs(self._hi))
        # Uniform axes (the usual start/stop/count spec) locate a cell by one division.
        self._step = np.array([(a[-1] - a[0]) / (a.size - 1) for a in self._axes])
        self._last_cell = np.array([a.size - 2 for a in self._axes])
        self._uniform = all(
            np.allclose(
                a,
                a[0] + self._step[j] * np.arange(a.size),
                rtol=0,
                atol=1e-14 * max(1.0, abs(a).max()),
            )
            for j, a in enumerate(self._axes)
        )
        shape = library.shape
        d = len(self._axes)
        # Corner offsets of a d-cube, (2^d, d), in C order of the corners.
        self._offsets = np.array(np.unravel_index(np.arange(2**d), (2,) * d)).T
        self._strides = np.array([math.prod(shape[j + 1 :]) for j in range(d)], dtype=np.intp)
        self._corner_rows = self._offsets @ self._strides
        self._upper = self._offsets[None] == 1  # (1, 2^d, d): the corner's upper ends
        # A cell is usable iff all its corners converged, feasible iff all are feasible.
        cshape = tuple(n - 1 for n in shape)
        views = [
            tuple(slice(o, o + n - 1) for o, n in zip(off, shape, strict=True))
            for off in self._offsets
        ]
        self.cell_ok = np.ones(cshape, dtype=bool)
        self.cell_feasible = np.ones(cshape, dtype=bool)
        margins = {m: np.full(cshape, np.inf) for m in MARGIN_NAMES}
        for view in views:
            self.cell_ok &= library.converged[view]
            self.cell_feasible &= library.feasible[view]
            for m in MARGIN_NAMES:
                # fmin: NaN margins only at failed corners, whose cells are never answered.
                margins[m] = np.fmin(margins[m], library.records[f"margin_{m}"][view])
        self.cell_margins = margins
        self._convention = library.convention
        self._attitude = bool(library.grid_spec.get("problem", {}).get("attitude", False))
        self._constants = {k: float(v) for k, v in library.constants.items()}
        self.s = np.asarray(library.s, dtype=float)
        self._basis = correction_basis(self.s).reshape(6, 4 * self.s.size)
        # One row per entry: [T | flat (2*4*N) | psi (3*N) | d3psi/ds3 (N) | the entry's own
        # boundary vectors in s-units, (start, end) x (value, d/ds, d2/ds2) x (l, gamma)],
        # so that a query is one gather and one product.
        n = int(np.prod(shape))
        N = self.s.size
        nodes = np.stack(np.meshgrid(*self._axes, indexing="ij"), axis=-1).reshape(-1, d)
        # NaNs only at failed entries, whose cells are never answered (never weighted).
        T = np.nan_to_num(library.duration).reshape(n)
        flat = np.nan_to_num(library.flat).reshape(n, 2, 4, N)
        with np.errstate(all="ignore"):  # failed entries are zeros; their rows are never used
            own = np.nan_to_num(self._targets(nodes, T, 0.0))
            d_t = np.moveaxis(flat / T[:, None, None, None] ** np.arange(4)[:, None], 0, 2)
            rate = derived_channels("stance", d_t, 0.0, 0.0, self.params, ("dddpsi",))
            dddpsi_s = np.nan_to_num(rate["dddpsi"] * (T**3)[:, None])
        self._rows = np.ascontiguousarray(
            np.concatenate(
                [
                    T.reshape(n, 1),
                    flat.reshape(n, -1),
                    np.nan_to_num(library.psi).reshape(n, -1),
                    dddpsi_s,
                    own.reshape(n, -1),
                ],
                axis=1,
            )
        )
        self._cols = np.cumsum([0, 1, _FLAT * N, 3 * N, N, 12])
        self._error = (
            None if library.heldout is None else np.asarray(library.heldout.cell_error, float)
        )

    # --- points ---------------------------------------------------------------------------

    def as_points(self, points) -> np.ndarray:
        """Query points as an (m, d) array in axis order.

        Parameters
        ----------
        points : mapping, array_like of shape (d,) or (m, d), or sequence of mappings
            A mapping must name exactly the library's axes (values may be arrays of
            one shape).

        Raises
        ------
        ParameterError
            Naming the axis (or ``points``) of a value that is not a finite real number.
        """
        if isinstance(points, Mapping):
            unknown = sorted(set(points) - set(self.names))
            missing = [n for n in self.names if n not in points]
            if unknown or missing:
                raise ParameterError(
                    "point", dict(points), f"must name exactly the axes {self.names}"
                )
            cols = np.broadcast_arrays(*(real_array(n, points[n]) for n in self.names))
            arr = np.stack([c.ravel() for c in cols], axis=-1)
        elif isinstance(points, Sequence) and points and isinstance(points[0], Mapping):
            arr = np.concatenate([self.as_points(p) for p in points])
        else:
            arr = np.atleast_2d(real_array("points", points))
        if arr.ndim != 2 or arr.shape[1] != len(self.names) or arr.shape[0] == 0:
            raise ParameterError(
                "points", arr.shape, f"is expected to have shape (m, {len(self.names)}), m >= 1"
            )
        return arr

    def locate(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Cell index (m, d) and fractional position in the cell (m, d), each in [0, 1].

        Raises
        ------
        OutsideGridError
        """
        return self._locate(self.as_points(points))

    def _locate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`locate` of points already checked by :meth:`as_points`."""
        out = (x < self._lo - self._slack) | (x > self._hi + self._slack)
        if out.any():
            i, j = np.argwhere(out)[0]
            bounds = (float(self._lo[j]), float(self._hi[j]))
            raise OutsideGridError(
                f"`{self.names[j]}` = {float(x[i, j])!r} lies outside the library's grid "
                f"[{bounds[0]!r}, {bounds[1]!r}].",
                self.names[j],
                float(x[i, j]),
                bounds,
                int(i),
            )
        if self._uniform:
            pos = (x - self._lo) / self._step
            node = np.rint(pos)  # a point on a node (to round-off) gets that node exactly
            pos = np.where(np.abs(pos - node) < NODE_SNAP, node, pos)
            cell = np.minimum(np.maximum(pos.astype(np.intp), 0), self._last_cell)
            frac = np.minimum(np.maximum(pos - cell, 0.0), 1.0)
            return cell, frac
        cell = np.empty(x.shape, dtype=np.intp)
        frac = np.empty(x.shape)
        for j, ax in enumerate(self._axes):
            c = np.clip(np.searchsorted(ax, x[:, j], side="right") - 1, 0, ax.size - 2)
            cell[:, j] = c
            frac[:, j] = np.clip((x[:, j] - ax[c]) / (ax[c + 1] - ax[c]), 0.0, 1.0)
        return cell, frac

    def _check_cells(self, x: np.ndarray, cell: np.ndarray, require_feasible: bool) -> None:
        idx = tuple(cell.T)
        bad = ~self.cell_ok[idx]
        if np.any(bad):
            i = int(np.flatnonzero(bad)[0])
            c = tuple(int(k) for k in cell[i])
            raise UnconvergedCellError(
                f"the grid cell {c} holding the point "
                f"{dict(zip(self.names, x[i].tolist(), strict=True))} has a "
                "corner whose solve did not converge; the library cannot answer there.",
                c,
                i,
            )
        if require_feasible:
            infeasible = ~self.cell_feasible[idx]
            if np.any(infeasible):
                i = int(np.flatnonzero(infeasible)[0])
                c = tuple(int(k) for k in cell[i])
                low = {m: float(self.cell_margins[m][c]) for m in MARGIN_NAMES}
                failing = {m: v for m, v in low.items() if not v >= 0}
                raise InfeasibleCellError(
                    f"the grid cell {c} holding the point "
                    f"{dict(zip(self.names, x[i].tolist(), strict=True))} "
                    f"has an infeasible corner (smallest margins {failing}); "
                    "require_feasible is set.",
                    c,
                    i,
                    failing,
                )

    def _weights(self, cell: np.ndarray, frac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Corner weights (m, 2^d) and corner entry indices (m, 2^d), C order."""
        w = np.prod(np.where(self._upper, frac[:, None, :], 1.0 - frac[:, None, :]), 2)
        rows = (cell @ self._strides)[:, None] + self._corner_rows[None, :]
        return w, rows

    # --- interpolation --------------------------------------------------------------------

    def _interpolate_rows(self, cell: np.ndarray, frac: np.ndarray) -> np.ndarray:
        """Σ_corners w·row for m points, shape (m, P): one product per occupied cell.

        Gathering every point's 2^d rows would copy m·2^d·P floats; grouping the points
        by cell gathers each occupied cell's rows once.
        """
        w, rows = self._weights(cell, frac)
        m = w.shape[0]
        if m <= GROUP_MIN_POINTS:
            return np.matmul(w[:, None, :], self._rows[rows])[:, 0]
        key = rows[:, 0]  # the lower corner's entry identifies the cell
        order = np.argsort(key, kind="stable")
        starts = np.flatnonzero(np.diff(key[order], prepend=-1))
        ends = np.append(starts[1:], m)
        out = np.empty((m, self._rows.shape[1]))
        for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
            members = order[a:b]
            out[members] = w[members] @ self._rows[rows[members[0]]]
        return out

    def interpolate(self, points) -> InterpolatedSamples:
        """Multilinearly interpolated samples at m points (step 2 only, no correction).

        Raises
        ------
        OutsideGridError, UnconvergedCellError
        InfeasibleCellError
            With ``require_feasible=True``.
        """
        x = self.as_points(points)
        cell, frac = self._locate(x)
        self._check_cells(x, cell, self.require_feasible)
        R, c, m, N = self._interpolate_rows(cell, frac), self._cols, x.shape[0], self.s.size
        flat = R[:, c[1] : c[2]].reshape(m, 2, 4, N)
        return InterpolatedSamples(R[:, 0], flat, R[:, c[2] : c[3]].reshape(m, 3, N), cell)

    def _inputs(self, x: np.ndarray) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray | float] = dict(self._constants)
        out.update({name: x[:, j] for j, name in enumerate(self.names)})
        return out

    def _targets(self, x: np.ndarray, T: np.ndarray, liftoff_shift) -> np.ndarray:
        """Boundary vectors in s-units, shape (m, 2 ends, 3 orders, 2 outputs)."""
        start, end = boundary_arrays_from_inputs(
            self._inputs(x), self.params, self._convention, liftoff_shift
        )
        both = np.stack([start, end]).reshape(2, 3, 2, -1)  # end × order × output × m
        # d^k/ds^k = T^k d^k/dt^k; not in place: `both` has one column where no boundary
        # input varies by point (a library whose axes are only T, ψ targets or ψ̇0)
        both = both * T**_ORDERS
        return both.transpose(3, 0, 1, 2)

    def _dpsi0(self, x: np.ndarray, dpsi0) -> np.ndarray:
        m = x.shape[0]
        if "dpsi0" in self.names:
            value = x[:, self.names.index("dpsi0")]
            if dpsi0 is not None and np.any(self._per_point("dpsi0", dpsi0, m) != value):
                raise ParameterError(
                    "dpsi0", dpsi0, "is an axis of this library; give it in the point"
                )
            return value
        stored = self._constants.get("dpsi0", 0.0)
        if dpsi0 is None:
            return np.full(m, stored)
        value = self._per_point("dpsi0", dpsi0, m)
        if self._attitude and np.any(value != stored):
            # With attitude targets the solution depends on ψ̇0; only the stored one is valid.
            raise ParameterError("dpsi0", dpsi0, f"must equal the library's constant {stored}")
        return value

    def _per_point(self, name: str, value, m: int) -> np.ndarray:
        if type(value) is float and math.isfinite(value):  # the common case, cheaply
            return np.full(m, value)
        arr = real_array(name, value)
        try:
            return np.broadcast_to(arr, (m,)).astype(float)
        except ValueError:
            raise ParameterError(
                name, arr.shape, f"must be a scalar or have shape ({m},)"
            ) from None

    def answer(
        self,
        points,
        *,
        samples: int | None = None,
        times=None,
        channels=None,
        psi0=0.0,
        dpsi0=None,
        liftoff_shift=0.0,
        require_feasible: bool | None = None,
    ) -> StanceAnswer:
        """Boundary-exact answers at m points, vectorised (steps 1–4 of the module docstring).

        Parameters
        ----------
        points : see :meth:`as_points`
        samples : int, optional
            Uniform samples over [0, T] per point, ends included; default the library's
            own nodes (N, usually 101), which are served exactly.
        times : array_like, shape (n,), optional
            Explicit sample times from touchdown, s, each in [0, T] of every point.
        channels : sequence of str, optional
            Default every channel of :data:`trajlib.CHANNELS`.
        psi0 : float or array_like, shape (m,)
            Body angle at touchdown, rad.
        dpsi0 : float or array_like, shape (m,), optional
            Body rate at touchdown, rad/s; default the library's (axis value or constant).
        liftoff_shift : float or array_like, shape (m,)
            δ in the liftoff angle γ_lo = −γ_td + δ, rad.
        require_feasible : bool, optional
            Override the lookup's setting for this call.

        Raises
        ------
        ParameterError, OutsideGridError, UnconvergedCellError
        InfeasibleCellError
            With ``require_feasible``.
        """
        require = self.require_feasible if require_feasible is None else bool(require_feasible)
        names = self._channel_names(channels)
        x = self.as_points(points)
        m = x.shape[0]
        psi0 = self._per_point("psi0", psi0, m)
        shift = self._per_point("liftoff_shift", liftoff_shift, m)
        dpsi0 = self._dpsi0(x, dpsi0)
        cell, frac = self._locate(x)
        self._check_cells(x, cell, require)
        # Step 2: one gather and one product for T, the flat samples and the corners' own
        # boundary vectors.
        R = self._interpolate_rows(cell, frac)
        N = self.s.size
        c = self._cols
        T = R[:, 0]
        flat = R[:, c[1] : c[2]].reshape(m, 2, 4, N)
        psi_lin = R[:, c[2] : c[3]].reshape(m, 3, N)
        dddpsi_lin = R[:, c[3] : c[4]]
        corners = R[:, c[4] : c[5]].reshape(m, 2, 3, 2)
        # Step 3: the quintic that moves both ends onto the query's boundary vectors.
        mismatch = self._targets(x, T, shift) - corners  # (m, end, order, output)
        E = mismatch.transpose(0, 3, 1, 2).reshape(m, 2, 6)  # [e0 (3), e1 (3)] per output
        flat = flat + (E @ self._basis).reshape(m, 2, 4, N)
        idx = tuple(cell.T)
        error = (
            np.full((m, len(ERROR_CHANNELS)), np.nan) if self._error is None else self._error[idx]
        )
        out = serve_nodes(
            self.s,
            T,
            flat,
            psi_lin,
            dddpsi_lin,
            self.params,
            names,
            psi0=psi0,
            dpsi0=dpsi0,
            s=sample_times(self.s, T, samples, times),
            uniform_samples=times is None,
            cell=cell,
            cell_feasible=self.cell_feasible[idx],
            cell_margins={k: self.cell_margins[k][idx] for k in MARGIN_NAMES},
            error=error,
        )
        if require and not np.all(out.passed):
            i = int(np.flatnonzero(~out.passed)[0])
            failing = {k: float(v[i]) for k, v in out.margins.items() if v[i] < 0}
            raise InfeasibleCellError(
                f"the answer at the point {dict(zip(self.names, x[i].tolist(), strict=True))} "
                f"misses a margin on its samples ({failing}); require_feasible is set.",
                tuple(int(k) for k in cell[i]),
                i,
                failing,
            )
        return out

    def solve(self, point, *, time_limit: float | None = None, **options) -> StanceAnswer:
        """Solve the library's problem at one point online; see :func:`.online.solve_point`."""
        return solve_point(self, point, time_limit=time_limit, **options)

    def _channel_names(self, channels) -> tuple[str, ...]:
        names = CHANNELS if channels is None else tuple(channels)
        unknown = [c for c in names if not isinstance(c, str) or c not in CHANNEL_UNITS]
        if unknown or not names:
            raise ParameterError("channels", list(names), f"must be among {CHANNELS}")
        return tuple(dict.fromkeys(names))

    def trajectories(
        self, points, *, dpsi0: float | None = None, psi0: float = 0.0, liftoff_shift=0.0
    ) -> list[Trajectory]:
        """Boundary-exact stance trajectories at m points.

        Parameters
        ----------
        points : see :meth:`as_points`
        dpsi0 : float, optional
            Body rate at touchdown, rad/s; default the library's (axis value or constant).
            Without attitude targets ψ̇0 does not change the stored part, so any value is
            valid.
        psi0 : float
            Body angle at touchdown, rad.
        liftoff_shift : float
            δ in the liftoff angle γ_lo = −γ_td + δ, rad.
        """
        a = self.answer(
            points, channels=("l",), psi0=psi0, dpsi0=dpsi0, liftoff_shift=liftoff_shift
        )
        return [a.trajectory(i, self.params) for i in range(a.duration.size)]

    def feasibility(self, points) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Whether each point's cell has only feasible corners, and the corners' smallest margins.

        Returns
        -------
        feasible : ndarray, shape (m,), bool
        margins : dict of str to ndarray, shape (m,)
            Per margin name, the minimum over the cell's corners.
        """
        idx = tuple(self.locate(points)[0].T)
        return self.cell_feasible[idx], {m: self.cell_margins[m][idx] for m in MARGIN_NAMES}

    def error_estimate(self, points) -> list[dict[str, float | None]]:
        """The library's held-out error estimate of each point's cell (see LookupResult)."""
        cell = self.locate(points)[0]
        if self._error is None:
            return [dict.fromkeys(ERROR_CHANNELS) for _ in cell]
        est = self._error[tuple(cell.T)]
        return [
            {
                ch: (float(v) if np.isfinite(v) else None)
                for ch, v in zip(ERROR_CHANNELS, e, strict=True)
            }
            for e in est
        ]

    def query(
        self, point, *, dpsi0: float | None = None, psi0: float = 0.0, liftoff_shift=0.0
    ) -> LookupResult:
        """Boundary-exact trajectory, feasibility and error estimate at one point.

        Parameters
        ----------
        point : mapping or array_like, shape (d,)
        dpsi0, psi0, liftoff_shift : see :meth:`trajectories`

        Raises
        ------
        OutsideGridError, UnconvergedCellError, ParameterError
        InfeasibleCellError
            With ``require_feasible=True``, if the cell has an infeasible corner or the
            trajectory misses a margin on its nodes.
        """
        x = self.as_points(point)
        if x.shape[0] != 1:
            raise ParameterError("point", x.shape, "is expected to be one point")
        for name, value in (("psi0", psi0), ("liftoff_shift", liftoff_shift)):
            real(name, value)
        a = self.answer(x, channels=("l",), psi0=psi0, dpsi0=dpsi0, liftoff_shift=liftoff_shift)
        return LookupResult(
            a.trajectory(0, self.params),
            tuple(int(c) for c in a.cell[0]),
            a.error_estimate(0),
            feasible=bool(a.feasible[0]),
            margins={k: float(v[0]) for k, v in a.cell_margins.items()},
            sample_margins={k: float(v[0]) for k, v in a.margins.items()},
        )
