"""The library controller: in-process and through a real hopper-serve over HTTP (issue 11).

Every run is a real simulation; the service is a real subprocess on a loopback port, and
"stopped mid-run" is a real SIGTERM to it.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest
from library_runs import CRITERIA_HOPS, default_library

import trajlib as tl
from jobs.demo import DGAMMA_JUMP_MAX, PAPER_JERK_RATIO, RMS_MARGIN, TAU_JUMP_RATIO, criteria
from jobs.study import RunSpec, run_all, serve, service_client, source_errors, stop_service
from trajlib.sim import (
    BVPController,
    LibraryController,
    LibraryControllerConfig,
    SimConfig,
    apex_state,
    simulate,
)
from trajlib.sim.controllers.library_controller import FALLBACK_CAUSES, PLAN_SOURCES

NOISY_SEEDS = (0, 1, 2)  # the issue's seeds at noise level 1


@pytest.fixture(scope="module")
def library():
    path, info = default_library()
    lib = tl.read_library(path)
    return path, lib, tl.StanceLookup(lib)


@pytest.fixture(scope="module")
def service(library):
    with serve(library[0]) as (url, proc):
        yield url, proc


def _controller(library, source, **options):
    _, lib, _ = library
    cfg = LibraryControllerConfig.from_library(lib, **options)
    gait = tl.GaitTarget(dx=lib.constants["gait_dx"], apex=lib.constants["gait_apex"])
    errors = source_errors() if not isinstance(source, tl.StanceLookup) else None
    return LibraryController(source, lib.params, gait, cfg, source_errors=errors)


def test_through_http_is_the_in_process_run_bit_for_bit(library, service):
    """The client's answers are the lookup's, so the runs are the same to the last bit."""
    local = _controller(library, library[2])
    rec_local = simulate(local, config=SimConfig(hops=3))
    with contextlib.ExitStack() as stack:
        # deadline 1 s: a slow answer must not turn into an online solve here
        client = service_client(service[0], 1.0, stack)
        remote = _controller(library, client, deadline=1.0)
        rec_http = simulate(remote, config=SimConfig(hops=3))
    assert rec_local.hops == rec_http.hops == 3
    assert remote.sources["library"] == local.sources["library"] == 3
    assert np.array_equal(rec_local.state, rec_http.state)
    assert np.array_equal(rec_local.u, rec_http.u)
    # the latency of each query is recorded with its touchdown
    tds = rec_http.events_of("touchdown")
    assert all(0 < e["source_time"] < 1.0 and e["plan_source"] == 0 for e in tds)


def test_issue_criteria_in_one_run_through_http(library, service):
    """Issue 11's smoothness criteria, library (HTTP) against PD and BVP, same seeds.

    Runs of CRITERIA_HOPS hops (the documented numbers, 20 hops, come from `make demo`).
    The BVP controller solves the library's own problem (``bvp_cost="library"``), as in
    `make demo`: against the paper's pure-jerk BVP the library's in-phase RMS jerk is
    higher by its effort weight's share (1.058 noise-free; docs/simulator.md).
    """
    conds = [(0.0, 0)] + [(1.0, s) for s in NOISY_SEEDS]
    common = {
        "hops": CRITERIA_HOPS,
        "library": str(library[0]),
        "deadline": 0.05,
        "bvp_cost": "library",
    }
    specs = [RunSpec("library", lv, s, source="http", url=service[0], **common) for lv, s in conds]
    specs += [RunSpec(c, lv, s, **common) for c in ("pd", "bvp") for lv, s in conds]
    results = run_all(specs, workers=2)
    assert all(r.row["success"] for _, r in results)
    got = {(c["name"], c["condition"]): c for c in criteria(results)}
    for level, seed in conds:
        cond = f"noise {level:g}, seed {seed}"
        tau = got[("|Δτ| at liftoff, PD / library", cond)]
        assert tau["measured"] >= TAU_JUMP_RATIO, tau
        rms = got[("in-phase RMS jerk, library / BVP", cond)]
        assert rms["measured"] <= RMS_MARGIN, rms
    dg = got[("|Δγ̇| at touchdown (rad/s)", "noise 0, seed 0")]
    assert dg["measured"] <= DGAMMA_JUMP_MAX
    paper = got[("paper's jerk at touchdown, PD / library", "noise 0, seed 0")]
    assert paper["measured"] >= PAPER_JERK_RATIO
    # the PD's liftoff jump is its swing saturating at τ_max: an independent physical bound
    pd_rows = [r.row for s, r in results if s.controller == "pd"]
    assert all(4.0 < r["tau_jump_lo_max"] <= 2 * tl.HopperParams().tau_max for r in pd_rows)


def test_service_stopped_mid_run_falls_back_and_keeps_hopping(library):
    hops, stop_after = 6, 2
    with contextlib.ExitStack() as stack:
        url, proc = stack.enter_context(serve(library[0]))
        client = service_client(url, 0.05, stack)
        ctl = _controller(library, client, deadline=0.05)
        hook = ctl.on_touchdown
        seen = []

        def touchdown(obs):
            if len(seen) == stop_after:
                assert stop_service(proc) == 0  # SIGTERM: a clean exit
            seen.append(obs.t)
            return hook(obs)

        ctl.on_touchdown = touchdown
        rec = simulate(ctl, config=SimConfig(hops=hops))
    assert rec.failure is None and rec.hops == hops
    tds = rec.events_of("touchdown")
    after = len(tds) - stop_after
    assert ctl.fallbacks["unreachable"] == after > 0
    assert ctl.sources == {"library": stop_after, "online": after}
    assert [e["plan_source"] for e in tds] == [0] * stop_after + [1] * after
    summary = rec.meta["controller"]
    assert summary["fallbacks"]["unreachable"] == after
    assert summary["plan_sources"] == {"library": stop_after, "online": after, "pd": 0}


def test_a_missed_deadline_is_an_online_solve(library):
    """An in-process answer (~1 ms) misses a 1 ns deadline: every plan is solved online."""
    ctl = _controller(library, library[2], deadline=1e-9)
    rec = simulate(ctl, config=SimConfig(hops=2))
    n = len(rec.events_of("touchdown"))
    assert rec.failure is None and n == 2
    assert ctl.fallbacks["deadline"] == n and ctl.sources["online"] == n
    assert all(e["fallback"] == 1 for e in rec.events_of("touchdown"))


def test_outside_the_grid_then_a_failed_solve_gives_the_pd(library):
    """Fast landings outside the grid, and a solver with no time: the PD flies the stance."""
    solver = tl.SolverOptions(time_limit=1e-6)
    ctl = _controller(library, library[2], solver=solver)
    start = apex_state(0.8, 0.7, tl.nominal_touchdown(library[1].params).gamma)
    rec = simulate(ctl, config=SimConfig(hops=3), initial=start)
    tds = rec.events_of("touchdown")
    pd = [e for e in tds if e["plan_source"] == PLAN_SOURCES.index("pd")]
    assert pd, "the first landing at 0.7 m/s lies outside the grid's dx <= 0.5 m/s"
    assert ctl.fallbacks["online_failed"] == len(pd) == ctl.sources["pd"]
    assert ctl.fallbacks["outside_grid"] + ctl.fallbacks["infeasible"] >= len(pd)
    assert all(e["fallback"] == 1 and math.isnan(e["plan_feasible"]) for e in pd)
    # the PD's thrust acted in those stances: the leg force left the passive spring's
    ch = rec.channels()
    i = pd[0]["row"]
    assert np.any(np.abs(ch["F_act"][i : i + 2000]) > 1.0)


def test_liftoff_shift_search_is_the_bvp_controllers(library):
    """Both controllers use one δ search (LiftoffShiftPlanner): same δ at the same touchdown."""
    rec = simulate(BVPController(), config=SimConfig(hops=2))
    lib_rec = simulate(_controller(library, library[2]), config=SimConfig(hops=2))
    a = [e["liftoff_shift"] for e in rec.events_of("touchdown")]
    b = [e["liftoff_shift"] for e in lib_rec.events_of("touchdown")]
    # the first touchdown is the same state for both (same start, no noise)
    assert a[0] == b[0] and a[0] != 0.0


def test_bad_source_errors_are_refused(library):
    with pytest.raises(tl.ParameterError):
        LibraryController(library[2], source_errors={KeyError: "no-such-cause"})
    assert set(FALLBACK_CAUSES) >= {"unreachable", "deadline", "online_failed"}
