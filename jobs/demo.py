"""``hopper-demo`` (``make demo``): the library controller hopping on served plans, end to end.

1. Builds the embedded default stance library if there is none at ``--library`` (with a
   progress bar), and validates it.
2. Starts ``hopper-serve`` on a free loopback port as a subprocess and waits for /readyz.
3. Runs the library controller through HTTP for ``--hops`` hops, noise-free and at
   noise level ``--noise`` for each of ``--seeds``; then the Raibert PD and the online
   BVP controller, solving the library's own problem (its cost; ``--bvp-cost paper``
   for the paper's pure jerk), on the same seeds (a process pool of ``--workers``).
4. Prints one comparison table: the jerk metrics (the paper's at touchdown and liftoff,
   the jumps at the phase changes, in phase), peak hip torque and leg force,
   touchdown-angle error, apex height and speed tracking, |ψ|, time per phase change,
   hops completed, failures and the library controller's fallbacks by cause; then issue
   11's smoothness criteria, each measured on these runs (PASS/FAIL, nothing tuned to
   pass), and what the liftoff-shift correction costs against a fresh solve.
5. Writes ``report.json`` and the figures ``torque.png``, ``leg_rate_touchdown.png``,
   ``body_angle.png`` and ``phase_change_time.png`` to ``--out``.
6. Stops the service (SIGTERM, then wait) when the runs are done, also when a step fails.

Exit codes: 0 done (a controller's failed run is a result, not an error), 2 the library
could not be built or fails validation, 3 bad option (one line on stderr), 4 the output
or the library cannot be written or read, 6 the service did not become ready.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

import trajlib as tl
from trajlib.sim.controllers.library_controller import DEFAULT_DEADLINE, FALLBACK_CAUSES

from .assemble import channel_errors
from .build_library import build
from .grid import load_spec
from .options import OptionError, check_workers
from .study import (
    BVP_COSTS,
    OneLineParser,
    RunSpec,
    ServiceStartError,
    UsageError,
    cached_library,
    exit_on_sigterm,
    number_arg,
    run_all,
    run_one,
    serve,
)

__all__ = ["main", "comparison_table", "criteria", "shift_cost", "TABLE_ROWS"]

EXIT_OK = 0
EXIT_LIBRARY = 2
EXIT_USAGE = 3
EXIT_IO = 4
EXIT_SERVICE = 6

DEFAULT_LIBRARY = Path("out/library/default.h5")
DEFAULT_HOPS = 20
DEFAULT_SEEDS = (0, 1, 2)
DEFAULT_NOISE = 1.0
DEFAULT_SHIFT_POINTS = 20  # fresh solves for the liftoff-shift cost (about 60 ms each)
# the criteria (issue 11), library controller against the PD and the online BVP
TAU_JUMP_RATIO = 100.0  # PD's |Δτ| at liftoff / the library controller's, at least
DGAMMA_JUMP_MAX = 1e-3  # rad/s, noise-free |Δγ̇| at touchdown, at most
PAPER_JERK_RATIO = 100.0  # PD's paper metric at touchdown / the library's, at least
RMS_MARGIN = 1.10  # library in-phase RMS jerk / BVP's, at most
CONTROLLER_NAMES = ("library", "pd", "bvp")
FIGURE_DPI = 120
FIGURE_WINDOW = 0.02  # s, either side of the touchdown in the leg-rate figure
MS = 1e3

# label, how to get it from a run's summary and its RunResult row, how runs combine, format
TABLE_ROWS = (
    ("hops completed", lambda s, r: r["hops"], "sum", "d"),
    ("failures", lambda s, r: int(bool(r["failure"])), "sum", "d"),
    ("paper's jerk at touchdown, max (rad/s³)", lambda s, r: r["paper_jerk_td_max"], "max", ".3g"),
    ("paper's jerk at liftoff, max (rad/s³)", lambda s, r: r["paper_jerk_lo_max"], "max", ".3g"),
    ("|Δγ̇| at touchdown, max (rad/s)", lambda s, r: r["dgamma_jump_td_max"], "max", ".3g"),
    ("|Δτ| at touchdown, max (N·m)", lambda s, r: r["tau_jump_td_max"], "max", ".3g"),
    ("|Δτ| at liftoff, max (N·m)", lambda s, r: r["tau_jump_lo_max"], "max", ".3g"),
    ("in-phase jerk, RMS (rad/s³)", lambda s, r: r["jerk_rms"], "max", ".4g"),
    ("in-phase jerk, peak (rad/s³)", lambda s, r: r["jerk_peak"], "max", ".4g"),
    (
        "in-phase ∫j² dt per hop, median",
        lambda s, r: s["jerk"]["all"]["per_hop"]["integral_median"],
        "max",
        ".4g",
    ),
    ("peak hip torque (N·m)", lambda s, r: r["peak_tau"], "max", ".3g"),
    ("peak leg force (N)", lambda s, r: r["peak_F"], "max", ".3g"),
    ("steps with τ saturated", lambda s, r: r["tau_saturated_steps"], "sum", "d"),
    ("touchdown-angle error, max (rad)", lambda s, r: r["td_angle_error_max"], "max", ".3g"),
    ("apex height error after 3 hops (m)", lambda s, r: r["apex_height_error_max"], "max", ".3g"),
    ("apex speed error after 3 hops (m/s)", lambda s, r: r["apex_speed_error_max"], "max", ".3g"),
    ("max |ψ| (rad)", lambda s, r: r["max_abs_psi"], "max", ".3g"),
    ("time per touchdown, median (ms)", lambda s, r: MS * r["time_td_median_s"], "median", ".3g"),
    ("time per liftoff, median (ms)", lambda s, r: MS * r["time_lo_median_s"], "median", ".3g"),
    (
        "  of it the query (HTTP), median (ms)",
        lambda s, r: MS * r.get("query_median_s", math.nan),
        "median",
        ".3g",
    ),
)
_COMBINE = {"sum": np.nansum, "max": np.nanmax, "median": np.nanmedian}


def _cell(values, how: str, fmt: str) -> str:
    v = [x for x in values if x is not None and not (isinstance(x, float) and math.isnan(x))]
    if not v:
        return "-"
    out = _COMBINE[how](np.asarray(v, dtype=float))
    return f"{int(out):d}" if fmt == "d" else f"{out:{fmt}}"


def comparison_table(columns: dict[str, list]) -> tuple[str, dict]:
    """One table, a column per controller and condition, and its cells as a dict.

    Parameters
    ----------
    columns : dict of str to list of (RunSpec, RunResult)
        The runs of each column (combined as :data:`TABLE_ROWS` says: the worst run, the
        total, or the median).
    """
    names = list(columns)
    rows = [(label, get, how, fmt) for label, get, how, fmt in TABLE_ROWS]
    causes = sorted(
        {
            c
            for runs in columns.values()
            for _, r in runs
            for c in FALLBACK_CAUSES
            if r.row.get(f"fallback_{c}", 0)
        }
    )
    for c in causes:
        rows.append((f"fallbacks: {c}", lambda s, r, c=c: r.get(f"fallback_{c}"), "sum", "d"))
    rows.append(("plans from the online solve / PD", None, None, None))
    width = max(len(r[0]) for r in rows)
    cw = max(12, max(len(n) for n in names) + 1)
    lines = [f"{'':<{width}}" + "".join(f"{n:>{cw}}" for n in names)]
    cells: dict = {}
    for label, get, how, fmt in rows:
        out = []
        for n in names:
            runs = columns[n]
            if get is None:
                lib = [r.row for _, r in runs if "plans_online" in r.row]
                text = (
                    f"{sum(x['plans_online'] for x in lib)} / {sum(x['plans_pd'] for x in lib)}"
                    if lib
                    else "-"
                )
            else:
                text = _cell([get(r.summary, r.row) for _, r in runs], how, fmt)
            out.append(text)
            cells.setdefault(label, {})[n] = text
        lines.append(f"{label:<{width}}" + "".join(f"{t:>{cw}}" for t in out))
    return "\n".join(lines), cells


def _ratio(a: float, b: float) -> float:
    """a / b, inf for b = 0; NaN (not measured, so no PASS) if either is NaN."""
    if math.isnan(a) or math.isnan(b):
        return math.nan
    return math.inf if b == 0 else a / b


def criteria(results: list) -> list[dict]:
    """Issue 11's smoothness criteria on the runs, per condition (PASS only if measured so).

    Each entry: ``name``, ``condition``, ``library``, ``reference`` (PD or BVP),
    ``measured`` (the ratio or value), ``required`` and ``passed``.
    """
    by = {(s.controller, s.noise_level, s.seed): r.row for s, r in results}
    out = []
    for (c, level, seed), lib in by.items():
        if c != "library":
            continue
        pd, bvp = by.get(("pd", level, seed)), by.get(("bvp", level, seed))
        cond = f"noise {level:g}, seed {seed}"

        def add(name, measured, required, ok, lib_v, ref_v, cond=cond):
            out.append(
                {
                    "name": name,
                    "condition": cond,
                    "library": lib_v,
                    "reference": ref_v,
                    "measured": measured,
                    "required": required,
                    "passed": bool(ok),
                }
            )

        if pd is not None:
            ratio = _ratio(pd["tau_jump_lo_max"], lib["tau_jump_lo_max"])
            add(
                "|Δτ| at liftoff, PD / library",
                ratio,
                f">= {TAU_JUMP_RATIO:g}",
                ratio >= TAU_JUMP_RATIO,
                lib["tau_jump_lo_max"],
                pd["tau_jump_lo_max"],
            )
            if level == 0:
                ratio = _ratio(pd["paper_jerk_td_max"], lib["paper_jerk_td_max"])
                add(
                    "paper's jerk at touchdown, PD / library",
                    ratio,
                    f">= {PAPER_JERK_RATIO:g}",
                    ratio >= PAPER_JERK_RATIO,
                    lib["paper_jerk_td_max"],
                    pd["paper_jerk_td_max"],
                )
        if level == 0:
            v = lib["dgamma_jump_td_max"]
            add(
                "|Δγ̇| at touchdown (rad/s)",
                v,
                f"<= {DGAMMA_JUMP_MAX:g}",
                v <= DGAMMA_JUMP_MAX,
                v,
                None,
            )
        if bvp is not None:
            ratio = _ratio(lib["jerk_rms"], bvp["jerk_rms"])
            add(
                "in-phase RMS jerk, library / BVP",
                ratio,
                f"<= {RMS_MARGIN:g}",
                ratio <= RMS_MARGIN,
                lib["jerk_rms"],
                bvp["jerk_rms"],
            )
    return out


def shift_cost(library: Path, logs: list[dict], limit: int) -> dict:
    """What the liftoff-shift correction costs against a fresh solve, at served touchdowns.

    For up to ``limit`` touchdowns the library answered with a shift δ ≠ 0, the local
    lookup's answer (the service's, bitwise) is compared with
    :meth:`trajlib.StanceLookup.solve` at the same point and δ, and at δ = 0 for the
    interpolation error alone (:func:`jobs.assemble.channel_errors`: max over normalised
    time, physical units; T in s).
    """
    _, look = cached_library(str(library))
    picked = [x for x in logs if x["source"] == "library" and x["liftoff_shift"] != 0.0][:limit]
    names = (*tl.ERROR_CHANNELS,)
    s = look.s
    shifted, plain = [], []
    for x in picked:
        for d, bucket in ((x["liftoff_shift"], shifted), (0.0, plain)):
            served = look.query(x["point"], liftoff_shift=d).trajectory
            fresh = look.solve(x["point"], liftoff_shift=d).trajectory(0, look.params)
            bucket.append(channel_errors(served, fresh, s))

    def stats(errs):
        if not errs:
            return {}
        a = np.asarray(errs)
        return {
            n: {"median": float(np.median(a[:, i])), "max": float(a[:, i].max())}
            for i, n in enumerate(names)
        }

    deltas = [abs(x["liftoff_shift"]) for x in picked]
    return {
        "points": len(picked),
        "abs_shift_median_rad": float(np.median(deltas)) if deltas else math.nan,
        "abs_shift_max_rad": float(np.max(deltas)) if deltas else math.nan,
        "shifted": stats(shifted),
        "unshifted": stats(plain),
    }


def _figures(out: Path, records: dict, times: dict) -> list[Path]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed: pip install 'hopper-trajlib[plot]' for plots")
        return []
    chans = {n: rec.channels() for n, rec in records.items()}

    def save(fig, ax, labels: tuple[str, str, str], name: str) -> Path:
        ax.set_xlabel(labels[0])
        ax.set_ylabel(labels[1])
        ax.set_title(labels[2])
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
        fig.tight_layout()
        fig.savefig(out / name, dpi=FIGURE_DPI)
        plt.close(fig)
        return out / name

    def around_touchdown(channel: str, k: int, before: float, after: float, scale: float):
        fig, ax = plt.subplots(figsize=(8, 4))
        for n, rec in records.items():
            tds = rec.events_of("touchdown")
            if len(tds) > k:
                t = tds[k]["t"]
                sel = (rec.t >= t - before) & (rec.t <= t + after)
                ax.plot(scale * (rec.t[sel] - t), chans[n][channel][sel], lw=1, label=n)
        return fig, ax

    fig, ax = around_touchdown("tau", 1, 0.1, 0.9, 1.0)
    files = [
        save(
            fig,
            ax,
            (
                "time since the 2nd touchdown (s)",
                "hip torque τ (N·m)",
                "Hip torque over a hop, noise-free (jumps at the phase changes)",
            ),
            "torque.png",
        )
    ]
    fig, ax = around_touchdown("dgamma", 1, FIGURE_WINDOW, FIGURE_WINDOW, MS)
    labels = (
        "time since touchdown (ms)",
        "leg rate γ̇ (rad/s)",
        "Leg rate across a touchdown, noise-free (the PD's kink)",
    )
    files.append(save(fig, ax, labels, "leg_rate_touchdown.png"))
    fig, ax = plt.subplots(figsize=(8, 4))
    for n, rec in records.items():
        ax.plot(rec.t, chans[n]["psi"], lw=1, label=n)
    labels = ("time t (s)", "body angle ψ (rad)", "Body angle over the run, noise-free")
    files.append(save(fig, ax, labels, "body_angle.png"))
    fig, ax = plt.subplots(figsize=(8, 4))
    data = [(k, np.asarray(v) * MS) for k, v in times.items() if v]
    if data:
        ax.boxplot([d for _, d in data], whis=(0, 100))
        ax.set_xticks(range(1, len(data) + 1), [k for k, _ in data], fontsize=8)
    ax.set_yscale("log")
    labels = ("", "ms", "Time per phase change (all runs)")
    files.append(save(fig, ax, labels, "phase_change_time.png"))
    return files


def _seeds(text: str) -> tuple[int, ...]:
    parse = number_arg(int, 0)
    try:
        return tuple(parse(v) for v in text.split(","))
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"must be integers >= 0, comma-separated: {exc}") from None


def _parser() -> OneLineParser:
    p = OneLineParser(prog="hopper-demo", description=__doc__.split("\n")[0])
    p.add_argument(
        "--library",
        type=Path,
        default=DEFAULT_LIBRARY,
        help="stance library; built from the default preset if missing",
    )
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory")
    p.add_argument("--hops", type=number_arg(int, 1), default=DEFAULT_HOPS, help="hops per run")
    p.add_argument(
        "--noise",
        type=number_arg(float, 0.0),
        default=DEFAULT_NOISE,
        help="noise level of the noisy runs",
    )
    p.add_argument("--seeds", type=_seeds, default=DEFAULT_SEEDS, help="seeds of the noisy runs")
    p.add_argument(
        "--deadline",
        type=number_arg(float, 0.0, strict=True),
        default=DEFAULT_DEADLINE,
        help="library controller deadline, s",
    )
    p.add_argument(
        "--bvp-cost",
        choices=BVP_COSTS,
        default="library",
        help="the online BVP controller's cost: the library's own (default: the criteria "
        "then compare the lookup with the solve it replaces) or the paper's pure jerk",
    )
    p.add_argument("--workers", "-j", type=int, default=2, help="processes for PD and BVP runs")
    p.add_argument(
        "--shift-points",
        type=number_arg(int, 0),
        default=DEFAULT_SHIFT_POINTS,
        help="fresh solves measuring the liftoff-shift cost",
    )
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    return p


def ensure_library(path: Path, progress: bool, workers: int) -> dict:
    """Build the default preset at ``path`` if there is no file there, then validate it.

    Returns ``path``, ``built``, (after a build) ``build_time_s``, and the validation's
    ``valid``, ``problems``, ``converged`` and ``entries``.
    """
    info = {"path": str(path), "built": False}
    if not path.exists():
        print(f"hopper-demo: no library at {path}; building the default preset", file=sys.stderr)
        rep = build(load_spec("default"), path, workers=workers, progress=progress)
        info |= {"built": True, "build_time_s": rep.wall_time, "entries": rep.entries}
    check = tl.validate_library(path)
    info |= {
        "valid": check.ok,
        "problems": list(check.problems),
        "converged": check.summary.get("converged"),
        "entries": check.summary.get("entries"),
    }
    return info


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``hopper-demo``; returns the exit code."""
    t_start = time.perf_counter()
    try:
        args = _parser().parse_args(argv)
        check_workers(args.workers)
    except (UsageError, OptionError) as exc:
        print(f"hopper-demo: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_USAGE
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"hopper-demo: cannot create the output directory {args.out}: {exc}", file=sys.stderr)
        return EXIT_IO
    try:
        lib_info = ensure_library(args.library, not args.no_progress, args.workers)
    except (tl.LibraryError, OSError) as exc:
        print(f"hopper-demo: the library: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_IO
    except tl.TrajlibError as exc:
        print(f"hopper-demo: the library build failed: {exc}", file=sys.stderr)
        return EXIT_LIBRARY
    print(
        f"library {args.library}: {lib_info['converged']}/{lib_info['entries']} converged, "
        f"{'valid' if lib_info['valid'] else 'INVALID'}"
    )
    if not lib_info["valid"]:
        for p in lib_info["problems"]:
            print(f"PROBLEM: {p}", file=sys.stderr)
        return EXIT_LIBRARY

    exit_on_sigterm()
    conditions = [(0.0, 0)] + [(args.noise, s) for s in args.seeds]
    # By default the BVP controller solves the library's own problem (its ρ_u): the
    # in-phase jerk criterion then compares the lookup with the solve it replaces.
    common = {
        "hops": args.hops,
        "library": str(args.library),
        "deadline": args.deadline,
        "bvp_cost": args.bvp_cost,
    }
    service = {}
    try:
        with contextlib.ExitStack() as stack:
            url, proc = stack.enter_context(serve(args.library))
            service = {"url": url, "pid": proc.pid}
            print(f"hopper-serve ready at {url} (pid {proc.pid})", file=sys.stderr)
            lib_runs = []
            for level, seed in conditions:
                spec = RunSpec(
                    "library", level, seed, source="http", url=url, keep_record=level == 0, **common
                )
                lib_runs.append((spec, run_one(spec)))
                print(
                    f"library via HTTP, noise {level:g} seed {seed}: "
                    f"{lib_runs[-1][1].row['hops']} hops",
                    file=sys.stderr,
                )
        service["exit_code"] = proc.returncode
    except ServiceStartError as exc:
        print(f"hopper-demo: the service did not start: {exc}", file=sys.stderr)
        return EXIT_SERVICE
    others = [
        RunSpec(c, level, seed, keep_record=level == 0, **common)
        for c in ("pd", "bvp")
        for level, seed in conditions
    ]
    results = lib_runs + run_all(others, workers=args.workers, progress=not args.no_progress)

    columns = {}
    for level in dict.fromkeys(lv for lv, _ in conditions):
        for c in CONTROLLER_NAMES:
            columns[f"{c} n{level:g}"] = [
                (s, r) for s, r in results if s.controller == c and s.noise_level == level
            ]
    table, cells = comparison_table(columns)
    crit = criteria(results)
    logs = [x for s, r in lib_runs for x in r.extras["library_log"]]
    cost = shift_cost(args.library, logs, args.shift_points)
    times = {
        "library TD (hook)": [t for s, r in lib_runs for t in r.extras["times_td"]],
        "library query (HTTP)": [x["source_time"] for x in logs if x["source"] == "library"],
        "bvp TD (hook)": [
            t for s, r in results if s.controller == "bvp" for t in r.extras["times_td"]
        ],
        "pd TD (hook)": [
            t for s, r in results if s.controller == "pd" for t in r.extras["times_td"]
        ],
    }
    print()
    print(table)
    print("\nIssue 11 criteria (measured on these runs):")
    for c in crit:
        print(
            f"  {'PASS' if c['passed'] else 'FAIL'}  {c['name']:<42} {c['condition']:<16} "
            f"{c['measured']:.4g} (required {c['required']})"
        )
    if cost["points"]:
        sh, un = cost["shifted"], cost["unshifted"]
        print(
            f"\nLiftoff-shift correction against a fresh solve, {cost['points']} served "
            f"touchdowns (|δ| median {cost['abs_shift_median_rad']:.3g} rad): max |Δτ| "
            f"{sh['tau']['max']:.3g} N·m, |Δγ| {sh['gamma']['max']:.3g} rad, |ΔT| "
            f"{sh['T']['max']:.3g} s (at δ = 0: {un['tau']['max']:.3g}, {un['gamma']['max']:.3g},"
            f" {un['T']['max']:.3g})"
        )
    med = {k: float(np.median(v)) * MS if v else math.nan for k, v in times.items()}
    print(
        f"median time per touchdown: library {med['library TD (hook)']:.3g} ms (query via "
        f"HTTP {med['library query (HTTP)']:.3g} ms), online BVP {med['bvp TD (hook)']:.3g} ms"
    )
    records = {s.controller: r.record for s, r in results if r.record is not None}
    report = {
        "command": "hopper-demo " + " ".join(sys.argv[1:] if argv is None else argv),
        "library": lib_info,
        "service": service,
        "hops": args.hops,
        "bvp_cost": args.bvp_cost,
        "conditions": [{"noise_level": lv, "seed": s} for lv, s in conditions],
        "table": cells,
        "criteria": crit,
        "shift_cost": cost,
        "median_time_ms": med,
        "runs": [
            {
                "controller": s.controller,
                "noise_level": s.noise_level,
                "seed": s.seed,
                "row": r.row,
                "summary": r.summary,
            }
            for s, r in results
        ],
    }
    try:
        figures = [] if args.no_figures else _figures(args.out, records, times)
        report["wall_time_s"] = time.perf_counter() - t_start
        (args.out / "report.json").write_text(json.dumps(report, indent=1, default=float))
    except OSError as exc:
        print(f"hopper-demo: cannot write the output in {args.out}: {exc}", file=sys.stderr)
        return EXIT_IO
    print(
        f"\nwall time {report['wall_time_s']:.1f} s; wrote {args.out / 'report.json'}"
        + "".join(f", {f}" for f in figures)
    )
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
