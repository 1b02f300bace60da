"""Feasibility report of a planned stance (or flight) trajectory.

The normal ground force is 0 at both ends of a ``consistent`` stance by construction, so
the checks run over the interior samples, and the friction check skips samples whose
normal force lies inside a deadband (the ratio |T|/N is 0/0 at the ends). Just outside the
deadband is where the ratio is largest (it tends to the ratio of the force rates), and a
uniform grid of 201 samples steps over that zone in about one sample (N rises by ~0.8 N
per T/200 at the defaults, the deadband is 0.49 N), so each end's first ``END_ZONE`` of
T gets ``END_SAMPLES`` more samples (10× the uniform density there): a plan passed by
the uniform grid alone slipped in simulation at |T|/N = 0.78 → 0.8 with N = 0.6 N.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..model.errors import ParameterError
from .trajectory import Trajectory

__all__ = [
    "FeasibilityReport",
    "feasibility",
    "FEASIBILITY_SAMPLES",
    "NORMAL_FORCE_EPS",
    "FRICTION_DEADBAND",
    "MARGIN_CHANNELS",
    "extremes",
    "margins_from_extremes",
]

FEASIBILITY_SAMPLES = 201  # uniform samples over [0, T], endpoints excluded from checks
END_SAMPLES = 40  # extra samples in each end zone, where N is small and |T|/N peaks
END_ZONE = 0.02  # fraction of T at each end sampled with END_SAMPLES more points
NORMAL_FORCE_EPS = 1e-6  # fraction of m·g by which N may dip below 0 (round-off)
FRICTION_DEADBAND = 0.05  # fraction of m·g under which the friction ratio is not checked


@dataclass(frozen=True)
class FeasibilityReport:
    """Interior extremes of a trajectory against the hopper's limits.

    Attributes
    ----------
    min_normal_force : float
        Minimum normal ground force, N (stance only; 0 in flight).
    max_friction_ratio : float
        Maximum |tangential|/normal over samples with N above the deadband, 1.
    peak_leg_force : float
        max |F|, N.
    peak_hip_torque : float
        max |τ|, N·m.
    min_leg_length, max_leg_length : float
        Leg-length range, m.
    margins : dict
        Each check as ``limit − value`` (≥ 0 passes): ``normal_force`` (N), ``friction``
        (1), ``leg_force`` (N), ``hip_torque`` (N·m), ``leg_length`` (m).
    feasible : bool
        All margins ≥ 0.
    """

    min_normal_force: float
    max_friction_ratio: float
    peak_leg_force: float
    peak_hip_torque: float
    min_leg_length: float
    max_leg_length: float
    margins: dict
    feasible: bool

    def to_dict(self) -> dict:
        return asdict(self)


def feasibility(traj: Trajectory, n: int = FEASIBILITY_SAMPLES) -> FeasibilityReport:
    """Check a trajectory's interior against μ, F_max, τ_max, l_min and N ≥ −ε.

    Parameters
    ----------
    traj : Trajectory
    n : int
        Number of uniform samples over [0, T]; the two endpoints are excluded, and
        ``END_SAMPLES`` more lie in each end zone (see the module docstring).

    Returns
    -------
    FeasibilityReport
    """
    p = traj.params
    t = _check_times(traj.duration, n)
    ch = traj.evaluate(t, MARGIN_CHANNELS)
    ext = extremes(traj.phase, ch, p)
    margins = margins_from_extremes(ext, p)
    ok = all(np.isfinite(v) and v >= 0 for v in margins.values())
    values = (ext[k] for k in _EXTREME_NAMES)
    return FeasibilityReport(*(float(v) for v in values), margins, bool(ok))


MARGIN_CHANNELS = ("l", "F", "tau", "grf_n", "grf_t")  # what the margins are computed from
_EXTREME_NAMES = (
    "min_normal_force",
    "max_friction_ratio",
    "peak_leg_force",
    "peak_hip_torque",
    "min_leg_length",
    "max_leg_length",
)


def extremes(
    phase: str, ch: dict[str, np.ndarray], params, mask: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """The extremes a feasibility check needs, vectorised over leading axes.

    Parameters
    ----------
    phase : {"stance", "flight"}
    ch : dict of str to ndarray, each shape (..., n)
        :data:`MARGIN_CHANNELS` at the n check times (the caller leaves out the ends).
    params : HopperParams
    mask : ndarray of bool, shape (..., n), optional
        Which samples count (default all); a row with none gives NaN extremes.

    Returns
    -------
    dict of str to ndarray, shape (...)
        The fields of :class:`FeasibilityReport` up to ``max_leg_length``.
    """
    p = params
    N, Tt, l, F, tau = (ch[c] for c in ("grf_n", "grf_t", "l", "F", "tau"))
    lead = np.shape(N)[:-1]
    if np.shape(N)[-1] == 0:  # nothing to check
        return {k: np.full(lead, np.nan) for k in _EXTREME_NAMES}
    if mask is None:

        def lowest(x):
            return x.min(axis=-1)

        def highest(x):
            return x.max(axis=-1)

        loaded = N > FRICTION_DEADBAND * p.m * p.g
    else:

        def lowest(x):
            return np.where(mask, x, np.inf).min(axis=-1)

        def highest(x):
            return np.where(mask, x, -np.inf).max(axis=-1)

        loaded = mask & (N > FRICTION_DEADBAND * p.m * p.g)
    if phase == "stance":
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(loaded, np.abs(Tt) / N, 0.0).max(axis=-1)
        n_min = lowest(N)
    else:
        ratio, n_min = np.zeros(lead), np.zeros(lead)
    out = {
        "min_normal_force": n_min,
        "max_friction_ratio": ratio,
        "peak_leg_force": highest(np.abs(F)),
        "peak_hip_torque": highest(np.abs(tau)),
        "min_leg_length": lowest(l),
        "max_leg_length": highest(l),
    }
    if mask is None:
        return out
    empty = ~np.any(mask, axis=-1)
    return {k: np.where(empty, np.nan, v) for k, v in out.items()}


def margins_from_extremes(ext: dict[str, np.ndarray], params) -> dict[str, np.ndarray]:
    """Each check as ``limit − value`` (≥ 0 passes), in the units of :class:`FeasibilityReport`."""
    p = params
    return {
        "normal_force": ext["min_normal_force"] + NORMAL_FORCE_EPS * p.m * p.g,
        "friction": p.mu - ext["max_friction_ratio"],
        "leg_force": p.F_max - ext["peak_leg_force"],
        "hip_torque": p.tau_max - ext["peak_hip_torque"],
        "leg_length": ext["min_leg_length"] - p.l_min,
    }


def _check_times(duration: float, n: int) -> np.ndarray:
    """Interior check times: ``n`` uniform samples, refined in both end zones, s."""
    if int(n) < 2:
        raise ParameterError("n", n, "must be >= 2")
    interior = np.linspace(0.0, 1.0, int(n))[1:-1]
    ends = np.linspace(0.0, END_ZONE, END_SAMPLES + 1)[1:]
    return duration * np.unique(np.concatenate([interior, ends, 1.0 - ends]))
