"""Reference tests of the simulator's phases, loop and noise against values written out here.

Modules: :mod:`trajlib.sim.phases`, :mod:`trajlib.sim.simulate`, :mod:`trajlib.sim.noise`.
Every expected value comes from physics or arithmetic written out in the test, not from
another path of the modules:

- the flight and stance equations of docs/conventions.md written out (ẍ = 0, ÿ = −g,
  J_leg γ̈ = τ, I_b ψ̈ = −τ; l̈ = l γ̇² − g cos γ + F/m, γ̈ = (g sin γ − 2 l̇ γ̇)/l + τ/(m l²));
  the ground force of a massless leg, N = F cos γ − (τ/l) sin γ, T = −F sin γ − (τ/l) cos γ;
  the energies ½m v² + m g y (+ ½J_leg γ̇²) + ½I_b ψ̇² and ½m(l̇² + l²γ̇²) + m g l cos γ
  + ½k(l0 − l)² + ½I_b ψ̇²;
- the resets written out: the foot at x + l0 sin γ, l̇ = −ẋ sin γ + ẏ cos γ,
  l0 γ̇ = −(ẋ cos γ + ẏ sin γ), the CoM (x_f − l sin γ, l cos γ) and its velocity at
  liftoff, and J_leg γ̇ + I_b ψ̇ kept by the "body" resets;
- the actuator limits at exactly τ_max and F_max and one float step beyond; the pull
  tolerance 1e-9 m g at exactly its value and one step beyond (on a state where N = F_act
  exactly); every refusal with its field, value and reason;
- RK4's one-step formula on a linear ODE, x₁ = (I + Z + Z²/2 + Z³/6 + Z⁴/24) x₀
  + h (I + Z/2 + Z²/6 + Z³/24) B u with Z = hA; free flight is quadratic, so RK4 is exact
  and every flight row is the parabola; event times are the roots of that parabola with
  the touchdown height (the quadratic solved here), the apex ẏ₀/g;
- the passive stance of the loop against scipy's DOP853 on the stance ODE written out,
  the undamped spring-mass energy through a hop, the apex of the projectile from the
  liftoff state; a guard's level reached exactly at a step's end (dyadic numbers);
- step counts, failure times and horizons on dyadic steps (k·2⁻¹⁰ s is an exact float);
- the noise against its own PCG64 stream drawn here with numpy (the documented design:
  one generator, measurement noise drawn in blocks of 4096 steps × 10 signals, process
  noise 2 numbers per redraw), and the documented σ of each signal.

The default hopper has m = I_b = 1; most tests use the conftest's odd hopper (no unit
parameters) so that a division and a multiplication by m or I_b are told apart.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict

import numpy as np
import pytest
from references import NOISE_SIGMA, ODD_HOPPER

from trajlib.model.errors import ParameterError
from trajlib.model.params import GaitTarget, HopperParams
from trajlib.sim.controllers.base import Controller
from trajlib.sim.noise import MEASURED_SIGNALS, NoiseModel, NoiseSource
from trajlib.sim.phases import (
    ACTUATION_FLAGS,
    FLIGHT_DIM,
    LEG_MOMENTUM_MODELS,
    PHASE_CODES,
    PULL_TOLERANCE,
    STANCE_DIM,
    Actuation,
    ContactModel,
    Guard,
    Phase,
    Terrain,
    actuate,
    flight_derivative,
    foot_height,
    liftoff_reset,
    liftoff_reset_body,
    measure_flight,
    measure_stance,
    mechanical_energy,
    phase_table,
    stance_derivative,
    stance_forces,
    touchdown_reset,
    touchdown_reset_body,
)
from trajlib.sim.simulate import (
    DEFAULT_DT,
    FAILURE_REASONS,
    HORIZON_PER_HOP,
    FailureLimits,
    InitialState,
    SimConfig,
    _failure,
    _past,
    apex_state,
    integrate_fixed,
    rk4_step,
    simulate,
)

ODD = ODD_HOPPER
# dyadic numbers: every product below is an exact float (boundaries to the last bit)
DYADIC = dict(m=1.0, k=256.0, c=0.0, l0=0.5, l_min=0.25, g=8.0, mu=0.5)
DT2 = 2.0**-10  # s: k·DT2 is an exact float


@pytest.fixture
def p():
    """The conftest's odd hopper: no unit mass, inertia or length."""
    return HopperParams(**ODD)


@pytest.fixture
def dy():
    return HopperParams(**DYADIC)


def _up(v):
    return float(np.nextafter(v, math.inf))


def _down(v):
    return float(np.nextafter(v, -math.inf))


def _refused(call, field, value, reason):
    with pytest.raises(ParameterError) as info:
        call()
    err = info.value
    assert err.field == field
    assert err.reason == reason
    if isinstance(value, float) and math.isnan(value):
        assert math.isnan(err.value)
    else:
        assert err.value == value and type(err.value) is type(value)
    assert field in str(err) and reason in str(err)


# --- the tables of the model ------------------------------------------------------------


def test_constants_of_the_hybrid_model():
    assert (FLIGHT_DIM, STANCE_DIM) == (8, 7)
    assert PHASE_CODES == {"ascent": 0, "descent": 1, "loading": 2, "loaded": 3}
    assert list(PHASE_CODES) == ["ascent", "descent", "loading", "loaded"]
    assert LEG_MOMENTUM_MODELS == ("ground", "body")
    assert PULL_TOLERANCE == 1e-9
    assert ACTUATION_FLAGS == {"F_act_saturated": 1, "tau_saturated": 2, "unloaded": 4}
    assert DEFAULT_DT == 1e-4 and HORIZON_PER_HOP == 3.0
    assert FAILURE_REASONS == (
        "fall",
        "slip",
        "leg_length",
        "leg_angle",
        "attitude",
        "no_touchdown",
        "stuck_in_stance",
        "nonfinite",
    )
    assert MEASURED_SIGNALS == ("x", "y", "dx", "dy", "l", "gamma", "dl", "dgamma", "psi", "dpsi")


def test_contact_model_defaults_and_refusals():
    c = ContactModel()
    assert (c.normal_on, c.normal_off, c.leg_momentum) == (0.1, 0.01, "ground")
    c = ContactModel(normal_on=1, normal_off=0.5, leg_momentum="body")
    assert (c.normal_on, c.normal_off, c.leg_momentum) == (1.0, 0.5, "body")
    assert type(c.normal_on) is float and type(ContactModel(normal_off=0.05).normal_off) is float
    assert type(ContactModel(normal_on=2, normal_off=1).normal_off) is float
    _refused(lambda: ContactModel(normal_on=0), "contact.normal_on", 0, "must be > 0")
    _refused(lambda: ContactModel(normal_off=-1.0), "contact.normal_off", -1.0, "must be > 0")
    # off must lie strictly below on: equal is refused, one float step below accepted
    _refused(
        lambda: ContactModel(normal_on=0.2, normal_off=0.2),
        "contact.normal_off",
        0.2,
        "must be < normal_on = 0.2",
    )
    assert ContactModel(normal_on=0.2, normal_off=_down(0.2)).normal_off == _down(0.2)
    _refused(
        lambda: ContactModel(leg_momentum="Body"),
        "contact.leg_momentum",
        "Body",
        "must be one of ('ground', 'body')",
    )


def test_terrain_height_is_piecewise_constant_and_closed_on_the_left():
    t = Terrain((0.2, 0.5), (0.01, -0.02, 0.03))
    assert (t.height(-5.0), t.height(_down(0.2))) == (0.01, 0.01)
    assert (t.height(0.2), t.height(_down(0.5))) == (-0.02, -0.02)
    assert (t.height(0.5), t.height(9.0)) == (0.03, 0.03)
    assert not t.flat
    flat = Terrain()
    assert flat.flat and flat.height(3.0) == 0.0
    assert (flat.edges, flat.heights) == ((), (0.0,))
    assert Terrain((1.0,), (0.0, 0.0)).flat
    assert not Terrain((1.0,), (0.0, 1e-3)).flat and not Terrain((1.0,), (-1e-3, 0.0)).flat
    t = Terrain([1], [0, 0.1])  # lists and integers are stored as tuples of floats
    assert (t.edges, t.heights) == ((1.0,), (0.0, 0.1))
    assert type(t.edges) is tuple and type(t.heights) is tuple
    assert type(t.edges[0]) is float and type(t.heights[0]) is float


def test_terrain_refusals():
    inf = math.inf
    _refused(lambda: Terrain((inf,), (0.0, 0.0)), "terrain", ((inf,), (0.0, 0.0)), "must be finite")
    _refused(lambda: Terrain((), (-inf,)), "terrain", ((), (-inf,)), "must be finite")
    for edges in ((0.5, 0.5), (0.6, 0.5), (0.1, 0.3, 0.2)):
        heights = (0.0,) * (len(edges) + 1)
        _refused(
            lambda e=edges, h=heights: Terrain(e, h),
            "terrain.edges",
            edges,
            "must be strictly increasing",
        )
    assert Terrain((0.5, _up(0.5)), (0.0, 0.0, 0.0)).edges == (0.5, _up(0.5))
    _refused(lambda: Terrain((0.5,), (0.0,)), "terrain.heights", 1, "must have len(edges) + 1 = 2")
    _refused(
        lambda: Terrain((0.5,), (0.0, 0.0, 0.0)),
        "terrain.heights",
        3,
        "must have len(edges) + 1 = 2",
    )
    # |h| up to 0.1 m: exactly 0.1 is allowed, one float step beyond is not, either sign
    assert Terrain((0.0,), (0.1, -0.1)).heights == (0.1, -0.1)
    for h in (_up(0.1), -_up(0.1)):
        _refused(lambda h=h: Terrain((), (h,)), "terrain.heights", (h,), "must lie in ±0.1 m")


def test_terrain_steps_is_a_seeded_staircase():
    t = Terrain.steps(0.02, 0.3, 6, seed=5)
    signs = np.random.default_rng(5).choice((-1.0, 1.0), size=6)
    np.testing.assert_allclose(t.edges, 0.15 + 0.3 * np.arange(7), rtol=0, atol=1e-15)
    assert t.heights == (0.0, *(0.02 * signs).tolist(), 0.0)
    assert len(t.edges) == 7 and all(abs(h) == 0.02 for h in t.heights[1:-1])
    # the documented default seed is 0, and another seed gives other signs
    assert Terrain.steps(0.02, 0.3, 6) == Terrain.steps(0.02, 0.3, 6, seed=0)
    assert Terrain.steps(0.02, 0.3, 6, seed=1) != Terrain.steps(0.02, 0.3, 6, seed=0)
    t = Terrain.steps(0.01, 0.25, 2, seed=3, start=1.0)
    assert t.edges == (1.0, 1.25, 1.5) and len(t.heights) == 4
    one = Terrain.steps(0.03, 0.5, 1)
    assert one.edges == (0.25, 0.75) and one.heights[0] == one.heights[2] == 0.0
    assert abs(one.heights[1]) == 0.03
    assert Terrain.steps(0.0, 0.3, 3).flat
    _refused(lambda: Terrain.steps(0.02, 0.3, 0), "terrain.count", 0, "must be >= 1")
    _refused(lambda: Terrain.steps(0.02, 0.3, 0.5), "terrain.count", 0.5, "must be >= 1")
    _refused(lambda: Terrain.steps(0.02, 0.0, 2), "terrain.length", 0.0, "must be > 0")


# --- the plant's actuation ---------------------------------------------------------------

X_ST = (0.43, 0.15, -0.8, 0.6, 0.02, -0.3, 0.1)  # stance: compressed, closing, swinging
X_FL = (0.3, 0.9, 0.45, -1.2, 0.11, -0.7, 0.04, 0.25)  # flight


def _passive(p, x):
    """k(l0 − l) − c l̇, written out."""
    return p.k * (p.l0 - x[0]) - p.c * x[2]


@pytest.fixture
def lim():
    """The odd hopper with its own actuator limits (not the defaults 5 N·m and 100 N)."""
    return HopperParams(**ODD, tau_max=3.5, F_max=60.0)


def test_actuation_defaults():
    a = Actuation()
    assert (a.saturate, a.unilateral) == (True, True)


def test_actuate_saturates_the_torque_at_exactly_tau_max(lim):
    on = Actuation()
    for tau in (3.5, -3.5, 0.0, 1.25):
        assert actuate("flight", X_FL, (7.0, tau), lim, on) == ((7.0, tau), 0)
    assert actuate("flight", X_FL, (7.0, _up(3.5)), lim, on) == ((7.0, 3.5), 2)
    assert actuate("flight", X_FL, (-1e6, _down(-3.5)), lim, on) == ((-1e6, -3.5), 2)
    assert actuate("flight", X_FL, (0.0, -40.0), lim, on) == ((0.0, -3.5), 2)
    # in flight F_act has no effect and is passed on as it is, beyond F_max too
    assert actuate("flight", X_FL, (1e6, 0.5), lim, on) == ((1e6, 0.5), 0)
    off = Actuation(saturate=False, unilateral=False)
    assert actuate("flight", X_FL, (1e6, 40.0), lim, off) == ((1e6, 40.0), 0)
    assert actuate("stance", X_ST, (1e6, -40.0), lim, off) == ((1e6, -40.0), 0)


def test_actuate_saturates_the_total_leg_force_at_exactly_f_max(lim):
    free = Actuation(unilateral=False)
    passive = _passive(lim, X_ST)
    hi, lo = lim.F_max - passive, -lim.F_max - passive
    assert passive == pytest.approx(260.0 * 0.09 + 1.4 * 0.8, rel=1e-14)
    assert actuate("stance", X_ST, (hi, 0.5), lim, free) == ((hi, 0.5), 0)
    assert actuate("stance", X_ST, (lo, 0.5), lim, free) == ((lo, 0.5), 0)
    assert actuate("stance", X_ST, (_up(hi), 0.5), lim, free) == ((hi, 0.5), 1)
    assert actuate("stance", X_ST, (_down(lo), 0.5), lim, free) == ((lo, 0.5), 1)
    (F_act, tau), flags = actuate("stance", X_ST, (1e4, 50.0), lim, free)
    assert (F_act + passive, tau, flags) == (pytest.approx(60.0, rel=1e-15), 3.5, 3)
    (F_act, tau), flags = actuate("stance", X_ST, (-1e4, -50.0), lim, free)
    assert (F_act + passive, tau, flags) == (pytest.approx(-60.0, rel=1e-15), -3.5, 3)
    assert actuate("stance", X_ST, (1e4, 50.0), lim, Actuation(False, False)) == ((1e4, 50.0), 0)


def test_actuate_does_not_pull_on_the_ground(lim):
    # At l = l0, l̇ = 0, γ = 0 the passive force is 0 and N = F_act exactly (any τ).
    x = (lim.l0, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0)
    tol = -1e-9 * lim.m * lim.g  # N: the round-off of a planned N = 0, not a pull
    assert stance_forces(x, (tol, 1.0), lim)[1] == tol
    assert actuate("stance", x, (tol, 1.0), lim, Actuation()) == ((tol, 1.0), 0)
    assert actuate("stance", x, (_down(tol), 1.0), lim, Actuation()) == ((0.0, 0.0), 4)
    # a pull is not transmitted: F = τ = 0, so the actuator cancels spring and damper
    passive = _passive(lim, X_ST)
    for act, flags in ((Actuation(), 4), (Actuation(saturate=False), 4)):
        (F_act, tau), got = actuate("stance", X_ST, (-passive - 1.0, 2.0), lim, act)
        assert (F_act, tau, got) == (-passive, 0.0, flags)
        assert stance_forces(X_ST, (F_act, tau), lim) == pytest.approx((0.0, 0.0, 0.0), abs=1e-14)
    # saturated and unloaded: every bit that acted
    assert actuate("stance", X_ST, (-1e4, 50.0), lim, Actuation()) == ((-passive, 0.0), 7)
    assert actuate("stance", X_ST, (-1e4, 0.0), lim, Actuation()) == ((-passive, 0.0), 5)
    # the pull test uses the saturated torque: N > 0 at τ_max, N < 0 at the command
    s, c = math.sin(X_ST[1]), math.cos(X_ST[1])
    F = (lim.tau_max + 1.0) * s / (X_ST[0] * c)  # N(τ_max) = s/l > 0, N(τ_max + 2) < 0
    (F_act, tau), flags = actuate("stance", X_ST, (F - passive, 5.5), lim, Actuation())
    assert (F_act, tau, flags) == (F - passive, 3.5, 2)
    pulled = actuate("stance", X_ST, (F - passive, 5.5), lim, Actuation(saturate=False))
    assert pulled == ((-passive, 0.0), 4)
    # with the contact bilateral the pull is applied as commanded
    assert actuate("stance", X_ST, (-passive - 1.0, 2.0), lim, Actuation(True, False)) == (
        (-passive - 1.0, 2.0),
        0,
    )


# --- the continuous dynamics --------------------------------------------------------------


def test_flight_derivative_is_ballistic_with_the_hip_torque(p):
    tau = 0.8
    d = flight_derivative(X_FL, (55.0, tau), p)
    assert type(d) is tuple
    assert d == (0.45, -1.2, 0.0, -p.g, -0.7, tau / p.J_leg, 0.25, -tau / p.I_b)
    assert d[5] == pytest.approx(0.8 / 0.13, rel=1e-15) and d[7] == pytest.approx(-0.8 / 0.6)
    # at rest (every rate 0, on Python floats)
    rest = flight_derivative((0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (0.0, 0.0), p)
    assert rest == (0.0, 0.0, 0.0, -p.g, 0.0, 0.0, 0.0, 0.0)
    # vectorised along a trailing time axis: the constant rows take the state's shape
    xs = [np.full(3, v) for v in X_FL]
    d = flight_derivative(xs, (0.0, np.array([0.1, 0.2, 0.3])), p)
    assert np.shape(d[2]) == (3,) and np.shape(d[3]) == (3,)
    np.testing.assert_array_equal(d[2], 0.0)
    np.testing.assert_array_equal(d[3], -p.g)
    np.testing.assert_allclose(d[5], np.array([0.1, 0.2, 0.3]) / 0.13, rtol=1e-15)


def _stance_rates(p, x, u):
    """The stance equations of docs/conventions.md written out."""
    l, g, dl, dg = x[:4]
    F = p.k * (p.l0 - l) - p.c * dl + u[0]
    ddl = l * dg**2 - p.g * math.cos(g) + F / p.m
    ddg = (p.g * math.sin(g) - 2 * dl * dg) / l + u[1] / (p.m * l**2)
    return (dl, dg, ddl, ddg, x[5], -u[1] / p.I_b, 0.0)


def test_stance_derivative_is_the_massless_leg_model(p):
    u = (4.0, 0.7)
    d = stance_derivative(X_ST, u, p)
    assert type(d) is tuple and len(d) == 7
    assert d == pytest.approx(_stance_rates(p, X_ST, u), rel=1e-14, abs=1e-14)
    x0 = (0.47, -0.2, 0.0, 0.0, 0.0, 0.0, 0.0)  # at rest on Python floats
    assert stance_derivative(x0, (0.0, 0.0), p) == pytest.approx(
        _stance_rates(p, x0, (0.0, 0.0)), rel=1e-14, abs=1e-14
    )
    xs = [np.full(4, v) for v in X_ST]
    d = stance_derivative(xs, (4.0, 0.7), p)
    assert np.shape(d[5]) == (4,) and np.shape(d[6]) == (4,)
    np.testing.assert_array_equal(d[6], 0.0)
    np.testing.assert_allclose(d[5], -0.7 / 0.6, rtol=1e-15)


def test_stance_forces_of_a_massless_leg(p):
    u = (4.0, 0.7)
    l, g = X_ST[0], X_ST[1]
    F = p.k * (p.l0 - l) - p.c * X_ST[2] + u[0]
    ft = u[1] / l
    F_got, N, T = stance_forces(X_ST, u, p)
    assert F_got == pytest.approx(F, rel=1e-15)
    assert N == pytest.approx(F * math.cos(g) - ft * math.sin(g), rel=1e-14)
    assert T == pytest.approx(-F * math.sin(g) - ft * math.cos(g), rel=1e-14)
    # a static leg: N = F cos γ, T = −F sin γ
    _, N, T = stance_forces(X_ST, (u[0], 0.0), p)
    assert (N, T) == pytest.approx((F * math.cos(g), -F * math.sin(g)), rel=1e-14)


def test_guards_and_measurements(p):
    table = phase_table(p)
    apex, td = table["ascent"].guards
    assert apex.fn(X_FL, (0.0, 0.0), p) == -1.2
    assert td.fn(X_FL, (0.0, 0.0), p) == pytest.approx(0.9 - 0.52 * math.cos(0.11), rel=1e-15)
    loaded, full_leg = table["loading"].guards
    assert full_leg.fn(X_ST, (0.0, 0.0), p) == pytest.approx(0.43 - 0.52, rel=1e-14)
    u = (4.0, 0.7)
    N = stance_forces(X_ST, u, p)[1]
    assert loaded.fn(X_ST, u, p) == N and table["loaded"].guards[0].fn(X_ST, u, p) == N
    assert measure_flight(X_FL, p) == [0.3, 0.9, 0.45, -1.2, 0.52, 0.11, 0.0, -0.7, 0.04, 0.25]
    l, g, dl, dg, psi, dpsi, xf = X_ST
    s, c = math.sin(g), math.cos(g)
    m = measure_stance(X_ST, p)
    assert type(m) is list and all(type(v) is float for v in m)
    ref = [xf - l * s, l * c, -dl * s - l * dg * c, dl * c - l * dg * s, l, g, dl, dg, psi, dpsi]
    assert m == pytest.approx(ref, rel=1e-14, abs=1e-15)


def test_touchdown_reset_keeps_the_com_velocity_and_pins_the_foot(p):
    x, y, dx, dy_, g, dg, psi, dpsi = X_FL
    s, c = math.sin(g), math.cos(g)
    dl = -dx * s + dy_ * c
    dgam = -(dx * c + dy_ * s) / p.l0
    out = touchdown_reset(X_FL, p)
    assert type(out) is tuple and len(out) == STANCE_DIM
    assert all(type(v) is float for v in out[2:4])
    assert out == pytest.approx((0.52, g, dl, dgam, psi, dpsi, x + 0.52 * s), rel=1e-14)
    # the stance rates give back the flight CoM velocity (polar → Cartesian by hand)
    vx = -out[2] * s - p.l0 * out[3] * c
    vy = out[2] * c - p.l0 * out[3] * s
    assert (vx, vy) == pytest.approx((dx, dy_), rel=1e-14)
    # "body": the leg's J_leg γ̇ goes to the body, J_leg γ̇ + I_b ψ̇ = I_b ψ̇⁺
    body = touchdown_reset_body(X_FL, p)
    assert type(body) is tuple and body[:5] == out[:5] and body[6] == out[6]
    assert body[5] == pytest.approx(dpsi + 0.13 / 0.6 * dg, rel=1e-15)
    assert p.I_b * body[5] == pytest.approx(p.J_leg * dg + p.I_b * dpsi, rel=1e-14)


def test_liftoff_reset_places_the_com_over_the_foot(p):
    l, g, dl, dg, psi, dpsi, xf = X_ST
    s, c = math.sin(g), math.cos(g)
    out = liftoff_reset(X_ST, p)
    assert type(out) is tuple and len(out) == FLIGHT_DIM
    assert all(type(v) is float for v in out[:4])
    ref = (xf - l * s, l * c, -dl * s - l * dg * c, dl * c - l * dg * s, g, dg, psi, dpsi)
    assert out == pytest.approx(ref, rel=1e-14)
    body = liftoff_reset_body(X_ST, p)
    assert type(body) is tuple and body[:7] == out[:7]
    assert body[7] == pytest.approx(dpsi - 0.13 / 0.6 * dg, rel=1e-15)
    assert p.J_leg * dg + p.I_b * body[7] == pytest.approx(p.I_b * dpsi, rel=1e-14)


def test_mechanical_energy_of_each_contact(p):
    x, y, dx, dy_, g, dg, psi, dpsi = X_FL
    e_com = 0.5 * 1.7 * (dx**2 + dy_**2) + 1.7 * 9.7 * y + 0.5 * 0.6 * dpsi**2
    e_leg = 0.5 * 0.13 * dg**2
    assert mechanical_energy("flight", X_FL, p) == pytest.approx(e_com + e_leg, rel=1e-15)
    assert mechanical_energy("flight", X_FL, p, True) == pytest.approx(e_com + e_leg, rel=1e-15)
    assert mechanical_energy("flight", X_FL, p, False) == pytest.approx(e_com, rel=1e-15)
    l, g, dl, dg, psi, dpsi, _ = X_ST
    e = (
        0.5 * 1.7 * (dl**2 + l**2 * dg**2)
        + 1.7 * 9.7 * l * math.cos(g)
        + 0.5 * 260.0 * (0.52 - l) ** 2
        + 0.5 * 0.6 * dpsi**2
    )
    assert mechanical_energy("stance", X_ST, p) == pytest.approx(e, rel=1e-15)
    assert mechanical_energy("stance", X_ST, p, False) == pytest.approx(e, rel=1e-15)


# --- the phase table ------------------------------------------------------------------------


def _fields(g):
    return (g.name, g.direction, g.target, g.level, g.enabled, g.input_driven)


def test_phase_table_phases_and_guards(p):
    table = phase_table(p)
    assert list(table) == ["ascent", "descent", "loading", "loaded"]
    contact = {"ascent": "flight", "descent": "flight", "loading": "stance", "loaded": "stance"}
    for name, ph in table.items():
        assert type(ph) is Phase and ph.name == name and ph.contact == contact[name]
        assert ph.code == PHASE_CODES[name]
        flight = contact[name] == "flight"
        assert ph.derivative is (flight_derivative if flight else stance_derivative)
        assert ph.measure is (measure_flight if flight else measure_stance)
    apex, td = table["ascent"].guards
    assert _fields(apex) == ("apex", -1, "descent", 0.0, None, False) and apex.reset is None
    assert _fields(td) == ("touchdown", -1, "loading", 0.0, None, False)
    assert td.fn is foot_height and td.reset is touchdown_reset
    assert table["descent"].guards == (td,)
    loaded, full_leg = table["loading"].guards
    mg = 1.7 * 9.7
    assert _fields(loaded)[:3] == ("loaded", 1, "loaded") and loaded.reset is None
    assert loaded.level == pytest.approx(0.1 * mg, rel=1e-15)
    assert (loaded.enabled, loaded.input_driven) == (None, True)
    assert _fields(full_leg) == ("liftoff", 1, "ascent", 0.0, None, False)
    assert full_leg.reset is liftoff_reset
    liftoff, full_leg2 = table["loaded"].guards
    assert full_leg2 == full_leg
    assert (liftoff.name, liftoff.direction, liftoff.target) == ("liftoff", -1, "ascent")
    assert liftoff.reset is liftoff_reset and liftoff.input_driven is True
    assert liftoff.level == pytest.approx(0.01 * mg, rel=1e-15)
    # enabled only while the leg extends: l̇ = 0 is not extending
    for dl, on in ((0.0, False), (1e-300, True), (-0.3, False), (0.3, True)):
        x = (0.45, 0.1, dl, 0.0, 0.0, 0.0, 0.0)
        assert liftoff.enabled(x, (0.0, 0.0), p) is on
    # the signed value is direction·(fn − level)
    u = (4.0, 0.7)
    N = stance_forces(X_ST, u, p)[1]
    assert loaded.value(X_ST, u, p) == pytest.approx(N - 0.1 * mg, rel=1e-14)
    assert liftoff.value(X_ST, u, p) == pytest.approx(0.01 * mg - N, rel=1e-14)
    assert apex.value(X_FL, u, p) == 1.2
    assert phase_table(p, None, None)["loaded"].guards[0].level == liftoff.level


def test_guard_defaults():
    g = Guard("g", foot_height, 1, "descent")
    assert (g.reset, g.level, g.enabled, g.input_driven) == (None, 0.0, None, False)


def test_phase_table_contact_model(p):
    table = phase_table(p, ContactModel(normal_on=0.3, normal_off=0.05, leg_momentum="body"))
    mg = 1.7 * 9.7
    assert table["loading"].guards[0].level == pytest.approx(0.3 * mg, rel=1e-15)
    assert table["loaded"].guards[0].level == pytest.approx(0.05 * mg, rel=1e-15)
    assert table["ascent"].guards[1].reset is touchdown_reset_body
    assert table["loading"].guards[1].reset is liftoff_reset_body
    assert table["loaded"].guards[0].reset is liftoff_reset_body
    assert table["loaded"].guards[1].reset is liftoff_reset_body


def test_phase_table_on_terrain(p):
    terrain = Terrain((0.4,), (0.0, 0.03))
    for momentum in ("ground", "body"):
        table = phase_table(p, ContactModel(leg_momentum=momentum), terrain)
        td = table["descent"].guards[0]
        assert td is table["ascent"].guards[1]
        # the foot, not the CoM, decides the ground height under it
        x = (0.35, 0.9, 0.4, -1.0, 0.11, 0.0, 0.0, 0.0)  # CoM before the edge, foot past it
        ref = 0.9 - 0.52 * math.cos(0.11) - 0.03
        assert td.fn(x, (0.0, 0.0), p) == pytest.approx(ref, rel=1e-14)
        x = (0.35, 0.9, 0.4, -1.0, -0.11, 0.0, 0.0, 0.0)  # foot behind the CoM, before it
        assert td.fn(x, (0.0, 0.0), p) == pytest.approx(0.9 - 0.52 * math.cos(0.11), rel=1e-14)
        # liftoff: y = h(x_foot) + l cos γ, with the foot past the edge and the CoM before
        l, g, dl, dg, psi, dpsi, _ = X_ST
        x = (l, g, dl, dg, psi, dpsi, 0.41)
        assert 0.41 - l * math.sin(g) < 0.4
        s, c = math.sin(g), math.cos(g)
        dpsi_lo = dpsi - (0.13 / 0.6 * dg if momentum == "body" else 0.0)
        ref = (0.41 - l * s, l * c + 0.03, -dl * s - l * dg * c, dl * c - l * dg * s)
        for guard in (table["loading"].guards[1], table["loaded"].guards[0]):
            out = guard.reset(x, p)
            assert type(out) is tuple and len(out) == 8
            assert out == pytest.approx((*ref, g, dg, psi, dpsi_lo), rel=1e-14)
        m = table["loaded"].measure(x, p)
        assert type(m) is list and len(m) == 10
        assert m == pytest.approx([*ref, l, g, dl, dg, psi, dpsi], rel=1e-14)
        assert table["loading"].measure(x, p) == m
    # flat ground given explicitly: the guards and resets of flat ground, unchanged
    table = phase_table(p, None, Terrain((0.4,), (0.0, 0.0)))
    assert table["descent"].guards[0].fn is foot_height
    assert table["loaded"].guards[0].reset is liftoff_reset
    assert table["loaded"].measure is measure_stance


# --- simulate: options and initial states -------------------------------------------------

LIMIT_DEFAULTS = {
    "fall_height": 0.2,
    "gamma_max": 1.0,
    "psi_max": 0.5,
    "slip_deadband": 0.05,
    "max_flight_time": 3.0,
    "max_stance_time": 1.5,
}


def test_failure_limits_defaults_and_refusals():
    assert asdict(FailureLimits()) == LIMIT_DEFAULTS
    for name in LIMIT_DEFAULTS:
        lim = FailureLimits(**{name: 2})
        assert getattr(lim, name) == 2.0 and type(getattr(lim, name)) is float
        _refused(lambda n=name: FailureLimits(**{n: 0.0}), f"limits.{name}", 0.0, "must be > 0")


def test_sim_config_defaults_horizon_and_refusals():
    c = SimConfig()
    assert (c.dt, c.hops, c.t_max, c.horizon) == (1e-4, 10, None, 30.0)
    assert c.limits == FailureLimits() and c.contact == ContactModel()
    assert c.actuation == Actuation() and c.terrain == Terrain()
    assert SimConfig(hops=2).horizon == 6.0 and SimConfig(hops=1).horizon == 3.0
    assert SimConfig(hops=2, t_max=0.25).horizon == 0.25
    c = SimConfig(dt=1, hops=2.0)
    assert (c.dt, c.hops) == (1.0, 2) and type(c.dt) is float and type(c.hops) is int
    assert SimConfig(hops=1).hops == 1
    _refused(lambda: SimConfig(hops=0), "hops", 0, "must be >= 1")
    _refused(lambda: SimConfig(hops=0.5), "hops", 0.5, "must be >= 1")
    _refused(lambda: SimConfig(dt=0.0), "dt", 0.0, "must be > 0")
    # a hard stop that would run no step (or never stop) is refused, not a silent empty run
    assert SimConfig(t_max=1).t_max == 1.0 and type(SimConfig(t_max=1).t_max) is float
    for bad in (0.0, -1.0):
        _refused(lambda b=bad: SimConfig(t_max=b), "t_max", bad, "must be > 0")
    _refused(lambda: SimConfig(t_max=math.nan), "t_max", math.nan, "must be finite")
    _refused(lambda: SimConfig(t_max=math.inf), "t_max", math.inf, "must be finite")
    _refused(lambda: SimConfig(hops=math.nan), "hops", math.nan, "must be finite")
    _refused(lambda: SimConfig(hops=math.inf), "hops", math.inf, "must be finite")


def test_initial_state_and_apex_state():
    s = InitialState("loaded", [1, 2, 3])
    assert s.phase == "loaded" and s.x == (1.0, 2.0, 3.0) and type(s.x[0]) is float
    _refused(
        lambda: InitialState("stance", (0.0,)),
        "initial.phase",
        "stance",
        "must be one of ('ascent', 'descent', 'loading', 'loaded')",
    )
    _refused(
        lambda: InitialState("descent", (0.0, math.inf)),
        "initial.x",
        (0.0, math.inf),
        "must be finite",
    )
    a = apex_state(0.8, 0.4)
    assert (a.phase, a.x) == ("descent", (0.0, 0.8, 0.4, 0.0, 0.0, 0.0, 0.0, 0.0))
    a = apex_state(0.9, 0.3, 0.1, -0.2, 0.03, 0.4, 1.5)
    assert a.x == (1.5, 0.9, 0.3, 0.0, 0.1, -0.2, 0.03, 0.4)
    a = apex_state(0.9, 0.3, gamma=0.1, dgamma=-0.2, psi=0.03, dpsi=0.4, x=1.5)
    assert a.x == (1.5, 0.9, 0.3, 0.0, 0.1, -0.2, 0.03, 0.4)


# --- RK4 ------------------------------------------------------------------------------------

A_LIN = np.array([[-0.7, 1.3, 0.2], [-2.1, -0.4, 0.9], [0.5, -1.1, -0.3]])
B_LIN = np.array([[0.6, -0.2], [0.0, 1.5], [-0.8, 0.4]])
U_LIN = (0.9, -1.7)
X_LIN = (0.4, -1.2, 2.3)
H_LIN = 0.37
TOKEN = object()  # the params argument, passed through to f


def _linear(x, u, params):
    assert params is TOKEN
    return (A_LIN @ np.asarray(x) + B_LIN @ np.asarray(u)).tolist()


def _rk4_matrices(h):
    """RK4's one step on ẋ = A x + B u: x₁ = M x₀ + c (the series in Z = hA written out)."""
    eye, Z = np.eye(3), h * A_LIN
    M = eye + Z + Z @ Z / 2 + Z @ Z @ Z / 6 + Z @ Z @ Z @ Z / 24
    Q = eye + Z / 2 + Z @ Z / 6 + Z @ Z @ Z / 24
    return M, h * Q @ B_LIN @ np.asarray(U_LIN)


def test_rk4_step_is_the_classical_formula_on_a_linear_ode():
    M, c = _rk4_matrices(H_LIN)
    x1 = rk4_step(_linear, X_LIN, U_LIN, H_LIN, TOKEN)
    assert type(x1) is list and len(x1) == 3
    np.testing.assert_allclose(x1, M @ np.asarray(X_LIN) + c, rtol=1e-14, atol=1e-14)
    # a scalar: x₁ = x₀(1 + z + z²/2 + z³/6 + z⁴/24), z = λh
    lam, h = -1.9, 0.45
    z = lam * h
    x1 = rk4_step(lambda x, u, q: [lam * x[0]], [2.0], (), h, None)
    assert x1 == [pytest.approx(2.0 * (1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24), rel=1e-15)]


def test_rk4_step_refuses_a_derivative_of_another_length():
    calls = []

    def short_last(x, u, params):  # the fourth stage comes back one entry short
        calls.append(1)
        return [1.0] * (len(x) - (len(calls) == 4))

    with pytest.raises(ValueError):
        rk4_step(short_last, [0.0, 0.0, 0.0], (), 0.1, None)
    assert len(calls) == 4


def test_integrate_fixed_repeats_the_step():
    M, c = _rk4_matrices(0.2)
    out = integrate_fixed(_linear, (0, 1, -2), U_LIN, 0.2, 3.0, TOKEN)
    assert out.shape == (4, 3) and out.dtype == np.float64
    x = np.array([0.0, 1.0, -2.0])
    np.testing.assert_array_equal(out[0], x)
    for k in range(1, 4):
        x = M @ x + c
        np.testing.assert_allclose(out[k], x, rtol=1e-13, atol=1e-13)
    assert integrate_fixed(_linear, X_LIN, U_LIN, 0.2, 0, TOKEN).shape == (1, 3)


# --- failure checks ------------------------------------------------------------------------


def test_flight_failures_at_and_beyond_each_limit(p):
    lim = FailureLimits()
    ok = [0.0, 0.5, 3.0, -3.0, 0.2, 5.0, 0.1, -5.0]  # any other index would fail a limit

    def at(**kv):
        x = list(ok)
        for i, v in kv.items():
            x[int(i[1:])] = v
        return _failure("flight", x, (0.0, 0.0), p, lim)

    assert at() is None
    assert at(i1=0.2) is None and at(i1=_down(0.2)) == "fall"
    assert at(i4=1.0) is None and at(i4=-1.0) is None
    assert at(i4=_up(1.0)) == "leg_angle" and at(i4=_down(-1.0)) == "leg_angle"
    assert at(i6=0.5) is None and at(i6=-0.5) is None
    assert at(i6=_up(0.5)) == "attitude" and at(i6=_down(-0.5)) == "attitude"
    # checked in order: non-finite, fall, leg angle, attitude
    assert at(i1=0.1, i4=2.0, i6=2.0) == "fall"
    assert at(i4=2.0, i6=2.0) == "leg_angle"
    for bad in (math.nan, math.inf, -math.inf):
        assert at(i0=bad) == "nonfinite" and at(i7=bad, i1=0.0) == "nonfinite"
    custom = FailureLimits(fall_height=0.6, gamma_max=0.1, psi_max=0.05)
    assert _failure("flight", ok, None, p, custom) == "fall"
    assert _failure("flight", [*ok[:1], 0.6, *ok[2:]], None, p, custom) == "leg_angle"


def test_stance_failures_at_and_beyond_each_limit(dy):
    # x = [l, γ, l̇, γ̇, ψ, ψ̇, x_foot]; at l = l0, l̇ = 0, γ = 0: F = F_act, N = F, T = −2τ
    lim = FailureLimits()
    x = [0.5, 0.0, 0.0, 3.0, 0.1, -4.0, 7.0]
    deadband = 0.05 * 1.0 * 8.0  # N
    assert _failure("stance", x, (1.0, 0.25), dy, lim) is None  # |T| = 0.5 = μ N
    assert _failure("stance", x, (1.0, -0.25), dy, lim) is None
    assert _failure("stance", x, (1.0, _up(0.25)), dy, lim) == "slip"
    assert _failure("stance", x, (1.0, _down(-0.25)), dy, lim) == "slip"
    assert _failure("stance", x, (deadband, 100.0), dy, lim) is None  # N at the deadband
    assert _failure("stance", x, (_up(deadband), 100.0), dy, lim) == "slip"
    assert _failure("stance", x, None, dy, lim) is None  # right after a reset: not tested
    assert stance_forces(x, (1.0, 0.25), dy) == (1.0, 1.0, -0.5)
    # leg length: l = l_min is allowed
    for gamma in (0.0, 0.3):
        short = [0.25, gamma, 0.0, 0.0, 0.0, 0.0, 0.0]
        assert _failure("stance", short, (0.0, 0.0), dy, lim) is None
        short[0] = _down(0.25)
        assert _failure("stance", short, (0.0, 0.0), dy, lim) == "leg_length"
        assert _failure("stance", short, (1.0, 100.0), dy, lim) == "leg_length"
    # the CoM height l cos γ against the fall limit
    x = [0.4, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0]
    y = 0.4 * math.cos(0.5)
    assert _failure("stance", x, None, dy, FailureLimits(fall_height=y)) is None
    assert _failure("stance", x, None, dy, FailureLimits(fall_height=_up(y))) == "fall"
    assert _failure("stance", x, None, dy, FailureLimits(gamma_max=_down(0.5))) == "leg_angle"
    assert _failure("stance", x, None, dy, FailureLimits(gamma_max=0.5)) is None
    x = [0.4, 0.0, 0.0, 0.0, -0.3, 0.0, 0.0]
    assert _failure("stance", x, None, dy, FailureLimits(psi_max=0.3)) is None
    assert _failure("stance", x, None, dy, FailureLimits(psi_max=_down(0.3))) == "attitude"
    assert _failure("stance", [0.4, 0.0, math.nan, 0, 0, 0, 0], None, dy, lim) == "nonfinite"
    # slip is found before the fall
    x = [0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    assert _failure("stance", x, (1.0, 1.0), dy, FailureLimits(fall_height=0.9)) == "slip"


def test_past_is_strictly_past_the_level_and_enabled(dy):
    table = phase_table(dy, ContactModel(normal_on=0.5, normal_off=0.25))  # 4 N and 2 N
    loaded, liftoff = table["loading"].guards[0], table["loaded"].guards[0]
    x = (0.4375, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0)  # passive 256 · 0.0625 = 16 N exactly
    assert stance_forces(x, (-12.0, 0.0), dy)[1] == 4.0
    assert not _past(loaded, x, (-12.0, 0.0), dy)
    assert _past(loaded, x, (_up(-12.0), 0.0), dy)
    assert not _past(liftoff, x, (-14.0, 0.0), dy)  # N = 2 N = N_off
    assert _past(liftoff, x, (_down(-14.0), 0.0), dy)
    for dl in (0.0, -0.5):  # not extending
        assert not _past(liftoff, (0.4375, 0.0, dl, 0.0, 0.0, 0.0, 0.0), (-16.0, 0.0), dy)


# --- the simulation loop --------------------------------------------------------------------


class Script(Controller):
    """Commands from a function of the observation; keeps every observation it is given."""

    name = "script"

    def __init__(self, fn=None):
        self.fn = fn or (lambda obs: (0.0, 0.0))
        self.seen, self.touchdowns, self.liftoffs = [], [], []

    def on_touchdown(self, obs):
        self.touchdowns.append(obs)
        return {"td_mark": 11.0}

    def on_liftoff(self, obs):
        self.liftoffs.append(obs)
        return {"lo_mark": 22.0}

    def command(self, obs):
        self.seen.append(obs)
        return self.fn(obs)

    def summary(self):
        return {"commands": len(self.seen)}


def _parabola(x0, t, tau=0.0, p=None):
    """Free flight from x0 after t s under a constant hip torque, written out."""
    x, y, dx, dy_, g, dg, psi, dpsi = x0
    a, b = (tau / p.J_leg, -tau / p.I_b) if tau else (0.0, 0.0)
    return [
        x + dx * t,
        y + dy_ * t - 0.5 * p.g * t**2,
        dx,
        dy_ - p.g * t,
        g + dg * t + 0.5 * a * t**2,
        dg + a * t,
        psi + dpsi * t + 0.5 * b * t**2,
        dpsi + b * t,
    ]


def _touchdown_time(y0, dy0, y_td, g):
    """The later root of y0 + ẏ0 t − g t²/2 = y_td."""
    return (dy0 + math.sqrt(dy0**2 + 2 * g * (y0 - y_td))) / g


def _td_reset(x, p):
    """The touchdown reset written out (ground model): [l0, γ, l̇, γ̇, ψ, ψ̇, x_foot]."""
    s, c = math.sin(x[4]), math.cos(x[4])
    dl = -x[2] * s + x[3] * c
    return [p.l0, x[4], dl, -(x[2] * c + x[3] * s) / p.l0, x[6], x[7], x[0] + p.l0 * s]


def _lo_reset(x):
    """The liftoff reset written out: the CoM over the foot, its velocity from the leg."""
    l, g, dl, dg, psi, dpsi, xf = x[:7]
    s, c = math.sin(g), math.cos(g)
    return [xf - l * s, l * c, -dl * s - l * dg * c, dl * c - l * dg * s, g, dg, psi, dpsi]


FLIGHT_X0 = (0.05, 0.62, 0.4, 0.9, 0.12, 0.0, 0.01, 0.2)  # ascent, leg held still
FLIGHT_DT, FLIGHT_T_MAX = 1e-3, 0.3  # s: touchdown at 0.266 s, then 34 stance steps


@pytest.fixture
def flight_run(p):
    # F_act has no effect in flight: a ramp of it marks which step's command each row holds
    ctl = Script(lambda obs: (0.0, 0.0) if obs.stance else (1000.0 * obs.t, 0.0))
    cfg = SimConfig(dt=FLIGHT_DT, hops=1, t_max=FLIGHT_T_MAX)
    rec = simulate(ctl, p, cfg, initial=InitialState("ascent", FLIGHT_X0))
    return ctl, rec


def test_flight_rows_are_the_parabola_and_events_its_roots(p, flight_run):
    ctl, rec = flight_run
    assert rec.failure is None
    assert [e["kind"] for e in rec.events] == ["start", "apex", "touchdown", "loaded"]
    start, apex, td, loaded = rec.events
    assert start == {"kind": "start", "t": 0.0, "row": 0, "state": list(FLIGHT_X0), "lo_mark": 22.0}
    # apex: ẏ = 0 at ẏ0/g, a marker: the row after it is the first in "descent"
    t_apex = 0.9 / 9.7
    assert set(apex) == {"kind", "t", "row", "state"}
    assert apex["t"] == pytest.approx(t_apex, abs=1e-12)
    assert apex["state"] == pytest.approx(_parabola(FLIGHT_X0, t_apex, p=p), abs=1e-12)
    k = apex["row"]
    assert k == math.floor(t_apex / FLIGHT_DT) + 1
    assert rec.phase[k - 1] == PHASE_CODES["ascent"] and rec.phase[k] == PHASE_CODES["descent"]
    # touchdown: y(t) = l0 cos γ, the later root of the quadratic
    t_td = _touchdown_time(0.62, 0.9, 0.52 * math.cos(0.12), 9.7)
    assert set(td) == {"kind", "t", "row", "state", "td_mark"} and td["td_mark"] == 11.0
    assert td["t"] == pytest.approx(t_td, abs=1e-12)
    located = _parabola(FLIGHT_X0, t_td, p=p)
    assert td["state"] == pytest.approx(located, abs=1e-12)
    r = td["row"]
    assert r == math.floor(t_td / FLIGHT_DT) + 2  # the grid rows, then the located row
    assert rec.t[r - 1] == td["t"] == rec.t[r]
    assert rec.phase[r - 1] == PHASE_CODES["descent"] and rec.phase[r] == PHASE_CODES["loaded"]
    np.testing.assert_allclose(rec.state[r - 1], located, rtol=0, atol=1e-12)
    reset = _td_reset(td["state"], p)
    np.testing.assert_allclose(rec.state[r], [*reset, 0.0], rtol=1e-14, atol=1e-15)
    # the damper holds N above N_on at once: "loaded" fires on entry, at the reset row
    assert loaded == {"kind": "loaded", "t": td["t"], "row": r, "state": list(rec.state[r])}
    # every grid row of the flight is on the parabola
    grid = np.r_[0 : r - 1]
    np.testing.assert_allclose(rec.t[grid], FLIGHT_DT * grid, rtol=0, atol=1e-13)
    ref = np.array([_parabola(FLIGHT_X0, t, p=p) for t in rec.t[grid]])
    np.testing.assert_allclose(rec.state[grid], ref, rtol=0, atol=1e-12)
    up = rec.t[grid] < t_apex
    assert np.all(rec.phase[grid][up] == 0) and np.all(rec.phase[grid][~up] == 1)
    # after the reset the grid restarts at the event
    j = np.arange(r, len(rec.t) - 1)
    np.testing.assert_allclose(rec.t[j], t_td + FLIGHT_DT * (j - r), rtol=0, atol=1e-12)
    assert rec.t[-2] < FLIGHT_T_MAX <= rec.t[-1] and rec.t[-1] - rec.t[-2] == pytest.approx(1e-3)
    np.testing.assert_array_equal(rec.state[r:, 7], 0.0)  # stance rows are padded with 0


def test_flight_run_inputs_measurements_and_observations(p, flight_run):
    ctl, rec = flight_run
    r = rec.events_of("touchdown")[0]["row"]
    n = len(rec.t)
    assert rec.t.shape == (n,) and rec.t.dtype == np.float64
    assert rec.phase.dtype == np.int8 and rec.state.shape == (n, 8) and rec.u.shape == (n, 2)
    assert rec.u_command.shape == (n, 2) and rec.actuation.shape == (n,)
    assert rec.actuation.dtype == np.int8 and rec.measured_gamma.dtype == np.float64
    # each grid row holds the command of its own time; the located row its step's command
    ramp = 1000.0 * rec.t[: r - 1]
    np.testing.assert_array_equal(rec.u[: r - 1, 0], ramp)
    np.testing.assert_array_equal(rec.u[: r - 1, 1], 0.0)
    np.testing.assert_array_equal(rec.u[r - 1], rec.u[r - 2])
    np.testing.assert_array_equal(rec.u[r:], 0.0)
    np.testing.assert_array_equal(rec.u_command, rec.u)
    np.testing.assert_array_equal(rec.actuation, 0)
    # the controller's reading of γ: exact without noise, NaN on the located row
    assert math.isnan(rec.measured_gamma[r - 1])
    np.testing.assert_array_equal(rec.measured_gamma[: r - 1], 0.12)
    np.testing.assert_array_equal(rec.measured_gamma[r:], rec.state[r:, 1])
    # observations: one per command (every row but the located one), and one per event
    assert len(ctl.seen) == n - 1 and len(ctl.touchdowns) == 1 and len(ctl.liftoffs) == 1
    assert ctl.dt == FLIGHT_DT  # Controller.start is given the control step
    first = ctl.seen[0]
    assert tuple(first) == (0.0, False, 0.05, 0.62, 0.4, 0.9, 0.52, 0.12, 0.0, 0.0, 0.01, 0.2)
    assert tuple(ctl.liftoffs[0]) == tuple(first)  # the start observation
    # at touchdown the CoM position and velocity are continuous, and the foot is pinned
    obs, td = ctl.touchdowns[0], rec.events_of("touchdown")[0]
    x = td["state"]
    assert obs.stance is True and obs.t == td["t"]
    assert (obs.x, obs.y, obs.dx, obs.dy) == pytest.approx(x[:4], abs=1e-14)
    reset = _td_reset(x, p)
    got = (obs.l, obs.gamma, obs.dl, obs.dgamma, obs.psi, obs.dpsi)
    assert got == pytest.approx(reset[:6], rel=1e-14, abs=1e-15)
    assert ctl.seen[r - 1] == obs._replace()  # the reset row's observation
    assert rec.meta["controller"] == {"name": "script", "commands": n - 1}


def _stance_reference(p, x0, t):
    """The passive stance ODE written out, integrated by scipy (DOP853)."""
    from scipy.integrate import solve_ivp

    def f(_, x):
        l, g, dl, dg = x[:4]
        F = p.k * (p.l0 - l) - p.c * dl
        ddl = l * dg**2 - p.g * math.cos(g) + F / p.m
        ddg = (p.g * math.sin(g) - 2 * dl * dg) / l
        return [dl, dg, ddl, ddg, x[5], 0.0, 0.0]

    sol = solve_ivp(f, (0.0, t[-1]), x0, method="DOP853", rtol=1e-12, atol=1e-13, t_eval=t)
    return sol.y.T


def test_flight_run_stance_follows_the_passive_leg(p, flight_run):
    _, rec = flight_run
    r = rec.events_of("touchdown")[0]["row"]
    t = rec.t[r:] - rec.t[r]
    ref = _stance_reference(p, rec.state[r, :7], t)
    np.testing.assert_allclose(rec.state[r:, :7], ref, rtol=0, atol=1e-9)


HOP_DT = 5e-4  # s


@pytest.fixture(scope="module")
def undamped():
    return HopperParams(**{**ODD, "c": 0.0})


def _hold_the_leg(o):
    """Flight: a PD on γ towards 0.12 rad; stance: passive (F_act = τ = 0)."""
    return (0.0, 0.0) if o.stance else (0.0, -3.0 * (o.gamma - 0.12) - 0.8 * o.dgamma)


@pytest.fixture(scope="module")
def two_hops(undamped):
    ctl = Script(_hold_the_leg)
    initial = apex_state(0.75, 0.5, 0.12)
    return ctl, simulate(ctl, undamped, SimConfig(dt=HOP_DT, hops=2), initial=initial)


def _stance_energy(p, x):
    """½m(l̇² + l²γ̇²) + m g l cos γ + ½k(l0 − l)², written out, per row (no body term)."""
    l, g, dl, dg = x[:, :4].T
    return (
        0.5 * p.m * (dl**2 + l**2 * dg**2) + p.m * p.g * l * np.cos(g) + 0.5 * p.k * (p.l0 - l) ** 2
    )


def test_undamped_hop_keeps_its_energy_and_ends_at_the_second_apex(undamped, two_hops):
    p, (ctl, rec) = undamped, two_hops
    kinds = [e["kind"] for e in rec.events]
    assert kinds == ["start"] + ["touchdown", "loaded", "liftoff", "apex"] * 2
    assert rec.failure is None and rec.hops == 2
    e0 = 0.5 * p.m * 0.5**2 + p.m * p.g * 0.75  # the CoM at the apex: ½m ẋ² + m g y
    td, loaded, lo, apex = rec.events[1:5]
    r_td, r_lo = td["row"], lo["row"]
    # stance: the spring-mass energy is the CoM's at the apex (RK4's error only)
    e = _stance_energy(p, rec.state[r_td : r_lo - 1])
    np.testing.assert_allclose(e, e0, rtol=2e-9)
    # with c = 0 the force at touchdown is 0: "loaded" is a crossing inside a step
    assert loaded["t"] > td["t"] and loaded["row"] > r_td
    N = stance_forces(loaded["state"][:7], (0.0, 0.0), p)[1]
    assert N == pytest.approx(0.1 * p.m * p.g, abs=1e-9)
    # liftoff: N falls through 0.01 m g while the leg extends, short of l0
    x_lo = lo["state"]
    assert stance_forces(x_lo[:7], (0.0, 0.0), p)[1] == pytest.approx(0.01 * p.m * p.g, abs=1e-9)
    assert x_lo[2] > 0 and x_lo[0] < p.l0 and x_lo[7] == 0.0
    assert rec.t[r_lo - 1] == lo["t"] == rec.t[r_lo]
    assert rec.phase[r_lo - 1] == PHASE_CODES["loaded"] and rec.phase[r_lo] == 0
    flight = _lo_reset(x_lo)
    np.testing.assert_allclose(rec.state[r_lo], flight, rtol=1e-14, atol=1e-15)
    assert set(lo) == {"kind", "t", "row", "state", "lo_mark"}
    obs = ctl.liftoffs[1]
    assert obs.stance is False and obs.t == lo["t"] and obs.l == p.l0 and obs.dl == 0.0
    assert (obs.x, obs.y, obs.dx, obs.dy) == pytest.approx(flight[:4], abs=1e-14)
    # the CoM's energy is continuous through the reset (the spring's is left behind)
    e_lo = 0.5 * p.m * (flight[2] ** 2 + flight[3] ** 2) + p.m * p.g * flight[1]
    spring = 0.5 * p.k * (p.l0 - x_lo[0]) ** 2
    assert e_lo + spring == pytest.approx(e0, rel=2e-9)
    # the apex of the projectile from the liftoff state
    t_up = flight[3] / p.g
    assert apex["t"] == pytest.approx(lo["t"] + t_up, abs=1e-12)
    assert apex["state"][:4] == pytest.approx(_parabola(flight, t_up, p=p)[:4], abs=1e-12)
    # the run ends in the step of the second apex: its end is the last row
    last = rec.events[-1]
    assert last["kind"] == "apex" and last["row"] == len(rec.t) - 1
    assert rec.phase[-1] == PHASE_CODES["descent"] and rec.phase[-2] == PHASE_CODES["ascent"]
    assert rec.t[-1] - rec.t[-2] == pytest.approx(HOP_DT, abs=1e-14)
    assert rec.t[-2] < last["t"] <= rec.t[-1]
    lo2 = rec.events[-2]
    ref = _parabola(rec.state[lo2["row"]], rec.t[-1] - lo2["t"], p=p)
    np.testing.assert_allclose(rec.state[-1, :4], ref[:4], rtol=0, atol=1e-12)
    assert len(ctl.liftoffs) == 3 and len(ctl.touchdowns) == 2
    assert rec.meta["config"]["horizon"] == 6.0 and rec.meta["config"]["hops"] == 2


def test_one_hop_ends_at_its_apex(undamped):
    cfg = SimConfig(dt=HOP_DT, hops=1)
    rec = simulate(Script(_hold_the_leg), undamped, cfg, initial=apex_state(0.75, 0.5, 0.12))
    assert [e["kind"] for e in rec.events] == ["start", "touchdown", "loaded", "liftoff", "apex"]
    assert rec.events[-1]["row"] == len(rec.t) - 1


def test_the_horizon_counts_whole_steps():
    cfg = SimConfig(dt=DT2, hops=1, t_max=5 * DT2)
    rec = simulate(Script(), config=cfg, initial=apex_state(2.0, 0.0))
    np.testing.assert_array_equal(rec.t, DT2 * np.arange(6))
    assert rec.failure is None and rec.meta["config"]["horizon"] == 5 * DT2


def test_no_touchdown_is_checked_after_exactly_the_flight_limit(p):
    limits = FailureLimits(max_flight_time=8 * DT2)
    initial = InitialState("ascent", (0.0, 2.0, 0.1, 1.0, 0.0, 0.0, 0.0, 0.0))
    rec = simulate(Script(), p, SimConfig(dt=DT2, hops=1, limits=limits), initial=initial)
    assert rec.failure == {"reason": "no_touchdown", "t": 9 * DT2, "phase": "ascent"}
    np.testing.assert_array_equal(rec.t, DT2 * np.arange(10))
    assert [e["kind"] for e in rec.events] == ["start"]


def test_a_leg_held_at_rest_is_stuck_in_stance(p):
    # statics: γ = 0, at rest, F = m g: l̈ = γ̈ = 0 and the ground carries the weight
    x0 = (0.45, 0.0, 0.0, 0.0, 0.0, 0.0, 0.2)
    ctl = Script(lambda o: (p.m * p.g - (p.k * (p.l0 - o.l) - p.c * o.dl), 0.0))
    limits = FailureLimits(max_stance_time=8 * DT2)
    cfg = SimConfig(dt=DT2, hops=1, limits=limits)
    rec = simulate(ctl, p, cfg, initial=InitialState("loading", x0))
    assert rec.failure == {"reason": "stuck_in_stance", "t": 9 * DT2, "phase": "loaded"}
    start, loaded = rec.events
    assert start == {"kind": "start", "t": 0.0, "row": 0, "state": [*x0, 0.0], "td_mark": 11.0}
    # N = m g > N_on already at the start: the marker fires on entry, at row 0
    assert loaded == {"kind": "loaded", "t": 0.0, "row": 0, "state": [*x0, 0.0]}
    np.testing.assert_array_equal(rec.phase, PHASE_CODES["loaded"])
    np.testing.assert_allclose(rec.state, [[*x0, 0.0]] * len(rec.t), rtol=0, atol=1e-13)
    obs = ctl.touchdowns[0]
    assert obs.stance is True and (obs.x, obs.y, obs.l) == pytest.approx((0.2, 0.45, 0.45))


def test_stance_time_is_counted_from_the_touchdown(p):
    limits = FailureLimits(max_stance_time=0.0505)
    cfg = SimConfig(dt=1e-3, hops=1, limits=limits)
    rec = simulate(Script(), p, cfg, initial=apex_state(0.7, 0.3, 0.1))
    td = rec.events_of("touchdown")[0]
    assert rec.failure["reason"] == "stuck_in_stance" and rec.failure["phase"] == "loaded"
    assert rec.failure["t"] == pytest.approx(td["t"] + 0.051, abs=1e-12)


def test_a_slip_ends_the_run_and_is_not_tested_on_the_reset(p):
    slippery = HopperParams(**{**ODD, "mu": 0.1})
    # a static leg at γ = 0.3 rad pushing: |T|/N = tan γ = 0.31 > μ, at the first step
    rec = simulate(
        Script(),
        slippery,
        SimConfig(dt=1e-3, hops=1),
        initial=InitialState("loading", (0.45, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0)),
    )
    assert rec.failure == {"reason": "slip", "t": 1e-3, "phase": "loaded"}
    # a touchdown at γ = 0.12 (tan γ > μ): the flight command F_act = 50 N would slip if it
    # were applied to the stance state; it is not, and the stance command leaves N = 0
    ctl = Script(lambda o: (-(p.k * (p.l0 - o.l) - p.c * o.dl), 0.0) if o.stance else (50.0, 0))
    cfg = SimConfig(dt=1e-3, hops=1, t_max=0.27)
    rec = simulate(ctl, slippery, cfg, initial=InitialState("ascent", FLIGHT_X0))
    assert rec.failure is None and rec.events_of("touchdown")
    assert rec.t[-1] > rec.events_of("touchdown")[0]["t"]


def test_input_jumps_past_the_normal_force_levels_fire_at_the_step(dy):
    # N = 0 for 4 steps (the actuator cancels the spring), then m g, then 1 N < N_off
    contact = ContactModel(normal_on=0.5, normal_off=0.25)  # 4 N and 2 N

    def fn(o):
        k = round(o.t / DT2)
        passive = 256.0 * (0.5 - o.l)
        if not o.stance:
            return 0.0, 0.0
        return (-passive if k < 4 else (8.0 if k < 8 else 1.0) - passive), 0.0

    ctl = Script(fn)
    cfg = SimConfig(dt=DT2, hops=1, t_max=12 * DT2, contact=contact)
    x0 = (0.4375, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0)
    rec = simulate(ctl, dy, cfg, initial=InitialState("loading", x0))
    assert [e["kind"] for e in rec.events] == ["start", "loaded", "liftoff"]
    _, loaded, lo = rec.events
    assert loaded == {"kind": "loaded", "t": 4 * DT2, "row": 4, "state": [*rec.state[4]]}
    assert rec.phase[3] == PHASE_CODES["loading"] and rec.phase[4] == PHASE_CODES["loaded"]
    # the liftoff is at the start of step 8: no located row, two rows at t = 8·dt
    assert lo["t"] == 8 * DT2 and lo["row"] == 9 and lo["lo_mark"] == 22.0
    assert lo["state"] == [*rec.state[8]] and rec.state[8, 7] == 0.0
    assert rec.t[8] == rec.t[9] == 8 * DT2
    assert rec.phase[8] == PHASE_CODES["loaded"] and rec.phase[9] == PHASE_CODES["ascent"]
    np.testing.assert_allclose(rec.state[9], _lo_reset(rec.state[8]), rtol=1e-14, atol=1e-15)
    assert not np.isnan(rec.measured_gamma).any()
    np.testing.assert_allclose(rec.t, DT2 * np.r_[0:9, 8:13], rtol=0, atol=0)


def test_the_normal_force_levels_see_the_applied_input(p):
    # τ = −50 N·m asked, −5 applied, with F = 0: N = −(τ/l) sin γ is 5.55 N asked (above
    # N_on = 1.65 N at γ = 0.05) but 0.555 N applied (below it); at γ = 0.01 it is 1.11 N
    # asked (above N_off = 0.165 N) but 0.111 N applied (below it)
    def cancel(o):
        return -(p.k * (p.l0 - o.l) - p.c * o.dl), -50.0

    cfg = SimConfig(dt=1e-3, hops=1, t_max=1e-3)
    x0 = (0.45, 0.05, 0.3, 0.0, 0.0, 0.0, 0.0)
    rec = simulate(Script(cancel), p, cfg, initial=InitialState("loading", x0))
    assert [e["kind"] for e in rec.events] == ["start"]
    assert rec.phase[0] == PHASE_CODES["loading"] and rec.u[0, 1] == -5.0
    assert rec.actuation[0] == ACTUATION_FLAGS["tau_saturated"]
    x0 = (0.45, 0.01, 0.3, 0.0, 0.0, 0.0, 0.0)
    rec = simulate(Script(cancel), p, cfg, initial=InitialState("loaded", x0))
    assert [e["kind"] for e in rec.events] == ["start", "liftoff"]
    assert rec.events[1]["t"] == 0.0 and rec.events[1]["row"] == 1
    assert rec.events[1]["state"] == [*x0, 0.0]


def test_a_crossing_inside_a_step_is_located_with_the_applied_input(undamped):
    # c = 0: at touchdown F = 0 and N = −(τ/l) sin γ = 1.15 N < N_on = 1.65 N with the
    # applied τ = −5 N·m (11.5 N with the −50 asked); the spring then carries N through N_on
    p = undamped
    ctl = Script(lambda o: (0.0, -50.0) if o.stance else (0.0, 0.0))
    cfg = SimConfig(dt=1e-3, hops=1, t_max=0.25)
    rec = simulate(ctl, p, cfg, initial=apex_state(0.75, 0.5, 0.12))
    td, loaded = rec.events[1:3]
    assert (td["kind"], loaded["kind"]) == ("touchdown", "loaded")
    steps = (loaded["t"] - td["t"]) / 1e-3
    assert 0 < steps < 1 or abs(steps - round(steps)) > 1e-6  # inside a step, off the grid
    N = stance_forces(loaded["state"][:7], (0.0, -5.0), p)[1]
    assert N == pytest.approx(0.1 * p.m * p.g, abs=1e-9)


def test_an_ascent_start_past_the_apex_relabels_at_once(p):
    cfg = SimConfig(dt=DT2, hops=1, t_max=3 * DT2)
    x0 = (0.0, 1.0, 0.2, -0.3, 0.0, 0.0, 0.0, 0.0)
    rec = simulate(Script(), p, cfg, initial=InitialState("ascent", x0))
    assert rec.events[1] == {"kind": "apex", "t": 0.0, "row": 0, "state": list(x0)}
    np.testing.assert_array_equal(rec.phase, PHASE_CODES["descent"])
    # at ẏ = 0 exactly the apex is not passed (nor crossed later: it has no level to cross)
    x0 = (0.0, 1.0, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0)
    rec = simulate(Script(), p, cfg, initial=InitialState("ascent", x0))
    assert [e["kind"] for e in rec.events] == ["start"]


def test_a_touchdown_at_the_end_of_a_step_is_found(dy):
    # h = 3·2⁻⁵ s: h/6 = 2⁻⁶, and the RK4 step of y from rest drops y by 2.25·2⁻⁶ exactly
    h = 0.09375
    x0 = (0.0, 0.53515625, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert rk4_step(flight_derivative, x0, (0.0, 0.0), h, dy)[1] == 0.5  # = l0 cos 0
    cfg = SimConfig(dt=h, hops=1, t_max=2 * h)
    rec = simulate(Script(), dy, cfg, initial=InitialState("descent", x0))
    td = rec.events[1]
    assert td["kind"] == "touchdown" and td["t"] == h and td["row"] == 2
    assert td["state"] == [0.0, 0.5, 0.0, -0.75, 0.0, 0.0, 0.0, 0.0]
    np.testing.assert_array_equal(rec.t[:3], [0.0, h, h])


def test_a_marker_and_a_touchdown_in_one_step(p):
    # rising 0.5 mm above the touchdown height at 0.05 m/s: apex and touchdown in one step
    gam, v0, rise, dt = 0.1, 0.05, 5e-4, 0.02
    x0 = (0.0, 0.52 * math.cos(gam) + rise, 0.4, v0, gam, 0.0, 0.0, 0.0)
    cfg = SimConfig(dt=dt, hops=1, t_max=dt)
    rec = simulate(Script(), p, cfg, initial=InitialState("ascent", x0))
    assert [e["kind"] for e in rec.events[:3]] == ["start", "apex", "touchdown"]
    apex, td = rec.events[1:3]
    assert apex["t"] == pytest.approx(v0 / 9.7, abs=1e-12) and apex["row"] == 1
    assert apex["state"] == pytest.approx(_parabola(x0, v0 / 9.7, p=p), abs=1e-12)
    t_td = _touchdown_time(x0[1], v0, 0.52 * math.cos(gam), 9.7)
    assert td["t"] == pytest.approx(t_td, abs=1e-12) and t_td < dt and td["row"] == 2
    assert td["state"] == pytest.approx(_parabola(x0, t_td, p=p), abs=1e-12)
    # the last row is the reset state; its "loaded" marker would fire on the next step
    assert list(rec.phase[:3]) == [0, 1, 2] and rec.t[1] == rec.t[2] == td["t"]


def test_the_plant_saturates_the_flight_torque(p):
    x0 = (0.0, 1.5, 0.2, 0.0, 0.0, 0.3, 0.01, -0.2)
    cfg = SimConfig(dt=1e-3, hops=1, t_max=0.03)
    for asked, applied in ((7.0, 5.0), (-7.0, -5.0)):
        rec = simulate(Script(lambda o, a=asked: (3.0, a)), p, cfg, initial=apex_state(*_apex(x0)))
        np.testing.assert_array_equal(rec.u_command, [[3.0, asked]] * len(rec.t))
        np.testing.assert_array_equal(rec.u, [[3.0, applied]] * len(rec.t))
        np.testing.assert_array_equal(rec.actuation, ACTUATION_FLAGS["tau_saturated"])
        ref = np.array([_parabola(x0, t, applied, p) for t in rec.t])
        np.testing.assert_allclose(rec.state, ref, rtol=0, atol=1e-12)
        # J_leg γ̇ + I_b ψ̇ is constant in flight
        H = p.J_leg * rec.state[:, 5] + p.I_b * rec.state[:, 7]
        np.testing.assert_allclose(H, 0.13 * 0.3 - 0.6 * 0.2, rtol=0, atol=1e-14)
    free = SimConfig(dt=1e-3, hops=1, t_max=0.03, actuation=Actuation(saturate=False))
    rec = simulate(Script(lambda o: (3.0, 7.0)), p, free, initial=apex_state(*_apex(x0)))
    np.testing.assert_array_equal(rec.u, rec.u_command)
    np.testing.assert_array_equal(rec.actuation, 0)
    ref = np.array([_parabola(x0, t, 7.0, p) for t in rec.t])
    np.testing.assert_allclose(rec.state, ref, rtol=0, atol=1e-12)
    assert rec.meta["config"]["actuation"] == {"saturate": False, "unilateral": True}


def test_the_located_row_keeps_its_steps_command_and_flags(p):
    cfg = SimConfig(dt=1e-3, hops=1, t_max=0.2)
    rec = simulate(Script(lambda o: (0.0, -7.0)), p, cfg, initial=apex_state(0.6, 0.3, 0.3))
    r = rec.events_of("touchdown")[0]["row"]
    assert rec.t[r - 1] == rec.t[r] and math.isnan(rec.measured_gamma[r - 1])
    np.testing.assert_array_equal(rec.u_command, [[0.0, -7.0]] * len(rec.t))
    np.testing.assert_array_equal(rec.u[:, 1], -5.0)
    np.testing.assert_array_equal(rec.actuation, ACTUATION_FLAGS["tau_saturated"])


def _apex(x0):
    """apex_state's arguments for a flight state with ẏ = 0."""
    x, y, dx, _, g, dg, psi, dpsi = x0
    return y, dx, g, dg, psi, dpsi, x


def test_body_model_passes_the_leg_momentum_to_the_body(p):
    x0 = (0.0, 0.62, 0.4, 0.0, 0.05, 0.4, 0.01, 0.2)  # the leg swings forward at 0.4 rad/s
    cfg = SimConfig(dt=1e-3, hops=1, t_max=0.2, contact=ContactModel(leg_momentum="body"))
    rec = simulate(Script(), p, cfg, initial=apex_state(*_apex(x0)))
    td = rec.events_of("touchdown")[0]
    x, r = td["state"], td["row"]
    assert x == pytest.approx(_parabola(x0, td["t"], p=p), abs=1e-12)
    assert x[1] - 0.52 * math.cos(x[4]) == pytest.approx(0.0, abs=1e-12)
    ref = _td_reset(x, p)
    ref[5] = 0.2 + 0.13 / 0.6 * 0.4
    np.testing.assert_allclose(rec.state[r], [*ref, 0.0], rtol=1e-14, atol=1e-15)
    assert p.I_b * rec.state[r, 5] == pytest.approx(p.J_leg * x[5] + p.I_b * x[7], rel=1e-14)
    assert rec.meta["config"]["contact"] == {
        "normal_on": 0.1,
        "normal_off": 0.01,
        "leg_momentum": "body",
    }


def test_touchdown_on_a_step_up(p):
    terrain = Terrain((0.1,), (0.0, 0.04))
    x0 = (0.1, 0.7, 0.3, 0.0, 0.12, 0.0, 0.0, 0.0)  # the foot is past the edge throughout
    ctl = Script()
    cfg = SimConfig(dt=1e-3, hops=1, t_max=0.22, terrain=terrain)
    rec = simulate(ctl, p, cfg, initial=apex_state(*_apex(x0)))
    td = rec.events_of("touchdown")[0]
    t_td = _touchdown_time(0.7, 0.0, 0.52 * math.cos(0.12) + 0.04, 9.7)
    assert td["t"] == pytest.approx(t_td, abs=1e-12) and t_td < 0.22
    assert td["state"] == pytest.approx(_parabola(x0, t_td, p=p), abs=1e-12)
    obs = ctl.touchdowns[0]
    assert obs.y == pytest.approx(0.52 * math.cos(0.12) + 0.04, abs=1e-12)  # absolute height
    assert obs.x == pytest.approx(td["state"][0], abs=1e-14)
    assert rec.state[td["row"], 6] == pytest.approx(td["state"][0] + 0.52 * math.sin(0.12))
    assert ctl.seen[-1].y == pytest.approx(rec.state[-1, 0] * math.cos(rec.state[-1, 1]) + 0.04)
    assert rec.meta["config"]["terrain"] == {"edges": [0.1], "heights": [0.0, 0.04]}


DEFAULT_PARAMS = {
    "m": 1.0,
    "k": 200.0,
    "c": 1.0,
    "l0": 0.5,
    "l_min": 0.25,
    "I_b": 1.0,
    "J_leg": 0.1,
    "g": 9.81,
    "mu": 0.8,
    "F_max": 100.0,
    "tau_max": 5.0,
}
SILENT = {
    "position": 0.0,
    "velocity": 0.0,
    "length": 0.0,
    "length_rate": 0.0,
    "angle": 0.0,
    "rate": 0.0,
    "force": 0.0,
    "torque": 0.0,
    "process_interval": 1e-3,
}


def test_every_default_of_a_run():
    # the leg is swung at τ_max (asked 50 N·m) until |γ| > 1 rad: a short run, all defaults
    ctl = Script(lambda o: (0.0, 50.0))
    rec = simulate(ctl)
    # the default start: the apex of the default gait (0.8 m, 0.4 m/s) with the leg at the
    # nominal touchdown angle asin(ẋ T_s / 2 / l0), T_s = π √(m/k)
    gamma = math.asin(0.4 * math.pi * math.sqrt(1.0 / 200.0) / 2 / 0.5)
    assert gamma == pytest.approx(0.0889, abs=1e-4)
    x0 = [0.0, 0.8, 0.4, 0.0, gamma, 0.0, 0.0, 0.0]
    assert set(rec.meta) == {
        "params",
        "config",
        "noise",
        "seed",
        "initial",
        "controller",
        "wall_time",
    }
    assert rec.meta["initial"]["phase"] == "descent"
    assert rec.meta["initial"]["x"] == pytest.approx(x0, abs=1e-15)
    assert rec.meta["params"] == DEFAULT_PARAMS
    assert rec.meta["config"] == {
        "dt": 1e-4,
        "hops": 10,
        "horizon": 30.0,
        "limits": LIMIT_DEFAULTS,
        "contact": {"normal_on": 0.1, "normal_off": 0.01, "leg_momentum": "ground"},
        "actuation": {"saturate": True, "unilateral": True},
        "terrain": {"edges": [], "heights": [0.0]},
    }
    assert rec.meta["noise"] == SILENT and rec.meta["seed"] == 0
    assert type(rec.meta["seed"]) is int
    assert rec.meta["controller"] == {"name": "script", "commands": len(ctl.seen)}
    assert 0.0 <= rec.meta["wall_time"] < 60.0
    # γ = γ0 + ½(τ_max/J_leg) t²: the first grid time past 1 rad
    t_fail = math.sqrt(2 * (1.0 - gamma) / 50.0)
    assert rec.failure["reason"] == "leg_angle" and rec.failure["phase"] == "descent"
    assert rec.failure["t"] == pytest.approx(math.ceil(t_fail / 1e-4) * 1e-4, abs=1e-9)
    np.testing.assert_array_equal(rec.u[:, 1], 5.0)
    assert rec.state[-1, 4] > 1.0 > rec.state[-2, 4]
    assert [tuple(o)[2:] for o in ctl.seen[:1]] == [
        (0.0, 0.8, 0.4, 0.0, 0.5, gamma, 0.0, 0.0, 0.0, 0.0)
    ]


def test_the_default_start_follows_the_gait_and_the_plant(p):
    cfg = SimConfig(hops=1, t_max=2e-4)
    rec = simulate(Script(), p, cfg, gait=GaitTarget(dx=0.3, apex=0.9))
    gamma = math.asin(0.3 * math.pi * math.sqrt(1.7 / 260.0) / 2 / 0.52)
    assert rec.meta["initial"] == {
        "phase": "descent",
        "x": [0.0, 0.9, 0.3, 0.0, pytest.approx(gamma, abs=1e-15), 0.0, 0.0, 0.0],
    }
    assert rec.meta["params"] == p.to_dict() and rec.meta["params"]["m"] == 1.7
    # an explicit start wins over the gait
    rec = simulate(Script(), p, cfg, initial=apex_state(0.7, 0.1), gait=GaitTarget(dx=0.3))
    assert rec.meta["initial"] == {"phase": "descent", "x": [0.0, 0.7, 0.1] + [0.0] * 5}


# --- noise ------------------------------------------------------------------------------------

NOISE_DEFAULTS = NOISE_SIGMA | {"process_interval": 1e-3}
SIGMA_FIELDS = [k for k in NOISE_DEFAULTS if k != "process_interval"]


def _model():
    """A noise model with a distinct σ per field."""
    return NoiseModel(1e-3, 2e-2, 3e-3, 4e-2, 5e-3, 6e-2, 0.7, 0.02, 1e-3)


def test_noise_model_documented_sigmas():
    assert NoiseModel().to_dict() == NOISE_DEFAULTS
    assert list(NoiseModel().to_dict()) == list(NOISE_DEFAULTS)
    # level 1: CoM position 1e-4 m, velocity 1e-2 m/s, leg 1e-4 m and 1e-2 m/s, angles
    # 1e-4 rad, rates 1e-2 rad/s, in the order of MEASURED_SIGNALS
    level1 = [1e-4, 1e-4, 1e-2, 1e-2, 1e-4, 1e-4, 1e-2, 1e-2, 1e-4, 1e-2]
    sig = NoiseModel().measurement_sigmas()
    assert sig.shape == (10,) and sig.dtype == np.float64 and sig.tolist() == level1
    sig = NoiseModel().scaled(3.0).measurement_sigmas()
    np.testing.assert_allclose(sig, 3.0 * np.array(level1), rtol=1e-15)
    m = NoiseModel(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0)
    assert m.measurement_sigmas().tolist() == [1, 1, 2, 2, 3, 5, 4, 6, 5, 6]


def test_noise_model_scaling_and_silence():
    m = _model().scaled(2.5)
    ref = {k: 2.5 * v for k, v in _model().to_dict().items()}
    ref["process_interval"] = 1e-3
    assert m.to_dict() == pytest.approx(ref, rel=1e-15) and m.process_interval == 1e-3
    zero = NoiseModel().scaled(0)
    assert zero.to_dict() == SILENT and zero.silent
    assert not NoiseModel().silent
    for name in SIGMA_FIELDS:  # any one σ is noise
        assert not NoiseModel(**{**SILENT, name: 1e-9}).silent
    assert NoiseModel(**{**SILENT, "process_interval": 5.0}).silent
    _refused(lambda: NoiseModel().scaled(-0.1), "noise level", -0.1, "must be >= 0")


def test_noise_model_refusals():
    for name in SIGMA_FIELDS:
        assert getattr(NoiseModel(**{name: 0}), name) == 0.0
        assert type(getattr(NoiseModel(**{name: 1}), name)) is float
        _refused(lambda n=name: NoiseModel(**{n: -1.0}), f"noise.{name}", -1.0, "must be >= 0")
    _refused(lambda: NoiseModel(process_interval=0), "noise.process_interval", 0, "must be > 0")
    _refused(lambda: NoiseModel(angle=math.inf), "noise.angle", math.inf, "must be finite")


def test_noise_source_draws_one_seeded_stream():
    model = _model()
    sig = np.array([1e-3, 1e-3, 2e-2, 2e-2, 3e-3, 5e-3, 4e-2, 6e-2, 5e-3, 6e-2])
    rng = np.random.default_rng(5)
    block = rng.standard_normal((4096, 10)) * sig
    src = NoiseSource(model, 5, 1e-4)
    assert src.silent is False
    first = src.measurement()
    assert type(first) is list and len(first) == 10 and first == block[0].tolist()
    # the actuator errors come after the first block, redrawn every 1e-3 / 1e-4 = 10 steps
    draws = [rng.standard_normal(2) * [0.7, 0.02] for _ in range(3)]
    got = [src.process() for _ in range(25)]
    assert all(type(g) is tuple and type(g[0]) is float for g in got)
    assert got == [tuple(draws[k // 10].tolist()) for k in range(25)]
    assert src.measurement() == block[1].tolist()
    rest = np.array([src.measurement() for _ in range(2, 4096)])
    np.testing.assert_array_equal(rest, block[2:])
    # the 4097th step starts a new block, after the actuator draws
    assert src.measurement() == (rng.standard_normal((4096, 10)) * sig)[0].tolist()


@pytest.mark.parametrize(("dt", "every"), [(1e-3, 1), (4e-4, 2), (3e-4, 3), (6e-4, 2), (5e-3, 1)])
def test_noise_source_holds_the_actuator_errors(dt, every):
    # round(interval / dt) steps, at least 1 (2.5 rounds to 2, 1.67 to 2, 0.2 to 0 → 1)
    rng = np.random.default_rng(9)
    src = NoiseSource(_model(), 9, dt)
    got = [src.process() for _ in range(12)]
    draws = [tuple((rng.standard_normal(2) * [0.7, 0.02]).tolist()) for _ in range(12)]
    assert got == [draws[k // every] for k in range(12)]


def test_noise_samples_have_the_documented_sigma():
    level = 3.0
    src = NoiseSource(NoiseModel().scaled(level), 0, 1e-4)
    rows = np.array([src.measurement() for _ in range(4096)])
    std = rows.std(axis=0)
    ref = level * np.array([1e-4, 1e-4, 1e-2, 1e-2, 1e-4, 1e-4, 1e-2, 1e-2, 1e-4, 1e-2])
    np.testing.assert_allclose(std, ref, rtol=0.05)
    assert np.all(np.abs(rows.mean(axis=0)) < 0.05 * ref)
    silent = NoiseSource(NoiseModel().scaled(0.0), 0, 1e-4)
    assert silent.silent is True and silent.measurement() == [0.0] * 10


def test_a_noisy_run_reads_the_seeded_stream(p):
    dt, n = 2.5e-4, 10  # actuator errors redrawn every round(1e-3 / 2.5e-4) = 4 steps
    model = _model()
    sig = model.measurement_sigmas()
    rng = np.random.default_rng(11)
    block = rng.standard_normal((4096, 10)) * sig
    proc = [rng.standard_normal(2) * [0.7, 0.02] for _ in range(3)]
    x0 = (0.0, 1.5, 0.2, 0.0, 0.05, 0.0, 0.0, 0.0)
    ctl = Script()
    cfg = SimConfig(dt=dt, hops=1, t_max=n * dt)
    rec = simulate(ctl, p, cfg, model, 11, initial=apex_state(*_apex(x0)))
    assert len(rec.t) == n + 1 and rec.meta["seed"] == 11 and rec.meta["noise"] == model.to_dict()
    # draw 0 is the start's observation, draw k + 1 step k's, draw n + 1 the last row's
    truth = [measure_flight(x, p) for x in rec.state]
    seen = np.array([tuple(o)[2:] for o in ctl.seen])
    np.testing.assert_allclose(seen, np.array(truth) + block[1 : n + 2], rtol=0, atol=1e-15)
    assert tuple(ctl.liftoffs[0])[2:] == pytest.approx(np.add(truth[0], block[0]), abs=1e-15)
    np.testing.assert_allclose(
        rec.measured_gamma, rec.state[:, 4] + block[1 : n + 2, 5], atol=1e-15
    )
    # the actuator errors are added to the command (the last row's command has none)
    held = np.array([proc[k // 4] for k in range(n)])
    np.testing.assert_array_equal(rec.u_command[:n], held)
    np.testing.assert_array_equal(rec.u_command[n], [0.0, 0.0])
    np.testing.assert_array_equal(rec.u, rec.u_command)
    # the plant moves under the applied torque only: the leg turns by the held errors
    assert np.all(rec.state[1:, 5] != 0.0)


def test_the_default_seed_is_zero(p):
    cfg = SimConfig(dt=1e-3, hops=1, t_max=3e-3)
    start = apex_state(1.5, 0.2)
    a = simulate(Script(), p, cfg, NoiseModel(), initial=start)
    b = simulate(Script(), p, cfg, NoiseModel(), 0, initial=start)
    c = simulate(Script(), p, cfg, NoiseModel(), 1, initial=start)
    np.testing.assert_array_equal(a.measured_gamma, b.measured_gamma)
    assert not np.array_equal(a.measured_gamma, c.measured_gamma)
    assert a.meta["seed"] == 0 and c.meta["seed"] == 1
    # a NumPy integer seed is stored as a Python int: the meta goes to JSON
    d = simulate(Script(), p, cfg, NoiseModel(), np.int64(1), initial=start)
    assert type(d.meta["seed"]) is int and json.loads(json.dumps(d.meta))["seed"] == 1
    np.testing.assert_array_equal(d.measured_gamma, c.measured_gamma)
    quiet = simulate(Script(), p, cfg, initial=start)
    np.testing.assert_array_equal(quiet.measured_gamma, 0.0)
    assert quiet.meta["noise"] == SILENT
