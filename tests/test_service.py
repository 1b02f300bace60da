"""The trajectory service: in-process endpoints, a live hopper-serve, the client, a fuzzer."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

import trajlib as tl
from client.http import (
    PROBLEM_EXCEPTIONS,
    InvalidRequest,
    NotReady,
    OutsideGrid,
    ProblemError,
    ServiceLookup,
    ServiceTimeout,
    ServiceUnreachable,
    SolveFailed,
    UnconvergedCell,
)
from client.protocol import PROBLEMS, problem_type
from server import ServiceSettings, create_app

REPO = Path(__file__).resolve().parents[1]
READY_TIMEOUT = 30.0  # s, for a subprocess to answer /readyz
GOOD = {"gamma": 0.09, "dx": 0.4, "dl": -2.45}
FUZZ_EXAMPLES = 25  # schemathesis examples per operation and phase


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_ready(url: str, proc: subprocess.Popen, status: int = 200) -> None:
    deadline = time.monotonic() + READY_TIMEOUT
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"hopper-serve exited with {proc.returncode}"
        try:
            if httpx.get(f"{url}/livez", timeout=0.5).status_code == 200:
                assert httpx.get(f"{url}/readyz", timeout=0.5).status_code == status
                return
        except httpx.HTTPError:
            time.sleep(0.1)
    raise AssertionError(f"{url} not up within {READY_TIMEOUT} s")


def _serve(library: Path):
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", str(library), "--port", str(port)],
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    return proc, f"http://127.0.0.1:{port}"


def _stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


@pytest.fixture(scope="module")
def damaged(damaged_tiny_library):
    return damaged_tiny_library


@pytest.fixture(scope="module")
def app_client(damaged):
    return TestClient(create_app(ServiceSettings(library=damaged)))


@pytest.fixture(scope="module")
def live(tiny_library):
    proc, url = _serve(tiny_library)
    _wait_ready(url, proc)
    yield proc, url
    _stop(proc)


def _no_constant(token: str):
    raise AssertionError(f"non-JSON token {token} in a problem document")


def _post(c, path, body=None, content=None, headers=None):
    if content is not None:
        return c.post(
            path, content=content, headers=headers or {"content-type": "application/json"}
        )
    return c.post(path, json=body)


# --- in-process ---------------------------------------------------------------------------


def test_node_query_over_http_returns_the_stored_entry(tiny_library):
    lib = tl.read_library(tiny_library)
    c = TestClient(create_app(ServiceSettings(library=tiny_library)))
    idx = (1, 0, 1)
    point = {a.name: float(a.values[i]) for a, i in zip(lib.axes, idx, strict=True)}
    r = c.post("/v1/stance", json={"point": point, "include_nodes": True})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["duration"] == lib.duration[idx] and body["cell"] == [1, 0, 0]  # last node: cell 0
    np.testing.assert_array_equal(np.array(body["nodes"]["flat"]), lib.flat[idx])
    np.testing.assert_array_equal(np.array(body["channels"]["l"]), lib.flat[idx][0, 0])
    assert body["source"] == "library" and body["units"]["F"] == "N"
    assert len(body["checksum"]) == 64


def test_metadata_names_units_bounds_and_counts(app_client, damaged):
    info = app_client.get("/v1/library").json()
    lib = tl.read_library(damaged)
    assert info["entries"] == 12 and info["converged"] == 11 and info["feasible"] == 10
    assert [a["name"] for a in info["axes"]] == ["gamma", "dx", "dl"]
    assert info["axes"][0]["units"] == "rad" and info["axes"][0]["max"] == 0.11
    assert info["params"]["tau_max"] == {"value": lib.params.tau_max, "units": "N*m"}
    assert info["schema_version"] == tl.SCHEMA_VERSION and info["convention"] == "consistent"
    assert "git_revision" in info["provenance"]


def test_batch_answers_each_point_like_a_single_query(app_client):
    pts = [{"gamma": 0.095, "dx": 0.4, "dl": -2.45}, {"gamma": 0.10, "dx": 0.38, "dl": -2.42}]
    r = app_client.post(
        "/v1/stance/batch",
        json={"queries": [{"point": p, "psi0": 0.1 * i} for i, p in enumerate(pts)], "samples": 21},
    )
    assert r.status_code == 200, r.text
    batch = r.json()
    for i, p in enumerate(pts):
        one = app_client.post(
            "/v1/stance", json={"point": p, "psi0": 0.1 * i, "samples": 21}
        ).json()
        assert batch["duration"][i] == one["duration"]
        for ch in ("F", "tau", "psi", "grf_t"):
            np.testing.assert_allclose(batch["channels"][ch][i], one["channels"][ch], atol=1e-12)


def test_flight_plan_matches_the_closed_form(app_client):
    lo = {"gamma": -0.09, "dgamma": -0.3, "dx": 0.4, "dy": 2.4}
    r = app_client.post("/v1/flight", json={"liftoff": lo, "gamma_d": 0.09, "samples": 11})
    assert r.status_code == 200, r.text
    body = r.json()
    plan = tl.plan_flight(tl.LiftoffState(**lo), 0.09, tl.HopperParams())
    assert body["duration"] == pytest.approx(plan.duration, rel=1e-14)
    ref = plan.trajectory.evaluate(np.array(body["t"]), ("gamma", "tau"))
    np.testing.assert_allclose(body["channels"]["gamma"], ref["gamma"], atol=1e-14)
    np.testing.assert_allclose(body["channels"]["tau"], ref["tau"], atol=1e-12)


BAD = [
    # (what, request, status, problem slug)
    ("NaN", b'{"point": {"gamma": NaN, "dx": 0.4, "dl": -2.45}}', 422, "invalid-request"),
    (
        "Infinity",
        b'{"point": {"gamma": 0.09, "dx": Infinity, "dl": -2.45}}',
        422,
        "invalid-request",
    ),
    ("1e400", b'{"point": {"gamma": 0.09, "dx": 0.4, "dl": -1e400}}', 422, "invalid-request"),
    ("string", {"point": {**GOOD, "gamma": "0.09"}}, 422, "invalid-request"),
    ("bool", {"point": {**GOOD, "gamma": True}}, 422, "invalid-request"),
    ("null", {"point": {**GOOD, "gamma": None}}, 422, "invalid-request"),
    ("missing field", {"point": {"gamma": 0.09, "dx": 0.4}}, 422, "invalid-request"),
    ("unknown field", {"point": GOOD, "colour": "red"}, 422, "invalid-request"),
    ("outside the grid", {"point": {**GOOD, "gamma": 0.5}}, 422, "outside-grid"),
    ("too many times", {"point": GOOD, "times": [0.0] * 5000}, 422, "invalid-request"),
    ("unknown channel", {"point": GOOD, "channels": ["F", "nope"]}, 422, "invalid-request"),
    ("not JSON", b"{point", 422, "invalid-request"),
    ("time past T", {"point": GOOD, "times": [0.0, 1.0]}, 422, "invalid-parameter"),
    ("failed cell", {"point": {**GOOD, "gamma": 0.08, "dx": 0.36}}, 422, "unconverged-cell"),
    (
        "infeasible cell",
        {"point": {"gamma": 0.105, "dx": 0.44, "dl": -2.41}, "require_feasible": True},
        422,
        "infeasible",
    ),
    ("oversized body", b'{"point": ' + b" " * 3_000_000 + b"}", 413, "body-too-large"),
]


@pytest.mark.parametrize("what, request_body, status, slug", BAD, ids=[b[0] for b in BAD])
def test_bad_input_table(app_client, what, request_body, status, slug):
    if isinstance(request_body, bytes):
        r = _post(app_client, "/v1/stance", content=request_body)
    else:
        r = _post(app_client, "/v1/stance", request_body)
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert body["type"] == problem_type(slug) and body["status"] == status
    assert body["title"] == PROBLEMS[slug][1] and body["detail"]
    json.loads(r.text, parse_constant=_no_constant)  # strict JSON: no bare NaN/Infinity


def test_problems_name_the_field_value_and_range(app_client):
    r = app_client.post("/v1/stance", json={"point": {**GOOD, "gamma": 0.5}})
    body = r.json()
    assert body["field"] == "point.gamma" and body["value"] == 0.5 and "0.11" in body["allowed"]
    r = _post(
        app_client, "/v1/stance", content=b'{"point": {"gamma": NaN, "dx": 0.4, "dl": -2.45}}'
    )
    assert r.json()["field"] == "point.gamma" and r.json()["value"] == "nan"
    json.loads(r.text, parse_constant=_no_constant)  # strict JSON: no NaN token anywhere


def test_solve_endpoint_answers_outside_the_grid(app_client):
    r = app_client.post("/v1/stance/solve", json={"point": {**GOOD, "gamma": 0.13}, "samples": 11})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["source"] == "solver" and body["cell"] is None
    assert abs(body["channels"]["gamma"][0] - 0.13) < 1e-9
    assert abs(body["channels"]["F"][0]) < 1e-9 and abs(body["channels"]["F"][-1]) < 1e-9
    r = app_client.post("/v1/stance/solve", json={"point": {**GOOD, "gamma": 1.4}})
    assert r.status_code == 422 and r.json()["type"] == problem_type("solve-failed")


def test_solve_online_fills_a_failed_cell(app_client):
    point = {**GOOD, "gamma": 0.08, "dx": 0.36}
    r = app_client.post("/v1/stance", json={"point": point, "solve_online": True})
    assert r.status_code == 200 and r.json()["source"] == "solver"


def test_not_ready_on_a_corrupt_library(tiny_library, tmp_path):
    bad = tmp_path / "corrupt.h5"
    shutil.copy(tiny_library, bad)
    data = bytearray(bad.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)
    bad.write_bytes(bytes(data))
    c = TestClient(create_app(ServiceSettings(library=bad)))
    assert c.get("/livez").status_code == 200
    r = c.get("/readyz")
    assert r.status_code == 503 and r.json()["type"] == problem_type("not-ready")
    assert "Library" in r.json()["detail"] or "corrupt" in r.json()["detail"].lower()
    r = c.post("/v1/stance", json={"point": GOOD})
    assert r.status_code == 503 and "no library" in r.json()["detail"]
    missing = TestClient(create_app(ServiceSettings(library=tmp_path / "nope.h5")))
    assert missing.get("/readyz").status_code == 503


def test_docs_are_served_offline(app_client):
    page = app_client.get("/docs")
    assert page.status_code == 200 and "/docs-assets/swagger-ui-bundle.js" in page.text
    assert "cdn" not in page.text.lower()
    assert app_client.get("/docs-assets/swagger-ui-bundle.js").status_code == 200
    spec = app_client.get("/openapi.json").json()
    op = spec["paths"]["/v1/stance"]["post"]
    for code in ("413", "422", "500", "503"):
        assert "application/problem+json" in op["responses"][code]["content"]
    grid = spec["components"]["schemas"]["Point"]["properties"]["gamma"]
    assert grid["minimum"] == 0.07 and grid["maximum"] == 0.11


# --- a live hopper-serve ------------------------------------------------------------------


def test_client_against_live_service_matches_local_lookup(live, tiny_library):
    _, url = live
    local = tl.StanceLookup(tl.read_library(tiny_library))
    rng = np.random.default_rng(5)
    with ServiceLookup(url, timeout=5.0) as remote:
        for _ in range(5):
            x = [0.07 + 0.04 * rng.random(), 0.35 + 0.1 * rng.random(), -2.5 + 0.1 * rng.random()]
            a, b = local.query(x), remote.query(x)
            assert a.cell == b.cell and a.feasible == b.feasible
            assert a.trajectory.duration == b.trajectory.duration
            t = a.trajectory.uniform_times(37)
            ea, eb = a.trajectory.evaluate(t), b.trajectory.evaluate(t)
            for ch in tl.CHANNELS:
                np.testing.assert_array_equal(ea[ch], eb[ch], err_msg=ch)
        xs = [[0.08, 0.4, -2.45], [0.1, 0.44, -2.41]]
        A, B = local.answer(xs, samples=11), remote.answer(xs, samples=11)
        for ch in tl.CHANNELS:
            np.testing.assert_array_equal(A.channels[ch], B.channels[ch], err_msg=ch)
        fl = remote.flight(tl.LiftoffState(-0.09, -0.3, 0.4, 2.4), gamma_d=0.09)
        assert fl.duration == pytest.approx(
            tl.plan_flight(tl.LiftoffState(-0.09, -0.3, 0.4, 2.4), 0.09, local.params).duration
        )


def test_client_maps_problem_types_to_exceptions(damaged):
    proc, url = _serve(damaged)
    try:
        _wait_ready(url, proc)
        with ServiceLookup(url, timeout=5.0, retries=0) as c:
            with pytest.raises(OutsideGrid) as info:
                c.query({**GOOD, "gamma": 0.5})
            assert isinstance(info.value, tl.OutsideGridError)  # the local lookup's type too
            with pytest.raises(UnconvergedCell) as info:
                c.query({**GOOD, "gamma": 0.08, "dx": 0.36})
            assert isinstance(info.value, tl.UnconvergedCellError) and info.value.cell == (0, 0, 0)
            with pytest.raises(tl.InfeasibleCellError):
                c.query({"gamma": 0.105, "dx": 0.44, "dl": -2.41}, require_feasible=True)
            with pytest.raises(tl.ParameterError):
                c.answer([GOOD], times=[0.0, 2.0])
            with pytest.raises(InvalidRequest):
                c.answer([GOOD], samples=1)
            r = c.query({**GOOD, "gamma": 0.08, "dx": 0.36}, solve_online=True)
            assert r.cell is None and r.trajectory.duration > 0
        assert set(PROBLEM_EXCEPTIONS) == set(PROBLEMS)
        for slug, cls in PROBLEM_EXCEPTIONS.items():
            exc = cls({"type": problem_type(slug), "status": PROBLEMS[slug][0], "detail": "x"})
            assert isinstance(exc, ProblemError) and exc.slug == slug
        with pytest.raises(SolveFailed):
            httpx_post = httpx.post(
                f"{url}/v1/stance/solve", json={"point": {**GOOD, "gamma": 1.4}}, timeout=10
            )
            from client.http import _raise_for_problem

            _raise_for_problem(httpx_post)
    finally:
        assert _stop(proc) == 0


def test_not_ready_service_raises_not_ready(tmp_path):
    proc, url = _serve(tmp_path / "missing.h5")
    try:
        _wait_ready(url, proc, status=503)
        with ServiceLookup(url, timeout=2.0, retries=1, backoff=0.01) as c:
            assert not c.ready()
            with pytest.raises(NotReady):
                c.query(GOOD)
    finally:
        _stop(proc)


def test_stopped_service_gives_connect_error_after_bounded_retries(tiny_library):
    proc, url = _serve(tiny_library)
    _wait_ready(url, proc)
    with ServiceLookup(url, timeout=2.0, retries=2, backoff=0.05) as c:
        assert c.query(GOOD).trajectory.duration > 0
        assert _stop(proc) == 0
        t0 = time.monotonic()
        with pytest.raises(ServiceUnreachable, match="after 3 attempts"):
            c.query(GOOD)
        elapsed = time.monotonic() - t0
    assert 0.15 <= elapsed < 5.0  # waited 0.05 + 0.1 s between attempts, and no longer


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"timeout": 0.0}, "timeout"),
        ({"timeout": float("nan")}, "timeout"),
        ({"timeout": "1"}, "timeout"),
        ({"base_url": "127.0.0.1:8000"}, "base_url"),
        ({"base_url": "ftp://127.0.0.1"}, "base_url"),
    ],
)
def test_client_refuses_bad_settings(kwargs, field):
    args = {"base_url": "http://127.0.0.1:8000", **kwargs}
    with pytest.raises(tl.ParameterError) as err:
        ServiceLookup(args.pop("base_url"), **args)
    assert err.value.field == field


def test_a_timeout_shorter_than_the_answer_raises_service_timeout(live):
    _, url = live
    # The timeout is the per-request setting the study cuts to its deadline.
    with ServiceLookup(url, timeout=5.0, retries=0) as c:
        assert c.query(GOOD).trajectory.duration > 0
        c.timeout = 0.005  # a batch of 1000 points takes some 40 ms to answer
        with pytest.raises(ServiceTimeout):
            c.answer([GOOD] * 1000, channels=("l",))
        c.timeout = 5.0
        assert c.query(GOOD).trajectory.duration > 0  # the client is still usable


def test_cli_usage_errors_exit_3():
    for args in (["lib.h5", "--port", "70000"], ["lib.h5", "--workers", "0"], [""]):
        r = subprocess.run(
            [sys.executable, "-m", "server.cli", *args], env=_env(), capture_output=True, text=True
        )
        assert r.returncode == 3, r.stderr
        assert len(r.stderr.strip().splitlines()) <= 3 and "Traceback" not in r.stderr


def test_schemathesis_finds_nothing(live, tmp_path):
    _, url = live
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "schemathesis.cli",
            "--config-file",
            str(REPO / "tests" / "schemathesis.toml"),
            "run",
            f"{url}/openapi.json",
            "--checks",
            "all",
            "--seed",
            "20261215",
            "--max-examples",
            str(FUZZ_EXAMPLES),
            "--no-color",
        ],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
    )
    tail = "\n".join(r.stdout.splitlines()[-40:])
    assert r.returncode == 0, tail
    assert "No issues found" in r.stdout, tail


def test_async_client_answers_like_the_sync_one(live):
    import asyncio

    from client.http import AsyncServiceLookup

    _, url = live

    async def both():
        async with AsyncServiceLookup(url, timeout=5.0) as c:
            return await c.query(GOOD)

    a = asyncio.run(both())
    with ServiceLookup(url, timeout=5.0) as c:
        b = c.query(GOOD)
    assert a.cell == b.cell and a.trajectory.duration == b.trajectory.duration
    t = b.trajectory.uniform_times(11)
    np.testing.assert_array_equal(a.trajectory("F", t), b.trajectory("F", t))
