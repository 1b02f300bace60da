"""A library entry's inputs (trajlib.library.inputs) against the contact kinematics written out.

With x = −l sin γ, y = l cos γ and the foot pinned, a CoM velocity (ẋ, ẏ) at l = l0 gives
l̇ = −ẋ sin γ + ẏ cos γ and l γ̇ = −(ẋ cos γ + ẏ sin γ); with F = τ = 0 the CoM falls
freely, so l̈ = l γ̇² − g cos γ and l γ̈ = g sin γ − 2 l̇ γ̇. At liftoff the CoM leaves at
the gait target's speed, rising to its apex: ẏ = √(2 g (apex − l0 cos γ_lo)), with
γ_lo = −γ_td + δ. Each test below writes these out and compares.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import trajlib as tl
from trajlib.library.inputs import (
    STANCE_INPUTS,
    boundary_arrays_from_inputs,
    problem_from_inputs,
    solver_options,
    touchdown_dy,
    with_defaults,
)
from trajlib.model.errors import ParameterError
from trajlib.planning.stance_problem import AttitudeTarget, SolverOptions


def contact_state(gamma, dx, dy, p):
    """[l, γ, l̇, γ̇, l̈, γ̈] at l = l0 of a CoM velocity, with F = τ = 0, written out."""
    l = p.l0
    dl = -dx * math.sin(gamma) + dy * math.cos(gamma)
    dg = -(dx * math.cos(gamma) + dy * math.sin(gamma)) / l
    ddl = l * dg**2 - p.g * math.cos(gamma)
    ddg = (p.g * math.sin(gamma) - 2 * dl * dg) / l
    return np.array([l, gamma, dl, dg, ddl, ddg])


def liftoff_state(gamma_lo, gait_dx, gait_apex, p):
    dy = math.sqrt(2 * p.g * (gait_apex - p.l0 * math.cos(gamma_lo)))
    return contact_state(gamma_lo, gait_dx, dy, p)


# (γ, ẋ, l̇) touchdown inputs: the nominal one, a backward lean, a slow steep one
TOUCHDOWNS = [(0.09, 0.4, -2.45), (-0.05, 0.1, -2.2), (0.2, 0.9, -1.8)]


@pytest.mark.parametrize("gamma, dx, dl", TOUCHDOWNS)
def test_touchdown_dy_from_the_leg_rate_is_the_contact_kinematics(gamma, dx, dl):
    dy = touchdown_dy({"gamma": gamma, "dx": dx, "dl": dl})
    assert dy == pytest.approx((dl + dx * math.sin(gamma)) / math.cos(gamma), rel=1e-14)
    # and back: the leg rate of that CoM velocity is the one given
    assert -dx * math.sin(gamma) + dy * math.cos(gamma) == pytest.approx(dl, rel=1e-13)


def test_touchdown_dy_vectorised_matches_each_point():
    g, dx, dl = (np.array(c) for c in zip(*TOUCHDOWNS, strict=True))
    dy = touchdown_dy({"gamma": g, "dx": dx, "dl": dl})
    assert dy.shape == (3,)
    for k, (gk, dxk, dlk) in enumerate(TOUCHDOWNS):
        assert dy[k] == pytest.approx((dlk + dxk * math.sin(gk)) / math.cos(gk), rel=1e-14)


def test_touchdown_dy_given_is_taken_as_it_is_and_as_float():
    # dy wins over dl when both are there; an integer comes back as a float array
    out = touchdown_dy({"gamma": 0.1, "dx": 0.4, "dl": -2.4, "dy": -2})
    assert out.dtype == np.float64 and out == -2.0
    arr = touchdown_dy({"dy": np.array([-2, -3])})
    assert arr.dtype == np.float64 and arr.tolist() == [-2.0, -3.0]


def test_touchdown_dy_of_integer_inputs_is_float():
    out = touchdown_dy({"gamma": np.array([0, 0]), "dx": 1, "dl": np.array([-2, -3])})
    assert out.dtype == np.float64 and out.tolist() == [-2.0, -3.0]


def test_with_defaults_fills_only_what_is_missing():
    out = with_defaults({"gamma": 0.1, "gait_dx": 0.7})
    expected = {k: v.default for k, v in STANCE_INPUTS.items() if v.default is not None}
    expected.update(gamma=0.1, gait_dx=0.7)
    assert out == expected
    assert "T" not in out and "dl" not in out  # no default: a free time, a given rate


@pytest.mark.parametrize("gamma, dx, dl", TOUCHDOWNS)
def test_boundary_arrays_from_inputs_are_the_contact_states(any_hopper, gamma, dx, dl):
    p = any_hopper
    inputs = {"gamma": gamma, "dx": dx, "dl": dl, "gait_dx": 0.55, "gait_apex": 0.9}
    start, end = boundary_arrays_from_inputs(inputs, p, "consistent")  # δ defaults to 0
    dy = (dl + dx * math.sin(gamma)) / math.cos(gamma)
    np.testing.assert_allclose(start, contact_state(gamma, dx, dy, p), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(end, liftoff_state(-gamma, 0.55, 0.9, p), rtol=1e-12, atol=1e-12)
    assert start[2] == pytest.approx(dl, rel=1e-13)
    _, shifted = boundary_arrays_from_inputs(inputs, p, "consistent", 0.03)
    np.testing.assert_allclose(
        shifted, liftoff_state(0.03 - gamma, 0.55, 0.9, p), rtol=1e-12, atol=1e-12
    )


def test_boundary_arrays_from_inputs_take_the_gait_defaults(params):
    gait, td = tl.GaitTarget(), {"gamma": 0.09, "dx": 0.4, "dy": -2.4}
    start, end = boundary_arrays_from_inputs(td, params, "paper")
    # the paper's convention: liftoff mirrors touchdown, l̇_lo = −l̇_td, nothing else set
    np.testing.assert_allclose(start[:3], contact_state(0.09, 0.4, -2.4, params)[:3], rtol=1e-13)
    np.testing.assert_allclose(end, [params.l0, -0.09, -start[2], 0, 0, 0], rtol=1e-13)
    _, end = boundary_arrays_from_inputs(td, params, "consistent")
    np.testing.assert_allclose(
        end, liftoff_state(-0.09, gait.dx, gait.apex, params), rtol=1e-12, atol=1e-12
    )


def test_problem_from_inputs_carries_every_input(any_hopper):
    p = any_hopper
    cost = tl.StanceCost(rho_u=3e3, w_gamma=2.0)
    inputs = {
        "gamma": 0.12,
        "dx": 0.5,
        "dl": -2.3,
        "gait_dx": 0.6,
        "gait_apex": 0.95,
        "T": 0.21,
        "psi_T": 0.02,
        "dpsi_T": -0.1,
        "dpsi0": 0.3,
    }
    prob = problem_from_inputs(inputs, p, cost, "consistent", attitude=True, liftoff_shift=0.04)
    dy = (-2.3 + 0.5 * math.sin(0.12)) / math.cos(0.12)
    np.testing.assert_allclose(prob.boundary.start, contact_state(0.12, 0.5, dy, p), rtol=1e-12)
    np.testing.assert_allclose(
        prob.boundary.end, liftoff_state(0.04 - 0.12, 0.6, 0.95, p), rtol=1e-12, atol=1e-12
    )
    assert prob.boundary.convention == "consistent"
    assert prob.params is p and prob.cost is cost
    assert prob.T == 0.21 and prob.dpsi0 == 0.3
    assert prob.attitude == AttitudeTarget(psi_T=0.02, dpsi_T=-0.1)


def test_problem_from_inputs_defaults(params):
    cost = tl.StanceCost(rho_u=1e4)
    prob = problem_from_inputs({"gamma": 0.09, "dx": 0.4, "dy": -2.4}, params, cost, "paper", False)
    assert prob.T is None and prob.attitude is None and prob.dpsi0 == 0.0
    assert prob.boundary.convention == "paper"
    np.testing.assert_allclose(prob.boundary.end[:2], [params.l0, -0.09], rtol=1e-15)
    # attitude without targets given: the defaults ψ_T = ψ̇_T = 0
    prob = problem_from_inputs({"gamma": 0.09, "dx": 0.4, "dy": -2.4}, params, cost, "paper", True)
    assert prob.attitude == AttitudeTarget(0.0, 0.0)


@pytest.mark.parametrize(
    "inputs, name",
    [
        ({"dx": 0.4, "dl": -2.4}, "gamma"),
        ({"gamma": 0.1, "dl": -2.4}, "dx"),
        ({"gamma": 0.1, "dx": 0.4}, "dl"),
    ],
)
def test_problem_from_inputs_names_the_missing_input(params, inputs, name):
    with pytest.raises(ParameterError) as err:
        problem_from_inputs(inputs, params, tl.StanceCost(rho_u=1e4), "consistent", False)
    assert err.value.field == name and err.value.value is None
    expected = "or `dy` must be given" if name == "dl" else "must be given"
    assert err.value.reason.startswith(expected)


def test_solver_options_from_a_table_and_capped():
    opts = solver_options({"tol": 1e-8, "max_nodes": 500, "time_limit": 4.0})
    assert opts == SolverOptions(tol=1e-8, max_nodes=500, time_limit=4.0)
    assert solver_options({"time_limit": 4.0}, time_limit=1.5).time_limit == 1.5
    capped = solver_options({"tol": 1e-8, "time_limit": 4.0}, time_limit=9.0)
    assert capped == SolverOptions(tol=1e-8, time_limit=4.0)  # the lower limit wins
    assert solver_options({}) == SolverOptions()
