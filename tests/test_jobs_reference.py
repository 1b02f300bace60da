"""Reference tests of the library build's jobs: the assembly, the solve wrapper, the execution,
the options and the allocator trim, against values written out here.

What is checked against what:

- ``jobs.assemble.assemble_grid``: hand-made shard results on a 2 x 3 x 2 grid whose every
  value encodes its flat id (C order, ``6 i0 + 2 i1 + i2``, written out), so each array of
  the library is compared with a formula; the refusal message in full with more than ten
  missing or duplicated points (only the first ten named).
- ``jobs.assemble.heldout_check``: a real 12-entry library of a hopper with no unit
  parameter and a touchdown body rate ψ̇0 = 0.7 rad/s; held-out "solves" made from the
  library's own interpolation with known offsets δl, δψ and δT, so that the error is known
  in closed form: |δl| in ``l``, |δT| in ``T`` and δψ + ψ̇0·δT in ``psi`` (the drift ψ̇0·T·s
  is taken out with the interpolant's T and put back with the solve's); per cell the
  safety factor times the largest of its points.
- ``jobs.assemble.check_fresh_points``: the fresh points drawn from
  ``default_rng(seed)`` over the box written out, with the default seed 12345; an error
  exactly at its estimate (covered) and one ulp above it (not); the skipped points (no valid
  problem, a failed solve, a failed cell) counted one each; a constrained library's fresh
  point solved with the path limits, as the build solves its entries (tests/data's 1.2.0
  file, at a point where friction binds).
- ``jobs.solve``: the boundary values of the stored samples against the contact kinematics
  (l = l0, γ = ±γ_td, l̇ = dl, l γ̇ = −(ẋ cos γ + ẏ sin γ), ẏ at liftoff from the apex) and
  ψ − ψ̇0·T·s = 0, dψ/ds − ψ̇0·T = 0 at touchdown; the non-finite-samples path; a constrained
  solve past its time limit; a failed unconstrained solve never constrained; a shard whose
  ids and points differ in number.
- ``jobs.execute``: the progress bar's defaults and its missing-tqdm notice; a process pool
  of three workers on a two-core machine (a three-party barrier), its shutdown (workers
  gone, queued tasks cancelled on an early close); one Dask run on an in-process
  ``LocalCluster`` (task keys, impure tasks, a retried task, the scattered argument, no
  default client left behind, the malloc relaxation in the worker, the shard key of
  ``run_shards``); the missing-extra error.
- ``jobs.allocator``: glibc's ``mallopt`` parameter numbers and values of <malloc.h>
  (M_MMAP_THRESHOLD = −3 → 32 MiB, M_TRIM_THRESHOLD = −1 → 64 MiB), through a stand-in C
  library that records its calls, and once through the real one.
- ``jobs.options``: every refusal in full, a scheduler address with a second closing
  bracket (urlsplit reads the port after the last one), the ports 1 and 65535 and one
  beyond each.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import jobs.allocator as alloc
import jobs.execute as ex
import jobs.solve as solve_mod
from jobs.assemble import (
    DEFAULT_FRESH_SEED,
    _cost_dict,
    assemble_grid,
    build_library_object,
    channel_errors,
    check_fresh_points,
    heldout_check,
)
from jobs.grid import load_spec, parse_spec
from jobs.options import OptionError, check_out_path, check_scheduler_address, check_workers
from jobs.shards import GRID, HELDOUT, ShardTask, heldout_points, plan_grid, plan_heldout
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
    ConstrainedOptions,
    SolveStatus,
    StanceLookup,
    default_rho_t,
    entry_trajectory,
    feasibility,
    solve_constrained,
    solve_stance,
)
from trajlib.library import read_library
from trajlib.planning import constrained

TINY = Path(__file__).parent / "data" / "tiny.toml"
LIB_12 = Path(__file__).parent / "data" / "stance-library-1.2.0.h5"  # tiny, constrained
OK = SolveStatus.CONVERGED
CH = {c: i for i, c in enumerate(ERROR_CHANNELS)}
LO = np.array([0.07, 0.35, -2.5])  # tiny.toml's box: gamma, dx, dl
HI = np.array([0.11, 0.45, -2.4])

# A hopper with no unit parameter and a touchdown body rate: x/m and x*m differ, and a
# dropped ψ̇0 shows in ψ.
DPSI0 = 0.7
ODD = [
    "params.m=1.7",
    "params.k=260.0",
    "params.c=1.4",
    "params.I_b=0.6",
    "params.J_leg=0.13",
    "params.g=9.7",
    f"constants.dpsi0={DPSI0}",
    "library.time_samples=17",
    "heldout.safety_factor=2.5",
]


@pytest.fixture(scope="module")
def odd():
    return load_spec(TINY, ODD)


@pytest.fixture(scope="module")
def odd_grid(odd):
    """The odd spec's 4 grid shards, solved in this process (12 solves)."""
    return list(ex.run_shards(odd, plan_grid(odd)))


@pytest.fixture(scope="module")
def odd_lib(odd, odd_grid):
    return assemble_grid(odd, odd_grid)


@pytest.fixture(scope="module")
def odd_library(odd, odd_lib, odd_grid):
    """The odd library with its real held-out check (8 more solves)."""
    held = [(t, solve_shard(odd, t)) for t in plan_heldout(odd)]
    return replace(odd_lib, heldout=heldout_check(odd, odd_lib, odd_grid + held))


# --- jobs.assemble: the scatter by flat id ------------------------------------------------

ASM = ["axes.gamma.count=2", "axes.dx.values=[0.35, 0.4, 0.45]", "library.time_samples=5"]
ASM_SHAPE = (2, 3, 2)
ASM_FAILED = (4, 9)


def _field_value(name: str, ids: np.ndarray) -> np.ndarray:
    """The value a hand-made result holds in record field ``name`` for flat ids ``ids``."""
    k = list(RECORD_FIELDS).index(name)
    if name == "status":
        return np.where(np.isin(ids, ASM_FAILED), int(SolveStatus.TIMEOUT), int(OK))
    if name == "message":
        return np.array([f"entry {i} field {k}".encode() for i in ids.ravel()]).reshape(ids.shape)
    if name in ("warm_from",):
        return ids - 100
    if np.dtype(RECORD_FIELDS[name][0]).kind == "f":
        return ids + 0.5 + k / 100
    return (3 * ids + k) % 100


def _asm_results(spec):
    N = spec.time_samples
    out = []
    for task in plan_grid(spec):
        r = empty_result(task.ids.size, N)
        for name in RECORD_FIELDS:
            r[name][:] = _field_value(name, task.ids)
        i, k, j = np.meshgrid(np.arange(2), np.arange(4), np.arange(N), indexing="ij")
        r["flat"][:] = 1000.0 * task.ids[:, None, None, None] + 100 * i + 10 * k + j
        rr, jj = np.meshgrid(np.arange(3), np.arange(N), indexing="ij")
        r["psi"][:] = -(1000.0 * task.ids[:, None, None] + 10 * rr + jj)
        out.append((task, r))
    return out


def test_assemble_puts_every_value_at_its_c_order_index():
    spec = load_spec(TINY, ASM)
    assert spec.shape == ASM_SHAPE
    results = _asm_results(spec)
    lib = assemble_grid(spec, results[::-1])  # any order
    a, b, c = np.meshgrid(*(np.arange(n) for n in ASM_SHAPE), indexing="ij")
    flat_id = 6 * a + 2 * b + c
    conv = ~np.isin(flat_id, ASM_FAILED)
    assert lib.shape == ASM_SHAPE
    assert sorted(lib.records) == sorted(RECORD_FIELDS)
    for name in RECORD_FIELDS:
        got = lib.records[name]
        assert got.shape == ASM_SHAPE and got.dtype == np.dtype(RECORD_FIELDS[name][0]), name
        np.testing.assert_array_equal(got, _field_value(name, flat_id), err_msg=name)
    N = 5
    np.testing.assert_array_equal(lib.s, [0.0, 0.25, 0.5, 0.75, 1.0])
    assert lib.flat.shape == ASM_SHAPE + (2, 4, N) and lib.psi.shape == ASM_SHAPE + (3, N)
    i, k, j = np.meshgrid(np.arange(2), np.arange(4), np.arange(N), indexing="ij")
    for idx in np.ndindex(ASM_SHAPE):
        fid = int(flat_id[idx])
        if conv[idx]:
            np.testing.assert_array_equal(lib.flat[idx], 1000.0 * fid + 100 * i + 10 * k + j)
            rr, jj = np.meshgrid(np.arange(3), np.arange(N), indexing="ij")
            np.testing.assert_array_equal(lib.psi[idx], -(1000.0 * fid + 10 * rr + jj))
            assert lib.duration[idx] == fid + 0.5 + list(RECORD_FIELDS).index("duration") / 100
        else:  # failed entries keep their records but no samples and no duration
            assert np.all(np.isnan(lib.flat[idx])) and np.all(np.isnan(lib.psi[idx]))
            assert np.isnan(lib.duration[idx])
    assert lib.duration.shape == ASM_SHAPE
    np.testing.assert_array_equal(lib.converged, conv)
    # the grid, its description and everything else of the spec
    assert [x.name for x in lib.axes] == ["gamma", "dx", "dl"]
    assert [x.values.tolist() for x in lib.axes] == [[0.07, 0.11], [0.35, 0.4, 0.45], [-2.5, -2.4]]
    assert [x.units for x in lib.axes] == ["rad", "m/s", "m/s"]
    assert [x.description for x in lib.axes] == [x.description for x in spec.axes]
    assert all(isinstance(x.values, np.ndarray) for x in lib.axes)
    assert lib.constants == {"gait_apex": 0.8, "gait_dx": 0.4}
    assert lib.convention == "consistent" and lib.params == spec.params
    assert lib.grid_spec == spec.to_dict() and lib.heldout is None
    assert lib.cost["free_time"] is True and lib.cost["rho_u"] == 1e4
    lib.check()
    held = ShardTask(HELDOUT, 0, np.arange(12), np.zeros((12, 3)))
    again = assemble_grid(spec, [(held, empty_result(12, 5)), *results])
    np.testing.assert_array_equal(again.records["cost"], lib.records["cost"])


def test_assemble_refusal_names_the_first_ten_points_and_their_counts():
    spec = load_spec(TINY, ASM)
    results = _asm_results(spec)
    with pytest.raises(ValueError) as info:
        assemble_grid(spec, [])
    assert str(info.value) == (
        "grid points [0, 1, 2, 3, 4, 5, 6, 7, 8, 9] have [0, 0, 0, 0, 0, 0, 0, 0, 0, 0] "
        "results, not exactly one each."
    )
    with pytest.raises(ValueError) as info:
        assemble_grid(spec, results + results)
    assert str(info.value) == (
        "grid points [0, 1, 2, 3, 4, 5, 6, 7, 8, 9] have [2, 2, 2, 2, 2, 2, 2, 2, 2, 2] "
        "results, not exactly one each."
    )
    # shard 1 missing, shard 2 twice: only their points, in id order
    assert [t.ids.tolist() for t, _ in results] == [[0, 1, 3], [2, 4, 5], [11, 10, 8], [9, 7, 6]]
    with pytest.raises(ValueError) as info:
        assemble_grid(spec, [results[0], results[2], results[2], results[3]])
    assert str(info.value) == (
        "grid points [2, 4, 5, 8, 10, 11] have [0, 0, 0, 2, 2, 2] results, not exactly one each."
    )
    # a held-out shard is no grid result
    held = ShardTask(HELDOUT, 0, np.arange(12), np.zeros((12, 3)))
    with pytest.raises(ValueError, match=r"have \[0, 0"):
        assemble_grid(spec, [(held, empty_result(12, 5))])


@pytest.mark.parametrize(
    ("overrides", "rho_t", "effective", "free"),
    [
        ([], None, "default", True),
        (["cost.w_l=2.5"], None, "default", True),
        (["cost.rho_t=5.5"], 5.5, 5.5, True),
        (["cost.rho_t=5.5", "constants.T=0.25"], 5.5, 0.0, False),
        (["axes.T.units='s'", "axes.T.values=[0.24, 0.27]"], None, 0.0, False),
    ],
)
def test_the_cost_record_names_the_time_cost_in_force(overrides, rho_t, effective, free):
    spec = load_spec(TINY, overrides)
    w_l = 2.5 if "cost.w_l=2.5" in overrides else 1.0
    if effective == "default":  # -dJ*/dT of the nominal min-jerk stance: 3.40e5 at unit weights
        effective = default_rho_t(spec.params, spec.cost)
        assert (abs(effective / 3.398e5 - 1) < 1e-3) == (w_l == 1.0)
    d = _cost_dict(spec)
    assert d == {
        "w_l": w_l,
        "w_gamma": 1.0,
        "rho_u": 1e4,
        "rho_t": rho_t,
        "rho_t_effective": effective,
        "free_time": free,
    }
    assert type(d["rho_t_effective"]) is float and type(d["free_time"]) is bool


# --- jobs.assemble: the held-out errors in closed form -------------------------------------

L_SHIFT = [2e-4, 5e-4, 9e-4, 1e-4, 3e-4, 6e-4, 8e-4, 7e-4]
P_SHIFT = [3e-4, 1e-4, 2e-4, 7e-4, 5e-4, 4e-4, 9e-4, 6e-4]  # rad, added to ψ
T_SHIFT = [1e-5, 4e-5, 3e-5, 2e-5, 6e-5, 5e-5, 2e-5, 7e-5]  # s, added to T
HELD_FAILED = 5


def _shifted_heldout(spec, lib):
    """Held-out results: the interpolation at each point, offset by the shifts above."""
    points = heldout_points(spec)[0]
    look = StanceLookup(lib)
    out = []
    for task in plan_heldout(spec):
        r = empty_result(task.ids.size, spec.time_samples)
        for j, i in enumerate(task.ids):
            interp = look.trajectories(points[i : i + 1])[0]
            flat, psi = samples_of(interp, lib.s, DPSI0)
            flat[0, 0] += L_SHIFT[i]
            psi[0] += P_SHIFT[i]
            r["flat"][j], r["psi"][j] = flat, psi
            r["duration"][j] = interp.duration + T_SHIFT[i]
            r["status"][j] = SolveStatus.OUTSIDE_WINDOW if i == HELD_FAILED else OK
            r["solve_time"][j] = 0.25 * i
        out.append((task, r))
    return out


def test_heldout_errors_are_the_offsets(odd, odd_lib, odd_grid):
    held = _shifted_heldout(odd, odd_lib)
    h = heldout_check(odd, odd_lib, held + odd_grid)
    points, kind, cell = heldout_points(odd)
    assert h.points.shape == (8, 3) and np.array_equal(h.points, points)
    assert h.kind.tolist() == [0, 0, 1, 1, 1, 1, 1, 1] and h.kind.dtype == np.int8
    assert h.cell.dtype == np.int32 and h.cell.tolist() == cell.tolist()
    assert h.cell[:, 0].tolist() == (points[:, 0] >= 0.09).astype(int).tolist()
    assert h.status.tolist() == [0, 0, 0, 0, 0, SolveStatus.OUTSIDE_WINDOW, 0, 0]
    assert h.solve_time.tolist() == [0.25 * i for i in range(8)]
    assert h.safety_factor == 2.5 and h.seed == 11
    assert h.error.shape == (8, 13) and np.all(np.isnan(h.error[HELD_FAILED]))
    ok = [i for i in range(8) if i != HELD_FAILED]
    L, P, dT = (np.array(v)[ok] for v in (L_SHIFT, P_SHIFT, T_SHIFT))
    e = h.error[ok]
    np.testing.assert_allclose(e[:, CH["l"]], L, rtol=1e-9)
    np.testing.assert_allclose(e[:, CH["T"]], dT, rtol=1e-6)
    # ψ of the direct solve: ψ_interp + δψ + ψ̇0·δT·s, largest at s = 1
    np.testing.assert_allclose(e[:, CH["psi"]], P + DPSI0 * dT, rtol=1e-8)
    assert np.all(e[:, CH["gamma"]] < 1e-13)
    # per cell: 2.5 x the largest error of its usable points, channel by channel
    assert h.cell_error.shape == (2, 1, 1, 13)
    for c in (0, 1):
        members = [i for i in ok if cell[i, 0] == c]
        assert len(members) >= 2
        np.testing.assert_allclose(
            h.cell_error[c, 0, 0], 2.5 * np.max(h.error[members], axis=0), rtol=1e-15
        )
        assert h.cell_error[c, 0, 0, CH["l"]] == pytest.approx(
            2.5 * max(L_SHIFT[i] for i in members), rel=1e-9
        )


def test_heldout_points_of_a_failed_cell_and_failed_solves(odd, odd_lib, odd_grid):
    held = _shifted_heldout(odd, odd_lib)
    broken = []
    for task, r in odd_grid:  # corner (2, 1, 1) = flat id 11 failed: cell 1 is unusable
        r = {k: v.copy() for k, v in r.items()}
        r["status"][task.ids == 11] = SolveStatus.TIMEOUT
        broken.append((task, r))
    lib = assemble_grid(odd, broken)
    h = heldout_check(odd, lib, held)
    cell = heldout_points(odd)[2]
    in_1 = cell[:, 0] == 1
    assert np.all(np.isnan(h.error[in_1])) and np.all(np.isnan(h.cell_error[1]))
    assert np.all(np.isfinite(h.error[~in_1 & (np.arange(8) != HELD_FAILED)]))
    assert np.all(np.isfinite(h.cell_error[0]))
    # nothing solved: every point failed, no estimate anywhere
    h = heldout_check(odd, odd_lib, [])
    assert h.status.tolist() == [SolveStatus.ERROR] * 8
    assert np.all(np.isnan(h.error)) and np.all(np.isnan(h.cell_error))
    assert np.all(np.isnan(h.solve_time))


def test_build_library_object_attaches_the_heldout_check(odd, odd_lib, odd_grid):
    held = _shifted_heldout(odd, odd_lib)
    lib = build_library_object(odd, held + odd_grid)
    np.testing.assert_array_equal(lib.flat, odd_lib.flat)
    np.testing.assert_array_equal(lib.duration, odd_lib.duration)
    assert lib.grid_spec == odd_lib.grid_spec and lib.heldout is not None
    np.testing.assert_array_equal(lib.heldout.status, [0, 0, 0, 0, 0, 11, 0, 0])
    ok = [i for i in range(8) if i != HELD_FAILED]
    np.testing.assert_allclose(lib.heldout.error[ok, CH["l"]], np.array(L_SHIFT)[ok], rtol=1e-9)
    assert lib.heldout.safety_factor == 2.5


def test_heldout_check_without_heldout_points(odd_lib, odd_grid):
    none = load_spec(TINY, [*ODD, "heldout.random_points=0", "heldout.midpoints=false"])
    h = heldout_check(none, odd_lib, odd_grid)
    assert h.points.shape == (0, 3) and h.kind.shape == (0,) and h.cell.shape == (0, 3)
    assert h.error.shape == (0, 13) and h.status.shape == (0,) and h.cell.dtype == np.int32
    assert h.cell_error.shape == (2, 1, 1, 13) and np.all(np.isnan(h.cell_error))
    assert (h.safety_factor, h.seed) == (2.5, 11)


def test_channel_errors_of_a_pure_time_scaling(odd_lib):
    # the same samples over another duration: d^k/dt^k scales by (T/T')^k, ψ gains ψ̇0·δT·s
    s = odd_lib.s
    flat, psi, T = odd_lib.flat[1, 0, 1], odd_lib.psi[1, 0, 1], float(odd_lib.duration[1, 0, 1])
    a = entry_trajectory(s, flat, psi, T, odd_lib.params, DPSI0)
    b = entry_trajectory(s, flat, psi, 1.25 * T, odd_lib.params, DPSI0)
    e = channel_errors(a, b, s)
    assert e.shape == (13,) and e.dtype == np.float64
    assert e[CH["l"]] < 1e-14 and e[CH["gamma"]] < 1e-14
    for name, row, k in (("dl", 0, 1), ("ddl", 0, 2), ("dgamma", 1, 1), ("ddgamma", 1, 2)):
        expected = np.max(np.abs(flat[row, k])) / T**k * (1 - 1.25**-k)
        assert e[CH[name]] == pytest.approx(expected, rel=1e-9), name
    assert e[CH["psi"]] == pytest.approx(DPSI0 * 0.25 * T, rel=1e-9)
    assert e[CH["T"]] == pytest.approx(0.25 * T, rel=1e-12)


# --- jobs.assemble: fresh points ---------------------------------------------------------


def _fresh_reference(spec, lib, x):
    """The error of the lookup at x against a direct solve there, and the cell's estimate."""
    look = StanceLookup(lib)
    sol = solve_stance(spec.problem(x), spec.solver)
    assert sol.success
    flat, psi = samples_of(sol.trajectory, lib.s, DPSI0)
    direct = entry_trajectory(lib.s, flat, psi, sol.duration, lib.params, DPSI0)
    err = channel_errors(look.trajectories(x)[0], direct, lib.s)
    cell = tuple(look.locate(x)[0][0])
    return err, cell


def test_fresh_points_default_seed_and_ratios(odd, odd_library):
    chk = check_fresh_points(odd, odd_library, 2)
    x = LO + (HI - LO) * np.random.default_rng(12345).random((2, 3))
    assert DEFAULT_FRESH_SEED == 12345
    assert chk.tested == 2 and chk.skipped == 0 and chk.ratios.shape == (2,)
    ce = odd_library.heldout.cell_error
    for xi, ratio in zip(x, chk.ratios, strict=True):
        err, cell = _fresh_reference(odd, odd_library, xi)
        assert ratio == np.max(err / ce[cell])
        assert np.all(err[[CH["psi"], CH["dpsi"]]] < 1e-3)  # ψ̇0 in both the lookup and the solve
    assert chk.covered == int(np.sum(chk.ratios <= 1.0))
    assert 0.0 < chk.max_ratio < 1.0  # the estimate covers them with a margin


def test_a_fresh_error_exactly_at_its_estimate_is_covered(odd, odd_library):
    x = LO + (HI - LO) * np.random.default_rng(8).random((1, 3))
    err, cell = _fresh_reference(odd, odd_library, x[0])
    ce = odd_library.heldout.cell_error.copy()
    ce[cell] = err
    at = replace(odd_library, heldout=replace(odd_library.heldout, cell_error=ce))
    chk = check_fresh_points(odd, at, 1, seed=8)
    assert (chk.tested, chk.covered, chk.skipped) == (1, 1, 0)
    assert chk.ratios.tolist() == [1.0]
    ce = ce.copy()
    ce[cell + (CH["dl"],)] = np.nextafter(err[CH["dl"]], 0.0)  # one channel one ulp short
    below = replace(odd_library, heldout=replace(odd_library.heldout, cell_error=ce))
    chk = check_fresh_points(odd, below, 1, seed=8)
    assert (chk.tested, chk.covered, chk.skipped) == (1, 0, 0)
    assert chk.ratios[0] == err[CH["dl"]] / np.nextafter(err[CH["dl"]], 0.0) > 1.0


def test_fresh_points_without_a_valid_problem_or_solve_are_skipped(odd, odd_library):
    # an upward touchdown (dl > 0) is no problem at all: every point skipped, none tested
    axes = list(odd_library.axes)
    axes[2] = replace(axes[2], values=np.array([0.3, 0.5]))
    up = replace(odd_library, axes=tuple(axes))
    chk = check_fresh_points(odd, up, 3, seed=1)
    assert (chk.tested, chk.covered, chk.skipped) == (0, 0, 3)
    assert chk.ratios.shape == (0,) and np.isnan(chk.max_ratio)
    # every direct solve fails its time limit
    slow = load_spec(TINY, [*ODD, "solver.time_limit=1e-6"])
    chk = check_fresh_points(slow, odd_library, 3, seed=1)
    assert (chk.tested, chk.covered, chk.skipped) == (0, 0, 3)


def test_fresh_points_in_a_failed_cell_are_skipped(odd, odd_library):
    conv_rec = {k: v.copy() for k, v in odd_library.records.items()}
    conv_rec["status"][2, 1, 1] = SolveStatus.TIMEOUT  # cell 1 (gamma >= 0.09) fails
    flat, psi, T = odd_library.flat.copy(), odd_library.psi.copy(), odd_library.duration.copy()
    flat[2, 1, 1], psi[2, 1, 1], T[2, 1, 1] = np.nan, np.nan, np.nan
    lib = replace(odd_library, records=conv_rec, flat=flat, psi=psi, duration=T)
    x = LO + (HI - LO) * np.random.default_rng(4).random((5, 3))
    in_0 = int(np.sum(x[:, 0] < 0.09))
    assert 0 < in_0 < 5
    chk = check_fresh_points(odd, lib, 5, seed=4)
    assert (chk.tested, chk.skipped) == (in_0, 5 - in_0)
    # a cell without an estimate in one channel: its points are not tested either
    ce = odd_library.heldout.cell_error.copy()
    ce[1, 0, 0, CH["tau"]] = np.nan
    lib = replace(odd_library, heldout=replace(odd_library.heldout, cell_error=ce))
    chk = check_fresh_points(odd, lib, 5, seed=4)
    assert (chk.tested, chk.skipped) == (in_0, 5 - in_0) and chk.ratios.shape == (in_0,)


def test_fresh_points_of_a_constrained_library_are_solved_with_its_limits():
    # tests/data's 1.2.0 library is tiny.toml solved with the path limits at mu = 0.5. The
    # fresh point of seed 316, (0.1099, 0.3554, -2.4037), lies by the corners where friction
    # binds and its free optimum slips: the lookup is 3.5 x its estimate off the free
    # optimum, but within it of the constrained plan, which is what the library holds.
    lib = read_library(LIB_12)
    spec = parse_spec(lib.grid_spec)
    assert spec.constrained and lib.records["constrained"].tolist() == [[[1] * 2] * 2] * 3
    x = LO + (HI - LO) * np.random.default_rng(316).random((1, 3))
    assert x[0, 0] > 0.109 and x[0, 1] < 0.356 and x[0, 2] > -2.404
    order = [lib.axis_names.index(n) for n in spec.axis_names]
    problem = spec.problem(x[0][order])
    free = solve_stance(problem, spec.solver)
    plan = solve_constrained(
        problem, ConstrainedOptions(time_limit=10.0, warm=spec.solver), warm_start=free
    )
    assert plan.success and plan.active_mask & 1 << CONSTRAINT_NAMES.index("friction")
    flat, psi = samples_of(plan.trajectory, lib.s, 0.0)
    direct = entry_trajectory(lib.s, flat, psi, plan.duration, lib.params)
    look = StanceLookup(lib)
    err = channel_errors(look.trajectories(x)[0], direct, lib.s)
    est = np.array(list(look.error_estimate(x)[0].values()))
    chk = check_fresh_points(spec, lib, 1, seed=316)
    assert (chk.tested, chk.covered, chk.skipped) == (1, 1, 0)
    assert chk.ratios[0] == pytest.approx(np.max(err / est), rel=1e-6) and chk.ratios[0] < 1


def test_fresh_point_refusal_in_full(odd, odd_library):
    other = load_spec(TINY, [*ODD, "axes.dl=false", "constants.dl=-2.45"])
    with pytest.raises(ValueError) as info:
        check_fresh_points(other, odd_library, 1)
    assert str(info.value) == (
        "spec axes ('gamma', 'dx') are not the library's ('gamma', 'dx', 'dl')."
    )


# --- jobs.solve ------------------------------------------------------------------------------


def test_stored_samples_meet_the_contact_kinematics(odd, odd_grid):
    p = odd.params
    for task, r in odd_grid:
        assert r["status"].tolist() == [OK] * task.ids.size
        for i, (gamma, dx, dl) in enumerate(task.points):
            flat, psi, T = r["flat"][i], r["psi"][i], r["duration"][i]
            assert flat.shape == (2, 4, 17) and psi.shape == (3, 17) and 0.1 < T < 0.6
            dy = (dl + dx * np.sin(gamma)) / np.cos(gamma)
            # touchdown: l = l0, γ = γ_td, dl/ds = T·l̇, dγ/ds = T·γ̇ (l γ̇ = −(ẋ cos γ + ẏ sin γ))
            assert flat[0, 0, 0] == pytest.approx(p.l0, abs=1e-7)
            assert flat[1, 0, 0] == pytest.approx(gamma, abs=1e-7)
            assert flat[0, 1, 0] == pytest.approx(T * dl, rel=1e-6)
            dgamma = -(dx * np.cos(gamma) + dy * np.sin(gamma)) / p.l0
            assert flat[1, 1, 0] == pytest.approx(T * dgamma, rel=1e-6)
            # liftoff: γ = −γ_td, l = l0, and the apex speed: ẏ² = 2 g (apex − l0 cos γ)
            g_lo = -gamma
            assert flat[1, 0, -1] == pytest.approx(g_lo, abs=1e-7)
            assert flat[0, 0, -1] == pytest.approx(p.l0, abs=1e-7)
            dy_lo = np.sqrt(2 * p.g * (0.8 - p.l0 * np.cos(g_lo)))
            dl_lo = -0.4 * np.sin(g_lo) + dy_lo * np.cos(g_lo)
            assert flat[0, 1, -1] == pytest.approx(T * dl_lo, rel=1e-6)
            # the body angle relative to its drift ψ̇0·T·s starts at rest
            assert psi[0, 0] == pytest.approx(0.0, abs=1e-12)
            assert psi[1, 0] == pytest.approx(0.0, abs=1e-9)
            assert np.max(np.abs(psi[2])) > 1e-6
            assert r["message"][i].startswith(b"collocation: converged")
            # the margins are those of the stored entry (what a lookup serves)
            stored = entry_trajectory(np.linspace(0.0, 1.0, 17), flat, psi, T, p, DPSI0)
            rep = feasibility(stored)
            for m in MARGIN_NAMES:
                assert r[f"margin_{m}"][i] == pytest.approx(rep.margins[m], rel=1e-9, abs=1e-12)
            assert r["feasible"][i] == int(rep.feasible) == int(min(rep.margins.values()) >= 0)
        assert np.all(r["solve_time"] > 0) and np.all(r["solve_time"] < 5)
        assert np.all(r["max_residual"] < 1e-6) and np.all(r["bc_residual"] < 1e-6)
        assert np.all(r["iterations"] >= 1) and np.all(r["n_nodes"] >= 2)
        assert r["branch"].tolist() == [BRANCH_CODES["primary"]] * task.ids.size == [2, 2, 2]
        assert r["method"].tolist() == [METHOD_CODES["collocation"]] * 3 == [1, 1, 1]
        # each point warm-started from the one before it in the shard (its flat id)
        assert r["seed"].tolist() == [SEED_CODES["exact"], SEED_CODES["warm"], SEED_CODES["warm"]]
        assert r["warm_from"].tolist() == [-1, *task.ids[:-1].tolist()]
        assert r["constrained"].tolist() == [0, 0, 0] and r["active_mask"].tolist() == [0, 0, 0]
    # the cost of the optimum, as a cold solve finds it
    task, r = odd_grid[2]
    for i, x in enumerate(task.points):
        cold = solve_stance(odd.problem(x), odd.solver)
        assert r["cost"][i] == pytest.approx(cold.cost, rel=1e-6)


def test_samples_take_out_the_body_rate_drift(odd, odd_grid):
    task, r = odd_grid[0]
    sol = solve_stance(odd.problem(task.points[0]), odd.solver)
    s = np.linspace(0.0, 1.0, 17)
    flat, psi = samples_of(sol.trajectory, s, DPSI0)
    T = sol.duration
    ev = sol.trajectory.evaluate(s * T)
    np.testing.assert_allclose(psi[0], ev["psi"] - DPSI0 * T * s, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(psi[1], ev["dpsi"] * T - DPSI0 * T, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(psi[2], -1.7 / 0.6 * ev["u2"] * T**2, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(r["flat"][0], flat, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(r["psi"][0], psi, rtol=1e-6, atol=1e-8)


RAISES = [0.07, 0.35, 0.5]  # an upward touchdown speed: no problem at this point


def test_a_shard_whose_ids_and_points_differ_in_number_is_refused(odd):
    task = ShardTask(GRID, 0, np.array([1, 2]), np.array([RAISES, RAISES, RAISES]))
    with pytest.raises(ValueError, match="zip"):
        solve_shard(odd, task)


@pytest.mark.parametrize("bad", ["psi", "flat"])
def test_non_finite_samples_are_a_recorded_failure(odd, monkeypatch, bad):
    real = solve_mod.samples_of

    def broken(traj, s, dpsi0):
        flat, psi = real(traj, s, dpsi0)
        (psi if bad == "psi" else flat)[..., 3] = np.nan
        return flat, psi

    monkeypatch.setattr(solve_mod, "samples_of", broken)
    pts = np.array([[0.09, 0.4, -2.45], [0.09, 0.4, -2.5]])
    r = solve_shard(odd, ShardTask(GRID, 0, np.array([40, 41]), pts))
    assert r["status"].tolist() == [SolveStatus.NONFINITE] * 2
    assert r["message"].tolist() == [b"samples contain non-finite values"] * 2
    assert np.all(np.isnan(r["flat"])) and np.all(np.isnan(r["psi"]))
    assert np.all(np.isnan(r["cost"])) and r["feasible"].tolist() == [0, 0]
    for m in MARGIN_NAMES:
        assert np.all(np.isnan(r[f"margin_{m}"]))
    # what the solver reported is kept, and its optimum still seeds the next point
    assert np.all(r["duration"] > 0.1) and np.all(r["max_residual"] < 1e-6)
    assert r["seed"].tolist() == [SEED_CODES["exact"], SEED_CODES["warm"]]
    assert r["warm_from"].tolist() == [-1, 40]


def test_a_constrained_solve_past_its_time_limit_failed():
    # The free optimum at this corner slips at mu = 0.5 (about 0.03 s); the constrained solve
    # first builds its transcription (about 0.35 s here, cached by time limit), so it cannot
    # be done in 0.1 s.
    constrained._transcription.cache_clear()
    spec = load_spec(TINY, ["problem.constrained=true", "params.mu=0.5", "solver.time_limit=0.1"])
    task = ShardTask(GRID, 0, np.array([9, 4]), np.array([[0.11, 0.35, -2.4], RAISES]))
    r = solve_shard(spec, task)
    assert r["status"].tolist() == [SolveStatus.CONSTRAINED_FAILED, SolveStatus.ERROR]
    assert r["constrained"].tolist() == [CONSTRAINED_CODES["failed"], 0] == [3, 0]
    assert r["message"][0].startswith(b"time limit of 0.1 s passed")
    assert np.all(np.isnan(r["flat"])) and np.all(np.isnan(r["cost"]))
    assert r["feasible"].tolist() == [0, 0] and r["binding_mask"].tolist() == [0, 0]
    assert r["active_mask"][1] == 0
    assert r["max_residual"][0] < 1e-6 and r["seed"][0] == SEED_CODES["exact"]
    assert r["method"][0] == METHOD_CODES["collocation"]


def test_a_converged_constrained_solve_is_the_stored_plan():
    # at mu = 0.5 the free optimum at this corner slips (friction margin -0.065): the
    # stored plan is the constrained one, dearer than the free optimum and friction-limited
    friction = 1 << CONSTRAINT_NAMES.index("friction")
    spec = load_spec(TINY, ["problem.constrained=true", "params.mu=0.5"])
    task = ShardTask(GRID, 0, np.array([9, 4]), np.array([[0.11, 0.35, -2.4], RAISES]))
    r = solve_shard(spec, task)
    free = solve_stance(spec.problem(task.points[0]), spec.solver)
    assert free.success and free.trajectory is not None
    assert r["status"].tolist() == [OK, SolveStatus.ERROR]
    assert r["constrained"].tolist() == [CONSTRAINED_CODES["converged"], 0] == [1, 0]
    assert r["active_mask"][0] & friction and r["active_mask"][1] == 0
    assert r["binding_mask"].tolist() == [0, 0]
    assert r["message"][0].startswith(b"converged (IPOPT")
    assert r["cost"][0] > free.cost * (1 + 1e-6)  # the limits cost something
    assert r["duration"][0] != free.duration and np.isfinite(r["duration"][0])
    assert r["margin_friction"][0] > -1e-2 and r["flat"][0, 1, 0, 0] == pytest.approx(0.11)
    # the records of the free solve that seeded it
    assert r["seed"][0] == SEED_CODES["exact"] and r["max_residual"][0] < 1e-6


def test_an_infeasible_constrained_solve_names_its_binding_limits():
    friction = 1 << CONSTRAINT_NAMES.index("friction")
    spec = load_spec(TINY, ["problem.constrained=true", "params.mu=0.001"])
    task = ShardTask(GRID, 0, np.array([9, 4]), np.array([[0.11, 0.35, -2.4], RAISES]))
    r = solve_shard(spec, task)
    assert r["status"].tolist() == [SolveStatus.CONSTRAINED_INFEASIBLE, SolveStatus.ERROR]
    assert r["constrained"].tolist() == [CONSTRAINED_CODES["infeasible"], 0] == [2, 0]
    assert r["binding_mask"][0] & friction and r["binding_mask"][1] == 0
    assert r["message"][0].startswith(b"infeasible: ") and b"friction" in r["message"][0]
    assert np.all(np.isnan(r["flat"])) and np.all(np.isnan(r["cost"]))
    assert r["max_residual"][0] < 1e-6 and r["warm_from"].tolist() == [-1, -1]


def test_a_solve_past_its_time_limit_is_recorded_as_such(odd):
    spec = load_spec(TINY, [*ODD, "solver.time_limit=1e-6"])
    r = solve_shard(spec, ShardTask(GRID, 0, np.array([5, 6]), np.array([[0.09, 0.4, -2.45]] * 2)))
    assert r["status"].tolist() == [SolveStatus.TIMEOUT] * 2
    assert r["message"].tolist() == [b"collocation solve exceeded its time limit"] * 2
    assert r["seed"].tolist() == r["method"].tolist() == r["branch"].tolist() == [0, 0]
    assert r["warm_from"].tolist() == [-1, -1] and r["iterations"].tolist() == [0, 0]
    assert np.all(np.isnan(r["duration"])) and np.all(np.isnan(r["flat"]))
    assert np.all(r["solve_time"] > 0) and np.all(r["solve_time"] < 1)


def test_a_restarted_warm_start_names_no_warm_neighbour():
    # dx = 6 m/s: the warm start from the first point fails, solve_stance restarts it from
    # the exact seed (and it converges outside the free-time window)
    pts = np.array([[0.07, 0.35, -2.5], [0.07, 6.0, -2.5]])
    r = solve_shard(load_spec(TINY), ShardTask(GRID, 0, np.array([10, 20]), pts))
    assert r["status"].tolist() == [OK, SolveStatus.OUTSIDE_WINDOW]
    assert r["seed"].tolist() == [SEED_CODES["exact"]] * 2 and r["warm_from"].tolist() == [-1, -1]
    assert r["branch"].tolist() == [BRANCH_CODES["primary"], BRANCH_CODES["outside-window"]]
    assert r["duration"][1] > 0.555 and np.isnan(r["cost"][1]) and np.isfinite(r["cost"][0])


@pytest.mark.parametrize(
    ("text", "stored"),
    [
        ("converged", b"converged"),
        ("ψ̇0 too large", b"??0 too large"),  # ψ and the combining dot: one "?" each
        ("x" * 120, b"x" * 120),
        ("y" * 119 + "é", b"y" * 119 + b"?"),
        ("z" * 121, b"z" * 120),
        (ValueError("bad"), b"bad"),
    ],
)
def test_messages_are_ascii_and_at_most_120_bytes(text, stored):
    assert MESSAGE_BYTES == 120
    assert _message(text) == stored


def test_a_failed_free_solve_is_not_constrained():
    spec = load_spec(TINY, ["problem.constrained=true", "params.mu=0.5"])
    # dx = 6 m/s: the free time converges outside its window
    task = ShardTask(GRID, 0, np.array([3]), np.array([[0.07, 6.0, -2.5]]))
    r = solve_shard(spec, task)
    assert r["status"].tolist() == [SolveStatus.OUTSIDE_WINDOW]
    assert r["constrained"].tolist() == [0]
    assert r["active_mask"].tolist() == [0] and r["binding_mask"].tolist() == [0]
    assert b"outside the window" in r["message"][0]


# --- jobs.execute ----------------------------------------------------------------------------


def test_progress_bar_defaults_and_arguments():
    bar = ex.progress_bar(7, enabled=True, unit="shard", desc="held-out")
    try:
        assert bar.total == 7 and bar.n == 0 and bar.initial == 0
        assert bar.unit == "shard" and bar.desc == "held-out"
        assert callable(bar.dynamic_ncols)  # tqdm keeps its screen-width probe when asked
    finally:
        bar.close()
    bar = ex.progress_bar(9, enabled=True, unit="entry", desc="resumed", initial=4)
    try:
        assert (bar.total, bar.n, bar.initial) == (9, 4, 4)
    finally:
        bar.close()


def test_progress_bar_without_tqdm(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "tqdm", None)
    assert ex.progress_bar(3, enabled=False, unit="x", desc="y") is None
    assert capsys.readouterr() == ("", "")
    assert ex.progress_bar(3, enabled=True, unit="x", desc="y") is None
    out, err = capsys.readouterr()
    assert out == "" and err == "progress bar needs tqdm: pip install 'hopper-trajlib[progress]'\n"


_POOL: dict = {}


def _pool_init():
    _POOL["initialised"] = os.getpid()


def _meet(shared, item):
    """Three parties meet at a barrier: only a pool of three workers gets past it."""
    _POOL["barrier"].wait(timeout=5)
    return shared - item, os.getpid(), _POOL.get("initialised")


def _mark(item):
    directory, i = item
    time.sleep(0.05)
    (Path(directory) / f"{i}").touch()
    return i, os.getpid()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _where(item):
    return item, os.getpid(), threading.get_ident()


def test_serial_execution_is_the_default():
    here = (os.getpid(), threading.get_ident())
    assert list(ex.map_unordered(_where, [3, 1, 2])) == [(i, (i, *here)) for i in (3, 1, 2)]


def test_pool_of_more_workers_than_cores_and_its_shutdown(tmp_path, monkeypatch):
    _POOL["barrier"] = multiprocessing.get_context("fork").Barrier(3)
    try:
        out = dict(ex.map_unordered(_meet, [0, 1, 2], workers=3, shared=10, initializer=_pool_init))
    finally:
        del _POOL["barrier"]
    assert sorted(out) == [0, 1, 2] and [out[i][0] for i in range(3)] == [10, 9, 8]
    pids = {pid for _, pid, _ in out.values()}
    assert len(pids) == 3 and os.getpid() not in pids
    assert all(init == pid for _, pid, init in out.values())  # the initializer ran in each
    assert "initialised" not in _POOL
    assert not any(_alive(pid) for pid in pids)  # joined when the results end
    # closed after its first result, the queued tasks are dropped, the running ones finish
    gen = ex.map_unordered(_mark, [(str(tmp_path), i) for i in range(20)], workers=2)
    item, (i, pid) = next(gen)
    gen.close()
    done = sorted(int(p.name) for p in tmp_path.iterdir())
    assert item[1] == i and i in done and pid != os.getpid()
    assert 1 <= len(done) <= 8
    time.sleep(0.1)
    assert len(list(tmp_path.iterdir())) == len(done)  # nothing ran after the close
    # run_shards hands its workers on
    spec = load_spec(TINY)
    monkeypatch.setattr(ex, "solve_shard", _recording_solve)
    got = dict((t.name, r) for t, r in ex.run_shards(spec, plan_grid(spec), workers=2))
    assert sorted(got) == [f"grid-00000{i}" for i in range(4)]
    assert all(r["spec"] == "tiny" and r["task"] == name for name, r in got.items())
    assert os.getpid() not in {r["pid"] for r in got.values()}


def _recording_solve(spec, task):
    return {"pid": os.getpid(), "spec": spec.name, "task": task.name}


def test_run_shards_runs_in_this_process_by_default(monkeypatch):
    spec = load_spec(TINY)
    tasks = plan_grid(spec)
    monkeypatch.setattr(ex, "solve_shard", _recording_solve)
    got = list(ex.run_shards(spec, tasks))
    assert [t.name for t, _ in got] == [t.name for t in tasks]
    assert [r for _, r in got] == [
        {"pid": os.getpid(), "spec": "tiny", "task": t.name} for t in tasks
    ]
    assert list(ex.run_shards(spec, [])) == []


_ATTEMPTS: dict = {}
_RELAXED: list = []


def _keyed(shared, item):
    from distributed import get_worker

    _ATTEMPTS[item] = _ATTEMPTS.get(item, 0) + 1
    if item == 2 and _ATTEMPTS[item] == 1:
        raise RuntimeError("a lost worker, the first time")
    return shared - item, get_worker().get_current_task()


def _plain(item):
    from distributed import get_worker

    return item, get_worker().get_current_task()


def test_dask_keys_retries_scatter_and_shard_keys(monkeypatch):
    distributed = pytest.importorskip("distributed")
    from dask.base import tokenize
    from distributed.client import _get_global_client

    monkeypatch.setattr(ex, "relax_malloc_trim", lambda: _RELAXED.append(1) or False)
    _ATTEMPTS.clear()
    _RELAXED.clear()
    spec = load_spec(TINY)
    shard = ShardTask(GRID, 4, np.array([7]), np.array([RAISES]))
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=False,
        protocol="tcp",
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        address = cluster.scheduler_address
        gen = ex.map_unordered(_keyed, [1, 2], scheduler=address, shared=10, key=lambda i: f"k-{i}")
        try:  # (closed before any assertion: a client left open hangs the cluster's close)
            got = [next(gen)]
            default = _get_global_client()
            shared = [t for k, t in cluster.scheduler.tasks.items() if str(k).startswith("int-")]
            holders = [len(t.who_has) for t in shared]
            got += list(gen)
        finally:
            gen.close()
        assert default is None  # the job's client is nobody's default
        assert holders == [2]  # the shared argument, scattered to every worker at once
        assert sorted(got) == [(1, (9, "k-1")), (2, (8, "k-2"))]
        assert _ATTEMPTS == {1: 1, 2: 2}  # the failed task was resubmitted once
        # without a key each task is its own, even for equal items
        twice = list(ex.map_unordered(_plain, [5, 5], scheduler=address))
        assert [item for item, _ in twice] == [5, 5] and [r[0] for _, r in twice] == [5, 5]
        keys = [r[1] for _, r in twice]
        assert keys[0] != keys[1] and all(k.startswith("_in_dask_worker-") for k in keys)
        # a shard's key: the layout's hash and the task's name
        [(task, res)] = list(ex.run_shards(spec, [shard], scheduler=address))
        assert task is shard or task.name == "grid-000004"
        assert res["status"].tolist() == [SolveStatus.ERROR]
        assert res["message"][0].startswith(b"ParameterError: ")
        log = {t.key for t in cluster.scheduler.transition_log}
    assert f"hopper-shard-{spec.layout_sha256[:16]}-grid-000004" in log
    scattered = [k for k in log if isinstance(k, str) and k.startswith("int-")]
    assert len(scattered) == 1 and scattered[0] != f"int-{tokenize(10)}"  # not hashed
    assert len(_RELAXED) == 3 + 2 + 1  # every attempt in the worker relaxed malloc first


def test_dask_without_distributed_is_a_missing_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)
    gen = ex.map_unordered(_plain, [1], scheduler="tcp://127.0.0.1:8786")
    with pytest.raises(ex.MissingExtraError) as info:
        next(gen)
    assert str(info.value) == (
        "--scheduler needs Dask distributed: pip install 'hopper-trajlib[dask]'"
    )
    assert isinstance(info.value.__cause__, ImportError)


# --- jobs.allocator --------------------------------------------------------------------------


class _FakeLibc:
    """A C library whose ``mallopt`` records its calls and returns scripted values."""

    def __init__(self, returns=(1, 1)):
        self.calls, self.returns = [], list(returns)
        outer = self

        class _Mallopt:
            argtypes = None

            def __call__(self, param, value):
                outer.calls.append((param, value))
                return outer.returns[len(outer.calls) - 1]

        self.mallopt = _Mallopt()


def _with_libc(monkeypatch, libc=None, error=None):
    opened = []

    def cdll(name):
        opened.append(name)
        if error is not None:
            raise error
        return libc

    monkeypatch.setattr(alloc, "ctypes", SimpleNamespace(CDLL=cdll, c_int=ctypes.c_int))
    monkeypatch.setattr(alloc, "_relaxed", False)
    return opened


def test_relax_sets_both_thresholds_where_dask_trimmed(monkeypatch):
    libc = _FakeLibc()
    opened = _with_libc(monkeypatch, libc)
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    assert alloc.relax_malloc_trim() is True
    assert opened == [None]  # this process's own C library
    assert libc.mallopt.argtypes == (ctypes.c_int, ctypes.c_int)
    assert libc.calls == [(-3, 32 * 2**20), (-1, 64 * 2**20)]  # M_MMAP_, M_TRIM_THRESHOLD
    assert (alloc.MMAP_THRESHOLD, alloc.TRIM_THRESHOLD) == (33554432, 67108864)
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_")
    assert alloc.relax_malloc_trim() is True and len(libc.calls) == 2  # once per process


def test_relax_does_nothing_without_the_variable(monkeypatch):
    libc = _FakeLibc()
    opened = _with_libc(monkeypatch, libc)
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    monkeypatch.setenv("malloc_trim_threshold_", "65536")  # not the variable glibc reads
    assert alloc.relax_malloc_trim() is False
    assert opened == [] and libc.calls == [] and alloc._relaxed is False


@pytest.mark.parametrize(("returns", "calls"), [((0, 1), 1), ((1, 0), 2)])
def test_relax_reports_a_refused_threshold(monkeypatch, returns, calls):
    libc = _FakeLibc(returns)
    _with_libc(monkeypatch, libc)
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    assert alloc.relax_malloc_trim() is False
    assert len(libc.calls) == calls and alloc._relaxed is False


@pytest.mark.parametrize("error", [OSError("no libc"), None])
def test_relax_without_mallopt(monkeypatch, error):
    _with_libc(monkeypatch, SimpleNamespace(), error)  # no C library, or one without mallopt
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    assert alloc.relax_malloc_trim() is False and alloc._relaxed is False


def test_relax_through_glibc(monkeypatch):
    if not sys.platform.startswith("linux"):
        pytest.skip("glibc's mallopt")
    monkeypatch.setattr(alloc, "_relaxed", False)
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "65536")
    assert alloc.relax_malloc_trim() is True and alloc._relaxed is True


# --- jobs.options ----------------------------------------------------------------------------


@pytest.mark.parametrize("address", ["tcp://[::1]]:8786", "tcp://[::1]x]:8786", "[::1]]:1"])
def test_scheduler_address_with_a_second_closing_bracket_is_refused(address):
    # urlsplit takes the port after the last `]`; what follows the first must be the port
    with pytest.raises(OptionError) as info:
        check_scheduler_address(address)
    assert str(info.value).endswith(f"but got {address!r}.")


SCHEDULER_REFUSAL = (
    "`--scheduler` must be an address SCHEME://HOST:PORT or HOST:PORT (SCHEME one of "
    "tcp, tls, ws, wss, ucx; PORT 1..65535), but got {!r}."
)


@pytest.mark.parametrize(
    "address",
    [
        "",
        " h:1",
        "h :1",
        "tcp://h:1 ",
        "\ttcp://h:1",
        8786,
        None,
        "h",
        "h:0",
        "tcp://:1",
        "http://h:1",
        "inproc://h:1",
        "tcp://-h:1",
        "tcp://u@h:1",
        "tcp://h:1/p",
        "tcp://h:1?q=1",
        "tcp://h:1#f",
        "tcp://[::1]x:1",
        "tcp://[::1]",
        "[::1:1",
    ],
)
def test_scheduler_refusal_in_full(address):
    with pytest.raises(OptionError) as info:
        check_scheduler_address(address)
    assert str(info.value) == SCHEDULER_REFUSAL.format(address)


@pytest.mark.parametrize("out", ["", " ", "/", ".", "..", "a/..", "lib/", "x/lib.h5/"])
def test_out_path_refusal_in_full(out):
    with pytest.raises(OptionError) as info:
        check_out_path(out)
    assert str(info.value) == f"`--out` must name a file, but got {out!r}."


def test_out_path_and_workers(tmp_path):
    assert check_out_path("lib.h5") == Path("lib.h5")
    assert check_out_path(b"a/lib.h5") == Path("a/lib.h5")
    assert check_out_path(tmp_path / "l.h5") == tmp_path / "l.h5"
    with pytest.raises(OptionError) as info:
        check_out_path(tmp_path)
    assert str(info.value) == f"`--out` must name a file, but {str(tmp_path)!r} is a directory."
    assert [check_workers(n) for n in (1, 2, 64)] == [1, 2, 64]
    for bad in (0, -1, True, 1.0, "2", None):
        with pytest.raises(OptionError) as info:
            check_workers(bad)
        assert str(info.value) == f"`--workers` must be an integer >= 1, but got {bad!r}."


def test_scheduler_address_bounds_in_one_place():
    for good in ("tcp://[::1]:1", "tcp://[::1]:65535", "h:1", "tls://h.example:65535"):
        assert check_scheduler_address(good) == good
    for bad in ("tcp://[::1]:65536", "h:0", "tcp://h:65536"):
        with pytest.raises(OptionError):
            check_scheduler_address(bad)
