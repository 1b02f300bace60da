"""``hopper-sim``: run the paper's Section IV experiment and write metrics and figures.

Examples
--------
::

    hopper-sim --hops 50 --noise 1 --seed 0 --out results/sim
    hopper-sim --controller bvp --no-feedback --hops 20 --out results/open-loop
    hopper-sim --hops 10 --return-map --out results/map

Prints a comparison table of the runs (the jerk metrics of docs/simulator.md side by
side, the phase-change jumps, the plant's saturated and unloaded steps) and writes
``metrics.json`` and, unless ``--no-figures``, ``fig3_pd_states.png``,
``fig4_pd_torque.png``, ``fig5_pd_jerk.png``, ``fig6_bvp_states.png``,
``fig7_bvp_torque.png`` and ``fig8_bvp_jerk.png``. Exit status: 0 if every run completed
its hops, 1 if one failed, 2 for bad arguments, 4 if the output cannot be written.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from trajlib import (
    BVPController,
    BVPControllerConfig,
    GaitTarget,
    HopperParams,
    NoiseModel,
    PDController,
    PDGains,
    SimConfig,
    SimRecord,
    TrajlibError,
    leg_angle_jerk,
    nominal_touchdown,
    return_map_analysis,
    simulate,
    summarize,
)

from .study import number_arg

EXIT_OK = 0
EXIT_RUN_FAILED = 1  # a run ended with a failure before its hops
EXIT_USAGE = 2  # bad arguments (argparse uses 2 too)
EXIT_IO = 4  # the output directory or a file in it cannot be written

FIGURES = {"pd": (3, 4, 5), "bvp": (6, 7, 8)}
# rows of the printed comparison: label, path into summarize()'s dict, format
TABLE_ROWS = (
    ("hops", ("totals", "hops"), "d"),
    ("paper's jerk at touchdown, max (rad/s³)", ("paper_jerk", "touchdown", "max"), ".3g"),
    ("paper's jerk at liftoff, max (rad/s³)", ("paper_jerk", "liftoff", "max"), ".3g"),
    ("paper's jerk between events, peak", ("paper_jerk", "peak_between_events"), ".3g"),
    ("|Δγ̇| at touchdown, max (rad/s)", ("jumps", "touchdown", "dgamma", "max_abs"), ".3g"),
    ("|Δγ̈| at touchdown, max (rad/s²)", ("jumps", "touchdown", "ddgamma", "max_abs"), ".3g"),
    ("|Δτ| at touchdown, max (N·m)", ("jumps", "touchdown", "tau", "max_abs"), ".3g"),
    ("|Δτ| at liftoff, max (N·m)", ("jumps", "liftoff", "tau", "max_abs"), ".3g"),
    ("in-phase jerk, peak (rad/s³)", ("jerk", "all", "peak"), ".4g"),
    ("in-phase jerk, RMS (rad/s³)", ("jerk", "all", "rms"), ".4g"),
    ("in-phase ∫j² dt per hop, median", ("jerk", "all", "per_hop", "integral_median"), ".4g"),
    ("measured-γ jerk, stance peak (noise)", ("jerk_measured", "stance", "peak"), ".3g"),
    ("steps with τ saturated", ("actuation", "tau_saturated"), "d"),
    ("steps with F_act saturated", ("actuation", "F_act_saturated"), "d"),
    ("stance steps unloaded (no pull)", ("actuation", "unloaded"), "d"),
    ("max |ψ| (rad)", ("tracking", "max_abs_psi"), ".3g"),
)
FIGURE_HOP = 0.5  # figures show the hop at this fraction of the run
FIGURE_DPI = 120


def _controllers(args, params: HopperParams, gait: GaitTarget) -> dict:
    out = {}
    if args.controller in ("pd", "both"):
        out["pd"] = lambda: PDController(params, gait, PDGains())
    if args.controller in ("bvp", "both"):
        cfg = BVPControllerConfig(convention=args.convention, feedback=not args.no_feedback)
        out["bvp"] = lambda: BVPController(params, gait, cfg)
    return out


def _stance_window(rec: SimRecord, k: int) -> tuple[float, float]:
    td = rec.events_of("touchdown")[k]["t"]
    lo = next(e["t"] for e in rec.events if e["kind"] == "liftoff" and e["t"] > td)
    return td, lo


def plot_run(rec: SimRecord, name: str, out: Path) -> list[Path]:
    """The paper's three figures for one controller; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_fig = FIGURES[name]
    label = {"pd": "Raibert PD", "bvp": "online BVP"}[name]
    ch = rec.channels()
    tds = rec.events_of("touchdown")
    k = min(int(FIGURE_HOP * len(tds)), max(len(tds) - 3, 0))
    t0 = tds[k]["t"]
    t1 = tds[k + 2]["t"] if k + 2 < len(tds) else rec.t[-1]
    sel = (rec.t >= t0) & (rec.t <= t1)
    files = []

    fig, ax = plt.subplots(4, 1, figsize=(7, 8), sharex=True)
    series = (
        ("l", "leg length l (m)"),
        ("gamma", "leg angle γ (rad)"),
        ("psi", "body angle ψ (rad)"),
        ("y", "CoM height y (m)"),
    )
    for a, (key, ylab) in zip(ax, series, strict=True):
        a.plot(rec.t[sel], ch[key][sel], lw=1)
        a.set_ylabel(ylab)
        a.fill_between(
            rec.t[sel],
            0,
            1,
            where=ch["stance"][sel],
            color="0.9",
            transform=a.get_xaxis_transform(),
            label="stance",
        )
        a.grid(alpha=0.3)
    gd = [e["gamma_d"] for e in rec.events if e["kind"] == "liftoff" and t0 <= e["t"] <= t1]
    for g in gd:
        ax[1].axhline(g, color="C3", ls="--", lw=0.8)
    ax[-1].set_xlabel("time t (s)")
    ax[0].set_title(f"Fig. {n_fig[0]}: states over two hops, {label}")
    fig.tight_layout()
    files.append(out / f"fig{n_fig[0]}_{name}_states.png")
    fig.savefig(files[-1], dpi=FIGURE_DPI)
    plt.close(fig)

    a, b = _stance_window(rec, k)
    ss = (rec.t >= a) & (rec.t <= b) & ch["stance"]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(rec.t[ss] - a, ch["tau"][ss], lw=1)
    ax.set_xlabel("time since touchdown (s)")
    ax.set_ylabel("hip torque τ (N·m)")
    ax.set_title(f"Fig. {n_fig[1]}: hip torque over a stance, {label}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    files.append(out / f"fig{n_fig[1]}_{name}_torque.png")
    fig.savefig(files[-1], dpi=FIGURE_DPI)
    plt.close(fig)

    seg = next(
        s
        for s in leg_angle_jerk(rec, ch)
        if s["contact"] == "stance" and s["t"].size and a <= s["t"][0] <= b
    )
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(seg["t"] - a, seg["jerk"], lw=0.8)
    ax.set_xlabel("time since touchdown (s)")
    ax.set_ylabel("leg-angle jerk γ⃛ (rad/s³)")
    ax.set_title(
        f"Fig. {n_fig[2]}: leg-angle jerk over a stance, {label} "
        f"(peak {np.max(np.abs(seg['jerk'])):.3g})"
    )
    ax.grid(alpha=0.3)
    fig.tight_layout()
    files.append(out / f"fig{n_fig[2]}_{name}_jerk.png")
    fig.savefig(files[-1], dpi=FIGURE_DPI)
    plt.close(fig)
    return files


def comparison_table(runs: dict) -> str:
    """The :data:`TABLE_ROWS` of each run's summary, one column per controller."""
    names = list(runs)
    width = max(len(r[0]) for r in TABLE_ROWS)
    lines = [f"{'':<{width}}" + "".join(f"{n:>12}" for n in names)]
    for label, path, fmt in TABLE_ROWS:
        cells = []
        for n in names:
            v = runs[n]
            for key in path:
                v = v.get(key) if isinstance(v, dict) else None
            if v is None:
                cells.append(f"{'-':>12}")
            else:  # a count ("d") is NaN for a record without the arrays
                spec = ".3g" if isinstance(v, float) and fmt == "d" else fmt
                cells.append(f"{v:>12{spec}}")
        lines.append(f"{label:<{width}}" + "".join(cells))
    return "\n".join(lines)


# argparse type of ``--seed``: a non-negative integer (numpy's generators need one)
_seed = number_arg(int, 0)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hopper-sim", description=__doc__.split("\n")[0])
    p.add_argument("--controller", choices=("pd", "bvp", "both"), default="both")
    p.add_argument("--hops", type=int, default=50, help="hops per run (default 50)")
    p.add_argument(
        "--noise",
        type=float,
        default=1.0,
        help="noise level, multiple of trajlib.sim.noise.NoiseModel() (default 1)",
    )
    p.add_argument("--seed", type=_seed, default=0, help="noise seed, >= 0 (default 0)")
    p.add_argument("--dt", type=float, default=1e-4, help="time step, s")
    p.add_argument("--convention", choices=("consistent", "paper"), default="consistent")
    p.add_argument("--no-feedback", action="store_true", help="BVP controller open loop")
    p.add_argument(
        "--return-map",
        action="store_true",
        help="also compute the apex return map (noise-free, ~1 min)",
    )
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--save-records", action="store_true", help="write <controller>.npz")
    p.add_argument("--out", type=Path, default=Path("results/sim"))
    return p


def _run(args, params: HopperParams, gait: GaitTarget, config: SimConfig, noise) -> int:
    """Run the controllers, write metrics, figures and records; returns the exit status."""
    result = {
        "hops": args.hops,
        "noise_level": args.noise,
        "seed": args.seed,
        "noise": noise.to_dict(),
        "params": params.to_dict(),
        "runs": {},
    }
    status = EXIT_OK
    for name, make in _controllers(args, params, gait).items():
        rec = simulate(make(), params, config, noise, args.seed)
        result["runs"][name] = summarize(rec, gait)
        print(
            f"{name}: {rec.hops} hops in {rec.meta['wall_time']:.1f} s, failure={rec.failure}",
            file=sys.stderr,
        )
        if rec.failure is not None:
            status = EXIT_RUN_FAILED
        if args.save_records:
            rec.save(args.out / f"{name}.npz")
        if not args.no_figures and len(rec.events_of("touchdown")) >= 2:
            result["runs"][name]["figures"] = [str(f) for f in plot_run(rec, name, args.out)]
        if args.return_map:
            z0 = [gait.apex, gait.dx, nominal_touchdown(params, gait).gamma, 0.0, 0.0, 0.0]
            mk = make
            if name == "pd":  # the map needs a memoryless PD: fix T_s at the nominal time
                fixed = replace(PDGains(), T_s=params.stance_half_period)
                mk = lambda g=fixed: PDController(params, gait, g)  # noqa: E731
            try:
                result["runs"][name]["return_map"] = return_map_analysis(mk, z0, params)
            except RuntimeError as exc:
                result["runs"][name]["return_map"] = {"error": str(exc)}
    runs = result["runs"]
    if "pd" in runs and "bvp" in runs:
        result["jerk_ratio_stance_peak"] = (
            runs["pd"]["jerk"]["stance"]["peak"] / runs["bvp"]["jerk"]["stance"]["peak"]
        )
        result["jerk_ratio_flight_peak"] = (
            runs["pd"]["jerk"]["flight"]["peak"] / runs["bvp"]["jerk"]["flight"]["peak"]
        )
        if "jerk_measured" in runs["pd"] and "jerk_measured" in runs["bvp"]:
            # On the noisy reading of γ (the paper's likely metric) the noise dominates.
            result["measured_jerk_ratio_stance_peak"] = (
                runs["pd"]["jerk_measured"]["stance"]["peak"]
                / runs["bvp"]["jerk_measured"]["stance"]["peak"]
            )
    print(comparison_table(runs))
    path = args.out / "metrics.json"
    path.write_text(json.dumps(result, indent=1, default=float))
    print(f"wrote {path}", file=sys.stderr)
    return status


def main(argv=None) -> int:
    """Parse arguments, run, write; returns the exit status."""
    args = _parser().parse_args(argv)
    try:
        params, gait = HopperParams(), GaitTarget()
        config = SimConfig(dt=args.dt, hops=args.hops)
        noise = NoiseModel().scaled(args.noise)
    except TrajlibError as exc:
        print(f"hopper-sim: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        args.out.mkdir(parents=True, exist_ok=True)  # fail before the runs, not after
        return _run(args, params, gait, config, noise)
    except OSError as exc:
        print(f"hopper-sim: cannot write the output in {args.out}: {exc}", file=sys.stderr)
        return EXIT_IO


if __name__ == "__main__":
    raise SystemExit(main())
