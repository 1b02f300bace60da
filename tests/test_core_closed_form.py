"""The BVP solvers against the exact closed-form quintic (ρ_u = 0, fixed T)."""

import numpy as np
import pytest

import trajlib as tl
from trajlib.planning import min_jerk_cost


def _quintic_flat(boundary, T, t):
    coef = tl.quintic_coefficients(boundary.start.reshape(3, 2), boundary.end.reshape(3, 2), T)
    d = tl.quintic_eval(coef[..., None], t / T, order=3)  # (4, 2, n)
    return d / T ** np.arange(4)[:, None, None]


def test_quintic_cost_matches_notes_formula():
    # l0 = 1, γ0 = 0.2, l̇ = ∓1: J*(T) = 48/T³ + 115.2/T⁵ (NOTES.md).
    b = tl.StanceBoundary(
        np.array([1, 0.2, -1, 0, 0, 0.0]), np.array([1, -0.2, 1, 0, 0, 0.0]), "paper"
    )
    for T in (0.3, 1.0, 2.5):
        assert min_jerk_cost(b, T, (1.0, 1.0)) == pytest.approx(48 / T**3 + 115.2 / T**5, rel=1e-12)


@pytest.mark.parametrize("method", ["collocation", "solve_bvp"])
def test_stance_bvp_matches_closed_form(params, nominal, method):
    T = 0.24
    # Warm-start from a different problem (the paper's conditions) so the solver must move.
    paper = tl.stance_boundary(tl.nominal_touchdown(params), params, convention="paper")
    opts = tl.SolverOptions(tol=1e-8, max_nodes=20000, method=method)
    seed = tl.solve_stance(tl.StanceProblem(paper, params, T=T), opts)
    sol = tl.solve_stance(tl.StanceProblem(nominal, params, T=T), opts, warm_start=seed)
    assert sol.success, sol.message
    assert sol.method == method and sol.seed == "warm"  # no silent fallback or restart
    t = np.linspace(0, T, 257)
    ref = _quintic_flat(nominal, T, t)
    got = sol.trajectory.flat(t).transpose(1, 0, 2)
    scale = np.max(np.abs(ref), axis=(1, 2), keepdims=True)
    assert np.max(np.abs(got[:3] - ref[:3]) / scale[:3]) < 1e-8
    ends = sol.trajectory.flat(np.array([0.0, T]))[:, :3]  # (2, 3, 2)
    Y = ends.transpose(1, 0, 2).reshape(6, 2)
    np.testing.assert_allclose(Y[:, 0], nominal.start, atol=1e-8)
    np.testing.assert_allclose(Y[:, 1], nominal.end, atol=1e-8)
    assert sol.cost == pytest.approx(
        float(min_jerk_cost(nominal, T, (1.0, params.l0**2))), rel=1e-8
    )


def test_flight_bvp_matches_closed_form(params):
    lo = tl.LiftoffState(gamma=-0.09, dgamma=-0.36, dx=0.4, dy=2.43)
    plan = tl.plan_flight(lo, 0.1, params)
    T = plan.duration
    start, end = [lo.gamma, lo.dgamma, 0.0], [0.1, plan.dgamma_td, 0.0]
    sol = tl.solve_flight_bvp(start, end, T, tol=1e-10)
    assert sol.status == 0
    s = np.linspace(0, 1, 301)
    g = plan.trajectory.flat(s * T)[1]
    np.testing.assert_allclose(sol.sol(s)[0], g[0], atol=1e-8)
    np.testing.assert_allclose(sol.sol(s)[1], g[1], atol=1e-8 * 10)
    np.testing.assert_allclose(sol.y[:3, 0], start, atol=1e-8)
    np.testing.assert_allclose(sol.y[:3, -1], end, atol=1e-8)
    # The plan itself meets its boundary conditions exactly.
    ch = plan.trajectory.evaluate([0.0, T], ("gamma", "dgamma", "ddgamma", "tau"))
    np.testing.assert_allclose(ch["gamma"], [lo.gamma, 0.1], atol=1e-12)
    np.testing.assert_allclose(ch["dgamma"], [lo.dgamma, plan.dgamma_td], atol=1e-10)
    np.testing.assert_allclose(ch["tau"], [0.0, 0.0], atol=1e-10)


def test_flight_time_is_exact_projectile(params):
    lo = tl.LiftoffState(gamma=-0.09, dgamma=0.0, dx=0.4, dy=2.43)
    plan = tl.plan_flight(lo, 0.12, params)
    T = plan.duration
    y = params.l0 * np.cos(lo.gamma) + lo.dy * T - params.g * T**2 / 2
    assert y == pytest.approx(params.l0 * np.cos(0.12), abs=1e-12)
    assert plan.touchdown.dy == pytest.approx(lo.dy - params.g * T, abs=1e-12)
    # The arriving rate is the kinematic one: l·γ̇ = −(ẋ cos γ + ẏ sin γ).
    g = 0.12
    expect = -(lo.dx * np.cos(g) + plan.touchdown.dy * np.sin(g)) / params.l0
    assert plan.dgamma_td == pytest.approx(expect, rel=1e-12)


def test_vectorised_closed_form_matches_scalar():
    rng = np.random.default_rng(1)
    start, end = rng.normal(size=(3, 1000)), rng.normal(size=(3, 1000))
    T = rng.uniform(0.1, 1.0, 1000)
    coef = tl.quintic_coefficients(start, end, T)
    for i in (0, 17, 999):
        c = tl.quintic_coefficients(start[:, i], end[:, i], T[i])
        np.testing.assert_allclose(coef[:, i], c, rtol=1e-13)
        d0 = tl.quintic_eval(c, 0.0, 2) / T[i] ** np.arange(3)
        d1 = tl.quintic_eval(c, 1.0, 2) / T[i] ** np.arange(3)
        np.testing.assert_allclose(d0, start[:, i], atol=1e-10)
        np.testing.assert_allclose(d1, end[:, i], atol=1e-10)


def test_flight_planned_from_apex_lands_at_the_same_time(params):
    lo = tl.LiftoffState(gamma=-0.09, dgamma=0.0, dx=0.4, dy=2.43)
    whole = tl.plan_flight(lo, 0.1, params)
    t_apex = lo.dy / params.g
    y_apex = params.l0 * np.cos(lo.gamma) + lo.dy**2 / (2 * params.g)
    apex = tl.LiftoffState(gamma=-0.05, dgamma=0.0, dx=0.4, dy=0.0, y=y_apex)
    rest = tl.plan_flight(apex, 0.1, params)
    assert rest.duration == pytest.approx(whole.duration - t_apex, abs=1e-12)
    assert rest.touchdown.dy == pytest.approx(whole.touchdown.dy, abs=1e-12)
    assert rest.dgamma_td == pytest.approx(whole.dgamma_td, abs=1e-12)
