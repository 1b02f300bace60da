"""Metrics of simulated runs: jerk, jumps, effort, tracking, run totals, apex return map.

All functions take a :class:`trajlib.sim.record.SimRecord` and work on its arrays.

Leg-angle jerk is the paper's second-order central difference of the simulated γ,

    γ⃛(t_i) ≈ [γ(t_{i+2}) − 2γ(t_{i+1}) + 2γ(t_{i−1}) − γ(t_{i−2})] / (2 h³),

used only where all five samples lie in one contact phase and are spaced exactly ``dt``
apart: γ̈ jumps at touchdown, and a stencil across it reports the jump, not a jerk.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..model.params import GaitTarget, HopperParams
from .simulate import InitialState, SimConfig, SimRecord, apex_state, simulate

__all__ = [
    "SPACING_RTOL",
    "contact_segments",
    "leg_angle_jerk",
    "jerk_stats",
    "phase_jumps",
    "effort_stats",
    "tracking",
    "run_totals",
    "summarize",
    "apex_vector",
    "apex_map",
    "return_map_analysis",
    "APEX_COMPONENTS",
]

SPACING_RTOL = 1e-6  # relative tolerance on a stencil's sample spacing
MISMATCH_TOL = 1e-3  # s, plan/plant timing mismatch counted in the run totals
DEFAULT_SETTLE_HOPS = 10  # hops skipped before the tracking statistics
APEX_COMPONENTS = ("y", "dx", "gamma", "dgamma", "psi", "dpsi")
FD_STEPS = (1e-4, 1e-4, 1e-4, 1e-3, 1e-4, 1e-3)  # central-difference steps, units of each


def contact_segments(rec: SimRecord) -> list[tuple[int, int, str]]:
    """Runs of rows with one contact state: (first row, end row exclusive, contact)."""
    st = rec.stance
    cut = np.flatnonzero(st[1:] != st[:-1]) + 1
    edges = np.concatenate([[0], cut, [st.size]])
    return [
        (int(a), int(b), "stance" if st[a] else "flight")
        for a, b in zip(edges[:-1], edges[1:], strict=True)
    ]


def leg_angle_jerk(rec: SimRecord, channels: dict | None = None) -> list[dict]:
    """Leg-angle jerk per contact phase.

    Returns
    -------
    list of dict
        One per segment: ``contact``, ``t`` (s) and ``jerk`` (rad/s³) at the valid
        stencil centres, and ``first_row``.
    """
    ch = channels or rec.channels()
    gam, t = ch["gamma"], rec.t
    dt = rec.meta["config"]["dt"]
    out = []
    for a, b, contact in contact_segments(rec):
        g, tt = gam[a:b], t[a:b]
        if g.size < 5:
            out.append({"contact": contact, "t": tt[:0], "jerk": g[:0], "first_row": a})
            continue
        uniform = np.abs(np.diff(tt) - dt) <= SPACING_RTOL * dt
        ok = uniform[:-3] & uniform[1:-2] & uniform[2:-1] & uniform[3:]
        j = (g[4:] - 2 * g[3:-1] + 2 * g[1:-3] - g[:-4]) / (2 * dt**3)
        out.append({"contact": contact, "t": tt[2:-2][ok], "jerk": j[ok], "first_row": a})
    return out


def jerk_stats(rec: SimRecord, channels: dict | None = None) -> dict:
    """Peak and RMS leg-angle jerk per contact state, rad/s³."""
    segs = leg_angle_jerk(rec, channels)
    out = {}
    for contact in ("stance", "flight"):
        j = [s["jerk"] for s in segs if s["contact"] == contact and s["jerk"].size]
        if not j:
            out[contact] = {"peak": math.nan, "rms": math.nan, "phases": 0}
            continue
        a = np.concatenate(j)
        out[contact] = {
            "peak": float(np.max(np.abs(a))),
            "rms": float(np.sqrt(np.mean(a**2))),
            "phases": len(j),
            "peak_per_phase_median": float(np.median([np.max(np.abs(x)) for x in j])),
        }
    return out


def phase_jumps(rec: SimRecord, channels: dict | None = None) -> dict:
    """Jumps (after − before) in γ̈ (rad/s²), F (N) and τ (N·m) at each contact change.

    Returns
    -------
    dict
        ``touchdown`` and ``liftoff``: per quantity the list of jumps and its max |·|.
    """
    ch = channels or rec.channels()
    out = {}
    for kind in ("touchdown", "liftoff"):
        rows = np.array([e["row"] for e in rec.events_of(kind)], dtype=int)
        rows = rows[(rows >= 1) & (rows < rec.t.size)]
        d = {}
        for name, key in (("ddgamma", "ddgamma"), ("F", "F"), ("tau", "tau")):
            jump = ch[key][rows] - ch[key][rows - 1]
            d[name] = {
                "max_abs": float(np.max(np.abs(jump))) if jump.size else math.nan,
                "values": jump.tolist(),
            }
        out[kind] = d
    return out


def effort_stats(rec: SimRecord, channels: dict | None = None) -> dict:
    """Peak and RMS hip torque (N·m), leg force and actuator force (N) per contact state."""
    ch = channels or rec.channels()
    st = ch["stance"]
    out = {}
    for contact, mask in (("stance", st), ("flight", ~st)):
        d = {}
        for name in ("tau", "F", "F_act"):
            v = ch[name][mask]
            d[name] = {
                "peak": float(np.max(np.abs(v))) if v.size else math.nan,
                "rms": float(np.sqrt(np.mean(v**2))) if v.size else math.nan,
            }
        out[contact] = d
    return out


def tracking(
    rec: SimRecord, gait: GaitTarget | None = None, settle: int = DEFAULT_SETTLE_HOPS
) -> dict:
    """Tracking errors per hop, and their worst value after ``settle`` hops.

    Returns
    -------
    dict
        ``touchdown_angle_error`` (rad, γ at touchdown − γ_d chosen before it),
        ``apex_height_error`` (m), ``apex_speed_error`` (m/s), ``psi_touchdown`` (rad) and
        ``psi_drift`` (rad per hop, between consecutive touchdowns); each with ``values``
        and ``max_abs_settled``.
    """
    gait = gait or GaitTarget()
    td_err, gamma_d = [], None
    for e in rec.events:
        if "gamma_d" in e and e["kind"] in ("start", "liftoff"):
            gamma_d = e["gamma_d"]
        elif e["kind"] == "touchdown" and gamma_d is not None:
            td_err.append(e["state"][4] - gamma_d)
    apex = rec.events_of("apex")
    h_err = [e["state"][1] - gait.apex for e in apex]
    v_err = [e["state"][2] - gait.dx for e in apex]
    psi_td = [e["state"][6] for e in rec.events_of("touchdown")]
    drift = np.diff(psi_td).tolist()

    def pack(v):
        tail = np.abs(v[settle:]) if len(v) > settle else np.array([])
        return {
            "values": [float(x) for x in v],
            "max_abs_settled": float(tail.max()) if tail.size else math.nan,
            "max_abs": float(np.max(np.abs(v))) if len(v) else math.nan,
        }

    psi_all = np.abs(rec.state[:, 6].copy())
    st = rec.stance
    psi_all[st] = np.abs(rec.state[st, 4])
    return {
        "touchdown_angle_error": pack(td_err),
        "apex_height_error": pack(h_err),
        "apex_speed_error": pack(v_err),
        "psi_touchdown": pack(psi_td),
        "psi_drift": pack(drift),
        "max_abs_psi": float(psi_all.max()),
    }


def run_totals(rec: SimRecord) -> dict:
    """Hops completed, failure, and compute time per phase change (s)."""
    out = {
        "hops": rec.hops,
        "duration_s": float(rec.t[-1]),
        "failure": rec.failure,
        "wall_time_s": rec.meta["wall_time"],
        "controller": rec.meta["controller"],
    }
    for kind in ("touchdown", "liftoff"):
        v = [e["solve_time"] for e in rec.events_of(kind) if "solve_time" in e]
        out[f"compute_{kind}"] = (
            {"count": len(v), "median_s": float(np.median(v)), "max_s": float(np.max(v))}
            if v
            else {"count": 0}
        )
    for key in ("cut", "overrun", "late"):
        v = [e[key] for e in rec.events if key in e]
        out[f"n_{key}"] = sum(1 for x in v if x > MISMATCH_TOL)
        out[f"max_{key}_s"] = float(max(v)) if v else 0.0
    out["n_fallback"] = sum(1 for e in rec.events if e.get("fallback", 0) > 0)
    # the BVP controller's feasibility guard: stance re-plans, and plans flown although
    # even the one without a liftoff shift missed a margin
    out["n_replans"] = sum(int(e.get("replans", 0)) for e in rec.events)
    out["n_infeasible_plans"] = sum(1 for e in rec.events if e.get("plan_feasible") == 0.0)
    return out


def summarize(
    rec: SimRecord, gait: GaitTarget | None = None, settle: int = DEFAULT_SETTLE_HOPS
) -> dict:
    """All metrics of one run as a JSON-ready dict."""
    ch = rec.channels()
    out = {
        "totals": run_totals(rec),
        "jerk": jerk_stats(rec, ch),
        "jumps": phase_jumps(rec, ch),
        "effort": effort_stats(rec, ch),
        "tracking": tracking(rec, gait, settle),
    }
    if rec.measured_gamma is not None:
        # The same stencil on the controller's noisy reading of γ, for comparison with the
        # paper's jerk figures (which are of that order whatever the controller).
        out["jerk_measured"] = jerk_stats(rec, {"gamma": rec.measured_gamma})
    return out


# --- apex return map --------------------------------------------------------------------


def apex_vector(event: dict) -> np.ndarray:
    """The apex state z = (y, ẋ, γ, γ̇, ψ, ψ̇) of an ``apex`` event (see :data:`APEX_COMPONENTS`)."""
    s = event["state"]
    return np.array([s[1], s[2], s[4], s[5], s[6], s[7]])


def apex_map(
    make_controller: Callable, z, params: HopperParams | None = None, dt: float | None = None
) -> np.ndarray:
    """One hop of the closed loop from the apex state ``z`` to the next apex, no noise.

    Parameters
    ----------
    make_controller : callable
        ``make_controller() -> Controller``, a fresh controller per hop (it starts at the
        apex and plans from there).
    z : array_like, shape (6,)
        (y, ẋ, γ, γ̇, ψ, ψ̇) in m, m/s, rad, rad/s, rad, rad/s.

    Raises
    ------
    RuntimeError
        If the hop fails.
    """
    cfg = SimConfig(hops=1) if dt is None else SimConfig(dt=dt, hops=1)
    init: InitialState = apex_state(*map(float, z))
    rec = simulate(make_controller(), params, cfg, initial=init)
    apex = rec.events_of("apex")
    if rec.failure is not None or not apex:
        raise RuntimeError(f"the hop from apex {list(z)} failed: {rec.failure}")
    return apex_vector(apex[-1])


def return_map_analysis(
    make_controller: Callable,
    z0,
    params: HopperParams | None = None,
    iterations: int = 8,
    newton_steps: int = 1,
    steps=FD_STEPS,
) -> dict:
    """Fixed point of the apex return map and the eigenvalues of its Jacobian there.

    The fixed point is approached by ``iterations`` hops of the map from ``z0`` and then
    refined by ``newton_steps`` Newton steps with the finite-difference Jacobian; the
    Jacobian is by central differences with the given ``steps``.

    Returns
    -------
    dict
        ``fixed_point`` (6,), ``residual`` (|P(z*) − z*|∞), ``jacobian`` (6 × 6),
        ``eigenvalues`` (complex, as [re, im] pairs), ``spectral_radius``.
    """
    z = np.asarray(z0, dtype=float)
    for _ in range(int(iterations)):
        z = apex_map(make_controller, z, params)

    def jac(z):
        J = np.empty((6, 6))
        for i, h in enumerate(steps):
            e = np.zeros(6)
            e[i] = h
            J[:, i] = (
                apex_map(make_controller, z + e, params) - apex_map(make_controller, z - e, params)
            ) / (2 * h)
        return J

    J = jac(z)
    for _ in range(int(newton_steps)):
        r = apex_map(make_controller, z, params) - z
        try:
            z = z - np.linalg.solve(J - np.eye(6), r)
        except np.linalg.LinAlgError:
            break
        J = jac(z)
    res = float(np.max(np.abs(apex_map(make_controller, z, params) - z)))
    lam = np.linalg.eigvals(J)
    return {
        "components": list(APEX_COMPONENTS),
        "fixed_point": z.tolist(),
        "residual": res,
        "jacobian": J.tolist(),
        "eigenvalues": [[float(v.real), float(v.imag)] for v in lam],
        "spectral_radius": float(np.max(np.abs(lam))),
    }
