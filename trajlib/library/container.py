"""The in-memory form of a stance library, and the trajectory of one entry."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..model.params import HopperParams
from ..planning.bvp import SolveStatus
from ..planning.trajectory import SampledBackend, Trajectory
from .schema import (
    ERROR_CHANNELS,
    FLAT_ORDERS,
    RECORD_FIELDS,
    LibraryFormatError,
)

__all__ = [
    "Axis",
    "HeldOut",
    "StanceLibrary",
    "empty_records",
    "psi_drift",
    "entry_trajectory",
]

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
