"""Chebyshev collocation and the library's online solve against independent references.

Modules: ``trajlib.planning.collocation`` and ``trajlib.library.online``. References, all
written out here and sharing no code with those modules:

- the Chebyshev–Gauss–Lobatto nodes from their formula, the differentiation matrix from
  Trefethen's ``cheb`` (Spectral Methods in MATLAB) mapped to [0, 1], both checked on
  polynomials of degree ≤ N from ``numpy.polynomial.chebyshev`` (exact derivatives and
  values, to round-off); the Clenshaw–Curtis weights from the moment equations solved by
  ``numpy.linalg.solve`` and checked on monomials;
- the collocation solve of the ρ_u = 0 stance (twelve states and costates written out
  here) at a fixed T against the minimum-jerk quintic (``numpy.linalg.solve`` on its six
  boundary conditions) and its cost by ``scipy.integrate.quad``; at a free T against the
  optimum of 144/T⁴ + 576/T⁶ = ρ_t (``brentq``);
- a nonlinear Bratu problem with mixed boundary rows against its closed form, and its
  reported residual against a recomputation on the θ-midpoints with ``chebfit``/``chebder``;
- Newton's control flow with right-hand sides whose every call is recorded: a moving
  target whose iterates, step sizes and iteration counts are known in closed form, a NaN
  in the trial points (the halvings 1, 1/2, …, 1/512), a NaN at the start, a singular
  factorisation, a deadline in the past, malformed boundary conditions;
- the online solve at a node of tests/data/stance-library-1.1.0.h5 (built from
  tests/data/tiny.toml) against the stored entry, its fields, its time limit and its
  refusals (field, value and reason).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from numpy.polynomial import chebyshev as C
from references import quintic
from scipy.integrate import quad
from scipy.optimize import brentq

import trajlib as tl
import trajlib.library.online as online
from trajlib.library import ERROR_CHANNELS, MARGIN_NAMES, read_library
from trajlib.library.lookup import StanceLookup
from trajlib.model.errors import ParameterError, SolveTimeout
from trajlib.planning import collocation as col
from trajlib.planning.feasibility import extremes, margins_from_extremes

LIBRARY = Path(__file__).parent / "data" / "stance-library-1.1.0.h5"
DEGREES = (16, 28, 40, 56, 64)  # docs/solver.md


# --- independent references -------------------------------------------------------------


def _cgl(N):
    return np.array([(1 - math.cos(math.pi * k / N)) / 2 for k in range(N + 1)])


def _cheb_trefethen(N):
    """Trefethen's cheb(N) on x_k = cos(πk/N), mapped to s = (1 − x)/2: d/ds = −2 d/dx."""
    x = np.cos(np.pi * np.arange(N + 1) / N)
    c = np.ones(N + 1)
    c[0] = c[-1] = 2.0
    c *= (-1.0) ** np.arange(N + 1)
    X = np.tile(x, (N + 1, 1)).T
    D = np.outer(c, 1 / c) / (X - X.T + np.eye(N + 1))
    D -= np.diag(D.sum(axis=1))
    return -2 * D


def _poly(N, seed):
    """A polynomial of degree N on [0, 1] with O(1) Chebyshev coefficients."""
    coef = np.random.default_rng(seed).uniform(-1, 1, N + 1)
    return C.Chebyshev(coef, domain=[0, 1])


class Stance:
    """The ρ_u = 0 stance: Y = [l, γ, l̇, γ̇, l̈, γ̈], costates P, w = −P_acc/(2W)."""

    def __init__(self, start, end, W, rho_t=0.0):
        self.start, self.end = np.asarray(start, float), np.asarray(end, float)
        self.W, self.rho_t = np.asarray(W, float), rho_t

    def rhs(self, Z):
        w = -Z[10:12] / (2 * self.W[:, None])
        return np.concatenate([Z[2:6], w, np.zeros_like(Z[0:2]), -Z[6:8], -Z[8:10]])

    def jac(self, Z):
        J = np.zeros((12, 12, Z.shape[1]))
        for i in range(2):
            J[i, 2 + i] = J[2 + i, 4 + i] = 1.0
            J[4 + i, 10 + i] = -1 / (2 * self.W[i])
            J[8 + i, 6 + i] = J[10 + i, 8 + i] = -1.0
        return J

    def H(self, z):
        return float(
            -0.25 * np.sum(z[10:12] ** 2 / self.W) + self.rho_t + z[6:8] @ z[2:4] + z[8:10] @ z[4:6]
        )

    def H_grad(self, z):
        g = np.zeros(12)
        g[2:4], g[4:6], g[6:8], g[8:10] = z[6:8], z[8:10], z[2:4], z[4:6]
        g[10:12] = -z[10:12] / (2 * self.W)
        return g

    def quintics(self, T):
        return [quintic(self.start[i::2], self.end[i::2], T) for i in range(2)]

    def Z(self, T, s):
        """States and consistent costates (P_pos = −2Wj″, P_vel = 2Wj′, P_acc = −2Wj)."""
        t = np.asarray(s) * T
        q = self.quintics(T)
        y = [q[i].deriv(k)(t) for k in range(3) for i in range(2)]
        P = [
            sg * self.W[i] * q[i].deriv(k)(t)
            for k, sg in ((5, -2), (4, 2), (3, -2))
            for i in (0, 1)
        ]
        return np.array(y + P)

    def cost(self, T):
        total = 0.0
        for w, q in zip(self.W, self.quintics(T), strict=True):
            j = q.deriv(3)
            total += w * quad(lambda t, j=j: j(t) ** 2, 0, T, epsabs=0, epsrel=1e-13)[0]
        return total


def _generic_stance():
    return Stance(
        [0.48, 0.21, -1.3, 0.7, 2.1, -3.4], [0.5, -0.17, 0.9, -0.4, -1.6, 2.7], [1.0, 0.3]
    )


def _rel(got, ref):
    """Largest error per row relative to the row's size (a row that is ~0 takes a floor)."""
    scale = np.max(np.abs(ref), axis=-1, keepdims=True)
    scale = np.maximum(scale, 1e-4 * np.max(scale))
    return float(np.max(np.abs(np.asarray(got) - ref) / scale))


def _close(got, ref):
    """To 1e-12 relative, with round-off of 1e-14 of the largest value allowed near 0."""
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-14 * np.max(np.abs(ref)))


# Bratu: y_tt + μ e^y = 0 on [0, T], y(0) = y(T) = c; the second state is K·ẏ.
TB, CB, KB = 2.0, 0.3, 100.0
MU = 1.0 / (TB**2 * math.exp(CB))  # the Bratu parameter in x = t/T is T²μe^c = 1


def bratu_rhs(Z):
    return np.stack([Z[1] / KB, -KB * MU * np.exp(Z[0])])


def bratu_jac(Z):
    J = np.zeros((2, 2, Z.shape[1]))
    J[0, 1] = 1 / KB
    J[1, 0] = -KB * MU * np.exp(Z[0])
    return J


def bratu_guess(s):
    return np.stack([CB + 0.0 * s, 0.0 * s])


def bratu_exact(s):
    th = brentq(lambda t: t - math.sqrt(2) * math.cosh(t / 4), 0.1, 3.0, xtol=1e-15)
    a = (np.asarray(s) - 0.5) * th / 2
    y = CB - 2 * np.log(np.cosh(a) / math.cosh(th / 4))
    return np.stack([y, KB * (-th / TB) * np.tanh(a)])


def _bratu(**kw):
    kw.setdefault("degrees", (16,))
    return col.solve_collocation(
        bratu_rhs, bratu_jac, ([0], [CB]), ([0], [CB]), bratu_guess, TB, False, **kw
    )


def _residual_ref(Z, T, rhs):
    """max |Z′ − T f| / (1 + max|T f| + max|Z|) per component on the θ-midpoints."""
    N = Z.shape[1] - 1
    x = np.cos(np.pi * np.arange(N + 1) / N)[::-1]  # 2s − 1 at the nodes, increasing
    coef = C.chebfit(x, Z.T, N)
    theta = np.pi * (np.arange(N) + 0.5) / N
    xm = 2 * (1 - np.cos(theta)) / 2 - 1
    Zm = C.chebval(xm, coef)
    dZ = 2 * C.chebval(xm, C.chebder(coef))
    f = T * rhs(Zm)
    scale = 1 + np.abs(f).max(axis=1) + np.abs(Z).max(axis=1)
    return float(np.max(np.abs(dZ - f) / scale[:, None]))


class Recorder:
    """z′ = T·b_k with z(0) = 0 (and a still y′ = 0, y(1) = 0), jac 0, b_k = q^k per call."""

    def __init__(self, q, nan_after=None, nan_from_start=False, trial_excess=None):
        self.q, self.nan_after, self.nan_from_start = q, nan_after, nan_from_start
        self.trial_excess = trial_excess  # trials: f = z(1)/T + c, residual rows −c·T
        self.calls = []

    def rhs(self, Z):
        k = len(self.calls)
        self.calls.append(np.array(Z, copy=True))
        bad = self.nan_from_start or (self.nan_after is not None and k >= self.nan_after)
        f = np.zeros_like(Z)
        f[0] = np.nan if bad else self.q**k
        if self.trial_excess is not None and k >= 1:
            f[0] = Z[0, -1] / self.T + self.trial_excess
        return f

    def jac(self, Z):
        return np.zeros((2, 2, Z.shape[1]))

    def solve(self, T, **kw):
        self.T = T
        kw.setdefault("degrees", (8,))
        return col.solve_collocation(
            self.rhs,
            self.jac,
            ([0], [0.0]),
            ([1], [0.0]),
            lambda s: np.zeros((2, np.size(s))),
            T,
            False,
            **kw,
        )


# --- nodes, differentiation matrix, interpolant, quadrature -----------------------------


@pytest.mark.parametrize("N", [1, 2, 5, 16, 28])
def test_nodes_and_differentiation_matrix_match_trefethen(N):
    x = col.cgl_nodes(N)
    np.testing.assert_allclose(x, _cgl(N), rtol=0, atol=1e-15)
    np.testing.assert_allclose(x, (C.chebpts2(N + 1) + 1) / 2, rtol=0, atol=1e-15)
    assert x[0] == 0.0 and x[-1] == 1.0 and np.all(np.diff(x) > 0)
    D = col.cheb_diff_matrix(N)
    ref = _cheb_trefethen(N)
    assert D.shape == (N + 1, N + 1)
    np.testing.assert_allclose(D, ref, rtol=0, atol=1e-12 * N**2)
    # the corners of Trefethen's matrix, ±(2N² + 1)/6, times −2
    assert D[0, 0] == pytest.approx(-(2 * N**2 + 1) / 3, rel=1e-13)
    assert D[-1, -1] == pytest.approx((2 * N**2 + 1) / 3, rel=1e-13)


def test_differentiation_matrix_of_degree_one_is_the_secant():
    np.testing.assert_allclose(col.cheb_diff_matrix(1), [[-1, 1], [-1, 1]], rtol=0, atol=1e-15)


@pytest.mark.parametrize("N", [3, 8, 16, 33])
def test_differentiation_is_exact_for_polynomials_of_degree_N(N):
    x = _cgl(N)
    for seed, deg in ((1, N), (2, N - 1)):
        p = _poly(deg, seed)
        got = col.cheb_diff_matrix(N) @ p(x)
        ref = p.deriv()(x)
        assert np.max(np.abs(got - ref)) < 1e-13 * N**2 * np.max(np.abs(ref))
    # constants have zero derivative
    assert np.max(np.abs(col.cheb_diff_matrix(N) @ np.full(N + 1, 3.0))) < 1e-12 * N**2


# At N = 1 the barycentric sum of a node's row is 0 (harmless: the row is replaced by the
# unit vector), which NumPy reports as a division by zero.
@pytest.mark.filterwarnings("ignore:divide by zero:RuntimeWarning")
@pytest.mark.parametrize("N", [1, 4, 16, 29])
def test_interpolant_reproduces_polynomials(N):
    p, q = _poly(N, 3), _poly(N, 4)
    x = _cgl(N)
    values = np.stack([p(x), 10 * q(x)])
    f = col.ChebyshevInterpolant(values)
    assert f.N == N
    np.testing.assert_array_equal(f.nodes, col.cgl_nodes(N))
    s = np.concatenate([np.random.default_rng(5).uniform(0, 1, 17), [0.0, 1.0], x[1:2]])
    got = f(s)
    assert got.shape == (2, s.size)
    np.testing.assert_allclose(got[0], p(s), rtol=0, atol=1e-13)
    np.testing.assert_allclose(got[1], 10 * q(s), rtol=0, atol=1e-12)
    M = f.matrix(s)
    assert M.shape == (s.size, N + 1)
    np.testing.assert_allclose(M.sum(axis=1), 1.0, rtol=0, atol=1e-13)
    # at a node the row is the unit vector itself, exactly
    np.testing.assert_array_equal(f.matrix(x), np.eye(N + 1))
    np.testing.assert_array_equal(f(x), values)
    # a scalar point is one row
    one = f.matrix(0.3)
    assert one.shape == (1, N + 1)
    np.testing.assert_allclose(f(0.3)[:, 0], [p(0.3), 10 * q(0.3)], rtol=0, atol=1e-12)


def test_interpolant_takes_integer_values_and_extrapolates_the_polynomial():
    x = _cgl(2)
    ints = np.array([[1, 4, 9]])  # not a quadratic in s, just values
    f = col.ChebyshevInterpolant(ints)
    assert f.values.dtype == float
    coef = np.polyfit(x, [1.0, 4.0, 9.0], 2)
    got = f([-0.5, 0.25, 1.5])[0]
    np.testing.assert_allclose(got, np.polyval(coef, [-0.5, 0.25, 1.5]), rtol=0, atol=1e-13)


def _cc_reference(N):
    """Weights from the moments ∫₀¹ T_k(2s − 1) ds = 1/(1 − k²) (k even), 0 (k odd)."""
    x = 2 * _cgl(N) - 1
    A = np.array([C.chebval(x, np.eye(N + 1)[k]) for k in range(N + 1)])
    m = np.array([1 / (1 - k**2) if k % 2 == 0 else 0.0 for k in range(N + 1)])
    return np.linalg.solve(A, m)


@pytest.mark.parametrize("N", [1, 2, 3, 4, 7, 10, 16])
def test_clenshaw_curtis_weights_are_exact_to_degree_N(N):
    w = col.clenshaw_curtis_weights(N)
    np.testing.assert_allclose(w, _cc_reference(N), rtol=0, atol=1e-14)
    x = _cgl(N)
    for k in range(N + 1):
        assert w @ x**k == pytest.approx(1 / (k + 1), rel=1e-13)
    np.testing.assert_allclose(col.clenshaw_curtis_weights(float(N)), w, rtol=0, atol=0)


def test_clenshaw_curtis_small_cases_written_out():
    np.testing.assert_allclose(col.clenshaw_curtis_weights(1), [0.5, 0.5], rtol=0, atol=1e-16)
    # Simpson's rule
    np.testing.assert_allclose(
        col.clenshaw_curtis_weights(2), [1 / 6, 2 / 3, 1 / 6], rtol=0, atol=1e-16
    )


@pytest.mark.parametrize(("N", "shown"), [(0, "0"), (-3, "-3"), (0.5, "0.5")])
def test_clenshaw_curtis_refuses_fewer_than_one_interval(N, shown):
    with pytest.raises(ValueError) as info:
        col.clenshaw_curtis_weights(N)
    assert str(info.value) == f"`N` is expected to be >= 1, but got {shown}."


# --- the stance at ρ_u = 0 ------------------------------------------------------------


def test_fixed_time_stance_is_the_minimum_jerk_quintic():
    st, T = _generic_stance(), 0.23
    jac_calls = []

    def jac(Z):
        jac_calls.append(Z.shape)
        return st.jac(Z)

    left, right = (np.arange(6), st.start), (np.arange(6), st.end)
    r = col.solve_collocation(st.rhs, jac, left, right, lambda s: np.zeros((12, s.size)), T, False)
    assert isinstance(r, col.CollocationResult)
    assert (r.status, r.message) == (0, "converged at degree 16")
    assert r.T == T and type(r.T) is float
    # linear: one exact step from zero, a second that is round-off
    assert r.niter == 2 == len(jac_calls) and jac_calls == [(12, 17)] * 2
    assert r.Z.shape == (12, 17)
    np.testing.assert_array_equal(r.nodes, col.cgl_nodes(16))
    assert _rel(r.Z[:6], st.Z(T, r.nodes)[:6]) < 1e-11
    assert _rel(r.Z[6:], st.Z(T, r.nodes)[6:]) < 1e-11
    s = np.linspace(0, 1, 23)
    assert _rel(r.interpolant(s), st.Z(T, s)) < 1e-10
    # J = Σ W ∫ w² dt on the nodes (w² is a quartic in s: Clenshaw–Curtis is exact)
    w = -r.Z[10:12] / (2 * st.W[:, None])
    J = T * float(np.sum(st.W[:, None] * w**2 @ col.clenshaw_curtis_weights(16)))
    assert J == pytest.approx(st.cost(T), rel=1e-11)
    assert 0 <= r.residual < 1e-12 and _residual_ref(r.Z, T, st.rhs) < 1e-12
    assert 0 <= r.bc_residual < 1e-11


def _free_stance():
    """NOTES' boundary with W = 1: J*(T) = 48/T³ + 144/T⁵ (test_core_bvp.py)."""
    return Stance([1, 0.2, -1, 0, 0, 0.0], [1, -0.2, 1, 0, 0, 0.0], [1.0, 1.0], rho_t=1e4)


def test_free_time_stance_finds_the_analytic_duration():
    st = _free_stance()
    T_ref = brentq(lambda T: 144 / T**4 + 576 / T**6 - st.rho_t, 0.01, 100, xtol=1e-15)
    T0 = 0.5
    r = col.solve_collocation(
        st.rhs,
        st.jac,
        (np.arange(6), st.start),
        (np.arange(6), st.end),
        lambda s: st.Z(T0, s),
        T0,
        True,
        (st.H, st.H_grad),
        tol=1e-9,
    )
    assert (r.status, r.message) == (0, "converged at degree 16")
    assert r.T == pytest.approx(T_ref, rel=1e-11)
    assert 2 <= r.niter <= 8
    ref = st.Z(T_ref, r.nodes)
    assert _rel(r.Z[:6], ref[:6]) < 1e-9 and _rel(r.Z[6:], ref[6:]) < 1e-9
    assert abs(st.H(r.Z[:, -1])) <= r.bc_residual < 1e-8


def test_a_nan_from_the_start_is_a_non_finite_step_on_the_guess():
    st, T0 = _free_stance(), 0.5

    def rhs(Z):
        return np.full(Z.shape, np.nan)

    r = col.solve_collocation(
        rhs,
        st.jac,
        (np.arange(6), st.start + 0.01),
        (np.arange(6), st.end),
        lambda s: st.Z(T0, s),
        T0,
        True,
        (st.H, st.H_grad),
    )
    assert (r.status, r.message) == (2, "singular Jacobian (non-finite step)")
    assert r.niter == 1 and r.T == T0 and r.residual == math.inf
    np.testing.assert_array_equal(r.Z, st.Z(T0, col.cgl_nodes(16)))
    # the boundary residual of the guess: |H(1)| dominates the 0.01 offset
    H1 = abs(st.H(st.Z(T0, [1.0])[:, 0]))
    assert H1 > 1 and r.bc_residual == pytest.approx(H1, rel=1e-12)


# --- Bratu: nonlinear, mixed boundary rows, residuals, degrees ----------------------------


def test_bratu_is_solved_to_its_closed_form():
    r = _bratu()
    assert (r.status, r.message) == (0, "converged at degree 16")
    assert r.T == TB and 3 <= r.niter <= 6
    ref = bratu_exact(r.nodes)
    np.testing.assert_allclose(r.Z[0], ref[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(r.Z[1], ref[1], rtol=0, atol=1e-10)
    assert r.Z[0, 0] == r.Z[0, -1] == pytest.approx(CB, abs=1e-15)
    assert r.bc_residual < 1e-14
    assert 0 < r.residual < 1e-11 and _residual_ref(r.Z, TB, bratu_rhs) < 1e-11


def test_low_degree_residual_is_reported_not_accepted():
    r = _bratu(degrees=(6,))  # the default tol 1e-6
    assert (r.status, r.message) == (1, "residual above tol at the largest degree")
    ref = _residual_ref(r.Z, TB, bratu_rhs)
    assert 1e-6 < ref < 1e-2
    assert r.residual == pytest.approx(ref, rel=1e-9)
    assert r.Z.shape == (2, 7) and r.bc_residual < 1e-14
    # the same solve with a tolerance above that residual is accepted
    ok = _bratu(degrees=(6,), tol=2 * ref)
    assert (ok.status, ok.message) == (0, "converged at degree 6")
    assert ok.residual == r.residual
    # and one exactly at it too (≤ tol)
    assert _bratu(degrees=(6,), tol=r.residual).status == 0


def test_degrees_escalate_warm_started_and_count_every_iteration():
    shapes, guesses, jacs = [], [], []

    def rhs(Z):
        shapes.append(Z.shape[1])
        return bratu_rhs(Z)

    def jac(Z):
        jacs.append(Z.shape[1])
        return bratu_jac(Z)

    def guess(s):
        guesses.append(np.array(s))
        return bratu_guess(s)

    r = col.solve_collocation(rhs, jac, ([0], [CB]), ([0], [CB]), guess, TB, False, tol=0.0)
    assert (r.status, r.message) == (1, "residual above tol at the largest degree")
    assert r.Z.shape == (2, 65)
    # every default degree in turn: N + 1 nodes in Newton, N midpoints in the residual
    assert sorted(set(shapes)) == sorted([d + 1 for d in DEGREES] + list(DEGREES))
    assert [m for m in dict.fromkeys(jacs)] == [d + 1 for d in DEGREES]
    # only the first degree asks for the guess; the others start from the previous one
    assert len(guesses) == 1
    np.testing.assert_array_equal(guesses[0], col.cgl_nodes(16))
    assert jacs.count(17) >= 3 and all(jacs.count(d + 1) == 1 for d in DEGREES[1:])
    assert r.niter == len(jacs)
    assert 0 < r.residual < 1e-12 and _residual_ref(r.Z, TB, bratu_rhs) < 1e-10
    np.testing.assert_allclose(r.Z[0], bratu_exact(r.nodes)[0], rtol=0, atol=1e-13)


def test_a_tight_tolerance_moves_on_to_the_next_degree():
    r = _bratu(degrees=(6, 12), tol=1e-8)  # residuals about 1.6e-4 and 1.6e-9
    assert (r.status, r.message) == (0, "converged at degree 12")
    assert r.Z.shape == (2, 13)
    assert r.residual <= 1e-8
    assert r.residual == pytest.approx(_residual_ref(r.Z, TB, bratu_rhs), rel=1e-6)


def test_the_solve_runs_on_one_blas_thread():
    from threadpoolctl import threadpool_info

    seen = []

    def rhs(Z):
        if not seen:
            seen.extend(p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas")
        return bratu_rhs(Z)

    col.solve_collocation(rhs, bratu_jac, ([0], [CB]), ([0], [CB]), bratu_guess, TB, False)
    assert seen and set(seen) == {1}


# --- Newton's control flow ------------------------------------------------------------------


def test_newton_gives_up_after_25_iterations():
    """q = 0.97: each step lands on the last forcing, the next moves it: never converged."""
    rec, T = Recorder(0.97), 2.0
    r = rec.solve(T)
    assert (r.status, r.message) == (3, "Newton iteration did not converge")
    assert r.niter == 25 and r.residual == math.inf
    # an assembly, then per iteration one trial and one assembly
    assert len(rec.calls) == 1 + 2 * 25
    # after iteration i the iterate solves z′ = T·b_{2(i−1)}: z = T q^48 s after the 25th
    _close(r.Z[0], T * 0.97**48 * _cgl(8))
    for i in range(1, 26):  # the trial of iteration i is the full step
        _close(rec.calls[2 * i - 1][0], T * 0.97 ** (2 * i - 2) * _cgl(8))


def _quadratic_stop_iteration(q, T):
    """First i ≥ 1 whose relative step max|Δz|/(1 + |z|) (at s = 1) is below 1e-6."""
    step, i = T, 1  # from z = 0 to T·b_0
    while step >= 1e-6:
        i += 1
        old, new = T * q ** (2 * i - 4), T * q ** (2 * i - 2)
        step = abs(new - old) / (1 + old)
    assert step > 1e-10  # the step-size tolerance does not fire first
    return i


@pytest.mark.parametrize("q", [0.5, 0.3])
def test_newton_stops_on_a_small_full_step(q):
    rec, T = Recorder(q), 2.0
    n = _quadratic_stop_iteration(q, T)
    r = rec.solve(T, tol=1.0)
    assert (r.status, r.message) == (0, "converged at degree 8")
    assert r.niter == n
    _close(r.Z[0], T * q ** (2 * n - 2) * _cgl(8))
    # n iterations (2n − 1 calls: no assembly after the last) and one residual evaluation
    assert len(rec.calls) == 2 * n + 1 and rec.calls[-1].shape == (2, 8)


def test_a_converged_start_stops_on_the_step_tolerance():
    st, T = _generic_stance(), 0.23
    calls = []

    def rhs(Z):
        calls.append(Z.shape[1])
        return st.rhs(Z)

    exact = st.Z(T, col.cgl_nodes(16))
    r = col.solve_collocation(
        rhs, st.jac, (np.arange(6), st.start), (np.arange(6), st.end), lambda s: exact, T, False
    )
    assert (r.status, r.niter) == (0, 1)
    assert calls == [17, 16]  # one assembly, no trial, the residual
    np.testing.assert_allclose(r.Z, exact, rtol=1e-12, atol=0)


def test_nan_trials_halve_the_step_ten_times_then_fail():
    rec, T = Recorder(1.0, nan_after=1), 2.0
    r = rec.solve(T)
    assert (r.status, r.message) == (3, "line search failed")
    assert r.niter == 1 and r.residual == math.inf and r.T == T
    np.testing.assert_array_equal(r.Z, np.zeros((2, 9)))
    assert len(rec.calls) == 11
    for k, trial in enumerate(rec.calls[1:]):
        _close(trial[0], 0.5**k * T * _cgl(8))


def test_a_trial_with_a_larger_finite_residual_is_rejected():
    """Every trial's residual is 1.5 times the first one's: ten halvings, then failure."""
    rec, T = Recorder(1.0, trial_excess=1.5), 2.0
    r = rec.solve(T)
    assert (r.status, r.message, r.niter) == (3, "line search failed", 1)
    assert len(rec.calls) == 11
    np.testing.assert_array_equal(r.Z, np.zeros((2, 9)))
    # 0.9 times: the full step is taken at once
    rec = Recorder(1.0, trial_excess=0.9)
    rec.solve(T, tol=1.0)
    _close(rec.calls[2][0], T * _cgl(8))


def test_a_nan_in_one_component_is_a_non_finite_step():
    """A NaN in one component's forcing only: the step is not finite (status 2)."""
    rec = Recorder(1.0, nan_from_start=True)
    r = rec.solve(2.0)
    assert (r.status, r.message, r.niter) == (2, "singular Jacobian (non-finite step)", 1)
    assert len(rec.calls) == 1


def test_a_step_below_1e6_is_taken_before_stopping():
    """From the exact quintic off by 5e-10: the relative step is ~5e-10, above the 1e-10
    step tolerance, so the step is taken (and the quadratic stop ends the iteration)."""
    st, T = _generic_stance(), 0.23
    exact = st.Z(T, col.cgl_nodes(16))
    r = col.solve_collocation(
        st.rhs,
        st.jac,
        (np.arange(6), st.start),
        (np.arange(6), st.end),
        lambda s: exact * (1 + 5e-10),
        T,
        False,
    )
    assert (r.status, r.niter) == (0, 1)
    assert _rel(r.Z, exact) < 1e-12


def test_a_terminal_condition_is_ignored_at_a_fixed_time():
    r = _bratu(terminal=(lambda z: 5.0, lambda z: np.zeros(2)))
    assert r.status == 0 and r.bc_residual < 1e-14


@pytest.mark.parametrize(("N", "status"), [(8, 1), (10, 0)])
def test_the_default_tolerance_is_1e6(N, status):
    """Bratu's residual is about 3.8e-6 at degree 8 and 8.2e-8 at degree 10."""
    r = _bratu(degrees=(N,))
    assert r.status == status
    assert (r.residual > 1e-6) == (status == 1)


def test_a_singular_factorisation_is_status_2(monkeypatch):
    import scipy.linalg

    def singular(*a, **kw):
        raise np.linalg.LinAlgError("singular")

    monkeypatch.setattr(scipy.linalg, "lu_factor", singular)
    r = col.solve_collocation(
        bratu_rhs,
        bratu_jac,
        ([0], [0.0]),
        ([0], [0.0]),
        lambda s: np.stack([0.3 + 0.1 * s, 0 * s]),
        TB,
        False,
    )
    assert (r.status, r.message) == (2, "singular Jacobian")
    assert r.niter == 1 and r.residual == math.inf
    # the guess's boundary residual: 0.3 at s = 0, 0.4 at s = 1
    assert r.bc_residual == pytest.approx(0.4, rel=1e-14)


def test_a_nan_guess_boundary_residual_counts_the_left_end():
    r = col.solve_collocation(
        lambda Z: np.full(Z.shape, np.nan),
        bratu_jac,
        ([0], [0.0]),
        ([0], [0.0]),
        lambda s: np.stack([0.7 - 0.5 * s, 0 * s]),
        TB,
        False,
    )
    assert r.status == 2 and r.bc_residual == pytest.approx(0.7, rel=1e-14)


def test_a_deadline_in_the_past_raises_solve_timeout():
    with pytest.raises(SolveTimeout, match="^collocation solve exceeded its time limit$"):
        _bratu(deadline=time.perf_counter() - 1.0)
    assert _bratu(deadline=time.perf_counter() + 60.0).status == 0


def test_boundary_conditions_must_cover_each_component_once():
    with pytest.raises(ValueError) as info:
        col.solve_collocation(
            bratu_rhs, bratu_jac, ([0, 0], [0.0, 0.0]), ([1], [0.0]), bratu_guess, TB, False
        )
    assert str(info.value) == (
        "need one boundary condition per component: 3 components, 2 left and 1 right conditions"
    )


def test_free_time_trials_with_a_non_positive_duration_are_skipped():
    """z′ = T·1, z(0) = 0, h = z(1) + 1 = 0 wants T = −1: only trials with T > 0 count.

    The system is linear, so every Newton step points at (z, T) = (−s, −1) and a damped
    step by α scales the residual by 1 − α: the first halving with T > 0 is accepted, until
    ten halvings cannot keep T positive.
    """
    calls = []

    def rhs(Z):
        calls.append(Z.shape[1])
        return np.stack([np.ones(Z.shape[1]), np.zeros(Z.shape[1])])

    r = col.solve_collocation(
        rhs,
        lambda Z: np.zeros((2, 2, Z.shape[1])),
        ([0], [0.0]),
        ([1], [0.0]),
        lambda s: np.zeros((2, np.size(s))),
        0.5,
        True,
        (lambda z: z[0] + 1.0, lambda z: np.array([1.0, 0.0])),
        degrees=(4,),
    )
    T, left, it, n_calls = 0.5, 1.0, 0, 1
    while True:
        it += 1
        alpha = next((2.0**-j for j in range(10) if T + 2.0**-j * (-1 - T) > 0), None)
        if alpha is None:
            break
        T, left, n_calls = T + alpha * (-1 - T), left * (1 - alpha), n_calls + 2
    assert 3 <= it <= 10
    assert (r.status, r.message) == (3, "line search failed")
    assert r.niter == it and len(calls) == n_calls
    assert r.T == pytest.approx(T, rel=1e-12)
    _close(r.Z[0], (1 - left) * -_cgl(4))
    assert r.bc_residual == pytest.approx(left, rel=1e-10)  # |h| = |z(1) + 1|


# --- the online solve -------------------------------------------------------------------------

NODE = (1, 0, 0)


@pytest.fixture(scope="module")
def lib():
    return read_library(LIBRARY)


@pytest.fixture(scope="module")
def look(lib):
    return StanceLookup(lib)


@pytest.fixture(scope="module")
def point(lib):
    return [float(a.values[i]) for a, i in zip(lib.axes, NODE, strict=True)]


@pytest.fixture(scope="module")
def at_node(look, point):
    return look.solve(point)


def test_online_solve_at_a_node_is_the_stored_entry(lib, at_node):
    a = at_node
    assert point_answer_fields(a, lib)
    T = float(lib.duration[NODE])
    assert a.duration.shape == (1,) and a.duration[0] == pytest.approx(T, rel=1e-9)
    assert a.flat_nodes.shape == (1, 2, 4, 33)
    assert _rel(a.flat_nodes[0], lib.flat[NODE]) < 1e-8
    assert _rel(a.psi_nodes[0], lib.psi[NODE]) < 1e-8
    np.testing.assert_array_equal(a.s_nodes, lib.s)
    np.testing.assert_allclose(a.t[0], lib.s * a.duration[0], rtol=1e-15, atol=0)
    assert tuple(a.channels) == tl.CHANNELS
    ref = lib.flat[NODE]
    for k, name in enumerate(("l", "dl", "ddl", "dddl")):
        np.testing.assert_allclose(a.channels[name][0], ref[0, k] / T**k, rtol=1e-7, atol=1e-9)
    for k, name in enumerate(("gamma", "dgamma", "ddgamma")):
        np.testing.assert_allclose(a.channels[name][0], ref[1, k] / T**k, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(a.channels["psi"][0], lib.psi[NODE][0], rtol=0, atol=1e-10)
    np.testing.assert_allclose(a.channels["dpsi"][0], lib.psi[NODE][1] / T, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.channels["ddpsi"][0], lib.psi[NODE][2] / T**2, rtol=0, atol=1e-7)
    assert a.psi0.tolist() == [0.0]
    assert a.feasible.tolist() == [True] and a.passed.tolist() == [True]
    assert bool(lib.records["feasible"][NODE])


def point_answer_fields(a, lib):
    """What every online answer carries: source, no cell, no estimate, NaN cell margins."""
    assert a.source == "solver"
    assert a.cell is None
    assert a.feasible.dtype == bool and a.feasible.shape == (1,)
    assert tuple(a.cell_margins) == MARGIN_NAMES
    for k in MARGIN_NAMES:
        assert a.cell_margins[k].shape == (1,) and np.isnan(a.cell_margins[k][0])
    assert a.error.shape == (1, len(ERROR_CHANNELS)) and np.all(np.isnan(a.error))
    assert a.error_estimate(0) == dict.fromkeys(ERROR_CHANNELS)
    assert set(a.margins) == set(MARGIN_NAMES)
    return True


def test_online_body_angle_carries_psi0_and_its_drift(lib, look, point):
    T = float(lib.duration[NODE])
    a = look.solve(
        dict(zip(look.names, point, strict=True)),
        psi0=0.2,
        dpsi0=0.3,
        samples=5,
        channels=["psi", "dpsi", "ddpsi", "l"],
    )
    assert point_answer_fields(a, lib)
    assert tuple(a.channels) == ("psi", "dpsi", "ddpsi", "l")
    assert a.t.shape == (1, 5)
    np.testing.assert_allclose(a.t[0], np.linspace(0, T, 5), rtol=1e-9, atol=0)
    nodes = [0, 8, 16, 24, 32]  # the library's 33 uniform nodes
    psi = lib.psi[NODE][:, nodes]
    t = lib.s[nodes] * T
    np.testing.assert_allclose(a.channels["psi"][0], 0.2 + 0.3 * t + psi[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.channels["dpsi"][0], 0.3 + psi[1] / T, rtol=0, atol=1e-8)
    np.testing.assert_allclose(a.channels["ddpsi"][0], psi[2] / T**2, rtol=0, atol=1e-6)
    np.testing.assert_allclose(a.channels["l"][0], lib.flat[NODE][0, 0, nodes], atol=1e-9)
    assert a.psi0.tolist() == [0.2]
    # ψ at the nodes, d/ds: the drift ψ̇0·T·s is in the answer's nodes too
    np.testing.assert_allclose(
        a.psi_nodes[0, 0], lib.psi[NODE][0] + 0.3 * T * lib.s, rtol=0, atol=1e-9
    )
    np.testing.assert_allclose(a.psi_nodes[0, 1], lib.psi[NODE][1] + 0.3 * T, rtol=0, atol=1e-8)


def test_online_liftoff_shift_and_explicit_times(lib, look, point):
    a = look.solve(point, liftoff_shift=0.02, times=[0.0, 0.1, 0.2])
    assert point_answer_fields(a, lib)
    np.testing.assert_array_equal(a.t, [[0.0, 0.1, 0.2]])
    T = a.duration[0]
    assert abs(T - lib.duration[NODE]) > 1e-5  # another stance
    end = a.trajectory(0, lib.params).evaluate([T], ("gamma",))["gamma"][0]
    assert end == pytest.approx(-point[0] + 0.02, abs=1e-9)
    start = a.trajectory(0, lib.params).evaluate([0.0], ("gamma", "l"))
    assert start["gamma"][0] == pytest.approx(point[0], abs=1e-12)
    # margins of the explicit times inside (0, T): 0.1 and 0.2, not the touchdown
    inner = {c: a.channels[c][:, 1:] for c in ("l", "F", "tau", "grf_n", "grf_t")}
    expected = margins_from_extremes(extremes("stance", inner, lib.params), lib.params)
    for k in MARGIN_NAMES:
        assert a.margins[k][0] == expected[k][0], k
    only = {c: a.channels[c][:, 1:2] for c in inner}
    fewer = margins_from_extremes(extremes("stance", only, lib.params), lib.params)
    assert any(fewer[k][0] != expected[k][0] for k in MARGIN_NAMES)  # 0.2 counts


def test_online_solve_outside_the_grid_is_solved(lib, look):
    a = look.solve([0.115, 0.46, -2.39])  # beyond every axis' end
    assert point_answer_fields(a, lib)
    end = a.trajectory(0, lib.params).evaluate([a.duration[0]], ("gamma",))["gamma"][0]
    assert end == pytest.approx(-0.115, abs=1e-9)


def test_online_solve_passes_the_library_options_and_the_time_limit(look, point, monkeypatch):
    seen = []
    real_solve = online.solve_stance

    def spy(problem, options):
        seen.append((problem, options))
        return real_solve(problem, options)

    monkeypatch.setattr(online, "solve_stance", spy)
    look.solve(point)
    look.solve(point, time_limit=5)
    look.solve(point, time_limit=30.0)
    opts = [o for _, o in seen]
    assert [o.time_limit for o in opts] == [10.0, 5.0, 10.0]
    assert all((o.tol, o.max_nodes, o.method) == (1e-6, 2000, "collocation") for o in opts)
    pr = seen[0][0]
    assert pr.cost.rho_u == 1e4 and pr.free_time and pr.attitude is None
    assert pr.boundary.convention == "consistent"
    assert pr.boundary.start[1] == point[0] and pr.boundary.end[1] == -point[0]


def test_online_time_limit_is_a_failed_solve_with_its_message(look, point):
    with pytest.raises(tl.OnlineSolveError) as info:
        look.solve(point, time_limit=1e-9)
    err = info.value
    assert err.status == tl.SolveStatus.TIMEOUT
    assert err.detail == "collocation solve exceeded its time limit"
    assert str(err) == (
        "the online solve at {'gamma': 0.09, 'dx': 0.35, 'dl': -2.5} did not converge "
        "(TIMEOUT: collocation solve exceeded its time limit)."
    )


@pytest.mark.parametrize(
    ("kwargs", "field", "value", "reason"),
    [
        ({"time_limit": "abc"}, "time_limit", "abc", "must be a finite real number"),
        ({"time_limit": True}, "time_limit", True, "must be a finite real number"),
        ({"time_limit": math.inf}, "time_limit", math.inf, "must be a finite real number"),
        ({"time_limit": 0.0}, "options.time_limit", 0.0, "must be > 0"),
        ({"psi0": math.nan}, "psi0", None, None),
        ({"liftoff_shift": "x"}, "liftoff_shift", None, None),
        ({"dpsi0": math.inf}, "dpsi0", None, None),
        ({"channels": ["F", "nope"]}, "channels", None, None),
    ],
)
def test_online_refusals_name_the_field(look, point, kwargs, field, value, reason):
    with pytest.raises(ParameterError) as info:
        look.solve(point, **kwargs)
    assert info.value.field == field
    if reason is not None:
        assert info.value.value == value and info.value.reason == reason


def test_online_solve_refuses_more_than_one_point_and_an_invalid_problem(look, point):
    with pytest.raises(ParameterError) as info:
        look.solve([point, point])
    err = info.value
    assert (err.field, err.value, err.reason) == ("point", (2, 3), "is expected to be one point")
    assert str(err) == "`point` is expected to be one point, but got (2, 3)."
    with pytest.raises(ParameterError) as info:
        look.solve([0.09, 0.35, 2.5])  # rising at touchdown
    assert info.value.field == "touchdown.dy"
    with pytest.raises(ParameterError) as info:
        look.solve([0.09, math.nan, -2.5])
    assert info.value.field == "points"


def test_residual_of_a_non_solution_is_the_formula_written_out():
    """On samples that solve nothing, rows of unlike size: each row against its own scale."""
    N, T = 8, 1.7
    s = (1 - np.cos(np.pi * np.arange(N + 1) / N)) / 2  # the nodes, increasing
    Z = np.stack([np.sin(3 * s) + 0.1, 50.0 * s**3 - 4.0 * s])

    def rhs(Z):
        return np.stack([Z[1] * Z[0], -1e3 * Z[0] ** 2])

    assert col._residual(Z, T, rhs, N) == pytest.approx(_residual_ref(Z, T, rhs), rel=1e-12)
    # steepest at s = 0: the first midpoint θ = π/(2N) holds the largest residual
    Z = np.stack([np.exp(-30.0 * s), s])
    still = lambda Z: np.zeros_like(Z)  # noqa: E731
    got = col._residual(Z, T, still, N)
    assert got == pytest.approx(_residual_ref(Z, T, still), rel=1e-12) and got > 1.0


def test_each_degree_logs_its_residual_and_newton_iterations(caplog):
    import logging
    import re

    with caplog.at_level(logging.DEBUG, logger="trajlib.planning.collocation"):
        r = _bratu(degrees=(6, 12), tol=1e-8)
    msgs = [x.getMessage() for x in caplog.records if x.name == "trajlib.planning.collocation"]
    pattern = r"degree (\d+): residual (\d\.\d{3}e[-+]\d{2}) after (\d+) Newton iterations"
    found = [re.fullmatch(pattern, m) for m in msgs]
    assert len(found) == 2 and all(found)
    assert [int(m[1]) for m in found] == [6, 12]
    assert found[1][2] == f"{r.residual:.3e}" and float(found[0][2]) > 1e-8
    assert sum(int(m[3]) for m in found) == r.niter
