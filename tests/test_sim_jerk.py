"""Jerk measured honestly: the paper's whole-record metric, the phase-change jumps, per hop."""

from __future__ import annotations

import numpy as np
import pytest
from sim_runs import run

import trajlib as tl
from trajlib.sim.metrics import (
    STENCIL_REACH,
    jerk_stats,
    paper_jerk,
    phase_jumps,
    resampled_leg_angle,
)
from trajlib.sim.simulate import SimRecord

DT = 1e-4
N_FLIGHT, N_STANCE = 60, 60
THETA = 0.3  # the touchdown lies this fraction of a step after a grid time
ROUND_OFF = 1e-3  # rad/s³: γ ~ 0.1 rad differenced over 2·dt³ = 2e-12 s³


def _record(gamma_flight, dgamma_flight, kink, ddjump, params=None):
    """A flight then a stance, laid out as the simulator writes them.

    Flight rows every DT from 0, the located touchdown row at t_e = (N_FLIGHT − 1 + THETA)·DT
    (still flight), then stance rows every DT from t_e. Stance γ = γ_f + kink·τ +
    ddjump·τ²/2 with τ = t − t_e: γ is continuous, γ̇ jumps by ``kink``, γ̈ by ``ddjump``.
    """
    params = params or tl.HopperParams()
    t_e = (N_FLIGHT - 1 + THETA) * DT
    t1 = np.r_[np.arange(N_FLIGHT) * DT, t_e]
    t2 = t_e + np.arange(N_STANCE) * DT
    state = np.zeros((t1.size + t2.size, 8))
    state[: t1.size, 1] = 1.0
    state[: t1.size, 4], state[: t1.size, 5] = gamma_flight(t1), dgamma_flight(t1)
    tau = t2 - t_e
    state[t1.size :, 0] = params.l0
    state[t1.size :, 1] = gamma_flight(t2) + kink * tau + 0.5 * ddjump * tau**2
    state[t1.size :, 3] = dgamma_flight(t2) + kink + ddjump * tau
    phase = np.r_[np.ones(t1.size), 2 * np.ones(t2.size)].astype(np.int8)
    meta = {"params": params.to_dict(), "config": {"dt": DT}, "controller": {}, "wall_time": 0.0}
    events = [{"kind": "touchdown", "t": t_e, "row": t1.size, "state": [0.0] * 8}]
    u = np.zeros((state.shape[0], 2))
    return SimRecord(np.r_[t1, t2], phase, state, u, events, None, meta), t_e


def _exact_stencil(gamma, t_grid):
    g = gamma(t_grid)
    return (g[4:] - 2 * g[3:-1] + 2 * g[1:-3] - g[:-4]) / (2 * DT**3)


CUBIC = (0.1, 0.3, -2.0, 7.0)  # γ = c0 + c1 t + c2 t² + c3 t³ in flight


def _cubic(t):
    c0, c1, c2, c3 = CUBIC
    return c0 + c1 * t + c2 * t**2 + c3 * t**3


def _dcubic(t):
    _, c1, c2, c3 = CUBIC
    return c1 + 2 * c2 * t + 3 * c3 * t**2


def test_paper_metric_is_the_stencil_on_the_exact_angle_across_the_phase_change():
    kink, ddjump = -0.29, 1.8
    rec, t_e = _record(_cubic, _dcubic, kink, ddjump)

    def exact(t):
        tau = np.maximum(t - t_e, 0.0)
        return _cubic(t) + kink * tau + 0.5 * ddjump * tau**2

    grid, g = resampled_leg_angle(rec)
    np.testing.assert_allclose(grid, np.arange(grid.size) * DT, rtol=0, atol=1e-15)
    np.testing.assert_allclose(g, exact(grid), rtol=0, atol=1e-15)  # Hermite: exact on cubics
    pj = paper_jerk(rec)
    ref = _exact_stencil(exact, grid)
    np.testing.assert_allclose(pj["jerk"], ref, rtol=0, atol=ROUND_OFF)
    near = np.abs(grid[2:-2] - t_e) <= STENCIL_REACH * DT
    assert pj["touchdown"]["values"] == [pytest.approx(np.abs(ref[near]).max(), rel=1e-9)]
    assert pj["peak_between_events"] == pytest.approx(6 * CUBIC[3], abs=ROUND_OFF)


def test_paper_metric_of_a_pure_kink_has_its_closed_form():
    # γ = Δ·(t − t_e)₊ sampled every h with t_e a fraction θ past a sample: the stencil
    # centred one sample before t_e reads Δ(1 − θ)/(2h²), the largest of the four it spans.
    kink = 0.364  # rad/s, the PD's touchdown rate mismatch
    rec, _ = _record(lambda t: 0.0 * t, lambda t: 0.0 * t, kink, 0.0)
    pj = paper_jerk(rec)
    expect = kink * max(THETA, 1 - THETA) / (2 * DT**2)
    assert pj["touchdown"]["max"] == pytest.approx(expect, rel=1e-9)
    assert pj["peak_between_events"] == pytest.approx(0.0, abs=ROUND_OFF)
    jumps = phase_jumps(rec)["touchdown"]
    assert jumps["dgamma"]["values"] == [pytest.approx(kink, rel=1e-12)]
    # the in-phase stencils never see it
    assert jerk_stats(rec)["all"]["peak"] == pytest.approx(0.0, abs=ROUND_OFF)


def test_in_phase_jerk_per_hop_on_a_cubic():
    # In each phase γ is a cubic, so every valid stencil reads its jerk exactly; the hop
    # (from the touchdown) holds N_STANCE − 4 stencil centres, each standing for DT.
    rec, _ = _record(_cubic, _dcubic, 0.0, 0.0)
    js = jerk_stats(rec)
    j = 6 * CUBIC[3]
    assert js["all"]["rms"] == pytest.approx(j, rel=1e-6)
    hop = js["all"]["per_hop"]
    assert len(hop["integral"]) == 1  # the flight before the first touchdown is no hop
    assert hop["integral"][0] == pytest.approx(j**2 * (N_STANCE - 4) * DT, rel=1e-6)
    assert hop["peak"][0] == pytest.approx(j, rel=1e-6)


def test_pd_touchdown_kink_dominates_the_paper_metric(params):
    # On a real run the paper's metric at a PD touchdown is the kink's closed form
    # |Δγ̇|·max(θ, 1 − θ)/(2 dt²) to within the γ̈ jump's share (~Δγ̈/dt, 0.2 %).
    rec = run("pd")
    dt = rec.meta["config"]["dt"]
    pj = paper_jerk(rec)
    jumps = phase_jumps(rec)["touchdown"]["dgamma"]["values"]
    for e, peak, dg in zip(
        rec.events_of("touchdown"), pj["touchdown"]["values"], jumps, strict=True
    ):
        theta = (e["t"] / dt) % 1.0
        assert peak == pytest.approx(abs(dg) * max(theta, 1 - theta) / (2 * dt**2), rel=5e-3)
    bvp = paper_jerk(run("bvp"))
    print("paper metric at touchdown, PD / BVP:", pj["touchdown"]["max"], bvp["touchdown"]["max"])
    assert bvp["touchdown"]["max"] < 1e-2 * pj["touchdown"]["max"]
    # the BVP's flight plan arrives with the stance's rate: no kink
    assert phase_jumps(run("bvp"))["touchdown"]["dgamma"]["max_abs"] < 1e-3
