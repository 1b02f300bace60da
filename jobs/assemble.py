"""The single writer's side: shard results → :class:`StanceLibrary`, with the held-out check.

Held-out error norm, per channel of :data:`trajlib.library.ERROR_CHANNELS`: the max over
the library's normalised-time samples of |interpolated − direct| in physical units (the
k-th derivative is d^k/ds^k over T^k, each with its own T), and |ΔT| for the duration.
Per cell, the estimate is the spec's safety factor times the largest error observed at the
cell's held-out points (its midpoint and any random points in it).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from trajlib import (
    ERROR_CHANNELS,
    RECORD_FIELDS,
    Axis,
    HeldOut,
    SolveStatus,
    StanceLibrary,
    StanceLookup,
    Trajectory,
    TrajlibError,
    default_rho_t,
    entry_trajectory,
    solve_constrained,
    solve_stance,
)

from .grid import GridSpec
from .shards import GRID, ShardTask, heldout_points
from .solve import constrained_options, empty_result

__all__ = [
    "assemble_grid",
    "heldout_check",
    "build_library_object",
    "channel_errors",
    "FreshPointCheck",
    "check_fresh_points",
    "DEFAULT_FRESH_SEED",
]

DEFAULT_FRESH_SEED = 12345  # seed of check_fresh_points' random points

_TRAJ_CHANNELS = tuple(c for c in ERROR_CHANNELS if c != "T")


def assemble_grid(spec: GridSpec, results: list[tuple[ShardTask, dict]]) -> StanceLibrary:
    """Scatter grid-shard results into a library (without the held-out check).

    Raises
    ------
    ValueError
        If a grid point is missing or duplicated.
    """
    G = spec.shape
    n = int(np.prod(G))
    N = spec.time_samples
    records = empty_result(n, N)
    flat, psi = records.pop("flat"), records.pop("psi")
    seen = np.zeros(n, dtype=np.int64)
    for task, res in results:
        if task.kind != GRID:
            continue
        ids = task.ids
        seen[ids] += 1
        for name in RECORD_FIELDS:
            records[name][ids] = res[name]
        flat[ids], psi[ids] = res["flat"], res["psi"]
    if np.any(seen != 1):
        bad = np.flatnonzero(seen != 1)
        raise ValueError(
            f"grid points {bad[:10].tolist()} have {seen[bad[:10]].tolist()} results, "
            "not exactly one each."
        )
    conv = records["status"] == SolveStatus.CONVERGED
    duration = np.where(conv, records["duration"], np.nan)
    flat[~conv], psi[~conv] = np.nan, np.nan
    return StanceLibrary(
        axes=tuple(Axis(a.name, np.asarray(a.values), a.units, a.description) for a in spec.axes),
        s=np.linspace(0.0, 1.0, N),
        flat=flat.reshape(G + (2, 4, N)),
        psi=psi.reshape(G + (3, N)),
        duration=duration.reshape(G),
        records={k: v.reshape(G) for k, v in records.items()},
        params=spec.params,
        cost=_cost_dict(spec),
        convention=spec.convention,
        constants=spec.constants_dict,
        grid_spec=spec.to_dict(),
    )


def _cost_dict(spec: GridSpec) -> dict:
    """The cost weights, plus the time cost in force (what StanceProblem.rho_t resolves to)."""
    d = spec.to_dict()["cost"]
    free = "T" not in spec.axis_names and "T" not in spec.constants_dict
    if not free:
        rho_t = 0.0
    elif spec.cost.rho_t is None:
        rho_t = default_rho_t(spec.params, spec.cost)
    else:
        rho_t = spec.cost.rho_t
    d["rho_t_effective"], d["free_time"] = float(rho_t), free
    return d


def channel_errors(a: Trajectory, b: Trajectory, s: np.ndarray) -> np.ndarray:
    """Per-channel max over normalised time ``s`` of |a − b|, then |ΔT|; (len(ERROR_CHANNELS),)."""
    ea = a.evaluate(s * a.duration, _TRAJ_CHANNELS)
    eb = b.evaluate(s * b.duration, _TRAJ_CHANNELS)
    errs = [float(np.max(np.abs(ea[c] - eb[c]))) for c in _TRAJ_CHANNELS]
    return np.array(errs + [abs(a.duration - b.duration)])


def heldout_check(
    spec: GridSpec, lib: StanceLibrary, results: list[tuple[ShardTask, dict]]
) -> HeldOut:
    """Compare interpolation against the direct held-out solves; per-cell error estimates."""
    points, kind, cell = heldout_points(spec)
    m, C = points.shape[0], len(ERROR_CHANNELS)
    blank = empty_result(m, spec.time_samples)
    status, solve_time, duration = blank["status"], blank["solve_time"], blank["duration"]
    flat, psi = blank["flat"], blank["psi"]
    for task, res in results:
        if task.kind == GRID:
            continue
        status[task.ids], solve_time[task.ids] = res["status"], res["solve_time"]
        flat[task.ids], psi[task.ids], duration[task.ids] = res["flat"], res["psi"], res["duration"]
    look = StanceLookup(lib)
    error = np.full((m, C), np.nan)
    usable = (
        (status == SolveStatus.CONVERGED) & look.cell_ok[tuple(cell.T)] if m else np.zeros(0, bool)
    )
    idx = np.flatnonzero(usable)
    if idx.size:
        interp = look.trajectories(points[idx])
        for j, i in enumerate(idx):
            dpsi0 = spec.inputs(points[i])["dpsi0"]
            direct = entry_trajectory(lib.s, flat[i], psi[i], float(duration[i]), lib.params, dpsi0)
            error[i] = channel_errors(interp[j], direct, lib.s)
    cshape = tuple(n - 1 for n in lib.shape)
    cell_error = np.full(cshape + (C,), np.nan)
    flat_cell = np.ravel_multi_index(tuple(cell.T), cshape) if m else np.zeros(0, np.int64)
    est = cell_error.reshape(-1, C)
    for i in idx:
        c = flat_cell[i]
        est[c] = np.fmax(est[c], error[i])
    est *= spec.heldout.safety_factor
    return HeldOut(
        points=points,
        kind=kind,
        cell=cell.astype(np.int32),
        status=status,
        solve_time=solve_time,
        error=error,
        cell_error=est.reshape(cshape + (C,)),
        safety_factor=spec.heldout.safety_factor,
        seed=spec.heldout.seed,
    )


def build_library_object(spec: GridSpec, results: list[tuple[ShardTask, dict]]) -> StanceLibrary:
    """The complete library of a spec from all its shard results."""
    lib = assemble_grid(spec, results)
    return replace(lib, heldout=heldout_check(spec, lib, results))


@dataclass(frozen=True)
class FreshPointCheck:
    """Outcome of :func:`check_fresh_points`.

    Attributes
    ----------
    tested : int
        Points whose direct solve converged in a cell the library answers (for a
        constrained library, the constrained solve, as in the build).
    covered : int
        Of those, points where every channel's error is within the cell's estimate.
    skipped : int
        Points not tested (direct solve failed, or an unconverged or unestimated cell).
    ratios : ndarray, shape (tested,)
        Per tested point, the largest error / estimate ratio over the channels.
    """

    tested: int
    covered: int
    skipped: int
    ratios: np.ndarray

    @property
    def max_ratio(self) -> float:
        return float(self.ratios.max()) if self.ratios.size else float("nan")


def check_fresh_points(
    spec: GridSpec, lib: StanceLibrary, n: int, seed: int = DEFAULT_FRESH_SEED
) -> FreshPointCheck:
    """Solve ``n`` fresh uniformly random points directly and compare with the lookup.

    An independent check of the held-out estimate: the points come from
    ``numpy.random.default_rng(seed)``, not from the build's held-out seed. Each point is
    solved as the build solves an entry (:func:`jobs.solve.solve_shard`): with the path
    limits if ``spec.constrained``, warm-started from the free optimum. ``spec`` may
    list its axes in another order than ``lib`` (as :func:`jobs.grid.parse_spec` of the
    stored, key-sorted ``grid_spec`` does).
    """
    from .solve import samples_of  # the worker's sampling, so both sides match exactly

    if sorted(spec.axis_names) != sorted(lib.axis_names):
        raise ValueError(f"spec axes {spec.axis_names} are not the library's {lib.axis_names}.")
    order = np.array([lib.axis_names.index(n) for n in spec.axis_names])
    look = StanceLookup(lib)
    rng = np.random.default_rng(seed)
    lo = np.array([a.values[0] for a in lib.axes])
    hi = np.array([a.values[-1] for a in lib.axes])
    s = lib.s
    ratios, covered, skipped = [], 0, 0
    for x in lo + (hi - lo) * rng.random((n, lo.size)):
        cell, _ = look.locate(x)
        est = np.array([np.nan if v is None else v for v in look.error_estimate(x)[0].values()])
        try:
            # The stored grid spec is JSON with sorted keys: match the axes by name.
            problem = spec.problem(x[order])
        except TrajlibError:  # not a valid problem at this point: nothing to compare
            skipped += 1
            continue
        sol = solve_stance(problem, spec.solver)
        plan, duration, ok = sol.trajectory, sol.duration, sol.success
        if ok and spec.constrained:  # a constrained library holds the constrained plans
            c = solve_constrained(problem, constrained_options(spec), warm_start=sol)
            plan, duration, ok = c.trajectory, c.duration, c.success
        if not (ok and look.cell_ok[tuple(cell[0])] and np.all(np.isfinite(est))):
            skipped += 1
            continue
        flat, psi = samples_of(plan, s, problem.dpsi0)
        direct = entry_trajectory(s, flat, psi, duration, lib.params, problem.dpsi0)
        err = channel_errors(look.trajectories(x)[0], direct, s)
        ratios.append(float(np.max(err / est)))
        covered += bool(np.all(err <= est))
    return FreshPointCheck(len(ratios), covered, skipped, np.array(ratios))
