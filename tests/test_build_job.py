"""The library build job: determinism across executors, SIGKILL + resume, failures, accuracy."""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

import jobs.allocator
from jobs.assemble import DEFAULT_FRESH_SEED, check_fresh_points
from jobs.build_library import EXIT_INVALID, EXIT_LIBRARY, EXIT_OK, EXIT_SPEC, build, main
from jobs.execute import map_unordered
from jobs.grid import GridSpecError, load_spec, parse_spec
from jobs.shards import plan_grid, plan_heldout, snake_order
from trajlib import SolveStatus
from trajlib.library import (
    METHOD_CODES,
    SEED_CODES,
    data_digests,
    read_library,
    validate_library,
)
from trajlib.library.lookup import InfeasibleCellError, StanceLookup, UnconvergedCellError

DATA = Path(__file__).parent / "data"
TINY = DATA / "tiny.toml"
REPO = Path(__file__).resolve().parents[1]
# A few more points than `tiny`, so that a run lasts long enough to be killed mid-way.
KILL_OVERRIDES = ["axes.gamma.count=5", "axes.dx.values=[0.35, 0.4, 0.45]", "library.shard_size=2"]
FRESH_POINTS = 30  # fresh random points for the coverage check
FRESH_SEED = DEFAULT_FRESH_SEED
TIGHT_FRICTION = 0.5  # params.mu at which some tiny-grid entries slip (margins 0.22..0.74 at 0.8)
COVERAGE_REQUIRED = 0.95
POLL_INTERVAL = 0.005  # s


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "jobs.build_library", *args]


def _build_tiny(out: Path, *overrides: str, workers: int = 1, force: bool = False) -> int:
    """``hopper-library build`` of the tiny spec in-process, with ``--set`` overrides."""
    args = ["build", str(TINY), "--out", str(out), "-j", str(workers), "--no-progress"]
    args += ["--force"] if force else []
    return main([*args, *(a for o in overrides for a in ("--set", o))])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted serial build of the tiny spec."""
    out = tmp_path_factory.mktemp("ref") / "tiny.h5"
    rep = build(load_spec(TINY), out, workers=1)
    assert rep.solved == 20 and rep.resumed_shards == 0
    return read_library(out)


def test_snake_order_visits_every_point_once_through_neighbours():
    order = snake_order((3, 4, 2))
    assert len({tuple(i) for i in order}) == 24
    steps = np.abs(np.diff(order, axis=0))
    assert np.all(steps.sum(axis=1) == 1)


def test_serial_build_records(reference):
    r = reference.records
    assert reference.converged.all()
    assert np.all(r["max_residual"] < 1e-6)
    spec = load_spec(TINY)
    warm = r["seed"] == SEED_CODES["warm"]
    # warm_from names a neighbour exactly when the warm start itself produced the entry.
    np.testing.assert_array_equal(r["warm_from"] >= 0, warm)
    assert np.all(r["method"] == METHOD_CODES["collocation"])
    for task in plan_grid(spec):
        first, *rest = task.ids
        # The first point of each shard has no predecessor: the exact closed-form seed.
        assert r["seed"].flat[first] == SEED_CODES["exact"] and r["warm_from"].flat[first] == -1
        for prev, pid in zip(task.ids[:-1], rest, strict=True):
            if warm.flat[pid]:
                # Warm from the previous point in the shard (all converge), a grid neighbour.
                assert r["warm_from"].flat[pid] == prev
                step = np.subtract(
                    np.unravel_index(pid, spec.shape), np.unravel_index(prev, spec.shape)
                )
                assert np.abs(step).sum() == 1
    assert warm.sum() >= 6  # continuation does its job on most of the 8 non-first points
    assert reference.heldout is not None and np.all(reference.heldout.status == 0)
    assert np.all(np.isfinite(reference.heldout.cell_error))


def test_local_parallel_is_bit_identical_to_serial(reference, tmp_path):
    out = tmp_path / "par.h5"
    build(load_spec(TINY), out, workers=2)
    assert data_digests(read_library(out)) == data_digests(reference)


def test_dask_local_cluster_is_bit_identical_to_serial(reference, tmp_path):
    distributed = pytest.importorskip("distributed")
    out = tmp_path / "dask.h5"
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        proc = subprocess.run(
            _cli(
                "build",
                str(TINY),
                "--out",
                str(out),
                "--scheduler",
                cluster.scheduler_address,
                "--no-progress",
            ),
            cwd=REPO,
            env=_env(),
            capture_output=True,
            text=True,
            timeout=180,
        )
        # Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536 (20 % slower
        # solves); every task relaxes it before it runs.
        probe = functools.partial(getattr, jobs.allocator)
        relaxed = dict(map_unordered(probe, ["_relaxed"] * 4, scheduler=cluster.scheduler_address))
    assert proc.returncode == EXIT_OK, proc.stderr
    assert data_digests(read_library(out)) == data_digests(reference)
    assert relaxed == {"_relaxed": True}


@pytest.mark.parametrize(
    ("env", "expected"), [({"MALLOC_TRIM_THRESHOLD_": "65536"}, "True"), ({}, "False")]
)
def test_malloc_trim_is_relaxed_only_where_dask_set_it(env, expected):
    base = {k: v for k, v in _env().items() if k != "MALLOC_TRIM_THRESHOLD_"}
    code = "from jobs.allocator import relax_malloc_trim as r; print(r(), r())"
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=base | env, capture_output=True, text=True
    )
    assert proc.stdout.split() == [expected, expected], proc.stderr


def test_sigkill_then_resume_is_bit_identical(tmp_path):
    spec = load_spec(TINY, KILL_OVERRIDES)
    n_shards = len(plan_grid(spec)) + len(plan_heldout(spec))
    ref_out = tmp_path / "ref" / "lib.h5"
    build(spec, ref_out, workers=1)
    reference = read_library(ref_out)

    out = tmp_path / "run" / "lib.h5"
    out.parent.mkdir()
    parts = out.with_name(out.name + ".parts")
    overrides = [a for o in KILL_OVERRIDES for a in ("--set", o)]
    cmd = _cli("build", str(TINY), *overrides, "--out", str(out), "--workers", "2", "--no-progress")
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        env=_env(),
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        while not (parts.exists() and any(parts.glob("*.npz"))):
            assert not out.exists(), "a file appeared at the output path before the run finished"
            assert proc.poll() is None, "the job ended before it could be killed"
            assert time.monotonic() < deadline
            time.sleep(POLL_INTERVAL)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    done = len(list(parts.glob("*.npz")))
    assert 1 <= done < n_shards, f"kill landed after {done} of {n_shards} shards"
    assert not out.exists()

    resumed = subprocess.run(cmd, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=180)
    assert resumed.returncode == EXIT_OK, resumed.stderr
    assert f"{done} shards resumed" in resumed.stdout
    # a shard temporary the kill left mid-write is swept when that shard is published
    assert not list(tmp_path.rglob("*.tmp-*"))
    lib = read_library(out)
    assert data_digests(lib) == data_digests(reference)
    assert not parts.exists()
    # Every point exactly once: the scatter refuses duplicates and gaps, and ids are unique.
    assert lib.converged.sum() == np.prod(spec.shape)


def test_resume_skips_finished_shards(reference, tmp_path):
    spec = load_spec(TINY)
    out = tmp_path / "lib.h5"
    first = build(spec, out, workers=1, keep_parts=True)
    again = build(spec, out, workers=1, force=True)
    assert first.solved == 20
    assert again.solved == 0 and again.resumed_shards == len(plan_grid(spec)) + len(
        plan_heldout(spec)
    )
    assert build(spec, out, workers=1).up_to_date
    # Assembled entirely from the first run's shard files, it equals an independent build.
    assert data_digests(read_library(out)) == data_digests(reference)


def test_solve_that_raises_is_a_recorded_failure(tmp_path):
    # dl = +0.5 m/s makes the vertical touchdown speed positive: the problem cannot be built.
    out = tmp_path / "raise.h5"
    code = _build_tiny(out, "axes.dl.values=[-2.5, -2.4, 0.5]")
    assert code == EXIT_INVALID  # published, but only 8 of 12 entries converged
    lib = read_library(out)
    status, msg = lib.records["status"], lib.records["message"]
    assert np.all(status[:, :, 2] == SolveStatus.ERROR)
    assert all(b"touchdown.dy" in m for m in msg[:, :, 2].ravel())
    assert np.all(status[:, :, :2] == SolveStatus.CONVERGED)
    assert np.all(np.isnan(lib.flat[:, :, 2])) and np.all(np.isnan(lib.duration[:, :, 2]))
    look = StanceLookup(lib)
    with pytest.raises(UnconvergedCellError):
        look.query({"gamma": 0.08, "dx": 0.4, "dl": 0.0})
    assert look.query({"gamma": 0.08, "dx": 0.4, "dl": -2.45}).trajectory.duration > 0
    rep = validate_library(out)
    assert not rep.ok and "converged" in rep.problems[0]


def test_solve_past_its_time_limit_is_a_recorded_failure(tmp_path):
    out = tmp_path / "timeout.h5"
    # Nothing converges: published for inspection only with --force.
    code = _build_tiny(out, "solver.time_limit=1e-6", workers=2, force=True)
    assert code == EXIT_INVALID
    lib = read_library(out)
    assert np.all(lib.records["status"] == SolveStatus.TIMEOUT)
    assert all(b"time limit" in m for m in lib.records["message"].ravel())
    assert np.all(np.isnan(lib.flat))
    assert main(["validate", str(out)]) == EXIT_INVALID


def test_heldout_estimate_covers_fresh_random_points(reference):
    chk = check_fresh_points(parse_spec(reference.grid_spec), reference, FRESH_POINTS, FRESH_SEED)
    assert chk.tested == FRESH_POINTS and chk.skipped == 0
    assert chk.covered / chk.tested >= COVERAGE_REQUIRED, (
        f"covered {chk.covered}/{chk.tested}, ratios {np.round(chk.ratios, 2)}"
    )
    # The estimate is not vacuous: the errors are within a factor ~20 of it.
    assert np.median(chk.ratios) > 0.05


def test_validate_command_and_spec_errors(reference, tmp_path):
    good = tmp_path / "good.h5"
    from trajlib.library import write_library

    write_library(good, reference)
    assert main(["validate", str(good)]) == EXIT_OK
    assert main(["validate", str(tmp_path / "missing.h5")]) == EXIT_LIBRARY
    (tmp_path / "text.h5").write_text("not a library\n")
    assert main(["validate", str(tmp_path / "text.h5")]) == EXIT_LIBRARY
    assert (
        main(["build", str(TINY), "--out", str(tmp_path / "x.h5"), "--set", "cost.rho_uu=1"])
        == EXIT_SPEC
    )
    assert (
        main(
            ["build", str(TINY), "--out", str(tmp_path / "x.h5"), "--set", "axes.gamma.units='deg'"]
        )
        == EXIT_SPEC
    )
    with pytest.raises(GridSpecError, match="exactly one of `dl` and `dy`"):
        load_spec(TINY, ["constants.dy=-2.4"])
    with pytest.raises(GridSpecError, match="rho_t"):
        load_spec(TINY, ["cost.rho_u=0", "cost.rho_t=0"])
    assert not (tmp_path / "x.h5").exists()


def test_build_that_converges_nothing_exits_invalid(tmp_path, capsys):
    # A time limit no solve can meet: no entry converges.
    out = tmp_path / "none.h5"
    code = _build_tiny(out, "solver.time_limit=1e-6")
    err = capsys.readouterr().err
    assert code == EXIT_INVALID
    assert "none of the 12 entries converged" in err and "not published" in err
    assert len(err.strip().splitlines()) == 1, err
    assert not out.exists()
    # --force publishes it for inspection, from the kept shards, and validation fails.
    code = _build_tiny(out, "solver.time_limit=1e-6", force=True)
    std, err = capsys.readouterr()
    assert code == EXIT_INVALID and "solved 0 " in std
    assert "only 0 of 12 entries converged" in err and "fails validation" in err
    assert out.exists() and not read_library(out).converged.any()


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("axes.gamma.start=abc", "axes.gamma.start"),
        ("axes.gamma.stop=true", "axes.gamma.stop"),
        ("axes.gamma.count=-1", "axes.gamma.count"),
        ("axes.gamma.count=2.5", "axes.gamma.count"),
        ("solver.max_nodes=abc", "solver.max_nodes"),
        ("params.m=abc", "params.m"),
        ("heldout.seed=-1", "heldout.seed"),
        ("heldout.midpoints=abc", "heldout.midpoints"),
        ("heldout.random_points=6.9", "heldout.random_points"),
        ("heldout.safety_factor=0.5", "heldout.safety_factor"),
        ("constants.gait_apex=abc", "constants.gait_apex"),
    ],
)
def test_bad_cli_input_is_a_one_line_spec_error(tmp_path, capsys, override, field):
    out = tmp_path / "x.h5"
    code = main(["build", str(TINY), "--out", str(out), "--no-progress", "--set", override])
    err = capsys.readouterr().err
    assert code == EXIT_SPEC
    assert f"`{field}`" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_lookup_flags_and_refuses_infeasible_cells(reference, tmp_path):
    # Friction does not enter the stance dynamics, only its feasibility check: the same
    # trajectories, some of which now need more friction than the ground offers.
    out = tmp_path / "slippery.h5"
    build(load_spec(TINY, [f"params.mu={TIGHT_FRICTION}"]), out, workers=1)
    lib = read_library(out)
    assert lib.converged.all()
    infeasible = np.argwhere(lib.records["feasible"] == 0)
    assert infeasible.size, "expected some entries to fail the friction margin"
    corner = tuple(int(i) for i in infeasible[0])
    cell = tuple(min(i, n - 2) for i, n in zip(corner, lib.shape, strict=True))
    centre = {
        a.name: float(a.values[c : c + 2].mean()) for a, c in zip(lib.axes, cell, strict=True)
    }
    r = StanceLookup(lib).query(centre)
    assert r.cell == cell and r.feasible is False
    assert r.margins["friction"] == pytest.approx(
        lib.records["margin_friction"][tuple(slice(c, c + 2) for c in cell)].min()
    )
    assert r.margins["friction"] < 0 and r.margins["normal_force"] > 0
    with pytest.raises(InfeasibleCellError, match="friction"):
        StanceLookup(lib, require_feasible=True).query(centre)
    # The well-gripped tiny library: every cell feasible, and require_feasible answers.
    ok = StanceLookup(reference, require_feasible=True).query(centre)
    assert ok.feasible is True and min(ok.margins.values()) >= 0


def test_fixed_time_axis_and_attitude_targets_reach_the_library(tmp_path):
    """A `T` axis gives fixed-time entries; `problem.attitude` solves the 16-ODE problem.

    Every entry must last exactly its axis value, end at the attitude target, and match a
    fresh solve of the same problem.
    """
    from jobs.solve import samples_of
    from trajlib import solve_stance

    raw = tomllib.loads(TINY.read_text())
    raw["problem"]["attitude"] = True
    raw["axes"] = {
        "gamma": {"units": "rad", "values": [0.08, 0.095]},
        "T": {"units": "s", "values": [0.24, 0.27]},
    }
    raw["constants"].update(dx=0.4, dl=-2.45, psi_T=0.005)
    raw["heldout"].update(midpoints=False, random_points=0)
    spec = parse_spec(raw)
    out = tmp_path / "fixed.h5"
    build(spec, out, workers=1)
    lib = read_library(out)
    assert lib.converged.all()
    assert np.all(lib.records["method"] == METHOD_CODES["solve_bvp"])  # the 16-ODE path
    t_axis = [a for a in lib.axes if a.name == "T"][0]
    k = [a.name for a in lib.axes].index("T")
    np.testing.assert_allclose(
        lib.duration, np.take(t_axis.values, np.indices(lib.duration.shape)[k]), rtol=0, atol=1e-12
    )
    # /entries/psi row 0 is ψ − ψ0 − ψ̇0·T·s: at s = 1 it is the target (ψ̇0 = 0 here)
    np.testing.assert_allclose(lib.psi[..., 0, -1], 0.005, atol=1e-6)
    idx = (1,) * lib.duration.ndim
    point = np.array([a.values[i] for a, i in zip(lib.axes, idx, strict=True)])
    problem = spec.problem(point)
    fresh = solve_stance(problem, spec.solver)
    assert fresh.success
    flat, psi = samples_of(fresh.trajectory, lib.s, problem.dpsi0)
    np.testing.assert_allclose(lib.flat[idx], flat, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(lib.psi[idx], psi, rtol=1e-6, atol=1e-8)
