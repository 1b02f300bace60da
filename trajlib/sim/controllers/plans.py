"""What a plan-following controller flies: one sampled plan per phase.

The hooks of :class:`trajlib.sim.controllers.tracking.PlanTracker` answer with a
:class:`StancePlan` (a stance :class:`trajlib.Trajectory` and the numbers to report) and a
:class:`FlightPlanRef` (the flight target and its :class:`SampledPlan`). The tracker samples
every plan once, on :data:`PLAN_SAMPLES` uniform points, and interpolates it linearly in
time at each control step (arrays in, floats out: no trajectory evaluation on the hot
path).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...planning.trajectory import Trajectory

__all__ = [
    "PLAN_SAMPLES",
    "STANCE_PLAN_CHANNELS",
    "FLIGHT_PLAN_CHANNELS",
    "SampledPlan",
    "StancePlan",
    "FlightPlanRef",
]

PLAN_SAMPLES = 2001  # samples of each plan for the linear interpolation of the feedforward
STANCE_PLAN_CHANNELS = ("F_act", "tau", "l", "dl", "gamma", "dgamma", "psi", "dpsi")
FLIGHT_PLAN_CHANNELS = ("gamma", "dgamma", "tau")


class SampledPlan:
    """A phase plan sampled on a uniform grid, interpolated linearly in time.

    Parameters
    ----------
    t0 : float
        Simulation time of the plan's start, s.
    duration : float
        Plan duration T, s.
    values : dict of str to ndarray, shape (n,)
        Each channel on n ≥ 2 uniform samples over [0, T].
    names : sequence of str
        The channels, in the order :meth:`at` returns them.
    """

    def __init__(self, t0: float, duration: float, values: dict[str, np.ndarray], names):
        self.t0, self.T = t0, duration
        self.n = next(iter(values.values())).size
        self.h = duration / (self.n - 1)
        self.names = tuple(names)
        self.rows = np.stack([values[k] for k in self.names], axis=1).tolist()

    @classmethod
    def from_trajectory(
        cls, traj: Trajectory, t0: float, names, n: int = PLAN_SAMPLES
    ) -> SampledPlan:
        """Sample ``traj`` (t = 0 at simulation time ``t0``) on ``n`` points."""
        ts = np.linspace(0.0, traj.duration, n)
        return cls(t0, traj.duration, traj.evaluate(ts, names), names)

    @property
    def end(self) -> float:
        """Simulation time at which the plan ends, s."""
        return self.t0 + self.T

    def at(self, t: float) -> list[float]:
        """Values of ``names`` at time t (clamped to the plan's span)."""
        r = (t - self.t0) / self.h
        i = min(max(int(r), 0), self.n - 2)
        w = min(max(r - i, 0.0), 1.0)
        a, b = self.rows[i], self.rows[i + 1]
        return [x + w * (y - x) for x, y in zip(a, b, strict=True)]


@dataclass(frozen=True)
class StancePlan:
    """What :meth:`PlanTracker.plan_stance` returns.

    Attributes
    ----------
    trajectory : Trajectory
        The stance plan, t = 0 at touchdown (phase ``"stance"``).
    info : dict
        Numbers (float or int) stored with the touchdown event, e.g. ``fallback``.
    log : dict
        Further fields of this touchdown's entry in ``PlanTracker.solves`` (any
        JSON-ready value, e.g. the solver's seed).
    """

    trajectory: Trajectory
    info: dict = field(default_factory=dict)
    log: dict = field(default_factory=dict)


@dataclass(frozen=True)
class FlightPlanRef:
    """The flight reference of :meth:`PlanTracker.plan_flight`.

    Attributes
    ----------
    gamma_d : float
        Touchdown angle, rad: the leg is held there once the plan (and its grace) is over.
    dgamma_td : float
        Leg rate at the plan's end, rad/s: the reference continues with it for the grace
        time.
    plan : SampledPlan or None
        Channels :data:`FLIGHT_PLAN_CHANNELS` from liftoff; ``None`` holds γ_d at once.
    info : dict
        Numbers stored with the liftoff event.
    log : dict
        Further fields of this liftoff's entry in ``PlanTracker.solves``.
    """

    gamma_d: float
    dgamma_td: float
    plan: SampledPlan | None
    info: dict = field(default_factory=dict)
    log: dict = field(default_factory=dict)

    @classmethod
    def from_trajectory(cls, traj: Trajectory, t0: float, **extra) -> FlightPlanRef:
        """Fly a flight :class:`Trajectory` starting at simulation time ``t0``, s."""
        end = traj.evaluate([traj.duration], ("gamma", "dgamma"))
        plan = SampledPlan.from_trajectory(traj, t0, FLIGHT_PLAN_CHANNELS)
        return cls(float(end["gamma"][0]), float(end["dgamma"][0]), plan, **extra)
