"""The trajectory type, the flight plan and the stance Hamiltonian system against values
written out here.

The references share no code with the modules under test:

- quintics are solved from their six boundary conditions with ``numpy.linalg.solve`` on the
  matrix of the monomials and their derivatives, and evaluated by
  ``numpy.polynomial.Polynomial``;
- the flatness maps (u1, u2, F_act, the ground reaction, u̇2) are written out from
  docs/conventions.md;
- the body angle is the double integral of ψ̈ = −(m/I_b)·u2 by ``scipy.integrate.quad``, or
  in flight the closed form ψ − ψ0 = ψ̇0·t − (J_leg/I_b)·(γ − γ0 − γ̇0·t);
- the flight time is projectile motion, the touchdown leg rate the polar kinematics;
- the stance ODEs are Hamilton's equations ż = ∂H/∂λ, λ̇ = −∂H/∂z of the Hamiltonian of
  docs/solver.md, written here and differentiated by complex steps (exact to rounding).
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import FrozenInstanceError, fields
from types import SimpleNamespace

import numpy as np
import pytest
from numpy.polynomial import Polynomial
from references import quintic
from scipy.integrate import quad

import trajlib as tl
from trajlib.model.errors import ExtrapolationError, ParameterError, SolveTimeout
from trajlib.planning.flight import (
    FlightPlan,
    LiftoffState,
    flight_quintic,
    plan_flight,
    solve_flight_bvp,
)
from trajlib.planning.hamiltonian import StanceSystem
from trajlib.planning.trajectory import (
    CHANNEL_UNITS,
    CHANNELS,
    DEFAULT_SAMPLES,
    SampledBackend,
    SplineBackend,
    Trajectory,
    _Hermite,
    derived_channels,
    integrate_attitude,
)

# No parameter is 1, and no two coincide: a product and a quotient never agree by accident.
P = tl.HopperParams(m=1.7, k=260.0, c=1.4, l0=0.52, I_b=0.6, J_leg=0.13, g=9.7)
KAPPA = P.m / P.I_b
T = 0.37  # s


# --- references ----------------------------------------------------------------------


def derivs(p: Polynomial, x, n: int) -> np.ndarray:
    """[p, p', ..., p^(n)] at x, shape (n + 1, ...)."""
    return np.stack([p.deriv(k)(x) if k else p(x) for k in range(n + 1)])


def ref_inputs(Y, p=P):
    """u1, u2 of docs/conventions.md (stance)."""
    l, g, dl, dg, ddl, ddg = Y
    u1 = ddl - l * dg**2 + p.g * np.cos(g)
    u2 = l**2 * ddg + 2 * l * dl * dg - p.g * l * np.sin(g)
    return u1, u2


def ref_u2_rate(Y, jerk_g, p=P):
    """d/dt of u2 = l²γ̈ + 2 l l̇ γ̇ − g l sin γ, term by term."""
    l, g, dl, dg, ddl, ddg = Y
    return (
        2 * l * dl * ddg
        + l**2 * jerk_g
        + 2 * dl * dl * dg
        + 2 * l * ddl * dg
        + 2 * l * dl * ddg
        - p.g * dl * np.sin(g)
        - p.g * l * dg * np.cos(g)
    )


# Two flat outputs, given as quintics in s on [0, 1] (no special values).
L_S = Polynomial([0.47, -0.21, 0.33, -0.12, 0.08, -0.05])
G_S = Polynomial([0.11, -0.42, 0.27, 0.36, -0.19, 0.07])
PSI_S = Polynomial([0.0, 0.23, -0.31, 0.17, 0.05, -0.09])


def flat_of_s(s):
    """s-derivatives (2, 4, n) of the two quintics: the TrajectoryBackend.flat layout."""
    return np.stack([derivs(L_S, s, 3), derivs(G_S, s, 3)])


def time_derivs(s, duration=T):
    """(2, 4, n): time derivatives of [l, γ] at s = t/T."""
    return flat_of_s(s) / duration ** np.arange(4)[None, :, None]


def sampled_trajectory(nodes, phase="stance", psi0=0.0, duration=T):
    nodes = np.asarray(nodes, dtype=float)
    flat = flat_of_s(nodes)[:, :3]
    psi = derivs(PSI_S, nodes, 2)
    return Trajectory(SampledBackend(nodes, flat, psi), duration, P, phase, psi0)


class Recorder:
    """A backend that records the normalised times it is asked for."""

    def __init__(self):
        self.calls = []

    def flat(self, s):
        self.calls.append(np.array(s))
        return np.stack([np.full((4, s.size), 2.0), np.full((4, s.size), 3.0)])

    def attitude(self, s):
        return np.stack([np.full(s.size, 0.25), np.full(s.size, 0.5)])


# --- constants -----------------------------------------------------------------------


def test_channel_units_and_order():
    assert CHANNEL_UNITS == {
        "l": "m",
        "dl": "m/s",
        "ddl": "m/s^2",
        "dddl": "m/s^3",
        "gamma": "rad",
        "dgamma": "rad/s",
        "ddgamma": "rad/s^2",
        "dddgamma": "rad/s^3",
        "psi": "rad",
        "dpsi": "rad/s",
        "ddpsi": "rad/s^2",
        "dddpsi": "rad/s^3",
        "u1": "m/s^2",
        "u2": "m^2/s^2",
        "F": "N",
        "tau": "N*m",
        "F_act": "N",
        "grf_n": "N",
        "grf_t": "N",
    }
    assert CHANNELS == tuple(CHANNEL_UNITS) and isinstance(CHANNELS, tuple)
    assert DEFAULT_SAMPLES == 101


# --- the piecewise quintic Hermite interpolant ---------------------------------------


NODES = np.array([0.0, 0.13, 0.3, 0.31, 0.62, 1.0])  # non-uniform, one short interval


def test_hermite_reproduces_a_quintic_off_the_nodes():
    vals = np.stack([derivs(L_S, NODES, 2), derivs(G_S, NODES, 2)], axis=1)  # (3, 2, N)
    herm = _Hermite(NODES, vals)
    np.testing.assert_array_equal(herm.nodes, NODES)
    np.testing.assert_allclose(herm.h, np.diff(NODES), rtol=0, atol=0)
    s = np.array([0.0, 0.05, 0.13, 0.2, 0.5, 0.62, 0.9, 1.0])
    for order in range(6):
        got = herm(s, order)
        assert got.shape == (order + 1, 2, s.size)
        for c, p in enumerate((L_S, G_S)):
            np.testing.assert_allclose(got[:, c], derivs(p, s, order), rtol=1e-9, atol=1e-10)
    # on the short interval (h = 0.01) rounding grows by 1/h per order
    got = herm(np.array([0.305]), 5)[:, :, 0]
    for c, p in enumerate((L_S, G_S)):
        ref = derivs(p, 0.305, 5)
        np.testing.assert_allclose(got[:3, c], ref[:3], rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(got[3:, c], ref[3:], rtol=1e-4)


def _ref_piece(s_a, s_b, ends_a, ends_b):
    """The interval's quintic in (s − s_a) from the Hermite data at both ends."""
    return quintic(ends_a, ends_b, s_b - s_a)


def test_hermite_of_a_non_polynomial_is_piecewise_with_the_right_interval_at_nodes():
    # exp(s)·sin(3s): each piece is its own quintic; at an inner node the interval to the
    # right is used; outside [0, 1] the end intervals extend.
    f = [
        lambda x: np.exp(x) * np.sin(3 * x),
        lambda x: np.exp(x) * (np.sin(3 * x) + 3 * np.cos(3 * x)),
        lambda x: np.exp(x) * (-8 * np.sin(3 * x) + 6 * np.cos(3 * x)),
    ]
    vals = np.stack([fk(NODES) for fk in f])[:, None, :]
    herm = _Hermite(NODES, vals)
    pieces = [
        _ref_piece(NODES[i], NODES[i + 1], vals[:, 0, i], vals[:, 0, i + 1])
        for i in range(NODES.size - 1)
    ]
    cases = [(-0.1, 0), (0.0, 0), (0.07, 0), (0.13, 1), (0.3, 2), (0.305, 2), (0.31, 3)]
    cases += [(0.62, 4), (0.8, 4), (1.0, 4), (1.2, 4)]
    for s, i in cases:
        got = herm(np.array([s]), 3)[:, 0, 0]
        ref = derivs(pieces[i], s - NODES[i], 3)
        np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-10, err_msg=str(s))
    # value, slope and curvature are those given at every node
    np.testing.assert_allclose(herm(NODES, 2)[:, 0], vals[:, 0], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "nodes",
    [[0.0], [0.0, 0.5, 0.5, 1.0], [0.0, 0.6, 0.4, 1.0], [1.0, 0.0], [[0.0, 1.0], [0.0, 1.0]]],
)
def test_hermite_refuses_bad_nodes(nodes):
    n = np.size(nodes)
    with pytest.raises(ParameterError) as info:
        _Hermite(nodes, np.zeros((3, 1, n)))
    assert info.value.field == "nodes"
    assert info.value.reason == "must be strictly increasing, 2 or more"
    assert np.array_equal(np.asarray(info.value.value, dtype=float), np.asarray(nodes, float))


def test_hermite_two_nodes_are_one_quintic():
    p = quintic([0.3, -1.2, 2.5], [-0.4, 0.7, -3.1], 1.0)
    vals = derivs(p, np.array([0.0, 1.0]), 2)[:, None, :]
    herm = _Hermite([0.0, 1.0], vals)
    s = np.linspace(0.0, 1.0, 13)
    np.testing.assert_allclose(herm(s, 5)[:, 0], derivs(p, s, 5), rtol=1e-11, atol=1e-10)
    # integer data on float nodes: 4s² on [0, 0.5, 1]
    herm = _Hermite([0.0, 0.5, 1.0], [[[0, 1, 4]], [[0, 4, 8]], [[8, 8, 8]]])
    np.testing.assert_allclose(herm(np.array([0.25, 0.7]), 1)[:, 0], [[0.25, 1.96], [2, 5.6]])


# --- SampledBackend ------------------------------------------------------------------


def test_sampled_backend_layout_and_exactness():
    flat = flat_of_s(NODES)[:, :3]
    psi = derivs(PSI_S, NODES, 2)
    b = SampledBackend(list(NODES), flat.tolist(), psi.tolist())
    np.testing.assert_array_equal(b.nodes, NODES)
    s = np.array([0.01, 0.2, 0.45, 0.77, 0.999])
    got = b.flat(s)
    assert got.shape == (2, 4, s.size)
    np.testing.assert_allclose(got, flat_of_s(s), rtol=1e-11, atol=1e-10)
    att = b.attitude(s)
    assert att.shape == (2, s.size)
    np.testing.assert_allclose(att, derivs(PSI_S, s, 1), rtol=1e-11, atol=1e-12)


def test_sampled_backend_refusals():
    n = NODES.size
    good_flat, good_psi = np.zeros((2, 3, n)), np.zeros((3, n))
    with pytest.raises(ParameterError) as info:
        SampledBackend(NODES, np.zeros((2, 4, n)), good_psi)
    assert (info.value.field, info.value.value) == ("flat", (2, 4, n))
    assert info.value.reason == f"is expected to have shape (2, 3, {n})"
    with pytest.raises(ParameterError) as info:
        SampledBackend(NODES, good_flat, np.zeros((2, n)))
    assert (info.value.field, info.value.value) == ("psi", (2, n))
    assert info.value.reason == f"is expected to have shape (3, {n})"
    bad_flat = good_flat.copy()
    bad_flat[1, 2, 3] = np.inf
    with pytest.raises(ParameterError) as info:
        SampledBackend(NODES, bad_flat, good_psi)
    assert (info.value.field, info.value.value, info.value.reason) == (
        "flat",
        "non-finite",
        "must be finite",
    )
    # a non-finite body angle is named as such, not as `flat`
    bad_psi = good_psi.copy()
    bad_psi[2, 1] = np.nan
    with pytest.raises(ParameterError) as info:
        SampledBackend(NODES, good_flat, bad_psi)
    assert (info.value.field, info.value.value, info.value.reason) == (
        "psi",
        "non-finite",
        "must be finite",
    )
    SampledBackend(NODES, good_flat, good_psi)  # the good ones pass


# --- integrate_attitude --------------------------------------------------------------


def test_integrate_attitude_in_flight_is_the_closed_form():
    # Flight: ψ'' = −(J_leg/I_b)·γ'' in s, so ψ − ψ0 = ψ'0·s − (J_leg/I_b)(γ − γ0 − γ'0·s).
    nodes = np.array([0.0, 0.2, 0.25, 0.6, 1.0])
    dpsi0 = 0.8  # rad/s
    out = integrate_attitude(flat_of_s, nodes, T, "flight", P, dpsi0)
    assert out.shape == (3, nodes.size)
    r = P.J_leg / P.I_b
    g, g1, g2 = derivs(G_S, nodes, 2)
    pos = dpsi0 * T * nodes - r * (g - G_S(0.0) - G_S.deriv()(0.0) * nodes)
    rate = dpsi0 * T - r * (g1 - G_S.deriv()(0.0))
    np.testing.assert_allclose(out[0], pos, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(out[1], rate, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(out[2], -r * g2, rtol=1e-13, atol=1e-15)
    # the default body rate is 0
    np.testing.assert_allclose(
        integrate_attitude(flat_of_s, nodes, T, "flight", P)[1], rate - dpsi0 * T, atol=1e-15
    )


def _stance_psi_ss(s, duration=T, flat=flat_of_s):
    d = flat(np.atleast_1d(s)) / duration ** np.arange(4)[None, :, None]
    _, u2 = ref_inputs(np.concatenate([d[:, 0], d[:, 1], d[:, 2]]))
    return -KAPPA * u2 * duration**2


def _stance_psi_ref(nodes, dpsi0, duration=T, flat=flat_of_s):
    def a(x):
        return float(_stance_psi_ss(x, duration, flat)[0])

    pos, rate = [], []
    for s in nodes:
        r1 = quad(a, 0.0, s, epsabs=1e-15, epsrel=1e-13)[0]
        r0 = quad(lambda x, s=s: (s - x) * a(x), 0.0, s, epsabs=1e-15, epsrel=1e-13)[0]
        rate.append(dpsi0 * duration + r1)
        pos.append(dpsi0 * duration * s + r0)
    return np.array(pos), np.array(rate)


def test_integrate_attitude_in_stance_against_quadrature():
    nodes = np.array([0.0, 0.1, 0.35, 0.4, 0.7, 1.0])
    dpsi0 = -0.6
    out = integrate_attitude(flat_of_s, nodes, T, "stance", P, dpsi0)
    pos, rate = _stance_psi_ref(nodes, dpsi0)
    np.testing.assert_allclose(out[0], pos, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(out[1], rate, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(out[2], _stance_psi_ss(nodes), rtol=1e-13)


# --- SplineBackend -------------------------------------------------------------------


WEIGHTS = (1.3, 0.7 * P.l0**2)
LT = quintic([0.5, -2.1, 30.0], [0.45, 1.9, -12.0], T)  # l(t)
GT = quintic([0.12, 0.6, -4.0], [-0.1, -0.9, 3.0], T)  # γ(t)


def fake_sol(s):
    """Z(s) in physical units: quintic states, the jerk's costates, arbitrary attitude.

    Shaped like solve_bvp's ``sol``: a scalar s gives shape (16,).
    """
    t = np.asarray(s, dtype=float) * T
    Z = np.zeros((16,) + t.shape)
    dl, dg = derivs(LT, t, 3), derivs(GT, t, 3)
    Z[0:6] = np.stack([dl[0], dg[0], dl[1], dg[1], dl[2], dg[2]])
    Z[6:10] = 99.0  # P_pos and P_vel do not enter the flat outputs
    Z[10] = -2 * WEIGHTS[0] * dl[3]
    Z[11] = -2 * WEIGHTS[1] * dg[3]
    Z[12] = 0.3 * t - t**2
    Z[13] = 0.3 - 2 * t
    return Z


def _flat_t_of_s(s):
    t = np.atleast_1d(s) * T
    return np.stack([derivs(LT, t, 3), derivs(GT, t, 3)]) * T ** np.arange(4)[None, :, None]


def test_spline_backend_flat_with_attitude_states():
    nodes = np.linspace(0.0, 1.0, 5)
    b = SplineBackend(fake_sol, np.float64(T), WEIGHTS, nodes, True, "stance", P)
    assert b.T == T and type(b.T) is float
    np.testing.assert_array_equal(b.nodes, nodes)
    s = np.array([0.0, 0.27, 0.81, 1.0])
    np.testing.assert_allclose(b.flat(s), _flat_t_of_s(s), rtol=1e-12, atol=1e-12)
    assert b.flat(0.27).shape == (2, 4, 1)
    t = s * T
    np.testing.assert_allclose(b.attitude(s), [0.3 * t - t**2, (0.3 - 2 * t) * T], rtol=1e-14)
    assert b.attitude(0.5).shape == (2, 1)


def test_spline_backend_integrates_attitude_without_attitude_states():
    nodes = np.linspace(0.0, 1.0, 41)
    dpsi0 = 0.45
    b = SplineBackend(fake_sol, T, WEIGHTS, nodes, False, "stance", P, dpsi0)
    s = np.array([0.0, 0.0123, 0.5, 0.7777, 1.0])

    def flat(x):
        return _flat_t_of_s(x)

    pos, rate = _stance_psi_ref(s, dpsi0, flat=flat)
    att = b.attitude(s)
    np.testing.assert_allclose(att[0], pos, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(att[1], rate, rtol=1e-9, atol=1e-10)
    # the default body rate is 0
    b0 = SplineBackend(fake_sol, T, WEIGHTS, nodes, False, "stance", P)
    np.testing.assert_allclose(b0.attitude(s)[1], rate - dpsi0 * T, rtol=1e-9, atol=1e-9)


# --- Trajectory ----------------------------------------------------------------------


def test_trajectory_attributes_and_repr():
    b = Recorder()
    tr = Trajectory(b, 2, P, "flight", 1)
    assert tr.backend is b and tr.params is P and tr.phase == "flight"
    assert tr.duration == 2.0 and isinstance(tr.duration, float)
    assert tr.psi0 == 1.0 and isinstance(tr.psi0, float)
    assert Trajectory(b, 2, P, "stance").psi0 == 0.0
    assert repr(Trajectory(b, 0.123456789, P, "stance")) == (
        "Trajectory(phase='stance', duration=0.123457 s, backend=Recorder)"
    )


def test_trajectory_refusals():
    b = Recorder()
    with pytest.raises(ParameterError) as info:
        Trajectory(b, T, P, "swing")
    assert (info.value.field, info.value.value) == ("phase", "swing")
    assert info.value.reason == "must be 'stance' or 'flight'"
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ParameterError) as info:
            Trajectory(b, bad, P, "stance")
        assert info.value.field == "duration"
    for bad in (True, math.inf, "0.1"):
        with pytest.raises(ParameterError) as info:
            Trajectory(b, T, P, "stance", bad)
        assert info.value.field == "psi0"


def test_time_is_normalised_and_clipped_within_rounding():
    b = Recorder()
    tr = Trajectory(b, T, P, "stance")
    eps = 1e-12 * T
    got = tr.flat([0.0, T / 4, T + eps, -eps])
    np.testing.assert_array_equal(b.calls[-1], [0.0, 0.25, 1.0, 0.0])
    ref = np.array([2.0, 3.0])[:, None, None] / T ** np.arange(4)[None, :, None]
    np.testing.assert_allclose(got, np.broadcast_to(ref, (2, 4, 4)), rtol=1e-15)
    tr.flat(T / 2)
    np.testing.assert_array_equal(b.calls[-1], [0.5])
    tr.flat([1.5 * T, -T], extrapolate=True)
    np.testing.assert_allclose(b.calls[-1], [1.5, -1.0], rtol=1e-15)
    for t in (T + 2 * eps, -2 * eps):
        with pytest.raises(ExtrapolationError):
            tr.flat(t)


def test_outside_time_message_names_the_first_bad_time():
    tr = Trajectory(Recorder(), T, P, "stance")
    msg = "`t` must lie in [0, 0.37] s, but got 0.5; pass extrapolate=True to evaluate outside."
    for call in (tr.flat, tr.evaluate, lambda t: tr("l", t)):
        with pytest.raises(ExtrapolationError, match=re.escape(msg)):
            call([0.1, 0.5, -0.6])
    with pytest.raises(ExtrapolationError) as info:
        tr.evaluate([0.1, math.nan])
    assert str(info.value) == "`t` must be finite real numbers, but got [0.1, nan]."
    assert isinstance(info.value.__cause__, ParameterError)
    assert info.value.__cause__.field == "t"
    with pytest.raises(ExtrapolationError, match="finite"):
        tr.flat(math.inf, extrapolate=True)


def test_evaluate_every_channel_of_a_stance_plan():
    psi0 = 0.21
    tr = sampled_trajectory(NODES, "stance", psi0)
    s = np.array([0.0, 0.07, 0.4, 0.93, 1.0])
    t = s * T
    ch = tr.evaluate(t)
    assert tuple(ch) == CHANNELS
    d = time_derivs(s)
    Y = np.concatenate([d[:, 0], d[:, 1], d[:, 2]])
    l, g, dl, dg, ddl, ddg = Y
    u1, u2 = ref_inputs(Y)
    F, tau = P.m * u1, P.m * u2
    ref = {
        "l": d[0, 0],
        "dl": d[0, 1],
        "ddl": d[0, 2],
        "dddl": d[0, 3],
        "gamma": d[1, 0],
        "dgamma": d[1, 1],
        "ddgamma": d[1, 2],
        "dddgamma": d[1, 3],
        "psi": psi0 + PSI_S(s),
        "dpsi": PSI_S.deriv()(s) / T,
        "ddpsi": -tau / P.I_b,
        "dddpsi": -P.m / P.I_b * ref_u2_rate(Y, d[1, 3]),
        "u1": u1,
        "u2": u2,
        "F": F,
        "tau": tau,
        "F_act": F - P.k * (P.l0 - l) + P.c * dl,
        "grf_n": F * np.cos(g) - tau / l * np.sin(g),
        "grf_t": -F * np.sin(g) - tau / l * np.cos(g),
    }
    for name, value in ref.items():
        assert ch[name].shape == (s.size,), name
        np.testing.assert_allclose(ch[name], value, rtol=1e-10, atol=1e-10, err_msg=name)
    np.testing.assert_allclose(tr.flat(t), d, rtol=1e-10, atol=1e-10)
    # the body jerk is the time derivative of the body acceleration
    h = 1e-6
    fd = (tr("ddpsi", t[1:4] + h) - tr("ddpsi", t[1:4] - h)) / (2 * h)
    np.testing.assert_allclose(ch["dddpsi"][1:4], fd, rtol=1e-6)


def test_evaluate_every_channel_of_a_flight_plan():
    tr = sampled_trajectory(NODES, "flight", -0.3)
    s = np.array([0.15, 0.5, 0.85])
    ch = tr.evaluate(s * T)
    d = time_derivs(s)
    zero = np.zeros(s.size)
    ref = {
        "psi": -0.3 + PSI_S(s),
        "u1": zero,
        "u2": P.J_leg * d[1, 2] / P.m,
        "F": zero,
        "tau": P.J_leg * d[1, 2],
        "ddpsi": -P.J_leg / P.I_b * d[1, 2],
        "dddpsi": -P.J_leg / P.I_b * d[1, 3],
        "F_act": zero,
        "grf_n": zero,
        "grf_t": zero,
    }
    for name, value in ref.items():
        assert ch[name].shape == (s.size,), name
        np.testing.assert_allclose(ch[name], value, rtol=1e-10, atol=1e-12, err_msg=name)


def test_channel_selection_order_and_refusal():
    tr = sampled_trajectory(NODES)
    t = np.array([0.1, 0.2])
    full = tr.evaluate(t)
    for names in (["grf_t"], ["grf_n"], ["dddpsi"], ["tau", "l", "F_act"]):
        ch = tr.evaluate(t, names)
        assert list(ch) == names
        for c in names:
            np.testing.assert_array_equal(ch[c], full[c])
    got = tr("grf_t", 0.1)
    assert got.shape == (1,)
    assert got[0] == pytest.approx(full["grf_t"][0], rel=1e-14)
    with pytest.raises(ParameterError) as info:
        tr.evaluate(t, ("l", "leg", "psi", "Fz"))
    assert (info.value.field, info.value.value) == ("channels", ["leg", "Fz"])
    assert info.value.reason == f"must be among {CHANNELS}"


def test_derived_channels_keep_any_trailing_shape():
    rng = np.random.default_rng(11)
    d = rng.normal(size=(2, 4, 3, 2)) * 0.1
    d[0, 0] += 0.45
    psi, dpsi = rng.normal(size=(3, 2)), rng.normal(size=(3, 2))
    for phase in ("stance", "flight"):
        ch = derived_channels(phase, d, psi, dpsi, P, CHANNELS)
        assert tuple(ch) == CHANNELS
        for name, v in ch.items():
            assert np.shape(v) == (3, 2), (phase, name)
        np.testing.assert_array_equal(ch["psi"], psi)
        np.testing.assert_array_equal(ch["dpsi"], dpsi)
        np.testing.assert_array_equal(ch["dddgamma"], d[1, 3])
        np.testing.assert_array_equal(ch["ddl"], d[0, 2])
    ch = derived_channels("stance", d, psi, dpsi, P, iter(["grf_n", "psi"]))
    assert list(ch) == ["grf_n", "psi"]


def test_uniform_times_sample_and_counts():
    tr = sampled_trajectory(NODES)
    np.testing.assert_array_equal(tr.uniform_times(2), [0.0, T])
    np.testing.assert_allclose(tr.uniform_times(5), T * np.array([0, 0.25, 0.5, 0.75, 1]))
    assert tr.uniform_times().shape == (101,)
    assert tr.uniform_times(np.int64(3)).shape == (3,)
    t, ch = tr.sample()
    assert t.shape == (101,) and tuple(ch) == CHANNELS and ch["l"].shape == (101,)
    t, ch = tr.sample(4, ("gamma", "F"))
    np.testing.assert_allclose(t, np.linspace(0, T, 4))
    assert list(ch) == ["gamma", "F"]
    np.testing.assert_allclose(ch["gamma"], G_S(t / T), rtol=1e-11)
    for bad in (1, 0, -3, True, 2.0, "5", None):
        for call in (tr.uniform_times, tr.sample, tr.resampled):
            with pytest.raises(ParameterError) as info:
                call(bad)
            assert (info.value.field, info.value.reason) == ("n", "must be an integer >= 2")
            assert info.value.value is bad


def test_resampled_is_a_sampled_trajectory_on_uniform_nodes():
    psi0 = 0.4
    src = sampled_trajectory(NODES, "stance", psi0)
    rs = src.resampled(5)
    assert isinstance(rs, Trajectory) and isinstance(rs.backend, SampledBackend)
    assert (rs.duration, rs.params, rs.phase, rs.psi0) == (T, P, "stance", psi0)
    np.testing.assert_allclose(rs.backend.nodes, [0, 0.25, 0.5, 0.75, 1.0], rtol=0, atol=0)
    s = np.array([0.1, 0.33, 0.6, 0.95])
    a, b = src.evaluate(s * T), rs.evaluate(s * T)
    for name in ("l", "dl", "ddl", "dddl", "gamma", "dddgamma", "F", "grf_t"):
        np.testing.assert_allclose(b[name], a[name], rtol=1e-10, atol=1e-10, err_msg=name)
    # ψ is re-tabulated with the d²ψ/ds² of the flat outputs, not the source's own:
    # between the nodes it is the Hermite of (ψ, ψ', −(m/I_b)·u2·T²).
    nodes = rs.backend.nodes
    psi_ss = _stance_psi_ss(nodes)
    vals = np.stack([PSI_S(nodes), PSI_S.deriv()(nodes), psi_ss])
    for i, x in enumerate(s):
        k = int(x // 0.25)
        piece = _ref_piece(nodes[k], nodes[k + 1], vals[:, k], vals[:, k + 1])
        ref = derivs(piece, x - nodes[k], 1)
        assert b["psi"][i] == pytest.approx(psi0 + ref[0], rel=1e-11)
        assert b["dpsi"][i] == pytest.approx(ref[1] / T, rel=1e-10)
    assert rs.resampled().backend.nodes.size == 101
    fl = sampled_trajectory(NODES, "flight", 0.0, 0.8).resampled(3)
    assert (fl.phase, fl.duration) == ("flight", 0.8)


# --- flight --------------------------------------------------------------------------


def test_liftoff_state_fields_defaults_and_refusals():
    assert [f.name for f in fields(LiftoffState)] == ["gamma", "dgamma", "dx", "dy", "ddgamma", "y"]
    lo = LiftoffState(gamma=-1, dgamma=np.float32(0.5), dx=2, dy=3)
    assert (lo.gamma, lo.dgamma, lo.dx, lo.dy, lo.ddgamma, lo.y) == (-1.0, 0.5, 2.0, 3.0, 0.0, None)
    assert all(type(getattr(lo, n)) is float for n in ("gamma", "dgamma", "dx", "dy", "ddgamma"))
    assert type(LiftoffState(0, 0, 0, 1, 0, 2).y) is float
    with pytest.raises(FrozenInstanceError):
        lo.gamma = 0.3
    plan = plan_flight(lo.__class__(0.0, 0.0, 0.3, 2.0), 0.1, P)
    with pytest.raises(FrozenInstanceError):
        plan.duration = 1.0
    for i, name in enumerate(("gamma", "dgamma", "dx", "dy", "ddgamma", "y")):
        args = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
        args[i] = math.nan
        with pytest.raises(ParameterError) as info:
            LiftoffState(*args)
        assert info.value.field == f"liftoff.{name}"
    assert [f.name for f in fields(FlightPlan)] == [
        "trajectory",
        "duration",
        "touchdown",
        "dgamma_td",
    ]


def test_flight_quintic_is_the_minimum_jerk_quintic():
    start, end, dur = [0.2, -1.1, 3.0], [-0.15, 0.4, -2.0], 0.43
    c = flight_quintic(*start, *end, dur)
    p = quintic(start, end, dur)
    np.testing.assert_allclose(c, p.coef * dur ** np.arange(6), rtol=1e-12, atol=1e-14)
    # vectorised over sets
    cv = flight_quintic(*np.array([start, start]).T, *np.array([end, end]).T, [dur, 2 * dur])
    assert cv.shape == (6, 2)
    np.testing.assert_allclose(cv[:, 0], c, rtol=1e-14)
    p2 = quintic(start, end, 2 * dur)
    np.testing.assert_allclose(cv[:, 1], p2.coef * (2 * dur) ** np.arange(6), rtol=1e-11)


def _flight_reference(lo, gamma_d, y_lo):
    g = P.g
    y_td = P.l0 * np.cos(gamma_d)
    Tf = (lo.dy + np.sqrt(lo.dy**2 + 2 * g * (y_lo - y_td))) / g
    dy_td = lo.dy - g * Tf
    dgamma_td = -(lo.dx * np.cos(gamma_d) + dy_td * np.sin(gamma_d)) / P.l0
    gam = quintic([lo.gamma, lo.dgamma, lo.ddgamma], [gamma_d, dgamma_td, 0.0], Tf)
    return Tf, dy_td, dgamma_td, gam


@pytest.mark.parametrize("from_apex", [False, True])
def test_plan_flight_against_projectile_motion_and_the_quintic(from_apex):
    if from_apex:
        lo = LiftoffState(gamma=-0.05, dgamma=0.3, dx=0.6, dy=0.0, ddgamma=1.5, y=0.71)
        y_lo = 0.71
    else:
        lo = LiftoffState(gamma=-0.09, dgamma=-0.36, dx=0.4, dy=2.1, ddgamma=-2.0)
        y_lo = P.l0 * np.cos(lo.gamma)
    gamma_d, psi0, dpsi0 = 0.13, 0.07, -0.25
    plan = plan_flight(lo, gamma_d, P, psi0, dpsi0)
    Tf, dy_td, dgamma_td, gam = _flight_reference(lo, gamma_d, y_lo)
    assert isinstance(plan, FlightPlan)
    assert plan.duration == pytest.approx(Tf, rel=1e-14) and type(plan.duration) is float
    assert plan.dgamma_td == pytest.approx(dgamma_td, rel=1e-13)
    assert type(plan.dgamma_td) is float
    td = plan.touchdown
    assert isinstance(td, tl.TouchdownState)
    assert (td.gamma, td.dx) == (gamma_d, lo.dx)
    assert td.dy == pytest.approx(dy_td, rel=1e-14)
    tr = plan.trajectory
    assert (tr.phase, tr.duration, tr.params, tr.psi0) == ("flight", plan.duration, P, psi0)
    assert isinstance(tr.backend, SampledBackend)
    np.testing.assert_allclose(tr.backend.nodes, np.linspace(0, 1, 21), rtol=0, atol=0)
    t = np.array([0.0, 0.013, 0.3, 0.5, 0.77, 1.0]) * Tf
    ch = tr.evaluate(t)
    dg = derivs(gam, t, 3)
    for k, name in enumerate(("gamma", "dgamma", "ddgamma", "dddgamma")):
        np.testing.assert_allclose(ch[name], dg[k], rtol=1e-9, atol=1e-9, err_msg=name)
    np.testing.assert_allclose(ch["l"], P.l0, rtol=1e-15)
    for name in ("dl", "ddl", "dddl", "F", "u1"):
        np.testing.assert_array_equal(ch[name], 0.0)
    r = P.J_leg / P.I_b
    psi = psi0 + dpsi0 * t - r * (dg[0] - lo.gamma - lo.dgamma * t)
    np.testing.assert_allclose(ch["psi"], psi, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(ch["dpsi"], dpsi0 - r * (dg[1] - lo.dgamma), rtol=1e-10, atol=1e-11)
    np.testing.assert_allclose(ch["tau"], P.J_leg * dg[2], rtol=1e-9, atol=1e-9)


def test_plan_flight_defaults_and_refusals():
    lo = LiftoffState(gamma=-0.09, dgamma=-0.36, dx=0.4, dy=2.1)
    plan = plan_flight(lo, -0.02, P)
    assert plan.trajectory.psi0 == 0.0
    ch = plan.trajectory.evaluate([0.0, 0.1], ("psi", "dpsi", "ddgamma"))
    np.testing.assert_allclose(ch["psi"][0], 0.0, atol=0)
    np.testing.assert_allclose(ch["dpsi"][0], 0.0, atol=1e-15)
    assert ch["ddgamma"][0] == pytest.approx(0.0, abs=1e-12)  # LiftoffState's default
    for bad in (np.pi / 2, -np.pi / 2, 2.0, -1.6):
        with pytest.raises(ParameterError) as info:
            plan_flight(lo, bad, P)
        assert (info.value.field, info.value.reason) == ("gamma_d", "must lie in (−π/2, π/2) rad")
        assert info.value.value == bad and type(info.value.value) is float
    with pytest.raises(ParameterError) as info:
        plan_flight(lo, math.nan, P)
    assert info.value.field == "gamma_d"
    plan_flight(lo, np.pi / 2 - 1e-3, P)  # just inside: high enough to land
    low = LiftoffState(gamma=0.0, dgamma=0.0, dx=0.4, dy=0.1, y=0.3)
    with pytest.raises(ParameterError) as info:
        plan_flight(low, 0.0, P)
    assert info.value.field == "dy_lo"


def test_flight_bvp_is_the_closed_form_with_its_costates():
    start, end, dur = [-0.09, -0.36, 0.8], [0.13, -1.2, -0.5], 0.41
    sol = solve_flight_bvp(start, end, dur)
    assert sol.status == 0 and sol.success
    assert sol.x[0] == 0.0 and sol.x[-1] == 1.0
    p = quintic(start, end, dur)
    s = np.linspace(0.0, 1.0, 37)
    t = s * dur
    Z = sol.sol(s)
    assert Z.shape == (6, s.size)
    d = derivs(p, t, 5)
    np.testing.assert_allclose(Z[0], d[0], atol=1e-9)
    np.testing.assert_allclose(Z[1], d[1], atol=1e-7)
    np.testing.assert_allclose(Z[2], d[2], atol=1e-5 * np.max(np.abs(d[2])))
    # W = 1: P_acc = −2γ⃛, P_vel = 2γ⁽⁴⁾, P_pos = −2γ⁽⁵⁾ (w = −P_acc/2)
    for row, k, sign in ((5, 3, -2), (4, 4, 2), (3, 5, -2)):
        ref = sign * d[k]
        np.testing.assert_allclose(Z[row], ref, atol=1e-5 * np.max(np.abs(ref)), err_msg=k)
    np.testing.assert_allclose(sol.y[:3, 0], start, atol=1e-10)
    np.testing.assert_allclose(sol.y[:3, -1], end, atol=1e-10)
    assert sol.niter <= 6, sol.niter  # linear problem, exact Jacobian


def test_flight_bvp_hands_solve_bvp_the_hamiltonian_system(monkeypatch):
    """The callbacks, the initial guess and the options that reach solve_bvp.

    H = w² + P_pos·γ̇ + P_vel·γ̈ + P_acc·w with w = −P_acc/2 gives, in s = t/T,
    Z' = T·[γ̇, γ̈, −P_acc/2, 0, −P_pos, −P_vel].
    """
    import trajlib.planning.flight as flight_module

    seen = []
    real_solve_bvp = flight_module.solve_bvp

    def spy(fun, bc, x, y, **kw):
        seen.append((fun, bc, np.array(x), np.array(y), kw))
        return real_solve_bvp(fun, bc, x, y, **kw)

    monkeypatch.setattr(flight_module, "solve_bvp", spy)
    start, end, dur = [-0.09, -0.36, 0.8], [0.13, -1.2, -0.5], 0.41
    solve_flight_bvp(start, end, dur)
    solve_flight_bvp(start, end, dur, tol=1e-6, max_nodes=300)
    (fun, bc, x, y, kw), (*_, kw2) = seen
    assert set(kw) == {"fun_jac", "tol", "max_nodes"}
    assert (kw["tol"], kw["max_nodes"]) == (1e-8, 5000)
    assert (kw2["tol"], kw2["max_nodes"]) == (1e-6, 300)
    # the initial guess is the closed form with its costates, on 9 uniform nodes
    np.testing.assert_array_equal(x, np.linspace(0.0, 1.0, 9))
    d = derivs(quintic(start, end, dur), x * dur, 5)
    guess = np.stack([d[0], d[1], d[2], -2 * d[5], 2 * d[4], -2 * d[3]])
    np.testing.assert_allclose(y, guess, rtol=1e-9, atol=1e-9 * np.max(np.abs(guess)))
    Z = np.random.default_rng(3).normal(size=(6, 4))

    def ref_fun(Z):
        return dur * np.stack([Z[1], Z[2], -Z[5] / 2, 0 * Z[0], -Z[3], -Z[4]])

    np.testing.assert_allclose(fun(np.linspace(0, 1, 4), Z), ref_fun(Z), rtol=1e-15)
    J = kw["fun_jac"](np.linspace(0, 1, 4), Z)
    assert J.shape == (6, 6, 4)
    eye = np.eye(6)
    A = np.stack([ref_fun(eye[:, [i]])[:, 0] for i in range(6)], axis=1)
    for j in range(4):
        np.testing.assert_allclose(J[:, :, j], A, rtol=1e-15, atol=0)
    Za, Zb = Z[:, 0], Z[:, 1]
    np.testing.assert_allclose(
        bc(Za, Zb), np.r_[Za[:3] - start, Zb[:3] - end], rtol=1e-15, atol=1e-16
    )


# --- the stance Hamiltonian system ---------------------------------------------------


BOUNDARY = tl.StanceBoundary(
    np.array([0.52, 0.11, -1.9, -3.2, 14.0, 2.5]),
    np.array([0.52, -0.13, 1.7, -2.9, -8.0, 1.5]),
    "consistent",
)


def make_system(rho_u=0.0, rho_t=None, T_fixed=0.31, attitude=None, dpsi0=0.0, deadline=np.inf):
    cost = tl.StanceCost(w_l=1.3, w_gamma=0.7, rho_u=rho_u, rho_t=rho_t)
    pr = tl.StanceProblem(BOUNDARY, P, cost, T=T_fixed, attitude=attitude, dpsi0=dpsi0)
    return StanceSystem(pr, deadline)


def ref_hamiltonian(Z, W, rho_u, rho_t, att):
    """H = wᵀWw + ρ_u e + ρ_t + λᵀf with the minimising w = −P_acc/(2W), any complex Z."""
    y, Pc = Z[:6], Z[6:12]
    l, dl = y[0], y[2]
    u1, u2 = ref_inputs(y)
    a1 = u1 - P.k / P.m * (P.l0 - l) + P.c / P.m * dl
    a2 = u2 / P.l0
    w = -Pc[4:6] / (2 * np.asarray(W))
    H = W[0] * w[0] ** 2 + W[1] * w[1] ** 2 + rho_u * (a1**2 + a2**2) + rho_t
    H = H + Pc[0] * y[2] + Pc[1] * y[3] + Pc[2] * y[4] + Pc[3] * y[5]
    H = H + Pc[4] * w[0] + Pc[5] * w[1]
    if att:
        H = H + Z[14] * Z[13] + Z[15] * (-KAPPA * u2)
    return H


def ref_grad(Z, *args):
    """∂H/∂Z by complex steps."""
    h = 1e-30
    g = np.empty(Z.size)
    for i in range(Z.size):
        Zc = Z.astype(complex)
        Zc[i] += 1j * h
        g[i] = ref_hamiltonian(Zc, *args).imag / h
    return g


def ref_rhs(Z, *args):
    """Hamilton's equations: states (0..5, 12, 13) and their costates (6..11, 14, 15)."""
    g = ref_grad(Z, *args)
    out = np.empty(Z.size)
    pairs = [(i, i + 6) for i in range(6)] + ([(12, 14), (13, 15)] if Z.size == 16 else [])
    for x, lam in pairs:
        out[x] = g[lam]
        out[lam] = -g[x]
    return out


def random_Z(rng, n, m):
    Z = rng.normal(size=(n, m))
    Z[0] = rng.uniform(0.3, 0.55, m)  # l
    Z[1] = rng.uniform(-0.3, 0.3, m)  # γ
    Z[6:12] *= 3.0
    return Z


CASES = {
    "jerk only": dict(),
    "effort": dict(rho_u=3.7),
    "free time": dict(rho_u=2.1, rho_t=11.0, T_fixed=None),
    "attitude": dict(attitude=tl.AttitudeTarget(0.05, -0.4), dpsi0=0.3),
    "all": dict(rho_u=3.7, rho_t=5.0, T_fixed=None, attitude=tl.AttitudeTarget(-0.1, 0.2)),
}


def _args(sys, case):
    kw = CASES[case]
    rho_t = kw.get("rho_t", 0.0) if kw.get("T_fixed", 0.31) is None else 0.0
    return (WEIGHTS, kw.get("rho_u", 0.0), rho_t, "attitude" in kw)


@pytest.mark.parametrize("case", list(CASES))
def test_system_shape_and_constants(case):
    sys = make_system(**CASES[case])
    att = "attitude" in CASES[case]
    assert sys.n == (16 if att else 12) and sys.att == att
    assert sys.kappa == pytest.approx(P.m / P.I_b, rel=1e-15)
    np.testing.assert_allclose(sys.W, WEIGHTS, rtol=1e-15)
    np.testing.assert_allclose(sys.winv, 1 / np.array(WEIGHTS), rtol=1e-15)
    assert sys.rho_u == CASES[case].get("rho_u", 0.0)
    assert sys.rho_t == _args(sys, case)[2]
    assert sys.p is P and sys.deadline == np.inf


@pytest.mark.parametrize("case", list(CASES))
def test_rhs_is_hamiltons_equations(case):
    sys = make_system(**CASES[case])
    args = _args(sys, case)
    Z = random_Z(np.random.default_rng(5), sys.n, 4)
    got = sys.physical_rhs(Z)
    assert got.shape == (sys.n, 4)
    for j in range(4):
        ref = ref_rhs(Z[:, j], *args)
        np.testing.assert_allclose(got[:, j], ref, rtol=1e-12, atol=1e-12 * np.max(np.abs(ref)))
        # the control law: w minimises wᵀWw + P_acc·w, i.e. 2Ww + P_acc = 0
        np.testing.assert_allclose(2 * np.array(WEIGHTS) * got[4:6, j], -Z[10:12, j], rtol=1e-14)
        assert sys.hamiltonian(Z[:, j]) == pytest.approx(ref_hamiltonian(Z[:, j], *args), rel=1e-13)
        g = ref_grad(Z[:, j], *args)
        np.testing.assert_allclose(
            sys.hamiltonian_grad(Z[:, j]), g, rtol=1e-12, atol=1e-12 * np.max(np.abs(g))
        )


@pytest.mark.parametrize("case", list(CASES))
def test_jacobian_is_the_derivative_of_hamiltons_equations(case):
    sys = make_system(**CASES[case])
    args = _args(sys, case)
    Z = random_Z(np.random.default_rng(9), sys.n, 2)
    J = sys.physical_jac(Z)
    assert J.shape == (sys.n, sys.n, 2)
    for j in range(2):
        h = 1e-5
        fd = np.empty((sys.n, sys.n))
        for i in range(sys.n):
            e = np.zeros(sys.n)
            e[i] = h
            fd[:, i] = (ref_rhs(Z[:, j] + e, *args) - ref_rhs(Z[:, j] - e, *args)) / (2 * h)
        np.testing.assert_allclose(J[:, :, j], fd, rtol=1e-6, atol=1e-7 * np.max(np.abs(fd)))


@pytest.mark.parametrize("case", list(CASES))
def test_fun_and_fun_jac_scale_by_the_duration(case):
    sys = make_system(**CASES[case])
    free = CASES[case].get("T_fixed", 0.31) is None
    Z = random_Z(np.random.default_rng(2), sys.n, 3)
    s = np.linspace(0, 1, 3)
    p = np.array([0.27]) if free else None
    dur = 0.27 if free else 0.31
    assert sys.T(p) == dur
    np.testing.assert_allclose(sys.fun(s, Z, p), dur * sys.physical_rhs(Z), rtol=1e-15)
    out = sys.fun_jac(s, Z, p)
    if free:
        J, dp = out
        np.testing.assert_allclose(dp, sys.physical_rhs(Z)[:, None, :], rtol=1e-15)
        assert dp.shape == (sys.n, 1, 3)
    else:
        J = out
    np.testing.assert_allclose(J, dur * sys.physical_jac(Z), rtol=1e-15)


def test_clock_is_checked_in_both_callbacks():
    sys = make_system(deadline=time.perf_counter() - 1.0)
    Z = random_Z(np.random.default_rng(1), 12, 2)
    for call in (sys.fun, sys.fun_jac):
        with pytest.raises(SolveTimeout, match="^stance solve exceeded its time limit$"):
            call(np.zeros(2), Z)
    make_system(deadline=time.perf_counter() + 60.0).fun(np.zeros(2), Z)


def test_clock_at_the_deadline_has_not_exceeded_it(monkeypatch):
    # "exceeded" is strict: a clock reading exactly the deadline still runs, one tick on stops.
    import trajlib.planning.hamiltonian as hamiltonian_module

    now = [40.0]
    monkeypatch.setattr(hamiltonian_module, "time", SimpleNamespace(perf_counter=lambda: now[0]))
    sys = make_system(deadline=40.0)
    Z = random_Z(np.random.default_rng(1), 12, 2)
    sys.fun(np.zeros(2), Z)
    sys.fun_jac(np.zeros(2), Z)
    now[0] = np.nextafter(40.0, 41.0)
    with pytest.raises(SolveTimeout, match="^stance solve exceeded its time limit$"):
        sys.fun(np.zeros(2), Z)


@pytest.mark.parametrize("case", list(CASES))
def test_boundary_conditions_and_their_jacobians(case):
    kw = CASES[case]
    sys = make_system(**kw)
    args = _args(sys, case)
    att, free = "attitude" in kw, kw.get("T_fixed", 0.31) is None
    rng = np.random.default_rng(4)
    Za, Zb = random_Z(rng, sys.n, 1)[:, 0], random_Z(rng, sys.n, 1)[:, 0]
    p = np.array([0.3]) if free else None
    ref = list(Za[:6] - BOUNDARY.start) + list(Zb[:6] - BOUNDARY.end)
    if att:
        a = kw["attitude"]
        ref += [Za[12], Za[13] - kw.get("dpsi0", 0.0), Zb[12] - a.psi_T, Zb[13] - a.dpsi_T]
    if free:
        ref.append(ref_hamiltonian(Zb, *args))
    np.testing.assert_allclose(sys.bc(Za, Zb, p), ref, rtol=1e-13, atol=1e-15)
    n, k = sys.n, int(free)
    Ja_ref, Jb_ref = np.zeros((n + k, n)), np.zeros((n + k, n))
    for i in range(6):
        Ja_ref[i, i] = Jb_ref[6 + i, i] = 1.0
    if att:
        Ja_ref[12, 12] = Ja_ref[13, 13] = Jb_ref[14, 12] = Jb_ref[15, 13] = 1.0
    if free:
        Jb_ref[n] = ref_grad(Zb, *args)
    out = sys.bc_jac(Za, Zb, p)
    assert len(out) == 2 + k
    np.testing.assert_array_equal(out[0], Ja_ref)
    np.testing.assert_allclose(out[1], Jb_ref, rtol=1e-12, atol=1e-12 * np.max(np.abs(Jb_ref)))
    if free:
        np.testing.assert_array_equal(out[2], np.zeros((n + 1, 1)))
