"""The service under load and faults, bounded for CI (bench/bench_load.py has the full runs).

Real parts: ``hopper-serve`` subprocesses on 127.0.0.1, real signals, a bounded async
httpx client that counts every request it sends and every answer it gets, and a real
Dask LocalCluster whose worker is SIGKILLed mid-build. Every loop is bounded in count
and in time. The admin endpoint and the online-solve limit are exercised in-process.
"""

import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import anyio
import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import SecretStr

import trajlib as tl
from client.protocol import PROBLEM_JSON, problem_type
from jobs.build_library import EXIT_OK, build
from jobs.grid import load_spec
from jobs.shards import plan_grid, plan_heldout
from server import ServiceSettings, create_app
from server.state import load_library
from trajlib.library import data_digests, read_library

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
import bench_load as bl  # noqa: E402

SOAK_REQUESTS = 2000  # CI's version of the bench's 100,000
SOAK_CONNECTIONS = 32
WARM_UP = 300  # requests before the first RSS tenth
RSS_GROWTH_MAX = 0.10
OVERLOAD_LIMIT = 4
OVERLOAD_P50_MS = 20.0  # "a few milliseconds", with a margin for a loaded 2-core runner
DRAIN = 5.0  # s
TOKEN = "a-test-admin-token-0123456789"
DATA = REPO / "tests" / "data"
KILL_OVERRIDES = ["axes.gamma.count=5", "axes.dx.values=[0.35, 0.4, 0.45]", "library.shard_size=2"]
POLL = 0.005  # s


@pytest.fixture(scope="module")
def other_library(tiny_library, tmp_path_factory):
    """The tiny library written again: valid, same axes, another checksum."""
    out = tmp_path_factory.mktemp("other") / "other.h5"
    bl.rewrite_library(tiny_library, out)
    return out


def _good_answers(load: bl.Load) -> bool:
    return load.count() == {"answered": load.sent} and set(load.status) == {200}


def test_soak_answers_everything_and_memory_stays_flat(tiny_library, tmp_path):
    log = tmp_path / "serve.log"
    with bl.Service(tiny_library, access_log=True, log=log) as svc:
        assert _good_answers(bl.drive(svc.url, connections=8, total=WARM_UP))
        with bl.RssSampler(svc) as rss:
            t0 = time.monotonic()
            load = bl.drive(
                svc.url,
                connections=SOAK_CONNECTIONS,
                total=SOAK_REQUESTS,
                time_limit=120,
                check_body=True,
            )
            t1 = time.monotonic()
        served = svc.metric("hopper_http_requests_total", endpoint="/v1/stance", status="200")
        buckets = svc.metric("hopper_http_request_duration_seconds_count", endpoint="/v1/stance")
        checksum = load_library(tiny_library).checksum
        assert svc.stop()[0] == 0
    assert load.sent == SOAK_REQUESTS and _good_answers(load)
    assert set(load.checksum) == {checksum}
    assert served == buckets == SOAK_REQUESTS + WARM_UP
    first, last = rss.tenths(t0, t1)
    assert last / first - 1 <= RSS_GROWTH_MAX, (first, last)
    lines = [x for x in log.read_text().splitlines() if '"event":"request"' in x]
    stance = [x for x in lines if '"path":"/v1/stance"' in x]
    assert len(stance) == SOAK_REQUESTS + WARM_UP
    assert all('"status":200' in x and checksum in x for x in stance)
    assert not any("channels" in x or "gamma" in x for x in lines)  # no payloads


def test_sigterm_under_load_answers_every_request_it_took(tiny_library):
    r = bl.sigterm_under_load(tiny_library, connections=16, drain=DRAIN, before=1.5)
    assert r["exit_code"] == 0 and r["exit_seconds"] < DRAIN
    # Every request sent was answered, or refused at connect (it never reached the
    # service: the listener was closed); none failed once sent.
    assert set(r["outcomes"]) <= {"answered", "refused"}, r
    assert set(r["statuses"]) <= {200, 0}, r
    assert r["in_flight_answered_200"] >= 1 and r["answered_after_signal"] >= 1, r
    # The service's own log: it sent exactly the answers the client got.
    assert r["service_logged_answers"] == {200: r["outcomes"]["answered"]}, r


def test_reload_under_load_on_two_workers(tiny_library, other_library):
    r = bl.reload_under_load(
        tiny_library, other_library, workers=2, connections=8, before=1.5, after=1.5
    )
    assert r["outcomes"] == {"answered": r["sent"]} and r["statuses"] == {200: r["sent"]}, r
    assert r["answers_old"] > 0 and r["answers_after_swap"] > 0, r
    assert r["answers_old"] + r["answers_new"] == r["sent"], r  # every answer names one
    assert r["answers_after_swap_not_new"] == 0, r
    # A corrupt file published the same way: refused by both workers, the new one serves.
    assert r["corrupt_refused_by"] == 2, r
    assert r["after_corrupt"]["statuses"] == {200: 200}, r
    assert r["after_corrupt_checksums"] == [r["new"]], r
    assert r["exit_code"] == 0


def test_overload_answers_503_at_once_and_recovers(tiny_library):
    r = bl.overload(tiny_library, limit=OVERLOAD_LIMIT, probes=50)
    assert r["baseline_200"]["statuses"] == {200: 50}
    over = r["over_limit_1_conn"]
    assert over["statuses"] == {503: 50}
    many = r["over_limit_32_conn_wrk"]
    if many is not None:  # wrk installed: every answer a 503
        assert many["requests"] > 0 and many["errors"]["status"] == many["requests"], many
    assert over["p50_ms"] < OVERLOAD_P50_MS, over
    assert r["sample_503"] == {
        "status": 503,
        "content_type": PROBLEM_JSON,
        "retry_after": "1",
        "type": problem_type("overloaded"),
    }
    assert r["held_requests_statuses"] == {200: OVERLOAD_LIMIT}  # taken on, then answered
    assert r["recovered"]["statuses"] == {200: 50}
    counted = 50 + 1 + (many["requests"] if many else 0)
    in_flight_at_wrk_stop = 32 if many else 0  # refused, but wrk stopped before reading
    assert counted <= r["overloaded_total_metric"] <= counted + in_flight_at_wrk_stop


# --- in-process ---------------------------------------------------------------------------


def _stance(c: TestClient):
    return c.post("/v1/stance", json={"point": bl.POINT})


def test_admin_reload_needs_its_token_and_refuses_bad_libraries(
    tiny_library, other_library, tmp_path
):
    off = TestClient(create_app(ServiceSettings(library=tiny_library)))
    assert off.post("/admin/reload").status_code == 404  # no token: no endpoint
    served = tmp_path / "served.h5"
    served.write_bytes(tiny_library.read_bytes())
    app = create_app(ServiceSettings(library=served, admin_token=SecretStr(TOKEN)))
    c = TestClient(app)
    old, new = load_library(served).checksum, load_library(other_library).checksum
    auth = {"authorization": f"Bearer {TOKEN}"}
    for headers in ({}, {"authorization": "Bearer wrong-token-0123456789"}):
        r = c.post("/admin/reload", headers=headers)
        assert r.status_code == 401 and r.headers["content-type"] == PROBLEM_JSON
        assert r.headers["www-authenticate"] == "Bearer"
    assert c.post("/admin/reload", headers=auth).json()["outcome"] == "unchanged"

    corrupt = tmp_path / "corrupt.h5"
    bl.corrupt_copy(tiny_library, corrupt)
    lib = tl.read_library(tiny_library)
    shifted = tmp_path / "shifted.h5"
    axes = (replace(lib.axes[0], values=lib.axes[0].values + 0.01), *lib.axes[1:])
    bl.rewrite_library(tiny_library, shifted, axes=axes)
    for path, why in ((corrupt, "failed validation"), (shifted, "request schema"),
                      (tmp_path / "missing.h5", "no library")):  # fmt: skip
        r = c.post("/admin/reload", headers=auth, json={"path": str(path)})
        assert r.status_code == 409 and r.headers["content-type"] == PROBLEM_JSON, r.text
        assert r.json()["type"] == "/problems/reload-refused" and why in r.json()["detail"]
        a = _stance(c)
        assert a.json()["checksum"] == old == a.headers["x-library-checksum"]

    r = c.post("/admin/reload", headers=auth, json={"path": str(other_library)})
    assert r.status_code == 200, r.text
    assert r.json() == {
        "outcome": "swapped",
        "path": str(other_library),
        "checksum": new,
        "previous": old,
        "workers_notified": False,
    }
    a = _stance(c)
    assert a.json()["checksum"] == new == a.headers["x-library-checksum"]
    flight = c.post(
        "/v1/flight", json={"liftoff": {"gamma": -0.09, "dgamma": -0.3, "dx": 0.4, "dy": 2.4}}
    )
    assert flight.json()["checksum"] == new
    text = c.get("/metrics").text
    assert 'hopper_library_reloads_total{outcome="refused"}' in text
    assert f'hopper_library_info{{checksum="{new}"}} 1.0' in text


def test_online_solve_is_refused_at_once_when_every_slot_is_busy(tiny_library):
    app = create_app(ServiceSettings(library=tiny_library, online_concurrency=1))
    limiter: anyio.CapacityLimiter = app.state.online_limiter
    holder = object()

    async def hold() -> None:
        limiter.acquire_on_behalf_of_nowait(holder)  # a solve that holds the only slot

    async def release() -> None:
        limiter.release_on_behalf_of(holder)

    with TestClient(app) as c:
        c.portal.call(hold)
        try:
            t0 = time.monotonic()
            r = c.post("/v1/stance/solve", json={"point": bl.POINT})
            elapsed = time.monotonic() - t0
            assert r.status_code == 503 and r.headers["retry-after"] == "1"
            assert r.json()["type"] == problem_type("overloaded") and "slots" in r.json()["detail"]
            assert elapsed < 1.0  # not queued behind the held slot
            assert _stance(c).status_code == 200  # library answers are not held up
        finally:
            c.portal.call(release)
        r = c.post("/v1/stance/solve", json={"point": bl.POINT})
        assert r.status_code == 200 and r.json()["source"] == "solver"


# --- a Dask worker killed mid-build --------------------------------------------------------


def test_dask_worker_killed_mid_build_still_builds_the_same_library(tmp_path):
    distributed = pytest.importorskip("distributed")
    spec = load_spec(DATA / "tiny.toml", KILL_OVERRIDES)
    n_shards = len(plan_grid(spec)) + len(plan_heldout(spec))
    build(spec, tmp_path / "ref.h5", workers=1)
    reference = data_digests(read_library(tmp_path / "ref.h5"))

    out = tmp_path / "dask.h5"
    parts = out.with_name(out.name + ".parts")
    overrides = [a for o in KILL_OVERRIDES for a in ("--set", o)]
    with (
        distributed.LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        pids = client.run(os.getpid)
        cmd = [sys.executable, "-m", "jobs.build_library", "build", str(DATA / "tiny.toml")]
        cmd += [*overrides, "--out", str(out), "--scheduler", cluster.scheduler_address]
        proc = subprocess.Popen(
            [*cmd, "--no-progress"],
            cwd=REPO,
            env=bl._env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        try:
            deadline = time.monotonic() + 120
            while not (parts.exists() and any(parts.glob("*.npz"))):
                assert proc.poll() is None, "the build ended before a worker could be killed"
                assert time.monotonic() < deadline
                time.sleep(POLL)
            victim = next(iter(pids.values()))
            os.kill(victim, signal.SIGKILL)
            done_at_kill = len(list(parts.glob("*.npz")))
            output, _ = proc.communicate(timeout=180)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert proc.returncode == EXIT_OK, output.decode(errors="replace")[-2000:]
        client.wait_for_workers(2, timeout=60)
        assert victim not in client.run(os.getpid).values()  # the nanny started a new one
    assert 1 <= done_at_kill < n_shards
    assert data_digests(read_library(out)) == reference
    assert np.all(read_library(out).converged)
