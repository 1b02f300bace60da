"""Benchmark of the trajectory service: in-process lookup, sequential HTTP, wrk throughput.

Every number is a median over repeats, with the ratio against the alternative measured
in the same run (this machine is noisy). The payload throughout is the full answer: 101
samples of every channel (19 channels), boundary correction and derived channels
included, at uniformly random points of the library's grid.

Usage::

    python bench/bench_service.py [--library out/library/default.h5] [--quick]
        [--skip-fast-path] [--skip-wrk] [--json out.json]

Sections (each prints a table):

1. in-process: one point (``StanceLookup.answer``), a batch of 1000 points, and an online
   solve (``StanceLookup.solve``) of the same points;
2. sequential HTTP against a live ``hopper-serve``: p50 and p99 of a full answer and of
   /livez through ``httpx.Client``, and of the typed client's full answer and controller
   query (``client.http.ServiceLookup``) on its lean transport against
   ``httpx.HTTPTransport``, alternating; the stance fast path on and off (the app's own
   time in process, and through HTTP); a batch of full answers in the binary layout
   against JSON;
3. wrk (Debian package ``wrk``; skipped if absent) at 1, 8, 32 and 64 connections, 1 and 2
   uvicorn workers, full answer against /livez. wrk shares the 2 cores with the server.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import trajlib as tl  # noqa: E402
from client.http import ServiceLookup  # noqa: E402

SINGLE_REPEATS = 2000
BATCH_POINTS = 1000
BATCH_REPEATS = 20
SOLVE_POINTS = 30
HTTP_REQUESTS = 1000
WRK_SECONDS = 8
WRK_CONNECTIONS = (1, 8, 32, 64)
WRK_THREADS = 2
READY_TIMEOUT = 60.0  # s

LUA = """
wrk.method = "POST"
wrk.headers["Content-Type"] = "application/json"
local bodies = {}
%s
local i = 0
request = function()
  i = i %% #bodies + 1
  return wrk.format(nil, nil, nil, bodies[i])
end
"""


def _median_us(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6)


def _points(lib: tl.StanceLibrary, n: int, seed: int = 0) -> np.ndarray:
    lo = np.array([a.values[0] for a in lib.axes])
    hi = np.array([a.values[-1] for a in lib.axes])
    return lo + (hi - lo) * np.random.default_rng(seed).random((n, lo.size))


def in_process(lib: tl.StanceLibrary, quick: bool) -> dict:
    look = tl.StanceLookup(lib)
    pts = _points(lib, 200)
    k = iter(range(10**9))
    single = _median_us(
        lambda: look.answer(pts[next(k) % 200][None]), SINGLE_REPEATS // (4 if quick else 1)
    )
    batch_pts = _points(lib, BATCH_POINTS, seed=1)
    batch = _median_us(lambda: look.answer(batch_pts), BATCH_REPEATS // (4 if quick else 1))
    solve_pts = pts[: SOLVE_POINTS // (3 if quick else 1)]
    j = iter(range(10**9))
    solve = _median_us(lambda: look.solve(solve_pts[next(j) % len(solve_pts)]), len(solve_pts))
    return {
        "single_us": single,
        "batch_us_per_point": batch / BATCH_POINTS,
        "online_solve_us": solve,
        "solve_over_single": solve / single,
        "solve_over_batch_point": solve / (batch / BATCH_POINTS),
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A real ``hopper-serve`` subprocess on a free loopback port."""

    def __init__(self, library: Path, workers: int, env: dict | None = None):
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = dict(os.environ, PYTHONPATH=str(REPO), **(env or {}))
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "server.cli",
                str(library),
                "--port",
                str(self.port),
                "--workers",
                str(workers),
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )

    def __enter__(self) -> Server:
        deadline = time.monotonic() + READY_TIMEOUT
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.__exit__()
        raise RuntimeError(f"hopper-serve not ready within {READY_TIMEOUT} s")

    def __exit__(self, *exc) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def sequential_http(lib: tl.StanceLibrary, library: Path, quick: bool) -> dict:
    """Sequential requests to one worker: httpx.Client (JSON) for the full answer and
    /livez, then the typed client's full answer (``answer``: every channel, 101 samples)
    and controller query (``query``) on its default lean transport and on
    ``httpx.HTTPTransport``, the two alternating."""
    n = HTTP_REQUESTS // (4 if quick else 1)
    pts = _points(lib, n, seed=2)
    names = lib.axis_names
    typed: dict[str, list[float]] = {
        f"{call}_{tr}": [] for call in ("client_full", "client_query") for tr in ("lean", "httpx")
    }
    with Server(library, 1) as srv, httpx.Client(base_url=srv.url, timeout=5) as http:
        bodies = [json.dumps({"point": dict(zip(names, p.tolist(), strict=True))}) for p in pts]
        full, live = [], []
        for body in bodies:
            t0 = time.perf_counter()
            r = http.post("/v1/stance", content=body, headers={"content-type": "application/json"})
            full.append(time.perf_counter() - t0)
            assert r.status_code == 200, r.text
            t0 = time.perf_counter()
            http.get("/livez")
            live.append(time.perf_counter() - t0)
        size = len(r.content)
        with (
            ServiceLookup(srv.url, timeout=5) as lean,
            ServiceLookup(srv.url, timeout=5, transport=httpx.HTTPTransport()) as plain,
        ):
            for p in pts[:20]:  # warm both
                lean.answer(p), plain.answer(p), lean.query(p), plain.query(p)
            for p in pts[: n // 2]:
                for tr, client in (("lean", lean), ("httpx", plain)):
                    t0 = time.perf_counter()
                    client.answer(p)
                    t1 = time.perf_counter()
                    client.query(p)
                    t2 = time.perf_counter()
                    typed[f"client_full_{tr}"].append(t1 - t0)
                    typed[f"client_query_{tr}"].append(t2 - t1)
    ms = lambda a, q: float(np.percentile(a, q) * 1e3)  # noqa: E731
    out = {
        "answer_bytes": size,
        "full_p50_ms": ms(full, 50),
        "full_p99_ms": ms(full, 99),
        "livez_p50_ms": ms(live, 50),
        "livez_p99_ms": ms(live, 99),
    }
    for key, v in typed.items():
        out[f"{key}_p50_ms"], out[f"{key}_p99_ms"] = ms(v, 50), ms(v, 99)
    for call in ("client_full", "client_query"):
        out[f"{call}_httpx_over_lean"] = out[f"{call}_httpx_p50_ms"] / out[f"{call}_lean_p50_ms"]
    return out


def fast_path(lib: tl.StanceLibrary, library: Path, quick: bool) -> dict:
    """The controller's query (``ServiceLookup.query``, plan nodes) and a full answer,
    against a service with the stance fast path and one without, requests alternating."""
    n = HTTP_REQUESTS // (4 if quick else 1)
    pts = _points(lib, n, seed=4)
    names = lib.axis_names
    bodies = [json.dumps({"point": dict(zip(names, p.tolist(), strict=True))}) for p in pts]
    times = {k: [] for k in ("query_on", "query_off", "full_on", "full_off")}
    with (
        Server(library, 1) as on,
        Server(library, 1, env={"HOPPER_FAST_PATH": "0"}) as off,
        ServiceLookup(on.url, timeout=5) as q_on,
        ServiceLookup(off.url, timeout=5) as q_off,
        httpx.Client(base_url=on.url, timeout=5) as h_on,
        httpx.Client(base_url=off.url, timeout=5) as h_off,
    ):
        q_on.query(pts[0]), q_off.query(pts[0])
        headers = {"content-type": "application/json"}
        for p, body in zip(pts, bodies, strict=True):
            for key, client in (("query_on", q_on), ("query_off", q_off)):
                t0 = time.perf_counter()
                client.query(p, liftoff_shift=0.01)
                times[key].append(time.perf_counter() - t0)
            for key, http in (("full_on", h_on), ("full_off", h_off)):
                t0 = time.perf_counter()
                r = http.post("/v1/stance", content=body, headers=headers)
                times[key].append(time.perf_counter() - t0)
                assert r.status_code == 200, r.text
    med = {f"{k}_p50_ms": float(np.median(v) * 1e3) for k, v in times.items()}
    med["query_off_over_on"] = med["query_off_p50_ms"] / med["query_on_p50_ms"]
    med["full_off_over_on"] = med["full_off_p50_ms"] / med["full_on_p50_ms"]
    return med


def batch_http(lib: tl.StanceLibrary, library: Path, quick: bool) -> dict:
    """A batch of full answers through the typed client: binary layout against JSON,
    alternating, with the in-process lookup of the same points for reference."""
    look = tl.StanceLookup(lib)
    pts = _points(lib, BATCH_POINTS, seed=5)
    repeats = 3 if quick else 7
    times = {"arrays": [], "json": [], "in_process": []}
    with (
        Server(library, 1) as srv,
        ServiceLookup(srv.url, timeout=60) as binary,
        ServiceLookup(srv.url, timeout=60, arrays=False) as text,
    ):
        binary.answer(pts[:2]), text.answer(pts[:2])
        for _ in range(repeats):
            for key, fn in (
                ("arrays", lambda: binary.answer(pts)),
                ("json", lambda: text.answer(pts)),
                ("in_process", lambda: look.answer(pts)),
            ):
                t0 = time.perf_counter()
                fn()
                times[key].append(time.perf_counter() - t0)
    med = {f"{k}_ms": float(np.median(v) * 1e3) for k, v in times.items()}
    med["points"] = len(pts)
    med["json_over_arrays"] = med["json_ms"] / med["arrays_ms"]
    return med


def app_in_process(lib: tl.StanceLibrary, library: Path, quick: bool) -> dict:
    """The app's own time per controller query (the ASGI call, no HTTP), with the stance
    fast path and without, and with FastAPI's OpenTelemetry check, requests alternating
    between three apps of one process."""
    from server import ServiceSettings, create_app

    apps = {  # "on" is the default; "otel" adds FastAPI's OpenTelemetry check per request
        name: create_app(ServiceSettings(library=library, fast_path=on, otel=otel))
        for name, on, otel in (("on", True, False), ("off", False, False), ("otel", True, True))
    }
    names = lib.axis_names
    bodies = [
        json.dumps(
            {
                "point": dict(zip(names, p.tolist(), strict=True)),
                "liftoff_shift": 0.01,
                "channels": ["l"],
                "include_nodes": True,
            }
        ).encode()
        for p in _points(lib, 200, seed=6)
    ]

    async def call(app, body: bytes) -> float:
        scope = {
            "type": "http",
            "asgi": {"version": "3.0"},
            "http_version": "1.1",
            "method": "POST",
            "scheme": "http",
            "path": "/v1/stance",
            "raw_path": b"/v1/stance",
            "query_string": b"",
            "root_path": "",
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
            ],
            "client": ("127.0.0.1", 1),
            "server": ("127.0.0.1", 8000),
            "state": {},
        }
        sent = []

        async def receive():
            return {"type": "http.request", "body": body, "more_body": False}

        async def send(message):
            sent.append(message)

        t0 = time.perf_counter()
        await app(scope, receive, send)
        elapsed = time.perf_counter() - t0
        assert sent[0]["status"] == 200, sent
        return elapsed

    async def run() -> dict:
        times = {k: [] for k in apps}
        n = HTTP_REQUESTS // (4 if quick else 1)
        for i in range(n + 50):
            for name, app in apps.items():
                t = await call(app, bodies[i % len(bodies)])
                if i >= 50:  # the first calls build the middleware stacks
                    times[name].append(t)
        return times

    times = asyncio.run(run())
    med = {f"app_{k}_us": float(np.median(v) * 1e6) for k, v in times.items()}
    med["app_off_over_on"] = med["app_off_us"] / med["app_on_us"]
    med["app_otel_over_on"] = med["app_otel_us"] / med["app_on_us"]
    return med


def _wrk(url: str, connections: int, script: Path | None) -> tuple[float, str]:
    cmd = [
        "wrk",
        "-t",
        str(min(WRK_THREADS, connections)),
        "-c",
        str(connections),
        "-d",
        f"{WRK_SECONDS}s",
        "--latency",
    ]
    if script is not None:
        cmd += ["-s", str(script)]
    out = subprocess.run([*cmd, url], capture_output=True, text=True, check=True).stdout
    rate = float(re.search(r"Requests/sec:\s+([0-9.]+)", out).group(1))
    p99 = re.search(r"99%\s+([0-9.]+\w+)", out)
    errors = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    if errors:
        raise RuntimeError(f"wrk saw {errors.group(1)} non-2xx answers at {url}")
    return rate, p99.group(1) if p99 else "?"


def throughput(lib: tl.StanceLibrary, library: Path, quick: bool) -> list[dict]:
    if shutil.which("wrk") is None:
        print("wrk not found (apt-get install wrk): throughput section skipped")
        return []
    names = lib.axis_names
    pts = _points(lib, 64, seed=3)
    lines = "\n".join(
        "bodies[#bodies + 1] = '"
        + json.dumps({"point": dict(zip(names, p.tolist(), strict=True))})
        + "'"
        for p in pts
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        script = Path(tmp) / "stance.lua"
        script.write_text(LUA % lines)
        for workers in (1, 2):
            with Server(library, workers) as srv:
                for c in WRK_CONNECTIONS[:2] if quick else WRK_CONNECTIONS:
                    full, full_p99 = _wrk(f"{srv.url}/v1/stance", c, script)
                    live, live_p99 = _wrk(f"{srv.url}/livez", c, None)
                    rows.append(
                        {
                            "workers": workers,
                            "connections": c,
                            "full_rps": full,
                            "full_p99": full_p99,
                            "livez_rps": live,
                            "livez_p99": live_p99,
                            "full_over_livez": full / live,
                        }
                    )
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", type=Path, default=REPO / "out" / "library" / "default.h5")
    ap.add_argument("--quick", action="store_true", help="fewer repeats (a smoke run)")
    ap.add_argument("--json", type=Path, help="also write the numbers as JSON")
    ap.add_argument("--skip-fast-path", action="store_true", help="no fast path on/off section")
    ap.add_argument("--skip-wrk", action="store_true", help="no wrk section")
    args = ap.parse_args()
    if not args.library.exists():
        print(f"no library at {args.library}: run `make demo` or `hopper-library build default`")
        return 3
    lib = tl.read_library(args.library)
    res = {"in_process": in_process(lib, args.quick)}
    ip = res["in_process"]
    print("\n## in-process (median)")
    print(f"single query, full answer      {ip['single_us']:9.1f} µs")
    print(f"batch of {BATCH_POINTS}, per point       {ip['batch_us_per_point']:9.1f} µs")
    print(f"online solve, same points      {ip['online_solve_us']:9.1f} µs")
    print(f"solve / single                 {ip['solve_over_single']:9.1f} x")
    print(f"solve / batch point            {ip['solve_over_batch_point']:9.1f} x")
    res["http"] = sequential_http(lib, args.library, args.quick)
    h = res["http"]
    print(f"\n## sequential HTTP, 1 worker ({h['answer_bytes']} bytes per full answer)")
    for label, key in (
        ("full answer (httpx.Client, JSON)", "full"),
        ("/livez (httpx.Client)", "livez"),
        ("typed client, full answer, lean", "client_full_lean"),
        ("the same on httpx.HTTPTransport", "client_full_httpx"),
        ("typed client query, lean", "client_query_lean"),
        ("the same on httpx.HTTPTransport", "client_query_httpx"),
    ):
        print(f"{label:34s}p50 {h[key + '_p50_ms']:.3f} ms   p99 {h[key + '_p99_ms']:.3f} ms")
    print(
        f"httpx / lean transport, p50: full answer {h['client_full_httpx_over_lean']:.2f}, "
        f"query {h['client_query_httpx_over_lean']:.2f}"
    )
    if args.skip_fast_path:
        res["fast_path"] = None
    else:
        a = res["app_in_process"] = app_in_process(lib, args.library, args.quick)
        print("\n## the app's time per controller query, in process (ASGI call), median")
        print(
            f"fast path on {a['app_on_us']:.0f} µs   off {a['app_off_us']:.0f} µs   "
            f"off / on {a['app_off_over_on']:.2f}"
        )
        print(
            f"with FastAPI's OpenTelemetry check (HOPPER_OTEL=1) {a['app_otel_us']:.0f} µs   "
            f"otel / default {a['app_otel_over_on']:.2f}"
        )
        f = res["fast_path"] = fast_path(lib, args.library, args.quick)
        print("\n## stance fast path on / off (two services, requests alternating), p50")
        for label, key in (("typed client query", "query"), ("full answer (httpx)", "full")):
            print(
                f"{label:22s}on {f[key + '_on_p50_ms']:.3f} ms   "
                f"off {f[key + '_off_p50_ms']:.3f} ms   off / on {f[key + '_off_over_on']:.2f}"
            )
    b = res["batch_http"] = batch_http(lib, args.library, args.quick)
    print(f"\n## a batch of {b['points']} full answers through the typed client, median")
    print(
        f"binary layout {b['arrays_ms']:.1f} ms   JSON {b['json_ms']:.1f} ms   "
        f"JSON / binary {b['json_over_arrays']:.2f}   (in process {b['in_process_ms']:.1f} ms)"
    )
    if args.skip_wrk:
        res["wrk"] = []
    else:
        res["wrk"] = throughput(lib, args.library, args.quick)
    if res["wrk"]:
        print(f"\n## wrk, {WRK_SECONDS} s per run (full answer vs /livez, same server)")
        print(
            "| workers | connections | full req/s | full p99 | /livez req/s | /livez p99 | ratio |"
        )
        print("|---|---|---|---|---|---|---|")
        for r in res["wrk"]:
            print(
                f"| {r['workers']} | {r['connections']} | {r['full_rps']:.0f} | {r['full_p99']} | "
                f"{r['livez_rps']:.0f} | {r['livez_p99']} | {r['full_over_livez']:.2f} |"
            )
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
