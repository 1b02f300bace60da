"""Reference tests of jobs/study.py (``hopper-study``) that tests/test_study_units.py lacks.

What is checked against what:

- the Wilson interval against scipy's own (``binomtest(k, n).proportion_ci(method=
  "wilson")``) at 90, 95 and 99 %, z = ``norm.ppf(1 - α/2)``, at 0/n, n/n and between;
- ``run_one`` on hand-made runs: ``simulate`` and ``summarize`` replaced by stand-ins that
  record what they are given and return a record and a summary written out in the test
  (every metric at its own path, with decoys at the neighbouring paths): the controller,
  plant, ``SimConfig``, noise and seed handed to the simulator against the documented run
  (mass and stiffness x 1.1 or 0.9, ``Terrain.steps(h, 0.3, 400, seed)``, every σ of
  ``NoiseModel`` times the level, written out); every CSV column in its documented order;
  success exactly at the hop target, one hop short and with a failure; the hook timers
  against a scripted clock (the start's liftoff call dropped); the library controller's
  plan log and query time from hand-made solves (the median of the library-served stance
  solves only), over the local lookup and over HTTP (a scripted transport: the metadata
  fetched once under the 5 s set-up timeout, then the deadline; the client closed with the
  run). One real one-hop PD run and one real one-hop library run (the committed tiny
  library) check the same against ``trajlib.sim.summarize`` of the record;
- ``run_all``: what it hands ``map_unordered``, results in spec order (equal specs kept
  apart), in this process by default, forked workers with SIGTERM reset to the default,
  the progress bar's total, unit and description (and none by default);
- ``main`` with the runs replaced by hand-made results (and one real one-hop run): exit
  codes 0, 3, 4, 5 and 6 with their one-line messages, the service started only for the
  HTTP library controller, ``runs.csv`` read back with the csv module, ``study.json`` key by
  key (the command line, the wall time against the test's own clock, the specs as dicts
  with their extras, numpy numbers), the last line naming every file, ``sys.argv`` when no
  argv is given;
- every command-line option's flags, help text, metavar, choices and arity as written in the
  module; ``number_arg``'s message at and one step beyond its bound;
- the figures: what ``plot_study`` hands matplotlib (recorded ``errorbar`` and ``boxplot``
  calls) against the intervals, offsets, absolute jumps (floored at 1e-12) and times in ms
  worked out in the test; the axes' sizes, layout, labels, titles, limits, scales, ticks,
  grids and the "no phase change" note;
- ``write_csv``'s bytes (CRLF, quoting, no rows) and ``_plt`` without matplotlib.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import re
import signal
import sys
import time
import types
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
from references import NOISE_SIGMA

import trajlib as tl
from jobs import study

DATA = Path(__file__).parent / "data"
TINY = DATA / "stance-library-1.2.0.h5"  # the committed tiny library

ROW_COLUMNS = [
    "controller",
    "condition",
    "noise_level",
    "mismatch",
    "mismatch_value",
    "seed",
    "hops_target",
    "hops",
    "success",
    "failure",
    "wall_time_s",
    "paper_jerk_td_max",
    "paper_jerk_lo_max",
    "dgamma_jump_td_max",
    "tau_jump_td_max",
    "tau_jump_lo_max",
    "jerk_rms",
    "jerk_peak",
    "peak_tau",
    "peak_F",
    "td_angle_error_max",
    "apex_height_error_max",
    "apex_speed_error_max",
    "max_abs_psi",
    "tau_saturated_steps",
    "time_td_median_s",
    "time_lo_median_s",
]
LIBRARY_COLUMNS = [
    "query_median_s",
    "plans_library",
    "plans_online",
    "plans_pd",
    "fallback_outside_grid",
    "fallback_unconverged_cell",
    "fallback_infeasible",
    "fallback_invalid_point",
    "fallback_unreachable",
    "fallback_deadline",
    "fallback_source_error",
    "fallback_online_failed",
]
EXTRAS_KEYS = ["tau_jumps_td", "tau_jumps_lo", "times_td", "times_lo", "library_log"]
LOG_KEYS = ["source", "cause", "source_time", "point", "liftoff_shift"]
SIGMA_PER_LEVEL = NOISE_SIGMA  # NoiseModel's documented σ at level 1


# --- hand-made runs -----------------------------------------------------------------------


def hand_summary() -> dict:
    """A summary with every metric run_one reads at its own value, and decoys beside them."""
    return {
        "paper_jerk": {
            "touchdown": {"max": 11.0, "mean": 911.0},
            "liftoff": {"max": 12.0, "mean": 912.0},
            "max": 913.0,
        },
        "jumps": {
            "touchdown": {
                "dgamma": {"max_abs": 13.0, "values": [9.0]},
                "tau": {"max_abs": 14.0, "values": [-1.5, 2.5]},
                "max_abs": 914.0,
            },
            "liftoff": {
                "dgamma": {"max_abs": 915.0, "values": [8.0]},
                "tau": {"max_abs": 15.0, "values": [3.5, -4.5, 0.25]},
            },
        },
        "jerk": {"all": {"rms": 16.0, "peak": 17.0}, "stance": {"rms": 916.0, "peak": 917.0}},
        "effort": {
            "stance": {"tau": {"peak": 18.0}, "F": {"peak": 20.0}},
            "flight": {"tau": {"peak": 19.0}, "F": {"peak": 918.0}},
        },
        "tracking": {
            "touchdown_angle_error": {"max_abs": 21.0, "max_abs_settled": 919.0},
            "apex_height_error": {"max_abs_settled": 22.0, "max_abs": 920.0},
            "apex_speed_error": {"max_abs_settled": 23.0, "max_abs": 921.0},
            "max_abs_psi": 24.0,
        },
        "actuation": {"tau_saturated": 25, "F_saturated": 922},
    }


HAND_METRICS = {
    "paper_jerk_td_max": 11.0,
    "paper_jerk_lo_max": 12.0,
    "dgamma_jump_td_max": 13.0,
    "tau_jump_td_max": 14.0,
    "tau_jump_lo_max": 15.0,
    "jerk_rms": 16.0,
    "jerk_peak": 17.0,
    "peak_tau": 19.0,  # the larger of stance (18) and flight (19)
    "peak_F": 20.0,
    "td_angle_error_max": 21.0,
    "apex_height_error_max": 22.0,
    "apex_speed_error_max": 23.0,
    "max_abs_psi": 24.0,
    "tau_saturated_steps": 25,
}


class FakeSim:
    """Stand-ins for simulate and summarize: record the call, return hand-made results."""

    def __init__(self, hops, failure=None, controller_meta=None, summary=None, solves=()):
        self.hops, self.failure = hops, failure
        self.controller_meta = {"name": "x"} if controller_meta is None else controller_meta
        self.summary = hand_summary() if summary is None else summary
        self.solves = list(solves)
        self.calls, self.summarized = [], []

    def simulate(self, *args, **kwargs):
        self.calls.append((args, kwargs))
        controller = args[0]
        if self.solves:
            controller.solves.extend(self.solves)
        self.record = types.SimpleNamespace(
            hops=self.hops,
            failure=self.failure,
            meta={"controller": self.controller_meta, "wall_time": 0.375},
        )
        return self.record

    def summarize(self, rec, *args, **kwargs):
        self.summarized.append((rec, args, kwargs))
        return self.summary


@pytest.fixture
def fake_sim(monkeypatch):
    def install(**kw):
        fake = FakeSim(**kw)
        monkeypatch.setattr(study, "simulate", fake.simulate)
        monkeypatch.setattr(study, "summarize", fake.summarize)
        return fake

    return install


def _noise_at(level):
    return {k: v * level for k, v in SIGMA_PER_LEVEL.items()}


def _check_noise(noise, level):
    assert isinstance(noise, study.NoiseModel)
    for k, v in _noise_at(level).items():
        assert getattr(noise, k) == pytest.approx(v, rel=1e-12, abs=0.0), k
    assert noise.process_interval == 1e-3


def test_run_one_hands_the_simulator_the_documented_run(fake_sim):
    fake = fake_sim(hops=3)
    spec = study.RunSpec("pd", 2.5, 7, hops=3, mismatch=study.Mismatch("mass", 0.1))
    result = study.run_one(spec)
    ((args, kwargs),) = fake.calls
    assert kwargs == {} and len(args) == 5
    ctl, plant, config, noise, seed = args
    assert isinstance(ctl, study.PDController)
    assert ctl.p == tl.HopperParams()  # the controller keeps the nominal model
    assert plant == tl.HopperParams(m=1.1)
    assert plant.m == pytest.approx(1.1, rel=1e-15)
    assert isinstance(config, study.SimConfig)
    assert config == study.SimConfig(hops=3)  # flat ground, every other option its default
    _check_noise(noise, 2.5)
    assert seed == 7 and type(seed) is int
    # summarize is given the record
    ((rec, sargs, skw),) = fake.summarized
    assert rec is fake.record and sargs == () and skw == {}
    assert result.summary is fake.summary
    assert result.record is None  # keep_record defaults to False


@pytest.mark.parametrize(
    ("kind", "value", "want"),
    [
        ("mass", -0.1, {"m": 0.9}),
        ("stiffness", 0.1, {"k": 220.0}),
        ("stiffness", -0.1, {"k": 180.0}),
        ("none", 0.0, {}),
    ],
)
def test_run_one_plant_of_each_model_mismatch(fake_sim, kind, value, want):
    fake = fake_sim(hops=1)
    spec = study.RunSpec("pd", 0.0, 0, hops=1, mismatch=study.Mismatch(kind, value))
    study.run_one(spec)
    ((args, _),) = fake.calls
    plant = args[1]
    assert isinstance(plant, tl.HopperParams)
    for k, v in want.items():
        assert getattr(plant, k) == pytest.approx(v, rel=1e-14)
    nominal = tl.HopperParams()
    assert {k: v for k, v in asdict(plant).items() if k not in want} == {
        k: v for k, v in asdict(nominal).items() if k not in want
    }
    assert args[2].terrain == study.Terrain()
    _check_noise(args[3], 0.0)


def test_run_one_terrain_is_the_seeded_steps(fake_sim):
    fake = fake_sim(hops=2)
    spec = study.RunSpec("pd", 1.0, 5, hops=2, mismatch=study.Mismatch("terrain", 0.02))
    study.run_one(spec)
    ((args, _),) = fake.calls
    config = args[2]
    assert config.hops == 2
    assert config.terrain == study.Terrain.steps(0.02, 0.3, 400, seed=5)
    assert config.terrain != study.Terrain.steps(0.02, 0.3, 400, seed=6)
    assert args[1] == tl.HopperParams()  # terrain leaves the plant nominal
    _check_noise(args[3], 1.0)
    assert args[4] == 5


def test_run_one_row_has_every_column_in_order(fake_sim):
    fake_sim(hops=4)
    spec = study.RunSpec("pd", 0.5, 3, hops=4, mismatch=study.Mismatch("stiffness", -0.1))
    result = study.run_one(spec)
    row = result.row
    assert list(row) == ROW_COLUMNS
    want = {
        "controller": "pd",
        "condition": "stiffness -10%, noise 0.5",
        "noise_level": 0.5,
        "mismatch": "stiffness",
        "mismatch_value": -0.1,
        "seed": 3,
        "hops_target": 4,
        "hops": 4,
        "success": 1,
        "failure": "",
        "wall_time_s": 0.375,
    } | HAND_METRICS
    assert {k: row[k] for k in want} == want
    assert type(row["success"]) is int
    # no hook ran: no times
    assert math.isnan(row["time_td_median_s"]) and math.isnan(row["time_lo_median_s"])
    assert list(result.extras) == EXTRAS_KEYS
    assert result.extras == {
        "tau_jumps_td": [-1.5, 2.5],
        "tau_jumps_lo": [3.5, -4.5, 0.25],
        "times_td": [],
        "times_lo": [],
        "library_log": [],
    }


def test_run_one_with_no_metrics_gives_nans_and_empty_jumps(fake_sim):
    fake_sim(hops=1, summary={})
    row = study.run_one(study.RunSpec("pd", 0.0, 0, hops=1)).row
    assert list(row) == ROW_COLUMNS
    assert all(math.isnan(row[k]) for k in HAND_METRICS)
    extras = study.run_one(study.RunSpec("pd", 0.0, 0, hops=1)).extras
    assert extras["tau_jumps_td"] == [] and extras["tau_jumps_lo"] == []


@pytest.mark.parametrize(
    ("hops", "failure", "success", "reason"),
    [
        (5, None, 1, ""),  # every hop, no failure
        (6, None, 1, ""),
        (4, None, 0, ""),  # one hop short
        (5, {"reason": "slip", "t": 1.0}, 0, "slip"),  # every hop, but failed
        (2, {"reason": "leg_length", "t": 0.4}, 0, "leg_length"),
    ],
)
def test_run_one_success_at_and_beyond_the_hop_target(fake_sim, hops, failure, success, reason):
    fake_sim(hops=hops, failure=failure)
    row = study.run_one(study.RunSpec("pd", 1.0, 0, hops=5)).row
    assert (row["hops"], row["hops_target"]) == (hops, 5)
    assert row["success"] == success and row["failure"] == reason


def test_run_one_keeps_the_record_when_asked(fake_sim):
    fake = fake_sim(hops=1)
    result = study.run_one(study.RunSpec("pd", 0.0, 0, hops=1, keep_record=True))
    assert result.record is fake.record


def test_run_one_builds_the_bvp_controller_on_the_nominal_model(fake_sim):
    fake = fake_sim(hops=1)
    study.run_one(study.RunSpec("bvp", 0.0, 0, hops=1, mismatch=study.Mismatch("mass", 0.1)))
    ctl = fake.calls[0][0][0]
    assert isinstance(ctl, study.BVPController)
    assert ctl.p == tl.HopperParams() and ctl.cfg == study.BVPControllerConfig()
    assert fake.calls[0][0][1].m == pytest.approx(1.1)


STANCE_SOLVES = [
    {
        "kind": "stance",
        "source": "library",
        "cause": None,
        "source_time": 0.004,
        "point": {"a": 1},
        "liftoff_shift": 0.01,
        "t": 0.1,
        "time": 0.5,
    },
    {"kind": "flight", "source": "library", "source_time": 0.1},
    {
        "kind": "stance",
        "source": "online",
        "cause": "deadline",
        "source_time": 0.02,
        "point": {"a": 2},
        "liftoff_shift": -0.02,
        "t": 0.9,
        "time": 0.6,
    },
    {
        "kind": "stance",
        "source": "library",
        "cause": None,
        "source_time": 0.002,
        "point": None,
        "liftoff_shift": 0.0,
        "t": 1.7,
        "time": 0.7,
    },
    {
        "kind": "stance",
        "source": "library",
        "cause": None,
        "source_time": 0.009,
        "point": {"a": 3},
        "liftoff_shift": 0.03,
        "t": 2.5,
        "time": 0.8,
    },
]
LIBRARY_META = {
    "name": "library",
    "plan_sources": {"library": 3, "online": 1, "pd": 0},
    "fallbacks": {
        "outside_grid": 0,
        "unconverged_cell": 2,
        "infeasible": 0,
        "invalid_point": 0,
        "unreachable": 0,
        "deadline": 1,
        "source_error": 0,
        "online_failed": 4,
    },
}


def test_run_one_library_columns_and_plan_log(fake_sim):
    fake = fake_sim(hops=4, controller_meta=LIBRARY_META, solves=STANCE_SOLVES)
    spec = study.RunSpec("library", 1.0, 2, hops=4, library=str(TINY), deadline=0.031)
    result = study.run_one(spec)
    ctl = fake.calls[0][0][0]
    assert isinstance(ctl, study.LibraryController)
    assert ctl.cfg.deadline == 0.031
    assert ctl.source is study.cached_library(str(TINY))[1]  # the local lookup
    row = result.row
    assert list(row) == ROW_COLUMNS + LIBRARY_COLUMNS
    # the median of the library-served stance solves: 0.004, 0.002, 0.009
    assert row["query_median_s"] == 0.004 and type(row["query_median_s"]) is float
    assert {k: row[k] for k in LIBRARY_COLUMNS[1:]} == {
        "plans_library": 3,
        "plans_online": 1,
        "plans_pd": 0,
        "fallback_outside_grid": 0,
        "fallback_unconverged_cell": 2,
        "fallback_infeasible": 0,
        "fallback_invalid_point": 0,
        "fallback_unreachable": 0,
        "fallback_deadline": 1,
        "fallback_source_error": 0,
        "fallback_online_failed": 4,
    }
    assert row["success"] == 1 and row["controller"] == "library"
    log = result.extras["library_log"]
    assert [list(x) for x in log] == [LOG_KEYS] * 4
    assert log == [
        {
            "source": "library",
            "cause": None,
            "source_time": 0.004,
            "point": {"a": 1},
            "liftoff_shift": 0.01,
        },
        {
            "source": "online",
            "cause": "deadline",
            "source_time": 0.02,
            "point": {"a": 2},
            "liftoff_shift": -0.02,
        },
        {
            "source": "library",
            "cause": None,
            "source_time": 0.002,
            "point": None,
            "liftoff_shift": 0.0,
        },
        {
            "source": "library",
            "cause": None,
            "source_time": 0.009,
            "point": {"a": 3},
            "liftoff_shift": 0.03,
        },
    ]


def test_run_one_library_query_time_even_count_and_none(fake_sim):
    two = [STANCE_SOLVES[0], STANCE_SOLVES[2], STANCE_SOLVES[4]]  # library 0.004 and 0.009
    fake_sim(hops=2, controller_meta=LIBRARY_META, solves=two)
    row = study.run_one(study.RunSpec("library", 0.0, 0, hops=2, library=str(TINY))).row
    assert row["query_median_s"] == pytest.approx(0.0065, rel=1e-15)
    fake_sim(hops=2, controller_meta=LIBRARY_META, solves=[STANCE_SOLVES[2]])
    result = study.run_one(study.RunSpec("library", 0.0, 0, hops=2, library=str(TINY)))
    assert math.isnan(result.row["query_median_s"])
    assert [x["source"] for x in result.extras["library_log"]] == ["online"]


def test_run_one_real_pd_hop_times_every_phase_change():
    """One real hop: one touchdown time, one liftoff time (the start's call is dropped)."""
    spec = study.RunSpec("pd", 0.0, 0, hops=1, keep_record=True)
    result = study.run_one(spec)
    rec = result.record
    assert isinstance(rec, tl.SimRecord)
    assert rec.meta["controller"]["name"] == "pd"
    assert rec.meta["seed"] == 0 and rec.meta["config"]["hops"] == 1
    row, extras = result.row, result.extras
    assert (row["hops"], row["success"], row["failure"]) == (1, 1, "")
    assert row["wall_time_s"] == rec.meta["wall_time"] > 0
    n_td, n_lo = len(rec.events_of("touchdown")), len(rec.events_of("liftoff"))
    assert (n_td, n_lo) == (1, 1)
    assert len(extras["times_td"]) == n_td and len(extras["times_lo"]) == n_lo
    assert all(0 < t < 1 for t in extras["times_td"] + extras["times_lo"])
    assert row["time_td_median_s"] == float(np.median(extras["times_td"]))
    assert row["time_lo_median_s"] == float(np.median(extras["times_lo"]))
    from trajlib.sim import summarize

    s = summarize(rec)
    assert row["jerk_rms"] == s["jerk"]["all"]["rms"]
    assert row["peak_F"] == s["effort"]["stance"]["F"]["peak"]
    assert extras["tau_jumps_td"] == s["jumps"]["touchdown"]["tau"]["values"]
    assert extras["tau_jumps_lo"] == s["jumps"]["liftoff"]["tau"]["values"]


def test_run_one_real_library_hop_from_the_tiny_library():
    # a deadline no loaded machine misses: the plan comes from the library
    spec = study.RunSpec(
        "library", 0.0, 0, hops=1, library=str(TINY), deadline=5.0, keep_record=True
    )
    result = study.run_one(spec)
    meta = result.record.meta["controller"]
    assert meta["name"] == "library"
    row = result.row
    assert list(row) == ROW_COLUMNS + LIBRARY_COLUMNS
    assert row["plans_library"] == meta["plan_sources"]["library"] == 1
    log = result.extras["library_log"]
    assert [x["source"] for x in log] == ["library"] and list(log[0]) == LOG_KEYS
    assert row["query_median_s"] == log[0]["source_time"] > 0
    assert len(result.extras["times_td"]) == 1 and len(result.extras["times_lo"]) == 1


# --- run_all ------------------------------------------------------------------------------


def _echo_run(spec):
    """A stand-in for run_one, usable in a forked worker."""
    sigterm_default = signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    return study.RunResult({"seed": spec.seed}, {}, {"pid": os.getpid(), "dfl": sigterm_default})


def test_run_all_hands_the_specs_to_the_pool(monkeypatch):
    seen = {}

    def fake_map(fn, items, **kw):
        seen["fn"], seen["items"], seen["kw"] = fn, list(items), kw
        for item in reversed(items):  # in any order
            yield item, f"result {item.seed}"

    monkeypatch.setattr(study, "map_unordered", fake_map)
    specs = [study.RunSpec("pd", 0.0, s) for s in range(3)]
    got = study.run_all(specs, workers=3, scheduler="tcp://h:1")
    assert got == [(s, f"result {s.seed}") for s in specs]
    assert all(a is b for (a, _), b in zip(got, specs, strict=True))
    assert seen["fn"] is study.run_one and seen["items"] == specs
    assert seen["kw"] == {
        "workers": 3,
        "scheduler": "tcp://h:1",
        "initializer": study._default_sigterm,
    }
    study.run_all(specs)
    assert seen["kw"] == {"workers": 1, "scheduler": None, "initializer": study._default_sigterm}


def test_run_all_equal_specs_keep_their_own_results(monkeypatch):
    def fake_map(fn, items, **kw):
        for i, item in enumerate(items):
            yield item, i

    monkeypatch.setattr(study, "map_unordered", fake_map)
    a, b = study.RunSpec("pd", 0.0, 1), study.RunSpec("pd", 0.0, 1)
    assert a == b
    got = study.run_all([a, b])
    assert got[0][0] is a and got[1][0] is b and [r for _, r in got] == [0, 1]


def test_run_all_runs_in_this_process_by_default_without_a_bar(monkeypatch, capsys):
    monkeypatch.setattr(study, "run_one", _echo_run)
    specs = [study.RunSpec("pd", 0.0, s) for s in (4, 2)]
    got = study.run_all(specs)
    assert [r.row["seed"] for _, r in got] == [4, 2]
    assert {r.extras["pid"] for _, r in got} == {os.getpid()}
    assert capsys.readouterr().err == ""


def test_run_all_progress_bar(monkeypatch, capsys):
    pytest.importorskip("tqdm")
    monkeypatch.setattr(study, "run_one", _echo_run)
    specs = [study.RunSpec("pd", 0.0, s) for s in range(3)]
    study.run_all(specs, progress=True)
    err = capsys.readouterr().err
    final = err.replace("\r", "\n").strip().splitlines()[-1]
    assert final.startswith("simulations: 100%") and " 3/3 " in final
    assert re.search(r"run/s|s/run", final)


def test_run_all_forked_workers_die_on_sigterm(monkeypatch):
    monkeypatch.setattr(study, "run_one", _echo_run)
    old = signal.getsignal(signal.SIGTERM)
    try:
        study.exit_on_sigterm()  # what main installs before the pool starts
        specs = [study.RunSpec("pd", 0.0, s) for s in range(4)]
        got = study.run_all(specs, workers=2)
    finally:
        signal.signal(signal.SIGTERM, old)
    assert [s for s, _ in got] == specs and [r.row["seed"] for _, r in got] == [0, 1, 2, 3]
    assert os.getpid() not in {r.extras["pid"] for _, r in got}
    assert all(r.extras["dfl"] for _, r in got)


# --- main ---------------------------------------------------------------------------------


def _hand_result(spec, hops, failure="", **metrics):
    row = {
        "controller": spec.controller,
        "condition": spec.condition,
        "noise_level": spec.noise_level,
        "mismatch": spec.mismatch.kind,
        "mismatch_value": spec.mismatch.value,
        "seed": spec.seed,
        "hops_target": spec.hops,
        "hops": hops,
        "success": int(not failure and hops >= spec.hops),
        "failure": failure,
        "jerk_rms": 1.0 + spec.seed,
    } | metrics
    extras = {
        "tau_jumps_td": [0.5 * (spec.seed + 1)],
        "tau_jumps_lo": [-0.25],
        "times_td": [0.002],
        "times_lo": [0.001],
        "library_log": [],
    }
    return study.RunResult(row, {}, extras)


class FakeRuns:
    """A stand-in for run_all: records its arguments, returns hand-made results."""

    def __init__(self, fail_seed=None):
        self.calls = []
        self.fail_seed = fail_seed

    def __call__(self, specs, **kw):
        self.calls.append((list(specs), kw))
        out = []
        for s in specs:
            failed = s.seed == self.fail_seed
            out.append((s, _hand_result(s, 1 if failed else s.hops, "slip" if failed else "")))
        return out


@pytest.fixture
def fake_runs(monkeypatch):
    def install(**kw):
        fake = FakeRuns(**kw)
        monkeypatch.setattr(study, "run_all", fake)
        return fake

    return install


@pytest.fixture
def no_service(monkeypatch):
    """serve() must not be called."""

    def serve(*a, **k):
        raise AssertionError("the service was started")

    monkeypatch.setattr(study, "serve", serve)


def test_main_writes_the_csv_the_report_and_the_table(tmp_path, capsys, fake_runs, no_service):
    fake = fake_runs(fail_seed=1)
    out = tmp_path / "study"
    argv = [
        *("--controllers", "pd", "--levels", "0,2", "--seeds", "2", "--hops", "3"),
        *("--no-mismatch", "-j", "1", "--out", str(out), "--no-progress", "--no-plots"),
    ]
    t0 = time.perf_counter()
    assert study.main(argv) == 0
    elapsed = time.perf_counter() - t0
    captured = capsys.readouterr()
    assert captured.err == "hopper-study: 4 runs of 3 hops\n"
    # what was run: the plan, in this process, no bar
    ((specs, kw),) = fake.calls
    assert [(s.controller, s.noise_level, s.seed, s.hops) for s in specs] == [
        ("pd", 0.0, 0, 3),
        ("pd", 0.0, 1, 3),
        ("pd", 2.0, 0, 3),
        ("pd", 2.0, 1, 3),
    ]
    assert all(s.url is None and s.source == "http" for s in specs)
    assert kw == {"workers": 1, "scheduler": None, "progress": False}
    # runs.csv: one row per run, the columns of the rows
    with (out / "runs.csv").open(newline="") as f:
        back = list(csv.DictReader(f))
    assert [r["condition"] for r in back] == ["noise 0", "noise 0", "noise 2", "noise 2"]
    assert [r["seed"] for r in back] == ["0", "1", "0", "1"]
    assert [r["success"] for r in back] == ["1", "0", "1", "0"]
    assert [r["failure"] for r in back] == ["", "slip", "", "slip"]
    assert list(back[0]) == [
        *("controller", "condition", "noise_level", "mismatch", "mismatch_value", "seed"),
        *("hops_target", "hops", "success", "failure", "jerk_rms"),
    ]
    # study.json
    text = (out / "study.json").read_text()
    assert text.startswith('{\n "command": "hopper-study --controllers pd')
    report = json.loads(text)
    assert list(report) == ["command", "wall_time_s", "workers", "cpu_count", "groups", "runs"]
    assert report["command"] == "hopper-study " + " ".join(argv)
    assert 0 < report["wall_time_s"] <= elapsed
    assert (report["workers"], report["cpu_count"]) == (1, os.cpu_count())
    assert [(g["condition"], g["runs"], g["successes"]) for g in report["groups"]] == [
        ("noise 0", 2, 1),
        ("noise 2", 2, 1),
    ]
    g0 = report["groups"][0]
    assert (g0["hops_target"], g0["hops_completed"], g0["failures"]) == (6, 4, {"slip": 1})
    assert g0["metrics"]["jerk_rms"]["median"] == 1.5
    run = report["runs"][1]
    assert run == {
        "controller": "pd",
        "noise_level": 0.0,
        "seed": 1,
        "hops": 3,
        "mismatch": {"kind": "none", "value": 0.0},
        "source": "http",
        "url": None,
        "library": "out/library/default.h5",
        "deadline": 0.01,
        "bvp_cost": "paper",
        "keep_record": False,
        "extras": {
            "tau_jumps_td": [1.0],
            "tau_jumps_lo": [-0.25],
            "times_td": [0.002],
            "times_lo": [0.001],
            "library_log": [],
        },
    }
    assert not list(out.glob("*.png"))
    # the table, then the files
    lines = captured.out.splitlines()
    assert lines[0].startswith("controller condition") and len(lines) == 4
    assert lines[1].startswith("pd         noise 0                          2   0.500")
    assert lines[2].startswith("pd         noise 2 ")
    m = re.fullmatch(r"wall time (\d+\.\d) s; wrote (.*)", lines[3])
    assert m and float(m[1]) == pytest.approx(report["wall_time_s"], abs=0.051)
    assert m[2] == f"{out / 'runs.csv'}, {out / 'study.json'}"


def test_main_with_plots_lists_the_figures(tmp_path, capsys, fake_runs, no_service, monkeypatch):
    fake_runs()
    seen = []

    def fake_plot(out, groups, results):
        seen.append((out, groups, results))
        return [out / "a.png", out / "b.png"]

    monkeypatch.setattr(study, "plot_study", fake_plot)
    out = tmp_path / "o"
    argv = ["--controllers", "bvp", "--levels", "1", "--seeds", "1", "--hops", "2"]
    argv += ["--mismatch-seeds", "1", "--out", str(out)]
    assert study.main(argv) == 0
    ((p_out, groups, results),) = seen
    assert p_out == out
    assert [g["condition"] for g in groups] == [
        "noise 1",
        "mass -10%, noise 1",
        "mass +10%, noise 1",
        "stiffness -10%, noise 1",
        "stiffness +10%, noise 1",
        "terrain ±1 cm, noise 1",
        "terrain ±2 cm, noise 1",
    ]
    assert len(results) == 7 and all(isinstance(r, study.RunResult) for _, r in results)
    last = capsys.readouterr().out.splitlines()[-1]
    assert last.endswith(
        f"; wrote {out / 'runs.csv'}, {out / 'study.json'}, {out / 'a.png'}, {out / 'b.png'}"
    )


def test_main_progress_and_workers_reach_the_runs(tmp_path, fake_runs, no_service):
    fake = fake_runs()
    out = tmp_path / "o"
    argv = ["--controllers", "pd", "--levels", "0", "--seeds", "1", "--no-mismatch"]
    assert study.main([*argv, "-j", "3", "--out", str(out), "--no-plots"]) == 0
    assert fake.calls[-1][1] == {"workers": 3, "scheduler": None, "progress": True}


def test_main_starts_the_service_only_for_the_http_library_controller(
    tmp_path, capsys, fake_runs, monkeypatch
):
    fake = fake_runs()
    started = []

    class Service:
        def __init__(self, library):
            started.append(library)

        def __enter__(self):
            return "http://127.0.0.1:9", "proc"

        def __exit__(self, *exc):
            started.append("stopped")

    monkeypatch.setattr(study, "serve", Service)
    base = ["--levels", "0", "--seeds", "1", "--no-mismatch", "--no-plots", "--no-progress"]
    argv = [*base, "--controllers", "pd,library", "--library", str(TINY), "--out", str(tmp_path)]
    assert study.main(argv) == 0
    assert started == [TINY, "stopped"]
    specs = fake.calls[-1][0]
    assert [(s.controller, s.url, s.library) for s in specs] == [
        ("pd", "http://127.0.0.1:9", str(TINY)),
        ("library", "http://127.0.0.1:9", str(TINY)),
    ]
    # a local source, or no library controller: no service
    started.clear()
    assert study.main([*argv, "--source", "local"]) == 0
    assert started == [] and fake.calls[-1][0][1].url is None
    assert study.main([*base, "--controllers", "pd", "--out", str(tmp_path)]) == 0
    assert started == []


def test_main_exit_6_when_the_service_does_not_start(tmp_path, capsys, fake_runs, monkeypatch):
    fake = fake_runs()

    def serve(library):
        raise study.ServiceStartError("hopper-serve exited with 1: boom")

    monkeypatch.setattr(study, "serve", serve)
    argv = ["--controllers", "library", "--library", str(TINY), "--out", str(tmp_path / "o")]
    assert study.main([*argv, "--no-plots"]) == 6
    captured = capsys.readouterr()
    assert captured.err == (
        "hopper-study: the service did not start: hopper-serve exited with 1: boom\n"
    )
    assert captured.out == "" and fake.calls == []


def test_main_exit_5_on_a_missing_extra(tmp_path, capsys, monkeypatch, no_service):
    from jobs.execute import MissingExtraError

    def run_all(specs, **kw):
        raise MissingExtraError("--scheduler needs Dask distributed")

    monkeypatch.setattr(study, "run_all", run_all)
    argv = ["--controllers", "pd", "--out", str(tmp_path / "o"), "--no-plots"]
    assert study.main(argv) == 5
    err = capsys.readouterr().err.splitlines()
    assert err == [
        "hopper-study: 55 runs of 50 hops",
        "hopper-study: --scheduler needs Dask distributed",
    ]


def test_main_makes_the_output_directory_and_its_parents(tmp_path, fake_runs, no_service):
    fake_runs()
    argv = ["--controllers", "pd", "--levels", "0", "--seeds", "1", "--no-mismatch", "--no-plots"]
    deep = tmp_path / "a" / "b" / "c"
    assert study.main([*argv, "--out", str(deep)]) == 0
    assert (deep / "runs.csv").is_file() and (deep / "study.json").is_file()
    assert study.main([*argv, "--out", str(deep)]) == 0  # an existing directory is fine


def test_main_exit_4_when_the_outputs_cannot_be_written(tmp_path, capsys, fake_runs, no_service):
    fake_runs()
    out = tmp_path / "o"
    (out / "runs.csv").mkdir(parents=True)
    argv = ["--controllers", "pd", "--levels", "0", "--seeds", "1", "--no-mismatch"]
    assert study.main([*argv, "--out", str(out), "--no-plots"]) == 4
    captured = capsys.readouterr()
    err = captured.err.splitlines()
    assert err[0] == "hopper-study: 1 runs of 50 hops"
    assert err[1].startswith(f"hopper-study: cannot write the output in {out}: ")
    assert "runs.csv" in err[1] and len(err) == 2
    assert captured.out == ""  # no table after the failure


def test_main_reads_the_library_only_for_the_library_controller(
    tmp_path, capsys, fake_runs, no_service
):
    fake_runs()
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not an HDF5 file\n" * 8)
    argv = ["--controllers", "pd", "--levels", "0", "--seeds", "1", "--no-mismatch"]
    argv += ["--library", str(bad), "--out", str(tmp_path / "o"), "--no-plots"]
    assert study.main(argv) == 0


def test_main_without_argv_reads_sys_argv(tmp_path, capsys, fake_runs, no_service, monkeypatch):
    fake_runs()
    out = tmp_path / "o"
    args = ["--controllers", "pd", "--levels", "0", "--seeds", "1", "--no-mismatch"]
    args += ["--no-plots", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", ["hopper-study", *args])
    assert study.main() == 0
    report = json.loads((out / "study.json").read_text())
    assert report["command"] == "hopper-study " + " ".join(args)


def test_main_refusal_is_one_line_with_the_whitespace_collapsed(tmp_path, capsys):
    assert study.main(["--scheduler", "tcp://h:1", "--out", str(tmp_path / "o")]) == 3
    err = capsys.readouterr().err
    assert err == (
        "hopper-study: error: `--scheduler` needs `--source local`: remote workers cannot "
        "reach the service on this machine's loopback.\n"
    )


def test_main_one_real_hop(tmp_path, capsys):
    out = tmp_path / "real"
    argv = ["--controllers", "pd", "--levels", "0", "--seeds", "1", "--hops", "1"]
    argv += ["--no-mismatch", "-j", "1", "--out", str(out), "--no-progress", "--no-plots"]
    assert study.main(argv) == 0
    with (out / "runs.csv").open(newline="") as f:
        (row,) = list(csv.DictReader(f))
    assert list(row) == ROW_COLUMNS
    assert (row["controller"], row["hops"], row["success"], row["failure"]) == ("pd", "1", "1", "")
    report = json.loads((out / "study.json").read_text())
    (run,) = report["runs"]
    assert list(run["extras"]) == EXTRAS_KEYS
    assert len(run["extras"]["times_td"]) == 1 and len(run["extras"]["times_lo"]) == 1
    assert capsys.readouterr().err == "hopper-study: 1 runs of 1 hops\n"


# --- the parser ---------------------------------------------------------------------------


def test_every_option_is_declared_as_documented():
    p = study._parser()
    got = {
        a.dest: (a.option_strings, a.help, a.metavar, a.choices, a.nargs)
        for a in p._actions
        if a.dest != "help"
    }
    assert list(got) == [
        *("controllers", "levels", "seeds", "seed_start", "hops", "mismatch_level"),
        *("mismatch_seeds", "no_mismatch", "library", "source", "deadline", "bvp_cost"),
        *("workers", "scheduler", "out", "no_progress", "no_plots"),
    ]
    assert got == {
        "controllers": (["--controllers"], "pd,bvp,library", None, None, None),
        "levels": (["--levels"], "noise levels", None, None, None),
        "seeds": (["--seeds"], "seeds per level", None, None, None),
        "seed_start": (["--seed-start"], "first seed", None, None, None),
        "hops": (["--hops"], "hops per run", None, None, None),
        "mismatch_level": (
            ["--mismatch-level"],
            "noise level of the mismatch runs",
            None,
            None,
            None,
        ),
        "mismatch_seeds": (
            ["--mismatch-seeds"],
            "seeds per mismatch (default --seeds; 0: no mismatch runs)",
            None,
            None,
            None,
        ),
        "no_mismatch": (["--no-mismatch"], "no mismatch runs", None, None, 0),
        "library": (["--library"], "stance library file", None, None, None),
        "source": (
            ["--source"],
            "the library controller's source (default http: a hopper-serve)",
            None,
            ("http", "local"),
            None,
        ),
        "deadline": (
            ["--deadline"],
            "library controller deadline and HTTP timeout, s",
            None,
            None,
            None,
        ),
        "bvp_cost": (
            ["--bvp-cost"],
            "the online BVP controller's cost: the paper's pure jerk, or the library's",
            None,
            ("paper", "library"),
            None,
        ),
        "workers": (["--workers", "-j"], "local processes", None, None, None),
        "scheduler": (["--scheduler"], "Dask distributed scheduler address", "ADDRESS", None, None),
        "out": (["--out"], "output directory", None, None, None),
        "no_progress": (["--no-progress"], None, None, None, 0),
        "no_plots": (["--no-plots"], None, None, None, 0),
    }


def test_flags_take_no_value_and_the_short_workers_option():
    a = study._parser().parse_args(["--no-mismatch", "--no-progress", "--no-plots", "-j", "5"])
    assert (a.no_mismatch, a.no_progress, a.no_plots, a.workers) == (True, True, True, 5)
    with pytest.raises(study.UsageError, match="unrecognized arguments: x"):
        study._parser().parse_args(["--no-plots", "x"])


def test_number_arg_message_names_the_kind_and_bound():
    # the message of an int bound above 0 and of a float bound at 0, each refused
    for kind, minimum, strict, text, what in [
        (int, 2, False, "1", "an integer >= 2"),
        (float, 0.0, False, "-1", "a number >= 0"),
        (int, 0, True, "0", "an integer > 0"),
        (float, 1.5, True, "1.5", "a number > 1.5"),
    ]:
        with pytest.raises(study.argparse.ArgumentTypeError) as err:
            study.number_arg(kind, minimum, strict)(text)
        assert str(err.value) == f"must be {what}, got {text!r}"
    # not strict by default: the bound itself is accepted
    assert study.number_arg(int, 2)("2") == 2
    assert study.number_arg(float, 1.5)("1.5") == 1.5


# --- output details -----------------------------------------------------------------------


def test_write_csv_of_no_rows_is_an_empty_header(tmp_path):
    path = tmp_path / "runs.csv"
    study.write_csv(path, [])
    assert path.read_bytes() == b"\r\n"


def test_write_csv_line_ends_and_quoting(tmp_path):
    path = tmp_path / "runs.csv"
    study.write_csv(path, [{"condition": "terrain ±1 cm, noise 1", "seed": 3}])
    assert path.read_bytes() == 'condition,seed\r\n"terrain ±1 cm, noise 1",3\r\n'.encode()


def test_plt_without_matplotlib_says_how_to_install_it(monkeypatch, capsys):
    import builtins

    real_import = builtins.__import__

    def no_matplotlib(name, *args, **kwargs):
        if name == "matplotlib" or name.startswith("matplotlib."):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_matplotlib)
    assert study._plt() is None
    assert study.plot_study(Path("/nonexistent"), [], []) == []
    out = capsys.readouterr().out
    line = "matplotlib is not installed: pip install 'hopper-trajlib[plot]' for plots\n"
    assert out == line * 2


# --- the figures --------------------------------------------------------------------------


def draw(out, groups, results):
    """plot_study with its figures kept open and its errorbar and boxplot calls recorded."""
    import matplotlib.axes
    import matplotlib.pyplot as plt

    rec = types.SimpleNamespace(figures=[], errorbars=[], boxplots=[], files=None)
    real_errorbar = matplotlib.axes.Axes.errorbar
    real_boxplot = matplotlib.axes.Axes.boxplot

    def errorbar(ax, x, y, *args, **kwargs):
        rec.errorbars.append((ax, np.asarray(x), np.asarray(y), kwargs))
        return real_errorbar(ax, x, y, *args, **kwargs)

    def boxplot(ax, data, *args, **kwargs):
        rec.boxplots.append((ax, [np.asarray(d) for d in data], kwargs))
        return real_boxplot(ax, data, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plt, "close", lambda fig=None: rec.figures.append(fig))
        mp.setattr(matplotlib.axes.Axes, "errorbar", errorbar)
        mp.setattr(matplotlib.axes.Axes, "boxplot", boxplot)
        rec.files = study.plot_study(out, groups, results)
    return rec


def close_all(rec):
    import matplotlib.pyplot as plt

    for fig in rec.figures:
        if fig is not None:
            plt.close(fig)


@pytest.fixture(scope="module")
def drawn(tmp_path_factory):
    """The four figures of hand-made groups and runs, drawn once for the tests below."""
    out = tmp_path_factory.mktemp("figures")
    rec = draw(out, _figure_groups(), _figure_results())
    rec.out = out
    yield rec
    close_all(rec)


def _group(controller, condition, rate, lo, hi, noise=1.0, mismatch="none"):
    return {
        "controller": controller,
        "condition": condition,
        "noise_level": noise,
        "mismatch": mismatch,
        "success_rate": rate,
        "success_ci95": [lo, hi],
    }


def _figure_groups():
    return [
        _group("pd", "noise 2", 0.4, 0.1, 0.7, noise=2.0),
        _group("library", "noise 2", 0.8, 0.6, 0.9, noise=2.0),
        _group("pd", "noise 0", 1.0, 0.8, 1.0, noise=0.0),
        _group("bvp", "noise 0", 0.9, 0.7, 0.95, noise=0.0),
        _group("pd", "mass -10%, noise 1", 0.5, 0.2, 0.8, mismatch="mass"),
        _group("bvp", "mass -10%, noise 1", 0.6, 0.3, 0.85, mismatch="mass"),
        _group("pd", "terrain ±2 cm, noise 1", 0.3, 0.05, 0.6, mismatch="terrain"),
    ]


def _figure_results():
    def res(c, td, lo, ttd, tlo):
        extras = {"tau_jumps_td": td, "tau_jumps_lo": lo, "times_td": ttd, "times_lo": tlo}
        return study.RunSpec(c, 1.0, 0), study.RunResult({}, {}, extras)

    return [
        res("library", [0.0, -0.01], [0.04], [0.003], [0.002, 0.0025]),
        res("pd", [-2.0, 1.5], [5.2, -5.1], [3e-6, 4e-6], [2e-6]),
        res("pd", [0.5], [], [5e-6], []),
        res("bvp", [], [-0.3], [], [0.004]),
    ]


def _grid_shown(ax, alpha=0.3):
    lines = ax.xaxis.get_gridlines() + ax.yaxis.get_gridlines()
    return bool(lines) and all(g.get_visible() and g.get_alpha() == alpha for g in lines)


def test_plot_study_noise_figure(drawn):
    names = ["success_vs_noise", "success_vs_mismatch", "torque_jumps", "phase_change_time"]
    assert drawn.files == [drawn.out / f"{name}.png" for name in names]
    assert all(f.is_file() for f in drawn.files)
    assert len(drawn.figures) == 4 and all(f is not None for f in drawn.figures)
    fig = drawn.figures[0]
    (ax,) = fig.axes
    assert tuple(fig.get_size_inches()) == (7.0, 4.0)
    calls = [c for c in drawn.errorbars if c[0] is ax]
    # CONTROLLERS order pd, bvp, library, offsets -0.05, 0, +0.05; each by noise level
    assert [c[3]["label"] for c in calls] == ["pd", "bvp", "library"]
    want = [
        ([0.0 - 0.05, 2.0 - 0.05], [1.0, 0.4], [[0.2, 0.3], [0.0, 0.3]]),
        ([0.0], [0.9], [[0.2], [0.05]]),
        ([2.0 + 0.05], [0.8], [[0.2], [0.1]]),
    ]
    for (_, x, y, kw), (wx, wy, werr) in zip(calls, want, strict=True):
        assert x == pytest.approx(wx, abs=1e-15) and y == pytest.approx(wy, abs=1e-15)
        assert np.asarray(kw["yerr"]) == pytest.approx(np.array(werr), abs=1e-15)
        assert (kw["marker"], kw["capsize"]) == ("o", 3)
    assert ax.get_xlabel() == "noise level (multiple of the physical σ)"
    assert ax.get_ylabel() == "success rate (Wilson 95 %)"
    assert ax.get_ylim() == (-0.05, 1.05)
    assert ax.get_title() == "Runs with no failure, by noise level"
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["pd", "bvp", "library"]
    assert _grid_shown(ax)


def test_plot_study_mismatch_figure(drawn):
    fig = drawn.figures[1]
    (ax,) = fig.axes
    assert tuple(fig.get_size_inches()) == (9.0, 4.0)
    calls = [c for c in drawn.errorbars if c[0] is ax]
    assert [c[3]["label"] for c in calls] == ["pd", "bvp", "library"]
    # the conditions in first-seen order at 0, 1; offsets -0.12, 0, +0.12
    (_, x, y, kw), (_, bx, by, bkw), (_, lx, ly, _) = calls
    assert x == pytest.approx([-0.12, 0.88], abs=1e-15) and y == pytest.approx([0.5, 0.3])
    assert np.asarray(kw["yerr"]) == pytest.approx(np.array([[0.3, 0.25], [0.3, 0.3]]))
    assert bx == pytest.approx([0.0], abs=1e-15) and by == pytest.approx([0.6])
    assert np.asarray(bkw["yerr"]) == pytest.approx(np.array([[0.3], [0.25]]))
    assert lx.size == 0 and ly.size == 0  # the library has no mismatch group
    assert list(ax.get_xticks()) == [0, 1]
    labels = ax.get_xticklabels()
    assert [t.get_text() for t in labels] == ["mass -10%, noise 1", "terrain ±2 cm, noise 1"]
    for t in labels:
        assert (t.get_rotation(), t.get_ha(), t.get_fontsize()) == (20.0, "right", 8.0)
    assert ax.get_ylabel() == "success rate (Wilson 95 %)"
    assert ax.get_ylim() == (-0.05, 1.05)
    assert ax.get_title() == "Runs with no failure, under model mismatch"
    assert _grid_shown(ax)


def test_plot_study_torque_jump_figure(drawn):
    fig = drawn.figures[2]
    assert tuple(fig.get_size_inches()) == (10.0, 4.0)
    td, lo = fig.axes
    assert td.get_shared_y_axes().joined(td, lo)
    calls = {id(ax): (data, kw) for ax, data, kw in drawn.boxplots if ax in (td, lo)}
    data, kw = calls[id(td)]
    assert kw == {"whis": (0, 100)}
    # |Δτ| of each controller's runs, 0 floored at 1e-12; bvp had no touchdown jump
    assert [d.tolist() for d in data] == [[2.0, 1.5, 0.5], [1e-12, 0.01]]
    assert [t.get_text() for t in td.get_xticklabels()] == ["pd", "library"]
    assert list(td.get_xticks()) == [1, 2]
    data, kw = calls[id(lo)]
    assert kw == {"whis": (0, 100)}
    assert [d.tolist() for d in data] == [[5.2, 5.1], [0.3], [0.04]]
    assert [t.get_text() for t in lo.get_xticklabels()] == ["pd", "bvp", "library"]
    assert list(lo.get_xticks()) == [1, 2, 3]
    assert td.get_title() == "|Δτ| at touchdown (every phase change)"
    assert lo.get_title() == "|Δτ| at liftoff (every phase change)"
    assert td.get_yscale() == lo.get_yscale() == "log"
    assert td.get_ylabel() == "hip-torque jump |Δτ| (N·m)" and lo.get_ylabel() == ""
    assert _grid_shown(td) and _grid_shown(lo)
    assert not td.texts and not lo.texts


def test_plot_study_phase_change_time_figure(drawn):
    fig = drawn.figures[3]
    (ax,) = fig.axes
    assert tuple(fig.get_size_inches()) == (7.0, 4.0)
    ((_, data, kw),) = [c for c in drawn.boxplots if c[0] is ax]
    assert kw == {"whis": (0, 100)}
    # ms, per controller in CONTROLLERS order, TD then LO, only where there are times
    want = [[3e-3, 4e-3, 5e-3], [2e-3], [4.0], [3.0], [2.0, 2.5]]
    assert len(data) == len(want)
    for d, w in zip(data, want, strict=True):
        assert d == pytest.approx(w, rel=1e-12)
    labels = ax.get_xticklabels()
    assert [t.get_text() for t in labels] == [
        "pd TD",
        "pd LO",
        "bvp LO",
        "library TD",
        "library LO",
    ]
    assert all(t.get_fontsize() == 8.0 for t in labels)
    assert list(ax.get_xticks()) == [1, 2, 3, 4, 5]
    assert ax.get_yscale() == "log"
    assert ax.get_ylabel() == "time per phase change (ms)"
    assert ax.get_title() == "Controller hook time at each touchdown (TD) and liftoff (LO)"
    assert _grid_shown(ax)


def test_plot_study_with_no_phase_change(tmp_path):
    """Also 10 of 10 runs without a failure: a Wilson upper end below the rate was a
    negative error bar, which matplotlib refuses ("'yerr' must not contain negative
    values"), after every run of the study."""
    row = {"controller": "bvp", "condition": "noise 8", "noise_level": 8.0, "mismatch": "none"}
    row |= {"mismatch_value": 0.0, "hops_target": 3, "hops": 3, "success": 1, "failure": ""}
    groups = study.aggregate([row | {"seed": s} for s in range(10)])
    extras = {"tau_jumps_td": [], "tau_jumps_lo": [], "times_td": [], "times_lo": []}
    results = [(study.RunSpec("bvp", 8.0, 0), study.RunResult({}, {}, extras))]
    drawn = draw(tmp_path, groups, results)
    close_all(drawn)
    files = drawn.files
    assert [f.name for f in files] == [
        "success_vs_noise.png",
        "torque_jumps.png",
        "phase_change_time.png",
    ]
    assert all(f.is_file() for f in files)
    assert not drawn.boxplots
    td, lo = drawn.figures[1].axes
    for ax in (td, lo):
        (text,) = ax.texts
        assert text.get_text() == "no phase change in any run"
        assert text.get_position() == (0.5, 0.5) and text.get_ha() == "center"
        assert text.get_transform() is ax.transAxes
        assert ax.get_yscale() == "linear"
    assert drawn.figures[2].axes[0].get_yscale() == "log"
    ((_, x, y, kw),) = drawn.errorbars
    assert x == pytest.approx([8.0 - 0.05]) and kw["label"] == "bvp"
    z2 = study.WILSON_Z**2
    assert y.tolist() == [1.0]
    assert np.asarray(kw["yerr"]).tolist() == [[pytest.approx(z2 / (10 + z2), rel=1e-12)], [0.0]]


# n at which the formula's end of 0/n rounds above 0 or that of n/n below 1 (z of 95 %)
@pytest.mark.parametrize("n", [3, 6, 7, 10, 12, 13, 25, 28, 30])
def test_wilson_of_none_and_all_reaches_0_and_1_exactly(n):
    assert study.wilson(0, n)[:2] == (0.0, 0.0)
    assert study.wilson(n, n)[::2] == (1.0, 1.0)


def test_wilson_holds_the_rate_for_every_count_up_to_60():
    for n in range(1, 61):
        for k in range(n + 1):
            p, lo, hi = study.wilson(k, n)
            assert 0.0 <= lo <= p <= hi <= 1.0, (k, n)


# --- refusals, the HTTP source, the counts, the report's numbers --------------------------


@pytest.mark.parametrize(
    ("kind", "value"), [("mass", -1.0), ("stiffness", -2.5), ("terrain", math.inf)]
)
def test_a_bad_mismatch_value_is_carried_by_the_error(kind, value):
    with pytest.raises(tl.ParameterError) as err:
        study.Mismatch(kind, value)
    assert (err.value.field, err.value.value) == ("mismatch.value", value)


LIBRARY_INFO = {
    "params": {"m": {"value": 1.0}},
    "axes": [{"name": n} for n in ("gamma", "dx", "dl")],
}


class ScriptedTransport:
    """An httpx transport that answers GET /v1/library and records every request."""

    def __init__(self):
        import httpx

        self.requests, self.closed = [], False
        self._mock = httpx.MockTransport(lambda request: httpx.Response(200, json=LIBRARY_INFO))

    def handle_request(self, request):
        self.requests.append(request)
        return self._mock.handle_request(request)

    def close(self):
        self.closed = True


def test_service_client_fetches_the_metadata_under_the_setup_timeout():
    from client.http import ServiceLookup

    transport = ScriptedTransport()
    with contextlib.ExitStack() as stack:
        client = study.service_client("http://127.0.0.1:1", 0.02, stack, transport=transport)
        assert isinstance(client, ServiceLookup)
        assert client.timeout == 0.02 and client.retries == 0
        (req,) = transport.requests
        assert (req.method, str(req.url)) == ("GET", "http://127.0.0.1:1/v1/library")
        assert req.extensions["timeout"] == {"connect": 5.0, "read": 5.0, "write": 5.0, "pool": 5.0}
        assert client.library_info() == LIBRARY_INFO  # fetched once
        assert len(transport.requests) == 1 and not transport.closed
    assert transport.closed  # the stack closes the client


@pytest.fixture(scope="module")
def odd_library(tmp_path_factory):
    """The tiny library with a gait and a problem off every default."""
    import copy
    from dataclasses import replace

    lib = tl.read_library(TINY)
    spec = copy.deepcopy(lib.grid_spec)
    spec["cost"] = {"rho_t": None, "rho_u": 2500.0, "w_gamma": 1.5, "w_l": 2.0}
    spec["problem"]["convention"] = "paper"
    odd = replace(
        lib, grid_spec=spec, convention="paper", constants={"gait_dx": 0.45, "gait_apex": 0.85}
    )
    path = tmp_path_factory.mktemp("odd-library") / "odd.h5"
    tl.write_library(path, odd)
    return path


def test_the_http_library_controller(odd_library, monkeypatch):
    from client.http import ServiceError, ServiceLookup, ServiceTimeout, ServiceUnreachable

    calls, transports = [], []
    real_client = study.service_client

    def scripted_client(url, deadline, stack):
        calls.append((url, deadline))
        transports.append(ScriptedTransport())
        return real_client(url, deadline, stack, transport=transports[-1])

    monkeypatch.setattr(study, "service_client", scripted_client)
    spec = study.RunSpec(
        "library", 0.0, 0, source="http", url="http://h:7", library=str(odd_library), deadline=0.037
    )
    with contextlib.ExitStack() as stack:
        ctl = study._library_controller(spec, stack)
        assert not transports[0].closed
    assert transports[0].closed  # the client lives as long as the run's stack
    assert calls == [("http://h:7", 0.037)]
    lib = study.cached_library(str(odd_library))[0]
    assert isinstance(ctl, study.LibraryController) and isinstance(ctl.source, ServiceLookup)
    assert ctl.source.timeout == 0.037
    assert ctl.p == lib.params and ctl.p.mu == 0.5
    assert (ctl.gait.dx, ctl.gait.apex) == (0.45, 0.85)
    assert ctl.cfg.deadline == 0.037
    assert ctl.cfg.cost.rho_u == 2500.0 and ctl.cfg.convention == "paper"
    assert ctl.source_errors == (
        (ServiceUnreachable, "unreachable"),
        (ServiceTimeout, "deadline"),
        (ServiceError, "source_error"),
    )
    assert ctl.axis_names == ("gamma", "dx", "dl")


def test_run_one_of_a_run_with_no_phase_change_warns_of_nothing(fake_sim):
    fake_sim(hops=1, controller_meta=LIBRARY_META, solves=[STANCE_SOLVES[2]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no median of an empty list
        row = study.run_one(study.RunSpec("library", 0.0, 0, hops=1, library=str(TINY))).row
    assert math.isnan(row["time_td_median_s"]) and math.isnan(row["time_lo_median_s"])
    assert math.isnan(row["query_median_s"])


def test_aggregate_counts_a_missing_counter_as_zero():
    rows = []
    for seed, more in enumerate([{"plans_library": 4, "fallback_deadline": 1}, {}]):
        rows.append(
            {
                "controller": "library",
                "condition": "noise 1",
                "noise_level": 1.0,
                "mismatch": "none",
                "mismatch_value": 0.0,
                "seed": seed,
                "hops_target": 5,
                "hops": 5,
                "success": 1,
                "failure": "",
            }
            | more
        )
    (g,) = study.aggregate(rows)
    assert g["counts"] == {"plans_library": 4, "fallback_deadline": 1}


def test_the_torque_jump_axes_are_side_by_side(drawn):
    td, lo = drawn.figures[2].axes
    assert td.get_subplotspec().get_geometry() == (1, 2, 0, 0)
    assert lo.get_subplotspec().get_geometry() == (1, 2, 1, 1)


def test_main_names_the_damaged_library_on_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not an HDF5 file\n" * 8)
    with pytest.raises(tl.LibraryError) as err:
        tl.read_library(bad)
    reason = " ".join(str(err.value).split())
    assert " " in reason
    argv = ["--controllers", "library", "--library", str(bad), "--out", str(tmp_path / "o")]
    assert study.main(argv) == 4
    assert capsys.readouterr().err == f"hopper-study: cannot read {bad}: {reason}\n"


def test_main_hands_the_scheduler_to_the_runs(tmp_path, fake_runs, no_service):
    fake = fake_runs()
    argv = ["--controllers", "pd", "--levels", "0", "--seeds", "1", "--no-mismatch"]
    argv += ["--scheduler", "tcp://10.0.0.1:8786", "--source", "local", "--no-plots"]
    assert study.main([*argv, "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    assert fake.calls[-1][1]["scheduler"] == "tcp://10.0.0.1:8786"


def test_main_report_takes_numpy_numbers(tmp_path, monkeypatch, no_service):
    def run_all(specs, **kw):
        out = []
        for s in specs:
            spec, result = s, _hand_result(s, s.hops)
            result.extras["tau_jumps_td"] = [np.float32(0.5), np.float64(-0.25)]
            result.extras["times_td"] = np.float32(0.125)
            out.append((spec, result))
        return out

    monkeypatch.setattr(study, "run_all", run_all)
    out = tmp_path / "o"
    argv = ["--controllers", "pd", "--levels", "0", "--seeds", "1", "--no-mismatch"]
    assert study.main([*argv, "--out", str(out), "--no-plots"]) == 0
    (run,) = json.loads((out / "study.json").read_text())["runs"]
    assert run["extras"]["tau_jumps_td"] == [0.5, -0.25]
    assert run["extras"]["times_td"] == 0.125


def test_run_one_over_http_closes_its_client_when_the_run_ends(fake_sim, monkeypatch):
    transports = []
    real_client = study.service_client

    def scripted_client(url, deadline, stack):
        transports.append(ScriptedTransport())
        return real_client(url, deadline, stack, transport=transports[-1])

    monkeypatch.setattr(study, "service_client", scripted_client)
    fake = fake_sim(hops=1, controller_meta=LIBRARY_META)
    spec = study.RunSpec(
        "library", 0.0, 0, hops=1, source="http", url="http://h:7", library=str(TINY)
    )
    row = study.run_one(spec).row
    ctl = fake.calls[0][0][0]
    assert ctl.source.timeout == study.DEFAULT_DEADLINE
    assert len(transports) == 1 and transports[0].closed
    assert row["plans_library"] == 3


class ScriptedController:
    """A controller whose hooks return what they were given (no physics)."""

    def __init__(self, params=None):
        self.p = params

    def on_touchdown(self, obs):
        return ("td", obs)

    def on_liftoff(self, obs):
        return ("lo", obs)


def test_run_one_times_each_hook_and_drops_the_start(fake_sim, monkeypatch):
    """A scripted clock: the hooks take 1 (the start's liftoff), 2, 3, 4 and 5 s in turn."""
    clock = iter([0.0, 1.0, 10.0, 12.0, 20.0, 23.0, 30.0, 34.0, 40.0, 45.0])
    monkeypatch.setattr(study, "time", types.SimpleNamespace(perf_counter=lambda: next(clock)))
    monkeypatch.setattr(study, "PDController", ScriptedController)
    fake = fake_sim(hops=2)
    answers = []

    def simulate(ctl, *args):
        answers.append(ctl.on_liftoff("start"))
        for hop in range(2):
            answers.append(ctl.on_touchdown(f"td{hop}"))
            answers.append(ctl.on_liftoff(f"lo{hop}"))
        return fake.simulate(ctl, *args)

    monkeypatch.setattr(study, "simulate", simulate)
    result = study.run_one(study.RunSpec("pd", 0.0, 0, hops=2))
    assert answers == [("lo", "start"), ("td", "td0"), ("lo", "lo0"), ("td", "td1"), ("lo", "lo1")]
    assert result.extras["times_td"] == [2.0, 4.0]
    assert result.extras["times_lo"] == [3.0, 5.0]
    assert result.row["time_td_median_s"] == 3.0 and result.row["time_lo_median_s"] == 4.0
    assert fake.calls[0][0][0].p == tl.HopperParams()


@pytest.mark.parametrize("level", [0.95, 0.9, 0.99])
@pytest.mark.parametrize(
    ("k", "n"), [(0, 1), (0, 21), (1, 2), (3, 10), (7, 1000), (149, 150), (16, 16), (40, 40)]
)
def test_wilson_is_scipys_wilson_interval(k, n, level):
    """scipy.stats.binomtest(k, n).proportion_ci(method="wilson"), z = Φ⁻¹(1 − α/2)."""
    from scipy.stats import binomtest, norm

    want = binomtest(k, n).proportion_ci(confidence_level=level, method="wilson")
    z = norm.ppf(1 - (1 - level) / 2)
    args = (k, n) if level == 0.95 else (k, n, z)
    p, lo, hi = study.wilson(*args)
    assert p == k / n
    assert lo == pytest.approx(want.low, rel=1e-12, abs=1e-15)
    assert hi == pytest.approx(want.high, rel=1e-12, abs=1e-15)
    assert 0.0 <= lo <= p <= hi <= 1.0
