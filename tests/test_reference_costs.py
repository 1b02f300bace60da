"""Reported stance costs against independent references (issue 14).

The cost is J = ∫₀ᵀ (wᵀ W w + ρ_u·e + ρ_t) dt with W = diag(w_l, w_γ·l0²) and
e = a1² + a2², a1 = u1 − (k/m)(l0 − l) + (c/m) l̇, a2 = u2/l0 (docs/conventions.md).
Nothing here calls trajlib's cost routines: the references are a hand-solved quintic
integrated with scipy's quad, and a re-integration of the returned trajectory.
"""

import numpy as np
import pytest
from scipy.integrate import quad, simpson
from scipy.optimize import minimize_scalar

import trajlib as tl

METHODS = ("collocation", "solve_bvp")
TOL = {"collocation": 1e-8, "solve_bvp": 1e-6}  # solve_bvp at 1e-8 takes over 10 s


def _quintic_jerk_cost(start, end, T):
    """∫₀ᵀ p⃛² dt of the quintic meeting (p, ṗ, p̈) at both ends: 6×6 solve, then quad."""
    rows = []
    for t in (0.0, T):
        rows.append([t**k for k in range(6)])
        rows.append([k * t ** (k - 1) if k >= 1 else 0.0 for k in range(6)])
        rows.append([k * (k - 1) * t ** (k - 2) if k >= 2 else 0.0 for k in range(6)])
    a = np.linalg.solve(np.array(rows), np.array([*start, *end], dtype=float))
    val, _ = quad(lambda t: (6 * a[3] + 24 * a[4] * t + 60 * a[5] * t**2) ** 2, 0.0, T)
    return val


def _min_jerk_total(boundary, params, T):
    """J*(T) of both flat outputs with W = diag(1, l0²)."""
    start, end = boundary.start.reshape(3, 2), boundary.end.reshape(3, 2)
    weights = (1.0, params.l0**2)
    return sum(w * _quintic_jerk_cost(start[:, i], end[:, i], T) for i, w in enumerate(weights))


@pytest.fixture(scope="module")
def window(params):
    T_half = np.pi * np.sqrt(params.m / params.k)
    return 0.3 * T_half, 2.5 * T_half


@pytest.mark.parametrize("rho_t", [2e5, 5e5])
@pytest.mark.parametrize("method", METHODS)
def test_free_time_min_jerk_cost_is_closed_form(params, nominal, window, rho_t, method):
    """ρ_u = 0, free T: cost = J*(T*) + ρ_t·T*, with T* from minimize_scalar on own J(T)."""
    ref = minimize_scalar(
        lambda T: _min_jerk_total(nominal, params, T) + rho_t * T,
        bounds=window,
        method="bounded",
        options={"xatol": 1e-10},
    )
    T_star = ref.x
    assert window[0] + 1e-3 < T_star < window[1] - 1e-3  # an interior minimum
    pr = tl.StanceProblem(nominal, params, tl.StanceCost(rho_t=rho_t))
    sol = tl.solve_stance(pr, tl.SolverOptions(tol=TOL[method], method=method))
    assert sol.success, sol.message
    assert sol.method == method
    assert sol.duration == pytest.approx(T_star, rel=1e-6)
    expected = _min_jerk_total(nominal, params, T_star) + rho_t * T_star
    assert sol.cost == pytest.approx(expected, rel=1e-8)
    # The time term is a sizeable part of the total, so dropping it cannot hide.
    assert rho_t * T_star > 0.1 * expected


def _reintegrated_cost(traj, params, rho_u, rho_t, n=4001):
    """∫ (W j² + ρ_u e + ρ_t) dt on a uniform grid (Simpson).

    The jerk is the finite-difference derivative of the sampled acceleration; the effort
    uses the u1, u2 the trajectory reports.
    """
    t = traj.uniform_times(n)
    ch = traj.evaluate(t, ("l", "dl", "ddl", "ddgamma", "u1", "u2"))
    jl = np.gradient(ch["ddl"], t, edge_order=2)
    jg = np.gradient(ch["ddgamma"], t, edge_order=2)
    a1 = ch["u1"] - params.k / params.m * (params.l0 - ch["l"]) + params.c / params.m * ch["dl"]
    a2 = ch["u2"] / params.l0
    L = jl**2 + params.l0**2 * jg**2 + rho_u * (a1**2 + a2**2) + rho_t
    return float(simpson(L, x=t))


@pytest.mark.parametrize("T", [None, 0.26])
@pytest.mark.parametrize("method", METHODS)
def test_effort_weighted_cost_matches_reintegration(any_hopper, T, method):
    """ρ_u > 0: cost = re-integration of the integrand along the returned trajectory, on the
    default hopper and on one with no unit parameters."""
    rho_u, rho_t = 1e4, 3e5
    params = any_hopper
    nominal = tl.stance_boundary(tl.nominal_touchdown(params), params)
    pr = tl.StanceProblem(nominal, params, tl.StanceCost(rho_u=rho_u, rho_t=rho_t), T=T)
    opts = tl.SolverOptions(tol=TOL[method], method=method, max_nodes=20000)
    sol = tl.solve_stance(pr, opts)
    assert sol.success, sol.message
    assert sol.method == method
    used_rho_t = rho_t if T is None else 0.0  # the time cost applies to a free T only
    ref = _reintegrated_cost(sol.trajectory, params, rho_u, used_rho_t)
    assert sol.cost == pytest.approx(ref, rel=1e-6)  # measured 2.5e-8 (collocation and solve_bvp)
    # Each term matters at this tolerance: the effort term alone is far above it.
    no_effort = _reintegrated_cost(sol.trajectory, params, 0.0, used_rho_t)
    assert abs(ref - no_effort) > 1e-2 * ref
