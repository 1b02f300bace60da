"""Online minimum-jerk controller (paper Sec. III): re-plan at every contact change.

(About 580 lines, over the house limit of 500: it is one controller's state machine, plan
at each contact change and track in between. The tracking half moves to a module of its
own when a second plan-following controller shares it.)

At touchdown it solves the stance BVP (:func:`trajlib.solve_stance`) from the *measured*
touchdown state; at liftoff (and at a start in flight) it plans the flight leg swing in
closed form from the measured state. In between it applies the plan:

    F_act = F_act,plan(t) − m (k_p,l ẽ_l + k_d,l ẽ_l̇)                 (stance only)
    τ     = τ_plan(t) − I_γ (k_p,γ ẽ_γ + k_d,γ ẽ_γ̇) + k_p,ψ ẽ_ψ + k_d,ψ ẽ_ψ̇

where the plan is sampled once per phase on :data:`PLAN_SAMPLES` points and interpolated
linearly in time, e = measured − planned, ẽ is e passed through a first-order low-pass
filter with time constant ``filter_time`` (the feedforward does the fast part, so the
feedback only needs a low bandwidth, and noise is kept out of the torque rate), and
I_γ = m l_plan² in stance, J_leg in flight. ``feedback=False`` gives the paper's open loop.

**Attitude.** The plain stance problem does not regulate ψ: the flight swing turns the
body by −(J_leg/I_b)·Δγ every hop. Cancelling that with the augmented core problem
(``AttitudeTarget``) needs more hip torque than τ_max and collapses the free stance time
(see docs/simulator.md), so ψ is regulated through the liftoff angle: the stance plan
ends at γ_lo = −γ_td + δ, with δ chosen (secant iterations on the closed-form ρ_u = 0
plan, clipped to ±``max_liftoff_shift``) so that the predicted body angle at the next
touchdown moves a fraction ``attitude_gain`` of the way to ψ_d.

**Feasibility guard.** The shift is chosen on the cheap closed-form plan, and the free
stance time follows the boundary conditions, so a large δ can give a plan that needs more
friction than μ near liftoff or compresses the leg below l_min. Under measurement noise
(level 2, ψ̇ read with σ = 0.02 rad/s) δ swung to its bound within a few hops and the
hopper slipped or bottomed out in 4 of 4 seeds within 20 hops. So every stance plan is
checked with :func:`trajlib.feasibility`; when it misses a margin (with
``friction_reserve`` and ``leg_length_reserve`` on friction and leg length) and δ ≠ 0, it
is solved again with δ/2 and then δ = 0, and the first plan that passes is flown (else
the δ = 0 one). Attitude regulation thus never costs feasibility; the hop reports
``replans`` and ``plan_feasible``.

**Friction cone.** Near liftoff N → 0 while the feedback torque does not, so |T|/N
blows up: at noise level 3 a plan with a friction ratio of 0.55 at liftoff slipped at
0.78 → 0.8 with N = 0.6 N. With feedback on, the stance torque is therefore clipped so
that the ground force predicted from the measured state and the commanded leg force
stays inside |T| ≤ (μ − ``friction_reserve``)·(N − ``cone_offset``·m·g)
(``friction_cone``); the offset keeps the bound under the ~0.1 N force errors of the
noise where N is small. The planned torque is always admitted, so only the feedback is
clipped (where the cone is empty, at the first and last steps of a stance, the plan's
torque is applied alone); noise-free, the stance jerk goes from 203 to 207 rad/s³.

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
- A failed stance solve falls back to the closed-form stance at the free-time optimum
  (``fallback`` = 1).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from ...model.boundary import StanceBoundary, TouchdownState, flat_state_at_contact, stance_boundary
from ...model.dynamics import passive_leg_force
from ...model.errors import ParameterError
from ...model.params import GaitTarget, HopperParams, StanceCost, check_finite, check_positive
from ...model.placement import FOOT_PLACEMENT_GAIN, apex_vertical_speed, flight_time
from ...planning.bvp import (
    SolverOptions,
    StanceProblem,
    StanceSolution,
    closed_form_stance,
    optimal_free_time,
    solve_stance,
)
from ...planning.feasibility import feasibility
from ...planning.flight import flight_quintic
from ...planning.quintic import quintic_eval
from .base import Controller, Observation, RaibertPlacement

__all__ = ["FeedbackGains", "BVPControllerConfig", "BVPController", "PLAN_SAMPLES"]

PLAN_SAMPLES = 2001  # samples of each plan for the linear interpolation of the feedforward
_SECANT_ITERATIONS = 4  # of the liftoff-angle search
_SECANT_STEP = 0.01  # rad, first trial shift of the liftoff angle
# m/s: the measured ẏ at touchdown is clamped to ≤ −this before planning, since the
# stance boundary needs a falling CoM (TouchdownState rejects ẏ ≥ 0) and measurement
# noise can make a grazing touchdown read ẏ ≥ 0
MIN_TOUCHDOWN_SINK_SPEED = 1e-6
_PLAN_CHANNELS = ("F_act", "tau", "l", "dl", "gamma", "dgamma", "psi", "dpsi")


@dataclass(frozen=True)
class FeedbackGains:
    """Tracking-feedback gains of the BVP controller.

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
        for name in (
            "kp_l",
            "kd_l",
            "kp_gamma",
            "kd_gamma",
            "kp_psi",
            "kd_psi",
            "kp_hold",
            "kd_hold",
            "grace_time",
        ):
            object.__setattr__(
                self, name, check_positive(f"gains.{name}", getattr(self, name), allow_zero=True)
            )
        object.__setattr__(
            self,
            "filter_time",
            check_positive("gains.filter_time", self.filter_time, allow_zero=True),
        )


@dataclass(frozen=True)
class BVPControllerConfig:
    """Options of the online BVP controller.

    Attributes
    ----------
    convention : {"consistent", "paper"}
        Stance boundary conditions (:func:`trajlib.stance_boundary`).
    cost : StanceCost
    solver : SolverOptions
    free_time : bool
        Free stance time (with the cost's time weight) or a fixed one.
    stance_time : float or None
        Fixed stance time, s, when ``free_time`` is False (default T_nom).
    feedback : bool
        Tracking feedback on (default) or the paper's open loop.
    gains : FeedbackGains
    attitude : {"liftoff-angle", "none"}
        Body-angle regulation (see the module docstring).
    attitude_gain : float
        Fraction of the predicted ψ error removed per hop, 1.
    max_liftoff_shift : float
        Bound on the liftoff-angle shift δ, rad.
    feasibility_guard : bool
        Check every stance plan (:func:`trajlib.feasibility`) and, when a liftoff shift
        makes it infeasible, re-plan with δ/2 and then δ = 0 (see the module docstring).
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
        A guarded plan needs μ − max |T|/N ≥ this, 1; also the cone's reserve.
    leg_length_reserve : float
        A guarded plan needs min l − l_min ≥ this, m.
    psi_d : float
        Desired body angle at touchdown, rad.
    k_dx : float
        Foot-placement speed gain, s.
    T_s : float or None
        Stance time in the foot placement, s (default π√(m/k), as the PD).
    """

    convention: str = "consistent"
    cost: StanceCost = field(default_factory=StanceCost)
    solver: SolverOptions = field(default_factory=SolverOptions)
    free_time: bool = True
    stance_time: float | None = None
    feedback: bool = True
    gains: FeedbackGains = field(default_factory=FeedbackGains)
    attitude: str = "liftoff-angle"
    attitude_gain: float = 0.5
    max_liftoff_shift: float = 0.1  # rad
    feasibility_guard: bool = True
    friction_cone: bool = True
    cone_offset: float = 0.025  # of m·g
    cone_admits_plan: bool = True
    friction_reserve: float = 0.05  # 1, of μ − |T|/N
    leg_length_reserve: float = 0.01  # m, above l_min
    psi_d: float = 0.0  # rad
    k_dx: float = FOOT_PLACEMENT_GAIN  # s
    T_s: float | None = None  # s

    def __post_init__(self) -> None:
        if self.attitude not in ("liftoff-angle", "none"):
            raise ParameterError("attitude", self.attitude, "must be 'liftoff-angle' or 'none'")
        if not 0 <= self.attitude_gain <= 1:
            raise ParameterError("attitude_gain", self.attitude_gain, "must lie in [0, 1]")
        check_positive("max_liftoff_shift", self.max_liftoff_shift, allow_zero=True)
        check_positive("friction_reserve", self.friction_reserve, allow_zero=True)
        check_positive("leg_length_reserve", self.leg_length_reserve, allow_zero=True)
        check_positive("cone_offset", self.cone_offset, allow_zero=True)
        check_finite("psi_d", self.psi_d)
        if self.stance_time is not None:
            check_positive("stance_time", self.stance_time)


class _Plan:
    """A phase plan sampled on a uniform grid, interpolated linearly in time."""

    def __init__(self, t0: float, duration: float, values: dict[str, np.ndarray], names):
        self.t0, self.T = t0, duration
        self.n = next(iter(values.values())).size
        self.h = duration / (self.n - 1)
        self.names = tuple(names)
        self.rows = np.stack([values[k] for k in self.names], axis=1).tolist()

    def at(self, t: float) -> list[float]:
        """Values of ``names`` at time t (clamped to the plan's span)."""
        r = (t - self.t0) / self.h
        i = min(max(int(r), 0), self.n - 2)
        w = min(max(r - i, 0.0), 1.0)
        a, b = self.rows[i], self.rows[i + 1]
        return [x + w * (y - x) for x, y in zip(a, b, strict=True)]


class BVPController(RaibertPlacement, Controller):
    """Online minimum-jerk controller.

    Parameters
    ----------
    params : HopperParams
        The controller's model (may differ from the plant's, to study mismatch).
    gait : GaitTarget
    config : BVPControllerConfig
    """

    name = "bvp"

    def __init__(
        self,
        params: HopperParams | None = None,
        gait: GaitTarget | None = None,
        config: BVPControllerConfig | None = None,
    ):
        self.p = params or HopperParams()
        self.gait = gait or GaitTarget()
        self.cfg = config or BVPControllerConfig()
        if not self.cfg.friction_reserve < self.p.mu:
            raise ParameterError(
                "friction_reserve", self.cfg.friction_reserve, f"must be < mu = {self.p.mu}"
            )
        self.T_s = self.cfg.T_s or self.p.stance_half_period
        self.k_dx = self.cfg.k_dx
        self.plan: _Plan | None = None
        self.stance = False
        self.gamma_d = 0.0
        self.dgamma_td = 0.0
        self.solves: list[dict] = []
        self._warm: StanceSolution | None = None
        self._ef = [0.0] * 6
        self.dt = 1e-4

    # --- planning ---------------------------------------------------------------------

    def _boundary(self, td: TouchdownState, shift: float) -> StanceBoundary:
        b = stance_boundary(td, self.p, self.gait, self.cfg.convention)
        if shift == 0.0:
            return b
        g_lo = -td.gamma + shift
        dy_lo = float(apex_vertical_speed(self.gait.apex, self.p.l0 * math.cos(g_lo), self.p))
        end = flat_state_at_contact(g_lo, self.gait.dx, dy_lo, self.p)
        return StanceBoundary(b.start, end, b.convention)

    def _predicted_psi(self, td: TouchdownState, obs: Observation, shift: float) -> float:
        """Body angle at the next touchdown if the stance ends at −γ_td + shift, rad."""
        p = self.p
        b = self._boundary(td, shift)
        T = self._closed_form_time(b)
        ch = closed_form_stance(b, T, p, obs.dpsi).evaluate([T], ("psi", "dpsi"))
        g_lo, dg_lo = b.end[1], b.end[3]
        dy_lo = b.end[2] * math.cos(g_lo) - p.l0 * dg_lo * math.sin(g_lo)
        g_next = self.target_angle(self.gait.dx)
        T_f = float(flight_time(p.l0 * math.cos(g_lo), dy_lo, p.l0 * math.cos(g_next), p))
        dpsi_lo = float(ch["dpsi"][0])
        swing = -(p.J_leg / p.I_b) * (g_next - g_lo - dg_lo * T_f)
        return obs.psi + float(ch["psi"][0]) + dpsi_lo * T_f + swing

    def _closed_form_time(self, b: StanceBoundary) -> float:
        if not self.cfg.free_time:
            return self._fixed_time()
        problem = StanceProblem(b, self.p, self.cfg.cost)
        return optimal_free_time(b, problem.rho_t, problem.weights)

    def _fixed_time(self) -> float:
        from ...planning.bvp import nominal_stance_time

        return self.cfg.stance_time or nominal_stance_time(self.p, self.gait)

    def _liftoff_shift(self, td: TouchdownState, obs: Observation) -> float:
        cfg = self.cfg
        if cfg.attitude == "none" or cfg.convention != "consistent":
            return 0.0
        psi_now = obs.psi
        goal = psi_now + cfg.attitude_gain * (cfg.psi_d - psi_now)
        lim = cfg.max_liftoff_shift
        a, fa = 0.0, self._predicted_psi(td, obs, 0.0) - goal
        b = _SECANT_STEP
        for _ in range(_SECANT_ITERATIONS):
            fb = self._predicted_psi(td, obs, b) - goal
            if fb == fa:
                break
            a, fa, b = b, fb, b - fb * (b - a) / (fb - fa)
            b = min(max(b, -lim), lim)
            if abs(fa) < 1e-9:
                break
        return float(b)

    def _sample(self, traj, t0: float) -> _Plan:
        ts = np.linspace(0.0, traj.duration, PLAN_SAMPLES)
        return _Plan(t0, traj.duration, traj.evaluate(ts, _PLAN_CHANNELS), _PLAN_CHANNELS)

    def on_touchdown(self, obs: Observation) -> dict:
        info = {}
        if self.plan is not None and not self.stance and obs.t > self.plan.t0 + self.plan.T:
            info["late"] = obs.t - (self.plan.t0 + self.plan.T)
        self.stance = True
        self._ef = [0.0] * 6
        t0 = time.perf_counter()
        td = TouchdownState(obs.gamma, obs.dx, min(obs.dy, -MIN_TOUCHDOWN_SINK_SPEED))
        shift = self._liftoff_shift(td, obs)
        shifts = [shift]
        if self.cfg.feasibility_guard and shift != 0.0:
            shifts += [0.5 * shift, 0.0]
        replans = -1
        for shift in shifts:
            replans += 1
            sol, traj, fallback = self._plan_stance(td, obs, shift)
            safe = self._safe(traj) if self.cfg.feasibility_guard else True
            if safe:
                break
        if sol.success:
            self._warm = sol
        self.plan = self._sample(traj, obs.t)
        self.plan_psi0 = obs.psi
        elapsed = time.perf_counter() - t0
        self.solves.append(
            {
                "kind": "stance",
                "t": obs.t,
                "success": bool(sol.success),
                "status": int(sol.status),
                "time": elapsed,
                "solver_time": sol.solve_time,
                "seed": sol.seed,
                "method": sol.method,
                "duration": traj.duration,
            }
        )
        info.update(
            solve_time=elapsed,
            solve_ok=float(sol.success),
            fallback=fallback,
            plan_duration=traj.duration,
            liftoff_shift=shift,
            replans=replans,
            # NaN when the guard is off: the plan was not checked
            plan_feasible=float(safe) if self.cfg.feasibility_guard else math.nan,
        )
        return info

    def _plan_stance(self, td: TouchdownState, obs: Observation, shift: float):
        """Solve the stance from ``td`` ending at −γ_td + shift: (solution, plan, fallback)."""
        b = self._boundary(td, shift)
        T = None if self.cfg.free_time else self._fixed_time()
        problem = StanceProblem(b, self.p, self.cfg.cost, T=T, dpsi0=obs.dpsi)
        # solve_stance itself restarts from the closed-form seed when the warm start fails
        sol = solve_stance(problem, self.cfg.solver, warm_start=self._warm)
        if sol.success:
            return sol, sol.trajectory, 0
        return sol, closed_form_stance(b, self._closed_form_time(b), self.p, obs.dpsi), 1

    def _safe(self, traj) -> bool:
        """Whether a stance plan keeps every limit, with the configured reserves."""
        report = feasibility(traj)
        m, cfg = report.margins, self.cfg
        return (
            report.feasible
            and m["friction"] >= cfg.friction_reserve
            and m["leg_length"] >= cfg.leg_length_reserve
        )

    def on_liftoff(self, obs: Observation) -> dict:
        info = {}
        if self.plan is not None and self.stance:
            left = self.plan.t0 + self.plan.T - obs.t
            info["cut" if left > 0 else "overrun"] = abs(left)
        self.stance = False
        self._ef = [0.0] * 6
        t0 = time.perf_counter()
        p = self.p
        self.gamma_d = self.target_angle(obs.dx)
        y_td = p.l0 * math.cos(self.gamma_d)
        try:
            T = float(flight_time(obs.y, obs.dy, y_td, p))
        except ParameterError:
            T = 0.0
        if T <= self.dt:  # apex below the touchdown height: hold the angle at once
            self.plan = None
            info.update(gamma_d=self.gamma_d, flight_plan_ok=0.0)
            return info
        dy_td = obs.dy - p.g * T
        self.dgamma_td = float(flat_state_at_contact(self.gamma_d, obs.dx, dy_td, p)[3])
        coef = flight_quintic(obs.gamma, obs.dgamma, 0.0, self.gamma_d, self.dgamma_td, 0.0, T)
        s = np.linspace(0.0, 1.0, PLAN_SAMPLES)
        d = quintic_eval(np.asarray(coef)[:, None], s, order=2)
        gam, dgam, ddgam = d[0], d[1] / T, d[2] / T**2
        values = {"gamma": gam, "dgamma": dgam, "tau": p.J_leg * ddgam}
        self.plan = _Plan(obs.t, T, values, ("gamma", "dgamma", "tau"))
        elapsed = time.perf_counter() - t0
        self.solves.append(
            {
                "kind": "flight",
                "t": obs.t,
                "success": True,
                "status": 0,
                "time": elapsed,
                "solver_time": elapsed,
                "duration": T,
            }
        )
        info.update(gamma_d=self.gamma_d, flight_plan_ok=1.0, solve_time=elapsed, plan_duration=T)
        return info

    # --- the command --------------------------------------------------------------------

    def _inside_friction_cone(
        self, obs: Observation, F_act: float, tau: float, tau_plan: float
    ) -> float:
        """The hip torque nearest ``tau`` admitted by the friction cone.

        The cone is |T| ≤ (μ − reserve)·(N − offset·m·g). The massless leg passes F along
        itself and τ/l across (:func:`trajlib.sim.phases.stance_forces`), so with the leg force
        fixed both ground components are affine in τ: N = F cos γ − (τ/l) sin γ,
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
        g, p, fb = self.cfg.gains, self.p, self.cfg.feedback
        plan = self.plan
        if obs.stance:
            if plan is None or obs.t > plan.t0 + plan.T:
                return 0.0, 0.0  # the plan has run out: passive leg until liftoff
            F, tau, l, dl, gam, dgam, psi, dpsi = plan.at(obs.t)
            if not fb:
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
        if plan is None or obs.t > plan.t0 + plan.T + g.grace_time:
            # flight plan over, no touchdown yet: hold the touchdown angle
            return 0.0, -p.J_leg * (g.kp_hold * (obs.gamma - self.gamma_d) + g.kd_hold * obs.dgamma)
        if obs.t > plan.t0 + plan.T:  # grace: the plan ends with γ̈ = 0, continue its rate
            gam = self.gamma_d + self.dgamma_td * (obs.t - plan.t0 - plan.T)
            dgam, tau = self.dgamma_td, 0.0
        else:
            gam, dgam, tau = plan.at(obs.t)
        if not fb:
            return 0.0, tau
        e = self._filter([0.0, 0.0, obs.gamma - gam, obs.dgamma - dgam, 0.0, 0.0])
        return 0.0, tau - p.J_leg * (g.kp_gamma * e[2] + g.kd_gamma * e[3])

    def summary(self) -> dict:
        st = [s["time"] for s in self.solves if s["kind"] == "stance"]
        fl = [s["time"] for s in self.solves if s["kind"] == "flight"]

        def stats(v):
            if not v:
                return {"count": 0}
            a = np.asarray(v)
            return {
                "count": int(a.size),
                "median_s": float(np.median(a)),
                "max_s": float(a.max()),
                "total_s": float(a.sum()),
            }

        return {
            "stance_solves": stats(st),
            "flight_plans": stats(fl),
            "stance_failures": sum(
                1 for s in self.solves if s["kind"] == "stance" and not s["success"]
            ),
            # how the solves started and which solver finished them, e.g. {"warm": 49, ...}
            "stance_seeds": dict(Counter(s["seed"] for s in self.solves if s["kind"] == "stance")),
            "stance_methods": dict(
                Counter(s["method"] for s in self.solves if s["kind"] == "stance")
            ),
        }
