"""Fast unit tests of jobs/study.py (``hopper-study``): no simulation, no service.

What is checked against what:

- the Wilson interval against the roots of its defining quadratic
  ``(p̂ − p)² = z² p (1 − p) / n``, solved in the test, against Newcombe's published values
  (Stat. Med. 17 (1998) 857) and the closed forms of 0/n, n/n and 1/2; z against
  ``scipy.stats.norm.ppf(0.975)``;
- the aggregation of hand-made per-run rows against counts, rates and quartiles worked out
  in the test (NaN, inf and missing metrics left out, hops capped at the target, failures
  by reason, the library controller's plan and fallback counts);
- ``runs.csv`` read back with the csv module; the table printout against lines written out;
- every command-line option's default, accepted values and refusals (one line on stderr
  naming the option, exit 3, nothing written) at and beyond each bound, and the exit 4
  paths that fail before any run;
- ``plan_runs`` against the product of noise levels x seeds x controllers x mismatches,
  written out spec by spec; the mismatches against docs/study.md (mass and leg stiffness
  ±10 %, terrain steps ±1 and ±2 cm);
- the figures: the files docs/study.md names, PNGs of the size the module's figure sizes
  and ``PLOT_DPI`` give; in the noise figure, each controller's bar found by its colour in
  the pixels, its ends at the rows its interval's ends map to;
- the cheap parts of running: the signal handlers, stopping a real subprocess (SIGTERM,
  then SIGKILL), the service command line, the HTTP client's set-up against a closed
  loopback port, the controllers built from the committed tiny library (and from a copy
  whose gait, convention and solver differ from every default).

Two tests began as strict xfails: plan_runs' docstring promised the library controller's
runs first (the docstring was wrong), and plot_study raised when no run had a torque jump.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import math
import signal
import socket
import struct
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import trajlib as tl
from jobs import study

DATA = Path(__file__).parent / "data"
TINY = DATA / "stance-library-1.2.0.h5"  # the committed tiny library (tests/data/tiny.toml)
Z95 = 1.959963984540054
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
METRICS = (
    "paper_jerk_td_max",
    "paper_jerk_lo_max",
    "dgamma_jump_td_max",
    "tau_jump_td_max",
    "tau_jump_lo_max",
    "jerk_rms",
    "peak_tau",
    "peak_F",
    "td_angle_error_max",
    "apex_height_error_max",
    "apex_speed_error_max",
    "max_abs_psi",
    "time_td_median_s",
    "time_lo_median_s",
    "query_median_s",
)
ENTRY_KEYS = {
    "controller",
    "condition",
    "noise_level",
    "mismatch",
    "mismatch_value",
    "runs",
    "successes",
    "success_rate",
    "success_ci95",
    "hops_target",
    "hops_completed",
    "hop_rate",
    "hop_rate_ci95",
    "failures",
    "metrics",
    "counts",
}


def wilson_roots(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The two roots in p of (1 + z²/n) p² − (2 p̂ + z²/n) p + p̂² = 0, clipped to [0, 1]."""
    ph = k / n
    a, b, c = 1 + z * z / n, -(2 * ph + z * z / n), ph * ph
    d = math.sqrt(b * b - 4 * a * c)
    return max(0.0, (-b - d) / (2 * a)), min(1.0, (-b + d) / (2 * a))


def run_row(controller, condition, *, hops=10, target=10, failure="", success=None, **more):
    """One hand-made row of runs.csv (the fields aggregate reads)."""
    row = {
        "controller": controller,
        "condition": condition,
        "noise_level": more.pop("noise_level", 1.0),
        "mismatch": more.pop("mismatch", "none"),
        "mismatch_value": more.pop("mismatch_value", 0.0),
        "seed": more.pop("seed", 0),
        "hops_target": target,
        "hops": hops,
        "success": int(not failure and hops >= target) if success is None else success,
        "failure": failure,
    }
    return row | more


def parse(*argv: str):
    return study._parser().parse_args(list(argv))


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def odd_library(tmp_path_factory):
    """The tiny library with a gait, convention, cost weights and solver off every default."""
    lib = tl.read_library(TINY)
    spec = copy.deepcopy(lib.grid_spec)
    spec["solver"] = {"max_nodes": 1500, "method": "collocation", "time_limit": 7.0, "tol": 1e-5}
    spec["cost"] = {"rho_t": None, "rho_u": 2500.0, "w_gamma": 1.5, "w_l": 2.0}
    spec["problem"]["convention"] = "paper"
    odd = replace(
        lib,
        grid_spec=spec,
        convention="paper",
        constants={"gait_dx": 0.45, "gait_apex": 0.85},
    )
    path = tmp_path_factory.mktemp("odd-library") / "odd.h5"
    tl.write_library(path, odd)
    return path


# --- constants --------------------------------------------------------------------------


def test_exit_codes_are_the_documented_ones():
    assert (study.EXIT_OK, study.EXIT_USAGE, study.EXIT_IO) == (0, 3, 4)
    assert (study.EXIT_MISSING_EXTRA, study.EXIT_SERVICE) == (5, 6)


def test_documented_defaults_and_choices():
    assert study.CONTROLLERS == ("pd", "bvp", "library")
    assert study.BVP_COSTS == ("paper", "library")
    assert study.MISMATCH_KINDS == ("none", "mass", "stiffness", "terrain")
    assert study.DEFAULT_LIBRARY == Path("out/library/default.h5")
    assert study.DEFAULT_LEVELS == (0.0, 1.0, 2.0, 3.0, 5.0)
    assert (study.DEFAULT_SEEDS, study.DEFAULT_HOPS) == (5, 50)
    assert study.DEFAULT_MISMATCH_LEVEL == 1.0
    assert study.MODEL_MISMATCH == 0.10
    assert study.TERRAIN_STEPS == (0.01, 0.02)
    assert study.TERRAIN_SEGMENT == 0.3  # docs/study.md: "one random ±step per 0.3 m"
    assert study.DEFAULT_DEADLINE == 0.01  # docs/study.md: "the 10 ms default deadline"
    assert study.LOOPBACK == "127.0.0.1"


def test_service_timing_constants_as_the_module_comments_them():
    assert study.READY_TIMEOUT == 30.0
    assert study.SETUP_TIMEOUT == 5.0
    assert study.READY_POLL == 0.05
    assert study.STOP_TIMEOUT == 15.0
    assert study.TERRAIN_SEGMENTS == 400
    assert study.PLOT_DPI == 120


def test_wilson_z_is_the_two_sided_95_percent_normal_quantile():
    from scipy.stats import norm

    assert study.WILSON_Z == pytest.approx(norm.ppf(0.975), rel=1e-15)
    assert study.wilson(3, 10) == study.wilson(3, 10, study.WILSON_Z)  # the default z
    assert study.wilson(3, 10) != study.wilson(3, 10, 1.0)


# --- Wilson -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("k", "n", "low", "high"),
    [  # Newcombe, Stat. Med. 17 (1998) 857, the Wilson score column
        (81, 263, 0.2553, 0.3662),
        (15, 148, 0.0624, 0.1605),
        (0, 20, 0.0, 0.1611),
        (1, 29, 0.0061, 0.1718),
    ],
)
def test_wilson_matches_newcombes_published_intervals(k, n, low, high):
    p, lo, hi = study.wilson(k, n)
    assert p == k / n
    assert lo == pytest.approx(low, abs=5e-5) and hi == pytest.approx(high, abs=5e-5)


@pytest.mark.parametrize(
    ("k", "n"), [(1, 2), (1, 3), (3, 10), (17, 20), (21, 30), (81, 263), (7, 1000)]
)
def test_wilson_is_the_root_pair_of_its_quadratic(k, n):
    p, lo, hi = study.wilson(k, n)
    want_lo, want_hi = wilson_roots(k, n)
    assert p == k / n
    assert lo == pytest.approx(want_lo, rel=1e-12) and hi == pytest.approx(want_hi, rel=1e-12)
    # the centre is the shrunk estimate (k + z²/2) / (n + z²), not p̂
    centre = (k + Z95**2 / 2) / (n + Z95**2)
    assert (lo + hi) / 2 == pytest.approx(centre, rel=1e-12)
    assert lo < p < hi


# at n = 16 and 40 the formula's upper end of n/n rounds above 1, at n = 21 the lower end of
# 0/n below 0: the interval is clipped to [0, 1]
@pytest.mark.parametrize("n", [1, 2, 5, 16, 20, 21, 40, 100])
def test_wilson_ends_none_and_all(n):
    z2 = Z95**2
    p, lo, hi = study.wilson(0, n)
    assert p == 0.0 and 0.0 <= lo < 1e-15  # 0/100: 3.5e-18, round-off
    assert hi == pytest.approx(z2 / (n + z2), rel=1e-12)
    p, lo, hi = study.wilson(n, n)
    assert (p, hi) == (1.0, 1.0)
    assert lo == pytest.approx(n / (n + z2), rel=1e-12)


def test_wilson_one_of_two_and_the_z_argument():
    p, lo, hi = study.wilson(1, 2)
    assert p == 0.5 and (lo + hi) / 2 == pytest.approx(0.5, abs=1e-15)
    assert lo == pytest.approx(0.0945312057, abs=1e-9) and hi == pytest.approx(0.9054687943)
    # z = 1 (a 68 % interval) for 5/10: roots of 1.1 p² − 1.1 p + 0.25 = 0
    p, lo, hi = study.wilson(5, 10, z=1.0)
    half = math.sqrt(1.1**2 - 4 * 1.1 * 0.25) / (2 * 1.1)
    assert lo == pytest.approx(0.5 - half, rel=1e-12) and hi == pytest.approx(0.5 + half)
    assert lo == pytest.approx(wilson_roots(5, 10, 1.0)[0], rel=1e-12)
    # z = 0: no width
    assert study.wilson(3, 10, z=0.0) == (0.3, 0.3, 0.3)


def test_wilson_of_no_trials_is_nan():
    assert all(math.isnan(v) for v in study.wilson(0, 0))
    assert len(study.wilson(0, 0)) == 3


# --- what a run is ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "value", "field"),
    [
        ("wind", 0.1, "mismatch.kind"),
        ("Mass", 0.1, "mismatch.kind"),
        ("", 0.0, "mismatch.kind"),
        ("mass", -1.0, "mismatch.value"),
        ("stiffness", -1.0, "mismatch.value"),
        ("mass", -1.5, "mismatch.value"),
        ("mass", math.nan, "mismatch.value"),
        ("stiffness", math.inf, "mismatch.value"),
        ("terrain", math.nan, "mismatch.value"),
        ("terrain", -math.inf, "mismatch.value"),
        ("none", math.inf, "mismatch.value"),
    ],
)
def test_a_bad_mismatch_is_refused_naming_the_field(kind, value, field):
    with pytest.raises(tl.ParameterError) as err:
        study.Mismatch(kind, value)
    assert err.value.field == field
    if field == "mismatch.kind":
        assert err.value.value == kind
        assert err.value.reason == f"must be one of {study.MISMATCH_KINDS}"
    else:
        assert err.value.reason == "must be finite (and > -1)"


@pytest.mark.parametrize(
    ("kind", "value"),
    [("mass", -0.999), ("stiffness", -0.5), ("mass", 3.0), ("terrain", -1.0), ("none", -2.0)],
)
def test_a_mismatch_just_inside_the_bounds_is_accepted(kind, value):
    m = study.Mismatch(kind, value)
    assert (m.kind, m.value) == (kind, value)


def test_the_default_mismatch_is_none():
    assert study.Mismatch() == study.Mismatch("none", 0.0)


@pytest.mark.parametrize(
    ("kind", "value", "label"),
    [
        ("none", 0.0, "none"),
        ("mass", 0.1, "mass +10%"),
        ("mass", -0.1, "mass -10%"),
        ("stiffness", 0.1, "stiffness +10%"),
        ("stiffness", -0.25, "stiffness -25%"),
        ("terrain", 0.01, "terrain ±1 cm"),
        ("terrain", 0.02, "terrain ±2 cm"),
        ("terrain", 0.015, "terrain ±1.5 cm"),
    ],
)
def test_mismatch_labels(kind, value, label):
    assert study.Mismatch(kind, value).label == label


def test_the_plant_changes_only_the_mismatched_parameter():
    nominal = tl.HopperParams(m=1.7, k=260.0, c=1.4)
    heavy = study.Mismatch("mass", 0.1).plant(nominal)
    assert heavy.m == pytest.approx(1.87, rel=1e-12) and heavy.k == 260.0
    assert replace(heavy, m=1.7) == nominal
    soft = study.Mismatch("stiffness", -0.1).plant(nominal)
    assert soft.k == pytest.approx(234.0, rel=1e-12) and soft.m == 1.7
    assert replace(soft, k=260.0) == nominal
    for m in (study.Mismatch(), study.Mismatch("terrain", 0.02)):
        assert m.plant(nominal) is nominal


def test_the_ground_of_a_run():
    flat = study.Terrain()
    assert study.Mismatch().terrain(3) == flat
    assert study.Mismatch("mass", 0.1).terrain(3) == flat
    assert study.Mismatch("terrain", 0.0).terrain(3) == flat
    t = study.Mismatch("terrain", 0.02).terrain(seed=3)
    assert len(t.edges) == 401 and len(t.heights) == 402
    assert t.edges[0] == pytest.approx(0.15)  # flat for the first half segment
    assert all(b - a == pytest.approx(0.3) for a, b in zip(t.edges, t.edges[1:], strict=False))
    assert t.heights[0] == t.heights[-1] == 0.0
    assert set(t.heights[1:-1]) == {-0.02, 0.02}
    assert study.Mismatch("terrain", 0.02).terrain(seed=3) == t
    assert study.Mismatch("terrain", 0.02).terrain(seed=4) != t
    t1 = study.Mismatch("terrain", 0.01).terrain(seed=3)
    assert [2 * h for h in t1.heights] == pytest.approx(list(t.heights))


def test_default_mismatches_are_the_documented_six():
    got = study.default_mismatches()
    assert isinstance(got, tuple)
    assert [(m.kind, m.value) for m in got] == [
        ("mass", pytest.approx(-0.1)),
        ("mass", pytest.approx(0.1)),
        ("stiffness", pytest.approx(-0.1)),
        ("stiffness", pytest.approx(0.1)),
        ("terrain", 0.01),
        ("terrain", 0.02),
    ]
    assert [m.label for m in got] == [
        "mass -10%",
        "mass +10%",
        "stiffness -10%",
        "stiffness +10%",
        "terrain ±1 cm",
        "terrain ±2 cm",
    ]


def test_run_spec_defaults_and_condition():
    s = study.RunSpec("pd", 1.0, 4)
    assert (s.controller, s.noise_level, s.seed) == ("pd", 1.0, 4)
    assert (s.hops, s.mismatch, s.source, s.url, s.library) == (
        50,
        study.Mismatch(),
        "local",
        None,
        None,
    )
    assert (s.deadline, s.bvp_cost, s.keep_record) == (0.01, "paper", False)
    assert s.condition == "noise 1"
    assert study.RunSpec("pd", 0.5, 0).condition == "noise 0.5"
    assert study.RunSpec("pd", 0.0, 0).condition == "noise 0"
    mm = study.RunSpec("bvp", 1.0, 0, mismatch=study.Mismatch("mass", 0.1))
    assert mm.condition == "mass +10%, noise 1"
    tr = study.RunSpec("bvp", 2.0, 0, mismatch=study.Mismatch("terrain", 0.02))
    assert tr.condition == "terrain ±2 cm, noise 2"
    assert study.RunResult({"a": 1}, {}, {}).record is None


# --- the controllers, from the committed tiny library -----------------------------------


def test_the_library_is_read_once_per_path():
    lib, lookup = study.cached_library(str(TINY))
    assert isinstance(lib, tl.StanceLibrary) and isinstance(lookup, tl.StanceLookup)
    assert lookup.library is lib
    again = study.cached_library(str(TINY))
    assert again[0] is lib and again[1] is lookup


def test_the_library_bvp_config_is_the_librarys_own_problem(odd_library):
    lib = tl.read_library(odd_library)
    cfg = study.library_bvp_config(lib)
    assert cfg.convention == "paper"
    assert cfg.cost == tl.StanceCost(w_l=2.0, w_gamma=1.5, rho_u=2500.0, rho_t=None)
    assert cfg.solver == tl.SolverOptions(tol=1e-5, max_nodes=1500, time_limit=7.0)
    rest = replace(cfg, convention="consistent", cost=tl.StanceCost(), solver=tl.SolverOptions())
    assert rest == study.BVPControllerConfig()  # the other fields keep their defaults


def test_the_bvp_controller_solves_the_paper_or_the_library_cost(odd_library):
    nominal = tl.HopperParams(m=1.7, k=260.0)
    paper = study._bvp_controller(study.RunSpec("bvp", 0.0, 0), nominal)
    assert isinstance(paper, study.BVPController)
    assert paper.p is nominal and paper.cfg == study.BVPControllerConfig()
    spec = study.RunSpec("bvp", 0.0, 0, library=str(odd_library), bvp_cost="library")
    own = study._bvp_controller(spec, nominal)
    assert own.p is nominal
    assert own.cfg.cost.rho_u == 2500.0 and own.cfg.convention == "paper"
    assert own.cfg.solver.tol == 1e-5
    for bad in (
        study.RunSpec("bvp", 0.0, 0, bvp_cost="mpc", library=str(odd_library)),
        study.RunSpec("bvp", 0.0, 0, bvp_cost="library"),  # no library
    ):
        with pytest.raises(ValueError) as err:
            study._bvp_controller(bad, nominal)
        assert str(err.value) == (
            f"bvp_cost {bad.bvp_cost!r} needs one of ('paper', 'library') and a library"
        )


def test_the_local_library_controller(odd_library):
    spec = study.RunSpec("library", 0.0, 0, library=str(odd_library), deadline=0.037)
    with contextlib.ExitStack() as stack:
        ctl = study._library_controller(spec, stack)
    lib, lookup = study.cached_library(str(odd_library))
    assert isinstance(ctl, study.LibraryController)
    assert ctl.source is lookup
    assert ctl.p == lib.params and ctl.p.mu == 0.5  # the library's hopper, not the default
    assert (ctl.gait.dx, ctl.gait.apex) == (0.45, 0.85)
    assert ctl.cfg.deadline == 0.037
    assert ctl.cfg.cost.rho_u == 2500.0 and ctl.cfg.convention == "paper"
    assert ctl.source_errors == ()


def test_source_errors_map_the_client_exceptions_subclasses_first():
    from client.http import ServiceError, ServiceTimeout, ServiceUnreachable

    got = study.source_errors()
    assert list(got.items()) == [
        (ServiceUnreachable, "unreachable"),
        (ServiceTimeout, "deadline"),
        (ServiceError, "source_error"),
    ]


def test_the_http_client_fetches_the_metadata_once_with_no_retry():
    """Nothing listens on a just-freed loopback port: the first request is refused, once."""
    from client.http import ServiceUnreachable

    url = f"http://127.0.0.1:{study._free_port()}"
    with contextlib.ExitStack() as stack, pytest.raises(ServiceUnreachable) as err:
        study.service_client(url, 0.02, stack)
    assert "after 1 attempts" in str(err.value) and url in str(err.value)
    spec = study.RunSpec("library", 0.0, 0, source="http", url=url, library=str(TINY))
    with contextlib.ExitStack() as stack, pytest.raises(ServiceUnreachable):
        study._library_controller(spec, stack)


# --- small helpers ----------------------------------------------------------------------


def test_timed_passes_the_observation_and_appends_its_wall_time():
    seen, times = [], []

    def hook(obs):
        seen.append(obs)
        time.sleep(0.02)
        return obs * 2

    wrapped = study.timed(hook, times)
    assert wrapped(21) == 42 and wrapped(5) == 10
    assert seen == [21, 5] and len(times) == 2
    assert all(0.02 <= t < 1.0 for t in times)


def test_get_walks_a_nested_dict():
    d = {"a": {"b": {"c": 3.5}}, "n": None, "x": 1}
    assert study._get(d, "a", "b", "c") == 3.5
    assert study._get(d, "a", "b") == {"c": 3.5}
    assert study._get(d) is d
    assert study._get(d, "n") is None
    assert math.isnan(study._get(d, "a", "z"))
    assert math.isnan(study._get(d, "x", "y"))  # 1 is no dict
    assert math.isnan(study._get(None, "a"))
    assert study._get(d, "q", default=[]) == []
    assert study._get(d, "a", "b", "c", "d", default=-1) == -1


def test_sigterm_handlers():
    old = signal.getsignal(signal.SIGTERM)
    try:
        study.exit_on_sigterm()
        handler = signal.getsignal(signal.SIGTERM)
        assert callable(handler)
        with pytest.raises(SystemExit) as stop:
            handler(signal.SIGTERM, None)
        assert stop.value.code == 143
        with pytest.raises(SystemExit) as stop:
            handler(2, None)
        assert stop.value.code == 130
        study._default_sigterm()
        assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    finally:
        signal.signal(signal.SIGTERM, old)


def test_run_all_of_nothing_is_nothing():
    assert study.run_all([]) == []
    assert study.run_all([], workers=2, progress=False) == []


def test_free_port_is_a_bindable_loopback_port():
    port = study._free_port()
    assert isinstance(port, int) and 1024 <= port <= 65535
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


def test_serve_command(tmp_path, monkeypatch):
    lib = tmp_path / "lib.h5"
    monkeypatch.setattr(sys, "executable", str(tmp_path / "python"))
    assert study._serve_command(lib, 8123) == [
        str(tmp_path / "python"),
        "-m",
        "server.cli",
        str(lib),
        "--host",
        "127.0.0.1",
        "--port",
        "8123",
    ]
    (tmp_path / "hopper-serve").write_text("")
    assert study._serve_command(lib, 9) == [
        str(tmp_path / "hopper-serve"),
        str(lib),
        "--host",
        "127.0.0.1",
        "--port",
        "9",
    ]


def _python(code: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-S", "-c", code], **kw)


def test_stop_service_of_an_exited_process_returns_its_code():
    proc = _python("raise SystemExit(3)")
    proc.wait()
    assert study.stop_service(proc) == 3


def test_stop_service_terminates_a_running_process():
    proc = subprocess.Popen(["sleep", "3"])
    try:
        t0 = time.monotonic()
        assert study.stop_service(proc) == -signal.SIGTERM
        assert time.monotonic() - t0 < 1.0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_stop_service_kills_a_process_that_ignores_sigterm():
    code = (
        "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
        "print('ready', flush=True); time.sleep(3)"
    )
    proc = _python(code, stdout=subprocess.PIPE)
    try:
        assert proc.stdout.readline() == b"ready\n"
        t0 = time.monotonic()
        assert study.stop_service(proc, timeout=0.2) == -signal.SIGKILL
        assert 0.2 <= time.monotonic() - t0 < 2.0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()


def test_the_service_errors_and_the_stop_timeout_default():
    # (the defaults themselves are not read by introspection: mutmut wraps every function)
    assert issubclass(study.ServiceStartError, RuntimeError)
    assert (study.STOP_TIMEOUT, study.READY_TIMEOUT) == (15.0, 30.0)


# --- spreads and aggregation ------------------------------------------------------------


def test_spread_median_quartiles_and_range():
    # five values: quartiles at positions 1, 2, 3 of the sorted list
    assert study._spread([10.0, 2.0, 4.0, 1.0, 3.0]) == {
        "n": 5,
        "median": 3.0,
        "q1": 2.0,
        "q3": 4.0,
        "min": 1.0,
        "max": 10.0,
    }
    # four values: positions 0.75, 1.5, 2.25 between sorted neighbours (linear)
    got = study._spread(iter([4, 1, 3, 2]))
    assert got == {"n": 4, "median": 2.5, "q1": 1.75, "q3": 3.25, "min": 1.0, "max": 4.0}
    assert all(type(got[k]) is float for k in ("median", "q1", "q3", "min", "max"))
    assert type(got["n"]) is int


def test_spread_leaves_out_what_is_not_a_finite_number():
    got = study._spread([math.nan, 2.0, math.inf, "", None, -math.inf, "3", 6.0])
    assert got == {"n": 2, "median": 4.0, "q1": 3.0, "q3": 5.0, "min": 2.0, "max": 6.0}
    assert study._spread([]) == {"n": 0}
    assert study._spread([math.nan, None]) == {"n": 0}
    one = study._spread([-0.5])
    assert one == {"n": 1, "median": -0.5, "q1": -0.5, "q3": -0.5, "min": -0.5, "max": -0.5}


def test_the_spread_metrics_are_the_documented_columns():
    assert study.SPREAD_METRICS == METRICS


def _study_rows():
    return [
        run_row("pd", "noise 1", seed=0, jerk_rms=3.0, peak_tau=1.0, time_td_median_s=0.001),
        run_row(
            "pd",
            "noise 1",
            seed=1,
            hops=7,
            failure="slip",
            jerk_rms=1.0,
            peak_tau=math.nan,
            time_td_median_s=0.003,
        ),
        run_row(
            "library",
            "noise 1",
            hops=12,
            jerk_rms=2.0,
            plans_library=9,
            plans_online=1,
            fallback_deadline=1,
            query_median_s=0.002,
        ),
        run_row(
            "pd", "noise 1", seed=2, hops=4, failure="slip", jerk_rms=5.0, time_td_median_s=math.inf
        ),
        run_row(
            "library",
            "noise 1",
            seed=1,
            hops=3,
            failure="leg_length",
            plans_library=2,
            plans_online=0,
            fallback_deadline=2,
            query_median_s=0.004,
        ),
        run_row(
            "pd",
            "mass +10%, noise 1",
            mismatch="mass",
            mismatch_value=0.1,
            noise_level=1.0,
            target=20,
            hops=20,
            jerk_rms=7.0,
        ),
    ]


def test_aggregate_groups_by_controller_and_condition_in_first_seen_order():
    groups = study.aggregate(_study_rows())
    assert [(g["controller"], g["condition"]) for g in groups] == [
        ("pd", "noise 1"),
        ("library", "noise 1"),
        ("pd", "mass +10%, noise 1"),
    ]
    assert all(set(g) == ENTRY_KEYS for g in groups)
    assert study.aggregate([]) == []


def test_aggregate_counts_rates_and_intervals():
    pd, lib, mass = study.aggregate(_study_rows())
    # pd at noise 1: 1 of 3 runs, 10 + 7 + 4 = 21 of 30 hops
    assert (pd["runs"], pd["successes"], pd["hops_target"], pd["hops_completed"]) == (3, 1, 30, 21)
    assert pd["success_rate"] == pytest.approx(1 / 3)
    assert pd["success_ci95"] == pytest.approx(list(wilson_roots(1, 3)), rel=1e-12)
    assert pd["hop_rate"] == pytest.approx(0.7)
    assert pd["hop_rate_ci95"] == pytest.approx(list(wilson_roots(21, 30)), rel=1e-12)
    assert pd["failures"] == {"slip": 2} and type(pd["failures"]) is dict
    assert (pd["noise_level"], pd["mismatch"], pd["mismatch_value"]) == (1.0, "none", 0.0)
    assert pd["counts"] == {}
    # the library: 12 hops of 10 count as 10, so 10 + 3 = 13 of 20
    assert (lib["runs"], lib["successes"], lib["hops_target"], lib["hops_completed"]) == (
        2,
        1,
        20,
        13,
    )
    assert lib["hop_rate"] == pytest.approx(0.65)
    assert lib["hop_rate_ci95"] == pytest.approx(list(wilson_roots(13, 20)), rel=1e-12)
    assert lib["success_ci95"] == pytest.approx([0.0945312057, 0.9054687943], abs=1e-9)
    assert lib["failures"] == {"leg_length": 1}
    assert lib["counts"] == {"plans_library": 11, "plans_online": 1, "fallback_deadline": 3}
    assert all(type(v) is int for v in lib["counts"].values())
    # the mismatch group keeps its kind and value
    assert (mass["mismatch"], mass["mismatch_value"], mass["noise_level"]) == ("mass", 0.1, 1.0)
    assert (mass["runs"], mass["successes"], mass["hops_completed"]) == (1, 1, 20)
    assert mass["success_rate"] == 1.0 and mass["success_ci95"][1] == 1.0
    assert mass["success_ci95"][0] == pytest.approx(1 / (1 + Z95**2), rel=1e-12)
    assert mass["failures"] == {}


def test_aggregate_spreads_leave_out_nan_inf_and_missing_metrics():
    pd, lib, mass = study.aggregate(_study_rows())
    assert set(pd["metrics"]) == set(METRICS)
    assert pd["metrics"]["jerk_rms"] == {
        "n": 3,
        "median": 3.0,
        "q1": 2.0,
        "q3": 4.0,
        "min": 1.0,
        "max": 5.0,
    }
    assert pd["metrics"]["peak_tau"] == {
        "n": 1,
        "median": 1.0,
        "q1": 1.0,
        "q3": 1.0,
        "min": 1.0,
        "max": 1.0,
    }
    td = pd["metrics"]["time_td_median_s"]
    assert td["n"] == 2 and td["median"] == pytest.approx(0.002)
    assert (td["q1"], td["q3"]) == (pytest.approx(0.0015), pytest.approx(0.0025))
    assert pd["metrics"]["query_median_s"] == {"n": 0}
    assert lib["metrics"]["query_median_s"]["median"] == pytest.approx(0.003)
    assert lib["metrics"]["jerk_rms"]["n"] == 1
    assert mass["metrics"]["jerk_rms"]["max"] == 7.0


def test_aggregate_counts_success_from_the_rows_success_field():
    """``success`` is the run's verdict; a run with all its hops may still have failed."""
    rows = [
        run_row("bvp", "noise 3", hops=10, success=0, failure="slip"),
        run_row("bvp", "noise 3", hops=10, success=1),
    ]
    (g,) = study.aggregate(rows)
    assert (g["successes"], g["hops_completed"], g["hop_rate"]) == (1, 20, 1.0)
    assert g["failures"] == {"slip": 1}


# --- output -----------------------------------------------------------------------------


def test_write_csv_has_the_union_of_the_columns(tmp_path):
    rows = [
        {"controller": "pd", "seed": 0, "jerk_rms": 1.5, "failure": ""},
        {"controller": "library", "seed": 1, "plans_library": 3, "jerk_rms": math.nan},
        {"controller": "bvp", "seed": 2, "extra": "x"},
    ]
    path = tmp_path / "runs.csv"
    study.write_csv(path, rows)
    text = path.read_text()
    assert text.splitlines()[0] == "controller,seed,jerk_rms,failure,plans_library,extra"
    with path.open(newline="") as f:
        back = list(csv.DictReader(f))
    assert back == [
        {
            "controller": "pd",
            "seed": "0",
            "jerk_rms": "1.5",
            "failure": "",
            "plans_library": "",
            "extra": "",
        },
        {
            "controller": "library",
            "seed": "1",
            "jerk_rms": "nan",
            "failure": "",
            "plans_library": "3",
            "extra": "",
        },
        {
            "controller": "bvp",
            "seed": "2",
            "jerk_rms": "",
            "failure": "",
            "plans_library": "",
            "extra": "x",
        },
    ]
    assert text.count("\n") == 4
    study.write_csv(path, rows[:1])  # overwritten, not appended
    assert path.read_text().count("\n") == 2


def test_plt_is_pyplot_on_agg():
    import matplotlib

    plt = study._plt()
    import matplotlib.pyplot

    assert plt is matplotlib.pyplot
    assert matplotlib.get_backend().lower() == "agg"


def _results():
    def res(c, td, lo, ttd, tlo):
        extras = {"tau_jumps_td": td, "tau_jumps_lo": lo, "times_td": ttd, "times_lo": tlo}
        return study.RunSpec(c, 1.0, 0), study.RunResult({}, {}, extras)

    return [
        res("pd", [-2.0, 1.5], [5.2, -5.1], [3e-6, 4e-6], [2e-6]),
        res("library", [0.0, 0.01], [0.04, -0.03], [0.003], [0.002, 0.0025]),
        res("bvp", [0.02], [], [], []),
    ]


def test_plot_study_writes_the_four_documented_figures(tmp_path):
    rows = [
        run_row("pd", "noise 0", noise_level=0.0),
        run_row("pd", "noise 1", hops=3, failure="slip"),
        run_row("library", "noise 1"),
        run_row("bvp", "noise 1"),
        run_row("library", "terrain ±1 cm, noise 1", mismatch="terrain", mismatch_value=0.01),
        run_row(
            "pd", "mass -10%, noise 1", mismatch="mass", mismatch_value=-0.1, hops=2, failure="slip"
        ),
    ]
    files = study.plot_study(tmp_path, study.aggregate(rows), _results())
    names = ["success_vs_noise", "success_vs_mismatch", "torque_jumps", "phase_change_time"]
    assert files == [tmp_path / f"{n}.png" for n in names]
    sizes = [png_size(f) for f in files]
    # figure sizes (inches) x PLOT_DPI = 120
    assert sizes == [(840, 480), (1080, 480), (1200, 480), (840, 480)]


def _bar_ends(image, colour: str) -> tuple[int, int, int]:
    """The column of the longest vertical run of ``colour`` and that run's top and bottom rows."""
    from matplotlib.colors import to_rgb

    mask = np.all(np.abs(image[..., :3] - np.array(to_rgb(colour))) < 0.02, axis=-1)
    col = int(np.argmax(mask.sum(axis=0)))
    rows = np.nonzero(mask[:, col])[0]
    return col, int(rows.min()), int(rows.max())


def test_the_noise_figure_draws_each_wilson_interval(tmp_path):
    """One noise level, three controllers side by side (offsets −0.05, 0, +0.05), each bar
    spanning its interval: pd's [0, 1] maps the y axis to pixel rows, which places the
    ends of the others'. Without mismatch groups there is no mismatch figure."""
    from matplotlib.image import imread

    def group(controller, rate, lo, hi):
        return {
            "controller": controller,
            "condition": "noise 1",
            "mismatch": "none",
            "noise_level": 1.0,
            "success_rate": rate,
            "success_ci95": [lo, hi],
        }

    groups = [group("library", 0.6, 0.1, 0.9), group("pd", 0.5, 0.0, 1.0)]
    groups.append(group("bvp", 0.5, 0.3, 0.7))
    extras = {"tau_jumps_td": [0.3], "tau_jumps_lo": [], "times_td": [], "times_lo": []}
    results = [(study.RunSpec("pd", 1.0, 0), study.RunResult({}, {}, extras))]
    files = study.plot_study(tmp_path, groups, results)
    assert [f.name for f in files] == [
        "success_vs_noise.png",
        "torque_jumps.png",
        "phase_change_time.png",
    ]
    assert not (tmp_path / "success_vs_mismatch.png").exists()
    assert all(f.stat().st_size > 0 and f.read_bytes()[:8] == PNG_SIGNATURE for f in files)
    image = imread(tmp_path / "success_vs_noise.png")
    # CONTROLLERS order: pd C0, bvp C1, library C2
    (c_pd, top, bottom), (c_bvp, *bvp), (c_lib, *lib) = (
        _bar_ends(image, colour) for colour in ("C0", "C1", "C2")
    )
    assert c_pd < c_bvp < c_lib and abs((c_bvp - c_pd) - (c_lib - c_bvp)) <= 1

    def row(y):
        return bottom - (bottom - top) * y

    assert bottom - top > 200
    assert bvp == [pytest.approx(row(0.7), abs=2), pytest.approx(row(0.3), abs=2)]
    assert lib == [pytest.approx(row(0.9), abs=2), pytest.approx(row(0.1), abs=2)]


def test_plot_study_of_runs_with_no_torque_jump(tmp_path):
    rows = [run_row("pd", "noise 8", noise_level=8.0, hops=0, failure="slip")]
    extras = {"tau_jumps_td": [], "tau_jumps_lo": [], "times_td": [1e-5], "times_lo": []}
    results = [(study.RunSpec("pd", 8.0, 0), study.RunResult({}, {}, extras))]
    files = study.plot_study(tmp_path, study.aggregate(rows), results)
    assert [f.name for f in files] == [
        "success_vs_noise.png",
        "torque_jumps.png",
        "phase_change_time.png",
    ]


def _table_groups():
    rows = [
        run_row("pd", "noise 1", time_td_median_s=0.0015),
        run_row("pd", "noise 1", seed=1, hops=7, failure="slip", time_td_median_s=0.0025),
        run_row(
            "bvp",
            "mass +10%, noise 1",
            mismatch="mass",
            mismatch_value=0.1,
            hops=3,
            failure="leg_length",
            time_td_median_s=0.0113,
        ),
        run_row("library", "noise 0", noise_level=0.0, time_td_median_s=math.nan),
        run_row("bvp", "noise 1", time_td_median_s=0.004),
    ]
    return study.aggregate(rows)


def test_print_table_writes_every_group_sorted_with_its_numbers(capsys):
    study._print_table(_table_groups())
    lines = capsys.readouterr().out.splitlines()
    # Wilson: 1/2 [0.0945, 0.9055]; 17/20 [0.6396, 0.9476]; 1/1 [0.2065, 1];
    # 10/10 [0.7225, 1.0000]; 0/1 [0, 0.7935]; 3/10 [0.1078, 0.6032]
    assert lines == [
        "controller condition                     runs       success (95% CI)"
        "              hops (95% CI)   TD ms failures",
        "library    noise 0                          1   1.000 [0.207, 1.000]     10/10"
        "    [0.722, 1.000]     nan ",
        "bvp        noise 1                          1   1.000 [0.207, 1.000]     10/10"
        "    [0.722, 1.000]    4.00 ",
        "pd         noise 1                          2   0.500 [0.095, 0.905]     17/20"
        "    [0.640, 0.948]    2.00 {'slip': 1}",
        "bvp        mass +10%, noise 1               1   0.000 [0.000, 0.793]      3/10"
        "    [0.108, 0.603]   11.30 {'leg_length': 1}",
    ]


def test_print_table_of_no_groups_is_the_header(capsys):
    study._print_table([])
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and out.startswith("controller ") and "failures" in out


# --- the command line -------------------------------------------------------------------


def test_the_parser_raises_one_line_usage_errors():
    p = study._parser()
    assert isinstance(p, study.OneLineParser) and p.prog == "hopper-study"
    assert p.description == (
        "``hopper-study``: Monte Carlo of the three controllers over noise and model mismatch."
    )
    with pytest.raises(study.UsageError) as err:
        p.parse_args(["--hops"])
    assert str(err.value) == "argument --hops: expected one argument"
    with pytest.raises(study.UsageError) as err:
        p.error("some message")
    assert str(err.value) == "some message"
    assert "--scheduler ADDRESS" in p.format_usage()
    assert "--workers WORKERS, -j WORKERS" in p.format_help()


def test_every_option_default():
    import os

    a = parse()
    assert a.controllers == ("pd", "bvp", "library")
    assert a.levels == (0.0, 1.0, 2.0, 3.0, 5.0)
    assert (a.seeds, a.seed_start, a.hops) == (5, 0, 50)
    assert (a.mismatch_level, a.mismatch_seeds, a.no_mismatch) == (1.0, None, False)
    assert a.library == Path("out/library/default.h5")
    assert (a.source, a.deadline, a.bvp_cost) == ("http", 0.01, "paper")
    assert a.workers == (os.cpu_count() or 1) and a.scheduler is None
    assert a.out == Path("out/study")
    assert (a.no_progress, a.no_plots) == (False, False)


def test_every_option_accepts_its_values():
    a = parse(
        *(
            "--controllers library,pd --levels 0,0.5,8 --seeds 1 --seed-start 0 --hops 1 "
            "--mismatch-level 0 --mismatch-seeds 0 --no-mismatch --library lib.h5 --source "
            "local --deadline 1e-9 --bvp-cost library -j 3 --scheduler tcp://h:1 --out o "
            "--no-progress --no-plots"
        ).split()
    )
    assert a.controllers == ("library", "pd") and a.levels == (0.0, 0.5, 8.0)
    assert (a.seeds, a.seed_start, a.hops, a.mismatch_level, a.mismatch_seeds) == (1, 0, 1, 0, 0)
    assert a.no_mismatch and a.no_progress and a.no_plots
    assert (a.library, a.out) == (Path("lib.h5"), Path("o"))
    assert (a.source, a.deadline, a.bvp_cost) == ("local", 1e-9, "library")
    assert (a.workers, a.scheduler) == (3, "tcp://h:1")
    assert parse("--workers", "2").workers == 2
    assert parse("--source", "http", "--bvp-cost", "paper").source == "http"
    assert type(parse("--seeds", "7").seeds) is int and type(parse("--hops", "7").hops) is int
    assert type(parse("--deadline", "2").deadline) is float


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--seeds", "0"], "argument --seeds: must be an integer >= 1, got '0'"),
        (["--seeds", "1.5"], "argument --seeds: must be an integer >= 1, got '1.5'"),
        (["--hops", "-3"], "argument --hops: must be an integer >= 1, got '-3'"),
        (["--seed-start", "-1"], "argument --seed-start: must be a non-negative integer, got '-1'"),
        (
            ["--mismatch-seeds", "x"],
            "argument --mismatch-seeds: must be a non-negative integer, got 'x'",
        ),
        (["--deadline", "0"], "argument --deadline: must be a number > 0, got '0'"),
        (["--deadline", "-0.01"], "argument --deadline: must be a number > 0, got '-0.01'"),
        (["--deadline", "inf"], "argument --deadline: must be a number > 0, got 'inf'"),
        (["--deadline", "nan"], "argument --deadline: must be a number > 0, got 'nan'"),
        (["--levels", "1,x"], "argument --levels: must be a comma-separated list, got '1,x'"),
        (["--levels", "1,,2"], "argument --levels: must be a comma-separated list, got '1,,2'"),
        (["--levels", "0,-1"], "argument --levels: must be finite numbers >= 0, got '0,-1'"),
        (["--levels", "inf"], "argument --levels: must be finite numbers >= 0, got 'inf'"),
        (
            ["--controllers", "pd,mpc"],
            "argument --controllers: must be among pd,bvp,library, got 'pd,mpc'",
        ),
        (["--controllers", ""], "argument --controllers: must be among pd,bvp,library, got ''"),
        (["--controllers", "PD"], "argument --controllers: must be among pd,bvp,library, got 'PD'"),
        (
            ["--source", "ftp"],
            "argument --source: invalid choice: 'ftp' (choose from 'http', 'local')",
        ),
        (
            ["--bvp-cost", "mpc"],
            "argument --bvp-cost: invalid choice: 'mpc' (choose from 'paper', 'library')",
        ),
        (["--workers", "x"], "argument --workers/-j: invalid int value: 'x'"),
        (["--mismatch-level", "x"], "argument --mismatch-level: invalid float value: 'x'"),
        (["--frobnicate"], "unrecognized arguments: --frobnicate"),
    ],
)
def test_a_bad_option_is_refused_naming_it(argv, message):
    with pytest.raises(study.UsageError) as err:
        parse(*argv)
    assert str(err.value) == message


def test_number_list():
    assert study._number_list("0,1,2.5") == (0.0, 1.0, 2.5)
    assert study._number_list(" 3 , 4") == (3.0, 4.0)
    assert study._number_list("0") == (0.0,)
    assert study._number_list("1,2", kind=int) == (1, 2)
    assert all(type(v) is int for v in study._number_list("1,2", kind=int))
    for bad in ("", "a", "1;2", "1.5,2"):
        with pytest.raises(study.argparse.ArgumentTypeError, match="comma-separated list"):
            study._number_list(bad, kind=int)
    for bad in ("-1", "1,-0.001", "nan", "1,inf", "-inf"):
        with pytest.raises(study.argparse.ArgumentTypeError) as err:
            study._number_list(bad)
        assert str(err.value) == f"must be finite numbers >= 0, got {bad!r}"


@pytest.mark.parametrize(
    ("kind", "minimum", "strict", "ok", "bad", "what"),
    [
        (int, 1, False, [("1", 1), ("12", 12)], ["0", "-1", "1.0", "x", ""], "an integer >= 1"),
        (int, 0, False, [("0", 0), ("3", 3)], ["-1", "0.5"], "a non-negative integer"),
        (int, 0, True, [("1", 1)], ["0", "-1"], "an integer > 0"),
        (int, 3, True, [("4", 4)], ["3", "2"], "an integer > 3"),
        (
            float,
            0.0,
            True,
            [("1e-300", 1e-300), ("2", 2.0)],
            ["0", "-0", "-1", "inf", "nan", "x"],
            "a number > 0",
        ),
        (
            float,
            0.0,
            False,
            [("0", 0.0), ("0.25", 0.25)],
            ["-1e-9", "inf", "-inf", "nan"],
            "a number >= 0",
        ),
        (float, 2.5, False, [("2.5", 2.5), ("3", 3.0)], ["2.4999", "-2.5"], "a number >= 2.5"),
    ],
)
def test_number_arg_at_and_beyond_its_bound(kind, minimum, strict, ok, bad, what):
    parse_number = study.number_arg(kind, minimum, strict=strict)
    for text, value in ok:
        got = parse_number(text)
        assert got == value and type(got) is kind
    for text in bad:
        with pytest.raises(study.argparse.ArgumentTypeError) as err:
            parse_number(text)
        assert str(err.value) == f"must be {what}, got {text!r}"


def test_the_module_number_types():
    assert study._positive_int("1") == 1
    assert study._nonneg_int("0") == 0
    assert study._positive_float("0.5") == 0.5
    for f, text in ((study._positive_int, "0"), (study._nonneg_int, "-1")):
        with pytest.raises(study.argparse.ArgumentTypeError):
            f(text)
    with pytest.raises(study.argparse.ArgumentTypeError, match="must be a number > 0"):
        study._positive_float("0")


def test_controllers_keep_the_given_order_once_each():
    assert study._controllers("pd") == ("pd",)
    assert study._controllers("library,pd") == ("library", "pd")
    assert study._controllers("bvp,pd,bvp") == ("bvp", "pd")
    assert study._controllers(" pd , library ") == ("pd", "library")
    assert study._controllers("pd,bvp,library") == study.CONTROLLERS
    for bad in ("pd,", "mpc", "pd bvp", ""):
        with pytest.raises(study.argparse.ArgumentTypeError) as err:
            study._controllers(bad)
        assert str(err.value) == f"must be among pd,bvp,library, got {bad!r}"


def _spec_tuple(s):
    return (s.controller, s.noise_level, s.seed, s.mismatch.kind, s.mismatch.value)


def test_plan_runs_is_the_product_in_order():
    args = parse(
        *(
            "--controllers bvp,pd --levels 0,2.5 --seeds 2 --seed-start 3 --hops 7 "
            "--mismatch-level 1.5 --mismatch-seeds 1 --library x.h5 --source local --deadline "
            "0.02 --bvp-cost library"
        ).split()
    )
    specs = study.plan_runs(args, "http://u")
    assert len(specs) == 2 * (2 * 2 + 6 * 1)
    mismatches = [
        ("mass", pytest.approx(-0.1)),
        ("mass", pytest.approx(0.1)),
        ("stiffness", pytest.approx(-0.1)),
        ("stiffness", pytest.approx(0.1)),
        ("terrain", 0.01),
        ("terrain", 0.02),
    ]
    want = []
    for c in ("bvp", "pd"):
        want += [(c, 0.0, 3, "none", 0.0), (c, 0.0, 4, "none", 0.0)]
        want += [(c, 2.5, 3, "none", 0.0), (c, 2.5, 4, "none", 0.0)]
        want += [(c, 1.5, 3, k, v) for k, v in mismatches]
    assert [_spec_tuple(s) for s in specs] == want
    for s in specs:
        assert (s.hops, s.source, s.url, s.library) == (7, "local", "http://u", "x.h5")
        assert (s.deadline, s.bvp_cost, s.keep_record) == (0.02, "library", False)
        assert isinstance(s.library, str)


def test_plan_runs_mismatch_seeds():
    # --mismatch-seeds defaults to --seeds
    specs = study.plan_runs(parse("--controllers", "pd", "--levels", "1", "--seeds", "2"), None)
    assert len(specs) == 2 + 6 * 2
    assert [s.seed for s in specs] == [0, 1] * 7
    assert [s.noise_level for s in specs] == [1.0] * 14
    assert all(s.url is None and s.source == "http" for s in specs)
    assert all(s.mismatch.kind == "none" for s in specs[:2])
    assert all(s.mismatch.kind != "none" for s in specs[2:])
    # more mismatch seeds than noise seeds
    specs = study.plan_runs(
        parse("--controllers", "pd", "--levels", "1", "--seeds", "1", "--mismatch-seeds", "3"),
        None,
    )
    assert len(specs) == 1 + 6 * 3 and [s.seed for s in specs[1:4]] == [0, 1, 2]
    # 0 mismatch seeds, or --no-mismatch whatever --mismatch-seeds says: noise runs only
    for extra in (("--mismatch-seeds", "0"), ("--no-mismatch", "--mismatch-seeds", "3")):
        specs = study.plan_runs(parse("--controllers", "pd", "--seeds", "2", *extra), None)
        assert [(s.noise_level, s.seed) for s in specs] == [
            (lvl, seed) for lvl in (0.0, 1.0, 2.0, 3.0, 5.0) for seed in (0, 1)
        ]
        assert all(s.mismatch == study.Mismatch() for s in specs)


def test_plan_runs_of_the_defaults():
    specs = study.plan_runs(parse(), "http://127.0.0.1:1")
    assert len(specs) == 3 * (5 * 5 + 6 * 5)
    assert {s.controller for s in specs} == {"pd", "bvp", "library"}
    assert all(s.hops == 50 and s.library == "out/library/default.h5" for s in specs)
    assert all(s.deadline == 0.01 and s.bvp_cost == "paper" for s in specs)


def test_plan_runs_follows_the_controllers_order():
    specs = study.plan_runs(parse("--controllers", "pd,library"), "http://127.0.0.1:1")
    n_pd = sum(s.controller == "pd" for s in specs)
    assert n_pd and all(s.controller == "pd" for s in specs[:n_pd])
    assert all(s.controller == "library" for s in specs[n_pd:])


def test_check_accepts_good_options(tmp_path):
    study._check(parse("--controllers", "pd", "--library", "/no/such.h5"))
    study._check(parse("--controllers", "pd,bvp", "--scheduler", "tcp://h:1"))  # http, no library
    study._check(parse("--scheduler", "h:8786", "--source", "local", "--library", str(TINY)))
    study._check(parse("--mismatch-level", "0", "--library", str(TINY)))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--workers", "0"], "`--workers` must be an integer >= 1, but got 0."),
        (["--workers", "-2"], "`--workers` must be an integer >= 1, but got -2."),
        (["--scheduler", "nohost", "--source", "local"], "`--scheduler` must be an address"),
        (
            ["--scheduler", "tcp://h:1", "--source", "http"],
            "`--scheduler` needs `--source local`: remote workers cannot reach the service on "
            "this machine's loopback.",
        ),
        (["--scheduler", "tcp://h:1"], "`--scheduler` needs `--source local`"),
        (["--mismatch-level", "-0.5"], "`--mismatch-level` must be a number >= 0, but got -0.5."),
        (["--mismatch-level", "nan"], "`--mismatch-level` must be a number >= 0, but got nan."),
        (["--mismatch-level", "inf"], "`--mismatch-level` must be a number >= 0, but got inf."),
        (
            ["--controllers", "library", "--library", "/no/such.h5"],
            "`--library` '/no/such.h5' is not a file; build it with `hopper-library build default "
            "--out out/library/default.h5` (or `make demo`).",
        ),
    ],
)
def test_check_refuses_naming_the_option(argv, message):
    library = [] if "--library" in argv else ["--library", str(TINY)]
    with pytest.raises(study.OptionError) as err:
        study._check(parse(*argv, *library))
    assert " ".join(str(err.value).split()).startswith(message)


def test_check_refuses_a_library_that_is_a_directory(tmp_path):
    with pytest.raises(study.OptionError, match="is not a file"):
        study._check(parse("--controllers", "bvp,library", "--library", str(tmp_path)))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--seeds", "0"], "argument --seeds: must be an integer >= 1, got '0'"),
        (["--levels", "1,x"], "argument --levels: must be a comma-separated list, got '1,x'"),
        (["--controllers", "pd,mpc"], "argument --controllers: must be among pd,bvp,library"),
        (["--workers", "0"], "`--workers` must be an integer >= 1, but got 0."),
        (["--hops", "-3"], "argument --hops: must be an integer >= 1, got '-3'"),
        (["--scheduler", "tcp://h:1", "--source", "http"], "`--scheduler` needs `--source local`"),
        (["--library", "/no/such/library.h5"], "`--library` '/no/such/library.h5' is not a file;"),
        (["--bvp-cost", "mpc"], "argument --bvp-cost: invalid choice: 'mpc'"),
        (["--mismatch-level", "-1"], "`--mismatch-level` must be a number >= 0, but got -1.0."),
    ],
)
def test_main_refuses_a_bad_option_on_one_line_with_exit_3(argv, message, tmp_path, capsys):
    out = tmp_path / "out"
    assert study.main([*argv, "--out", str(out)]) == 3
    captured = capsys.readouterr()
    err = captured.err
    assert err.startswith("hopper-study: error: " + message)
    assert err.count("\n") == 1 and err.endswith("\n") and "  " not in err
    assert captured.out == ""
    assert not out.exists()  # refused before anything is written


def test_main_exits_4_when_the_output_cannot_be_written(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    out = blocker / "study"
    argv = ["--controllers", "pd", "--out", str(out), "--no-progress"]
    assert study.main(argv) == 4
    err = capsys.readouterr().err
    assert err.startswith(f"hopper-study: cannot write the output in {out}: ")
    assert err.count("\n") == 1


def test_main_exits_4_on_a_damaged_library_before_any_run(tmp_path, capsys):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not an HDF5 file\n" * 8)
    out = tmp_path / "out"
    argv = ["--controllers", "pd,library", "--library", str(bad), "--out", str(out)]
    assert study.main(argv) == 4
    captured = capsys.readouterr()
    assert captured.err.startswith(f"hopper-study: cannot read {bad}: ")
    assert captured.err.count("\n") == 1 and "runs of" not in captured.err
    assert out.is_dir() and list(out.iterdir()) == []
