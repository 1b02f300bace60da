"""End-to-end demo: plan one nominal hop (stance + flight) and report on it.

Solves the stance phase of the nominal hop at the paper's defaults under three
formulations (the paper's boundary conditions with pure minimum jerk, consistent
conditions with pure minimum jerk, and the library default: consistent conditions with an
effort weight and a free time), plans the following flight in closed form, prints each
plan's key numbers and feasibility, and writes a plot.

Usage::

    hopper-demo [--out DIR] [--rho-u RHO] [--no-plot]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import trajlib as tl

DEFAULT_RHO_U = 1e4  # 1/s², the library's default effort weight
PLOT_SAMPLES = 301
EXIT_SOLVE = 2  # a stance solve failed or an input was rejected
EXIT_IO = 4  # the output directory cannot be written


def _plans(params: tl.HopperParams, rho_u: float):
    td = tl.nominal_touchdown(params)
    paper = tl.stance_boundary(td, params, convention="paper")
    consistent = tl.stance_boundary(td, params)
    T_nom = tl.nominal_stance_time(params)
    return {
        "paper BCs, min-jerk, T = T_nom": tl.StanceProblem(paper, params, T=T_nom),
        "consistent BCs, min-jerk, free T": tl.StanceProblem(consistent, params),
        f"consistent BCs, rho_u = {rho_u:g}, free T": tl.StanceProblem(
            consistent, params, tl.StanceCost(rho_u=rho_u)
        ),
    }


def _summary(sol: tl.StanceSolution) -> dict:
    rep = tl.feasibility(sol.trajectory)
    ends = sol.trajectory.evaluate([0.0, sol.duration], ("F", "tau"))
    return {
        "status": sol.status.name,
        "duration_s": sol.duration,
        "cost": sol.cost,
        "solve_time_ms": 1e3 * sol.solve_time,
        "max_residual": sol.max_residual,
        "leg_force_at_ends_N": ends["F"].tolist(),
        "feasible": rep.feasible,
        "peak_leg_force_N": rep.peak_leg_force,
        "peak_hip_torque_Nm": rep.peak_hip_torque,
        "min_leg_length_m": rep.min_leg_length,
        "max_friction_ratio": rep.max_friction_ratio,
        "min_normal_force_N": rep.min_normal_force,
    }


def _plot(path: Path, solutions: dict, flight: tl.FlightPlan) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed: pip install 'hopper-trajlib[plot]' for plots")
        return False
    panels = [
        ("l", "leg length l [m]"),
        ("gamma", "leg angle γ [rad]"),
        ("F", "leg force F [N]"),
        ("tau", "hip torque τ [N·m]"),
        ("grf_n", "normal ground force N [N]"),
        ("dddgamma", "leg-angle jerk [rad/s³]"),
    ]
    fig, axes = plt.subplots(3, 2, figsize=(11, 9), sharex=True)
    for name, sol in solutions.items():
        t, ch = sol.trajectory.sample(PLOT_SAMPLES)
        ft, fch = flight.trajectory.sample(PLOT_SAMPLES)
        for ax, (key, label) in zip(axes.flat, panels, strict=True):
            (line,) = ax.plot(t, ch[key], label=name)
            if name == list(solutions)[-1]:
                ax.plot(
                    sol.duration + ft,
                    fch[key],
                    "--",
                    color=line.get_color(),
                    label="flight (closed form)",
                )
            ax.set_ylabel(label)
    for ax in axes[-1]:
        ax.set_xlabel("time since touchdown [s]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Nominal hop at the paper's defaults: stance plans, then the flight plan")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _fmt(value) -> str:
    if isinstance(value, str | bool):
        return str(value)
    if isinstance(value, list):
        return "[" + ", ".join(f"{v:.6g}" for v in value) + "]"
    return f"{value:.6g}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Plan and report one nominal hop.")
    ap.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory")
    ap.add_argument("--rho-u", type=float, default=DEFAULT_RHO_U, help="effort weight, 1/s²")
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args(argv)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"error: cannot create the output directory {args.out}: {exc}", file=sys.stderr)
        return EXIT_IO
    try:
        params = tl.HopperParams()
        solutions = {}
        for name, problem in _plans(params, args.rho_u).items():
            sol = tl.solve_stance(problem)
            if not sol.success:
                print(f"{name}: FAILED ({sol.status.name}: {sol.message})", file=sys.stderr)
                return EXIT_SOLVE
            solutions[name] = sol
        last = solutions[list(solutions)[-1]]
        end = last.trajectory.evaluate([last.duration], ("gamma", "dgamma", "ddgamma", "l", "dl"))
        x, y, dx, dy = tl.polar_to_cartesian(end["l"], end["gamma"], end["dl"], end["dgamma"])
        lo = tl.LiftoffState(end["gamma"][0], end["dgamma"][0], dx[0], dy[0], end["ddgamma"][0])
        gamma_d = float(
            tl.touchdown_angle(
                tl.foot_placement(dx[0], tl.GaitTarget().dx, params.stance_half_period), params
            )
        )
        flight = tl.plan_flight(lo, gamma_d, params)
    except tl.TrajlibError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_SOLVE
    report = {name: _summary(sol) for name, sol in solutions.items()}
    report["flight"] = {
        "duration_s": flight.duration,
        "touchdown_angle_rad": gamma_d,
        "touchdown_velocity_m_s": [flight.touchdown.dx, flight.touchdown.dy],
        "apex_m": float(y[0] + dy[0] ** 2 / (2 * params.g)),
    }
    for name, row in report.items():
        print(f"\n{name}")
        for key, value in row.items():
            print(f"  {key:24s} {_fmt(value)}")
    (args.out / "nominal_hop.json").write_text(json.dumps(report, indent=2))
    wrote = [args.out / "nominal_hop.json"]
    if not args.no_plot and _plot(args.out / "nominal_hop.png", solutions, flight):
        wrote.append(args.out / "nominal_hop.png")
    print("\nwrote " + ", ".join(str(w) for w in wrote))
    return 0


if __name__ == "__main__":
    sys.exit(main())
