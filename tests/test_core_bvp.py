"""Free time, effort weighting, solver agreement, failures as data, bad input."""

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import brentq

import trajlib as tl
from trajlib.planning import min_jerk_cost

NOTES_BC = tl.StanceBoundary(
    np.array([1, 0.2, -1, 0, 0, 0.0]), np.array([1, -0.2, 1, 0, 0, 0.0]), "paper"
)
# A softer spring puts the free-time window (multiples of π√(m/k)) around 0.2–1.6 s.
UNIT_LEG = tl.HopperParams(l0=1.0, l_min=0.25, k=25.0)


def test_paper_free_time_problem_has_no_finite_optimum(params, nominal):
    # −dJ*/dT > 0 everywhere: H(T) = 0 has no solution with ρ_t = ρ_u = 0.
    T = np.geomspace(0.05, 1e3, 400)
    J = min_jerk_cost(nominal, T, (1.0, params.l0**2))
    assert np.all(np.diff(J) < 0)
    with pytest.raises(tl.IllPosedProblemError, match="cost.rho_t"):
        tl.StanceProblem(nominal, params, tl.StanceCost(rho_t=0.0))


@pytest.mark.parametrize(("rho_t", "T_notes"), [(1e2, 1.43), (1e4, 0.63), (1e6, 0.29)])
def test_time_cost_gives_analytic_free_time(rho_t, T_notes):
    # Independent reference: 144/T⁴ + 576/T⁶ = ρ_t (NOTES.md).
    T_ref = brentq(lambda T: 144 / T**4 + 576 / T**6 - rho_t, 0.01, 100, xtol=1e-14)
    assert T_ref == pytest.approx(T_notes, abs=0.005)
    pr = tl.StanceProblem(NOTES_BC, UNIT_LEG, tl.StanceCost(rho_t=rho_t))
    assert tl.optimal_free_time(NOTES_BC, rho_t, pr.weights) == pytest.approx(T_ref, rel=1e-9)
    for method in ("collocation", "solve_bvp"):
        # Seed away from the optimum so the solver has to find T*.
        seed = tl.solve_stance(replace(pr, T=0.5 * T_ref), tl.SolverOptions(method=method))
        sol = tl.solve_stance(pr, tl.SolverOptions(tol=1e-8, method=method), warm_start=seed)
        assert sol.success, sol.message
        assert sol.method == method and sol.seed == "warm"  # no silent fallback or restart
        assert sol.duration == pytest.approx(T_ref, rel=1e-6)


def test_default_time_cost_lands_on_nominal_stance_time(params, nominal):
    rho = tl.default_rho_t(params)
    assert 2e5 < rho < 6e5  # about 4e5 (NOTES.md), 3.4e5 with W = diag(1, l0²)
    sol = tl.solve_stance(tl.StanceProblem(nominal, params))
    assert sol.success and sol.branch == "primary"
    assert sol.duration == pytest.approx(tl.nominal_stance_time(params), rel=1e-6)
    assert tl.nominal_stance_time(params) == pytest.approx(0.2638, abs=5e-4)


def _effort_integral(traj, n=2001):
    t = traj.uniform_times(n)
    Y = np.concatenate([traj.flat(t)[:, k] for k in range(3)])
    e = tl.effort(Y, traj.params)
    return float(np.sum((e[1:] + e[:-1]) / 2 * np.diff(t)))


def test_effort_weight_lowers_effort(params, nominal):
    T = 0.26
    plain = tl.solve_stance(tl.StanceProblem(nominal, params, T=T))
    weighted = tl.solve_stance(tl.StanceProblem(nominal, params, tl.StanceCost(rho_u=1e4), T=T))
    assert plain.success and weighted.success
    e0, e1 = _effort_integral(plain.trajectory), _effort_integral(weighted.trajectory)
    assert e1 < 0.8 * e0
    # And its jerk cost rises: the trade is real, not a bug in either.
    assert weighted.cost > plain.cost


@pytest.mark.parametrize("T", [None, 0.26])
def test_collocation_agrees_with_solve_bvp(params, nominal, T):
    pr = tl.StanceProblem(nominal, params, tl.StanceCost(rho_u=1e4), T=T)
    a = tl.solve_stance(pr, tl.SolverOptions(tol=1e-8))
    b = tl.solve_stance(pr, tl.SolverOptions(tol=1e-6, method="solve_bvp", max_nodes=20000))
    assert a.success and b.success, (a.message, b.message)
    assert a.duration == pytest.approx(b.duration, rel=1e-8)
    assert a.cost == pytest.approx(b.cost, rel=1e-8)
    t = np.linspace(0, a.duration, 101)
    fa, fb = a.trajectory.flat(t), b.trajectory.flat(t)
    for k in range(3):
        scale = np.max(np.abs(fb[:, k]), axis=1, keepdims=True)
        assert np.max(np.abs(fa[:, k] - fb[:, k]) / scale) < 1e-7


def test_warm_start_converges_faster(params, nominal):
    pr = tl.StanceProblem(nominal, params, tl.StanceCost(rho_u=1e4))
    cold = tl.solve_stance(pr)
    td = tl.TouchdownState(gamma=0.1, dx=0.45, dy=-2.5)
    near = replace(pr, boundary=tl.stance_boundary(td, params))
    warm = tl.solve_stance(near, warm_start=cold)
    fresh = tl.solve_stance(near)
    assert warm.success and fresh.success
    assert warm.iterations < fresh.iterations
    assert (warm.seed, fresh.seed) == ("warm", "exact")
    assert warm.method == fresh.method == "collocation"
    assert warm.duration == pytest.approx(fresh.duration, rel=1e-7)


def test_time_limit_becomes_a_failed_status(params, nominal):
    pr = tl.StanceProblem(nominal, params, tl.StanceCost(rho_u=1e4))
    for method in ("collocation", "solve_bvp"):
        sol = tl.solve_stance(pr, tl.SolverOptions(time_limit=1e-6, method=method))
        assert sol.status == tl.SolveStatus.TIMEOUT
        assert not sol.success and sol.trajectory is None and math.isnan(sol.cost)


def test_unconverged_solution_is_never_returned_as_valid(params, nominal):
    pr = tl.StanceProblem(nominal, params, tl.StanceCost(rho_u=1e4))
    sol = tl.solve_stance(pr, tl.SolverOptions(method="solve_bvp", max_nodes=10, tol=1e-10))
    assert sol.status == tl.SolveStatus.MAX_NODES
    assert sol.trajectory is None and math.isnan(sol.cost)


def test_outside_window_branch_is_flagged(params, nominal):
    # ρ_t = 1e3 gives T* ≈ 1.7 s (NOTES.md), far outside the window: not a valid stance.
    pr = tl.StanceProblem(nominal, params, tl.StanceCost(rho_t=1e3))
    sol = tl.solve_stance(pr)
    assert sol.status == tl.SolveStatus.OUTSIDE_WINDOW
    assert sol.branch == "outside-window" and sol.trajectory is None
    assert sol.duration > tl.T_WINDOW[1] * params.stance_half_period


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: tl.HopperParams(m=float("nan")), "`m`"),
        (lambda: tl.HopperParams(m=-1.0), "`m`"),
        (lambda: tl.HopperParams(l_min=0.6), "`l_min`"),
        (lambda: tl.StanceCost(rho_u=-1.0), "cost.rho_u"),
        (lambda: tl.TouchdownState(gamma=float("nan"), dx=0.4, dy=-2.0), "touchdown.gamma"),
        (lambda: tl.TouchdownState(gamma=0.1, dx=0.4, dy=1.0), "touchdown.dy"),
        (
            lambda: tl.stance_boundary(
                tl.TouchdownState(0.1, 0.4, -2.0), tl.HopperParams(), convention="mirror"
            ),
            "convention",
        ),
        (lambda: tl.SolverOptions(method="shooting"), "options.method"),
        (lambda: tl.SolverOptions(tol=float("inf")), "options.tol"),
        (lambda: tl.SolverOptions(max_nodes="abc"), "options.max_nodes"),
    ],
)
def test_bad_input_names_the_field(build, field):
    with pytest.raises(tl.ParameterError, match=field.replace("`", "")) as info:
        build()
    assert isinstance(info.value, ValueError)


def test_leg_length_outside_range_is_rejected(params, nominal):
    for l in (0.0, -0.1, params.l0 * 1.01):
        start = nominal.start.copy()
        start[0] = l
        b = tl.StanceBoundary(start, nominal.end, "consistent")
        with pytest.raises(tl.ParameterError, match=r"boundary.start\[l\]"):
            tl.StanceProblem(b, params, T=0.2)
    with pytest.raises(tl.ParameterError, match="boundary.start"):
        tl.StanceBoundary(np.full(6, np.nan), nominal.end, "consistent")
