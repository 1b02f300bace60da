"""The binary answer (client.arrays): the layout, and the same answers as JSON, served."""

from __future__ import annotations

import struct

import httpx
import numpy as np
import orjson
import pytest
from fastapi.testclient import TestClient

from client.arrays import ARRAYS, MAGIC, LayoutError, pack, unpack
from client.http import ProtocolError, ServiceLookup, _decode
from jobs.study import serve
from server import ServiceSettings, create_app
from server.service import wants_arrays

GOOD = {"gamma": 0.09, "dx": 0.4, "dl": -2.45}
OTHER = {"gamma": 0.1, "dx": 0.42, "dl": -2.43}


def _json_like(v):
    """What JSON makes of an unpacked value: NaN as None, arrays as nested lists."""
    if isinstance(v, dict):
        return {k: _json_like(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_json_like(x) for x in v]
    if isinstance(v, np.ndarray):
        return _json_like(v.tolist())
    if isinstance(v, float) and v != v:
        return None
    return v


def test_the_layout_round_trips_arrays_bit_for_bit():
    rng = np.random.default_rng(0)
    flat = rng.normal(size=(2, 4, 101))
    t = np.linspace(0.0, 0.3, 7)
    t[3] = np.nan
    body = {
        "duration": 0.3,
        "nodes": {"flat": flat, "s": np.linspace(0, 1, 101)},
        "channels": {"F": t, "empty": np.zeros((0, 3))},
        "cell": np.array([[1, 0, 2]]),
        "feasible": np.array([True, False]),
        "list": [np.float64(2.5), None, "x"],
    }
    data = pack(body)
    assert data[:4] == MAGIC and len(data) % 8 == 0
    (n,) = struct.unpack_from("<I", data, 8)
    assert (12 + n + (-(12 + n) % 8) + 8 * (flat.size + 101 + 7)) == len(data)
    got = unpack(data)
    assert np.array_equal(got["nodes"]["flat"], flat) and got["nodes"]["flat"].shape == (2, 4, 101)
    assert np.array_equal(got["channels"]["F"], t, equal_nan=True)
    assert got["channels"]["empty"].shape == (0, 3)
    assert got["cell"] == [[1, 0, 2]] and got["feasible"] == [True, False]
    assert got["duration"] == 0.3 and got["list"] == [2.5, None, "x"]
    assert (
        got["nodes"]["flat"].dtype == np.dtype("<f8") and not got["nodes"]["flat"].flags.writeable
    )


@pytest.mark.parametrize(
    "damage, match",
    [
        (lambda d: b"JSON" + d[4:], "not a binary answer"),
        (lambda d: d[:4] + struct.pack("<H", 2) + d[6:], "not a binary answer"),
        (lambda d: d[:10], "too short"),
        (lambda d: d[:-8], "outside the data"),
        (lambda d: d[:12] + b"[" + d[13:], "not JSON"),
    ],
)
def test_damaged_layouts_are_refused(damage, match):
    data = pack({"a": np.arange(3.0)})
    with pytest.raises(LayoutError, match=match):
        unpack(damage(data))
    response = httpx.Response(200, headers={"content-type": ARRAYS}, content=damage(data))
    with pytest.raises(ProtocolError):
        _decode(response)


@pytest.mark.parametrize(
    "accept, wanted",
    [
        (None, False),
        ("application/json", False),
        ("*/*", False),
        (ARRAYS, True),
        (f"{ARRAYS}, application/json;q=0.5", True),
        (f"application/json, {ARRAYS.upper()} ; q=0.9", True),
        (f"{ARRAYS};q=0", False),
        (f"{ARRAYS};q=x", False),
        (ARRAYS.encode(), True),
    ],
)
def test_the_accept_header_decides(accept, wanted):
    assert wants_arrays(accept) is wanted


@pytest.fixture(scope="module")
def live_url(tiny_library):
    """A real ``hopper-serve`` on the tiny library (jobs.study.serve: subprocess, loopback)."""
    with serve(tiny_library) as (url, _):
        yield url


@pytest.fixture(scope="module", params=[True, False], ids=["fast-path", "route"])
def app_client(request, damaged_tiny_library):
    settings = ServiceSettings(library=damaged_tiny_library, fast_path=request.param)
    return TestClient(create_app(settings))


@pytest.mark.parametrize(
    "path, body, smaller",
    [
        ("/v1/stance", {"point": GOOD, "include_nodes": True}, True),
        ("/v1/stance", {"point": GOOD, "channels": ["F"], "times": [0.0, 0.1]}, False),
        (
            "/v1/stance/batch",
            {"queries": [{"point": GOOD}, {"point": OTHER}], "include_nodes": True},
            True,
        ),
    ],
)
def test_a_binary_answer_is_the_json_answer(app_client, path, body, smaller):
    as_json = app_client.post(path, json=body)
    as_arrays = app_client.post(path, json=body, headers={"accept": ARRAYS})
    assert as_json.status_code == as_arrays.status_code == 200
    assert as_json.headers["content-type"] == "application/json"
    assert as_arrays.headers["content-type"] == ARRAYS
    assert as_json.headers["x-library-checksum"] == as_arrays.headers["x-library-checksum"]
    got = unpack(as_arrays.content, orjson.loads)
    assert _json_like(got) == orjson.loads(as_json.content)
    # 8 bytes a number against ~19 characters; a tiny answer pays for its descriptors
    assert (len(as_arrays.content) < 0.6 * len(as_json.content)) is smaller


def test_errors_stay_problem_json_when_arrays_are_asked_for(app_client):
    r = app_client.post(
        "/v1/stance", json={"point": {**GOOD, "gamma": 0.5}}, headers={"accept": ARRAYS}
    )
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"


def test_the_client_reads_both_layouts_alike(live_url):
    points = [GOOD, OTHER]
    with (
        ServiceLookup(live_url, timeout=5.0) as fast,
        ServiceLookup(live_url, timeout=5.0, arrays=False) as slow,
    ):
        a, b = fast.answer(points), slow.answer(points)
        for name in ("duration", "t", "flat_nodes", "psi_nodes", "psi0", "error", "feasible"):
            assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
        for c in a.channels:
            assert np.array_equal(a.channels[c], b.channels[c], equal_nan=True)
        qa, qb = fast.query(GOOD, liftoff_shift=0.01), slow.query(GOOD, liftoff_shift=0.01)
        ts = np.linspace(0.0, qa.trajectory.duration, 57)
        ea, eb = qa.trajectory.evaluate(ts), qb.trajectory.evaluate(ts)
        assert all(np.array_equal(ea[c], eb[c]) for c in ea)
        assert qa.sample_margins == qb.sample_margins and qa.cell == qb.cell
