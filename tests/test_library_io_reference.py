"""The library file I/O (trajlib.library write, read, container, validate, publish) against
references written out in the test.

References: a hand-built 3 x 3 library of 3 time samples whose every array is written out
below; the file the writer makes, opened with raw h5py (dataset names, dtypes, shapes,
values, chunks, filters, every attribute and its exact value, SHA-256 of every dataset
recomputed with hashlib), and the chunks of a 10100-point held-out set and of a long time
axis; the same library written with raw h5py for the reader; every refusal of the reader,
the container and the validator with its exact message; the validator's summary counted
by hand, with each comparison at its limit and one step beyond; the publisher's
temporary, fsyncs, rename and what a failure leaves behind; the writer's git revision
against a scratch git repository (also as the working directory) and a simulated hung
git; its package version against a distribution put first on sys.path.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import importlib.metadata
import json
import os
import platform
import re
import subprocess
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy

from trajlib.library import container, publish, read, validate, write
from trajlib.library.digest import ATTRS_KEY, _attrs_digest
from trajlib.library.schema import (
    IncompleteLibraryError,
    LibraryCorruptError,
    LibraryFormatError,
    LibraryUnreadableError,
    LibraryWriteError,
    SchemaVersionError,
)
from trajlib.model.errors import ParameterError
from trajlib.model.params import HopperParams

# --- the hand-built library --------------------------------------------------------------

G = (3, 3)
N = 3
NAN = float("nan")
CHANNELS = [
    "l",
    "dl",
    "ddl",
    "dddl",
    "gamma",
    "dgamma",
    "ddgamma",
    "dddgamma",
    "psi",
    "dpsi",
    "F",
    "tau",
    "T",
]
CHANNEL_UNITS = {
    "l": "m",
    "dl": "m/s",
    "ddl": "m/s^2",
    "dddl": "m/s^3",
    "gamma": "rad",
    "dgamma": "rad/s",
    "ddgamma": "rad/s^2",
    "dddgamma": "rad/s^3",
    "psi": "rad",
    "dpsi": "rad/s",
    "F": "N",
    "tau": "N*m",
    "T": "s",
}
RECORD_DTYPES = {
    "status": "|i1",
    "message": "|S120",
    "max_residual": "<f8",
    "bc_residual": "<f8",
    "cost": "<f8",
    "duration": "<f8",
    "iterations": "<i4",
    "branch": "|i1",
    "n_nodes": "<i4",
    "solve_time": "<f8",
    "warm_from": "<i8",
    "seed": "|i1",
    "method": "|i1",
    "feasible": "|i1",
    "constrained": "|i1",
    "active_mask": "|u1",
    "binding_mask": "|u1",
    "margin_normal_force": "<f8",
    "margin_friction": "<f8",
    "margin_leg_force": "<f8",
    "margin_hip_torque": "<f8",
    "margin_leg_length": "<f8",
}
MARGINS = ("normal_force", "friction", "leg_force", "hip_torque", "leg_length")
# Status per entry: 7 converged, (2, 1) hit max nodes (1), (2, 2) raised (13).
STATUS = [[0, 0, 0], [0, 0, 0], [0, 1, 13]]
CONVERGED = np.array(STATUS) == 0
FEASIBLE = [[1, 1, 0], [1, 1, 1], [0, 1, 1]]  # 5 converged and feasible: (2, 1) failed
RESIDUAL = [[1e-7, 2e-7, 3e-7], [4e-7, 7e-7, 5e-7], [6e-7, 5e-2, 9.0]]  # worst converged: 7e-7
BC_RESIDUAL = [[1e-9, 8e-9, 2e-9], [3e-9, 4e-9, 5e-9], [6e-9, 1.0, 2.0]]  # worst converged: 8e-9
COST = {"rho_u": 10000.0, "free_time": True, "rho_t": None, "w_l": 1.0}
COST_JSON = '{"free_time":true,"rho_t":null,"rho_u":10000.0,"w_l":1.0}'
CONSTANTS = {"gait_dx": 0.4, "dpsi0": NAN}
CONSTANTS_JSON = '{"dpsi0":NaN,"gait_dx":0.4}'
GRID_SPEC = {"solver": {"tol": 1e-6, "max_nodes": 20}, "axes": {"b": {"units": "rad"}}}
GRID_SPEC_JSON = '{"axes":{"b":{"units":"rad"}},"solver":{"max_nodes":20,"tol":1e-06}}'
PARAMS = {"m": 1.5, "k": 210.0}


def _entry_data() -> dict[str, np.ndarray]:
    """flat, psi, duration: distinct values at converged entries, NaN at the two failures."""
    idx = np.arange(9.0).reshape(G)
    flat = 0.5 + 0.001 * np.arange(9 * 2 * 4 * N, dtype="f8").reshape(G + (2, 4, N))
    psi = -0.25 + 0.002 * np.arange(9 * 3 * N, dtype="f8").reshape(G + (3, N))
    duration = 0.2 + 0.01 * idx
    for a in (flat, psi, duration):
        a[~CONVERGED] = NAN
    return {"entries/flat": flat, "entries/psi": psi, "entries/duration": duration}


def _records() -> dict[str, np.ndarray]:
    idx = np.arange(9).reshape(G)
    rec = {
        "status": np.array(STATUS, dtype="i1"),
        "message": np.where(
            CONVERGED, b"ok", np.array([[b""] * 3, [b""] * 3, [b"", b"max nodes", b"boom"]])
        ).astype("S120"),
        "max_residual": np.array(RESIDUAL),
        "bc_residual": np.array(BC_RESIDUAL),
        "cost": np.where(CONVERGED, 3.0 + idx, NAN),
        "duration": np.where(CONVERGED, 0.2 + 0.01 * idx, NAN),
        "iterations": (4 + idx).astype("i4"),
        "branch": np.full(G, 2, dtype="i1"),
        "n_nodes": (100 + idx).astype("i4"),
        "solve_time": 0.01 * (1 + idx),
        "warm_from": (idx - 1).astype("i8"),
        "seed": np.where(idx == 0, 2, 1).astype("i1"),
        "method": np.ones(G, dtype="i1"),
        "feasible": np.array(FEASIBLE, dtype="i1"),
        "constrained": np.zeros(G, dtype="i1"),
        "active_mask": (idx % 4).astype("u1"),
        "binding_mask": np.zeros(G, dtype="u1"),
    }
    for i, m in enumerate(MARGINS):
        rec[f"margin_{m}"] = 0.1 * (i + 1) + 0.001 * idx
    return rec


def _heldout(*, estimates: bool = True) -> dict[str, np.ndarray]:
    error = np.full((3, 13), NAN)  # point 1's direct solve failed: NaN
    error[0] = 1e-3 * np.arange(1.0, 14.0)
    error[2] = 0.5e-3 * np.arange(1.0, 14.0)
    error[2, 7] = NAN  # one channel not evaluated: the point is not evaluated
    cell_error = np.full((2, 2, 13), NAN)
    if estimates:
        cell_error[0, 0] = 2.5 * error[0]
        cell_error[1, 0] = 2.5 * error[0] / 2
        cell_error[0, 1] = 1e-5  # one channel without an estimate: no estimate for the cell
        cell_error[0, 1, 5] = NAN
    return {
        "points": np.array([[0.25, -0.375], [0.75, 1.5], [0.125, 0.0]]),
        "kind": np.array([0, 1, 1], dtype="i1"),
        "cell": np.array([[0, 0], [1, 1], [0, 0]], dtype="i4"),
        "status": np.array([0, 2, 0], dtype="i1"),
        "solve_time": np.array([0.03, 0.04, 0.05]),
        "error": error,
        "cell_error": cell_error,
    }


def _arrays(*, heldout: bool = True, estimates: bool = True) -> dict[str, np.ndarray]:
    """Every dataset of the hand-built library, path → array in its stored dtype."""
    out = {
        "axes/a": np.array([0.0, 0.5, 1.0]),
        "axes/b": np.array([-1.0, 0.25, 2.0]),
        "time/s": np.array([0.0, 0.5, 1.0]),
        **_entry_data(),
    }
    out.update({f"records/{k}": v for k, v in _records().items()})
    if heldout:
        out.update({f"heldout/{k}": v for k, v in _heldout(estimates=estimates).items()})
    return out


def _library(arrays: dict[str, np.ndarray] | None = None, **over) -> container.StanceLibrary:
    arr = _arrays() if arrays is None else arrays
    held = None
    if "heldout/points" in arr:
        held = container.HeldOut(
            **{k.split("/")[1]: v for k, v in arr.items() if k.startswith("heldout/")},
            safety_factor=2.5,
            seed=7,
        )
    fields = dict(
        axes=(
            container.Axis("a", arr["axes/a"], "m", "first axis"),
            container.Axis("b", arr["axes/b"], "rad"),
        ),
        s=arr["time/s"],
        flat=arr["entries/flat"],
        psi=arr["entries/psi"],
        duration=arr["entries/duration"],
        records={k.split("/")[1]: v for k, v in arr.items() if k.startswith("records/")},
        params=HopperParams(**PARAMS),
        cost=dict(COST),
        convention="consistent",
        constants=dict(CONSTANTS),
        grid_spec=json.loads(json.dumps(GRID_SPEC)),
        heldout=held,
    )
    fields.update(over)
    return container.StanceLibrary(**fields)


def sha(arr: np.ndarray) -> str:
    """SHA-256 of dtype string, shape and little-endian C-order bytes (the manifest rule)."""
    a = np.ascontiguousarray(arr)
    if a.dtype.kind in "fiub":
        a = a.astype(a.dtype.newbyteorder("<"))
    return hashlib.sha256(f"{a.dtype.str}{a.shape}".encode() + a.tobytes()).hexdigest()


def same(a, b) -> bool:
    """Equal arrays, NaN equal to NaN, same dtype."""
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype.kind == "f":
        return bool(np.array_equal(a, b, equal_nan=True))
    return bool(np.array_equal(a, b))


def _one_line(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {' '.join(str(exc).split())}"


# --- the writer's file, read with raw h5py ----------------------------------------------


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """The hand-built library written by write_library: (path, time before, time after)."""
    path = tmp_path_factory.mktemp("written") / "lib.h5"
    before = dt.datetime.now(dt.UTC).replace(microsecond=0)
    out = write.write_library(str(path), _library())
    after = dt.datetime.now(dt.UTC)
    assert out == path and isinstance(out, Path)
    return path, before, after


def _git(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=False)


def test_root_attributes_written_out(written):
    path, before, after = written
    with h5py.File(path, "r") as f:
        a = dict(f.attrs)
        assert set(a) == {
            "schema",
            "schema_version",
            "complete",
            "package_version",
            "git_revision",
            "python_version",
            "numpy_version",
            "scipy_version",
            "h5py_version",
            "hdf5_version",
            "created",
            "params",
            "cost",
            "convention",
            "constants",
            "grid_spec",
            "axis_names",
            "time_samples",
            "time_grid",
            "manifest",
        }
        assert a["schema"] == "hopper-trajlib/stance-library"
        assert a["schema_version"] == "1.2.0"
        assert a["complete"] == 1 and a["complete"].dtype == np.int8
        assert a["time_samples"] == 3 and a["time_samples"].dtype == np.int64
        assert a["time_grid"] == "uniform normalised time s = t/T, linspace(0, 1, time_samples)"
        assert a["convention"] == "consistent"
        assert a["axis_names"] == '["a","b"]'
        assert a["cost"] == COST_JSON
        assert a["constants"] == CONSTANTS_JSON
        assert a["grid_spec"] == GRID_SPEC_JSON
        full = {**HopperParams().to_dict(), **PARAMS}
        assert a["params"] == json.dumps(full, sort_keys=True, separators=(",", ":"))
        assert a["params"].startswith('{"F_max":100.0,"I_b":1.0,') and " " not in a["params"]
        assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00", a["created"])
        assert before <= dt.datetime.fromisoformat(a["created"]) <= after
        assert a["python_version"] == platform.python_version()
        assert a["numpy_version"] == np.__version__
        assert a["scipy_version"] == scipy.__version__
        assert a["h5py_version"] == h5py.__version__
        assert a["hdf5_version"] == h5py.version.hdf5_version
        assert a["package_version"] == "0.1.0"
        here = Path(write.__file__).resolve().parent
        rev = _git("rev-parse", "HEAD", cwd=here).stdout.strip()
        dirty = _git("status", "--porcelain", "--untracked-files=no", cwd=here).stdout.strip()
        assert a["git_revision"] == rev + ("-dirty" if dirty else "")
        manifest = json.loads(a["manifest"])
        assert manifest.pop(ATTRS_KEY) == _attrs_digest(f)
        assert manifest == {k: sha(v) for k, v in _arrays().items()}
        assert a["manifest"] == json.dumps(
            {**manifest, ATTRS_KEY: _attrs_digest(f)}, sort_keys=True, separators=(",", ":")
        )


def _expected_chunks(name: str, shape: tuple[int, ...]) -> tuple[int, ...]:
    if name.startswith(("entries/", "records/")) or name == "heldout/cell_error":
        return (1,) + shape[1:]  # a chunk spans the last of the 2 grid axes
    return shape  # axes, time, held-out points: one chunk each


def test_datasets_written_out(written):
    path, _, _ = written
    arrays = _arrays()
    with h5py.File(path, "r") as f:
        names = []
        f.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) else None)
        assert sorted(names) == sorted(arrays)
        for name, ref in arrays.items():
            ds = f[name]
            assert ds.dtype.str == ref.dtype.str, name
            assert same(ds[()], ref), name
            assert ds.chunks == _expected_chunks(name, ref.shape), name
            assert ds.compression == "gzip" and ds.compression_opts == 4, name
            assert ds.shuffle and ds.fletcher32, name
            assert ds.attrs["sha256"] == sha(ref), name
        for name, dtype in RECORD_DTYPES.items():
            assert f[f"records/{name}"].dtype.str == dtype
        assert f["entries/flat"].shape == (3, 3, 2, 4, 3)
        assert f["entries/flat"].chunks == (1, 3, 2, 4, 3)
        assert f["heldout/cell_error"].chunks == (1, 2, 13)
        assert f["heldout/kind"].chunks == (3,)
        assert f["heldout/points"].chunks == (3, 2)


def test_heldout_chunks_span_the_points_up_to_one_mib(tmp_path):
    """10100 held-out points: ``error`` (10100 x 13 x 8 B > 1 MiB) is halved along the points,
    the others stay one chunk; the cells' estimates still follow the grid."""
    arr = _arrays()
    take = np.arange(10_100) % 3
    for name in ("points", "kind", "cell", "status", "solve_time", "error"):
        arr[f"heldout/{name}"] = arr[f"heldout/{name}"][take]
    path = write.write_library(tmp_path / "lib.h5", _library(arr))
    with h5py.File(path, "r") as f:
        assert f["heldout/error"].chunks == (5050, 13)
        assert f["heldout/points"].chunks == (10_100, 2)
        assert f["heldout/cell"].chunks == (10_100, 2)
        assert f["heldout/kind"].chunks == (10_100,)
        assert f["heldout/cell_error"].chunks == (1, 2, 13)
        assert same(f["heldout/error"][()], arr["heldout/error"])


def test_axes_and_time_are_one_chunk_however_long():
    """``_fill`` on an in-memory file, ``time/s`` replaced by 140000 samples (1.12 MB)."""
    lib = _library()
    data = write._datasets(lib)
    data["time/s"] = np.linspace(0.0, 1.0, 140_000)
    manifest = {k: sha(v) for k, v in data.items()}
    with h5py.File("fill.h5", "w", driver="core", backing_store=False) as f:
        write._fill(f, lib, data, manifest)
        assert f["time/s"].chunks == (140_000,)
        assert f["axes/a"].chunks == (3,) and f["axes/b"].chunks == (3,)
        assert f["time/s"].attrs["sha256"] == sha(np.linspace(0.0, 1.0, 140_000))


def test_dataset_attributes_written_out(written):
    path, _, _ = written
    with h5py.File(path, "r") as f:
        for name, units, desc, pos in [("a", "m", "first axis", 0), ("b", "rad", "", 1)]:
            at = f[f"axes/{name}"].attrs
            assert set(at) == {"sha256", "units", "description", "position"}
            assert (at["units"], at["description"], at["position"]) == (units, desc, pos)
        assert dict(f["time/s"].attrs) == {"sha256": sha(_arrays()["time/s"]), "units": "1"}
        flat = f["entries/flat"].attrs
        assert set(flat) == {"sha256", "units", "dims"}
        assert flat["units"] == ("m*s^-k*T^k (l), rad*s^-k*T^k (gamma): derivatives w.r.t. s")
        assert flat["dims"] == '["a","b","output[l,gamma]","order[0..3]","s"]'
        psi = f["entries/psi"].attrs
        assert set(psi) == {"sha256", "units", "dims"} and psi["units"] == "rad"
        assert json.loads(psi["dims"]) == [
            "a",
            "b",
            "component['psi_rel', 'dpsi_ds_rel', 'ddpsi_ds2']",
            "s",
        ]
        assert set(f["entries/duration"].attrs) == {"sha256", "units"}
        assert f["entries/duration"].attrs["units"] == "s"
        for name in RECORD_DTYPES:
            assert set(f[f"records/{name}"].attrs) == {"sha256", "units", "description"}, name
        rec = {n: dict(f[f"records/{n}"].attrs) for n in RECORD_DTYPES}
        assert (rec["status"]["units"], rec["status"]["description"]) == (
            "1",
            "trajlib.SolveStatus value; 0 = converged",
        )
        assert (rec["cost"]["units"], rec["cost"]["description"]) == (
            "m^2/s^5",
            "optimal cost J (NaN unless converged)",
        )
        assert (rec["message"]["units"], rec["message"]["description"]) == (
            "",
            "solver message, ASCII, truncated",
        )
        assert rec["margin_hip_torque"]["units"] == "N*m"
        assert rec["margin_friction"]["description"] == "feasibility margin friction (>= 0 passes)"
        assert rec["branch"]["description"] == (
            "local optimum: 0 = '', 1 = 'fixed', 2 = 'primary', 3 = 'outside-window'"
        )
        for name in _heldout():
            assert set(f[f"heldout/{name}"].attrs) == {"sha256"}, name
        g = f["heldout"].attrs
        assert set(g) == {"channels", "units", "norm", "safety_factor", "seed"}
        assert json.loads(g["channels"]) == CHANNELS
        assert g["units"] == json.dumps([CHANNEL_UNITS[c] for c in CHANNELS], separators=(",", ":"))
        assert g["norm"] == (
            "per channel: max over the normalised-time samples of |interpolated - direct| "
            "in physical units; T: |interpolated T - direct T|"
        )
        assert g["safety_factor"] == 2.5 and g["safety_factor"].dtype == np.float64
        assert g["seed"] == 7 and g["seed"].dtype == np.int64
        assert set(f["axes"].attrs) == set() and set(f["records"].attrs) == set()


def test_file_format_is_hdf5_1_10_built_in_memory(written, tmp_path, monkeypatch):
    path, _, _ = written
    raw = path.read_bytes()
    assert raw[:8] == b"\x89HDF\r\n\x1a\n" and raw[8] == 3  # superblock v3 (libver v110)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "out").mkdir()
    write.write_library(tmp_path / "out" / "lib.h5", _library())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no image file on disk
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["lib.h5"]


def test_library_without_heldout_has_no_heldout_group(tmp_path):
    arr = _arrays(heldout=False)
    path = write.write_library(tmp_path / "lib.h5", _library(arr))
    with h5py.File(path, "r") as f:
        assert "heldout" not in f
        manifest = json.loads(f.attrs["manifest"])
        assert set(manifest) == set(arr) | {ATTRS_KEY}


def test_json_is_sorted_compact_and_keeps_nan():
    assert write._json({"b": [1, 2.5], "a": NAN, "c": {"z": None, "y": True}}) == (
        '{"a":NaN,"b":[1,2.5],"c":{"y":true,"z":null}}'
    )


@pytest.mark.parametrize(
    ("shape", "itemsize", "nd", "chunks"),
    [
        ((), 8, 0, None),
        ((0, 3), 8, 1, None),
        ((3, 0), 8, 1, None),
        ((4, 5), 8, 0, (4, 5)),
        ((4, 5, 6), 8, 1, (4, 5, 6)),
        ((4, 5, 6), 8, 2, (1, 5, 6)),
        ((4, 5, 6, 7), 8, 3, (1, 1, 6, 7)),
        ((2, 1024, 128), 8, 2, (1, 1024, 128)),  # exactly 1 MiB: kept
        ((2, 1025, 128), 8, 2, (1, 513, 128)),  # 1 KiB over: halved, rounded up
        ((2, 1025, 128), 4, 2, (1, 1025, 128)),  # half the itemsize: fits
        ((5, 300, 1000), 8, 2, (1, 75, 1000)),  # 2.4 MB -> 1.2 MB -> 0.6 MB
        ((2, 2, 200_000), 8, 2, (1, 1, 200_000)),  # cannot go below one entry
        ((3, 2, 30_000), 8, 1, (2, 2, 30_000)),  # 1.44 MB -> ceil(3 / 2) = 2 entries
    ],
)
def test_chunks_span_the_last_grid_axis_up_to_one_mib(shape, itemsize, nd, chunks):
    assert write._chunks(shape, itemsize, nd) == chunks


def _scratch_repo(repo: Path) -> str:
    """A git repository at ``repo`` with ``f.txt`` committed; its HEAD."""
    repo.mkdir()
    ident = ["-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false"]
    assert _git("init", "-q", cwd=repo).returncode == 0
    (repo / "f.txt").write_text("one\n")
    _git("add", "f.txt", cwd=repo)
    assert _git(*ident, "commit", "-q", "-m", "c", cwd=repo).returncode == 0
    head = _git("rev-parse", "HEAD", cwd=repo).stdout.strip()
    assert re.fullmatch("[0-9a-f]{40}", head)
    return head


def test_git_revision_of_a_scratch_repository(tmp_path, monkeypatch):
    repo = tmp_path / "repo"
    head = _scratch_repo(repo)
    monkeypatch.setenv("GIT_DIR", str(repo / ".git"))
    monkeypatch.setenv("GIT_WORK_TREE", str(repo))
    assert write._git_revision() == head
    (repo / "untracked.txt").write_text("x\n")  # untracked files do not count
    assert write._git_revision() == head
    (repo / "f.txt").write_text("two\n")
    assert write._git_revision() == head + "-dirty"
    monkeypatch.setenv("GIT_DIR", str(tmp_path / "no-such-repo"))  # git fails
    assert write._git_revision() == "unknown"
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))  # no git at all
    assert write._git_revision() == "unknown"


def test_git_revision_is_the_source_trees_from_another_repository(tmp_path, monkeypatch):
    """Run from inside a scratch repository, clean and then dirty: still the source tree's."""
    monkeypatch.delenv("GIT_DIR", raising=False)
    monkeypatch.delenv("GIT_WORK_TREE", raising=False)
    here = Path(write.__file__).resolve().parent
    rev = _git("rev-parse", "HEAD", cwd=here)
    dirty = _git("status", "--porcelain", "--untracked-files=no", cwd=here).stdout.strip()
    expected = (
        rev.stdout.strip() + ("-dirty" if dirty else "") if rev.returncode == 0 else "unknown"
    )
    repo = tmp_path / "repo"
    assert _scratch_repo(repo) not in expected
    monkeypatch.chdir(repo)
    assert write._git_revision() == expected
    (repo / "f.txt").write_text("two\n")
    assert _git("status", "--porcelain", "--untracked-files=no", cwd=repo).stdout.strip()
    assert write._git_revision() == expected


def test_git_revision_of_a_changed_path_that_is_not_utf8(tmp_path, monkeypatch):
    """With core.quotePath false ``git status`` prints the raw bytes of the path; decoding them
    as text raised UnicodeDecodeError (not an OSError), which made the writer crash."""
    repo = tmp_path / "repo"
    _scratch_repo(repo)
    ident = ["-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false"]
    name = os.fsdecode(b"g\xff.txt")
    (repo / name).write_text("one\n")
    _git("add", name, cwd=repo)
    assert _git(*ident, "commit", "-q", "-m", "g", cwd=repo).returncode == 0
    assert _git("config", "core.quotePath", "false", cwd=repo).returncode == 0
    head = _git("rev-parse", "HEAD", cwd=repo).stdout.strip()
    (repo / name).write_text("two\n")
    status = subprocess.run(["git", "status", "--porcelain"], cwd=repo, capture_output=True)
    assert status.stdout == b" M g\xff.txt\n"
    monkeypatch.setenv("GIT_DIR", str(repo / ".git"))
    monkeypatch.setenv("GIT_WORK_TREE", str(repo))
    assert write._git_revision() == head + "-dirty"


@pytest.mark.parametrize("hung", ["rev-parse", "status"])
def test_git_revision_of_a_hung_git_is_unknown(monkeypatch, hung):
    """``git <hung>`` hangs (simulated: its run times out if given a timeout, and without one
    would never return); the other call answers as a clean repository would."""

    def run(cmd, **kw):
        assert cmd[0] == "git"
        if cmd[1] == hung:
            assert kw.get("timeout") is not None, f"git {hung} without a timeout"
            raise subprocess.TimeoutExpired(cmd, kw["timeout"])
        return subprocess.CompletedProcess(cmd, 0, stdout="ab" * 20 + "\n", stderr="")

    monkeypatch.setattr(subprocess, "run", run)
    assert write._git_revision() == "unknown"


def test_package_version_is_the_installed_distributions(tmp_path, monkeypatch):
    """A distribution ``hopper-trajlib`` 9.9.9 first on sys.path (not the source's 0.1.0)."""
    info = tmp_path / "hopper_trajlib-9.9.9.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: hopper-trajlib\nVersion: 9.9.9\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert importlib.metadata.version("hopper-trajlib") == "9.9.9"
    assert write._package_version() == "9.9.9"


def test_provenance_names_the_environment():
    prov = write._provenance()
    assert set(prov) == {
        "package_version",
        "git_revision",
        "python_version",
        "numpy_version",
        "scipy_version",
        "h5py_version",
        "hdf5_version",
    }
    assert prov["package_version"] == write._package_version() == "0.1.0"
    assert prov["python_version"] == platform.python_version()
    assert prov["scipy_version"] == scipy.__version__
    assert prov["hdf5_version"] == h5py.version.hdf5_version


def test_round_trip_field_by_field(written):
    path, _, _ = written
    back = read.read_library(path)
    arr = _arrays()
    assert back.axis_names == ("a", "b") and back.shape == G
    assert [(a.units, a.description) for a in back.axes] == [("m", "first axis"), ("rad", "")]
    assert same(back.axes[0].values, arr["axes/a"]) and same(back.axes[1].values, arr["axes/b"])
    assert same(back.s, arr["time/s"])
    for name in ("flat", "psi", "duration"):
        assert same(getattr(back, name), arr[f"entries/{name}"]), name
    assert set(back.records) == set(RECORD_DTYPES)
    for name in RECORD_DTYPES:
        assert same(back.records[name], arr[f"records/{name}"]), name
    h = back.heldout
    for name in _heldout():
        assert same(getattr(h, name), arr[f"heldout/{name}"]), name
    assert (h.safety_factor, h.seed) == (2.5, 7)
    assert type(h.safety_factor) is float and type(h.seed) is int
    assert back.params == HopperParams(**PARAMS)
    assert back.cost == COST and back.convention == "consistent"
    assert back.constants["gait_dx"] == 0.4 and np.isnan(back.constants["dpsi0"])
    assert back.grid_spec == GRID_SPEC
    assert back.attrs["schema_version"] == "1.2.0" and back.attrs["complete"] == 1


# --- the writer's refusals and failures --------------------------------------------------


def test_writer_checks_the_library_before_anything(tmp_path):
    flat = _arrays()["entries/flat"].copy()
    flat[2, 2, 0, 0, 0] = 1.0  # data at the failed entry (2, 2)
    with pytest.raises(LibraryFormatError) as info:
        write.write_library(tmp_path / "lib.h5", _library(flat=flat))
    assert str(info.value) == "`flat` holds data at non-converged entries; failures must be NaN."
    assert list(tmp_path.iterdir()) == []


def test_writer_to_a_missing_directory_is_a_write_error(written, tmp_path):
    size = written[0].stat().st_size  # the image is written verbatim: same bytes
    target = tmp_path / "no-dir" / "lib.h5"
    with pytest.raises(LibraryWriteError) as info:
        write.write_library(target, _library())
    cause = info.value.__cause__
    assert isinstance(cause, FileNotFoundError)
    assert str(info.value) == (
        f"cannot write the library ({size} bytes) to {str(target)!r}: "
        f"{_one_line(cause)}; any file there is unchanged."
    )
    assert list(tmp_path.iterdir()) == []


def test_writer_onto_a_directory_leaves_it_and_no_temporary(tmp_path):
    target = tmp_path / "lib.h5"
    target.mkdir()
    with pytest.raises(LibraryWriteError, match=r"IsADirectoryError: .*; any file there is"):
        write.write_library(target, _library())
    assert [p.name for p in tmp_path.iterdir()] == ["lib.h5"] and target.is_dir()


def test_write_image_never_overwrites(tmp_path):
    tmp = tmp_path / "x.tmp"
    write._write_image(tmp, b"abc")
    assert tmp.read_bytes() == b"abc"
    with pytest.raises(FileExistsError):
        write._write_image(tmp, b"new")
    assert tmp.read_bytes() == b"abc"


@pytest.mark.parametrize("how", ["other data", "unreadable", "os error"])
def test_failed_read_back_keeps_the_old_file(tmp_path, monkeypatch, how):
    target = tmp_path / "lib.h5"
    target.write_bytes(b"old library")
    if how == "other data":
        monkeypatch.setattr(write, "data_digests", lambda lib, reproducible_only: {})
        message = "the written library reads back with other data."
    else:
        err = LibraryCorruptError("bad\n  chunk") if how == "unreadable" else OSError(5, "EIO")
        if how == "unreadable":
            message = "the written library does not read back (LibraryCorruptError: bad chunk)."
        else:
            message = "the written library does not read back (OSError: [Errno 5] EIO)."

        def fail(path, verify):
            assert verify is True
            assert Path(path).parent == tmp_path and Path(path).name.startswith(".lib.h5.tmp-")
            raise err

        monkeypatch.setattr(write, "read_library", fail)
    with pytest.raises(LibraryWriteError) as info:
        write.write_library(target, _library())
    assert str(info.value) == message
    assert info.value.__notes__ == [f"library file: {target}"]
    assert target.read_bytes() == b"old library"
    assert [p.name for p in tmp_path.iterdir()] == ["lib.h5"]


def test_verify_written_accepts_its_own_file(written):
    path, _, _ = written
    manifest = {k: sha(v) for k, v in _arrays().items()}
    assert write._verify_written(path, manifest) is None
    with pytest.raises(LibraryWriteError, match="reads back with other data"):
        write._verify_written(path, {**manifest, "time/s": sha(np.zeros(3))})


# --- the reader, on files written with raw h5py ------------------------------------------

RAW_ATTRS = {
    "schema": "hopper-trajlib/stance-library",
    "schema_version": "1.2.0",
    "params": json.dumps(PARAMS),
    "cost": '{"rho_u": 100.0}',
    "convention": "paper",
    "constants": '{"gait_dx": 0.3}',
    "grid_spec": json.dumps(GRID_SPEC),
    "axis_names": '["a", "b"]',
    "created": "2020-01-01T00:00:00+00:00",
    "note": "hand-made",
}


def _rehash(f: h5py.File) -> None:
    manifest = json.loads(f.attrs["manifest"])
    manifest[ATTRS_KEY] = _attrs_digest(f)
    f.attrs["manifest"] = json.dumps(manifest)


def _raw(path: Path, arrays: dict[str, np.ndarray] | None = None, edit=None, **attrs) -> Path:
    """A library written with plain h5py (no chunks, no filters); ``edit(f)`` then runs and
    the attribute digest is recomputed. An attribute given as None is left out."""
    arrays = _arrays() if arrays is None else arrays
    with h5py.File(path, "w") as f:
        for k, v in {**RAW_ATTRS, **attrs}.items():
            if v is not None:
                f.attrs[k] = v
        f.attrs["time_samples"] = np.int64(N)
        if "complete" not in attrs:
            f.attrs["complete"] = np.int8(1)
        for name, arr in arrays.items():
            f[name] = arr
        for name, units in (("a", "m"), ("b", "rad")):
            if f"axes/{name}" in f:
                f[f"axes/{name}"].attrs["units"] = units
        f["axes/a"].attrs["description"] = "first axis"
        if "heldout/points" in arrays:
            f["heldout"].attrs["safety_factor"] = 2.5
            f["heldout"].attrs["seed"] = np.int64(7)
        manifest = {k: sha(v) for k, v in arrays.items()}
        manifest[ATTRS_KEY] = _attrs_digest(f)
        f.attrs["manifest"] = json.dumps(manifest)
        if edit is not None:
            edit(f)
            _rehash(f)
    return path


def test_reader_reads_a_raw_file_field_by_field(tmp_path):
    path = _raw(tmp_path / "raw.h5")
    lib = read.read_library(path)
    arr = _arrays()
    assert lib.axis_names == ("a", "b")
    assert [(a.units, a.description) for a in lib.axes] == [("m", "first axis"), ("rad", "")]
    for i, name in enumerate("ab"):
        assert same(lib.axes[i].values, arr[f"axes/{name}"])
    assert same(lib.s, arr["time/s"])
    for name in ("flat", "psi", "duration"):
        assert same(getattr(lib, name), arr[f"entries/{name}"]), name
    assert set(lib.records) == set(RECORD_DTYPES)
    for name in RECORD_DTYPES:
        assert same(lib.records[name], arr[f"records/{name}"]), name
    for name in _heldout():
        assert same(getattr(lib.heldout, name), arr[f"heldout/{name}"]), name
    assert (lib.heldout.safety_factor, lib.heldout.seed) == (2.5, 7)
    assert lib.params == HopperParams(m=1.5, k=210.0)
    assert lib.cost == {"rho_u": 100.0} and lib.convention == "paper"
    assert lib.constants == {"gait_dx": 0.3} and lib.grid_spec == GRID_SPEC
    attrs = dict(lib.attrs)
    assert json.loads(attrs.pop("manifest"))[ATTRS_KEY] != ""
    assert attrs == {**RAW_ATTRS, "complete": 1, "time_samples": 3}
    assert type(attrs["complete"]) is int and type(attrs["time_samples"]) is int


def test_reader_decodes_byte_string_attributes(tmp_path):
    path = _raw(
        tmp_path / "raw.h5", convention=np.bytes_(b"paper"), created=np.bytes_(b"2021-02-03")
    )
    with h5py.File(path, "r") as f:
        assert isinstance(f.attrs["convention"], bytes)
    lib = read.read_library(path)
    assert lib.convention == "paper" and lib.attrs["created"] == "2021-02-03"
    assert type(lib.attrs["created"]) is str


def test_reader_defaults_axis_units_and_description_to_empty(tmp_path):
    def edit(f):
        for name in ("a", "b"):
            for key in ("units", "description"):
                if key in f[f"axes/{name}"].attrs:
                    del f[f"axes/{name}"].attrs[key]

    lib = read.read_library(_raw(tmp_path / "raw.h5", edit=edit))
    assert [(a.units, a.description) for a in lib.axes] == [("", ""), ("", "")]


def test_reader_without_heldout(tmp_path):
    lib = read.read_library(_raw(tmp_path / "raw.h5", _arrays(heldout=False)))
    assert lib.heldout is None


NEWER = {"seed": 1, "method": 1, "constrained": 2, "active_mask": 2, "binding_mask": 2}


@pytest.mark.parametrize("minor", [0, 1])
def test_reader_fills_records_an_older_minor_lacks(tmp_path, minor):
    arr = {k: v for k, v in _arrays().items() if NEWER.get(k.split("/")[-1], 0) <= minor}
    if minor == 0:
        arr = {k: v for k, v in arr.items() if not k.startswith("records/") or k[8:] not in NEWER}
    lib = read.read_library(_raw(tmp_path / "old.h5", arr, schema_version=f"1.{minor}.4"))
    for name, since in NEWER.items():
        if since > minor:
            assert same(lib.records[name], np.zeros(G, dtype=RECORD_DTYPES[name])), name
        else:
            assert same(lib.records[name], _arrays()[f"records/{name}"]), name
    assert lib.attrs["schema_version"] == f"1.{minor}.4"


@pytest.mark.parametrize(
    ("version", "missing"),
    [
        ("1.0.0", "status"),  # a 1.0 field is never optional
        ("1.0.0", "margin_leg_length"),
        ("1.1.0", "seed"),  # added in 1.1: required from 1.1 on
        ("1.1.0", "method"),
        ("1.2.0", "constrained"),
        ("1.2.0", "binding_mask"),
        ("1.3.0", "active_mask"),
    ],
)
def test_reader_refuses_a_missing_record_of_its_minor(tmp_path, version, missing):
    arr = {k: v for k, v in _arrays().items() if k != f"records/{missing}"}
    with pytest.raises(LibraryFormatError) as info:
        read.read_library(_raw(tmp_path / "old.h5", arr, schema_version=version))
    assert type(info.value) is LibraryFormatError
    assert str(info.value) == f"dataset `/records/{missing}` is missing."
    assert info.value.__notes__ == [f"library file: {tmp_path / 'old.h5'}"]


@pytest.mark.parametrize(
    "name",
    [
        "axes/b",
        "time/s",
        "entries/flat",
        "entries/psi",
        "entries/duration",
        "records/message",
        "heldout/points",
        "heldout/kind",
        "heldout/cell",
        "heldout/status",
        "heldout/solve_time",
        "heldout/error",
        "heldout/cell_error",
    ],
)
def test_reader_refuses_a_missing_dataset(tmp_path, name):
    arr = {k: v for k, v in _arrays().items() if k != name}
    with pytest.raises(LibraryFormatError) as info:
        read.read_library(_raw(tmp_path / "raw.h5", arr))
    assert type(info.value) is LibraryFormatError
    assert str(info.value) == f"dataset `/{name}` is missing."


@pytest.mark.parametrize(
    "attr",
    [
        "schema_version",
        "complete",
        "manifest",
        "axis_names",
        "params",
        "cost",
        "convention",
        "constants",
        "grid_spec",
    ],
)
def test_reader_refuses_a_missing_root_attribute(tmp_path, attr):
    """Each as missing: a missing `manifest` was "not valid JSON (root attribute `manifest`
    is missing.)", a LibraryCorruptError, and a missing `params` "not a valid HopperParams"."""

    def edit(f):
        if attr != "manifest":
            del f.attrs[attr]

    path = _raw(tmp_path / "raw.h5", edit=edit)
    if attr == "manifest":
        with h5py.File(path, "a") as f:
            del f.attrs["manifest"]
    with pytest.raises(LibraryFormatError) as info:
        read.read_library(path)
    assert type(info.value) is LibraryFormatError
    assert str(info.value) == f"root attribute `{attr}` is missing."


def test_reader_refuses_another_or_no_schema(tmp_path):
    with pytest.raises(SchemaVersionError) as info:
        read.read_library(_raw(tmp_path / "a.h5", schema=None))
    assert str(info.value) == (
        "`schema` is expected to be 'hopper-trajlib/stance-library', but is None."
    )
    with pytest.raises(SchemaVersionError, match=r"`schema_version` '2\.0\.0' is not supported"):
        read.read_library(_raw(tmp_path / "b.h5", schema_version="2.0.0"))


@pytest.mark.parametrize("flag", [0, 2, -1])
def test_reader_refuses_an_incomplete_file(tmp_path, flag):
    path = _raw(tmp_path / "raw.h5", complete=np.int8(flag))
    with pytest.raises(IncompleteLibraryError) as info:
        read.read_library(path)
    assert str(info.value) == "root attribute `complete` is not set: the writer did not finish."
    assert info.value.__notes__ == [f"library file: {path}"]


def test_reader_refuses_a_manifest_that_is_not_json(tmp_path):
    path = _raw(tmp_path / "raw.h5")
    with h5py.File(path, "a") as f:
        f.attrs["manifest"] = "{not json"
    with pytest.raises(LibraryCorruptError) as info:
        read.read_library(path)
    assert str(info.value) == (
        "root attribute `manifest` is not valid JSON (Expecting property name enclosed in "
        "double quotes: line 1 column 2 (char 1)); the file is damaged."
    )


def test_reader_checks_the_attribute_digest_unless_told_not_to(tmp_path):
    path = _raw(tmp_path / "raw.h5")
    with h5py.File(path, "a") as f:
        f.attrs["convention"] = "consistent"  # digest not recomputed
    for call in (lambda: read.read_library(path), lambda: read.read_library(path, verify=True)):
        with pytest.raises(LibraryCorruptError) as info:
            call()
        assert str(info.value) == (
            "SHA-256 of the attributes does not match the manifest; the file is damaged."
        )
    assert read.read_library(path, verify=False).convention == "consistent"
    with h5py.File(path, "a") as f:  # a manifest without the attribute digest
        manifest = json.loads(f.attrs["manifest"])
        del manifest[ATTRS_KEY]
        f.attrs["manifest"] = json.dumps(manifest)
    with pytest.raises(LibraryCorruptError, match="SHA-256 of the attributes"):
        read.read_library(path)
    assert read.read_library(path, verify=False).convention == "consistent"


def _edit_manifest(path: Path, fn) -> Path:
    with h5py.File(path, "a") as f:
        manifest = json.loads(f.attrs["manifest"])
        fn(manifest)
        f.attrs["manifest"] = json.dumps(manifest)
    return path


@pytest.mark.parametrize(
    ("change", "names"),
    [
        (lambda m: m.update({"records/bogus": "0" * 64}), ["records/bogus"]),
        (lambda m: m.pop("heldout/kind"), ["heldout/kind"]),
        (lambda m: (m.pop("time/s"), m.update({"time/t": "x"})), ["time/s", "time/t"]),
    ],
)
def test_reader_refuses_a_manifest_that_disagrees_with_the_file(tmp_path, change, names):
    path = _edit_manifest(_raw(tmp_path / "raw.h5"), change)
    with pytest.raises(LibraryCorruptError) as info:
        read.read_library(path)
    assert str(info.value) == f"the manifest and the file disagree on {names}."
    assert read.read_library(path, verify=False).shape == G


@pytest.mark.parametrize("name", ["axes/a", "time/s", "records/cost", "heldout/cell_error"])
def test_reader_refuses_a_digest_mismatch(tmp_path, name):
    def wrong(m):
        m[name] = sha(np.zeros(1))

    path = _edit_manifest(_raw(tmp_path / "raw.h5"), wrong)
    with pytest.raises(LibraryCorruptError) as info:
        read.read_library(path)
    assert str(info.value) == (
        f"SHA-256 of `/{name}` does not match the manifest; the file is damaged."
    )
    assert read.read_library(path, verify=False).shape == G


def test_reader_digests_the_stored_dtype(tmp_path):
    """A dataset stored in another dtype than the schema's fails its digest (the manifest
    names what was stored; the reader digests the schema's dtype)."""
    arr = _arrays()
    arr["records/iterations"] = arr["records/iterations"].astype("i8")
    with pytest.raises(LibraryCorruptError, match="SHA-256 of `/records/iterations`"):
        read.read_library(_raw(tmp_path / "raw.h5", arr))


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        (
            "entries/flat",
            np.zeros(G + (2, 4, 2)),
            "`flat` is expected to have shape (3, 3, 2, 4, 3), but has (3, 3, 2, 4, 2).",
        ),
        (
            "entries/psi",
            np.zeros(G + (2, 3)),
            "`psi` is expected to have shape (3, 3, 3, 3), but has (3, 3, 2, 3).",
        ),
        (
            "entries/duration",
            np.zeros((3,)),
            "`duration` is expected to have shape (3, 3), but has (3,).",
        ),
        (
            "records/cost",
            np.zeros((3, 2)),
            "`records/cost` is expected to have shape (3, 3), but has (3, 2).",
        ),
        (
            "heldout/cell_error",
            np.zeros((3, 3, 13)),
            "`heldout/cell_error` is expected to have shape (2, 2, 13), but has (3, 3, 13).",
        ),
        ("time/s", np.array([0.0, 0.5, 0.9]), None),
    ],
)
def test_reader_refuses_wrong_shapes(tmp_path, name, value, message):
    arr = {**_arrays(), name: value}
    with pytest.raises(LibraryFormatError) as info:
        read.read_library(_raw(tmp_path / "raw.h5", arr))
    assert type(info.value) is LibraryFormatError
    if message is None:
        message = (
            "`s` is expected to increase from 0 to 1 with 2 or more samples, but got shape (3,)."
        )
    assert str(info.value) == message


@pytest.mark.parametrize(
    ("name", "where", "value", "message"),
    [
        ("duration", (1, 1), NAN, "`duration` has non-finite values at converged entries."),
        ("flat", (0, 2, 1, 3, 2), np.inf, "`flat` has non-finite values at converged entries."),
        ("psi", (2, 0, 2, 0), NAN, "`psi` has non-finite values at converged entries."),
        (
            "psi",
            (2, 1, 0, 0),
            0.0,
            "`psi` holds data at non-converged entries; failures must be NaN.",
        ),
        (
            "duration",
            (2, 2),
            0.3,
            "`duration` holds data at non-converged entries; failures must be NaN.",
        ),
    ],
)
def test_reader_refuses_nan_at_converged_and_data_at_failed_entries(
    tmp_path, name, where, value, message
):
    arr = _arrays()
    a = arr[f"entries/{name}"].copy()
    a[where] = value
    arr[f"entries/{name}"] = a
    with pytest.raises(LibraryFormatError) as info:
        read.read_library(_raw(tmp_path / "raw.h5", arr))
    assert str(info.value) == message


@pytest.mark.parametrize(
    ("params", "detail"),
    [
        ('{"m": 1.5, "bogus": 1}', "unexpected keyword argument 'bogus'"),
        ('{"m": -1.0}', "`m` must be > 0, but got -1.0."),
    ],
)
def test_reader_refuses_invalid_params(tmp_path, params, detail):
    with pytest.raises(LibraryFormatError) as info:
        read.read_library(_raw(tmp_path / "raw.h5", params=params))
    assert type(info.value) is LibraryFormatError
    assert str(info.value).startswith("root attribute `params` is not a valid HopperParams: ")
    assert str(info.value).endswith(detail)


def test_reader_reports_other_hdf5_errors_as_damage(tmp_path):
    def edit(f):
        del f["heldout"].attrs["seed"]

    path = _raw(tmp_path / "raw.h5", edit=edit)
    with pytest.raises(LibraryCorruptError) as info:
        read.read_library(path)
    assert isinstance(info.value.__cause__, KeyError)
    assert str(info.value) == (
        f"{str(path)!r} cannot be read as a library ({_one_line(info.value.__cause__)}); "
        "the file is damaged."
    )


def test_reader_refuses_missing_and_non_hdf5_files(tmp_path):
    missing = tmp_path / "missing.h5"
    with pytest.raises(FileNotFoundError) as info:
        read.read_library(missing)
    assert str(info.value) == f"no library at {str(missing)!r}"
    text = tmp_path / "text.h5"
    text.write_text("not HDF5\n")
    with pytest.raises(LibraryUnreadableError) as info:
        read.read_library(str(text))
    cause = info.value.__cause__
    assert isinstance(cause, OSError)
    assert str(info.value) == (
        f"{str(text)!r} is not a readable HDF5 file ({_one_line(cause)}); "
        "it may be truncated or damaged."
    )


class _DamagedAttrs:
    """Attribute storage that HDF5 cannot read (as h5py raises it on a damaged file)."""

    def __contains__(self, name):
        raise RuntimeError("Can't synchronously determine\n  if attribute exists")


class _DamagedFile:
    attrs = _DamagedAttrs()

    def visit(self, fn):
        raise RuntimeError("Object visitation failed\n (incorrect metadata checksum)")


class _PlainFile:
    attrs = {"a": b"bytes", "n": np.int8(1)}


def test_reader_attribute_access_damaged_or_absent():
    with pytest.raises(LibraryCorruptError) as info:
        read._attr(_DamagedFile(), "schema", required=False)
    assert isinstance(info.value.__cause__, RuntimeError)
    assert str(info.value) == (
        "root attribute `schema` cannot be read (RuntimeError: Can't synchronously "
        "determine if attribute exists); the file is damaged."
    )
    with pytest.raises(LibraryCorruptError) as info:
        read._checked_attrs_digest(_DamagedFile())
    assert isinstance(info.value.__cause__, RuntimeError)
    assert str(info.value) == (
        "the attributes cannot be read for their SHA-256 check (RuntimeError: Object "
        "visitation failed (incorrect metadata checksum)); the file is damaged."
    )
    assert read._attr(_PlainFile(), "absent", required=False) is None
    with pytest.raises(LibraryFormatError, match=r"^root attribute `absent` is missing\.$"):
        read._attr(_PlainFile(), "absent")
    assert read._attr(_PlainFile(), "a") == "bytes" and read._attr(_PlainFile(), "n") == 1


def test_reader_names_a_damaged_chunk(written, tmp_path):
    path = tmp_path / "flipped.h5"
    raw = bytearray(written[0].read_bytes())
    with h5py.File(written[0], "r") as f:
        info = f["entries/duration"].id.get_chunk_info(1)
    raw[info.byte_offset + info.size // 2] ^= 0x10
    path.write_bytes(bytes(raw))
    with pytest.raises(LibraryCorruptError) as exc:
        read.read_library(path)
    assert str(exc.value).startswith("dataset `/entries/duration` cannot be read (OSError: ")
    assert str(exc.value).endswith("); the file is damaged.")
    assert "\n" not in str(exc.value)
    assert exc.value.__notes__ == [f"library file: {path}"]


# --- the container ---------------------------------------------------------------------


def test_axis_checks_and_freezes_its_values():
    a = container.Axis("x", [1, 2], "m")
    assert a.values.dtype == np.float64 and a.values.tolist() == [1.0, 2.0]
    assert a.description == "" and not a.values.flags.writeable
    cases = [
        ([1.0], "axis `x` is expected to have 2 or more values, but has shape (1,)."),
        ([], "axis `x` is expected to have 2 or more values, but has shape (0,)."),
        ([[0.0, 1.0]], "axis `x` is expected to have 2 or more values, but has shape (1, 2)."),
        (
            [0.0, 0.0],
            "axis `x` must be finite and strictly increasing, but got array([0., 0.]).",
        ),
        (
            [1.0, 0.5],
            "axis `x` must be finite and strictly increasing, but got array([1. , 0.5]).",
        ),
        (
            [0.0, NAN],
            "axis `x` must be finite and strictly increasing, but got array([ 0., nan]).",
        ),
        (
            [0.0, np.inf],
            "axis `x` must be finite and strictly increasing, but got array([ 0., inf]).",
        ),
    ]
    for values, message in cases:
        with pytest.raises(LibraryFormatError) as info:
            container.Axis("x", values, "m")
        assert str(info.value) == message
    assert container.Axis("x", [0.0, 1e-300], "m").values[1] == 1e-300


def test_library_properties():
    lib = _library()
    assert lib.shape == G and lib.axis_names == ("a", "b")
    assert lib.converged.tolist() == CONVERGED.tolist()
    # (2, 1) says feasible but did not converge; (2, 2) failed; (0, 2), (2, 0) infeasible
    assert lib.feasible.tolist() == [[True, True, False], [True, True, True], [False, False, False]]
    rec = dict(lib.records)
    rec["feasible"] = np.full(G, 2, dtype="i1")  # only 1 means feasible
    assert not replace(lib, records=rec).feasible.any()
    assert lib.attrs == {} and replace(lib).heldout is not None


def test_check_accepts_the_hand_built_library_and_two_samples():
    assert _library().check() is None
    arr = _arrays(heldout=False)
    two = _library(
        arr,
        s=np.array([0.0, 1.0]),
        flat=arr["entries/flat"][..., [0, 2]],
        psi=arr["entries/psi"][..., [0, 2]],
    )
    assert two.check() is None


@pytest.mark.parametrize(
    "s",
    [
        np.array([0.0]),
        np.array([[0.0, 0.5, 1.0]]),
        np.array([0.0, 0.5, 0.5]),
        np.array([0.0, 0.5, 0.5, 1.0]),
        np.array([1e-9, 0.5, 1.0]),
        np.array([0.0, 0.5, 1.0 + 1e-9]),
        np.array([0.0, 0.7, 0.5]),
    ],
)
def test_check_refuses_time_samples(s):
    lib = _library(s=s)
    with pytest.raises(LibraryFormatError) as info:
        lib.check()
    assert str(info.value) == (
        f"`s` is expected to increase from 0 to 1 with 2 or more samples, but got shape {s.shape}."
    )


def test_check_refuses_missing_and_unknown_records():
    rec = dict(_library().records)
    del rec["seed"], rec["cost"]
    rec["bogus"] = np.zeros(G)
    with pytest.raises(LibraryFormatError) as info:
        _library(records=rec).check()
    assert str(info.value) == "records: missing ['cost', 'seed'], unknown ['bogus']."
    del rec["bogus"]
    with pytest.raises(LibraryFormatError, match=r"missing \['cost', 'seed'\], unknown \[\]\.$"):
        _library(records=rec).check()
    rec = {**_library().records, "extra": np.zeros(G)}
    with pytest.raises(LibraryFormatError, match=r"missing \[\], unknown \['extra'\]\.$"):
        _library(records=rec).check()


@pytest.mark.parametrize(
    ("name", "shape"),
    [
        ("points", (3, 3)),
        ("points", (3,)),
        ("kind", (2,)),
        ("kind", (3, 1)),
        ("cell", (3, 1)),
        ("status", (2,)),
        ("solve_time", (3, 1)),
        ("error", (3, 12)),
        ("cell_error", (2, 2, 14)),
        ("cell_error", (3, 2, 13)),
        ("cell_error", (2, 3, 13)),
    ],
)
def test_check_refuses_heldout_shapes(name, shape):
    lib = _library()
    bad = replace(lib, heldout=replace(lib.heldout, **{name: np.zeros(shape)}))
    with pytest.raises(LibraryFormatError) as info:
        bad.check()
    expected = {
        "points": (3, 2),
        "kind": (3,),
        "cell": (3, 2),
        "status": (3,),
        "solve_time": (3,),
        "error": (3, 13),
        "cell_error": (2, 2, 13),
    }[name]
    assert str(info.value) == (
        f"`heldout/{name}` is expected to have shape {expected}, but has {shape}."
    )


def test_check_refuses_wrong_entry_shapes():
    lib = _library()
    with pytest.raises(LibraryFormatError) as info:
        replace(lib, flat=lib.flat[..., :3, :]).check()  # three derivative orders, not four
    assert str(info.value) == (
        "`flat` is expected to have shape (3, 3, 2, 4, 3), but has (3, 3, 2, 3, 3)."
    )
    with pytest.raises(LibraryFormatError, match=r"`psi` .* \(3, 3, 3, 3\), but has \(3, 3\)"):
        replace(lib, psi=lib.duration).check()


def test_empty_records_are_not_solved():
    rec = container.empty_records((2, 1))
    assert set(rec) == set(RECORD_DTYPES)
    for name, dtype in RECORD_DTYPES.items():
        assert rec[name].dtype.str == dtype and rec[name].shape == (2, 1), name
        if name == "status":
            assert rec[name].tolist() == [[13], [13]]
        elif name == "warm_from":
            assert rec[name].tolist() == [[-1], [-1]]
        elif dtype == "<f8":
            assert np.isnan(rec[name]).all(), name
        elif name == "message":
            assert rec[name].tolist() == [[b""], [b""]]
        else:
            assert rec[name].tolist() == [[0], [0]], name


def test_psi_drift_closed_form():
    s = [0.0, 0.25, 1.0]
    drift = container.psi_drift(s, 0.3, -2.0)  # rate ψ̇0·T = −0.6 rad
    np.testing.assert_array_equal(drift, [[0.0, -0.15, -0.6], [-0.6, -0.6, -0.6], [0.0, 0.0, 0.0]])
    assert drift.shape == (3, 3)


def test_entry_trajectory_adds_the_drift_back():
    s = np.array([0.0, 0.5, 1.0])
    flat = np.zeros((2, 4, 3))
    flat[0, 0] = [0.5, 0.45, 0.5]
    flat[0, 1] = [-0.2, 0.0, 0.2]
    flat[1, 0] = [0.1, 0.0, -0.1]
    flat[1, 1] = [-0.2, -0.2, -0.2]
    flat[:, 3] = 99.0  # the jerk row is not used
    psi = np.array([[0.0, 0.01, 0.03], [0.02, 0.03, 0.05], [0.0, 0.0, 0.0]])
    T, dpsi0, psi0 = 0.25, 1.5, 0.2
    p = HopperParams()
    traj = container.entry_trajectory(s, flat, psi, T, p, dpsi0, psi0)
    assert traj.duration == T and traj.psi0 == psi0 and traj.phase == "stance"
    assert traj.params is p
    ch = traj.evaluate(s * T, ("l", "dl", "gamma", "psi", "dpsi"))
    np.testing.assert_allclose(ch["l"], flat[0, 0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(ch["dl"], flat[0, 1] / T, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(ch["gamma"], flat[1, 0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(ch["psi"], psi0 + psi[0] + dpsi0 * T * s, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ch["dpsi"], (psi[1] + dpsi0 * T) / T, rtol=1e-14, atol=1e-14)
    plain = container.entry_trajectory(s, flat, psi, T, p)  # defaults: no drift, ψ0 = 0
    ch = plain.evaluate(s * T, ("psi", "dpsi"))
    assert plain.psi0 == 0.0
    np.testing.assert_allclose(ch["psi"], psi[0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(ch["dpsi"], psi[1] / T, rtol=1e-14, atol=1e-14)


# --- the validator ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def variants(tmp_path_factory):
    """Written libraries: the base, one without held-out check, one without estimates, one
    in which nothing converged, and one without a solver tolerance."""
    d = tmp_path_factory.mktemp("variants")
    out = {}
    out["none"] = write.write_library(d / "none.h5", _library(_arrays(heldout=False)))
    out["noest"] = write.write_library(d / "noest.h5", _library(_arrays(estimates=False)))
    arr = _arrays(heldout=False)
    for k in ("flat", "psi", "duration"):
        arr[f"entries/{k}"] = np.full_like(arr[f"entries/{k}"], NAN)
    arr["records/status"] = np.full(G, 12, dtype="i1")
    arr["records/status"][0, 0] = 3
    out["failed"] = write.write_library(d / "failed.h5", _library(arr))
    out["notol"] = write.write_library(d / "notol.h5", _library(grid_spec={"solver": {}}))
    return out


def _summary_base() -> dict:
    return {
        "schema": "hopper-trajlib/stance-library 1.2.0",
        "grid_shape": [3, 3],
        "axes": {"a": [0.0, 1.0, 3, "m"], "b": [-1.0, 2.0, 3, "rad"]},
        "entries": 9,
        "converged": 7,
        "feasible": 5,
        "worst_residual": 7e-7,
        "worst_bc_residual": 8e-9,
        "failures": {"1": 1, "13": 1},
    }


def test_validator_summary_written_out(written):
    path, _, _ = written
    rep = validate.validate_library(path, min_converged=0.5)
    assert rep.path == str(path) and rep.readable is True
    assert rep.problems == () and rep.ok
    err = 1e-3 * np.arange(1.0, 14.0)
    assert rep.summary == {
        **_summary_base(),
        "heldout": {
            "points": 3,
            "evaluated": 1,
            "cells_with_estimate": 2,
            "cells": 4,
            "max_error": dict(zip(CHANNELS, err.tolist(), strict=True)),
            "max_estimate": dict(zip(CHANNELS, (2.5 * err).tolist(), strict=True)),
        },
    }
    assert json.loads(json.dumps(rep.summary)) == rep.summary


def test_validator_default_fraction_is_nine_tenths(written):
    path, _, _ = written
    rep = validate.validate_library(path)
    assert rep.problems == ("only 7 of 9 entries converged (need 90%).",) and not rep.ok
    assert rep.readable
    assert validate.validate_library(path, min_converged=0.9).problems == rep.problems
    assert validate.validate_library(path, min_converged=0.77).ok


def test_validator_fraction_at_its_limit(written):
    path, _, _ = written
    assert validate.validate_library(path, min_converged=7 / 9).ok
    above = np.nextafter(7 / 9, 1.0)
    rep = validate.validate_library(path, min_converged=above)
    assert rep.problems == ("only 7 of 9 entries converged (need 78%).",)
    assert validate.validate_library(path, min_converged=0).ok
    rep = validate.validate_library(path, min_converged=1)
    assert rep.problems == ("only 7 of 9 entries converged (need 100%).",)


def _five_by_five(tmp_path: Path, converged: int, residual=None) -> Path:
    """A written 5 x 5 library of 2 time samples whose first ``converged`` entries
    converged (C order), without held-out check; ``residual``: their max_residual."""
    g = (5, 5)
    conv = (np.arange(25) < converged).reshape(g)
    rec = container.empty_records(g)
    rec["status"][conv] = 0
    rec["max_residual"][conv] = 1e-9 if residual is None else residual
    rec["bc_residual"][conv] = 1e-10
    flat, psi, dur = np.full(g + (2, 4, 2), NAN), np.full(g + (3, 2), NAN), np.full(g, NAN)
    flat[conv], psi[conv], dur[conv] = 0.5, 0.0, 0.25
    axes = (container.Axis("a", np.arange(5.0), "1"), container.Axis("b", np.arange(5.0), "1"))
    lib = container.StanceLibrary(
        axes,
        np.array([0.0, 1.0]),
        flat,
        psi,
        dur,
        rec,
        HopperParams(),
        {},
        "consistent",
        {},
        {"solver": {"tol": 1e-6}},
    )
    return write.write_library(tmp_path / f"lib-{converged}.h5", lib)


@pytest.mark.parametrize(("converged", "fraction"), [(7, 0.28), (14, 0.56)])
def test_validator_fraction_k_of_n_is_enough(tmp_path, converged, fraction):
    """k of n converged meets min_converged = k/n. In floating point 0.28 * 25 is
    7.000000000000001 and 0.56 * 25 is 14.000000000000002, so comparing k with
    min_converged * n reported "only 7 of 25 entries converged (need 28%)"."""
    assert fraction == converged / 25 and fraction * 25 > converged
    path = _five_by_five(tmp_path, converged)
    rep = validate.validate_library(path, min_converged=fraction, require_heldout=False)
    assert rep.ok, rep.problems
    above = np.nextafter(fraction, 1.0)
    rep = validate.validate_library(path, min_converged=above, require_heldout=False)
    assert rep.problems == (
        f"only {converged} of 25 entries converged (need {round(100 * fraction)}%).",
    )


def test_validator_a_nan_residual_does_not_hide_the_others(tmp_path):
    """A converged entry with a NaN residual made the worst residual NaN, and NaN > tol is
    False: the check passed, whatever the other entries' residuals (here 1e3)."""
    residual = np.full(3, 1e-9)
    residual[1] = NAN
    path = _five_by_five(tmp_path, 3, residual)
    rep = validate.validate_library(path, min_converged=0.1, require_heldout=False)
    assert rep.problems == ("worst residual of a converged entry is nan > 1e-06.",)
    residual[2] = 1e3
    (tmp_path / "large").mkdir()
    path = _five_by_five(tmp_path / "large", 3, residual)
    rep = validate.validate_library(path, min_converged=0.1, require_heldout=False)
    assert rep.problems == ("worst residual of a converged entry is nan > 1e-06.",)
    assert np.isnan(rep.summary["worst_residual"])


def test_validator_residual_at_its_limit(written, variants):
    path, _, _ = written
    assert validate.validate_library(path, min_converged=0.5, max_residual=7e-7).ok
    rep = validate.validate_library(path, min_converged=0.5, max_residual=np.nextafter(7e-7, 0))
    assert rep.problems == ("worst residual of a converged entry is 7e-07 > 7e-07.",)
    rep = validate.validate_library(path, min_converged=0.5, max_residual=2.5e-7)
    assert rep.problems == ("worst residual of a converged entry is 7e-07 > 2.5e-07.",)
    # the grid spec's solver tolerance 1e-6 is the default; an explicit limit replaces it
    assert validate.validate_library(path, min_converged=0.5, max_residual=1e-6).ok
    rep = validate.validate_library(variants["notol"], min_converged=0.5, max_residual=1e-7)
    assert rep.problems == ("worst residual of a converged entry is 7e-07 > 1e-07.",)
    assert validate.validate_library(variants["notol"], min_converged=0.5).ok


def test_validator_default_tolerance_is_the_solver_tol(tmp_path):
    lib = _library(grid_spec={"solver": {"tol": 6.9e-7}})
    path = write.write_library(tmp_path / "lib.h5", lib)
    rep = validate.validate_library(path, min_converged=0.5)
    assert rep.problems == ("worst residual of a converged entry is 7e-07 > 6.9e-07.",)
    at = replace(lib, grid_spec={"solver": {"tol": 7e-7}})
    path = write.write_library(tmp_path / "at.h5", at)
    assert validate.validate_library(path, min_converged=0.5).ok


def test_validator_without_a_solver_section_checks_no_residual(tmp_path):
    """A grid spec with no `solver` table gives no default tolerance: residuals pass."""
    path = write.write_library(tmp_path / "lib.h5", _library(grid_spec={}))
    rep = validate.validate_library(path, min_converged=0.5)
    assert rep.ok and rep.summary["worst_residual"] == pytest.approx(7e-7, rel=1e-12)


def test_validator_without_heldout(variants):
    rep = validate.validate_library(variants["none"], min_converged=0.5)
    assert rep.problems == ("no held-out accuracy check in the file.",)
    assert rep.summary == _summary_base() and rep.readable
    rep = validate.validate_library(variants["none"], min_converged=0.5, require_heldout=False)
    assert rep.ok and rep.summary == _summary_base()


def test_validator_heldout_without_estimates(variants):
    rep = validate.validate_library(variants["noest"], min_converged=0.5)
    assert rep.problems == ("the held-out check has no cell with an error estimate.",)
    assert rep.summary["heldout"] == {
        "points": 3,
        "evaluated": 1,
        "cells_with_estimate": 0,
        "cells": 4,
        "max_error": dict(zip(CHANNELS, (1e-3 * np.arange(1.0, 14.0)).tolist(), strict=True)),
        "max_estimate": dict.fromkeys(CHANNELS),
    }
    rep = validate.validate_library(variants["noest"], min_converged=0.5, require_heldout=False)
    assert rep.ok


def test_validator_nothing_converged(variants):
    rep = validate.validate_library(variants["failed"], min_converged=0, require_heldout=False)
    assert rep.ok  # 0 of 9 is not below 0 %
    rep = validate.validate_library(variants["failed"], require_heldout=False)
    assert rep.problems == ("only 0 of 9 entries converged (need 90%).",)
    assert rep.summary == {
        **_summary_base(),
        "converged": 0,
        "feasible": 0,
        "worst_residual": None,
        "worst_bc_residual": None,
        "failures": {"3": 1, "12": 8},
    }


def test_validator_reports_unreadable_and_refused_files(tmp_path):
    missing = tmp_path / "missing.h5"
    rep = validate.validate_library(missing)
    assert rep == validate.ValidationReport(
        str(missing), (f"FileNotFoundError: no library at {str(missing)!r}",), {}, False
    )
    damaged = _edit_manifest(
        _raw(tmp_path / "damaged.h5"), lambda m: m.update({"time/s": sha(np.zeros(1))})
    )
    rep = validate.validate_library(damaged)
    assert rep.readable is False and rep.summary == {}
    assert rep.problems == (
        "LibraryCorruptError: SHA-256 of `/time/s` does not match the manifest; "
        "the file is damaged.",
    )
    other = _raw(tmp_path / "other.h5", schema_version="3.0.0")
    rep = validate.validate_library(other)
    assert rep.path == str(other)
    assert rep.readable is True and rep.summary == {} and len(rep.problems) == 1
    assert rep.problems[0].startswith("SchemaVersionError: `schema_version` '3.0.0' is not")
    inc = _raw(tmp_path / "inc.h5", complete=np.int8(0))
    rep = validate.validate_library(inc)
    assert (rep.readable, rep.summary) == (True, {})
    assert rep.problems == (
        "IncompleteLibraryError: root attribute `complete` is not set: the writer did not finish.",
    )


def test_report_ok_is_no_problems():
    assert validate.ValidationReport("p", (), {}).ok
    assert validate.ValidationReport("p", (), {}).readable is True
    assert not validate.ValidationReport("p", ("x",), {}).ok


@pytest.mark.parametrize("value", [0, 0.0, 1, 1.0, 0.5, np.float64(0.25), np.int64(1)])
def test_validator_accepts_fractions(tmp_path, value):
    assert not validate.validate_library(tmp_path / "none.h5", min_converged=value).readable


@pytest.mark.parametrize(
    "value",
    [-1e-300, np.nextafter(1.0, 2.0), 2, NAN, np.inf, -np.inf, True, False, "0.5", None, 10**400],
)
def test_validator_refuses_a_bad_fraction(tmp_path, value):
    with pytest.raises(ParameterError) as info:
        validate.validate_library(tmp_path / "none.h5", min_converged=value)
    assert info.value.field == "min_converged"
    assert info.value.reason == "must be a fraction in [0, 1]"
    assert info.value.value is value
    assert str(info.value) == f"`min_converged` must be a fraction in [0, 1], but got {value!r}."


@pytest.mark.parametrize("value", [5e-324, 1e-6, 1, 1e308, np.float32(0.5), np.int8(3)])
def test_validator_accepts_residual_limits(tmp_path, value):
    assert not validate.validate_library(tmp_path / "none.h5", max_residual=value).readable


@pytest.mark.parametrize(
    "value", [0, 0.0, -0.0, -1e-9, np.inf, NAN, True, "1e-6", 10**400, np.float64(0)]
)
def test_validator_refuses_a_bad_residual_limit(tmp_path, value):
    with pytest.raises(ParameterError) as info:
        validate.validate_library(tmp_path / "none.h5", max_residual=value)
    assert (info.value.field, info.value.reason) == ("max_residual", "must be finite and > 0")
    assert str(info.value) == f"`max_residual` must be finite and > 0, but got {value!r}."


# --- publishing ---------------------------------------------------------------------------


def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_pid_alive():
    assert publish._pid_alive(os.getpid()) is True
    assert publish._pid_alive(1) is True  # exists (or is another user's)
    assert publish._pid_alive(_dead_pid()) is False
    assert publish._pid_alive(2_147_483_646) is False  # above any pid_max
    assert publish._pid_alive(9_999_999_999) is True  # not a real pid: kept, not an error


def test_pid_alive_sends_no_signal():
    """The existence test is signal 0: a live child that SIGHUP would end outlives it."""
    import sys

    code = (
        "import signal, time; signal.signal(signal.SIGHUP, signal.SIG_DFL); "
        "print(flush=True); time.sleep(30)"
    )
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    try:
        child.stdout.readline()  # its SIGHUP handler is in place
        assert publish._pid_alive(child.pid) is True
        with pytest.raises(subprocess.TimeoutExpired):
            child.wait(timeout=0.3)
    finally:
        child.kill()
        child.wait()
        child.stdout.close()


def test_fsync_dir(tmp_path, monkeypatch):
    seen = []
    real = os.fsync

    def fsync(fd):
        seen.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    fds = len(os.listdir("/proc/self/fd"))
    assert publish.fsync_dir(tmp_path) is None
    assert seen == [str(tmp_path)]
    assert len(os.listdir("/proc/self/fd")) == fds  # the directory is closed again
    assert publish.fsync_dir(tmp_path / "missing") is None  # cannot be opened: skipped
    assert seen == [str(tmp_path)]

    def boom(fd):
        raise OSError(5, "EIO")

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError, match="EIO"):
        publish.fsync_dir(tmp_path)
    assert len(os.listdir("/proc/self/fd")) == fds


def test_stale_temporaries_swept_by_name_and_pid(tmp_path, caplog):
    target = tmp_path / "lib[1].h5"  # glob metacharacters in the name
    dead, me = _dead_pid(), os.getpid()
    stale = [
        f".lib[1].h5.tmp-{dead}-0123abcd",
        f".lib[1].h5.tmp-{me}-deadbeef",  # this pid, but not one it is writing
        ".lib[1].h5.tmp-2147483646-00000000",
    ]
    kept = [
        ".lib[1].h5.tmp-1-0123abcd",  # a live process
        ".lib[1].h5.tmp-9999999999-0123abcd",  # not a real pid
        f".lib[1].h5.tmp-{dead}-0123ABCD",  # not what this module makes
        f".lib[1].h5.tmp-{dead}-0123abc",
        f".lib[1].h5.tmp-{dead}-0123abcde",
        ".lib[1].h5.tmp-12345678901-0123abcd",
        f".lib[1].h5.tmp-{dead}0123abcd",
        f".lib1.h5.tmp-{dead}-0123abcd",  # another target
        f".lib[1].h5.tmpx{dead}-0123abcd",
        f"lib[1].h5.tmp-{dead}-0123abcd",
        "lib[1].h5",
    ]
    for name in stale + kept:
        (tmp_path / name).write_bytes(b"x")
    with caplog.at_level("INFO", logger="trajlib.library.publish"):
        removed = publish.remove_stale_temporaries(target)
    assert sorted(removed) == sorted(tmp_path / n for n in stale)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(kept)
    messages = [r.getMessage() for r in caplog.records]
    assert messages == [f"removed 3 stale temporary file(s) of {target}"]
    caplog.clear()
    with caplog.at_level("INFO", logger="trajlib.library.publish"):
        assert publish.remove_stale_temporaries(str(target)) == []
    assert caplog.records == []


def test_stale_temporary_that_cannot_be_removed_is_skipped(tmp_path, caplog):
    """Each one that cannot be removed is logged with its error; the sweep goes on past it
    (four of each, so that whatever the directory's order, one blocked comes before one
    removable with probability 1 - 1/70)."""
    target = tmp_path / "lib.h5"
    blocked, other = [], []
    for i in range(4):
        b = tmp_path / f".lib.h5.tmp-{_dead_pid()}-0123abc{i}"
        b.mkdir()  # unlink fails: a directory
        blocked.append(b)
        o = tmp_path / f".lib.h5.tmp-{_dead_pid()}-89abcde{i}"
        o.write_bytes(b"x")
        other.append(o)
    with caplog.at_level("INFO", logger="trajlib.library.publish"):
        assert sorted(publish.remove_stale_temporaries(target)) == sorted(other)
    assert all(b.is_dir() for b in blocked) and not any(o.exists() for o in other)
    messages = [(r.levelname, r.getMessage()) for r in caplog.records]
    assert sorted(messages[:4]) == sorted(
        ("WARNING", f"cannot remove stale temporary {b}: [Errno 21] Is a directory: '{b}'")
        for b in blocked
    )
    assert messages[4:] == [("INFO", f"removed 4 stale temporary file(s) of {target}")]


def test_sweep_that_cannot_list_the_directory_is_skipped(tmp_path, monkeypatch, caplog):
    def fail(self, pattern):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(Path, "glob", fail)
    with caplog.at_level("INFO", logger="trajlib.library.publish"):
        assert publish.remove_stale_temporaries(tmp_path / "lib.h5") == []
    assert [(r.levelname, r.getMessage()) for r in caplog.records] == [
        (
            "WARNING",
            f"cannot list {tmp_path} for stale temporaries: [Errno 13] Permission denied",
        )
    ]


def test_sweep_does_nothing_off_posix(tmp_path, monkeypatch):
    stale = tmp_path / f".lib.h5.tmp-{_dead_pid()}-0123abcd"
    stale.write_bytes(b"x")
    monkeypatch.setattr(os, "name", "nt")
    try:
        removed = publish.remove_stale_temporaries(tmp_path / "lib.h5")
    finally:
        monkeypatch.undo()
    assert removed == [] and stale.exists()


def test_atomic_publish_writes_a_temporary_fsyncs_and_renames(tmp_path, monkeypatch):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    stale = tmp_path / f".out.bin.tmp-{_dead_pid()}-0123abcd"
    stale.write_bytes(b"partial")
    synced = []
    real = os.fsync

    def fsync(fd):
        synced.append((os.readlink(f"/proc/self/fd/{fd}"), target.read_bytes()))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    temps = []

    def write_tmp(tmp):
        temps.append(tmp)
        assert not stale.exists()  # swept first
        assert isinstance(tmp, Path) and tmp.parent == tmp_path
        assert re.fullmatch(rf"\.out\.bin\.tmp-{os.getpid()}-[0-9a-f]{{8}}", tmp.name)
        tmp.write_bytes(b"new")
        assert publish.remove_stale_temporaries(target) == []  # in flight: not stale
        assert tmp.exists() and target.read_bytes() == b"old"

    assert publish.atomic_publish(str(target), write_tmp) == target
    assert target.read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]
    [tmp] = temps
    assert synced == [(str(tmp), b"old"), (str(tmp_path), b"new")]
    tmp.write_bytes(b"left")  # no longer in flight: a leftover of this pid is stale
    assert publish.remove_stale_temporaries(target) == [tmp]


@pytest.mark.parametrize("error", [ValueError("bad"), KeyboardInterrupt()])
def test_atomic_publish_failure_leaves_the_old_file_and_no_temporary(tmp_path, error):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    temps = []

    def write_tmp(tmp):
        temps.append(tmp)
        tmp.write_bytes(b"half")
        raise error

    with pytest.raises(type(error)) as info:
        publish.atomic_publish(target, write_tmp)
    assert info.value is error
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]
    temps[0].write_bytes(b"left")
    assert publish.remove_stale_temporaries(target) == temps


def test_atomic_publish_failure_before_the_temporary_exists_raises_the_failure(tmp_path):
    """A write that fails before creating the temporary: its own error, no other."""
    error = RuntimeError("no space before the first byte")

    def fail(tmp):
        raise error

    with pytest.raises(RuntimeError) as info:
        publish.atomic_publish(tmp_path / "out.bin", fail)
    assert info.value is error and info.value.__context__ is None
    assert list(tmp_path.iterdir()) == []


def test_atomic_publish_needs_the_temporary_written(tmp_path):
    with pytest.raises(FileNotFoundError):
        publish.atomic_publish(tmp_path / "out.bin", lambda tmp: None)
    assert list(tmp_path.iterdir()) == []
