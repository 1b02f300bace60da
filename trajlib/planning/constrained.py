"""The constrained stance problem: the same cost and boundary conditions, plus path limits.

Direct pseudospectral transcription of :class:`~trajlib.planning.stance_problem.StanceProblem`
on Chebyshev–Gauss–Lobatto nodes, solved by IPOPT through CasADi (the optional extra
``constrained``). The unknowns are the flat states Y = [l, γ, l̇, γ̇, l̈, γ̈] at the N+1 CGL
nodes (and T, if free), tied by the spectral derivative D·Y_k = T·Y_{k+1}, so l and γ are
one degree-N polynomial each. The stance dynamics are flat, so every input and force is a
pointwise function of Y: there are no dynamics defects, only the 12 boundary conditions and
the path constraints

    N ≥ 0,   |T_t| ≤ μ·N,   |F| ≤ F_max,   |τ| ≤ τ_max,   l_min ≤ l ≤ l0

at the interior nodes (the two end nodes are fixed by the boundary conditions: in the
``consistent`` convention F = τ = N = T_t = 0 and l = l0 there, so every row would read
0 ≤ 0). In J = ∫(wᵀWw + ρ_u·e + ρ_t)dt the jerk term is an exact quadratic form
(Gauss–Legendre on N+1 points) and the effort term Clenshaw–Curtis on the nodes. Where no
constraint binds the optimum is the indirect solution's to the discretisation error of
degree N (T to 1e-11, l and γ to 1e-9 at the default degree 28).

The friction cone is imposed in its physical form μ·N ∓ T_t ≥ 0 at every interior node,
including the ends where N is small. That is stronger than :func:`trajlib.feasibility`,
which skips the ratio |T_t|/N where N lies inside its deadband (0/0 at the ends), so a
plan that meets it passes the check there by construction. The rates of the contact forces
at touchdown and liftoff depend on the free jerk there, so the cone can always be met in
the first instant; whether it can be met over the whole stance is what the solve decides.

Every solve ends in one of three outcomes (:class:`ConstrainedOutcome`): converged (and
passed the dense check of :func:`trajlib.feasibility`), infeasible (proved by the momentum
balance, :func:`friction_impulse_margin`, or a phase-1 problem at the true limits that
minimises the violation with elastic slacks ends above zero; the binding families are
named), or failed. Constraints are enforced at the nodes; if the dense check then
fails, the solve is repeated on a finer polynomial (:data:`CONSTRAINED_DEGREES`) with each
failing limit tightened by twice its deficit, and the result says how many refinements it
took and by how much each limit was tightened.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import IntEnum
from functools import lru_cache

import numpy as np

from ..model.errors import ParameterError, TrajlibError
from ..model.params import check_positive
from .bvp import solve_stance
from .collocation import (
    ChebyshevInterpolant,
    cgl_nodes,
    cheb_diff_matrix,
    clenshaw_curtis_weights,
)
from .feasibility import FeasibilityReport, feasibility
from .stance_problem import T_WINDOW, SolverOptions, SolveStatus, StanceProblem, StanceSolution
from .stance_time import closed_form_stance, optimal_free_time
from .trajectory import SampledBackend, Trajectory, integrate_attitude

__all__ = [
    "CONSTRAINT_NAMES",
    "CONSTRAINED_DEGREES",
    "INITIAL_TIGHTENING",
    "ConstrainedOutcome",
    "ConstrainedOptions",
    "ConstrainedSolution",
    "ChebyshevBackend",
    "MissingExtraError",
    "solve_constrained",
    "friction_impulse_margin",
]

# Constraint families, in bit order of ConstrainedSolution.active_mask / binding_mask. The
# first five are the margins of trajlib.feasibility; "leg_extension" is l ≤ l0 and
# "duration" the free-time window T_WINDOW.
CONSTRAINT_NAMES = (
    "normal_force",
    "friction",
    "leg_force",
    "hip_torque",
    "leg_length",
    "leg_extension",
    "duration",
)
# Polynomial degree of the first solve and of each refinement after a failed dense check.
CONSTRAINED_DEGREES = (28, 40, 56)
# Relative tightening of each limit at the nodes in the first solve (N ≥ δ·m·g for the
# normal force). Between the nodes an active limit is exceeded slightly. For the friction
# cone near the ends, where N → 0 magnifies |T_t|/N, the excess at degree 28 is 1.4 % of μ
# (median) to 2.5 % (largest) on the `large` grid (docs/solver.md); far less for the other
# limits. Inactive limits are unaffected.
INITIAL_TIGHTENING = {
    "normal_force": 1e-4,
    "friction": 3e-2,
    "leg_force": 1e-4,
    "hip_torque": 1e-4,
    "leg_length": 1e-4,
}
TIGHTENING_SAFETY = 2.0  # a failed family is tightened by this times its dense-check deficit
MAX_TIGHTENING = 0.1  # relative; beyond it the plan is not the one the limits ask for
MIN_DEGREE = 8  # the boundary conditions fix 6 coefficients per flat output
IPOPT_TOL = 1e-10  # IPOPT's overall NLP tolerance (the objective is scaled to ~1)
IPOPT_MAX_ITER = 200
ATTRIBUTION_MAX_ITER = 60  # IPOPT iterations of each drop-one phase-1 solve (naming only)
IPOPT_MU_INIT = 1e-4  # small barrier start: the warm start is near optimal
ACTIVE_TOL = 1e-6  # a node whose normalised slack is below this makes its family active
INFEASIBLE_TOL = 1e-6  # phase-1 minimum (sum of normalised slacks) above this: infeasible
LENGTH_FLOOR = 0.2  # fraction of l_min below which l may not go even in phase 1 (1/l)
_ACCEPTED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_INFEASIBLE_STATUS = ("Infeasible_Problem_Detected", "Restoration_Failed")
_EXTRA_HINT = "pip install 'hopper-trajlib[constrained]' (CasADi with IPOPT)"


class MissingExtraError(TrajlibError, ImportError):
    """An optional dependency is not installed; the message names the extra that brings it."""


class ConstrainedOutcome(IntEnum):
    """Outcome of a constrained solve; the integer is what a library records per entry."""

    CONVERGED = 0  # solved, and every margin ≥ 0 on the dense feasibility check
    INFEASIBLE = 1  # no plan meets the limits (phase-1 minimum > 0); ``binding`` names them
    FAILED = 2  # the solver did not finish (see ``message``)


@dataclass(frozen=True)
class ConstrainedOptions:
    """Numerical options of :func:`solve_constrained`.

    Attributes
    ----------
    degrees : tuple of int
        Polynomial degree of the first solve and of each refinement.
    tol : float
        IPOPT's NLP tolerance (scaled objective), 1.
    max_iter : int
        IPOPT iterations per solve.
    time_limit : float
        Wall-clock limit of the whole constrained solve (warm start excluded), s. It is
        checked before each IPOPT call; each call is also limited to ``time_limit`` (the
        compiled solver is cached per limit), so a call begun just before the deadline
        can end up to ``time_limit`` after it.
    warm : SolverOptions
        Options of the unconstrained :func:`solve_stance` that seeds the solve.
    """

    degrees: tuple[int, ...] = CONSTRAINED_DEGREES
    tol: float = IPOPT_TOL
    max_iter: int = IPOPT_MAX_ITER
    time_limit: float = 20.0  # s
    warm: SolverOptions = field(default_factory=SolverOptions)

    def __post_init__(self) -> None:
        if not self.degrees or not all(
            isinstance(N, int | np.integer) and N >= MIN_DEGREE for N in self.degrees
        ):
            raise ParameterError(
                "options.degrees",
                self.degrees,
                f"must be a non-empty tuple of ints >= {MIN_DEGREE}",
            )
        tol = check_positive("options.tol", self.tol)
        object.__setattr__(self, "tol", tol)
        if not isinstance(self.max_iter, int | np.integer) or self.max_iter < 1:
            raise ParameterError("options.max_iter", self.max_iter, "must be an int >= 1")
        object.__setattr__(
            self, "time_limit", check_positive("options.time_limit", self.time_limit)
        )
        if not isinstance(self.warm, SolverOptions):
            raise ParameterError("options.warm", self.warm, "must be a SolverOptions")


@dataclass(frozen=True)
class ConstrainedSolution:
    """Result of :func:`solve_constrained`. Every outcome is data, never an exception.

    Attributes
    ----------
    outcome : ConstrainedOutcome
    message : str
        What happened, including IPOPT's status and any refinement.
    trajectory : Trajectory or None
        The plan (a :class:`ChebyshevBackend`); ``None`` unless converged.
    duration : float
        T, s (NaN if failed).
    cost : float
        J in m²/s⁵, by the same integrand as :func:`solve_stance` (NaN unless converged).
    unconstrained_cost : float
        J of the unconstrained warm start, m²/s⁵ (NaN if it did not converge).
    active : tuple of str
        Families of :data:`CONSTRAINT_NAMES` active at some node of the converged plan.
    binding : tuple of str
        For an infeasible outcome, the families that keep the phase-1 minimum above 0,
        largest violation first; else the same as ``active``.
    feasibility : FeasibilityReport or None
        The dense check of the returned plan.
    max_violation : float
        Largest normalised constraint violation at the nodes (limits in units of m·g, l0).
    bc_residual : float
        Largest absolute residual of the transcription's equality rows: the boundary
        conditions and the rate definitions between the nodes.
    dual_infeasibility : float
        IPOPT's final (scaled) dual infeasibility.
    iterations : int
        IPOPT iterations over all attempts (phase 1 included).
    n_nodes : int
        CGL nodes of the final attempt (degree + 1).
    tightening : dict
        Relative tightening of each limit at the nodes in the final attempt (family → 1).
    refinements : int
        Attempts after the first (finer degree, failing limits tightened).
    solver_status : str
        IPOPT's return status of the final attempt.
    warm_start_status : SolveStatus
        Status of the unconstrained solve that seeded this one.
    solve_time : float
        Wall-clock time, s (warm start included).
    """

    outcome: ConstrainedOutcome
    message: str
    trajectory: Trajectory | None = None
    duration: float = math.nan
    cost: float = math.nan
    unconstrained_cost: float = math.nan
    active: tuple[str, ...] = ()
    binding: tuple[str, ...] = ()
    feasibility: FeasibilityReport | None = None
    max_violation: float = math.nan
    bc_residual: float = math.nan
    dual_infeasibility: float = math.nan
    iterations: int = 0
    n_nodes: int = 0
    tightening: dict = field(default_factory=dict)
    refinements: int = 0
    solver_status: str = ""
    warm_start_status: SolveStatus = SolveStatus.ERROR
    solve_time: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.outcome, ConstrainedOutcome):
            object.__setattr__(self, "outcome", ConstrainedOutcome(self.outcome))
        unknown = set(self.active) | set(self.binding)
        unknown -= set(CONSTRAINT_NAMES)
        if unknown:
            raise ParameterError(
                "active/binding", sorted(unknown), f"must be in {CONSTRAINT_NAMES}"
            )
        if self.outcome == ConstrainedOutcome.CONVERGED and self.trajectory is None:
            raise ParameterError("trajectory", None, "is required for a converged outcome")

    @property
    def success(self) -> bool:
        return self.outcome == ConstrainedOutcome.CONVERGED

    @property
    def code(self) -> int:
        """The outcome as an integer (0 converged, 1 infeasible, 2 failed)."""
        return int(self.outcome)

    @property
    def active_mask(self) -> int:
        """``active`` as bits of :data:`CONSTRAINT_NAMES` (bit i set: family i active)."""
        return _mask(self.active)

    @property
    def binding_mask(self) -> int:
        """``binding`` as bits of :data:`CONSTRAINT_NAMES`."""
        return _mask(self.binding)

    @property
    def margins(self) -> dict[str, float]:
        """The dense check's margins (≥ 0 passes), or an empty dict without a plan."""
        return {} if self.feasibility is None else dict(self.feasibility.margins)


def _mask(names) -> int:
    return sum(1 << CONSTRAINT_NAMES.index(n) for n in names)


class ChebyshevBackend:
    """A trajectory backend holding the flat outputs as one polynomial on CGL nodes.

    Parameters
    ----------
    values : ndarray, shape (2, N+1)
        l (m) and γ (rad) at :func:`~trajlib.planning.collocation.cgl_nodes` (N).
    T : float
        Duration, s (to tabulate ψ).
    params : HopperParams
    dpsi0 : float
        Body rate at touchdown, rad/s.
    """

    def __init__(self, values, T: float, params, dpsi0: float = 0.0):
        values = np.asarray(values, dtype=float)
        if values.ndim != 2 or values.shape[0] != 2 or values.shape[1] < 7:
            raise ParameterError("values", values.shape, "is expected to have shape (2, N+1)")
        if not np.all(np.isfinite(values)):
            raise ParameterError("values", "non-finite", "must be finite")
        N = values.shape[1] - 1
        D = cheb_diff_matrix(N)
        derivs = [values]
        for _ in range(3):
            derivs.append(derivs[-1] @ D.T)
        self.values = values
        self.nodes = cgl_nodes(N)
        self._interp = ChebyshevInterpolant(np.concatenate(derivs))  # (8, N+1)
        psi = integrate_attitude(self.flat, self.nodes, T, "stance", params, dpsi0)
        flat = self.flat(self.nodes)
        self._psi = SampledBackend(self.nodes, flat[:, :3], psi)

    def flat(self, s):
        """d^k/ds^k of [l, γ] for k = 0..3, shape (2, 4, n)."""
        v = self._interp(np.atleast_1d(s))  # (8, n): order-major, [l, γ] within
        return v.reshape(4, 2, -1).transpose(1, 0, 2)

    def attitude(self, s):
        """[ψ − ψ0, dψ/ds], shape (2, n)."""
        return self._psi.attitude(np.atleast_1d(s))


# --- the transcription -----------------------------------------------------------------

# Parameter vector of the NLP (one CasADi function serves every problem of a degree).
_P_START, _P_END = slice(0, 6), slice(6, 12)
(_P_T, _P_M, _P_K, _P_C, _P_L0, _P_G, _P_MU, _P_W1, _P_W2, _P_RHO_U, _P_RHO_T, _P_SCALE) = range(
    12, 24
)
_N_PARAMS = 24
_FAMILY_ROWS = ("leg_length", "leg_force", "hip_torque", "normal_force", "friction", "friction")


def _casadi():
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise MissingExtraError(
            f"the constrained stance solver needs CasADi, which is not installed: {_EXTRA_HINT}"
        ) from exc
    return casadi


def _gauss_legendre(n: int):
    x, w = np.polynomial.legendre.leggauss(n)
    return (x + 1) / 2, w / 2


@dataclass(frozen=True)
class _Transcription:
    """The NLP of one degree: a CasADi solver and the layout of its rows."""

    N: int
    free_time: bool
    elastic: bool
    solver: object
    n_x: int  # flat-output and T unknowns (slacks come after them in phase 1)
    n_ineq: int  # inequality rows (after the 12 boundary-condition rows)


def _expressions(ca, x, p, N: int, free_time: bool):
    """Equality rows, normalised inequality rows and the cost J of one degree.

    ``x`` holds the flat states Y = [l, γ, l̇, γ̇, l̈, γ̈] at the N+1 nodes (row-major: one
    state after the other) and T if free. The rates are tied to the values by the spectral
    derivative, D·Y_k = T·Y_{k+1} (linear), so every nonlinear term is pointwise and the
    Hessian of the Lagrangian is block-sparse.
    """
    m1 = N + 1
    D = ca.DM(cheb_diff_matrix(N))
    Y = [x[i * m1 : (i + 1) * m1] for i in range(6)]
    T = x[6 * m1] if free_time else p[_P_T]
    mass, k, c, l0, g = (p[i] for i in (_P_M, _P_K, _P_C, _P_L0, _P_G))
    defects = [ca.mtimes(D, Y[i]) - T * Y[i + 2] for i in range(4)]
    bc = [Y[i][0] - p[_P_START][i] for i in range(6)]
    bc += [Y[i][N] - p[_P_END][i] for i in range(6)]
    eq = ca.vertcat(*bc, *defects)

    l, gam, dl, dgam, ddl, ddgam = Y
    u1 = ddl - l * dgam**2 + g * ca.cos(gam)
    u2 = l**2 * ddgam + 2 * l * dl * dgam - g * l * ca.sin(gam)
    inner = slice(1, N)
    s, co = ca.sin(gam[inner]), ca.cos(gam[inner])
    ft = u2[inner] / l[inner]  # force perpendicular to the leg, per unit mass
    normal = (u1[inner] * co - ft * s) / g  # N/(m g)
    tangential = (-u1[inner] * s - ft * co) / g
    mu = p[_P_MU]
    rows = ca.vertcat(
        l[inner] / l0,  # leg length, in l0
        u1[inner] / g,  # leg force, in m g
        u2[inner] / (g * l0),  # hip torque, in m g l0
        normal,
        mu * normal - tangential,
        mu * normal + tangential,
    )
    # Jerk w = D·l̈ / T: ∫ W w² dt = (W/T)·l̈ᵀ Q l̈ with Q exact by Gauss–Legendre.
    sq, wq = _gauss_legendre(N + 1)
    BD = ChebyshevInterpolant(np.eye(m1)).matrix(sq) @ cheb_diff_matrix(N)
    Q = ca.DM(BD.T @ (wq[:, None] * BD))
    J = (p[_P_W1] * ca.bilin(Q, ddl, ddl) + p[_P_W2] * ca.bilin(Q, ddgam, ddgam)) / T
    a1 = u1 - (k / mass) * (l0 - l) + (c / mass) * dl
    a2 = u2 / l0
    cc = ca.DM(clenshaw_curtis_weights(N))
    J = J + T * (p[_P_RHO_U] * ca.dot(cc, a1**2 + a2**2) + p[_P_RHO_T])
    return eq, rows, J


@lru_cache(maxsize=32)
def _transcription(
    N: int, free_time: bool, elastic: bool, tol: float, max_iter: int, wall_time: float
) -> _Transcription:
    ca = _casadi()
    n_x = 6 * (N + 1) + int(free_time)
    n_ineq = len(_FAMILY_ROWS) * (N - 1)
    x = ca.SX.sym("x", n_x)
    p = ca.SX.sym("p", _N_PARAMS)
    bc, rows, J = _expressions(ca, x, p, N, free_time)
    if elastic:
        # Phase 1: lb − σ ≤ row ≤ ub + σ, σ ≥ 0, minimise Σσ (rows are normalised).
        sig = ca.SX.sym("sigma", n_ineq)
        xs = ca.vertcat(x, sig)
        g = ca.vertcat(bc, rows + sig, rows - sig)
        f = ca.sum1(sig)
    else:
        xs, g, f = x, ca.vertcat(bc, rows), J / p[_P_SCALE]
    opts = {
        "print_time": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.tol": tol,
        "ipopt.max_iter": int(max_iter),
        "ipopt.mu_init": IPOPT_MU_INIT,
        "ipopt.max_wall_time": float(wall_time),
    }
    name = f"constrained_stance_{N}_{int(free_time)}{int(elastic)}"
    solver = ca.nlpsol(name, "ipopt", {"x": xs, "p": p, "f": f, "g": g}, opts)
    return _Transcription(N, free_time, elastic, solver, n_x, n_ineq)


def _param_vector(problem: StanceProblem, tight: dict, scale: float) -> np.ndarray:
    p = problem.params
    b = problem.boundary
    W = problem.weights
    out = np.zeros(_N_PARAMS)
    out[_P_START], out[_P_END] = b.start, b.end
    out[_P_T] = problem.T if problem.T is not None else 0.0
    out[[_P_M, _P_K, _P_C, _P_L0, _P_G]] = p.m, p.k, p.c, p.l0, p.g
    out[_P_MU] = p.mu * (1 - tight["friction"])
    out[[_P_W1, _P_W2]] = W
    out[_P_RHO_U], out[_P_RHO_T] = problem.cost.rho_u, problem.rho_t
    out[_P_SCALE] = scale
    return out


def _row_bounds(problem: StanceProblem, N: int, tight: dict, dropped=()):
    """Lower and upper bounds of the normalised inequality rows (family by family).

    Families named in ``dropped`` get infinite bounds (phase 1's attribution).
    """
    p = problem.params
    mg = p.m * p.g
    F = p.F_max * (1 - tight["leg_force"]) / mg
    tau = p.tau_max * (1 - tight["hip_torque"]) / (mg * p.l0)
    lo_hi = (
        (p.l_min * (1 + tight["leg_length"]) / p.l0, 1.0),
        (-F, F),
        (-tau, tau),
        (tight["normal_force"], np.inf),
        (0.0, np.inf),
        (0.0, np.inf),
    )
    lb = np.repeat([a for a, _ in lo_hi], N - 1)
    ub = np.repeat([b for _, b in lo_hi], N - 1)
    for name in dropped:
        rows = _family_rows(name, N)
        if name != "leg_extension":
            lb[rows] = -np.inf
        if name != "leg_length":
            ub[rows] = np.inf
    return lb, ub


def _family_rows(name: str, N: int) -> np.ndarray:
    """Indices of a family's inequality rows (l ≥ l_min and l ≤ l0 share theirs)."""
    key = "leg_length" if name == "leg_extension" else name
    idx = [i for i, f in enumerate(_FAMILY_ROWS) if f == key]
    return np.concatenate([np.arange(i * (N - 1), (i + 1) * (N - 1)) for i in idx])


def _n_eq(N: int) -> int:
    """Equality rows: 12 boundary conditions and 4(N+1) rate definitions."""
    return 12 + 4 * (N + 1)


def _time_window(problem: StanceProblem) -> tuple[float, float]:
    half = problem.params.stance_half_period
    return T_WINDOW[0] * half, T_WINDOW[1] * half


def _x_bounds(problem: StanceProblem, N: int):
    p = problem.params
    m1 = N + 1
    free = np.full(4 * m1, np.inf)  # rates and accelerations
    lbx = np.concatenate([np.full(m1, LENGTH_FLOOR * p.l_min), np.full(m1, -np.pi / 2), -free])
    ubx = np.concatenate([np.full(m1, 2 * p.l0), np.full(m1, np.pi / 2), free])
    if problem.free_time:
        lo, hi = _time_window(problem)
        lbx, ubx = np.append(lbx, lo), np.append(ubx, hi)
    return lbx, ubx


@dataclass
class _Attempt:
    status: str
    x: np.ndarray
    lam_g: np.ndarray | None
    iterations: int
    inf_pr: float
    inf_du: float


def _run(tr: _Transcription, x0, p, lbx, ubx, lbg, ubg, deadline) -> _Attempt:
    remaining = deadline - time.perf_counter()
    if remaining <= 0:
        return _Attempt("Maximum_WallTime_Exceeded", np.asarray(x0), None, 0, math.nan, math.nan)
    r = tr.solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    st = tr.solver.stats()
    it = st.get("iterations", {})
    inf_pr = float(it["inf_pr"][-1]) if it.get("inf_pr") else math.nan
    inf_du = float(it["inf_du"][-1]) if it.get("inf_du") else math.nan
    return _Attempt(
        st["return_status"],
        np.asarray(r["x"]).ravel(),
        np.asarray(r["lam_g"]).ravel(),
        int(st["iter_count"]),
        inf_pr,
        inf_du,
    )


@lru_cache(maxsize=16)
def _row_function(N: int, free_time: bool):
    """CasADi function (x, p) -> (bc, rows, J) for evaluating a candidate solution."""
    ca = _casadi()
    x = ca.SX.sym("x", 6 * (N + 1) + int(free_time))
    p = ca.SX.sym("p", _N_PARAMS)
    bc, rows, J = _expressions(ca, x, p, N, free_time)
    return ca.Function(f"constrained_rows_{N}_{int(free_time)}", [x, p], [bc, rows, J])


_NO_TIGHTENING = dict.fromkeys(INITIAL_TIGHTENING, 0.0)


def _limit_scales(params) -> dict[str, float]:
    """The limit of each tightened family in the units of its feasibility margin."""
    p = params
    return {
        "normal_force": p.m * p.g,
        "friction": p.mu,
        "leg_force": p.F_max,
        "hip_torque": p.tau_max,
        "leg_length": p.l_min,
    }


def _tightened(tight: dict, margins: dict, params) -> dict | None:
    """Each failed family tightened by TIGHTENING_SAFETY × its deficit; None past the cap."""
    scales = _limit_scales(params)
    out = dict(tight)
    for name, value in margins.items():
        if not value >= 0:
            deficit = -value / scales[name] if np.isfinite(value) else MAX_TIGHTENING
            out[name] = tight[name] + TIGHTENING_SAFETY * deficit
    if max(out.values()) > MAX_TIGHTENING:
        return None
    return out


def _describe(tight: dict) -> str:
    return ", ".join(f"{k} {v:.2g}" for k, v in tight.items() if v > 0) or "nothing"


def _evaluate(problem, N, x, tight):
    fn = _row_function(N, problem.free_time)
    bc, rows, J = fn(x, _param_vector(problem, tight, 1.0))
    return np.asarray(bc).ravel(), np.asarray(rows).ravel(), float(J)


def _families(rows, lb, ub, N, tol):
    """Per family: (largest normalised violation, whether some node is within ``tol``)."""
    viol = np.maximum(lb - rows, rows - ub)
    out = {}
    for i, name in enumerate(_FAMILY_ROWS):
        v = viol[i * (N - 1) : (i + 1) * (N - 1)]
        worst, touch = out.get(name, (-np.inf, False))
        out[name] = (max(worst, float(np.max(v))), touch or bool(np.any(v > -tol)))
    # l ≤ l0 shares the leg-length rows: split it out.
    lrows = rows[: N - 1]
    out["leg_length"] = (float(np.max(lb[: N - 1] - lrows)), bool(np.any(lrows - lb[0] < tol)))
    out["leg_extension"] = (float(np.max(lrows - ub[0])), bool(np.any(ub[0] - lrows < tol)))
    return out


# --- seeds --------------------------------------------------------------------------------


def _seed(problem: StanceProblem, warm: StanceSolution | None, N: int):
    """(x0, unconstrained cost) from the unconstrained solution, else the closed-form quintic."""
    s = cgl_nodes(N)
    lo, hi = _time_window(problem)
    if warm is not None and warm.success and warm.trajectory is not None:
        traj, T0, J0 = warm.trajectory, warm.duration, warm.cost
    else:
        if problem.free_time:
            T0 = optimal_free_time(problem.boundary, problem.rho_t, problem.weights)
            T0 = float(np.clip(T0, lo, hi))
        else:
            T0 = problem.T
        traj, J0 = closed_form_stance(problem.boundary, T0, problem.params), math.nan
    d = traj.backend.flat(s)[:, :3] / T0 ** np.arange(3)[None, :, None]  # (2, 3, N+1)
    x0 = d.transpose(1, 0, 2).ravel()  # [l, γ, l̇, γ̇, l̈, γ̈] node by node
    if problem.free_time:
        x0 = np.append(x0, np.clip(T0, lo, hi))
    return x0, J0


def _reseed(x, N_old: int, N_new: int, free_time: bool):
    """The unknowns of degree ``N_old`` interpolated onto the nodes of degree ``N_new``."""
    values = x[: 6 * (N_old + 1)].reshape(6, N_old + 1)
    new = ChebyshevInterpolant(values)(cgl_nodes(N_new)).ravel()
    return np.append(new, x[6 * (N_old + 1)]) if free_time else new


def friction_impulse_margin(problem: StanceProblem) -> float:
    """A necessary condition of the friction cone from the momentum balance, as a margin.

    With the mass at the hip, ∫T_t dt = m·Δẋ and ∫N dt = m·(Δẏ + g·T) over the stance, so
    |T_t| ≤ μ·N everywhere needs |Δẋ| ≤ μ·(Δẏ + g·T). The most favourable admissible T is
    the fixed T or the end of the free-time window. A negative margin proves that no plan
    meets the cone, at any degree.

    Returns
    -------
    float
        μ − |Δẋ| / (Δẏ + g·T_max), 1 (≥ 0 passes).
    """
    from ..model.coords import polar_to_cartesian  # model layer, below planning

    p = problem.params
    b = problem.boundary
    _, _, dx0, dy0 = polar_to_cartesian(*b.start[:4])
    _, _, dx1, dy1 = polar_to_cartesian(*b.end[:4])
    T_hi = problem.T if not problem.free_time else _time_window(problem)[1]
    return float(p.mu - abs(dx1 - dx0) / (dy1 - dy0 + p.g * T_hi))


# --- the solve ----------------------------------------------------------------------------


def solve_constrained(
    problem: StanceProblem,
    options: ConstrainedOptions | None = None,
    warm_start: StanceSolution | None = None,
) -> ConstrainedSolution:
    """Solve the stance problem with the hopper's path limits, by IPOPT on CGL nodes.

    The unconstrained optimum (``warm_start``, else :func:`solve_stance` with
    ``options.warm``; the closed-form quintic if that fails) seeds the solve. A converged
    NLP is checked by :func:`trajlib.feasibility` on its dense grid; a failed check
    triggers the next degree of ``options.degrees``, with each failing limit tightened by
    :data:`TIGHTENING_SAFETY` times its deficit.
    A failed NLP is followed by a phase-1 problem (minimise the normalised violation with
    elastic slacks): a minimum above :data:`INFEASIBLE_TOL` is the infeasible outcome, with
    the families that carry slack named; a feasible phase-1 point restarts the NLP once.

    Parameters
    ----------
    problem : StanceProblem
        Without attitude targets (``problem.attitude`` must be ``None``).
    options : ConstrainedOptions, optional
    warm_start : StanceSolution, optional
        The unconstrained solution of this problem, if already computed.

    Returns
    -------
    ConstrainedSolution
        Always returned; check ``outcome``.

    Raises
    ------
    MissingExtraError
        If CasADi (the ``constrained`` extra) is not installed.
    ParameterError
        If the problem has attitude targets.
    """
    _casadi()
    if problem.attitude is not None:
        raise ParameterError(
            "problem.attitude", problem.attitude, "is not supported by the constrained solver"
        )
    options = options or ConstrainedOptions()
    t0 = time.perf_counter()
    if warm_start is None:
        warm_start = solve_stance(problem, options.warm)
    deadline = time.perf_counter() + options.time_limit
    try:
        out = _Solve(problem, options, warm_start, deadline).run()
    except (RuntimeError, ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        out = dict(outcome=ConstrainedOutcome.FAILED, message=f"{type(exc).__name__}: {exc}")
    return ConstrainedSolution(
        **out, warm_start_status=warm_start.status, solve_time=time.perf_counter() - t0
    )


class _Solve:
    """One constrained solve: the attempts at ``options.degrees`` and phase 1."""

    def __init__(self, problem, options, warm_start, deadline):
        self.pr, self.opt, self.deadline = problem, options, deadline
        N0 = options.degrees[0]
        self.x, self.J0 = _seed(problem, warm_start, N0)
        if np.isfinite(self.J0) and self.J0 > 0:
            self.scale = float(self.J0)
        else:
            self.scale = max(_evaluate(problem, N0, self.x, _NO_TIGHTENING)[2], 1.0)
        self.iterations = 0

    def _nlp(self, N, elastic, max_iter=None):
        o = self.opt
        it = o.max_iter if max_iter is None else max_iter
        return _transcription(N, self.pr.free_time, elastic, o.tol, it, o.time_limit)

    def _call(self, N, tight, x0, elastic=False, dropped=()) -> _Attempt:
        lb_rows, ub_rows = _row_bounds(self.pr, N, tight, dropped)
        lbx, ubx = _x_bounds(self.pr, N)
        x0 = np.clip(x0[: lbx.size], lbx, ubx)
        if elastic:
            _, rows, _ = _evaluate(self.pr, N, x0, tight)
            sig0 = np.maximum(np.maximum(lb_rows - rows, rows - ub_rows), 0.0) + ACTIVE_TOL
            x0 = np.concatenate([x0, sig0])
            lbx = np.concatenate([lbx, np.zeros(sig0.size)])
            ubx = np.concatenate([ubx, np.full(sig0.size, np.inf)])
            lbg = np.concatenate([np.zeros(_n_eq(N)), lb_rows, np.full(sig0.size, -np.inf)])
            ubg = np.concatenate([np.zeros(_n_eq(N)), np.full(sig0.size, np.inf), ub_rows])
        else:
            lbg = np.concatenate([np.zeros(_n_eq(N)), lb_rows])
            ubg = np.concatenate([np.zeros(_n_eq(N)), ub_rows])
        pv = _param_vector(self.pr, tight, self.scale)
        nlp = self._nlp(N, elastic, ATTRIBUTION_MAX_ITER if dropped else None)
        r = _run(nlp, x0, pv, lbx, ubx, lbg, ubg, self.deadline)
        self.iterations += r.iterations
        return r

    def _common(self, N, tight, attempt, r: _Attempt) -> dict:
        return dict(
            iterations=self.iterations,
            n_nodes=N + 1,
            tightening=dict(tight),
            refinements=attempt,
            solver_status=r.status,
            dual_infeasibility=r.inf_du,
            unconstrained_cost=float(self.J0),
        )

    def _timed_out(self, r: _Attempt) -> bool:
        return r.status == "Maximum_WallTime_Exceeded" or time.perf_counter() > self.deadline

    def run(self) -> dict:
        proof = friction_impulse_margin(self.pr)
        if proof < 0:
            return dict(
                outcome=ConstrainedOutcome.INFEASIBLE,
                message=(
                    "infeasible: the horizontal momentum change needs more friction than the "
                    f"cone allows for any admissible T (friction impulse margin {proof:.3g})"
                ),
                active=("friction",),
                binding=("friction",),
                unconstrained_cost=float(self.J0),
            )
        N_prev = self.opt.degrees[0]
        last: dict = {}
        tight = dict(INITIAL_TIGHTENING)
        for attempt, N in enumerate(self.opt.degrees):
            if N != N_prev:
                self.x = _reseed(self.x, N_prev, N, self.pr.free_time)
            N_prev = N
            r = self._call(N, tight, self.x)
            if r.status not in _ACCEPTED:
                if self._timed_out(r):
                    return self._timeout(N, tight, attempt, r)
                verdict = self._phase_one(N, tight, attempt, r)
                if verdict is not None:
                    return verdict
                r = self._call(N, tight, self.x)  # restart from the phase-1 point
                if r.status not in _ACCEPTED:
                    return dict(
                        outcome=ConstrainedOutcome.FAILED,
                        message=(
                            f"IPOPT: {r.status} at degree {N} with the limits tightened by "
                            f"{_describe(tight)}, although phase 1 found a plan at degree {N} "
                            "that meets the true limits at the nodes"
                        ),
                        **self._common(N, tight, attempt, r),
                    )
            self.x = r.x
            last = self._result(N, tight, attempt, r)
            if last["feasibility"].feasible:
                return last
            tight = _tightened(tight, last["feasibility"].margins, self.pr.params)
            if tight is None:
                break
        worst = min(last["feasibility"].margins.items(), key=lambda kv: kv[1])
        last.update(
            outcome=ConstrainedOutcome.FAILED,
            message=(
                f"the dense feasibility check still fails after {last['refinements']} "
                f"refinement(s): {worst[0]} margin {worst[1]:.3g} with the limits tightened by "
                f"{_describe(last['tightening'])}"
            ),
            trajectory=None,
            cost=math.nan,
        )
        return last

    def _timeout(self, N, tight, attempt, r) -> dict:
        return dict(
            outcome=ConstrainedOutcome.FAILED,
            message=f"time limit of {self.opt.time_limit:g} s passed (IPOPT: {r.status})",
            **self._common(N, tight, attempt, r),
        )

    def _result(self, N, tight, attempt, r: _Attempt) -> dict:
        pr = self.pr
        bc, rows, J = _evaluate(pr, N, r.x, tight)
        lb_rows, ub_rows = _row_bounds(pr, N, tight)
        fam = _families(rows, lb_rows, ub_rows, N, ACTIVE_TOL)
        T = float(r.x[6 * (N + 1)]) if pr.free_time else float(pr.T)
        active = [n for n in CONSTRAINT_NAMES[:-1] if fam[n][1]]
        lo, hi = _time_window(pr)
        if pr.free_time and min(T - lo, hi - T) <= ACTIVE_TOL * T:
            active.append("duration")
        values = r.x[: 2 * (N + 1)].reshape(2, N + 1)
        backend = ChebyshevBackend(values, T, pr.params, pr.dpsi0)
        traj = Trajectory(backend, T, pr.params, "stance")
        rep = feasibility(traj)
        refined = f" after {attempt} refinement(s)" if attempt else ""
        if rep.feasible:
            outcome = ConstrainedOutcome.CONVERGED
            message = (
                f"converged (IPOPT: {r.status}) at degree {N}, limits tightened by "
                f"{_describe(tight)}{refined}; "
                f"active: {', '.join(active) or 'none'}"
            )
        else:
            outcome = ConstrainedOutcome.FAILED
            bad = {k: round(float(v), 6) for k, v in rep.margins.items() if not v >= 0}
            message = f"dense check failed at degree {N}: {bad}"
        return dict(
            outcome=outcome,
            message=message,
            trajectory=traj,
            duration=T,
            cost=J,
            active=tuple(active),
            binding=tuple(active),
            feasibility=rep,
            max_violation=max(max(v for v, _ in fam.values()), 0.0),
            bc_residual=float(np.max(np.abs(bc))),
            **self._common(N, tight, attempt, r),
        )

    def _phase_one(self, N, tight, attempt, failed: _Attempt) -> dict | None:
        """Infeasible or failed outcome, or ``None`` (and ``self.x`` feasible) to restart.

        Phase 1 judges the true limits (no tightening): a tightened problem without a plan is
        not evidence that the hopper has none.
        """
        common = self._common(N, tight, attempt, failed)
        r, total, sig = self._elastic(N, failed.x, ())
        common["iterations"] = self.iterations  # phase 1's count too
        if r is None or r.status not in _ACCEPTED:
            if r is not None and self._timed_out(r):
                return self._timeout(N, tight, attempt, r)
            status = "not run" if r is None else r.status
            msg = f"IPOPT: {failed.status}; phase 1 did not converge either ({status})"
            return dict(outcome=ConstrainedOutcome.FAILED, message=msg, **common)
        if total <= INFEASIBLE_TOL:
            self.x = r.x[: 6 * (N + 1) + int(self.pr.free_time)]
            return None
        binding, how = self._attribute(N, r.x[: sig.size and -sig.size], sig)
        common["iterations"] = self.iterations
        return dict(
            outcome=ConstrainedOutcome.INFEASIBLE,
            message=(
                f"infeasible (IPOPT: {failed.status}; phase-1 minimum violation {total:.3g} at "
                f"degree {N}): binding {', '.join(binding)} ({how})"
            ),
            active=binding,
            binding=binding,
            max_violation=float(np.max(sig)),
            **common,
        )

    def _elastic(self, N, x0, dropped):
        """Phase 1 at the true limits without ``dropped``: (attempt, Σσ, σ by row)."""
        r = self._call(N, _NO_TIGHTENING, x0, elastic=True, dropped=dropped)
        n = 6 * (N + 1) + int(self.pr.free_time)
        sig = r.x[n:]
        return r, float(np.sum(sig)) if r.status in _ACCEPTED else math.inf, sig

    def _attribute(self, N, x, sig) -> tuple[tuple[str, ...], str]:
        """The families whose removal alone restores feasibility, else those with slack."""
        per = {}
        for name in CONSTRAINT_NAMES[:-1]:
            v = float(np.sum(sig[_family_rows(name, N)]))
            per[name] = v
        if per["leg_length"] > 0:  # one slack serves both length bounds: split it
            _, rows, _ = _evaluate(self.pr, N, x, _NO_TIGHTENING)
            upper = bool(np.max(rows[: N - 1]) > 1.0)
            per["leg_extension" if upper else "leg_length"] = per["leg_length"]
            per["leg_length" if upper else "leg_extension"] = 0.0
        else:
            per["leg_extension"] = 0.0
        with_slack = [
            k for k, v in sorted(per.items(), key=lambda kv: -kv[1]) if v > INFEASIBLE_TOL
        ]
        alone, cut = [], False
        for name in with_slack + [k for k in per if k not in with_slack]:
            r, total, _ = self._elastic(N, x, (name,))
            if r.status in _ACCEPTED and total <= INFEASIBLE_TOL:
                alone.append(name)
            elif r.status == "Maximum_WallTime_Exceeded":
                cut = True  # not tried (or not finished): no evidence either way
        if len(alone) == 1:
            return tuple(alone), "relaxing it alone restores a feasible plan"
        if alone:
            return tuple(alone), "relaxing any one of them alone restores a feasible plan"
        if cut:
            return tuple(with_slack), "the time limit passed before each limit was relaxed alone"
        return tuple(with_slack), "no single limit's removal restores a feasible plan"
