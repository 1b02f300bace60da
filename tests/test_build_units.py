"""Fast unit tests of the library build job's pieces, against expectations written out here.

- ``jobs.shards``: the snake order of small shapes listed by hand; grid and held-out shards
  of tests/data/tiny.toml (sizes, names, ids, points equal to the axis values at those
  indices); held-out midpoints (by hand), random points (inside the box, in their cells,
  sorted by the cells' snake rank, reproducible from the seed); the shard store's files
  (round trip, refusal of another spec or axis order, a damaged or foreign file treated as
  absent).
- ``jobs.solve``: the empty result, the sampling (against the trajectory's own channels),
  the solve of a shard (warm starts from the previous converged point, failures recorded
  as such: a raising problem, a time limit, the constrained outcomes).
- ``jobs.assemble``: the scatter of hand-made shard results by flat id, the cost record,
  the channel errors (against the samples), the held-out error per point and per cell
  (hand-computed maxima times the safety factor) and the fresh-point check.
- ``jobs.execute``: serial and process-pool execution, the progress bar, early refusals.
- ``jobs.options``: each option refused at and beyond its bounds, in one line naming it.

Dask is left to the slow end-to-end tests (tests/test_build_job.py): a LocalCluster takes
seconds to start.
"""

from __future__ import annotations

import json
import operator
import os
import shutil
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import jobs.execute as ex
from jobs.assemble import (
    FreshPointCheck,
    _cost_dict,
    assemble_grid,
    build_library_object,
    channel_errors,
    check_fresh_points,
    heldout_check,
)
from jobs.grid import load_spec, parse_spec
from jobs.options import (
    DASK_SCHEMES,
    OptionError,
    check_out_path,
    check_scheduler_address,
    check_workers,
)
from jobs.shards import (
    GRID,
    HELDOUT,
    ShardStore,
    ShardTask,
    WorkDirError,
    _atomic_write,
    heldout_points,
    plan_grid,
    plan_heldout,
    snake_order,
    work_dir_spec,
)
from jobs.solve import _message, empty_result, samples_of, solve_shard
from trajlib import (
    BRANCH_CODES,
    CONSTRAINED_CODES,
    CONSTRAINT_NAMES,
    ERROR_CHANNELS,
    MARGIN_NAMES,
    MESSAGE_BYTES,
    METHOD_CODES,
    RECORD_FIELDS,
    SEED_CODES,
    SolveStatus,
    StanceLookup,
    TrajlibError,
    default_rho_t,
    entry_trajectory,
    feasibility,
    solve_stance,
)

TINY = Path(__file__).parent / "data" / "tiny.toml"
GAMMA = (0.07, 0.09, 0.11)  # tiny.toml's axes
DX = (0.35, 0.45)
DL = (-2.5, -2.4)
OK = SolveStatus.CONVERGED
CH = {c: i for i, c in enumerate(ERROR_CHANNELS)}


@pytest.fixture(scope="module")
def tiny():
    return load_spec(TINY)


@pytest.fixture(scope="module")
def grid_results(tiny):
    """The tiny spec's 4 grid shards, solved by the serial executor (12 solves)."""
    return list(ex.run_shards(tiny, plan_grid(tiny)))


@pytest.fixture(scope="module")
def tiny_library(tiny, grid_results):
    """The tiny library with its real held-out check (8 more solves)."""
    held = [(t, solve_shard(tiny, t)) for t in plan_heldout(tiny)]
    return build_library_object(tiny, grid_results + held)


def _raw_tiny() -> dict:
    return tomllib.loads(TINY.read_text())


def _point(i0: int, i1: int, i2: int) -> list[float]:
    return [GAMMA[i0], DX[i1], DL[i2]]


# --- jobs.shards: order and planning ---------------------------------------------------------

SNAKES = {
    (1,): [[0]],
    (3,): [[0], [1], [2]],
    (1, 3): [[0, 0], [0, 1], [0, 2]],
    (2, 3): [[0, 0], [0, 1], [0, 2], [1, 2], [1, 1], [1, 0]],
    (3, 2): [[0, 0], [0, 1], [1, 1], [1, 0], [2, 0], [2, 1]],
    (2, 2, 2): [
        [0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0],
        [1, 1, 0], [1, 1, 1], [1, 0, 1], [1, 0, 0],
    ],
    (3, 2, 2): [
        [0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0],
        [1, 1, 0], [1, 1, 1], [1, 0, 1], [1, 0, 0],
        [2, 0, 0], [2, 0, 1], [2, 1, 1], [2, 1, 0],
    ],
}  # fmt: skip


@pytest.mark.parametrize("shape", list(SNAKES))
def test_snake_order_of_small_shapes(shape):
    order = snake_order(shape)
    assert order.tolist() == SNAKES[shape]
    assert order.shape == (int(np.prod(shape)), len(shape))


@pytest.mark.parametrize("shape", [(5,), (4, 1, 3), (3, 4, 2), (2, 3, 2, 3), (3, 3, 3)])
def test_snake_order_visits_every_point_once_through_neighbours(shape):
    order = snake_order(shape)
    n = int(np.prod(shape))
    assert order.shape == (n, len(shape))
    assert len({tuple(i) for i in order.tolist()}) == n
    assert np.all(order >= 0) and np.all(order < np.array(shape))
    assert np.all(np.abs(np.diff(order, axis=0)).sum(axis=1) == 1)
    assert order[0].tolist() == [0] * len(shape)


def test_shard_task_name():
    ids, pts = np.arange(2), np.zeros((2, 1))
    assert ShardTask(GRID, 7, ids, pts).name == "grid-000007"
    assert ShardTask(HELDOUT, 123456, ids, pts).name == "heldout-123456"
    assert ShardTask(GRID, 1234567, ids, pts).name == "grid-1234567"
    assert (GRID, HELDOUT) == ("grid", "heldout")


def test_plan_grid_of_the_tiny_spec_by_hand(tiny):
    # snake (3, 2, 2) above: flat ids 4*i0 + 2*i1 + i2, in shards of 3
    tasks = plan_grid(tiny)
    assert [t.name for t in tasks] == [f"grid-00000{i}" for i in range(4)]
    assert [t.index for t in tasks] == [0, 1, 2, 3]
    assert all(t.kind == GRID for t in tasks)
    assert [t.ids.tolist() for t in tasks] == [[0, 1, 3], [2, 6, 7], [5, 4, 8], [9, 11, 10]]
    assert all(t.ids.dtype == np.int64 for t in tasks)
    np.testing.assert_array_equal(
        tasks[0].points, [_point(0, 0, 0), _point(0, 0, 1), _point(0, 1, 1)]
    )
    np.testing.assert_array_equal(
        tasks[3].points, [_point(2, 0, 1), _point(2, 1, 1), _point(2, 1, 0)]
    )


@pytest.mark.parametrize(
    ("size", "sizes"), [(1, [1] * 12), (5, [5, 5, 2]), (11, [11, 1]), (12, [12]), (100, [12])]
)
def test_plan_grid_cuts_the_snake_into_shards(size, sizes):
    spec = load_spec(TINY, [f"library.shard_size={size}"])
    tasks = plan_grid(spec)
    assert [t.ids.size for t in tasks] == sizes
    assert [t.index for t in tasks] == list(range(len(sizes)))
    ids = np.concatenate([t.ids for t in tasks])
    assert ids.tolist() == [0, 1, 3, 2, 6, 7, 5, 4, 8, 9, 11, 10]
    points = np.concatenate([t.points for t in tasks])
    for pid, x in zip(ids, points, strict=True):
        assert x.tolist() == _point(*np.unravel_index(pid, (3, 2, 2)))


def test_heldout_points_of_the_tiny_spec(tiny):
    points, kind, cell = heldout_points(tiny)
    assert points.shape == (8, 3) and kind.shape == (8,) and cell.shape == (8, 3)
    # the two cell midpoints first, along the snake of the 2 x 1 x 1 cells
    np.testing.assert_allclose(points[:2], [[0.08, 0.4, -2.45], [0.10, 0.4, -2.45]], rtol=1e-14)
    assert kind.tolist() == [0, 0, 1, 1, 1, 1, 1, 1] and kind.dtype == np.int8
    assert cell[:2].tolist() == [[0, 0, 0], [1, 0, 0]]
    # then the 6 random points, those in cell 0 (gamma < 0.09) before those in cell 1
    assert cell[:, 0].tolist() == [0, 1, 0, 0, 0, 1, 1, 1]
    np.testing.assert_array_equal(cell[2:, 0], points[2:, 0] >= 0.09)
    assert np.all(cell[:, 1:] == 0)


# cells of gamma count=4 x dx 3 values x dl 2 values: 3 x 2 x 1, snake order by hand
CELL_SNAKE = [(0, 0, 0), (0, 1, 0), (1, 1, 0), (1, 0, 0), (2, 0, 0), (2, 1, 0)]
WIDE = ["axes.gamma.count=4", "axes.dx.values=[0.35, 0.4, 0.45]", "heldout.random_points=40"]


def test_heldout_midpoints_follow_the_snake_of_the_cells():
    spec = load_spec(TINY, WIDE)
    points, kind, cell = heldout_points(spec)
    g = np.linspace(0.07, 0.11, 4)
    assert [tuple(c) for c in cell[:6].tolist()] == CELL_SNAKE
    expected = [[0.5 * (g[a] + g[a + 1]), [0.375, 0.425][b], -2.45] for a, b, _ in CELL_SNAKE]
    np.testing.assert_allclose(points[:6], expected, rtol=1e-14)
    assert np.all(kind[:6] == 0) and np.all(kind[6:] == 1)


def test_heldout_random_points_are_seeded_in_the_box_and_sorted_by_cell():
    spec = load_spec(TINY, WIDE)
    points, kind, cell = heldout_points(spec)
    rnd, rcell = points[6:], cell[6:]
    assert rnd.shape == (40, 3)
    lo, hi = np.array([0.07, 0.35, -2.5]), np.array([0.11, 0.45, -2.4])
    raw = lo + (hi - lo) * np.random.default_rng(11).random((40, 3))  # the seed of tiny.toml
    # the same points, reordered so that the cells' snake ranks never decrease, ties in
    # the order they were drawn
    rank = {c: r for r, c in enumerate(CELL_SNAKE)}
    step = np.array([0.04 / 3, 0.05, 0.1])
    raw_cell = np.minimum(np.floor((raw - lo) / step).astype(int), [2, 1, 0])
    key = [rank[tuple(c)] for c in raw_cell.tolist()]
    expected = sorted(range(40), key=lambda i: (key[i], i))
    np.testing.assert_array_equal(rnd, raw[expected])
    np.testing.assert_array_equal(rcell, raw_cell[expected])
    assert np.all(rnd >= lo) and np.all(rnd <= hi)
    assert len({tuple(c) for c in rcell.tolist()}) >= 5  # 40 points reach most cells
    # reproducible, and another seed gives other points
    again = heldout_points(load_spec(TINY, WIDE))
    for a, b in zip(again, (points, kind, cell), strict=True):
        np.testing.assert_array_equal(a, b)
    other = heldout_points(load_spec(TINY, [*WIDE, "heldout.seed=12"]))[0]
    np.testing.assert_array_equal(other[:6], points[:6])
    assert not np.any(np.all(other[6:] == rnd, axis=1))


def test_heldout_kinds_can_be_switched_off():
    pts, kind, cell = heldout_points(load_spec(TINY, ["heldout.midpoints=false"]))
    assert pts.shape == (6, 3) and kind.tolist() == [1] * 6 and cell.shape == (6, 3)
    assert np.all(pts[:, 0] != 0.08)
    pts, kind, cell = heldout_points(load_spec(TINY, ["heldout.random_points=0"]))
    assert pts.shape == (2, 3) and kind.tolist() == [0, 0]
    assert cell.tolist() == [[0, 0, 0], [1, 0, 0]]
    none = load_spec(TINY, ["heldout.random_points=0", "heldout.midpoints=false"])
    pts, kind, cell = heldout_points(none)
    assert pts.shape == (0, 3) and kind.shape == (0,) and cell.shape == (0, 3)
    assert kind.dtype == np.int8 and cell.dtype == np.int64
    assert plan_heldout(none) == []


def test_plan_heldout_of_the_tiny_spec(tiny):
    tasks = plan_heldout(tiny)
    points, _, _ = heldout_points(tiny)
    assert [t.name for t in tasks] == ["heldout-000000", "heldout-000001", "heldout-000002"]
    assert [t.ids.tolist() for t in tasks] == [[0, 1, 2], [3, 4, 5], [6, 7]]
    assert all(t.kind == HELDOUT and t.ids.dtype == np.int64 for t in tasks)
    np.testing.assert_array_equal(np.concatenate([t.points for t in tasks]), points)


# --- jobs.shards: the shard store ------------------------------------------------------------


def _result(n: int, base: float) -> dict[str, np.ndarray]:
    r = empty_result(n, 4)
    r["status"][:] = OK
    r["duration"][:] = base + np.arange(n)
    r["flat"][:] = base
    r["message"][:] = b"done"
    return r


def test_store_writes_its_spec_and_round_trips_a_shard(tiny, tmp_path):
    work = tmp_path / "a" / "b.parts"
    store = ShardStore(work, tiny)
    meta = json.loads((work / "spec.json").read_text())
    assert meta["sha256"] == tiny.sha256 and meta["axes"] == ["gamma", "dx", "dl"]
    assert meta["spec"] == json.loads(json.dumps(tiny.to_dict()))
    assert work_dir_spec(work) == tiny.sha256
    task = plan_grid(tiny)[1]
    res = _result(3, 0.25)
    store.save(task, res)
    assert store.path(task) == work / "grid-000001.npz"
    assert sorted(p.name for p in work.iterdir()) == ["grid-000001.npz", "spec.json"]
    back = ShardStore(work, tiny).load(task)  # a new store, as a rerun makes
    assert back is not None and sorted(back) == sorted(res)
    for k, v in res.items():
        assert back[k].dtype == v.dtype
        np.testing.assert_array_equal(back[k], v)
    assert store.load(plan_grid(tiny)[0]) is None  # never saved


def test_work_dir_spec_of_a_directory_without_shards(tmp_path):
    assert work_dir_spec(tmp_path) is None


def test_store_refuses_another_spec_and_another_axis_order(tiny, tmp_path):
    ShardStore(tmp_path, tiny)
    other = load_spec(TINY, ["heldout.seed=12"])
    with pytest.raises(WorkDirError, match="another grid spec") as info:
        ShardStore(tmp_path, other)
    msg = str(info.value)
    assert tiny.sha256[:12] in msg and other.sha256[:12] in msg and "\n" not in msg
    raw = _raw_tiny()
    raw["axes"] = {k: raw["axes"][k] for k in ("dl", "gamma", "dx")}
    flipped = parse_spec(raw)
    assert flipped.sha256 == tiny.sha256 and flipped.axis_names == ("dl", "gamma", "dx")
    with pytest.raises(WorkDirError, match="axes in another order"):
        ShardStore(tmp_path, flipped)
    assert ShardStore(tmp_path, tiny).spec is tiny  # its own spec still opens it


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("{not json", "unreadable (JSONDecodeError"),
        ("[1, 2]", "unreadable (TypeError"),
        ('{"axes": []}', "unreadable (KeyError"),
        ('{"sha256": 5}', "names no spec"),
    ],
)
def test_an_unreadable_spec_file_is_a_work_dir_error(tiny, tmp_path, text, needle):
    (tmp_path / "spec.json").write_text(text)
    for call in (work_dir_spec, lambda d: ShardStore(d, tiny)):
        with pytest.raises(WorkDirError) as info:
            call(tmp_path)
        msg = str(info.value)
        assert needle in msg and "spec.json" in msg and "remove the work directory" in msg
        assert "\n" not in msg


def test_store_records_the_axis_order_only_where_it_is_missing(tiny, tmp_path):
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps({"sha256": tiny.sha256}))  # an earlier version's file
    ShardStore(tmp_path, tiny)
    assert json.loads(spec_file.read_text())["axes"] == ["gamma", "dx", "dl"]
    kept = {"sha256": tiny.sha256, "axes": ["gamma", "dx", "dl"], "marker": 1}
    spec_file.write_text(json.dumps(kept))
    ShardStore(tmp_path, tiny)
    assert json.loads(spec_file.read_text()) == kept  # not rewritten


def test_a_shard_of_another_task_or_spec_is_absent(tiny, tmp_path):
    store = ShardStore(tmp_path / "a", tiny)
    t0, t1 = plan_grid(tiny)[:2]
    store.save(t0, _result(3, 0.2))
    shutil.copy(store.path(t0), store.path(t1))  # the right name, another task's ids
    assert store.load(t1) is None
    assert store.load(ShardTask(GRID, 0, t0.ids[::-1].copy(), t0.points)) is None
    assert store.load(t0) is not None
    other = load_spec(TINY, ["heldout.seed=12"])  # another spec: another layout hash
    foreign = ShardStore(tmp_path / "b", other)
    foreign.save(t0, _result(3, 0.2))
    shutil.copy(foreign.path(t0), store.path(t0))
    assert store.load(t0) is None


def test_a_shard_file_that_is_not_npz_is_absent(tiny, tmp_path):
    store = ShardStore(tmp_path, tiny)
    task = plan_grid(tiny)[0]
    store.path(task).write_bytes(b"not a shard\n" * 10)
    assert store.load(task) is None
    store.path(task).write_bytes(b"")
    assert store.load(task) is None
    # right spec and ids, but a pickled member: never unpickled, so not a shard
    spec_bytes = np.frombuffer(tiny.layout_sha256.encode(), dtype=np.uint8)
    with open(store.path(task), "wb") as fh:
        np.savez(fh, _ids=task.ids, _spec=spec_bytes, status=np.array([{"a": 1}], dtype=object))
    assert store.load(task) is None
    with open(store.path(task), "wb") as fh:
        np.savez(fh, _ids=task.ids, _spec=spec_bytes, status=np.zeros(3, np.int8))
    assert store.load(task)["status"].tolist() == [0, 0, 0]  # the same file, no pickle


def test_a_truncated_shard_file_is_absent(tiny, tmp_path):
    store = ShardStore(tmp_path, tiny)
    task = plan_grid(tiny)[0]
    store.save(task, _result(3, 0.2))
    data = store.path(task).read_bytes()
    store.path(task).write_bytes(data[: len(data) // 2])
    assert store.load(task) is None


def test_a_damaged_shard_file_is_absent(tiny, tmp_path):
    store = ShardStore(tmp_path, tiny)
    task = plan_grid(tiny)[0]
    store.save(task, _result(3, 0.2))
    data = bytearray(store.path(task).read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside the stored `flat` member
    store.path(task).write_bytes(bytes(data))
    assert store.load(task) is None


def test_a_shard_damaged_anywhere_is_absent(tiny, tmp_path):
    """One byte flipped at a time through the zip headers and the members: never an error,
    never other data (header flips raise NotImplementedError or zlib.error inside zipfile)."""
    store = ShardStore(tmp_path, tiny)
    task = plan_grid(tiny)[0]
    store.save(task, _result(3, 0.2))
    good = store.path(task).read_bytes()
    reference = store.load(task)
    for k in range(0, len(good), 7):
        data = bytearray(good)
        data[k] ^= 0xFF
        store.path(task).write_bytes(bytes(data))
        got = store.load(task)
        if got is not None:
            assert got.keys() == reference.keys(), k
            for name in got:
                np.testing.assert_array_equal(got[name], reference[name], err_msg=f"{k} {name}")


def test_a_foreign_npz_file_is_absent(tiny, tmp_path):
    store = ShardStore(tmp_path, tiny)
    task = plan_grid(tiny)[0]
    np.savez(store.path(task), status=np.zeros(3))
    assert store.load(task) is None


def test_atomic_write_names_the_target_on_an_os_error(tmp_path):
    target = tmp_path / "missing" / "grid-000000.npz"
    with pytest.raises(FileNotFoundError) as info:
        _atomic_write(target, lambda fh: fh.write(b"x"))
    assert info.value.filename == str(target) and info.value.errno == 2
    bare = OSError("no errno")

    def fail(fh):
        raise bare

    with pytest.raises(OSError) as info:
        _atomic_write(tmp_path / "x.npz", fail)
    assert info.value is bare
    assert list(tmp_path.iterdir()) == []  # no target, no temporary


# --- jobs.solve ------------------------------------------------------------------------------


def test_empty_result_is_all_failed_entries():
    r = empty_result(3, 5)
    assert set(r) == set(RECORD_FIELDS) | {"flat", "psi"}
    assert r["flat"].shape == (3, 2, 4, 5) and np.all(np.isnan(r["flat"]))
    assert r["psi"].shape == (3, 3, 5) and np.all(np.isnan(r["psi"]))
    assert r["status"].tolist() == [SolveStatus.ERROR] * 3
    assert r["warm_from"].tolist() == [-1, -1, -1]
    assert all(r[k].shape == (3,) for k in RECORD_FIELDS)


def test_message_is_ascii_and_truncated():
    assert _message("converged") == b"converged"
    assert _message("ψ̇ too large") == b"?? too large"
    assert _message("x" * 500) == b"x" * MESSAGE_BYTES
    assert _message(ValueError("bad")) == b"bad"


def test_samples_are_the_trajectory_channels_in_normalised_time():
    # no unit mass or inertia, so m/I_b and m*I_b differ
    spec = load_spec(TINY, ["params.m=1.7", "params.I_b=0.6"])
    sol = solve_stance(spec.problem(np.array([0.09, 0.4, -2.45])), spec.solver)
    assert sol.success
    traj, T = sol.trajectory, sol.duration
    s = np.linspace(0.0, 1.0, 9)
    flat, psi = samples_of(traj, s, 0.0)
    assert flat.shape == (2, 4, 9) and psi.shape == (3, 9)
    ev = traj.evaluate(s * T)
    for k, (lname, gname) in enumerate([("l", "gamma"), ("dl", "dgamma"), ("ddl", "ddgamma")]):
        np.testing.assert_allclose(flat[0, k] / T**k, ev[lname], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(flat[1, k] / T**k, ev[gname], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(psi[0], ev["psi"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(psi[1] / T, ev["dpsi"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(psi[2] / T**2, -1.7 / 0.6 * ev["u2"], rtol=1e-9, atol=1e-9)
    assert np.max(np.abs(psi[2])) > 1e-6
    # a touchdown body rate: its drift ψ̇0·T·s and ψ̇0·T is taken out of the first two rows
    _, psi_r = samples_of(traj, s, 0.3)
    np.testing.assert_allclose(psi_r[0], psi[0] - 0.3 * T * s, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(psi_r[1], psi[1] - 0.3 * T, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(psi_r[2], psi[2])


def test_a_shard_is_solved_with_continuation(tiny, grid_results):
    task, r = grid_results[0]
    assert task.ids.tolist() == [0, 1, 3]
    assert r["status"].tolist() == [OK] * 3
    assert r["seed"].tolist() == [SEED_CODES["exact"], SEED_CODES["warm"], SEED_CODES["warm"]]
    assert r["warm_from"].tolist() == [-1, 0, 1]  # flat ids of the previous points
    assert r["method"].tolist() == [METHOD_CODES["collocation"]] * 3
    assert np.all(r["max_residual"] < tiny.solver.tol) and np.all(r["bc_residual"] < 1e-6)
    assert np.all(r["iterations"] >= 1) and np.all(r["n_nodes"] >= 2)
    assert r["branch"].tolist() == [BRANCH_CODES["primary"]] * 3
    assert np.all(r["solve_time"] > 0) and np.all(r["solve_time"] < 10)
    assert all(m.startswith(b"collocation: converged") for m in r["message"])
    assert r["constrained"].tolist() == [0, 0, 0]
    s = np.linspace(0.0, 1.0, tiny.time_samples)
    for i, x in enumerate(task.points):
        problem = tiny.problem(x)
        fresh = solve_stance(problem, tiny.solver)  # a cold start finds the same optimum
        flat, psi = samples_of(fresh.trajectory, s, problem.dpsi0)
        np.testing.assert_allclose(r["flat"][i], flat, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(r["psi"][i], psi, rtol=1e-5, atol=1e-6)
        assert r["duration"][i] == pytest.approx(fresh.duration, rel=1e-6)
        assert r["cost"][i] == pytest.approx(fresh.cost, rel=1e-5)
        stored = entry_trajectory(s, r["flat"][i], r["psi"][i], r["duration"][i], tiny.params)
        rep = feasibility(stored)
        for m in MARGIN_NAMES:
            assert r[f"margin_{m}"][i] == pytest.approx(rep.margins[m], rel=1e-9, abs=1e-12)
        assert r["feasible"][i] == int(rep.feasible) == 1


def test_a_point_that_raises_is_a_recorded_failure_and_keeps_the_warm_start():
    # dl = +0.5 m/s: an upward touchdown speed, the problem cannot be built
    spec = load_spec(TINY, ["axes.dl.values=[-2.5, -2.4, 0.5]"])
    pts = np.array([[0.07, 0.35, -2.5], [0.07, 0.35, 0.5], [0.07, 0.35, -2.4]])
    task = ShardTask(GRID, 0, np.array([10, 20, 30]), pts)
    r = solve_shard(spec, task)
    assert r["status"].tolist() == [OK, SolveStatus.ERROR, OK]
    assert r["message"][1].startswith(b"ParameterError: ") and b"touchdown.dy" in r["message"][1]
    assert np.all(np.isnan(r["flat"][1])) and np.all(np.isnan(r["psi"][1]))
    assert np.isnan(r["duration"][1]) and np.isnan(r["cost"][1]) and r["feasible"][1] == 0
    assert r["seed"][1] == 0 and r["warm_from"][1] == -1 and r["solve_time"][1] > 0
    # the third point is warm-started from the first, the last one that converged
    assert r["seed"][2] == SEED_CODES["warm"] and r["warm_from"][2] == 10
    assert np.all(np.isfinite(r["flat"][[0, 2]]))


def test_a_solve_that_fails_is_recorded_and_never_seeds_the_next_point(tiny):
    # dx = 6 m/s: the free time converges outside its window (a solution with a mesh)
    pts = np.array([[0.07, 0.35, -2.5], [0.07, 6.0, -2.5], [0.07, 0.35, -2.4]])
    r = solve_shard(tiny, ShardTask(GRID, 0, np.array([10, 20, 30]), pts))
    assert r["status"].tolist() == [OK, SolveStatus.OUTSIDE_WINDOW, OK]
    assert b"outside the window" in r["message"][1]
    assert r["duration"][1] > 0.555  # the solver's T is recorded, its samples are not
    assert np.all(np.isnan(r["flat"][1])) and np.isnan(r["cost"][1]) and r["feasible"][1] == 0
    # its warm start failed and solve_stance restarted it from the exact seed: not "warm"
    assert r["seed"][1] == SEED_CODES["exact"] and r["warm_from"][1] == -1
    # the third point is warm-started from the first, not from the failed second
    assert r["seed"][2] == SEED_CODES["warm"] and r["warm_from"][2] == 10


def test_a_solve_past_its_time_limit_is_a_recorded_failure():
    spec = load_spec(TINY, ["solver.time_limit=1e-6"])
    task = plan_grid(spec)[0]
    r = solve_shard(spec, task)
    assert r["status"].tolist() == [SolveStatus.TIMEOUT] * 3
    assert all(b"time limit" in m for m in r["message"])
    assert np.all(np.isnan(r["flat"])) and np.all(np.isnan(r["cost"]))
    assert r["warm_from"].tolist() == [-1, -1, -1] and r["feasible"].tolist() == [0, 0, 0]
    assert r["margin_friction"].tolist() == pytest.approx([np.nan] * 3, nan_ok=True)


def test_constrained_outcomes_are_recorded():
    friction = 1 << CONSTRAINT_NAMES.index("friction")
    # at mu = 0.5 the free optimum at this corner slips (margin -0.065): friction shapes it
    point = ShardTask(GRID, 0, np.array([9]), np.array([[0.11, 0.35, -2.4]]))
    r = solve_shard(load_spec(TINY, ["problem.constrained=true", "params.mu=0.5"]), point)
    assert r["status"].tolist() == [OK]
    assert r["constrained"].tolist() == [CONSTRAINED_CODES["converged"]]
    assert r["active_mask"][0] & friction and r["binding_mask"].tolist() == [0]
    assert np.all(np.isfinite(r["flat"])) and np.isfinite(r["cost"][0])
    assert r["message"][0].startswith(b"converged (IPOPT")
    assert r["margin_friction"][0] > -0.01  # the free optimum's is -0.065
    # with almost no friction no plan meets the limits
    spec = load_spec(TINY, ["problem.constrained=true", "params.mu=0.001"])
    r = solve_shard(spec, point)
    assert r["status"].tolist() == [SolveStatus.CONSTRAINED_INFEASIBLE]
    assert r["constrained"].tolist() == [CONSTRAINED_CODES["infeasible"]]
    assert r["binding_mask"][0] & friction
    assert b"friction" in r["message"][0]
    assert np.all(np.isnan(r["flat"])) and np.isnan(r["cost"][0])
    assert r["max_residual"][0] < 1e-6  # the unconstrained solve's records are kept


# --- jobs.execute ----------------------------------------------------------------------------


def _pid(item):
    return os.getpid(), item


_INIT = {"value": None}


def _set_init():
    _INIT["value"] = "initialised"


def _init_value(item):
    return _INIT["value"], item


def test_serial_execution_runs_in_this_process_in_order():
    out = list(ex.map_unordered(_pid, [3, 1, 2]))
    assert out == [(3, (os.getpid(), 3)), (1, (os.getpid(), 1)), (2, (os.getpid(), 2))]
    assert list(ex.map_unordered(operator.sub, [1, 5], shared=10)) == [(1, 9), (5, 5)]
    assert list(ex.map_unordered(_pid, [])) == []


def test_pool_execution_runs_in_worker_processes():
    out = dict(ex.map_unordered(_pid, [1, 2, 3, 4], workers=2))
    assert sorted(out) == [1, 2, 3, 4] and all(v[1] == k for k, v in out.items())
    assert os.getpid() not in {v[0] for v in out.values()}
    assert dict(ex.map_unordered(operator.sub, [1, 5], workers=2, shared=10)) == {1: 9, 5: 5}
    got = dict(ex.map_unordered(_init_value, [1, 2], workers=2, initializer=_set_init))
    assert got == {1: ("initialised", 1), 2: ("initialised", 2)}
    assert _INIT["value"] is None  # ran in the workers, not here


def test_run_shards_serially_gives_each_shards_solve(tiny, grid_results):
    tasks = plan_grid(tiny)
    assert [t.name for t, _ in grid_results] == [t.name for t in tasks]
    direct = solve_shard(tiny, tasks[3])
    task, res = grid_results[3]
    assert task.name == "grid-000003" and task.ids.tolist() == [9, 11, 10]
    for k in direct:
        if k != "solve_time":
            np.testing.assert_array_equal(res[k], direct[k], err_msg=k)


def test_run_shards_refuses_a_bad_scheduler_before_it_runs_anything(tiny):
    assert list(ex.run_shards(tiny, [])) == []
    with pytest.raises(OptionError, match="`--scheduler`"):
        ex.run_shards(tiny, plan_grid(tiny), scheduler="not a url")  # not even iterated
    with pytest.raises(OptionError):
        ex.run_shards(tiny, [], scheduler="tcp://127.0.0.1:0")


def test_progress_bar():
    assert ex.progress_bar(10, enabled=False, unit="entry", desc="x") is None
    bar = ex.progress_bar(20, enabled=True, unit="entry", desc="stance solves", initial=5)
    try:
        assert bar.total == 20 and bar.n == 5
        assert bar.unit == "entry" and bar.desc == "stance solves"
    finally:
        bar.close()


def test_dask_worker_wrapper_and_missing_extra_error():
    assert ex._in_dask_worker(operator.sub, 7, 2) == 5
    assert ex._in_dask_worker(len, "abc") == 3
    assert issubclass(ex.MissingExtraError, ImportError)
    assert issubclass(ex.MissingExtraError, TrajlibError)


# --- jobs.assemble ---------------------------------------------------------------------------


def _hand_results(spec, failed=()):
    """Hand-made grid-shard results: every value tells its flat id (d = id)."""
    N = spec.time_samples
    out = []
    for task in plan_grid(spec):
        n = task.ids.size
        r = empty_result(n, N)
        d = task.ids.astype(float)
        r["status"][:] = [SolveStatus.TIMEOUT if i in failed else OK for i in task.ids]
        r["duration"][:] = 0.2 + 1e-3 * d
        r["cost"][:] = 10.0 + d
        r["warm_from"][:] = task.ids - 1
        r["iterations"][:] = task.ids + 100
        r["message"][:] = [f"entry {i}".encode() for i in task.ids]
        r["feasible"][:] = 1
        r["flat"][:] = d[:, None, None, None] + np.arange(N) / N
        r["psi"][:] = -d[:, None, None]
        for m in MARGIN_NAMES:
            r[f"margin_{m}"][:] = 1.0
        out.append((task, r))
    return out


def test_assemble_places_results_by_flat_id(tiny):
    results = _hand_results(tiny, failed={7})
    held = [(t, _result(t.ids.size, 99.0)) for t in plan_heldout(tiny)]  # ignored here
    lib = assemble_grid(tiny, held + results[::-1])
    lib.check()  # shapes, fields, NaN exactly at failures
    ids = np.arange(12).reshape(3, 2, 2)
    assert lib.shape == (3, 2, 2) and lib.records["status"].shape == (3, 2, 2)
    conv = ids != 7
    np.testing.assert_array_equal(lib.converged, conv)
    np.testing.assert_array_equal(lib.records["cost"], 10.0 + ids)
    np.testing.assert_array_equal(lib.records["iterations"], ids + 100)
    np.testing.assert_array_equal(lib.records["warm_from"], ids - 1)
    assert lib.records["message"][1, 1, 1] == b"entry 7"
    np.testing.assert_array_equal(lib.records["duration"], 0.2 + 1e-3 * ids)  # as reported
    np.testing.assert_array_equal(lib.duration, np.where(conv, 0.2 + 1e-3 * ids, np.nan))
    N = tiny.time_samples
    assert lib.flat.shape == (3, 2, 2, 2, 4, N) and lib.psi.shape == (3, 2, 2, 3, N)
    assert lib.flat[2, 1, 0, 1, 3, 0] == 10.0 and lib.flat[0, 0, 1, 0, 0, 1] == 1.0 + 1 / N
    assert lib.psi[2, 0, 1, 2, 4] == -9.0
    assert np.all(np.isnan(lib.flat[1, 1, 1])) and np.all(np.isnan(lib.psi[1, 1, 1]))
    np.testing.assert_array_equal(lib.s, np.linspace(0, 1, N))
    assert [a.name for a in lib.axes] == ["gamma", "dx", "dl"]
    np.testing.assert_allclose(lib.axes[0].values, GAMMA, rtol=1e-15)
    assert lib.axes[1].values.tolist() == list(DX) and lib.axes[2].units == "m/s"
    assert lib.axes[0].description == tiny.axes[0].description != ""
    assert lib.params == tiny.params and lib.convention == "consistent"
    assert lib.constants == {"gait_apex": 0.8, "gait_dx": 0.4}
    assert lib.grid_spec == tiny.to_dict() and lib.heldout is None
    assert lib.cost == _cost_dict(tiny) and lib.cost["free_time"] is True


def test_assemble_refuses_missing_and_duplicated_points(tiny):
    results = _hand_results(tiny)
    with pytest.raises(ValueError, match=r"grid points \[9, 10, 11\] have \[0, 0, 0\] results"):
        assemble_grid(tiny, results[:3])
    with pytest.raises(ValueError, match=r"grid points \[0, 1, 3\] have \[2, 2, 2\] results"):
        assemble_grid(tiny, results + results[:1])


def test_cost_record_names_the_time_cost_in_force(tiny):
    d = _cost_dict(tiny)
    assert d["free_time"] is True
    assert d["rho_t_effective"] == default_rho_t(tiny.params, tiny.cost) > 0
    assert d["rho_u"] == 1e4 and d["rho_t"] is None and d["w_l"] == 1.0
    d = _cost_dict(load_spec(TINY, ["cost.rho_t=5.5"]))
    assert d["free_time"] is True and d["rho_t_effective"] == 5.5
    for fixed in (["constants.T=0.25"], ["axes.T.units='s'", "axes.T.values=[0.24, 0.27]"]):
        d = _cost_dict(load_spec(TINY, fixed))
        assert d["free_time"] is False and d["rho_t_effective"] == 0.0


def test_channel_errors_against_the_samples(tiny, grid_results):
    r = grid_results[0][1]
    s = np.linspace(0.0, 1.0, tiny.time_samples)
    a = entry_trajectory(s, r["flat"][0], r["psi"][0], r["duration"][0], tiny.params)
    b = entry_trajectory(s, r["flat"][2], r["psi"][2], r["duration"][2], tiny.params)
    e = channel_errors(a, b, s)
    assert e.shape == (len(ERROR_CHANNELS),) and ERROR_CHANNELS[-1] == "T"
    fa, fb, Ta, Tb = r["flat"][0], r["flat"][2], r["duration"][0], r["duration"][2]
    pa, pb = r["psi"][0], r["psi"][2]
    expected = {
        "l": np.max(np.abs(fa[0, 0] - fb[0, 0])),
        "dl": np.max(np.abs(fa[0, 1] / Ta - fb[0, 1] / Tb)),
        "ddl": np.max(np.abs(fa[0, 2] / Ta**2 - fb[0, 2] / Tb**2)),
        "gamma": np.max(np.abs(fa[1, 0] - fb[1, 0])),
        "dgamma": np.max(np.abs(fa[1, 1] / Ta - fb[1, 1] / Tb)),
        "psi": np.max(np.abs(pa[0] - pb[0])),
        "dpsi": np.max(np.abs(pa[1] / Ta - pb[1] / Tb)),
        "T": abs(Ta - Tb),
    }
    for c, v in expected.items():
        assert v > 0 and e[CH[c]] == pytest.approx(v, rel=1e-8), c
    assert np.all(np.isfinite(e)) and np.all(e > 0)
    np.testing.assert_allclose(channel_errors(a, a, s), 0.0, atol=1e-12)
    np.testing.assert_allclose(channel_errors(b, a, s), e, rtol=1e-12)


# Per held-out point of the tiny spec (cells [0, 1, 0, 0, 0, 1, 1, 1]): the offset added
# to the interpolated leg length and to the interpolated duration. Point 4 is a failure.
L_SHIFT = [1e-4, 2e-4, 7e-4, 3e-4, 9e-4, 5e-4, 8e-4, 4e-4]
T_SHIFT = [3e-5, 1e-5, 2e-5, 6e-5, 9e-5, 4e-5, 2e-5, 5e-5]
FAILED = 4


def _heldout_results(spec, lib):
    """Held-out results: the library's own interpolation, shifted by L_SHIFT and T_SHIFT."""
    points, _, _ = heldout_points(spec)
    look = StanceLookup(lib)
    out = []
    for task in plan_heldout(spec):
        r = empty_result(task.ids.size, spec.time_samples)
        for j, i in enumerate(task.ids):
            interp = look.trajectories(points[i : i + 1])[0]
            flat, psi = samples_of(interp, lib.s, 0.0)
            flat[0, 0] += L_SHIFT[i]
            r["flat"][j], r["psi"][j] = flat, psi
            r["duration"][j] = interp.duration + T_SHIFT[i]
            r["status"][j] = SolveStatus.TIMEOUT if i == FAILED else OK  # finite data anyway
            r["solve_time"][j] = 100.0 + i
        out.append((task, r))
    return out


def test_heldout_error_per_point_and_per_cell(grid_results):
    spec = load_spec(TINY, ["heldout.safety_factor=3.0"])
    lib = assemble_grid(spec, grid_results)
    held = _heldout_results(spec, lib)
    h = heldout_check(spec, lib, grid_results + held)  # grid results are skipped
    points, kind, cell = heldout_points(spec)
    np.testing.assert_array_equal(h.points, points)
    np.testing.assert_array_equal(h.kind, kind)
    assert h.cell.dtype == np.int32 and h.cell.tolist() == cell.tolist()
    assert h.status.tolist() == [0, 0, 0, 0, SolveStatus.TIMEOUT, 0, 0, 0]
    assert h.solve_time.tolist() == [100.0 + i for i in range(8)]
    assert h.safety_factor == 3.0 and h.seed == 11
    assert h.error.shape == (8, len(ERROR_CHANNELS))
    assert np.all(np.isnan(h.error[FAILED]))
    ok = [i for i in range(8) if i != FAILED]
    np.testing.assert_allclose(h.error[ok, CH["l"]], np.array(L_SHIFT)[ok], rtol=1e-9)
    np.testing.assert_allclose(h.error[ok, CH["T"]], np.array(T_SHIFT)[ok], rtol=1e-9)
    assert np.all(h.error[ok, CH["gamma"]] < 1e-12)
    # cell 0: points 0, 2, 3 (not the failed 4); cell 1: points 1, 5, 6, 7
    assert h.cell_error.shape == (2, 1, 1, len(ERROR_CHANNELS))
    assert h.cell_error[0, 0, 0, CH["l"]] == pytest.approx(3.0 * 7e-4, rel=1e-9)
    assert h.cell_error[1, 0, 0, CH["l"]] == pytest.approx(3.0 * 8e-4, rel=1e-9)
    assert h.cell_error[0, 0, 0, CH["T"]] == pytest.approx(3.0 * 6e-5, rel=1e-9)
    assert h.cell_error[1, 0, 0, CH["T"]] == pytest.approx(3.0 * 5e-5, rel=1e-9)
    for c, members in ((0, [0, 2, 3]), (1, [1, 5, 6, 7])):
        np.testing.assert_allclose(
            h.cell_error[c, 0, 0], 3.0 * np.max(h.error[members], axis=0), rtol=1e-12
        )


def test_heldout_points_in_an_unconverged_cell_are_not_compared(grid_results):
    spec = load_spec(TINY, ["heldout.safety_factor=3.0"])
    good = assemble_grid(spec, grid_results)
    held = _heldout_results(spec, good)
    # corner (0, 0, 0) failed: cell 0 has no usable corners set, cell 1 is untouched
    broken = []
    for task, r in grid_results:
        r = {k: v.copy() for k, v in r.items()}
        r["status"][task.ids == 0] = SolveStatus.TIMEOUT
        broken.append((task, r))
    lib = assemble_grid(spec, broken)
    assert np.all(np.isnan(lib.flat[0, 0, 0])) and np.isnan(lib.duration[0, 0, 0])
    h = heldout_check(spec, lib, held)
    assert np.all(np.isnan(h.error[[0, 2, 3, 4]]))
    assert np.all(np.isnan(h.cell_error[0]))
    assert h.cell_error[1, 0, 0, CH["l"]] == pytest.approx(3.0 * 8e-4, rel=1e-9)
    assert h.status.tolist() == [0, 0, 0, 0, SolveStatus.TIMEOUT, 0, 0, 0]


def test_heldout_check_without_heldout_results(grid_results):
    spec = load_spec(TINY)
    lib = assemble_grid(spec, grid_results)
    h = heldout_check(spec, lib, grid_results)  # no held-out shard has finished
    assert h.status.tolist() == [SolveStatus.ERROR] * 8
    assert np.all(np.isnan(h.error)) and np.all(np.isnan(h.cell_error))
    none = load_spec(TINY, ["heldout.random_points=0", "heldout.midpoints=false"])
    h = heldout_check(none, assemble_grid(none, grid_results), grid_results)
    assert h.points.shape == (0, 3) and h.error.shape == (0, len(ERROR_CHANNELS))
    assert np.all(np.isnan(h.cell_error)) and h.cell_error.shape == (2, 1, 1, 13)


def test_build_library_object_attaches_the_heldout_check(tiny, tiny_library, grid_results):
    lib = tiny_library
    assert lib.heldout is not None and lib.converged.all()
    np.testing.assert_array_equal(lib.duration, assemble_grid(tiny, grid_results).duration)
    assert lib.heldout.status.tolist() == [0] * 8
    assert np.all(np.isfinite(lib.heldout.cell_error)) and np.all(lib.heldout.cell_error > 0)
    assert np.all(lib.heldout.error[:, CH["T"]] < 1e-2)


def test_fresh_points_against_the_estimate(tiny, tiny_library):
    chk = check_fresh_points(tiny, tiny_library, 4, seed=3)
    assert chk.tested == 4 and chk.skipped == 0 and chk.ratios.shape == (4,)
    assert chk.covered == int(np.sum(chk.ratios <= 1.0))
    assert np.all(chk.ratios > 0) and chk.max_ratio == chk.ratios.max()
    # the same check from a spec that lists the axes in another order
    raw = _raw_tiny()
    raw["axes"] = dict(reversed(list(raw["axes"].items())))
    flipped = check_fresh_points(parse_spec(raw), tiny_library, 4, seed=3)
    np.testing.assert_allclose(flipped.ratios, chk.ratios, rtol=1e-6)
    # each ratio is the largest error / estimate of a direct solve at the seeded points
    look = StanceLookup(tiny_library)
    lo, hi = np.array([0.07, 0.35, -2.5]), np.array([0.11, 0.45, -2.4])
    s = tiny_library.s
    for x, ratio in zip(
        lo + (hi - lo) * np.random.default_rng(3).random((4, 3)), chk.ratios, strict=True
    ):
        sol = solve_stance(tiny.problem(x), tiny.solver)
        flat, psi = samples_of(sol.trajectory, s, 0.0)
        direct = entry_trajectory(s, flat, psi, sol.duration, tiny.params)
        err = channel_errors(look.trajectories(x)[0], direct, s)
        est = np.array(list(look.error_estimate(x)[0].values()))
        assert ratio == pytest.approx(np.max(err / est), rel=1e-6)
    other = check_fresh_points(tiny, tiny_library, 4, seed=4)
    assert not np.allclose(other.ratios, chk.ratios)
    with pytest.raises(ValueError, match="are not the library's"):
        check_fresh_points(
            load_spec(TINY, ["axes.dl=false", "constants.dl=-2.45"]), tiny_library, 1
        )


def test_fresh_points_in_unusable_cells_are_skipped(tiny, tiny_library):
    # no estimate in cell 1 (gamma >= 0.09): its points are skipped, cell 0's tested
    ce = tiny_library.heldout.cell_error.copy()
    ce[1] = np.nan
    lib = replace(tiny_library, heldout=replace(tiny_library.heldout, cell_error=ce))
    chk = check_fresh_points(tiny, lib, 6, seed=3)
    lo, hi = np.array([0.07, 0.35, -2.5]), np.array([0.11, 0.45, -2.4])
    x = lo + (hi - lo) * np.random.default_rng(3).random((6, 3))
    in_cell_0 = int(np.sum(x[:, 0] < 0.09))
    assert 0 < in_cell_0 < 6
    assert chk.tested == in_cell_0 and chk.skipped == 6 - in_cell_0
    assert chk.ratios.shape == (in_cell_0,)


def test_a_fresh_point_is_covered_only_if_every_channel_is(tiny, tiny_library):
    chk = check_fresh_points(tiny, tiny_library, 4, seed=3)
    assert chk.covered >= 1
    # an estimate of the duration no error meets, the other channels as before
    ce = tiny_library.heldout.cell_error.copy()
    ce[..., CH["T"]] = 1e-12
    lib = replace(tiny_library, heldout=replace(tiny_library.heldout, cell_error=ce))
    tight = check_fresh_points(tiny, lib, 4, seed=3)
    assert tight.tested == 4 and tight.covered == 0 and np.all(tight.ratios > 1e3)


def test_fresh_point_check_max_ratio():
    assert FreshPointCheck(2, 1, 0, np.array([0.5, 2.0])).max_ratio == 2.0
    assert np.isnan(FreshPointCheck(0, 0, 3, np.array([])).max_ratio)


# --- jobs.options ----------------------------------------------------------------------------


@pytest.mark.parametrize("out", ["", "   ", "/", ".", "..", "lib/", "a/.."])
def test_out_path_that_names_no_file_is_refused(out):
    with pytest.raises(OptionError) as info:
        check_out_path(out)
    assert str(info.value) == f"`--out` must name a file, but got {out!r}."


def test_out_path_that_is_a_directory_is_refused(tmp_path):
    with pytest.raises(OptionError, match=r"^`--out` must name a file, but .* is a directory\.$"):
        check_out_path(str(tmp_path))
    assert check_out_path(tmp_path / "lib.h5") == tmp_path / "lib.h5"
    assert check_out_path("lib.h5") == Path("lib.h5")
    assert check_out_path(b"x/lib.h5") == Path("x/lib.h5")
    assert check_out_path(".lib") == Path(".lib")


@pytest.mark.parametrize("bad", [0, -1, -100, True, False, 1.0, 2.5, "2", None])
def test_workers_below_one_or_not_an_integer_are_refused(bad):
    with pytest.raises(OptionError) as info:
        check_workers(bad)
    assert str(info.value) == f"`--workers` must be an integer >= 1, but got {bad!r}."


def test_workers_at_and_above_one_are_taken():
    assert check_workers(1) == 1 and check_workers(2) == 2 and check_workers(64) == 64


GOOD_ADDRESSES = [
    "127.0.0.1:8786",
    "localhost:1",
    "host:65535",
    "scheduler-0.example.org:8786",
    "[::1]:8786",
    "tcp://[fe80::1]:8786",
    "a:8786",
    *(f"{s}://10.0.0.2:8786" for s in DASK_SCHEMES),
]
BAD_ADDRESSES = [
    "",
    " ",
    "tcp://host:8786 ",
    "tcp://ho st:8786",
    "not a url",
    "host:0",
    "host:65536",
    "host:99999",
    "host:-1",
    "host",
    "tcp://host",
    "tcp://host:",
    "tcp://host:abc",
    "tcp://:8786",
    "inproc://host:8786",
    "http://host:8786",
    "udp://host:8786",
    "tcp://user@host:8786",
    "tcp://user:pw@host:8786",
    "tcp://host:8786/path",
    "tcp://host:8786/",
    "tcp://host:8786?x=1",
    "tcp://host:8786#frag",
    "tcp://-host:8786",
    "tcp://host-:8786",
    "tcp://ho_st:8786",
    "tcp://[v1.fe]:8786",  # an IPvFuture literal, which urlsplit lets through
    "[fe80::1]",
    "tcp://[fe80::1]:0",
    None,
    8786,
    b"tcp://host:8786",
]


@pytest.mark.parametrize("address", GOOD_ADDRESSES)
def test_scheduler_addresses_that_are_taken(address):
    assert check_scheduler_address(address) == address


@pytest.mark.parametrize("address", BAD_ADDRESSES)
def test_scheduler_addresses_that_are_refused(address):
    with pytest.raises(OptionError) as info:
        check_scheduler_address(address)
    msg = str(info.value)
    assert msg.startswith("`--scheduler` must be an address SCHEME://HOST:PORT or HOST:PORT")
    assert "tcp, tls, ws, wss, ucx" in msg and "PORT 1..65535" in msg
    assert msg.endswith(f"but got {address!r}.") and "\n" not in msg


# Malformed brackets: urlsplit raises its own ValueError (Python >= 3.11.4 also checks
# that a bracketed host is an IP address), and drops text after the closing bracket; both
# were let through (a traceback and exit 1, or accepted) before they became usage errors.
MALFORMED_BRACKETS = [
    "tcp://[::1:8786",
    "tcp://[host]:8786",
    "[1.2.3.4]:8786",
    "tcp://[::1]x:8786",
]


@pytest.mark.parametrize("address", MALFORMED_BRACKETS)
def test_scheduler_addresses_with_malformed_brackets_are_refused(address):
    with pytest.raises(OptionError, match="`--scheduler` must be"):
        check_scheduler_address(address)


def test_option_error_is_a_value_error():
    assert issubclass(OptionError, ValueError) and issubclass(OptionError, TrajlibError)
    assert DASK_SCHEMES == ("tcp", "tls", "ws", "wss", "ucx")


# --- what the first mutation run of jobs.shards left ------------------------------------


def test_store_refusals_in_full(tiny, tmp_path):
    ShardStore(tmp_path, tiny)
    other = load_spec(TINY, ["heldout.seed=12"])
    with pytest.raises(WorkDirError) as info:
        ShardStore(tmp_path, other)
    assert str(info.value) == (
        f"work directory {str(tmp_path)!r} holds shards of another grid spec "
        f"(sha256 {tiny.sha256[:12]}, this one {other.sha256[:12]}); remove it or use --restart."
    )
    raw = _raw_tiny()
    raw["axes"] = {k: raw["axes"][k] for k in ("dl", "gamma", "dx")}
    with pytest.raises(WorkDirError) as info:
        ShardStore(tmp_path, parse_spec(raw))
    assert str(info.value) == (
        f"work directory {str(tmp_path)!r} holds shards of this grid spec with its axes in "
        "another order (['gamma', 'dx', 'dl'], this one ['dl', 'gamma', 'dx']); a shard's flat "
        "indices mean other points there. Remove it or use --restart."
    )
    (tmp_path / "spec.json").write_text("{not json")
    with pytest.raises(WorkDirError) as info:
        ShardStore(tmp_path, tiny)
    assert str(info.value).startswith(f"{str(tmp_path / 'spec.json')!r} is unreadable (")
    assert str(info.value).endswith("); remove the work directory.")


def test_store_spec_file_is_sorted_json_indented_by_one(tiny, tmp_path):
    ShardStore(tmp_path, tiny)
    text = (tmp_path / "spec.json").read_text()
    assert text == json.dumps(json.loads(text), indent=1, sort_keys=True)


def test_an_axis_order_that_is_not_a_list_counts_as_not_recorded(tiny, tmp_path):
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps({"sha256": tiny.sha256, "axes": "gamma,dx,dl"}))
    ShardStore(tmp_path, tiny)  # not refused as another order; recorded again
    assert json.loads(spec_file.read_text())["axes"] == ["gamma", "dx", "dl"]


def test_a_shard_with_only_one_of_its_marks_is_absent(tiny, tmp_path):
    store = ShardStore(tmp_path, tiny)
    task = plan_grid(tiny)[0]
    spec_bytes = np.frombuffer(tiny.layout_sha256.encode(), dtype=np.uint8)
    np.savez(store.path(task), _spec=spec_bytes, status=np.zeros(3, np.int8))
    assert store.load(task) is None
    np.savez(store.path(task), _ids=task.ids, status=np.zeros(3, np.int8))
    assert store.load(task) is None


def test_a_shard_whose_spec_mark_is_not_utf8_is_absent(tiny, tmp_path):
    store = ShardStore(tmp_path, tiny)
    task = plan_grid(tiny)[0]
    mark = np.frombuffer(b"\xff\xfe" + tiny.layout_sha256.encode()[2:], dtype=np.uint8)
    np.savez(store.path(task), _ids=task.ids, _spec=mark, status=np.zeros(3, np.int8))
    assert store.load(task) is None


def test_atomic_write_keeps_the_reason_of_an_os_error(tmp_path):
    target = tmp_path / "missing" / "grid-000000.npz"
    with pytest.raises(FileNotFoundError) as info:
        _atomic_write(target, lambda fh: fh.write(b"x"))
    assert info.value.strerror == "No such file or directory"
    assert str(info.value) == f"[Errno 2] No such file or directory: {str(target)!r}"
