"""``hopper-study``: Monte Carlo of the three controllers over noise and model mismatch.

Runs every controller (the Raibert PD, the online BVP controller and the library
controller) on the same seeds:

- over noise levels (multiples of :class:`trajlib.sim.noise.NoiseModel`) on the nominal
  plant;
- over model mismatch at one noise level: the plant's mass and leg stiffness ±10 % (the
  controllers keep the nominal model), and terrain height steps of ±1 cm and ±2 cm at
  touchdown (:meth:`trajlib.sim.Terrain.steps`: one random ±step per stride-long
  segment, so every touchdown meets a step the flat-ground controllers do not expect).

A run succeeds when it completes its hops with no failure. Per controller and condition
it reports the success rate with its Wilson 95 % interval, the fraction of hops
completed (also with a Wilson interval; hops of one run are not independent, so that
interval is optimistic), and the metrics of docs/simulator.md with their spread. The
library controller asks a real ``hopper-serve`` subprocess on a loopback port over HTTP
(``--source http``, the default; the service is stopped at the end, also on errors) or an
in-process lookup (``--source local``, required with ``--scheduler``, whose workers
cannot reach this machine's loopback).

Runs go to a local process pool (``--workers``) or to a Dask distributed scheduler
(``--scheduler ADDRESS``, the option of ``hopper-library build``). Writes ``runs.csv``
(one row per run), ``study.json`` (the aggregates, the per-run jump and time
distributions, the command and the wall time) and, unless ``--no-plots``,
``success_vs_noise.png``, ``success_vs_mismatch.png``, ``torque_jumps.png`` and
``phase_change_time.png``.

Usage::

    hopper-study [--controllers pd,bvp,library] [--levels 0,1,2,3,5] [--seeds 5]
                 [--hops 50] [--mismatch-level 1] [--mismatch-seeds 5] [--no-mismatch]
                 [--library out/library/default.h5] [--source http|local] [--deadline S]
                 [--bvp-cost paper|library]
                 [--workers N | --scheduler ADDRESS] [--out out/study] [--no-progress]
                 [--no-plots]

Exit codes: 0 done (failed runs are results, not errors), 3 bad option (one line on
stderr), 4 the output cannot be written or the library cannot be read, 5 a missing
optional dependency, 6 the service did not become ready.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import cache
from pathlib import Path

import numpy as np

import trajlib as tl
from trajlib.sim import (
    BVPController,
    BVPControllerConfig,
    LibraryController,
    LibraryControllerConfig,
    NoiseModel,
    PDController,
    SimConfig,
    Terrain,
    simulate,
    summarize,
)
from trajlib.sim.controllers.library_controller import DEFAULT_DEADLINE

from .execute import MissingExtraError, map_unordered, progress_bar
from .options import OptionError, check_scheduler_address, check_workers

__all__ = [
    "CONTROLLERS",
    "MISMATCH_KINDS",
    "Mismatch",
    "RunSpec",
    "RunResult",
    "run_one",
    "run_all",
    "serve",
    "timed",
    "ServiceStartError",
    "wilson",
    "aggregate",
    "main",
]

EXIT_OK = 0
EXIT_USAGE = 3
EXIT_IO = 4
EXIT_MISSING_EXTRA = 5
EXIT_SERVICE = 6

CONTROLLERS = ("pd", "bvp", "library")
BVP_COSTS = ("paper", "library")  # the online BVP controller's cost (RunSpec.bvp_cost)
MISMATCH_KINDS = ("none", "mass", "stiffness", "terrain")
DEFAULT_LIBRARY = Path("out/library/default.h5")
DEFAULT_HOPS = 50
DEFAULT_LEVELS = (0.0, 1.0, 2.0, 3.0, 5.0)
DEFAULT_SEEDS = 5
DEFAULT_MISMATCH_LEVEL = 1.0  # noise level of the mismatch runs (the physical σ)
MODEL_MISMATCH = 0.10  # ±fraction of the plant's mass and leg stiffness
TERRAIN_STEPS = (0.01, 0.02)  # m, ± ground height at touchdown
TERRAIN_SEGMENT = 0.3  # m, about the nominal stride (0.4 m/s over a 0.74 s hop)
TERRAIN_SEGMENTS = 400  # enough ground for any run of the study
READY_TIMEOUT = 30.0  # s, for hopper-serve to answer /readyz
SETUP_TIMEOUT = 5.0  # s, of the HTTP client's first request (connection and metadata)
READY_POLL = 0.05  # s
STOP_TIMEOUT = 15.0  # s, after SIGTERM, before SIGKILL
WILSON_Z = 1.959963984540054  # the normal quantile of a two-sided 95 % interval
LOOPBACK = "127.0.0.1"
PLOT_DPI = 120


# --- what a run is --------------------------------------------------------------------


@dataclass(frozen=True)
class Mismatch:
    """A difference between the plant and the controllers' model.

    Attributes
    ----------
    kind : {"none", "mass", "stiffness", "terrain"}
    value : float
        Relative change of the plant's m or k (``mass``, ``stiffness``; e.g. +0.1), or
        the terrain step, m (``terrain``).
    """

    kind: str = "none"
    value: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in MISMATCH_KINDS:
            raise tl.ParameterError("mismatch.kind", self.kind, f"must be one of {MISMATCH_KINDS}")
        if not math.isfinite(self.value) or (
            self.kind in ("mass", "stiffness") and self.value <= -1
        ):
            raise tl.ParameterError("mismatch.value", self.value, "must be finite (and > -1)")

    @property
    def label(self) -> str:
        """E.g. ``mass +10%``, ``terrain ±1 cm``, ``none``."""
        if self.kind == "none":
            return "none"
        if self.kind == "terrain":
            return f"terrain ±{100 * self.value:g} cm"
        return f"{self.kind} {100 * self.value:+g}%"

    def plant(self, params: tl.HopperParams) -> tl.HopperParams:
        """The plant's parameters."""
        if self.kind == "mass":
            return replace(params, m=params.m * (1 + self.value))
        if self.kind == "stiffness":
            return replace(params, k=params.k * (1 + self.value))
        return params

    def terrain(self, seed: int) -> Terrain:
        """The ground of a run with ``seed``."""
        if self.kind != "terrain" or self.value == 0.0:
            return Terrain()
        return Terrain.steps(self.value, TERRAIN_SEGMENT, TERRAIN_SEGMENTS, seed=seed)


def default_mismatches() -> tuple[Mismatch, ...]:
    """Mass and stiffness ±10 %, terrain steps ±1 and ±2 cm."""
    model = [Mismatch(k, s * MODEL_MISMATCH) for k in ("mass", "stiffness") for s in (-1, 1)]
    return (*model, *(Mismatch("terrain", h) for h in TERRAIN_STEPS))


@dataclass(frozen=True)
class RunSpec:
    """One simulation of the study.

    Attributes
    ----------
    controller : {"pd", "bvp", "library"}
    noise_level : float
    seed : int
    hops : int
    mismatch : Mismatch
    source : {"http", "local"}
        The library controller's source.
    url : str or None
        The service's base URL (``source="http"``).
    library : str or None
        The library file (the local source; the library controller's online problem).
    deadline : float
        The library controller's deadline and the HTTP client's timeout, s.
    bvp_cost : {"paper", "library"}
        The online BVP controller's stance cost: the paper's pure jerk (``StanceCost()``),
        or the library's own (its effort weight ρ_u), so that library and BVP solve the
        same problem and their difference is the lookup's alone.
    keep_record : bool
        Return the :class:`trajlib.SimRecord` too (the demo's figures).
    """

    controller: str
    noise_level: float
    seed: int
    hops: int = DEFAULT_HOPS
    mismatch: Mismatch = field(default_factory=Mismatch)
    source: str = "local"
    url: str | None = None
    library: str | None = None
    deadline: float = DEFAULT_DEADLINE
    bvp_cost: str = "paper"
    keep_record: bool = False

    @property
    def condition(self) -> str:
        """``noise L`` with the mismatch's label where there is one."""
        base = f"noise {self.noise_level:g}"
        return base if self.mismatch.kind == "none" else f"{self.mismatch.label}, {base}"


@dataclass
class RunResult:
    """What one run gives back.

    Attributes
    ----------
    row : dict
        Flat numbers (one CSV row).
    summary : dict
        :func:`trajlib.sim.summarize` of the record, with the controller's totals.
    extras : dict
        Per phase change: torque jumps (N·m) and hook times (s); the library
        controller's plan log.
    record : SimRecord or None
    """

    row: dict
    summary: dict
    extras: dict
    record: object = None


@cache
def cached_library(path: str) -> tuple[tl.StanceLibrary, tl.StanceLookup]:
    """The library at ``path`` and its lookup, read once per process."""
    lib = tl.read_library(path)
    return lib, tl.StanceLookup(lib)


def _library_controller(spec: RunSpec, stack: contextlib.ExitStack) -> LibraryController:
    lib, lookup = cached_library(spec.library)
    cfg = LibraryControllerConfig.from_library(lib, deadline=spec.deadline)
    gait = tl.GaitTarget(dx=lib.constants["gait_dx"], apex=lib.constants["gait_apex"])
    if spec.source == "local":
        return LibraryController(lookup, lib.params, gait, cfg)
    return LibraryController(
        service_client(spec.url, spec.deadline, stack),
        lib.params,
        gait,
        cfg,
        source_errors=source_errors(),
    )


def _bvp_controller(spec: RunSpec, nominal: tl.HopperParams) -> BVPController:
    if spec.bvp_cost == "paper":
        return BVPController(nominal)
    if spec.bvp_cost != "library" or spec.library is None:
        raise ValueError(f"bvp_cost {spec.bvp_cost!r} needs one of {BVP_COSTS} and a library")
    return BVPController(nominal, config=library_bvp_config(cached_library(spec.library)[0]))


def library_bvp_config(lib: tl.StanceLibrary) -> BVPControllerConfig:
    """The online BVP controller's options for ``lib``'s own problem.

    Its convention, cost and solver options: the problem the library controller's online
    fallback solves (:meth:`LibraryControllerConfig.from_library`).
    """
    own = LibraryControllerConfig.from_library(lib)
    return BVPControllerConfig(convention=own.convention, cost=own.cost, solver=own.solver)


def source_errors() -> dict:
    """The HTTP client's exceptions and the fallback cause each counts as (subclasses first)."""
    from client.http import ServiceError, ServiceTimeout, ServiceUnreachable

    return {
        ServiceUnreachable: "unreachable",
        ServiceTimeout: "deadline",
        ServiceError: "source_error",
    }


def service_client(url: str, deadline: float, stack: contextlib.ExitStack, transport=None):
    """A ``ServiceLookup`` whose requests time out after ``deadline`` s, metadata fetched.

    The library's metadata (GET /v1/library, ~10 kB, and the connection set-up) is
    fetched under :data:`SETUP_TIMEOUT`; only then is the timeout cut to the deadline.
    ``transport`` is the client's (default its own, see ``ServiceLookup``).
    """
    from client.http import ServiceLookup

    # no retries: a retry waits longer than the deadline; the controller falls back instead
    client = stack.enter_context(
        ServiceLookup(url, timeout=SETUP_TIMEOUT, retries=0, transport=transport)
    )
    client.library_info()
    client.timeout = deadline
    return client


def timed(hook, times: list):
    """``hook`` wrapped to append its wall time per call (s) to ``times``."""

    def run(obs):
        t0 = time.perf_counter()
        out = hook(obs)
        times.append(time.perf_counter() - t0)
        return out

    return run


def _get(d, *path, default=math.nan):
    for key in path:
        if not isinstance(d, dict) or key not in d:
            return default
        d = d[key]
    return d


def run_one(spec: RunSpec) -> RunResult:
    """Simulate one :class:`RunSpec` and measure it (runs in a worker process)."""
    nominal = tl.HopperParams()
    with contextlib.ExitStack() as stack:
        if spec.controller == "library":
            ctl = _library_controller(spec, stack)
        elif spec.controller == "bvp":
            ctl = _bvp_controller(spec, nominal)
        else:
            ctl = PDController(nominal)
        times = {"touchdown": [], "liftoff": []}
        ctl.on_touchdown = timed(ctl.on_touchdown, times["touchdown"])
        ctl.on_liftoff = timed(ctl.on_liftoff, times["liftoff"])
        config = SimConfig(hops=spec.hops, terrain=spec.mismatch.terrain(spec.seed))
        noise = NoiseModel().scaled(spec.noise_level)
        rec = simulate(ctl, spec.mismatch.plant(nominal), config, noise, spec.seed)
    s = summarize(rec)
    # the start (a liftoff hook call before any contact) is no phase change
    times["liftoff"] = times["liftoff"][1:]
    meta = rec.meta["controller"]
    row = {
        "controller": spec.controller,
        "condition": spec.condition,
        "noise_level": spec.noise_level,
        "mismatch": spec.mismatch.kind,
        "mismatch_value": spec.mismatch.value,
        "seed": spec.seed,
        "hops_target": spec.hops,
        "hops": rec.hops,
        "success": int(rec.failure is None and rec.hops >= spec.hops),
        "failure": "" if rec.failure is None else rec.failure["reason"],
        "wall_time_s": rec.meta["wall_time"],
        "paper_jerk_td_max": _get(s, "paper_jerk", "touchdown", "max"),
        "paper_jerk_lo_max": _get(s, "paper_jerk", "liftoff", "max"),
        "dgamma_jump_td_max": _get(s, "jumps", "touchdown", "dgamma", "max_abs"),
        "tau_jump_td_max": _get(s, "jumps", "touchdown", "tau", "max_abs"),
        "tau_jump_lo_max": _get(s, "jumps", "liftoff", "tau", "max_abs"),
        "jerk_rms": _get(s, "jerk", "all", "rms"),
        "jerk_peak": _get(s, "jerk", "all", "peak"),
        "peak_tau": max(_get(s, "effort", c, "tau", "peak") for c in ("stance", "flight")),
        "peak_F": _get(s, "effort", "stance", "F", "peak"),
        "td_angle_error_max": _get(s, "tracking", "touchdown_angle_error", "max_abs"),
        "apex_height_error_max": _get(s, "tracking", "apex_height_error", "max_abs_settled"),
        "apex_speed_error_max": _get(s, "tracking", "apex_speed_error", "max_abs_settled"),
        "max_abs_psi": _get(s, "tracking", "max_abs_psi"),
        "tau_saturated_steps": _get(s, "actuation", "tau_saturated"),
        "time_td_median_s": float(np.median(times["touchdown"]))
        if times["touchdown"]
        else math.nan,
        "time_lo_median_s": float(np.median(times["liftoff"])) if times["liftoff"] else math.nan,
    }
    log = []
    if spec.controller == "library":
        src = [x for x in ctl.solves if x["kind"] == "stance"]
        lib_times = [x["source_time"] for x in src if x["source"] == "library"]
        row["query_median_s"] = float(np.median(lib_times)) if lib_times else math.nan
        row |= {f"plans_{k}": v for k, v in meta["plan_sources"].items()}
        row |= {f"fallback_{k}": v for k, v in meta["fallbacks"].items()}
        log = [
            {k: x[k] for k in ("source", "cause", "source_time", "point", "liftoff_shift")}
            for x in src
        ]
    extras = {
        "tau_jumps_td": _get(s, "jumps", "touchdown", "tau", "values", default=[]),
        "tau_jumps_lo": _get(s, "jumps", "liftoff", "tau", "values", default=[]),
        "times_td": times["touchdown"],
        "times_lo": times["liftoff"],
        "library_log": log,
    }
    return RunResult(row, s, extras, rec if spec.keep_record else None)


# --- running many ---------------------------------------------------------------------


def _default_sigterm() -> None:
    # a forked worker inherits exit_on_sigterm's handler, whose SystemExit the pool would
    # catch as a task's result, and keep working: a worker dies on SIGTERM
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def run_all(
    specs: Sequence[RunSpec],
    *,
    workers: int = 1,
    scheduler: str | None = None,
    progress: bool = False,
) -> list[tuple[RunSpec, RunResult]]:
    """Run every spec on a process pool or a Dask scheduler; results in ``specs`` order."""
    stream = map_unordered(
        run_one, specs, workers=workers, scheduler=scheduler, initializer=_default_sigterm
    )
    bar = progress_bar(len(specs), enabled=progress, unit="run", desc="simulations")
    done = {}
    try:
        for spec, result in stream:
            done[id(spec)] = result
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return [(s, done[id(s)]) for s in specs]


# --- the service ----------------------------------------------------------------------


class ServiceStartError(RuntimeError):
    """``hopper-serve`` exited, or did not answer /readyz in time."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def _serve_command(library: Path, port: int) -> list[str]:
    exe = Path(sys.executable).with_name("hopper-serve")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "server.cli"]
    return [*cmd, str(library), "--host", LOOPBACK, "--port", str(port)]


def stop_service(proc: subprocess.Popen, timeout: float = STOP_TIMEOUT) -> int:
    """SIGTERM, wait up to ``timeout`` s, then SIGKILL; returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
    return proc.wait()


@contextlib.contextmanager
def serve(library: Path, ready_timeout: float = READY_TIMEOUT):
    """Run ``hopper-serve LIBRARY`` on a free loopback port until the block ends.

    Yields ``(url, process)`` once /readyz answers 200. The service is stopped on leaving
    the block, also on an exception (SIGTERM, then SIGKILL after :data:`STOP_TIMEOUT`).

    Raises
    ------
    ServiceStartError
    """
    import httpx

    port = _free_port()
    url = f"http://{LOOPBACK}:{port}"
    proc = subprocess.Popen(
        _serve_command(library, port), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        deadline = time.monotonic() + ready_timeout
        while True:
            if proc.poll() is not None:
                err = proc.stderr.read().decode(errors="replace").strip().splitlines()
                raise ServiceStartError(
                    f"hopper-serve exited with {proc.returncode}: {err[-1] if err else ''}"
                )
            try:
                if httpx.get(f"{url}/readyz", timeout=READY_POLL * 10).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise ServiceStartError(f"{url} did not answer /readyz within {ready_timeout} s")
            time.sleep(READY_POLL)
        yield url, proc
    finally:
        stop_service(proc)
        if proc.stderr is not None:
            proc.stderr.close()


def exit_on_sigterm() -> None:
    """Turn SIGTERM into ``SystemExit(143)``, so that ``finally`` blocks (the service's
    stop, the pool's shutdown) run when the job itself is terminated."""

    def handler(signum, frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)


# --- statistics -----------------------------------------------------------------------


def wilson(successes: int, n: int, z: float = WILSON_Z) -> tuple[float, float, float]:
    """Success rate and its Wilson score interval [1].

    Returns
    -------
    (rate, low, high)
        NaNs for n = 0.

    References
    ----------
    .. [1] E. B. Wilson, "Probable inference, the law of succession, and statistical
       inference", J. Am. Stat. Assoc. 22 (1927) 209–212.
    """
    if n == 0:
        return math.nan, math.nan, math.nan
    p = successes / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    # The interval holds p: at 0/n and n/n round-off can put an end on the wrong side of
    # it (10/10: high = 1 - 1e-16; 0/3: low = 1e-17), a negative error bar in the plots.
    return p, max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))


SPREAD_METRICS = (
    "paper_jerk_td_max",
    "paper_jerk_lo_max",
    "dgamma_jump_td_max",
    "tau_jump_td_max",
    "tau_jump_lo_max",
    "jerk_rms",
    "peak_tau",
    "peak_F",
    "td_angle_error_max",
    "apex_height_error_max",
    "apex_speed_error_max",
    "max_abs_psi",
    "time_td_median_s",
    "time_lo_median_s",
    "query_median_s",
)


def _spread(values) -> dict:
    v = np.asarray([x for x in values if isinstance(x, int | float) and math.isfinite(x)])
    if not v.size:
        return {"n": 0}
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {
        "n": int(v.size),
        "median": float(med),
        "q1": float(q1),
        "q3": float(q3),
        "min": float(v.min()),
        "max": float(v.max()),
    }


def aggregate(rows: Sequence[dict]) -> list[dict]:
    """Per controller and condition: success rates with Wilson intervals, metric spreads."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["controller"], r["condition"])].append(r)
    out = []
    for (controller, condition), rs in groups.items():
        runs, ok = len(rs), sum(r["success"] for r in rs)
        hops_target = sum(r["hops_target"] for r in rs)
        hops = sum(min(r["hops"], r["hops_target"]) for r in rs)
        rate, lo, hi = wilson(ok, runs)
        hrate, hlo, hhi = wilson(hops, hops_target)
        failures = defaultdict(int)
        for r in rs:
            if r["failure"]:
                failures[r["failure"]] += 1
        entry = {
            "controller": controller,
            "condition": condition,
            "noise_level": rs[0]["noise_level"],
            "mismatch": rs[0]["mismatch"],
            "mismatch_value": rs[0]["mismatch_value"],
            "runs": runs,
            "successes": ok,
            "success_rate": rate,
            "success_ci95": [lo, hi],
            "hops_target": hops_target,
            "hops_completed": hops,
            "hop_rate": hrate,
            "hop_rate_ci95": [hlo, hhi],
            "failures": dict(failures),
            "metrics": {m: _spread(r.get(m, math.nan) for r in rs) for m in SPREAD_METRICS},
        }
        fb = [k for k in rs[0] if k.startswith(("fallback_", "plans_"))]
        entry["counts"] = {k: int(sum(r.get(k, 0) for r in rs)) for k in fb}
        out.append(entry)
    return out


# --- output -----------------------------------------------------------------------------


def write_csv(path: Path, rows: Sequence[dict]) -> None:
    """Every run, one row each (the union of the columns; blank where a run has none)."""
    columns = list(dict.fromkeys(k for r in rows for k in r))
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, restval="")
        w.writeheader()
        w.writerows(rows)


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed: pip install 'hopper-trajlib[plot]' for plots")
        return None
    return plt


def plot_study(out: Path, groups: Sequence[dict], results) -> list[Path]:
    """The four figures of the module docstring; returns the files written."""
    plt = _plt()
    if plt is None:
        return []
    files = []
    controllers = [c for c in CONTROLLERS if any(g["controller"] == c for g in groups)]

    def errorbars(ax, xs, gs, label, offset):
        rate = np.array([g["success_rate"] for g in gs])
        lo = rate - np.array([g["success_ci95"][0] for g in gs])
        hi = np.array([g["success_ci95"][1] for g in gs]) - rate
        ax.errorbar(
            np.asarray(xs) + offset, rate, yerr=[lo, hi], marker="o", capsize=3, label=label
        )

    def save_success(fig, ax, what: str, path: Path) -> Path:
        ax.set_ylabel("success rate (Wilson 95 %)")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        ax.legend()
        ax.set_title(f"Runs with no failure, {what}")
        fig.tight_layout()
        fig.savefig(path, dpi=PLOT_DPI)
        plt.close(fig)
        return path

    fig, ax = plt.subplots(figsize=(7, 4))
    for i, c in enumerate(controllers):
        gs = sorted(
            (g for g in groups if g["controller"] == c and g["mismatch"] == "none"),
            key=lambda g: g["noise_level"],
        )
        if gs:
            errorbars(ax, [g["noise_level"] for g in gs], gs, c, 0.05 * (i - 1))
    ax.set_xlabel("noise level (multiple of the physical σ)")
    files.append(save_success(fig, ax, "by noise level", out / "success_vs_noise.png"))

    labels = list(dict.fromkeys(g["condition"] for g in groups if g["mismatch"] != "none"))
    if labels:
        fig, ax = plt.subplots(figsize=(9, 4))
        for i, c in enumerate(controllers):
            gs = [
                next((g for g in groups if g["controller"] == c and g["condition"] == lab), None)
                for lab in labels
            ]
            xs = [j for j, g in enumerate(gs) if g is not None]
            errorbars(ax, xs, [g for g in gs if g is not None], c, 0.12 * (i - 1))
        ax.set_xticks(range(len(labels)), labels, rotation=20, ha="right", fontsize=8)
        path = out / "success_vs_mismatch.png"
        files.append(save_success(fig, ax, "under model mismatch", path))

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, key, title in zip(
        axes, ("tau_jumps_td", "tau_jumps_lo"), ("touchdown", "liftoff"), strict=True
    ):
        jumps = {
            c: np.abs([v for s, r in results if s.controller == c for v in r.extras[key]])
            for c in controllers
        }
        shown = [c for c in controllers if jumps[c].size]  # a log axis needs data
        if shown:
            ax.boxplot([np.maximum(jumps[c], 1e-12) for c in shown], whis=(0, 100))
            ax.set_xticks(range(1, len(shown) + 1), shown)
            ax.set_yscale("log")
        else:
            ax.text(0.5, 0.5, "no phase change in any run", ha="center", transform=ax.transAxes)
        ax.set_title(f"|Δτ| at {title} (every phase change)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("hip-torque jump |Δτ| (N·m)")
    fig.tight_layout()
    files.append(out / "torque_jumps.png")
    fig.savefig(files[-1], dpi=PLOT_DPI)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    data, names = [], []
    for c in controllers:
        for key, label in (("times_td", "TD"), ("times_lo", "LO")):
            v = [t for s, r in results if s.controller == c for t in r.extras[key]]
            if v:
                data.append(np.asarray(v) * 1e3)
                names.append(f"{c} {label}")
    if data:
        ax.boxplot(data, whis=(0, 100))
        ax.set_xticks(range(1, len(names) + 1), names, fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("time per phase change (ms)")
    ax.set_title("Controller hook time at each touchdown (TD) and liftoff (LO)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    files.append(out / "phase_change_time.png")
    fig.savefig(files[-1], dpi=PLOT_DPI)
    plt.close(fig)
    return files


# --- CLI --------------------------------------------------------------------------------


class UsageError(Exception):
    """A bad command-line argument (printed on one line, exit 3)."""


class OneLineParser(argparse.ArgumentParser):
    """argparse, but an error raises :class:`UsageError` instead of printing usage and exiting 2."""

    def error(self, message: str):
        raise UsageError(message)


def _number_list(text: str, kind=float) -> tuple:
    try:
        values = tuple(kind(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a comma-separated list, got {text!r}") from None
    if not values or not all(math.isfinite(v) and v >= 0 for v in values):
        raise argparse.ArgumentTypeError(f"must be finite numbers >= 0, got {text!r}")
    return values


def number_arg(kind: type, minimum: float, strict: bool = False):
    """argparse type: a finite ``kind`` (int or float) >= ``minimum`` (> with ``strict``)."""
    what = f"{'an integer' if kind is int else 'a number'} {'>' if strict else '>='} {minimum:g}"
    if kind is int and minimum == 0 and not strict:
        what = "a non-negative integer"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if not math.isfinite(value) or value < minimum or (strict and value == minimum):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    return parse


_positive_int = number_arg(int, 1)
_nonneg_int = number_arg(int, 0)
_positive_float = number_arg(float, 0.0, strict=True)


def _controllers(text: str) -> tuple[str, ...]:
    names = tuple(dict.fromkeys(n.strip() for n in text.split(",")))
    bad = [n for n in names if n not in CONTROLLERS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"must be among {','.join(CONTROLLERS)}, got {text!r}")
    return names


def _parser() -> OneLineParser:
    p = OneLineParser(prog="hopper-study", description=__doc__.split("\n")[0])
    p.add_argument("--controllers", type=_controllers, default=CONTROLLERS, help="pd,bvp,library")
    p.add_argument("--levels", type=_number_list, default=DEFAULT_LEVELS, help="noise levels")
    p.add_argument("--seeds", type=_positive_int, default=DEFAULT_SEEDS, help="seeds per level")
    p.add_argument("--seed-start", type=_nonneg_int, default=0, help="first seed")
    p.add_argument("--hops", type=_positive_int, default=DEFAULT_HOPS, help="hops per run")
    p.add_argument(
        "--mismatch-level",
        type=float,
        default=DEFAULT_MISMATCH_LEVEL,
        help="noise level of the mismatch runs",
    )
    p.add_argument(
        "--mismatch-seeds",
        type=_nonneg_int,
        default=None,
        help="seeds per mismatch (default --seeds; 0: no mismatch runs)",
    )
    p.add_argument("--no-mismatch", action="store_true", help="no mismatch runs")
    p.add_argument("--library", type=Path, default=DEFAULT_LIBRARY, help="stance library file")
    p.add_argument(
        "--source",
        choices=("http", "local"),
        default="http",
        help="the library controller's source (default http: a hopper-serve)",
    )
    p.add_argument(
        "--deadline",
        type=_positive_float,
        default=DEFAULT_DEADLINE,
        help="library controller deadline and HTTP timeout, s",
    )
    p.add_argument(
        "--bvp-cost",
        choices=BVP_COSTS,
        default="paper",
        help="the online BVP controller's cost: the paper's pure jerk, or the library's",
    )
    p.add_argument("--workers", "-j", type=int, default=os.cpu_count() or 1, help="local processes")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask distributed scheduler address")
    p.add_argument("--out", type=Path, default=Path("out/study"), help="output directory")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-plots", action="store_true")
    return p


def plan_runs(args, url: str | None) -> list[RunSpec]:
    """Every run of the study: per controller in ``--controllers`` order, the noise levels
    then the mismatches."""
    seeds = range(args.seed_start, args.seed_start + args.seeds)
    n_mm = (
        0
        if args.no_mismatch
        else (args.seeds if args.mismatch_seeds is None else args.mismatch_seeds)
    )
    mm_seeds = range(args.seed_start, args.seed_start + n_mm)
    common = {
        "hops": args.hops,
        "source": args.source,
        "url": url,
        "library": str(args.library),
        "deadline": args.deadline,
        "bvp_cost": args.bvp_cost,
    }
    specs = []
    for c in args.controllers:
        specs += [RunSpec(c, lvl, s, **common) for lvl in args.levels for s in seeds]
        specs += [
            RunSpec(c, args.mismatch_level, s, mismatch=m, **common)
            for m in default_mismatches()
            for s in mm_seeds
        ]
    return specs


def _check(args) -> None:
    check_workers(args.workers)
    if args.scheduler is not None:
        check_scheduler_address(args.scheduler)
        if args.source == "http" and "library" in args.controllers:
            raise OptionError(
                "`--scheduler` needs `--source local`: remote workers cannot reach the "
                "service on this machine's loopback."
            )
    if not math.isfinite(args.mismatch_level) or args.mismatch_level < 0:
        raise OptionError(
            f"`--mismatch-level` must be a number >= 0, but got {args.mismatch_level}."
        )
    if "library" in args.controllers and not args.library.is_file():
        raise OptionError(
            f"`--library` {str(args.library)!r} is not a file; build it with "
            "`hopper-library build default --out out/library/default.h5` (or `make demo`)."
        )


def _print_table(groups: Sequence[dict]) -> None:
    head = (
        f"{'controller':<10} {'condition':<28} {'runs':>5} {'success (95% CI)':>22} "
        f"{'hops (95% CI)':>26} {'TD ms':>7} failures"
    )
    print(head)
    for g in sorted(
        groups, key=lambda g: (g["mismatch"] != "none", g["condition"], g["controller"])
    ):
        lo, hi = g["success_ci95"]
        hlo, hhi = g["hop_rate_ci95"]
        td = g["metrics"]["time_td_median_s"].get("median", math.nan) * 1e3
        print(
            f"{g['controller']:<10} {g['condition']:<28} {g['runs']:>5} "
            f"{g['success_rate']:>7.3f} [{lo:.3f}, {hi:.3f}]  "
            f"{g['hops_completed']:>5}/{g['hops_target']:<5} [{hlo:.3f}, {hhi:.3f}] {td:>7.2f} "
            f"{dict(g['failures']) or ''}"
        )


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``hopper-study``; returns the exit code."""
    t_start = time.perf_counter()
    try:
        args = _parser().parse_args(argv)
        _check(args)
    except (UsageError, OptionError) as exc:
        print(f"hopper-study: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_USAGE
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        if "library" in args.controllers:
            cached_library(str(args.library))  # a damaged library fails here, before any run
    except OSError as exc:
        print(f"hopper-study: cannot write the output in {args.out}: {exc}", file=sys.stderr)
        return EXIT_IO
    except tl.LibraryError as exc:
        print(
            f"hopper-study: cannot read {args.library}: {' '.join(str(exc).split())}",
            file=sys.stderr,
        )
        return EXIT_IO
    progress = not args.no_progress
    exit_on_sigterm()
    try:
        with contextlib.ExitStack() as stack:
            url = None
            if "library" in args.controllers and args.source == "http":
                url, _ = stack.enter_context(serve(args.library))
            specs = plan_runs(args, url)
            print(f"hopper-study: {len(specs)} runs of {args.hops} hops", file=sys.stderr)
            results = run_all(
                specs, workers=args.workers, scheduler=args.scheduler, progress=progress
            )
    except ServiceStartError as exc:
        print(f"hopper-study: the service did not start: {exc}", file=sys.stderr)
        return EXIT_SERVICE
    except MissingExtraError as exc:
        print(f"hopper-study: {exc}", file=sys.stderr)
        return EXIT_MISSING_EXTRA
    rows = [r.row for _, r in results]
    groups = aggregate(rows)
    wall = time.perf_counter() - t_start
    report = {
        "command": "hopper-study " + " ".join(sys.argv[1:] if argv is None else argv),
        "wall_time_s": wall,
        "workers": args.workers,
        "cpu_count": os.cpu_count(),
        "groups": groups,
        "runs": [asdict(s) | {"extras": r.extras} for s, r in results],
    }
    try:
        write_csv(args.out / "runs.csv", rows)
        (args.out / "study.json").write_text(json.dumps(report, indent=1, default=float))
        figures = [] if args.no_plots else plot_study(args.out, groups, results)
    except OSError as exc:
        print(f"hopper-study: cannot write the output in {args.out}: {exc}", file=sys.stderr)
        return EXIT_IO
    _print_table(groups)
    print(
        f"wall time {wall:.1f} s; wrote {args.out / 'runs.csv'}, {args.out / 'study.json'}"
        + "".join(f", {f}" for f in figures)
    )
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
