"""Feasibility of a preset's grid before and after the constrained stance solve.

For a random sample of grid points (or all of them) of a preset, solves the unconstrained
stance problem and checks it with ``trajlib.feasibility`` (before), then solves the
constrained problem warm-started from it (after). Prints the fraction feasible before and
after, the outcomes of the rest, the families that were active, the refinements, the cost
increase and the solve-time medians. Runs in one process (the machine is shared).

Usage::

    python bench/constrained_grid.py [--preset large] [--sample 150] [--seed 1] [--json out.json]

``--sample 0`` runs the whole grid.
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import trajlib as tl  # noqa: E402
from jobs.grid import load_spec  # noqa: E402

DEFAULT_SAMPLE = 150
DEFAULT_SEED = 1


def grid_points(spec, sample: int, seed: int) -> list[tuple[float, ...]]:
    """All grid points of ``spec`` in axis order, or ``sample`` of them drawn without repeat."""
    points = list(itertools.product(*(a.values for a in spec.axes)))
    if 0 < sample < len(points):
        rng = np.random.default_rng(seed)
        points = [points[i] for i in sorted(rng.choice(len(points), sample, replace=False))]
    return points


def run_point(spec, point) -> dict:
    """Before/after record of one grid point."""
    pr = spec.problem(np.asarray(point))
    t0 = time.perf_counter()
    u = tl.solve_stance(pr, spec.solver)
    t_u = time.perf_counter() - t0
    before = tl.feasibility(u.trajectory) if u.success else None
    t0 = time.perf_counter()
    c = tl.solve_constrained(pr, warm_start=u)
    t_c = time.perf_counter() - t0
    return {
        "point": list(point),
        "unconstrained_status": int(u.status),
        "feasible_before": bool(before is not None and before.feasible),
        "margins_before": None
        if before is None
        else {k: float(v) for k, v in before.margins.items()},
        "outcome": c.outcome.name,
        "code": c.code,
        "message": c.message,
        "active": list(c.active),
        "binding": list(c.binding),
        "refinements": c.refinements,
        "iterations": c.iterations,
        "cost_ratio": float(c.cost / u.cost) if c.success and u.success else None,
        "duration_change": float(c.duration / u.duration - 1) if c.success and u.success else None,
        "margins_after": {k: float(v) for k, v in c.margins.items()},
        "time_unconstrained": t_u,
        "time_constrained": t_c,
    }


def summarise(rows: list[dict]) -> None:
    n = len(rows)
    before = sum(r["feasible_before"] for r in rows)
    outcomes = Counter(r["outcome"] for r in rows)
    print(f"points: {n}")
    print(f"feasible before (unconstrained + feasibility): {before}/{n} = {before / n:.1%}")
    conv = outcomes.get("CONVERGED", 0)
    print(f"feasible after (constrained, CONVERGED):       {conv}/{n} = {conv / n:.1%}")
    print(f"outcomes: {dict(outcomes)}")
    fails = Counter(
        k for r in rows if r["margins_before"] for k, v in r["margins_before"].items() if v < 0
    )
    print(f"failed margins before: {dict(fails)}")
    print(f"active families after: {dict(Counter(a for r in rows for a in r['active']))}")
    print(f"refinements: {dict(Counter(r['refinements'] for r in rows if r['code'] == 0))}")
    ratios = [r["cost_ratio"] for r in rows if r["cost_ratio"] is not None]
    bound = [r["cost_ratio"] for r in rows if r["cost_ratio"] is not None and r["active"]]
    if ratios:
        print(
            f"cost ratio constrained/unconstrained: min {min(ratios):.6f}, "
            f"median of binding {statistics.median(bound) if bound else float('nan'):.5f}, "
            f"max {max(ratios):.5f}"
        )
    for r in rows:
        if r["code"] != 0:
            print(f"  {r['point']}: {r['outcome']}: {r['message']}")
    t_u = statistics.median(r["time_unconstrained"] for r in rows)
    t_c = statistics.median(r["time_constrained"] for r in rows)
    t_b = [r["time_constrained"] for r in rows if r["active"]]
    print(
        f"median solve time: unconstrained {1e3 * t_u:.1f} ms, constrained (seeded) "
        f"{1e3 * t_c:.1f} ms, constrained where a limit binds "
        f"{1e3 * statistics.median(t_b) if t_b else float('nan'):.1f} ms"
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="large")
    ap.add_argument("--sample", type=int, default=DEFAULT_SAMPLE, help="0: the whole grid")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    ap.add_argument("--json", type=Path, help="write every point's record here")
    args = ap.parse_args(argv)
    spec = load_spec(args.preset)
    points = grid_points(spec, args.sample, args.seed)
    tl.solve_constrained(spec.problem(np.asarray(points[0])))  # build the NLP once
    rows = [run_point(spec, pt) for pt in points]
    summarise(rows)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
