"""Jerk measured honestly, and the body-angle drift of each leg-momentum model.

Default mode: the PD and the online BVP controller, noise-free and at each ``--levels``
noise level for seeds 0 .. ``--seeds``−1, ``--hops`` hops each from the default apex.
Per run it prints the smoothness numbers of issue 11: the hip-torque jump at liftoff
(max |Δτ|), the leg-rate jump at touchdown (max |Δγ̇|), the paper's whole-record jerk
at touchdown (max and median of the per-touchdown peaks), the in-phase RMS jerk, and the
steps the plant saturated or found unloaded.

``--drift``: noise-free ``--hops`` hops of the PD, the BVP controller and the BVP
controller with no attitude regulation, under each leg-momentum model
(``ContactModel.leg_momentum``): max |ψ|, ψ at the last touchdown and the mean ψ change
per hop.

Runs go to a pool of ``--workers`` processes (one simulation per task).

Usage::

    python bench/jerk_compare.py [--hops 20] [--levels 1] [--seeds 3] [--workers 2]
    python bench/jerk_compare.py --drift [--hops 50]
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling bench scripts

import numpy as np  # noqa: E402
from robustness import noisy_run, run_fields  # noqa: E402

from trajlib.sim.controllers import BVPController, BVPControllerConfig, PDController  # noqa: E402
from trajlib.sim.metrics import summarize  # noqa: E402
from trajlib.sim.phases import LEG_MOMENTUM_MODELS, ContactModel  # noqa: E402
from trajlib.sim.simulate import SimConfig, simulate  # noqa: E402

CONTROLLERS = {
    "pd": PDController,
    "bvp": BVPController,
    "bvp-no-attitude": lambda: BVPController(config=BVPControllerConfig(attitude="none")),
}


def _jerk_run(task: tuple[str, float, int, int]) -> dict:
    name, level, seed, hops = task
    rec = noisy_run(CONTROLLERS[name], level, seed, hops)
    s = summarize(rec)
    jumps, paper, act = s["jumps"], s["paper_jerk"], s["actuation"]
    return run_fields(name, level, seed, rec) | {
        "tau_jump_liftoff": jumps["liftoff"]["tau"]["max_abs"],
        "dgamma_jump_touchdown": jumps["touchdown"]["dgamma"]["max_abs"],
        "paper_jerk_touchdown_max": paper["touchdown"]["max"],
        "paper_jerk_touchdown_median": paper["touchdown"]["median"],
        "paper_jerk_liftoff_max": paper["liftoff"]["max"],
        "in_phase_rms": s["jerk"]["all"]["rms"],
        "tau_saturated": act["tau_saturated"],
        "F_act_saturated": act["F_act_saturated"],
        "unloaded": act["unloaded"],
    }


def _drift_run(task: tuple[str, str, int]) -> dict:
    name, model, hops = task
    cfg = SimConfig(hops=hops, contact=ContactModel(leg_momentum=model))
    rec = simulate(CONTROLLERS[name](), config=cfg)
    psi_td = [e["state"][6] for e in rec.events_of("touchdown")]
    tr = summarize(rec)["tracking"]
    return {
        "controller": name,
        "leg_momentum": model,
        "hops": rec.hops,
        "failure": rec.failure and rec.failure["reason"],
        "max_abs_psi": tr["max_abs_psi"],
        "psi_last_touchdown": psi_td[-1] if psi_td else float("nan"),
        "mean_drift_per_hop": float(np.mean(np.diff(psi_td))) if len(psi_td) > 1 else 0.0,
    }


def _print_jerk(results: list) -> None:
    cols = (
        ("tau_jump_liftoff", "|Δτ| LO N·m", ".3g"),
        ("dgamma_jump_touchdown", "|Δγ̇| TD rad/s", ".3g"),
        ("paper_jerk_touchdown_max", "paper TD max", ".3g"),
        ("paper_jerk_touchdown_median", "paper TD med", ".3g"),
        ("in_phase_rms", "in-phase RMS", ".4g"),
        ("tau_saturated", "τ sat", "d"),
        ("unloaded", "unloaded", "d"),
    )
    head = f"{'level':>5} {'seed':>4} {'ctrl':>4} {'hops':>4} {'failure':>10} "
    print(head + " ".join(f"{c[1]:>14}" for c in cols))
    for r in results:
        row = (
            f"{r['level']:5g} {r['seed']:4d} {r['controller']:>4} {r['hops']:4d} "
            f"{r['failure'] or '-':>10} "
        )
        print(row + " ".join(f"{r[c[0]]:>14{c[2]}}" for c in cols))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hops", type=int, default=20)
    ap.add_argument("--levels", type=float, nargs="+", default=[1.0])
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0 .. N-1 per noise level")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--drift", action="store_true", help="body-angle drift per momentum model")
    ap.add_argument("--json", type=Path, help="also write every run's result here")
    args = ap.parse_args(argv)
    with ProcessPoolExecutor(args.workers) as pool:
        if args.drift:
            tasks = [(n, m, args.hops) for m in LEG_MOMENTUM_MODELS for n in CONTROLLERS]
            results = list(pool.map(_drift_run, tasks))
            print(f"noise-free, {args.hops} hops")
            print(
                f"{'leg_momentum':>12} {'controller':>16} {'hops':>4} {'failure':>10} "
                f"{'max |ψ|':>9} {'ψ last TD':>10} {'Δψ/hop':>10}"
            )
            for r in results:
                print(
                    f"{r['leg_momentum']:>12} {r['controller']:>16} {r['hops']:4d} "
                    f"{r['failure'] or '-':>10} {r['max_abs_psi']:9.4f} "
                    f"{r['psi_last_touchdown']:10.4f} {r['mean_drift_per_hop']:10.5f}"
                )
        else:
            # noise level 0 draws nothing, so one seed is enough there
            tasks = [(n, 0.0, 0, args.hops) for n in ("pd", "bvp")] + [
                (n, level, seed, args.hops)
                for level in args.levels
                for seed in range(args.seeds)
                for n in ("pd", "bvp")
            ]
            results = list(pool.map(_jerk_run, tasks))
            print(f"{args.hops} hops per run; jumps are max over the run's phase changes")
            _print_jerk(results)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
