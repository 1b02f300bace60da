"""Reference tests of the run metrics and the run record, on hand-made records.

Every expected value is written out here, not taken from another path of the module:

- γ(t) is a cubic or a quartic per phase, so the stencil
  [γ(t+2h) − 2γ(t+h) + 2γ(t−h) − γ(t−2h)]/(2h³) reads γ⃛ exactly (6·c₃ + 24·c₄·t) and the
  cubic Hermite resampling of a cubic is exact; with h = 2⁻⁶ s the times are exact floats;
- a kink Δγ̇ a fraction θ of a step after a grid time gives the four stencils
  Δ·[1 − θ, θ, −(1 − θ), −θ]/(2h²) around it (docs in :mod:`trajlib.sim.metrics`);
- the channels of :func:`record_channels` are the planar hopper's kinematics written out
  (x = x_f − l sin γ, …), the spring-damper leg force k(l₀ − l) − c l̇ + F_act, and the
  stance equations l̈ = l γ̇² − g cos γ + F/m, γ̈ = (g sin γ − 2 l̇ γ̇)/l + τ/(m l²);
- the return map is replaced by an affine (or affine plus cubic) map of known Jacobian,
  fixed point and eigenvalues; :func:`apex_map` by a stub of the simulator.

The parameters are the odd hopper of the conftest (no unit mass or inertia), so a
division by m and by J_leg, or by m and a multiplication, are told apart.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from references import ODD_HOPPER

from trajlib.model.errors import ParameterError
from trajlib.model.params import GaitTarget, HopperParams
from trajlib.sim import metrics
from trajlib.sim.metrics import (
    APEX_COMPONENTS,
    MEASURED_JERK_LABEL,
    actuation_stats,
    apex_map,
    apex_vector,
    contact_segments,
    effort_stats,
    jerk_stats,
    leg_angle_jerk,
    paper_jerk,
    phase_jumps,
    resampled_leg_angle,
    return_map_analysis,
    run_totals,
    summarize,
    tracking,
)
from trajlib.sim.record import RECORD_SCHEMA_VERSION, SimRecord, record_channels
from trajlib.sim.simulate import InitialState, SimConfig

H = 2.0**-6  # s, the step of the hand-made records: k·H is an exact float
ODD = ODD_HOPPER
P = HopperParams(**ODD)
FLIGHT, STANCE = 1, 2  # descent and loading phase codes


# --- helpers -----------------------------------------------------------------------------


def _meta(dt=H, **config):
    return {
        "params": P.to_dict(),
        "config": {"dt": dt, **config},
        "controller": {"name": "hand", "gain": 3.0},
        "wall_time": 2.5,
    }


def _record(t, phase, state, u=None, events=(), failure=None, meta=None, **arrays):
    t = np.asarray(t, dtype=float)
    u = np.zeros((t.size, 2)) if u is None else np.asarray(u, dtype=float)
    return SimRecord(
        t,
        np.asarray(phase, dtype=np.int8),
        np.asarray(state, dtype=float).reshape(t.size, 8),
        u,
        list(events),
        failure,
        _meta() if meta is None else meta,
        **arrays,
    )


def _poly(*c):
    """γ = Σ c_i t^i and γ̇."""

    def g(t):
        return sum(ci * t**i for i, ci in enumerate(c))

    def dg(t):
        return sum(i * ci * t ** (i - 1) for i, ci in enumerate(c) if i)

    return g, dg


def _gamma_record(pieces, events=(), failure=None, dt=H, measured=None):
    """Rows of (phase code, times, (γ, γ̇)) pieces: γ in its phase's state layout."""
    ts, codes, states = [], [], []
    for code, tt, (g, dg) in pieces:
        tt = np.asarray(tt, dtype=float)
        s = np.zeros((tt.size, 8))
        if code >= 2:  # stance [l, γ, l̇, γ̇, ψ, ψ̇, x_f]
            s[:, 0], s[:, 1], s[:, 3] = P.l0, g(tt), dg(tt)
        else:  # flight [x, y, ẋ, ẏ, γ, γ̇, ψ, ψ̇]
            s[:, 1], s[:, 4], s[:, 5] = 1.0, g(tt), dg(tt)
        ts.append(tt)
        codes.append(np.full(tt.size, code))
        states.append(s)
    extra = {} if measured is None else {"measured_gamma": measured}
    return _record(
        np.concatenate(ts),
        np.concatenate(codes),
        np.concatenate(states),
        events=events,
        failure=failure,
        meta=_meta(dt),
        **extra,
    )


def _check(got, want, rtol=1e-12, atol=0.0, where="."):
    """Nested dicts / lists equal, numbers to the tolerance, NaN equal to NaN."""
    if isinstance(want, dict):
        assert isinstance(got, dict), where
        assert set(got) == set(want), where
        for k in want:
            _check(got[k], want[k], rtol, atol, f"{where}/{k}")
    elif isinstance(want, list | tuple | np.ndarray):
        assert len(got) == len(want), where
        for i, (a, b) in enumerate(zip(got, want, strict=True)):
            _check(a, b, rtol, atol, f"{where}[{i}]")
    elif isinstance(want, float) and math.isnan(want):
        assert isinstance(got, float) and math.isnan(got), where
    elif isinstance(want, bool | str) or want is None:
        assert got == want, where
    else:
        assert got == pytest.approx(want, rel=rtol, abs=atol), where


NAN = math.nan


# --- the record -------------------------------------------------------------------------


def test_record_properties():
    """params, hops, events_of and the stance mask (phase codes 2 and 3 are contact)."""
    ev = [
        {"kind": "start", "t": 0.0, "row": 0, "state": [0.0] * 8},
        {"kind": "touchdown", "t": 0.1, "row": 1, "state": [1.0] * 8},
        {"kind": "liftoff", "t": 0.2, "row": 2, "state": [2.0] * 8},
        {"kind": "apex", "t": 0.3, "row": 3, "state": [3.0] * 8},
        {"kind": "touchdown", "t": 0.4, "row": 3, "state": [4.0] * 8},
        {"kind": "liftoff", "t": 0.5, "row": 4, "state": [5.0] * 8},
    ]
    rec = _record([0.0, 0.1, 0.2, 0.3, 0.4], [0, 1, 2, 3, 0], np.zeros((5, 8)), events=ev)
    assert rec.params == P
    assert rec.hops == 2
    assert rec.events_of("touchdown") == [ev[1], ev[4]]
    assert rec.events_of("apex") == [ev[3]]
    assert rec.events_of("slip") == []
    assert rec.stance.tolist() == [False, False, True, True, False]
    np.testing.assert_array_equal(rec.channels()["gamma"], record_channels(rec)["gamma"])


def _mixed_record(config=None):
    """Two flight rows, two stance rows on x_f = 0.5, a flight row, a stance row on −0.2."""
    state = np.array(
        [
            [0.3, 0.9, 0.45, 1.2, 0.2, -0.7, 0.05, 0.3],
            [0.4, 0.61, 0.44, -1.1, 0.15, -0.2, 0.06, 0.25],
            [0.47, 0.12, -0.8, -1.3, 0.07, 0.2, 0.5, 0.0],
            [0.43, -0.05, 0.6, -1.6, 0.02, -0.1, 0.5, 0.0],
            [0.8, 0.7, 0.5, 0.9, -0.1, 0.4, -0.03, -0.2],
            [0.49, 0.3, -0.2, -0.9, -0.04, 0.15, -0.2, 0.0],
        ]
    )
    u = np.array([[2.5, 0.04], [-1.0, -0.03], [3.0, 0.05], [-2.0, -0.08], [0.7, 0.02], [1.5, -0.1]])
    t = np.arange(6) * H
    meta = _meta() if config is None else {**_meta(), "config": config}
    return _record(t, [0, 1, 2, 3, 1, 2], state, u, meta=meta), state, u


def _expected_channels(state, u, ground):
    m, k, c, l0, J, g = P.m, P.k, P.c, P.l0, P.J_leg, P.g
    want = {name: [] for name in ("x", "y", "dx", "dy", "l", "dl", "ddl", "gamma", "dgamma")}
    for name in ("ddgamma", "psi", "dpsi", "tau", "F_act", "F", "grf_n", "grf_t", "x_foot"):
        want[name] = []
    for row, (s, (fa, tau)) in enumerate(zip(state, u, strict=True)):
        if row in (2, 3, 5):  # stance
            l, gam, dl, dgam, psi, dpsi, xf = s[:7]
            F = k * (l0 - l) - c * dl + fa
            sg, cg = math.sin(gam), math.cos(gam)
            vals = dict(
                x=xf - l * sg,
                y=l * cg + ground[row],
                dx=-dl * sg - l * dgam * cg,
                dy=dl * cg - l * dgam * sg,
                l=l,
                dl=dl,
                ddl=l * dgam**2 - g * cg + F / m,
                gamma=gam,
                dgamma=dgam,
                ddgamma=(g * sg - 2 * dl * dgam) / l + tau / (m * l**2),
                psi=psi,
                dpsi=dpsi,
                tau=tau,
                F_act=fa,
                F=F,
                grf_n=F * cg - tau / l * sg,
                grf_t=-F * sg - tau / l * cg,
                x_foot=xf,
            )
        else:
            x, y, dx, dy, gam, dgam, psi, dpsi = s
            vals = dict(
                x=x, y=y, dx=dx, dy=dy, l=l0, dl=0.0, ddl=0.0, gamma=gam, dgamma=dgam,
                ddgamma=tau / J, psi=psi, dpsi=dpsi, tau=tau, F_act=0.0, F=0.0, grf_n=0.0,
                grf_t=0.0, x_foot=math.nan,
            )  # fmt: skip
        for name, v in vals.items():
            want[name].append(v)
    return want


@pytest.mark.parametrize(
    "config, ground",
    [
        ({"dt": H}, [0.0] * 6),
        (None, [0.0] * 6),  # the default meta: config without a terrain
        ({"dt": H, "terrain": {}}, [0.0] * 6),
        ({"dt": H, "terrain": {"edges": [0.1], "heights": [0.0, 0.0]}}, [0.0] * 6),
        ({"terrain": {"edges": [0.1], "heights": [-0.03, 0.04]}}, [0, 0, 0.04, 0.04, 0, -0.03]),
        (
            {"terrain": {"edges": [-0.5, 0.4], "heights": [0.01, 0.0, 0.02]}},
            [0, 0, 0.02, 0.02, 0, 0],
        ),
    ],
)
def test_record_channels_are_the_kinematics_and_forces_written_out(config, ground):
    rec, state, u = _mixed_record(config)
    ch = record_channels(rec)
    want = _expected_channels(state, u, ground)
    assert set(ch) == set(want) | {"t", "stance"}
    np.testing.assert_array_equal(ch["t"], rec.t)
    assert ch["stance"].tolist() == [False, False, True, True, False, True]
    for name, v in want.items():
        np.testing.assert_allclose(ch[name], v, rtol=1e-13, atol=1e-15, err_msg=name)


def test_record_channels_without_any_config():
    """The ground lookup tolerates a meta without ``config`` (flat ground)."""
    rec, state, u = _mixed_record()
    del rec.meta["config"]
    np.testing.assert_allclose(
        record_channels(rec)["y"], _expected_channels(state, u, [0] * 6)["y"]
    )


# --- the record's file -------------------------------------------------------------------


def _events_for_file():
    return [
        {"kind": "start", "t": 0.0, "row": 0, "state": [0.1 * i for i in range(8)], "gamma_d": 0.2},
        {
            "kind": "touchdown",
            "t": 0.25,
            "row": 3,
            "state": [1.0 + i for i in range(8)],
            "solve_time": 0.002,
        },
        {
            "kind": "liftoff",
            "t": 0.5,
            "row": 5,
            "state": [-1.0 - i for i in range(8)],
            "solve_time": 0.003,
            "fallback": 1.0,
        },
    ]


def _file_record(optional=True):
    n = 7
    t = np.arange(n) * H
    state = np.arange(n * 8, dtype=float).reshape(n, 8) / 10
    u = np.column_stack([np.linspace(-1, 1, n), np.linspace(0.3, -0.2, n)])
    arrays = {}
    if optional:
        arrays = dict(
            measured_gamma=np.r_[0.1, np.nan, 0.3, 0.4, 0.5, 0.6, 0.7],
            u_command=u + 0.5,
            actuation=np.array([0, 1, 2, 4, 3, 0, 7], dtype=np.int8),
        )
    failure = {"reason": "fall", "t": 0.09, "phase": "descent"}
    return _record(t, [1, 1, 1, 2, 2, 0, 0], state, u, _events_for_file(), failure, **arrays)


def test_saved_file_layout(tmp_path):
    """The NPZ keys and contents (schema 1), event fields as NaN-padded columns."""
    rec = _file_record()
    out = rec.save(str(tmp_path / "run.npz"))
    assert isinstance(out, Path) and out == tmp_path / "run.npz"
    with np.load(out, allow_pickle=False) as z:
        assert set(z.files) == {
            "schema_version", "t", "phase", "state", "u", "event_kind", "event_state",
            "failure", "meta", "measured_gamma", "u_command", "actuation", "event_t",
            "event_row", "event_gamma_d", "event_solve_time", "event_fallback",
        }  # fmt: skip
        assert int(z["schema_version"]) == 1 == RECORD_SCHEMA_VERSION
        assert z["event_kind"].tolist() == ["start", "touchdown", "liftoff"]
        assert z["event_state"].shape == (3, 8)
        np.testing.assert_array_equal(z["event_state"][2], [-1.0 - i for i in range(8)])
        np.testing.assert_array_equal(z["event_row"], [0, 3, 5])
        np.testing.assert_array_equal(z["event_t"], [0.0, 0.25, 0.5])
        np.testing.assert_array_equal(z["event_gamma_d"], [0.2, np.nan, np.nan])
        np.testing.assert_array_equal(z["event_solve_time"], [np.nan, 0.002, 0.003])
        np.testing.assert_array_equal(z["event_fallback"], [np.nan, np.nan, 1.0])
        assert json.loads(str(z["failure"])) == rec.failure
        assert json.loads(str(z["meta"])) == rec.meta
        np.testing.assert_array_equal(z["state"], rec.state)
        np.testing.assert_array_equal(z["u"], rec.u)
        np.testing.assert_array_equal(z["t"], rec.t)
        np.testing.assert_array_equal(z["phase"], rec.phase)
        np.testing.assert_array_equal(z["measured_gamma"], rec.measured_gamma)
        np.testing.assert_array_equal(z["u_command"], rec.u_command)
        np.testing.assert_array_equal(z["actuation"], rec.actuation)
    without = _file_record(optional=False).save(tmp_path / "old.npz")
    with np.load(without) as z:
        assert not {"measured_gamma", "u_command", "actuation"} & set(z.files)


def test_file_round_trip(tmp_path):
    """load(save(r)) gives the events back without the NaN padding, rows as int."""
    rec = _file_record()
    back = SimRecord.load(rec.save(tmp_path / "run.npz"))
    assert back.events == _events_for_file()
    assert all(type(e["row"]) is int for e in back.events)
    assert all(type(e["t"]) is float for e in back.events)
    assert type(back.events[2]["fallback"]) is float
    assert back.failure == rec.failure and back.meta == rec.meta
    for name in ("t", "phase", "state", "u", "measured_gamma", "u_command", "actuation"):
        np.testing.assert_array_equal(getattr(back, name), getattr(rec, name), err_msg=name)
    assert back.actuation.dtype == np.int8
    old = SimRecord.load(_file_record(optional=False).save(tmp_path / "old.npz"))
    assert old.measured_gamma is None and old.u_command is None and old.actuation is None
    empty = _record([0.0, H], [1, 1], np.zeros((2, 8)))
    back = SimRecord.load(empty.save(tmp_path / "empty.npz"))
    assert back.events == [] and back.failure is None


def test_load_a_hand_written_schema_1_file(tmp_path):
    """An older file: no optional arrays; one event field, NaN where an event lacks it."""
    path = tmp_path / "hand.npz"
    np.savez(
        path,
        schema_version=np.array(1),
        t=np.array([0.0, 0.5]),
        phase=np.array([1, 2], dtype=np.int8),
        state=np.ones((2, 8)),
        u=np.zeros((2, 2)),
        event_kind=np.array(["touchdown", "apex"]),
        event_state=np.arange(16.0).reshape(2, 8),
        event_row=np.array([1.0, 2.0]),
        event_late=np.array([np.nan, 0.004]),
        failure=np.array("null"),
        meta=np.array(json.dumps({"wall_time": 1.0})),
    )
    rec = SimRecord.load(path)
    assert rec.events == [
        {"kind": "touchdown", "state": list(np.arange(8.0)), "row": 1},
        {"kind": "apex", "state": list(np.arange(8.0, 16.0)), "row": 2, "late": 0.004},
    ]
    assert rec.failure is None and rec.meta == {"wall_time": 1.0}
    assert rec.measured_gamma is None and rec.u_command is None and rec.actuation is None
    np.testing.assert_array_equal(rec.t, [0.0, 0.5])
    np.testing.assert_array_equal(rec.phase, [1, 2])


def test_load_rejects_another_schema(tmp_path):
    path = tmp_path / "v2.npz"
    np.savez(path, schema_version=np.array(2), t=np.zeros(1))
    with pytest.raises(ParameterError) as err:
        SimRecord.load(path)
    assert err.value.field == "schema_version" and err.value.value == 2
    assert "1" in err.value.reason


# --- contact segments and the in-phase stencil -------------------------------------------


def test_contact_segments_on_hand_made_sequences():
    def segs(phase):
        return contact_segments(
            _record(np.arange(len(phase)) * H, phase, np.zeros((len(phase), 8)))
        )

    assert segs([1, 1, 2, 3, 3, 0, 0, 1, 2]) == [
        (0, 2, "flight"),
        (2, 5, "stance"),
        (5, 8, "flight"),
        (8, 9, "stance"),
    ]
    assert segs([3, 3, 2]) == [(0, 3, "stance")]
    assert segs([0]) == [(0, 1, "flight")]
    assert segs([2, 1]) == [(0, 1, "stance"), (1, 2, "flight")]
    assert all(type(a) is int and type(b) is int for a, b, _ in segs([0, 2, 2]))


Q1 = _poly(0.1, 0.3, -2.0, 7.0, 0.5)  # γ⃛ = 42 + 12 t
C2 = _poly(-0.2, 1.1, 0.4, -3.0)  # γ⃛ = −18
Q4 = _poly(0.05, 0.0, 0.0, 1.5, -2.0)  # γ⃛ = 9 − 48 t
T0 = 0.25


def _layout_record():
    """Flight, stance, a 4-row flight and a 5-row stance, with located event rows.

    Rows 0–9 every H from T0 and the located row at T0 + 9.25 H (flight, rows 0–10);
    stance rows 11–18 every H from there and the located row 0.5 H later (19); four
    flight rows from there (20–23); five stance rows from the last of them (24–28).
    """
    te1 = T0 + 9.25 * H
    te2 = te1 + 7.5 * H
    te3 = te2 + 3 * H
    return _gamma_record(
        [
            (FLIGHT, np.r_[T0 + np.arange(10) * H, te1], Q1),
            (STANCE, np.r_[te1 + np.arange(8) * H, te2], C2),
            (0, te2 + np.arange(4) * H, Q1),
            (3, te3 + np.arange(5) * H, Q4),
        ]
    ), (te1, te2, te3)


def test_leg_angle_jerk_per_segment():
    rec, (te1, te2, te3) = _layout_record()
    segs = leg_angle_jerk(rec)
    assert [(s["contact"], s["first_row"]) for s in segs] == [
        ("flight", 0),
        ("stance", 11),
        ("flight", 20),
        ("stance", 24),
    ]
    t1 = T0 + np.arange(2, 8) * H  # the centre 8 reaches the located row
    np.testing.assert_allclose(segs[0]["t"], t1, rtol=0, atol=1e-15)
    np.testing.assert_allclose(segs[0]["jerk"], 42 + 12 * t1, rtol=1e-10)
    t2 = te1 + np.arange(2, 6) * H
    np.testing.assert_allclose(segs[1]["t"], t2, rtol=0, atol=1e-15)
    np.testing.assert_allclose(segs[1]["jerk"], np.full(4, -18.0), rtol=1e-10)
    assert segs[2]["t"].size == 0 and segs[2]["jerk"].size == 0
    np.testing.assert_allclose(segs[3]["t"], [te3 + 2 * H], rtol=0, atol=1e-15)
    np.testing.assert_allclose(segs[3]["jerk"], [9 - 48 * (te3 + 2 * H)], rtol=1e-10)


def test_leg_angle_jerk_uses_the_channels_passed():
    rec, _ = _layout_record()
    g = np.zeros(rec.t.size)
    g[:11] = 2.0 * rec.t[:11] ** 3  # γ⃛ = 12 on the first flight
    segs = leg_angle_jerk(rec, {"gamma": g})
    np.testing.assert_allclose(segs[0]["jerk"], np.full(6, 12.0), rtol=1e-9)
    np.testing.assert_allclose(segs[1]["jerk"], np.zeros(4), atol=1e-9)


@pytest.mark.parametrize(
    "gap, centres",
    [
        (1 + 0.9e-6, [2, 3, 4, 5, 6, 7]),
        (1 - 0.9e-6, [2, 3, 4, 5, 6, 7]),
        (1 + 1.1e-6, [2, 7]),  # the step 4→5 is off: the centres 3–6 span it
        (1 - 1.1e-6, [2, 7]),
    ],
)
def test_stencil_spacing_tolerance(gap, centres):
    t = np.arange(10) * H
    t[5:] += (gap - 1) * H
    rec = _gamma_record([(STANCE, t, _poly(0.0, 0.0, 0.0, 2.0))])
    (seg,) = leg_angle_jerk(rec)
    np.testing.assert_array_equal(seg["t"], t[centres])
    np.testing.assert_allclose(seg["jerk"][[0, -1]], [12.0, 12.0], rtol=1e-9)


# --- in-phase statistics --------------------------------------------------------------------

J_F = 12.0 * np.arange(40, 44) * H  # γ = t⁴/2 at the centres 40–43: 7.5 … 8.0625


def _stats_record(failure=None, td=(8, 25, 38)):
    """Segments (global index k, t = kH): A flight 0–7, γ⃛ = 12; B stance 8–17, −6;
    C flight 18–24, 3; D stance 25–33, 5; E flight 34–37 (too short); F stance 38–45, 12t.
    """
    k = np.arange(46)
    t = k * H
    pieces = [
        (FLIGHT, t[0:8], _poly(0.0, 0.0, 0.0, 2.0)),
        (STANCE, t[8:18], _poly(0.3, 0.0, 0.0, -1.0)),
        (0, t[18:25], _poly(0.0, 0.1, 0.0, 0.5)),
        (3, t[25:34], _poly(0.0, 0.0, 0.0, 5 / 6)),
        (FLIGHT, t[34:38], _poly(1.0)),
        (STANCE, t[38:46], _poly(0.0, 0.0, 0.0, 0.0, 0.5)),
    ]
    events = [{"kind": "touchdown", "t": i * H, "row": i, "state": [0.0] * 8} for i in td]
    events.insert(1, {"kind": "liftoff", "t": 18 * H, "row": 18, "state": [0.0] * 8})
    return _gamma_record(pieces, events, failure)


def _summary(values):
    v = np.asarray(values, dtype=float)
    return {"peak": np.max(np.abs(v)), "rms": np.sqrt(np.mean(v**2)), "integral": H * np.sum(v**2)}


def test_jerk_stats_per_contact_state_and_per_hop():
    js = jerk_stats(_stats_record())
    sf2 = float(np.sum(J_F**2))
    flight = {
        "peak": 12.0,
        "rms": math.sqrt((4 * 144 + 3 * 9) / 7),
        "integral": (4 * 144 + 3 * 9) * H,
        "phases": 2,
        "peak_per_phase_median": 7.5,
    }
    stance = {
        "peak": 8.0625,
        "rms": math.sqrt((6 * 36 + 5 * 25 + sf2) / 15),
        "integral": (6 * 36 + 5 * 25 + sf2) * H,
        "phases": 3,
        "peak_per_phase_median": 6.0,  # of 6, 5, 8.0625
    }
    total = 4 * 144 + 3 * 9 + 6 * 36 + 5 * 25 + sf2
    hops = [
        (6.0, math.sqrt(27), 243 * H),  # B and C
        (5.0, 5.0, 125 * H),  # D (E has no stencil)
        (8.0625, math.sqrt(sf2 / 4), sf2 * H),  # F
    ]
    per_hop = {
        "peak": [h[0] for h in hops],
        "rms": [h[1] for h in hops],
        "integral": [h[2] for h in hops],
        "peak_median": 6.0,
        "rms_median": math.sqrt(27),
        "integral_median": sf2 * H,  # 242.37 H, between 125 H and 243 H
    }
    want = {
        "stance": stance,
        "flight": flight,
        "all": {
            "peak": 12.0,
            "rms": math.sqrt(total / 22),
            "integral": total * H,
            "per_hop": per_hop,
        },
    }
    _check(js, want, rtol=1e-9)


def test_jerk_stats_drops_the_last_hop_of_a_failed_run():
    per_hop = jerk_stats(_stats_record(failure={"reason": "fall"}))["all"]["per_hop"]
    want = {
        "peak": [6.0, 5.0],
        "rms": [math.sqrt(27), 5.0],
        "integral": [243 * H, 125 * H],
        "peak_median": 5.5,
        "rms_median": (math.sqrt(27) + 5.0) / 2,
        "integral_median": 184 * H,
    }
    _check(per_hop, want, rtol=1e-9)


def test_jerk_stats_without_touchdowns_or_stencils():
    js = jerk_stats(_stats_record(td=()))
    empty = {"peak": [], "rms": [], "integral": []}
    empty |= {"peak_median": NAN, "rms_median": NAN, "integral_median": NAN}
    _check(js["all"]["per_hop"], empty)
    assert js["all"]["peak"] == pytest.approx(12.0, rel=1e-9)
    # only short segments: no stencil anywhere, but touchdowns
    t = np.arange(8) * H
    rec = _gamma_record(
        [(FLIGHT, t[:4], _poly(0.0, 1.0)), (STANCE, t[4:], _poly(0.0, 1.0))],
        events=[{"kind": "touchdown", "t": t[4], "row": 4, "state": [0.0] * 8}],
    )
    nothing = {"peak": NAN, "rms": NAN, "integral": NAN, "phases": 0}
    _check(
        jerk_stats(rec),
        {
            "stance": nothing,
            "flight": nothing,
            "all": {"peak": NAN, "rms": NAN, "integral": NAN, "per_hop": empty},
        },
    )


def test_a_stencil_centred_on_a_touchdown_belongs_to_the_hop_it_starts():
    t = np.arange(12) * H
    rec = _gamma_record(
        [(FLIGHT, t, _poly(0.0, 0.0, 0.0, 0.0, 0.5))],  # γ⃛ = 12 t at the centres 2–9
        events=[{"kind": "touchdown", "t": 5 * H, "row": 5, "state": [0.0] * 8}],
    )
    hop = jerk_stats(rec)["all"]["per_hop"]
    j = 12 * np.arange(5, 10) * H
    assert hop["peak"] == [pytest.approx(12 * 9 * H, rel=1e-9)]
    assert hop["integral"] == [pytest.approx(H * np.sum(j**2), rel=1e-9)]


# --- resampling and the paper's metric ----------------------------------------------------

GA = _poly(0.2, -0.5, 3.0, 4.0)
GB = _poly(-0.1, 2.0, -1.0, 6.0)
GD = _poly(0.4, 0.7, -5.0, 2.5)
GF = _poly(0.0, 1.3, 0.5, -0.8)


def _resample_record():
    """Phases holding 4, 1, 0, 3, 1 and 2 grid times, rows off the grid (t − T0 in H):

    A flight 0, .7, 1.9, 3.1, 3.5 | B stance 3.5, 4.25 | C flight 4.25, 4.75 (no grid
    time) | D stance 4.75, 5.5, 5.5, 6, 7, 7.2 | E flight 8 alone, γ = 0.9 | F stance
    8.5, 9, 9.7, 10 − 5e-7 (the last grid time, 10, is clipped to it).
    """
    r = [
        (FLIGHT, [0, 0.7, 1.9, 3.1, 3.5], GA),
        (STANCE, [3.5, 4.25], GB),
        (0, [4.25, 4.75], GA),
        (3, [4.75, 5.5, 5.5, 6, 7, 7.2], GD),
        (FLIGHT, [8.0], _poly(0.9)),
        (STANCE, [8.5, 9, 9.7, 10 - 5e-7], GF),
    ]
    return _gamma_record([(c, T0 + np.array(x) * H, g) for c, x, g in r])


def test_resampled_leg_angle_is_the_phase_that_holds_each_grid_time():
    grid, g = resampled_leg_angle(_resample_record())
    np.testing.assert_allclose(grid, T0 + np.arange(11) * H, rtol=0, atol=1e-15)
    tg = T0 + np.arange(11) * H
    want = np.r_[
        GA[0](tg[:4]), GB[0](tg[4]), GD[0](tg[5:8]), 0.9, GF[0](tg[9]), GF[0](T0 + (10 - 5e-7) * H)
    ]
    np.testing.assert_allclose(g, want, rtol=0, atol=1e-14)


@pytest.mark.parametrize(
    "span, n",
    [(10.0, 11), (10 - 5e-7, 11), (10 - 5e-6, 10), (10.5, 11), (0.0, 1), (0.9999995, 2)],
)
def test_resampled_grid_length_and_tolerance(span, n):
    rec = _gamma_record([(FLIGHT, [T0, T0 + span * H], _poly(0.3, 0.2))])
    grid, g = resampled_leg_angle(rec)
    np.testing.assert_allclose(grid, T0 + np.arange(n) * H, rtol=0, atol=1e-15)
    np.testing.assert_allclose(g, 0.3 + 0.2 * np.minimum(grid, T0 + span * H), rtol=1e-14)


def test_resampled_leg_angle_uses_the_channels_passed():
    rec = _resample_record()
    ch = {"gamma": np.full(rec.t.size, 0.5), "dgamma": np.zeros(rec.t.size)}
    _, g = resampled_leg_angle(rec, ch)
    np.testing.assert_allclose(g, 0.5, rtol=0, atol=1e-15)
    pj = paper_jerk(rec, ch)
    np.testing.assert_allclose(pj["jerk"], 0.0, atol=1e-8)


def test_paper_jerk_of_a_kink_on_a_cubic():
    """γ = t³/2 (γ⃛ = 3) with a kink Δ = 0.01 rad/s at t_e = 9.25 H: the four stencils
    centred 8, 9, 10, 11 read 3 + Δ·[0.75, 0.25, −0.75, −0.25]/(2H²), all others 3."""
    d, te = 0.01, 9.25 * H

    def stance(t):
        return 0.5 * t**3 + d * (t - te)

    def dstance(t):
        return 1.5 * t**2 + d

    rec = _gamma_record(
        [
            (FLIGHT, np.r_[np.arange(10) * H, te], _poly(0.0, 0.0, 0.0, 0.5)),
            (STANCE, te + np.arange(11) * H, (stance, dstance)),
        ],
        events=[{"kind": "touchdown", "t": te, "row": 11, "state": [0.0] * 8}],
    )
    pj = paper_jerk(rec)
    np.testing.assert_allclose(pj["t"], np.arange(2, 18) * H, rtol=0, atol=1e-15)
    want = np.full(16, 3.0)
    want[6:10] += d * np.array([0.75, 0.25, -0.75, -0.25]) / (2 * H**2)  # 15.36, 5.12
    np.testing.assert_allclose(pj["jerk"], want, rtol=0, atol=1e-8)
    peak = 3 + 15.36
    _check(pj["touchdown"], {"values": [peak], "max": peak, "median": peak}, rtol=1e-10)
    _check(pj["liftoff"], {"values": [], "max": NAN, "median": NAN})
    assert pj["peak"] == pytest.approx(peak, rel=1e-10)
    assert pj["peak_between_events"] == pytest.approx(3.0, rel=1e-9)
    assert set(pj) == {"t", "jerk", "touchdown", "liftoff", "peak", "peak_between_events"}


def _quartic_record(n, t4, events):
    t = np.arange(n) * H
    quartic = (lambda t: 0.5 * (t - t4) ** 4, lambda t: 2 * (t - t4) ** 3)
    return _gamma_record([(FLIGHT, t, quartic)], events)


def test_paper_jerk_per_event_peaks_and_the_stencils_between_events():
    """γ = (t − 16H)⁴/2: γ⃛ = u·(k − 16) at the centre k, u = 12 H; the peak is negative."""
    u = 12 * H
    ev = [("touchdown", 26.5), ("touchdown", 15.25), ("liftoff", 3.0), ("touchdown", 20.0)]
    ev.append(("liftoff", 100.0))  # no stencil near it
    events = [{"kind": k, "t": x * H, "row": 0, "state": [0.0] * 8} for k, x in ev]
    pj = paper_jerk(_quartic_record(31, 16 * H, events))
    np.testing.assert_allclose(pj["jerk"], u * (np.arange(2, 29) - 16), rtol=0, atol=1e-8)
    # near 26.5: centres 25–28; 15.25: 14–17; 20: 18–22; 3: 2–5
    _check(pj["touchdown"], {"values": [12 * u, 2 * u, 6 * u], "max": 12 * u, "median": 6 * u})
    _check(pj["liftoff"], {"values": [14 * u], "max": 14 * u, "median": 14 * u})
    assert pj["peak"] == pytest.approx(14 * u, rel=1e-9)  # |γ⃛| at the centre 2
    assert pj["peak_between_events"] == pytest.approx(10 * u, rel=1e-9)  # centre 6


def test_paper_jerk_reach_includes_a_stencil_exactly_two_steps_away():
    reach = 2 * H * (1 + 1e-6)
    for te, last in ((4 * H - reach, 4), (4 * H - 2 * H * (1 + 2e-6), 3)):
        events = [{"kind": "liftoff", "t": te, "row": 0, "state": [0.0] * 8}]
        pj = paper_jerk(_quartic_record(13, 0.0, events))  # γ⃛ = 12 t
        assert pj["liftoff"]["values"] == [pytest.approx(12 * last * H, rel=1e-9)]
        assert pj["peak_between_events"] == pytest.approx(12 * 10 * H, rel=1e-9)


def test_paper_jerk_of_a_record_too_short_for_a_stencil():
    events = [{"kind": "touchdown", "t": H, "row": 1, "state": [0.0] * 8}]
    pj = paper_jerk(_quartic_record(4, 0.0, events))
    assert pj["t"].size == 0 and pj["jerk"].size == 0
    _check(
        {k: v for k, v in pj.items() if k not in ("t", "jerk")},
        {
            "touchdown": {"values": [], "max": NAN, "median": NAN},
            "liftoff": {"values": [], "max": NAN, "median": NAN},
            "peak": NAN,
            "peak_between_events": NAN,
        },
    )


# --- jumps, effort, actuation ---------------------------------------------------------------


def _channel_dict(n):
    k = np.arange(n, dtype=float)
    return {
        "stance": np.array([False, True, True, False, True, False, False, True])[:n],
        "dgamma": k**2,
        "ddgamma": -3.0 * k,
        "F": np.array([0.0, 5.0, 7.0, 0.0, 2.0, 0.0, 0.0, 11.0])[:n],
        "tau": np.array([0.1, -0.4, 0.3, 0.2, -0.9, 0.05, 0.0, 0.6])[:n],
        "F_act": np.array([9.0, -1.5, 2.5, -8.0, 0.5, 3.0, 0.0, -4.0])[:n],
        "grf_n": np.array([-50.0, 4.0, 1.5, -60.0, 2.5, 0.0, 0.0, 6.0])[:n],
    }


def test_phase_jumps_are_after_minus_before_at_each_event_row():
    n = 8
    events = [
        {"kind": "touchdown", "row": 1},
        {"kind": "liftoff", "row": 3},
        {"kind": "touchdown", "row": 0},  # no row before it: skipped
        {"kind": "touchdown", "row": 4},
        {"kind": "liftoff", "row": 7},
        {"kind": "liftoff", "row": 8},  # past the record: skipped
    ]
    rec = _record(np.arange(n) * H, [1] * n, np.zeros((n, 8)), events=events)
    ch = _channel_dict(n)
    d = phase_jumps(rec, ch)
    want_td = {
        "dgamma": {"values": [1.0, 7.0], "max_abs": 7.0},
        "ddgamma": {"values": [-3.0, -3.0], "max_abs": 3.0},
        "F": {"values": [5.0, 2.0], "max_abs": 5.0},
        "tau": {"values": [-0.5, -1.1], "max_abs": 1.1},
    }
    want_lo = {
        "dgamma": {"values": [5.0, 13.0], "max_abs": 13.0},
        "ddgamma": {"values": [-3.0, -3.0], "max_abs": 3.0},
        "F": {"values": [-7.0, 11.0], "max_abs": 11.0},
        "tau": {"values": [-0.1, 0.6], "max_abs": 0.6},
    }
    _check(d, {"touchdown": want_td, "liftoff": want_lo}, rtol=1e-12, atol=1e-15)
    assert type(d["touchdown"]["tau"]["values"]) is list
    empty = phase_jumps(_record(np.arange(n) * H, [1] * n, np.zeros((n, 8))), ch)
    nothing = {name: {"values": [], "max_abs": NAN} for name in ("dgamma", "ddgamma", "F", "tau")}
    _check(empty, {"touchdown": nothing, "liftoff": nothing})


def test_phase_jumps_from_the_record_channels():
    """Touchdown of the mixed record at row 2: γ̇ from the flight's −0.2 to the stance's −1.3."""
    rec, state, u = _mixed_record()
    rec.events.append({"kind": "touchdown", "row": 2})
    rec.events.append({"kind": "liftoff", "row": 4})
    want = _expected_channels(state, u, [0.0] * 6)
    d = phase_jumps(rec)
    for name in ("dgamma", "ddgamma", "F", "tau"):
        w = want[name]
        assert d["touchdown"][name]["values"] == [pytest.approx(w[2] - w[1], rel=1e-12)]
        assert d["liftoff"][name]["values"] == [pytest.approx(w[4] - w[3], rel=1e-12)]


def test_effort_stats_per_contact_state():
    ch = _channel_dict(8)
    rec = _record(np.arange(8) * H, [1] * 8, np.zeros((8, 8)))  # its own channels: all 0
    want = {
        "stance": {  # rows 1, 2, 4, 7
            "tau": {"peak": 0.9, "rms": math.sqrt((0.16 + 0.09 + 0.81 + 0.36) / 4)},
            "F": {"peak": 11.0, "rms": math.sqrt((25 + 49 + 4 + 121) / 4)},
            "F_act": {"peak": 4.0, "rms": math.sqrt((2.25 + 6.25 + 0.25 + 16) / 4)},
        },
        "flight": {  # rows 0, 3, 5, 6
            "tau": {"peak": 0.2, "rms": math.sqrt((0.01 + 0.04 + 0.0025) / 4)},
            "F": {"peak": 0.0, "rms": 0.0},
            "F_act": {"peak": 9.0, "rms": math.sqrt((81 + 64 + 9) / 4)},
        },
    }
    _check(effort_stats(rec, ch), want, rtol=1e-12)
    only_flight = {k: v[[0, 3]] for k, v in ch.items()}
    got = effort_stats(rec, only_flight)
    _check(got["stance"], {k: {"peak": NAN, "rms": NAN} for k in ("tau", "F", "F_act")})
    _check(got["flight"]["F_act"], {"peak": 9.0, "rms": math.sqrt((81 + 64) / 2)})


def test_effort_stats_from_the_record_channels():
    rec, state, u = _mixed_record()
    want = _expected_channels(state, u, [0.0] * 6)
    e = effort_stats(rec)
    f = np.array(want["F"])[[2, 3, 5]]
    assert e["stance"]["F"]["rms"] == pytest.approx(np.sqrt(np.mean(f**2)), rel=1e-12)
    assert e["flight"]["tau"]["peak"] == pytest.approx(0.04, rel=1e-12)
    assert e["flight"]["F_act"] == {"peak": 0.0, "rms": 0.0}


def test_actuation_stats_counts_each_flag_and_the_commanded_peaks():
    n = 8
    u_cmd = np.array(
        [[30.0, 0.2], [-6.0, 0.1], [4.0, -0.7], [50.0, 0.3], [5.5, 0.0], [0, 0], [0, 0], [-2, 0.5]]
    )
    act = np.array([1, 1, 1, 2, 2, 4, 0, 3], dtype=np.int8)  # F_act: 0,1,2,7; tau: 3,4,7
    rec = _record(np.arange(n) * H, [1] * n, np.zeros((n, 8)), u_command=u_cmd, actuation=act)
    got = actuation_stats(rec, _channel_dict(n))
    want = {
        "steps": 8,
        "F_act_saturated": 4,
        "tau_saturated": 3,
        "unloaded": 1,
        "peak_commanded_tau": 0.7,
        "peak_commanded_F_act": 6.0,  # stance rows 1, 2, 4, 7 only
        "min_normal_force": 1.5,  # stance rows only
    }
    _check(got, want)
    assert all(type(got[k]) is int for k in ("steps", "F_act_saturated", "unloaded"))
    ch = {k: v[[0, 3]] for k, v in _channel_dict(n).items()}  # no stance row
    rec2 = _record([0.0, H], [1, 1], np.zeros((2, 8)), u_command=u_cmd[[0, 3]], actuation=act[:2])
    got = actuation_stats(rec2, ch)
    assert math.isnan(got["peak_commanded_F_act"]) and math.isnan(got["min_normal_force"])
    assert got["peak_commanded_tau"] == 0.3 and got["steps"] == 2


@pytest.mark.parametrize("missing", ["actuation", "u_command", "both"])
def test_actuation_stats_of_an_older_record(missing):
    arrays = {"u_command": np.zeros((3, 2)), "actuation": np.zeros(3, dtype=np.int8)}
    for k in ("actuation", "u_command") if missing == "both" else (missing,):
        arrays.pop(k)
    rec = _record(np.arange(3) * H, [1, 2, 2], np.zeros((3, 8)), **arrays)
    got = actuation_stats(rec, _channel_dict(3))
    _check(got, {"steps": 3, "F_act_saturated": NAN, "tau_saturated": NAN, "unloaded": NAN})


# --- tracking and run totals ---------------------------------------------------------------


def _state(**kw):
    s = [0.0] * 8
    for i, v in kw.items():
        s[int(i[1:])] = v
    return s


# touchdown angle errors per hop: the worst of the tail differs for 9, 10, 11, 12 skipped hops
TD_ERR = [0.02, -0.015, 0.01, 0.003, -0.004, 0.005, -0.006, 0.002, 0.001, -0.009, 0.008, -0.0035]
TD_ERR += [0.0025]


def _hop_events(n_hops):
    """start (γ_d 0.30), then per hop i: touchdown, liftoff (γ_d = 0.30 + 0.01 (i+1)), apex."""
    ev = [{"kind": "start", "t": 0.0, "row": 0, "state": _state(), "gamma_d": 0.30}]
    for i in range(n_hops):
        gd = 0.30 + 0.01 * i
        ev.append({"kind": "touchdown", "t": i + 0.2, "row": 0,
                   "state": _state(s4=gd + TD_ERR[i], s6=0.002 * i * i)})  # fmt: skip
        ev.append({"kind": "liftoff", "t": i + 0.5, "row": 0, "state": _state(),
                   "gamma_d": gd + 0.01})  # fmt: skip
        ev.append({"kind": "apex", "t": i + 0.8, "row": 0,
                   "state": _state(s1=0.8 + 0.01 * (i - 6), s2=0.4 - 0.02 * (i - 3))})  # fmt: skip
    return ev


def _tracking_record(n_hops=13):
    state = np.zeros((4, 8))
    state[:, 4] = [0.9, -0.2, 0.1, -0.3]  # γ in flight, ψ in stance
    state[:, 6] = [0.05, 0.7, -0.4, 0.01]  # ψ in flight, x_f in stance
    return _record(np.arange(4) * H, [1, 2, 3, 0], state, events=_hop_events(n_hops))


def _pack(v, settle):
    v = [float(x) for x in v]
    tail = [abs(x) for x in v[settle:]]
    return {
        "values": v,
        "max_abs_settled": max(tail) if tail else NAN,
        "max_abs": max(abs(x) for x in v) if v else NAN,
    }


def _tracking_expected(n_hops, settle, apex=0.8, dx=0.4):
    td = TD_ERR[:n_hops]
    h = [0.8 + 0.01 * (i - 6) - apex for i in range(n_hops)]
    v = [0.4 - 0.02 * (i - 3) - dx for i in range(n_hops)]
    psi = [0.002 * i * i for i in range(n_hops)]
    drift = [0.002 * (2 * i + 1) for i in range(n_hops - 1)]
    return {
        "touchdown_angle_error": _pack(td, settle),
        "apex_height_error": _pack(h, settle),
        "apex_speed_error": _pack(v, settle),
        "psi_touchdown": _pack(psi, settle),
        "psi_drift": _pack(drift, settle),
        "max_abs_psi": 0.2,  # |ψ| of the stance row 1; not γ (0.9) nor x_f (0.7)
    }


@pytest.mark.parametrize("settle", [0, 3, 11, 12, 13])
def test_tracking_errors_and_the_settled_tail(settle):
    got = tracking(_tracking_record(), settle=settle)
    _check(got, _tracking_expected(13, settle), rtol=1e-12, atol=1e-15)


def test_tracking_default_settle_is_ten_hops_and_the_default_gait():
    """13 hops: the default tail starts at hop 10 (not 9 or 11)."""
    rec = _tracking_record()
    got = tracking(rec)
    _check(got, _tracking_expected(13, 10), rtol=1e-12, atol=1e-15)
    # the settled worst touchdown error differs between 9, 10 and 11 skipped hops
    assert got["touchdown_angle_error"]["max_abs_settled"] == pytest.approx(0.008)
    gait = GaitTarget(dx=0.5, apex=0.75)
    _check(tracking(rec, gait, 10), _tracking_expected(13, 10, 0.75, 0.5), atol=1e-15)


def test_max_abs_psi_reads_psi_in_each_phase_layout():
    """ψ is column 6 in flight and column 4 in stance; the other columns are larger."""
    state = np.zeros((4, 8))
    state[:, 4] = [0.9, -0.2, 0.1, -0.3]  # γ in flight, ψ in stance
    state[:, 5] = [0.8, 0.95, 0.85, 0.75]
    state[:, 6] = [-0.45, 0.7, -0.6, 0.01]  # ψ in flight, x_f in stance
    state[:, 7] = [0.65, 0.0, 0.0, 0.55]
    rec = _record(np.arange(4) * H, [1, 2, 3, 0], state)
    assert tracking(rec)["max_abs_psi"] == 0.45
    rec.state[0, 6] = 0.05
    assert tracking(rec)["max_abs_psi"] == 0.2


def test_tracking_takes_gamma_d_only_from_start_and_liftoff():
    ev = [
        {"kind": "touchdown", "t": 0.1, "row": 0, "state": _state(s4=0.5)},  # no γ_d yet
        {"kind": "liftoff", "t": 0.2, "row": 0, "state": _state()},  # no γ_d: keeps none
        {"kind": "touchdown", "t": 0.3, "row": 0, "state": _state(s4=0.6)},
        {"kind": "start", "t": 0.4, "row": 0, "state": _state(), "gamma_d": 0.25},
        {"kind": "apex", "t": 0.5, "row": 0, "state": _state(s1=0.9), "gamma_d": 9.0},
        {"kind": "touchdown", "t": 0.6, "row": 0, "state": _state(s4=0.3), "gamma_d": 8.0},
        {"kind": "liftoff", "t": 0.7, "row": 0, "state": _state(), "gamma_d": 0.125},
        {"kind": "touchdown", "t": 0.8, "row": 0, "state": _state(s4=0.1)},
    ]
    rec = _record([0.0], [1], np.zeros((1, 8)), events=ev)
    got = tracking(rec, settle=0)
    assert got["touchdown_angle_error"]["values"] == [pytest.approx(0.05), pytest.approx(-0.025)]
    assert got["apex_height_error"]["values"] == [pytest.approx(0.1)]
    assert got["psi_touchdown"]["values"] == [0.0] * 4
    assert got["max_abs_psi"] == 0.0
    empty = tracking(_record([0.0], [1], np.zeros((1, 8))))
    _check(empty["psi_drift"], {"values": [], "max_abs_settled": NAN, "max_abs": NAN})


def test_run_totals_counts():
    ev = [
        {"kind": "start", "t": 0.0, "row": 0, "state": [], "replans": 1},
        {"kind": "touchdown", "solve_time": 0.004, "cut": 0.001, "fallback": 0.0, "replans": 2},
        {"kind": "liftoff", "solve_time": 0.010, "overrun": 0.0011, "plan_feasible": 0.0},
        {"kind": "touchdown", "solve_time": 0.001, "late": -0.5, "plan_feasible": 1.0},
        {"kind": "liftoff", "cut": 0.0015, "fallback": 2.0, "replans": 3.0},
        {"kind": "touchdown", "solve_time": 0.002, "cut": 0.0005, "plan_feasible": 0.0},
        {"kind": "apex", "solve_time": 9.0, "fallback": 1.0},
    ]
    failure = {"reason": "slip", "t": 1.5, "phase": "loading"}
    rec = _record([0.5, 1.0, 1.5], [1, 2, 2], np.zeros((3, 8)), events=ev, failure=failure)
    got = run_totals(rec)
    want = {
        "hops": 2,
        "duration_s": 1.5,
        "failure": failure,
        "wall_time_s": 2.5,
        "controller": {"name": "hand", "gain": 3.0},
        "compute_touchdown": {"count": 3, "median_s": 0.002, "max_s": 0.004},
        "compute_liftoff": {"count": 1, "median_s": 0.010, "max_s": 0.010},
        "n_cut": 1,  # 0.001 is not past the 1 ms tolerance, 0.0015 is
        "max_cut_s": 0.0015,
        "n_overrun": 1,
        "max_overrun_s": 0.0011,
        "n_late": 0,
        "max_late_s": -0.5,
        "n_fallback": 2,
        "n_replans": 6,
        "n_infeasible_plans": 2,
    }
    _check(got, want)
    bare = run_totals(_record([0.0, 0.25], [1, 1], np.zeros((2, 8))))
    assert bare["compute_touchdown"] == {"count": 0} and bare["compute_liftoff"] == {"count": 0}
    assert bare["duration_s"] == 0.25 and bare["hops"] == 0 and bare["failure"] is None
    for key in ("cut", "overrun", "late"):
        assert bare[f"n_{key}"] == 0 and bare[f"max_{key}_s"] == 0.0
    assert bare["n_fallback"] == bare["n_replans"] == bare["n_infeasible_plans"] == 0


# --- summary ----------------------------------------------------------------------------


def test_summarize_assembles_the_metrics():
    rec = _stats_record()
    rec.events += _hop_events(2)
    measured = 0.25 * rec.t**3  # γ⃛ = 1.5 wherever the stencil is valid
    rec.measured_gamma = measured
    gait = GaitTarget(dx=0.3, apex=0.7)
    s = summarize(rec, gait, settle=1)
    assert set(s) == {
        "totals", "jerk", "paper_jerk", "jumps", "effort", "actuation", "tracking",
        "jerk_measured",
    }  # fmt: skip
    assert set(s["paper_jerk"]) == {"touchdown", "liftoff", "peak", "peak_between_events"}
    assert s["jerk"]["all"]["peak"] == pytest.approx(12.0, rel=1e-9)
    assert s["tracking"]["apex_height_error"]["values"] == [
        pytest.approx(0.8 + 0.01 * (i - 6) - 0.7) for i in range(2)
    ]
    assert s["tracking"]["apex_speed_error"]["max_abs_settled"] == pytest.approx(0.14)
    assert s["totals"]["hops"] == 3  # one liftoff of the record, two of the hop events
    nan_counts = {"F_act_saturated": NAN, "tau_saturated": NAN, "unloaded": NAN}
    _check(s["actuation"], {"steps": 46} | nan_counts)
    # the liftoff at row 18: γ̇ of C (0.1 + 1.5 t²) after, of B (−3 t²) before
    t18, t17 = 18 * H, 17 * H
    lo = s["jumps"]["liftoff"]["dgamma"]["values"]
    assert lo == [pytest.approx(0.1 + 1.5 * t18**2 + 3 * t17**2, rel=1e-12)]
    assert s["jumps"]["touchdown"]["dgamma"]["values"] == [
        pytest.approx(-3 * (8 * H) ** 2 - 6 * (7 * H) ** 2, rel=1e-12),
        pytest.approx(2.5 * (25 * H) ** 2 - 0.1 - 1.5 * (24 * H) ** 2, rel=1e-12),
        pytest.approx(2 * (38 * H) ** 3, rel=1e-12),
    ]  # (the hop events' rows are 0: no row before them)
    m = s["jerk_measured"]
    assert m["label"] == MEASURED_JERK_LABEL
    assert m["stance"]["phases"] == 3 and m["flight"]["phases"] == 2
    assert m["all"]["peak"] == pytest.approx(1.5, rel=1e-9)
    assert m["all"]["rms"] == pytest.approx(1.5, rel=1e-9)
    assert m["all"]["integral"] == pytest.approx(1.5**2 * 22 * H, rel=1e-9)
    assert s["effort"]["stance"]["F"]["peak"] == pytest.approx(0.0, abs=1e-9)
    assert s["effort"]["flight"]["F"] == {"peak": 0.0, "rms": 0.0}
    rec.measured_gamma = None
    assert "jerk_measured" not in summarize(rec)
    assert json.dumps(summarize(rec, settle=0))


# --- apex map and return map ---------------------------------------------------------------


def test_apex_vector_component_order():
    assert APEX_COMPONENTS == ("y", "dx", "gamma", "dgamma", "psi", "dpsi")
    z = apex_vector({"kind": "apex", "state": [10.0, 11.0, 12.0, 13.0, 14.0, 15.0, 16.0, 17.0]})
    assert z.tolist() == [11.0, 12.0, 14.0, 15.0, 16.0, 17.0]


class _StubSimulator:
    """Stands for :func:`simulate`: records its arguments, returns a canned record."""

    def __init__(self, events, failure=None):
        self.events, self.failure, self.calls = events, failure, []

    def __call__(self, controller, params=None, config=None, noise=None, seed=0, initial=None,
                 gait=None):  # fmt: skip
        self.calls.append(dict(controller=controller, params=params, config=config,
                               noise=noise, seed=seed, initial=initial, gait=gait))  # fmt: skip
        return _record([0.0], [1], np.zeros((1, 8)), events=self.events, failure=self.failure)


def _apex(*s):
    return {"kind": "apex", "t": 0.0, "row": 0, "state": list(s)}


def test_apex_map_runs_one_hop_from_the_apex_state(monkeypatch):
    stub = _StubSimulator([_apex(*range(8)), _apex(0.0, 0.81, 0.42, 0.0, 0.1, -0.2, 0.01, 0.3)])
    monkeypatch.setattr(metrics, "simulate", stub)
    made = []

    def make():
        made.append(object())
        return made[-1]

    z = np.array([0.8, 0.4, 0.15, -0.5, 0.02, 0.1])
    out = apex_map(make, z, P)
    assert out.tolist() == [0.81, 0.42, 0.1, -0.2, 0.01, 0.3]
    (call,) = stub.calls
    assert call["controller"] is made[0] and len(made) == 1
    assert call["params"] is P
    assert call["config"] == SimConfig(hops=1) and call["config"].dt == 1e-4
    assert call["initial"] == InitialState("descent", (0.0, 0.8, 0.4, 0.0, 0.15, -0.5, 0.02, 0.1))
    assert call["noise"] is None and call["seed"] == 0 and call["gait"] is None
    apex_map(make, z, None, dt=2e-4)
    assert stub.calls[1]["config"] == SimConfig(dt=2e-4, hops=1)
    assert stub.calls[1]["params"] is None


@pytest.mark.parametrize("failure, events", [({"reason": "fall"}, [_apex(*range(8))]), (None, [])])
def test_apex_map_raises_when_the_hop_fails(monkeypatch, failure, events):
    monkeypatch.setattr(metrics, "simulate", _StubSimulator(events, failure))
    with pytest.raises(RuntimeError, match="failed"):
        apex_map(lambda: None, [0.8, 0.4, 0.0, 0.0, 0.0, 0.0])


# an affine return map with eigenvalues 0.5 ± 0.25i, 0.75, −0.5, 0.125, 0.25 (dyadic entries)
A = np.array(
    [
        [0.5, 0.25, 0.0, 0.0, 0.0, 0.125],
        [-0.25, 0.5, 0.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.75, 0.0, 0.0, 0.5],
        [0.0, 0.0, 0.0, -0.5, 0.25, 0.0],
        [0.0, 0.0, 0.0, 0.0, 0.125, 0.0],
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.25],
    ]
)
B = np.array([0.5, -0.25, 0.125, 0.75, 0.0625, -0.5])
EIG = [0.5 + 0.25j, 0.5 - 0.25j, 0.75, -0.5, 0.125, 0.25]


class _StubMap:
    """P(z) = A z + B + cubic ⊙ z³, counting its calls."""

    def __init__(self, a=A, cubic=None):
        self.a, self.cubic, self.calls = a, np.zeros(6) if cubic is None else cubic, []

    def __call__(self, make_controller, z, params=None):
        self.calls.append((make_controller, params))
        z = np.asarray(z)
        return self.a @ z + B + self.cubic * z**3


def _sorted_eigs(res):
    lam = [complex(re, im) for re, im in res["eigenvalues"]]
    return sorted(lam, key=lambda v: (v.real, v.imag))


def test_return_map_analysis_of_an_affine_map(monkeypatch):
    stub = _StubMap()
    monkeypatch.setattr(metrics, "apex_map", stub)
    z0 = [0.8, 0.4, 0.1, 0.0, 0.0, 0.2]
    res = return_map_analysis("make", z0, P, iterations=2, newton_steps=1)
    zstar = np.linalg.solve(np.eye(6) - A, B)
    assert res["components"] == ["y", "dx", "gamma", "dgamma", "psi", "dpsi"]
    np.testing.assert_allclose(res["fixed_point"], zstar, rtol=0, atol=1e-10)
    assert 0 <= res["residual"] < 1e-10
    np.testing.assert_allclose(res["jacobian"], A, rtol=0, atol=1e-10)
    want = sorted(EIG, key=lambda v: (v.real, v.imag))
    np.testing.assert_allclose(_sorted_eigs(res), want, rtol=0, atol=1e-9)
    assert res["spectral_radius"] == pytest.approx(0.75, abs=1e-9)
    assert all(c == ("make", P) for c in stub.calls)
    assert len(stub.calls) == 2 + 12 + (1 + 12) + 1
    json.dumps(res)


def test_return_map_iterations_without_newton(monkeypatch):
    stub = _StubMap()
    monkeypatch.setattr(metrics, "apex_map", stub)
    z0 = [1, 0, 0, 0, 0, 0]  # ints, as a user may pass them
    res = return_map_analysis(None, z0, iterations=3, newton_steps=0)
    z = np.array(z0, dtype=float)
    for _ in range(3):
        z = A @ z + B
    np.testing.assert_allclose(res["fixed_point"], z, rtol=1e-14, atol=1e-15)
    assert res["residual"] == pytest.approx(np.max(np.abs(A @ z + B - z)), rel=1e-12)
    assert len(stub.calls) == 3 + 12 + 1
    assert all(c == (None, None) for c in stub.calls)
    res = return_map_analysis(None, z0, iterations=0, newton_steps=0)
    assert res["fixed_point"] == [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]


def test_return_map_defaults_are_eight_hops_and_one_newton_step(monkeypatch):
    stub = _StubMap()
    monkeypatch.setattr(metrics, "apex_map", stub)
    res = return_map_analysis(None, [0.0] * 6)
    assert len(stub.calls) == 8 + 12 + (1 + 12) + 1
    np.testing.assert_allclose(res["fixed_point"], np.linalg.solve(np.eye(6) - A, B), atol=1e-10)


def test_return_map_jacobian_central_differences_and_default_steps(monkeypatch):
    """For z³ a central difference of step h reads 3z² + h²: the steps show through."""
    monkeypatch.setattr(metrics, "apex_map", _StubMap(cubic=np.ones(6)))
    z0 = np.array([0.5, -0.25, 0.75, 0.125, -0.5, 0.25])
    h = np.array([1e-4, 1e-4, 1e-4, 1e-3, 1e-4, 1e-3])  # the documented FD_STEPS
    want = A + np.diag(3 * z0**2 + h**2)
    res = return_map_analysis(None, z0, iterations=0, newton_steps=0)
    np.testing.assert_allclose(res["jacobian"], want, rtol=0, atol=2e-11)
    steps = (1e-2, 2e-2, 1e-3, 5e-3, 1e-2, 4e-2)
    res = return_map_analysis(None, z0, iterations=0, newton_steps=0, steps=steps)
    want = A + np.diag(3 * z0**2 + np.square(steps))
    np.testing.assert_allclose(res["jacobian"], want, rtol=0, atol=1e-11)
    assert res["residual"] == pytest.approx(np.max(np.abs(A @ z0 + B + z0**3 - z0)), rel=1e-12)


def test_return_map_newton_stops_on_a_singular_jacobian(monkeypatch):
    a = A.copy()
    a[0] = [1.0, 0, 0, 0, 0, 0]  # P₀(z) = z₀ + B₀: J − I has a zero row
    a[:, 0] = [1.0, 0, 0, 0, 0, 0]
    monkeypatch.setattr(metrics, "apex_map", _StubMap(a=a))
    z0 = [0.5, 0.25, 0.0, 0.0, 0.0, 0.0]
    res = return_map_analysis(None, z0, iterations=1, newton_steps=2, steps=(2.0**-10,) * 6)
    z1 = a @ np.array(z0) + B
    np.testing.assert_array_equal(res["fixed_point"], z1)
    np.testing.assert_array_equal(res["jacobian"], a)
    assert res["residual"] == pytest.approx(np.max(np.abs(a @ z1 + B - z1)))
    assert res["spectral_radius"] == pytest.approx(1.0)
