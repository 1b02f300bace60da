"""The hopper model: parameters, coordinates, dynamics, flatness maps, boundary conditions.

The lowest layer: it imports nothing else of trajlib. Sign conventions are in
docs/conventions.md.
"""

from .boundary import (
    CONVENTIONS,
    StanceBoundary,
    TouchdownState,
    flat_state_at_contact,
    nominal_touchdown,
    stance_boundary,
    stance_boundary_arrays,
)
from .coords import (
    cartesian_to_polar,
    polar_to_cartesian,
)
from .dynamics import (
    flight_rhs,
    passive_leg_force,
    stance_rhs,
)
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
    effort_hessian,
    ground_reaction,
    phase_input_rate,
    phase_inputs,
    stance_accelerations,
    stance_inputs,
    u2_gradient,
    u2_hessian,
)
from .params import (
    PARAM_UNITS,
    GaitTarget,
    HopperParams,
    StanceCost,
    check_finite,
    check_positive,
)
from .placement import (
    FOOT_PLACEMENT_GAIN,
    MAX_PLACEMENT_FRACTION,
    apex_vertical_speed,
    flight_time,
    foot_placement,
    target_angle,
    touchdown_angle,
)

__all__ = [
    "PARAM_UNITS",
    "TrajlibError",
    "ParameterError",
    "ConventionError",
    "IllPosedProblemError",
    "ExtrapolationError",
    "SolveTimeout",
    "HopperParams",
    "StanceCost",
    "GaitTarget",
    "check_finite",
    "check_positive",
    "polar_to_cartesian",
    "cartesian_to_polar",
    "stance_rhs",
    "flight_rhs",
    "passive_leg_force",
    "stance_inputs",
    "actuator_force",
    "ground_reaction",
    "effort",
    "effort_gradient",
    "effort_hessian",
    "stance_accelerations",
    "u2_gradient",
    "u2_hessian",
    "phase_inputs",
    "phase_input_rate",
    "CONVENTIONS",
    "TouchdownState",
    "StanceBoundary",
    "flat_state_at_contact",
    "stance_boundary",
    "nominal_touchdown",
    "FOOT_PLACEMENT_GAIN",
    "foot_placement",
    "touchdown_angle",
    "target_angle",
    "MAX_PLACEMENT_FRACTION",
    "flight_time",
    "apex_vertical_speed",
    "stance_boundary_arrays",
]
