"""The plant's actuation and resets: saturation, the unilateral contact, the leg's momentum."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import trajlib as tl
from trajlib.sim.phases import (
    ACTUATION_FLAGS,
    PULL_TOLERANCE,
    Actuation,
    ContactModel,
    actuate,
    stance_forces,
)

LOW_TAU_MAX = 2.0  # N·m: the PD's flight swing asks for ~4.6 N·m at liftoff
PULL_NOISE, PULL_SEED, PULL_HOPS = 1.0, 0, 4  # noise level 1: N ≈ −0.03 N at touchdown
MOMENTUM_HOPS = 2


def test_actuate_saturates_torque_and_total_leg_force(params):
    limits = Actuation(unilateral=False)
    x = (0.4, 0.1, -1.0, 0.5, 0.0, 0.0, 0.0)  # compressed and closing: passive 21 N
    passive = params.k * (params.l0 - x[0]) - params.c * x[2]
    (F_act, tau), flags = actuate("stance", x, (500.0, -7.0), params, limits)
    assert tau == -params.tau_max
    assert passive + F_act == pytest.approx(params.F_max, rel=1e-15)
    assert flags == ACTUATION_FLAGS["F_act_saturated"] | ACTUATION_FLAGS["tau_saturated"]
    (F_act, tau), flags = actuate("stance", x, (-500.0, 1.0), params, limits)
    assert passive + F_act == pytest.approx(-params.F_max, rel=1e-15) and tau == 1.0
    assert actuate("stance", x, (3.0, 1.0), params, limits) == ((3.0, 1.0), 0)
    # in flight only the torque acts (the leg is held at l0)
    assert actuate("flight", [0.0] * 8, (500.0, 9.0), params, limits) == ((500.0, 5.0), 2)


def test_plant_holds_the_torque_limit_for_every_controller(params):
    plant = replace(params, tau_max=LOW_TAU_MAX)
    rec = tl.simulate(tl.PDController(params), plant, tl.SimConfig(hops=2))
    asked = np.abs(rec.u_command[:, 1])
    assert asked.max() > 1.5 * LOW_TAU_MAX  # the PD does not know the limit
    assert np.abs(rec.u[:, 1]).max() == LOW_TAU_MAX
    over = asked > LOW_TAU_MAX
    assert np.array_equal(over, rec.actuation & ACTUATION_FLAGS["tau_saturated"] > 0)
    assert tl.summarize(rec)["actuation"]["tau_saturated"] == over.sum() > 0
    # without the limit the plant applies what was asked
    free = tl.simulate(
        tl.PDController(params),
        plant,
        tl.SimConfig(hops=2, actuation=Actuation(saturate=False)),
    )
    assert np.array_equal(free.u, free.u_command)
    assert np.abs(free.u[:, 1]).max() > 1.5 * LOW_TAU_MAX


def test_actuate_does_not_pull_on_the_ground(params):
    x = (params.l0, 0.1, -2.4, -0.3, 0.0, 0.0, 0.0)  # touchdown: passive force c·2.4 N
    passive = params.k * (params.l0 - x[0]) - params.c * x[2]
    (F_act, tau), flags = actuate("stance", x, (-passive - 0.05, 0.0), params, Actuation())
    assert flags == ACTUATION_FLAGS["unloaded"]
    assert stance_forces(x, (F_act, tau), params) == (0.0, 0.0, 0.0)
    # a round-off pull of a planned N = 0 is not a pull
    tiny = -0.5 * PULL_TOLERANCE * params.m * params.g / np.cos(x[1])
    assert actuate("stance", x, (-passive + tiny, 0.0), params, Actuation())[1] == 0


def test_first_stance_step_does_not_pull_under_noise(params):
    # The consistent plan starts stance with F = τ = 0, so the measurement noise in the
    # feedback makes N ≈ ±0.03 N on the first step. The ground cannot pull.
    noise = tl.NoiseModel().scaled(PULL_NOISE)
    cfg = tl.SimConfig(hops=PULL_HOPS)
    rec = tl.simulate(tl.BVPController(params), params, cfg, noise, PULL_SEED)
    assert rec.failure is None
    ch = rec.channels()
    st = ch["stance"]
    assert ch["grf_n"][st].min() >= -PULL_TOLERANCE * params.m * params.g
    unloaded = rec.actuation & ACTUATION_FLAGS["unloaded"] > 0
    assert unloaded.sum() >= 1 and np.all(ch["grf_n"][unloaded] == 0.0)
    old = replace(cfg, actuation=Actuation(unilateral=False))
    pulled = tl.simulate(tl.BVPController(params), params, old, noise, PULL_SEED).channels()
    assert pulled["grf_n"][pulled["stance"]].min() < -1e-3  # N, what the fix removes


def _hip_momentum(rec, params):
    """J_leg γ̇ + I_b ψ̇ per row (the stance leg is massless), kg·m²/s."""
    ch = rec.channels()
    return params.I_b * ch["dpsi"] + np.where(ch["stance"], 0.0, params.J_leg * ch["dgamma"])


@pytest.mark.parametrize("model", ["ground", "body"])
def test_leg_momentum_through_the_resets(params, model):
    # In flight J_leg γ̈ = τ and I_b ψ̈ = −τ, so H = J_leg γ̇ + I_b ψ̇ is constant; in stance
    # the body alone turns, I_b ψ̈ = −τ, with the input held over each step. So over the
    # whole run H changes by −Σ τ·Δt over the stance steps, plus whatever the resets add:
    # nothing with "body", the leg's J_leg γ̇ (created at liftoff, lost at touchdown) with
    # "ground".
    cfg = tl.SimConfig(hops=MOMENTUM_HOPS, contact=ContactModel(leg_momentum=model))
    rec = tl.simulate(tl.PDController(params), params, cfg)
    assert rec.failure is None
    H = _hip_momentum(rec, params)
    st = rec.stance[:-1]
    stance_impulse = -np.sum(rec.u[:-1, 1][st] * np.diff(rec.t)[st])
    dgamma = rec.channels()["dgamma"]
    resets = 0.0
    for e in rec.events_of("liftoff") + rec.events_of("touchdown"):
        jump = H[e["row"]] - H[e["row"] - 1]
        if model == "body":
            assert jump == pytest.approx(0.0, abs=1e-15)
        else:
            leg = params.J_leg * dgamma[e["row"] - (e["kind"] == "touchdown")]
            assert jump == pytest.approx(leg if e["kind"] == "liftoff" else -leg, rel=1e-12)
        resets += jump
    assert H[-1] - H[0] == pytest.approx(stance_impulse + resets, abs=1e-12)
    if model == "ground":
        assert abs(resets) > 1e-3  # the momentum the default resets exchange with the ground
