"""How much slower the lookup runs right after the process was idle, on this machine.

In a simulation the service answers one query per touchdown, a hop (~0.25 s of wall time)
apart, and sleeps in between; ``bench_phase_change.py`` measures the service's own time
per query there at several times its back-to-back time. This script measures the same
effect in one process, with no HTTP: before each in-process controller query
(``StanceLookup.answer`` for the node data, δ = 0.01) it either sleeps for ``d`` or spins
(busy-waits in Python) for the same ``d``, alternating, and records the query's wall
time and its CPU time (``time.thread_time``):

- if the query is slower after a *sleep* only, the idle core (a halted vCPU, a lower
  clock) is the cause;
- if it is as slow after a *spin*, when the core never went idle and the loop itself
  touches almost no memory, the cause is the caches (emptied by other work on the core
  or on the host), and the CPU time grows with the wall time: the work itself runs
  slower, it does not wait.

Usage::

    python bench/bench_idle.py [--library out/library/default.h5] [--repeats 40]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import trajlib as tl  # noqa: E402

GAPS = (0.0, 0.001, 0.005, 0.02, 0.1, 0.3)  # s before each query
US = 1e6


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def measure(library: Path, repeats: int) -> list[dict]:
    lib = tl.read_library(library)
    look = tl.StanceLookup(lib)
    rng = np.random.default_rng(0)
    lo = np.array([a.values[0] for a in lib.axes])
    hi = np.array([a.values[-1] for a in lib.axes])
    points = lo + rng.random((64, lo.size)) * (hi - lo)

    def query(i: int) -> tuple[float, float]:
        w0, c0 = time.perf_counter(), time.thread_time()
        look.answer(points[i % len(points)][None], channels=("l",), liftoff_shift=0.01)
        return time.perf_counter() - w0, time.thread_time() - c0

    for i in range(200):  # warm
        query(i)
    rows = []
    for gap in GAPS:
        got = {"sleep": [], "spin": []}
        for i in range(repeats):
            for how, wait in (("sleep", time.sleep), ("spin", _spin)):
                if gap:
                    wait(gap)
                got[how].append(query(i))
        row = {"gap_s": gap}
        for how, v in got.items():
            wall, cpu = np.array(v).T
            row[f"{how}_wall_us"] = float(np.median(wall) * US)
            row[f"{how}_cpu_us"] = float(np.median(cpu) * US)
        row["sleep_over_spin"] = row["sleep_wall_us"] / row["spin_wall_us"]
        rows.append(row)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", type=Path, default=REPO / "out" / "library" / "default.h5")
    ap.add_argument("--repeats", type=int, default=40, help="queries per gap and kind")
    args = ap.parse_args()
    rows = measure(args.library, args.repeats)
    print("in-process controller query after a gap, median wall (CPU) time, µs")
    print("| gap | after a sleep | after a spin | sleep / spin |")
    print("|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['gap_s'] * 1e3:g} ms | {r['sleep_wall_us']:.0f} ({r['sleep_cpu_us']:.0f}) | "
            f"{r['spin_wall_us']:.0f} ({r['spin_cpu_us']:.0f}) | {r['sleep_over_spin']:.2f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
