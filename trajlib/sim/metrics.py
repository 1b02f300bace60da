"""Metrics of simulated runs: jerk, jumps, effort, actuation, tracking, run totals, apex map.

All functions take a :class:`trajlib.sim.record.SimRecord` and work on its arrays.

Leg-angle jerk is the paper's second-order central difference of the simulated γ,

    γ⃛(t_i) ≈ [γ(t_{i+2}) − 2γ(t_{i+1}) + 2γ(t_{i−1}) − γ(t_{i−2})] / (2 h³),

reported three ways, side by side (docs/simulator.md, "Jerk, measured honestly"):

- **the paper's metric** (:func:`paper_jerk`): the stencil on the true γ resampled at
  ``dt`` over the whole record, phase changes included, with its peak per touchdown and
  per liftoff. A stencil across a kink (a jump Δγ̇) returns up to Δγ̇/(2 dt²), one across
  a jump Δγ̈ up to Δγ̈/dt: at a phase change it measures the jump, not a jerk;
- **in phase** (:func:`leg_angle_jerk`, :func:`jerk_stats`): only stencils whose five
  samples lie in one contact phase, spaced exactly ``dt``; peak, RMS and ∫γ⃛² dt per hop;
- **of the measured γ** (``jerk_measured`` in :func:`summarize`): the in-phase stencil
  on the controller's noisy reading. White noise σ gives an RMS of σ·√10/(2 dt³): this is
  noise-dominated and says nothing about the controller.

The jumps at each phase change (:func:`phase_jumps`: Δγ̇, Δγ̈, ΔF, Δτ) are what the
whole-record metric sees there; a jump in τ is a Dirac in the torque rate.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.interpolate import CubicHermiteSpline

from ..model.params import GaitTarget, HopperParams
from .phases import ACTUATION_FLAGS
from .simulate import InitialState, SimConfig, SimRecord, apex_state, simulate

__all__ = [
    "SPACING_RTOL",
    "contact_segments",
    "leg_angle_jerk",
    "jerk_stats",
    "resampled_leg_angle",
    "paper_jerk",
    "phase_jumps",
    "actuation_stats",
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
STENCIL_REACH = 2  # steps: a stencil centred this close to an event has a sample across it
JUMP_CHANNELS = ("dgamma", "ddgamma", "F", "tau")  # reported by phase_jumps
MEASURED_JERK_LABEL = (
    "noise-dominated: the stencil on the measured γ; white noise σ gives an RMS of "
    "σ·√10/(2 dt³) whatever the controller"
)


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


def _jerk_summary(parts: list) -> dict:
    """Peak, RMS and ∫j² dt of stencil values ``parts`` (each (jerk, dt weights))."""
    if not parts:
        return {"peak": math.nan, "rms": math.nan, "integral": math.nan}
    j = np.concatenate([p[0] for p in parts])
    w = np.concatenate([p[1] for p in parts])
    return {
        "peak": float(np.max(np.abs(j))),
        "rms": float(np.sqrt(np.mean(j**2))),
        "integral": float(np.sum(j**2 * w)),
    }


def jerk_stats(rec: SimRecord, channels: dict | None = None) -> dict:
    """In-phase leg-angle jerk: per contact state, over both, and per hop.

    Returns
    -------
    dict
        ``stance`` and ``flight``: ``peak`` and ``rms`` (rad/s³), ``integral`` (∫γ⃛² dt
        over the valid stencils, each standing for ``dt``, rad²/s⁵), ``phases`` and
        ``peak_per_phase_median``. ``all``: ``peak``, ``rms`` and ``integral`` over both
        states, and ``per_hop`` the same per hop (touchdown to next touchdown; the flight
        before the first touchdown is not a hop) with their medians.
    """
    segs = leg_angle_jerk(rec, channels)
    dt = rec.meta["config"]["dt"]
    out = {}
    for contact in ("stance", "flight"):
        j = [s["jerk"] for s in segs if s["contact"] == contact and s["jerk"].size]
        if not j:
            out[contact] = {"peak": math.nan, "rms": math.nan, "integral": math.nan, "phases": 0}
            continue
        out[contact] = _jerk_summary([(x, np.full(x.size, dt)) for x in j]) | {
            "phases": len(j),
            "peak_per_phase_median": float(np.median([np.max(np.abs(x)) for x in j])),
        }
    valid = [s for s in segs if s["jerk"].size]
    out["all"] = _jerk_summary([(s["jerk"], np.full(s["jerk"].size, dt)) for s in valid])
    td = np.array([e["t"] for e in rec.events_of("touchdown")])
    hops = []
    if valid and td.size:
        tc = np.concatenate([s["t"] for s in valid])
        jc = np.concatenate([s["jerk"] for s in valid])
        hop = np.searchsorted(td, tc, side="right") - 1
        complete = td.size if rec.failure is None else td.size - 1
        hops = [
            _jerk_summary([(jc[hop == k], np.full(int(np.sum(hop == k)), dt))])
            for k in range(complete)
            if np.any(hop == k)
        ]
    out["all"]["per_hop"] = {key: [h[key] for h in hops] for key in ("peak", "rms", "integral")} | {
        f"{key}_median": float(np.median([h[key] for h in hops])) if hops else math.nan
        for key in ("peak", "rms", "integral")
    }
    return out


def resampled_leg_angle(rec: SimRecord, channels: dict | None = None):
    """The true γ on a uniform grid of step ``dt`` over the whole record.

    Each contact phase is interpolated by the cubic Hermite spline through its rows' γ and
    γ̇ (exact for a cubic; the rows within a phase are the RK4 states, so the error is
    O(dt⁴ γ⁗)), so a grid time falls into the phase that holds it and a phase change,
    located inside a step, lands between two grid times as it would in a fixed-step
    simulation that did not locate its events.

    Returns
    -------
    t : ndarray, shape (m,)
        t_0 + k·dt, s.
    gamma : ndarray, shape (m,)
        rad.
    """
    ch = channels or rec.channels()
    dt = rec.meta["config"]["dt"]
    t = rec.t
    n = int(math.floor((t[-1] - t[0]) / dt + SPACING_RTOL)) + 1
    grid = t[0] + dt * np.arange(n)
    out = np.empty(n)
    segs = contact_segments(rec)
    starts = np.array([t[a] for a, _, _ in segs])
    which = np.searchsorted(starts, grid, side="right") - 1
    for k, (a, b, _) in enumerate(segs):
        sel = which == k
        if not np.any(sel):
            continue
        tt, g, dg = t[a:b], ch["gamma"][a:b], ch["dgamma"][a:b]
        keep = np.r_[True, np.diff(tt) > 0]
        tt, g, dg = tt[keep], g[keep], dg[keep]
        if tt.size < 2:
            out[sel] = g[0]
            continue
        out[sel] = CubicHermiteSpline(tt, g, dg)(np.clip(grid[sel], tt[0], tt[-1]))
    return grid, out


def paper_jerk(rec: SimRecord, channels: dict | None = None) -> dict:
    """The paper's jerk: the stencil on the resampled true γ, phase changes included.

    Returns
    -------
    dict
        ``t`` and ``jerk`` (rad/s³) at the stencil centres; ``touchdown`` and
        ``liftoff``: the peak |γ⃛| of the stencils within :data:`STENCIL_REACH` steps of
        each event (``values``), and their ``max`` and ``median``; ``peak`` over the
        record and ``peak_between_events`` over the stencils that reach no contact change.
    """
    dt = rec.meta["config"]["dt"]
    grid, g = resampled_leg_angle(rec, channels)
    tc = grid[2:-2]
    j = (g[4:] - 2 * g[3:-1] + 2 * g[1:-3] - g[:-4]) / (2 * dt**3)
    reach = STENCIL_REACH * dt * (1 + SPACING_RTOL)
    near_any = np.zeros(tc.size, dtype=bool)
    out = {"t": tc, "jerk": j}
    for kind in ("touchdown", "liftoff"):
        peaks = []
        for e in rec.events_of(kind):
            near = np.abs(tc - e["t"]) <= reach
            near_any |= near
            if np.any(near):
                peaks.append(float(np.max(np.abs(j[near]))))
        out[kind] = {
            "values": peaks,
            "max": max(peaks) if peaks else math.nan,
            "median": float(np.median(peaks)) if peaks else math.nan,
        }
    out["peak"] = float(np.max(np.abs(j))) if j.size else math.nan
    away = np.abs(j[~near_any])
    out["peak_between_events"] = float(away.max()) if away.size else math.nan
    return out


def phase_jumps(rec: SimRecord, channels: dict | None = None) -> dict:
    """Jumps (after − before) in γ̇ (rad/s), γ̈ (rad/s²), F (N), τ (N·m) at each contact change.

    "Before" is the located event state with the input held over its step, "after" the
    reset state with the new phase's first input.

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
        for name in JUMP_CHANNELS:
            jump = ch[name][rows] - ch[name][rows - 1]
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


def actuation_stats(rec: SimRecord, channels: dict | None = None) -> dict:
    """What the plant's limits did (:func:`trajlib.sim.phases.actuate`).

    Returns
    -------
    dict
        ``steps``: rows counted; per flag of :data:`trajlib.sim.phases.ACTUATION_FLAGS`
        (``tau_saturated``, ``F_act_saturated``, ``unloaded``) the number of steps it
        acted on; ``peak_commanded_tau`` (N·m) and ``peak_commanded_F_act`` (N, stance)
        asked by the controller; ``min_normal_force`` applied in stance, N. Counts are
        NaN for a record without the arrays (an older file).
    """
    ch = channels or rec.channels()
    st = ch["stance"]
    out = {"steps": int(rec.t.size)}
    if rec.actuation is None or rec.u_command is None:
        return out | {k: math.nan for k in ACTUATION_FLAGS}
    for name, bit in ACTUATION_FLAGS.items():
        out[name] = int(np.count_nonzero(rec.actuation & bit))
    out["peak_commanded_tau"] = float(np.max(np.abs(rec.u_command[:, 1])))
    f = rec.u_command[st, 0]
    out["peak_commanded_F_act"] = float(np.max(np.abs(f))) if f.size else math.nan
    n = ch["grf_n"][st]
    out["min_normal_force"] = float(n.min()) if n.size else math.nan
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
    paper = paper_jerk(rec, ch)
    out = {
        "totals": run_totals(rec),
        "jerk": jerk_stats(rec, ch),
        "paper_jerk": {k: v for k, v in paper.items() if k not in ("t", "jerk")},
        "jumps": phase_jumps(rec, ch),
        "effort": effort_stats(rec, ch),
        "actuation": actuation_stats(rec, ch),
        "tracking": tracking(rec, gait, settle),
    }
    if rec.measured_gamma is not None:
        # The same stencil on the controller's noisy reading of γ: of the order of the
        # paper's jerk figures whatever the controller.
        measured = jerk_stats(rec, {"gamma": rec.measured_gamma})
        out["jerk_measured"] = measured | {"label": MEASURED_JERK_LABEL}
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
