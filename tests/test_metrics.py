"""Metrics: jerk stencils against an exact cubic, jumps at phase changes, return map."""

from __future__ import annotations

import numpy as np
import pytest
from sim_runs import run

import trajlib as tl
from trajlib.sim.controllers import BVPController
from trajlib.sim.metrics import (
    apex_vector,
    effort_stats,
    leg_angle_jerk,
    phase_jumps,
    return_map_analysis,
    summarize,
)
from trajlib.sim.noise import MEASURED_SIGNALS
from trajlib.sim.simulate import SimRecord

DT = 1e-4


def _synthetic(gamma_fn, n_flight=60, n_stance=60, params=None):
    """A record whose flight rows carry γ(t); stance rows follow with a γ̈ jump."""
    params = params or tl.HopperParams()
    t1 = np.arange(n_flight) * DT
    t2 = t1[-1] + 0.3 * DT + np.arange(n_stance) * DT  # event inside a step
    state = np.zeros((n_flight + n_stance, 8))
    state[:n_flight, 4] = gamma_fn(t1)
    state[:n_flight, 1] = 1.0
    state[n_flight:, 0] = 0.5
    state[n_flight:, 1] = gamma_fn(t2) + 50.0 * (t2 - t2[0]) ** 2  # γ̈ jumps by 100
    phase = np.r_[np.ones(n_flight), 2 * np.ones(n_stance)].astype(np.int8)
    meta = {"params": params.to_dict(), "config": {"dt": DT}, "controller": {}, "wall_time": 0.0}
    events = [{"kind": "touchdown", "t": t2[0], "row": n_flight, "state": [0.0] * 8}]
    return SimRecord(np.r_[t1, t2], phase, state, np.zeros((state.shape[0], 2)), events, None, meta)


def test_jerk_stencil_exact_on_a_cubic_and_never_straddles():
    a = 7.0
    rec = _synthetic(lambda t: 0.1 + a * t**3)
    segs = leg_angle_jerk(rec)
    assert [s["contact"] for s in segs] == ["flight", "stance"]
    for s in segs:
        assert s["jerk"].size > 40
        np.testing.assert_allclose(s["jerk"], 6 * a, rtol=1e-5)


def test_jumps_reported_at_phase_change():
    # Flight with a hip torque τ: γ̈ = τ/J_leg. Stance at rest with the leg tilted and no
    # input: an inverted pendulum, γ̈ = g sin γ / l. The jump is the difference, F jumps
    # from 0 to the spring's k(l0 − l) and τ from its flight value to 0.
    p = tl.HopperParams()
    tau, gam, l = 0.05, 0.1, 0.45
    rec = _synthetic(lambda t: gam + 0.0 * t)
    n_flight = int(np.sum(rec.phase == 1))
    rec.state[n_flight:, 0], rec.state[n_flight:, 1] = l, gam
    rec.u[:n_flight, 1] = tau
    j = phase_jumps(rec)["touchdown"]
    assert len(j["ddgamma"]["values"]) == 1
    assert j["ddgamma"]["values"][0] == pytest.approx(p.g * np.sin(gam) / l - tau / p.J_leg)
    assert j["F"]["values"][0] == pytest.approx(p.k * (p.l0 - l))
    assert j["tau"]["values"][0] == pytest.approx(-tau)


def test_bvp_jumps_small_in_force_and_torque():
    j = phase_jumps(run("bvp"))
    # consistent BCs: F = τ = 0 on both sides of touchdown, but γ̈ still jumps
    assert j["touchdown"]["F"]["max_abs"] < 1e-6
    assert j["touchdown"]["tau"]["max_abs"] < 1e-2
    assert j["touchdown"]["ddgamma"]["max_abs"] > 1.0
    pd = phase_jumps(run("pd"))
    assert pd["touchdown"]["F"]["max_abs"] > 1.0  # the damper's c·|l̇| at impact


def test_summary_is_json_ready():
    import json

    s = summarize(run("bvp", 3))
    json.dumps(s)
    assert s["effort"]["stance"]["tau"]["peak"] > 0
    assert effort_stats(run("bvp", 3))["flight"]["F"]["peak"] == 0.0


def test_bvp_return_map_eigenvalues_inside_unit_circle():
    p = tl.HopperParams()
    z0 = apex_vector(run("bvp", 3).events_of("apex")[-1])
    res = return_map_analysis(lambda: BVPController(p), z0, p, iterations=4, newton_steps=0)
    lam = np.array([complex(*v) for v in res["eigenvalues"]])
    print("BVP apex return map eigenvalues:", np.round(lam, 4), "residual", res["residual"])
    assert res["residual"] < 1e-3
    assert np.all(np.abs(lam) < 1.0)
    assert res["fixed_point"][0] == pytest.approx(0.8, abs=1e-3)


def test_jerk_of_the_measured_angle_is_noise_whatever_the_controller():
    # The paper's PD jerk (~1e7) is the size a central-difference jerk of a *measured*
    # angle takes: white noise σ gives an RMS of σ·√10/(2·dt³), for either controller.
    p = tl.HopperParams()
    noise = tl.NoiseModel().scaled(0.1)
    sigma = noise.measurement_sigmas()[MEASURED_SIGNALS.index("gamma")]
    dt = tl.DEFAULT_DT
    expect_rms = sigma * np.sqrt(10) / (2 * dt**3)
    stats = {}
    for name, ctrl in (("pd", tl.PDController(p)), ("bvp", tl.BVPController(p))):
        rec = tl.simulate(ctrl, p, tl.SimConfig(hops=2), noise=noise, seed=3)
        assert rec.failure is None
        measured = tl.summarize(rec)["jerk_measured"]
        assert measured["label"].startswith("noise-dominated")
        stats[name] = measured["stance"]
        assert stats[name]["rms"] == pytest.approx(expect_rms, rel=0.1)
        # On the true state the same run is at least 3 orders of magnitude smoother.
        assert tl.summarize(rec)["jerk"]["stance"]["rms"] < 1e-3 * stats[name]["rms"]
    assert stats["pd"]["peak"] == pytest.approx(stats["bvp"]["peak"], rel=0.2)
