"""The worker: solve one shard with continuation. A pure function of (spec, task).

Runs in a worker process (local pool or Dask) and returns arrays; it never writes files,
so a task that runs twice is harmless. Every point becomes a record: a solve that raises
or runs past its wall-clock limit is a failed entry with its status and message, and its
samples are NaN.
"""

from __future__ import annotations

import time

import numpy as np

from trajlib import (
    BRANCH_CODES,
    CONSTRAINED_CODES,
    FLAT_ORDERS,
    MARGIN_NAMES,
    MESSAGE_BYTES,
    METHOD_CODES,
    SEED_CODES,
    ConstrainedOptions,
    ConstrainedOutcome,
    SolveStatus,
    Trajectory,
    empty_records,
    entry_trajectory,
    feasibility,
    phase_inputs,
    psi_drift,
    solve_constrained,
    solve_stance,
)

from .grid import GridSpec
from .shards import ShardTask

__all__ = ["solve_shard", "samples_of", "empty_result", "constrained_options"]


def empty_result(n: int, n_samples: int) -> dict[str, np.ndarray]:
    """Result arrays of a shard of ``n`` points, initialised as failed entries.

    The record fields come from :func:`trajlib.empty_records`; ``flat`` and ``psi`` are
    the shard's samples.
    """
    out = empty_records((n,))
    out["flat"] = np.full((n, 2, FLAT_ORDERS, n_samples), np.nan)
    out["psi"] = np.full((n, 3, n_samples), np.nan)
    return out


def samples_of(traj: Trajectory, s: np.ndarray, dpsi0: float) -> tuple[np.ndarray, np.ndarray]:
    """Library samples of a trajectory at normalised times ``s``.

    Returns
    -------
    flat : ndarray, shape (2, 4, N)
        d^k/ds^k of [l, γ], k = 0..3.
    psi : ndarray, shape (3, N)
        ψ − ψ0 − ψ̇0·T·s, dψ/ds − ψ̇0·T, d²ψ/ds² (rad), with ψ̈ = −(m/I_b)·u2.
    """
    T, p = traj.duration, traj.params
    flat = traj.backend.flat(s)
    att = traj.backend.attitude(s)
    d = flat / T ** np.arange(FLAT_ORDERS)[None, :, None]
    Y = np.concatenate([d[:, 0], d[:, 1], d[:, 2]])
    _, u2 = phase_inputs("stance", Y, p)
    psi = np.stack([att[0], att[1], -p.m / p.I_b * u2 * T**2]) - psi_drift(s, T, dpsi0)
    return flat, psi


def _message(text: str) -> bytes:
    return str(text).encode("ascii", "replace")[:MESSAGE_BYTES]


def constrained_options(spec: GridSpec) -> ConstrainedOptions:
    """Options of a constrained entry's solve: the spec's time limit, its solver for the seed."""
    return ConstrainedOptions(time_limit=spec.solver.time_limit, warm=spec.solver)


def _constrain(spec: GridSpec, problem, sol, out: dict, i: int):
    """The constrained plan of a converged unconstrained solve; records its outcome.

    Returns (status, message, trajectory, duration, cost): the constrained plan where it
    converged, else a failed status (infeasible or failed) with the solver's message.
    """
    c = solve_constrained(problem, constrained_options(spec), warm_start=sol)
    out["active_mask"][i] = c.active_mask
    if c.success:
        out["constrained"][i] = CONSTRAINED_CODES["converged"]
        return SolveStatus.CONVERGED, c.message, c.trajectory, c.duration, c.cost
    if c.outcome == ConstrainedOutcome.INFEASIBLE:
        out["constrained"][i] = CONSTRAINED_CODES["infeasible"]
        out["binding_mask"][i] = c.binding_mask  # the limits no plan can meet together
        return SolveStatus.CONSTRAINED_INFEASIBLE, c.message, None, c.duration, c.cost
    out["constrained"][i] = CONSTRAINED_CODES["failed"]
    return SolveStatus.CONSTRAINED_FAILED, c.message, None, c.duration, c.cost


def solve_shard(spec: GridSpec, task: ShardTask) -> dict[str, np.ndarray]:
    """Solve a shard's points in order, each warm-started from the last converged one.

    The first point (and any point before the shard's first convergence) starts from the
    closed form. A warm start that fails is restarted by :func:`trajlib.solve_stance`
    itself (exact closed-form seed, then a homotopy, then solve_bvp); the record's
    ``seed`` and ``method`` say which attempt produced it, and ``warm_from`` names the
    warm neighbour only if the warm start itself succeeded (``seed == "warm"``).

    Parameters
    ----------
    spec : GridSpec
    task : ShardTask

    Returns
    -------
    dict of str to ndarray
        The record fields of :data:`trajlib.library.RECORD_FIELDS`, each of shape (n,),
        plus ``flat`` (n, 2, 4, N) and ``psi`` (n, 3, N), NaN where not converged.
    """
    s = np.linspace(0.0, 1.0, spec.time_samples)
    out = empty_result(task.ids.size, s.size)
    warm, warm_id = None, -1
    for i, (pid, x) in enumerate(zip(task.ids, task.points, strict=True)):
        t0 = time.perf_counter()
        sol = None
        try:
            problem = spec.problem(x)
            sol = solve_stance(problem, spec.solver, warm_start=warm)
            status, message = sol.status, sol.message
            plan, duration, cost = sol.trajectory, sol.duration, sol.cost
            if sol.success and spec.constrained:
                status, message, plan, duration, cost = _constrain(spec, problem, sol, out, i)
            if status == SolveStatus.CONVERGED:
                flat, psi = samples_of(plan, s, problem.dpsi0)
                if np.all(np.isfinite(flat)) and np.all(np.isfinite(psi)):
                    stored = entry_trajectory(s, flat, psi, duration, problem.params, problem.dpsi0)
                    rep = feasibility(stored)
                    out["flat"][i], out["psi"][i] = flat, psi
                    for m in MARGIN_NAMES:
                        out[f"margin_{m}"][i] = rep.margins[m]
                    out["feasible"][i] = int(rep.feasible)
                    out["cost"][i] = cost
                else:
                    status, message = SolveStatus.NONFINITE, "samples contain non-finite values"
            out["max_residual"][i] = sol.max_residual
            out["bc_residual"][i] = sol.bc_residual
            out["duration"][i] = duration
            out["iterations"][i] = sol.iterations
            out["branch"][i] = BRANCH_CODES.get(sol.branch, 0)
            out["n_nodes"][i] = sol.n_nodes
            out["warm_from"][i] = warm_id if warm is not None and sol.seed == "warm" else -1
            out["seed"][i] = SEED_CODES.get(sol.seed, 0)
            out["method"][i] = METHOD_CODES.get(sol.method, 0)
        except Exception as exc:  # noqa: BLE001 - a solve that raises is a recorded failure
            status, message = SolveStatus.ERROR, f"{type(exc).__name__}: {exc}"
        out["status"][i] = int(status)
        out["message"][i] = _message(message)
        out["solve_time"][i] = time.perf_counter() - t0
        if sol is not None and sol.success:  # the unconstrained optimum seeds the next point
            warm, warm_id = sol, int(pid)
    return out
