"""Controllers: 50-hop stability, BVP tracking, jerk against the PD, plan/plant mismatch."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from sim_runs import LONG_HOPS, NOISE_SEED, NOISY_HOPS, run

import trajlib as tl
from trajlib.model.placement import MAX_PLACEMENT_FRACTION
from trajlib.sim.controllers import BVPController, BVPControllerConfig, PDController
from trajlib.sim.metrics import jerk_stats, run_totals, tracking
from trajlib.sim.simulate import SimConfig, simulate

# Documented bounds (docs/simulator.md), noise-free, after the first 10 hops.
TOUCHDOWN_ANGLE_BOUND = 1e-3  # rad, every hop
APEX_HEIGHT_BOUND = 1e-3  # m
APEX_SPEED_BOUND = 1e-3  # m/s
PSI_BOUND = 0.05  # rad, |ψ| over 50 hops
MISMATCH_MIN = 1e-3  # s, a mismatch counts when the timing differs by more than this
PAPER_HOPS = 3
PAPER_TOUCHDOWN_ANGLE_BOUND = 1e-4  # rad; measured 7.7e-6 (the PD's is ~1e-3)


@pytest.mark.parametrize("name", ["pd", "bvp"])
def test_fifty_hops_without_failure(name):
    rec = run(name)
    assert rec.failure is None
    assert rec.hops == LONG_HOPS


def test_bvp_reaches_touchdown_angle():
    err = np.abs(tracking(run("bvp"))["touchdown_angle_error"]["values"])
    assert err.size == LONG_HOPS
    assert err.max() < TOUCHDOWN_ANGLE_BOUND


def test_bvp_tracks_apex_height_and_speed_after_ten_hops():
    tr = tracking(run("bvp"))
    assert tr["apex_height_error"]["max_abs_settled"] < APEX_HEIGHT_BOUND
    assert tr["apex_speed_error"]["max_abs_settled"] < APEX_SPEED_BOUND


def test_bvp_body_angle_bounded_over_fifty_hops():
    tr = tracking(run("bvp"))
    assert tr["max_abs_psi"] < PSI_BOUND
    # and the per-hop drift has settled (the plain plan would drift ~0.034 rad per hop)
    assert tr["psi_drift"]["max_abs_settled"] < 1e-3


def test_bvp_solves_are_timed_and_converge():
    tot = run_totals(run("bvp"))
    assert tot["compute_touchdown"]["count"] == LONG_HOPS
    assert 0 < tot["compute_touchdown"]["median_s"] < 1.0
    assert tot["n_fallback"] == 0


def test_pd_jerk_above_bvp_jerk_in_the_same_noisy_run():
    pd = jerk_stats(run("pd", NOISY_HOPS, 1.0, NOISE_SEED))
    bvp = jerk_stats(run("bvp", NOISY_HOPS, 1.0, NOISE_SEED))
    stance = pd["stance"]["peak"] / bvp["stance"]["peak"]
    flight = pd["flight"]["peak"] / bvp["flight"]["peak"]
    print(f"jerk ratio PD/BVP: stance {stance:.3g}, flight {flight:.3g}")
    # Measured 4-6x in stance, 13-20x in flight: an order of magnitude, not the paper's 1e7.
    assert stance > 3.0
    assert flight > 10.0


def test_open_loop_bvp_hops():
    cfg = BVPControllerConfig(feedback=False)
    rec = simulate(BVPController(config=cfg), config=SimConfig(hops=5))
    assert rec.failure is None
    assert np.abs(tracking(rec)["touchdown_angle_error"]["values"]).max() < TOUCHDOWN_ANGLE_BOUND


def test_paper_convention_hops_and_places_the_leg():
    # The paper's BCs discard γ̇ at touchdown; the feedback absorbs it. Open loop, the same
    # plan slips in the second hop with a 1.6 rad touchdown-angle error.
    cfg = BVPControllerConfig(convention="paper")
    rec = simulate(BVPController(config=cfg), config=SimConfig(hops=PAPER_HOPS))
    assert rec.failure is None and rec.hops == PAPER_HOPS
    err = np.abs(tracking(rec)["touchdown_angle_error"]["values"])
    assert err.size == PAPER_HOPS
    assert err.max() < PAPER_TOUCHDOWN_ANGLE_BOUND


@pytest.mark.parametrize(
    ("key", "plant", "model"),
    [
        # softer plant spring: the stance plan ends before the plant lifts off
        ("overrun", replace(tl.HopperParams(), k=170.0), tl.HopperParams()),
        # stiffer plant spring: the plant lifts off before the plan ends
        ("cut", replace(tl.HopperParams(), k=240.0), tl.HopperParams()),
        # the model's gravity is too strong: the flight plan ends before touchdown
        ("late", tl.HopperParams(), replace(tl.HopperParams(), g=10.3)),
    ],
)
def test_plan_plant_mismatch_is_handled(key, plant, model):
    rec = simulate(BVPController(model), plant, SimConfig(hops=3))
    assert rec.failure is None and rec.hops == 3
    tot = run_totals(rec)
    assert tot[f"n_{key}"] >= 2
    assert tot[f"max_{key}_s"] > MISMATCH_MIN


def test_flight_hold_after_plan_end():
    c = BVPController()
    obs = tl.Observation(0.0, False, 0.0, 0.8, 0.4, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0)
    c.start(obs, 1e-4)
    T = c.plan.T
    late = obs._replace(t=T + 1.0, gamma=c.gamma_d + 0.01)
    _, tau = c.command(late)
    assert tau < 0  # pushes the leg back to γ_d
    at_target = late._replace(gamma=c.gamma_d)
    assert c.command(at_target)[1] == pytest.approx(0.0, abs=1e-12)


def test_stance_plan_runs_out_goes_passive():
    c = BVPController()
    td = tl.nominal_touchdown(tl.HopperParams())
    obs = tl.Observation(
        0.0, True, 0.0, 0.498, td.dx, td.dy, 0.5, td.gamma, -2.46, -0.364, 0.0, 0.0
    )
    c.start(obs, 1e-4)
    assert c.command(obs._replace(t=c.plan.T + 0.01)) == (0.0, 0.0)


def test_pd_controller_targets_raibert_angle():
    c = PDController()
    p = tl.HopperParams()
    x_f = float(tl.foot_placement(0.5, 0.4, p.stance_half_period, c.gains.k_dx))
    assert c.target_angle(0.5) == pytest.approx(np.arcsin(x_f / p.l0))


def test_both_controllers_share_the_clipped_target_angle():
    p = tl.HopperParams()
    pd, bvp = PDController(), BVPController()
    # far too fast: the foot target is clipped to MAX_PLACEMENT_FRACTION·l0
    clipped = np.arcsin(MAX_PLACEMENT_FRACTION)
    assert pd.target_angle(50.0) == pytest.approx(clipped)
    assert bvp.target_angle(-50.0) == pytest.approx(-clipped)
    x_f = float(tl.foot_placement(0.5, 0.4, bvp.T_s, bvp.cfg.k_dx))
    assert bvp.target_angle(0.5) == pytest.approx(np.arcsin(x_f / p.l0))


ROBUST_NOISE = 3.0  # noise level at which the unguarded controller slipped in hop 1
ROBUST_SEED = 0
ROBUST_HOPS = 10


def test_bvp_hops_through_noise_level_three():
    # Before the friction cone, the feasibility guard and the input-driven contact events,
    # this run slipped at the end of the first stance (and at level 2 no seed of 4
    # completed 20 hops). bench/robustness.py measures more seeds and levels.
    noise = tl.NoiseModel().scaled(ROBUST_NOISE)
    rec = simulate(
        BVPController(), config=SimConfig(hops=ROBUST_HOPS), noise=noise, seed=ROBUST_SEED
    )
    assert rec.failure is None
    assert rec.hops == ROBUST_HOPS
    assert run_totals(rec)["n_infeasible_plans"] == 0


def test_friction_reserve_must_leave_a_cone():
    with pytest.raises(tl.ParameterError, match="friction_reserve"):
        BVPController(config=BVPControllerConfig(friction_reserve=0.8))


def test_friction_cone_bounds_the_ground_force():
    from trajlib.sim.phases import stance_forces

    p = tl.HopperParams()
    c = BVPController()
    mu = p.mu - c.cfg.friction_reserve
    offset = c.cfg.cone_offset * p.m * p.g

    def inside(x, F_act, tau):
        _, n, t = stance_forces(x, (F_act, tau), p)
        return abs(t) <= mu * (n - offset) + 1e-9, t, n

    strict = BVPController(config=BVPControllerConfig(cone_admits_plan=False))
    rng = np.random.default_rng(3)
    clipped = 0
    for _ in range(500):
        l, gam = rng.uniform(0.3, 0.5), rng.uniform(-0.3, 0.3)
        dl, F_act = rng.uniform(-2.5, 2.5), rng.uniform(-5, 5)
        tau, tau_plan = rng.uniform(-3, 3), rng.uniform(-0.2, 0.2)
        x = (l, gam, dl)
        obs = tl.Observation(0.0, True, 0, 0, 0, 0, l, gam, dl, 0.0, 0.0, 0.0)
        out = c._inside_friction_cone(obs, F_act, tau, tau_plan)
        ok_out, t, n = inside(x, F_act, out)
        if inside(x, F_act, tau)[0]:
            assert out == tau  # an admissible command is left alone
        elif inside(x, F_act, tau_plan)[0]:
            # clipped onto the cone's boundary, on the command's side of the plan
            clipped += 1
            assert ok_out
            assert abs(t) == pytest.approx(mu * (n - offset), rel=1e-9, abs=1e-12)
            assert (out - tau_plan) * (tau - tau_plan) >= 0 and abs(out - tau_plan) <= abs(
                tau - tau_plan
            )
            # the strict cone clips the same way when the plan is inside it
            assert strict._inside_friction_cone(obs, F_act, tau, tau_plan) == out
        else:
            strict_out = strict._inside_friction_cone(obs, F_act, tau, tau_plan)
            ok_strict, t_s, n_s = inside(x, F_act, strict_out)
            assert (
                ok_strict
                or n_s < offset + 1e-9
                or abs(t_s) == pytest.approx(mu * (n_s - offset), rel=1e-9)
            )
            # the plan itself is outside: the feedback may not push any further out
            assert min(tau, tau_plan) <= out <= max(tau, tau_plan)
            assert abs(out - tau_plan) <= abs(tau - tau_plan)
    assert clipped > 30


def test_feasibility_guard_replans_without_the_liftoff_shift():
    # An impossible leg-length reserve makes every shifted plan fail the guard, so each
    # touchdown must end with δ = 0 after two re-plans, and say the plan is not feasible.
    cfg = BVPControllerConfig(leg_length_reserve=0.5)
    rec = simulate(BVPController(config=cfg), config=SimConfig(hops=3))
    tds = [e for e in rec.events if e["kind"] == "touchdown"]
    assert len(tds) == 3
    for e in tds:
        assert e["replans"] == 2 and e["liftoff_shift"] == 0.0 and e["plan_feasible"] == 0.0
    tot = run_totals(rec)
    assert tot["n_replans"] == 6 and tot["n_infeasible_plans"] == 3
    default = simulate(BVPController(), config=SimConfig(hops=3))
    assert all(
        e["replans"] == 0 and e["plan_feasible"] == 1.0
        for e in default.events
        if e["kind"] == "touchdown"
    )
