"""The service under load and faults: soak, sweep, SIGTERM, reload, overload, online, memory.

Every scenario drives a real ``hopper-serve`` subprocess on 127.0.0.1 (its stderr to a
log file, which is read), with wrk (Debian package ``wrk``; script ``load_post.lua``) for
throughput and with a bounded async httpx client where every answer must be counted and
checked. Every loop is bounded in count and in time. The load generator shares the
machine's cores with the service: on 2 cores, numbers for 2 workers include that
contention, and a /livez baseline is measured in the same run for every configuration.

Usage::

    python bench/bench_load.py soak     [--requests 100000] [--connections 64]
    python bench/bench_load.py sweep    [--workers 1 2] [--repeats 3] [--plot docs/...png]
    python bench/bench_load.py sigterm | reload | overload | online
    python bench/bench_load.py memory   --library out/library/large.h5
    python bench/bench_load.py all      [--json out/bench/load.json]

(``--library`` defaults to out/library/default.h5; ``reload`` also builds a second
library.) The helpers here (:class:`Service`, :func:`drive`, :func:`run_wrk`) are the ones
tests/test_service_load.py uses for its bounded versions.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import anyio
import httpx
import numpy as np
import orjson

REPO = Path(__file__).resolve().parents[1]
LUA = Path(__file__).resolve().parent / "load_post.lua"
DEFAULT_LIBRARY = REPO / "out" / "library" / "default.h5"
POINT = {"gamma": 0.09, "dx": 0.4, "dl": -2.45}  # inside the default and tiny grids
STANCE = orjson.dumps({"point": POINT})  # a full answer: 12 channels x the nodes
READY_TIMEOUT = 60.0  # s, for every worker of a service to serve its library
STOP_TIMEOUT = 30.0  # s, beyond the drain time, before a service is killed
REQUEST_TIMEOUT = 30.0  # s, per request of the async client
RSS_PERIOD = 0.2  # s between resident-memory samples
SWEEP_CONNECTIONS = (1, 2, 4, 8, 16, 32, 64, 128)
WRK_THREADS = 2
MS = 1e3


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("HOPPER_")}
    env.pop("PROMETHEUS_MULTIPROC_DIR", None)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.update(extra or {})
    return env


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _rss(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


class Service:
    """A ``hopper-serve`` subprocess on a free loopback port (a context manager).

    Parameters
    ----------
    library : path
    workers : int
    env : dict, optional
        Extra ``HOPPER_*`` settings.
    drain_timeout : float, optional
    access_log : bool
    log : path, optional
        Where its stdout and stderr go (default a temporary file).
    """

    def __init__(
        self,
        library: Path,
        *,
        workers: int = 1,
        env: dict[str, str] | None = None,
        drain_timeout: float | None = None,
        access_log: bool = False,
        log: Path | None = None,
    ):
        self.library, self.workers = Path(library), workers
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._tmp = None if log is not None else tempfile.TemporaryDirectory()
        self.log = log if log is not None else Path(self._tmp.name) / "serve.log"
        cmd = [sys.executable, "-m", "server.cli", str(library), "--port", str(self.port)]
        cmd += ["--workers", str(workers)]
        cmd += ["--drain-timeout", str(drain_timeout)] if drain_timeout else []
        cmd += ["--access-log"] if access_log else []
        self.cmd, self.env = cmd, _env(env)
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> Service:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
        if self._tmp is not None:
            self._tmp.cleanup()

    def start(self) -> None:
        self._log_file = self.log.open("wb")
        self.proc = subprocess.Popen(
            self.cmd, env=self.env, stdout=self._log_file, stderr=subprocess.STDOUT, cwd=REPO
        )
        self.wait_ready()

    def pids(self) -> list[int]:
        """The supervisor and every process below it."""
        todo, seen = [self.proc.pid], []
        while todo:
            pid = todo.pop()
            seen.append(pid)
            todo += _children(pid)
        return seen

    def rss(self) -> int:
        """Resident memory of the service, every process summed, bytes."""
        return sum(_rss(p) for p in self.pids())

    def worker_checksums(self) -> dict[str, str]:
        """pid → checksum each worker serves (from /metrics; one worker: its own)."""
        text = httpx.get(f"{self.url}/metrics", timeout=5).text
        out = {}
        for line in text.splitlines():
            if line.startswith("hopper_library_info{") and line.endswith(" 1.0"):
                labels = dict(
                    kv.split("=", 1)
                    for kv in line[line.index("{") + 1 : line.index("}")].split(",")
                )
                out[labels.get("pid", '"self"').strip('"')] = labels["checksum"].strip('"')
        return out

    def metric(self, name: str, **labels: str) -> float:
        """The sum of a metric's samples whose labels include ``labels``."""
        total = 0.0
        for line in httpx.get(f"{self.url}/metrics", timeout=5).text.splitlines():
            if not line.startswith(name) or line.startswith("#"):
                continue
            head, _, value = line.rpartition(" ")
            if head.split("{")[0] != name:
                continue
            if all(f'{k}="{v}"' in head for k, v in labels.items()):
                total += float(value)
        return total

    def wait_ready(self) -> None:
        deadline = time.monotonic() + READY_TIMEOUT
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"hopper-serve exited with {self.proc.returncode}: {self.tail()}"
                )
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1).status_code == 200:
                    if self.workers == 1 or len(self.worker_checksums()) >= self.workers:
                        return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"{self.url} not ready within {READY_TIMEOUT} s: {self.tail()}")

    def send(self, sig: int) -> None:
        self.proc.send_signal(sig)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = STOP_TIMEOUT) -> tuple[int, float]:
        """Signal, wait; (exit code, seconds from the signal to the exit)."""
        if self.proc is None:
            return 0, 0.0
        t0 = time.monotonic()
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                for pid in reversed(self.pids()):
                    with _quiet():
                        os.kill(pid, signal.SIGKILL)
                self.proc.wait()
        self._log_file.close()
        return self.proc.returncode, time.monotonic() - t0

    def wait_exit(self, timeout: float) -> tuple[int | None, float]:
        t0 = time.monotonic()
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None, time.monotonic() - t0
        return self.proc.returncode, time.monotonic() - t0

    def tail(self, lines: int = 20) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


class _quiet:
    def __enter__(self):
        return self

    def __exit__(self, kind, *_):
        return kind is not None and issubclass(kind, ProcessLookupError | PermissionError)


# --- the bounded async client ------------------------------------------------------------


@dataclass
class Load:
    """Every request the client sent: when, how long, what came back.

    ``outcome`` per request: ``answered`` (an HTTP response, any status), ``refused`` (the
    connection was refused: the request never reached the service) or ``failed:<error>``
    (it was sent, or its connection was open, and no answer came).
    """

    start: list[float] = field(default_factory=list)  # s, monotonic
    end: list[float] = field(default_factory=list)
    status: list[int] = field(default_factory=list)  # 0 without an answer
    checksum: list[str | None] = field(default_factory=list)  # of the answer's body
    outcome: list[str] = field(default_factory=list)

    @property
    def sent(self) -> int:
        return len(self.outcome)

    def count(self) -> Counter:
        return Counter(self.outcome)

    def latency(self) -> np.ndarray:
        return np.subtract(self.end, self.start)

    def summary(self, status: int = 200) -> dict:
        """Counts, and the rate and latency percentiles of the answers with ``status``."""
        statuses = np.asarray(self.status)
        lat = self.latency()[statuses == status] * MS
        span = (max(self.end) - min(self.start)) if self.start else 0.0
        n = int(np.sum(statuses == status))
        pct = {f"p{q}_ms": float(np.percentile(lat, q)) if lat.size else None for q in (50, 90, 99)}
        return {
            "sent": self.sent,
            "outcomes": dict(self.count()),
            "statuses": dict(Counter(self.status)),
            "of_status": status,
            "rps": n / span if span > 0 else 0.0,
            **pct,
            "max_ms": float(lat.max()) if lat.size else None,
        }


async def _drive(
    url: str,
    path: str,
    body: bytes | None,
    connections: int,
    total: int,
    time_limit: float,
    check_body: bool,
    load: Load,
    stop: threading.Event | None,
) -> None:
    limits = httpx.Limits(max_connections=connections, max_keepalive_connections=connections)
    deadline = time.monotonic() + time_limit
    numbers = itertools.count()
    headers = {"content-type": "application/json"}
    async with httpx.AsyncClient(
        base_url=url, limits=limits, timeout=REQUEST_TIMEOUT, http2=False
    ) as client:

        async def one_connection() -> None:
            while time.monotonic() < deadline and not (stop is not None and stop.is_set()):
                if next(numbers) >= total:
                    return
                t0 = time.monotonic()
                status, checksum = 0, None
                try:
                    if body is None:
                        r = await client.get(path)
                    else:
                        r = await client.post(path, content=body, headers=headers)
                except httpx.ConnectError:
                    outcome = "refused"
                except httpx.HTTPError as exc:
                    outcome = f"failed:{type(exc).__name__}"
                else:
                    outcome, status = "answered", r.status_code
                    if check_body and status == 200:
                        checksum = orjson.loads(r.content).get("checksum")
                    else:
                        checksum = r.headers.get("x-library-checksum")
                load.start.append(t0)
                load.end.append(time.monotonic())
                load.status.append(status)
                load.checksum.append(checksum)
                load.outcome.append(outcome)
                if outcome == "refused":
                    await anyio.sleep(0.01)  # the service is gone or going: do not spin

        async with anyio.create_task_group() as tg:
            for _ in range(connections):
                tg.start_soon(one_connection)


def drive(
    url: str,
    *,
    path: str = "/v1/stance",
    body: bytes | None = STANCE,
    connections: int = 16,
    total: int = 1000,
    time_limit: float = 60.0,
    check_body: bool = False,
    stop: threading.Event | None = None,
    load: Load | None = None,
) -> Load:
    """Send up to ``total`` requests over ``connections`` connections, for at most
    ``time_limit`` s (or until ``stop`` is set); every request is recorded in the Load.
    """
    load = load if load is not None else Load()
    anyio.run(_drive, url, path, body, connections, total, time_limit, check_body, load, stop)
    return load


def drive_in_thread(url: str, **kw) -> tuple[threading.Thread, Load, threading.Event]:
    """:func:`drive` in a background thread: (thread, its Load, an event that stops it)."""
    load, stop = Load(), threading.Event()
    t = threading.Thread(target=drive, args=(url,), kwargs={**kw, "load": load, "stop": stop})
    t.start()
    return t, load, stop


class RssSampler:
    """Samples a service's resident memory every ``RSS_PERIOD`` s in a thread."""

    def __init__(self, service: Service):
        self.service, self.samples = service, []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.samples.append((time.monotonic(), self.service.rss()))
            self._stop.wait(RSS_PERIOD)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def tenths(self, t0: float, t1: float) -> tuple[float, float]:
        """Median RSS of the first and of the last tenth of [t0, t1], bytes."""
        t = np.array([s[0] for s in self.samples])
        r = np.array([s[1] for s in self.samples], dtype=float)
        tenth = (t1 - t0) / 10
        first = r[(t >= t0) & (t <= t0 + tenth)]
        last = r[(t >= t1 - tenth) & (t <= t1)]
        return float(np.median(first)), float(np.median(last))


# --- wrk -----------------------------------------------------------------------------------


def run_wrk(
    url: str,
    *,
    path: str = "/v1/stance",
    body: bytes | None = STANCE,
    connections: int = 64,
    duration: float = 5.0,
    requests: int | None = None,
    threads: int = WRK_THREADS,
) -> dict:
    """One wrk run; its summary (requests, rps, latency percentiles in ms, errors)."""
    if shutil.which("wrk") is None:
        raise RuntimeError("wrk is not installed (Debian: apt-get install wrk)")
    threads = max(1, min(threads, connections))
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ)
        env["WRK_METHOD"] = "GET" if body is None else "POST"
        if body is not None:
            (Path(tmp) / "body.json").write_bytes(body)
            env["WRK_BODY_FILE"] = str(Path(tmp) / "body.json")
        if requests is not None:
            env["WRK_PER_THREAD"] = str(-(-requests // threads))
            env["WRK_DONE_DIR"] = tmp
        cmd = ["wrk", "-t", str(threads), "-c", str(connections), "-d", f"{duration:g}s"]
        cmd += ["--timeout", "10s", "-s", str(LUA), url + path]
        proc = subprocess.Popen(
            cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        if requests is not None:  # every thread reached its cap: stop wrk's wait for -d
            deadline = time.monotonic() + duration
            while proc.poll() is None and time.monotonic() < deadline:
                if len(list(Path(tmp).glob("thread-*"))) == threads:
                    proc.send_signal(signal.SIGINT)
                    break
                time.sleep(0.05)
        stdout, stderr = proc.communicate(timeout=duration + 60)
        if proc.returncode != 0:
            raise RuntimeError(f"wrk exited with {proc.returncode}: {stderr.strip()}")
    line = next(x for x in stdout.splitlines() if x.startswith("WRK_JSON "))
    raw = json.loads(line[len("WRK_JSON ") :])
    lat = raw["latency_us"]
    seconds = raw["duration_us"] / 1e6
    return {
        "connections": connections,
        "requests": raw["requests"],
        "seconds": seconds,
        "rps": raw["requests"] / seconds,
        "p50_ms": lat["50"] / MS,
        "p90_ms": lat["90"] / MS,
        "p99_ms": lat["99"] / MS,
        "max_ms": lat["max"] / MS,
        "errors": raw["errors"],
        "error_total": sum(raw["errors"].values()),
    }


# --- scenarios -----------------------------------------------------------------------------


def soak(library: Path, requests: int, connections: int, workers: int = 1) -> dict:
    """``requests`` full stance answers at ``connections`` connections, with wrk; RSS."""
    with Service(library, workers=workers) as svc:
        run_wrk(svc.url, connections=connections, duration=3)  # warm-up, not reported
        with RssSampler(svc) as rss:
            t0 = time.monotonic()
            res = run_wrk(svc.url, connections=connections, duration=3600, requests=requests)
            t1 = time.monotonic()
        first, last = rss.tenths(t0, t1)
        served = svc.metric("hopper_http_requests_total", endpoint="/v1/stance", status="200")
        code, _ = svc.stop()
    return {
        **res,
        "workers": workers,
        "served_200_by_metrics": served,
        "rss_first_tenth_mb": first / 2**20,
        "rss_last_tenth_mb": last / 2**20,
        "rss_growth": last / first - 1,
        "exit_code": code,
    }


def sweep(
    library: Path, workers: list[int], connections: list[int], duration: float, repeats: int
) -> list[dict]:
    """Latency and throughput of /v1/stance and of /livez against connection count."""
    rows = []
    for w in workers:
        with Service(library, workers=w) as svc:
            run_wrk(svc.url, connections=32, duration=2)  # warm-up
            for c in connections:
                for endpoint, path, body in (
                    ("stance", "/v1/stance", STANCE),
                    ("livez", "/livez", None),
                ):
                    runs = [
                        run_wrk(svc.url, path=path, body=body, connections=c, duration=duration)
                        for _ in range(repeats)
                    ]
                    row = {"workers": w, "connections": c, "endpoint": endpoint}
                    for k in ("rps", "p50_ms", "p90_ms", "p99_ms"):
                        row[k] = float(np.median([r[k] for r in runs]))
                    row["errors"] = int(sum(r["error_total"] for r in runs))
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    return rows


def plot_sweep(rows: list[dict], out: Path, note: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_l, ax_t) = plt.subplots(1, 2, figsize=(11, 4.2))
    styles = {"p50_ms": "-", "p90_ms": "--", "p99_ms": ":"}
    colors = {1: "tab:blue", 2: "tab:orange"}
    for w in sorted({r["workers"] for r in rows}):
        sel = [r for r in rows if r["workers"] == w and r["endpoint"] == "stance"]
        c = [r["connections"] for r in sel]
        for k, ls in styles.items():
            ax_l.plot(
                c,
                [r[k] for r in sel],
                ls,
                color=colors.get(w),
                marker="o",
                ms=3,
                label=f"{w} worker{'s' * (w > 1)}, {k[:-3]}",
            )
        ax_t.plot(
            c,
            [r["rps"] for r in sel],
            "-o",
            color=colors.get(w),
            ms=3,
            label=f"{w} worker{'s' * (w > 1)}, /v1/stance",
        )
        base = [r for r in rows if r["workers"] == w and r["endpoint"] == "livez"]
        ax_t.plot(
            [r["connections"] for r in base],
            [r["rps"] for r in base],
            ":",
            color=colors.get(w),
            label=f"{w} worker{'s' * (w > 1)}, /livez baseline",
        )
    for ax in (ax_l, ax_t):
        ax.set_xscale("log", base=2)
        ax.set_xlabel("connections (wrk, 2 threads, on the same 2 cores)")
        ax.grid(True, which="both", alpha=0.3)
    ax_l.set_yscale("log")
    ax_l.set_ylabel("latency of a full stance answer, ms")
    ax_t.set_ylabel("throughput, requests/s")
    ax_l.legend(fontsize=7)
    ax_t.legend(fontsize=7)
    fig.suptitle(f"hopper-serve under wrk: /v1/stance (40 KB answers) on 2 cores{note}")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)


def sigterm_under_load(
    library: Path,
    *,
    workers: int = 1,
    connections: int = 32,
    drain: float = 10.0,
    before: float = 2.0,
    body: bytes = STANCE,
    path: str = "/v1/stance",
) -> dict:
    """Load, SIGTERM mid-run; every request sent is answered or was refused at connect.

    The service's access log (one line per answer) is read back: the answers it sent
    must be exactly the answers the client got.
    """
    svc = Service(library, workers=workers, drain_timeout=drain, access_log=True)
    svc.start()
    try:
        thread, load, stop = drive_in_thread(
            svc.url,
            path=path,
            body=body,
            connections=connections,
            total=10**9,
            time_limit=before + drain + 20,
        )
        time.sleep(before)
        t_sig = time.monotonic()
        svc.send(signal.SIGTERM)
        code, seconds = svc.wait_exit(timeout=drain + STOP_TIMEOUT)
        time.sleep(0.3)
        stop.set()
        thread.join()
    finally:
        svc.stop()
        logged = [
            orjson.loads(x)
            for x in svc.log.read_text(errors="replace").splitlines()
            if x.startswith("{") and '"event":"request"' in x
        ]
        if svc._tmp is not None:
            svc._tmp.cleanup()
    start, end = np.array(load.start), np.array(load.end)
    outcomes = np.array(load.outcome)
    in_flight = (start < t_sig) & (end > t_sig)
    return {
        "workers": workers,
        "connections": connections,
        "sent": load.sent,
        "outcomes": dict(load.count()),
        "statuses": dict(Counter(load.status)),
        "in_flight_at_signal": int(in_flight.sum()),
        "in_flight_answered_200": int(
            np.sum(in_flight & (outcomes == "answered") & (np.array(load.status) == 200))
        ),
        "answered_after_signal": int(np.sum((end > t_sig) & (outcomes == "answered"))),
        "service_logged_answers": dict(Counter(r["status"] for r in logged if r["path"] == path)),
        "exit_code": code,
        "exit_seconds": seconds,
        "drain_timeout": drain,
    }


def rewrite_library(src: Path, dst: Path, **changes) -> str:
    """A valid copy of ``src`` with other bytes (and so another checksum); its SHA-256."""
    from dataclasses import replace

    import trajlib as tl
    from server.state import load_library

    lib = tl.read_library(src)
    tl.write_library(dst, replace(lib, **changes) if changes else lib)
    return load_library(dst).checksum


def corrupt_copy(src: Path, dst: Path) -> None:
    """``src`` with 64 zero bytes in its middle (Fletcher32 catches it)."""
    data = bytearray(Path(src).read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(64)
    Path(dst).write_bytes(bytes(data))


def publish(src: Path, path: Path) -> None:
    """Put ``src`` at ``path`` the way a library is published: copy beside, then rename."""
    tmp = path.with_name(path.name + ".publish")
    shutil.copyfile(src, tmp)
    os.replace(tmp, path)


def reload_under_load(
    library: Path,
    new_library: Path,
    *,
    workers: int = 2,
    connections: int = 16,
    before: float = 2.0,
    after: float = 3.0,
) -> dict:
    """Load on ``workers`` workers; publish a new library and SIGHUP; checksums."""
    from server.state import load_library

    with tempfile.TemporaryDirectory() as tmp:
        served = Path(tmp) / "served.h5"
        shutil.copyfile(library, served)
        old, new = load_library(library).checksum, load_library(new_library).checksum
        with Service(served, workers=workers) as svc:
            thread, load, stop = drive_in_thread(
                svc.url,
                connections=connections,
                total=10**9,
                time_limit=before + after + READY_TIMEOUT,
                check_body=True,
            )
            time.sleep(before)
            publish(new_library, served)
            t_hup = time.monotonic()
            svc.send(signal.SIGHUP)
            deadline = t_hup + READY_TIMEOUT
            while time.monotonic() < deadline:
                seen = svc.worker_checksums()
                if len(seen) == workers and set(seen.values()) == {new}:
                    break
                time.sleep(0.05)
            t_done = time.monotonic()
            time.sleep(after)
            stop.set()
            thread.join()
            # Then a corrupt file offered the same way: refused by every worker.
            corrupt_copy(new_library, Path(tmp) / "corrupt.h5")
            publish(Path(tmp) / "corrupt.h5", served)
            refused_before = svc.metric("hopper_library_reloads_total", outcome="refused")
            svc.send(signal.SIGHUP)
            deadline = time.monotonic() + READY_TIMEOUT
            while time.monotonic() < deadline:
                refused = svc.metric("hopper_library_reloads_total", outcome="refused")
                if refused - refused_before >= workers:
                    break
                time.sleep(0.05)
            after_corrupt = drive(svc.url, connections=4, total=200, check_body=True)
            code, _ = svc.stop()
    start = np.array(load.start)
    sums = np.array(load.checksum, dtype=object)
    later = start > t_done
    return {
        "workers": workers,
        "sent": load.sent,
        "outcomes": dict(load.count()),
        "statuses": dict(Counter(load.status)),
        "old": old[:12],
        "new": new[:12],
        "swap_seconds": t_done - t_hup,
        "answers_old": int(np.sum(sums == old)),
        "answers_new": int(np.sum(sums == new)),
        "answers_after_swap": int(later.sum()),
        "answers_after_swap_not_new": int(np.sum(later & (sums != new))),
        "corrupt_refused_by": int(refused - refused_before),
        "after_corrupt": after_corrupt.summary(),
        "after_corrupt_checksums": sorted({c[:12] for c in after_corrupt.checksum if c}),
        "exit_code": code,
    }


class SlowBodies:
    """Connections that send a request's headers and then hold its body back.

    Each is a request the service has taken on (it counts against the concurrency
    limit) that costs it no CPU: a deterministic way to fill the limit.
    """

    def __init__(self, url: str, n: int, path: str = "/v1/stance"):
        host, port = url.removeprefix("http://").split(":")
        self.socks = []
        for _ in range(n):
            s = socket.create_connection((host, int(port)), timeout=5)
            s.sendall(
                f"POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
                f"Content-Length: {len(STANCE)}\r\n\r\n".encode()
                + STANCE[:5]
            )
            self.socks.append(s)

    def finish(self) -> list[int]:
        """Send the rest of each body; the status of each answer."""
        statuses = []
        for s in self.socks:
            s.sendall(STANCE[5:])
        for s in self.socks:
            head = b""
            while b"\r\n" not in head:
                chunk = s.recv(4096)
                if not chunk:
                    break
                head += chunk
            statuses.append(int(head.split(b" ", 2)[1]) if head else 0)
            s.close()
        return statuses


def overload(library: Path, *, limit: int = 8, probes: int = 200) -> dict:
    """Fill the concurrency limit; time the 503s (1 connection, and 32 with wrk); recovery."""
    with Service(library, env={"HOPPER_MAX_CONCURRENCY": str(limit)}) as svc:
        base = drive(svc.url, connections=1, total=probes)
        held = SlowBodies(svc.url, limit)
        time.sleep(0.2)
        over = drive(svc.url, connections=1, total=probes)
        # Many connections at once: wrk, since one Python client would time itself.
        over_many = run_wrk(svc.url, connections=32, duration=3) if shutil.which("wrk") else None
        with httpx.Client(base_url=svc.url) as c:
            r = c.post("/v1/stance", content=STANCE, headers={"content-type": "application/json"})
            sample = {
                "status": r.status_code,
                "content_type": r.headers.get("content-type"),
                "retry_after": r.headers.get("retry-after"),
                "type": r.json().get("type"),
            }
        held_statuses = held.finish()
        recovered = drive(svc.url, connections=1, total=probes)
        overloaded_metric = svc.metric("hopper_overloaded_total", limit="concurrency")
        code, _ = svc.stop()
    return {
        "limit": limit,
        "baseline_200": base.summary(),
        "over_limit_1_conn": over.summary(503),
        "over_limit_32_conn_wrk": over_many,  # every answer a 503: errors.status
        "sample_503": sample,
        "held_requests_statuses": dict(Counter(held_statuses)),
        "recovered": recovered.summary(),
        "overloaded_total_metric": overloaded_metric,
        "exit_code": code,
    }


def online_beside_library(library: Path, *, connections: int = 8, duration: float = 4.0) -> dict:
    """Library answers (wrk) alone, then beside a client that keeps every online slot busy."""
    with Service(library) as svc:
        run_wrk(svc.url, connections=connections, duration=2)  # warm-up
        alone = run_wrk(svc.url, connections=connections, duration=duration)
        thread, solves, stop = drive_in_thread(
            svc.url,
            path="/v1/stance/solve",
            connections=2,
            total=10**6,
            time_limit=duration + 30,
        )
        time.sleep(0.5)
        beside = run_wrk(svc.url, connections=connections, duration=duration)
        stop.set()
        thread.join()
        svc.stop()
    return {
        "library_alone": alone,
        "library_beside_online": beside,
        "p50_ratio": beside["p50_ms"] / alone["p50_ms"],
        "online": solves.summary(),
        "online_503": solves.summary(503),
    }


def memory(library: Path) -> dict:
    """RSS of one service before, during and after reloading a second copy of ``library``."""
    from server.state import load_library

    with tempfile.TemporaryDirectory() as tmp:
        served, other = Path(tmp) / "served.h5", Path(tmp) / "other.h5"
        shutil.copyfile(library, served)
        new = rewrite_library(library, other)
        arrays = sum(
            v.nbytes
            for v in vars(load_library(library).library).values()
            if isinstance(v, np.ndarray)
        )
        with Service(served) as svc:
            drive(svc.url, connections=4, total=200)
            with RssSampler(svc) as rss:
                before = svc.rss()
                publish(other, served)
                svc.send(signal.SIGHUP)
                deadline = time.monotonic() + READY_TIMEOUT
                while time.monotonic() < deadline and new not in svc.worker_checksums().values():
                    time.sleep(0.05)
                drive(svc.url, connections=4, total=200)
                time.sleep(1.0)
                after = svc.rss()
            peak = max(r for _, r in rss.samples)
            svc.stop()
    return {
        "library": str(library),
        "file_mb": library.stat().st_size / 2**20,
        "top_level_arrays_mb": arrays / 2**20,
        "rss_before_mb": before / 2**20,
        "rss_peak_during_reload_mb": peak / 2**20,
        "rss_after_mb": after / 2**20,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "scenario",
        choices=("soak", "sweep", "sigterm", "reload", "overload", "online", "memory", "all"),
    )
    ap.add_argument("--library", type=Path, default=DEFAULT_LIBRARY)
    ap.add_argument("--requests", type=int, default=100_000)
    ap.add_argument("--connections", type=int, default=64)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--sweep-connections", type=int, nargs="+", default=list(SWEEP_CONNECTIONS))
    ap.add_argument("--duration", type=float, default=3.0, help="s per sweep point")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--plot", type=Path, default=REPO / "docs" / "load_sweep.png")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    lib = args.library
    out: dict = {}
    todo = (
        {args.scenario}
        if args.scenario != "all"
        else {"soak", "sweep", "sigterm", "reload", "overload"}
    )
    if "soak" in todo:
        out["soak"] = soak(lib, args.requests, args.connections)
        print(json.dumps({"soak": out["soak"]}), flush=True)
    if "sigterm" in todo:
        out["sigterm"] = [sigterm_under_load(lib, workers=w) for w in args.workers]
        print(json.dumps({"sigterm": out["sigterm"]}), flush=True)
    if "reload" in todo:
        with tempfile.TemporaryDirectory() as tmp:
            other = Path(tmp) / "other.h5"
            rewrite_library(lib, other)
            out["reload"] = reload_under_load(lib, other, workers=2)
        print(json.dumps({"reload": out["reload"]}), flush=True)
    if "overload" in todo:
        out["overload"] = overload(lib)
        print(json.dumps({"overload": out["overload"]}), flush=True)
    if "online" in todo:
        out["online"] = online_beside_library(lib)
        print(json.dumps({"online": out["online"]}), flush=True)
    if "memory" in todo:
        out["memory"] = memory(lib)
        print(json.dumps({"memory": out["memory"]}), flush=True)
    if "sweep" in todo:
        rows = sweep(lib, args.workers, args.sweep_connections, args.duration, args.repeats)
        out["sweep"] = rows
        plot_sweep(rows, args.plot, note=f" (load average {os.getloadavg()[0]:.1f} at the end)")
        print(f"plot: {args.plot}", flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
