"""The tables of docs/study.md from a ``hopper-study`` output (study.json), as Markdown.

Prints the success rates with their Wilson 95 % intervals per controller and condition,
the hops completed, the level up to which each controller completes at least 99 % of its
hops, and the median time per phase change: the library controller's query through HTTP
against the online BVP controller's solve (the whole touchdown hook of each, too), all
from the same run.

Usage::

    python bench/study_report.py out/study-doc/study.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

HOP_TARGET = 0.99  # the completion level
MS = 1e3


def _fmt_rate(g: dict, key: str, ci: str) -> str:
    lo, hi = g[ci]
    return f"{g[key]:.3f} [{lo:.3f}, {hi:.3f}]"


def main(path: str) -> None:
    report = json.loads(Path(path).read_text())
    groups = report["groups"]
    print(
        f"command: `{report['command']}`; wall time {report['wall_time_s'] / 60:.1f} min; "
        f"{report['workers']} workers on {report['cpu_count']} cores\n"
    )
    head = (
        "controller",
        "condition",
        "runs",
        "success (Wilson 95 %)",
        "hops",
        "hop rate (95 %)",
        "failures",
    )
    print("| " + " | ".join(head) + " |")
    print("|---|---|---|---|---|---|---|")
    order = sorted(
        groups,
        key=lambda g: (g["mismatch"] != "none", g["noise_level"], g["condition"], g["controller"]),
    )
    for g in order:
        print(
            f"| {g['controller']} | {g['condition']} | {g['runs']} | "
            f"{_fmt_rate(g, 'success_rate', 'success_ci95')} | "
            f"{g['hops_completed']}/{g['hops_target']} | "
            f"{_fmt_rate(g, 'hop_rate', 'hop_rate_ci95')} | {g['failures'] or ''} |"
        )
    print()
    for c in sorted({g["controller"] for g in groups}):
        levels = sorted(
            (g for g in groups if g["controller"] == c and g["mismatch"] == "none"),
            key=lambda g: g["noise_level"],
        )
        ok = [g["noise_level"] for g in levels if g["hop_rate"] >= HOP_TARGET]
        below = [g["noise_level"] for g in levels if g["hop_rate"] < HOP_TARGET]
        print(
            f"- {c}: ≥ {HOP_TARGET:.0%} of hops at noise levels {ok or 'none'}; "
            f"below at {below or 'none'}"
        )
    runs = report["runs"]
    query = [
        x["source_time"]
        for r in runs
        if r["controller"] == "library"
        for x in r["extras"]["library_log"]
        if x["source"] == "library"
    ]
    online = [
        x["source_time"]
        for r in runs
        if r["controller"] == "library"
        for x in r["extras"]["library_log"]
        if x["source"] == "online"
    ]
    hooks = {
        c: [t for r in runs if r["controller"] == c for t in r["extras"]["times_td"]]
        for c in ("library", "bvp", "pd")
    }
    print()
    print(
        f"- library query through HTTP: median {MS * np.median(query):.2f} ms over "
        f"{len(query)} touchdowns (p90 {MS * np.percentile(query, 90):.2f} ms)"
    )
    if online:
        print(
            f"- library controller's online fallbacks: {len(online)}, median "
            f"{MS * np.median(online):.2f} ms"
        )
    for c, v in hooks.items():
        if v:
            print(f"- {c} touchdown hook: median {MS * np.median(v):.3g} ms over {len(v)}")
    if query and hooks["bvp"]:
        print(
            f"- ratio online BVP hook / library HTTP query (medians): "
            f"{np.median(hooks['bvp']) / np.median(query):.2f}"
        )
    causes: dict = {}
    for g in groups:
        for k, v in g.get("counts", {}).items():
            if k.startswith("fallback_") and v:
                causes[k[9:]] = causes.get(k[9:], 0) + v
    print(f"- library controller fallbacks by cause, all conditions: {causes or 'none'}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "out/study-doc/study.json")
