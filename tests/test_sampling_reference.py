"""The lookup's array kernels (trajlib.library.sampling) against closed forms.

The body-angle quadrature integrates a cubic ψ'' exactly and converges at fourth order;
Hermite sampling reproduces a quintic exactly, in every derivative; the boundary basis
meets its unit vectors. References: polynomials written in the test (numpy.polynomial).
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.polynomial import Polynomial

from trajlib import SampledBackend
from trajlib.library.sampling import correction_basis, hermite_sample, integrate_attitude_nodes


def _nodes(n: int, seed: int) -> np.ndarray:
    """Strictly increasing, uneven nodes from 0 to 1."""
    h = np.random.default_rng(seed).uniform(0.5, 1.5, n - 1)
    return np.concatenate([[0.0], np.cumsum(h) / h.sum()])


def test_the_quadrature_is_exact_for_a_cubic_second_derivative():
    s = _nodes(23, 1)
    rng = np.random.default_rng(2)
    coef = rng.normal(size=(2, 3, 4))  # a cubic ψ'' per leading index (2, 3)
    rate0 = rng.normal(size=(2, 3))
    f = np.empty((2, 3, s.size))
    df, pos_ref, rate_ref = np.empty_like(f), np.empty_like(f), np.empty_like(f)
    for idx in np.ndindex(2, 3):
        p = Polynomial(coef[idx])
        f[idx], df[idx] = p(s), p.deriv()(s)
        rate_ref[idx] = rate0[idx] + p.integ()(s)  # integ() is 0 at s = 0
        pos_ref[idx] = rate0[idx] * s + p.integ(2)(s)
    pos, rate = integrate_attitude_nodes(f, df, np.diff(s), rate0)
    assert pos.shape == rate.shape == (2, 3, s.size)
    np.testing.assert_allclose(rate, rate_ref, rtol=0, atol=1e-13)
    np.testing.assert_allclose(pos, pos_ref, rtol=0, atol=1e-13)
    assert np.all(pos[..., 0] == 0.0) and np.array_equal(rate[..., 0], rate0)


def test_the_quadrature_converges_at_fourth_order():
    def error(n: int) -> float:
        s = np.linspace(0.0, 1.0, n)
        f, df = np.cos(3 * s), -3 * np.sin(3 * s)
        pos, rate = integrate_attitude_nodes(f, df, np.diff(s), np.array(0.5))
        exact_rate = 0.5 + np.sin(3 * s) / 3
        exact_pos = 0.5 * s + (1 - np.cos(3 * s)) / 9
        return max(np.abs(rate - exact_rate).max(), np.abs(pos - exact_pos).max())

    coarse, fine = error(11), error(21)
    assert 1e-9 < fine < 1e-5
    assert 12 < coarse / fine < 20  # 2^4 = 16


def test_hermite_sampling_reproduces_a_quintic_in_every_derivative():
    nodes = _nodes(9, 3)
    rng = np.random.default_rng(4)
    coef = rng.normal(size=(2, 3, 6))  # m = 2 points × C = 3 channels
    values = np.empty((2, 3, 3, nodes.size))
    for m, c in np.ndindex(2, 3):
        p = Polynomial(coef[m, c])
        values[m, c] = [p(nodes), p.deriv()(nodes), p.deriv(2)(nodes)]
    s = np.concatenate([nodes, rng.uniform(0, 1, 13)])
    s = np.stack([s, s[::-1]])  # each point its own times
    for order in (1, 3, 5):
        got = hermite_sample(nodes, values, s, order)
        assert got.shape == (2, 3, order + 1, s.shape[1])
        for m, c in np.ndindex(2, 3):
            p = Polynomial(coef[m, c])
            for k in range(order + 1):
                ref = p.deriv(k)(s[m])
                np.testing.assert_allclose(got[m, c, k], ref, rtol=1e-9, atol=1e-8 * 10**k)


def test_a_time_on_a_node_takes_the_interval_to_its_right():
    # Data of no single polynomial: the jerk jumps at every node, so the interval matters.
    nodes = _nodes(7, 5)
    flat = np.random.default_rng(6).normal(size=(2, 3, nodes.size))
    backend = SampledBackend(nodes, flat, np.zeros((3, nodes.size)))
    s = nodes[1:-1]
    got = hermite_sample(nodes, flat[None], s[None], 3)[0]  # (C=2, 4, n)
    np.testing.assert_allclose(got, backend.flat(s), rtol=1e-12, atol=1e-9)
    left = hermite_sample(nodes, flat[None], np.nextafter(s, 0)[None], 3)[0]
    assert np.all(np.abs(left[:, 3] - got[:, 3]) > 1e-6)  # the jerk does jump there


@pytest.mark.parametrize("order", [0, 2, 3])
def test_the_boundary_basis_meets_its_unit_vectors(order):
    s = np.array([0.0, 0.3, 1.0])
    B = correction_basis(s, order)
    assert B.shape == (6, order + 1, 3)
    for j in range(6):
        ends = np.zeros(6)
        ends[j] = 1.0
        for k in range(min(order, 2) + 1):
            assert B[j, k, 0] == pytest.approx(ends[k], abs=1e-12)
            assert B[j, k, 2] == pytest.approx(ends[3 + k], abs=1e-12)
