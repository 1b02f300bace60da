"""Flatness maps, forward integration, consistent boundary conditions, attitude."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import trajlib as tl
from trajlib.model.flatness import effort, effort_gradient, effort_hessian, u2_gradient, u2_hessian


def test_coordinates_round_trip():
    rng = np.random.default_rng(0)
    l, g = rng.uniform(0.2, 0.5, 50), rng.uniform(-1, 1, 50)
    dl, dg = rng.normal(size=50), rng.normal(size=50)
    back = tl.cartesian_to_polar(*tl.polar_to_cartesian(l, g, dl, dg))
    for a, b in zip(back, (l, g, dl, dg), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_flatness_forward_reverse_round_trip(params):
    rng = np.random.default_rng(2)
    Y = np.stack([rng.uniform(0.3, 0.5, 40), rng.uniform(-0.5, 0.5, 40), *rng.normal(size=(4, 40))])
    u1, u2 = tl.stance_inputs(Y, params)
    ddl, ddg = tl.stance_accelerations(Y[0], Y[1], Y[2], Y[3], u1, u2, params)
    np.testing.assert_allclose(ddl, Y[4], atol=1e-12)
    np.testing.assert_allclose(ddg, Y[5], atol=1e-12)


@pytest.mark.parametrize(
    ("fun", "grad"),
    [(effort, effort_gradient), (lambda Y, p: tl.stance_inputs(Y, p)[1], u2_gradient)],
)
def test_gradients_match_finite_differences(any_hopper, fun, grad):
    params = any_hopper
    rng = np.random.default_rng(3)
    Y = np.array([0.4, 0.1, -1.0, 0.3, 2.0, -4.0]) + 0.05 * rng.normal(size=6)
    g = grad(Y, params)
    for k in range(6):
        h = 1e-6 * (1 + abs(Y[k]))
        e = np.zeros(6)
        e[k] = h
        fd = (fun(Y + e, params) - fun(Y - e, params)) / (2 * h)
        assert g[k] == pytest.approx(fd, rel=1e-6, abs=1e-6)


@pytest.mark.parametrize(
    ("grad", "hess"), [(effort_gradient, effort_hessian), (u2_gradient, u2_hessian)]
)
def test_hessians_match_finite_differences(any_hopper, grad, hess):
    params = any_hopper
    Y = np.array([0.41, 0.12, -1.1, 0.33, 2.2, -3.9])
    H = hess(Y, params)
    for k in range(6):
        h = 1e-6 * (1 + abs(Y[k]))
        e = np.zeros(6)
        e[k] = h
        fd = (grad(Y + e, params) - grad(Y - e, params)) / (2 * h)
        np.testing.assert_allclose(H[:, k], fd, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("phase", ["stance", "flight"])
def test_input_rate_is_the_time_derivative_of_u2(any_hopper, phase):
    """Reference: a central difference in time of u2 along a cubic-in-time flat trajectory."""
    p = any_hopper
    c = np.array([[0.45, -0.8, 1.5, 3.0], [0.1, 0.4, -2.0, 7.0]])  # l(t), γ(t) coefficients

    def flat(t):
        d = [np.polynomial.polynomial.polyder(ci) for ci in c]
        dd = [np.polynomial.polynomial.polyder(di) for di in d]
        ev = np.polynomial.polynomial.polyval
        Y = np.array(
            [ev(t, c[0]), ev(t, c[1]), ev(t, d[0]), ev(t, d[1]), ev(t, dd[0]), ev(t, dd[1])]
        )
        if phase == "flight":
            Y[0], Y[2], Y[4] = p.l0, 0.0, 0.0
        return Y, np.array([6 * c[0, 3], 6 * c[1, 3]])

    t, h = 0.07, 1e-6
    Y, jerk = flat(t)
    fd = (
        tl.phase_inputs(phase, flat(t + h)[0], p)[1] - tl.phase_inputs(phase, flat(t - h)[0], p)[1]
    ) / (2 * h)
    from trajlib.model.flatness import phase_input_rate

    assert phase_input_rate(phase, Y, jerk, p) == pytest.approx(fd, rel=1e-7)


def test_forward_integration_reproduces_flat_trajectory(params, nominal):
    sol = tl.solve_stance(tl.StanceProblem(nominal, params, tl.StanceCost(rho_u=1e4)))
    assert sol.success, sol.message
    traj = sol.trajectory

    def rhs(t, x):
        ch = traj.evaluate(t, ("F_act", "tau"))
        return tl.stance_rhs(x, np.array([ch["F_act"][0], ch["tau"][0]]), params)

    T = traj.duration
    t = np.linspace(0, T, 51)
    ivp = solve_ivp(rhs, (0, T), nominal.start[:4], t_eval=t, rtol=1e-10, atol=1e-12)
    ch = traj.evaluate(t, ("l", "gamma"))
    np.testing.assert_allclose(ivp.y[0], ch["l"], atol=1e-6)
    np.testing.assert_allclose(ivp.y[1], ch["gamma"], atol=1e-6)


def test_consistent_conditions_have_zero_force_and_positive_normal_force(params, nominal):
    np.testing.assert_allclose(
        nominal.start[2:], [-2.46000686, -0.36425999, -9.70485225, -1.84094104], rtol=1e-6
    )
    for cost in (tl.StanceCost(), tl.StanceCost(rho_u=1e4)):
        sol = tl.solve_stance(tl.StanceProblem(nominal, params, cost))
        assert sol.success, sol.message
        traj = sol.trajectory
        ends = traj.evaluate([0.0, traj.duration], ("F", "tau", "grf_n"))
        np.testing.assert_allclose(ends["F"], 0.0, atol=1e-9)
        np.testing.assert_allclose(ends["tau"], 0.0, atol=1e-9)
        t = traj.uniform_times(401)[1:-1]
        assert np.min(traj("grf_n", t)) > 0
        report = tl.feasibility(traj)
        assert report.feasible, report


def test_paper_conditions_step_the_leg_force(params):
    b = tl.stance_boundary(tl.nominal_touchdown(params), params, convention="paper")
    traj = tl.closed_form_stance(b, 0.26, params)
    F0 = traj("F", 0.0)[0]
    assert F0 == pytest.approx(params.m * params.g * np.cos(b.start[1]), rel=1e-9)


def test_attitude_terms_meet_terminal_conditions(params, nominal):
    target = tl.AttitudeTarget(psi_T=-0.02, dpsi_T=0.05)
    pr = tl.StanceProblem(nominal, params, tl.StanceCost(rho_u=1e4), attitude=target, dpsi0=0.1)
    sol = tl.solve_stance(pr)
    assert sol.success, sol.message
    traj = sol.trajectory
    ch = traj.evaluate([0.0, traj.duration], ("psi", "dpsi"))
    assert ch["psi"][0] == pytest.approx(0.0, abs=1e-9)
    assert ch["dpsi"][0] == pytest.approx(0.1, abs=1e-9)
    assert ch["psi"][1] == pytest.approx(target.psi_T, abs=1e-6)
    assert ch["dpsi"][1] == pytest.approx(target.dpsi_T, abs=1e-6)
    # ψ from the solver states agrees with a direct double integral of −(m/I_b)·u2.
    t = np.linspace(0, traj.duration, 2001)
    acc = traj("ddpsi", t)
    rate = 0.1 + np.concatenate([[0], np.cumsum((acc[1:] + acc[:-1]) / 2 * np.diff(t))])
    psi = np.concatenate([[0], np.cumsum((rate[1:] + rate[:-1]) / 2 * np.diff(t))])
    assert psi[-1] == pytest.approx(target.psi_T, abs=1e-5)


def test_body_drift_without_attitude_terms(params, nominal):
    # NOTES.md: the plain plan changes ψ by about +0.002 rad per stance.
    sol = tl.solve_stance(tl.StanceProblem(nominal, params))
    psi_T = sol.trajectory("psi", sol.duration)[0]
    assert 0.001 < psi_T < 0.003


def test_flight_rotation_follows_angular_momentum(params):
    lo = tl.LiftoffState(gamma=-0.089, dgamma=-0.364, dx=0.4, dy=2.43)
    plan = tl.plan_flight(lo, 0.089, params, dpsi0=0.0)
    ch = plan.trajectory.evaluate([plan.duration], ("psi", "dpsi", "gamma", "dgamma"))
    # J_leg γ̇ + I_b ψ̇ is conserved, so ψ(T) = −(J_leg/I_b)(Δγ − γ̇_lo·T).
    expect = -params.J_leg / params.I_b * (ch["gamma"][0] - lo.gamma - lo.dgamma * plan.duration)
    assert ch["psi"][0] == pytest.approx(expect, abs=1e-9)
    assert ch["dpsi"][0] == pytest.approx(
        -params.J_leg / params.I_b * (ch["dgamma"][0] - lo.dgamma), abs=1e-9
    )
