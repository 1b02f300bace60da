"""Parameter validation and the ballistic flight time against closed forms (issue 14).

Every refusal must name the field, carry the rejected value and say why, and every
accepted number must be stored as a float. The flight time is checked against the
larger root of y_lo + ẏ t − g t²/2 = y_td from numpy's polynomial roots.
"""

from dataclasses import fields

import numpy as np
import pytest

import trajlib as tl
from trajlib.model.boundary import stance_boundary_arrays
from trajlib.model.errors import ParameterError
from trajlib.model.params import check_finite, real_array
from trajlib.model.placement import apex_vertical_speed, flight_time


def test_parameter_error_carries_field_value_and_reason():
    err = ParameterError("cost.rho_t", -3.0, "must be >= 0")
    assert (err.field, err.value, err.reason) == ("cost.rho_t", -3.0, "must be >= 0")
    assert "cost.rho_t" in str(err) and "-3.0" in str(err) and "must be >= 0" in str(err)


COST_FIELDS = [("w_l", "cost.w_l"), ("w_gamma", "cost.w_gamma")]
COST_ZERO_OK = [("rho_u", "cost.rho_u"), ("rho_t", "cost.rho_t")]


@pytest.mark.parametrize(("attr", "name"), COST_FIELDS + COST_ZERO_OK)
def test_stance_cost_stores_floats(attr, name):
    cost = tl.StanceCost(**{attr: 3})
    assert getattr(cost, attr) == 3.0 and type(getattr(cost, attr)) is float


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
@pytest.mark.parametrize(("attr", "name"), COST_FIELDS + COST_ZERO_OK)
def test_stance_cost_names_the_refused_field(attr, name, bad):
    with pytest.raises(ParameterError) as info:
        tl.StanceCost(**{attr: bad})
    assert info.value.field == name
    assert info.value.value is bad or np.isnan(bad) and np.isnan(info.value.value)


@pytest.mark.parametrize(("attr", "name"), COST_FIELDS)
def test_jerk_weights_must_be_positive_but_effort_and_time_may_be_zero(attr, name):
    with pytest.raises(ParameterError, match="must be > 0") as info:
        tl.StanceCost(**{attr: 0.0})
    assert info.value.field == name
    for zero_ok, _ in COST_ZERO_OK:
        assert getattr(tl.StanceCost(**{zero_ok: 0.0}), zero_ok) == 0.0


@pytest.mark.parametrize("field", [f.name for f in fields(tl.HopperParams)])
def test_hopper_params_name_the_refused_field(field):
    with pytest.raises(ParameterError) as info:
        tl.HopperParams(**{field: -1.0})
    assert info.value.field == field and info.value.value == -1.0
    assert info.value.reason == ("must be >= 0" if field == "c" else "must be > 0")


def test_leg_stop_must_be_below_rest_length():
    with pytest.raises(ParameterError, match="must be < l0") as info:
        tl.HopperParams(l0=0.5, l_min=0.5)
    assert (info.value.field, info.value.value) == ("l_min", 0.5)


def _flight_time_reference(y_lo, dy, y_td, g):
    roots = np.roots([-0.5 * g, dy, y_lo - y_td])
    return max(r.real for r in roots if abs(r.imag) < 1e-12)


@pytest.mark.parametrize(
    ("y_lo", "dy", "y_td"),
    [
        (0.5, 1.2, 0.5),  # back to the same height
        (0.5, 0.5, 0.5),  # discriminant 0.25: between 0 and 1
        (0.55, 0.3, 0.48),  # lands lower than it left
        (0.5, 2.0, 0.6),  # lands higher than it left
        (0.5, -0.2, 0.45),  # leaves going down
    ],
)
def test_flight_time_is_the_later_root_of_the_parabola(y_lo, dy, y_td):
    p = tl.HopperParams(g=9.5)
    t = flight_time(y_lo, dy, y_td, p)
    assert t == pytest.approx(_flight_time_reference(y_lo, dy, y_td, p.g), rel=1e-12)
    assert y_lo + dy * t - 0.5 * p.g * t**2 == pytest.approx(y_td, abs=1e-12)


def test_flight_time_with_the_apex_exactly_at_touchdown_height_is_its_rise_time():
    p = tl.HopperParams()
    assert flight_time(0.5, 0.0, 0.5, p) == 0.0  # discriminant exactly 0: allowed
    assert flight_time(0.5, 2.0, 0.5 + 2.0**2 / (2 * p.g), p) == pytest.approx(2.0 / p.g)


@pytest.mark.parametrize(
    ("y_lo", "dy"),
    [(0.3, 0.5), (np.array([0.5, 0.3]), np.array([1.0, 0.5])), (0.5, float("nan"))],
)
def test_flight_time_refuses_an_apex_below_touchdown(y_lo, dy):
    """Finite but too low (disc < 0), one bad element of an array, and a non-finite speed."""
    with pytest.raises(ParameterError) as info:
        flight_time(y_lo, dy, 0.5, tl.HopperParams())
    assert info.value.field == "dy_lo" and info.value.value is dy
    assert info.value.reason == "must carry the CoM above the touchdown height"


def test_apex_vertical_speed_is_torricelli_and_refuses_a_low_apex():
    p = tl.HopperParams(g=9.7)
    assert apex_vertical_speed(0.8, 0.45, p) == pytest.approx(np.sqrt(2 * 9.7 * 0.35))
    assert apex_vertical_speed(0.45, 0.45, p) == 0.0
    with pytest.raises(ParameterError, match="at least the CoM height") as info:
        apex_vertical_speed(0.4, 0.45, p)
    assert (info.value.field, info.value.value) == ("apex", 0.4)
    for apex in (float("nan"), float("inf")):  # not a height either: refused, no NaN out
        with pytest.raises(ParameterError, match="at least the CoM height"):
            apex_vertical_speed(apex, 0.45, p)


def test_stance_boundary_stores_read_only_float_arrays():
    b = tl.StanceBoundary([1, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0], "consistent")
    for v in (b.start, b.end):
        assert v.dtype == np.float64 and not v.flags.writeable


@pytest.mark.parametrize("convention", ["consistent", "paper"])
def test_stance_boundary_keeps_its_convention(params, convention):
    b = tl.stance_boundary(tl.nominal_touchdown(params), params, convention=convention)
    assert b.convention == convention


@pytest.mark.parametrize("side", ["start", "end"])
def test_stance_boundary_refuses_a_wrong_shape_or_a_non_finite_state(side):
    good = [0.5, 0.1, -2.0, 0.3, 0.0, 0.0]
    with pytest.raises(ParameterError) as info:
        tl.StanceBoundary(**{"start": good, "end": good, side: good[:5]}, convention="paper")
    assert (info.value.field, info.value.value) == (f"boundary.{side}", (5,))
    assert info.value.reason == "is expected to have shape (6,)"
    bad = [0.5, np.nan, -2.0, 0.3, 0.0, 0.0]
    with pytest.raises(ParameterError) as info:
        tl.StanceBoundary(**{"start": good, "end": good, side: bad}, convention="paper")
    assert info.value.field == f"boundary.{side}" and info.value.reason == "must be finite"
    np.testing.assert_array_equal(info.value.value, bad)


def test_vectorised_boundary_defaults_to_the_consistent_convention(params):
    """Reference: the scalar map with the convention named explicitly."""
    td = tl.nominal_touchdown(params)
    gait = tl.GaitTarget()
    start, end = stance_boundary_arrays(td.gamma, td.dx, td.dy, params, gait.dx, gait.apex)
    ref = tl.stance_boundary(td, params, gait, convention="consistent")
    np.testing.assert_allclose(start, ref.start, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(end, ref.end, rtol=1e-14, atol=1e-15)


def test_paper_convention_is_the_leg_at_rest_length_with_its_contact_speed(params):
    """Reference: l̇ = v·e_l with e_l = (−sin γ, cos γ); γ̇ = l̈ = γ̈ = 0 at both ends, the
    liftoff mirrored (γ_lo = −γ + δ, l̇_lo = −l̇_td)."""
    gamma, dx, dy = np.array([0.05, 0.09, 0.12]), np.array([0.3, 0.4, 0.5]), -2.4
    shift = np.array([0.0, 0.01, -0.02])
    start, end = stance_boundary_arrays(
        gamma, dx, dy, params, 0.4, 0.8, convention="paper", liftoff_shift=shift
    )
    dl = -dx * np.sin(gamma) + dy * np.cos(gamma)
    zero = np.zeros(3)
    np.testing.assert_allclose(start, [np.full(3, params.l0), gamma, dl, zero, zero, zero])
    np.testing.assert_allclose(end, [np.full(3, params.l0), shift - gamma, -dl, zero, zero, zero])


@pytest.mark.parametrize("convention", ["consistent", "paper"])
@pytest.mark.parametrize("vary", ["gamma", "dx", "dy", "gait_dx", "shift"])
def test_vectorised_boundary_broadcasts_like_the_scalar_map(params, convention, vary):
    """Reference: the scalar map, one point at a time, with one argument an array."""
    args = {"gamma": 0.09, "dx": 0.4, "dy": -2.43, "gait_dx": 0.4, "shift": 0.0}
    values = {"gamma": [0.06, 0.1], "dx": [0.3, 0.5], "dy": [-2.6, -2.3],
              "gait_dx": [0.3, 0.5], "shift": [-0.01, 0.02]}[vary]  # fmt: skip
    a = args | {vary: np.array(values)}
    start, end = stance_boundary_arrays(
        a["gamma"], a["dx"], a["dy"], params, a["gait_dx"], 0.8, convention, a["shift"]
    )
    assert start.shape == end.shape == (6, 2)
    for i, v in enumerate(values):
        p = args | {vary: v}
        s, e = stance_boundary_arrays(
            p["gamma"], p["dx"], p["dy"], params, p["gait_dx"], 0.8, convention, p["shift"]
        )
        np.testing.assert_allclose(start[:, i], s, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(end[:, i], e, rtol=1e-14, atol=1e-15)


def test_touchdown_state_stores_floats_and_names_the_refused_field():
    td = tl.TouchdownState(gamma=np.float32(0.25), dx=np.int64(1), dy=-2)
    assert (td.gamma, td.dx, td.dy) == (pytest.approx(0.25), 1.0, -2.0)
    assert all(type(v) is float for v in (td.gamma, td.dx, td.dy))
    assert tl.TouchdownState(gamma=1.5, dx=0.4, dy=-2.4).gamma == 1.5  # anything below π/2
    for kwargs, field, value in [
        ({"gamma": 1.6}, "touchdown.gamma", 1.6),
        ({"gamma": -np.pi / 2}, "touchdown.gamma", -np.pi / 2),
        ({"gamma": float("nan")}, "touchdown.gamma", None),
        ({"dx": float("inf")}, "touchdown.dx", None),
        ({"dy": 0.0}, "touchdown.dy", 0.0),
        ({"dy": "x"}, "touchdown.dy", None),
    ]:
        with pytest.raises(ParameterError) as info:
            tl.TouchdownState(**({"gamma": 0.1, "dx": 0.4, "dy": -2.4} | kwargs))
        assert info.value.field == field
        if value is not None:
            assert info.value.value == value
        if field == "touchdown.gamma" and value is not None:
            assert str(info.value) == f"`{field}` must lie in (−π/2, π/2) rad, but got {value!r}."
        if field == "touchdown.dy" and value is not None:
            assert info.value.reason == "must be < 0 m/s (falling)"


def test_gait_target_stores_floats_and_names_the_refused_field():
    gait = tl.GaitTarget(dx=np.int64(1), apex=np.float32(0.75))
    assert (gait.dx, gait.apex) == (1.0, 0.75)
    assert all(type(v) is float for v in (gait.dx, gait.apex))
    for kwargs, field in [
        ({"dx": float("nan")}, "gait.dx"),
        ({"apex": 0.0}, "gait.apex"),
        ({"apex": -0.2}, "gait.apex"),
    ]:
        with pytest.raises(ParameterError) as info:
            tl.GaitTarget(**kwargs)
        assert info.value.field == field


def test_unknown_convention_is_refused_with_the_choices(params):
    with pytest.raises(tl.ConventionError) as info:
        stance_boundary_arrays(0.09, 0.4, -2.4, params, 0.4, 0.8, convention="mirror")
    assert (info.value.field, info.value.value) == ("convention", "mirror")
    assert info.value.reason == "must be one of ('consistent', 'paper')"


def test_actuator_force_is_newton_along_the_leg_less_spring_and_damper(any_hopper):
    """Reference: m(l̈ − l γ̇² + g cos γ) = F_act + k(l0 − l) − c l̇, along the leg."""
    p = any_hopper
    rng = np.random.default_rng(11)
    Y = np.vstack([rng.uniform(0.3, 0.5, 7), rng.uniform(-0.4, 0.4, 7), rng.normal(size=(4, 7))])
    l, g, dl, dg, ddl, _ = Y
    ref = p.m * (ddl - l * dg**2 + p.g * np.cos(g)) - p.k * (p.l0 - l) + p.c * dl
    np.testing.assert_allclose(tl.actuator_force(Y, p), ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "value",
    [
        np.array([1.0, np.nan]),
        np.array([[0.0], [np.inf]]),
        np.array([1.0, np.nan], dtype=np.float32),  # not float64: converted, then checked
        np.array(["1e4000"], dtype=np.longdouble),  # finite, but beyond float64
        [1.0, float("nan")],
        float("-inf"),
        np.array([1, 2], dtype=np.complex128),
        np.array([True, False]),
        ["a"],
        [[1.0, 2.0], [3.0]],
    ],
)
@pytest.mark.filterwarnings("error")  # the long double's overflow is refused, not warned
def test_real_array_refusals_name_the_field_and_keep_the_value(value):
    with pytest.raises(ParameterError) as info:
        real_array("times", value)
    assert info.value.field == "times"
    if isinstance(value, list) and info.value.value is not value:  # the offending element
        assert info.value.reason == "must be a finite real number"
        assert repr(info.value.value) in repr(value)
    else:
        assert info.value.value is value
        assert info.value.reason in ("must be finite real numbers", "must be a finite real number")


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (np.array([0.5, 1.5]), [0.5, 1.5]),
        (np.array([1, 2], dtype=np.int32), [1.0, 2.0]),
        (np.array([0.25], dtype=np.float32), [0.25]),
        ([1, 2.5], [1.0, 2.5]),
        ((3,), [3.0]),
        (2.0, 2.0),
        (7, 7.0),
    ],
)
def test_real_array_returns_float64_of_the_same_values(value, expected):
    out = real_array("times", value)
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, expected)


class _NoArray:
    """An object NumPy cannot turn into an array."""

    def __array__(self, *args, **kwargs):
        raise TypeError("no array here")


@pytest.mark.parametrize(
    ("value", "reason"),
    [
        (True, "must be a finite real number"),
        (None, "must be a finite real number"),
        (10**400, "must be a finite real number"),
        (np.float64("nan"), "must be a finite real number"),  # a float subclass: real()
        (np.float32("inf"), "must be a finite real number"),
        (_NoArray(), "must be finite real numbers"),
    ],
)
def test_real_array_refuses_scalars_that_are_not_finite_reals(value, reason):
    with pytest.raises(ParameterError) as info:
        real_array("psi0", value)
    assert (info.value.field, info.value.reason) == ("psi0", reason)
    assert info.value.value is value


def test_real_array_reads_object_arrays_element_by_element():
    out = real_array("times", np.array([[1, 2.5]], dtype=object))
    assert out.dtype == np.float64 and out.shape == (1, 2)
    np.testing.assert_array_equal(out, [[1.0, 2.5]])
    with pytest.raises(ParameterError) as info:
        real_array("times", np.array([1.0, None], dtype=object))
    assert (info.value.field, info.value.value) == ("times", None)


def test_real_array_refuses_a_list_numpy_cannot_lay_out():
    value = [np.zeros((2, 2)), np.zeros((2, 3))]  # ragged in its second dimension
    with pytest.raises(ParameterError) as info:
        real_array("times", value)
    assert (info.value.field, info.value.value) == ("times", value)
    assert info.value.reason == "must be finite real numbers"


# --- foot placement (trajlib.model.placement), against the closed forms written out here ---


def test_foot_placement_is_raiberts_closed_form():
    # x_f = ẋ·T_s/2 + k·(ẋ − ẋ_d): faster than wanted puts the foot further ahead
    assert tl.foot_placement(1.2, 1.0, 0.2, 0.1) == pytest.approx(0.12 + 0.02, abs=1e-15)
    assert tl.foot_placement(0.8, 1.0, 0.2, 0.1) == pytest.approx(0.08 - 0.02, abs=1e-15)
    gain = tl.FOOT_PLACEMENT_GAIN
    got = tl.foot_placement(np.array([1.0, 2.0]), 1.0, 0.3)
    np.testing.assert_allclose(got, [0.15, 0.3 + gain * 1.0], rtol=0, atol=1e-15)


def test_target_angle_is_the_placement_as_an_angle_clipped_to_the_leg(any_hopper):
    p = any_hopper
    x_f = 1.0 * 0.2 / 2 + 0.1 * (1.0 - 0.5)  # the gain given, not the default
    got = tl.target_angle(1.0, 0.5, 0.2, p, k_dx=0.1)
    assert got == pytest.approx(np.arcsin(x_f / p.l0), rel=1e-14)
    for sign in (1.0, -1.0):  # far too fast or too slow: |x_f| clipped to max_fraction·l0
        clipped = tl.target_angle(sign * 50.0, 0.0, 0.2, p, k_dx=0.1, max_fraction=0.3)
        assert clipped == pytest.approx(sign * np.arcsin(0.3), rel=1e-14)


@pytest.mark.parametrize("reach", [np.nan, np.inf, 1.0, -1.0, 1.5])  # x_f in units of l0
def test_touchdown_angle_refuses_a_foot_out_of_reach(any_hopper, reach):
    p = any_hopper
    assert tl.touchdown_angle(0.5 * p.l0, p) == pytest.approx(np.pi / 6, rel=1e-14)
    with pytest.raises(ParameterError) as info:
        tl.touchdown_angle(reach * p.l0, p)
    assert info.value.field == "x_f" and info.value.reason.startswith("must be finite with |x_f|")
    assert np.array_equal(info.value.value, reach * p.l0, equal_nan=True)


def test_flight_inputs_are_zero_leg_force_and_the_leg_inertia_torque(any_hopper):
    p = any_hopper
    Y = np.random.default_rng(3).normal(size=(6, 2, 5))  # [l, γ, l̇, γ̇, l̈, γ̈], shape (2, 5)
    u1, u2 = tl.phase_inputs("flight", Y, p)
    assert u1.shape == (2, 5) and u1.dtype == float and not np.any(u1)
    np.testing.assert_allclose(u2, p.J_leg * Y[5] / p.m, rtol=1e-15)
    u1, _ = tl.phase_inputs("flight", np.ones((6, 3), dtype=int), p)  # integer input
    assert u1.dtype == float
    with pytest.raises(ValueError, match="`phase` must be 'stance' or 'flight', but got 'air'"):
        tl.phase_inputs("air", Y, p)


@pytest.mark.parametrize(
    ("value", "reason"),
    [("abc", "must be a real number"), (None, "must be a real number"), (np.inf, "must be finite")],
)
def test_check_finite_names_the_field_the_value_and_why(value, reason):
    assert check_finite("m", np.float32(2.5)) == 2.5
    with pytest.raises(ParameterError) as info:
        check_finite("m", value)
    assert (info.value.field, info.value.value, info.value.reason) == ("m", value, reason)
