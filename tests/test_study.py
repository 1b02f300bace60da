"""hopper-study: the Wilson interval, the terrain steps, a CI smoke study through HTTP."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from library_runs import default_library

import trajlib as tl
from jobs import study
from trajlib.sim import PDController, SimConfig, Terrain, simulate

SMOKE_SEEDS = 5
SMOKE_HOPS = 10  # 5 runs x 10 hops = 50 hops of the library controller


@pytest.mark.parametrize(
    ("k", "n", "low", "high"),
    [  # Wilson 95 % intervals, as tabulated by Newcombe, Stat. Med. 17 (1998) 857, Table II
        (81, 263, 0.2553, 0.3662),
        (15, 148, 0.0624, 0.1605),
        (0, 20, 0.0, 0.1611),
        (1, 29, 0.0061, 0.1718),
    ],
)
def test_wilson_interval_matches_newcombes_table(k, n, low, high):
    p, lo, hi = study.wilson(k, n)
    assert p == k / n
    assert lo == pytest.approx(low, abs=1e-4) and hi == pytest.approx(high, abs=1e-4)


def test_flat_terrain_is_the_old_simulator_bit_for_bit():
    a = simulate(PDController(), config=SimConfig(hops=2))
    b = simulate(PDController(), config=SimConfig(hops=2, terrain=Terrain((0.05,), (0.0, 0.0))))
    assert np.array_equal(a.state, b.state) and np.array_equal(a.u, b.u)


def test_a_step_up_is_met_at_its_height():
    """On ground raised by h the foot lands at h, and the liftoff height is h + l cos γ."""
    h = 0.02
    rec = simulate(PDController(), config=SimConfig(hops=2, terrain=Terrain((0.05,), (0.0, h))))
    p = tl.HopperParams()
    for e in rec.events_of("touchdown"):
        x, y, gamma = e["state"][0], e["state"][1], e["state"][4]
        foot = x + p.l0 * math.sin(gamma)
        assert foot > 0.05
        assert y - p.l0 * math.cos(gamma) == pytest.approx(h, abs=1e-9)
    ch = rec.channels()
    for e in rec.events_of("liftoff"):
        before = e["row"] - 1  # the last stance row, at the located event
        l, g = rec.state[before, 0], rec.state[before, 1]
        assert rec.state[e["row"], 1] == pytest.approx(h + l * math.cos(g), abs=1e-12)
        # the record's height is absolute in stance too
        assert ch["y"][before] == pytest.approx(h + l * math.cos(g), abs=1e-12)


def test_terrain_steps_and_mismatch_are_validated():
    t = study.Mismatch("terrain", 0.01).terrain(seed=3)
    inner = set(t.heights[1:-1])
    assert inner <= {-0.01, 0.01} and len(inner) == 2 and t.heights[0] == t.heights[-1] == 0.0
    assert np.allclose(np.diff(t.edges), study.TERRAIN_SEGMENT)
    assert study.Mismatch("mass", 0.1).plant(tl.HopperParams()).m == pytest.approx(1.1)
    with pytest.raises(tl.ParameterError):
        Terrain((0.2, 0.1), (0.0, 0.0, 0.0))
    with pytest.raises(tl.ParameterError):
        study.Mismatch("wind", 1.0)


@pytest.mark.parametrize(
    "argv",
    [
        ["--seeds", "0"],
        ["--levels", "1,x"],
        ["--controllers", "pd,mpc"],
        ["--workers", "0"],
        ["--hops", "-3"],
        ["--scheduler", "tcp://h:1", "--source", "http"],
        ["--library", "/no/such/library.h5"],
        ["--bvp-cost", "mpc"],
    ],
)
def test_bad_options_are_one_line_and_exit_3(argv, tmp_path, capsys):
    assert study.main([*argv, "--out", str(tmp_path)]) == study.EXIT_USAGE
    err = capsys.readouterr().err.strip()
    assert err.startswith("hopper-study: error:") and "\n" not in err


def test_the_bvp_controller_solves_the_paper_or_the_library_cost():
    path, _ = default_library()
    lib = tl.read_library(path)
    rho_u = lib.grid_spec["cost"]["rho_u"]
    assert rho_u > 0  # the default library's effort weight, which the paper's cost lacks
    nominal = tl.HopperParams()
    spec = study.RunSpec("bvp", 0.0, 0, hops=1, library=str(path))
    assert study._bvp_controller(spec, nominal).cfg.cost == tl.StanceCost()
    spec = study.RunSpec("bvp", 0.0, 0, hops=1, library=str(path), bvp_cost="library")
    cfg = study._bvp_controller(spec, nominal).cfg
    assert cfg.cost.rho_u == rho_u and cfg.convention == lib.convention
    assert cfg.solver == tl.SolverOptions(**lib.grid_spec["solver"])
    with pytest.raises(ValueError, match="bvp_cost"):
        study._bvp_controller(study.RunSpec("bvp", 0.0, 0, bvp_cost="mpc"), nominal)


def test_smoke_study_through_http(tmp_path):
    """The CI smoke study: 50 hops of the library controller over HTTP (the PD's jumps
    against the library's are asserted in tests/test_library_controller.py)."""
    path, _ = default_library()
    out = tmp_path / "study"
    argv = [
        "--controllers",
        "library",
        "--levels",
        "1",
        "--seeds",
        str(SMOKE_SEEDS),
        "--hops",
        str(SMOKE_HOPS),
        "--no-mismatch",
        "--library",
        str(path),
        "--workers",
        "2",
        "--out",
        str(out),
        "--no-progress",
    ]
    assert study.main(argv) == study.EXIT_OK
    with (out / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == SMOKE_SEEDS
    lib_rows = [r for r in rows if r["controller"] == "library"]
    assert sum(int(r["hops"]) for r in lib_rows) == SMOKE_SEEDS * SMOKE_HOPS
    # every touchdown's plan came from the served library or, counted, from a fallback
    for r in lib_rows:
        plans = sum(int(r[f"plans_{s}"]) for s in ("library", "online", "pd"))
        falls = sum(
            int(v)
            for k, v in r.items()
            if k.startswith("fallback_") and k != "fallback_online_failed"
        )
        assert int(r["plans_online"]) + int(r["plans_pd"]) == falls
        assert plans >= int(r["hops"])
        assert 0 < float(r["query_median_s"]) < study.DEFAULT_DEADLINE
    report = json.loads((out / "study.json").read_text())
    groups = {g["controller"]: g for g in report["groups"]}
    g = groups["library"]
    assert g["runs"] == SMOKE_SEEDS and g["hops_target"] == SMOKE_SEEDS * SMOKE_HOPS
    p, lo, hi = study.wilson(g["successes"], g["runs"])
    assert g["success_ci95"] == [lo, hi] and lo <= p <= hi
    for name in ("success_vs_noise", "torque_jumps", "phase_change_time"):
        assert (out / f"{name}.png").stat().st_size > 0
    # every liftoff of a served plan starts at τ ≈ 0: its jumps are far below τ_max
    jumps = np.abs([v for r in report["runs"] for v in r["extras"]["tau_jumps_lo"]])
    assert jumps.size >= SMOKE_SEEDS * SMOKE_HOPS
    assert np.median(jumps) < 1e-2 * tl.HopperParams().tau_max
