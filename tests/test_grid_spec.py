"""Fast unit tests of the grid specification (:mod:`jobs.grid`), with no solve and no build.

What is tested, and against what:

- parsing: an axis by ``start``/``stop``/``count`` gives exactly those ``linspace`` values
  (dyadic numbers, so the comparison is exact), explicit values are kept, units are
  checked, and every default of the spec format (name, problem, library, held-out) is filled
  in as ``jobs/presets/*.toml`` and the docstrings describe it;
- refusals: every unknown key, every wrong type, and every bound (counts, shard size, time
  samples, held-out options, solver options, each input's own physical range) is refused at
  and just beyond its limit, with a :class:`~jobs.grid.GridSpecError` whose message names the
  field and the bad value; the value just inside the limit is accepted;
- ``--set`` overrides (:func:`~jobs.grid.apply_overrides`): TOML types, bare strings, nested
  keys, axis removal, a range replacing values and values replacing a range, and the errors
  for bad syntax;
- the digest: stable under key order and equivalent spellings, blind to the name and the
  description, different for every value that determines the data, and equal to the digest
  stored by the committed schema-1.0.0/1.1.0 test libraries (so that a rebuild of the tiny
  spec stays "up to date");
- :class:`~jobs.grid.GridSpec`: ``to_dict`` written out in full, its round trip through
  ``parse_spec`` and JSON, pickling, and the inputs and stance problem of one grid point;
- :func:`~jobs.grid.load_spec`: presets, files, and each unreadable-file error.

Specs are built inside the tests, never at import (see ``tests/conftest.py``).
"""

from __future__ import annotations

import copy
import json
import math
import pickle
import re
import tomllib
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

import jobs.grid as grid
import trajlib as tl
from jobs.grid import (
    AxisSpec,
    GridSpec,
    GridSpecError,
    HeldoutSpec,
    apply_overrides,
    load_spec,
    parse_spec,
    preset_path,
    spec_digest,
)

TINY = Path(__file__).parent / "data" / "tiny.toml"
# spec_digest of the tiny spec, as stored in tests/data/stance-library-1.0.0.h5 and -1.1.0.h5.
TINY_DIGEST = "6a28e73037bbd5a72a053b47554e336b7f691405f07c9bccfe0d501967638a72"
HALF_PI = math.pi / 2


def tiny_raw() -> dict:
    return tomllib.loads(TINY.read_text(encoding="utf-8"))


def minimal_raw() -> dict:
    """The smallest valid spec: one axis and the two required constants, nothing else."""
    return {
        "axes": {"gamma": {"units": "rad", "values": [0.08, 0.1]}},
        "constants": {"dx": 0.4, "dl": -2.45},
    }


def tiny(*overrides: str) -> GridSpec:
    return parse_spec(apply_overrides(tiny_raw(), list(overrides)))


def refusal(raw: dict, *overrides: str) -> str:
    """The message of the GridSpecError that parsing ``raw`` with ``overrides`` raises."""
    with pytest.raises(GridSpecError) as info:
        parse_spec(apply_overrides(raw, list(overrides)))
    return str(info.value)


# --- axes ----------------------------------------------------------------------------------


def test_range_axis_gives_exactly_its_linspace_values():
    raw = minimal_raw()
    raw["axes"]["gamma"] = {"units": "rad", "start": 0.0625, "stop": 0.125, "count": 5}
    (axis,) = parse_spec(raw).axes
    assert axis == AxisSpec("gamma", (0.0625, 0.078125, 0.09375, 0.109375, 0.125), "rad")
    assert all(type(v) is float for v in axis.values)


def test_range_axis_with_the_fewest_points_is_its_two_ends():
    spec = tiny("axes.gamma.count=2")
    assert spec.axes[0].values == (0.07, 0.11)
    assert spec.shape == (2, 2, 2)


def test_preset_range_axes_have_their_documented_values():
    spec = load_spec()  # the default preset
    assert spec.axis_names == ("gamma", "dx", "dl") and spec.shape == (5, 5, 5)
    expected = {
        "gamma": [0.06, 0.075, 0.09, 0.105, 0.12],
        "dx": [0.3, 0.35, 0.4, 0.45, 0.5],
        "dl": [-2.6, -2.525, -2.45, -2.375, -2.3],
    }
    for axis in spec.axes:
        assert axis.values == pytest.approx(expected[axis.name], rel=1e-12, abs=1e-15)
        assert (axis.values[0], axis.values[-1]) == (
            expected[axis.name][0],
            expected[axis.name][-1],
        )
    assert [a.units for a in spec.axes] == ["rad", "m/s", "m/s"]


def test_explicit_values_are_kept_as_floats_in_their_order():
    raw = minimal_raw()
    raw["axes"] = {"T": {"units": "s", "values": [1, 2, 3.5]}}
    raw["constants"] = {"gamma": 0.09, "dx": 0.4, "dl": -2.45}
    spec = parse_spec(raw)
    assert spec.axes == (AxisSpec("T", (1.0, 2.0, 3.5), "s"),)
    assert all(type(v) is float for v in spec.axes[0].values)


def test_axis_description_is_the_inputs_description():
    axis = tiny().axes[0]
    assert axis.description == "leg angle from the vertical at touchdown"
    assert axis.description == tl.STANCE_INPUTS["gamma"].description


@pytest.mark.parametrize(
    ("name", "good", "bad"),
    [("gamma", "rad", "deg"), ("dx", "m/s", "m/s^2"), ("dl", "m/s", "rad")],
)
def test_axis_units_must_be_the_inputs_units(name, good, bad):
    assert tiny(f"axes.{name}.units='{good}'").axes[["gamma", "dx", "dl"].index(name)].units == good
    msg = refusal(tiny_raw(), f"axes.{name}.units='{bad}'")
    assert msg == f"`axes.{name}.units` is expected to be {good!r}, but got {bad!r}."


def test_axis_without_units_is_refused():
    raw = tiny_raw()
    del raw["axes"]["gamma"]["units"]
    assert refusal(raw) == "`axes.gamma.units` is expected to be 'rad', but got None."


def test_axis_must_be_an_input():
    msg = refusal(tiny_raw(), "axes.foo={units='m', values=[1.0, 2.0]}")
    assert msg.startswith("`axes.foo` is not a stance-problem input; inputs are [")
    assert "'gamma'" in msg and "'dpsi0'" in msg


def test_axis_must_be_a_table():
    assert refusal(tiny_raw(), "axes.gamma=0.1") == (
        "`axes.gamma` is expected to be a table, but got 0.1."
    )


def test_axis_unknown_key_is_refused_by_name():
    assert refusal(tiny_raw(), "axes.gamma.step=0.01") == "`axes.gamma` has unknown keys ['step']."


def test_axis_with_values_and_a_range_is_refused():
    raw = tiny_raw()
    raw["axes"]["dx"]["count"] = 2
    assert refusal(raw) == "`axes.dx` gives both `values` and a range."


@pytest.mark.parametrize(
    ("drop", "missing"),
    [("start", ["start"]), ("stop", ["stop"]), ("count", ["count"])],
)
def test_range_axis_needs_start_stop_and_count(drop, missing):
    raw = tiny_raw()
    del raw["axes"]["gamma"][drop]
    assert refusal(raw) == (
        f"`axes.gamma` needs `values`, or `start`, `stop` and `count` (missing {missing})."
    )


def test_axis_with_neither_values_nor_range_lists_all_missing():
    msg = refusal(tiny_raw(), "axes.dx={units='m/s'}")
    assert "(missing ['start', 'stop', 'count'])" in msg


@pytest.mark.parametrize(
    ("override", "field", "shown"),
    [
        ("axes.gamma.start='0.07'", "axes.gamma.start", "'0.07'"),
        ("axes.gamma.stop=true", "axes.gamma.stop", "True"),
        ("axes.gamma.start=nan", "axes.gamma.start", "nan"),
        ("axes.gamma.stop=inf", "axes.gamma.stop", "inf"),
        ("axes.gamma.start=" + "9" * 400, "axes.gamma.start", "9" * 400),
        ("axes.dx.values=[0.35, '0.45']", "axes.dx.values[1]", "'0.45'"),
        ("axes.dx.values=[false, 0.45]", "axes.dx.values[0]", "False"),
        ("axes.dx.values=[0.35, inf]", "axes.dx.values[1]", "inf"),
    ],
)
def test_axis_numbers_must_be_finite_numbers(override, field, shown):
    assert refusal(tiny_raw(), override) == (
        f"`{field}` is expected to be a finite number, but got {shown}."
    )


@pytest.mark.parametrize(
    ("count", "shown"), [("1", "1"), ("0", "0"), ("-1", "-1"), ("2.0", "2.0"), ("true", "True")]
)
def test_axis_count_must_be_an_integer_of_at_least_two(count, shown):
    assert refusal(tiny_raw(), f"axes.gamma.count={count}") == (
        f"`axes.gamma.count` is expected to be an integer >= 2, but got {shown}."
    )


@pytest.mark.parametrize(("values", "n"), [("[]", 0), ("[0.4]", 1)])
def test_axis_needs_two_values(values, n):
    assert refusal(tiny_raw(), f"axes.dx.values={values}") == (
        f"`axes.dx` is expected to have 2 or more values, but has {n}; use a constant instead."
    )


def test_axis_values_must_be_a_list():
    assert refusal(tiny_raw(), "axes.dx.values=0.4") == (
        "`axes.dx.values` is expected to be a list of numbers, but got 0.4."
    )
    raw = tiny_raw()
    raw["axes"]["dx"]["values"] = (0.35, 0.45)  # not a TOML array
    assert "`axes.dx.values` is expected to be a list of numbers" in refusal(raw)


@pytest.mark.parametrize(
    "override",
    [
        "axes.dx.values=[0.45, 0.35]",
        "axes.dx.values=[0.35, 0.35]",
        "axes.dx.values=[0.3, 0.4, 0.4]",
        "axes.gamma.start=0.11",  # stop 0.11: a constant range
        "axes.gamma.stop=0.06",  # below start: decreasing
    ],
)
def test_axis_values_must_strictly_increase(override):
    msg = refusal(tiny_raw(), override)
    assert "` values must be finite and strictly increasing, but got [" in msg
    assert msg.startswith("`axes.dx`" if "dx" in override else "`axes.gamma`")


# --- inputs: required ones, their own ranges, constants --------------------------------------


def test_constants_are_normalised_and_sorted_by_name():
    raw = minimal_raw()
    raw["constants"] = {"gait_apex": 1, "dx": 0.4, "dpsi0": -0.5, "dl": -2}
    spec = parse_spec(raw)
    assert spec.constants == (("dl", -2.0), ("dpsi0", -0.5), ("dx", 0.4), ("gait_apex", 1.0))
    assert all(type(v) is float for _, v in spec.constants)
    assert spec.constants_dict == {"dl": -2.0, "dpsi0": -0.5, "dx": 0.4, "gait_apex": 1.0}


def test_constant_must_be_an_input():
    msg = refusal(tiny_raw(), "constants.apex=0.9")
    assert msg.startswith("`constants.apex` is not a stance-problem input; inputs are [")


@pytest.mark.parametrize(("value", "shown"), [("'0.8'", "'0.8'"), ("true", "True"), ("nan", "nan")])
def test_constant_must_be_a_finite_number(value, shown):
    assert refusal(tiny_raw(), f"constants.gait_apex={value}") == (
        f"`constants.gait_apex` is expected to be a finite number, but got {shown}."
    )


def test_constants_must_be_a_table():
    assert refusal(tiny_raw(), "constants=3") == "`constants` is expected to be a table, but got 3."


def test_input_cannot_be_both_an_axis_and_a_constant():
    assert refusal(tiny_raw(), "constants.dx=0.4") == "`dx` is both an axis and a constant."


@pytest.mark.parametrize("name", ["gamma", "dx"])
def test_gamma_and_dx_are_required(name):
    raw = tiny_raw()
    del raw["axes"][name]
    assert refusal(raw) == f"`{name}` must be an axis or a constant."
    # ... and a constant is as good as an axis
    raw["constants"][name] = {"gamma": 0.09, "dx": 0.4}[name]
    assert name in parse_spec(raw).constants_dict


def test_exactly_one_of_dl_and_dy():
    msg = "exactly one of `dl` and `dy` must be an axis or a constant."
    assert refusal(tiny_raw(), "constants.dy=-2.4") == msg
    assert refusal(tiny_raw(), "axes.dl=false") == msg
    spec = tiny("axes.dl=false", "constants.dy=-2.4")
    assert spec.axis_names == ("gamma", "dx") and spec.constants_dict["dy"] == -2.4


@pytest.mark.parametrize("name", ["psi_T", "dpsi_T"])
def test_attitude_targets_need_the_attitude_option(name):
    msg = "`psi_T` and `dpsi_T` need `problem.attitude = true`."
    assert refusal(tiny_raw(), f"constants.{name}=0.01") == msg
    units = "rad" if name == "psi_T" else "rad/s"
    assert refusal(tiny_raw(), f"axes.{name}={{units='{units}', values=[0.0, 0.01]}}") == msg
    spec = tiny("problem.attitude=true", f"constants.{name}=0.01")
    assert spec.attitude is True and spec.constants_dict[name] == 0.01


def test_dpsi0_does_not_need_the_attitude_option():
    assert tiny("constants.dpsi0=0.3").constants_dict["dpsi0"] == 0.3


GAMMA_IN = "in (-pi/2, pi/2) rad (the foot below the hip)"
DY_IN = "< 0 m/s (falling at touchdown)"
T_IN = "> 0 s"
APEX_IN = "> params.l0 = 0.5 m (the apex of the CoM must clear the rest leg length)"
JUST_BELOW_HALF_PI = math.nextafter(HALF_PI, 0.0)


@pytest.mark.parametrize(
    ("name", "value", "allowed"),
    [
        ("gamma", HALF_PI, GAMMA_IN),
        ("gamma", -HALF_PI, GAMMA_IN),
        ("gamma", 2.0, GAMMA_IN),
        ("dy", 0.0, DY_IN),
        ("dy", 0.5, DY_IN),
        ("T", 0.0, T_IN),
        ("T", -0.2, T_IN),
        ("gait_apex", 0.5, APEX_IN),
        ("gait_apex", 0.3, APEX_IN),
    ],
)
def test_constant_outside_its_own_range_is_refused(name, value, allowed):
    over = {"gamma": ["axes.gamma=false"], "dy": ["axes.dl=false"]}.get(name, [])
    msg = refusal(tiny_raw(), *over, f"constants.{name}={value!r}")
    assert msg == f"`constants.{name}` must be {allowed}, but got {value!r}."


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("gamma", JUST_BELOW_HALF_PI),
        ("gamma", -JUST_BELOW_HALF_PI),
        ("gamma", 0.0),
        ("dy", -1e-12),
        ("T", 1e-9),
        ("gait_apex", 0.5000001),
    ],
)
def test_constant_just_inside_its_own_range_is_accepted(name, value):
    over = {"gamma": ["axes.gamma=false"], "dy": ["axes.dl=false"]}.get(name, [])
    spec = tiny(*over, f"constants.{name}={value!r}")
    assert spec.constants_dict[name] == value


@pytest.mark.parametrize(
    ("name", "units", "values", "bad", "allowed"),
    [
        ("gamma", "rad", [0.1, HALF_PI], HALF_PI, GAMMA_IN),
        ("gamma", "rad", [-HALF_PI, 0.1], -HALF_PI, GAMMA_IN),
        ("dy", "m/s", [-2.5, 0.0], 0.0, DY_IN),
        ("T", "s", [0.0, 0.2], 0.0, T_IN),
        ("gait_apex", "m", [0.4, 0.5, 0.9], 0.4, APEX_IN),
    ],
)
def test_axis_outside_its_own_range_names_the_first_bad_value(name, units, values, bad, allowed):
    over = {"gamma": ["axes.gamma=false"], "dy": ["axes.dl=false"]}.get(name, [])
    raw = apply_overrides(tiny_raw(), over)
    raw["constants"].pop(name, None)
    raw["axes"][name] = {"units": units, "values": values}
    msg = refusal(raw)
    assert msg == (
        f"`axes.{name}.values` must all be {allowed}, but got {values!r} ({bad!r} is not)."
    )


def test_axis_just_inside_its_own_range_is_accepted():
    spec = tiny("axes.gamma.values=[-1.5, 1.5]", "axes.dl=false", "constants.dy=-1e-12")
    assert spec.axes[0].values == (-1.5, 1.5)
    raw = tiny_raw()
    del raw["constants"]["gait_apex"]
    raw["axes"]["gait_apex"] = {"units": "m", "values": [0.5000001, 0.9]}
    assert parse_spec(raw).axes[-1].values == (0.5000001, 0.9)


def test_apex_range_follows_the_leg_length():
    assert refusal(tiny_raw(), "params.l0=0.6", "constants.gait_apex=0.6") == (
        "`constants.gait_apex` must be > params.l0 = 0.6 m (the apex of the CoM must clear "
        "the rest leg length), but got 0.6."
    )
    assert tiny("params.l0=0.6", "constants.gait_apex=0.61").params.l0 == 0.6


def test_default_of_an_input_not_given_is_range_checked_too():
    raw = minimal_raw()  # gait_apex takes its default, 0.8 m
    assert refusal(raw, "params.l0=0.85") == (
        "`constants.gait_apex` must be > params.l0 = 0.85 m (the apex of the CoM must clear "
        "the rest leg length), but got 0.8 (its default)."
    )
    assert parse_spec(apply_overrides(raw, ["params.l0=0.79"])).params.l0 == 0.79


def test_upward_touchdown_is_left_to_the_per_point_check():
    """dl > 0 makes dy > 0 at this point: recorded later as a failed entry, not refused."""
    spec = tiny("axes.dl.values=[3.0, 4.0]")
    assert spec.axes[2].values == (3.0, 4.0)
    with pytest.raises(tl.ParameterError, match="touchdown.dy"):
        spec.problem(np.array([0.07, 0.35, 3.0]))


def test_ill_posed_problem_is_refused():
    msg = refusal(tiny_raw(), "cost.rho_u=0", "cost.rho_t=0")
    assert msg.startswith("the spec does not define a valid stance problem: `cost.rho_t`")
    # A fixed stance time makes the same cost well posed.
    spec = tiny("cost.rho_u=0", "cost.rho_t=0", "axes.T={units='s', values=[0.2, 0.3]}")
    assert spec.axis_names == ("gamma", "dx", "dl", "T") and spec.cost.rho_t == 0.0


# --- problem, params, cost, solver ----------------------------------------------------------


def test_convention_must_be_known():
    assert tiny("problem.convention='paper'").convention == "paper"
    assert refusal(tiny_raw(), "problem.convention='Paper'") == (
        "`problem.convention` must be one of ('consistent', 'paper'), but got 'Paper'."
    )


@pytest.mark.parametrize("key", ["attitude", "constrained"])
@pytest.mark.parametrize(("value", "shown"), [("1", "1"), ("'true'", "'true'")])
def test_problem_flags_must_be_booleans(key, value, shown):
    assert refusal(tiny_raw(), f"problem.{key}={value}") == (
        f"`problem.{key}` is expected to be true or false, but got {shown}."
    )


def test_constrained_needs_no_attitude():
    assert tiny("problem.constrained=true").constrained is True
    assert tiny("problem.attitude=true").attitude is True
    msg = refusal(tiny_raw(), "problem.constrained=true", "problem.attitude=true")
    assert msg.startswith("`problem.constrained = true` needs `problem.attitude = false`")


@pytest.mark.parametrize(
    ("section", "key", "allowed"),
    [
        ("problem", "conventions", ["attitude", "constrained", "convention"]),
        ("cost", "rho_uu", ["rho_t", "rho_u", "w_gamma", "w_l"]),
        ("solver", "max_node", ["max_nodes", "method", "time_limit", "tol"]),
        ("library", "shards", ["shard_size", "time_samples"]),
        ("heldout", "seeds", ["midpoints", "random_points", "safety_factor", "seed"]),
        (
            "params",
            "mass",
            ["F_max", "I_b", "J_leg", "c", "g", "k", "l0", "l_min", "m", "mu", "tau_max"],
        ),
    ],
)
def test_unknown_section_key_is_refused_by_name(section, key, allowed):
    assert refusal(tiny_raw(), f"{section}.{key}=1") == (
        f"`{section}` has unknown keys [{key!r}]; allowed: {allowed}."
    )


@pytest.mark.parametrize("section", ["problem", "params", "cost", "solver", "library", "heldout"])
def test_section_must_be_a_table(section):
    assert refusal(tiny_raw(), f"{section}=3") == (
        f"`{section}` is expected to be a table, but got 3."
    )


def test_unknown_top_level_key_is_refused_by_name():
    msg = refusal(tiny_raw(), "nmae='x'")
    assert msg == (
        "unknown top-level keys ['nmae']; allowed: ['axes', 'constants', 'cost', 'description',"
        " 'heldout', 'library', 'name', 'params', 'problem', 'solver']."
    )


@pytest.mark.parametrize("axes", ["{}", "3"])
def test_axes_must_be_a_table_with_an_axis(axes):
    assert refusal(tiny_raw(), f"axes={axes}") == (
        "`axes` is expected to be a table with at least one axis."
    )


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("params.m=0", "`params.m` must be > 0, but got 0."),
        ("params.m=true", "`params.m` is expected to be a finite number, but got True."),
        ("params.m=1e400", "`params.m` must be finite, but got inf."),
        ("params.mu='abc'", "`params.mu` must be a real number, but got 'abc'."),
        ("cost.rho_u=-1", "`cost.rho_u` must be >= 0, but got -1."),
        ("cost.w_l=false", "`cost.w_l` is expected to be a finite number, but got False."),
        ("solver.tol=1", "`solver.tol` must be < 1, but got 1."),
        ("solver.tol=0", "`solver.tol` must be > 0, but got 0."),
        ("solver.max_nodes=9", "`solver.max_nodes` must be an int >= 10, but got 9."),
        ("solver.max_nodes=2000.0", "`solver.max_nodes` must be an int >= 10, but got 2000.0."),
        ("solver.time_limit=0", "`solver.time_limit` must be > 0, but got 0."),
        (
            "solver.method='newton'",
            "`solver.method` must be one of ('collocation', 'solve_bvp'), but got 'newton'.",
        ),
    ],
)
def test_core_refusals_name_the_spec_field(override, message):
    assert refusal(tiny_raw(), override) == message


def test_integer_beyond_the_float_range_is_refused_by_name():
    huge = "9" * 400
    assert refusal(tiny_raw(), f"params.k={huge}") == (
        f"`params.k` is expected to be a finite number, but got {huge}."
    )
    assert refusal(tiny_raw(), f"params.k=-{huge}").startswith("`params.k` is expected")


def test_core_refusal_of_a_field_not_given_names_the_core_field():
    assert refusal(tiny_raw(), "params.l0=0.2") == (
        "`params (l_min)` must be < l0 = 0.2 m, but got 0.25."
    )


def test_params_cost_and_solver_just_inside_their_limits():
    spec = tiny(
        "params.c=0",
        "params.l0=0.26",
        "params.l_min=0.25",
        "cost.rho_u=0",
        "cost.rho_t=0.5",
        "solver.tol=0.999",
        "solver.max_nodes=10",
        "solver.method='solve_bvp'",
        "constants.gait_apex=0.3",
    )
    assert (spec.params.c, spec.params.l0, spec.cost.rho_u, spec.cost.rho_t) == (0, 0.26, 0, 0.5)
    assert spec.solver == tl.SolverOptions(tol=0.999, max_nodes=10, method="solve_bvp")


# --- library and held-out -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("override", "field", "lo", "shown"),
    [
        ("library.time_samples=1", "library.time_samples", 2, "1"),
        ("library.time_samples=33.0", "library.time_samples", 2, "33.0"),
        ("library.time_samples=true", "library.time_samples", 2, "True"),
        ("library.shard_size=0", "library.shard_size", 1, "0"),
        ("library.shard_size='3'", "library.shard_size", 1, "'3'"),
        ("heldout.random_points=-1", "heldout.random_points", 0, "-1"),
        ("heldout.random_points=6.9", "heldout.random_points", 0, "6.9"),
        ("heldout.seed=-1", "heldout.seed", 0, "-1"),
        ("heldout.seed=false", "heldout.seed", 0, "False"),
    ],
)
def test_library_and_heldout_integers_are_refused_below_their_limit(override, field, lo, shown):
    assert refusal(tiny_raw(), override) == (
        f"`{field}` is expected to be an integer >= {lo}, but got {shown}."
    )


def test_library_and_heldout_integers_at_their_limit_are_accepted():
    spec = tiny(
        "library.time_samples=2",
        "library.shard_size=1",
        "heldout.random_points=0",
        "heldout.seed=0",
        "heldout.midpoints=false",
    )
    assert (spec.time_samples, spec.shard_size) == (2, 1)
    assert spec.heldout == HeldoutSpec(midpoints=False, random_points=0, seed=0, safety_factor=2.0)


def test_tiny_library_and_heldout_values_are_read():
    spec = tiny()
    assert (spec.time_samples, spec.shard_size) == (33, 3)
    assert spec.heldout == HeldoutSpec(midpoints=True, random_points=6, seed=11, safety_factor=2.0)


@pytest.mark.parametrize(("value", "shown"), [("0.999", "0.999"), ("0", "0.0"), ("-2", "-2.0")])
def test_safety_factor_below_one_is_refused(value, shown):
    assert refusal(tiny_raw(), f"heldout.safety_factor={value}") == (
        f"`heldout.safety_factor` is expected to be >= 1, but got {shown}."
    )


@pytest.mark.parametrize(("value", "shown"), [("nan", "nan"), ("'2'", "'2'"), ("true", "True")])
def test_safety_factor_must_be_a_finite_number(value, shown):
    assert refusal(tiny_raw(), f"heldout.safety_factor={value}") == (
        f"`heldout.safety_factor` is expected to be a finite number, but got {shown}."
    )


def test_safety_factor_of_one_is_accepted_as_a_float():
    sf = tiny("heldout.safety_factor=1").heldout.safety_factor
    assert sf == 1.0 and type(sf) is float


def test_midpoints_must_be_a_boolean():
    assert refusal(tiny_raw(), "heldout.midpoints='yes'") == (
        "`heldout.midpoints` is expected to be true or false, but got 'yes'."
    )


# --- defaults and the normalised form -------------------------------------------------------


def test_defaults_of_a_minimal_spec():
    spec = parse_spec(minimal_raw())
    assert (spec.name, spec.description) == ("unnamed", "")
    assert (spec.convention, spec.attitude, spec.constrained) == ("consistent", False, False)
    assert spec.params == tl.HopperParams()
    assert spec.cost == tl.StanceCost()
    assert spec.solver == tl.SolverOptions()
    assert (spec.time_samples, spec.shard_size) == (101, 16)
    assert spec.heldout == HeldoutSpec(True, 64, 20240501, 2.0)
    assert grid.DEFAULT_SHARD_SIZE == 16


def test_heldout_and_gridspec_dataclass_defaults():
    h = HeldoutSpec()
    assert (h.midpoints, h.random_points, h.seed, h.safety_factor) == (True, 64, 20240501, 2.0)
    spec = tiny("problem.constrained=true")
    kwargs = {f.name: getattr(spec, f.name) for f in fields(GridSpec) if f.name != "constrained"}
    assert GridSpec(**kwargs).constrained is False


def test_to_dict_in_full():
    spec = parse_spec(apply_overrides(minimal_raw(), ["name='m'", "description='d'"]))
    assert spec.to_dict() == {
        "name": "m",
        "description": "d",
        "problem": {"convention": "consistent", "attitude": False},
        "params": tl.HopperParams().to_dict(),
        "cost": {"w_l": 1.0, "w_gamma": 1.0, "rho_u": 0.0, "rho_t": None},
        "solver": {"tol": 1e-6, "max_nodes": 2000, "time_limit": 10.0, "method": "collocation"},
        "axes": {"gamma": {"units": "rad", "values": [0.08, 0.1]}},
        "constants": {"dl": -2.45, "dx": 0.4},
        "library": {"time_samples": 101, "shard_size": 16},
        "heldout": {"midpoints": True, "random_points": 64, "seed": 20240501, "safety_factor": 2.0},
    }


def test_to_dict_names_constrained_only_when_set():
    assert tiny("problem.constrained=true").to_dict()["problem"] == {
        "convention": "consistent",
        "attitude": False,
        "constrained": True,
    }
    assert tiny("problem.constrained=false").to_dict()["problem"] == {
        "convention": "consistent",
        "attitude": False,
    }


@pytest.mark.parametrize(
    "overrides",
    [
        [],
        ["problem.constrained=true"],
        ["problem.attitude=true", "constants.psi_T=0.01", "problem.convention='paper'"],
        ["cost.rho_t=3.5", "solver.method='solve_bvp'", "axes.T={units='s', values=[0.2, 0.3]}"],
    ],
)
def test_to_dict_round_trips_through_parse_and_json(overrides):
    spec = tiny(*overrides)
    assert parse_spec(spec.to_dict()) == spec
    stored = json.loads(json.dumps(spec.to_dict(), sort_keys=True))  # as a library stores it
    again = parse_spec(stored)
    assert again.sha256 == spec.sha256 == spec_digest(stored)
    assert sorted(again.axis_names) == sorted(spec.axis_names)


def test_spec_pickles():
    spec = tiny("problem.attitude=true", "constants.psi_T=0.01")
    assert pickle.loads(pickle.dumps(spec)) == spec


def test_name_and_description_must_be_strings():
    msg = "`name` and `description` must be strings."
    assert refusal(tiny_raw(), "name=3") == msg
    assert refusal(tiny_raw(), "description=2024") == msg
    assert tiny("name='x'", "description='y z'").name == "x"


# --- digest ---------------------------------------------------------------------------------


def test_tiny_digest_is_the_one_the_committed_libraries_store():
    spec = tiny()
    assert spec.sha256 == TINY_DIGEST
    assert load_spec(TINY).sha256 == TINY_DIGEST
    assert spec_digest(spec.to_dict()) == TINY_DIGEST


def test_digest_ignores_name_and_description():
    base = tiny()
    other = tiny("name='other'", "description='another text'")
    assert other.to_dict() != base.to_dict()
    assert other.sha256 == base.sha256
    d = base.to_dict()
    assert spec_digest(d | {"name": "a"}) == spec_digest(d | {"description": "b"}) == base.sha256
    assert d["name"] == "tiny"  # spec_digest does not change its argument
    assert replace(base, name="x", description="y").sha256 == TINY_DIGEST


def _reversed(obj):
    """``obj`` with the key order of every table reversed, except the order of the axes."""
    if isinstance(obj, dict):
        keys = list(obj) if "gamma" in obj else list(reversed(obj))
        return {k: _reversed(obj[k]) for k in keys}
    return obj


def test_digest_is_stable_under_key_order():
    raw = tiny_raw()
    flipped = _reversed(raw)
    assert list(flipped) != list(raw) and list(flipped["solver"]) == list(reversed(raw["solver"]))
    assert parse_spec(flipped).sha256 == TINY_DIGEST
    assert spec_digest({"a": 1, "b": {"x": 1, "y": 2}}) == spec_digest(
        {"b": {"y": 2, "x": 1}, "a": 1}
    )


def test_digest_is_stable_under_equivalent_spellings():
    assert tiny("cost.rho_u=10000", "heldout.safety_factor=2").sha256 == TINY_DIGEST
    assert tiny("constants.gait_dx=0.4e0", "axes.dx.values=[3.5e-1, 0.45]").sha256 == TINY_DIGEST
    by_range = tiny("axes.gamma.start=0.0625", "axes.gamma.stop=0.125", "axes.gamma.count=3")
    by_values = tiny("axes.gamma.values=[0.0625, 0.09375, 0.125]")
    assert by_range.sha256 == by_values.sha256 != TINY_DIGEST


CHANGES = [
    ["problem.convention='paper'"],
    ["problem.attitude=true"],
    ["problem.constrained=true"],
    ["params.m=1.1"],
    ["params.mu=0.7"],
    ["cost.w_l=2.0"],
    ["cost.rho_u=1e3"],
    ["cost.rho_t=5.0"],
    ["solver.tol=1e-5"],
    ["solver.max_nodes=2001"],
    ["solver.time_limit=9.0"],
    ["solver.method='solve_bvp'"],
    ["axes.gamma.count=4"],
    ["axes.gamma.stop=0.12"],
    ["axes.dx.values=[0.35, 0.46]"],
    ["axes.dx.units='m/s'", "axes.dl=false", "constants.dy=-2.4"],
    ["axes.T={units='s', values=[0.2, 0.3]}"],
    ["constants.gait_apex=0.81"],
    ["constants.gait_dx=0.41"],
    ["constants.dpsi0=0.1"],
    ["library.time_samples=34"],
    ["library.shard_size=4"],
    ["heldout.midpoints=false"],
    ["heldout.random_points=7"],
    ["heldout.seed=12"],
    ["heldout.safety_factor=2.5"],
]


def test_digest_changes_with_every_value_that_determines_the_data():
    digests = [tiny(*c).sha256 for c in CHANGES]
    assert TINY_DIGEST not in digests
    assert len(set(digests)) == len(CHANGES)
    assert all(re.fullmatch("[0-9a-f]{64}", d) for d in digests)


# --- overrides ------------------------------------------------------------------------------


def test_override_values_are_toml_typed_or_else_strings():
    out = apply_overrides(
        {},
        [
            "a.int=3",
            "a.neg=-2",
            "a.float=1e3",
            "a.bool=true",
            "a.str='deg'",
            "a.bare=abc",
            "a.empty=",
            "a.list=[0.3, 0.4]",
            "a.table={units='s', values=[0.2]}",
            "a.eq='x=y'",
            " a.spaced  =  5 ",
        ],
    )
    assert out == {
        "a": {
            "int": 3,
            "neg": -2,
            "float": 1000.0,
            "bool": True,
            "str": "deg",
            "bare": "abc",
            "empty": "",
            "list": [0.3, 0.4],
            "table": {"units": "s", "values": [0.2]},
            "eq": "x=y",
            "spaced": 5,
        }
    }
    assert type(out["a"]["int"]) is int and type(out["a"]["float"]) is float


def test_overrides_make_nested_tables_and_apply_in_order():
    raw = {"name": "n", "cost": {"rho_u": 1.0}}
    out = apply_overrides(raw, ["x.y.z=1", "cost.rho_u=2", "cost.rho_u=3", "name='m'"])
    assert out == {"name": "m", "cost": {"rho_u": 3}, "x": {"y": {"z": 1}}}
    assert raw == {"name": "n", "cost": {"rho_u": 1.0}}  # the input is not changed


def test_overrides_do_not_change_the_raw_spec():
    raw = tiny_raw()
    before = copy.deepcopy(raw)
    apply_overrides(raw, ["axes.gamma=false", "axes.dx.start=0.3", "axes.dl.values=[-3.0, -2.0]"])
    assert raw == before


def test_override_without_equals_is_refused():
    with pytest.raises(GridSpecError) as info:
        apply_overrides(tiny_raw(), ["cost.rho_u"])
    assert str(info.value) == "override 'cost.rho_u' is expected to look like KEY.PATH=VALUE."


@pytest.mark.parametrize(
    ("override", "part"),
    [("name.x=1", "name"), ("cost.rho_u.x=1", "rho_u"), ("axes.dx.values.x=1", "values")],
)
def test_override_through_a_non_table_is_refused(override, part):
    with pytest.raises(GridSpecError) as info:
        apply_overrides(tiny_raw(), [override])
    assert str(info.value) == f"override {override!r}: `{part}` is not a table."


def test_override_false_removes_an_axis():
    raw = tiny_raw()
    out = apply_overrides(raw, ["axes.dx=false"])
    assert list(out["axes"]) == ["gamma", "dl"]
    spec = tiny("axes.dx=false", "constants.dx=0.4")
    assert spec.axis_names == ("gamma", "dl") and spec.constants_dict["dx"] == 0.4


def test_override_false_elsewhere_is_a_value():
    out = apply_overrides(tiny_raw(), ["problem.attitude=false", "heldout.midpoints=false"])
    assert out["problem"]["attitude"] is False and out["heldout"]["midpoints"] is False
    out = apply_overrides(tiny_raw(), ["axes.gamma.units=false", "axes.gamma=0"])
    assert out["axes"]["gamma"] == 0  # only `false` removes an axis
    out = apply_overrides(tiny_raw(), ["axes.gamma.units=false"])
    assert out["axes"]["gamma"]["units"] is False


def test_override_values_replace_a_range():
    out = apply_overrides(tiny_raw(), ["axes.gamma.values=[0.08, 0.1]"])
    assert out["axes"]["gamma"] == {"units": "rad", "values": [0.08, 0.1]}
    assert tiny("axes.gamma.values=[0.08, 0.1]").axes[0].values == (0.08, 0.1)


@pytest.mark.parametrize("key", ["start", "stop", "count"])
def test_override_range_replaces_values(key):
    out = apply_overrides(tiny_raw(), [f"axes.dx.{key}=3"])
    assert out["axes"]["dx"] == {"units": "m/s", key: 3}


def test_override_range_gives_a_range_axis():
    spec = tiny("axes.dx.start=0.25", "axes.dx.stop=0.5", "axes.dx.count=3")
    assert spec.axes[1] == AxisSpec("dx", (0.25, 0.375, 0.5), "m/s")


def test_override_of_units_keeps_the_range_and_values():
    out = apply_overrides(tiny_raw(), ["axes.gamma.units='rad'", "axes.dx.units='m/s'"])
    assert out["axes"] == tiny_raw()["axes"]


def test_range_and_values_keys_outside_axes_are_plain_keys():
    raw = {"t": {"u": {"values": [1], "start": 0, "count": 2}}}
    assert apply_overrides(raw, ["t.u.start=5"]) == {
        "t": {"u": {"values": [1], "start": 5, "count": 2}}
    }
    assert apply_overrides(raw, ["t.u.values=[2]"]) == {
        "t": {"u": {"values": [2], "start": 0, "count": 2}}
    }
    assert apply_overrides(raw, ["t.u=false"]) == {"t": {"u": False}}


def test_override_can_add_an_axis():
    spec = tiny("axes.T={units='s', values=[0.2, 0.3]}")
    assert spec.axis_names == ("gamma", "dx", "dl", "T") and spec.shape == (3, 2, 2, 2)
    assert spec.axes[3] == AxisSpec("T", (0.2, 0.3), "s")


def test_removing_a_missing_axis_is_refused():
    with pytest.raises(GridSpecError, match=r"no axis `gama` to remove; the axes are \['dl', "):
        load_spec(TINY, ["axes.gama=false"])


# --- grid points ----------------------------------------------------------------------------


def test_inputs_of_a_point_layer_axes_over_constants_over_defaults():
    raw = tiny_raw()
    del raw["constants"]["gait_dx"]
    raw["axes"]["gait_dx"] = {"units": "m/s", "values": [0.3, 0.5]}
    raw["constants"].update(gait_apex=0.9, dpsi0=0.25)
    spec = parse_spec(raw)
    assert spec.axis_names == ("gamma", "dx", "dl", "gait_dx") and spec.shape == (3, 2, 2, 2)
    assert spec.inputs(np.array([0.07, 0.45, -2.4, 0.5])) == {
        "gamma": 0.07,
        "dx": 0.45,
        "dl": -2.4,
        "gait_dx": 0.5,  # the axis, not the default 0.4
        "gait_apex": 0.9,  # the constant, not the default 0.8
        "dpsi0": 0.25,
        "psi_T": 0.0,
        "dpsi_T": 0.0,
    }
    with pytest.raises(ValueError):  # a point has one coordinate per axis
        spec.inputs(np.array([0.07, 0.45, -2.4]))


def test_problem_of_a_point_carries_the_spec():
    spec = tiny()
    p = spec.problem(np.array([0.09, 0.45, -2.5]))
    assert isinstance(p, tl.StanceProblem)
    assert p.params == spec.params and p.cost == spec.cost and p.cost.rho_u == 1e4
    assert (p.T, p.attitude, p.dpsi0, p.boundary.convention) == (None, None, 0.0, "consistent")
    expected = tl.problem_from_inputs(
        spec.inputs(np.array([0.09, 0.45, -2.5])), spec.params, spec.cost, "consistent", False
    )
    np.testing.assert_array_equal(p.boundary.start, expected.boundary.start)
    np.testing.assert_array_equal(p.boundary.end, expected.boundary.end)


def test_problem_of_a_point_with_fixed_time_and_attitude():
    spec = tiny(
        "problem.attitude=true",
        "problem.convention='paper'",
        "constants.psi_T=0.005",
        "constants.dpsi_T=-0.1",
        "constants.dpsi0=0.2",
        "axes.T={units='s', values=[0.24, 0.27]}",
    )
    p = spec.problem(np.array([0.09, 0.45, -2.5, 0.27]))
    assert p.T == 0.27 and p.dpsi0 == 0.2 and p.boundary.convention == "paper"
    assert (p.attitude.psi_T, p.attitude.dpsi_T) == (0.005, -0.1)


# --- presets and files ----------------------------------------------------------------------


def test_presets():
    assert grid.PRESETS == ("default", "large")
    here = Path(grid.__file__).parent / "presets"
    assert preset_path("default") == here / "default.toml"
    assert preset_path("large") == here / "large.toml"
    with pytest.raises(GridSpecError) as info:
        preset_path("huge")
    assert str(info.value) == "unknown preset 'huge'; presets are ('default', 'large')."


def test_load_spec_reads_presets():
    default = load_spec()
    assert load_spec("default") == default and default.name == "default"
    assert (default.time_samples, default.shard_size) == (101, 13)
    assert default.solver == tl.SolverOptions(tol=1e-6, max_nodes=2000, time_limit=10.0)
    assert default.constants_dict == {"dpsi0": 0.0, "gait_apex": 0.8, "gait_dx": 0.4}
    large = load_spec("large")
    assert large.name == "large" and large.shape == (11, 9, 9, 3)  # 2673 entries
    assert large.axes[3] == AxisSpec("gait_dx", (0.3, 0.4, 0.5), "m/s")
    assert large.heldout == HeldoutSpec(True, 400, 20240502, 2.0)


def test_load_spec_applies_overrides(tmp_path):
    f = tmp_path / "spec.toml"
    f.write_text(TINY.read_text(encoding="utf-8"), encoding="utf-8")
    assert load_spec(f) == load_spec(str(f)) == tiny()
    assert load_spec(f, ["heldout.seed=12"]).heldout.seed == 12
    assert load_spec("default", ["axes.gamma.count=3"]).shape == (3, 5, 5)


def test_load_spec_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(GridSpecError) as info:
        load_spec(path)
    assert str(info.value) == f"no grid spec at {str(path)!r} (presets: ('default', 'large'))."


def test_load_spec_not_utf8(tmp_path):
    path = tmp_path / "bin.toml"
    path.write_bytes(b'name = "x"\n\xff\xfe')
    with pytest.raises(GridSpecError) as info:
        load_spec(path)
    assert str(info.value) == (
        f"{str(path)!r} is not a TOML grid spec: not UTF-8 text (invalid start byte at byte 11)."
    )


def test_load_spec_directory(tmp_path):
    with pytest.raises(GridSpecError) as info:
        load_spec(tmp_path)
    assert str(info.value) == f"cannot read the grid spec {str(tmp_path)!r}: Is a directory."


def test_load_spec_invalid_toml(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("name = \n", encoding="utf-8")
    with pytest.raises(GridSpecError) as info:
        load_spec(path)
    assert str(info.value).startswith(f"{str(path)!r} is not valid TOML: ")


def test_load_spec_invalid_spec(tmp_path):
    path = tmp_path / "spec.toml"
    path.write_text(TINY.read_text(encoding="utf-8").replace("rho_u", "rho_uu"), encoding="utf-8")
    with pytest.raises(GridSpecError, match=re.escape("`cost` has unknown keys ['rho_uu']")):
        load_spec(path)


def test_public_names():
    assert set(grid.__all__) == {
        "GridSpecError",
        "InputSpec",
        "INPUTS",
        "AxisSpec",
        "HeldoutSpec",
        "GridSpec",
        "load_spec",
        "spec_digest",
        "parse_spec",
        "apply_overrides",
        "preset_path",
        "PRESETS",
        "DEFAULT_SHARD_SIZE",
    }
    assert all(hasattr(grid, n) for n in grid.__all__)
    assert grid.INPUTS is tl.STANCE_INPUTS
    assert issubclass(GridSpecError, ValueError) and issubclass(GridSpecError, tl.TrajlibError)


# --- the survivors of the first mutation run of jobs.grid ---------------------------------


@pytest.mark.parametrize("key", ["start", "stop", "count"])
def test_values_with_any_one_range_key_is_refused(key):
    raw = minimal_raw()
    raw["axes"]["gamma"][key] = 3 if key == "count" else 0.1
    assert refusal(raw) == "`axes.gamma` gives both `values` and a range."


def test_a_spec_with_every_input_an_axis_needs_no_constants_table():
    raw = {
        "axes": {
            "gamma": {"units": "rad", "values": [0.08, 0.1]},
            "dx": {"units": "m/s", "values": [0.4, 0.5]},
            "dl": {"units": "m/s", "values": [-2.45, -2.4]},
        }
    }
    spec = parse_spec(raw)
    assert [a.name for a in spec.axes] == ["gamma", "dx", "dl"]
    assert len(spec.constants) == 0


def test_constrained_with_attitude_is_refused_with_its_reason():
    msg = refusal(minimal_raw(), "problem.constrained=true", "problem.attitude=true")
    assert msg == (
        "`problem.constrained = true` needs `problem.attitude = false`: the constrained "
        "solve has no attitude targets."
    )


def test_an_integer_at_the_float_limit_is_taken_as_that_float():
    """Only integers beyond the float range are refused as such; the limit itself converts
    to the float ``sys.float_info.max`` (a positive mass, which the core takes)."""
    import sys

    top = int(sys.float_info.max)
    assert tiny(f"params.m={top}").params.m == sys.float_info.max
    beyond = refusal(minimal_raw(), f"params.m={top * 2}")
    assert beyond.startswith("`params.m` is expected to be a finite number")


def test_build_names_the_section_of_a_field_the_dataclass_does_not_know():
    with pytest.raises(GridSpecError) as info:
        grid._build(tl.HopperParams, {"bogus": 1.0}, "params")
    msg = str(info.value)
    assert msg.startswith("`params`: ") and "bogus" in msg
