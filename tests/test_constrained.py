"""The constrained stance solve: agreement where nothing binds, limits met where they do,
costs against an independent transcription, and the three outcomes."""

import sys
from dataclasses import FrozenInstanceError, replace
from functools import lru_cache

import numpy as np
import pytest

import trajlib as tl
from trajlib.planning import friction_impulse_margin

casadi = pytest.importorskip(
    "casadi", reason="the constrained solver needs the `constrained` extra (CasADi)"
)

from jobs.grid import load_spec  # noqa: E402

REF_INTERVALS = 160  # intervals of the reference's uniform mesh
REF_COST_RATIO = 1.05  # acceptance: constrained cost at most 5 % above the reference
# Grid points of the `large` preset (gamma, dx, dl, gait_dx) whose unconstrained plan
# fails the friction check (bench/constrained_grid.py).
FRICTION_POINTS = [
    (0.04, 0.55, -2.5125, 0.5),
    (0.05, 0.4375, -2.7, 0.5),
    (0.06, 0.5125, -2.2, 0.5),
    (0.13, 0.25, -2.6375, 0.3),
    (0.14, 0.325, -2.2625, 0.3),
    (0.12, 0.2875, -2.325, 0.4),
]
BASE_POINT = (0.1, 0.25, -2.45, 0.5)
# Limits that bind at BASE_POINT (each far from the default hopper's).
LIMIT_CASES = [
    {"mu": 0.1},
    {"tau_max": 1.0},
    {"F_max": 30.0},
    {"l_min": 0.40},
]


@lru_cache(maxsize=1)
def _large():
    return load_spec("large")


def _problem(point, **limits):
    pr = _large().problem(np.asarray(point))
    return replace(pr, params=replace(pr.params, **limits)) if limits else pr


# --- an independent reference: piecewise-constant jerk on a uniform mesh ------------------


@lru_cache(maxsize=2)
def _reference_solver(M: int):
    """Zero-order-hold transcription: states at M+1 uniform times, one jerk per interval.

    The triple integrator is propagated exactly over each interval; the effort term is
    integrated by the trapezoid rule; the limits hold at the mesh points. Nothing is shared
    with trajlib's spectral transcription but the physics.
    """
    ca = casadi
    Y = ca.SX.sym("Y", 6, M + 1)
    w = ca.SX.sym("w", 2, M)
    T = ca.SX.sym("T")
    p = ca.SX.sym("p", 12 + 11)  # start, end, m, k, c, l0, g, mu, W1, W2, rho_u, rho_t, scale
    m, k, c, l0, g, mu, W1, W2, rho_u, rho_t, scale = (p[12 + i] for i in range(11))
    h = T / M
    eq = [Y[:, 0] - p[0:6], Y[:, M] - p[6:12]]
    for j in range(M):
        y, v, a = Y[0:2, j], Y[2:4, j], Y[4:6, j]
        nxt = ca.vertcat(
            y + h * v + h**2 / 2 * a + h**3 / 6 * w[:, j],
            v + h * a + h**2 / 2 * w[:, j],
            a + h * w[:, j],
        )
        eq.append(Y[:, j + 1] - nxt)
    l, gam, dl, dgam, ddl, ddgam = (Y[i, :].T for i in range(6))
    u1 = ddl - l * dgam**2 + g * ca.cos(gam)
    u2 = l**2 * ddgam + 2 * l * dl * dgam - g * l * ca.sin(gam)
    ft = u2 / l
    normal = u1 * ca.cos(gam) - ft * ca.sin(gam)
    tangential = -u1 * ca.sin(gam) - ft * ca.cos(gam)
    inner = slice(1, M)
    ineq = ca.vertcat(
        l[inner],
        m * u1[inner],
        m * u2[inner],
        normal[inner],
        mu * normal[inner] - tangential[inner],
        mu * normal[inner] + tangential[inner],
    )
    e = (u1 - k / m * (l0 - l) + c / m * dl) ** 2 + (u2 / l0) ** 2
    trap = h * (ca.sum1(e) - (e[0] + e[M]) / 2)
    J = h * ca.sum2(W1 * w[0, :] ** 2 + W2 * w[1, :] ** 2) + rho_u * trap + rho_t * T
    x = ca.vertcat(ca.vec(Y), ca.vec(w), T)
    nlp = {"x": x, "p": p, "f": J / scale, "g": ca.vertcat(*eq, ineq)}
    opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-9}
    cost = ca.Function("ref_cost", [x, p], [J])
    return ca.nlpsol("reference", "ipopt", nlp, opts), cost


def reference_cost(pr: tl.StanceProblem, seed: tl.ConstrainedSolution, M=REF_INTERVALS):
    """J of the reference transcription at the problem's true limits, m²/s⁵."""
    solver, cost = _reference_solver(M)
    P = pr.params
    t = np.linspace(0.0, seed.duration, M + 1)
    d = seed.trajectory.flat(t)  # (2, 4, M+1)
    Y0 = np.concatenate([d[:, 0], d[:, 1], d[:, 2]])
    w0 = (d[:, 3, 1:] + d[:, 3, :-1]) / 2
    x0 = np.concatenate([Y0.ravel(order="F"), w0.ravel(order="F"), [seed.duration]])
    par = np.concatenate(
        [
            pr.boundary.start,
            pr.boundary.end,
            [P.m, P.k, P.c, P.l0, P.g, P.mu, *pr.weights, pr.cost.rho_u, pr.rho_t, seed.cost],
        ]
    )
    n = M - 1
    lbg = np.concatenate(
        [
            np.zeros(12 + 6 * M),
            np.repeat([P.l_min, -P.F_max, -P.tau_max, 0.0, 0.0, 0.0], n),
        ]
    )
    ubg = np.concatenate(
        [np.zeros(12 + 6 * M), np.repeat([P.l0, P.F_max, P.tau_max, np.inf, np.inf, np.inf], n)]
    )
    window = np.array(tl.T_WINDOW) * P.stance_half_period
    lbx = np.full(x0.size, -np.inf)
    ubx = np.full(x0.size, np.inf)
    lbx[-1], ubx[-1] = window
    r = solver(x0=x0, p=par, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    status = solver.stats()["return_status"]
    assert status in ("Solve_Succeeded", "Solved_To_Acceptable_Level"), status
    return float(cost(r["x"], par))


# --- nothing binds: the indirect solution --------------------------------------------------


@pytest.mark.parametrize("T", [None, 0.25])
def test_agrees_with_unconstrained_where_no_limit_binds(params, nominal, T):
    pr = tl.StanceProblem(nominal, params, tl.StanceCost(rho_u=1e4), T=T)
    u = tl.solve_stance(pr, tl.SolverOptions(tol=1e-8))
    assert u.success, u.message
    c = tl.solve_constrained(pr, warm_start=u)
    assert c.outcome == tl.ConstrainedOutcome.CONVERGED, c.message
    assert c.active == () and c.active_mask == 0
    assert c.duration == pytest.approx(u.duration, rel=1e-6)
    assert c.cost == pytest.approx(u.cost, rel=1e-8)
    t = np.linspace(0.0, u.duration, 401)
    fu, fc = u.trajectory.flat(t), c.trajectory.flat(t)
    # The flat outputs and their rates to 1e-6 (measured ≤ 1e-8); the accelerations, which
    # a degree-28 polynomial carries less accurately, to 1e-5 (measured 4e-6).
    for order, tol in ((0, 1e-6), (1, 1e-6), (2, 1e-5)):
        scale = 1 + np.max(np.abs(fu[:, order]), axis=1)
        err = np.max(np.abs(fc[:, order] - fu[:, order]), axis=1) / scale
        assert np.all(err < tol), (order, err)
    assert c.feasibility.feasible and c.refinements == 0


# --- limits bind: feasible, at least the unconstrained cost, near the reference ------------


BINDING = [(pt, {}) for pt in FRICTION_POINTS] + [(BASE_POINT, lim) for lim in LIMIT_CASES]


@pytest.mark.parametrize(("point", "limits"), BINDING)
def test_binding_limits_are_met_at_near_reference_cost(point, limits):
    pr = _problem(point, **limits)
    before = tl.solve_stance(pr)
    assert before.success, before.message
    c = tl.solve_constrained(pr, warm_start=before)
    assert c.outcome == tl.ConstrainedOutcome.CONVERGED, c.message
    assert c.active, "a limit should bind here"
    rep = tl.feasibility(c.trajectory)  # the dense check, run again independently
    assert rep.feasible and all(v >= 0 for v in rep.margins.values()), rep.margins
    assert c.cost >= before.cost * (1 - 1e-9)
    ref = reference_cost(pr, c)
    assert ref >= before.cost * (1 - 1e-6)  # the reference is a constrained optimum too
    assert c.cost <= REF_COST_RATIO * ref, (c.cost, ref)
    assert c.cost == pytest.approx(ref, rel=0.015)  # in fact within 1 % (docs/solver.md)


# --- no plan exists ---------------------------------------------------------------------------


def test_friction_impulse_proves_infeasibility():
    pr = _problem(BASE_POINT, mu=0.01)
    assert friction_impulse_margin(pr) < 0
    c = tl.solve_constrained(pr)
    assert c.outcome == tl.ConstrainedOutcome.INFEASIBLE and c.code == 1
    assert c.binding == ("friction",) and c.binding_mask == 1 << tl.CONSTRAINT_NAMES.index(
        "friction"
    )
    assert c.trajectory is None and np.isnan(c.cost) and "friction" in c.message


def test_tiny_hip_torque_is_reported_infeasible_by_phase_one():
    pr = _problem(BASE_POINT, tau_max=0.01)
    assert friction_impulse_margin(pr) > 0  # not the momentum proof: the solver decides
    c = tl.solve_constrained(pr)
    assert c.outcome == tl.ConstrainedOutcome.INFEASIBLE, c.message
    assert c.binding == ("hip_torque",)
    assert "phase-1" in c.message and "hip_torque" in c.message
    assert c.trajectory is None and c.max_violation > 0


# --- failures are data ------------------------------------------------------------------------


def test_time_limit_is_a_failed_outcome(params, nominal):
    pr = tl.StanceProblem(nominal, params, tl.StanceCost(rho_u=1e4))
    u = tl.solve_stance(pr)
    opts = tl.ConstrainedOptions(time_limit=1e-9)
    c = tl.solve_constrained(pr, opts, warm_start=u)
    assert c.outcome == tl.ConstrainedOutcome.FAILED and c.code == 2
    assert "time limit" in c.message and c.trajectory is None


def test_result_is_frozen_and_validated(params, nominal):
    c = tl.solve_constrained(tl.StanceProblem(nominal, params))
    with pytest.raises(FrozenInstanceError):
        c.cost = 0.0
    with pytest.raises(tl.ParameterError, match="active"):
        tl.ConstrainedSolution(tl.ConstrainedOutcome.FAILED, "x", active=("slip",))
    with pytest.raises(tl.ParameterError, match="trajectory"):
        tl.ConstrainedSolution(tl.ConstrainedOutcome.CONVERGED, "x")
    with pytest.raises(tl.ParameterError, match="degrees"):
        tl.ConstrainedOptions(degrees=())
    with pytest.raises(tl.ParameterError, match="attitude"):
        tl.solve_constrained(
            tl.StanceProblem(nominal, params, attitude=tl.AttitudeTarget(0.0, 0.0))
        )


def test_missing_casadi_names_the_extra(monkeypatch, params, nominal):
    monkeypatch.setitem(sys.modules, "casadi", None)  # import casadi now raises ImportError
    with pytest.raises(tl.MissingExtraError, match=r"hopper-trajlib\[constrained\]"):
        tl.solve_constrained(tl.StanceProblem(nominal, params))


def test_chebyshev_backend_reproduces_a_quintic(params, nominal):
    # The closed-form quintic is a polynomial: the CGL backend must match it to round-off.
    T = 0.25
    exact = tl.closed_form_stance(nominal, T, params)
    s = tl.planning.cgl_nodes(28)
    values = exact.backend.flat(s)[:, 0]
    backend = tl.ChebyshevBackend(values, T, params)
    x = np.linspace(0.0, 1.0, 37)
    # Round-off of the third spectral derivative grows as N⁶·ε (~1e-7 of the values).
    np.testing.assert_allclose(backend.flat(x), exact.backend.flat(x), rtol=1e-8, atol=1e-7)
