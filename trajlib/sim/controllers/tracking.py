"""Plan following: what every plan-based controller does between two contact changes.

A :class:`PlanTracker` flies one plan per phase. A subclass supplies only the plans:

- :meth:`PlanTracker.plan_stance` (abstract): at touchdown, the stance plan from the
  measured touchdown state, as a :class:`trajlib.Trajectory` with t = 0 at touchdown,
  wrapped in a :class:`StancePlan` with the numbers to report;
- :meth:`PlanTracker.plan_flight` (optional): at liftoff (and at a start in flight), the
  flight plan as a :class:`FlightPlanRef`. The default is the closed-form minimum-jerk
  quintic from the measured liftoff state to the Raibert touchdown angle
  (:meth:`PlanTracker.closed_form_flight`); :meth:`FlightPlanRef.from_trajectory` wraps a
  flight :class:`trajlib.Trajectory` from elsewhere (a library, a service).

Everything else lives here, shared by the online BVP controller and any other plan
follower (docs/simulator.md): sampling the plan (:class:`SampledPlan`,
:data:`PLAN_SAMPLES` points, linear interpolation), the tracking feedback

    F_act = F_act,plan(t) − m (k_p,l ẽ_l + k_d,l ẽ_l̇)                 (stance only)
    τ     = τ_plan(t) − I_γ (k_p,γ ẽ_γ + k_d,γ ẽ_γ̇) + k_p,ψ ẽ_ψ + k_d,ψ ẽ_ψ̇

with e = measured − planned, ẽ its first-order low-pass filter (time constant
``filter_time``: the feedforward does the fast part, so the feedback needs only a low
bandwidth, and noise is kept out of the torque rate) and I_γ = m l_plan² in stance,
J_leg in flight (:class:`FeedbackGains`; ``feedback=False`` is the paper's open loop);
the friction-cone clip of the stance torque (:meth:`PlanTracker._inside_friction_cone`);
the feasibility check of a stance plan with reserves (:meth:`PlanTracker.plan_is_safe`);
the plan/plant mismatch handling and its reports; and the per-phase-change timing.

**Plan/plant mismatch.**

- The stance plan runs out before the plant lifts off: the actuator goes passive
  (F_act = τ = 0) and the spring finishes the extension; the overrun time is reported at
  liftoff (``overrun``).
- The plant lifts off before the stance plan ends: the rest of the plan is dropped and the
  flight is planned from the measured liftoff state (``cut``: plan time left, s).
- The flight plan ends with no touchdown: for ``grace_time`` the reference continues at
  the plan's final rate (the plan ends with γ̈ = 0, so τ stays continuous); after that it
  is frozen at γ_d and held by the hold gains (always on, even with ``feedback=False``).
  The late time is reported at touchdown (``late``).

**Friction cone** (with feedback on): the stance torque is clipped so that the ground
force predicted from the measured state and the commanded leg force stays inside
|T| ≤ (μ − ``friction_reserve``)·(N − ``cone_offset``·m·g); only the feedback is clipped
unless ``cone_admits_plan`` is off. Near liftoff N → 0 while the feedback torque does not;
without the clip a plan with a friction ratio of 0.55 slipped at noise level 3.

Example, a controller that flies the closed-form stance at a fixed duration::

    class ClosedForm(PlanTracker):
        name = "closed-form"

        def plan_stance(self, obs):
            td = TouchdownState(obs.gamma, obs.dx, min(obs.dy, -MIN_TOUCHDOWN_SINK_SPEED))
            b = stance_boundary(td, self.p, self.gait)
            traj = closed_form_stance(b, 0.26, self.p, obs.dpsi)
            return StancePlan(traj, {"plan_feasible": float(self.plan_is_safe(traj))})
"""

from __future__ import annotations

import math
import time
from abc import abstractmethod
from dataclasses import dataclass, field, fields

import numpy as np

from ...model.boundary import flat_state_at_contact
from ...model.dynamics import passive_leg_force
from ...model.errors import ParameterError
from ...model.params import GaitTarget, HopperParams, check_positive
from ...model.placement import FOOT_PLACEMENT_GAIN, flight_time
from ...planning.feasibility import feasibility
from ...planning.flight import flight_quintic
from ...planning.quintic import quintic_eval
from ...planning.trajectory import Trajectory
from .base import Controller, Observation, RaibertPlacement
from .plans import (
    FLIGHT_PLAN_CHANNELS,
    PLAN_SAMPLES,
    STANCE_PLAN_CHANNELS,
    FlightPlanRef,
    SampledPlan,
    StancePlan,
)

__all__ = [
    "MIN_TOUCHDOWN_SINK_SPEED",
    "FeedbackGains",
    "TrackingConfig",
    "PlanTracker",
    # the plan containers (.plans), re-exported: a subclass needs them with the base
    "PLAN_SAMPLES",
    "SampledPlan",
    "StancePlan",
    "FlightPlanRef",
]

# m/s: the measured ẏ at touchdown is clamped to ≤ −this before planning, since the
# stance boundary needs a falling CoM (TouchdownState rejects ẏ ≥ 0) and measurement
# noise can make a grazing touchdown read ẏ ≥ 0
MIN_TOUCHDOWN_SINK_SPEED = 1e-6
_N_ERRORS = 6  # filtered errors: l, l̇, γ, γ̇, ψ, ψ̇


@dataclass(frozen=True)
class FeedbackGains:
    """Tracking-feedback gains of a plan-following controller.

    Attributes
    ----------
    kp_l, kd_l : float
        Leg length, 1/s² and 1/s (times m gives N/m and N·s/m).
    kp_gamma, kd_gamma : float
        Leg angle, 1/s² and 1/s (times the leg's inertia about the hip).
    kp_psi, kd_psi : float
        Body angle in stance, N·m/rad and N·m·s/rad (0: ψ is left to the plan).
    filter_time : float
        Time constant of the low-pass filter on the errors, s.
    kp_hold, kd_hold : float
        Leg-angle hold after the flight plan ends, 1/s² and 1/s.
    grace_time : float
        For this long after the flight plan ends the reference continues at the plan's
        final rate (the plan ends with γ̈ = 0, so the torque stays continuous), s.
    """

    kp_l: float = 100.0  # 1/s²
    kd_l: float = 20.0  # 1/s
    kp_gamma: float = 100.0  # 1/s²
    kd_gamma: float = 20.0  # 1/s
    kp_psi: float = 0.0  # N·m/rad
    kd_psi: float = 0.0  # N·m·s/rad
    filter_time: float = 0.01  # s
    kp_hold: float = 400.0  # 1/s²
    kd_hold: float = 40.0  # 1/s
    grace_time: float = 0.02  # s

    def __post_init__(self) -> None:
        for f in fields(self):
            value = check_positive(f"gains.{f.name}", getattr(self, f.name), allow_zero=True)
            object.__setattr__(self, f.name, value)


@dataclass(frozen=True)
class TrackingConfig:
    """Options of plan following, shared by every :class:`PlanTracker`.

    Attributes
    ----------
    feedback : bool
        Tracking feedback on (default) or the paper's open loop.
    gains : FeedbackGains
    feasibility_guard : bool
        Check stance plans with :meth:`PlanTracker.plan_is_safe`; what a controller does
        with a failing plan is its own (the BVP controller re-plans with a smaller liftoff
        shift).
    friction_cone : bool
        With feedback on, clip the stance hip torque so that the ground force predicted
        from the measured state stays inside the cone
        |T| ≤ (μ − ``friction_reserve``)·(N − ``cone_offset``·m·g).
    cone_offset : float
        Normal force at the cone's apex, as a fraction of m·g: the force errors from
        measurement and actuator noise (~0.1 N at noise level 3) then cannot carry |T|/N
        past μ where N is small, 1.
    cone_admits_plan : bool
        Always admit the planned torque (default), so that only the feedback is clipped
        (noise-free stance jerk 207 rad/s³, 203 with no cone). ``False`` clips the plan
        too (where the cone is empty, at the ends of stance, to the midpoint of its two
        bounds): more robust at noise level 5 (4 of 5 seeds hop 20 times, against 1 of
        5) but the clipped torque has kinks: noise-free stance jerk 291 rad/s³.
    friction_reserve : float
        A safe plan needs μ − max |T|/N ≥ this, 1; also the cone's reserve. Must be < μ.
    leg_length_reserve : float
        A safe plan needs min l − l_min ≥ this, m.
    k_dx : float
        Foot-placement speed gain, s.
    T_s : float or None
        Stance time in the foot placement, s (default π√(m/k), as the PD).
    """

    feedback: bool = True
    gains: FeedbackGains = field(default_factory=FeedbackGains)
    feasibility_guard: bool = True
    friction_cone: bool = True
    cone_offset: float = 0.025  # of m·g
    cone_admits_plan: bool = True
    friction_reserve: float = 0.05  # 1, of μ − |T|/N
    leg_length_reserve: float = 0.01  # m, above l_min
    k_dx: float = FOOT_PLACEMENT_GAIN  # s
    T_s: float | None = None  # s

    def __post_init__(self) -> None:
        check_positive("friction_reserve", self.friction_reserve, allow_zero=True)
        check_positive("leg_length_reserve", self.leg_length_reserve, allow_zero=True)
        check_positive("cone_offset", self.cone_offset, allow_zero=True)
        check_positive("k_dx", self.k_dx, allow_zero=True)
        if self.T_s is not None:  # 0 would silently mean the default in the placement
            check_positive("T_s", self.T_s)


def _time_stats(values) -> dict:
    """Count, median, max and total of compute times, s."""
    if not values:
        return {"count": 0}
    a = np.asarray(values)
    return {
        "count": int(a.size),
        "median_s": float(np.median(a)),
        "max_s": float(a.max()),
        "total_s": float(a.sum()),
    }


class PlanTracker(RaibertPlacement, Controller):
    """Base class of the controllers that fly one plan per phase.

    Parameters
    ----------
    params : HopperParams, optional
        The controller's model (may differ from the plant's, to study mismatch).
    gait : GaitTarget, optional
    config : TrackingConfig, optional
        Or a subclass of it (e.g. :class:`trajlib.BVPControllerConfig`).

    Attributes
    ----------
    plan : SampledPlan or None
        The plan being flown.
    stance : bool
        Whether that plan is a stance plan.
    gamma_d, dgamma_td : float
        The flight target (rad, rad/s).
    solves : list of dict
        One entry per plan: ``kind`` (``"stance"``/``"flight"``), ``t``, ``time`` (wall
        time of the hook and the sampling, s), ``duration`` and the hook's ``log``.
    """

    name = "tracker"

    def __init__(
        self,
        params: HopperParams | None = None,
        gait: GaitTarget | None = None,
        config: TrackingConfig | None = None,
    ):
        self.p = params or HopperParams()
        self.gait = gait or GaitTarget()
        self.cfg = config or TrackingConfig()
        if not self.cfg.friction_reserve < self.p.mu:
            raise ParameterError(
                "friction_reserve", self.cfg.friction_reserve, f"must be < mu = {self.p.mu}"
            )
        self.T_s = self.cfg.T_s or self.p.stance_half_period
        self.k_dx = self.cfg.k_dx
        self.plan: SampledPlan | None = None
        self.stance = False
        self.gamma_d = 0.0
        self.dgamma_td = 0.0
        self.plan_psi0 = 0.0
        self.solves: list[dict] = []
        self._ef = [0.0] * _N_ERRORS
        self.dt = 1e-4

    # --- the hooks ----------------------------------------------------------------------

    @abstractmethod
    def plan_stance(self, obs: Observation) -> StancePlan:
        """The stance plan from the touchdown observation ``obs`` (t = 0 at ``obs.t``)."""

    def plan_flight(self, obs: Observation) -> FlightPlanRef:
        """The flight plan from the liftoff observation; default :meth:`closed_form_flight`."""
        return self.closed_form_flight(obs)

    # --- shared planning helpers ---------------------------------------------------------

    def closed_form_flight(self, obs: Observation) -> FlightPlanRef:
        """The minimum-jerk leg swing from the measured state to the Raibert angle.

        The quintic from (γ, γ̇, γ̈ = 0) to (γ_d, γ̇_td, 0) over the projectile time from
        the measured height ``obs.y`` (:func:`trajlib.plan_flight` assumes the liftoff
        height l0 cos γ, which a start at the apex is not), with γ̇_td the rate the
        touchdown CoM velocity implies. An apex below the touchdown height gives no plan:
        the leg is held at γ_d at once.
        """
        p = self.p
        gamma_d = self.target_angle(obs.dx)
        y_td = p.l0 * math.cos(gamma_d)
        try:
            T = float(flight_time(obs.y, obs.dy, y_td, p))
        except ParameterError:
            T = 0.0
        if T <= self.dt:
            return FlightPlanRef(gamma_d, self.dgamma_td, None, {"flight_plan_ok": 0.0})
        dy_td = obs.dy - p.g * T
        dgamma_td = float(flat_state_at_contact(gamma_d, obs.dx, dy_td, p)[3])
        coef = flight_quintic(obs.gamma, obs.dgamma, 0.0, gamma_d, dgamma_td, 0.0, T)
        s = np.linspace(0.0, 1.0, PLAN_SAMPLES)
        d = quintic_eval(np.asarray(coef)[:, None], s, order=2)
        values = {"gamma": d[0], "dgamma": d[1] / T, "tau": p.J_leg * (d[2] / T**2)}
        plan = SampledPlan(obs.t, T, values, FLIGHT_PLAN_CHANNELS)
        return FlightPlanRef(
            gamma_d, dgamma_td, plan, {"flight_plan_ok": 1.0}, {"success": True, "status": 0}
        )

    def plan_is_safe(self, traj: Trajectory) -> bool:
        """Whether a stance plan keeps every limit, with the configured reserves."""
        report = feasibility(traj)
        m, cfg = report.margins, self.cfg
        return (
            report.feasible
            and m["friction"] >= cfg.friction_reserve
            and m["leg_length"] >= cfg.leg_length_reserve
        )

    # --- contact changes ------------------------------------------------------------------

    def _late(self, obs: Observation) -> dict:
        """``{"late": s}`` if the flight plan ended before this touchdown, else ``{}``."""
        if self.plan is not None and not self.stance and obs.t > self.plan.end:
            return {"late": obs.t - self.plan.end}
        return {}

    def on_touchdown(self, obs: Observation) -> dict:
        info = self._late(obs)
        self.stance = True
        self._ef = [0.0] * _N_ERRORS
        t0 = time.perf_counter()
        planned = self.plan_stance(obs)
        traj = planned.trajectory
        self.plan = SampledPlan.from_trajectory(traj, obs.t, STANCE_PLAN_CHANNELS)
        self.plan_psi0 = obs.psi
        elapsed = time.perf_counter() - t0
        self.solves.append(
            {"kind": "stance", "t": obs.t, "time": elapsed, "duration": traj.duration} | planned.log
        )
        info.update(solve_time=elapsed, plan_duration=traj.duration, **planned.info)
        return info

    def on_liftoff(self, obs: Observation) -> dict:
        info = {}
        if self.plan is not None and self.stance:
            left = self.plan.end - obs.t
            info["cut" if left > 0 else "overrun"] = abs(left)
        self.stance = False
        self._ef = [0.0] * _N_ERRORS
        t0 = time.perf_counter()
        ref = self.plan_flight(obs)
        self.gamma_d, self.dgamma_td, self.plan = ref.gamma_d, ref.dgamma_td, ref.plan
        info.update(gamma_d=self.gamma_d, **ref.info)
        if ref.plan is None:
            return info
        elapsed = time.perf_counter() - t0
        self.solves.append(
            {"kind": "flight", "t": obs.t, "time": elapsed, "duration": ref.plan.T} | ref.log
        )
        info.update(solve_time=elapsed, plan_duration=ref.plan.T)
        return info

    # --- the command ----------------------------------------------------------------------

    def _inside_friction_cone(
        self, obs: Observation, F_act: float, tau: float, tau_plan: float
    ) -> float:
        """The hip torque nearest ``tau`` admitted by the friction cone.

        The cone is |T| ≤ (μ − reserve)·(N − offset·m·g). The massless leg passes F along
        itself and τ/l across (:func:`trajlib.sim.phases.stance_forces`), so with the leg
        force fixed both ground components are affine in τ: N = F cos γ − (τ/l) sin γ,
        T = −F sin γ − (τ/l) cos γ, evaluated on the measured state; each side of the cone
        bounds τ on one side. With ``cone_admits_plan`` the admitted set is the interval
        spanned by the cone and the planned torque ``tau_plan`` (already checked feasible,
        with a reserve, on the planned state), so the result may lie outside the cone but
        never further out than the plan; only the feedback is clipped. Where the cone is
        empty (N below the offset, at the ends of stance) the plan's torque alone is
        applied. Without it the result is clipped into the cone (the midpoint of the two
        bounds where the cone is empty).
        """
        p = self.p
        mu = p.mu - self.cfg.friction_reserve
        F = passive_leg_force(obs.l, obs.dl, p) + F_act
        sg, cg = math.sin(obs.gamma), math.cos(obs.gamma)
        # the cone's apex is moved up to N = offset, so the bound holds under force errors
        # of about the offset even where N is small (near touchdown and liftoff)
        n0 = F * cg - self.cfg.cone_offset * p.m * p.g
        t0, a, b = -F * sg, -sg / obs.l, -cg / obs.l
        lo, hi = -math.inf, math.inf
        for coef, rhs in ((b - mu * a, mu * n0 - t0), (-b - mu * a, mu * n0 + t0)):
            if coef > 0:
                hi = min(hi, rhs / coef)
            elif coef < 0:
                lo = max(lo, rhs / coef)
        if not self.cfg.cone_admits_plan:
            return 0.5 * (lo + hi) if lo > hi else min(max(tau, lo), hi)
        if lo > hi:
            return tau_plan
        return min(max(tau, min(lo, tau_plan)), max(hi, tau_plan))

    def _filter(self, errors: list[float]) -> list[float]:
        tf = self.cfg.gains.filter_time
        if tf == 0.0:
            return errors
        a = self.dt / (tf + self.dt)
        self._ef = [f + a * (e - f) for f, e in zip(self._ef, errors, strict=True)]
        return self._ef

    def command(self, obs: Observation) -> tuple[float, float]:
        return self._stance_command(obs) if obs.stance else self._flight_command(obs)

    def _stance_command(self, obs: Observation) -> tuple[float, float]:
        g, p, plan = self.cfg.gains, self.p, self.plan
        if plan is None or obs.t > plan.end:
            return 0.0, 0.0  # the plan has run out: passive leg until liftoff
        F, tau, l, dl, gam, dgam, psi, dpsi = plan.at(obs.t)
        if not self.cfg.feedback:
            return F, tau
        tau_plan = tau
        e = self._filter(
            [
                obs.l - l,
                obs.dl - dl,
                obs.gamma - gam,
                obs.dgamma - dgam,
                obs.psi - (self.plan_psi0 + psi),
                obs.dpsi - dpsi,
            ]
        )
        F -= p.m * (g.kp_l * e[0] + g.kd_l * e[1])
        tau -= p.m * l * l * (g.kp_gamma * e[2] + g.kd_gamma * e[3])
        tau += g.kp_psi * e[4] + g.kd_psi * e[5]
        if self.cfg.friction_cone:
            tau = self._inside_friction_cone(obs, F, tau, tau_plan)
        return F, tau

    def _flight_command(self, obs: Observation) -> tuple[float, float]:
        g, p, plan = self.cfg.gains, self.p, self.plan
        if plan is None or obs.t > plan.end + g.grace_time:
            # flight plan over, no touchdown yet: hold the touchdown angle
            return 0.0, -p.J_leg * (g.kp_hold * (obs.gamma - self.gamma_d) + g.kd_hold * obs.dgamma)
        if obs.t > plan.end:  # grace: the plan ends with γ̈ = 0, continue its rate
            gam = self.gamma_d + self.dgamma_td * (obs.t - plan.t0 - plan.T)
            dgam, tau = self.dgamma_td, 0.0
        else:
            gam, dgam, tau = plan.at(obs.t)
        if not self.cfg.feedback:
            return 0.0, tau
        e = self._filter([0.0, 0.0, obs.gamma - gam, obs.dgamma - dgam, 0.0, 0.0])
        return 0.0, tau - p.J_leg * (g.kp_gamma * e[2] + g.kd_gamma * e[3])

    def summary(self) -> dict:
        return {
            "stance_solves": _time_stats([s["time"] for s in self.solves if s["kind"] == "stance"]),
            "flight_plans": _time_stats([s["time"] for s in self.solves if s["kind"] == "flight"]),
        }
