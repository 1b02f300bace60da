"""The minimum-jerk two-point BVP of the paper (Sec. III-B), made well-posed.

State per flat output: [y, ẏ, ÿ]; input: the jerk w. With the cost

    J = ∫₀ᵀ (wᵀ W w + ρ_u·e(y) + ρ_t) dt,

the Hamiltonian H = wᵀWw + ρ_u e + ρ_t + Pᵀ(Ay + Bw) gives w = −W⁻¹BᵀP/2 and
Ṗ = −AᵀP − ρ_u ∇_y e. Stance is the 12-ODE problem (16 with the attitude terms), solved
in normalised time s = t/T; with a free final time, T is an unknown parameter and
H(T) = 0 closes the system. Flight at a fixed time is the 6-ODE problem for γ alone,
which is linear-quadratic: :mod:`trajlib.planning.flight` gives its exact closed form, and
:func:`solve_flight_bvp` here is that closed form's test.

Corrections of the paper (docs/conventions.md): with ρ_u = 0 the free-time problem has
no finite optimum (J*(T) falls for ever), so a free T needs ρ_t > 0; the default ρ_t is
−dJ*/dT of the nominal stance at T_nom.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
from scipy.integrate import solve_bvp

from ..model.errors import SolveTimeout
from ..model.flatness import effort
from .collocation import DEGREES, ChebyshevInterpolant, cgl_nodes, solve_collocation
from .hamiltonian import StanceSystem
from .quintic import quintic_costates, quintic_eval
from .stance_problem import (
    _ATTITUDE_STEPS,
    _INITIAL_MESH,
    _RHO_U_STEPS,
    T_WINDOW,
    AttitudeTarget,
    SolverOptions,
    SolveStatus,
    StanceProblem,
    StanceSolution,
)
from .stance_time import (
    _quintic_coefs,
    closed_form_stance,
    default_rho_t,
    optimal_free_time,
    passive_stance_time,
)
from .trajectory import _GL_W, _GL_X, SplineBackend, Trajectory, integrate_attitude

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


# --- initial guesses ----------------------------------------------------------------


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


def _cost_integral(sys: StanceSystem, sol, nodes, T: float) -> float:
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
    sys = StanceSystem(problem, deadline)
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
    sys = StanceSystem(problem, np.inf)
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
