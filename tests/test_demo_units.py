"""The demo's bookkeeping (``jobs/demo.py``) against values written out in the test.

No simulation, build or service is run: the table, the criteria, the options and the
figures are fed hand-made run results, and each expectation is computed by hand here.

- ``_cell`` and ``comparison_table``: hand-made rows and summaries, the combined cells (sum,
  worst run, median of runs; None and NaN skipped) formatted as each row's format says,
  the rows and columns that appear, the fallback and plan rows, the table's layout.
- ``_ratio`` and ``criteria``: issue 11's smoothness criteria (docs/simulator.md, the demo's
  docstring) at their thresholds exactly (PASS) and just beyond (FAIL): |Δτ| at liftoff
  PD / library >= 100 at every noise level, the paper's jerk at touchdown PD / library
  >= 100 and |Δγ̇| at touchdown <= 1e-3 rad/s noise-free only, in-phase RMS jerk
  library / BVP <= 1.10; which runs are paired and the numbers each entry reports.
- ``_seeds`` and the option parser: the defaults the README and docstring give, values at
  each bound accepted, one step beyond refused with a one-line message; ``main``'s exit
  codes and messages on the paths that stop before the service starts.
- ``ensure_library`` on the committed ``tests/data/stance-library-1.2.0.h5`` (no build)
  and on a file that is no library; ``shift_cost`` on that library (a few fresh solves of
  ~20 ms) against the lookup's own query and solve compared in the test.
- ``_figures`` on hand-made records: the four documented PNG files, their size in pixels
  (8 × 4 in at 120 dpi), and a curve drawn only for a record with a 2nd touchdown.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import struct
from pathlib import Path

import numpy as np
import pytest

import trajlib as tl
from jobs import demo
from jobs.assemble import channel_errors
from jobs.study import RunResult, RunSpec, UsageError, cached_library
from trajlib.sim.record import SimRecord

LIBRARY = Path(__file__).parent / "data" / "stance-library-1.2.0.h5"
NAN = math.nan

# ----------------------------------------------------------------------------------------
# constants the docs state


def test_exit_codes_and_constants_are_the_documented_ones():
    # the module docstring: 0 done, 2 library, 3 bad option, 4 I/O, 6 service
    assert (demo.EXIT_OK, demo.EXIT_LIBRARY, demo.EXIT_USAGE, demo.EXIT_IO) == (0, 2, 3, 4)
    assert demo.EXIT_SERVICE == 6
    # the column order of the table (tests/test_demo.py: library, pd, bvp per condition)
    assert demo.CONTROLLER_NAMES == ("library", "pd", "bvp")
    assert demo.MS == 1000.0
    assert sorted(demo.__all__) == sorted(
        ["main", "comparison_table", "criteria", "shift_cost", "TABLE_ROWS"]
    )


# ----------------------------------------------------------------------------------------
# _cell


@pytest.mark.parametrize(
    "values, how, fmt, text",
    [
        ([20, None, 17, NAN, 3], "sum", "d", "40"),
        ([0, 0], "sum", "d", "0"),
        ([2.7], "max", "d", "2"),  # an integer format truncates
        ([1.5, None, 0.25, NAN], "max", ".3g", "1.5"),
        ([-1.0, -3.0], "max", ".3g", "-1"),
        ([0.0], "max", ".3g", "0"),
        ([2.25e6, 1.99e6], "max", ".3g", "2.25e+06"),
        ([87.0712], "max", ".4g", "87.07"),
        ([1234567.0], "max", ".4g", "1.235e+06"),
        ([3.0, 1.0, 2.0, 10.0], "median", ".3g", "2.5"),
        ([10.3, 9.6, 33.9], "median", ".3g", "10.3"),
        ([NAN, 4.0, None, 3.0], "median", ".3g", "3.5"),
        ([np.float64("nan"), np.float64(2.0)], "max", ".3g", "2"),
        ([0.5, 0.25], "sum", ".3g", "0.75"),
        ([], "sum", "d", "-"),
        ([None, NAN], "max", ".3g", "-"),
        ([None], "median", ".3g", "-"),
    ],
)
def test_cell_combines_the_measured_values_and_formats_them(values, how, fmt, text):
    assert demo._cell(values, how, fmt) == text


# ----------------------------------------------------------------------------------------
# TABLE_ROWS and comparison_table

ROW_LABELS = [
    "hops completed",
    "failures",
    "paper's jerk at touchdown, max (rad/s³)",
    "paper's jerk at liftoff, max (rad/s³)",
    "|Δγ̇| at touchdown, max (rad/s)",
    "|Δτ| at touchdown, max (N·m)",
    "|Δτ| at liftoff, max (N·m)",
    "in-phase jerk, RMS (rad/s³)",
    "in-phase jerk, peak (rad/s³)",
    "in-phase ∫j² dt per hop, median",
    "peak hip torque (N·m)",
    "peak leg force (N)",
    "steps with τ saturated",
    "touchdown-angle error, max (rad)",
    "apex height error after 3 hops (m)",
    "apex speed error after 3 hops (m/s)",
    "max |ψ| (rad)",
    "time per touchdown, median (ms)",
    "time per liftoff, median (ms)",
    "  of it the query (HTTP), median (ms)",
]
# counts add up, jumps/peaks/errors take the worst run, times the median of the runs
ROW_HOW = ["sum", "sum"] + ["max"] * 10 + ["sum"] + ["max"] * 4 + ["median"] * 3
ROW_FMT = ["d", "d"] + [".3g"] * 5 + [".4g"] * 3 + [".3g", ".3g", "d"] + [".3g"] * 4 + [".3g"] * 3


def test_table_rows_are_the_documented_rows_combined_and_formatted_as_stated():
    assert [r[0] for r in demo.TABLE_ROWS] == ROW_LABELS
    assert [r[2] for r in demo.TABLE_ROWS] == ROW_HOW
    assert [r[3] for r in demo.TABLE_ROWS] == ROW_FMT


def _run(controller, level, seed, row, integral=None) -> tuple[RunSpec, RunResult]:
    summary = {"jerk": {"all": {"per_hop": {"integral_median": integral}}}}
    return RunSpec(controller, level, seed), RunResult(row=row, summary=summary, extras={})


LIB_A = dict(
    hops=20,
    failure="",
    paper_jerk_td_max=2.28e4,
    paper_jerk_lo_max=1530.0,
    dgamma_jump_td_max=3.7e-4,
    tau_jump_td_max=1.2e-3,
    tau_jump_lo_max=0.0105,
    jerk_rms=87.0712,
    jerk_peak=412.3456,
    peak_tau=0.85,
    peak_F=45.2,
    tau_saturated_steps=0,
    td_angle_error_max=7.7e-6,
    apex_height_error_max=1.0e-5,
    apex_speed_error_max=5.4e-6,
    max_abs_psi=0.017,
    time_td_median_s=0.0103,
    time_lo_median_s=0.0021,
    query_median_s=0.003,
    plans_library=19,
    plans_online=1,
    plans_pd=0,
    fallback_deadline=1,
    fallback_outside_grid=0,
    fallback_infeasible=0,
)
LIB_B = dict(
    hops=17,
    failure="fell",
    paper_jerk_td_max=2.25e6,
    paper_jerk_lo_max=990.0,
    dgamma_jump_td_max=0.062,
    tau_jump_td_max=0.5,
    tau_jump_lo_max=0.038,
    jerk_rms=105.66,
    jerk_peak=399.0,
    peak_tau=1.82,
    peak_F=45.4,
    tau_saturated_steps=3,
    td_angle_error_max=1.7e-3,
    apex_height_error_max=2.8e-4,
    apex_speed_error_max=2.3e-3,
    max_abs_psi=0.052,
    time_td_median_s=0.0096,
    time_lo_median_s=0.0019,
    query_median_s=0.004,
    plans_library=14,
    plans_online=2,
    plans_pd=1,
    fallback_deadline=2,
    fallback_outside_grid=1,
    fallback_infeasible=0,
    fallback_bogus=5,  # not a fallback cause: no row
)
LIB_C = dict(
    hops=20,
    failure="",
    paper_jerk_td_max=1.99e6,
    paper_jerk_lo_max=2000.0,
    dgamma_jump_td_max=0.051,
    tau_jump_td_max=0.25,
    tau_jump_lo_max=0.05,
    jerk_rms=106.37,
    jerk_peak=500.5,
    peak_tau=1.62,
    peak_F=45.3,
    tau_saturated_steps=4,
    td_angle_error_max=2.1e-3,
    apex_height_error_max=4.3e-4,
    apex_speed_error_max=2.8e-3,
    max_abs_psi=0.042,
    time_td_median_s=0.0339,
    time_lo_median_s=0.0025,
    query_median_s=NAN,  # no library answer: skipped
    plans_library=16,
    plans_online=0,
    plans_pd=4,
    fallback_deadline=0,
    fallback_outside_grid=0,
    fallback_infeasible=0,
)
PD_ROW = dict(
    hops=20,
    failure="",
    paper_jerk_td_max=1.72e7,
    paper_jerk_lo_max=3.1e6,
    dgamma_jump_td_max=0.364,
    tau_jump_td_max=0.29,
    tau_jump_lo_max=5.24,
    jerk_rms=193.0,
    jerk_peak=2.5e5,
    peak_tau=5.0,
    peak_F=47.3,
    tau_saturated_steps=12,
    td_angle_error_max=1.4e-3,
    apex_height_error_max=2.0e-3,
    apex_speed_error_max=0.133,
    max_abs_psi=0.313,
    time_td_median_s=2e-6,
    time_lo_median_s=1e-6,
)
LIB_COLUMN = {
    "hops completed": "57",
    "failures": "1",
    "paper's jerk at touchdown, max (rad/s³)": "2.25e+06",
    "paper's jerk at liftoff, max (rad/s³)": "2e+03",
    "|Δγ̇| at touchdown, max (rad/s)": "0.062",
    "|Δτ| at touchdown, max (N·m)": "0.5",
    "|Δτ| at liftoff, max (N·m)": "0.05",
    "in-phase jerk, RMS (rad/s³)": "106.4",
    "in-phase jerk, peak (rad/s³)": "500.5",
    "in-phase ∫j² dt per hop, median": "2346",
    "peak hip torque (N·m)": "1.82",
    "peak leg force (N)": "45.4",
    "steps with τ saturated": "7",
    "touchdown-angle error, max (rad)": "0.0021",
    "apex height error after 3 hops (m)": "0.00043",
    "apex speed error after 3 hops (m/s)": "0.0028",
    "max |ψ| (rad)": "0.052",
    "time per touchdown, median (ms)": "10.3",
    "time per liftoff, median (ms)": "2.1",
    "  of it the query (HTTP), median (ms)": "3.5",
    "fallbacks: deadline": "3",
    "fallbacks: outside_grid": "1",
    "plans from the online solve / PD": "3 / 5",
}
PD_COLUMN = {
    "hops completed": "20",
    "failures": "0",
    "paper's jerk at touchdown, max (rad/s³)": "1.72e+07",
    "paper's jerk at liftoff, max (rad/s³)": "3.1e+06",
    "|Δγ̇| at touchdown, max (rad/s)": "0.364",
    "|Δτ| at touchdown, max (N·m)": "0.29",
    "|Δτ| at liftoff, max (N·m)": "5.24",
    "in-phase jerk, RMS (rad/s³)": "193",
    "in-phase jerk, peak (rad/s³)": "2.5e+05",
    "in-phase ∫j² dt per hop, median": "8.765e+04",
    "peak hip torque (N·m)": "5",
    "peak leg force (N)": "47.3",
    "steps with τ saturated": "12",
    "touchdown-angle error, max (rad)": "0.0014",
    "apex height error after 3 hops (m)": "0.002",
    "apex speed error after 3 hops (m/s)": "0.133",
    "max |ψ| (rad)": "0.313",
    "time per touchdown, median (ms)": "0.002",
    "time per liftoff, median (ms)": "0.001",
    "  of it the query (HTTP), median (ms)": "-",
    "fallbacks: deadline": "-",
    "fallbacks: outside_grid": "-",
    "plans from the online solve / PD": "-",
}


def _columns() -> dict:
    return {
        "library n0": [
            _run("library", 0.0, 0, LIB_A, integral=1234.5678),
            _run("library", 0.0, 1, LIB_B, integral=2345.6),
            _run("library", 0.0, 2, LIB_C, integral=None),
        ],
        "pd n0": [_run("pd", 0.0, 0, PD_ROW, integral=87654.3)],
        "bvp n0": [],
    }


def test_comparison_table_cells_are_the_combined_runs_of_each_column():
    _, cells = demo.comparison_table(_columns())
    # the fixed rows, then the fallback causes that occurred (sorted), then the plans
    assert list(cells) == ROW_LABELS + [
        "fallbacks: deadline",
        "fallbacks: outside_grid",
        "plans from the online solve / PD",
    ]
    assert {label: c["library n0"] for label, c in cells.items()} == LIB_COLUMN
    assert {label: c["pd n0"] for label, c in cells.items()} == PD_COLUMN
    # a column without runs is all dashes
    assert {c["bvp n0"] for c in cells.values()} == {"-"}
    assert all(list(c) == ["library n0", "pd n0", "bvp n0"] for c in cells.values())


def test_comparison_table_text_is_one_line_per_row_aligned_in_columns():
    text, cells = demo.comparison_table(_columns())
    lines = text.split("\n")
    labels = list(cells)
    assert len(lines) == 1 + len(labels) == 24
    width = len("paper's jerk at touchdown, max (rad/s³)")  # the longest label: 39
    assert width == 39 == max(len(label) for label in labels)
    # columns 12 wide (the shortest allowed; the names are 10 and 6 characters)
    assert lines[0] == " " * width + "  library n0" + "       pd n0" + "      bvp n0"
    assert (
        lines[1]
        == "hops completed".ljust(width) + " " * 10 + "57" + " " * 10 + "20" + " " * 11 + "-"
    )
    assert lines[-1] == (
        "plans from the online solve / PD".ljust(width)
        + "       3 / 5"
        + " " * 11
        + "-" * 1
        + " " * 11
        + "-"
    )
    for line, label in zip(lines[1:], labels, strict=True):
        assert line.startswith(label.ljust(width)) and len(line) == width + 36


def test_comparison_table_widens_the_columns_for_a_long_name():
    name = "a-column-named-at-length"  # 24 characters: columns 25 wide
    text, cells = demo.comparison_table({name: [_run("pd", 1.0, 3, PD_ROW, integral=1.0)]})
    lines = text.split("\n")
    width = len("paper's jerk at touchdown, max (rad/s³)")
    assert lines[0] == " " * width + " " + name
    assert lines[1] == "hops completed".ljust(width) + " " * 23 + "20"
    # no library run: no fallback rows, and the plans row is a dash
    assert list(cells) == ROW_LABELS + ["plans from the online solve / PD"]
    assert cells["plans from the online solve / PD"] == {name: "-"}


def test_comparison_table_shows_a_fallback_cause_only_where_it_occurred():
    quiet = dict(LIB_A, fallback_deadline=0, plans_online=0, plans_pd=0)
    loud = dict(LIB_A, fallback_online_failed=2, fallback_deadline=0, plans_pd=2)
    _, cells = demo.comparison_table(
        {
            "library n0": [_run("library", 0.0, 0, quiet, 1.0)],
            "library n1": [_run("library", 1.0, 0, loud, 1.0)],
        }
    )
    assert [k for k in cells if k.startswith("fallbacks")] == ["fallbacks: online_failed"]
    # a library run that did not fall back counts 0; one without the key would be a dash
    assert cells["fallbacks: online_failed"] == {"library n0": "-", "library n1": "2"}
    assert cells["plans from the online solve / PD"] == {
        "library n0": "0 / 0",
        "library n1": "1 / 2",
    }


# ----------------------------------------------------------------------------------------
# _ratio and criteria


@pytest.mark.parametrize(
    "a, b, expected",
    [
        (3.0, 1.5, 2.0),
        (6.25, 0.0625, 100.0),
        (0.0, 2.0, 0.0),
        (1.0, 0.0, math.inf),
        (1.0, -0.0, math.inf),
        (0.0, 0.0, math.inf),
        (1.0, math.inf, 0.0),
        (math.inf, 2.0, math.inf),
        (-4.0, 2.0, -2.0),
    ],
)
def test_ratio(a, b, expected):
    assert demo._ratio(a, b) == expected


@pytest.mark.parametrize("a, b", [(NAN, 1.0), (1.0, NAN), (math.inf, math.inf)])
def test_ratio_of_unmeasured_values_is_nan(a, b):
    assert math.isnan(demo._ratio(a, b))


def _res(controller, level, seed, **row):
    return RunSpec(controller, level, seed), RunResult(row=row, summary={}, extras={})


def _lib(level, seed, tau=0.0625, paper=2.0e4, dgamma=5e-4, rms=2.0):
    return _res(
        "library",
        level,
        seed,
        tau_jump_lo_max=tau,
        paper_jerk_td_max=paper,
        dgamma_jump_td_max=dgamma,
        jerk_rms=rms,
    )


def _ref(controller, level, seed, tau=6.25, paper=2.0e6, dgamma=0.36, rms=2.0):
    return _res(
        controller,
        level,
        seed,
        tau_jump_lo_max=tau,
        paper_jerk_td_max=paper,
        dgamma_jump_td_max=dgamma,
        jerk_rms=rms,
    )


def _by_name(entries):
    return {e["name"]: e for e in entries}


TAU = "|Δτ| at liftoff, PD / library"
PAPER = "paper's jerk at touchdown, PD / library"
DGAMMA = "|Δγ̇| at touchdown (rad/s)"
RMS = "in-phase RMS jerk, library / BVP"


def test_criteria_noise_free_are_the_four_in_order_with_their_numbers():
    results = [
        _lib(0.0, 0, tau=0.0105, paper=2.28e4, dgamma=3.7e-4, rms=87.07),
        _ref("pd", 0.0, 0, tau=5.24, paper=1.72e7, dgamma=0.364, rms=193.0),
        _ref("bvp", 0.0, 0, tau=0.0106, paper=2.27e4, dgamma=3.7e-4, rms=87.08),
    ]
    out = demo.criteria(results)
    assert out == [
        {
            "name": TAU,
            "condition": "noise 0, seed 0",
            "library": 0.0105,
            "reference": 5.24,
            "measured": 5.24 / 0.0105,
            "required": ">= 100",
            "passed": True,
        },
        {
            "name": PAPER,
            "condition": "noise 0, seed 0",
            "library": 2.28e4,
            "reference": 1.72e7,
            "measured": 1.72e7 / 2.28e4,
            "required": ">= 100",
            "passed": True,
        },
        {
            "name": DGAMMA,
            "condition": "noise 0, seed 0",
            "library": 3.7e-4,
            "reference": None,
            "measured": 3.7e-4,
            "required": "<= 0.001",
            "passed": True,
        },
        {
            "name": RMS,
            "condition": "noise 0, seed 0",
            "library": 87.07,
            "reference": 87.08,
            "measured": 87.07 / 87.08,
            "required": "<= 1.1",
            "passed": True,
        },
    ]
    assert all(type(e["passed"]) is bool for e in out)


def test_criteria_pair_each_noisy_library_run_with_the_references_of_its_seed():
    results = [
        _lib(0.0, 0),
        _lib(1.0, 0, tau=0.038, rms=105.7),
        _lib(1.0, 1, tau=0.05, rms=106.0),
        _ref("pd", 0.0, 0),
        _ref("bvp", 0.0, 0),
        _ref("pd", 1.0, 0, tau=5.26),
        _ref("pd", 1.0, 1, tau=4.0),
        _ref("bvp", 1.0, 0, rms=104.0),
        _ref("bvp", 1.0, 1, rms=112.0),
    ]
    out = demo.criteria(results)
    assert [(e["condition"], e["name"]) for e in out] == [
        ("noise 0, seed 0", TAU),
        ("noise 0, seed 0", PAPER),
        ("noise 0, seed 0", DGAMMA),
        ("noise 0, seed 0", RMS),
        # the paper's jerk and |Δγ̇| are noise-free criteria only
        ("noise 1, seed 0", TAU),
        ("noise 1, seed 0", RMS),
        ("noise 1, seed 1", TAU),
        ("noise 1, seed 1", RMS),
    ]
    s0_tau, s0_rms, s1_tau, s1_rms = out[4:]
    assert (s0_tau["library"], s0_tau["reference"]) == (0.038, 5.26)
    assert s0_tau["measured"] == 5.26 / 0.038 and s0_tau["passed"]
    assert (s1_tau["library"], s1_tau["reference"]) == (0.05, 4.0)
    assert s1_tau["measured"] == 80.0 and not s1_tau["passed"]  # 4.0 / 0.05, below 100
    assert (s0_rms["library"], s0_rms["reference"]) == (105.7, 104.0)
    assert s0_rms["measured"] == 105.7 / 104.0 and s0_rms["passed"]
    assert (s1_rms["library"], s1_rms["reference"]) == (106.0, 112.0)
    assert s1_rms["measured"] == 106.0 / 112.0 and s1_rms["passed"]


def test_criteria_without_a_reference_run_leave_its_criteria_out():
    # no PD: no ratio to the PD; no BVP: no RMS; |Δγ̇| needs no reference
    only_lib = demo.criteria([_lib(0.0, 0), _ref("pd", 1.0, 0), _ref("bvp", 0.0, 1)])
    assert [e["name"] for e in only_lib] == [DGAMMA]
    with_pd = demo.criteria([_ref("pd", 0.0, 0), _lib(0.0, 0)])
    assert [e["name"] for e in with_pd] == [TAU, PAPER, DGAMMA]
    with_bvp = demo.criteria([_lib(1.0, 2), _ref("bvp", 1.0, 2)])
    assert [(e["name"], e["condition"]) for e in with_bvp] == [(RMS, "noise 1, seed 2")]
    # references without a library run are judged on nothing
    assert demo.criteria([_ref("pd", 0.0, 0), _ref("bvp", 0.0, 0)]) == []
    assert demo.criteria([]) == []


def test_criteria_condition_names_the_noise_level_and_seed():
    out = demo.criteria([_lib(2.5, 7), _ref("bvp", 2.5, 7)])
    assert out[0]["condition"] == "noise 2.5, seed 7"


@pytest.mark.parametrize(
    "pd_tau, passed",
    [(6.25, True), (7.0, True), (6.24375, False)],  # ratios 100 exactly, 112, 99.9
)
@pytest.mark.parametrize("level", [0.0, 1.0])
def test_the_liftoff_torque_jump_must_be_at_least_100_times_smaller(pd_tau, passed, level):
    (e,) = [
        x
        for x in demo.criteria([_lib(level, 0, tau=0.0625), _ref("pd", level, 0, tau=pd_tau)])
        if x["name"] == TAU
    ]
    assert e["measured"] == pd_tau / 0.0625
    assert e["passed"] is passed
    assert (e["library"], e["reference"]) == (0.0625, pd_tau)


@pytest.mark.parametrize("pd_paper, passed", [(2.0e6, True), (2.1e6, True), (1.998e6, False)])
def test_the_noise_free_touchdown_jerk_must_be_at_least_100_times_lower(pd_paper, passed):
    out = _by_name(demo.criteria([_lib(0.0, 0, paper=2.0e4), _ref("pd", 0.0, 0, paper=pd_paper)]))
    e = out[PAPER]
    assert e["measured"] == pd_paper / 2.0e4  # 100 exactly, 105, 99.9
    assert e["passed"] is passed
    assert (e["library"], e["reference"]) == (2.0e4, pd_paper)


def test_a_zero_library_torque_jump_passes_with_an_infinite_ratio():
    out = _by_name(demo.criteria([_lib(0.0, 0, tau=0.0), _ref("pd", 0.0, 0, tau=5.0)]))
    assert out[TAU]["measured"] == math.inf and out[TAU]["passed"]


@pytest.mark.parametrize("lib_tau", [NAN, 0.0625])
def test_an_unmeasured_ratio_fails(lib_tau):
    pd_tau = NAN if lib_tau == 0.0625 else 6.25
    out = _by_name(demo.criteria([_lib(1.0, 0, tau=lib_tau), _ref("pd", 1.0, 0, tau=pd_tau)]))
    assert math.isnan(out[TAU]["measured"]) and out[TAU]["passed"] is False


def test_an_unmeasured_reference_does_not_pass_against_a_zero_library_value():
    out = _by_name(demo.criteria([_lib(1.0, 0, tau=0.0), _ref("pd", 1.0, 0, tau=NAN)]))
    assert out[TAU]["passed"] is False


@pytest.mark.parametrize(
    "dgamma, passed", [(1e-3, True), (9.99e-4, True), (0.0, True), (1.0001e-3, False), (NAN, False)]
)
def test_the_noise_free_leg_rate_jump_must_be_at_most_1e_3(dgamma, passed):
    (e,) = demo.criteria([_lib(0.0, 0, dgamma=dgamma)])
    assert e["name"] == DGAMMA and e["passed"] is passed
    assert e["measured"] == dgamma or (math.isnan(dgamma) and math.isnan(e["measured"]))
    assert e["reference"] is None and e["required"] == "<= 0.001"


def test_the_leg_rate_jump_is_not_judged_in_noisy_runs():
    # 0.05 rad/s would fail the noise-free bound; at noise 1 there is no such criterion
    assert demo.criteria([_lib(1.0, 0, dgamma=0.05)]) == []


@pytest.mark.parametrize(
    "lib_rms, passed",
    # BVP 2.0: ratios 1.10 exactly (2.2 = 2 × 1.1 in binary), 1.0, 0.5, 1.10005, 1.1001
    [(2.2, True), (2.0, True), (1.0, True), (2.2001, False), (2.2002, False)],
)
@pytest.mark.parametrize("level", [0.0, 1.0])
def test_the_in_phase_rms_jerk_may_be_at_most_10_percent_above_the_bvp(lib_rms, passed, level):
    (e,) = [
        x
        for x in demo.criteria([_lib(level, 1, rms=lib_rms), _ref("bvp", level, 1, rms=2.0)])
        if x["name"] == RMS
    ]
    assert e["measured"] == lib_rms / 2.0
    assert e["passed"] is passed
    assert (e["library"], e["reference"], e["required"]) == (lib_rms, 2.0, "<= 1.1")


def test_a_zero_bvp_rms_fails_the_rms_criterion():
    (e,) = demo.criteria([_lib(1.0, 0, rms=1.0), _ref("bvp", 1.0, 0, rms=0.0)])
    assert e["measured"] == math.inf and e["passed"] is False


# ----------------------------------------------------------------------------------------
# _seeds, the parser and main's early exits


@pytest.mark.parametrize(
    "text, seeds",
    [("0", (0,)), ("0,1,2", (0, 1, 2)), ("7", (7,)), (" 3,4 ", (3, 4)), ("2,2", (2, 2))],
)
def test_seeds_accepts_integers_from_0(text, seeds):
    assert demo._seeds(text) == seeds


@pytest.mark.parametrize(
    "text, bad",
    [
        ("-1", "'-1'"),
        ("0,-1", "'-1'"),
        ("1,a", "'a'"),
        ("", "''"),
        ("1,,2", "''"),
        ("1.5", "'1.5'"),
    ],
)
def test_seeds_refuses_anything_else_on_one_line(text, bad):
    with pytest.raises(argparse.ArgumentTypeError) as info:
        demo._seeds(text)
    assert str(info.value) == (
        f"must be integers >= 0, comma-separated: must be a non-negative integer, got {bad}"
    )


def test_parser_defaults_are_the_documented_run():
    # README: out/library/default.h5, 20 hops, noise level 1 with seeds 0-2, out/demo;
    # docs/simulator.md: the first 20 shifted touchdowns, the 10 ms deadline, BVP on the
    # library's cost
    p = demo._parser()
    assert p.prog == "hopper-demo"
    assert p.description == (
        "``hopper-demo`` (``make demo``): the library controller hopping on served plans, "
        "end to end."
    )
    a = p.parse_args([])
    assert vars(a) == {
        "library": Path("out/library/default.h5"),
        "out": Path("out/demo"),
        "hops": 20,
        "noise": 1.0,
        "seeds": (0, 1, 2),
        "deadline": 0.01,
        "bvp_cost": "library",
        "workers": 2,
        "shift_points": 20,
        "no_figures": False,
        "no_progress": False,
    }


def test_parser_accepts_each_bound_and_the_flags():
    a = demo._parser().parse_args(
        [
            "--library",
            "x.h5",
            "--out",
            "o",
            "--hops",
            "1",
            "--noise",
            "0",
            "--seeds",
            "0",
            "--deadline",
            "1e-9",
            "--bvp-cost",
            "paper",
            "-j",
            "1",
            "--shift-points",
            "0",
            "--no-figures",
            "--no-progress",
        ]
    )
    assert (a.library, a.out, a.hops, a.noise, a.seeds) == (Path("x.h5"), Path("o"), 1, 0.0, (0,))
    assert (a.deadline, a.bvp_cost, a.workers, a.shift_points) == (1e-9, "paper", 1, 0)
    assert a.no_figures and a.no_progress
    assert demo._parser().parse_args(["--noise", "2.5", "--hops", "50"]).noise == 2.5


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--hops", "0"], "argument --hops: must be an integer >= 1, got '0'"),
        (["--hops", "1.5"], "argument --hops: must be an integer >= 1, got '1.5'"),
        (["--noise=-1e-9"], "argument --noise: must be a number >= 0, got '-1e-9'"),
        (["--noise", "inf"], "argument --noise: must be a number >= 0, got 'inf'"),
        (["--noise", "nan"], "argument --noise: must be a number >= 0, got 'nan'"),
        (["--deadline", "0"], "argument --deadline: must be a number > 0, got '0'"),
        (["--deadline", "-0.01"], "argument --deadline: must be a number > 0, got '-0.01'"),
        (
            ["--shift-points", "-1"],
            "argument --shift-points: must be a non-negative integer, got '-1'",
        ),
        (
            ["--seeds", "0,-1"],
            "argument --seeds: must be integers >= 0, comma-separated: "
            "must be a non-negative integer, got '-1'",
        ),
        (
            ["--bvp-cost", "x"],
            "argument --bvp-cost: invalid choice: 'x' (choose from 'paper', 'library')",
        ),
        # a run of whitespace in a message is folded into one space
        (
            ["--bvp-cost", "a  \n b"],
            "argument --bvp-cost: invalid choice: 'a \\n b' (choose from 'paper', 'library')",
        ),
        (["--workers", "0"], "`--workers` must be an integer >= 1, but got 0."),
        (["-j", "-2"], "`--workers` must be an integer >= 1, but got -2."),
        (["--bogus"], "unrecognized arguments: --bogus"),
    ],
)
def test_a_bad_option_is_one_line_and_exit_3_before_anything_is_written(
    argv, message, tmp_path, capsys
):
    out = tmp_path / "demo"
    assert demo.main([*argv, "--out", str(out)]) == demo.EXIT_USAGE
    printed = capsys.readouterr()
    assert printed.err == f"hopper-demo: error: {message}\n"
    assert printed.out == ""
    assert not out.exists()


def test_an_output_directory_that_cannot_be_made_is_exit_4(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    out = blocker / "sub"
    assert demo.main(["--out", str(out), "--library", str(LIBRARY)]) == demo.EXIT_IO
    err = capsys.readouterr().err
    assert err.startswith(f"hopper-demo: cannot create the output directory {out}: ")
    assert err.count("\n") == 1


def test_a_file_that_is_no_library_is_exit_2_with_its_problem(tmp_path, capsys):
    bad = tmp_path / "bad.h5"
    bad.write_text("no")
    out = tmp_path / "demo"
    assert demo.main(["--library", str(bad), "--out", str(out)]) == demo.EXIT_LIBRARY
    printed = capsys.readouterr()
    assert printed.out == f"library {bad}: None/None converged, INVALID\n"
    (line,) = printed.err.splitlines()
    assert line.startswith("PROBLEM: LibraryUnreadableError: ")
    assert "is not a readable HDF5 file" in line
    assert out.is_dir() and list(out.iterdir()) == []  # nothing written but the directory


def test_a_library_that_cannot_be_written_is_exit_4(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    lib = blocker / "lib.h5"  # missing: the build starts and cannot make its directory
    assert demo.main(["--library", str(lib), "--out", str(tmp_path / "o")]) == demo.EXIT_IO
    err = capsys.readouterr().err.splitlines()
    assert err == [
        f"hopper-demo: no library at {lib}; building the default preset",
        f"hopper-demo: the library: [Errno 17] File exists: '{blocker}'",
    ]


def test_a_library_path_the_build_refuses_is_exit_2(tmp_path, capsys):
    lib = tmp_path / "missing" / ".."  # does not exist, and names no file
    assert demo.main(["--library", str(lib), "--out", str(tmp_path / "o")]) == demo.EXIT_LIBRARY
    err = capsys.readouterr().err.splitlines()
    assert err == [
        f"hopper-demo: no library at {lib}; building the default preset",
        f"hopper-demo: the library build failed: `--out` must name a file, but got '{lib}'.",
    ]


def test_usage_error_is_what_the_parser_raises():
    with pytest.raises(UsageError, match="argument --hops"):
        demo._parser().parse_args(["--hops", "-3"])


# ----------------------------------------------------------------------------------------
# ensure_library (no build) and shift_cost on the committed library


def test_ensure_library_validates_an_existing_library_without_building():
    info = demo.ensure_library(LIBRARY, progress=False, workers=1)
    # the committed 1.2.0 file: the tiny spec, 3 × 2 × 2 entries, all converged
    assert info == {
        "path": str(LIBRARY),
        "built": False,
        "valid": True,
        "problems": [],
        "converged": 12,
        "entries": 12,
    }


def test_ensure_library_reports_a_file_that_is_no_library(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_text("no")
    info = demo.ensure_library(bad, progress=False, workers=1)
    assert set(info) == {"path", "built", "valid", "problems", "converged", "entries"}
    assert (info["path"], info["built"], info["valid"]) == (str(bad), False, False)
    assert (info["converged"], info["entries"]) == (None, None)
    (problem,) = info["problems"]
    assert "is not a readable HDF5 file" in problem


P1 = {"gamma": 0.09, "dx": 0.4, "dl": -2.45}
P2 = {"gamma": 0.1, "dx": 0.38, "dl": -2.42}
P3 = {"gamma": 0.08, "dx": 0.42, "dl": -2.47}


def _log(source, shift, point):
    return {"source": source, "liftoff_shift": shift, "point": point, "cause": "", "source_time": 0}


def test_shift_cost_compares_the_first_shifted_library_answers_with_fresh_solves():
    logs = [
        _log("online", 0.02, P1),  # not a library answer
        _log("library", 0.01, P1),
        _log("library", 0.0, P2),  # no shift
        _log("library", -0.03, P2),
        _log("library", 0.05, P3),  # past the limit of 2
    ]
    cost = demo.shift_cost(LIBRARY, logs, 2)
    assert cost["points"] == 2
    assert cost["abs_shift_median_rad"] == pytest.approx(0.02, abs=1e-15)
    assert cost["abs_shift_max_rad"] == 0.03

    _, look = cached_library(str(LIBRARY))

    def errors(point, shift):
        served = look.query(point, liftoff_shift=shift).trajectory
        fresh = look.solve(point, liftoff_shift=shift).trajectory(0, look.params)
        return channel_errors(served, fresh, look.s)

    for key, shifts in (("shifted", (0.01, -0.03)), ("unshifted", (0.0, 0.0))):
        e1, e2 = errors(P1, shifts[0]), errors(P2, shifts[1])
        assert list(cost[key]) == list(tl.ERROR_CHANNELS)
        for i, name in enumerate(tl.ERROR_CHANNELS):
            assert cost[key][name]["median"] == pytest.approx((e1[i] + e2[i]) / 2, rel=1e-12)
            assert cost[key][name]["max"] == max(e1[i], e2[i])
    # the shift is what the correction costs: τ misses the fresh solve by more with it
    assert cost["shifted"]["tau"]["max"] > 10 * cost["unshifted"]["tau"]["max"]


@pytest.mark.parametrize(
    "logs, limit",
    [
        ([], 20),
        ([_log("online", 0.02, P1), _log("library", 0.0, P1), _log("pd", 0.1, P1)], 20),
        ([_log("library", 0.01, P1)], 0),
    ],
)
def test_shift_cost_with_no_shifted_library_answer_is_empty(logs, limit):
    cost = demo.shift_cost(LIBRARY, logs, limit)
    assert cost["points"] == 0
    assert math.isnan(cost["abs_shift_median_rad"]) and math.isnan(cost["abs_shift_max_rad"])
    assert cost["shifted"] == {} and cost["unshifted"] == {}
    assert list(cost) == [
        "points",
        "abs_shift_median_rad",
        "abs_shift_max_rad",
        "shifted",
        "unshifted",
    ]


# ----------------------------------------------------------------------------------------
# _figures on hand-made records

FIGURES = ["torque.png", "leg_rate_touchdown.png", "body_angle.png", "phase_change_time.png"]


def _record(touchdowns, phase=1.0) -> SimRecord:
    """A flight-only record over 1.2 s: γ̇ = sin 7t, ψ = 0.1 t + phase, τ = cos 5t."""
    n = 400
    t = np.linspace(0.0, 1.2, n)
    state = np.zeros((n, 8))
    state[:, 5] = np.sin(7 * t)
    state[:, 6] = 0.1 * t + phase
    u = np.zeros((n, 2))
    u[:, 1] = np.cos(5 * t)
    events = [{"kind": "touchdown", "t": x} for x in touchdowns]
    events.append({"kind": "liftoff", "t": 0.05})
    meta = {"params": dataclasses.asdict(tl.HopperParams())}
    return SimRecord(t, np.ones(n, dtype=int), state, u, events, None, meta)


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def _coloured_pixels(path: Path) -> int:
    """Pixels of a saturated colour (the curves; axes, text and grid are grey)."""
    import matplotlib.image

    rgb = matplotlib.image.imread(path)[..., :3]
    return int(((rgb.max(axis=-1) - rgb.min(axis=-1)) > 0.3).sum())


def test_figures_writes_the_four_documented_pngs_with_their_curves(tmp_path):
    records = {"library": _record([0.1, 0.3]), "pd": _record([0.1, 0.35], phase=0.5)}
    times = {"library TD (hook)": [1e-3, 2e-3, 3e-3], "pd TD (hook)": [], "bvp": [0.02]}
    files = demo._figures(tmp_path, records, times)
    assert files == [tmp_path / name for name in FIGURES]
    for f in files:
        assert _png_size(f) == (960, 480)  # 8 × 4 in at 120 dpi
        assert _coloured_pixels(f) > 100


def test_figures_draw_around_the_2nd_touchdown_only(tmp_path):
    # one touchdown: no hop to show in the torque and leg-rate figures; no times: no boxes
    files = demo._figures(tmp_path, {"library": _record([0.1])}, {"library TD (hook)": []})
    assert [f.name for f in files] == FIGURES
    coloured = {f.name: _coloured_pixels(f) for f in files}
    assert coloured["torque.png"] == 0
    assert coloured["leg_rate_touchdown.png"] == 0
    assert coloured["body_angle.png"] > 100  # ψ over the whole run
    assert coloured["phase_change_time.png"] == 0
    assert all(_png_size(f) == (960, 480) for f in files)


def _span_record(t0: float, t1: float, offset: float) -> SimRecord:
    """Flight rows every 0.1 ms over [t0, t1), touchdowns at 0.05 and 0.5 s, curves + offset."""
    t = np.arange(t0, t1, 1e-4)
    state = np.zeros((t.size, 8))
    state[:, 5] = np.sin(7 * t) + offset
    u = np.zeros((t.size, 2))
    u[:, 1] = np.cos(5 * t) + offset
    events = [{"kind": "touchdown", "t": 0.05}, {"kind": "touchdown", "t": 0.5}]
    meta = {"params": dataclasses.asdict(tl.HopperParams())}
    return SimRecord(t, np.ones(t.size, dtype=int), state, u, events, None, meta)


def _columns_of(path: Path, colour: str) -> tuple[int, int]:
    """First and last pixel column holding the default cycle's blue (C0) or orange (C1)."""
    import matplotlib.image

    r, g, b = np.moveaxis(matplotlib.image.imread(path)[..., :3], -1, 0)
    mask = (b > 0.55) & (r < 0.35) if colour == "C0" else (r > 0.8) & (b < 0.35) & (g > 0.3)
    cols = np.flatnonzero(mask.any(axis=0))
    return int(cols[0]), int(cols[-1])


def test_figures_show_the_documented_windows_around_the_2nd_touchdown(tmp_path):
    # A record with rows well beyond either window fixes the axis; a second one with rows
    # only from 15 ms before to 0.5 s after the touchdown at 0.5 s starts and ends inside
    # it where a window is wider than its rows. (Names with "_": no legend in the way.)
    records = {"_all": _span_record(0.0, 1.6, 0.0), "_part": _span_record(0.485, 1.0, 2.0)}
    torque, leg_rate, *_ = demo._figures(tmp_path, records, {})

    def where(path):
        (a0, a1), (b0, b1) = _columns_of(path, "C0"), _columns_of(path, "C1")
        return (b0 - a0) / (a1 - a0), (b1 - a0) / (a1 - a0)

    # torque: 0.1 s before to 0.9 s after, so the part spans (0.1 - 0.015) / 1 to 0.6 / 1
    start, end = where(torque)
    assert start == pytest.approx(0.085, abs=0.01) and end == pytest.approx(0.6, abs=0.01)
    # leg rate: 20 ms either side, so the part starts 5 ms of 40 in and reaches the end
    start, end = where(leg_rate)
    assert start == pytest.approx(0.125, abs=0.01) and end == pytest.approx(1.0, abs=0.005)
