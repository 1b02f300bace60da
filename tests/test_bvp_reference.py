"""The stance closed forms, the stance problem and the BVP solve against independent references.

Modules: ``trajlib.planning.stance_time``, ``trajlib.planning.stance_problem`` and
``trajlib.planning.bvp`` (with ``StanceCost`` of ``trajlib.model.params``). References, all
written out here and sharing no code with those modules:

- the minimum-jerk quintic of each flat output from ``numpy.linalg.solve`` on its six
  boundary conditions, differentiated by ``numpy.polynomial.Polynomial``; its jerk cost by
  ``scipy.integrate.quad``; its costates P_pos = −2Wj″, P_vel = 2Wj′, P_acc = −2Wj;
- T⁵·J*(T) interpolated at five durations (an exact quartic) and checked at others;
- the free-time optimum by ``scipy.optimize.minimize_scalar`` on J*(T) + ρ_t·T, also on
  boundaries whose stationarity sextic has three positive roots;
- the passive stance time from the spring-leg ODE integrated by ``solve_ivp`` here, and in
  closed form (a damped linear oscillator) for a vertical hop;
- the body angle from ψ̈ = −(m/I_b)·u2, u2 = l²γ̈ + 2l l̇ γ̇ − g l sin γ, by ``solve_ivp``;
- the reported cost re-integrated by Simpson's rule along the returned trajectory, the
  residuals from scipy's own ``solve_bvp`` output and a Hamiltonian written out here;
- every refusal of ``StanceCost``, ``SolverOptions``, ``AttitudeTarget`` and
  ``StanceProblem`` at its limit and one step beyond, with field, value and reason;
- the solve's control flow (seeds, continuation path, fallback, statuses, window edges,
  exceptions) through spies on the solver calls, with the expected arguments computed here.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pytest
from references import ODD_HOPPER, quintic
from scipy.integrate import quad, simpson, solve_ivp
from scipy.optimize import brentq, minimize_scalar

import trajlib as tl
import trajlib.planning.bvp as bvp
from trajlib.planning import (
    CLOSED_FORM_NODES,
    MIN_NODES,
    SOLVER_METHODS,
    T_WINDOW,
    AttitudeTarget,
    ChebyshevInterpolant,
    CollocationResult,
    SolverOptions,
    SolveStatus,
    StanceProblem,
    StanceSolution,
    closed_form_stance,
    default_rho_t,
    jerk_cost_polynomial,
    min_jerk_cost,
    nominal_stance_time,
    optimal_free_time,
    passive_stance_time,
    solve_stance,
)

DEGREES = (16, 28, 40, 56, 64)  # the collocation degrees of docs/solver.md
CONVERGED_BVP = "solve_bvp: The algorithm converged to the desired accuracy."


# --- independent references -------------------------------------------------------------


def _boundary(start, end):
    return tl.StanceBoundary(np.array(start, dtype=float), np.array(end, dtype=float), "paper")


def _generic():
    """Every one of the 12 boundary values non-zero and distinct."""
    return _boundary([0.48, 0.21, -1.3, 0.7, 2.1, -3.4], [0.5, -0.17, 0.9, -0.4, -1.6, 2.7])


def _quintics(boundary, T):
    """[l(t), γ(t)] of the min-jerk stance (Y = [l, γ, l̇, γ̇, l̈, γ̈])."""
    s, e = np.asarray(boundary.start), np.asarray(boundary.end)
    return [quintic(s[i::2], e[i::2], T) for i in range(2)]


def _jerk_cost(poly, T) -> float:
    j = poly.deriv(3)
    val, _ = quad(lambda t: j(t) ** 2, 0.0, T, epsabs=0.0, epsrel=1e-13)
    return val


def _J(boundary, T, weights) -> float:
    """J*(T) = Σ W_i ∫ y⃛_i² dt of the closed form."""
    return sum(w * _jerk_cost(q, T) for w, q in zip(weights, _quintics(boundary, T), strict=True))


def _ref_flat(boundary, T, t):
    """(2, 4, n): [l, γ] × [value, rate, acceleration, jerk] at times t."""
    return np.array([[q.deriv(k)(t) for k in range(4)] for q in _quintics(boundary, T)])


def _ref_Z(boundary, T, weights, s):
    """States and consistent costates (12, n) of the closed form at normalised times s."""
    t = np.asarray(s) * T
    q = _quintics(boundary, T)
    y = [q[i].deriv(k)(t) for k in range(3) for i in range(2)]
    P = []
    for k, sign in ((5, -2.0), (4, 2.0), (3, -2.0)):  # P_pos, P_vel, P_acc
        P += [sign * weights[i] * q[i].deriv(k)(t) for i in range(2)]
    return np.array(y + P)


def _u2(l, gam, dl, dgam, ddgam, g):
    """Hip torque per unit mass from the stance dynamics γ̈ = (g sin γ − 2 l̇ γ̇)/l + u2/l²."""
    return l**2 * ddgam + 2 * l * dl * dgam - g * l * np.sin(gam)


def _psi_of_quintic(boundary, T, p, dpsi0, t_eval):
    """[ψ, ψ̇] at t_eval of the closed form: ψ̈ = −(m/I_b)·u2 integrated by solve_ivp."""
    q = _quintics(boundary, T)

    def rhs(t, x):
        l, gam = q[0](t), q[1](t)
        u2 = _u2(l, gam, q[0].deriv()(t), q[1].deriv()(t), q[1].deriv(2)(t), p.g)
        return [x[1], -p.m / p.I_b * u2]

    sol = solve_ivp(rhs, (0.0, T), [0.0, dpsi0], t_eval=t_eval, rtol=1e-12, atol=1e-14)
    return sol.y


def _passive_rhs(t, x, p):
    l, gam, dl, dgam = x
    F = p.k * (p.l0 - l) - p.c * dl  # spring and damper, no actuator
    return [
        dl,
        dgam,
        l * dgam**2 - p.g * np.cos(gam) + F / p.m,
        (p.g * np.sin(gam) - 2 * dl * dgam) / l,
    ]


def _passive_time(start, p) -> float:
    """First return of the unactuated leg to l0 (solve_ivp with an upward event)."""

    def back(t, x, p):
        return x[0] - p.l0

    back.terminal, back.direction = True, 1
    sol = solve_ivp(
        _passive_rhs,
        (0.0, 10.0),
        np.asarray(start[:4], float),
        args=(p,),
        events=back,
        rtol=1e-12,
        atol=1e-14,
    )
    return float(sol.t_events[0][0])


def _vertical_return_time(p, v0) -> float:
    """Vertical hop (γ = γ̇ = 0): m l̈ = k(l0 − l) − c l̇ − m g, in closed form.

    x = l − l_eq with l_eq = l0 − mg/k starts at x0 = mg/k with ẋ = v0 < 0, and the leg is
    back at l0 when x returns to x0.
    """
    sig, x0 = p.c / (2 * p.m), p.m * p.g / p.k
    wd = math.sqrt(p.k / p.m - sig**2)

    def gap(t):
        return (
            math.exp(-sig * t) * (x0 * math.cos(wd * t) + (v0 + sig * x0) / wd * math.sin(wd * t))
            - x0
        )

    t = np.linspace(1e-4, 2 * math.pi / wd, 4001)
    g = np.array([gap(x) for x in t])
    i = int(np.argmax((g[:-1] < 0) & (g[1:] >= 0)))
    return brentq(gap, t[i], t[i + 1], xtol=1e-15, rtol=1e-15)


def _free_time(boundary, rho_t, weights, lo, hi) -> float:
    """The global minimiser of J*(T) + ρ_t·T on [lo, hi]: a grid, then minimize_scalar."""

    def f(T):
        return _J(boundary, T, weights) + rho_t * T

    grid = np.geomspace(lo, hi, 300)
    k = int(np.argmin([f(T) for T in grid]))
    res = minimize_scalar(
        f,
        bounds=(grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]),
        method="bounded",
        options={"xatol": 1e-12},
    )
    return float(res.x)


def _default_rho_t_ref(p, weights, gait=None):
    """−dJ*/dT of the nominal min-jerk stance at its passive stance time (central difference)."""
    b = tl.stance_boundary(tl.nominal_touchdown(p, gait), p, gait)
    T_nom = _passive_time(b.start, p)
    h = 1e-5 * T_nom
    return T_nom, -(_J(b, T_nom + h, weights) - _J(b, T_nom - h, weights)) / (2 * h)


def _rel(got, ref) -> float:
    """Largest error per row relative to the row's size (a row that is ~0 takes a floor)."""
    scale = np.max(np.abs(ref), axis=-1, keepdims=True)
    scale = np.maximum(scale, 1e-4 * np.max(scale))
    return float(np.max(np.abs(np.asarray(got) - ref) / scale))


def _relZ(got, ref) -> float:
    """:func:`_rel` of the states and of the costates (12 rows), each on its own scale."""
    return max(_rel(got[:6], ref[:6]), _rel(got[6:12], ref[6:12]))


def _cgl(N):
    return np.array([(1 - math.cos(math.pi * k / N)) / 2 for k in range(N + 1)])


def _hamiltonian(y, P, weights, rho_t):
    """H = wᵀWw + ρ_t + Pᵀ(Ay + Bw) at the optimal w = −W⁻¹P_acc/2 (ρ_u = 0)."""
    w = -0.5 * P[4:6] / np.asarray(weights)
    return float(
        np.sum(np.asarray(weights) * w**2) + rho_t + P[0:2] @ y[2:4] + P[2:4] @ y[4:6] + P[4:6] @ w
    )


def _refused(exc, build, field, value, reason):
    with pytest.raises(exc) as info:
        build()
    err = info.value
    assert type(err) is exc
    assert (err.field, err.reason) == (field, reason)
    if isinstance(value, float) and math.isnan(value):
        assert math.isnan(err.value)
    else:
        assert err.value == value and type(err.value) is type(value)
    assert str(err) == f"`{field}` {reason}, but got {value!r}."


# --- fixtures -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def odd():
    """No unit parameters, so that a division and a multiplication differ."""
    return tl.HopperParams(**ODD_HOPPER)


@pytest.fixture(scope="module")
def asym(params):
    """A hop that lands and lifts off differently: no boundary value mirrors another."""
    td = tl.TouchdownState(gamma=0.1, dx=0.45, dy=-2.5)
    return tl.stance_boundary(td, params, tl.GaitTarget(dx=0.3, apex=0.85))


@pytest.fixture(scope="module")
def weights(params):
    return (1.7, 0.6 * params.l0**2)


@pytest.fixture(scope="module")
def cost(params):
    # ρ_t is given but the problems below with a fixed T must ignore it.
    return tl.StanceCost(w_l=1.7, w_gamma=0.6, rho_t=4e5)


# --- stance_time: J*(T), its polynomial, the free-time optimum -------------------------------


def test_min_jerk_cost_is_the_quadrature_of_the_quintic_jerk():
    b, W = _generic(), (1.3, 0.45)
    for T in (0.11, 0.37, 1.9):
        got = min_jerk_cost(b, T, W)
        assert np.shape(got) == ()
        assert float(got) == pytest.approx(_J(b, T, W), rel=1e-11)
    # each weight multiplies its own output
    q = _quintics(b, 0.37)
    assert float(min_jerk_cost(b, 0.37, (1.0, 0.0))) == pytest.approx(
        _jerk_cost(q[0], 0.37), rel=1e-11
    )
    assert float(min_jerk_cost(b, 0.37, (0.0, 1.0))) == pytest.approx(
        _jerk_cost(q[1], 0.37), rel=1e-11
    )
    # vectorised over T, any shape
    T = np.array([[0.11, 0.37, 1.9], [0.2, 0.5, 3.0]])
    got = min_jerk_cost(b, T, W)
    assert got.shape == (2, 3)
    np.testing.assert_allclose(got, [[_J(b, t, W) for t in row] for row in T], rtol=1e-11)
    got = min_jerk_cost(b, [0.2, 0.5, 0.9], W)
    assert got.shape == (3,)
    np.testing.assert_allclose(got, [_J(b, t, W) for t in (0.2, 0.5, 0.9)], rtol=1e-11)


def test_jerk_cost_polynomial_is_the_exact_quartic_of_t5_j():
    b, W = _generic(), (1.3, 0.45)
    p = jerk_cost_polynomial(b, W)
    assert p.shape == (5,) and p.dtype == np.float64
    # T⁵J*(T) at five durations determines the quartic; ascending coefficients
    Ts = np.array([0.5, 0.75, 1.0, 1.5, 2.0])
    ref = np.linalg.solve(np.vander(Ts, 5, increasing=True), [T**5 * _J(b, T, W) for T in Ts])
    np.testing.assert_allclose(p, ref, rtol=1e-9, atol=1e-10 * np.max(np.abs(ref)))
    for T in (0.13, 0.37, 3.1, 7.0):
        assert np.polynomial.polynomial.polyval(T, p) / T**5 == pytest.approx(
            _J(b, T, W), rel=1e-11
        )
    # p_0 = 720 Σ W_i d_i² (the position term alone), p_4 from the accelerations alone
    d = np.asarray(b.end[:2]) - np.asarray(b.start[:2])
    assert p[0] == pytest.approx(720 * (W[0] * d[0] ** 2 + W[1] * d[1] ** 2), rel=1e-12)
    # the weights enter linearly, one output each
    p_l, p_g = jerk_cost_polynomial(b, (1.0, 0.0)), jerk_cost_polynomial(b, (0.0, 1.0))
    np.testing.assert_allclose(p, 1.3 * p_l + 0.45 * p_g, rtol=1e-13)
    assert not np.allclose(p_l, p_g)


def test_notes_example_polynomial():
    # l0 = 1, γ0 = 0.2, l̇ = ∓1, W = I: J*(T) = 48/T³ + 115.2/T⁵ (NOTES.md).
    b = _boundary([1, 0.2, -1, 0, 0, 0.0], [1, -0.2, 1, 0, 0, 0.0])
    np.testing.assert_allclose(
        jerk_cost_polynomial(b, (1.0, 1.0)), [115.2, 0, 48, 0, 0], atol=1e-12
    )


@pytest.mark.parametrize(
    ("start", "end", "W", "rho_t"),
    [
        # the nominal-like case: one stationary point
        (
            [0.5, 0.089, -2.43, -0.8, -1.0, 3.0],
            [0.5, -0.089, 2.4, -0.8, -0.5, -3.0],
            (1.0, 0.25),
            3.4e5,
        ),
        # three positive stationary points; the global minimum is the smallest root
        (
            [1.05, 0.23, 1.14, -1.17, -0.91, 0.45],
            [3.3, -1.09, 0.8, -0.59, -1.63, 1.93],
            (1.0, 1.0),
            5.3,
        ),
        # three positive stationary points; the global minimum is the largest root
        (
            [1.29, -1.7, -1.04, 0.24, 1.46, 0.28],
            [0.35, -1.43, -0.19, -0.02, 1.69, 0.62],
            (1.0, 1.0),
            1.12,
        ),
    ],
)
def test_optimal_free_time_is_the_global_minimiser(start, end, W, rho_t):
    b = _boundary(start, end)
    p = jerk_cost_polynomial(b, W)
    q = np.zeros(7)
    q[:5], q[6] = (np.arange(5) - 5) * p, rho_t
    T_ref = _free_time(b, rho_t, W, 0.01, 50.0)
    got = optimal_free_time(b, rho_t, W)
    assert type(got) is float
    assert got == pytest.approx(T_ref, rel=1e-7)
    # an integer ρ_t is accepted as its float
    if rho_t == 5.3:
        roots = np.polynomial.polynomial.polyroots(q)
        assert np.sum((np.abs(roots.imag) < 1e-9) & (roots.real > 0)) == 3
        assert optimal_free_time(b, 5, W) == pytest.approx(
            _free_time(b, 5.0, W, 0.01, 50.0), rel=1e-7
        )


def test_optimal_free_time_refusals():
    b, W = _generic(), (1.0, 0.25)
    _refused(tl.ParameterError, lambda: optimal_free_time(b, 0.0, W), "rho_t", 0.0, "must be > 0")
    _refused(
        tl.ParameterError, lambda: optimal_free_time(b, -1e-300, W), "rho_t", -1e-300, "must be > 0"
    )
    _refused(
        tl.ParameterError,
        lambda: optimal_free_time(b, math.nan, W),
        "rho_t",
        math.nan,
        "must be finite",
    )
    assert optimal_free_time(b, 1e-6, W) > 100  # a tiny time cost: a long stance
    # J* ≡ 0 (start = end at rest): no positive stationary point
    still = _boundary([0.5, 0.1, 0, 0, 0, 0], [0.5, 0.1, 0, 0, 0, 0])
    _refused(
        tl.IllPosedProblemError,
        lambda: optimal_free_time(still, 2e5, W),
        "cost.rho_t",
        2e5,
        "admits no finite stationary stance time",
    )


# --- stance_time: the passive stance time and the default ρ_t ----------------------------------


def test_passive_stance_time_is_the_spring_leg_ode(params, odd, nominal):
    got = passive_stance_time(nominal, params)
    assert type(got) is float
    assert got == pytest.approx(_passive_time(nominal.start, params), rel=1e-8)
    assert got == pytest.approx(0.2638, abs=5e-4)  # docs/conventions.md
    b = tl.stance_boundary(tl.nominal_touchdown(odd), odd)
    assert passive_stance_time(b, odd) == pytest.approx(_passive_time(b.start, odd), rel=1e-8)


@pytest.mark.parametrize("v0", [-2.4, -0.7])
def test_passive_stance_time_of_a_vertical_hop_is_the_damped_oscillator(odd, v0):
    b = _boundary([odd.l0, 0.0, v0, 0.0, 0.0, 0.0], [odd.l0, 0.0, -v0, 0.0, 0.0, 0.0])
    assert passive_stance_time(b, odd) == pytest.approx(_vertical_return_time(odd, v0), rel=1e-8)


def test_passive_stance_time_falls_back_to_the_half_period(params):
    # Overdamped (c = 60 N·s/m): the leg never re-extends to l0.
    heavy = replace(params, c=60.0)
    b = _boundary([heavy.l0, 0.0, -1.0, 0.0, 0.0, 0.0], [heavy.l0, 0.0, 1.0, 0.0, 0.0, 0.0])
    assert passive_stance_time(b, heavy) == math.pi * math.sqrt(heavy.m / heavy.k)


@pytest.mark.parametrize(("gamma0", "inside"), [(0.05, True), (0.015, False)])
def test_passive_leg_that_tips_over_re_extends_late(params, gamma0, inside):
    # Overdamped and leaning: the body falls over and the leg re-extends as it falls,
    # after 4.2 half-periods from 0.05 rad, after 5.4 (beyond the 5 searched) from 0.015 rad.
    heavy = replace(params, c=60.0)
    half = math.pi * math.sqrt(heavy.m / heavy.k)
    b = _boundary([heavy.l0, gamma0, -1.0, 0.0, 0.0, 0.0], [heavy.l0, 0.0, 1.0, 0.0, 0.0, 0.0])
    ref = _passive_time(b.start, heavy)
    assert (ref < 5 * half) is inside and 4 * half < ref < 6 * half
    assert passive_stance_time(b, heavy) == pytest.approx(ref if inside else half, rel=1e-8)


def test_passive_event_arms_after_a_microsecond(params):
    # A leg already extending at touchdown is "back at l0" as soon as the event arms.
    b = _boundary([params.l0, 0.0, 0.5, 0.0, 0.0, 0.0], [params.l0, 0.0, 1.0, 0.0, 0.0, 0.0])
    assert passive_stance_time(b, params) == pytest.approx(1e-6, rel=1e-6)


def test_default_rho_t_is_minus_the_slope_at_the_passive_time(params, odd):
    T_nom, ref = _default_rho_t_ref(params, (1.0, params.l0**2))
    got = default_rho_t(params)
    assert type(got) is float
    assert got == pytest.approx(ref, rel=1e-8)
    assert got == pytest.approx(3.40e5, rel=2e-3)  # docs/conventions.md
    assert nominal_stance_time(params) == pytest.approx(T_nom, rel=1e-8)
    # the default cost and gait are StanceCost() and GaitTarget(); ρ_u, ρ_t do not matter
    assert default_rho_t(params, tl.StanceCost(), tl.GaitTarget()) == got
    assert default_rho_t(params, tl.StanceCost(rho_u=1e4, rho_t=7.0)) == got
    # the jerk weights do
    heavy = tl.StanceCost(w_l=2.0, w_gamma=0.5)
    ref_w = _default_rho_t_ref(params, (2.0, 0.5 * params.l0**2))[1]
    assert default_rho_t(params, heavy) == pytest.approx(ref_w, rel=1e-8)
    # and the gait, through the nominal hop
    gait = tl.GaitTarget(dx=0.25, apex=0.75)
    T_g, ref_g = _default_rho_t_ref(params, (1.0, params.l0**2), gait)
    assert default_rho_t(params, None, gait) == pytest.approx(ref_g, rel=1e-8)
    assert nominal_stance_time(params, gait) == pytest.approx(T_g, rel=1e-8)
    assert abs(T_g - T_nom) > 1e-4 and abs(ref_g / ref - 1) > 1e-2
    # and the hopper
    T_o, ref_o = _default_rho_t_ref(odd, (1.0, odd.l0**2))
    assert default_rho_t(odd) == pytest.approx(ref_o, rel=1e-8)
    assert nominal_stance_time(odd) == pytest.approx(T_o, rel=1e-8)
    # a pure min-jerk free-time solve of the nominal hop lands on T_nom
    b = tl.stance_boundary(tl.nominal_touchdown(params), params)
    assert optimal_free_time(b, got, (1.0, params.l0**2)) == pytest.approx(T_nom, rel=1e-7)


# --- stance_time: the closed-form stance trajectory ---------------------------------------------


def test_closed_form_stance_is_the_quintic_with_its_body_angle(params, asym):
    T = 0.27
    traj = closed_form_stance(asym, T, params)
    assert traj.duration == T and traj.phase == "stance" and traj.params is params
    assert CLOSED_FORM_NODES == 21
    np.testing.assert_array_equal(traj.backend.nodes, np.linspace(0.0, 1.0, 21))
    t = np.linspace(0.0, T, 37)
    assert _rel(traj.flat(t), _ref_flat(asym, T, t)) < 1e-11
    # ψ at the 21 nodes (exact there up to the quadrature), between them by the Hermite
    nodes = np.linspace(0.0, T, 21)
    for times, tol in ((nodes, 1e-10), (t, 1e-5)):
        psi = _psi_of_quintic(asym, T, params, 0.0, times)
        ch = traj.evaluate(times, ("psi", "dpsi"))
        assert _rel(np.stack([ch["psi"], ch["dpsi"]]), psi) < tol
    # initial body rate and angle; the defaults are 0
    moved = closed_form_stance(asym, T, params, dpsi0=0.7, psi0=0.3)
    psi = _psi_of_quintic(asym, T, params, 0.7, nodes)
    ch = moved.evaluate(nodes, ("psi", "dpsi"))
    assert _rel(np.stack([ch["psi"] - 0.3, ch["dpsi"]]), psi) < 1e-10
    assert moved.psi0 == 0.3 and traj.psi0 == 0.0
    # an integer T is its float
    assert closed_form_stance(asym, 1, params).duration == 1.0


def test_closed_form_stance_refuses_a_bad_duration(params, nominal):
    _refused(
        tl.ParameterError, lambda: closed_form_stance(nominal, 0.0, params), "T", 0.0, "must be > 0"
    )
    _refused(
        tl.ParameterError,
        lambda: closed_form_stance(nominal, -0.2, params),
        "T",
        -0.2,
        "must be > 0",
    )


# --- stance_problem: constants, options, targets, problems ----------------------------------


def test_constants_and_statuses():
    assert SOLVER_METHODS == ("collocation", "solve_bvp")
    assert MIN_NODES == 10
    assert T_WINDOW == (0.3, 2.5)
    assert {s.name: int(s) for s in SolveStatus} == {
        "CONVERGED": 0,
        "MAX_NODES": 1,
        "SINGULAR_JACOBIAN": 2,
        "BC_TOLERANCE": 3,
        "TIMEOUT": 10,
        "OUTSIDE_WINDOW": 11,
        "NONFINITE": 12,
        "ERROR": 13,
        "CONSTRAINED_INFEASIBLE": 14,
        "CONSTRAINED_FAILED": 15,
    }


def test_solver_options_defaults_and_coercion():
    o = SolverOptions()
    assert (o.tol, o.max_nodes, o.time_limit, o.method) == (1e-6, 2000, 10.0, "collocation")
    o = SolverOptions(
        tol=np.float32(0.25), max_nodes=np.int64(10), time_limit=3, method="solve_bvp"
    )
    assert type(o.tol) is float and o.tol == 0.25
    assert type(o.time_limit) is float and o.time_limit == 3.0
    assert o.max_nodes == 10 and o.method == "solve_bvp"


def test_solver_options_refusals_at_their_limits():
    PE = tl.ParameterError
    # tol in (0, 1)
    _refused(PE, lambda: SolverOptions(tol=0.0), "options.tol", 0.0, "must be > 0")
    assert SolverOptions(tol=5e-324).tol == 5e-324
    _refused(PE, lambda: SolverOptions(tol=1.0), "options.tol", 1.0, "must be < 1")
    assert SolverOptions(tol=np.nextafter(1.0, 0.0)).tol < 1
    _refused(PE, lambda: SolverOptions(tol=math.inf), "options.tol", math.inf, "must be finite")
    _refused(PE, lambda: SolverOptions(tol="x"), "options.tol", "x", "must be a real number")
    # max_nodes an int >= 10
    assert SolverOptions(max_nodes=10).max_nodes == 10
    reason = "must be an int >= 10"
    _refused(PE, lambda: SolverOptions(max_nodes=9), "options.max_nodes", 9, reason)
    _refused(PE, lambda: SolverOptions(max_nodes=10.0), "options.max_nodes", 10.0, reason)
    _refused(PE, lambda: SolverOptions(max_nodes="abc"), "options.max_nodes", "abc", reason)
    # time_limit > 0
    _refused(PE, lambda: SolverOptions(time_limit=0.0), "options.time_limit", 0.0, "must be > 0")
    assert SolverOptions(time_limit=5e-324).time_limit == 5e-324
    _refused(
        PE,
        lambda: SolverOptions(time_limit=math.nan),
        "options.time_limit",
        math.nan,
        "must be finite",
    )
    # method
    _refused(
        PE,
        lambda: SolverOptions(method="shooting"),
        "options.method",
        "shooting",
        "must be one of ('collocation', 'solve_bvp')",
    )


def test_attitude_target_defaults_and_refusals():
    a = AttitudeTarget()
    assert (a.psi_T, a.dpsi_T) == (0.0, 0.0)
    a = AttitudeTarget(1, -2)
    assert (a.psi_T, a.dpsi_T) == (1.0, -2.0) and type(a.psi_T) is float and type(a.dpsi_T) is float
    PE = tl.ParameterError
    _refused(
        PE, lambda: AttitudeTarget(psi_T=math.nan), "attitude.psi_T", math.nan, "must be finite"
    )
    _refused(
        PE, lambda: AttitudeTarget(dpsi_T=math.inf), "attitude.dpsi_T", math.inf, "must be finite"
    )


def test_stance_cost_defaults_and_refusals(params):
    c = tl.StanceCost()
    assert (c.w_l, c.w_gamma, c.rho_u, c.rho_t) == (1.0, 1.0, 0.0, None)
    assert tl.StanceCost(w_l=1.5, w_gamma=0.4).jerk_weights(params) == (1.5, 0.4 * params.l0**2)
    PE = tl.ParameterError
    for name in ("w_l", "w_gamma"):
        _refused(PE, lambda n=name: tl.StanceCost(**{n: 0.0}), f"cost.{name}", 0.0, "must be > 0")
        assert getattr(tl.StanceCost(**{name: 5e-324}), name) == 5e-324
    for name in ("rho_u", "rho_t"):
        _refused(
            PE,
            lambda n=name: tl.StanceCost(**{n: -1e-300}),
            f"cost.{name}",
            -1e-300,
            "must be >= 0",
        )
        assert getattr(tl.StanceCost(**{name: 0}), name) == 0.0
    _refused(PE, lambda: tl.StanceCost(rho_t=math.nan), "cost.rho_t", math.nan, "must be finite")


def test_stance_problem_defaults_and_properties(params, odd, nominal):
    pr = StanceProblem(nominal)
    assert pr.params == tl.HopperParams() and pr.cost == tl.StanceCost()
    assert (pr.T, pr.attitude, pr.dpsi0) == (None, None, 0.0)
    assert pr.free_time is True
    b = tl.stance_boundary(tl.nominal_touchdown(odd), odd)
    c = tl.StanceCost(w_l=1.5, w_gamma=0.4, rho_t=123.0)
    fixed = StanceProblem(b, odd, c, T=2, dpsi0=2)
    assert fixed.free_time is False
    assert type(fixed.T) is float and fixed.T == 2.0 and type(fixed.dpsi0) is float
    w = fixed.weights
    assert isinstance(w, np.ndarray) and w.dtype == np.float64
    np.testing.assert_array_equal(w, [1.5, 0.4 * 0.52**2])
    # the time cost in force: none for a fixed T, the given one or the default for a free T
    assert fixed.rho_t == 0.0
    assert StanceProblem(b, odd, c).rho_t == 123.0
    free = StanceProblem(b, odd, replace(c, rho_t=None))
    ref = _default_rho_t_ref(odd, (1.5, 0.4 * odd.l0**2))[1]
    assert free.rho_t == pytest.approx(ref, rel=1e-8)


def test_stance_problem_refusals_at_their_limits(params, nominal):
    PE = tl.ParameterError
    _refused(PE, lambda: StanceProblem(nominal, params, T=0.0), "T", 0.0, "must be > 0")
    assert StanceProblem(nominal, params, T=5e-324).T == 5e-324
    _refused(PE, lambda: StanceProblem(nominal, params, T="x"), "T", "x", "must be a real number")
    _refused(
        PE,
        lambda: StanceProblem(nominal, params, T=0.2, dpsi0=math.nan),
        "dpsi0",
        math.nan,
        "must be finite",
    )
    top = params.l0 * (1 + 1e-12)
    for which in ("start", "end"):
        for l, ok in ((top, True), (np.nextafter(top, 1.0), False), (5e-324, True), (0.0, False)):
            v = {"start": nominal.start.copy(), "end": nominal.end.copy()}
            v[which][0] = l
            b = tl.StanceBoundary(v["start"], v["end"], "consistent")
            if ok:
                StanceProblem(b, params, T=0.2)
            else:
                _refused(
                    PE,
                    lambda b=b: StanceProblem(b, params, T=0.2),
                    f"boundary.{which}[l]",
                    np.float64(l),
                    "must lie in (0, l0 = 0.5] m",
                )


def test_free_time_without_any_cost_of_time_is_ill_posed(params, nominal):
    reason = (
        "must be > 0 for a free final time with rho_u = 0 (J*(T) falls for ever, so there is no "
        "finite optimum); give a time cost or a fixed T"
    )
    zero = tl.StanceCost(rho_t=0.0)
    _refused(
        tl.IllPosedProblemError,
        lambda: StanceProblem(nominal, params, zero),
        "cost.rho_t",
        0.0,
        reason,
    )
    # any one of a fixed T, an effort weight or a time cost makes it well-posed
    StanceProblem(nominal, params, zero, T=0.2)
    StanceProblem(nominal, params, replace(zero, rho_u=5e-324))
    StanceProblem(nominal, params, replace(zero, rho_t=5e-324))
    StanceProblem(nominal, params, tl.StanceCost())


def test_stance_solution_defaults():
    s = StanceSolution(SolveStatus.CONVERGED, "ok")
    assert s.success is True
    assert all(math.isnan(x) for x in (s.max_residual, s.bc_residual, s.cost, s.duration))
    assert (s.iterations, s.branch, s.n_nodes, s.solve_time) == (0, "", 0, 0.0)
    assert (s.trajectory, s.seed, s.method, s.mesh) == (None, "", "", None)
    assert "mesh" not in repr(s) and "message='ok'" in repr(s)
    for status in SolveStatus:
        assert StanceSolution(status, "").success is (status == SolveStatus.CONVERGED)


# --- bvp: the pieces of the solve ------------------------------------------------------------


def test_closed_form_guess_is_the_quintic_with_its_costates_and_body_angle(
    params, asym, weights, cost
):
    T = 0.25
    pr = StanceProblem(asym, params, cost, T=T, attitude=AttitudeTarget(0.1, 0.2), dpsi0=0.4)
    s = np.linspace(0.0, 1.0, 7)
    Z = bvp._closed_form_guess(pr, T)(s)
    assert Z.shape == (16, 7)
    assert _relZ(Z[:12], _ref_Z(asym, T, weights, s)) < 1e-10
    assert _rel(Z[12:14], _psi_of_quintic(asym, T, params, 0.4, s * T)) < 1e-10
    np.testing.assert_array_equal(Z[14:], 0.0)
    plain = bvp._closed_form_guess(replace(pr, attitude=None), T)(s)
    assert plain.shape == (12, 7)
    np.testing.assert_array_equal(plain, Z[:12])


def test_bc_split_fixes_states_and_attitude(params, asym):
    pr = StanceProblem(asym, params, T=0.25)
    (li, lv), (ri, rv) = bvp._bc_split(pr)
    np.testing.assert_array_equal(li, np.arange(6))
    np.testing.assert_array_equal(ri, np.arange(6))
    np.testing.assert_array_equal(lv, asym.start)
    np.testing.assert_array_equal(rv, asym.end)
    pr = replace(pr, attitude=AttitudeTarget(0.3, -0.6), dpsi0=0.9)
    (li, lv), (ri, rv) = bvp._bc_split(pr)
    np.testing.assert_array_equal(li, [0, 1, 2, 3, 4, 5, 12, 13])
    np.testing.assert_array_equal(ri, [0, 1, 2, 3, 4, 5, 12, 13])
    np.testing.assert_array_equal(lv, [*asym.start, 0.0, 0.9])
    np.testing.assert_array_equal(rv, [*asym.end, 0.3, -0.6])


def test_mesh_guess_projects_a_warm_start(params, nominal):
    pr = StanceProblem(nominal, params, T=0.25)
    N = 12
    x = _cgl(N)
    coefs = np.random.default_rng(5).normal(size=(16, N + 1))
    Z = np.array([np.polynomial.polynomial.polyval(x, c) for c in coefs])
    s = np.array([0.0, 0.013, 0.31, 0.5, 0.77, 1.0])
    # Chebyshev nodes: the polynomial itself, the attitude rows dropped
    g = bvp._mesh_guess((x, Z, 0.3), pr)
    assert isinstance(g, ChebyshevInterpolant) and g.N == N
    ref = np.array([np.polynomial.polynomial.polyval(s, c) for c in coefs[:12]])
    np.testing.assert_allclose(g(s), ref, rtol=1e-10, atol=1e-10)
    # any other nodes: linear interpolation, zero attitude rows added
    xl = np.linspace(0.0, 1.0, N + 1)
    g = bvp._mesh_guess((xl, Z[:12], 0.3), replace(pr, attitude=AttitudeTarget()))
    out = g(s)
    assert out.shape == (16, s.size)
    k = np.minimum((s * N).astype(int), N - 1)
    frac = s * N - k
    lin = Z[:12, k] * (1 - frac) + Z[:12, k + 1] * frac
    np.testing.assert_allclose(out[:12], lin, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(out[12:], 0.0)
    # the same number of rows passes through unchanged
    g = bvp._mesh_guess((x, Z[:12], 0.3), pr)
    np.testing.assert_allclose(g(x), Z[:12], rtol=0, atol=1e-12)


# --- bvp: converged solves against the closed form ------------------------------------------


class _Spy:
    """Wraps a solver function: records its arguments and result, may fail chosen calls."""

    def __init__(self, real, fail=None):
        self.real, self.fail, self.calls = real, fail, []

    def __call__(self, *args, **kw):
        rec = {"args": args, "kw": kw}
        self.calls.append(rec)
        if self.fail is not None and self.fail(len(self.calls) - 1, *args):
            problem, options, guess, T0 = args[:4]
            rec["out"] = bvp._Raw(
                3,
                "forced failure",
                None,
                np.zeros(2),
                np.zeros((12, 2)),
                T0,
                7,
                math.nan,
                math.nan,
                options.method,
            )
        else:
            rec["out"] = self.real(*args, **kw)
        return rec["out"]


def _solve_once_args(rec):
    problem, options, guess, T0, deadline, *rest = rec["args"]
    return (
        problem,
        options,
        guess,
        T0,
        deadline,
        (rest[0] if rest else rec["kw"].get("min_degree", 0)),
    )


def test_fixed_time_collocation_is_the_closed_form(params, asym, weights, cost, monkeypatch):
    T = 0.23
    spy = _Spy(bvp.solve_collocation)
    monkeypatch.setattr(bvp, "solve_collocation", spy)
    pr = StanceProblem(asym, params, cost, T=T)
    before = time.perf_counter()
    sol = solve_stance(pr)
    wall = time.perf_counter() - before
    # what reached the collocation
    (call,) = spy.calls
    rhs, jac, left, right, guess, T0, free, terminal = call["args"]
    np.testing.assert_array_equal(left[0], np.arange(6))
    np.testing.assert_array_equal(left[1], asym.start)
    np.testing.assert_array_equal(right[0], np.arange(6))
    np.testing.assert_array_equal(right[1], asym.end)
    assert (T0, free, terminal) == (T, False, None)
    assert call["kw"]["tol"] == 1e-6 and call["kw"]["degrees"] == DEGREES
    assert before + 10.0 <= call["kw"]["deadline"] <= before + 10.0 + wall
    s = np.linspace(0, 1, 5)
    ref = _ref_Z(asym, T, weights, s)
    assert _relZ(guess(s), ref) < 1e-10
    r = call["out"]
    # the result
    assert sol.status == SolveStatus.CONVERGED and sol.success
    assert type(sol.status) is SolveStatus
    assert sol.message == "collocation: converged (converged at degree 16)"
    assert (sol.branch, sol.seed, sol.method) == ("fixed", "exact", "collocation")
    assert sol.duration == T and sol.iterations == r.niter == 1 and type(sol.iterations) is int
    assert sol.n_nodes == 17 and type(sol.n_nodes) is int
    assert (sol.max_residual, sol.bc_residual) == (r.residual, r.bc_residual)
    assert 0 <= sol.max_residual <= 1e-6 and 0 <= sol.bc_residual < 1e-10
    assert 0 < sol.solve_time <= wall
    # J = Σ W_i ∫ y⃛_i² dt: the fixed T ignores the cost's ρ_t
    assert sol.cost == pytest.approx(_J(asym, T, weights), rel=1e-10)
    nodes, Z, TT = sol.mesh
    np.testing.assert_allclose(nodes, _cgl(16), rtol=0, atol=1e-15)
    assert Z.shape == (12, 17) and TT == T
    ref = _ref_Z(asym, T, weights, nodes)
    assert _relZ(Z, ref) < 1e-9
    traj = sol.trajectory
    assert (
        traj.duration == T and traj.phase == "stance" and traj.params is params and traj.psi0 == 0.0
    )
    t = np.linspace(0, T, 41)
    got, ref = traj.flat(t), _ref_flat(asym, T, t)
    assert _rel(got, ref) < 1e-9
    # ψ tabulated on the mesh
    psi = _psi_of_quintic(asym, T, params, 0.0, nodes * T)
    ch = traj.evaluate(nodes * T, ("psi", "dpsi"))
    assert _rel(np.stack([ch["psi"], ch["dpsi"]]), psi) < 1e-9
    # no options is SolverOptions(): the same solve
    again = solve_stance(pr, SolverOptions())
    assert again.cost == sol.cost and again.method == "collocation"


def test_fixed_time_solve_bvp_hands_scipy_the_closed_form(params, asym, weights, cost, monkeypatch):
    T = 0.23
    spy = _Spy(bvp.solve_bvp)
    monkeypatch.setattr(bvp, "solve_bvp", spy)
    pr = StanceProblem(asym, params, cost, T=T, dpsi0=0.3)
    sol = solve_stance(pr, SolverOptions(method="solve_bvp", tol=2e-6, max_nodes=1500))
    (call,) = spy.calls
    fun, bc, x, y = call["args"]
    kw = call["kw"]
    assert set(kw) == {"fun_jac", "bc_jac", "tol", "bc_tol", "max_nodes"}
    assert (kw["tol"], kw["bc_tol"], kw["max_nodes"]) == (2e-6, 2e-6, 1500)
    assert callable(kw["fun_jac"]) and callable(kw["bc_jac"])
    np.testing.assert_array_equal(x, np.linspace(0.0, 1.0, 9))
    ref = _ref_Z(asym, T, weights, x)
    assert _relZ(y, ref) < 1e-10
    out = call["out"]
    assert sol.success and out.status == 0
    assert sol.message == CONVERGED_BVP
    assert (sol.branch, sol.seed, sol.method) == ("fixed", "exact", "solve_bvp")
    assert sol.n_nodes == out.x.size and sol.iterations == out.niter and sol.duration == T
    assert sol.max_residual == np.max(out.rms_residuals) and 0 < sol.max_residual <= 2e-6
    bc_ref = max(
        np.max(np.abs(out.y[:6, 0] - asym.start)), np.max(np.abs(out.y[:6, -1] - asym.end))
    )
    assert sol.bc_residual == bc_ref
    assert sol.cost == pytest.approx(_J(asym, T, weights), rel=1e-8)
    np.testing.assert_array_equal(sol.mesh[0], out.x)
    np.testing.assert_array_equal(sol.mesh[1], out.y)
    t = np.linspace(0, T, 41)
    got, ref = sol.trajectory.flat(t), _ref_flat(asym, T, t)
    assert _rel(got[:, :3], ref[:, :3]) < 1e-6
    # ψ starts at the problem's body rate
    psi = _psi_of_quintic(asym, T, params, 0.3, t)
    np.testing.assert_allclose(sol.trajectory("dpsi", t), psi[1], rtol=0, atol=1e-5)


@pytest.mark.parametrize("method", ["collocation", "solve_bvp"])
def test_free_time_solve_is_the_analytic_optimum(odd, method, monkeypatch):
    nominal = tl.stance_boundary(tl.nominal_touchdown(odd), odd)
    rho_t, W = 2.5e5, (1.7, 0.6 * odd.l0**2)
    pr = StanceProblem(nominal, odd, tl.StanceCost(w_l=1.7, w_gamma=0.6, rho_t=rho_t))
    half = math.pi * math.sqrt(odd.m / odd.k)
    T_ref = _free_time(nominal, rho_t, W, 0.3 * half, 2.5 * half)
    name = "solve_collocation" if method == "collocation" else "solve_bvp"
    spy = _Spy(getattr(bvp, name))
    monkeypatch.setattr(bvp, name, spy)
    sol = solve_stance(
        pr, SolverOptions(method=method, tol=1e-8 if method == "collocation" else 1e-6)
    )
    assert sol.success, sol.message
    assert (sol.branch, sol.seed, sol.method) == ("primary", "exact", method)
    assert sol.duration == pytest.approx(T_ref, rel=1e-7)
    assert sol.cost == pytest.approx(_J(nominal, T_ref, W) + rho_t * T_ref, rel=1e-8)
    assert rho_t * T_ref > 0.2 * sol.cost  # the time term is no small part of it
    (call,) = spy.calls
    if method == "collocation":
        rhs, jac, left, right, guess, T0, free, terminal = call["args"]
        assert free is True and T0 == pytest.approx(T_ref, rel=1e-7)
        assert call["kw"]["tol"] == 1e-8
        h, grad = terminal
        Zb = sol.mesh[1][:, -1]
        assert h(Zb) == pytest.approx(_hamiltonian(Zb[:6], Zb[6:12], W, rho_t), abs=1e-6 * rho_t)
        assert grad(Zb).shape == (12,)
        assert sol.bc_residual == call["out"].bc_residual < 1e-6
        assert sol.iterations == call["out"].niter and sol.duration == call["out"].T
    else:
        fun, bc, x, y = call["args"]
        p0 = call["kw"]["p"]
        assert p0.shape == (1,) and p0[0] == pytest.approx(T_ref, rel=1e-7)
        out = call["out"]
        assert sol.duration == float(out.p[0])
        ya, yb = out.y[:, 0], out.y[:, -1]
        bc_ref = max(
            np.max(np.abs(ya[:6] - nominal.start)),
            np.max(np.abs(yb[:6] - nominal.end)),
            abs(_hamiltonian(yb[:6], yb[6:12], W, rho_t)),
        )
        assert sol.bc_residual == pytest.approx(bc_ref, rel=1e-6, abs=1e-12)
        assert sol.max_residual == np.max(out.rms_residuals)


def test_free_time_with_the_default_time_cost_lands_on_the_passive_time(params, nominal):
    sol = solve_stance(StanceProblem(nominal, params))
    assert sol.success and sol.branch == "primary"
    assert sol.duration == pytest.approx(_passive_time(nominal.start, params), rel=1e-6)


def _reintegrated(traj, params, W, rho_u, rho_t, n=4001):
    """∫ (W j² + ρ_u e + ρ_t) dt by Simpson's rule on the returned trajectory."""
    t = traj.uniform_times(n)
    d = traj.flat(t)  # (2, 4, n)
    l, dl, ddl, jl = d[0]
    gam, dgam, ddgam, jg = d[1]
    u1 = ddl - l * dgam**2 + params.g * np.cos(gam)
    u2 = _u2(l, gam, dl, dgam, ddgam, params.g)
    a1 = u1 - params.k / params.m * (params.l0 - l) + params.c / params.m * dl
    a2 = u2 / params.l0
    L = W[0] * jl**2 + W[1] * jg**2 + rho_u * (a1**2 + a2**2) + rho_t
    return float(simpson(L, x=t))


def test_effort_weighted_free_time_cost_is_the_reintegrated_integrand(params, nominal, weights):
    rho_u, rho_t = 1e4, 3e5
    pr = StanceProblem(
        nominal, params, tl.StanceCost(w_l=1.7, w_gamma=0.6, rho_u=rho_u, rho_t=rho_t)
    )
    sol = solve_stance(pr, SolverOptions(tol=1e-8))
    assert sol.success and sol.method == "collocation" and sol.seed == "exact"
    ref = _reintegrated(sol.trajectory, params, weights, rho_u, rho_t)
    assert sol.cost == pytest.approx(ref, rel=1e-7)
    assert abs(ref - _reintegrated(sol.trajectory, params, weights, 0.0, rho_t)) > 1e-2 * ref
    assert sol.max_residual <= 1e-8
    # the trajectory meets both ends in physical units (its T is the solved one)
    T = sol.duration
    ends = sol.trajectory.flat(np.array([0.0, T]))[:, :3]  # (2, 3, 2)
    Y = ends.transpose(1, 0, 2).reshape(6, 2)
    np.testing.assert_allclose(
        Y[:, 0], nominal.start, rtol=0, atol=1e-8 * np.abs(nominal.start).max()
    )
    np.testing.assert_allclose(Y[:, 1], nominal.end, rtol=0, atol=1e-8 * np.abs(nominal.end).max())
    # the rates are the time derivatives of the values (the duration is the solved one)
    t = np.linspace(0.0, T, 2001)
    d = sol.trajectory.flat(t)
    for k in range(3):
        rate = np.gradient(d[:, k], t, axis=1, edge_order=2)
        assert _rel(rate[:, 5:-5], d[:, k + 1, 5:-5]) < 1e-4
    # H(T) = 0 closes the free time: the Hamiltonian with the effort term, at liftoff
    Zb = sol.mesh[1][:, -1]
    l, gam, dl, dgam, ddl, ddgam = Zb[:6]
    a1 = ddl - l * dgam**2 + params.g * np.cos(gam) - params.k * (params.l0 - l) + params.c * dl
    a2 = _u2(l, gam, dl, dgam, ddgam, params.g) / params.l0
    H = _hamiltonian(Zb[:6], Zb[6:12], weights, rho_t) + rho_u * (a1**2 + a2**2)
    assert abs(H) < 1e-6 * rho_t


# --- bvp: seeds, degrees and the continuation path ------------------------------------------


def test_warm_start_from_a_higher_degree_keeps_its_degree(params, asym, monkeypatch):
    T = 0.26
    high = solve_stance(StanceProblem(asym, params, tl.StanceCost(rho_u=1e4), T=T))
    assert high.success and high.n_nodes == 41
    spy = _Spy(bvp.solve_collocation)
    monkeypatch.setattr(bvp, "solve_collocation", spy)
    pr = StanceProblem(asym, params, T=T)
    sol = solve_stance(pr, warm_start=high)
    assert sol.success and sol.seed == "warm"
    assert spy.calls[0]["kw"]["degrees"] == (40, 56, 64)
    assert sol.n_nodes == 41 and sol.message == "collocation: converged (converged at degree 40)"
    assert sol.cost == pytest.approx(_J(asym, T, (1.0, params.l0**2)), rel=1e-9)
    # a mesh finer than the largest degree: the largest degree alone
    x = _cgl(79)
    fine = StanceSolution(
        SolveStatus.CONVERGED, "", duration=T, mesh=(x, _ref_Z(asym, T, pr.weights, x), T)
    )
    sol = solve_stance(pr, warm_start=fine)
    assert spy.calls[1]["kw"]["degrees"] == (64,)
    assert sol.success and sol.seed == "warm" and sol.n_nodes == 65


def test_failed_warm_start_restarts_from_the_exact_optimum(params, nominal, monkeypatch):
    rho_t, W = 2.5e5, (1.0, params.l0**2)
    near = tl.stance_boundary(tl.TouchdownState(gamma=0.1, dx=0.45, dy=-2.5), params)
    warm = solve_stance(StanceProblem(near, params, tl.StanceCost(rho_t=rho_t)))
    assert warm.success and warm.n_nodes == 17
    spy = _Spy(bvp._solve_once, fail=lambda i, *a: i == 0)
    monkeypatch.setattr(bvp, "_solve_once", spy)
    pr = StanceProblem(nominal, params, tl.StanceCost(rho_t=rho_t))
    sol = solve_stance(pr, warm_start=warm)
    assert len(spy.calls) == 2
    _, _, g1, T1, _, d1 = _solve_once_args(spy.calls[0])
    assert T1 == warm.duration and d1 == 16 and isinstance(g1, ChebyshevInterpolant)
    np.testing.assert_array_equal(g1.values, warm.mesh[1])
    _, _, g2, T2, _, d2 = _solve_once_args(spy.calls[1])
    T_ref = _free_time(nominal, rho_t, W, 0.05, 0.6)
    assert T2 == pytest.approx(T_ref, rel=1e-7) and d2 == 0
    s = np.linspace(0, 1, 5)
    ref = _ref_Z(nominal, T2, W, s)
    assert _relZ(g2(s), ref) < 1e-8
    assert sol.success and sol.seed == "exact" and sol.method == "collocation"
    assert sol.iterations == 7 + spy.calls[1]["out"].niter
    assert sol.duration == pytest.approx(T_ref, rel=1e-7)
    assert sol.n_nodes == 17  # the exact seed starts again from the lowest degree


def test_warm_start_seeds_and_fixed_time(params, asym, monkeypatch):
    spy = _Spy(bvp._solve_once)
    monkeypatch.setattr(bvp, "_solve_once", spy)
    pr = StanceProblem(asym, params, T=0.26)
    seed = solve_stance(replace(pr, T=0.24))
    sol = solve_stance(pr, warm_start=seed)
    assert _solve_once_args(spy.calls[1])[3] == 0.26  # a fixed T is the problem's, not the warm one
    assert sol.success and sol.seed == "warm"
    # a warm start without a mesh (a failed one) is ignored
    sol = solve_stance(pr, warm_start=StanceSolution(SolveStatus.MAX_NODES, "no"))
    _, _, g, T0, _, d = _solve_once_args(spy.calls[2])
    assert (T0, d) == (0.26, 0)
    assert np.allclose(g(np.array([0.5])), _ref_Z(asym, 0.26, pr.weights, [0.5]), rtol=1e-10)
    assert sol.success and sol.seed == "exact"


def test_continuation_in_the_effort_weight(params, nominal, monkeypatch):
    spy = _Spy(bvp._solve_once, fail=lambda i, *a: i == 0)
    monkeypatch.setattr(bvp, "_solve_once", spy)
    W = (1.3, params.l0**2)
    pr = StanceProblem(nominal, params, tl.StanceCost(w_l=1.3, rho_u=1e4))  # free T, default ρ_t
    T_nom, rho_ref = _default_rho_t_ref(params, W)
    sol = solve_stance(pr)
    assert len(spy.calls) == 3
    first, *path = [_solve_once_args(c) for c in spy.calls]
    assert first[0] is pr and first[3] == pytest.approx(T_nom, rel=1e-7)
    for (sub, _, _, _, _, d), frac in zip(path, (0.1, 1.0), strict=True):
        assert sub.attitude is None and sub.free_time and d == 0
        assert sub.cost.rho_u == pytest.approx(frac * 1e4, rel=1e-15)
        assert sub.cost.rho_t == pytest.approx(rho_ref, rel=1e-8)  # the default, made explicit
        assert sub.cost.w_l == 1.3 and sub.boundary is nominal
    assert path[0][3] == pytest.approx(T_nom, rel=1e-7)
    s = np.linspace(0, 1, 5)
    ref = _ref_Z(nominal, path[0][3], W, s)
    assert _relZ(path[0][2](s), ref) < 1e-8
    second = spy.calls[1]["out"]
    assert path[1][2] is second.sol and path[1][3] == second.T
    last = spy.calls[2]["out"]
    assert sol.success and sol.seed == "homotopy" and sol.method == "collocation"
    assert sol.iterations == 7 + second.niter + last.niter
    assert sol.duration == last.T
    assert sol.message == "collocation: converged (converged at degree 28)"


def test_continuation_in_the_attitude_target(params, asym, monkeypatch):
    T, dpsi0 = 0.25, 0.2
    end = _psi_of_quintic(asym, T, params, dpsi0, [T])[:, 0]  # where the body ends by itself
    goal = end + np.array([0.001, -0.01])
    spy = _Spy(bvp._solve_once, fail=lambda i, *a: i == 0)
    monkeypatch.setattr(bvp, "_solve_once", spy)
    cost = tl.StanceCost(rho_t=5.0)
    pr = StanceProblem(asym, params, cost, T=T, attitude=AttitudeTarget(*goal), dpsi0=dpsi0)
    sol = solve_stance(pr)
    assert len(spy.calls) == 4
    (p1, o1, g1, T1, _, _), (p2, o2, g2, T2, _, _), *att = [_solve_once_args(c) for c in spy.calls]
    assert p1 is pr and T1 == T and o1.method == "collocation"
    # the problem without attitude terms, the fixed T's own ρ_t kept
    assert p2.attitude is None and p2.cost == cost and p2.T == T and p2.dpsi0 == dpsi0 and T2 == T
    free = spy.calls[1]["out"]
    assert free.status == 0 and free.method == "collocation"  # no attitude: collocation
    # halfway from the free end to the target, then the target
    for (sub, _, _, T0, _, _), lam, k in zip(att, (0.5, 1.0), (1, 2), strict=True):
        want = end + lam * (goal - end)
        assert sub.attitude.psi_T == pytest.approx(want[0], abs=1e-8)
        assert sub.attitude.dpsi_T == pytest.approx(want[1], abs=1e-7)
        assert sub.cost == cost and sub.dpsi0 == dpsi0
        assert T0 == spy.calls[k]["out"].T == T
    s = np.array([0.0, 0.4, 1.0])
    g = att[0][2](s)
    assert g.shape == (16, 3)
    np.testing.assert_array_equal(g[:12], free.sol(s)[:12])
    psi = _psi_of_quintic(asym, T, params, dpsi0, s * T)
    np.testing.assert_allclose(g[12], psi[0], rtol=0, atol=1e-8)
    np.testing.assert_allclose(g[13], psi[1], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(g[14:], 0.0)
    assert att[1][2] is spy.calls[2]["out"].sol
    # the result meets the target and is reported as the continuation's
    assert sol.success and sol.seed == "homotopy" and sol.method == "solve_bvp"
    assert sol.message == CONVERGED_BVP
    assert sol.iterations == 7 + sum(c["out"].niter for c in spy.calls[1:])
    ch = sol.trajectory.evaluate([0.0, T], ("psi", "dpsi"))
    np.testing.assert_allclose(ch["psi"], [0.0, goal[0]], rtol=0, atol=1e-7)
    np.testing.assert_allclose(ch["dpsi"], [dpsi0, goal[1]], rtol=0, atol=1e-6)
    assert sol.cost == pytest.approx(
        _reintegrated(sol.trajectory, params, pr.weights, 0.0, 0.0), rel=1e-5
    )
    assert sol.mesh[1].shape[0] == 16
    # ψ is the solver's own state (not re-integrated from the flat outputs)
    nodes, Z, _ = sol.mesh
    ch = sol.trajectory.evaluate(nodes * T, ("psi", "dpsi"))
    np.testing.assert_allclose(ch["psi"], Z[12], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(ch["dpsi"], Z[13], rtol=1e-13, atol=1e-15)


def test_continuation_in_the_attitude_target_with_a_free_time(params, asym, monkeypatch):
    # The free T moves along the path: each step starts from the previous step's T.
    rho_t, W, dpsi0 = 3e5, (1.0, params.l0**2), 0.2
    T_star = _free_time(asym, rho_t, W, 0.05, 0.6)
    end = _psi_of_quintic(asym, T_star, params, dpsi0, [T_star])[:, 0]
    goal = end + np.array([0.001, -0.01])
    spy = _Spy(bvp._solve_once, fail=lambda i, *a: i == 0)
    monkeypatch.setattr(bvp, "_solve_once", spy)
    cost = tl.StanceCost(rho_t=rho_t)
    pr = StanceProblem(asym, params, cost, attitude=AttitudeTarget(*goal), dpsi0=dpsi0)
    sol = solve_stance(pr)
    calls = [_solve_once_args(c) for c in spy.calls]
    assert len(calls) == 4
    assert calls[0][3] == pytest.approx(T_star, rel=1e-7)
    assert calls[1][0].attitude is None and calls[1][3] == pytest.approx(T_star, rel=1e-7)
    outs = [c["out"] for c in spy.calls]
    assert outs[1].T == pytest.approx(T_star, rel=1e-7)  # ρ_u = 0: the closed form's T*
    want = end + 0.5 * (goal - end)
    assert calls[2][0].attitude.psi_T == pytest.approx(want[0], abs=1e-8)
    assert calls[2][0].attitude.dpsi_T == pytest.approx(want[1], abs=1e-7)
    assert calls[2][3] == outs[1].T and calls[3][3] == outs[2].T
    assert abs(outs[2].T / outs[1].T - 1) > 1e-3 and abs(outs[3].T / outs[2].T - 1) > 1e-3
    assert calls[3][0].attitude.psi_T == pytest.approx(goal[0], rel=1e-12)
    assert sol.success and sol.seed == "homotopy" and sol.branch == "primary"
    assert sol.duration == outs[3].T
    ch = sol.trajectory.evaluate([0.0, sol.duration], ("psi", "dpsi"))
    np.testing.assert_allclose(ch["psi"], [0.0, goal[0]], rtol=0, atol=1e-7)
    np.testing.assert_allclose(ch["dpsi"], [dpsi0, goal[1]], rtol=0, atol=1e-6)


def test_failed_continuation_step_is_reported(params, nominal, monkeypatch):
    # Every collocation call fails: the path stops at its first step, then solve_bvp is tried.
    spy = _Spy(
        bvp._solve_once, fail=lambda i, problem, options, *a: options.method == "collocation"
    )
    monkeypatch.setattr(bvp, "_solve_once", spy)
    pr = StanceProblem(nominal, params, tl.StanceCost(rho_u=1e4), T=0.26)
    sol = solve_stance(pr, SolverOptions(method="collocation", max_nodes=10))
    methods = [_solve_once_args(c)[1].method for c in spy.calls]
    assert methods == ["collocation", "collocation", "solve_bvp", "solve_bvp"]
    assert _solve_once_args(spy.calls[1])[0].cost.rho_u == pytest.approx(1e3, rel=1e-15)
    fallback = _solve_once_args(spy.calls[2])[1]
    assert fallback == SolverOptions(method="solve_bvp", max_nodes=10)
    # max_nodes = 10 is far too few: a failure, never a valid solution
    assert sol.status == SolveStatus.MAX_NODES and not sol.success
    assert sol.seed == "homotopy" and sol.method == "solve_bvp"
    assert sol.message == (
        "forced failure; fell back to solve_bvp: The maximum number of mesh nodes is exceeded."
    )
    assert sol.trajectory is None and sol.mesh is None and math.isnan(sol.cost)
    assert sol.iterations == 14 + sum(c["out"].niter for c in spy.calls[2:])
    assert (
        sol.branch == "fixed"
        and sol.duration == 0.26
        and sol.n_nodes == spy.calls[3]["out"].nodes.size
    )


def test_pure_min_jerk_failure_walks_no_path(params, nominal):
    # ρ_u = 0 without attitude: the exact seed is the whole story, no continuation
    sol = solve_stance(
        StanceProblem(nominal, params, T=0.26), SolverOptions(method="solve_bvp", max_nodes=10)
    )
    assert sol.status == SolveStatus.MAX_NODES and sol.seed == "exact" and not sol.success
    assert sol.trajectory is None and math.isnan(sol.cost) and sol.mesh is None
    assert sol.message == "solve_bvp: The maximum number of mesh nodes is exceeded."


@pytest.mark.parametrize("method", ["collocation", "solve_bvp"])
def test_time_limit_is_a_failed_status(params, nominal, method):
    sol = solve_stance(
        StanceProblem(nominal, params, T=0.26), SolverOptions(time_limit=1e-9, method=method)
    )
    assert sol.status == SolveStatus.TIMEOUT and not sol.success
    who = "collocation" if method == "collocation" else "stance"
    assert sol.message == f"{who} solve exceeded its time limit"
    assert sol.trajectory is None and math.isnan(sol.cost) and math.isnan(sol.duration)
    assert sol.iterations == 0 and sol.n_nodes == 0 and sol.seed == "" and 0 < sol.solve_time < 1


@pytest.mark.parametrize("status", [1, 3])
def test_collocation_statuses_become_messages_and_fall_back(params, nominal, status, monkeypatch):
    def fake(*args, **kw):
        Z = np.zeros((12, 17))
        return CollocationResult(status, "it stalled", Z, 0.26, 4, 0.5, 0.25)

    monkeypatch.setattr(bvp, "solve_collocation", fake)
    sol = solve_stance(StanceProblem(nominal, params, T=0.26))
    first = {1: "polynomial degree limit reached", 3: "it stalled"}[status]
    assert sol.message == f"collocation: {first} (it stalled); fell back to {CONVERGED_BVP}"
    assert sol.success and sol.method == "solve_bvp" and sol.seed == "exact"
    assert sol.cost == pytest.approx(_J(nominal, 0.26, (1.0, params.l0**2)), rel=1e-8)


# --- bvp: statuses from the raw result --------------------------------------------------------


@pytest.fixture(scope="module")
def free_raw(params, nominal):
    """A converged collocation result of a free-time problem, and the problem."""
    pr = StanceProblem(nominal, params, tl.StanceCost(rho_t=2.5e5))
    raw, _, _ = bvp._solve_with_homotopy(pr, SolverOptions(), None, math.inf)
    assert raw.status == 0
    return pr, raw


def _fake_homotopy(monkeypatch, *results):
    calls = []

    def fake(problem, options, warm_start, deadline):
        calls.append((problem, options, warm_start, deadline))
        out = results[len(calls) - 1]
        if isinstance(out, BaseException):
            raise out
        raw, iters, seed = out
        return replace(raw), iters, seed

    monkeypatch.setattr(bvp, "_solve_with_homotopy", fake)
    return calls


def test_window_edges_decide_the_branch(params, free_raw, monkeypatch):
    pr, raw = free_raw
    half = math.pi * math.sqrt(params.m / params.k)
    lo, hi = 0.3 * half, 2.5 * half
    cases = [(lo, True), (np.nextafter(lo, 0.0), False), (hi, True), (np.nextafter(hi, 1.0), False)]
    # J = T ∫₀¹ (wᵀWw + ρ_t) ds with w = −P_acc/(2W): linear in the reported T
    W = pr.weights
    jerk, _ = quad(
        lambda s: float(np.sum(0.25 * raw.sol(s)[10:12, 0] ** 2 / W)), 0, 1, epsrel=1e-12
    )
    for T, inside in cases:
        _fake_homotopy(monkeypatch, (replace(raw, T=T), 5, "exact"))
        sol = solve_stance(pr)
        assert sol.duration == T and sol.iterations == 5 and sol.seed == "exact"
        assert sol.method == "collocation" and sol.n_nodes == raw.nodes.size
        assert (sol.max_residual, sol.bc_residual) == (raw.max_residual, raw.bc_residual)
        if inside:
            assert sol.status == SolveStatus.CONVERGED and sol.branch == "primary"
            assert sol.message == raw.message and sol.trajectory.duration == T
            assert sol.mesh[0] is raw.nodes and sol.mesh[1] is raw.Z and sol.mesh[2] == T
            assert sol.cost == pytest.approx(T * (jerk + 2.5e5), rel=1e-9)
        else:
            assert sol.status == SolveStatus.OUTSIDE_WINDOW and sol.branch == "outside-window"
            assert sol.trajectory is None and sol.mesh is None and math.isnan(sol.cost)
    assert sol.message == "free time T = 0.5554 s converged outside the window [0.0666, 0.555] s"
    _fake_homotopy(monkeypatch, (replace(raw, T=np.nextafter(lo, 0.0)), 5, "exact"))
    assert solve_stance(pr).message == (
        "free time T = 0.06664 s converged outside the window [0.0666, 0.555] s"
    )


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # T = 5e-324: T³ underflows
def test_non_finite_results_are_flagged(params, free_raw, monkeypatch):
    pr, raw = free_raw
    fixed = replace(pr, T=0.26)
    Z = raw.Z.copy()
    Z[3, 4] = math.nan
    msg = "solution contains non-finite values or T <= 0"
    cases = [
        (pr, replace(raw, Z=Z), "primary"),
        (pr, replace(raw, T=-0.1), "outside-window"),
        (fixed, replace(raw, T=0.0), "fixed"),
        (fixed, replace(raw, T=math.inf), "fixed"),
        (fixed, replace(raw, T=math.nan), "fixed"),
    ]
    for problem, r, branch in cases:
        _fake_homotopy(monkeypatch, (r, 2, "warm"))
        sol = solve_stance(problem)
        assert sol.status == SolveStatus.NONFINITE and sol.message == msg and not sol.success
        assert sol.branch == branch and sol.trajectory is None and sol.mesh is None
        assert math.isnan(sol.cost)
    # the smallest positive T is a duration like any other
    _fake_homotopy(monkeypatch, (replace(raw, T=5e-324), 2, "warm"))
    sol = solve_stance(fixed)
    assert (
        sol.status == SolveStatus.CONVERGED
        and sol.branch == "fixed"
        and sol.trajectory.duration == 5e-324
    )


def test_solver_failure_of_solve_bvp_is_not_retried(params, free_raw, monkeypatch):
    pr, raw = free_raw
    bad = replace(raw, status=2, message="solve_bvp: singular", method="solve_bvp")
    calls = _fake_homotopy(monkeypatch, (bad, 3, "homotopy"))
    sol = solve_stance(pr)
    assert len(calls) == 1
    assert sol.status == SolveStatus.SINGULAR_JACOBIAN and sol.message == "solve_bvp: singular"
    assert sol.trajectory is None and sol.mesh is None and math.isnan(sol.cost)
    assert (sol.iterations, sol.seed, sol.method, sol.duration) == (
        3,
        "homotopy",
        "solve_bvp",
        raw.T,
    )


def test_collocation_failure_falls_back_with_the_same_options(params, free_raw, monkeypatch):
    pr, raw = free_raw
    bad = replace(raw, status=3, message="collocation: stuck (x)")
    good = replace(raw, message="solve_bvp: fine", method="solve_bvp")
    calls = _fake_homotopy(monkeypatch, (bad, 4, "exact"), (good, 6, "homotopy"))
    opts = SolverOptions(tol=1e-7, max_nodes=500, time_limit=20.0)
    warm = StanceSolution(SolveStatus.CONVERGED, "", duration=raw.T, mesh=(raw.nodes, raw.Z, raw.T))
    before = time.perf_counter()
    sol = solve_stance(pr, opts, warm_start=warm)
    after = time.perf_counter()
    (p1, o1, w1, d1), (p2, o2, w2, d2) = calls
    assert p1 is pr and p2 is pr and o1 is opts and w1 is warm and w2 is None
    assert o2 == SolverOptions(tol=1e-7, max_nodes=500, time_limit=20.0, method="solve_bvp")
    assert d1 == d2 and before + 20.0 <= d1 <= after + 20.0
    assert sol.success and sol.message == "collocation: stuck (x); fell back to solve_bvp: fine"
    assert (sol.iterations, sol.seed, sol.method) == (10, "homotopy", "solve_bvp")
    assert 0 < sol.solve_time <= after - before


@pytest.mark.parametrize(
    ("exc", "status", "message"),
    [
        (np.linalg.LinAlgError("boom"), SolveStatus.ERROR, "LinAlgError: boom"),
        (ValueError("boom"), SolveStatus.ERROR, "ValueError: boom"),
        (FloatingPointError("boom"), SolveStatus.ERROR, "FloatingPointError: boom"),
        (OverflowError("boom"), SolveStatus.ERROR, "OverflowError: boom"),
        (tl.SolveTimeout("too late"), SolveStatus.TIMEOUT, "too late"),
    ],
)
def test_exceptions_inside_the_solve_become_statuses(
    params, nominal, exc, status, message, monkeypatch
):
    _fake_homotopy(monkeypatch, exc)
    before = time.perf_counter()
    sol = solve_stance(StanceProblem(nominal, params, T=0.26))
    wall = time.perf_counter() - before
    assert sol.status == status and sol.message == message and not sol.success
    assert 0 < sol.solve_time <= wall
    assert math.isnan(sol.cost) and math.isnan(sol.duration) and math.isnan(sol.max_residual)
    assert (sol.trajectory, sol.mesh, sol.branch, sol.seed, sol.method) == (None, None, "", "", "")
    assert sol.iterations == 0 and sol.n_nodes == 0


def test_other_exceptions_propagate(params, nominal, monkeypatch):
    _fake_homotopy(monkeypatch, KeyError("not ours"))
    with pytest.raises(KeyError):
        solve_stance(StanceProblem(nominal, params, T=0.26))


def test_attitude_problems_go_to_solve_bvp(params, asym, monkeypatch):
    T = 0.25
    end = _psi_of_quintic(asym, T, params, 0.0, [T])[:, 0]
    spy = _Spy(bvp.solve_collocation)
    monkeypatch.setattr(bvp, "solve_collocation", spy)
    pr = StanceProblem(asym, params, T=T, attitude=AttitudeTarget(*end))
    sol = solve_stance(pr)
    assert spy.calls == []
    assert sol.success and sol.method == "solve_bvp" and sol.seed == "exact"
    assert sol.message == CONVERGED_BVP
    # the free end is the unconstrained optimum: the closed form again
    assert sol.cost == pytest.approx(_J(asym, T, pr.weights), rel=1e-6)


def test_warm_start_without_attitude_states_is_padded_for_an_attitude_problem(params, asym):
    T, dpsi0 = 0.25, 0.2
    warm = solve_stance(StanceProblem(asym, params, T=T))  # 12 states, 17 collocation nodes
    assert warm.success and warm.mesh[1].shape == (12, 17)
    end = _psi_of_quintic(asym, T, params, dpsi0, [T])[:, 0]
    pr = StanceProblem(asym, params, T=T, attitude=AttitudeTarget(*end), dpsi0=dpsi0)
    s = np.array([0.0, 0.3, 1.0])
    g = bvp._mesh_guess(warm.mesh, pr)(s)
    assert g.shape == (16, 3)  # the attitude rows are added, as zeros
    np.testing.assert_array_equal(g[12:], 0.0)
    assert _relZ(g[:12], _ref_Z(asym, T, pr.weights, s)) < 1e-8


def test_continuation_in_an_effort_weight_below_one(params, asym, monkeypatch):
    spy = _Spy(bvp._solve_once, fail=lambda i, *a: i == 0)
    monkeypatch.setattr(bvp, "_solve_once", spy)
    pr = StanceProblem(asym, params, tl.StanceCost(rho_u=0.5), T=0.25)
    sol = solve_stance(pr)
    assert [_solve_once_args(c)[0].cost.rho_u for c in spy.calls] == [0.5, 0.05, 0.5]
    assert sol.success and sol.seed == "homotopy"


def test_failed_attitude_step_is_reported_as_the_continuation(params, asym, monkeypatch):
    T, dpsi0 = 0.25, 0.2
    end = _psi_of_quintic(asym, T, params, dpsi0, [T])[:, 0]
    spy = _Spy(bvp._solve_once, fail=lambda i, *a: i in (0, 2))
    monkeypatch.setattr(bvp, "_solve_once", spy)
    goal = end + np.array([0.001, -0.01])
    pr = StanceProblem(asym, params, T=T, attitude=AttitudeTarget(*goal), dpsi0=dpsi0)
    sol = solve_stance(pr, SolverOptions(method="solve_bvp"))
    assert len(spy.calls) == 3
    assert sol.status == SolveStatus.BC_TOLERANCE and sol.message == "forced failure"
    assert sol.seed == "homotopy" and sol.method == "solve_bvp"
