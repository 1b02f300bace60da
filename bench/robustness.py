"""Noise robustness: how many runs of each controller complete their hops, per noise level.

For each noise level (a multiple of ``trajlib.sim.noise.NoiseModel()``) and each seed, the PD
and the BVP controller hop ``--hops`` times from the default apex; a run counts as
completed when it ends with no failure. Prints, per level and controller, the completed
runs, the median hops reached and the failure reasons, plus the BVP controller's true-state
peak leg-angle jerk against the PD's in the same runs. Runs go to a pool of ``--workers``
processes (one simulation per task, so the results do not depend on the pool).

Usage::

    python bench/robustness.py [--levels 0 1 2 3 5] [--seeds 5] [--hops 20] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trajlib.sim.controllers import BVPController, PDController  # noqa: E402
from trajlib.sim.metrics import jerk_stats  # noqa: E402
from trajlib.sim.noise import NoiseModel  # noqa: E402
from trajlib.sim.simulate import SimConfig, simulate  # noqa: E402

CONTROLLERS = {"pd": PDController, "bvp": BVPController}


def noisy_run(make, level: float, seed: int, hops: int):
    """``hops`` hops of the controller ``make()`` at a noise level, from the default apex."""
    noise = NoiseModel().scaled(level)
    return simulate(make(), config=SimConfig(hops=hops), noise=noise, seed=seed)


def run_fields(name: str, level: float, seed: int, rec) -> dict:
    """What identifies a run and how it ended, for a result row."""
    return {
        "controller": name,
        "level": level,
        "seed": seed,
        "hops": rec.hops,
        "failure": rec.failure and rec.failure["reason"],
    }


def _run(task: tuple[str, float, int, int]) -> dict:
    name, level, seed, hops = task
    rec = noisy_run(CONTROLLERS[name], level, seed, hops)
    jerk = jerk_stats(rec)
    return run_fields(name, level, seed, rec) | {
        "jerk_stance": jerk["stance"]["peak"],
        "jerk_flight": jerk["flight"]["peak"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--levels", type=float, nargs="+", default=[0.0, 1.0, 2.0, 3.0, 5.0])
    ap.add_argument("--seeds", type=int, default=5, help="seeds 0 .. N-1 per level")
    ap.add_argument("--hops", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", type=Path, help="also write every run's result here")
    args = ap.parse_args(argv)
    # noise level 0 draws nothing, so every seed gives the same run: one is enough
    tasks = [
        (name, level, seed, args.hops)
        for level in args.levels
        for seed in range(args.seeds if level > 0 else 1)
        for name in CONTROLLERS
    ]
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(_run, tasks))
    print(f"{args.seeds} seeds × {args.hops} hops per level (level 0: one run, deterministic)")
    print(f"{'level':>5} {'controller':>10} {'completed':>9} {'median hops':>11}  failures")
    for level in args.levels:
        for name in CONTROLLERS:
            rs = [r for r in results if r["level"] == level and r["controller"] == name]
            done = sum(r["failure"] is None for r in rs)
            reasons = dict(Counter(r["failure"] for r in rs if r["failure"]))
            med = statistics.median(r["hops"] for r in rs)
            print(f"{level:5g} {name:>10} {done:>5}/{len(rs):<3} {med:11g}  {reasons or ''}")
        pairs = [
            (p, b)
            for p in results
            for b in results
            if p["controller"] == "pd"
            and b["controller"] == "bvp"
            and p["level"] == b["level"] == level
            and p["seed"] == b["seed"]
            and p["failure"] is None
            and b["failure"] is None
        ]
        if not pairs:
            print(f"{'':5} {'':>10} no seed where both completed: no jerk ratio")
            continue
        ratios = {
            phase: statistics.median(p[f"jerk_{phase}"] / b[f"jerk_{phase}"] for p, b in pairs)
            for phase in ("stance", "flight")
        }
        print(
            f"{'':5} {'':>10} PD/BVP peak jerk (median over seeds both completed): "
            f"stance {ratios['stance']:.3g}, flight {ratios['flight']:.3g}"
        )
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
