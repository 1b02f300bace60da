"""The library file format: committed 1.0.0 and 1.1.0 files, round trip, corruption, lookup."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest

from jobs.build_library import EXIT_INVALID, EXIT_LIBRARY  # validate: fails; damaged
from trajlib import CONSTRAINED_CODES, CONSTRAINT_NAMES
from trajlib.library import (
    ERROR_CHANNELS,
    MARGIN_NAMES,
    METHOD_CODES,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    SEED_CODES,
    IncompleteLibraryError,
    LibraryCorruptError,
    LibraryFormatError,
    LibraryUnreadableError,
    SchemaVersionError,
    atomic_publish,
    data_digests,
    read_library,
    remove_stale_temporaries,
    validate_library,
    write_library,
)
from trajlib.library.lookup import (
    InfeasibleCellError,
    OutsideGridError,
    StanceLookup,
    UnconvergedCellError,
)

DATA = Path(__file__).parent / "data"
# One committed library per schema version; the newest is the one damaged below. Rebuild
# with: python -m jobs.build_library build tests/data/tiny.toml -j 1 --no-progress \
#       --out tests/data/stance-library-<version>.h5
COMMITTED_VERSIONS = ("1.0.0", "1.1.0", "1.2.0")
COMMITTED = DATA / f"stance-library-{SCHEMA_VERSION}.h5"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lib():
    return read_library(COMMITTED)


def _validate_cli(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "jobs.build_library", "validate", str(path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )


# --- the committed library (backward compatibility) -------------------------------------


def test_every_schema_version_has_a_committed_library():
    assert SCHEMA_VERSION in COMMITTED_VERSIONS
    for v in COMMITTED_VERSIONS:
        assert (DATA / f"stance-library-{v}.h5").stat().st_size < 200_000


@pytest.mark.parametrize("version", COMMITTED_VERSIONS)
def test_committed_library_reads_and_validates(version):
    path = DATA / f"stance-library-{version}.h5"
    lib = read_library(path)
    assert lib.attrs["schema"] == SCHEMA_NAME
    assert lib.attrs["schema_version"] == version
    assert lib.shape == (3, 2, 2)
    assert lib.axis_names == ("gamma", "dx", "dl")
    assert [a.units for a in lib.axes] == ["rad", "m/s", "m/s"]
    assert lib.flat.shape == (3, 2, 2, 2, 4, 33) and lib.psi.shape == (3, 2, 2, 3, 33)
    assert lib.converged.all()
    # Nonlinear free-time stance near the nominal hop lasts about the passive 0.26 s.
    assert np.all((lib.duration > 0.2) & (lib.duration < 0.32))
    assert lib.cost["rho_u"] > 0 and lib.cost["free_time"] is True
    # Every entry starts at the rest leg length with its axis' touchdown angle.
    np.testing.assert_allclose(lib.flat[..., 0, 0, 0], lib.params.l0, rtol=0, atol=1e-9)
    gamma = lib.axes[0].values[:, None, None]
    np.testing.assert_allclose(lib.flat[..., 1, 0, 0], np.broadcast_to(gamma, lib.shape), atol=1e-9)
    # ψ relative to touchdown starts at 0.
    np.testing.assert_allclose(lib.psi[..., 0, 0], 0.0, atol=1e-12)
    if version == "1.0.0":
        # Written before the seed and method records: read as 0, unknown.
        assert np.all(lib.records["seed"] == 0) and np.all(lib.records["method"] == 0)
    else:
        seeds = set(np.unique(lib.records["seed"]).tolist())
        assert seeds <= {SEED_CODES["warm"], SEED_CODES["exact"]} and SEED_CODES["warm"] in seeds
        np.testing.assert_array_equal(
            lib.records["warm_from"] >= 0, lib.records["seed"] == SEED_CODES["warm"]
        )
        assert np.all(lib.records["method"] == METHOD_CODES["collocation"])
    if version < "1.2.0":  # before the constrained records: read as 0, an unconstrained build
        for name in ("constrained", "active_mask", "binding_mask"):
            assert np.all(lib.records[name] == 0)
    else:  # built with problem.constrained and mu = 0.5: every entry a converged constrained plan
        assert lib.grid_spec["problem"]["constrained"] is True and lib.params.mu == 0.5
        assert np.all(lib.records["constrained"] == CONSTRAINED_CODES["converged"])
        friction = 1 << CONSTRAINT_NAMES.index("friction")
        assert np.any(lib.records["active_mask"] & friction)
        assert np.all(lib.records["binding_mask"] == 0)
    rep = validate_library(path)
    assert rep.ok, rep.problems
    assert _validate_cli(path).returncode == 0


def test_old_version_round_trips_as_the_current_one(tmp_path):
    old = read_library(DATA / "stance-library-1.0.0.h5")
    again = read_library(write_library(tmp_path / "upgraded.h5", old))
    assert again.attrs["schema_version"] == SCHEMA_VERSION
    assert data_digests(again) == data_digests(old)


def test_lookup_reproduces_grid_nodes_exactly(lib):
    look = StanceLookup(lib)
    idx = (1, 0, 1)
    point = [a.values[i] for a, i in zip(lib.axes, idx, strict=True)]
    smp = look.interpolate(point)
    assert smp.duration[0] == lib.duration[idx]
    np.testing.assert_array_equal(smp.flat[0], lib.flat[idx])
    traj = look.query(dict(zip(lib.axis_names, point, strict=True))).trajectory
    T = lib.duration[idx]
    t = lib.s * T
    ch = traj.evaluate(t, ("l", "dl", "ddl"))
    np.testing.assert_allclose(ch["l"], lib.flat[idx][0, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(ch["dl"], lib.flat[idx][0, 1] / T, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(ch["ddl"], lib.flat[idx][0, 2] / T**2, rtol=1e-12, atol=1e-7)


def test_lookup_is_exact_for_multilinear_data(lib):
    """Data that are multilinear in the axes are reproduced exactly anywhere in the grid."""
    rng = np.random.default_rng(0)
    X = np.meshgrid(*(a.values for a in lib.axes), indexing="ij")
    c = rng.normal(size=(4,))
    T = 0.25 + 0.1 * X[0] - 0.05 * X[1] + 0.02 * X[2] + 0.3 * X[0] * X[1]
    flat = c[0] + c[1] * X[0] + c[2] * X[1] * X[2] + c[3] * X[0] * X[1] * X[2]
    syn = replace(
        lib,
        duration=T,
        flat=np.broadcast_to(flat[..., None, None, None], lib.flat.shape).copy(),
        psi=np.broadcast_to(flat[..., None, None], lib.psi.shape).copy(),
    )
    look = StanceLookup(syn)
    lo = np.array([a.values[0] for a in lib.axes])
    hi = np.array([a.values[-1] for a in lib.axes])
    x = lo + (hi - lo) * rng.random((50, 3))
    smp = look.interpolate(x)
    g, dx, dl = x.T
    np.testing.assert_allclose(
        smp.duration, 0.25 + 0.1 * g - 0.05 * dx + 0.02 * dl + 0.3 * g * dx, rtol=1e-13
    )
    exact = c[0] + c[1] * g + c[2] * dx * dl + c[3] * g * dx * dl
    np.testing.assert_allclose(smp.flat[:, 0, 0, 0], exact, rtol=1e-12, atol=1e-12)


def test_lookup_refuses_outside_grid_and_unconverged_cells(lib):
    look = StanceLookup(lib)
    inside = {a.name: float(a.values.mean()) for a in lib.axes}
    assert look.query(inside).trajectory.duration > 0
    with pytest.raises(OutsideGridError, match="gamma"):
        look.query({**inside, "gamma": lib.axes[0].values[-1] + 0.01})
    status = lib.records["status"].copy()
    status[0, 0, 0] = 10  # a timeout at one corner of cell (0, 0, 0)
    flat, psi, T = lib.flat.copy(), lib.psi.copy(), lib.duration.copy()
    flat[0, 0, 0], psi[0, 0, 0], T[0, 0, 0] = np.nan, np.nan, np.nan
    broken = replace(lib, records={**lib.records, "status": status}, flat=flat, psi=psi, duration=T)
    look = StanceLookup(broken)
    assert not look.cell_ok[0, 0, 0] and look.cell_ok[1, 0, 0]
    with pytest.raises(UnconvergedCellError, match="did not converge"):
        look.query({"gamma": 0.08, "dx": 0.4, "dl": -2.45})
    assert look.query({"gamma": 0.10, "dx": 0.4, "dl": -2.45}).trajectory.duration > 0


def test_lookup_reports_feasibility_of_the_cell(lib):
    look = StanceLookup(lib, require_feasible=True)
    point = {"gamma": 0.08, "dx": 0.4, "dl": -2.45}
    r = look.query(point)
    assert r.feasible is True and set(r.margins) == set(MARGIN_NAMES)
    corners = tuple(slice(0, 2) for _ in lib.shape)
    for m in MARGIN_NAMES:
        assert r.margins[m] == lib.records[f"margin_{m}"][corners].min() >= 0
    # One corner marked infeasible (as a failed friction check would): flagged, or refused.
    feasible = lib.records["feasible"].copy()
    margin = lib.records["margin_friction"].copy()
    feasible[1, 1, 0], margin[1, 1, 0] = 0, -0.05
    bad = replace(lib, records={**lib.records, "feasible": feasible, "margin_friction": margin})
    r = StanceLookup(bad).query(point)
    assert r.feasible is False and r.margins["friction"] == -0.05
    assert StanceLookup(bad).query({**point, "gamma": 0.10}).feasible is False
    with pytest.raises(InfeasibleCellError, match=r"cell \(0, 0, 0\).*friction"):
        StanceLookup(bad, require_feasible=True).query(point)
    flags, margins = StanceLookup(bad).feasibility([[0.08, 0.4, -2.45]])
    assert flags.tolist() == [False] and margins["friction"].tolist() == [-0.05]


def test_error_estimate_per_cell(lib):
    look = StanceLookup(lib)
    est = look.query({"gamma": 0.08, "dx": 0.4, "dl": -2.45}).error_estimate
    assert set(est) == set(ERROR_CHANNELS)
    assert all(v is not None and v > 0 for v in est.values())
    assert est["T"] < 1e-3  # s


# --- writer -------------------------------------------------------------------------------


def test_round_trip_is_bit_identical(lib, tmp_path):
    out = write_library(tmp_path / "copy.h5", lib)
    again = read_library(out)
    assert data_digests(again, reproducible_only=False) == data_digests(
        lib, reproducible_only=False
    )
    assert again.grid_spec == lib.grid_spec and again.params == lib.params
    assert [p.name for p in tmp_path.iterdir()] == ["copy.h5"]  # no temp file left


def test_writer_refuses_data_at_failed_entries(lib, tmp_path):
    status = lib.records["status"].copy()
    status[0, 0, 0] = 1
    bad = replace(lib, records={**lib.records, "status": status})
    with pytest.raises(LibraryFormatError, match="failures must be NaN"):
        write_library(tmp_path / "bad.h5", bad)
    assert not (tmp_path / "bad.h5").exists()
    assert list(tmp_path.iterdir()) == []


# --- damaged files ---------------------------------------------------------------------------


def _expect_rejected(path: Path, exc_type, match: str, code: int = EXIT_INVALID):
    """read_library raises ``exc_type``; validate exits ``code`` and names the error.

    A damaged file (any LibraryCorruptError) exits 4, like a missing one; a readable file
    of another schema version, or an incomplete one, exits 1.
    """
    with pytest.raises(exc_type, match=match):
        read_library(path)
    rep = validate_library(path)
    assert not rep.ok and rep.readable == (code != EXIT_LIBRARY)
    proc = _validate_cli(path)
    assert proc.returncode == code, proc.stdout + proc.stderr
    assert exc_type.__name__ in proc.stderr


def test_truncated_file_is_unreadable(tmp_path):
    path = tmp_path / "truncated.h5"
    data = COMMITTED.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    _expect_rejected(path, LibraryUnreadableError, "truncated", EXIT_LIBRARY)


def test_missing_or_non_hdf5_file_is_unreadable(tmp_path):
    text = tmp_path / "notes.h5"
    text.write_text("not an HDF5 file\n")
    _expect_rejected(text, LibraryUnreadableError, "not a readable HDF5", EXIT_LIBRARY)
    _expect_rejected(tmp_path / "missing.h5", FileNotFoundError, "no library", EXIT_LIBRARY)


def test_flipped_byte_in_data_is_rejected(tmp_path):
    path = tmp_path / "flipped.h5"
    shutil.copy(COMMITTED, path)
    with h5py.File(path, "r") as f:
        info = f["entries/flat"].id.get_chunk_info(0)
    raw = bytearray(path.read_bytes())
    raw[info.byte_offset + info.size // 2] ^= 0x01
    path.write_bytes(bytes(raw))
    _expect_rejected(path, LibraryCorruptError, "entries/flat", EXIT_LIBRARY)


def test_flipped_byte_in_metadata_is_rejected(tmp_path):
    path = tmp_path / "meta.h5"
    shutil.copy(COMMITTED, path)
    raw = bytearray(path.read_bytes())
    pos = raw.find(b"consistent")  # the `convention` attribute's value
    assert pos > 0
    raw[pos] ^= 0x20
    path.write_bytes(bytes(raw))
    _expect_rejected(path, LibraryCorruptError, "damaged|readable", EXIT_LIBRARY)


@pytest.mark.parametrize(
    ("attr", "value", "match"),
    [("schema_version", "2.0.0", "not supported"), ("schema", "someone-else/library", "schema")],
)
def test_wrong_schema_is_rejected(tmp_path, attr, value, match):
    path = tmp_path / "other.h5"
    shutil.copy(COMMITTED, path)
    with h5py.File(path, "a") as f:
        f.attrs[attr] = value
    _expect_rejected(path, SchemaVersionError, match)


def test_incomplete_file_is_rejected(tmp_path):
    path = tmp_path / "incomplete.h5"
    shutil.copy(COMMITTED, path)
    with h5py.File(path, "a") as f:
        f.attrs["complete"] = np.int8(0)
    _expect_rejected(path, IncompleteLibraryError, "complete")


def test_checksum_manifest_catches_rewritten_data(tmp_path):
    """A valid HDF5 write that changes data (Fletcher32 recomputed) fails the SHA-256 manifest."""
    path = tmp_path / "edited.h5"
    shutil.copy(COMMITTED, path)
    with h5py.File(path, "a") as f:
        f["entries/duration"][0, 0, 0] += 1e-9
    _expect_rejected(path, LibraryCorruptError, "SHA-256 of `/entries/duration`", EXIT_LIBRARY)


_SLOW_PUBLISHER = """
import sys, time
from pathlib import Path
from trajlib.library import atomic_publish

def write(tmp):
    tmp.write_bytes(b"partial")
    print(tmp, flush=True)
    time.sleep(60)

atomic_publish(Path(sys.argv[1]), write)
"""


def test_temporary_of_a_killed_publisher_is_swept_by_the_next(tmp_path):
    target = tmp_path / "lib.h5"
    target.write_bytes(b"old")
    # a live publisher, mid-write: its temporary must survive the sweep
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _SLOW_PUBLISHER, str(target)], stdout=subprocess.PIPE, text=True
        )
        for _ in range(2)
    ]
    live, dead = procs
    # a killed earlier run with this process's pid (PID 1 in a container), and names
    # this module never makes (kept, and no error: the pid overflows os.kill)
    own_stale = tmp_path / f".lib.h5.tmp-{os.getpid()}-0123abcd"
    own_stale.write_bytes(b"partial")
    foreign = [tmp_path / ".lib.h5.tmp-99999999999999999999-abcd", tmp_path / ".lib.h5.tmp-x"]
    for f in foreign:
        f.write_bytes(b"not ours")
    try:
        live_tmp = Path(live.stdout.readline().strip())
        dead_tmp = Path(dead.stdout.readline().strip())
        dead.kill()  # SIGKILL: no cleanup handler runs
        dead.wait(timeout=30)
        assert dead_tmp.exists() and live_tmp.exists()
        assert target.read_bytes() == b"old"

        atomic_publish(target, lambda tmp: tmp.write_bytes(b"new"))
        assert target.read_bytes() == b"new"
        assert not dead_tmp.exists() and not own_stale.exists()
        assert live_tmp.exists() and all(f.exists() for f in foreign)
    finally:
        for proc in procs:
            proc.kill()
            proc.wait(timeout=30)
    assert remove_stale_temporaries(target) == [live_tmp]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["lib.h5", *(f.name for f in foreign)]
    )
