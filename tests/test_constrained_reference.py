"""Fast reference tests of ``trajlib.planning.constrained`` (the constrained stance solve).

Everything is checked against values written out here, not against another path of the
module:

- the transcription (``_expressions``, ``_evaluate``): the 12 boundary rows; the rate
  definitions against numpy's Chebyshev interpolation through the nodes; every path limit
  against the Newton balance of the point mass at the hip in Cartesian form
  (N = m(ÿ + g), T_t = m ẍ, F and τ their parts along and across the leg); J against
  exact polynomial integration of the jerk plus Clenshaw–Curtis weights from the moment
  equations;
- the parameter vector, bounds, row layout, tightening, description, family and
  attribution helpers against hand-built arrays and strings, each comparison at its
  limit and one step beyond;
- the seeds and the reseeding against the closed-form quintic (``tests/references.py``),
  the free-time seed against ``scipy.optimize.minimize_scalar`` of J*(T) + ρ_t·T;
- the friction impulse proof against the momentum balance written out;
- ``_run`` on tiny NLPs whose optimum and multiplier are known by hand (KKT);
- solves at degree 8 (refined to 10 or 12): where nothing binds, the closed-form quintic
  (fixed T) and the free-time optimum; where only l ≥ l_min binds, a convex QP in the
  monomial basis solved by its KKT system (multipliers > 0, the other nodes feasible);
  the reported J, residuals and violations against the physics at the final iterate;
  every field of every outcome (converged, refined, failed dense check, tightening cap,
  time limit, phase-1 failure and restart, infeasible by the proof and by phase 1,
  exceptions) and every message in full; every refusal with its field, value and reason.
"""

import math
import sys
import time
from dataclasses import FrozenInstanceError, replace

import numpy as np
import pytest
from references import ODD_HOPPER, quintic
from scipy.integrate import quad
from scipy.optimize import minimize_scalar

import trajlib as tl
from trajlib.model.coords import polar_to_cartesian
from trajlib.planning import constrained as C

casadi = pytest.importorskip(
    "casadi", reason="the constrained solver needs the `constrained` extra (CasADi)"
)

N8 = 8  # the smallest admissible degree: every solve here runs at it
INNER = N8 - 1  # interior nodes
TIGHT0 = {
    "normal_force": 1e-4,
    "friction": 3e-2,
    "leg_force": 1e-4,
    "hip_torque": 1e-4,
    "leg_length": 1e-4,
}
TIGHT0_TEXT = (
    "normal_force 0.0001, friction 0.03, leg_force 0.0001, hip_torque 0.0001, leg_length 0.0001"
)
FAMILIES = (
    "normal_force",
    "friction",
    "leg_force",
    "hip_torque",
    "leg_length",
    "leg_extension",
    "duration",
)
ODD = ODD_HOPPER
OPT8 = dict(degrees=(N8,))


# --- references written out -----------------------------------------------------------


def cgl(N):
    """Chebyshev–Gauss–Lobatto nodes on [0, 1], increasing."""
    return (1 - np.cos(np.pi * np.arange(N + 1) / N)) / 2


def interpolant(values):
    """numpy's Chebyshev series through values at the CGL nodes (exact interpolation)."""
    N = len(values) - 1
    return np.polynomial.Chebyshev.fit(cgl(N), values, N, domain=[0.0, 1.0])


def cc_weights(N):
    """Quadrature weights on the CGL nodes exact for s^k, k ≤ N (the moment equations)."""
    s = cgl(N)
    V = s[None, :] ** np.arange(N + 1)[:, None]
    return np.linalg.solve(V, 1.0 / np.arange(1, N + 2))


def contact_forces(Y, m, g):
    """(N, T_t, F, τ) of the point mass at the hip, foot at the origin, CoM at (−l sin γ,
    l cos γ): the ground force is m·(ẍ, ÿ + g); F is its part along the leg (foot to hip),
    τ = −r × GRF with r the foot relative to the hip."""
    l, gam, dl, dgam, ddl, ddgam = Y
    s, c = np.sin(gam), np.cos(gam)
    xdd = -ddl * s - 2 * dl * dgam * c - l * ddgam * c + l * dgam**2 * s
    ydd = ddl * c - 2 * dl * dgam * s - l * ddgam * s - l * dgam**2 * c
    normal, tang = m * (ydd + g), m * xdd
    force = -tang * s + normal * c
    torque = -(l * s * normal + l * c * tang)
    return normal, tang, force, torque


def reference_rows(x, pv, N, free_time):
    """Equality rows, normalised inequality rows and J, from the physics and numpy."""
    m1 = N + 1
    Y = x[: 6 * m1].reshape(6, m1)
    T = x[6 * m1] if free_time else pv[12]
    m, k, c, l0, g, mu, W1, W2, rho_u, rho_t = pv[13:23]
    bc = np.r_[Y[:, 0] - pv[0:6], Y[:, N] - pv[6:12]]
    s = cgl(N)
    defects = [interpolant(Y[i]).deriv()(s) - T * Y[i + 2] for i in range(4)]
    eq = np.concatenate([bc, *defects])
    normal, tang, force, torque = contact_forces(Y, m, g)
    inner = slice(1, N)
    mg = m * g
    rows = np.concatenate(
        [
            Y[0, inner] / l0,
            force[inner] / mg,
            torque[inner] / (mg * l0),
            normal[inner] / mg,
            (mu * normal[inner] - tang[inner]) / mg,
            (mu * normal[inner] + tang[inner]) / mg,
        ]
    )
    jerk = 0.0
    for W, ddy in ((W1, Y[4]), (W2, Y[5])):
        q = interpolant(ddy).deriv()
        sq = (q * q).integ()
        jerk += W * (sq(1.0) - sq(0.0)) / T
    a1 = force / m - (k / m) * (l0 - Y[0]) + (c / m) * Y[2]
    a2 = torque / (m * l0)
    J = jerk + T * (rho_u * cc_weights(N) @ (a1**2 + a2**2) + rho_t)
    return eq, rows, J


def param_vector(problem, tight, scale):
    """The NLP parameter vector, laid out as documented: start, end, T, m, k, c, l0, g,
    μ (tightened), W1, W2, ρ_u, ρ_t, scale."""
    p, b = problem.params, problem.boundary
    T = problem.T if problem.T is not None else 0.0
    W = problem.weights
    mu = p.mu * (1 - tight["friction"])
    head = [T, p.m, p.k, p.c, p.l0, p.g, mu, W[0], W[1], problem.cost.rho_u, problem.rho_t]
    return np.r_[b.start, b.end, head, scale]


def quintics(boundary, T):
    """The closed-form quintics of l and γ in t (tests/references.py)."""
    st, en = boundary.start, boundary.end
    return [quintic(st[[i, i + 2, i + 4]], en[[i, i + 2, i + 4]], T) for i in (0, 1)]


def jerk_cost(boundary, T, W):
    """J*(T) = Σ W_i ∫ (d³y_i/dt³)² dt of the quintics, exactly."""
    total = 0.0
    for w, P in zip(W, quintics(boundary, T), strict=True):
        sq = (P.deriv(3) ** 2).integ()
        total += w * (sq(T) - sq(0.0))
    return total


def quintic_x(boundary, T, N):
    """[l, γ, l̇, γ̇, l̈, γ̈] of the quintics at the CGL nodes, one state after the other."""
    t = cgl(N) * T
    Pl, Pg = quintics(boundary, T)
    return np.concatenate([P.deriv(k)(t) for k in range(3) for P in (Pl, Pg)])


def window(params):
    half = math.pi * math.sqrt(params.m / params.k)
    return 0.3 * half, 2.5 * half


def cartesian_velocity(state):
    l, gam, dl, dgam = state[:4]
    return (
        -dl * math.sin(gam) - l * dgam * math.cos(gam),
        dl * math.cos(gam) - l * dgam * math.sin(gam),
    )


def assert_error(exc_info, field, value, reason):
    e = exc_info.value
    assert (e.field, e.reason) == (field, reason)
    if isinstance(value, float) and math.isnan(value):
        assert math.isnan(e.value)
    else:
        assert e.value == value
        assert type(e.value) is type(value)
    assert str(e) == f"`{field}` {reason}, but got {value!r}."


def assert_no_plan(c):
    """The fields a result without a plan keeps at their defaults."""
    assert c.trajectory is None and c.feasibility is None and c.margins == {}
    assert math.isnan(c.duration) and math.isnan(c.cost) and math.isnan(c.bc_residual)
    assert not c.success


def describe(tight):
    return ", ".join(f"{k} {v:.2g}" for k, v in tight.items() if v > 0)


# --- fixtures ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def hopper():
    return tl.HopperParams()


@pytest.fixture(scope="module")
def odd():
    return tl.HopperParams(**ODD, l_min=0.3, mu=0.7, F_max=90.0, tau_max=4.5)


@pytest.fixture(scope="module")
def nom(hopper):
    return tl.stance_boundary(tl.nominal_touchdown(hopper), hopper)


@pytest.fixture(scope="module")
def skew(hopper):
    """An asymmetric stance: the hopper speeds up from 0.25 to 0.5 m/s (Δẋ ≠ 0)."""
    return tl.stance_boundary(tl.TouchdownState(0.1, 0.25, -2.45), hopper, tl.GaitTarget(dx=0.5))


def fixed(boundary, params, T=0.25, **limits):
    p = replace(params, **limits) if limits else params
    return tl.StanceProblem(boundary, p, tl.StanceCost(rho_u=0.0), T=T)


_SOLVES = {}


def solved(key, problem, warm_start=None, **options):
    """One solve per key for the whole module (the solves are deterministic)."""
    if key not in _SOLVES:
        t0 = time.perf_counter()
        c = tl.solve_constrained(problem, tl.ConstrainedOptions(**options), warm_start=warm_start)
        _SOLVES[key] = (c, time.perf_counter() - t0)
    return _SOLVES[key]


# --- options and result: refusals, defaults, masks --------------------------------------


def test_public_constants():
    assert tl.CONSTRAINT_NAMES == FAMILIES
    assert C.CONSTRAINED_DEGREES == (28, 40, 56)
    assert C.INITIAL_TIGHTENING == TIGHT0
    assert [int(o) for o in tl.ConstrainedOutcome] == [0, 1, 2]
    assert [o.name for o in tl.ConstrainedOutcome] == ["CONVERGED", "INFEASIBLE", "FAILED"]
    assert issubclass(tl.MissingExtraError, ImportError)
    assert issubclass(tl.MissingExtraError, tl.TrajlibError)


def test_option_defaults():
    o = tl.ConstrainedOptions()
    assert o.degrees == (28, 40, 56) and o.tol == 1e-10 and o.max_iter == 200
    assert o.time_limit == 20.0 and o.warm == tl.SolverOptions()


@pytest.mark.parametrize(
    "degrees", [(), (7,), (8, 7), (8.0,), ("8",), [], (N8, -1)], ids=lambda d: repr(d)
)
def test_degrees_refused(degrees):
    with pytest.raises(tl.ParameterError) as e:
        tl.ConstrainedOptions(degrees=degrees)
    assert_error(e, "options.degrees", degrees, "must be a non-empty tuple of ints >= 8")


@pytest.mark.parametrize("degrees", [(8,), (np.int64(8), 9), (12, 8)])
def test_degrees_accepted(degrees):
    assert tl.ConstrainedOptions(degrees=degrees).degrees == degrees


@pytest.mark.parametrize("tol", [0.0, -1e-12, math.nan, math.inf])
def test_tol_refused(tol):
    with pytest.raises(tl.ParameterError) as e:
        tl.ConstrainedOptions(tol=tol)
    assert e.value.field == "options.tol"


def test_tol_and_time_limit_are_stored_as_floats():
    o = tl.ConstrainedOptions(tol=1, time_limit=3)
    assert o.tol == 1.0 and type(o.tol) is float
    assert o.time_limit == 3.0 and type(o.time_limit) is float
    assert tl.ConstrainedOptions(tol=5e-324).tol == 5e-324


@pytest.mark.parametrize("max_iter", [0, -1, 1.0, "1", None])
def test_max_iter_refused(max_iter):
    with pytest.raises(tl.ParameterError) as e:
        tl.ConstrainedOptions(max_iter=max_iter)
    assert_error(e, "options.max_iter", max_iter, "must be an int >= 1")


@pytest.mark.parametrize("max_iter", [1, np.int32(1), 2])
def test_max_iter_accepted(max_iter):
    assert tl.ConstrainedOptions(max_iter=max_iter).max_iter == max_iter


@pytest.mark.parametrize("limit", [0.0, -1.0, math.nan])
def test_time_limit_refused(limit):
    with pytest.raises(tl.ParameterError) as e:
        tl.ConstrainedOptions(time_limit=limit)
    assert e.value.field == "options.time_limit"
    assert "must be > 0" in str(e.value) or "finite" in str(e.value)


def test_warm_must_be_solver_options():
    with pytest.raises(tl.ParameterError) as e:
        tl.ConstrainedOptions(warm={"tol": 1e-6})
    assert_error(e, "options.warm", {"tol": 1e-6}, "must be a SolverOptions")
    w = tl.SolverOptions(tol=1e-7)
    assert tl.ConstrainedOptions(warm=w).warm is w


def test_solution_defaults_masks_and_conversion():
    c = tl.ConstrainedSolution(2, "m")
    assert c.outcome is tl.ConstrainedOutcome.FAILED and c.code == 2 and not c.success
    assert c.message == "m"
    assert_no_plan(c)
    assert math.isnan(c.unconstrained_cost) and math.isnan(c.max_violation)
    assert math.isnan(c.dual_infeasibility)
    assert (c.active, c.binding, c.iterations, c.n_nodes, c.refinements) == ((), (), 0, 0, 0)
    assert c.tightening == {} and c.solver_status == "" and c.solve_time == 0.0
    assert c.warm_start_status == tl.SolveStatus.ERROR
    assert c.active_mask == 0 and c.binding_mask == 0
    d = tl.ConstrainedSolution(
        tl.ConstrainedOutcome.INFEASIBLE,
        "x",
        active=("normal_force", "duration"),
        binding=("leg_extension", "friction", "hip_torque"),
    )
    assert d.outcome is tl.ConstrainedOutcome.INFEASIBLE and d.code == 1
    assert d.active_mask == 1 + 64
    assert d.binding_mask == 32 + 2 + 8
    e = tl.ConstrainedSolution(0, "y", trajectory=object(), active=FAMILIES)
    assert e.outcome is tl.ConstrainedOutcome.CONVERGED and e.success and e.code == 0
    assert e.active_mask == 127
    with pytest.raises(FrozenInstanceError):
        e.cost = 1.0
    with pytest.raises(ValueError):
        tl.ConstrainedSolution(3, "z")


def test_solution_refuses_unknown_families():
    with pytest.raises(tl.ParameterError) as e:
        tl.ConstrainedSolution(2, "m", active=("slip", "friction"), binding=("a",))
    assert_error(e, "active/binding", ["a", "slip"], f"must be in {FAMILIES}")
    with pytest.raises(tl.ParameterError) as e:
        tl.ConstrainedSolution(2, "m", binding=("Friction",))
    assert_error(e, "active/binding", ["Friction"], f"must be in {FAMILIES}")


def test_converged_solution_needs_a_trajectory():
    with pytest.raises(tl.ParameterError) as e:
        tl.ConstrainedSolution(tl.ConstrainedOutcome.CONVERGED, "x")
    assert_error(e, "trajectory", None, "is required for a converged outcome")
    # Only the converged outcome needs one.
    assert tl.ConstrainedSolution(1, "x").trajectory is None


# --- small helpers against hand computations ---------------------------------------------


def test_gauss_legendre_on_unit_interval():
    x, w = C._gauss_legendre(3)
    r = math.sqrt(3 / 5)
    np.testing.assert_allclose(x, [(1 - r) / 2, 0.5, (1 + r) / 2], rtol=0, atol=1e-15)
    np.testing.assert_allclose(w, [5 / 18, 8 / 18, 5 / 18], rtol=0, atol=1e-15)
    x, w = C._gauss_legendre(4)
    for k in range(8):  # exact to degree 2n − 1 on [0, 1]
        assert w @ x**k == pytest.approx(1 / (k + 1), rel=1e-14)


def test_family_rows_and_equality_count():
    expected = {  # N = 5: four interior nodes per block
        "leg_length": range(0, 4),
        "leg_extension": range(0, 4),
        "leg_force": range(4, 8),
        "hip_torque": range(8, 12),
        "normal_force": range(12, 16),
        "friction": range(16, 24),
    }
    for name, rows in expected.items():
        got = C._family_rows(name, 5)
        assert got.tolist() == list(rows), name
        assert got.dtype.kind == "i"
    assert C._family_rows("friction", N8).tolist() == list(range(4 * INNER, 6 * INNER))
    assert [C._n_eq(N) for N in (8, 9, 28)] == [48, 52, 128]


def test_time_window(odd):
    pr = tl.StanceProblem(tl.stance_boundary(tl.nominal_touchdown(odd), odd), odd)
    assert C._time_window(pr) == window(odd)


def test_x_bounds_fixed_and_free(odd):
    b = tl.stance_boundary(tl.nominal_touchdown(odd), odd)
    m1 = N8 + 1
    lb = np.r_[np.full(m1, 0.2 * 0.3), np.full(m1, -np.pi / 2), np.full(4 * m1, -np.inf)]
    ub = np.r_[np.full(m1, 2 * 0.52), np.full(m1, np.pi / 2), np.full(4 * m1, np.inf)]
    lbx, ubx = C._x_bounds(tl.StanceProblem(b, odd, T=0.3), N8)
    np.testing.assert_array_equal(lbx, lb)
    np.testing.assert_array_equal(ubx, ub)
    lbx, ubx = C._x_bounds(tl.StanceProblem(b, odd), N8)
    lo, hi = window(odd)
    np.testing.assert_array_equal(lbx, np.r_[lb, lo])
    np.testing.assert_array_equal(ubx, np.r_[ub, hi])


def test_param_vector(odd):
    b = tl.stance_boundary(tl.nominal_touchdown(odd), odd)
    cost = tl.StanceCost(w_l=1.3, w_gamma=0.7, rho_u=2.5, rho_t=4.0)
    tight = dict(TIGHT0, friction=0.25)
    pr = tl.StanceProblem(b, odd, cost, T=0.31)
    got = C._param_vector(pr, tight, 7.5)
    want = np.r_[b.start, b.end, 0.31, 1.7, 260.0, 1.4, 0.52, 9.7, 0.7 * 0.75]
    want = np.r_[want, 1.3, 0.7 * 0.52**2, 2.5, 0.0, 7.5]
    np.testing.assert_allclose(got, want, rtol=1e-15, atol=0)
    assert got.shape == (24,)
    free = C._param_vector(tl.StanceProblem(b, odd, cost), TIGHT0, 1.0)
    want[12], want[18], want[22], want[23] = 0.0, 0.7 * 0.97, 4.0, 1.0
    np.testing.assert_allclose(free, want, rtol=1e-15, atol=0)


def test_row_bounds_and_dropped_families(odd):
    b = tl.stance_boundary(tl.nominal_touchdown(odd), odd)
    pr = tl.StanceProblem(b, odd, T=0.3)
    tight = {
        "normal_force": 0.01,
        "friction": 0.02,
        "leg_force": 0.03,
        "hip_torque": 0.04,
        "leg_length": 0.05,
    }
    mg = 1.7 * 9.7
    F = 90.0 * 0.97 / mg
    tau = 4.5 * 0.96 / (mg * 0.52)
    lo = [0.3 * 1.05 / 0.52, -F, -tau, 0.01, 0.0, 0.0]
    hi = [1.0, F, tau, np.inf, np.inf, np.inf]
    lb, ub = C._row_bounds(pr, N8, tight)
    np.testing.assert_allclose(lb, np.repeat(lo, INNER), rtol=1e-15)
    np.testing.assert_allclose(ub, np.repeat(hi, INNER), rtol=1e-15)
    blocks = {  # family -> (block indices, lower dropped, upper dropped)
        "leg_length": ([0], True, False),
        "leg_extension": ([0], False, True),
        "leg_force": ([1], True, True),
        "hip_torque": ([2], True, True),
        "normal_force": ([3], True, True),
        "friction": ([4, 5], True, True),
    }
    for name, (idx, drop_lo, drop_hi) in blocks.items():
        want_lo, want_hi = list(lo), list(hi)
        for i in idx:
            if drop_lo:
                want_lo[i] = -np.inf
            if drop_hi:
                want_hi[i] = np.inf
        dl, du = C._row_bounds(pr, N8, tight, (name,))
        np.testing.assert_allclose(dl, np.repeat(want_lo, INNER), rtol=1e-15, err_msg=name)
        np.testing.assert_allclose(du, np.repeat(want_hi, INNER), rtol=1e-15, err_msg=name)
    dl, du = C._row_bounds(pr, N8, tight, ("leg_length", "leg_extension", "friction"))
    assert np.all(np.isinf(dl[:INNER])) and np.all(np.isinf(du[:INNER]))
    assert np.all(dl[4 * INNER :] == -np.inf)
    np.testing.assert_allclose(dl[INNER : 4 * INNER], np.repeat(lo[1:4], INNER), rtol=1e-15)


def test_limit_scales(odd):
    assert C._limit_scales(odd) == {
        "normal_force": 1.7 * 9.7,
        "friction": 0.7,
        "leg_force": 90.0,
        "hip_torque": 4.5,
        "leg_length": 0.3,
    }


def test_tightened_by_twice_the_deficit(odd):
    margins = {
        "normal_force": -0.0165,
        "friction": 0.0,
        "leg_force": -0.9,
        "hip_torque": 1.0,
        "leg_length": -3e-6,
    }
    before = dict(TIGHT0)
    out = C._tightened(before, margins, odd)
    assert before == TIGHT0  # the input is not changed
    assert out == pytest.approx(
        {
            "normal_force": 1e-4 + 2 * 0.0165 / (1.7 * 9.7),
            "friction": 0.03,
            "leg_force": 1e-4 + 2 * 0.9 / 90.0,
            "hip_torque": 1e-4,
            "leg_length": 1e-4 + 2 * 3e-6 / 0.3,
        },
        rel=1e-14,
    )
    assert list(out) == list(TIGHT0)


def test_tightening_cap_at_its_limit_and_beyond():
    p = tl.HopperParams(mu=0.5)
    zero = dict.fromkeys(TIGHT0, 0.0)
    at = C._tightened(zero, {"friction": -0.025}, p)  # 2 × 0.025 / 0.5 = 0.1 exactly
    assert at == dict(zero, friction=0.1)
    assert C._tightened(zero, {"friction": np.nextafter(-0.025, -1)}, p) is None
    for bad in (math.nan, -math.inf):
        assert C._tightened(zero, {"friction": bad}, p) is None
    # +inf is a pass; a tightening already at the cap stays.
    assert C._tightened(dict(zero, leg_force=0.1), {"friction": math.inf}, p) == dict(
        zero, leg_force=0.1
    )


def test_describe():
    assert C._describe(TIGHT0) == TIGHT0_TEXT
    assert C._describe({"a": 0.0, "b": 0.0412345, "c": -1.0, "d": 5e-324}) == "b 0.041, d 4.9e-324"
    assert C._describe({"a": 0.0}) == "nothing"
    assert C._describe({}) == "nothing"


def test_families_worst_violation_and_touch():
    N, tol = 4, 2.0**-10  # dyadic numbers: every difference below is exact
    lb = np.repeat([0.5, -2.0, -1.0, 0.125, 0.0, 0.0], N - 1)
    ub = np.repeat([1.0, 2.0, 1.0, np.inf, np.inf, np.inf], N - 1)
    rows = np.array(
        [
            *(0.5 + tol, 0.75, 1.0 - tol),  # leg length: exactly tol from l_min and from l0
            *(1.0, 2.0 - tol, -1.5),  # leg force: exactly tol below F_max
            *(0.0, -0.25, 0.375),  # hip torque: far inside
            *(0.375, 0.125 + tol, 0.0625),  # normal force: violated by 0.0625
            *(0.5, 0.25, 0.375),  # friction, μN − T
            *(0.375, -0.0625, 0.625),  # friction, μN + T: violated by 0.0625
        ]
    )

    def fam(r):
        return C._families(r, lb, ub, N, tol)

    f = fam(rows)
    assert f == {
        "leg_length": (-tol, False),
        "leg_extension": (-tol, False),
        "leg_force": (-tol, False),
        "hip_torque": (-0.625, False),
        "normal_force": (0.0625, True),
        "friction": (0.0625, True),
    }
    for v in f.values():
        assert type(v[0]) is float and type(v[1]) is bool

    def closer(i, bound):  # one step from exactly tol towards the bound
        r = rows.copy()
        r[i] = np.nextafter(r[i], bound)
        return fam(r)

    f = closer(0, 0.0)
    assert f["leg_length"][1] and not f["leg_extension"][1]
    assert f["leg_length"][0] > -tol
    f = closer(2, 2.0)
    assert f["leg_extension"][1] and not f["leg_length"][1]
    assert f["leg_extension"][0] > -tol
    f = closer(4, 3.0)
    assert f["leg_force"][1] and f["leg_force"][0] > -tol
    r = rows.copy()
    r[10] = np.nextafter(0.125 + tol, 0)  # normal force: touching, no longer violated
    r[11] = 0.25
    assert C._families(r, lb, ub, N, tol)["normal_force"] == (0.125 - r[10], True)
    assert 0.125 - r[10] > -tol
    r = rows.copy()
    r[2] = 1.25  # above l0
    f = C._families(r, lb, ub, N, tol)
    assert f["leg_extension"] == (0.25, True) and f["leg_length"] == (-tol, False)
    r[0] = 0.25  # and below l_min
    f = C._families(r, lb, ub, N, tol)
    assert f["leg_extension"] == (0.25, True) and f["leg_length"] == (0.25, True)
    # The two friction blocks: either one touching makes the family touch.
    r = rows.copy()
    r[15:18] = 0.5
    assert C._families(r, lb, ub, N, tol)["friction"] == (-0.25, False)
    r[13] = np.nextafter(tol, 0)
    assert C._families(r, lb, ub, N, tol)["friction"] == (-np.nextafter(tol, 0), True)
    r[13], r[16] = 0.25, np.nextafter(tol, 0)
    assert C._families(r, lb, ub, N, tol)["friction"] == (-np.nextafter(tol, 0), True)


# --- the transcription against the physics ------------------------------------------------


def _random_x(rng, N, free_time, T=0.27):
    m1 = N + 1
    x = np.concatenate(
        [
            0.35 + 0.15 * rng.random(m1),
            rng.uniform(-0.4, 0.4, m1),
            rng.normal(0.0, 2.0, m1),
            rng.normal(0.0, 3.0, m1),
            rng.normal(0.0, 20.0, m1),
            rng.normal(0.0, 30.0, m1),
        ]
    )
    return np.r_[x, T] if free_time else x


@pytest.mark.parametrize("free_time", [False, True])
def test_expressions_against_physics(free_time):
    ca = casadi
    N = 9
    rng = np.random.default_rng(3)
    x = _random_x(rng, N, free_time)
    pv = np.r_[rng.normal(size=12), 0.31, 1.7, 260.0, 1.4, 0.52, 9.7, 0.6]
    pv = np.r_[pv, 1.3, 0.21, 0.8, 5.0, 123.0]
    xs, ps = ca.SX.sym("x", x.size), ca.SX.sym("p", 24)
    fn = ca.Function("f", [xs, ps], list(C._expressions(ca, xs, ps, N, free_time)))
    eq, rows, J = (np.asarray(v).ravel() for v in fn(x, pv))
    want_eq, want_rows, want_J = reference_rows(x, pv, N, free_time)
    assert eq.shape == (12 + 4 * (N + 1),) and rows.shape == (6 * (N - 1),) and J.shape == (1,)
    np.testing.assert_allclose(eq[:12], want_eq[:12], rtol=0, atol=1e-15)
    np.testing.assert_allclose(eq[12:], want_eq[12:], rtol=0, atol=1e-9)
    np.testing.assert_allclose(rows, want_rows, rtol=1e-12, atol=1e-14)
    assert J[0] == pytest.approx(want_J, rel=1e-10)


@pytest.mark.parametrize("T", [0.3, None])
def test_evaluate_against_physics(odd, T):
    b = tl.stance_boundary(tl.nominal_touchdown(odd), odd)
    cost = tl.StanceCost(w_l=1.3, w_gamma=0.7, rho_u=2.5, rho_t=4.0)
    pr = tl.StanceProblem(b, odd, cost, T=T)
    tight = dict(TIGHT0, friction=0.2)
    x = _random_x(np.random.default_rng(11), N8, T is None, T=0.29)
    bc, rows, J = C._evaluate(pr, N8, x, tight)
    want_eq, want_rows, want_J = reference_rows(x, param_vector(pr, tight, 1.0), N8, T is None)
    assert bc.shape == (12 + 4 * (N8 + 1),) and rows.shape == (6 * INNER,) and type(J) is float
    np.testing.assert_allclose(bc[:12], want_eq[:12], rtol=0, atol=1e-15)
    np.testing.assert_allclose(bc[12:], want_eq[12:], rtol=0, atol=1e-9)
    np.testing.assert_allclose(rows, want_rows, rtol=1e-12, atol=1e-14)
    assert J == pytest.approx(want_J, rel=1e-10)


# --- seeds --------------------------------------------------------------------------------


def test_seed_without_warm_start_is_the_quintic(nom, hopper):
    pr = fixed(nom, hopper, T=0.27)
    x0, J0 = C._seed(pr, None, N8)
    assert math.isnan(J0) and x0.shape == (6 * (N8 + 1),)
    np.testing.assert_allclose(x0, quintic_x(nom, 0.27, N8), rtol=1e-12, atol=1e-12)


def test_seed_free_time_is_the_free_time_quintic(nom, hopper):
    pr = tl.StanceProblem(nom, hopper, tl.StanceCost(rho_u=0.0))
    lo, hi = window(hopper)
    W = pr.weights
    r = minimize_scalar(
        lambda T: jerk_cost(nom, T, W) + pr.rho_t * T,
        bounds=(lo, hi),
        method="bounded",
        options={"xatol": 1e-12},
    )
    x0, J0 = C._seed(pr, None, N8)
    assert math.isnan(J0) and x0.shape == (6 * (N8 + 1) + 1,)
    assert x0[-1] == pytest.approx(r.x, rel=1e-8)
    np.testing.assert_allclose(x0[:-1], quintic_x(nom, x0[-1], N8), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(("rho_t", "end"), [(1e12, 0), (1e-3, 1)])
def test_seed_free_time_is_clipped_to_the_window(nom, hopper, rho_t, end):
    pr = tl.StanceProblem(nom, hopper, tl.StanceCost(rho_u=0.0, rho_t=rho_t))
    T = window(hopper)[end]
    x0, _ = C._seed(pr, None, N8)
    assert x0[-1] == T
    np.testing.assert_allclose(x0[:-1], quintic_x(nom, T, N8), rtol=1e-10, atol=1e-9)


def test_seed_from_a_warm_start(nom, hopper):
    pr = fixed(nom, hopper, T=0.27)
    warm = tl.solve_stance(pr)
    assert warm.success
    x0, J0 = C._seed(pr, warm, N8)
    assert J0 == warm.cost
    d = warm.trajectory.flat(cgl(N8) * warm.duration)
    want = np.concatenate([d[:, k] for k in range(3)]).ravel()
    np.testing.assert_allclose(x0, want, rtol=1e-13, atol=1e-13)
    # ρ_u = 0: the warm start is the quintic too.
    np.testing.assert_allclose(x0, quintic_x(nom, 0.27, N8), rtol=1e-8, atol=1e-8)
    # A warm start that failed, or has no plan, is not used.
    for bad in (replace(warm, status=tl.SolveStatus.TIMEOUT), replace(warm, trajectory=None)):
        x1, J1 = C._seed(pr, bad, N8)
        assert math.isnan(J1)
        np.testing.assert_allclose(x1, quintic_x(nom, 0.27, N8), rtol=1e-12, atol=1e-12)


def test_seed_free_time_warm_start_appends_its_duration(nom, hopper):
    pr = tl.StanceProblem(nom, hopper, tl.StanceCost(rho_u=0.0))
    warm = tl.solve_stance(pr)
    x0, J0 = C._seed(pr, warm, N8)
    assert x0[-1] == warm.duration and J0 == warm.cost
    np.testing.assert_allclose(x0[:-1], quintic_x(nom, warm.duration, N8), rtol=1e-8, atol=1e-8)


def test_seed_free_time_clips_a_warm_duration_outside_the_window(nom, hopper):
    pr = tl.StanceProblem(nom, hopper, tl.StanceCost(rho_u=0.0))
    warm = tl.solve_stance(fixed(nom, hopper, T=0.6))  # a fixed-T plan, past the window
    hi = window(hopper)[1]
    assert warm.success and warm.duration > hi
    x0, J0 = C._seed(pr, warm, N8)
    assert x0[-1] == hi and J0 == warm.cost
    # The rates are the warm plan's own (scaled by its duration).
    np.testing.assert_allclose(x0[:-1], quintic_x(nom, 0.6, N8), rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize("free_time", [False, True])
def test_reseed_interpolates_exactly(free_time):
    rng = np.random.default_rng(5)
    polys = [np.polynomial.Polynomial(rng.normal(size=N8 + 1)) for _ in range(6)]
    x = np.concatenate([P(cgl(N8)) for P in polys])
    if free_time:
        x = np.r_[x, 0.37]
    new = C._reseed(x, N8, 12, free_time)
    want = np.concatenate([P(cgl(12)) for P in polys])
    assert new.shape == (6 * 13 + int(free_time),)
    np.testing.assert_allclose(new[: 6 * 13], want, rtol=0, atol=1e-11)
    if free_time:
        assert new[-1] == 0.37


# --- the Chebyshev backend ------------------------------------------------------------------


def test_chebyshev_backend_refusals(hopper):
    for bad in (np.zeros((3, 9)), np.zeros((2, 6)), np.zeros(9), np.zeros((2, 9, 1))):
        with pytest.raises(tl.ParameterError) as e:
            tl.ChebyshevBackend(bad, 0.25, hopper)
        assert_error(e, "values", bad.shape, "is expected to have shape (2, N+1)")
    for v in (math.nan, math.inf):
        bad = np.full((2, 9), 0.4)
        bad[1, 3] = v
        with pytest.raises(tl.ParameterError) as e:
            tl.ChebyshevBackend(bad, 0.25, hopper)
        assert_error(e, "values", "non-finite", "must be finite")
    assert tl.ChebyshevBackend(np.full((2, 7), 0.4), 0.25, hopper).values.shape == (2, 7)


def test_chebyshev_backend_flat_and_attitude(odd):
    T, dpsi0 = 0.3, 0.9
    rng = np.random.default_rng(2)
    Pl = np.polynomial.Polynomial([0.5, -0.3, 0.2, 0.4, -0.5, 0.2])
    Pg = np.polynomial.Polynomial(rng.normal(scale=0.2, size=6))
    s = cgl(N8)
    values = [Pl(s), Pg(s)]
    be = tl.ChebyshevBackend(values, T, odd, dpsi0)
    np.testing.assert_array_equal(be.values, values)
    np.testing.assert_allclose(be.nodes, s, rtol=0, atol=1e-16)
    x = np.linspace(0.0, 1.0, 13)
    f = be.flat(x)
    assert f.shape == (2, 4, 13)
    for i, P in enumerate((Pl, Pg)):
        for k in range(4):
            scale = 1 + np.max(np.abs(P.deriv(k)(x)))
            np.testing.assert_allclose(f[i, k], P.deriv(k)(x), rtol=0, atol=1e-10 * scale)
    assert be.flat(0.5).shape == (2, 4, 1)

    def psi_ss(u):  # d²ψ/ds² = −(m/I_b)·u2·T², u2 = τ/m (the Liouvillian part)
        Y = [Pl(u), Pg(u)] + [P.deriv(k)(u) / T**k for k in (1, 2) for P in (Pl, Pg)]
        torque = contact_forces(np.array(Y), odd.m, odd.g)[3]
        return -torque / odd.I_b * T**2

    att = be.attitude(s)
    assert att.shape == (2, N8 + 1)
    for j, u in enumerate(s):
        rate = dpsi0 * T + quad(psi_ss, 0.0, u, epsabs=1e-13, epsrel=1e-13)[0]
        assert att[1, j] == pytest.approx(rate, rel=1e-9, abs=1e-11)
        # Cauchy's formula for the repeated integral: ψ(u) = ∫₀ᵘ (u − σ)·ψ''(σ) dσ + ψ'(0)·u.
        twice = quad(lambda v, u=u: (u - v) * psi_ss(v), 0.0, u, epsabs=1e-13, epsrel=1e-13)
        assert att[0, j] == pytest.approx(twice[0] + dpsi0 * T * u, rel=1e-9, abs=1e-11)
    assert be.attitude(0.0)[:, 0] == pytest.approx([0.0, dpsi0 * T], abs=1e-15)
    # The default body rate at touchdown is 0.
    assert tl.ChebyshevBackend(values, T, odd).attitude(0.0)[1, 0] == 0.0


# --- the friction impulse proof ---------------------------------------------------------------


def test_friction_impulse_margin_is_the_momentum_balance(skew, hopper):
    dx0, dy0 = cartesian_velocity(skew.start)
    dx1, dy1 = cartesian_velocity(skew.end)
    assert abs(dx1 - dx0) > 0.2
    for T, T_hi in ((0.25, 0.25), (None, window(hopper)[1])):
        pr = tl.StanceProblem(skew, hopper, T=T)
        got = tl.planning.friction_impulse_margin(pr)
        assert type(got) is float
        assert got == pytest.approx(0.8 - abs(dx1 - dx0) / (dy1 - dy0 + 9.81 * T_hi), rel=1e-13)
    # The stance run backwards slows the hopper: |Δẋ| counts, not its sign.
    back = tl.StanceBoundary(skew.end, skew.start, "consistent")
    pr = tl.StanceProblem(back, replace(hopper, mu=0.3), T=0.8)
    want = 0.3 - abs(dx0 - dx1) / (dy0 - dy1 + 9.81 * 0.8)
    assert tl.planning.friction_impulse_margin(pr) == pytest.approx(want, rel=1e-13)


# --- _run on NLPs known by hand -----------------------------------------------------------------


def _tiny_nlp(max_iter, nonlinear):
    ca = casadi
    x, p = ca.SX.sym("x", 2), ca.SX.sym("p")
    f = (x[0] - p) ** 2 + (x[1] + 1) ** 2
    g = x[0] ** 2 + x[1] ** 2 if nonlinear else x[0] + x[1]
    opts = {
        "print_time": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.tol": 1e-12,
        "ipopt.max_iter": max_iter,
    }
    solver = ca.nlpsol(
        f"tiny_{max_iter}_{nonlinear}", "ipopt", {"x": x, "p": p, "f": f, "g": g}, opts
    )
    return C._Transcription(1, False, False, solver, 2, 1)


def test_run_returns_the_optimum_and_its_multiplier():
    tr = _tiny_nlp(50, nonlinear=False)
    # min (x−3)² + (y+1)² s.t. x + y ≤ 0: x = 2, y = −2, multiplier 2 (2(x−3) + λ = 0).
    a = C._run(tr, [0.0, 0.0], 3.0, [-np.inf] * 2, [np.inf] * 2, [-np.inf], [0.0], math.inf)
    st = tr.solver.stats()
    assert a.status == "Solve_Succeeded" == st["return_status"]
    np.testing.assert_allclose(a.x, [2.0, -2.0], rtol=0, atol=1e-7)
    np.testing.assert_allclose(a.lam_g, [2.0], rtol=0, atol=1e-6)
    assert a.x.shape == (2,) and a.lam_g.shape == (1,)
    assert a.iterations == st["iter_count"] and type(a.iterations) is int
    assert a.inf_pr == st["iterations"]["inf_pr"][-1]
    assert a.inf_du == st["iterations"]["inf_du"][-1]


def test_run_reports_the_last_iterate_of_an_unfinished_solve():
    tr = _tiny_nlp(3, nonlinear=True)
    a = C._run(tr, [0.1, 0.2], 3.0, [-np.inf] * 2, [np.inf] * 2, [-np.inf], [1.0], math.inf)
    st = tr.solver.stats()
    it = st["iterations"]
    assert a.status == "Maximum_Iterations_Exceeded" and a.iterations == 3
    assert it["inf_pr"][-1] != it["inf_pr"][-2] and it["inf_du"][-1] != it["inf_du"][-2]
    assert it["inf_pr"][-1] != it["inf_du"][-1]
    assert a.inf_pr == it["inf_pr"][-1] and a.inf_du == it["inf_du"][-1]
    assert type(a.inf_pr) is float and type(a.inf_du) is float


def test_run_past_its_deadline_does_not_call_the_solver():
    tr = C._Transcription(1, False, False, None, 2, 1)  # calling it would raise
    x0 = [0.5, 0.25]
    a = C._run(tr, x0, None, None, None, None, None, time.perf_counter() - 1e-3)
    assert a.status == "Maximum_WallTime_Exceeded"
    assert isinstance(a.x, np.ndarray) and a.x.tolist() == x0
    assert a.lam_g is None and a.iterations == 0
    assert math.isnan(a.inf_pr) and math.isnan(a.inf_du)


# --- the solve's set-up -------------------------------------------------------------------------


def test_objective_scale(nom, hopper):
    pr = fixed(nom, hopper)
    opts = tl.ConstrainedOptions(**OPT8)
    warm = tl.solve_stance(pr)
    s = C._Solve(pr, opts, warm, math.inf)
    assert s.scale == warm.cost and s.J0 == warm.cost and s.iterations == 0
    s = C._Solve(pr, opts, None, math.inf)
    assert math.isnan(s.J0)
    assert s.scale == pytest.approx(jerk_cost(nom, 0.25, pr.weights), rel=1e-10)
    # A hopper at rest: J = 0 at the seed, so the scale is 1 (a warm J0 = 0 is not used).
    rest = np.array([hopper.l0, 0.0, 0.0, 0.0, 0.0, 0.0])
    still = tl.StanceProblem(tl.StanceBoundary(rest, rest.copy(), "consistent"), hopper, T=0.2)
    s = C._Solve(still, opts, None, math.inf)
    assert s.scale == 1.0
    zero = tl.StanceSolution(
        tl.SolveStatus.CONVERGED,
        "",
        cost=0.0,
        duration=0.2,
        trajectory=tl.closed_form_stance(still.boundary, 0.2, hopper),
    )
    s = C._Solve(still, opts, zero, math.inf)
    assert s.J0 == 0.0 and s.scale == 1.0


def test_the_seed_is_at_the_first_degree(nom, hopper):
    pr = fixed(nom, hopper, T=0.27)
    s = C._Solve(pr, tl.ConstrainedOptions(degrees=(8, 12)), None, math.inf)
    np.testing.assert_allclose(s.x, quintic_x(nom, 0.27, N8), rtol=1e-12, atol=1e-12)
    s = C._Solve(pr, tl.ConstrainedOptions(degrees=(12, 8)), None, math.inf)
    np.testing.assert_allclose(s.x, quintic_x(nom, 0.27, 12), rtol=1e-12, atol=1e-12)


def test_nlp_layout(nom, hopper):
    s = C._Solve(tl.StanceProblem(nom, hopper), tl.ConstrainedOptions(**OPT8), None, math.inf)
    tr = s._nlp(N8, False)
    assert (tr.N, tr.free_time, tr.elastic) == (N8, True, False)
    assert (tr.n_x, tr.n_ineq) == (6 * 9 + 1, 6 * INNER)
    tr = s._nlp(10, True, 60)
    assert (tr.N, tr.free_time, tr.elastic, tr.n_x, tr.n_ineq) == (10, True, True, 67, 54)


# --- solves where nothing binds: the closed forms -----------------------------------------------


def _check_closed_form(c, boundary, T, W):
    t = np.linspace(0.0, T, 41)
    f = c.trajectory.flat(t)
    for i, P in enumerate(quintics(boundary, T)):
        for k, tol in ((0, 1e-9), (1, 1e-9), (2, 1e-8), (3, 1e-7)):
            want = P.deriv(k)(t)
            scale = np.max(np.abs(want))
            np.testing.assert_allclose(f[i, k], want, rtol=0, atol=tol * scale)


def test_nothing_binds_fixed_time_is_the_quintic(nom, hopper):
    pr = fixed(nom, hopper)
    warm = tl.solve_stance(pr)
    c, wall = solved("free-fixed", pr, warm, **OPT8)
    assert c.outcome is tl.ConstrainedOutcome.CONVERGED and c.success and c.code == 0
    assert c.message == (
        f"converged (IPOPT: Solve_Succeeded) at degree 8, limits tightened by {TIGHT0_TEXT}; "
        "active: none"
    )
    _check_closed_form(c, nom, 0.25, pr.weights)
    assert c.duration == 0.25
    assert c.cost == pytest.approx(jerk_cost(nom, 0.25, pr.weights), rel=1e-10)
    assert c.unconstrained_cost == warm.cost
    assert c.active == () == c.binding and c.active_mask == 0 == c.binding_mask
    exact = tl.feasibility(tl.closed_form_stance(nom, 0.25, hopper))
    assert c.feasibility.feasible and c.feasibility == tl.feasibility(c.trajectory)
    assert set(c.margins) == set(exact.margins)
    for k, v in exact.margins.items():
        assert c.margins[k] == pytest.approx(v, rel=1e-7, abs=1e-9), k
    assert c.max_violation == 0.0
    assert 0.0 <= c.bc_residual < 1e-12
    assert 0.0 <= c.dual_infeasibility < 1e-6
    assert c.iterations >= 1 and c.n_nodes == 9 and c.refinements == 0
    assert c.tightening == TIGHT0 and c.solver_status == "Solve_Succeeded"
    assert c.warm_start_status == tl.SolveStatus.CONVERGED
    assert 0.0 < c.solve_time <= wall
    assert isinstance(c.trajectory.backend, tl.ChebyshevBackend)
    assert c.trajectory.phase == "stance" and c.trajectory.duration == 0.25
    assert c.trajectory.backend.values.shape == (2, 9)


def test_warm_start_is_solved_with_the_warm_options(nom, hopper):
    pr = fixed(nom, hopper)
    warm = tl.solve_stance(pr)
    c, _ = solved("warm-inside", pr, None, **OPT8)
    assert c.success and c.unconstrained_cost == warm.cost
    assert c.warm_start_status == tl.SolveStatus.CONVERGED
    # A warm start that times out: the quintic seeds the solve, J0 is unknown.
    c, _ = solved("warm-timeout", pr, None, warm=tl.SolverOptions(time_limit=1e-9), **OPT8)
    assert c.warm_start_status == tl.SolveStatus.TIMEOUT
    assert math.isnan(c.unconstrained_cost) and c.success
    assert c.cost == pytest.approx(jerk_cost(nom, 0.25, pr.weights), rel=1e-10)
    _check_closed_form(c, nom, 0.25, pr.weights)


def test_nothing_binds_free_time_is_the_free_time_optimum(nom, hopper):
    pr = tl.StanceProblem(nom, hopper, tl.StanceCost(rho_u=0.0), dpsi0=0.7)
    lo, hi = window(hopper)
    W, rho_t = pr.weights, pr.rho_t
    r = minimize_scalar(
        lambda T: jerk_cost(nom, T, W) + rho_t * T,
        bounds=(lo, hi),
        method="bounded",
        options={"xatol": 1e-12},
    )
    c, _ = solved("free-free", pr, None, **OPT8)
    assert c.success and c.active == () and c.refinements == 0
    assert c.duration == pytest.approx(r.x, rel=1e-7)
    assert c.cost == pytest.approx(jerk_cost(nom, c.duration, W) + rho_t * c.duration, rel=1e-10)
    assert c.cost == pytest.approx(r.fun, rel=1e-10)
    _check_closed_form(c, nom, c.duration, W)
    # The body rate at touchdown is the problem's.
    assert c.trajectory("dpsi", 0.0)[0] == pytest.approx(0.7, abs=1e-12)
    assert c.trajectory("psi", 0.0)[0] == 0.0


def test_duration_limit_is_named_when_T_sits_on_the_window(nom, hopper):
    loose = replace(hopper, F_max=1e4, tau_max=1e3, mu=5.0)
    pr = tl.StanceProblem(nom, loose, tl.StanceCost(rho_u=0.0, rho_t=1e9))
    c, _ = solved("duration", pr, None, **OPT8)
    lo = window(hopper)[0]
    assert c.success and c.active == ("duration",) == c.binding
    assert c.active_mask == 64
    assert c.duration == pytest.approx(lo, abs=1e-7)
    assert c.message.endswith("; active: duration")
    assert c.max_violation == 0.0


# --- l ≥ l_min binds: a QP solved by its KKT system -------------------------------------------


def _leg_length_qp(boundary, T, W, bound, active):
    """min W/T⁵ ∫ l'''(s)² ds over degree-8 polynomials l(s) = Σ c_j s^j with the six
    boundary conditions and l(s_i) = bound at the ``active`` nodes: (c, multipliers)."""
    n = N8 + 1
    j = np.arange(n)
    f3 = j * (j - 1) * (j - 2)
    H = np.zeros((n, n))
    for a in range(3, n):
        for b in range(3, n):
            H[a, b] = f3[a] * f3[b] / (a + b - 5)
    Q = 2 * W / T**5 * H
    A = []
    for s0 in (0.0, 1.0):
        for r in range(3):
            A.append([math.perm(k, r) * s0 ** (k - r) if k >= r else 0.0 for k in range(n)])
    A = np.array(A)
    st, en = boundary.start, boundary.end
    rhs = np.r_[[st[0], T * st[2], T**2 * st[4], en[0], T * en[2], T**2 * en[4]]]
    G = cgl(N8)[active][:, None] ** j[None, :]
    bound = np.broadcast_to(bound, active.shape)
    m, q = A.shape[0], G.shape[0]
    K = np.block(
        [
            [Q, -A.T, -G.T],
            [A, np.zeros((m, m)), np.zeros((m, q))],
            [G, np.zeros((q, m)), np.zeros((q, q))],
        ]
    )
    sol = np.linalg.solve(K, np.r_[np.zeros(n), rhs, bound])
    return sol[:n], sol[n + m :], H


def test_leg_length_binding_is_the_kkt_point_of_the_qp(nom, hopper):
    pr = fixed(nom, hopper, l_min=0.30)
    c, _ = solved("l_min", pr, None, **OPT8)
    assert c.success and c.active == ("leg_length",) == c.binding
    assert c.active_mask == 16
    assert c.message == (
        f"converged (IPOPT: Solve_Succeeded) at degree 8, limits tightened by {TIGHT0_TEXT}; "
        "active: leg_length"
    )
    bound = 0.30 * (1 + 1e-4)
    l_nodes = c.trajectory.backend.values[0]
    active = np.flatnonzero(np.abs(l_nodes - bound) < 1e-6)
    assert active.size >= 1 and np.all((active > 0) & (active < N8))
    # IPOPT relaxes its bounds by 1e-8 (relative): the active nodes sit that close below.
    assert np.all(l_nodes[active] <= bound) and np.all(l_nodes[active] >= bound * (1 - 3e-8))
    W1, W2 = pr.weights
    coef, lam, H = _leg_length_qp(nom, 0.25, W1, l_nodes[active], active)
    # KKT: multipliers > 0 and every other node feasible, so this is the convex optimum.
    assert np.all(lam > 0)
    P = np.polynomial.Polynomial(coef)
    others = np.setdiff1d(np.arange(1, N8), active)
    assert np.all(P(cgl(N8)[others]) > bound)
    np.testing.assert_allclose(l_nodes, P(cgl(N8)), rtol=0, atol=1e-10)
    # At the bound itself, the QP's optimum is within the relaxation of the solver's.
    coef_b, lam_b, _ = _leg_length_qp(nom, 0.25, W1, bound, active)
    assert np.all(lam_b > 0)
    np.testing.assert_allclose(l_nodes, np.polynomial.Polynomial(coef_b)(cgl(N8)), atol=1e-8)
    # γ is its quintic; the cost is the QP's plus the quintic's.
    Pg = quintics(nom, 0.25)[1]
    np.testing.assert_allclose(c.trajectory.backend.values[1], Pg(cgl(N8) * 0.25), atol=1e-8)
    sq = (Pg.deriv(3) ** 2).integ()
    J = W1 / 0.25**5 * coef @ H @ coef + W2 * (sq(0.25) - sq(0.0))
    assert c.cost == pytest.approx(J, rel=1e-10)
    assert c.cost > jerk_cost(nom, 0.25, pr.weights)
    # The reported violation is the length rows' (in l0), within IPOPT's bound relaxation.
    viol = np.max((bound - l_nodes[1:-1]) / hopper.l0)
    assert c.max_violation == pytest.approx(max(viol, 0.0), abs=1e-12)
    assert 0.0 <= c.max_violation < 1e-7
    assert c.margins["leg_length"] >= 0.0


def test_reported_numbers_are_the_final_attempts(nom, hopper):
    """The solve's one NLP attempt, rerun alone: its iterate's J, boundary residual and row
    violations (from the physics above) and IPOPT's counts are what the result reports."""
    pr = fixed(nom, hopper, l_min=0.30)
    c, _ = solved("l_min", pr, None, **OPT8)
    s = C._Solve(pr, tl.ConstrainedOptions(**OPT8), tl.solve_stance(pr), math.inf)
    r = s._call(N8, dict(TIGHT0), s.x)
    assert r.status == c.solver_status == "Solve_Succeeded"
    assert c.iterations == r.iterations and c.dual_infeasibility == r.inf_du
    np.testing.assert_array_equal(c.trajectory.backend.values, r.x[: 2 * 9].reshape(2, 9))
    eq, rows, J = reference_rows(r.x, param_vector(pr, TIGHT0, 1.0), N8, False)
    assert c.cost == pytest.approx(J, rel=1e-12)
    # The largest equality residual: the boundary rows (exactly 0 here) and the rate
    # definitions D·Y_k = T·Y_{k+2}, which hold to round-off only.
    assert np.max(np.abs(eq[:12])) <= c.bc_residual < 1e-11
    assert np.max(np.abs(eq[12:])) < 1e-9 and c.bc_residual > 0
    p = pr.params
    mg = p.m * p.g
    F, tau = p.F_max * (1 - 1e-4) / mg, p.tau_max * (1 - 1e-4) / (mg * p.l0)
    lb = np.repeat([p.l_min * (1 + 1e-4) / p.l0, -F, -tau, 1e-4, 0.0, 0.0], INNER)
    ub = np.repeat([1.0, F, tau, np.inf, np.inf, np.inf], INNER)
    worst = np.max(np.maximum(lb - rows, rows - ub))
    assert worst > 0 and c.max_violation == pytest.approx(worst, rel=1e-9)


def test_a_failed_nlp_reports_its_own_dual_infeasibility(nom, hopper):
    pr = fixed(nom, hopper, l_min=0.30)
    c, _ = solved("max_iter1", pr, None, max_iter=1, **OPT8)
    s = C._Solve(pr, tl.ConstrainedOptions(max_iter=1, **OPT8), tl.solve_stance(pr), math.inf)
    r = s._call(N8, dict(TIGHT0), s.x)
    assert r.status == "Maximum_Iterations_Exceeded" and r.inf_du != r.inf_pr
    assert c.dual_infeasibility == r.inf_du


# --- refinement, the tightening cap, a failed dense check --------------------------------------


def test_a_failed_dense_check_is_refined_with_the_limit_tightened(nom, hopper):
    pr = fixed(nom, hopper, mu=0.05)
    first, _ = solved("mu05-8", pr, None, **OPT8)
    m8 = first.margins["friction"]
    assert first.outcome is tl.ConstrainedOutcome.FAILED and m8 < 0
    c, _ = solved("mu05-8-12", pr, None, degrees=(8, 12))
    tight = dict(TIGHT0, friction=0.03 + 2 * (-m8 / 0.05))
    assert c.success and c.refinements == 1 and c.n_nodes == 13
    assert c.tightening == pytest.approx(tight, rel=1e-9)
    assert c.active == ("friction",) and c.feasibility.feasible
    assert c.feasibility == tl.feasibility(c.trajectory)  # the default dense check
    assert c.message == (
        f"converged (IPOPT: Solve_Succeeded) at degree 12, limits tightened by "
        f"{describe(c.tightening)} after 1 refinement(s); active: friction"
    )
    assert "friction 0.041" in c.message
    assert c.iterations > first.iterations
    assert c.trajectory.backend.values.shape == (2, 13)
    assert c.cost >= jerk_cost(nom, 0.25, pr.weights)


def test_the_dense_check_failing_at_the_last_degree_is_a_failure(nom, hopper):
    pr = fixed(nom, hopper, mu=0.05)
    c, _ = solved("mu05-8-10", pr, None, degrees=(8, 10))
    m = c.margins
    worst = min(m, key=m.get)
    assert worst == "friction" and m[worst] < 0
    assert c.outcome is tl.ConstrainedOutcome.FAILED and c.code == 2
    assert c.message == (
        f"the dense feasibility check still fails after 1 refinement(s): friction margin "
        f"{m[worst]:.3g} with the limits tightened by {describe(c.tightening)}"
    )
    assert c.trajectory is None and math.isnan(c.cost)
    assert c.duration == 0.25 and not c.feasibility.feasible
    # Nothing touches its limit at the nodes of degree 10: the excess is between them.
    assert c.refinements == 1 and c.n_nodes == 11 and c.active == () and c.max_violation == 0
    assert c.solver_status == "Solve_Succeeded" and c.unconstrained_cost > 0


def test_a_tightening_past_the_cap_stops_the_refinement(nom, hopper):
    pr = fixed(nom, hopper, mu=0.03)
    c, _ = solved("mu03", pr, None, degrees=(8, 10))
    m = c.margins["friction"]
    assert 0.03 + 2 * (-m / 0.03) > 0.1  # the next tightening would pass the cap
    assert c.outcome is tl.ConstrainedOutcome.FAILED
    assert c.refinements == 0 and c.n_nodes == 9 and c.tightening == TIGHT0
    assert c.message == (
        f"the dense feasibility check still fails after 0 refinement(s): friction margin "
        f"{m:.3g} with the limits tightened by {TIGHT0_TEXT}"
    )


# --- failures are data ----------------------------------------------------------------------


def test_time_limit(nom, hopper):
    pr = fixed(nom, hopper)
    warm = tl.solve_stance(pr)
    c, _ = solved("timeout", pr, warm, time_limit=1e-9, **OPT8)
    assert c.outcome is tl.ConstrainedOutcome.FAILED
    assert c.message == "time limit of 1e-09 s passed (IPOPT: Maximum_WallTime_Exceeded)"
    assert_no_plan(c)
    assert c.solver_status == "Maximum_WallTime_Exceeded"
    assert (c.iterations, c.n_nodes, c.refinements) == (0, 9, 0)
    assert c.tightening == TIGHT0 and c.active == ()
    assert math.isnan(c.dual_infeasibility) and math.isnan(c.max_violation)
    assert c.unconstrained_cost == warm.cost
    assert c.warm_start_status == tl.SolveStatus.CONVERGED
    # The limit is printed with %g.
    c, _ = solved("timeout-g", pr, warm, time_limit=1.234567e-9, **OPT8)
    assert c.message == "time limit of 1.23457e-09 s passed (IPOPT: Maximum_WallTime_Exceeded)"


def test_timed_out_is_the_status_or_the_clock(nom, hopper):
    pr = fixed(nom, hopper)
    opts = tl.ConstrainedOptions(**OPT8)

    def attempt(status):
        return C._Attempt(status, np.zeros(1), None, 0, math.nan, math.nan)

    late = C._Solve(pr, opts, None, time.perf_counter() - 1.0)
    early = C._Solve(pr, opts, None, math.inf)
    assert late._timed_out(attempt("Solve_Succeeded"))
    assert late._timed_out(attempt("Maximum_WallTime_Exceeded"))
    assert early._timed_out(attempt("Maximum_WallTime_Exceeded"))
    assert not early._timed_out(attempt("Maximum_Iterations_Exceeded"))


def test_attribution_solves_have_their_own_iteration_limit(nom, hopper):
    pr = fixed(nom, hopper, F_max=30.0)
    s = C._Solve(pr, tl.ConstrainedOptions(max_iter=3, **OPT8), None, math.inf)
    r, total, sig = s._elastic(N8, s.x, ("leg_force",))  # up to 60 iterations
    assert r.status == "Solve_Succeeded" and r.iterations > 3
    assert total == float(np.sum(sig)) and total <= 1e-6
    assert sig.shape == (6 * INNER,) and s.iterations == r.iterations
    first = r.iterations
    r, total, sig = s._elastic(N8, s.x, ())  # phase 1 proper: options.max_iter
    assert r.status == "Maximum_Iterations_Exceeded" and r.iterations == 3
    assert total == math.inf and sig.shape == (6 * INNER,)
    assert s.iterations == first + 3


def test_restart_of_a_free_time_problem(nom, hopper):
    p = replace(hopper, mu=0.04)
    pr = tl.StanceProblem(nom, p, tl.StanceCost(rho_u=0.0))
    warm = tl.solve_stance(fixed(nom, p, T=0.15))
    c, _ = solved("restart-free", pr, warm, max_iter=12, **OPT8)
    # The NLP stops at 12 iterations, phase 1 finds a plan, the restart converges and the
    # dense check then fails (friction between the nodes).
    assert c.message.startswith(
        "the dense feasibility check still fails after 0 refinement(s): friction margin"
    )
    assert c.iterations > 12 + 1
    lo, hi = window(hopper)
    assert lo < c.duration < hi and c.active == ("friction",)


def test_leg_extension_is_named_apart_from_leg_length(hopper):
    b = tl.stance_boundary(tl.TouchdownState(0.3, -2.0, -0.5), hopper, tl.GaitTarget(dx=-2.0))
    pr = fixed(b, hopper, T=0.4, mu=500.0, tau_max=1e5, F_max=1e6)
    c, _ = solved("extension", pr, None, **OPT8)
    assert c.active == ("friction", "leg_extension") == c.binding
    assert c.active_mask == 2 + 32
    # l ≤ l0 holds at the nodes only: the dense check sees the leg slightly past l0.
    assert hopper.l0 <= c.feasibility.max_leg_length < 1.01 * hopper.l0


def test_restart_from_the_phase_one_point_that_fails(nom, hopper):
    pr = fixed(nom, hopper, mu=0.045)
    warm = tl.solve_stance(fixed(nom, replace(hopper, mu=0.045), T=0.15))
    c, _ = solved("restart-fail", pr, warm, max_iter=8, **OPT8)
    assert c.outcome is tl.ConstrainedOutcome.FAILED
    assert c.message == (
        f"IPOPT: Maximum_Iterations_Exceeded at degree 8 with the limits tightened by "
        f"{TIGHT0_TEXT}, although phase 1 found a plan at degree 8 that meets the true "
        "limits at the nodes"
    )
    assert_no_plan(c)
    assert c.solver_status == "Maximum_Iterations_Exceeded"
    # Three IPOPT runs: the NLP, phase 1 and the restart (8 iterations each at most).
    assert 8 + 1 + 8 <= c.iterations <= 24
    assert (c.n_nodes, c.refinements, c.tightening) == (9, 0, TIGHT0)
    assert c.unconstrained_cost == warm.cost and c.dual_infeasibility > 0


def test_restart_from_the_phase_one_point_that_converges(nom, hopper):
    pr = fixed(nom, hopper, mu=0.045)
    warm = tl.solve_stance(fixed(nom, replace(hopper, mu=0.045), T=0.4))
    c, _ = solved("restart-ok", pr, warm, max_iter=10, **OPT8)
    assert c.success and c.active == ("friction",)
    assert c.iterations > 10 + 1  # the failed NLP, phase 1 and the restart
    reference, _ = solved("mu045", pr, None, **OPT8)  # from the unconstrained optimum
    assert reference.success
    assert c.cost == pytest.approx(reference.cost, rel=1e-8)
    assert c.duration == 0.25


def test_phase_one_that_does_not_converge(nom, hopper):
    pr = fixed(nom, hopper, l_min=0.30)
    c, _ = solved("max_iter1", pr, None, max_iter=1, **OPT8)
    assert c.outcome is tl.ConstrainedOutcome.FAILED
    assert c.message == (
        "IPOPT: Maximum_Iterations_Exceeded; phase 1 did not converge either "
        "(Maximum_Iterations_Exceeded)"
    )
    assert_no_plan(c)
    assert c.solver_status == "Maximum_Iterations_Exceeded"
    assert (c.n_nodes, c.refinements, c.tightening, c.active) == (9, 0, TIGHT0, ())
    assert c.dual_infeasibility > 0 and c.unconstrained_cost > 0
    # One iteration of the NLP and one of phase 1: "over all attempts (phase 1 included)".
    assert c.iterations == 2


class _Raising:
    """A backend whose ``flat`` raises: the seed from it fails inside the solve."""

    def __init__(self, exc):
        self.exc = exc

    def flat(self, s):
        raise self.exc

    def attitude(self, s):
        raise self.exc


@pytest.mark.parametrize(
    "exc",
    [
        RuntimeError("boom"),
        ValueError("bad value"),
        ZeroDivisionError("by zero"),
        np.linalg.LinAlgError("singular"),
    ],
    ids=lambda e: type(e).__name__,
)
def test_an_exception_inside_the_solve_is_a_failed_outcome(nom, hopper, exc):
    pr = fixed(nom, hopper)
    traj = tl.Trajectory(_Raising(exc), 0.25, hopper, "stance")
    warm = tl.StanceSolution(tl.SolveStatus.CONVERGED, "", cost=1.0, duration=0.25, trajectory=traj)
    t0 = time.perf_counter()
    c = tl.solve_constrained(pr, tl.ConstrainedOptions(**OPT8), warm_start=warm)
    wall = time.perf_counter() - t0
    assert c.outcome is tl.ConstrainedOutcome.FAILED
    assert c.message == f"{type(exc).__name__}: {exc}"
    assert_no_plan(c)
    assert math.isnan(c.unconstrained_cost) and c.iterations == 0 and c.tightening == {}
    assert c.warm_start_status == tl.SolveStatus.CONVERGED
    assert 0.0 < c.solve_time <= wall


def test_attitude_targets_are_refused(nom, hopper):
    target = tl.AttitudeTarget(0.1, 0.0)
    with pytest.raises(tl.ParameterError) as e:
        tl.solve_constrained(tl.StanceProblem(nom, hopper, attitude=target))
    assert_error(e, "problem.attitude", target, "is not supported by the constrained solver")


def test_missing_casadi_is_named_before_anything_else(monkeypatch, nom, hopper):
    monkeypatch.setitem(sys.modules, "casadi", None)  # import casadi now raises ImportError
    with_target = tl.StanceProblem(nom, hopper, attitude=tl.AttitudeTarget(0.1, 0.0))
    for pr in (with_target, fixed(nom, hopper)):
        with pytest.raises(tl.MissingExtraError) as e:
            tl.solve_constrained(pr)
        assert str(e.value) == (
            "the constrained stance solver needs CasADi, which is not installed: "
            "pip install 'hopper-trajlib[constrained]' (CasADi with IPOPT)"
        )
        assert isinstance(e.value.__cause__, ImportError)


# --- no plan exists -----------------------------------------------------------------------------


def _impulse_ratio(boundary, params, T):
    """|Δẋ| / (Δẏ + g·T) with the same floating-point operations as the margin's."""
    _, _, dx0, dy0 = polar_to_cartesian(*boundary.start[:4])
    _, _, dx1, dy1 = polar_to_cartesian(*boundary.end[:4])
    return float(abs(dx1 - dx0) / (dy1 - dy0 + params.g * T))


def test_friction_impulse_proof_is_the_infeasible_outcome(skew, hopper):
    ratio = _impulse_ratio(skew, hopper, 0.25)
    mu = float(np.nextafter(ratio, 0))  # one step below the ratio: the proof holds
    pr = fixed(skew, hopper, mu=mu)
    margin = tl.planning.friction_impulse_margin(pr)
    assert margin < 0 and margin == pytest.approx(mu - ratio, abs=1e-17)
    warm = tl.solve_stance(pr)
    c, wall = solved("proof", pr, warm, **OPT8)
    assert c.outcome is tl.ConstrainedOutcome.INFEASIBLE and c.code == 1
    assert c.message == (
        "infeasible: the horizontal momentum change needs more friction than the cone "
        f"allows for any admissible T (friction impulse margin {margin:.3g})"
    )
    assert c.active == ("friction",) == c.binding and c.binding_mask == 2
    assert_no_plan(c)
    assert c.unconstrained_cost == warm.cost
    assert (c.iterations, c.n_nodes, c.refinements, c.tightening, c.solver_status) == (
        0,
        0,
        0,
        {},
        "",
    )
    assert math.isnan(c.max_violation) and math.isnan(c.dual_infeasibility)
    assert c.warm_start_status == tl.SolveStatus.CONVERGED
    assert 0.0 < c.solve_time <= wall


def test_friction_impulse_margin_of_zero_is_left_to_the_solver(skew, hopper):
    ratio = _impulse_ratio(skew, hopper, 0.25)
    pr = fixed(skew, hopper, mu=ratio)
    assert tl.planning.friction_impulse_margin(pr) == 0.0
    c, _ = solved("proof-edge", pr, None, **OPT8)
    assert "phase-1" in c.message and "horizontal momentum" not in c.message
    assert c.iterations > 0 and c.n_nodes == 9


def _phase_one_total(c):
    head = "infeasible (IPOPT: Infeasible_Problem_Detected; phase-1 minimum violation "
    assert c.message.startswith(head)
    total, rest = c.message[len(head) :].split(" at degree ", 1)
    return float(total), rest


@pytest.mark.parametrize(
    ("limits", "binding", "how"),
    [
        ({"F_max": 30.0}, ("leg_force",), "relaxing it alone restores a feasible plan"),
        ({"tau_max": 0.01}, ("hip_torque",), "relaxing it alone restores a feasible plan"),
        (
            {"l_min": 0.42, "F_max": 40.0},
            ("leg_length", "leg_force"),
            "relaxing any one of them alone restores a feasible plan",
        ),
        (
            {"F_max": 30.0, "tau_max": 0.01},
            ("leg_force", "hip_torque"),
            "no single limit's removal restores a feasible plan",
        ),
    ],
    ids=["leg_force", "hip_torque", "either", "neither"],
)
def test_phase_one_infeasible_outcome(nom, hopper, limits, binding, how):
    pr = fixed(nom, hopper, **limits)
    warm = tl.solve_stance(pr)
    c, _ = solved(("phase1", *limits.items()), pr, warm, **OPT8)
    assert c.outcome is tl.ConstrainedOutcome.INFEASIBLE, c.message
    total, rest = _phase_one_total(c)
    assert rest == f"8): binding {', '.join(binding)} ({how})"
    assert c.binding == binding == c.active
    assert c.binding_mask == sum(1 << FAMILIES.index(b) for b in binding)
    # The largest slack, below their sum: the violation is spread over several rows.
    assert 0.0 < c.max_violation < 0.99 * total
    assert total > 1e-6
    assert_no_plan(c)
    assert c.solver_status == "Infeasible_Problem_Detected"
    assert (c.n_nodes, c.refinements, c.tightening) == (9, 0, TIGHT0)
    # The iterations of the NLP, of phase 1 and of the six drop-one solves (≥ 1 each).
    s = C._Solve(pr, tl.ConstrainedOptions(**OPT8), warm, math.inf)
    nlp = s._call(N8, dict(TIGHT0), s.x)
    assert nlp.status == c.solver_status
    assert c.iterations >= nlp.iterations + 7
    # Phase 1 from the failed NLP's point, rerun: its minimum (3 digits) and largest slack.
    r, phase1, sig = s._elastic(N8, nlp.x, ())
    assert r.status == "Solve_Succeeded"
    assert f"minimum violation {phase1:.3g} at degree" in c.message
    assert c.max_violation == float(np.max(sig))
    assert c.iterations >= nlp.iterations + r.iterations + 6
    assert c.unconstrained_cost == warm.cost
    assert c.warm_start_status == tl.SolveStatus.CONVERGED


def test_phase_one_free_time_infeasible(nom, hopper):
    pr = tl.StanceProblem(nom, replace(hopper, F_max=10.0), tl.StanceCost(rho_u=0.0))
    c, _ = solved("phase1-free", pr, None, **OPT8)
    assert c.outcome is tl.ConstrainedOutcome.INFEASIBLE, c.message
    assert c.binding == ("leg_force",)
    total, rest = _phase_one_total(c)
    assert rest == "8): binding leg_force (relaxing it alone restores a feasible plan)"
    assert 0.0 < c.max_violation < 0.99 * total


def test_attribution_by_slack_when_no_single_family_restores(nom, hopper):
    """With no family alone to blame, the families carrying slack are named, largest first;
    a slack sum of exactly INFEASIBLE_TOL does not count, and the length slack goes to
    l ≤ l0 when the point lies above l0 somewhere."""
    pr = fixed(nom, hopper, F_max=30.0, tau_max=0.01)
    s = C._Solve(pr, tl.ConstrainedOptions(**OPT8), None, math.inf)
    x = s.x.copy()
    sig = np.zeros(6 * INNER)
    sig[0], sig[1] = 0.2, 0.15  # leg length: 0.35 in all, its largest row below 0.3
    sig[2 * INNER + 1] = 0.3  # hip torque
    sig[4 * INNER] = 1e-6  # friction: exactly the tolerance
    sig[INNER + 2] = 1e-6 + 1e-12  # leg force: just above it
    sig[3 * INNER] = 0.0  # normal force: none
    names, how = s._attribute(N8, x, sig)
    assert names == ("leg_length", "hip_torque", "leg_force")
    assert how == "no single limit's removal restores a feasible plan"
    assert s.iterations > 0
    x[3] = hopper.l0 * 1.01  # above l0 at an interior node
    names, _ = s._attribute(N8, x, sig)
    assert names == ("leg_extension", "hip_torque", "leg_force")


def test_attribution_cut_by_the_time_limit_claims_nothing(nom, hopper):
    """Past the deadline the drop-one solves do not run: that is no evidence that no single
    limit's removal restores a plan (here relaxing F_max alone does)."""
    pr = fixed(nom, hopper, F_max=30.0)
    s = C._Solve(pr, tl.ConstrainedOptions(**OPT8), None, math.inf)
    sig = np.zeros(6 * INNER)
    sig[INNER + 3] = 0.5  # leg force
    restored = (("leg_force",), "relaxing it alone restores a feasible plan")
    assert s._attribute(N8, s.x, sig) == restored
    s.deadline = time.perf_counter() - 1.0
    assert s._attribute(N8, s.x, sig) == (
        ("leg_force",),
        "the time limit passed before each limit was relaxed alone",
    )
