"""trajlib: model, flatness maps, minimum-jerk BVPs and trajectories of a planar hopper.

Based on Slade, Powell & Howland, "Optimal control of a single leg hopper by Liouvillian
system reduction", with the corrections listed in docs/conventions.md.
"""

from .boundary import (
    CONVENTIONS,
    StanceBoundary,
    TouchdownState,
    flat_state_at_contact,
    nominal_touchdown,
    stance_boundary,
)
from .bvp import (
    T_WINDOW,
    AttitudeTarget,
    SolverOptions,
    SolveStatus,
    StanceProblem,
    StanceSolution,
    closed_form_stance,
    default_rho_t,
    min_jerk_cost,
    nominal_stance_time,
    optimal_free_time,
    passive_stance_time,
    solve_stance,
)
from .coords import cartesian_to_polar, polar_to_cartesian
from .dynamics import flight_rhs, passive_leg_force, stance_rhs
from .errors import (
    ConventionError,
    ExtrapolationError,
    IllPosedProblemError,
    ParameterError,
    SolveTimeout,
    TrajlibError,
)
from .flatness import (
    actuator_force,
    effort,
    effort_gradient,
    ground_reaction,
    phase_inputs,
    stance_accelerations,
    stance_inputs,
)
from .feasibility import FeasibilityReport, feasibility
from .flight import FlightPlan, LiftoffState, plan_flight, solve_flight_bvp
from .params import GaitTarget, HopperParams, StanceCost
from .placement import (
    FOOT_PLACEMENT_GAIN,
    apex_vertical_speed,
    flight_time,
    foot_placement,
    touchdown_angle,
)
from .quintic import quintic_coefficients, quintic_eval, quintic_jerk_cost
from .trajectory import (
    CHANNEL_UNITS,
    CHANNELS,
    DEFAULT_SAMPLES,
    SampledBackend,
    SplineBackend,
    Trajectory,
)

__version__ = "0.1.0"

__all__ = [
    "AttitudeTarget",
    "CHANNELS",
    "CHANNEL_UNITS",
    "CONVENTIONS",
    "ConventionError",
    "DEFAULT_SAMPLES",
    "ExtrapolationError",
    "FOOT_PLACEMENT_GAIN",
    "FeasibilityReport",
    "FlightPlan",
    "GaitTarget",
    "HopperParams",
    "IllPosedProblemError",
    "LiftoffState",
    "ParameterError",
    "SampledBackend",
    "SolveStatus",
    "SolveTimeout",
    "SolverOptions",
    "SplineBackend",
    "StanceBoundary",
    "StanceCost",
    "StanceProblem",
    "StanceSolution",
    "T_WINDOW",
    "TouchdownState",
    "Trajectory",
    "TrajlibError",
    "actuator_force",
    "apex_vertical_speed",
    "cartesian_to_polar",
    "closed_form_stance",
    "default_rho_t",
    "effort",
    "effort_gradient",
    "feasibility",
    "flat_state_at_contact",
    "flight_rhs",
    "flight_time",
    "foot_placement",
    "ground_reaction",
    "min_jerk_cost",
    "nominal_stance_time",
    "nominal_touchdown",
    "optimal_free_time",
    "passive_leg_force",
    "passive_stance_time",
    "phase_inputs",
    "plan_flight",
    "polar_to_cartesian",
    "quintic_coefficients",
    "quintic_eval",
    "quintic_jerk_cost",
    "solve_flight_bvp",
    "solve_stance",
    "stance_accelerations",
    "stance_boundary",
    "stance_inputs",
    "stance_rhs",
    "touchdown_angle",
]
