"""The library's SHA-256 digests (trajlib.library.digest) against hashlib and the committed files.

A dataset's digest is SHA-256 over its dtype string, its shape and its little-endian C-order
bytes, so it names the values whatever the byte order or memory layout they are held in.
The committed libraries carry manifests written when they were built; every digest
recomputed now must still match them, or no file written before would read.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from trajlib.library import data_digests, read_library
from trajlib.library.digest import ATTRS_KEY, _attrs_digest, _digest
from trajlib.library.schema import NONDETERMINISTIC

DATA = Path(__file__).parent / "data"
COMMITTED = sorted(DATA.glob("stance-library-*.h5"))


def sha(*parts: bytes) -> str:
    return hashlib.sha256(b"".join(parts)).hexdigest()


def test_digest_is_sha256_of_dtype_shape_and_little_endian_bytes():
    a = np.array([1.5, -2.0, 3.25])
    assert _digest(a) == sha(b"<f8(3,)", a.astype("<f8").tobytes())
    i = np.arange(6, dtype="<i4").reshape(2, 3)
    assert _digest(i) == sha(b"<i4(2, 3)", i.tobytes())
    flags = np.array([True, False])
    assert _digest(flags) == sha(b"|b1(2,)", b"\x01\x00")


def test_digest_does_not_depend_on_byte_order_or_layout():
    a = np.linspace(-1.0, 2.0, 12).reshape(3, 4)
    big = a.astype(">f8")
    assert big.tobytes() != a.tobytes()  # the same values in other bytes
    assert _digest(big) == _digest(a)
    assert _digest(np.asfortranarray(a)) == _digest(a)
    assert _digest(a[:, ::2]) == _digest(np.ascontiguousarray(a[:, ::2]))
    assert _digest(np.arange(4, dtype=">i2")) == _digest(np.arange(4, dtype="<i2"))


def test_digest_tells_shape_dtype_and_values_apart():
    a = np.arange(6.0)
    seen = {
        _digest(a),
        _digest(a.reshape(2, 3)),
        _digest(a.reshape(3, 2)),
        _digest(a.astype("f4")),
        _digest(a.astype("i8")),
        _digest(a + np.finfo(float).eps * 8),
    }
    assert len(seen) == 6


def test_strings_hash_as_stored():
    s = np.array([b"ok", b"failed"], dtype="S6")
    assert _digest(s) == sha(b"|S6(2,)", b"ok\x00\x00\x00\x00failed")


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: p.stem)
def test_committed_manifests_match_the_digests_recomputed_now(path):
    with h5py.File(path, "r") as f:
        manifest = json.loads(f.attrs["manifest"])
        assert manifest.pop(ATTRS_KEY) == _attrs_digest(f)
        for name, digest in manifest.items():
            assert _digest(f[name][()]) == digest, name
    lib = read_library(path)
    everything = data_digests(lib, reproducible_only=False)
    # the reader fills fields a 1.0 or 1.1 file lacks; every stored one must agree
    assert {k: everything[k] for k in manifest} == manifest
    reproducible = data_digests(lib)
    assert set(everything) - set(reproducible) == set(NONDETERMINISTIC) & set(everything)
    assert all(reproducible[k] == everything[k] for k in reproducible)


def _attrs_file(path, **root):
    with h5py.File(path, "w") as f:
        f.attrs.update(root)
        g = f.create_group("g")
        g.attrs["x"] = np.array([2.5, -1.0])
        f.create_dataset("g/d", data=np.zeros(2)).attrs["units"] = "m"
    return path


def test_attrs_digest_written_out(tmp_path):
    path = _attrs_file(tmp_path / "a.h5", name="lib", n=np.int32(3), tag=np.bytes_(b"v1"))
    with h5py.File(path, "r") as f:
        assert isinstance(f.attrs["tag"], bytes)  # a byte string comes back as bytes
    h = hashlib.sha256()
    for where, name, enc in [
        ("/", "n", b"<i4" + np.int32(3).tobytes()),
        ("/", "name", b"s:lib"),
        ("/", "tag", b"s:v1"),
        ("/g", "x", b"<f8" + np.array([2.5, -1.0]).tobytes()),
        ("/g/d", "units", b"s:m"),
    ]:
        h.update(f"{where}\0{name}\0{len(enc)}\0".encode() + enc)
    with h5py.File(path, "r") as f:
        assert _attrs_digest(f) == h.hexdigest()


def test_attrs_digest_sees_every_attribute_but_the_manifest_and_the_flag(tmp_path):
    with h5py.File(_attrs_file(tmp_path / "a.h5", name="lib"), "r") as f:
        base = _attrs_digest(f)
    with h5py.File(_attrs_file(tmp_path / "b.h5", name="lib", manifest="{}", complete=1)) as f:
        assert _attrs_digest(f) == base  # the two written last are not hashed
    with h5py.File(_attrs_file(tmp_path / "c.h5", name="lib2"), "r") as f:
        assert _attrs_digest(f) != base
    with h5py.File(_attrs_file(tmp_path / "d.h5", name="lib"), "a") as f:
        f["g/d"].attrs["units"] = "s"
        assert _attrs_digest(f) != base
        f["g/d"].attrs["units"] = "m"
        f["g"].attrs["x"] = np.array([2.5, -1.0], dtype=">f8")  # the same values, big-endian
        assert f["g"].attrs["x"].dtype.str == ">f8"
        assert _attrs_digest(f) == base


def _wider(a: np.ndarray) -> np.ndarray:
    """The same values in a wider dtype (long double, int64, or longer strings)."""
    kind = a.dtype.kind
    if kind == "f":
        return a.astype(np.longdouble)
    if kind in "iu":
        return a.astype(np.int64)
    return a.astype(f"S{a.dtype.itemsize + 8}")


def test_digests_name_the_stored_dtype_whatever_the_arrays_are_held_in():
    """A library built in memory digests as the file it becomes: each dataset is cast to its
    stored dtype first (the writer's manifest and the reader's check agree)."""
    from dataclasses import replace

    lib = read_library(COMMITTED[-1])
    base = data_digests(lib, reproducible_only=False)
    top = {"s": lib.s, "flat": lib.flat, "psi": lib.psi, "duration": lib.duration}
    for name, arr in top.items():
        assert data_digests(replace(lib, **{name: _wider(arr)}), reproducible_only=False) == base
    for name, arr in lib.records.items():
        records = {**lib.records, name: _wider(arr)}
        assert data_digests(replace(lib, records=records), reproducible_only=False) == base, name
    h = lib.heldout
    for name in ("points", "kind", "cell", "status", "solve_time", "error", "cell_error"):
        held = replace(h, **{name: _wider(getattr(h, name))})
        assert data_digests(replace(lib, heldout=held), reproducible_only=False) == base, name
