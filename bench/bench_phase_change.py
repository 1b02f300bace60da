"""Time per phase change: the library controller through HTTP against the online BVP solve.

Issue 11's criterion: the median time per phase change through HTTP is 2 ms or less,
against the online solve's median, measured in the same run. This runs, in one process
and alternating, the library controller against a real ``hopper-serve`` subprocess (one
kept-alive connection, deadline 1 s so that every plan is the library's) and the online
BVP controller, each for ``--hops`` hops at noise level 1 on the same seeds, ``--repeats``
times, and prints medians over the runs of the per-run medians:

- the library controller's query through HTTP (``source_time`` of its library-served
  touchdowns: request, server, transport, parse and the rebuilt trajectory); of it the
  service's own time per stance request (its ``/metrics`` latency histogram: sum over
  count, read before and after each run); the same query on ``httpx.HTTPTransport``
  instead of the client's default lean transport; and the same controller on the
  in-process lookup (what HTTP adds, in a simulation);
- the online BVP controller's stance solve (``solver_time``) of the library's own
  problem (its cost, as the library controller's online fallback solves it);
- each controller's whole touchdown hook (δ search, plan, guard, sampling) and liftoff
  hook (both plan the flight in closed form, in process);

with the ratios solve / query and BVP hook / library hook. Timings on a loaded machine
are inflated; the ratios, from the same run, are the robust part.

Usage::

    python bench/bench_phase_change.py [--library out/library/default.h5]
        [--hops 20] [--seeds 0,1,2] [--repeats 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

import httpx
import numpy as np
from prometheus_client.parser import text_string_to_metric_families

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import trajlib as tl  # noqa: E402
from jobs.study import (  # noqa: E402
    library_bvp_config,
    serve,
    service_client,
    source_errors,
    timed,
)
from trajlib.sim import (  # noqa: E402
    BVPController,
    LibraryController,
    LibraryControllerConfig,
    SimConfig,
    simulate,
)
from trajlib.sim.noise import NoiseModel  # noqa: E402

NOISE_LEVEL = 1.0  # multiples of the physical σ
DEADLINE = 1.0  # s: no answer is discarded as late, so every plan is the library's
MS = 1e3
STANCE_LATENCY = "hopper_http_request_duration_seconds"  # server.metrics' histogram


def _run(ctl, lib: tl.StanceLibrary, hops: int, seed: int) -> dict[str, list[float]]:
    """Simulate ``hops`` hops; the hook times (s) and the controller's stance log."""
    td, lo = [], []
    ctl.on_touchdown = timed(ctl.on_touchdown, td)
    ctl.on_liftoff = timed(ctl.on_liftoff, lo)
    noise = NoiseModel().scaled(NOISE_LEVEL)
    rec = simulate(ctl, lib.params, SimConfig(hops=hops), noise, seed)
    stance = [s for s in ctl.solves if s["kind"] == "stance"]
    return {"hops": rec.hops, "td": td, "lo": lo[1:], "stance": stance}  # lo[0]: the start


def _server_stance_time(url: str) -> tuple[float, float]:
    """The service's stance latency histogram: (sum s, count), from /metrics."""
    found = {"sum": 0.0, "count": 0.0}
    for family in text_string_to_metric_families(httpx.get(f"{url}/metrics", timeout=5).text):
        for sample in family.samples:
            part = sample.name.removeprefix(f"{STANCE_LATENCY}_")
            if part in found and sample.labels.get("endpoint") == "/v1/stance":
                found[part] = sample.value
    return found["sum"], found["count"]


def _served_ms(run: dict) -> float:
    """Median time (ms) of a run's stance plans that the library's source served."""
    return _median_ms([s["source_time"] for s in run["stance"] if s["source"] == "library"])


def _median_ms(values) -> float:
    return float(np.median(values)) * MS if len(values) else float("nan")


def measure(library: Path, hops: int, seeds: list[int], repeats: int) -> dict:
    """Per-run medians (ms) of each quantity, library (HTTP) and BVP runs alternating."""
    lib = tl.read_library(library)
    gait = tl.GaitTarget(dx=lib.constants["gait_dx"], apex=lib.constants["gait_apex"])
    cfg = LibraryControllerConfig.from_library(lib, deadline=DEADLINE)
    bvp_config = library_bvp_config(lib)  # the same problem as the library's
    runs: dict[str, list[float]] = {
        k: []
        for k in (
            *("query", "server", "query_httpx", "local", "lib_td", "lib_lo"),
            *("solve", "bvp_td", "bvp_lo"),
        )
    }
    lookup = tl.StanceLookup(lib)
    counts = {"queries": 0, "library_plans": 0, "touchdowns": 0, "solves": 0}
    with contextlib.ExitStack() as stack:
        url, _ = stack.enter_context(serve(library))
        client = service_client(url, DEADLINE, stack)
        plain = service_client(url, DEADLINE, stack, transport=httpx.HTTPTransport())
        for _ in range(repeats):
            for seed in seeds:
                ctl = LibraryController(
                    client, lib.params, gait, cfg, source_errors=source_errors()
                )
                before = _server_stance_time(url)
                r = _run(ctl, lib, hops, seed)
                after = _server_stance_time(url)
                runs["query"].append(_served_ms(r))
                n = after[1] - before[1]
                runs["server"].append(MS * (after[0] - before[0]) / n if n else float("nan"))
                runs["lib_td"].append(_median_ms(r["td"]))
                runs["lib_lo"].append(_median_ms(r["lo"]))
                counts["queries"] += sum(s["source"] == "library" for s in r["stance"])
                counts["library_plans"] += ctl.sources["library"]
                counts["touchdowns"] += len(r["td"])
                on_httpx = LibraryController(
                    plain, lib.params, gait, cfg, source_errors=source_errors()
                )
                runs["query_httpx"].append(_served_ms(_run(on_httpx, lib, hops, seed)))
                # the same controller on the in-process lookup: what the query costs
                # without HTTP, inside the same simulation
                here = LibraryController(lookup, lib.params, gait, cfg)
                runs["local"].append(_served_ms(_run(here, lib, hops, seed)))
                b = _run(BVPController(lib.params, gait, bvp_config), lib, hops, seed)
                runs["solve"].append(_median_ms([s["solver_time"] for s in b["stance"]]))
                runs["bvp_td"].append(_median_ms(b["td"]))
                runs["bvp_lo"].append(_median_ms(b["lo"]))
                counts["solves"] += len(b["stance"])
    med = {k: float(np.median(v)) for k, v in runs.items()}
    return {
        "median_ms": med,
        "per_run_ms": runs,
        "ratios": {
            "solve_over_query": med["solve"] / med["query"],
            "bvp_td_over_library_td": med["bvp_td"] / med["lib_td"],
        },
        "counts": counts,
        "hops": hops,
        "seeds": seeds,
        "repeats": repeats,
    }


def report(out: dict) -> None:
    m, r = out["median_ms"], out["ratios"]
    c = out["counts"]
    print(
        f"{out['repeats']} x {len(out['seeds'])} runs of {out['hops']} hops per controller, "
        f"noise level {NOISE_LEVEL:g}; {c['queries']} queries ({c['library_plans']} library "
        f"plans of {c['touchdowns']} touchdowns), {c['solves']} online solves"
    )
    print("median over runs of the per-run median, ms:")
    print(f"  library query through HTTP      {m['query']:8.3f}")
    print(f"  · of it the service's own time  {m['server']:8.3f}   (mean per stance request)")
    print(
        f"  the same on httpx.HTTPTransport {m['query_httpx']:8.3f}   "
        f"httpx / lean {m['query_httpx'] / m['query']:.2f}"
    )
    print(
        f"  the same, in-process lookup     {m['local']:8.3f}   "
        f"HTTP adds {m['query'] - m['local']:.3f}"
    )
    ratio = r["solve_over_query"]
    print(f"  online BVP solve                {m['solve']:8.3f}   solve / query {ratio:.1f}")
    print(f"  library touchdown hook          {m['lib_td']:8.3f}")
    print(
        f"  BVP touchdown hook              {m['bvp_td']:8.3f}   "
        f"BVP / library {r['bvp_td_over_library_td']:.2f}"
    )
    print(f"  liftoff hook, library / BVP     {m['lib_lo']:8.3f} / {m['bvp_lo']:.3f}")
    target = "met" if m["query"] <= 2.0 else "not met"
    print(f"issue 11, median query through HTTP <= 2 ms: {target} ({m['query']:.2f} ms)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", type=Path, default=REPO / "out" / "library" / "default.h5")
    ap.add_argument("--hops", type=int, default=20, help="hops per run (default 20)")
    ap.add_argument("--seeds", default="0,1,2", help="noise seeds (default 0,1,2)")
    ap.add_argument("--repeats", type=int, default=2, help="passes over the seeds (default 2)")
    ap.add_argument("--json", type=Path, help="also write the numbers as JSON")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    out = measure(args.library, args.hops, seeds, args.repeats)
    report(out)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
