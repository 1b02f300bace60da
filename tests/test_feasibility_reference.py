"""The feasibility check (trajlib.planning.feasibility) against values written out here.

The check times are compared with the sampling design of the module docstring, built
point by point; a margin of exactly 0 must pass (a limit met is a limit kept); extremes
over no samples are NaN of the leading shape; the report is a plain dictionary.
"""

from __future__ import annotations

from dataclasses import asdict, fields, replace

import numpy as np
import pytest

import trajlib as tl
from trajlib.model.errors import ParameterError
from trajlib.planning.feasibility import (
    END_SAMPLES,
    END_ZONE,
    FRICTION_DEADBAND,
    MARGIN_CHANNELS,
    NORMAL_FORCE_EPS,
    _check_times,
    extremes,
    margins_from_extremes,
)


@pytest.fixture(scope="module")
def solved(params, nominal):
    sol = tl.solve_stance(tl.StanceProblem(nominal, params, tl.StanceCost(rho_u=1e4)))
    assert sol.success, sol.message
    return sol


@pytest.mark.parametrize("n", [2, 3, 5, 11])
def test_check_times_are_the_uniform_interior_and_both_end_zones(n):
    uniform = [k / (n - 1) for k in range(1, n - 1)]  # endpoints excluded
    zone = [k * END_ZONE / END_SAMPLES for k in range(1, END_SAMPLES + 1)]
    expected = sorted(set(uniform) | set(zone) | {1.0 - z for z in zone})
    got = _check_times(2.0, n)
    assert got.shape == (len(expected),)
    np.testing.assert_allclose(got, 2.0 * np.array(expected), rtol=0, atol=1e-15)
    assert got.min() > 0 and got.max() < 2.0


def test_check_times_refuse_fewer_than_two_samples():
    with pytest.raises(ParameterError) as info:
        _check_times(1.0, 1)
    assert (info.value.field, info.value.value, info.value.reason) == ("n", 1, "must be >= 2")


def test_extremes_over_no_samples_are_nan_of_the_leading_shape(params):
    for samples, empty in ((0, True), (1, False)):
        ch = {c: np.full((3, 2, samples), 1.0) for c in MARGIN_CHANNELS}
        ext = extremes("stance", ch, params)
        for name, value in ext.items():
            assert np.shape(value) == (3, 2), name
            assert np.all(np.isnan(value)) == empty, name


def test_a_margin_of_exactly_zero_passes(solved):
    traj = solved.trajectory
    rep = tl.feasibility(traj)
    assert rep.feasible
    # the limit set to the peak itself: tau_max − peak is exactly 0, which passes
    at_limit = replace(traj.params, tau_max=rep.peak_hip_torque)
    rep0 = tl.feasibility(tl.Trajectory(traj.backend, traj.duration, at_limit, "stance"))
    assert rep0.margins["hip_torque"] == 0.0
    assert rep0.feasible
    below = replace(traj.params, tau_max=np.nextafter(rep.peak_hip_torque, 0))
    assert not tl.feasibility(tl.Trajectory(traj.backend, traj.duration, below, "stance")).feasible


def test_the_report_as_a_dictionary_has_every_field(solved):
    rep = tl.feasibility(solved.trajectory)
    d = rep.to_dict()
    assert d == asdict(rep)
    assert set(d) == {f.name for f in fields(tl.FeasibilityReport)}
    assert d["peak_hip_torque"] == rep.peak_hip_torque and d["margins"] == rep.margins


def test_extremes_by_hand_with_and_without_a_mask(any_hopper):
    """Friction counted only where N > deadband·m·g (a sample exactly at it is not)."""
    p = any_hopper
    thr = FRICTION_DEADBAND * p.m * p.g
    ch = {
        "grf_n": np.array([[0.5, 2.0, 1.0, 3.0], [4.0, 5.0, 6.0, 7.0]]) * thr,
        "grf_t": np.array([[10.0, 1.0, 50.0, -3.0], [-4.0, 1.0, 1.0, 1.0]]),
        "l": np.array([[0.9, 1.0, 0.95, 0.8], [0.7, 0.6, 1.1, 0.65]]),
        "F": np.array([[-5.0, 3.0, 2.0, 1.0], [9.0, -2.0, 1.0, 0.0]]),
        "tau": np.array([[0.1, -0.4, 0.2, 0.3], [0.0, 0.5, -0.6, 0.1]]),
    }
    mask = np.array([[True, True, True, False], [False, True, True, True]])
    unmasked = {  # row 0: samples 1 and 3 loaded (sample 2 sits on the deadband)
        "min_normal_force": [0.5 * thr, 4.0 * thr],
        "max_friction_ratio": [max(1.0 / (2 * thr), 3.0 / (3 * thr)), 4.0 / (4 * thr)],
        "peak_leg_force": [5.0, 9.0],
        "peak_hip_torque": [0.4, 0.6],
        "min_leg_length": [0.8, 0.6],
        "max_leg_length": [1.0, 1.1],
    }
    masked = dict(  # row 0 without sample 3, row 1 without sample 0
        unmasked,
        min_normal_force=[0.5 * thr, 5.0 * thr],
        max_friction_ratio=[1.0 / (2 * thr), 1.0 / (5 * thr)],
        peak_leg_force=[5.0, 2.0],
        min_leg_length=[0.9, 0.6],
    )
    ch3 = {c: v[None] for c, v in ch.items()}  # two leading axes: the samples are the last
    for m, expected in ((None, unmasked), (mask, masked)):
        for channels, m_ in ((ch, m), (ch3, None if m is None else m[None])):
            ext = extremes("stance", channels, p, m_)
            for k, v in expected.items():
                want = np.reshape(v, channels["l"].shape[:-1])
                np.testing.assert_allclose(ext[k], want, rtol=1e-15, err_msg=k)
    none = extremes("stance", ch, p, np.zeros_like(mask))  # no sample counts: NaN
    assert all(np.all(np.isnan(v)) for v in none.values())


@pytest.mark.filterwarnings("error")  # the unloaded samples' 0/0 and 1/0 stay silent
def test_unloaded_samples_are_not_divided_by(params):
    thr = FRICTION_DEADBAND * params.m * params.g
    ch = {
        "grf_n": np.array([0.0, 0.0, 2.0 * thr]),
        "grf_t": np.array([0.0, 1.0, 1.0]),
        **{c: np.ones(3) for c in ("l", "F", "tau")},
    }
    for mask in (None, np.array([True, True, True])):
        ext = extremes("stance", ch, params, mask)
        assert ext["max_friction_ratio"] == pytest.approx(1.0 / (2.0 * thr), rel=1e-15)


def test_flight_extremes_have_no_ground_force(params):
    ch = {c: np.full((2, 3, 5), 2.0) for c in MARGIN_CHANNELS}
    ext = extremes("flight", ch, params)
    for name in ("max_friction_ratio", "min_normal_force"):
        assert ext[name].shape == (2, 3) and not np.any(ext[name]), name
    assert np.all(ext["peak_leg_force"] == 2.0)


def test_margins_are_limit_minus_value(any_hopper):
    p = any_hopper
    ext = {
        "min_normal_force": np.array([-0.5, 3.0]),
        "max_friction_ratio": np.array([0.2, 0.9]),
        "peak_leg_force": np.array([10.0, 70.0]),
        "peak_hip_torque": np.array([1.0, 6.0]),
        "min_leg_length": np.array([0.4, 0.2]),
        "max_leg_length": np.array([1.0, 1.0]),
    }
    m = margins_from_extremes(ext, p)
    expected = {
        "normal_force": ext["min_normal_force"] + NORMAL_FORCE_EPS * p.m * p.g,
        "friction": p.mu - ext["max_friction_ratio"],
        "leg_force": p.F_max - ext["peak_leg_force"],
        "hip_torque": p.tau_max - ext["peak_hip_torque"],
        "leg_length": ext["min_leg_length"] - p.l_min,
    }
    assert set(m) == set(expected)
    for k, v in expected.items():
        np.testing.assert_allclose(m[k], v, rtol=1e-15, err_msg=k)


def test_a_row_with_no_counted_sample_alone_is_nan(params):
    ch = {c: np.full((1, 2, 4), 3.0) for c in MARGIN_CHANNELS}
    mask = np.array([[[True, False, True, True], [False] * 4]])
    ext = extremes("stance", ch, params, mask)
    for name, v in ext.items():
        assert v.shape == (1, 2), name
        assert not np.isnan(v[0, 0]) and np.isnan(v[0, 1]), name
