"""Simulator: integrator order, energy, event location, resets, records, failures, seeds."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from sim_runs import run

import trajlib as tl
from trajlib.sim.controllers import PDController
from trajlib.sim.controllers.base import Controller
from trajlib.sim.noise import NoiseModel
from trajlib.sim.phases import (
    PHASE_CODES,
    flight_derivative,
    measure_stance,
    mechanical_energy,
    stance_derivative,
    stance_forces,
)
from trajlib.sim.simulate import (
    FailureLimits,
    SimConfig,
    SimRecord,
    apex_state,
    integrate_fixed,
    rk4_step,
    simulate,
)

RK4_ORDER_STEPS = (2e-3, 1e-3, 5e-4)  # s
STANCE_SPAN = 0.2  # s, inside the passive stance (no event)


class Passive(Controller):
    """Zero inputs throughout: the passive spring-mass hopper."""

    name = "passive"

    def on_touchdown(self, obs):
        return {}

    def on_liftoff(self, obs):
        return {}

    def command(self, obs):
        return 0.0, 0.0


def _stance_x0(params):
    b = tl.stance_boundary(tl.nominal_touchdown(params), params)
    l, g, dl, dg = b.start[:4]
    return [l, g, dl, dg, 0.0, 0.0, 0.0]


def test_derivatives_agree_with_core_dynamics(params):
    rng = np.random.default_rng(0)
    xs = np.vstack(
        [rng.uniform(0.3, 0.5, 5), rng.uniform(-0.3, 0.3, (3, 5)), rng.normal(size=(3, 5))]
    )
    u = rng.normal(size=(2, 5))
    ours = np.array(np.broadcast_arrays(*stance_derivative(xs, u, params)))
    core = tl.stance_rhs(xs[:4], u, params)
    np.testing.assert_allclose(ours[:4], core, rtol=1e-13)
    np.testing.assert_allclose(ours[5], -u[1] / params.I_b)
    xf = rng.normal(size=(8, 5))
    ours = np.array(np.broadcast_arrays(*flight_derivative(xf, u, params)))
    np.testing.assert_allclose(ours, tl.flight_rhs(xf, u[1], params), rtol=1e-13)


def test_ground_force_agrees_with_flatness(params):
    # stance_forces is the scalar fast path of flatness.ground_reaction (see phases.py)
    rng = np.random.default_rng(1)
    x = np.vstack([rng.uniform(0.3, 0.5, 7), rng.uniform(-0.4, 0.4, 7), rng.normal(size=(5, 7))])
    u = rng.normal(scale=(5.0, 0.5), size=(7, 2)).T
    F, n, t = stance_forces(x, u, params)
    ddl, ddg = stance_derivative(x, u, params)[2:4]
    n_ref, t_ref = tl.ground_reaction(np.vstack([x[:4], ddl, ddg]), params)
    np.testing.assert_allclose(n, n_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(t, t_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(F, params.k * (params.l0 - x[0]) - params.c * x[2] + u[0])
    # and on Python floats, as the simulator calls it
    xs, us = x[:, 0].tolist(), tuple(u[:, 0].tolist())
    assert stance_forces(xs, us, params)[1] == pytest.approx(float(n_ref[0]), rel=1e-12)


def test_measurement_is_the_core_polar_map(params):
    x = [0.45, 0.2, -0.3, 1.1, 0.01, -0.2, 0.7]
    m = measure_stance(x, params)
    rx, ry, dx, dy = tl.polar_to_cartesian(*x[:4])
    assert m == pytest.approx([x[6] + rx, ry, dx, dy, *x[:6]], abs=1e-15)
    assert all(type(v) is float for v in m)


def test_rk4_error_falls_16x_when_dt_halves(params):
    x0 = _stance_x0(params)
    ref = solve_ivp(
        lambda t, x: np.array(stance_derivative(x, (0.0, 0.0), params)),
        (0, STANCE_SPAN),
        x0,
        method="DOP853",
        rtol=1e-12,
        atol=1e-14,
    ).y[:, -1]
    errs = []
    for dt in RK4_ORDER_STEPS:
        n = round(STANCE_SPAN / dt)
        errs.append(
            np.max(
                np.abs(integrate_fixed(stance_derivative, x0, (0.0, 0.0), dt, n, params)[-1] - ref)
            )
        )
    ratios = [errs[i] / errs[i + 1] for i in range(len(errs) - 1)]
    assert all(13 < r < 19 for r in ratios), (errs, ratios)


def test_energy_conserved_through_passive_undamped_hop():
    params = tl.HopperParams(c=0.0)
    rec = simulate(
        Passive(),
        params,
        SimConfig(hops=1),
        initial=apex_state(0.8, 0.4, tl.nominal_touchdown(params).gamma),
    )
    assert rec.failure is None and rec.hops == 1
    from trajlib.sim.metrics import contact_segments

    energies = []
    for a, b, contact in contact_segments(rec):
        e = mechanical_energy(contact, rec.state[a:b].T, params, include_leg=False)
        assert np.ptp(e) < 1e-9 * e[0], contact
        energies.append(e[0])
    # across the resets: the CoM's energy is kept; only the spring energy left at the
    # liftoff threshold (N = 0.01 m g, 0.5 mm short of l0) is dropped with the leg snap
    assert energies[1] == pytest.approx(energies[0], rel=1e-12)
    assert energies[2] == pytest.approx(energies[1], abs=1e-4)


def test_events_are_located_inside_the_step(params):
    rec = run("bvp", 3)
    dt = rec.meta["config"]["dt"]
    for e in rec.events_of("touchdown"):
        s = e["state"]
        assert abs(s[1] - params.l0 * math.cos(s[4])) < 1e-12  # foot height 0
        assert not math.isclose((e["t"] / dt) % 1.0, 0.0, abs_tol=1e-9)  # off the grid
    for e in rec.events_of("apex"):
        assert abs(e["state"][3]) < 1e-10  # ẏ = 0
    for e in rec.events_of("liftoff"):
        i = e["row"] - 1
        _, n, _ = stance_forces(rec.state[i, :7], rec.u[i], params)
        at_l0 = abs(rec.state[i, 0] - params.l0) < 1e-12
        assert at_l0 or abs(n - 0.01 * params.m * params.g) < 1e-8


def test_touchdown_reset_keeps_cartesian_velocity(params):
    rec = run("bvp", 3)
    ch = rec.channels()
    for e in rec.events_of("touchdown"):
        i = e["row"]
        assert ch["stance"][i] and not ch["stance"][i - 1]
        for k in ("x", "y", "dx", "dy", "psi", "dpsi"):
            assert ch[k][i] == pytest.approx(ch[k][i - 1], abs=1e-12)


def test_record_round_trip(tmp_path):
    rec = run("bvp", 3)
    back = SimRecord.load(rec.save(tmp_path / "run.npz"))
    np.testing.assert_array_equal(back.state, rec.state)
    np.testing.assert_array_equal(back.u, rec.u)
    np.testing.assert_array_equal(back.u_command, rec.u_command)
    np.testing.assert_array_equal(back.actuation, rec.actuation)
    np.testing.assert_array_equal(back.t, rec.t)
    assert [e["kind"] for e in back.events] == [e["kind"] for e in rec.events]
    assert back.events[1]["row"] == rec.events[1]["row"]
    assert back.meta == rec.meta and back.failure == rec.failure


def test_same_seed_same_run_bit_for_bit():
    noise = NoiseModel()
    a = simulate(PDController(), config=SimConfig(hops=2), noise=noise, seed=3)
    b = simulate(PDController(), config=SimConfig(hops=2), noise=noise, seed=3)
    c = simulate(PDController(), config=SimConfig(hops=2), noise=noise, seed=4)
    assert a.state.tobytes() == b.state.tobytes() and a.u.tobytes() == b.u.tobytes()
    assert a.state.shape != c.state.shape or not np.array_equal(a.state, c.state)


@pytest.mark.parametrize(
    ("reason", "params", "limits", "initial"),
    [
        ("slip", tl.HopperParams(mu=0.05), FailureLimits(), None),
        ("attitude", tl.HopperParams(), FailureLimits(psi_max=1e-3), None),
        ("leg_angle", tl.HopperParams(), FailureLimits(), apex_state(0.8, 0.4, 1.2)),
        ("fall", tl.HopperParams(), FailureLimits(fall_height=0.6), None),
        ("leg_length", tl.HopperParams(l_min=0.45), FailureLimits(), None),
    ],
)
def test_failures_have_named_reasons(reason, params, limits, initial):
    rec = simulate(
        PDController(params), params, replace(SimConfig(hops=3), limits=limits), initial=initial
    )
    assert rec.failure is not None and rec.failure["reason"] == reason


def test_no_touchdown_is_a_failure():
    # a stiff leg that never lands: start very high with a short flight limit
    rec = simulate(
        Passive(),
        config=SimConfig(hops=1, limits=FailureLimits(max_flight_time=0.2)),
        initial=apex_state(2.0, 0.0),
    )
    assert rec.failure["reason"] == "no_touchdown"


def test_rk4_step_is_exact_for_free_flight(params):
    x0 = [0.0, 1.0, 0.3, 2.0, 0.1, 0.5, 0.0, 0.0]
    x = rk4_step(flight_derivative, x0, (0.0, 0.0), 0.05, params)
    assert x[1] == pytest.approx(1.0 + 2.0 * 0.05 - 0.5 * params.g * 0.05**2, abs=1e-15)


COARSE_DT = 2e-2  # s: apex and touchdown fall in the same step


def test_contact_event_after_a_marker_in_the_same_step(params):
    # Rising 0.5 mm above the touchdown height at 0.05 m/s: the apex (5.1 ms) and the
    # touchdown (16.4 ms) are both inside the first 20 ms step. Free flight is a
    # quadratic, so RK4 is exact and both event times are known in closed form.
    gam, v0, rise = 0.1, 0.05, 5e-4
    y0 = params.l0 * math.cos(gam) + rise
    initial = tl.InitialState("ascent", (0.0, y0, 0.4, v0, gam, 0.0, 0.0, 0.0))
    rec = simulate(
        Passive(), params, SimConfig(dt=COARSE_DT, hops=1, t_max=COARSE_DT), initial=initial
    )
    assert [e["kind"] for e in rec.events[:3]] == ["start", "apex", "touchdown"]
    apex, td = rec.events[1], rec.events[2]
    assert apex["t"] == pytest.approx(v0 / params.g, abs=1e-12)
    assert td["t"] == pytest.approx(
        (v0 + math.sqrt(v0**2 + 2 * params.g * rise)) / params.g, abs=1e-12
    )
    assert td["t"] < COARSE_DT and abs(td["state"][1] - params.l0 * math.cos(gam)) < 1e-12
    # the row before the reset is in the marker's phase, the next in stance
    assert rec.phase[td["row"] - 1] == PHASE_CODES["descent"]
    assert rec.phase[td["row"]] == PHASE_CODES["loading"]


def test_failure_checked_in_a_step_with_a_marker(params):
    # The leg swings through γ_max = 1 rad in the first step, which also holds the apex.
    initial = tl.InitialState("ascent", (0.0, 1.0, 0.0, 0.05, 0.99, 1.0, 0.0, 0.0))
    rec = simulate(Passive(), params, SimConfig(dt=COARSE_DT, hops=1), initial=initial)
    assert rec.events_of("apex")
    assert rec.failure["reason"] == "leg_angle"
    assert rec.failure["t"] == pytest.approx(COARSE_DT)


def test_liftoff_test_is_armed_even_when_touchdown_starts_loaded(params):
    # With a passive leg the damper pushes N ≈ c·|l̇| ≈ 2.5 N > N_on at the instant of
    # touchdown, so the "loaded" marker has no upward crossing: it must fire on entry.
    rec = simulate(PDController(params), params, SimConfig(hops=3))
    kinds = [e["kind"] for e in rec.events]
    assert rec.failure is None
    assert kinds.count("touchdown") == kinds.count("loaded") >= 3
    for i, k in enumerate(kinds):
        if k == "touchdown":
            assert kinds[i + 1] == "loaded"


class ForceSteps(Controller):
    """Stance inputs that move the normal force past its levels *between* steps only.

    For ``free_time`` after touchdown the actuator cancels the spring and damper (N = 0);
    then the leg is passive, so N jumps above N_on at one step boundary. Once the leg
    extends past ``release`` it pulls by ``pull`` more than the passive force, so N jumps
    below N_off (and below 0) at another.
    """

    name = "force-steps"
    free_time, release, pull = 5e-3, 0.45, 1.0  # s, m, N

    def __init__(self, params):
        self.p, self.t_td = params, None

    def on_touchdown(self, obs):
        self.t_td = obs.t
        return {}

    def on_liftoff(self, obs):
        return {}

    def passive(self, obs):
        return self.p.k * (self.p.l0 - obs.l) - self.p.c * obs.dl

    def command(self, obs):
        if not obs.stance:
            return 0.0, 0.0
        if obs.t - self.t_td < self.free_time:
            return -self.passive(obs), 0.0
        if obs.dl > 0 and obs.l > self.release:
            return -self.passive(obs) - self.pull, 0.0
        return 0.0, 0.0


def test_input_jumps_across_the_normal_force_levels_fire_their_events(params):
    # Neither level is crossed inside a step (the input is held over each step), so a
    # crossing test alone misses both: no "loaded" marker, and the leg would pull on the
    # ground (N < 0) until l = l0.
    dt = SimConfig().dt
    initial = apex_state(0.8, 0.0, 0.0)
    rec = simulate(ForceSteps(params), params, SimConfig(hops=1), initial=initial)
    assert rec.failure is None
    ev = {e["kind"]: e for e in rec.events if e["kind"] != "start"}
    td, loaded, lo = ev["touchdown"], ev["loaded"], ev["liftoff"]
    # each at a step boundary: the first at or after the free time (float rounding of
    # obs.t may give one more step), and the first past the release length, short of l0
    k_loaded = (loaded["t"] - td["t"]) / dt
    k_lo = (lo["t"] - td["t"]) / dt
    n_free = ForceSteps.free_time / dt
    assert abs(k_loaded - round(k_loaded)) < 1e-6 and n_free <= round(k_loaded) <= n_free + 1
    assert abs(k_lo - round(k_lo)) < 1e-6
    assert ForceSteps.release < lo["state"][0] < ForceSteps.release + 0.01
    ch = rec.channels()
    stance = ch["stance"].astype(bool) & (ch["t"] < lo["t"])
    assert ch["grf_n"][stance].min() >= -1e-9  # never pulled on the ground
