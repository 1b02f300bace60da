"""The minimum-jerk two-point BVP of the paper (Sec. III-B), made well-posed.

State per flat output: [y, ẏ, ÿ]; input: the jerk w. With the cost

    J = ∫₀ᵀ (wᵀ W w + ρ_u·e(y) + ρ_t) dt,

the Hamiltonian H = wᵀWw + ρ_u e + ρ_t + Pᵀ(Ay + Bw) gives w = −W⁻¹BᵀP/2 and
Ṗ = −AᵀP − ρ_u ∇_y e. Stance is the 12-ODE problem (16 with the attitude terms), solved
in normalised time s = t/T; with a free final time, T is an unknown parameter and
H(T) = 0 closes the system. Flight at a fixed time is the 6-ODE problem for γ alone,
which is linear-quadratic: :mod:`trajlib.flight` gives its exact closed form, and
:func:`solve_flight_bvp` here is that closed form's test.

Corrections of the paper (docs/conventions.md): with ρ_u = 0 the free-time problem has
no finite optimum (J*(T) falls for ever), so a free T needs ρ_t > 0; the default ρ_t is
−dJ*/dT of the nominal stance at T_nom.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from enum import IntEnum
from functools import lru_cache

import numpy as np
from scipy.integrate import solve_bvp, solve_ivp

from .boundary import StanceBoundary, nominal_touchdown, stance_boundary
from .collocation import DEGREES, ChebyshevInterpolant, cgl_nodes, solve_collocation
from .errors import IllPosedProblemError, ParameterError, SolveTimeout
from .flatness import (
    effort,
    effort_gradient,
    effort_hessian,
    stance_inputs,
    u2_gradient,
    u2_hessian,
)
from .params import GaitTarget, HopperParams, StanceCost, check_finite, check_positive
from .quintic import quintic_coefficients, quintic_costates, quintic_eval, quintic_jerk_cost
from .trajectory import _GL_W, _GL_X, SampledBackend, SplineBackend, Trajectory, integrate_attitude

__all__ = [
    "SolveStatus",
    "SolverOptions",
    "AttitudeTarget",
    "StanceProblem",
    "StanceSolution",
    "solve_stance",
    "closed_form_stance",
    "optimal_free_time",
    "default_rho_t",
    "passive_stance_time",
    "T_WINDOW",
]

SOLVER_METHODS = ("collocation", "solve_bvp")
MIN_NODES = 10  # smallest admissible solve_bvp node limit
_PASSIVE_HORIZON = 5  # half-periods searched for the passive leg to re-extend
_EVENT_ARM_TIME = 1e-6  # s: the leg starts at l0, so the re-extension event arms after this
_FD_STEP = 1e-6  # relative step of the central difference −dJ*/dT
# Admissible free stance time, as multiples of the spring half-period π√(m/k): wide enough
# for every nominal-like hop, narrow enough to exclude the extra-bounce minimum near 3×.
T_WINDOW = (0.3, 2.5)
CLOSED_FORM_NODES = 21  # nodes used to tabulate ψ for closed-form trajectories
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
        Newton iterations of the last solve_bvp call.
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


# --- the Hamiltonian system -----------------------------------------------------------


class _Stance:
    """Right-hand side, boundary conditions and their Jacobians for solve_bvp."""

    def __init__(self, problem: StanceProblem, deadline: float):
        self.pr = problem
        self.p = problem.params
        self.W = problem.weights
        self.winv = 1.0 / self.W
        self.rho_u = problem.cost.rho_u
        self.rho_t = problem.rho_t
        self.att = problem.attitude is not None
        self.n = 16 if self.att else 12
        self.kappa = self.p.m / self.p.I_b
        self.deadline = deadline

    def _check_clock(self):
        if time.perf_counter() > self.deadline:
            raise SolveTimeout("stance solve exceeded its time limit")

    def T(self, p):
        return p[0] if self.pr.free_time else self.pr.T

    def physical_rhs(self, Z):
        y, P = Z[:6], Z[6:12]
        w = -0.5 * self.winv[:, None] * P[4:6]
        dP = np.concatenate([np.zeros_like(P[0:2]), -P[0:2], -P[2:4]])
        if self.rho_u:
            dP = dP - self.rho_u * effort_gradient(y, self.p)
        parts = [y[2:4], y[4:6], w, dP]
        if self.att:
            _, u2 = stance_inputs(y, self.p)
            parts[3] = dP + self.kappa * Z[15] * u2_gradient(y, self.p)
            parts += [Z[13:14], -self.kappa * u2[None], np.zeros_like(Z[14:15]), -Z[14:15]]
        return np.concatenate(parts)

    def fun(self, s, Z, p=None):
        self._check_clock()
        return self.T(p) * self.physical_rhs(Z)

    def fun_jac(self, s, Z, p=None):
        self._check_clock()
        T = self.T(p)
        J = T * self.physical_jac(Z)
        if self.pr.free_time:
            return J, self.physical_rhs(Z)[:, None, :]
        return J

    def physical_jac(self, Z):
        m = Z.shape[1]
        J = np.zeros((self.n, self.n, m))
        i2 = np.arange(2)
        J[i2, 2 + i2] = 1.0
        J[2 + i2, 4 + i2] = 1.0
        J[4 + i2, 10 + i2] = -0.5 * self.winv[:, None]
        J[8 + i2, 6 + i2] = -1.0
        J[10 + i2, 8 + i2] = -1.0
        y = Z[:6]
        if self.rho_u:
            J[6:12, 0:6] -= self.rho_u * effort_hessian(y, self.p)
        if self.att:
            g2 = u2_gradient(y, self.p)
            J[6:12, 0:6] += self.kappa * Z[15] * u2_hessian(y, self.p)
            J[6:12, 15] = self.kappa * g2
            J[12, 13] = 1.0
            J[13, 0:6] = -self.kappa * g2
            J[15, 14] = -1.0
        return J

    def hamiltonian(self, Z):
        y, P = Z[:6], Z[6:12]
        H = -0.25 * np.sum(self.winv * P[4:6] ** 2) + self.rho_t + P[0:2] @ y[2:4] + P[2:4] @ y[4:6]
        if self.rho_u:
            H = H + self.rho_u * effort(y, self.p)
        if self.att:
            _, u2 = stance_inputs(y, self.p)
            H = H + Z[14] * Z[13] - self.kappa * Z[15] * u2
        return H

    def hamiltonian_grad(self, Z):
        y, P = Z[:6], Z[6:12]
        g = np.zeros(self.n)
        g[2:4] += P[0:2]
        g[4:6] += P[2:4]
        if self.rho_u:
            g[0:6] += self.rho_u * effort_gradient(y, self.p)
        g[6:8] = y[2:4]
        g[8:10] = y[4:6]
        g[10:12] = -0.5 * self.winv * P[4:6]
        if self.att:
            _, u2 = stance_inputs(y, self.p)
            g[0:6] -= self.kappa * Z[15] * u2_gradient(y, self.p)
            g[13] = Z[14]
            g[14] = Z[13]
            g[15] = -self.kappa * u2
        return g

    def bc(self, Za, Zb, p=None):
        b = self.pr.boundary
        res = [Za[:6] - b.start, Zb[:6] - b.end]
        if self.att:
            a = self.pr.attitude
            res.append([Za[12], Za[13] - self.pr.dpsi0, Zb[12] - a.psi_T, Zb[13] - a.dpsi_T])
        if self.pr.free_time:
            res.append([self.hamiltonian(Zb)])
        return np.concatenate(res)

    def bc_jac(self, Za, Zb, p=None):
        n, k = self.n, int(self.pr.free_time)
        Ja = np.zeros((n + k, n))
        Jb = np.zeros((n + k, n))
        Ja[0:6, 0:6] = np.eye(6)
        Jb[6:12, 0:6] = np.eye(6)
        if self.att:
            Ja[12, 12] = Ja[13, 13] = 1.0
            Jb[14, 12] = Jb[15, 13] = 1.0
        if k:
            Jb[n] = self.hamiltonian_grad(Zb)
            return Ja, Jb, np.zeros((n + k, 1))
        return Ja, Jb


# --- closed form, defaults and guesses ------------------------------------------------


def _quintic_coefs(boundary: StanceBoundary, T: float) -> np.ndarray:
    """Coefficients (6, 2) of the min-jerk quintic of [l, γ]."""
    start = boundary.start.reshape(3, 2)
    end = boundary.end.reshape(3, 2)
    return quintic_coefficients(start, end, T)


def min_jerk_cost(boundary: StanceBoundary, T, weights) -> np.ndarray:
    """J*(T) = Σ W_i ∫ y⃛_i² dt of the closed form (ρ_u = 0), m²/s⁵; vectorised over T."""
    T = np.asarray(T, dtype=float)
    c = _quintic_coefs(boundary, T[..., None] if T.ndim else T)
    per = quintic_jerk_cost(c, T[..., None] if T.ndim else T)
    return per @ np.asarray(weights)


def jerk_cost_polynomial(boundary: StanceBoundary, weights) -> np.ndarray:
    """Coefficients p_0..p_4 (ascending) with J*(T) = (Σ_i p_i T^i) / T⁵, for ρ_u = 0.

    In normalised time the quintic's coefficients are quadratic in T (velocities scale by
    T, accelerations by T²), so T⁵·J* is an exact quartic in T.
    """
    total = np.zeros(5)
    start, end = boundary.start.reshape(3, 2), boundary.end.reshape(3, 2)
    for i, w in enumerate(np.asarray(weights, dtype=float)):
        (p0, v0, a0), (p1, v1, a1) = start[:, i], end[:, i]
        d = p1 - p0
        c3 = np.array([10 * d, -6 * v0 - 4 * v1, -(3 * a0 - a1) / 2])
        c4 = np.array([-15 * d, 8 * v0 + 7 * v1, (3 * a0 - 2 * a1) / 2])
        c5 = np.array([6 * d, -3 * (v0 + v1), -(a0 - a1) / 2])
        A, B, C = 6 * c3, 24 * c4, 60 * c5

        def mul(x, y):
            out = np.zeros(5)
            prod = np.convolve(x, y)  # ascending coefficients, no trimming
            out[: prod.size] = prod
            return out

        integral = (
            mul(A, A) + mul(A, B) + (mul(B, B) + 2 * mul(A, C)) / 3 + mul(B, C) / 2 + mul(C, C) / 5
        )
        total += w * integral
    return total


def optimal_free_time(boundary: StanceBoundary, rho_t: float, weights) -> float:
    """T* of the pure min-jerk free-time problem, s: the minimiser of J*(T) + ρ_t·T.

    With T⁵J* = Σ p_i T^i (:func:`jerk_cost_polynomial`), stationarity −dJ*/dT = ρ_t is
    the sextic ρ_t T⁶ + Σ (i − 5) p_i T^i = 0; T* is its positive real root of least total
    cost.

    Raises
    ------
    IllPosedProblemError
        If no positive stationary point exists.
    """
    rho_t = check_positive("rho_t", rho_t)
    p = jerk_cost_polynomial(boundary, weights)
    q = np.zeros(7)
    q[:5] = (np.arange(5) - 5) * p
    q[6] = rho_t
    roots = np.polynomial.polynomial.polyroots(q)
    real = roots.real[(np.abs(roots.imag) <= 1e-9 * np.abs(roots)) & (roots.real > 0)]
    if real.size == 0:
        raise IllPosedProblemError("cost.rho_t", rho_t, "admits no finite stationary stance time")
    total = np.polynomial.polynomial.polyval(real, p) / real**5 + rho_t * real
    return float(real[np.argmin(total)])


def passive_stance_time(boundary: StanceBoundary, params: HopperParams) -> float:
    """Duration of an unactuated stance (spring and damper only) from the touchdown state, s.

    Integrates the stance EOM with F = k(l0 − l) − c l̇ and τ = 0 until the leg is back at
    l0. It gives T_nom, the nominal stance time behind the default ρ_t (the free-time
    seed comes from :func:`optimal_free_time`). Falls back to π√(m/k) if the leg never
    re-extends within 5 half-periods.
    """
    from .dynamics import stance_rhs  # local: dynamics imports nothing from here

    y0 = boundary.start[:4]
    T_half = params.stance_half_period

    def leg_back(t, x):
        return x[0] - params.l0 if t > _EVENT_ARM_TIME else -1.0

    leg_back.terminal, leg_back.direction = True, 1

    sol = solve_ivp(
        lambda t, x: stance_rhs(x, np.zeros(2), params),
        (0.0, _PASSIVE_HORIZON * T_half),
        y0,
        events=leg_back,
        rtol=1e-9,
        atol=1e-12,
    )
    if sol.t_events[0].size:
        return float(sol.t_events[0][0])
    return T_half


@lru_cache(maxsize=64)
def _nominal(params: HopperParams, gait: GaitTarget) -> tuple[StanceBoundary, float]:
    b = stance_boundary(nominal_touchdown(params, gait), params, gait)
    return b, passive_stance_time(b, params)


def default_rho_t(
    params: HopperParams, cost: StanceCost | None = None, gait: GaitTarget | None = None
) -> float:
    """Default time cost ρ_t = −dJ*/dT of the nominal min-jerk stance at T_nom, m²/s⁶.

    T_nom is the passive-spring stance time of the nominal hop (0.2638 s at the defaults),
    so a pure min-jerk free-time solve of the nominal hop lands on T* = T_nom: 3.40e5 at
    the defaults. It depends on the parameters, the cost's jerk weights and the default
    gait only (not on ρ_u or ρ_t), so that every problem of a library shares one cost.
    """
    W = (cost or StanceCost()).jerk_weights(params)
    return _default_rho_t(params, tuple(W), gait or GaitTarget())


@lru_cache(maxsize=64)
def _default_rho_t(params: HopperParams, W: tuple[float, float], gait: GaitTarget) -> float:
    b, T_nom = _nominal(params, gait)
    h = _FD_STEP * T_nom
    return float(-(min_jerk_cost(b, T_nom + h, W) - min_jerk_cost(b, T_nom - h, W)) / (2 * h))


def nominal_stance_time(params: HopperParams, gait: GaitTarget | None = None) -> float:
    """T_nom, the passive stance time of the nominal hop, s."""
    return _nominal(params, gait or GaitTarget())[1]


def closed_form_stance(
    boundary: StanceBoundary, T: float, params: HopperParams, dpsi0: float = 0.0, psi0: float = 0.0
) -> Trajectory:
    """The exact ρ_u = 0, fixed-T stance optimum as a :class:`Trajectory`.

    The flat outputs are exact (a quintic Hermite reproduces a quintic); ψ is tabulated
    on :data:`CLOSED_FORM_NODES` nodes by Gauss–Legendre double integration.
    """
    T = check_positive("T", T)
    coef = _quintic_coefs(boundary, T)
    s = np.linspace(0.0, 1.0, CLOSED_FORM_NODES)
    flat_s = quintic_eval(coef[..., None], s, order=3).transpose(1, 0, 2)  # (2, 4, n)

    def flat(x):
        return quintic_eval(coef[..., None], np.atleast_1d(x), order=3).transpose(1, 0, 2)

    psi = integrate_attitude(flat, s, T, "stance", params, dpsi0)
    return Trajectory(SampledBackend(s, flat_s[:, :3], psi), T, params, "stance", psi0)


def _closed_form_guess(problem: StanceProblem, T: float):
    """``guess(s) -> Z``: states and consistent costates of the closed-form quintic at T."""
    coef = _quintic_coefs(problem.boundary, T)
    costates = [quintic_costates(coef[:, i, None], T, problem.weights[i]) for i in range(2)]

    def flat(x):
        return quintic_eval(coef[..., None], np.atleast_1d(x), order=3).transpose(1, 0, 2)

    def guess(s):
        d = flat(s).transpose(1, 0, 2)  # (4, 2, n) s-derivatives
        y = (d[:3] / T ** np.arange(3)[:, None, None]).reshape(6, -1)
        P = np.stack([c(s) for c in costates], axis=1).reshape(6, -1)
        Z = np.concatenate([y, P])
        if problem.attitude is not None:
            psi = integrate_attitude(flat, s, T, "stance", problem.params, problem.dpsi0)
            Z = np.concatenate([Z, psi[0:1], psi[1:2] / T, np.zeros((2, s.size))])
        return Z

    return guess


def _mesh_guess(mesh, problem: StanceProblem):
    """``guess(s) -> Z`` from a warm start's (nodes, Z, T), projected onto this problem."""
    x, Z, _ = mesh
    n = 16 if problem.attitude is not None else 12
    if Z.shape[0] > n:
        Z = Z[:n]
    elif Z.shape[0] < n:
        Z = np.concatenate([Z, np.zeros((n - Z.shape[0], Z.shape[1]))])
    if x.size == Z.shape[1] and np.allclose(x, cgl_nodes(x.size - 1)):
        interp = ChebyshevInterpolant(Z)
        return interp
    return lambda s: np.stack([np.interp(s, x, z) for z in Z])


# --- the solve ------------------------------------------------------------------------


def _cost_integral(sys: _Stance, sol, nodes, T: float) -> float:
    """J = ∫ (wᵀWw + ρ_u e + ρ_t) dt by 5-point Gauss–Legendre on each mesh interval."""
    x = nodes
    h = np.diff(x)
    sig = (x[:-1, None] + h[:, None] * _GL_X[None, :]).ravel()
    Z = sol(sig)
    P_acc = Z[10:12]
    L = 0.25 * np.sum(sys.winv[:, None] * P_acc**2, axis=0) + sys.rho_t
    if sys.rho_u:
        L = L + sys.rho_u * effort(Z[:6], sys.p)
    return float(T * np.sum(h * (L.reshape(h.size, -1) @ _GL_W)))


@dataclass
class _Raw:
    status: int
    message: str
    sol: object  # callable s -> Z
    nodes: np.ndarray
    Z: np.ndarray
    T: float
    niter: int
    max_residual: float
    bc_residual: float
    method: str  # the solver that produced it: "collocation" or "solve_bvp"


def _bc_split(problem: StanceProblem):
    b = problem.boundary
    left_i, left_v = list(range(6)), list(b.start)
    right_i, right_v = list(range(6)), list(b.end)
    if problem.attitude is not None:
        left_i += [12, 13]
        left_v += [0.0, problem.dpsi0]
        right_i += [12, 13]
        right_v += [problem.attitude.psi_T, problem.attitude.dpsi_T]
    return (np.array(left_i), np.array(left_v)), (np.array(right_i), np.array(right_v))


def _solve_once(
    problem: StanceProblem,
    options: SolverOptions,
    guess,
    T0: float,
    deadline: float,
    min_degree: int = 0,
) -> _Raw:
    sys = _Stance(problem, deadline)
    # The attitude-augmented discretisation is too ill-conditioned for collocation's dense
    # Newton (equilibrated condition number ~1e12 against ~1e8 without it), so the
    # augmented problem always goes to solve_bvp.
    if options.method == "collocation" and problem.attitude is None:
        left, right = _bc_split(problem)
        terminal = (sys.hamiltonian, sys.hamiltonian_grad) if problem.free_time else None
        r = solve_collocation(
            sys.physical_rhs,
            sys.physical_jac,
            left,
            right,
            guess,
            T0,
            problem.free_time,
            terminal,
            tol=options.tol,
            deadline=deadline,
            degrees=tuple(d for d in DEGREES if d >= min_degree) or DEGREES[-1:],
        )
        msg = {0: "converged", 1: "polynomial degree limit reached"}.get(r.status, r.message)
        return _Raw(
            r.status,
            f"collocation: {msg} ({r.message})",
            r.interpolant,
            r.nodes,
            r.Z,
            r.T,
            r.niter,
            r.residual,
            r.bc_residual,
            "collocation",
        )
    s = np.linspace(0.0, 1.0, _INITIAL_MESH)
    kw = dict(
        fun_jac=sys.fun_jac,
        bc_jac=sys.bc_jac,
        tol=options.tol,
        bc_tol=options.tol,
        max_nodes=int(options.max_nodes),
    )
    if problem.free_time:
        sol = solve_bvp(sys.fun, sys.bc, s, guess(s), p=np.array([T0]), **kw)
        T = float(sol.p[0])
    else:
        sol = solve_bvp(sys.fun, sys.bc, s, guess(s), **kw)
        T = float(problem.T)
    res = float(np.max(sol.rms_residuals)) if sol.rms_residuals.size else math.nan
    bc_res = float(np.max(np.abs(sys.bc(sol.y[:, 0], sol.y[:, -1], sol.p))))
    return _Raw(
        sol.status,
        f"solve_bvp: {sol.message}",
        sol.sol,
        sol.x,
        sol.y,
        T,
        sol.niter,
        res,
        bc_res,
        "solve_bvp",
    )


def _exact_seed(problem: StanceProblem):
    """Guess and T of the exact ρ_u = 0 optimum (closed form, analytic free-time T*)."""
    if problem.free_time:
        T0 = optimal_free_time(problem.boundary, problem.rho_t, problem.weights)
    else:
        T0 = problem.T
    return _closed_form_guess(problem, T0), T0


def _with_attitude_states(raw: _Raw, problem: StanceProblem):
    """Guess for the augmented problem from an unaugmented solution: its own ψ, zero costates."""
    backend = SplineBackend(
        raw.sol, raw.T, problem.weights, raw.nodes, False, "stance", problem.params, problem.dpsi0
    )

    def guess(s):
        s = np.atleast_1d(s)
        att = backend.attitude(s)
        Z = raw.sol(s)[:12]
        return np.concatenate([Z, att[0:1], att[1:2] / raw.T, np.zeros((2, s.size))])

    free_end = backend.attitude(np.array([1.0]))[:, 0] * np.array([1.0, 1.0 / raw.T])
    return guess, free_end


def _solve_with_homotopy(problem, options, warm_start, deadline):
    """Direct solve from the best guess; on failure, a continuation path from the exact optimum.

    The path first raises ρ_u from 0 (the closed form is exact there) on the problem
    without attitude terms, then moves the terminal attitude from where the body would
    end up by itself (where the attitude costates are exactly zero) to the target.
    """
    if warm_start is not None and warm_start.mesh is not None:
        guess = _mesh_guess(warm_start.mesh, problem)
        T0 = warm_start.duration if problem.free_time else problem.T
        min_degree = guess.N if isinstance(guess, ChebyshevInterpolant) else 0
    else:
        (guess, T0), min_degree = _exact_seed(problem), 0
    seed = "warm" if warm_start is not None and warm_start.mesh is not None else "exact"
    raw = _solve_once(problem, options, guess, T0, deadline, min_degree)
    iters = raw.niter
    if raw.status != 0 and seed == "warm":
        # A poor neighbour: start again from the exact optimum before walking a path.
        guess, T0 = _exact_seed(problem)
        raw = _solve_once(problem, options, guess, T0, deadline)
        iters += raw.niter
        seed = "exact"
    if raw.status == 0 or (problem.cost.rho_u == 0 and problem.attitude is None):
        return raw, iters, seed
    fixed_rho_t = problem.rho_t if problem.free_time else problem.cost.rho_t
    base = replace(problem, attitude=None, cost=replace(problem.cost, rho_t=fixed_rho_t))
    guess, T0 = _exact_seed(base)
    fracs = _RHO_U_STEPS if problem.cost.rho_u > 0 else (0.0,)
    for frac in fracs:
        sub = replace(base, cost=replace(base.cost, rho_u=frac * problem.cost.rho_u))
        raw = _solve_once(sub, options, guess, T0, deadline)
        iters += raw.niter
        if raw.status != 0:
            return raw, iters, "homotopy"
        guess, T0 = raw.sol, raw.T
    if problem.attitude is None:
        return raw, iters, "homotopy"
    guess, free_end = _with_attitude_states(raw, problem)
    goal = np.array([problem.attitude.psi_T, problem.attitude.dpsi_T])
    for lam in _ATTITUDE_STEPS:
        psi_T, dpsi_T = free_end + lam * (goal - free_end)
        sub = replace(problem, attitude=AttitudeTarget(psi_T, dpsi_T))
        raw = _solve_once(sub, options, guess, T0, deadline)
        iters += raw.niter
        if raw.status != 0:
            return raw, iters, "homotopy"
        guess, T0 = raw.sol, raw.T
    return raw, iters, "homotopy"


def solve_stance(
    problem: StanceProblem,
    options: SolverOptions | None = None,
    warm_start: StanceSolution | None = None,
) -> StanceSolution:
    """Solve one stance BVP.

    ``options.method`` picks Chebyshev collocation with Newton (``"collocation"``, the
    default) or ``scipy.integrate.solve_bvp`` with analytic Jacobians (``"solve_bvp"``,
    the reference). The initial guess is, in order of preference: ``warm_start``'s
    converged nodes; the exact ρ_u = 0 optimum (closed-form quintic at the fixed T, or at
    the analytic free-time T* for ρ_t). For ρ_u > 0, a failed direct solve is retried by
    continuation in ρ_u from that exact optimum.

    Parameters
    ----------
    problem : StanceProblem
    options : SolverOptions, optional
    warm_start : StanceSolution, optional
        A converged solution of a neighbouring problem.

    Returns
    -------
    StanceSolution
        Always returned; check ``success``. Exceptions inside the solve (including the
        time limit) become a failed status with the message.
    """
    options = options or SolverOptions()
    t0 = time.perf_counter()
    deadline = t0 + options.time_limit
    p = problem.params
    window = (T_WINDOW[0] * p.stance_half_period, T_WINDOW[1] * p.stance_half_period)
    try:
        raw, iters, seed = _solve_with_homotopy(problem, options, warm_start, deadline)
        if raw.status != 0 and raw.method == "collocation":
            first = raw.message
            fallback = replace(options, method="solve_bvp")
            raw, more, seed = _solve_with_homotopy(problem, fallback, None, deadline)
            iters += more
            raw.message = f"{first}; fell back to {raw.message}"
        method = raw.method
    except SolveTimeout as exc:
        return StanceSolution(SolveStatus.TIMEOUT, str(exc), solve_time=time.perf_counter() - t0)
    except (np.linalg.LinAlgError, ValueError, FloatingPointError, OverflowError) as exc:
        return StanceSolution(
            SolveStatus.ERROR, f"{type(exc).__name__}: {exc}", solve_time=time.perf_counter() - t0
        )

    T = raw.T
    sys = _Stance(problem, np.inf)
    out = StanceSolution(
        status=SolveStatus(raw.status),
        message=raw.message,
        max_residual=raw.max_residual,
        bc_residual=raw.bc_residual,
        duration=T,
        iterations=int(iters),
        branch="fixed"
        if not problem.free_time
        else ("primary" if window[0] <= T <= window[1] else "outside-window"),
        n_nodes=int(raw.nodes.size),
        seed=seed,
        method=method,
    )
    if out.status == SolveStatus.CONVERGED and not (
        np.all(np.isfinite(raw.Z)) and np.isfinite(T) and T > 0
    ):
        out.status, out.message = (
            SolveStatus.NONFINITE,
            "solution contains non-finite values or T <= 0",
        )
    if out.status == SolveStatus.CONVERGED and out.branch == "outside-window":
        out.status = SolveStatus.OUTSIDE_WINDOW
        out.message = (
            f"free time T = {T:.4g} s converged outside the window "
            f"[{window[0]:.3g}, {window[1]:.3g}] s"
        )
    if out.status == SolveStatus.CONVERGED:
        out.cost = _cost_integral(sys, raw.sol, raw.nodes, T)
        backend = SplineBackend(
            raw.sol,
            T,
            problem.weights,
            raw.nodes,
            problem.attitude is not None,
            "stance",
            p,
            problem.dpsi0,
        )
        out.trajectory = Trajectory(backend, T, p, "stance")
        out.mesh = (raw.nodes, raw.Z, T)
    out.solve_time = time.perf_counter() - t0
    return out
