"""Library-build throughput: entries per second serial, on 2 local workers and on 2 Dask workers.

Each configuration builds the grid shards of a spec (default: the embedded default
preset, nonlinear free-time stance at tol 1e-6) from scratch, ``--repeats`` times, and
reports the median wall time of the solve phase (shards only; no assembly or write) and
the parallel efficiency ``rate_parallel / (2 · rate_serial)``. The Dask cluster is a real
LocalCluster on loopback, 2 workers × 1 thread, started once before its timings.

Usage::

    python bench/bench_library.py [--spec default] [--set problem.constrained=true]
                                  [--repeats 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jobs.execute import run_shards  # noqa: E402
from jobs.grid import load_spec  # noqa: E402
from jobs.shards import plan_grid  # noqa: E402

WORKERS = 2
DEFAULT_REPEATS = 3


def _time(spec, tasks, **kw) -> float:
    t0 = time.perf_counter()
    n = sum(1 for _ in run_shards(spec, tasks, **kw))
    assert n == len(tasks)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--spec", default="default")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--repeats", type=int, default=DEFAULT_REPEATS)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    spec = load_spec(args.spec, args.overrides)
    tasks = plan_grid(spec)
    n = sum(t.ids.size for t in tasks)
    out = {
        "spec": spec.name,
        "overrides": args.overrides,
        "entries": n,
        "shards": len(tasks),
        "repeats": args.repeats,
    }
    times = {}
    times["serial"] = [_time(spec, tasks, workers=1) for _ in range(args.repeats)]
    times["local_2"] = [_time(spec, tasks, workers=WORKERS) for _ in range(args.repeats)]
    try:
        import dask
        from distributed import LocalCluster

        # The workers' statistical profiler samples every 10 ms and contends for the GIL
        # with these Python-heavy solves; a production cluster should disable it too.
        dask.config.set({"distributed.worker.profile.enabled": False})
        with LocalCluster(
            n_workers=WORKERS,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
        ) as cluster:
            _time(spec, tasks[:WORKERS], scheduler=cluster.scheduler_address)  # warm the workers
            times["dask_2"] = [
                _time(spec, tasks, scheduler=cluster.scheduler_address) for _ in range(args.repeats)
            ]
    except ImportError:
        print("distributed not installed: skipping the Dask timing", file=sys.stderr)
    serial_rate = n / statistics.median(times["serial"])
    for name, ts in times.items():
        med = statistics.median(ts)
        rate = n / med
        eff = rate / (WORKERS * serial_rate) if name != "serial" else 1.0
        out[name] = {"median_s": med, "entries_per_s": rate, "efficiency": eff, "times_s": ts}
        print(f"{name:8s} median {med:6.2f} s  {rate:6.1f} entries/s  efficiency {eff:5.0%}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
