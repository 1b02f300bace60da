"""The stance problem and its result: options, attitude target, status, solution."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from ..model.boundary import StanceBoundary
from ..model.errors import IllPosedProblemError, ParameterError
from ..model.params import HopperParams, StanceCost, check_finite, check_positive
from .stance_time import default_rho_t
from .trajectory import Trajectory

__all__ = [
    "SOLVER_METHODS",
    "MIN_NODES",
    "T_WINDOW",
    "SolveStatus",
    "SolverOptions",
    "AttitudeTarget",
    "StanceProblem",
    "StanceSolution",
]

SOLVER_METHODS = ("collocation", "solve_bvp")
MIN_NODES = 10  # smallest admissible solve_bvp node limit
# Admissible free stance time, as multiples of the spring half-period π√(m/k): wide enough
# for every nominal-like hop, narrow enough to exclude the extra-bounce minimum near 3×.
T_WINDOW = (0.3, 2.5)
_INITIAL_MESH = 9  # nodes of the closed-form initial guess
_RHO_U_STEPS = (0.1, 1.0)  # fractions of ρ_u on the continuation path
_ATTITUDE_STEPS = (0.5, 1.0)  # fractions of the way from the free ψ(T), ψ̇(T) to the target


class SolveStatus(IntEnum):
    """Outcome of a solve. 0–3 are ``solve_bvp``'s own statuses."""

    CONVERGED = 0
    MAX_NODES = 1
    SINGULAR_JACOBIAN = 2
    BC_TOLERANCE = 3
    TIMEOUT = 10
    OUTSIDE_WINDOW = 11
    NONFINITE = 12
    ERROR = 13
    CONSTRAINED_INFEASIBLE = 14  # no plan meets the path limits (trajlib.solve_constrained)
    CONSTRAINED_FAILED = 15  # the constrained solve did not finish


@dataclass(frozen=True)
class SolverOptions:
    """Numerical options of the BVP solve.

    Attributes
    ----------
    tol : float
        solve_bvp's relative collocation-residual tolerance (also its BC tolerance).
    max_nodes : int
        Mesh-size limit; exceeding it is a failure (status MAX_NODES).
    time_limit : float
        Wall-clock limit, s, checked inside the solver's callbacks (works in any thread).
    method : {"collocation", "solve_bvp"}
        Chebyshev collocation with Newton (fast, default) or scipy's solve_bvp (reference).
    """

    tol: float = 1e-6
    max_nodes: int = 2000
    time_limit: float = 10.0  # s
    method: str = "collocation"

    def __post_init__(self) -> None:
        tol = check_positive("options.tol", self.tol)
        if tol >= 1:
            raise ParameterError("options.tol", self.tol, "must be < 1")
        object.__setattr__(self, "tol", tol)
        if not isinstance(self.max_nodes, int | np.integer) or self.max_nodes < MIN_NODES:
            raise ParameterError(
                "options.max_nodes", self.max_nodes, f"must be an int >= {MIN_NODES}"
            )
        object.__setattr__(
            self, "time_limit", check_positive("options.time_limit", self.time_limit)
        )
        if self.method not in SOLVER_METHODS:
            raise ParameterError("options.method", self.method, f"must be one of {SOLVER_METHODS}")


@dataclass(frozen=True)
class AttitudeTarget:
    """Terminal body-attitude conditions of the augmented stance problem.

    Attributes
    ----------
    psi_T : float
        Body angle at liftoff relative to its touchdown value, rad.
    dpsi_T : float
        Body rate at liftoff, rad/s.
    """

    psi_T: float = 0.0  # rad
    dpsi_T: float = 0.0  # rad/s

    def __post_init__(self) -> None:
        object.__setattr__(self, "psi_T", check_finite("attitude.psi_T", self.psi_T))
        object.__setattr__(self, "dpsi_T", check_finite("attitude.dpsi_T", self.dpsi_T))


@dataclass(frozen=True)
class StanceProblem:
    """One stance optimal-control problem.

    Attributes
    ----------
    boundary : StanceBoundary
        Flat states at touchdown and liftoff.
    params : HopperParams
    cost : StanceCost
    T : float or None
        Fixed duration, s; ``None`` for a free final time.
    attitude : AttitudeTarget or None
        Add ψ, ψ̇ as states with these terminal conditions.
    dpsi0 : float
        Body rate at touchdown, rad/s (ψ is reported relative to touchdown).
    """

    boundary: StanceBoundary
    params: HopperParams = field(default_factory=HopperParams)
    cost: StanceCost = field(default_factory=StanceCost)
    T: float | None = None
    attitude: AttitudeTarget | None = None
    dpsi0: float = 0.0  # rad/s

    def __post_init__(self) -> None:
        if self.T is not None:
            object.__setattr__(self, "T", check_positive("T", self.T))
        object.__setattr__(self, "dpsi0", check_finite("dpsi0", self.dpsi0))
        for name in ("start", "end"):
            l = getattr(self.boundary, name)[0]
            if not 0 < l <= self.params.l0 * (1 + 1e-12):
                raise ParameterError(
                    f"boundary.{name}[l]", l, f"must lie in (0, l0 = {self.params.l0}] m"
                )
        if self.free_time and self.cost.rho_u == 0 and self.cost.rho_t == 0:
            raise IllPosedProblemError(
                "cost.rho_t",
                self.cost.rho_t,
                "must be > 0 for a free final time with rho_u = 0 (J*(T) falls for ever, "
                "so there is no finite optimum); give a time cost or a fixed T",
            )

    @property
    def free_time(self) -> bool:
        return self.T is None

    @property
    def weights(self) -> np.ndarray:
        return np.array(self.cost.jerk_weights(self.params))

    @property
    def rho_t(self) -> float:
        """The time cost in force, m²/s⁶ (the default when ``cost.rho_t`` is None)."""
        if not self.free_time:
            return 0.0
        if self.cost.rho_t is None:
            return default_rho_t(self.params, self.cost)
        return self.cost.rho_t


@dataclass
class StanceSolution:
    """Result of :func:`solve_stance`. Non-convergence is data, never an exception.

    Attributes
    ----------
    status : SolveStatus
    message : str
    max_residual : float
        Largest relative collocation residual (solve_bvp's ``rms_residuals``).
    bc_residual : float
        Largest absolute boundary-condition residual.
    cost : float
        J in m²/s⁵ (integral of the running cost), NaN if not converged.
    duration : float
        T, s.
    iterations : int
        Newton iterations of the whole solve: summed over every attempt (the first, a
        restart from the exact seed, each homotopy step), whichever solver ran.
    branch : str
        Which local optimum: ``"fixed"``, ``"primary"`` (T inside the window) or
        ``"outside-window"``.
    n_nodes : int
    solve_time : float
        Wall-clock time, s.
    trajectory : Trajectory or None
        ``None`` unless converged.
    seed : str
        Initial guess of the final attempt: ``"warm"`` (the warm start's nodes),
        ``"exact"`` (the ρ_u = 0 optimum) or ``"homotopy"`` (a continuation path).
    method : str
        ``"collocation"`` or ``"solve_bvp"``: which method produced the result (after any
        fallback).
    """

    status: SolveStatus
    message: str
    max_residual: float = math.nan
    bc_residual: float = math.nan
    cost: float = math.nan
    duration: float = math.nan
    iterations: int = 0
    branch: str = ""
    n_nodes: int = 0
    solve_time: float = 0.0
    trajectory: Trajectory | None = None
    seed: str = ""
    method: str = ""
    mesh: tuple[np.ndarray, np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    @property
    def success(self) -> bool:
        return self.status == SolveStatus.CONVERGED
