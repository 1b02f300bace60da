"""Fast in-process tests of the two command lines, ``hopper-sim`` (jobs/simulate.py) and
``hopper-library`` (jobs/build_library.py), against what their docstrings, README.md,
docs/simulator.md and docs/library.md say.

What is checked against what:

- every option's default and accepted values, and the refusal of a value at and beyond
  each bound with the exit code the docs give (2 for argparse and for a bad hopper-sim
  number, 3 for a bad hopper-library option or spec), on one stderr line;
- hopper-sim: a real two-hop run of both controllers (and a one-hop and a failing PD
  run), its exit status, its stderr lines, ``metrics.json`` field by field against the
  inputs and against ``summarize()`` of the record it saved, the printed table cell by
  cell against ``metrics.json``, the figure files (names and pixel sizes), and the exit
  codes of an output that cannot be written, before and after the runs;
- hopper-library: ``validate`` of the committed libraries (tests/data) and of copies
  made unreadable, damaged, incomplete or with one failed entry, with
  ``--min-converged``, ``--max-residual`` and ``--check-heldout`` at and beyond their
  limits, the text and JSON reports against ``validate_library`` and
  ``check_fresh_points`` run here on the same file; ``spec`` against ``load_spec``;
  ``build`` of a four-entry spec written here (and the up-to-date check against the
  committed files): the printed report's numbers, resume, ``--force``, ``--restart``,
  ``--keep-parts``, the work-directory rules and the nothing-converged path.

Two tests began as strict xfails: the table printed the in-phase jerk rows at 3
significant digits although TABLE_ROWS asks for 4, and ``validate --check-heldout`` on an
incomplete library exited 4 without its report (1 without the option).

Not covered: the progress bar (only on a TTY), ``--scheduler`` with a live Dask
cluster, exit 5 (needs a missing extra), exit 130 (needs an interrupt) and
``--return-map`` (over a second per run). Nothing is mocked; no test starts a process
or touches the network. The whole file runs in about 7-10 s on 2 cores.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import re
import shutil
import struct
import sys
import time
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

import jobs.build_library as lib_cli
import jobs.simulate as sim_cli
from jobs.assemble import check_fresh_points
from jobs.grid import load_spec, parse_spec
from trajlib import (
    BVPController,
    GaitTarget,
    HopperParams,
    NoiseModel,
    PDController,
    PDGains,
    SimRecord,
    SolveStatus,
    summarize,
)
from trajlib.library import read_library, validate_library, write_library

DATA = Path(__file__).parent / "data"
TINY = DATA / "tiny.toml"
LIB_11 = DATA / "stance-library-1.1.0.h5"  # built from TINY
LIB_12 = DATA / "stance-library-1.2.0.h5"  # TINY + CONSTRAINED_12
CONSTRAINED_12 = ["problem.constrained=true", "params.mu=0.5"]
WORST_RESIDUAL = 5.830704386959435e-07  # of both committed files (12 of 12 converged)

# A four-entry spec (2 x 2, dx constant) with one midpoint and one random held-out point:
# a build solves 6 points in well under a second, in 3 shards of at most 3 points.
MINI = """
name = "mini"
[problem]
convention = "consistent"
attitude = false
[cost]
rho_u = 1e4
[solver]
tol = 1e-6
max_nodes = 2000
time_limit = 10.0
[axes.gamma]
units = "rad"
values = [0.08, 0.1]
[axes.dl]
units = "m/s"
values = [-2.5, -2.4]
[constants]
dx = 0.4
gait_dx = 0.4
gait_apex = 0.8
[library]
time_samples = 17
shard_size = 3
[heldout]
midpoints = true
random_points = 1
seed = 3
safety_factor = 2.0
"""
MINI_ENTRIES, MINI_HELDOUT, MINI_SHARDS = 4, 2, 3
NO_CONVERGENCE = "solver.time_limit=1e-6"  # every solve times out

REPORT = re.compile(
    r"^(?P<path>.+): (?P<entries>\d+) entries \+ (?P<held>\d+) held-out points; solved "
    r"(?P<solved>\d+) in (?P<wall>[\d.]+) s \((?P<rate>[\d.]+|nan)/s\), "
    r"(?P<resumed>\d+) shards resumed$"
)
UP_TO_DATE = ": already a complete library of this spec (use --force to rebuild)"

# The printed comparison of hopper-sim, as its module docstring and docs/simulator.md
# describe it: label, path into summarize()'s dict, number format.
TABLE = (
    ("hops", ("totals", "hops"), "d"),
    ("paper's jerk at touchdown, max (rad/s³)", ("paper_jerk", "touchdown", "max"), ".3g"),
    ("paper's jerk at liftoff, max (rad/s³)", ("paper_jerk", "liftoff", "max"), ".3g"),
    ("paper's jerk between events, peak", ("paper_jerk", "peak_between_events"), ".3g"),
    ("|Δγ̇| at touchdown, max (rad/s)", ("jumps", "touchdown", "dgamma", "max_abs"), ".3g"),
    ("|Δγ̈| at touchdown, max (rad/s²)", ("jumps", "touchdown", "ddgamma", "max_abs"), ".3g"),
    ("|Δτ| at touchdown, max (N·m)", ("jumps", "touchdown", "tau", "max_abs"), ".3g"),
    ("|Δτ| at liftoff, max (N·m)", ("jumps", "liftoff", "tau", "max_abs"), ".3g"),
    ("in-phase jerk, peak (rad/s³)", ("jerk", "all", "peak"), ".4g"),
    ("in-phase jerk, RMS (rad/s³)", ("jerk", "all", "rms"), ".4g"),
    ("in-phase ∫j² dt per hop, median", ("jerk", "all", "per_hop", "integral_median"), ".4g"),
    ("measured-γ jerk, stance peak (noise)", ("jerk_measured", "stance", "peak"), ".3g"),
    ("steps with τ saturated", ("actuation", "tau_saturated"), "d"),
    ("steps with F_act saturated", ("actuation", "F_act_saturated"), "d"),
    ("stance steps unloaded (no pull)", ("actuation", "unloaded"), "d"),
    ("max |ψ| (rad)", ("tracking", "max_abs_psi"), ".3g"),
)
LABEL_WIDTH = max(len(label) for label, _, _ in TABLE)
CELL = 12
FIG_PX = {"states": (840, 960), "torque": (840, 420), "jerk": (840, 420)}  # 120 dpi


# --- helpers ----------------------------------------------------------------------------


def _run(main, argv):
    """``main(argv)`` with stdout and stderr captured: (status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = main(argv)
    return status, out.getvalue(), err.getvalue()


def _usage_exit(main, argv, capsys) -> str:
    """``main(argv)`` is an argparse refusal (SystemExit 2); returns stderr."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err


def _one_line(err: str, prefix: str) -> str:
    text = err.strip()
    assert len(text.splitlines()) == 1 and text.startswith(prefix), err
    assert "Traceback" not in text
    return text


def _dig(d, path):
    for key in path:
        d = d.get(key) if isinstance(d, dict) else None
    return d


def _canon(obj) -> str:
    """JSON text of ``obj`` as metrics.json holds it (NaN compares equal this way)."""
    return json.dumps(json.loads(json.dumps(obj, default=float)), sort_keys=True)


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


def _lib(*argv: str):
    return _run(lib_cli.main, list(argv))


def _build(spec: Path, out: Path, *extra: str):
    return _lib("build", str(spec), "--out", str(out), "-j", "1", "--no-progress", *extra)


def _report(stdout: str) -> dict:
    m = REPORT.match(stdout.splitlines()[0])
    assert m, stdout
    return m.groupdict()


def _coverage_line(path: Path) -> str:
    s = validate_library(path).summary
    return (
        f"converged {s['converged']}/{s['entries']}, feasible {s['feasible']}, "
        f"worst residual {s['worst_residual']}"
    )


# --- hopper-sim: arguments --------------------------------------------------------------


def test_sim_exit_codes_are_the_documented_ones():
    assert (sim_cli.EXIT_OK, sim_cli.EXIT_RUN_FAILED, sim_cli.EXIT_USAGE, sim_cli.EXIT_IO) == (
        0,
        1,
        2,
        4,
    )


def test_sim_defaults():
    a = sim_cli._parser().parse_args([])
    assert a.controller == "both" and a.hops == 50 and a.noise == 1.0 and a.seed == 0
    assert a.dt == 1e-4 and a.convention == "consistent"
    assert (a.no_feedback, a.return_map, a.no_figures, a.save_records) == (False,) * 4
    assert a.out == Path("results/sim")


def test_sim_flags_and_choices_are_accepted():
    a = sim_cli._parser().parse_args(
        "--controller pd --hops 7 --noise 2.5 --seed 9 --dt 2e-4 --convention paper "
        "--no-feedback --return-map --no-figures --save-records --out x/y".split()
    )
    assert (a.controller, a.hops, a.noise, a.seed, a.dt, a.convention) == (
        "pd",
        7,
        2.5,
        9,
        2e-4,
        "paper",
    )
    assert (a.no_feedback, a.return_map, a.no_figures, a.save_records) == (True,) * 4
    assert a.out == Path("x/y")
    assert sim_cli._parser().parse_args(["--controller", "bvp"]).controller == "bvp"


@pytest.mark.parametrize(
    "argv",
    [
        ["--controller", "library"],
        ["--convention", "other"],
        ["--hops", "1.5"],
        ["--noise", "abc"],
        ["--dt", "fast"],
        ["--no-such-option"],
    ],
)
def test_sim_argparse_refusals_exit_2(capsys, argv, tmp_path):
    err = _usage_exit(sim_cli.main, [*argv, "--out", str(tmp_path / "o")], capsys)
    assert "hopper-sim: error:" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(("text", "value"), [("0", 0), ("1", 1), ("4294967295", 4294967295)])
def test_sim_seed_accepts_non_negative_integers(text, value):
    assert sim_cli._parser().parse_args(["--seed", text]).seed == value


@pytest.mark.parametrize("text", ["-1", "-0.5", "1.5", "1e3", "abc", "nan", ""])
def test_sim_seed_refusal_names_the_rule(capsys, text, tmp_path):
    err = _usage_exit(sim_cli.main, ["--seed", text, "--out", str(tmp_path)], capsys)
    assert f"argument --seed: must be a non-negative integer, got {text!r}" in err


@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["--noise", "-0.001"], "noise level"),
        (["--noise", "nan"], "noise level"),
        (["--noise", "inf"], "noise level"),
        (["--dt", "0"], "dt"),
        (["--dt=-1e-4"], "dt"),
        (["--dt", "nan"], "dt"),
        (["--hops", "0"], "hops"),
        (["--hops", "-3"], "hops"),
    ],
)
def test_sim_bad_number_is_one_line_usage_error(capsys, tmp_path, argv, field):
    out = tmp_path / "never"
    assert sim_cli.main([*argv, "--out", str(out)]) == sim_cli.EXIT_USAGE
    std, err = capsys.readouterr()
    text = _one_line(err, "hopper-sim: ")
    assert f"`{field}`" in text and std == ""
    assert not out.exists()  # refused before the output directory is made


def _with(ns: argparse.Namespace, **kw) -> argparse.Namespace:
    return argparse.Namespace(**(vars(ns) | kw))


def test_sim_controllers_follow_the_options():
    params, gait = HopperParams(), GaitTarget()
    ns = argparse.Namespace(convention="paper", no_feedback=True)
    for choice, names in (("pd", ["pd"]), ("bvp", ["bvp"]), ("both", ["pd", "bvp"])):
        made = sim_cli._controllers(_with(ns, controller=choice), params, gait)
        assert list(made) == names  # pd first: the table's and metrics' order
    made = sim_cli._controllers(_with(ns, controller="both"), params, gait)
    pd, bvp = made["pd"](), made["bvp"]()
    assert isinstance(pd, PDController) and pd.gains == PDGains()
    assert isinstance(bvp, BVPController)
    assert bvp.cfg.convention == "paper" and bvp.cfg.feedback is False
    ns2 = argparse.Namespace(controller="bvp", convention="consistent", no_feedback=False)
    bvp = sim_cli._controllers(ns2, params, gait)["bvp"]()
    assert bvp.cfg.convention == "consistent" and bvp.cfg.feedback is True
    assert made["pd"]() is not pd  # a fresh controller per run


# --- hopper-sim: the comparison table ---------------------------------------------------


def test_comparison_table_layout_and_formats():
    a = {
        "totals": {"hops": 12},
        "paper_jerk": {"touchdown": {"max": 1234567.0}},
        "jerk": {"all": {"peak": 123456, "rms": 0.000123456}},
        "actuation": {"tau_saturated": 3, "F_act_saturated": float("nan"), "unloaded": 0},
    }
    b = {"totals": {"hops": 0}, "jerk": "not a dict"}
    lines = sim_cli.comparison_table({"first": a, "b": b}).split("\n")
    assert len(lines) == 1 + len(TABLE)
    assert lines[0] == " " * LABEL_WIDTH + f"{'first':>{CELL}}" + f"{'b':>{CELL}}"
    rows = {line[:LABEL_WIDTH].rstrip(): line[LABEL_WIDTH:] for line in lines[1:]}
    assert list(rows) == [label for label, _, _ in TABLE]
    cells = {k: (v[:CELL], v[CELL:]) for k, v in rows.items()}
    assert all(len(v) == 2 * CELL for v in rows.values())
    assert cells["hops"] == ("          12", "           0")
    assert cells["paper's jerk at touchdown, max (rad/s³)"] == ("    1.23e+06", "           -")
    assert cells["in-phase jerk, peak (rad/s³)"][0] == "   1.235e+05"  # an int, .4g
    assert cells["steps with τ saturated"] == ("           3", "           -")
    # a count that is NaN (a record without the arrays) is printed as a float
    assert cells["steps with F_act saturated"][0] == "         nan"
    assert cells["stance steps unloaded (no pull)"][0] == "           0"
    assert cells["max |ψ| (rad)"] == ("           -", "           -")


def test_comparison_table_prints_the_in_phase_jerk_to_4_digits():
    run = {"jerk": {"all": {"peak": 123.456789, "rms": 0.000123456}}}
    rows = {
        line[:LABEL_WIDTH].rstrip(): line[LABEL_WIDTH:]
        for line in sim_cli.comparison_table({"a": run}).split("\n")[1:]
    }
    assert rows["in-phase jerk, peak (rad/s³)"] == "       123.5"
    assert rows["in-phase jerk, RMS (rad/s³)"] == "   0.0001235"


def test_comparison_table_of_no_runs_is_the_labels():
    lines = sim_cli.comparison_table({}).split("\n")
    assert lines[0] == " " * LABEL_WIDTH
    assert [line.rstrip() for line in lines[1:]] == [label for label, _, _ in TABLE]


# --- hopper-sim: real runs --------------------------------------------------------------


@pytest.fixture(scope="module")
def both_run(tmp_path_factory):
    """Two hops of each controller at noise level 1, seed 3, with figures and records."""
    out = tmp_path_factory.mktemp("sim-both")
    argv = ["--hops", "2", "--noise", "1", "--seed", "3", "--save-records", "--out", str(out)]
    status, std, err = _run(sim_cli.main, argv)
    return status, out, std, err, json.loads((out / "metrics.json").read_text())


def test_sim_run_status_and_stderr(both_run):
    status, out, _, err, m = both_run
    assert status == sim_cli.EXIT_OK
    lines = err.strip().splitlines()
    assert len(lines) == 3 and lines[-1] == f"wrote {out / 'metrics.json'}"
    for line, name in zip(lines[:2], ("pd", "bvp"), strict=True):
        hit = re.fullmatch(rf"{name}: (\d+) hops in (\d+\.\d) s, failure=None", line)
        assert hit, line
        assert int(hit[1]) == m["runs"][name]["totals"]["hops"] == 2
        assert float(hit[2]) == pytest.approx(m["runs"][name]["totals"]["wall_time_s"], abs=0.051)


def test_sim_metrics_record_the_inputs(both_run):
    _, _, _, _, m = both_run
    assert m["hops"] == 2 and m["noise_level"] == 1.0 and m["seed"] == 3
    assert m["noise"] == json.loads(json.dumps(NoiseModel().scaled(1.0).to_dict()))
    assert m["params"] == json.loads(json.dumps(HopperParams().to_dict()))
    assert list(m["runs"]) == ["pd", "bvp"]
    for name in ("pd", "bvp"):
        totals = m["runs"][name]["totals"]
        assert totals["failure"] is None and totals["controller"]["name"] == name
        assert "return_map" not in m["runs"][name]


def test_sim_metrics_are_the_summary_of_the_saved_record(both_run):
    _, out, _, _, m = both_run
    for name in ("pd", "bvp"):
        rec = SimRecord.load(out / f"{name}.npz")
        assert rec.hops == 2 and rec.failure is None
        assert rec.meta["seed"] == 3 and rec.meta["config"]["dt"] == 1e-4
        assert rec.meta["config"]["hops"] == 2
        assert rec.meta["noise"] == NoiseModel().scaled(1.0).to_dict()
        expected = summarize(rec, GaitTarget())
        run = {k: v for k, v in m["runs"][name].items() if k != "figures"}
        assert _canon(run) == _canon(expected)


def test_sim_jerk_ratios_are_pd_over_bvp(both_run):
    _, _, _, _, m = both_run
    pd, bvp = m["runs"]["pd"], m["runs"]["bvp"]
    assert (
        m["jerk_ratio_stance_peak"] == pd["jerk"]["stance"]["peak"] / bvp["jerk"]["stance"]["peak"]
    )
    assert (
        m["jerk_ratio_flight_peak"] == pd["jerk"]["flight"]["peak"] / bvp["jerk"]["flight"]["peak"]
    )
    assert m["measured_jerk_ratio_stance_peak"] == (
        pd["jerk_measured"]["stance"]["peak"] / bvp["jerk_measured"]["stance"]["peak"]
    )
    assert m["jerk_ratio_flight_peak"] > 1  # the PD's flight swing is the rougher one


def test_sim_table_is_the_metrics(both_run):
    _, _, std, _, m = both_run
    lines = std.rstrip("\n").split("\n")
    assert len(lines) == 1 + len(TABLE)
    assert lines[0] == " " * LABEL_WIDTH + f"{'pd':>{CELL}}{'bvp':>{CELL}}"
    for line, (label, path, fmt) in zip(lines[1:], TABLE, strict=True):
        cells = []
        for name in ("pd", "bvp"):
            v = _dig(m["runs"][name], path)
            assert v is not None, (name, path)
            spec = ".3g" if isinstance(v, float) and fmt == "d" else fmt
            cells.append(format(v, f">{CELL}{spec}"))
        assert line[:LABEL_WIDTH] == f"{label:<{LABEL_WIDTH}}"
        got = [line[LABEL_WIDTH + i * CELL : LABEL_WIDTH + (i + 1) * CELL] for i in range(2)]
        assert len(line) == LABEL_WIDTH + 2 * CELL
        for g, c in zip(got, cells, strict=True):
            assert (float(g) if not isinstance(c, str) else g) == c, (label, g, c)


def test_sim_figures_are_the_papers_six(both_run):
    _, out, _, _, m = both_run
    for name, numbers in (("pd", (3, 4, 5)), ("bvp", (6, 7, 8))):
        kinds = ("states", "torque", "jerk")
        files = [out / f"fig{n}_{name}_{k}.png" for n, k in zip(numbers, kinds, strict=True)]
        assert m["runs"][name]["figures"] == [str(f) for f in files]
        for f, k in zip(files, kinds, strict=True):
            assert _png_size(f) == FIG_PX[k]
    assert len(list(out.glob("*.png"))) == 6
    assert sorted(p.name for p in out.glob("*.npz")) == ["bvp.npz", "pd.npz"]


def test_sim_one_hop_has_no_figures_and_one_column(tmp_path):
    status, std, err = _run(
        sim_cli.main, ["--controller", "pd", "--hops", "1", "--noise", "0", "--out", str(tmp_path)]
    )
    assert status == sim_cli.EXIT_OK
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["hops"] == 1 and m["noise_level"] == 0.0 and m["seed"] == 0
    assert m["noise"] == NoiseModel().scaled(0.0).to_dict()
    assert list(m["runs"]) == ["pd"] and "figures" not in m["runs"]["pd"]
    assert not [k for k in m if k.startswith(("jerk_ratio", "measured_jerk"))]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]  # no records, figs
    lines = std.rstrip("\n").split("\n")
    assert lines[0] == " " * LABEL_WIDTH + f"{'pd':>{CELL}}"
    assert lines[1] == f"{'hops':<{LABEL_WIDTH}}{1:>{CELL}}"
    assert err.startswith("pd: 1 hops in ")


def test_sim_failed_run_exits_1_and_still_writes_metrics(tmp_path):
    # noise level 100 makes the PD slip in its first stance (seed 0)
    argv = ["--controller", "pd", "--hops", "3", "--noise", "100", "--out", str(tmp_path)]
    status, std, err = _run(sim_cli.main, argv)
    assert status == sim_cli.EXIT_RUN_FAILED
    m = json.loads((tmp_path / "metrics.json").read_text())
    totals = m["runs"]["pd"]["totals"]
    assert totals["hops"] == 0 and totals["failure"]["reason"] == "slip"
    assert m["noise_level"] == 100.0 and m["noise"] == NoiseModel().scaled(100.0).to_dict()
    first = err.splitlines()[0]
    assert first.startswith("pd: 0 hops in ") and "failure={'reason': 'slip'" in first
    assert "figures" not in m["runs"]["pd"]  # a single touchdown has no two hops to plot
    assert std.split("\n")[1] == f"{'hops':<{LABEL_WIDTH}}{0:>{CELL}}"


def test_sim_output_under_a_file_exits_4_before_running(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    out = blocker / "sub"
    assert sim_cli.main(["--controller", "pd", "--hops", "1", "--out", str(out)]) == 4
    std, err = capsys.readouterr()
    _one_line(err, f"hopper-sim: cannot write the output in {out}: ")
    assert std == ""  # nothing ran, so no table


@pytest.mark.parametrize("blocked", ["metrics.json", "pd.npz"])
def test_sim_unwritable_file_in_the_output_exits_4(tmp_path, capsys, blocked):
    (tmp_path / blocked).mkdir()
    argv = ["--controller", "pd", "--hops", "1", "--noise", "0", "--no-figures"]
    status = sim_cli.main([*argv, "--save-records", "--out", str(tmp_path)])
    assert status == sim_cli.EXIT_IO
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith(f"hopper-sim: cannot write the output in {tmp_path}: ")


# --- hopper-library: arguments ----------------------------------------------------------


def test_library_exit_codes_are_the_documented_ones():
    codes = (
        lib_cli.EXIT_OK,
        lib_cli.EXIT_INVALID,
        lib_cli.EXIT_USAGE,
        lib_cli.EXIT_SPEC,
        lib_cli.EXIT_LIBRARY,
        lib_cli.EXIT_MISSING_EXTRA,
        lib_cli.EXIT_INTERRUPTED,
    )
    assert codes == (0, 1, 2, 3, 4, 5, 130)
    assert lib_cli.PARTS_SUFFIX == ".parts"


def test_library_defaults():
    p = lib_cli._parser()
    b = p.parse_args(["build", "--out", "x.h5"])
    assert (b.command, b.spec, b.out, b.overrides) == ("build", "default", "x.h5", [])
    assert b.workers == (os.cpu_count() or 1) and b.scheduler is None
    assert (b.no_progress, b.restart, b.force, b.keep_parts) == (False,) * 4
    v = p.parse_args(["validate", "lib.h5"])
    assert (v.command, v.path, v.min_converged, v.max_residual) == (
        "validate",
        Path("lib.h5"),
        0.9,
        None,
    )
    assert v.json is False and v.check_heldout == 0 and v.seed == 12345
    s = p.parse_args(["spec"])
    assert (s.command, s.spec, s.overrides) == ("spec", "default", [])


def test_library_options_are_parsed():
    p = lib_cli._parser()
    b = p.parse_args(
        "build my.toml -o o.h5 --set a=1 --set b=2 -j 3 --scheduler tcp://h:1 "
        "--no-progress --restart --force --keep-parts".split()
    )
    assert (b.spec, b.out, b.overrides, b.workers, b.scheduler) == (
        "my.toml",
        "o.h5",
        ["a=1", "b=2"],
        3,
        "tcp://h:1",
    )
    assert (b.no_progress, b.restart, b.force, b.keep_parts) == (True,) * 4
    assert p.parse_args(["build", "--out", "o", "--workers", "5"]).workers == 5
    v = p.parse_args(
        "validate l.h5 --min-converged 0.5 --max-residual 1e-3 --json --check-heldout 4 "
        "--seed 7".split()
    )
    assert (v.min_converged, v.max_residual, v.json, v.check_heldout, v.seed) == (
        0.5,
        1e-3,
        True,
        4,
        7,
    )
    assert p.parse_args(["spec", "large", "--set", "k=v"]).overrides == ["k=v"]


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["rebuild"],
        ["build"],  # --out is required
        ["build", "--out", "o.h5", "-j", "two"],
        ["build", "--out", "o.h5", "--bogus"],
        ["validate"],
        ["validate", "l.h5", "--min-converged", "most"],
        ["validate", "l.h5", "--max-residual", "small"],
        ["validate", "l.h5", "--check-heldout", "1.5"],
        ["validate", "l.h5", "--seed", "x"],
    ],
)
def test_library_argparse_refusals_exit_2(capsys, argv):
    assert "hopper-library" in _usage_exit(lib_cli.main, argv, capsys)


def test_error_and_problem_lines():
    status, std, err = _run(lambda _: lib_cli._error("first\n  second\tthird "), [])
    assert err == "hopper-library: first second third\n" and std == ""
    _, std, err = _run(lambda _: lib_cli._print_problems(["a", "b c"]), [])
    assert err == "PROBLEM: a\nPROBLEM: b c\n" and std == ""


# --- hopper-library spec ----------------------------------------------------------------


def test_spec_prints_the_normalised_spec():
    status, std, err = _lib("spec", str(TINY))
    assert status == 0 and err == ""
    assert json.loads(std) == json.loads(json.dumps(load_spec(TINY).to_dict()))
    status, std, _ = _lib("spec", str(TINY), "--set", "axes.gamma.count=4", "--set", "cost.rho_u=5")
    got = json.loads(std)
    assert got == json.loads(
        json.dumps(load_spec(TINY, ["axes.gamma.count=4", "cost.rho_u=5"]).to_dict())
    )
    assert got["cost"]["rho_u"] == 5 and len(got["axes"]["gamma"]["values"]) == 4
    status, std, _ = _lib("spec")
    assert status == 0 and json.loads(std)["name"] == "default"
    assert json.loads(std) == json.loads(json.dumps(load_spec("default").to_dict()))


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["spec", "no/such/spec.toml"], "no grid spec at"),
        (["spec", str(TINY), "--set", "cost.rho_uu=1"], "rho_uu"),
        (["spec", str(TINY), "--set", "axes.gamma.count=1"], "axes.gamma.count"),
        (["spec", str(TINY), "--set", "heldout.seed=-1"], "heldout.seed"),
    ],
)
def test_spec_errors_exit_3_on_one_line(argv, needle):
    status, std, err = _lib(*argv)
    assert status == lib_cli.EXIT_SPEC and std == ""
    assert needle in _one_line(err, "hopper-library: ")


# --- hopper-library validate ------------------------------------------------------------


@pytest.fixture(scope="module")
def one_failed(tmp_path_factory) -> Path:
    """The committed 1.1.0 library with entry (0, 0, 0) a timeout: 11 of 12 converged."""
    lib = read_library(LIB_11)
    rec = {k: v.copy() for k, v in lib.records.items()}
    flat, psi, T = lib.flat.copy(), lib.psi.copy(), lib.duration.copy()
    rec["status"][0, 0, 0] = SolveStatus.TIMEOUT
    flat[0, 0, 0], psi[0, 0, 0], T[0, 0, 0] = np.nan, np.nan, np.nan
    out = tmp_path_factory.mktemp("one-failed") / "lib.h5"
    write_library(out, replace(lib, records=rec, flat=flat, psi=psi, duration=T))
    return out


@pytest.fixture(scope="module")
def incomplete(tmp_path_factory) -> Path:
    """A copy of the committed 1.1.0 library whose ``complete`` attribute is 0."""
    out = tmp_path_factory.mktemp("incomplete") / "lib.h5"
    shutil.copy(LIB_11, out)
    with h5py.File(out, "r+") as f:
        f.attrs["complete"] = 0
    return out


@pytest.mark.parametrize("path", [LIB_11, LIB_12])
def test_validate_text_report_of_a_good_library(path):
    status, std, err = _lib("validate", str(path))
    assert status == lib_cli.EXIT_OK and err == ""
    summary = validate_library(path).summary
    lines = std.rstrip("\n").split("\n")
    assert lines[:-1] == [f"{k}: {v}" for k, v in summary.items()]
    assert lines[-1] == f"{path}: OK"
    assert "converged: 12" in lines and "entries: 12" in lines
    assert f"feasible: {11 if path == LIB_12 else 12}" in lines


def test_validate_json_report():
    status, std, err = _lib("validate", str(LIB_12), "--json")
    assert status == 0 and err == ""
    got = json.loads(std)
    assert list(got) == ["path", "ok", "problems", "summary"]
    assert got["path"] == str(LIB_12) and got["ok"] is True and got["problems"] == []
    assert got["summary"] == json.loads(json.dumps(validate_library(LIB_12).summary))
    assert got["summary"]["worst_residual"] == WORST_RESIDUAL


@pytest.mark.parametrize(
    ("value", "code"),
    [
        (repr(WORST_RESIDUAL), 0),  # at the limit: passes
        (repr(float(np.nextafter(WORST_RESIDUAL, 0))), 1),  # just below it: a problem
        ("1e-7", 1),
        ("1", 0),
    ],
)
def test_validate_max_residual_at_and_below_the_worst(value, code):
    status, std, err = _lib("validate", str(LIB_12), "--max-residual", value)
    assert status == code
    if code:
        assert (
            err
            == f"PROBLEM: worst residual of a converged entry is 5.83e-07 > {float(value):.3g}.\n"
        )
        assert std.rstrip().endswith(f"{LIB_12}: 1 problem(s)")
    else:
        assert err == "" and std.rstrip().endswith(f"{LIB_12}: OK")


@pytest.mark.parametrize(
    ("option", "value", "rule"),
    [
        ("--max-residual", "0", "must be finite and > 0"),
        ("--max-residual", "-1.5e-6", "must be finite and > 0"),
        ("--max-residual", "nan", "must be finite and > 0"),
        ("--max-residual", "inf", "must be finite and > 0"),
        ("--min-converged", "-0.01", "must be a fraction in [0, 1]"),
        ("--min-converged", "1.0000001", "must be a fraction in [0, 1]"),
        ("--min-converged", "nan", "must be a fraction in [0, 1]"),
    ],
)
def test_validate_threshold_out_of_range_exits_3(option, value, rule):
    status, std, err = _lib("validate", str(LIB_12), f"{option}={value}")
    assert status == lib_cli.EXIT_SPEC and std == ""
    assert _one_line(err, "hopper-library: ") == (
        f"hopper-library: `{option}` {rule}, but got {float(value)!r}."
    )


@pytest.mark.parametrize("value", ["0", "1", "0.9"])
def test_validate_min_converged_bounds_pass_a_full_library(value):
    assert _lib("validate", str(LIB_11), "--min-converged", value)[0] == lib_cli.EXIT_OK


@pytest.mark.parametrize(
    ("value", "code"),
    [
        (None, 0),  # default 0.9 < 11/12
        (repr(11 / 12), 0),  # exactly 11 of 12
        ("0.91667", 1),  # just above 11/12
        ("1", 1),
        ("0", 0),
    ],
)
def test_validate_min_converged_at_and_beyond_11_of_12(one_failed, value, code):
    argv = ["validate", str(one_failed)] + (["--min-converged", value] if value else [])
    status, std, err = _lib(*argv)
    assert status == code
    assert "converged: 11" in std.split("\n") and "failures: {'10': 1}" in std.split("\n")
    if code:
        need = f"{float(value):.0%}"
        assert err == f"PROBLEM: only 11 of 12 entries converged (need {need}).\n"
        assert std.rstrip().endswith(f"{one_failed}: 1 problem(s)")
    else:
        assert err == ""


def _truncated(tmp: Path) -> Path:
    p = tmp / "truncated.h5"
    p.write_bytes(LIB_11.read_bytes()[:20000])
    return p


def _text(tmp: Path) -> Path:
    p = tmp / "text.h5"
    p.write_text("not a library\n")
    return p


def _flipped(tmp: Path) -> Path:
    """One byte flipped inside a data chunk of /entries/flat: a Fletcher32 failure."""
    with h5py.File(LIB_11) as f:
        offset = f["entries/flat"].id.get_chunk_info(0).byte_offset
    data = bytearray(LIB_11.read_bytes())
    data[offset + 100] ^= 0xFF
    p = tmp / "flipped.h5"
    p.write_bytes(bytes(data))
    return p


@pytest.mark.parametrize(
    ("make", "needle"),
    [
        (lambda tmp: tmp / "missing.h5", ""),
        (_text, "LibraryUnreadableError"),
        (_truncated, "LibraryUnreadableError"),
        (_flipped, "LibraryCorruptError"),
        (lambda tmp: tmp, "LibraryUnreadableError"),  # a directory
    ],
)
@pytest.mark.parametrize("check", [[], ["--check-heldout", "2"]])
def test_validate_unreadable_or_damaged_exits_4(tmp_path, make, needle, check):
    path = make(tmp_path)
    status, std, err = _lib("validate", str(path), *check)
    assert status == lib_cli.EXIT_LIBRARY
    assert err.startswith("PROBLEM: ") and len(err.strip().splitlines()) == 1 and needle in err
    assert std == f"{path}: 1 problem(s)\n"  # the report is printed, no summary, no fresh check


def test_validate_incomplete_library_exits_1(incomplete):
    status, std, err = _lib("validate", str(incomplete))
    assert status == lib_cli.EXIT_INVALID
    assert err.startswith("PROBLEM: IncompleteLibraryError") and std.endswith(": 1 problem(s)\n")


def test_validate_incomplete_library_with_check_heldout_still_exits_1(incomplete):
    status, std, err = _lib("validate", str(incomplete), "--check-heldout", "2")
    assert status == lib_cli.EXIT_INVALID
    assert err.startswith("PROBLEM: IncompleteLibraryError") and std.endswith(": 1 problem(s)\n")


def test_validate_check_heldout_reports_the_fresh_points():
    n, seed = 3, 5
    status, std, err = _lib(
        "validate", str(LIB_11), "--check-heldout", str(n), "--seed", str(seed), "--json"
    )
    assert status == 0 and err == ""
    got = json.loads(std)["summary"]["fresh_check"]
    lib = read_library(LIB_11)
    chk = check_fresh_points(parse_spec(lib.grid_spec), lib, n, seed)
    assert chk.tested == n  # so both ratios are numbers
    assert got == {
        "points": n,
        "seed": seed,
        "tested": chk.tested,
        "covered": chk.covered,
        "skipped": chk.skipped,
        "max_ratio": chk.max_ratio,
        "median_ratio": float(np.median(chk.ratios)),
    }
    assert float(np.median(chk.ratios)) != float(np.mean(chk.ratios))


def test_validate_check_heldout_text_uses_the_default_seed():
    status, std, _ = _lib("validate", str(LIB_11), "--check-heldout", "1")
    assert status == 0
    line = [s for s in std.split("\n") if s.startswith("fresh_check: ")]
    assert len(line) == 1
    assert "'points': 1, 'seed': 12345, 'tested': 1" in line[0]


@pytest.mark.parametrize(
    ("argv", "code"),
    [
        (["--check-heldout", "-1"], 3),
        (["--check-heldout", "1", "--seed", "-1"], 3),
        (["--check-heldout", "1", "--seed", "0"], 0),
        (["--seed", "-1"], 0),  # no fresh check, so the seed is unused
    ],
)
def test_validate_check_heldout_bounds(argv, code):
    status, std, err = _lib("validate", str(LIB_11), *argv)
    assert status == code
    if code:
        assert std == ""
        assert _one_line(err, "hopper-library: ").startswith(
            "hopper-library: `--check-heldout` must be >= 1 and `--seed` >= 0, got "
        )
    else:
        assert ("fresh_check: " in std) == ("--check-heldout" in argv)


# --- hopper-library build ---------------------------------------------------------------


@pytest.fixture(scope="module")
def mini(tmp_path_factory) -> Path:
    spec = tmp_path_factory.mktemp("spec") / "mini.toml"
    spec.write_text(MINI)
    return spec


def test_up_to_date_against_the_committed_libraries(tmp_path):
    for path, overrides in ((LIB_11, []), (LIB_12, CONSTRAINED_12)):
        out = tmp_path / path.name
        shutil.copy(path, out)
        before = out.read_bytes()
        sets = [a for o in overrides for a in ("--set", o)]
        status, std, err = _build(TINY, out, *sets)
        assert status == lib_cli.EXIT_OK and err == ""
        assert std.split("\n") == [
            f"{out}{UP_TO_DATE}",
            f"converged 12/12, feasible {11 if overrides else 12}, worst residual {WORST_RESIDUAL}",
            "",
        ]
        assert out.read_bytes() == before
        assert not out.with_name(out.name + ".parts").exists()
        rep = lib_cli.build(load_spec(TINY, overrides), out, workers=1)
        assert rep.up_to_date and not rep.removed_parts
        assert (rep.path, rep.entries, rep.heldout, rep.solved, rep.resumed_shards) == (
            out,
            12,
            8,
            0,
            0,
        )


def test_build_resume_force_restart_and_keep_parts(mini, tmp_path):
    out = tmp_path / "sub" / "mini.h5"  # the parent is created
    parts = out.with_name("mini.h5.parts")

    status, std, err = _build(mini, out, "--keep-parts")
    assert status == 0 and err == ""
    r = _report(std)
    assert (r["path"], int(r["entries"]), int(r["held"])) == (str(out), 4, 2)
    assert (int(r["solved"]), int(r["resumed"])) == (6, 0)
    # the rate is solved / wall time, both printed to 0.1
    wall, rate = float(r["wall"]), float(r["rate"])
    upper = 6 / (wall - 0.05) + 0.05 if wall > 0.05 else math.inf
    assert 6 / (wall + 0.05) - 0.05 <= rate <= upper
    assert std.split("\n")[1:] == [_coverage_line(out), ""]
    assert _coverage_line(out) == "converged 4/4, feasible 4, worst residual " + str(
        validate_library(out).summary["worst_residual"]
    )
    assert len(list(parts.glob("*.npz"))) == MINI_SHARDS and (parts / "spec.json").exists()

    # --force rebuilds from the kept shards, and then removes them
    status, std, _ = _build(mini, out, "--force")
    r = _report(std)
    assert status == 0 and (int(r["solved"]), int(r["resumed"])) == (0, MINI_SHARDS)
    assert r["rate"] == "0.0" and not parts.exists()

    # up to date: nothing solved, nothing to remove
    status, std, _ = _build(mini, out)
    assert status == 0 and std.split("\n")[0] == f"{out}{UP_TO_DATE}"
    assert len(std.split("\n")) == 3 and not parts.exists()

    # --restart rebuilds from scratch although the library is up to date
    status, std, _ = _build(mini, out, "--restart", "--keep-parts")
    r = _report(std)
    assert status == 0 and (int(r["solved"]), int(r["resumed"])) == (6, 0) and parts.exists()

    # up to date with --keep-parts: the finished build's shards stay
    status, std, _ = _build(mini, out, "--keep-parts")
    assert std.split("\n")[0] == f"{out}{UP_TO_DATE}" and len(std.split("\n")) == 3
    assert parts.exists()

    # up to date without it: they are removed, and that is said
    status, std, _ = _build(mini, out)
    assert status == 0
    assert std.split("\n")[:2] == [
        f"{out}{UP_TO_DATE}",
        f"{out}.parts: removed (the finished build's work directory)",
    ]
    assert not parts.exists()


def test_build_report_object(mini, tmp_path):
    spec = load_spec(mini)
    out = tmp_path / "lib.h5"
    rep = lib_cli.build(spec, out, keep_parts=True)
    assert (rep.path, rep.entries, rep.heldout, rep.solved, rep.resumed_shards) == (
        out,
        MINI_ENTRIES,
        MINI_HELDOUT,
        6,
        0,
    )
    assert rep.wall_time > 0 and not rep.up_to_date and not rep.removed_parts
    again = lib_cli.build(spec, out)
    assert again.up_to_date and again.removed_parts and again.solved == 0
    assert (again.entries, again.heldout, again.resumed_shards) == (4, 2, 0)
    assert again.wall_time >= 0 and not out.with_name("lib.h5.parts").exists()
    forced = lib_cli.build(spec, out, force=True)
    assert not forced.up_to_date and forced.solved == 6
    assert read_library(out).converged.all()


def test_build_of_another_spec_removes_the_finished_builds_shards(mini, tmp_path):
    out = tmp_path / "lib.h5"
    assert _build(mini, out, "--keep-parts")[0] == 0
    status, std, err = _build(mini, out, "--set", "heldout.seed=4")
    assert status == 0 and err == ""
    r = _report(std)
    assert (int(r["solved"]), int(r["resumed"])) == (6, 0)
    assert not out.with_name("lib.h5.parts").exists()
    assert read_library(out).grid_spec["heldout"]["seed"] == 4


def test_build_replaces_a_damaged_file(mini, tmp_path):
    out = tmp_path / "lib.h5"
    out.write_text("not a library\n")
    status, std, _ = _build(mini, out)
    assert status == 0 and int(_report(std)["solved"]) == 6
    assert read_library(out).converged.all()


def test_nothing_converged_then_work_dir_of_another_spec(mini, tmp_path):
    out = tmp_path / "lib.h5"
    parts = out.with_name("lib.h5.parts")
    status, std, err = _build(mini, out, "--set", NO_CONVERGENCE)
    assert status == lib_cli.EXIT_INVALID and std == ""
    text = _one_line(err, "hopper-library: none of the 4 entries converged")
    assert "not published" in text and str(parts) in text
    assert not out.exists() and len(list(parts.glob("*.npz"))) == MINI_SHARDS

    # another spec at the same path meets that unfinished work directory: refused, kept
    status, std, err = _build(mini, out)
    assert status == lib_cli.EXIT_SPEC and std == ""
    assert "holds shards of another grid spec" in _one_line(err, "hopper-library: ")
    assert not out.exists() and len(list(parts.glob("*.npz"))) == MINI_SHARDS

    # --force publishes the failed library from those shards; validation fails: exit 1
    status, std, err = _build(mini, out, "--set", NO_CONVERGENCE, "--force")
    assert status == lib_cli.EXIT_INVALID
    r = _report(std)
    assert (int(r["solved"]), int(r["resumed"])) == (0, MINI_SHARDS)
    assert std.split("\n")[1] == "converged 0/4, feasible 0, worst residual None"
    problems = validate_library(out).problems
    assert err.split("\n") == [
        *(f"PROBLEM: {p}" for p in problems),
        f"hopper-library: {out} was published but fails validation ({len(problems)} problem(s))",
        "",
    ]
    assert problems[0] == "only 0 of 4 entries converged (need 90%)."
    assert not read_library(out).converged.any()

    # --restart discards the shards of the other spec and builds this one
    status, std, _ = _build(mini, out, "--restart")
    assert status == 0 and int(_report(std)["solved"]) == 6 and not parts.exists()


def test_published_library_that_fails_validation_exits_1(mini, tmp_path):
    # dl = +0.5 m/s cannot touch down: 2 of 6 entries fail, below the default 90 %
    out = tmp_path / "lib.h5"
    status, std, err = _build(mini, out, "--set", "axes.dl.values=[-2.5, -2.4, 0.5]")
    assert status == lib_cli.EXIT_INVALID
    r = _report(std)
    assert (int(r["entries"]), int(r["held"])) == (6, 3)
    assert std.split("\n")[1].startswith("converged 4/6, feasible 4, worst residual ")
    assert err.split("\n") == [
        "PROBLEM: only 4 of 6 entries converged (need 90%).",
        f"hopper-library: {out} was published but fails validation (1 problem(s))",
        "",
    ]
    assert _lib("validate", str(out), "--min-converged", repr(4 / 6))[0] == 0
    assert _lib("validate", str(out), "--min-converged", "0.67")[0] == 1


@pytest.mark.parametrize(
    ("out", "extra", "needle"),
    [
        ("", [], "`--out` must name a file, but got ''."),
        ("{tmp}", [], "is a directory."),
        ("{tmp}/sub/", [], "`--out` must name a file"),
        ("{tmp}/x.h5", ["-j", "0"], "`--workers` must be an integer >= 1, but got 0."),
        ("{tmp}/x.h5", ["-j", "-2"], "`--workers` must be an integer >= 1, but got -2."),
        ("{tmp}/x.h5", ["--scheduler", "tcp://127.0.0.1:0"], "`--scheduler` must be"),
        ("{tmp}/x.h5", ["--scheduler", "127.0.0.1:65536"], "PORT 1..65535"),
        ("{tmp}/x.h5", ["--scheduler", "http://127.0.0.1:8786"], "`--scheduler` must be"),
        ("{tmp}/x.h5", ["--set", "cost.rho_uu=1"], "rho_uu"),
        ("{tmp}/x.h5", ["--set", "constants.gait_apex=0.4"], "gait_apex"),
    ],
)
def test_build_bad_option_or_spec_exits_3_before_anything(mini, tmp_path, out, extra, needle):
    target = out.format(tmp=tmp_path)
    before = sorted(tmp_path.iterdir())
    status, std, err = _lib("build", str(mini), "--out", target, "--no-progress", *extra)
    assert status == lib_cli.EXIT_SPEC and std == ""
    assert needle in _one_line(err, "hopper-library: ")
    assert sorted(tmp_path.iterdir()) == before  # nothing made, read or solved


def test_build_output_under_a_file_is_an_io_error(mini, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    status, std, err = _build(mini, blocker / "lib.h5")
    assert status == lib_cli.EXIT_LIBRARY and std == ""
    assert _one_line(err, "hopper-library: FileExistsError: ")


def test_build_of_a_missing_spec_exits_3(tmp_path):
    status, std, err = _build(tmp_path / "none.toml", tmp_path / "x.h5")
    assert status == lib_cli.EXIT_SPEC and std == ""
    assert "no grid spec at" in _one_line(err, "hopper-library: ")


# --- hopper-library: what the first mutation run of jobs.build_library left -------------


class _Terminal(io.StringIO):
    """A captured stderr that says it is a terminal, as an interactive shell's is."""

    def isatty(self) -> bool:
        return True


def _help(argv, monkeypatch, capsys) -> str:
    """The help text of ``hopper-library argv --help``, every run of whitespace one space."""
    monkeypatch.setenv("COLUMNS", "250")  # no wrapping
    with pytest.raises(SystemExit) as exc:
        lib_cli.main([*argv, "--help"])
    assert exc.value.code == 0
    return " ".join(capsys.readouterr().out.split())


def test_library_help_describes_every_command_and_option(monkeypatch, capsys):
    top = _help([], monkeypatch, capsys)
    assert top.startswith("usage: hopper-library ")
    assert "``hopper-library``: build a stance library from a grid spec, or validate one." in top
    assert "Usage::" not in top  # the description is the docstring's first paragraph only
    for line in (
        "build build or resume a library",
        "validate check a library file; non-zero exit on any problem",
        "spec print the normalised grid spec as JSON",
    ):
        assert line in top
    build = _help(["build"], monkeypatch, capsys)
    for line in (
        "spec TOML grid spec or preset name",
        "--out OUT, -o OUT output HDF5 file",
        "--set KEY=VALUE",
        "--workers WORKERS, -j WORKERS local processes",
        "--scheduler ADDRESS Dask distributed scheduler address",
        "--no-progress no progress bar",
        "--restart discard shards of an earlier run",
        "--force rebuild even if up to date; publish even if no entry converged",
        "--keep-parts keep the shard files",
    ):
        assert line in build, line
    validate = _help(["validate"], monkeypatch, capsys)
    for line in (
        "--min-converged MIN_CONVERGED fraction, default 0.9",
        "--max-residual MAX_RESIDUAL default: the solver tol",
        "--json print the report as JSON",
        "--check-heldout N also solve N fresh random points and compare them with the error "
        "estimate",
        "--seed SEED seed of the fresh points",
    ):
        assert line in validate, line
    spec = _help(["spec"], monkeypatch, capsys)
    assert "--set KEY=VALUE" in spec
    assert spec.startswith("usage: hopper-library spec [-h] [--set KEY=VALUE] [spec]")


def test_build_shows_its_progress_on_a_terminal_only(mini, tmp_path):
    out = tmp_path / "lib.h5"
    argv = ["build", str(mini), "--out", str(out), "-j", "1", "--keep-parts"]
    err = _Terminal()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        assert lib_cli.main(argv) == 0
    # tqdm's bar: description, count of entries out of grid + held-out points, unit
    final = err.getvalue().replace("\r", "\n").strip().splitlines()[-1]
    assert re.match(r"^stance solves: 100%\|.*\| 6/6 \[.*entry/s\]$", final), final
    # a resumed build starts its bar at the points already solved
    parts = out.with_name("lib.h5.parts")
    shard = sorted(parts.glob("*.npz"))[0]
    shard.unlink()
    err = _Terminal()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        assert lib_cli.main([*argv, "--force"]) == 0
    lines = err.getvalue().replace("\r", "\n").strip().splitlines()
    first = next(s for s in lines if s.startswith("stance solves:"))
    assert re.match(r"^stance solves:\s+\d+%\|.*\| [3-5]/6 ", first), first
    assert re.match(r"^stance solves: 100%\|.*\| 6/6 ", lines[-1]), lines[-1]
    # --no-progress, or not a terminal: nothing on stderr
    err = _Terminal()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        assert lib_cli.main([*argv, "--force", "--no-progress"]) == 0
    assert err.getvalue() == ""
    assert _lib(*argv, "--force")[2] == ""
    # the function's own default: no bar
    with contextlib.redirect_stderr(io.StringIO()) as quiet:
        lib_cli.build(load_spec(mini), out, force=True)
    assert quiet.getvalue() == ""


def test_build_makes_every_missing_parent_directory(mini, tmp_path):
    out = tmp_path / "a" / "b" / "lib.h5"
    rep = lib_cli.build(load_spec(mini), out)
    assert rep.path == out and read_library(out).converged.all()


def test_build_checks_its_scheduler_before_anything(mini, tmp_path):
    out = tmp_path / "sub" / "lib.h5"
    with pytest.raises(lib_cli.OptionError, match="`--scheduler` must be"):
        lib_cli.build(load_spec(mini), out, scheduler="http://127.0.0.1:8786")
    assert list(tmp_path.iterdir()) == []


def test_a_library_that_fails_its_checksum_is_rebuilt(mini, tmp_path):
    """A value changed in place keeps the file readable; only the checksums see it."""
    out = tmp_path / "lib.h5"
    assert _build(mini, out)[0] == 0
    with h5py.File(out, "r+") as f:
        f["entries/duration"][0, 0] += 1e-3
    read_library(out, verify=False)  # still a readable library
    status, std, _ = _build(mini, out)
    assert status == 0 and int(_report(std)["solved"]) == 6
    read_library(out, verify=True)


def test_a_work_dir_is_removed_only_if_it_is_the_published_builds(mini, tmp_path):
    spec = load_spec(mini)
    out = tmp_path / "lib.h5"
    parts = out.with_name("lib.h5.parts")
    lib_cli.build(spec, out)
    assert not lib_cli._remove_finished_parts(parts, spec.sha256)  # no directory
    parts.mkdir()
    (parts / "note.txt").write_text("not a work directory of this spec")
    assert not lib_cli._remove_finished_parts(parts, spec.sha256)
    assert (parts / "note.txt").exists()
    (parts / "spec.json").write_text("{not json")  # unreadable: kept, for the build to report
    assert not lib_cli._remove_finished_parts(parts, spec.sha256)
    assert parts.exists()


def test_validate_json_and_spec_json_are_indented_by_one():
    for argv in (["validate", str(LIB_11), "--json"], ["spec", str(TINY)]):
        status, std, _ = _lib(*argv)
        assert status == 0
        assert std == json.dumps(json.loads(std), indent=1) + "\n"


def test_validate_incomplete_library_says_why_the_fresh_check_did_not_run(incomplete):
    status, std, _ = _lib("validate", str(incomplete), "--check-heldout", "2", "--json")
    assert status == lib_cli.EXIT_INVALID
    assert json.loads(std)["summary"]["fresh_check"] == "not run: IncompleteLibraryError"


def test_validate_check_heldout_with_no_testable_point_has_no_ratios(one_failed):
    # seed 2 draws its one point in a cell with the failed corner (0, 0, 0)
    status, std, _ = _lib(
        "validate", str(one_failed), "--check-heldout", "1", "--seed", "2", "--json"
    )
    assert status == 0
    assert json.loads(std)["summary"]["fresh_check"] == {
        "points": 1,
        "seed": 2,
        "tested": 0,
        "covered": 0,
        "skipped": 1,
        "max_ratio": None,
        "median_ratio": None,
    }


def test_build_with_dask_missing_exits_5_on_one_line(mini, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # `import distributed` fails
    status, std, err = _build(mini, tmp_path / "lib.h5", "--scheduler", "tcp://127.0.0.1:8786")
    assert status == lib_cli.EXIT_MISSING_EXTRA and std == ""
    assert "dask" in _one_line(err, "hopper-library: ").lower()


def test_an_interrupted_build_exits_130_and_says_the_shards_are_kept(mini, tmp_path, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(lib_cli, "build", interrupted)
    status, std, err = _build(mini, tmp_path / "lib.h5")
    assert status == lib_cli.EXIT_INTERRUPTED and std == ""
    assert err == "hopper-library: interrupted; finished shards are kept, rerun to resume\n"


def test_build_reports_its_own_wall_time(mini, tmp_path):
    spec, out = load_spec(mini), tmp_path / "lib.h5"
    for _ in range(2):  # a build, then an up-to-date rerun
        t0 = time.perf_counter()
        rep = lib_cli.build(spec, out)
        assert 0 < rep.wall_time <= time.perf_counter() - t0


def test_restart_discards_the_kept_shards_of_this_spec(mini, tmp_path):
    out = tmp_path / "lib.h5"
    assert _build(mini, out, "--keep-parts")[0] == 0
    status, std, _ = _build(mini, out, "--restart", "--keep-parts")
    assert status == 0 and (int(_report(std)["solved"]), int(_report(std)["resumed"])) == (6, 0)


def test_nothing_converged_message_in_full(mini, tmp_path):
    out = tmp_path / "lib.h5"
    with pytest.raises(lib_cli.NothingConvergedError) as info:
        lib_cli.build(load_spec(mini, [NO_CONVERGENCE]), out)
    assert str(info.value) == (
        f"none of the 4 entries converged, so the library was not published ({str(out)!r} is "
        f"unchanged); the shards are kept in {str(out) + '.parts'!r}: fix the spec and rerun "
        "with --restart, or rerun with --force to publish it."
    )


def test_a_published_file_that_cannot_be_read_back_exits_4(mini, tmp_path, monkeypatch):
    """The file the build reports is validated as it is on disk, after the build."""
    out = tmp_path / "lib.h5"
    real_build = lib_cli.build

    def build_then_damage(*args, **kwargs):
        rep = real_build(*args, **kwargs)
        out.write_text("not a library\n")  # e.g. replaced by another process meanwhile
        return rep

    monkeypatch.setattr(lib_cli, "build", build_then_damage)
    status, std, err = _build(mini, out)
    assert status == lib_cli.EXIT_LIBRARY
    assert std.split("\n")[1] == "converged None/None, feasible None, worst residual None"
    assert err.startswith("PROBLEM: LibraryUnreadableError")
    assert err.endswith(
        f"hopper-library: {out} was published but fails validation (1 problem(s))\n"
    )


def test_build_given_a_scheduler_runs_on_it_or_fails(mini, tmp_path, monkeypatch):
    """Never silently local: with nothing listening at the address the build fails."""
    import jobs.execute as ex

    monkeypatch.setattr(ex, "DASK_CONNECT_TIMEOUT", "1s")
    out = tmp_path / "lib.h5"
    with pytest.raises(OSError, match="Timed out trying to connect to tcp://127.0.0.1:9 after 1 s"):
        lib_cli.build(load_spec(mini), out, scheduler="tcp://127.0.0.1:9")
    assert not out.exists()
