"""The closed-form quintic helpers against NumPy's polynomial class and scipy's quadrature.

The references share no code with trajlib.planning.quintic: the polynomial is
``numpy.polynomial.Polynomial`` built from the coefficients in s, differentiated by NumPy,
and the jerk cost is integrated by ``scipy.integrate.quad``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.polynomial import Polynomial
from scipy.integrate import quad

from trajlib.planning.quintic import (
    quintic_coefficients,
    quintic_costates,
    quintic_eval,
    quintic_jerk_cost,
)

T = 0.37  # s: no unit duration, so that every power of T matters
W = 2.5  # jerk weight


def _poly_in_t(c: np.ndarray, duration: float) -> Polynomial:
    """p(t) = Σ c_k (t/T)^k as a polynomial in t."""
    return Polynomial(c / duration ** np.arange(6))


@pytest.fixture(scope="module")
def coef():
    return np.random.default_rng(7).normal(size=(6, 3))


def test_eval_gives_every_derivative_in_s(coef):
    s = np.linspace(-0.2, 1.3, 11)
    for order in range(6):
        got = quintic_eval(coef, s[:, None], order=order)  # (order + 1, 11, 3)
        assert got.shape == (order + 1, 11, 3)
        for i in range(3):
            p = Polynomial(coef[:, i])
            for k in range(order + 1):
                np.testing.assert_allclose(got[k, :, i], p.deriv(k)(s), rtol=1e-13, atol=1e-12)
    assert quintic_eval(coef[:, 0], s).shape == (4, 11)  # the default order is 3 (jerk)


def test_coefficients_meet_both_ends_in_physical_units():
    rng = np.random.default_rng(3)
    start, end = rng.normal(size=(3, 4)), rng.normal(size=(3, 4))
    c = quintic_coefficients(start, end, T)
    for i in range(4):
        p = _poly_in_t(c[:, i], T)
        for k in range(3):
            assert p.deriv(k)(0.0) == pytest.approx(start[k, i], rel=1e-12, abs=1e-12)
            assert p.deriv(k)(T) == pytest.approx(end[k, i], rel=1e-11, abs=1e-11)
    # integer boundary values give the same coefficients as their floats
    ints = quintic_coefficients(np.array([[1], [2], [3]]), np.array([[4], [5], [6]]), 2)
    floats = quintic_coefficients(np.array([[1.0], [2], [3]]), np.array([[4.0], [5], [6]]), 2.0)
    np.testing.assert_array_equal(ints, floats)


def test_jerk_cost_is_the_integral_of_the_squared_jerk(coef):
    got = quintic_jerk_cost(coef, T)
    assert got.shape == (3,)
    for i in range(3):
        jerk = _poly_in_t(coef[:, i], T).deriv(3)
        ref, err = quad(lambda t, j=jerk: j(t) ** 2, 0.0, T, epsabs=0.0, epsrel=1e-13)
        assert got[i] == pytest.approx(ref, rel=1e-11)
    # the duration may be an array (one per set); an integer one too
    durations = np.array([0.37, 1.9, 0.8])
    np.testing.assert_allclose(
        quintic_jerk_cost(coef, durations),
        [quintic_jerk_cost(coef[:, i], d) for i, d in enumerate(durations)],
        rtol=1e-14,
    )
    assert quintic_jerk_cost(coef[:, 0], 2) == pytest.approx(quintic_jerk_cost(coef[:, 0], 2.0))


def test_costates_follow_from_the_jerk(coef):
    """P_acc = −2W p⃛, P_vel = 2W p⁽⁴⁾, P_pos = −2W p⁽⁵⁾: then Ṗ_acc = −P_vel, Ṗ_vel = −P_pos
    and Ṗ_pos = 0 (Ṗ = −AᵀP of the triple integrator), with w = −P_acc/(2W) the jerk."""
    s = np.linspace(0.0, 1.0, 9)
    for i in range(3):
        P = quintic_costates(coef[:, i], T, W)(s)
        assert P.shape == (3, 9)
        p = _poly_in_t(coef[:, i], T)
        t = s * T
        np.testing.assert_allclose(P[2], -2 * W * p.deriv(3)(t), rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(P[1], 2 * W * p.deriv(4)(t), rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(P[0], -2 * W * p.deriv(5)(t), rtol=1e-12, atol=1e-9)
    # a weight per output broadcasts
    P = quintic_costates(coef, T, np.array([1.0, 2.0, 3.0]))(s[:, None])
    assert P.shape == (3, 9, 3)
    np.testing.assert_allclose(P[..., 2], 3.0 * quintic_costates(coef[:, 2], T, 1.0)(s))
    assert math.isfinite(float(P.sum()))
