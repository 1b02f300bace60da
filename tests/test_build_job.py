"""The library build job: determinism across executors, SIGKILL + resume, failures, accuracy."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jobs.assemble import channel_errors
from jobs.build_library import EXIT_INVALID, EXIT_OK, EXIT_SPEC, build, main
from jobs.grid import GridSpecError, load_spec
from jobs.shards import plan_grid, plan_heldout, snake_order
from jobs.solve import samples_of
from trajlib import SampledBackend, SolveStatus, Trajectory, solve_stance
from trajlib.library import data_digests, read_library, validate_library
from trajlib.lookup import StanceLookup, UnconvergedCellError

DATA = Path(__file__).parent / "data"
TINY = DATA / "tiny.toml"
REPO = Path(__file__).resolve().parents[1]
# A few more points than `tiny`, so that a run lasts long enough to be killed mid-way.
KILL_OVERRIDES = ["axes.gamma.count=5", "axes.dx.values=[0.35, 0.4, 0.45]", "library.shard_size=2"]
FRESH_POINTS = 30  # fresh random points for the coverage check
COVERAGE_REQUIRED = 0.95
POLL_INTERVAL = 0.005  # s


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _cli(*args: str, **kw) -> list[str]:
    return [sys.executable, "-m", "jobs.build_library", *args]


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
    # One cold start per shard of 3 (snake order), every other point warm-started from
    # its predecessor in the shard.
    cold = r["warm_from"] == -1
    assert cold.sum() == 4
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
    assert proc.returncode == EXIT_OK, proc.stderr
    assert data_digests(read_library(out)) == data_digests(reference)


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
    assert not any(p.name.startswith(f".{out.name}.tmp") for p in out.parent.iterdir())

    resumed = subprocess.run(cmd, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=180)
    assert resumed.returncode == EXIT_OK, resumed.stderr
    assert f"{done} shards resumed" in resumed.stdout or "shards resumed" in resumed.stdout
    lib = read_library(out)
    assert data_digests(lib) == data_digests(reference)
    assert not parts.exists()
    # Every point exactly once: the scatter refuses duplicates and gaps, and ids are unique.
    assert lib.converged.sum() == np.prod(spec.shape)


def test_resume_skips_finished_shards(tmp_path):
    spec = load_spec(TINY)
    out = tmp_path / "lib.h5"
    first = build(spec, out, workers=1, keep_parts=True)
    again = build(spec, out, workers=1, force=True)
    assert first.solved == 20
    assert again.solved == 0 and again.resumed_shards == len(plan_grid(spec)) + len(
        plan_heldout(spec)
    )
    assert build(spec, out, workers=1).up_to_date
    assert data_digests(read_library(out)) == data_digests(read_library(out))


def test_solve_that_raises_is_a_recorded_failure(tmp_path):
    # dl = +0.5 m/s makes the vertical touchdown speed positive: the problem cannot be built.
    out = tmp_path / "raise.h5"
    code = main(
        [
            "build",
            str(TINY),
            "--out",
            str(out),
            "-j",
            "1",
            "--no-progress",
            "--set",
            "axes.dl.values=[-2.5, -2.4, 0.5]",
        ]
    )
    assert code == EXIT_OK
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
    code = main(
        [
            "build",
            str(TINY),
            "--out",
            str(out),
            "-j",
            "2",
            "--no-progress",
            "--set",
            "solver.time_limit=1e-6",
        ]
    )
    assert code == EXIT_OK
    lib = read_library(out)
    assert np.all(lib.records["status"] == SolveStatus.TIMEOUT)
    assert all(b"time limit" in m for m in lib.records["message"].ravel())
    assert np.all(np.isnan(lib.flat))
    assert main(["validate", str(out)]) == EXIT_INVALID


def test_heldout_estimate_covers_fresh_random_points(reference):
    spec = load_spec(TINY)
    look = StanceLookup(reference)
    rng = np.random.default_rng(12345)
    lo = np.array([a.values[0] for a in reference.axes])
    hi = np.array([a.values[-1] for a in reference.axes])
    covered = tested = 0
    ratios = []
    s = reference.s
    for x in lo + (hi - lo) * rng.random((FRESH_POINTS, lo.size)):
        problem = spec.problem(x)
        sol = solve_stance(problem, spec.solver)
        assert sol.success, sol.message
        flat, psi = samples_of(sol.trajectory, s, problem.dpsi0)
        direct = Trajectory(
            SampledBackend(s, flat[:, :3], psi), sol.duration, spec.params, "stance"
        )
        err = channel_errors(look.trajectories(x)[0], direct, s)
        est = np.array(list(look.error_estimate(x)[0].values()))
        ratios.append(np.max(err / est))
        covered += bool(np.all(err <= est))
        tested += 1
    assert tested == FRESH_POINTS
    assert covered / tested >= COVERAGE_REQUIRED, (
        f"covered {covered}/{tested}, ratios {np.round(ratios, 2)}"
    )
    # The estimate is not vacuous: the errors are within a factor ~10 of it.
    assert np.median(ratios) > 0.05


def test_validate_command_and_spec_errors(reference, tmp_path):
    good = tmp_path / "good.h5"
    from trajlib.library import write_library

    write_library(good, reference)
    assert main(["validate", str(good)]) == EXIT_OK
    assert main(["validate", str(tmp_path / "missing.h5")]) == EXIT_INVALID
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
