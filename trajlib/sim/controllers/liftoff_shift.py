"""Attitude through the liftoff angle, shared by the online BVP and the library controllers.

The plain stance problem does not regulate the body angle ψ: the flight swing turns the
body by −(J_leg/I_b)·(Δγ − γ̇_lo·T_f) every hop. Regulating it through the stance torque
alone (the augmented ``AttitudeTarget`` problem) needs more hip torque than τ_max at the
defaults (docs/simulator.md), so ψ is regulated through the liftoff angle instead: the
stance plan ends at γ_lo = −γ_td + δ, which changes the flight rotation at little cost.

:class:`LiftoffShiftPlanner` holds the three steps both controllers share:

- :meth:`~LiftoffShiftPlanner.boundary`: the stance boundary conditions with the shift δ
  (the liftoff target moves to γ_lo = −γ_td + δ, with the liftoff speed that still reaches
  the desired apex);
- :meth:`~LiftoffShiftPlanner.shift`: δ by secant iterations on the closed-form ρ_u = 0
  plan (cheap), clipped to ±``max_liftoff_shift``, so that the predicted ψ at the next
  touchdown moves a fraction ``attitude_gain`` of the way to ψ_d;
- :func:`first_safe_plan`: the feasibility guard's re-plan loop. The shift is chosen on
  the closed-form plan while the flown plan has a free time that follows the boundary
  conditions, so a large δ can give a plan that needs more friction than μ near liftoff
  or compresses the leg below l_min. A plan that misses a margin with δ ≠ 0 is planned
  again with δ/2, then δ = 0 (:func:`guard_shifts`), and the first safe plan is flown
  (else the last one).

How a plan is made for a given δ is each controller's own: a solve of the BVP
(:meth:`LiftoffShiftPlanner.solve`, the online controller) or a library query with
``liftoff_shift=δ`` (the library controller, falling back to the same solve).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ...model.boundary import StanceBoundary, TouchdownState, flat_state_at_contact, stance_boundary
from ...model.params import GaitTarget, HopperParams
from ...model.placement import apex_vertical_speed, flight_time
from ...planning.bvp import (
    StanceProblem,
    StanceSolution,
    closed_form_stance,
    optimal_free_time,
    solve_stance,
)
from ...planning.stance_time import nominal_stance_time
from .base import Observation

__all__ = [
    "SECANT_ITERATIONS",
    "SECANT_STEP",
    "SECANT_TOLERANCE",
    "LiftoffShiftPlanner",
    "GuardedPlan",
    "guard_shifts",
    "first_safe_plan",
]

SECANT_ITERATIONS = 4  # of the liftoff-angle search
SECANT_STEP = 0.01  # rad, first trial shift of the liftoff angle
SECANT_TOLERANCE = 1e-9  # rad, predicted-ψ error at which the search stops
REPLAN_FRACTION = 0.5  # the guard's first re-plan: δ/2 (then no shift)


class LiftoffShiftPlanner:
    """The liftoff-angle shift δ and the boundary conditions and solves that use it.

    Parameters
    ----------
    params : HopperParams
        The controller's model.
    gait : GaitTarget
    config : BVPControllerConfig
        Or any config with its fields ``convention``, ``cost``, ``solver``,
        ``free_time``, ``stance_time``, ``attitude``, ``attitude_gain``,
        ``max_liftoff_shift`` and ``psi_d``.
    target_angle : callable
        ``target_angle(dx) -> γ_d`` (rad), the controller's foot placement.
    """

    def __init__(
        self,
        params: HopperParams,
        gait: GaitTarget,
        config,
        target_angle: Callable[[float], float],
    ):
        self.p, self.gait, self.cfg, self.target_angle = params, gait, config, target_angle

    @staticmethod
    def touchdown(obs: Observation, min_sink_speed: float) -> TouchdownState:
        """The touchdown state of the observation, ẏ clamped to ≤ −``min_sink_speed`` (m/s)."""
        return TouchdownState(obs.gamma, obs.dx, min(obs.dy, -min_sink_speed))

    def boundary(self, td: TouchdownState, shift: float) -> StanceBoundary:
        """Stance boundary conditions ending at γ_lo = −γ_td + ``shift`` (rad)."""
        b = stance_boundary(td, self.p, self.gait, self.cfg.convention)
        if shift == 0.0:
            return b
        g_lo = -td.gamma + shift
        dy_lo = float(apex_vertical_speed(self.gait.apex, self.p.l0 * math.cos(g_lo), self.p))
        end = flat_state_at_contact(g_lo, self.gait.dx, dy_lo, self.p)
        return StanceBoundary(b.start, end, b.convention)

    def fixed_time(self) -> float:
        """The fixed stance time, s (``stance_time`` or T_nom)."""
        return self.cfg.stance_time or nominal_stance_time(self.p, self.gait)

    def closed_form_time(self, b: StanceBoundary) -> float:
        """Duration of the closed-form plan, s: the free-time optimum or the fixed time."""
        if not self.cfg.free_time:
            return self.fixed_time()
        problem = StanceProblem(b, self.p, self.cfg.cost)
        return optimal_free_time(b, problem.rho_t, problem.weights)

    def predicted_psi(self, td: TouchdownState, obs: Observation, shift: float) -> float:
        """Body angle at the next touchdown if the stance ends at −γ_td + shift, rad."""
        p = self.p
        b = self.boundary(td, shift)
        T = self.closed_form_time(b)
        ch = closed_form_stance(b, T, p, obs.dpsi).evaluate([T], ("psi", "dpsi"))
        g_lo, dg_lo = b.end[1], b.end[3]
        dy_lo = b.end[2] * math.cos(g_lo) - p.l0 * dg_lo * math.sin(g_lo)
        g_next = self.target_angle(self.gait.dx)
        T_f = float(flight_time(p.l0 * math.cos(g_lo), dy_lo, p.l0 * math.cos(g_next), p))
        dpsi_lo = float(ch["dpsi"][0])
        swing = -(p.J_leg / p.I_b) * (g_next - g_lo - dg_lo * T_f)
        return obs.psi + float(ch["psi"][0]) + dpsi_lo * T_f + swing

    def shift(self, td: TouchdownState, obs: Observation) -> float:
        """The liftoff-angle shift δ for this touchdown, rad (0 without attitude regulation)."""
        cfg = self.cfg
        if cfg.attitude == "none" or cfg.convention != "consistent":
            return 0.0
        psi_now = obs.psi
        goal = psi_now + cfg.attitude_gain * (cfg.psi_d - psi_now)
        lim = cfg.max_liftoff_shift
        a, fa = 0.0, self.predicted_psi(td, obs, 0.0) - goal
        b = SECANT_STEP
        for _ in range(SECANT_ITERATIONS):
            fb = self.predicted_psi(td, obs, b) - goal
            if fb == fa:
                break
            a, fa, b = b, fb, b - fb * (b - a) / (fb - fa)
            b = min(max(b, -lim), lim)
            if abs(fa) < SECANT_TOLERANCE:
                break
        return float(b)

    def solve(
        self, td: TouchdownState, obs: Observation, shift: float, warm: StanceSolution | None
    ) -> StanceSolution:
        """The online stance solve from ``td`` ending at −γ_td + shift (``solve_stance``).

        ``solve_stance`` itself restarts from the closed-form seed when the warm start
        fails, so there is no second, cold solve here.
        """
        b = self.boundary(td, shift)
        T = None if self.cfg.free_time else self.fixed_time()
        problem = StanceProblem(b, self.p, self.cfg.cost, T=T, dpsi0=obs.dpsi)
        return solve_stance(problem, self.cfg.solver, warm_start=warm)


@dataclass(frozen=True)
class GuardedPlan:
    """What :func:`first_safe_plan` flies.

    Attributes
    ----------
    plan : object
        What ``plan_at`` returned for ``shift``.
    shift : float
        The liftoff-angle shift of that plan, rad.
    replans : int
        Plans made after the first (0, 1 or 2).
    safe : bool or None
        Whether it passed the check; ``None`` when the guard is off (not checked).
    """

    plan: Any
    shift: float
    replans: int
    safe: bool | None


def guard_shifts(shift: float, guard: bool) -> list[float]:
    """The shifts to try in turn: δ, then (with the guard and δ ≠ 0) δ/2 and 0, rad."""
    if guard and shift != 0.0:
        return [shift, REPLAN_FRACTION * shift, 0.0]
    return [shift]


def first_safe_plan(
    shifts: list[float],
    plan_at: Callable[[float], Any],
    is_safe: Callable[[Any], bool] | None,
) -> GuardedPlan:
    """Plan with each shift in turn until a plan passes ``is_safe``.

    Parameters
    ----------
    shifts : list of float
        From :func:`guard_shifts`, rad.
    plan_at : callable
        ``plan_at(shift) -> plan``. A plan of ``None`` stops the loop (no plan at all).
    is_safe : callable or None
        ``is_safe(plan) -> bool``; ``None``: the guard is off, the first plan is flown.

    Returns
    -------
    GuardedPlan
        The first safe plan, else the last one made.
    """
    safe = None
    for replans, shift in enumerate(shifts):
        plan = plan_at(shift)
        if plan is None or is_safe is None:
            return GuardedPlan(plan, shift, replans, None)
        safe = bool(is_safe(plan))
        if safe:
            break
    return GuardedPlan(plan, shift, replans, safe)
