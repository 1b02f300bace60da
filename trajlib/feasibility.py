"""Feasibility report of a planned stance (or flight) trajectory.

The normal ground force is 0 at both ends of a ``consistent`` stance by construction, so
the checks run over the interior samples, and the friction check skips samples whose
normal force lies inside a deadband (the ratio |T|/N is 0/0 at the ends).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .trajectory import Trajectory

__all__ = [
    "FeasibilityReport",
    "feasibility",
    "FEASIBILITY_SAMPLES",
    "NORMAL_FORCE_EPS",
    "FRICTION_DEADBAND",
]

FEASIBILITY_SAMPLES = 201  # uniform samples over [0, T], endpoints excluded from checks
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
        Number of uniform samples over [0, T]; the two endpoints are excluded.

    Returns
    -------
    FeasibilityReport
    """
    p = traj.params
    t = traj.uniform_times(n)[1:-1]
    ch = traj.evaluate(t, ("l", "F", "tau", "grf_n", "grf_t"))
    mg = p.m * p.g
    N, Tt = ch["grf_n"], ch["grf_t"]
    if traj.phase == "stance":
        loaded = N > FRICTION_DEADBAND * mg
        ratio = float(np.max(np.abs(Tt[loaded]) / N[loaded])) if np.any(loaded) else 0.0
        n_min = float(np.min(N))
    else:
        ratio, n_min = 0.0, 0.0
    peak_F = float(np.max(np.abs(ch["F"])))
    peak_tau = float(np.max(np.abs(ch["tau"])))
    l_lo, l_hi = float(np.min(ch["l"])), float(np.max(ch["l"]))
    margins = {
        "normal_force": n_min + NORMAL_FORCE_EPS * mg,
        "friction": p.mu - ratio,
        "leg_force": p.F_max - peak_F,
        "hip_torque": p.tau_max - peak_tau,
        "leg_length": l_lo - p.l_min,
    }
    ok = all(np.isfinite(v) and v >= 0 for v in margins.values())
    return FeasibilityReport(n_min, ratio, peak_F, peak_tau, l_lo, l_hi, margins, bool(ok))
