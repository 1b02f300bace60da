"""Faults found by outside testing (issue 9): damaged metadata, a full disk, bad CLI input,
stale work directories, a spec that cannot converge, and overrides that must be refused.

Every test here failed on the code before the fix: a traceback, a segfault, a hang, a
silently accepted value, or a good library replaced by a failed one.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest

from jobs.build_library import EXIT_INVALID, EXIT_LIBRARY, EXIT_OK, EXIT_SPEC, build
from jobs.grid import GridSpecError, apply_overrides, load_spec, parse_spec
from jobs.shards import ShardStore, WorkDirError, plan_grid
from trajlib import ParameterError
from trajlib.library import (
    IncompleteLibraryError,
    LibraryCorruptError,
    LibraryFormatError,
    LibraryUnreadableError,
    LibraryWriteError,
    SchemaVersionError,
    data_digests,
    read_library,
    validate_library,
    write_library,
)

DATA = Path(__file__).parent / "data"
TINY = DATA / "tiny.toml"
COMMITTED = DATA / "stance-library-1.1.0.h5"  # built from TINY
OLDER = DATA / "stance-library-1.0.0.h5"  # also built from TINY
REPO = Path(__file__).resolve().parents[1]
# The documented errors of read_library (docs/library.md, "Integrity and errors").
DOCUMENTED = (
    LibraryUnreadableError,
    LibraryCorruptError,
    SchemaVersionError,
    IncompleteLibraryError,
    LibraryFormatError,
)
FLIPS = 400  # random byte flips in the metadata of the committed library (~3 s)
FLIP_SEED = 9
VALIDATED_FLIPS = 60  # of which the refused ones are also validated
TMPFS_BYTES = 1 << 20  # the small real filesystem of the disk-full tests
LEFT_FREE = (0, 16 << 10, 48 << 10)  # bytes left free; 16 KiB segfaulted the old writer
CLI_TIMEOUT = 60  # s; a CLI error must come back in about a second
PARTS = ".parts"


def _cli(*args: str, timeout: float = CLI_TIMEOUT) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run(
        [sys.executable, "-m", "jobs.build_library", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _one_line_error(proc: subprocess.CompletedProcess, code: int, *needles: str) -> str:
    """The process exited ``code`` with one line on stderr, naming every needle."""
    err = proc.stderr.strip()
    assert proc.returncode == code, proc.stdout + proc.stderr
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    for needle in needles:
        assert needle in err, err
    return err


def _build_args(out: Path, *extra: str) -> list[str]:
    return ["build", str(TINY), "--out", str(out), "-j", "1", "--no-progress", *extra]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished build of the tiny spec that kept its work directory (``--keep-parts``)."""
    out = tmp_path_factory.mktemp("finished") / "tiny.h5"
    rep = build(load_spec(TINY), out, workers=1, keep_parts=True)
    assert rep.solved == 20
    return out, out.with_name(out.name + PARTS)


def _copy_build(finished, directory: Path, *, parts: bool = True) -> Path:
    """A copy of the finished build (library, and its work directory) in ``directory``."""
    lib, work = finished
    out = directory / lib.name
    shutil.copy(lib, out)
    if parts:
        shutil.copytree(work, out.with_name(out.name + PARTS))
    return out


# --- item 1: damaged HDF5 metadata ----------------------------------------------------------


def _metadata_bytes(path: Path) -> np.ndarray:
    """Offsets of every byte outside the data chunks (superblock, object headers, B-trees,
    heaps, attribute storage, free space)."""
    outside = np.ones(path.stat().st_size, dtype=bool)

    def visit(_, obj):
        if isinstance(obj, h5py.Dataset):
            for i in range(obj.id.get_num_chunks()):
                c = obj.id.get_chunk_info(i)
                outside[c.byte_offset : c.byte_offset + c.size] = False

    with h5py.File(path, "r") as f:
        f.visititems(visit)
    return np.flatnonzero(outside)


def _flips(n: int, seed: int):
    """``n`` copies of the committed file's bytes, each with one metadata byte flipped."""
    raw = COMMITTED.read_bytes()
    rng = np.random.default_rng(seed)
    where = rng.choice(_metadata_bytes(COMMITTED), n, replace=False)
    for pos, mask in zip(where, rng.integers(1, 256, n), strict=True):
        b = bytearray(raw)
        b[pos] ^= mask
        yield int(pos), bytes(b)


@pytest.fixture(scope="module")
def flip_outcomes(tmp_path_factory):
    """Per flip: (offset, damaged bytes, the documented error raised or None if it loaded).

    Every refused file of the first VALIDATED_FLIPS is also validated: a damaged one
    (LibraryCorruptError) is reported unreadable (exit 4), any other error as a problem.
    """
    reference = read_library(COMMITTED)
    digests = data_digests(reference, reproducible_only=False)
    path = tmp_path_factory.mktemp("flips") / "flipped.h5"
    outcomes = []
    for i, (pos, data) in enumerate(_flips(FLIPS, FLIP_SEED)):
        path.write_bytes(data)
        try:
            lib = read_library(path)
        except DOCUMENTED as exc:  # anything else fails the test
            assert "\n" not in str(exc), f"offset {pos}: {exc}"
            if i < VALIDATED_FLIPS:
                rep = validate_library(path)
                assert not rep.ok and len(rep.problems) == 1
                assert rep.readable == (not isinstance(exc, LibraryCorruptError))
            outcomes.append((pos, data, exc))
            continue
        same = (
            data_digests(lib, reproducible_only=False) == digests
            and lib.attrs == reference.attrs
            and lib.grid_spec == reference.grid_spec
            and lib.params == reference.params
        )
        assert same, f"a flip at offset {pos} loaded data that differ from the original"
        outcomes.append((pos, data, None))
    return outcomes


def test_metadata_flips_are_refused_or_load_identical_data(flip_outcomes):
    refused = [exc for _, _, exc in flip_outcomes if exc is not None]
    assert len(flip_outcomes) == FLIPS
    # Measured: 339 refused, 61 harmless (free space, padding, unused header bytes).
    assert len(refused) >= FLIPS // 2 and len(refused) < FLIPS
    # The HDF5 errors the old reader let through (RuntimeError from `visit`, from
    # `"schema" in f.attrs`) are now LibraryCorruptErrors.
    from_hdf5 = [e for e in refused if isinstance(e.__cause__, RuntimeError)]
    assert len(from_hdf5) >= FLIPS // 10
    assert all(isinstance(e, LibraryCorruptError) for e in from_hdf5)


def _damaged_by_hdf5(flip_outcomes, k: int) -> list[bytes]:
    """The first ``k`` damaged files on which HDF5 itself raised a RuntimeError."""
    out = [
        d for _, d, e in flip_outcomes if e is not None and isinstance(e.__cause__, RuntimeError)
    ]
    assert len(out) >= k
    return out[:k]


def test_damaged_metadata_is_exit_4_on_one_line(flip_outcomes, tmp_path):
    for i, data in enumerate(_damaged_by_hdf5(flip_outcomes, 2)):
        path = tmp_path / f"damaged-{i}.h5"
        path.write_bytes(data)
        rep = validate_library(path)
        assert not rep.ok and not rep.readable
        assert rep.problems[0].startswith("LibraryCorruptError: ")
        _one_line_error(_cli("validate", str(path)), EXIT_LIBRARY, "LibraryCorruptError")


def test_build_over_a_damaged_library_rebuilds_it(flip_outcomes, finished, tmp_path):
    out = _copy_build(finished, tmp_path)  # its shards, so the rebuild solves nothing
    [data] = _damaged_by_hdf5(flip_outcomes, 1)
    out.write_bytes(data)
    rep = build(load_spec(TINY), out, workers=1)
    assert not rep.up_to_date and rep.solved == 0
    assert data_digests(read_library(out)) == data_digests(read_library(finished[0]))
    assert not out.with_name(out.name + PARTS).exists()


# --- item 2: a full disk --------------------------------------------------------------------


@pytest.fixture
def tmpfs(tmp_path):
    """A real 1 MiB tmpfs, mounted for the test and unmounted after it."""
    mnt = tmp_path / "tmpfs"
    mnt.mkdir()
    proc = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={TMPFS_BYTES}", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        pytest.skip(
            "a full disk needs a small real filesystem: `mount -t tmpfs` failed "
            f"(needs root or CAP_SYS_ADMIN): {proc.stderr.strip()}"
        )
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


def _fill(directory: Path, leave: int) -> Path:
    """Fill the filesystem of ``directory`` until ``leave`` bytes are free."""
    st = os.statvfs(directory)
    filler = directory / "filler"
    with open(filler, "wb") as fh:
        fh.write(b"\0" * max(0, st.f_bavail * st.f_frsize - leave))
    return filler


def _temporaries(directory: Path) -> list[Path]:
    return [p for p in directory.rglob("*") if ".tmp-" in p.name]


# Run in a child, so that the old writer's segfault is a failed assertion, not a dead suite.
_WRITE_FULL = """
import json, os, sys
from trajlib.library import read_library, write_library
lib, target, levels = read_library(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])
d = os.path.dirname(target)
out = []
for leave in levels:
    st = os.statvfs(d)
    with open(os.path.join(d, "filler"), "wb") as fh:
        fh.write(b"\\0" * max(0, st.f_bavail * st.f_frsize - leave))
    try:
        write_library(target, lib)
        out.append([leave, "written", ""])
    except Exception as exc:  # the parent checks which
        out.append([leave, type(exc).__name__, str(exc)])
    os.remove(os.path.join(d, "filler"))
print(json.dumps(out))
"""


def test_full_disk_is_a_clean_write_error(tmpfs):
    target = tmpfs / "lib.h5"
    shutil.copy(OLDER, target)
    old = target.read_bytes()
    proc = subprocess.run(
        [sys.executable, "-c", _WRITE_FULL, str(COMMITTED), str(target), str(list(LEFT_FREE))],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=CLI_TIMEOUT,
    )
    assert proc.returncode == 0, f"exit {proc.returncode}: {proc.stderr[-2000:]}"
    results = json.loads(proc.stdout)
    assert [r[0] for r in results] == list(LEFT_FREE)
    for leave, kind, message in results:
        assert kind == "LibraryWriteError", (leave, kind, message)
        assert "No space left on device" in message and "\n" not in message
    assert issubclass(LibraryWriteError, OSError)  # callers that catch OSError still do
    assert target.read_bytes() == old  # the old library is intact
    assert sorted(p.name for p in tmpfs.iterdir()) == ["lib.h5"]  # no temporary
    # With room, the same write succeeds and reads back identical.
    write_library(target, read_library(COMMITTED))
    assert data_digests(read_library(target)) == data_digests(read_library(COMMITTED))


def test_build_on_a_full_disk_exits_4_and_keeps_the_old_library(finished, tmpfs):
    out = _copy_build(finished, tmpfs)  # its shards: the build only assembles and writes
    shutil.copy(OLDER, out)
    old = out.read_bytes()
    filler = _fill(tmpfs, LEFT_FREE[1])
    t0 = time.perf_counter()
    proc = _cli(*_build_args(out, "--force"))
    _one_line_error(proc, EXIT_LIBRARY, "LibraryWriteError", "No space left on device")
    assert time.perf_counter() - t0 < CLI_TIMEOUT
    assert out.read_bytes() == old and not _temporaries(tmpfs)
    assert out.with_name(out.name + PARTS).is_dir()  # the shards, for the rerun
    filler.unlink()
    proc = _cli(*_build_args(out, "--force"))
    assert proc.returncode == EXIT_OK, proc.stderr
    assert data_digests(read_library(out)) == data_digests(read_library(finished[0]))
    assert not _temporaries(tmpfs) and not out.with_name(out.name + PARTS).exists()


# --- item 3: CLI input that gave tracebacks --------------------------------------------------


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("build", "{binary}", "--out", "{tmp}/x.h5"), "not UTF-8"),
        (("build", str(TINY), "--out", ""), "`--out` must name a file, but got ''"),
        (("build", str(TINY), "--out", "/"), "`--out` must name a file, but got '/'"),
        (("build", str(TINY), "--out", "{tmp}"), "is a directory"),
        (("build", str(TINY), "--out", "{tmp}/x.h5", "--scheduler", "not a url"), "'not a url'"),
        (("build", str(TINY), "--out", "{tmp}/x.h5", "--scheduler", "tcp://127.0.0.1"), "PORT"),
    ],
)
def test_bad_cli_input_is_a_one_line_usage_error(tmp_path, args, needle):
    binary = tmp_path / "spec.toml"
    binary.write_bytes(bytes(range(256)))
    args = [a.format(binary=binary, tmp=tmp_path) for a in args]
    t0 = time.perf_counter()
    proc = _cli(*args, timeout=30)  # the old bad-scheduler path hung for 60 s
    _one_line_error(proc, EXIT_SPEC, needle)
    assert time.perf_counter() - t0 < 15
    assert sorted(p.name for p in tmp_path.iterdir()) == ["spec.toml"]  # nothing created


# --- item 4: the stale work directory --------------------------------------------------------


def test_up_to_date_rerun_removes_the_finished_builds_work_directory(finished, tmp_path):
    out = _copy_build(finished, tmp_path)
    parts = out.with_name(out.name + PARTS)
    spec = load_spec(TINY)
    rep = build(spec, out, workers=1, keep_parts=True)  # asked to keep them: kept
    assert rep.up_to_date and not rep.removed_parts and parts.is_dir()
    rep = build(spec, out, workers=1)
    assert rep.up_to_date and rep.removed_parts and not parts.exists()
    # A build of another spec to the same path is no longer refused by those shards.
    other = load_spec(TINY, ["heldout.midpoints=false", "heldout.random_points=0"])
    shutil.copytree(finished[1], parts)  # left again, as by a kill after the final rename
    rep = build(other, out, workers=1)
    assert not rep.up_to_date and rep.solved == 12 and rep.heldout == 0
    assert not parts.exists()


def test_up_to_date_rerun_keeps_an_unfinished_build_of_another_spec(finished, tmp_path):
    out = _copy_build(finished, tmp_path, parts=False)
    parts = out.with_name(out.name + PARTS)
    other = load_spec(TINY, ["heldout.seed=12"])
    ShardStore(parts, other)  # the work directory of another, unfinished build
    rep = build(load_spec(TINY), out, workers=1)
    assert rep.up_to_date and not rep.removed_parts and (parts / "spec.json").exists()


CUBE = ["axes.gamma.count=2", "heldout.midpoints=false", "heldout.random_points=0"]


def test_a_work_directory_resumes_only_in_its_own_axis_order(tmp_path):
    """Shards hold flat grid indices: in another axis order those name other points.

    On a 2 x 2 x 2 grid both orders have the same shards with the same indices, so only
    the recorded order tells them apart (without it a resumed build published durations
    0.9 ms off a fresh build's, and passed validation).
    """
    raw = apply_overrides(tomllib.loads(TINY.read_text()), CUBE)
    spec = parse_spec(raw)
    raw["axes"] = dict(reversed(raw["axes"].items()))
    other = parse_spec(raw)
    assert other.axis_names == spec.axis_names[::-1] and other.shape == spec.shape == (2, 2, 2)
    assert other.sha256 == spec.sha256  # the same library...
    assert other.layout_sha256 != spec.layout_sha256  # ...laid out otherwise
    tasks = plan_grid(other)
    assert [(t.name, t.ids.tolist()) for t in tasks] == [
        (t.name, t.ids.tolist()) for t in plan_grid(spec)
    ]
    assert not np.array_equal(tasks[0].points, plan_grid(spec)[0].points)
    out = tmp_path / "cube.h5"
    assert build(spec, out, workers=1, keep_parts=True).solved == 8
    work = out.with_name(out.name + PARTS)
    with pytest.raises(WorkDirError, match=r"axes in another order \(\['gamma', 'dx', 'dl'\]"):
        ShardStore(work, other)
    assert all(ShardStore(work, spec).load(t) is not None for t in tasks)
    # A work directory whose spec.json has no axis order (written by an earlier version):
    # its shards are solved again, never taken for the other order's points.
    meta = json.loads((work / "spec.json").read_text())
    del meta["axes"]
    (work / "spec.json").write_text(json.dumps(meta))
    store = ShardStore(work, other)
    assert [store.load(t) for t in tasks] == [None] * len(tasks)
    assert json.loads((work / "spec.json").read_text())["axes"] == ["dl", "dx", "gamma"]
    out.unlink()
    resumed = build(other, out, workers=1)
    assert resumed.solved == 8  # nothing taken from the shards of the other order
    fresh = read_library(build(other, tmp_path / "fresh.h5", workers=1).path)
    np.testing.assert_array_equal(read_library(out).duration, fresh.duration)
    # a library in one order is up to date for that order only
    assert build(other, out, workers=1).up_to_date
    again = build(spec, out, workers=1)
    assert not again.up_to_date and again.solved == 8
    assert read_library(out).axis_names == spec.axis_names


# --- item 6: a typo must not replace a good library ------------------------------------------


def test_unphysical_constant_is_refused_before_any_solve(finished, tmp_path):
    out = _copy_build(finished, tmp_path, parts=False)
    good = out.read_bytes()
    proc = _cli(*_build_args(out, "--set", "constants.gait_apex=-0.8"))
    _one_line_error(proc, EXIT_SPEC, "`constants.gait_apex`", "> params.l0 = 0.5 m", "-0.8")
    assert out.read_bytes() == good and sorted(p.name for p in tmp_path.iterdir()) == [out.name]


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("params.l0=0.9", "`constants.gait_apex` must be > params.l0 = 0.9 m"),  # its default 0.8
        ("axes.gamma.values=[0.07, 1.6]", "`axes.gamma.values` must all be in (-pi/2, pi/2)"),
        ("constants.T=0", "`constants.T` must be > 0 s, but got 0.0"),
    ],
)
def test_inputs_outside_their_own_range_are_refused(override, needle):
    raw = tomllib.loads(TINY.read_text())
    del raw["constants"]["gait_apex"]  # so that the default applies
    raw["params"] = {"l_min": 0.3}
    with pytest.raises(GridSpecError) as info:
        parse_spec(apply_overrides(raw, [override]))
    assert needle in str(info.value)


def test_nothing_converged_does_not_replace_a_good_library(finished, tmp_path):
    out = _copy_build(finished, tmp_path, parts=False)
    good = out.read_bytes()
    proc = _cli(*_build_args(out, "--set", "solver.time_limit=1e-6"))  # no solve can finish
    _one_line_error(proc, EXIT_INVALID, "none of the 12 entries converged", "--force")
    assert out.read_bytes() == good


# --- item 7: overrides and options that must be refused --------------------------------------


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("build", str(TINY), "--out", "{tmp}/x.h5", "--set", "axes.dx.values=[false, true]"),
         "`axes.dx.values[0]` is expected to be a finite number, but got False"),
        (("build", str(TINY), "--out", "{tmp}/x.h5", "--set", "params.m=true"), "`params.m`"),
        (("validate", str(COMMITTED), "--min-converged", "nan"), "`--min-converged`"),
        (("validate", str(COMMITTED), "--min-converged", "5"), "in [0, 1], but got 5.0"),
        (("validate", str(COMMITTED), "--max-residual", "inf"), "`--max-residual`"),
    ],
)  # fmt: skip
def test_booleans_and_non_finite_numbers_are_usage_errors(tmp_path, args, needle):
    proc = _cli(*(a.format(tmp=tmp_path) for a in args))
    _one_line_error(proc, EXIT_SPEC, needle)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("value", [float("nan"), 5.0, -0.1, True, float("inf")])
def test_validate_library_refuses_a_bad_fraction(value):
    with pytest.raises(ParameterError, match="`min_converged` must be a fraction in"):
        validate_library(COMMITTED, min_converged=value)
