"""The simulator's physics against closed forms and Newton's laws (issue 14).

The scalar fast path (trajlib.sim.phases) is already compared with the core functions
(trajlib.model); here both are compared with physics written out in the test, in the
conventions of docs/conventions.md: γ from the vertical, positive with the foot ahead;
CoM relative to the foot (−l sin γ, l cos γ); the ground's force on the foot is
F e_l + (τ/l) e_γ with e_l = (−sin γ, cos γ); I_b ψ̈ = −τ; in flight J_leg γ̈ = τ.
"""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import trajlib as tl
from trajlib.model.dynamics import passive_leg_force
from trajlib.sim.phases import (
    flight_derivative,
    mechanical_energy,
    stance_derivative,
    stance_forces,
)
from trajlib.sim.simulate import integrate_fixed

GAMMAS = (-0.3, 0.0, 0.2)


@pytest.fixture
def params(any_hopper):
    """Each test runs on the default hopper and on one with no unit parameters."""
    return any_hopper


LEG_FORCES = (-5.0, 0.0, 15.0)  # N, total leg force along the leg (positive extends)


def _static(l, gamma):
    """Stance state of a leg at rest: [l, γ, l̇ = 0, γ̇ = 0, ψ = 0, ψ̇ = 0, x_foot = 0]."""
    return [l, gamma, 0.0, 0.0, 0.0, 0.0, 0.0]


def _f_act(params, l, dl, F):
    """Actuator force that makes the total leg force F (the spring and damper by hand)."""
    return F - (params.k * (params.l0 - l) - params.c * dl)


@pytest.mark.parametrize("F", LEG_FORCES)
@pytest.mark.parametrize("gamma", GAMMAS)
def test_static_leg_ground_reaction_is_f_cos_and_minus_f_sin(params, gamma, F):
    """Reference: N = F cos γ, T = −F sin γ for a leg at rest with τ = 0."""
    l = 0.45
    x = _static(l, gamma)
    F_tot, N, T = stance_forces(x, (_f_act(params, l, 0.0, F), 0.0), params)
    assert F_tot == pytest.approx(F, abs=1e-12)
    assert N == pytest.approx(F * np.cos(gamma), abs=1e-12)
    assert T == pytest.approx(-F * np.sin(gamma), abs=1e-12)
    # Foot ahead (γ > 0) and pushing: the ground brakes.
    if gamma > 0 and F > 0:
        assert T < 0
    # The core function, vectorised, given the same input per unit mass.
    Y = np.array([[l, l], [gamma, gamma], [0, 0], [0, 0], [0, 0], [0, 0]], dtype=float)
    u = (np.full(2, F / params.m), np.zeros(2))
    N_core, T_core = tl.ground_reaction(Y, params, u)
    np.testing.assert_allclose(N_core, F * np.cos(gamma), rtol=0, atol=1e-12)
    np.testing.assert_allclose(T_core, -F * np.sin(gamma), rtol=0, atol=1e-12)


def _leg_equilibrium(l, gamma, F, tau):
    """(N, T) from the massless leg's balance: force along the leg F, moment about the hip 0.

    The foot is at (l sin γ, −l cos γ) from the hip; +γ turns the leg counter-clockwise,
    so the hip torque τ on the leg plus the moment of (T, N) about the hip is zero.
    """
    s, c = np.sin(gamma), np.cos(gamma)
    A = np.array([[c, -s], [l * s, l * c]])  # rows: (N, T)·e_l = F;  l s N + l c T = −τ
    return np.linalg.solve(A, [F, -tau])


@pytest.mark.parametrize("tau", [-2.0, 0.0, 1.5])
@pytest.mark.parametrize("gamma", GAMMAS)
def test_ground_reaction_balances_the_massless_leg(params, gamma, tau):
    """Reference: a 2×2 solve of the leg's force and moment balance (scalar and core)."""
    l, F = 0.42, 12.0
    N_ref, T_ref = _leg_equilibrium(l, gamma, F, tau)
    _, N, T = stance_forces(_static(l, gamma), (_f_act(params, l, 0.0, F), tau), params)
    assert (N, T) == pytest.approx((N_ref, T_ref), abs=1e-12)
    Y = np.array([l, gamma, 0.0, 0.0, 0.0, 0.0])
    N_core, T_core = tl.ground_reaction(Y, params, (F / params.m, tau / params.m))
    assert (float(N_core), float(T_core)) == pytest.approx((N_ref, T_ref), abs=1e-12)


@pytest.mark.parametrize("gamma", GAMMAS)
def test_a_com_held_at_rest_carries_its_weight(params, gamma):
    """Reference: statics. At rest the leg must push m g cos γ and the hip hold −m g l sin γ
    (conventions.md's EOM with l̈ = γ̈ = 0); then the ground carries m g, T = 0."""
    p, l = params, 0.4
    F, tau = p.m * p.g * np.cos(gamma), -p.m * p.g * l * np.sin(gamma)
    x = _static(l, gamma)
    u = (_f_act(p, l, 0.0, F), tau)
    d = stance_derivative(x, u, p)
    assert d[2] == pytest.approx(0.0, abs=1e-12) and d[3] == pytest.approx(0.0, abs=1e-12)
    assert d[5] == pytest.approx(-tau / p.I_b, abs=1e-15)
    _, N, T = stance_forces(x, u, p)
    assert (N, T) == pytest.approx((p.m * p.g, 0.0), abs=1e-12)
    # Core: the inputs the flatness map needs to hold the leg still, and their reaction.
    Y = np.array([l, gamma, 0.0, 0.0, 0.0, 0.0])
    u1, u2 = tl.stance_inputs(Y, p)
    assert (float(u1), float(u2)) == pytest.approx((F / p.m, tau / p.m), abs=1e-12)
    N_core, T_core = tl.ground_reaction(Y, p)
    assert (float(N_core), float(T_core)) == pytest.approx((p.m * p.g, 0.0), abs=1e-12)
    ddl, ddg = tl.stance_rhs(np.array(x[:4]), np.array(u), p)[2:]
    assert (ddl, ddg) == pytest.approx((0.0, 0.0), abs=1e-12)


def _com_acceleration(l, g, dl, dg, ddl, ddg):
    """d²/dt² of (−l sin γ, l cos γ), by hand."""
    s, c = np.sin(g), np.cos(g)
    ax = -ddl * s - 2 * dl * dg * c - l * ddg * c + l * dg**2 * s
    ay = ddl * c - 2 * dl * dg * s - l * ddg * s - l * dg**2 * c
    return ax, ay


def _random_stance(n, seed):
    rng = np.random.default_rng(seed)
    x = np.vstack(
        [
            rng.uniform(0.25, 0.5, n),
            rng.uniform(-0.5, 0.5, n),
            rng.normal(scale=2.0, size=(2, n)),
            rng.normal(size=(2, n)),
            np.zeros(n),
        ]
    )
    u = np.vstack([rng.normal(scale=20.0, size=n), rng.normal(scale=2.0, size=n)])
    return x, u


def test_stance_com_obeys_newton_under_the_ground_reaction(params):
    """Reference: m·a_CoM = (T, N) + m·(0, −g): the massless leg passes the ground force."""
    p = params
    x, u = _random_stance(20, seed=5)
    for i in range(x.shape[1]):  # the scalar path, on Python floats as the simulator runs
        xi, ui = x[:, i].tolist(), tuple(u[:, i].tolist())
        d = stance_derivative(xi, ui, p)
        ax, ay = _com_acceleration(*xi[:4], d[2], d[3])
        _, N, T = stance_forces(xi, ui, p)
        scale = 1.0 + abs(N) + abs(T)
        assert p.m * ax == pytest.approx(T, abs=1e-10 * scale)
        assert p.m * ay == pytest.approx(N - p.m * p.g, abs=1e-10 * scale)
    # The core functions, vectorised.
    d = tl.stance_rhs(x[:4], u, p)
    ax, ay = _com_acceleration(*x[:4], d[2], d[3])
    F = passive_leg_force(x[0], x[2], p) + u[0]
    N, T = tl.ground_reaction(np.vstack([x[:4], d[2:]]), p, (F / p.m, u[1] / p.m))
    np.testing.assert_allclose(p.m * ax, T, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(p.m * ay, N - p.m * p.g, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("rhs", ["sim", "core"])
def test_stance_without_force_or_torque_is_free_fall(params, rhs):
    """Reference: F = τ = 0 leaves the mass ballistic, a parabola with ÿ = −g; ψ̇ constant."""
    p = params
    x0 = [0.45, 0.15, -1.2, -0.8, 0.01, 0.3, 0.0]

    def f(t, x):
        u = (-passive_leg_force(x[0], x[2], p), 0.0)  # the actuator cancels spring and damper
        if rhs == "sim":
            return np.array(stance_derivative(list(x), u, p))
        core = tl.stance_rhs(x[:4], np.array(u), p)
        return np.concatenate([core, [x[5], 0.0, 0.0]])

    t_end = 0.08
    sol = solve_ivp(f, (0, t_end), x0, method="DOP853", rtol=1e-12, atol=1e-13, dense_output=True)
    t = np.linspace(0, t_end, 9)
    l, g, dl, dg, psi, dpsi, _ = sol.sol(t)
    X0, Y0 = -x0[0] * np.sin(x0[1]), x0[0] * np.cos(x0[1])
    VX0 = -x0[2] * np.sin(x0[1]) - x0[0] * x0[3] * np.cos(x0[1])
    VY0 = x0[2] * np.cos(x0[1]) - x0[0] * x0[3] * np.sin(x0[1])
    np.testing.assert_allclose(-l * np.sin(g), X0 + VX0 * t, atol=1e-10)
    np.testing.assert_allclose(l * np.cos(g), Y0 + VY0 * t - 0.5 * p.g * t**2, atol=1e-10)
    np.testing.assert_allclose(dpsi, x0[5], atol=1e-12)
    np.testing.assert_allclose(psi, x0[4] + x0[5] * t, atol=1e-12)


def _stance_energy(x, p):
    """½m(l̇² + l²γ̇²) + m g l cos γ + ½k(l0 − l)² + ½I_b ψ̇², by hand."""
    l, g, dl, dg, _, dpsi = x[:6]
    return (
        0.5 * p.m * (dl**2 + l**2 * dg**2)
        + p.m * p.g * l * np.cos(g)
        + 0.5 * p.k * (p.l0 - l) ** 2
        + 0.5 * p.I_b * dpsi**2
    )


def test_stance_power_is_the_actuators_and_the_dampers(params):
    """Reference: work–energy, dE/dt = F_act l̇ − c l̇² + τ(γ̇ − ψ̇) (hip torque on leg and body)."""
    p = params
    x, u = _random_stance(12, seed=8)
    np.testing.assert_allclose(mechanical_energy("stance", x, p), _stance_energy(x, p), rtol=1e-14)
    for i in range(x.shape[1]):
        xi, ui = x[:, i].tolist(), tuple(u[:, i].tolist())
        l, g, dl, dg, _, dpsi = xi[:6]
        d = stance_derivative(xi, ui, p)
        dE = (
            p.m * (dl * d[2] + l * dl * dg**2 + l**2 * dg * d[3])
            + p.m * p.g * (dl * np.cos(g) - l * dg * np.sin(g))
            - p.k * (p.l0 - l) * dl
            + p.I_b * dpsi * d[5]
        )
        power = ui[0] * dl - p.c * dl**2 + ui[1] * (dg - dpsi)
        assert dE == pytest.approx(power, rel=1e-10, abs=1e-10)


@pytest.mark.parametrize("tau", [0.0, 0.7, -1.3])
def test_flight_is_a_parabola_and_keeps_angular_momentum(params, tau):
    """Reference: x = x0 + ẋ0 t, y = y0 + ẏ0 t − g t²/2, γ and ψ quadratics from ±τ, so
    J_leg γ̇ + I_b ψ̇ is constant; RK4 integrates quadratics exactly."""
    p = params
    x0 = [0.1, 0.9, 0.4, 1.5, 0.05, -0.4, 0.02, 0.3]
    dt, n = 1e-3, 200
    X = integrate_fixed(flight_derivative, x0, (3.0, tau), dt, n, p)  # F_act: no effect
    t = dt * np.arange(n + 1)
    ref = [
        x0[0] + x0[2] * t,
        x0[1] + x0[3] * t - 0.5 * p.g * t**2,
        x0[2] + 0 * t,
        x0[3] - p.g * t,
        x0[4] + x0[5] * t + 0.5 * tau / p.J_leg * t**2,
        x0[5] + tau / p.J_leg * t,
        x0[6] + x0[7] * t - 0.5 * tau / p.I_b * t**2,
        x0[7] - tau / p.I_b * t,
    ]
    np.testing.assert_allclose(X.T, np.array(ref), rtol=0, atol=1e-12)
    momentum = p.J_leg * X[:, 5] + p.I_b * X[:, 7]
    np.testing.assert_allclose(momentum, p.J_leg * x0[5] + p.I_b * x0[7], rtol=0, atol=1e-13)
    # Energy changes only by the hip's work τ(Δγ − Δψ).
    E = mechanical_energy("flight", X.T, p)
    work = tau * ((X[:, 4] - x0[4]) - (X[:, 6] - x0[6]))
    np.testing.assert_allclose(E - E[0], work, rtol=0, atol=1e-11)
    # The core right-hand side at the same states: the closed form's own derivative.
    core = tl.flight_rhs(X.T, tau, p)
    expect = np.stack(
        [
            X[:, 2],
            X[:, 3],
            0 * t,
            -p.g + 0 * t,
            X[:, 5],
            tau / p.J_leg + 0 * t,
            X[:, 7],
            -tau / p.I_b + 0 * t,
        ]
    )
    np.testing.assert_allclose(core, expect, rtol=0, atol=1e-15)
