"""Reference tests of ``hopper-demo`` (jobs/demo.py) and ``hopper-sim`` (jobs/simulate.py).

What tests/test_demo_units.py and tests/test_cli_units.py leave out, each checked against
values written out here by hand (no simulation, no build, no HTTP service):

- ``demo.main`` end to end on hand-made runs: the service, the runs and the liftoff-shift
  measurement are replaced by recording stand-ins (the service by a tiny real subprocess,
  stopped on leaving the block like ``hopper-serve``); checked are the RunSpecs each run
  gets (controller, noise level, seed, source, URL, record kept noise-free only, hops,
  library, deadline, BVP cost), the order service -> library runs -> stop -> PD/BVP pool,
  every printed line on stdout and stderr (the library line, the table's header and
  columns, each criterion's PASS/FAIL line, the liftoff-shift line, the median times, the
  final line), ``report.json`` read back with ``json`` key by key (indent 1, numpy numbers
  as floats), the exit codes 2, 4 and 6 and that the service is stopped when a run fails.
- ``demo.ensure_library`` building a missing library (the build replaced by a copy of the
  committed tests/data/stance-library-1.2.0.h5): the build's arguments and the report;
  a validation that fails (11 of 12 converged, two problems) as reported and printed.
- ``demo._figures`` and ``simulate.plot_run`` on hand-made records, with ``savefig``
  recording the figure instead of rendering it: the files, dpi and sizes, axis labels and
  titles, the exact rows each window selects (rows placed exactly on each window's bound
  and one step beyond), the plotted values (channels of the hand-made state; the stance
  jerk of γ = γ0 + C (t - t_td)³ is 6 C), line widths, legends, grids, the box plot's
  whiskers at the minimum and maximum and its log axis; the message without matplotlib.
- ``simulate._stance_window``; ``simulate._run`` and ``main`` with ``simulate``,
  ``summarize``, ``plot_run`` and ``return_map_analysis`` recorded: the arguments each
  gets (non-default params and gait, the PD's T_s fixed at π √(m/k) for the return map,
  the map's start state), ``metrics.json`` key by key, the ratios PD / BVP computed by
  hand, the exit status, the stderr lines.
- both option parsers' help texts, programme names and descriptions.

Nothing here simulates, builds, renders a figure or opens a socket; the file runs in
about 3-4 s on 2 cores.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import shutil
import subprocess
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import jobs.simulate as sim_cli
import trajlib as tl
from jobs import demo
from jobs.grid import load_spec
from jobs.study import RunResult, RunSpec, ServiceStartError, stop_service
from trajlib.sim.record import SimRecord

LIBRARY = Path(__file__).parent / "data" / "stance-library-1.2.0.h5"
LIBRARY_INFO = {
    "path": str(LIBRARY),
    "built": False,
    "valid": True,
    "problems": [],
    "converged": 12,
    "entries": 12,
}
URL = "http://127.0.0.1:9"
NAN = math.nan
TAU = "|Δτ| at liftoff, PD / library"
PAPER = "paper's jerk at touchdown, PD / library"
DGAMMA = "|Δγ̇| at touchdown (rad/s)"
RMS = "in-phase RMS jerk, library / BVP"


# ----------------------------------------------------------------------------------------
# figures: savefig records the figure instead of rendering it


@pytest.fixture
def saved(monkeypatch):
    """The (figure, path, keywords) of every ``Figure.savefig`` call; nothing is drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.figure

    calls = []

    def record(self, fname, **kw):
        calls.append((self, fname, kw))

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", record)
    # the layout is not what is tested here, and it takes most of the time
    monkeypatch.setattr(matplotlib.figure.Figure, "tight_layout", lambda self, **kw: None)
    return calls


def _texts(ax) -> tuple[str, str, str]:
    return ax.get_xlabel(), ax.get_ylabel(), ax.get_title()


def _grid_alpha(ax) -> float | None:
    line = ax.xaxis.get_gridlines()[0]
    return line.get_alpha() if line.get_visible() else None


def _xy(line) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float)


# ----------------------------------------------------------------------------------------
# demo: hand-made runs


def _row(hops, tau_lo=1.0, paper=1.0, dgamma=1.0, rms=1.0, **extra) -> dict:
    row = dict(
        hops=hops,
        failure="",
        paper_jerk_td_max=paper,
        paper_jerk_lo_max=10.0,
        dgamma_jump_td_max=dgamma,
        tau_jump_td_max=0.5,
        tau_jump_lo_max=tau_lo,
        jerk_rms=rms,
        jerk_peak=50.0,
        peak_tau=1.0,
        peak_F=40.0,
        tau_saturated_steps=0,
        td_angle_error_max=1e-3,
        apex_height_error_max=1e-3,
        apex_speed_error_max=1e-3,
        max_abs_psi=0.01,
        time_td_median_s=0.01,
        time_lo_median_s=0.002,
    )
    return row | extra


def _log(source, source_time, shift=0.0):
    return {
        "source": source,
        "cause": "",
        "source_time": source_time,
        "point": {"gamma": 0.09},
        "liftoff_shift": shift,
    }


def _lib_row(hops, **kw):
    counts = dict(plans_online=0, plans_pd=0, fallback_deadline=0, fallback_outside_grid=0)
    return _row(hops, **(counts | kw))


# (controller, noise level, seed) -> (row, times_td, library_log); --noise 2.5 --seeds 4,7
RUNS = {
    ("library", 0.0, 0): (
        _lib_row(
            5,
            tau_lo=0.0625,
            paper=2.0e4,
            dgamma=1e-3,
            rms=2.2,
            plans_online=np.int64(1),
            fallback_deadline=1,
            query_median_s=0.003,
        ),
        [0.010, 0.012],
        [_log("library", 0.002, 0.01), _log("online", 0.5), _log("library", 0.004)],
    ),
    ("library", 2.5, 4): (
        _lib_row(
            4,
            failure="slip",
            tau_lo=0.0625,
            rms=2.2002,
            plans_online=2,
            plans_pd=1,
            fallback_outside_grid=3,
        ),
        [0.011],
        [_log("library", 0.003, -0.02), _log("pd", 0.9)],
    ),
    ("library", 2.5, 7): (_lib_row(2, tau_lo=0.0625, rms=1.0), [0.020, 0.030], []),
    ("pd", 0.0, 0): (_row(5, tau_lo=6.25, paper=1.998e6), [1e-6], []),
    ("pd", 2.5, 4): (_row(1, failure="fell", tau_lo=6.24375), [2e-6, 3e-6], []),
    ("pd", 2.5, 7): (_row(0, failure="fell", tau_lo=7.0), [4e-6], []),
    ("bvp", 0.0, 0): (_row(5, rms=2.0), [0.05, 0.07], []),
    ("bvp", 2.5, 4): (_row(5, rms=2.0), [0.06], []),
    ("bvp", 2.5, 7): (_row(3, rms=2.0), [], []),
}
ORDER = [
    ("library", 0.0, 0),
    ("library", 2.5, 4),
    ("library", 2.5, 7),
    ("pd", 0.0, 0),
    ("pd", 2.5, 4),
    ("pd", 2.5, 7),
    ("bvp", 0.0, 0),
    ("bvp", 2.5, 4),
    ("bvp", 2.5, 7),
]
SHIFT_COST = {
    "points": 2,
    "abs_shift_median_rad": 0.0213,
    "abs_shift_max_rad": 0.03,
    "shifted": {
        "tau": {"median": 0.006, "max": 0.0123},
        "gamma": {"median": 2e-5, "max": 4.56e-5},
        "T": {"median": 3e-4, "max": 7.8e-4},
    },
    "unshifted": {
        "tau": {"median": 5e-5, "max": 1.1e-4},
        "gamma": {"median": 1e-6, "max": 2.2e-6},
        "T": {"median": 1e-6, "max": 3.3e-6},
    },
}


def _result(spec: RunSpec, runs: dict) -> RunResult:
    key = (spec.controller, spec.noise_level, spec.seed)
    row, times, log = runs[key] if key in runs else (_row(spec.seed + 1), [], [])
    summary = {"jerk": {"all": {"per_hop": {"integral_median": 10.0 * (spec.seed + 1)}}}}
    extras = {"times_td": list(times), "library_log": list(log)}
    record = f"record of {spec.controller}" if spec.keep_record else None
    return RunResult(row=dict(row), summary=summary, extras=extras, record=record)


class Stage:
    """Recording stand-ins for the service, the runs, the shift cost and the figures."""

    def __init__(self, monkeypatch, runs=RUNS, cost=SHIFT_COST, figures=("a.png", "b.png")):
        self.events, self.lib_specs, self.pool, self.cost_calls = [], [], [], []
        self.figure_calls, self.library_calls, self.proc = [], [], None
        self.runs, self.cost, self.figures = runs, cost, figures
        self.start_error = self.run_error = None
        real_ensure = demo.ensure_library

        def ensure(path, progress, workers):
            self.library_calls.append((path, progress, workers))
            return real_ensure(path, progress, workers)

        monkeypatch.setattr(demo, "ensure_library", ensure)
        monkeypatch.setattr(demo, "exit_on_sigterm", lambda: self.events.append("sigterm"))
        monkeypatch.setattr(demo, "serve", self.serve)
        monkeypatch.setattr(demo, "run_one", self.run_one)
        monkeypatch.setattr(demo, "run_all", self.run_all)
        monkeypatch.setattr(demo, "shift_cost", self.shift_cost)
        monkeypatch.setattr(demo, "_figures", self.draw)

    @contextlib.contextmanager
    def serve(self, library):
        self.events.append(("serve", library))
        if self.start_error is not None:
            raise self.start_error
        self.proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
        try:
            yield URL, self.proc
        finally:
            stop_service(self.proc, timeout=10.0)
            self.events.append("stopped")

    def run_one(self, spec):
        assert self.proc is not None and self.proc.poll() is None  # the service is up
        self.lib_specs.append(spec)
        if self.run_error is not None:
            raise self.run_error
        return _result(spec, self.runs)

    def run_all(self, specs, *, workers=-1, scheduler="unset", progress="unset"):
        assert self.proc.poll() is not None  # stopped once the library runs are done
        self.events.append("pool")
        self.pool.append((list(specs), workers, scheduler, progress))
        return [(s, _result(s, self.runs)) for s in specs]

    def shift_cost(self, library, logs, limit):
        self.cost_calls.append((library, list(logs), limit))
        return self.cost

    def draw(self, out, records, times):
        self.figure_calls.append((out, records, times))
        return [out / f for f in self.figures]


ARGV = [
    "--library",
    str(LIBRARY),
    "--hops",
    "3",
    "--noise",
    "2.5",
    "--seeds",
    "4,7",
    "--deadline",
    "0.25",
    "--bvp-cost",
    "paper",
    "-j",
    "1",
    "--shift-points",
    "5",
    "--no-progress",
]
COLUMNS = ["library n0", "pd n0", "bvp n0", "library n2.5", "pd n2.5", "bvp n2.5"]
ROW_LABELS = [label for label, *_ in demo.TABLE_ROWS]
CRITERIA = [
    (TAU, "noise 0, seed 0", 0.0625, 6.25, 100.0, ">= 100", True),
    (PAPER, "noise 0, seed 0", 2.0e4, 1.998e6, 99.9, ">= 100", False),
    (DGAMMA, "noise 0, seed 0", 1e-3, None, 1e-3, "<= 0.001", True),
    (RMS, "noise 0, seed 0", 2.2, 2.0, 1.1, "<= 1.1", True),
    (TAU, "noise 2.5, seed 4", 0.0625, 6.24375, 99.9, ">= 100", False),
    (RMS, "noise 2.5, seed 4", 2.2002, 2.0, 1.1001, "<= 1.1", False),
    (TAU, "noise 2.5, seed 7", 0.0625, 7.0, 112.0, ">= 100", True),
    (RMS, "noise 2.5, seed 7", 1.0, 2.0, 0.5, "<= 1.1", True),
]


def _spec(controller, level, seed, **kw) -> RunSpec:
    common = dict(hops=3, library=str(LIBRARY), deadline=0.25, bvp_cost="paper")
    return RunSpec(controller, level, seed, keep_record=level == 0, **(common | kw))


@pytest.fixture
def demo_run(monkeypatch, tmp_path, capsys):
    """``hopper-demo ARGV --out <new>/<nested>`` on the hand-made runs."""
    stage = Stage(monkeypatch)
    out = tmp_path / "new" / "demo"
    t0 = time.perf_counter()
    code = demo.main([*ARGV, "--out", str(out)])
    elapsed = time.perf_counter() - t0
    printed = capsys.readouterr()
    return SimpleNamespace(
        code=code, out=out, stage=stage, stdout=printed.out, stderr=printed.err, elapsed=elapsed
    )


def test_demo_main_runs_the_library_through_the_service_then_the_pool(demo_run):
    st = demo_run.stage
    assert demo_run.code == demo.EXIT_OK == 0
    assert st.library_calls == [(LIBRARY, False, 1)]  # progress off (--no-progress), -j 1
    assert st.events == ["sigterm", ("serve", LIBRARY), "stopped", "pool"]
    assert st.proc.returncode == -15  # SIGTERM
    conditions = [(0.0, 0), (2.5, 4), (2.5, 7)]
    assert st.lib_specs == [_spec("library", lv, s, source="http", url=URL) for lv, s in conditions]
    assert [s.keep_record for s in st.lib_specs] == [True, False, False]
    (specs, workers, scheduler, progress), *more = st.pool
    assert not more
    assert specs == [_spec(c, lv, s) for c in ("pd", "bvp") for lv, s in conditions]
    assert all(s.source == "local" and s.url is None for s in specs)
    assert (workers, scheduler, progress) == (1, "unset", False)
    # the library runs' plan logs, in run order, and the --shift-points limit
    logs = RUNS[ORDER[0]][2] + RUNS[ORDER[1]][2]
    assert st.cost_calls == [(LIBRARY, logs, 5)]
    (out, records, times), *more = st.figure_calls
    assert not more and out == demo_run.out
    assert records == {c: f"record of {c}" for c in ("library", "pd", "bvp")}  # noise-free
    assert times == {
        "library TD (hook)": [0.010, 0.012, 0.011, 0.020, 0.030],
        "library query (HTTP)": [0.002, 0.004, 0.003],
        "bvp TD (hook)": [0.05, 0.07, 0.06],
        "pd TD (hook)": [1e-6, 2e-6, 3e-6, 4e-6],
    }


def test_demo_main_stderr_is_the_service_and_the_library_runs(demo_run):
    pid = demo_run.stage.proc.pid
    assert demo_run.stderr.splitlines() == [
        f"hopper-serve ready at {URL} (pid {pid})",
        "library via HTTP, noise 0 seed 0: 5 hops",
        "library via HTTP, noise 2.5 seed 4: 4 hops",
        "library via HTTP, noise 2.5 seed 7: 2 hops",
    ]


def _criterion_line(name, cond, measured, required, passed) -> str:
    verdict = "PASS" if passed else "FAIL"
    return f"  {verdict}  {name.ljust(42)} {cond.ljust(16)} {measured:.4g} (required {required})"


def test_demo_main_stdout_line_by_line(demo_run):
    lines = demo_run.stdout.split("\n")
    assert lines[0] == f"library {LIBRARY}: 12/12 converged, valid"
    assert lines[1] == ""
    # the table: 20 rows, the two fallback causes that occurred, the plans; columns 13
    # wide (the longest name, "library n2.5", is 12 characters), labels 39
    table = lines[2:26]
    assert table[0] == " " * 39 + "".join(n.rjust(13) for n in COLUMNS)
    hops = ["5", "5", "5", "6", "1", "8"]
    assert table[1] == "hops completed".ljust(39) + "".join(h.rjust(13) for h in hops)
    assert [t[:39].rstrip() for t in table[1:]] == ROW_LABELS + [
        "fallbacks: deadline",
        "fallbacks: outside_grid",
        "plans from the online solve / PD",
    ]
    assert all(len(t) == 39 + 6 * 13 for t in table)
    assert lines[26:28] == ["", "Issue 11 criteria (measured on these runs):"]
    assert lines[28:36] == [
        _criterion_line(name, cond, measured, req, ok)
        for name, cond, _, _, measured, req, ok in CRITERIA
    ]
    assert lines[28] == (
        "  PASS  |Δτ| at liftoff, PD / library"
        + " " * 13
        + " noise 0, seed 0  100 (required >= 100)"
    )
    assert lines[36:38] == [
        "",
        "Liftoff-shift correction against a fresh solve, 2 served touchdowns "
        "(|δ| median 0.0213 rad): max |Δτ| 0.0123 N·m, |Δγ| 4.56e-05 rad, |ΔT| 0.00078 s "
        "(at δ = 0: 0.00011, 2.2e-06, 3.3e-06)",
    ]
    assert lines[38] == (
        "median time per touchdown: library 12 ms (query via HTTP 3 ms), online BVP 60 ms"
    )
    report = json.loads((demo_run.out / "report.json").read_text())
    out = demo_run.out
    assert lines[39:] == [
        "",
        f"wall time {report['wall_time_s']:.1f} s; wrote {out / 'report.json'}, "
        f"{out / 'a.png'}, {out / 'b.png'}",
        "",
    ]


def test_demo_report_json_key_by_key(demo_run):
    text = (demo_run.out / "report.json").read_text()
    report = json.loads(text)
    assert text == json.dumps(report, indent=1)  # indented by one
    assert list(report) == [
        "command",
        "library",
        "service",
        "hops",
        "bvp_cost",
        "conditions",
        "table",
        "criteria",
        "shift_cost",
        "median_time_ms",
        "runs",
        "wall_time_s",
    ]
    assert report["command"] == "hopper-demo " + " ".join([*ARGV, "--out", str(demo_run.out)])
    assert report["library"] == LIBRARY_INFO
    pid = demo_run.stage.proc.pid
    assert report["service"] == {"url": URL, "pid": pid, "exit_code": -15}
    assert (report["hops"], report["bvp_cost"]) == (3, "paper")
    assert report["conditions"] == [
        {"noise_level": 0.0, "seed": 0},
        {"noise_level": 2.5, "seed": 4},
        {"noise_level": 2.5, "seed": 7},
    ]
    table = report["table"]
    assert list(table) == ROW_LABELS + [
        "fallbacks: deadline",
        "fallbacks: outside_grid",
        "plans from the online solve / PD",
    ]
    assert all(list(cells) == COLUMNS for cells in table.values())
    assert list(table["hops completed"].values()) == ["5", "5", "5", "6", "1", "8"]
    assert list(table["failures"].values()) == ["0", "0", "0", "1", "2", "0"]
    assert list(table["fallbacks: deadline"].values()) == ["1", "-", "-", "0", "-", "-"]
    assert list(table["fallbacks: outside_grid"].values()) == ["0", "-", "-", "3", "-", "-"]
    assert list(table["plans from the online solve / PD"].values()) == [
        "1 / 0",
        "-",
        "-",
        "2 / 1",
        "-",
        "-",
    ]
    assert list(table["in-phase ∫j² dt per hop, median"].values()) == [
        "10",
        "10",
        "10",
        "80",
        "80",
        "80",
    ]
    assert report["criteria"] == [
        {
            "name": name,
            "condition": cond,
            "library": lib,
            "reference": ref,
            "measured": pytest.approx(measured, rel=1e-12),
            "required": req,
            "passed": ok,
        }
        for name, cond, lib, ref, measured, req, ok in CRITERIA
    ]
    assert report["shift_cost"] == SHIFT_COST
    assert report["median_time_ms"] == pytest.approx(
        {
            "library TD (hook)": 12.0,
            "library query (HTTP)": 3.0,
            "bvp TD (hook)": 60.0,
            "pd TD (hook)": 0.0025,
        },
        rel=1e-12,
    )
    assert [(r["controller"], r["noise_level"], r["seed"]) for r in report["runs"]] == ORDER
    for run, key in zip(report["runs"], ORDER, strict=True):
        assert list(run) == ["controller", "noise_level", "seed", "row", "summary"]
        assert run["row"] == json.loads(json.dumps(RUNS[key][0], default=float))
        integral = 10.0 * (key[2] + 1)
        assert run["summary"] == {"jerk": {"all": {"per_hop": {"integral_median": integral}}}}
    # a numpy integer is written as a float
    plans = report["runs"][0]["row"]["plans_online"]
    assert plans == 1.0 and isinstance(plans, float)
    assert 0.0 < report["wall_time_s"] <= demo_run.elapsed


def test_demo_main_defaults_and_the_command_line_of_sys_argv(monkeypatch, tmp_path, capsys):
    # no shifted touchdown, no BVP hook times, progress on, no figures, an existing --out
    stage = Stage(monkeypatch, runs={}, cost=dict(SHIFT_COST, points=0))
    out = tmp_path / "out"
    out.mkdir()
    argv = ["--library", str(LIBRARY), "--out", str(out), "--no-figures"]
    monkeypatch.setattr(sys, "argv", ["hopper-demo", *argv])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no median of an empty list
        assert demo.main() == demo.EXIT_OK
    printed = capsys.readouterr()
    assert stage.library_calls == [(LIBRARY, True, 2)]
    conditions = [(0.0, 0), (1.0, 0), (1.0, 1), (1.0, 2)]  # --noise 1 --seeds 0,1,2
    common = dict(hops=20, library=str(LIBRARY), deadline=0.01, bvp_cost="library")
    assert stage.lib_specs == [
        RunSpec("library", lv, s, source="http", url=URL, keep_record=lv == 0, **common)
        for lv, s in conditions
    ]
    (specs, workers, _, progress), *_ = stage.pool
    assert (workers, progress) == (2, True)
    assert specs == [
        RunSpec(c, lv, s, keep_record=lv == 0, **common)
        for c in ("pd", "bvp")
        for lv, s in conditions
    ]
    assert stage.cost_calls == [(LIBRARY, [], 20)]
    assert stage.figure_calls == []
    lines = printed.out.split("\n")
    assert "Liftoff-shift" not in printed.out
    report = json.loads((out / "report.json").read_text())
    assert lines[-4:] == [
        "median time per touchdown: library nan ms (query via HTTP nan ms), online BVP nan ms",
        "",
        f"wall time {report['wall_time_s']:.1f} s; wrote {out / 'report.json'}",
        "",
    ]
    assert lines[-5] == _criterion_line(RMS, "noise 1, seed 2", 1.0, "<= 1.1", True)
    assert report["command"] == "hopper-demo " + " ".join(argv)
    assert all(math.isnan(v) for v in report["median_time_ms"].values())
    assert list(report["median_time_ms"]) == [
        "library TD (hook)",
        "library query (HTTP)",
        "bvp TD (hook)",
        "pd TD (hook)",
    ]
    assert report["conditions"] == [{"noise_level": lv, "seed": s} for lv, s in conditions]
    assert list(report["table"]["hops completed"]) == [
        "library n0",
        "pd n0",
        "bvp n0",
        "library n1",
        "pd n1",
        "bvp n1",
    ]
    assert (report["hops"], report["bvp_cost"]) == (20, "library")


def test_demo_main_service_that_does_not_start_is_exit_6(monkeypatch, tmp_path, capsys):
    stage = Stage(monkeypatch)
    stage.start_error = ServiceStartError("hopper-serve exited with 1: no such file")
    out = tmp_path / "o"
    assert demo.main([*ARGV, "--out", str(out)]) == demo.EXIT_SERVICE == 6
    printed = capsys.readouterr()
    assert printed.err.splitlines() == [
        "hopper-demo: the service did not start: hopper-serve exited with 1: no such file"
    ]
    assert printed.out == f"library {LIBRARY}: 12/12 converged, valid\n"
    assert stage.lib_specs == [] and stage.pool == [] and list(out.iterdir()) == []


def test_demo_main_stops_the_service_when_a_library_run_fails(monkeypatch, tmp_path):
    stage = Stage(monkeypatch)
    stage.run_error = RuntimeError("the run broke")
    with pytest.raises(RuntimeError, match="the run broke"):
        demo.main([*ARGV, "--out", str(tmp_path / "o")])
    assert stage.events == ["sigterm", ("serve", LIBRARY), "stopped"]
    assert stage.proc.returncode == -15
    assert not (tmp_path / "o" / "report.json").exists()


def test_demo_main_report_that_cannot_be_written_is_exit_4(monkeypatch, tmp_path, capsys):
    Stage(monkeypatch)
    out = tmp_path / "o"
    (out / "report.json").mkdir(parents=True)
    assert demo.main([*ARGV, "--out", str(out)]) == demo.EXIT_IO == 4
    err = capsys.readouterr().err.splitlines()
    assert err[-1] == (
        f"hopper-demo: cannot write the output in {out}: [Errno 21] Is a directory: "
        f"'{out / 'report.json'}'"
    )


def test_demo_main_figures_that_cannot_be_written_is_exit_4(monkeypatch, tmp_path, capsys):
    Stage(monkeypatch)

    def broken(out, records, times):
        raise PermissionError(13, "Permission denied", str(out / "torque.png"))

    monkeypatch.setattr(demo, "_figures", broken)
    out = tmp_path / "o"
    assert demo.main([*ARGV, "--out", str(out)]) == demo.EXIT_IO
    err = capsys.readouterr().err.splitlines()
    assert err[-1] == (
        f"hopper-demo: cannot write the output in {out}: [Errno 13] Permission denied: "
        f"'{out / 'torque.png'}'"
    )
    assert not (out / "report.json").exists()


# ----------------------------------------------------------------------------------------
# demo: ensure_library builds a missing library


def test_ensure_library_builds_the_default_preset_where_there_is_no_file(
    monkeypatch, tmp_path, capsys
):
    calls = []

    def build(spec, out, workers="unset", progress="unset"):
        calls.append((spec, out, workers, progress))
        shutil.copy(LIBRARY, out)
        return SimpleNamespace(wall_time=12.5, entries=99)

    monkeypatch.setattr(demo, "build", build)
    path = tmp_path / "lib.h5"
    info = demo.ensure_library(path, True, 3)
    assert calls == [(load_spec("default"), path, 3, True)]
    assert capsys.readouterr().err == (
        f"hopper-demo: no library at {path}; building the default preset\n"
    )
    # the validation's numbers replace the build's count of entries
    assert list(info) == [
        "path",
        "built",
        "build_time_s",
        "entries",
        "valid",
        "problems",
        "converged",
    ]
    assert info == {
        "path": str(path),
        "built": True,
        "build_time_s": 12.5,
        "entries": 12,
        "valid": True,
        "problems": [],
        "converged": 12,
    }
    # the file is there now: validated, not built again
    assert demo.ensure_library(path, False, 1) == LIBRARY_INFO | {"path": str(path)}
    assert len(calls) == 1
    other = tmp_path / "other.h5"
    demo.ensure_library(other, False, 1)
    assert calls[1] == (load_spec("default"), other, 1, False)


def _invalid(monkeypatch):
    check = SimpleNamespace(
        ok=False,
        problems=("entry 3: residual 2e-3", "entry 7: not converged"),
        summary={"entries": 12, "converged": 11},
    )
    monkeypatch.setattr(tl, "validate_library", lambda path: check)


def test_ensure_library_reports_the_validation(monkeypatch):
    _invalid(monkeypatch)
    assert demo.ensure_library(LIBRARY, False, 1) == {
        "path": str(LIBRARY),
        "built": False,
        "valid": False,
        "problems": ["entry 3: residual 2e-3", "entry 7: not converged"],
        "converged": 11,
        "entries": 12,
    }


def test_demo_main_library_that_fails_validation_is_exit_2(monkeypatch, tmp_path, capsys):
    stage = Stage(monkeypatch)
    _invalid(monkeypatch)
    assert demo.main([*ARGV, "--out", str(tmp_path / "o")]) == demo.EXIT_LIBRARY == 2
    printed = capsys.readouterr()
    assert printed.out == f"library {LIBRARY}: 11/12 converged, INVALID\n"
    assert printed.err.splitlines() == [
        "PROBLEM: entry 3: residual 2e-3",
        "PROBLEM: entry 7: not converged",
    ]
    assert stage.events == [] and stage.lib_specs == []


# ----------------------------------------------------------------------------------------
# demo: the figures

TD2 = 0.5  # the 2nd touchdown of record "library"
# rows placed exactly on each window's bounds (computed as the job computes them) and
# 1 µs beyond: the torque window 0.1 s before to 0.9 s after, the leg rate's 20 ms
LIB_T = np.array(
    [
        0.0,
        0.25,
        TD2 - 0.1 - 1e-6,
        TD2 - 0.1,
        TD2 - 0.05,
        TD2 - 0.02 - 1e-6,
        TD2 - 0.02,
        TD2 - 0.001,
        TD2,
        TD2 + 0.001,
        TD2 + 0.02,
        TD2 + 0.02 + 1e-6,
        TD2 + 0.3,
        TD2 + 0.9,
        TD2 + 0.9 + 1e-6,
        1.6,
    ]
)
TORQUE_ROWS = slice(3, 14)
LEG_RATE_ROWS = slice(6, 11)


def _flight_record(t, touchdowns, offset) -> SimRecord:
    """Flight rows: γ̇ = 2 t - 1 + offset, ψ = 10 + t + offset, τ = 3 t + offset."""
    t = np.asarray(t, float)
    state = np.zeros((t.size, 8))
    state[:, 5] = 2 * t - 1 + offset
    state[:, 6] = 10 + t + offset
    u = np.zeros((t.size, 2))
    u[:, 1] = 3 * t + offset
    events = [{"kind": "touchdown", "t": x} for x in touchdowns]
    meta = {"params": tl.HopperParams().to_dict()}
    return SimRecord(t, np.zeros(t.size, dtype=int), state, u, events, None, meta)


def test_demo_figures_plot_the_documented_windows_and_labels(saved, tmp_path):
    import matplotlib.colors
    import matplotlib.pyplot as plt

    records = {
        "library": _flight_record(LIB_T, [0.25, TD2], 0.0),
        "pd": _flight_record(np.linspace(0.0, 1.0, 11), [0.3], 5.0),  # one touchdown only
    }
    times = {
        "library TD (hook)": [0.001, 0.002, 0.004, 0.1],
        "library query (HTTP)": [],
        "bvp TD (hook)": [0.05, 0.06],
        "pd TD (hook)": [2e-6],
    }
    files = demo._figures(tmp_path, records, times)
    names = ["torque.png", "leg_rate_touchdown.png", "body_angle.png", "phase_change_time.png"]
    assert files == [tmp_path / n for n in names]
    assert [(path, kw) for _, path, kw in saved] == [(tmp_path / n, {"dpi": 120}) for n in names]
    assert plt.get_fignums() == []  # every figure closed
    figs = [fig for fig, _, _ in saved]
    for fig in figs:
        assert tuple(fig.get_size_inches()) == (8.0, 4.0) and len(fig.axes) == 1
    torque, leg_rate, body, boxes = (fig.axes[0] for fig in figs)
    assert _texts(torque) == (
        "time since the 2nd touchdown (s)",
        "hip torque τ (N·m)",
        "Hip torque over a hop, noise-free (jumps at the phase changes)",
    )
    assert _texts(leg_rate) == (
        "time since touchdown (ms)",
        "leg rate γ̇ (rad/s)",
        "Leg rate across a touchdown, noise-free (the PD's kink)",
    )
    assert _texts(body) == (
        "time t (s)",
        "body angle ψ (rad)",
        "Body angle over the run, noise-free",
    )
    assert _texts(boxes) == ("", "ms", "Time per phase change (all runs)")
    assert [_grid_alpha(ax) for ax in (torque, leg_rate, body, boxes)] == [0.3] * 4

    # torque: only the record with a 2nd touchdown, rows within [-0.1, 0.9] s of it
    (line,) = torque.lines
    x, y = _xy(line)
    np.testing.assert_allclose(x, LIB_T[TORQUE_ROWS] - TD2, rtol=0, atol=1e-15)
    np.testing.assert_allclose(y, 3 * LIB_T[TORQUE_ROWS], rtol=1e-15)
    assert (line.get_label(), line.get_linewidth()) == ("library", 1.0)
    assert [t.get_text() for t in torque.get_legend().get_texts()] == ["library"]
    # leg rate: ±20 ms, in ms
    (line,) = leg_rate.lines
    x, y = _xy(line)
    np.testing.assert_allclose(x, 1e3 * (LIB_T[LEG_RATE_ROWS] - TD2), rtol=0, atol=1e-12)
    assert x[0] == pytest.approx(-20.0, abs=1e-12) and x[-1] == pytest.approx(20.0, abs=1e-12)
    np.testing.assert_allclose(y, 2 * LIB_T[LEG_RATE_ROWS] - 1, rtol=1e-15)
    assert (line.get_label(), line.get_linewidth()) == ("library", 1.0)
    assert leg_rate.get_legend() is not None
    # body angle: every record over its whole run
    lib_line, pd_line = body.lines
    x, y = _xy(lib_line)
    np.testing.assert_array_equal(x, LIB_T)
    np.testing.assert_allclose(y, 10 + LIB_T, rtol=1e-15)
    x, y = _xy(pd_line)
    np.testing.assert_allclose(x, np.linspace(0, 1, 11), rtol=1e-15)
    np.testing.assert_allclose(y, 15 + np.linspace(0, 1, 11), rtol=1e-15)
    assert [(ln.get_label(), ln.get_linewidth()) for ln in body.lines] == [
        ("library", 1.0),
        ("pd", 1.0),
    ]
    assert [t.get_text() for t in body.get_legend().get_texts()] == ["library", "pd"]
    # the times: one box per non-empty list, in ms, whiskers at the min and max, log axis
    assert boxes.get_yscale() == "log" and boxes.get_legend() is None
    assert list(boxes.get_xticks()) == [1, 2, 3]
    labels = boxes.get_xticklabels()
    assert [t.get_text() for t in labels] == ["library TD (hook)", "bvp TD (hook)", "pd TD (hook)"]
    assert {t.get_fontsize() for t in labels} == {8.0}
    lines = boxes.lines
    assert len(lines) == 3 * 7  # box, 2 whiskers, 2 caps, median, fliers per box
    expected = [  # (q1, q3, min, max, median) in ms
        (1.75, 28.0, 1.0, 100.0, 3.0),
        (52.5, 57.5, 50.0, 60.0, 55.0),
        (0.002, 0.002, 0.002, 0.002, 0.002),
    ]
    for i, (q1, q3, lo, hi, med) in enumerate(expected):
        box, w_lo, w_hi, c_lo, c_hi, median, fliers = lines[7 * i : 7 * i + 7]
        np.testing.assert_allclose(_xy(box)[1], [q1, q1, q3, q3, q1], rtol=1e-12)
        np.testing.assert_allclose(_xy(w_lo)[1], [q1, lo], rtol=1e-12)
        np.testing.assert_allclose(_xy(w_hi)[1], [q3, hi], rtol=1e-12)
        np.testing.assert_allclose(_xy(c_lo)[1], [lo, lo], rtol=1e-12)
        np.testing.assert_allclose(_xy(c_hi)[1], [hi, hi], rtol=1e-12)
        np.testing.assert_allclose(_xy(median)[1], [med, med], rtol=1e-12)
        assert _xy(fliers)[1].size == 0
        np.testing.assert_allclose(_xy(w_lo)[0], [i + 1, i + 1])
    assert matplotlib.colors.to_hex(torque.lines[0].get_color()) == "#1f77b4"


def test_demo_figures_without_matplotlib_say_how_to_install_it(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    assert demo._figures(tmp_path, {"library": None}, {}) == []
    assert capsys.readouterr().out == (
        "matplotlib is not installed: pip install 'hopper-trajlib[plot]' for plots\n"
    )
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------------------
# the option parsers' help


def _helps(parser) -> dict:
    return {a.dest: a.help for a in parser._actions if a.dest != "help"}


def test_demo_parser_help_texts():
    p = demo._parser()
    assert p.prog == "hopper-demo"
    assert _helps(p) == {
        "library": "stance library; built from the default preset if missing",
        "out": "output directory",
        "hops": "hops per run",
        "noise": "noise level of the noisy runs",
        "seeds": "seeds of the noisy runs",
        "deadline": "library controller deadline, s",
        "bvp_cost": "the online BVP controller's cost: the library's own (default: the criteria "
        "then compare the lookup with the solve it replaces) or the paper's pure jerk",
        "workers": "processes for PD and BVP runs",
        "shift_points": "fresh solves measuring the liftoff-shift cost",
        "no_figures": None,
        "no_progress": None,
    }
    assert [a.option_strings for a in p._actions][1:] == [
        ["--library"],
        ["--out"],
        ["--hops"],
        ["--noise"],
        ["--seeds"],
        ["--deadline"],
        ["--bvp-cost"],
        ["--workers", "-j"],
        ["--shift-points"],
        ["--no-figures"],
        ["--no-progress"],
    ]
    assert demo._parser().parse_args(["--workers", "3"]).workers == 3
    assert demo._parser().parse_args(["--bvp-cost", "paper"]).bvp_cost == "paper"


def test_sim_parser_help_texts():
    p = sim_cli._parser()
    assert p.prog == "hopper-sim"
    assert p.description == (
        "``hopper-sim``: run the paper's Section IV experiment and write metrics and figures."
    )
    assert _helps(p) == {
        "controller": None,
        "hops": "hops per run (default 50)",
        "noise": "noise level, multiple of trajlib.sim.noise.NoiseModel() (default 1)",
        "seed": "noise seed, >= 0 (default 0)",
        "dt": "time step, s",
        "convention": None,
        "no_feedback": "BVP controller open loop",
        "return_map": "also compute the apex return map (noise-free, ~1 min)",
        "no_figures": None,
        "save_records": "write <controller>.npz",
        "out": None,
    }
    with pytest.raises(SystemExit) as exc:
        p.parse_args(["--controller", "library"])
    assert exc.value.code == 2


# ----------------------------------------------------------------------------------------
# hopper-sim: _stance_window and plot_run on hand-made records

DT = 1e-3
C_JERK = 50.0  # stance γ = 0.1 + C (t - t_td)³: jerk 6 C = 300 rad/s³


def _hop_record(n_hops: int) -> tuple[SimRecord, dict]:
    """``n_hops`` hops on a 1 ms grid: touchdowns at 30 + 100 i ms, stances of 40 ms.

    As in a simulated record, each contact change has two rows at its time, the one
    before the reset (old phase) and the one after (new phase); the run ends 30 ms after
    its last liftoff (at the apex). Flight rows: x = 0.4 t, y = 0.8 - 0.1 t, γ = 0.2 + t,
    ψ = 0.01 t; stance rows: l = 0.45 + 0.1 s, γ = 0.1 + C s³, ψ = 0.02 (s = t - t_td);
    τ = 0.1 + t on every row.
    Returns the record and the row numbers of the events' two rows.
    """
    js, stance_of = list(range(31)), [False] * 31
    rows = {"td_flight": [], "td_stance": [], "lo_stance": [], "lo_flight": []}
    for i in range(n_hops):
        td, lo = 30 + 100 * i, 70 + 100 * i
        rows["td_flight"].append(len(js) - 1)
        rows["td_stance"].append(len(js))
        js += range(td, lo + 1)
        stance_of += [True] * (lo + 1 - td)
        rows["lo_stance"].append(len(js) - 1)
        rows["lo_flight"].append(len(js))
        end = 30 + 100 * (i + 1) if i + 1 < n_hops else lo + 30  # ends at an apex
        js += range(lo, end + 1)
        stance_of += [False] * (end + 1 - lo)
    t = np.asarray(js, float) * DT
    st = np.asarray(stance_of)
    state = np.zeros((t.size, 8))
    state[:, 0], state[:, 1], state[:, 4], state[:, 6] = 0.4 * t, 0.8 - 0.1 * t, 0.2 + t, 0.01 * t
    events = []
    for i, (a, b) in enumerate(zip(rows["td_stance"], rows["lo_stance"], strict=True)):
        s = t[a : b + 1] - t[a]
        state[a : b + 1] = 0.0
        state[a : b + 1, 0] = 0.45 + 0.1 * s
        state[a : b + 1, 1] = 0.1 + C_JERK * s**3
        state[a : b + 1, 2] = 0.1
        state[a : b + 1, 3] = 3 * C_JERK * s**2
        state[a : b + 1, 4] = 0.02
        events.append({"kind": "touchdown", "t": float(t[a])})
        events.append({"kind": "liftoff", "t": float(t[b]), "gamma_d": 0.05 + 0.01 * i})
    u = np.zeros((t.size, 2))
    u[:, 0], u[:, 1] = 5.0, 0.1 + t
    meta = {"params": tl.HopperParams().to_dict(), "config": {"dt": DT}}
    rec = SimRecord(t, np.where(st, 2, 0), state, u, events, None, meta)
    return rec, rows


def test_stance_window_is_the_kth_touchdown_to_the_next_liftoff():
    events = [
        {"kind": "liftoff", "t": 0.0},
        {"kind": "touchdown", "t": 0.1},
        {"kind": "liftoff", "t": 0.1},  # not after the touchdown
        {"kind": "apex", "t": 0.12},
        {"kind": "liftoff", "t": 0.15},
        {"kind": "touchdown", "t": 0.4},
        {"kind": "liftoff", "t": 0.47},
        {"kind": "liftoff", "t": 0.5},
    ]
    rec = SimRecord(
        np.zeros(1), np.zeros(1, int), np.zeros((1, 8)), np.zeros((1, 2)), events, None, {}
    )
    assert sim_cli._stance_window(rec, 0) == (0.1, 0.15)
    assert sim_cli._stance_window(rec, 1) == (0.4, 0.47)


@pytest.mark.parametrize(
    "n_hops, k, end",
    # k = min(int(n / 2), max(n - 3, 0)); the states span two hops, or to the end
    [(6, 3, "td"), (4, 1, "td"), (2, 0, "last row")],
)
def test_plot_run_figures_of_a_hand_made_record(saved, tmp_path, n_hops, k, end):
    import matplotlib.colors
    import matplotlib.pyplot as plt

    rec, rows = _hop_record(n_hops)
    t = rec.t
    files = sim_cli.plot_run(rec, "pd", tmp_path)
    names = ["fig3_pd_states.png", "fig4_pd_torque.png", "fig5_pd_jerk.png"]
    assert files == [tmp_path / n for n in names]
    assert [(p, kw) for _, p, kw in saved] == [(tmp_path / n, {"dpi": 120}) for n in names]
    assert plt.get_fignums() == []
    states, torque, jerk = (fig for fig, _, _ in saved)
    assert tuple(states.get_size_inches()) == (7.0, 8.0)
    assert tuple(torque.get_size_inches()) == tuple(jerk.get_size_inches()) == (7.0, 3.5)

    # states: every row from the k-th touchdown's time to the (k+2)-th's (or the end)
    r0 = rows["td_flight"][k]
    r1 = rows["td_stance"][k + 2] if end == "td" else t.size - 1
    t0, t1 = t[r0], t[r1]
    sel = np.arange(r0, r1 + 1)
    stance = rec.phase[sel] >= 2
    l0 = tl.HopperParams().l0
    ax = states.axes
    assert len(ax) == 4
    assert all(a.get_shared_x_axes().joined(ax[0], a) for a in ax[1:])
    assert [a.get_ylabel() for a in ax] == [
        "leg length l (m)",
        "leg angle γ (rad)",
        "body angle ψ (rad)",
        "CoM height y (m)",
    ]
    assert [a.get_xlabel() for a in ax] == ["", "", "", "time t (s)"]
    assert [a.get_title() for a in ax] == ["Fig. 3: states over two hops, Raibert PD", "", "", ""]
    assert [_grid_alpha(a) for a in ax] == [0.3] * 4
    S = rec.state[sel]
    gam = np.where(stance, S[:, 1], S[:, 4])
    length = np.where(stance, S[:, 0], l0)
    expected = {
        0: length,
        1: gam,
        2: np.where(stance, S[:, 4], S[:, 6]),
        3: np.where(stance, length * np.cos(gam), S[:, 1]),
    }
    tds = [t[r] for r in rows["td_stance"]]
    los = [t[r] for r in rows["lo_stance"]]
    for i, a in enumerate(ax):
        x, y = _xy(a.lines[0])
        np.testing.assert_array_equal(x, t[sel])
        np.testing.assert_allclose(y, expected[i], rtol=1e-14, atol=1e-15)
        assert a.lines[0].get_linewidth() == 1.0
        (shade,) = a.collections
        assert shade.get_label() == "stance"
        assert tuple(shade.get_facecolor()[0]) == (0.9, 0.9, 0.9, 1.0)
        # the shade spans the axes' height (axes coordinates 0 to 1) over each stance shown
        verts = np.concatenate([p.vertices for p in shade.get_paths()])
        assert set(np.round(verts[:, 1], 12)) == {0.0, 1.0}
        spans = sorted((p.vertices[:, 0].min(), p.vertices[:, 0].max()) for p in shade.get_paths())
        assert spans == [
            (a_, min(b_, t1)) for a_, b_ in zip(tds, los, strict=True) if t0 <= a_ <= t1
        ]
        top = shade.get_transform().transform((t0, 1.0))[1]
        assert top == pytest.approx(a.transAxes.transform((0.0, 1.0))[1], abs=1e-9)
    # the liftoff targets γ_d of the liftoffs shown, dashed in C3
    targets = ax[1].lines[1:]
    shown = [i for i, b_ in enumerate(los) if t0 <= b_ <= t1]
    assert shown == [k, k + 1]
    assert [_xy(g)[1].tolist() for g in targets] == [[0.05 + 0.01 * i] * 2 for i in shown]
    for g in targets:
        assert (g.get_linestyle(), g.get_linewidth()) == ("--", 0.8)
        assert matplotlib.colors.to_hex(g.get_color()) == "#d62728"  # C3
    assert all(len(a.lines) == 1 for i, a in enumerate(ax) if i != 1)

    # torque over the k-th stance: its rows from touchdown to liftoff, both included
    (a,) = torque.axes
    assert _texts(a) == (
        "time since touchdown (s)",
        "hip torque τ (N·m)",
        "Fig. 4: hip torque over a stance, Raibert PD",
    )
    assert _grid_alpha(a) == 0.3
    ss = np.arange(rows["td_stance"][k], rows["lo_stance"][k] + 1)
    assert ss.size == 41
    x, y = _xy(a.lines[0])
    np.testing.assert_allclose(x, t[ss] - tds[k], rtol=0, atol=1e-15)
    np.testing.assert_allclose(y, 0.1 + t[ss], rtol=1e-15)
    assert a.lines[0].get_linewidth() == 1.0

    # jerk over the same stance: 6 C at the stencil centres, rows 2 in from either end
    (a,) = jerk.axes
    assert _texts(a) == (
        "time since touchdown (s)",
        "leg-angle jerk γ⃛ (rad/s³)",
        "Fig. 5: leg-angle jerk over a stance, Raibert PD (peak 300)",
    )
    assert _grid_alpha(a) == 0.3
    x, y = _xy(a.lines[0])
    np.testing.assert_allclose(x, t[ss[2:-2]] - tds[k], rtol=0, atol=1e-15)
    np.testing.assert_allclose(y, 6 * C_JERK, rtol=1e-6)
    assert a.lines[0].get_linewidth() == 0.8


def test_plot_run_names_the_bvp_figures_6_to_8(saved, tmp_path):
    rec, _ = _hop_record(3)
    files = sim_cli.plot_run(rec, "bvp", tmp_path)
    assert [f.name for f in files] == [
        "fig6_bvp_states.png",
        "fig7_bvp_torque.png",
        "fig8_bvp_jerk.png",
    ]
    titles = [fig.axes[0].get_title() for fig, _, _ in saved]
    assert titles == [
        "Fig. 6: states over two hops, online BVP",
        "Fig. 7: hip torque over a stance, online BVP",
        "Fig. 8: leg-angle jerk over a stance, online BVP (peak 300)",
    ]


# ----------------------------------------------------------------------------------------
# hopper-sim: _run and main with the simulation recorded


class _Rec:
    """A hand-made run: what _run reads of a SimRecord."""

    def __init__(self, name, hops, failure, touchdowns, wall):
        self.name, self.hops, self.failure = name, hops, failure
        self.events = [{"kind": "touchdown", "t": x} for x in touchdowns]
        self.events.append({"kind": "liftoff", "t": 9.0})
        self.meta = {"wall_time": wall}
        self.saved = []

    def events_of(self, kind):
        return [e for e in self.events if e["kind"] == kind]

    def save(self, path):
        self.saved.append(path)
        Path(path).write_text("npz")


SUMMARIES = {
    "pd": {
        "totals": {"hops": 3},
        "jerk": {"stance": {"peak": 300.0}, "flight": {"peak": 50.0}},
        "jerk_measured": {"stance": {"peak": 9.0}},
        "actuation": {"tau_saturated": np.int64(2)},
    },
    "bvp": {
        "totals": {"hops": 2},
        "jerk": {"stance": {"peak": 1.5}, "flight": {"peak": 2.0}},
        "jerk_measured": {"stance": {"peak": 3.0}},
    },
}


class SimStage:
    def __init__(self, monkeypatch, recs, summaries=SUMMARIES, map_error="no fixed point"):
        self.recs, self.summaries, self.map_error = recs, summaries, map_error
        self.sims, self.sums, self.plots, self.maps = [], [], [], []
        monkeypatch.setattr(sim_cli, "simulate", self.simulate)
        monkeypatch.setattr(sim_cli, "summarize", self.summarize)
        monkeypatch.setattr(sim_cli, "plot_run", self.plot_run)
        monkeypatch.setattr(sim_cli, "return_map_analysis", self.return_map)

    def simulate(self, ctl, params, config, noise, seed):
        name = "pd" if isinstance(ctl, tl.PDController) else "bvp"
        self.sims.append((name, ctl, params, config, noise, seed))
        return self.recs[name]

    def summarize(self, rec, gait="unset"):
        self.sums.append((rec.name, gait))
        return json.loads(json.dumps(self.summaries[rec.name], default=float))

    def plot_run(self, rec, name, out):
        self.plots.append((rec.name, name, out))
        return [out / f"{name}-1.png", out / f"{name}-2.png"]

    def return_map(self, make, z0, params):
        ctl = make()
        self.maps.append((ctl, z0, params))
        if isinstance(ctl, tl.BVPController):
            raise RuntimeError(self.map_error)
        return {"fixed_point": [0.8, 0.4]}


def _args(out, **kw):
    base = dict(
        controller="both",
        convention="paper",
        no_feedback=True,
        hops=3,
        noise=2.0,
        seed=5,
        dt=2e-4,
        return_map=False,
        no_figures=False,
        save_records=False,
        out=out,
    )
    return argparse.Namespace(**(base | kw))


def test_sim_run_with_its_own_params_gait_and_the_return_map(monkeypatch, tmp_path, capsys):
    recs = {
        "pd": _Rec("pd", 3, None, [0.1, 0.8], 1.26),
        "bvp": _Rec("bvp", 2, {"reason": "slip", "t": 0.5}, [0.1, 0.8, 1.5], 0.04),
    }
    stage = SimStage(monkeypatch, recs)
    params = tl.HopperParams(m=1.2, k=250.0)
    gait = tl.GaitTarget(dx=0.3, apex=0.85)
    config = tl.SimConfig(dt=2e-4, hops=3)
    noise = tl.NoiseModel().scaled(2.0)
    args = _args(tmp_path, return_map=True, save_records=True)
    assert sim_cli._run(args, params, gait, config, noise) == sim_cli.EXIT_RUN_FAILED == 1
    # the controllers get this run's params and gait; each is simulated with the inputs
    (n1, pd, *rest1), (n2, bvp, *rest2) = stage.sims
    assert (n1, n2) == ("pd", "bvp")
    assert rest1 == rest2 == [params, config, noise, 5]
    assert (pd.p, pd.gait, pd.gains) == (params, gait, tl.PDGains())
    assert (bvp.p, bvp.gait, bvp.cfg.convention, bvp.cfg.feedback) == (params, gait, "paper", False)
    assert stage.sums == [("pd", gait), ("bvp", gait)]
    assert stage.plots == [("pd", "pd", tmp_path), ("bvp", "bvp", tmp_path)]
    assert recs["pd"].saved == [tmp_path / "pd.npz"] and recs["bvp"].saved == [tmp_path / "bvp.npz"]
    # the return map: from the apex of the gait at its nominal touchdown angle; the PD's
    # stance time fixed at the spring's half period π √(m/k)
    (pd_map, z0, p1), (bvp_map, z0b, p2) = stage.maps
    gamma = tl.nominal_touchdown(params, gait).gamma
    assert z0 == z0b == [0.85, 0.3, gamma, 0.0, 0.0, 0.0]
    assert p1 == p2 == params
    half = math.pi * math.sqrt(1.2 / 250.0)
    assert isinstance(pd_map, tl.PDController) and (pd_map.p, pd_map.gait) == (params, gait)
    assert replace(pd_map.gains, T_s=None) == tl.PDGains()
    assert pd_map.gains.T_s == pytest.approx(half, rel=1e-15)
    assert pd_map.T_s == pytest.approx(half, rel=1e-15)
    assert isinstance(bvp_map, tl.BVPController) and bvp_map is not bvp

    printed = capsys.readouterr()
    assert printed.err.splitlines() == [
        "pd: 3 hops in 1.3 s, failure=None",
        "bvp: 2 hops in 0.0 s, failure={'reason': 'slip', 't': 0.5}",
        f"wrote {tmp_path / 'metrics.json'}",
    ]
    width = max(len(label) for label, _, _ in sim_cli.TABLE_ROWS)
    lines = printed.out.split("\n")
    assert lines[0] == " " * width + "          pd         bvp"
    assert lines[1] == "hops".ljust(width) + "           3           2"
    assert len(lines) == 2 + len(sim_cli.TABLE_ROWS) and lines[-1] == ""

    text = (tmp_path / "metrics.json").read_text()
    m = json.loads(text)
    assert text == json.dumps(m, indent=1)
    assert list(m) == [
        "hops",
        "noise_level",
        "seed",
        "noise",
        "params",
        "runs",
        "jerk_ratio_stance_peak",
        "jerk_ratio_flight_peak",
        "measured_jerk_ratio_stance_peak",
    ]
    assert (m["hops"], m["noise_level"], m["seed"]) == (3, 2.0, 5)
    assert m["noise"] == json.loads(json.dumps(noise.to_dict()))
    assert m["params"] == {**tl.HopperParams().to_dict(), "m": 1.2, "k": 250.0}
    assert list(m["runs"]) == ["pd", "bvp"]
    assert m["runs"]["pd"] == {
        **json.loads(json.dumps(SUMMARIES["pd"], default=float)),
        "figures": [str(tmp_path / "pd-1.png"), str(tmp_path / "pd-2.png")],
        "return_map": {"fixed_point": [0.8, 0.4]},
    }
    assert m["runs"]["pd"]["actuation"]["tau_saturated"] == 2.0
    assert m["runs"]["bvp"]["return_map"] == {"error": "no fixed point"}
    assert list(m["runs"]["bvp"]) == ["totals", "jerk", "jerk_measured", "figures", "return_map"]
    assert m["jerk_ratio_stance_peak"] == 200.0  # 300 / 1.5
    assert m["jerk_ratio_flight_peak"] == 25.0  # 50 / 2
    assert m["measured_jerk_ratio_stance_peak"] == 3.0  # 9 / 3


@pytest.mark.parametrize("missing", ["pd", "bvp"])
def test_sim_run_measured_ratio_needs_both_measured_jerks(monkeypatch, tmp_path, missing):
    summaries = {k: dict(v) for k, v in SUMMARIES.items()}
    del summaries[missing]["jerk_measured"]
    recs = {n: _Rec(n, 3, None, [0.1], 1.0) for n in ("pd", "bvp")}
    stage = SimStage(monkeypatch, recs, summaries)
    status = sim_cli._run(
        _args(tmp_path), tl.HopperParams(), tl.GaitTarget(), None, tl.NoiseModel()
    )
    assert status == sim_cli.EXIT_OK
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert (m["jerk_ratio_stance_peak"], m["jerk_ratio_flight_peak"]) == (200.0, 25.0)
    assert "measured_jerk_ratio_stance_peak" not in m
    # one touchdown: no figures; no --return-map, no --save-records
    assert stage.plots == [] and stage.maps == []
    assert all("figures" not in r and "return_map" not in r for r in m["runs"].values())
    assert recs["pd"].saved == []


@pytest.mark.parametrize(
    "controller, touchdowns, no_figures, plotted",
    [
        ("pd", [0.1, 0.8], False, ["pd"]),  # two touchdowns: the figures
        ("pd", [0.1, 0.8], True, []),
        ("bvp", [0.1], False, []),
        ("bvp", [0.1, 0.8, 1.5], False, ["bvp"]),
    ],
)
def test_sim_run_of_one_controller(
    monkeypatch, tmp_path, controller, touchdowns, no_figures, plotted
):
    recs = {n: _Rec(n, 3, None, touchdowns, 1.0) for n in ("pd", "bvp")}
    stage = SimStage(monkeypatch, recs)
    args = _args(tmp_path, controller=controller, no_figures=no_figures)
    assert sim_cli._run(args, tl.HopperParams(), tl.GaitTarget(), None, tl.NoiseModel()) == 0
    assert [s[0] for s in stage.sims] == [controller]
    assert [p[1] for p in stage.plots] == plotted
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert list(m["runs"]) == [controller]
    assert not [k for k in m if "ratio" in k]
    assert ("figures" in m["runs"][controller]) == bool(plotted)


def test_sim_return_map_error_is_reported_not_raised(monkeypatch, tmp_path):
    recs = {n: _Rec(n, 1, None, [], 1.0) for n in ("pd", "bvp")}
    SimStage(monkeypatch, recs, map_error="diverged\nafter 3 hops")
    args = _args(tmp_path, controller="bvp", return_map=True)
    assert sim_cli._run(args, tl.HopperParams(), tl.GaitTarget(), None, tl.NoiseModel()) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["runs"]["bvp"]["return_map"] == {"error": "diverged\nafter 3 hops"}


def test_sim_main_passes_its_options_to_the_runs(monkeypatch, tmp_path, capsys):
    recs = {n: _Rec(n, 4, None, [0.1], 0.5) for n in ("pd", "bvp")}
    stage = SimStage(monkeypatch, recs)
    out = tmp_path / "new" / "sim"  # made with its parents
    argv = ["--hops", "4", "--noise", "0.5", "--seed", "7", "--dt", "5e-4", "--out", str(out)]
    assert sim_cli.main([*argv, "--convention", "paper"]) == sim_cli.EXIT_OK
    (_, pd, p1, c1, n1, s1), (_, bvp, p2, c2, n2, s2) = stage.sims
    assert p1 == p2 == tl.HopperParams() and (pd.gait, bvp.gait) == (tl.GaitTarget(),) * 2
    assert c1 == c2 == tl.SimConfig(dt=5e-4, hops=4)
    assert n1 == n2 == tl.NoiseModel().scaled(0.5)
    assert s1 == s2 == 7
    assert (bvp.cfg.convention, bvp.cfg.feedback) == ("paper", True)
    assert stage.sums == [("pd", tl.GaitTarget()), ("bvp", tl.GaitTarget())]
    m = json.loads((out / "metrics.json").read_text())
    assert (m["hops"], m["noise_level"], m["seed"]) == (4, 0.5, 7)
    assert capsys.readouterr().err.splitlines()[-1] == f"wrote {out / 'metrics.json'}"
    # an existing output directory is fine
    assert sim_cli.main([*argv, "--controller", "pd"]) == sim_cli.EXIT_OK
    assert stage.sims[-1][0] == "pd" and len(stage.sims) == 3


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--hops", "0"], "hopper-sim: `hops` must be >= 1, but got 0."),
        (["--dt", "0"], "hopper-sim: `dt` must be > 0, but got 0.0."),
        (["--noise=-0.001"], "hopper-sim: `noise level` must be >= 0, but got -0.001."),
    ],
)
def test_sim_main_bad_number_message_in_full(monkeypatch, tmp_path, capsys, argv, message):
    stage = SimStage(monkeypatch, {})
    assert sim_cli.main([*argv, "--out", str(tmp_path / "o")]) == sim_cli.EXIT_USAGE
    printed = capsys.readouterr()
    assert (printed.out, printed.err) == ("", message + "\n")
    assert stage.sims == [] and not (tmp_path / "o").exists()
