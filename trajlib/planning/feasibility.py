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


def _check_times(duration: float, n: int) -> np.ndarray:
    """Interior check times: ``n`` uniform samples, refined in both end zones, s."""
    if int(n) < 2:
        raise ParameterError("n", n, "must be >= 2")
    interior = np.linspace(0.0, 1.0, int(n))[1:-1]
    ends = np.linspace(0.0, END_ZONE, END_SAMPLES + 1)[1:]
    return duration * np.unique(np.concatenate([interior, ends, 1.0 - ends]))
