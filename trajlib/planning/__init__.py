"""Planning: minimum-jerk stance and flight plans, the trajectory type and its feasibility.

Imports only :mod:`trajlib.model`.
"""

from .bvp import (
    solve_stance,
)
from .collocation import (
    DEGREES,
    ChebyshevInterpolant,
    CollocationResult,
    cgl_nodes,
    cheb_diff_matrix,
    solve_collocation,
)
from .feasibility import (
    FEASIBILITY_SAMPLES,
    FRICTION_DEADBAND,
    MARGIN_CHANNELS,
    NORMAL_FORCE_EPS,
    FeasibilityReport,
    extremes,
    feasibility,
    margins_from_extremes,
)
from .flight import (
    FlightPlan,
    LiftoffState,
    flight_quintic,
    plan_flight,
    solve_flight_bvp,
)
from .hamiltonian import (
    StanceSystem,
)
from .quintic import (
    quintic_coefficients,
    quintic_costates,
    quintic_eval,
    quintic_jerk_cost,
)
from .stance_problem import (
    MIN_NODES,
    SOLVER_METHODS,
    T_WINDOW,
    AttitudeTarget,
    SolverOptions,
    SolveStatus,
    StanceProblem,
    StanceSolution,
)
from .stance_time import (
    CLOSED_FORM_NODES,
    closed_form_stance,
    default_rho_t,
    jerk_cost_polynomial,
    min_jerk_cost,
    nominal_stance_time,
    optimal_free_time,
    passive_stance_time,
)
from .trajectory import (
    CHANNEL_UNITS,
    CHANNELS,
    DEFAULT_SAMPLES,
    SampledBackend,
    SplineBackend,
    Trajectory,
    TrajectoryBackend,
    derived_channels,
    integrate_attitude,
)

__all__ = [
    "quintic_coefficients",
    "quintic_eval",
    "quintic_jerk_cost",
    "quintic_costates",
    "cgl_nodes",
    "cheb_diff_matrix",
    "ChebyshevInterpolant",
    "CollocationResult",
    "solve_collocation",
    "DEGREES",
    "SOLVER_METHODS",
    "MIN_NODES",
    "T_WINDOW",
    "SolveStatus",
    "SolverOptions",
    "AttitudeTarget",
    "StanceProblem",
    "StanceSolution",
    "CLOSED_FORM_NODES",
    "min_jerk_cost",
    "jerk_cost_polynomial",
    "optimal_free_time",
    "passive_stance_time",
    "default_rho_t",
    "nominal_stance_time",
    "closed_form_stance",
    "StanceSystem",
    "solve_stance",
    "LiftoffState",
    "FlightPlan",
    "plan_flight",
    "flight_quintic",
    "solve_flight_bvp",
    "CHANNELS",
    "CHANNEL_UNITS",
    "Trajectory",
    "TrajectoryBackend",
    "SampledBackend",
    "SplineBackend",
    "integrate_attitude",
    "DEFAULT_SAMPLES",
    "FeasibilityReport",
    "feasibility",
    "FEASIBILITY_SAMPLES",
    "NORMAL_FORCE_EPS",
    "FRICTION_DEADBAND",
    "derived_channels",
    "MARGIN_CHANNELS",
    "extremes",
    "margins_from_extremes",
]
