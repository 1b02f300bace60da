"""Online minimum-jerk controller (paper Sec. III): re-plan at every contact change.

At touchdown it solves the stance BVP (:func:`trajlib.solve_stance`) from the *measured*
touchdown state; at liftoff (and at a start in flight) it plans the flight leg swing in
closed form from the measured state. In between it applies the plan with the tracking
feedback and the friction-cone clip of :mod:`trajlib.sim.controllers.tracking`, which it
shares with every plan-following controller (:class:`PlanTracker`): this module supplies
only the stance plan.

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
checked (:meth:`PlanTracker.plan_is_safe`, with ``friction_reserve`` and
``leg_length_reserve``); when it misses a margin and δ ≠ 0, it is solved again with δ/2
and then δ = 0, and the first plan that passes is flown (else the δ = 0 one). Attitude
regulation thus never costs feasibility; the hop reports ``replans`` and
``plan_feasible``.

**Failed solve.** It falls back to the closed-form stance at the free-time optimum
(``fallback`` = 1). The plan/plant mismatch cases (``overrun``, ``cut``, ``late``) are
handled by the tracker.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

from ...model.boundary import StanceBoundary, TouchdownState, flat_state_at_contact, stance_boundary
from ...model.errors import ParameterError
from ...model.params import GaitTarget, HopperParams, StanceCost, check_finite, check_positive
from ...model.placement import apex_vertical_speed, flight_time
from ...planning.bvp import (
    SolverOptions,
    StanceProblem,
    StanceSolution,
    closed_form_stance,
    optimal_free_time,
    solve_stance,
)
from .base import Observation
from .tracking import (
    MIN_TOUCHDOWN_SINK_SPEED,
    PLAN_SAMPLES,
    FeedbackGains,
    PlanTracker,
    StancePlan,
    TrackingConfig,
)

# FeedbackGains, PLAN_SAMPLES and MIN_TOUCHDOWN_SINK_SPEED live in .tracking; re-exported
# here for the code that imported them from this module
__all__ = [
    "FeedbackGains",
    "BVPControllerConfig",
    "BVPController",
    "PLAN_SAMPLES",
    "MIN_TOUCHDOWN_SINK_SPEED",
]

_SECANT_ITERATIONS = 4  # of the liftoff-angle search
_SECANT_STEP = 0.01  # rad, first trial shift of the liftoff angle


@dataclass(frozen=True)
class BVPControllerConfig(TrackingConfig):
    """Options of the online BVP controller: those of :class:`TrackingConfig` (feedback,
    gains, feasibility guard, friction cone and its reserves, foot placement) and these.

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
    attitude : {"liftoff-angle", "none"}
        Body-angle regulation (see the module docstring).
    attitude_gain : float
        Fraction of the predicted ψ error removed per hop, 1.
    max_liftoff_shift : float
        Bound on the liftoff-angle shift δ, rad.
    psi_d : float
        Desired body angle at touchdown, rad.

    With ``feasibility_guard`` a stance plan that a liftoff shift makes unsafe is solved
    again with δ/2 and then δ = 0 (see the module docstring).
    """

    convention: str = "consistent"
    cost: StanceCost = field(default_factory=StanceCost)
    solver: SolverOptions = field(default_factory=SolverOptions)
    free_time: bool = True
    stance_time: float | None = None
    attitude: str = "liftoff-angle"
    attitude_gain: float = 0.5
    max_liftoff_shift: float = 0.1  # rad
    psi_d: float = 0.0  # rad

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.attitude not in ("liftoff-angle", "none"):
            raise ParameterError("attitude", self.attitude, "must be 'liftoff-angle' or 'none'")
        if not 0 <= self.attitude_gain <= 1:
            raise ParameterError("attitude_gain", self.attitude_gain, "must lie in [0, 1]")
        check_positive("max_liftoff_shift", self.max_liftoff_shift, allow_zero=True)
        check_finite("psi_d", self.psi_d)
        if self.stance_time is not None:
            check_positive("stance_time", self.stance_time)


class BVPController(PlanTracker):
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
        super().__init__(params, gait, config or BVPControllerConfig())
        self._warm: StanceSolution | None = None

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

    def plan_stance(self, obs: Observation) -> StancePlan:
        """Solve the stance from the measured touchdown, guarded (see the module docstring)."""
        td = TouchdownState(obs.gamma, obs.dx, min(obs.dy, -MIN_TOUCHDOWN_SINK_SPEED))
        shift = self._liftoff_shift(td, obs)
        shifts = [shift]
        if self.cfg.feasibility_guard and shift != 0.0:
            shifts += [0.5 * shift, 0.0]
        replans = -1
        for shift in shifts:
            replans += 1
            sol, traj, fallback = self._solve(td, obs, shift)
            safe = self.plan_is_safe(traj) if self.cfg.feasibility_guard else True
            if safe:
                break
        if sol.success:
            self._warm = sol
        info = {
            "solve_ok": float(sol.success),
            "fallback": fallback,
            "liftoff_shift": shift,
            "replans": replans,
            # NaN when the guard is off: the plan was not checked
            "plan_feasible": float(safe) if self.cfg.feasibility_guard else math.nan,
        }
        log = {
            "success": bool(sol.success),
            "status": int(sol.status),
            "solver_time": sol.solve_time,
            "seed": sol.seed,
            "method": sol.method,
        }
        return StancePlan(traj, info, log)

    def _solve(self, td: TouchdownState, obs: Observation, shift: float):
        """Solve the stance from ``td`` ending at −γ_td + shift: (solution, plan, fallback)."""
        b = self._boundary(td, shift)
        T = None if self.cfg.free_time else self._fixed_time()
        problem = StanceProblem(b, self.p, self.cfg.cost, T=T, dpsi0=obs.dpsi)
        # solve_stance itself restarts from the closed-form seed when the warm start fails
        sol = solve_stance(problem, self.cfg.solver, warm_start=self._warm)
        if sol.success:
            return sol, sol.trajectory, 0
        return sol, closed_form_stance(b, self._closed_form_time(b), self.p, obs.dpsi), 1

    def summary(self) -> dict:
        stance = [s for s in self.solves if s["kind"] == "stance"]
        return super().summary() | {
            "stance_failures": sum(1 for s in stance if not s["success"]),
            # how the solves started and which solver finished them, e.g. {"warm": 49, ...}
            "stance_seeds": dict(Counter(s["seed"] for s in stance)),
            "stance_methods": dict(Counter(s["method"] for s in stance)),
        }
