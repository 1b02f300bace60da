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
touchdown moves a fraction ``attitude_gain`` of the way to ψ_d. The search, the shifted
boundary conditions and the solve live in :mod:`.liftoff_shift`, shared with the library
controller.

**Feasibility guard.** The shift is chosen on the cheap closed-form plan, and the free
stance time follows the boundary conditions, so a large δ can give a plan that needs more
friction than μ near liftoff or compresses the leg below l_min. Under measurement noise
(level 2, ψ̇ read with σ = 0.02 rad/s) δ swung to its bound within a few hops and the
hopper slipped or bottomed out in 4 of 4 seeds within 20 hops. So every stance plan is
checked (:meth:`PlanTracker.plan_is_safe`, with ``friction_reserve`` and
``leg_length_reserve``); when it misses a margin and δ ≠ 0, it is solved again with δ/2
and then δ = 0, and the first plan that passes is flown (else the δ = 0 one). Attitude
regulation thus never costs feasibility; the hop reports ``replans`` and
``plan_feasible``. The loop is :func:`.liftoff_shift.first_safe_plan`.

**Failed solve.** It falls back to the closed-form stance at the free-time optimum
(``fallback`` = 1). The plan/plant mismatch cases (``overrun``, ``cut``, ``late``) are
handled by the tracker.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

from ...model.boundary import TouchdownState
from ...model.errors import ParameterError
from ...model.params import GaitTarget, HopperParams, StanceCost, check_finite, check_positive
from ...planning.bvp import SolverOptions, StanceSolution, closed_form_stance
from .base import Observation
from .liftoff_shift import LiftoffShiftPlanner, first_safe_plan, guard_shifts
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
        self._shifts = LiftoffShiftPlanner(self.p, self.gait, self.cfg, self.target_angle)

    # --- planning ---------------------------------------------------------------------

    @property
    def shifts(self) -> LiftoffShiftPlanner:
        """The liftoff-angle search, boundaries and solves (shared with the library controller)."""
        return self._shifts

    def plan_stance(self, obs: Observation) -> StancePlan:
        """Solve the stance from the measured touchdown, guarded (see the module docstring)."""
        td = self._shifts.touchdown(obs, MIN_TOUCHDOWN_SINK_SPEED)
        shift = self._shifts.shift(td, obs)
        guard = self.cfg.feasibility_guard
        chosen = first_safe_plan(
            guard_shifts(shift, guard),
            lambda d: self._solve(td, obs, d),
            (lambda r: self.plan_is_safe(r[1])) if guard else None,
        )
        sol, traj, fallback = chosen.plan
        if sol.success:
            self._warm = sol
        info = {
            "solve_ok": float(sol.success),
            "fallback": fallback,
            "liftoff_shift": chosen.shift,
            "replans": chosen.replans,
            # NaN when the guard is off: the plan was not checked
            "plan_feasible": float(chosen.safe) if guard else math.nan,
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
        sol = self._shifts.solve(td, obs, shift, self._warm)
        if sol.success:
            return sol, sol.trajectory, 0
        b = self._shifts.boundary(td, shift)
        T = self._shifts.closed_form_time(b)
        return sol, closed_form_stance(b, T, self.p, obs.dpsi), 1

    def summary(self) -> dict:
        stance = [s for s in self.solves if s["kind"] == "stance"]
        return super().summary() | {
            "stance_failures": sum(1 for s in stance if not s["success"]),
            # how the solves started and which solver finished them, e.g. {"warm": 49, ...}
            "stance_seeds": dict(Counter(s["seed"] for s in stance)),
            "stance_methods": dict(Counter(s["method"] for s in stance)),
        }
