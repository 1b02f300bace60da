"""Reference tests of the controllers (trajlib/sim/controllers), fast, against hand values.

What is tested against what:

- ``pd``: the Raibert PD written out here (gains × errors, the foot placement
  x_f = ẋ T_s/2 + k_ẋ(ẋ − ẋ_d) clipped to ±0.9 l0 as γ_d = asin(x_f/l0), the thrust
  (E_d − E_b)/(l0 − l_b) + c·(2/π)√(k/m)(l0 − l_b) clipped to [0, F_max]), the stance-time
  memory and the gains' defaults, by behaviour.
- ``plans``: linear interpolation of a hand-made table (nodes, midpoints, clamping).
- ``tracking``: the feedback as plan value + gains × error at chosen states (raw and
  through the first-order filter a = dt/(t_f + dt)), the grace and hold branches at and one
  ulp past their limits, the friction-cone clip against the closed form of a static leg
  (N = F cos γ − (τ/l) sin γ, T = −F sin γ − (τ/l) cos γ, docs/conventions.md) at, inside
  and outside the cone, the guard's decision at a margin of exactly the reserve and one
  ulp below (a fake feasibility report), the phase-change records, the minimum-jerk
  flight quintic solved here as a 6×6 linear system.
- ``liftoff_shift``: the boundary with δ against the contact closed forms, the secant rule
  replayed here on fake objectives (iterations, clip, tolerance), δ on the real objective
  against a bisection written here, the guard's re-plan order δ, δ/2, 0.
- ``bvp_controller`` and ``library_controller``: the guard loop, the fallback order and
  the counts by cause, with fake solves and fake trajectory sources raising the
  documented exceptions, scripted clocks for the latency and deadline records, and one
  in-process :class:`trajlib.StanceLookup` on tests/data/stance-library-1.1.0.h5.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from references import ODD_HOPPER, quintic

DATA = Path(__file__).parent / "data"
ODD = ODD_HOPPER
STANCE_CH = ("F_act", "tau", "l", "dl", "gamma", "dgamma", "psi", "dpsi")
FLIGHT_CH = ("gamma", "dgamma", "tau")
TOL = 1e-12


def _obs(**kw):
    import trajlib as tl

    base = dict(
        t=0.0, stance=False, x=0.0, y=0.7, dx=0.4, dy=0.0, l=0.5, gamma=0.0,
        dl=0.0, dgamma=0.0, psi=0.0, dpsi=0.0,
    )  # fmt: skip
    return tl.Observation(**(base | kw))


def _odd():
    import trajlib as tl

    return tl.HopperParams(**ODD)


def raibert(dx, dx_d, T_s, k_dx, l0):
    """γ_d = asin(x_f/l0), x_f = ẋ T_s/2 + k_ẋ(ẋ − ẋ_d) clipped to ±0.9 l0."""
    x_f = dx * T_s / 2 + k_dx * (dx - dx_d)
    x_f = min(max(x_f, -0.9 * l0), 0.9 * l0)
    return math.asin(x_f / l0)


class LinearTraj:
    """A stand-in trajectory: every channel a + b·t over [0, duration]."""

    def __init__(self, duration, start, rate=None):
        self.duration, self.start, self.rate = duration, dict(start), dict(rate or {})

    def value(self, name, t):
        return self.start[name] + self.rate.get(name, 0.0) * t

    def evaluate(self, ts, names):
        ts = np.asarray(ts, dtype=float)
        return {n: self.start[n] + self.rate.get(n, 0.0) * ts for n in names}


def _stance_start(**kw):
    values = dict(F_act=1.5, tau=0.2, l=0.45, dl=-0.3, gamma=0.05, dgamma=-0.4, psi=0.01)
    return {"dpsi": 0.02} | values | kw


def _tracker_class():
    import trajlib as tl

    class Fixed(tl.PlanTracker):
        name = "fixed"

        def __init__(self, traj=None, info=None, log=None, flight=None, **kw):
            super().__init__(**kw)
            self.traj, self.info, self.log, self.flight = traj, info or {}, log or {}, flight
            self.seen = []

        def plan_stance(self, obs):
            self.seen.append(obs)
            return tl.StancePlan(self.traj, dict(self.info), dict(self.log))

        def plan_flight(self, obs):
            if self.flight is None:
                return super().plan_flight(obs)
            return self.flight

    return Fixed


def _tracker(**kw):
    return _tracker_class()(**kw)


def _const_plan(t0, T, values, names):
    import trajlib as tl

    return tl.SampledPlan(t0, T, {k: np.array([v, v]) for k, v in values.items()}, names)


# --- the Raibert PD ------------------------------------------------------------------------


def test_pd_flight_law_with_the_default_gains():
    from trajlib.sim.controllers import PDController

    c = PDController()
    p = c.p
    T_s = math.pi * math.sqrt(p.m / p.k)
    assert c.T_s == pytest.approx(T_s, abs=TOL)
    lo = c.start(_obs(t=0.0, dx=0.7), 1e-4)
    gd = raibert(0.7, 0.4, T_s, 0.02, 0.5)
    assert lo == {"gamma_d": pytest.approx(gd, abs=TOL), "T_s": pytest.approx(T_s, abs=TOL)}
    assert c.dt == 1e-4 and c.gamma_d == pytest.approx(gd, abs=TOL)
    F, tau = c.command(_obs(t=0.01, gamma=0.03, dgamma=0.6))
    assert F == 0.0
    assert tau == pytest.approx(-20.0 * (0.03 - gd) - 2.8 * 0.6, abs=TOL)
    assert c.name == "pd" and c.summary() == {}


def test_pd_flight_and_stance_law_with_chosen_gains():
    from trajlib.sim.controllers import PDController, PDGains

    g = PDGains(kp_flight=3.0, kv_flight=0.7, kp_stance=2.5, kv_stance=0.3, k_dx=0.04, psi_d=0.1)
    c = PDController(gains=g)
    c.on_liftoff(_obs(t=0.0, dx=0.2))
    gd = raibert(0.2, 0.4, c.p.stance_half_period, 0.04, 0.5)
    assert c.gamma_d == pytest.approx(gd, abs=TOL)
    tau = c.command(_obs(gamma=-0.05, dgamma=0.4))[1]
    assert tau == pytest.approx(-3.0 * (-0.05 - gd) - 0.7 * 0.4, abs=TOL)
    assert c.on_touchdown(_obs(t=0.5, stance=True)) == {}
    F, tau = c.command(_obs(t=0.51, stance=True, dl=-1.0, psi=0.25, dpsi=-0.6))
    assert F == 0.0  # compression: passive spring
    assert tau == pytest.approx(2.5 * (0.25 - 0.1) + 0.3 * -0.6, abs=TOL)


def test_pd_paper_gains():
    from trajlib.sim.controllers.pd import PAPER_GAINS

    got = (PAPER_GAINS.kp_flight, PAPER_GAINS.kv_flight, PAPER_GAINS.kp_stance)
    assert got == (5.0, 1.5, 5.0)
    assert (PAPER_GAINS.kv_stance, PAPER_GAINS.k_dx, PAPER_GAINS.T_s) == (1.0, 0.05, None)
    assert PAPER_GAINS.psi_d == 0.0


def test_pd_stance_defaults_and_default_target():
    import trajlib as tl
    from trajlib.sim.controllers import PDController

    c = PDController(gait=tl.GaitTarget(dx=0.1, apex=0.7))
    c.on_touchdown(_obs(stance=True))
    tau = c.command(_obs(stance=True, dl=-0.5, psi=0.2, dpsi=0.3))[1]
    assert tau == pytest.approx(1.0 * 0.2 + 1.0 * 0.3, abs=TOL)
    c.on_liftoff(_obs(dx=0.3))
    assert c.gamma_d == pytest.approx(raibert(0.3, 0.1, c.T_s, 0.02, 0.5), abs=TOL)


def test_pd_stance_time_is_the_previous_stance():
    from trajlib.sim.controllers import PDController, PDGains

    c = PDController()
    c.on_touchdown(_obs(t=1.0, stance=True))
    info = c.on_liftoff(_obs(t=1.27, dx=0.5))
    assert info["T_s"] == pytest.approx(0.27, abs=1e-12) and c.T_s == info["T_s"]
    assert info["gamma_d"] == pytest.approx(raibert(0.5, 0.4, 0.27, 0.02, 0.5), abs=TOL)
    fixed = PDController(gains=PDGains(T_s=0.3))
    assert fixed.T_s == 0.3
    fixed.on_touchdown(_obs(t=1.0, stance=True))
    info = fixed.on_liftoff(_obs(t=1.27, dx=0.5))
    assert info["T_s"] == 0.3
    assert info["gamma_d"] == pytest.approx(raibert(0.5, 0.4, 0.3, 0.02, 0.5), abs=TOL)


def test_pd_foot_placement_clip_at_and_beyond_the_limit():
    from trajlib.sim.controllers import PDController

    c = PDController()
    T_s = c.T_s
    # x_f = 0.9 l0 at this speed
    dx_at = (0.45 + 0.02 * 0.4) / (T_s / 2 + 0.02)
    c.on_liftoff(_obs(dx=dx_at))
    assert c.gamma_d == pytest.approx(math.asin(0.9), abs=1e-12)
    for dx in (dx_at + 0.01, 50.0):
        c.on_liftoff(_obs(dx=dx))
        assert c.gamma_d == pytest.approx(math.asin(0.9), abs=1e-15)
    c.on_liftoff(_obs(dx=-50.0))
    assert c.gamma_d == pytest.approx(-math.asin(0.9), abs=1e-15)
    c.on_liftoff(_obs(dx=dx_at - 0.01))
    assert c.gamma_d < math.asin(0.9) - 1e-4


def _pd_thrust(p, gait, o):
    e_d = p.m * p.g * gait.apex + 0.5 * p.m * gait.dx**2
    e_b = (
        0.5 * p.m * (o.dl**2 + (o.l * o.dgamma) ** 2)
        + p.m * p.g * o.l * math.cos(o.gamma)
        + 0.5 * p.k * (p.l0 - o.l) ** 2
    )
    stroke = max(p.l0 - o.l, 1e-3 * p.l0)
    return (e_d - e_b) / stroke + p.c * 2.0 / math.pi * math.sqrt(p.k / p.m) * stroke


def test_pd_thrust_from_the_bottom_of_the_stance():
    import trajlib as tl
    from trajlib.sim.controllers import PDController

    p, gait = _odd(), tl.GaitTarget(dx=0.3, apex=0.75)
    c = PDController(p, gait)
    c.start(_obs(t=0.0, stance=True, l=0.52), 1e-4)
    assert c.command(_obs(stance=True, l=0.4, dl=-1e-300))[0] == 0.0  # one step before
    bottom = _obs(stance=True, l=0.38, gamma=0.07, dl=0.0, dgamma=-0.9, dx=0.5)
    F = c.command(bottom)[0]
    ref = _pd_thrust(p, gait, bottom)
    assert 1.0 < ref < p.F_max
    assert F == pytest.approx(ref, rel=1e-13)
    # held until liftoff, whatever the state
    assert c.command(_obs(stance=True, l=0.47, dl=1.2, gamma=-0.1))[0] == F
    c.on_touchdown(_obs(t=1.0, stance=True))
    assert c.command(_obs(stance=True, l=0.41, dl=-0.2))[0] == 0.0
    assert c.t_touchdown == 1.0


def test_pd_thrust_clips_and_short_stroke():
    import trajlib as tl
    from trajlib.sim.controllers import PDController

    p, gait = tl.HopperParams(), tl.GaitTarget()
    c = PDController(p, gait)
    c.on_touchdown(_obs(stance=True))
    fast = _obs(stance=True, l=0.4, dl=0.0, dgamma=30.0)  # more energy than the apex
    assert _pd_thrust(p, gait, fast) < 0
    assert c.command(fast)[0] == 0.0
    c.on_touchdown(_obs(stance=True))
    assert c.command(_obs(stance=True, l=0.5, dl=0.0))[0] == p.F_max
    big = tl.HopperParams(F_max=1e7)
    c = PDController(big, gait)
    c.on_touchdown(_obs(stance=True))
    top = _obs(stance=True, l=0.5 - 1e-4, dl=0.0)
    ref = _pd_thrust(big, gait, top)  # stroke 1e-3 l0, not 1e-4
    assert c.command(top)[0] == pytest.approx(ref, rel=1e-12)


@pytest.mark.parametrize(
    ("field", "value", "reason"),
    [
        ("kp_flight", -1e-9, "must be >= 0"),
        ("kv_flight", -1.0, "must be >= 0"),
        ("kp_stance", -1.0, "must be >= 0"),
        ("kv_stance", -1.0, "must be >= 0"),
        ("k_dx", -1.0, "must be >= 0"),
        ("T_s", 0.0, "must be > 0"),
        ("psi_d", math.nan, "must be finite"),
    ],
)
def test_pd_gains_are_checked(field, value, reason):
    import trajlib as tl
    from trajlib.sim.controllers import PDGains

    with pytest.raises(tl.ParameterError, match=rf"`gains\.{field}` {reason}"):
        PDGains(**{field: value})
    if field not in ("T_s", "psi_d"):
        assert getattr(PDGains(**{field: 0}), field) == 0.0
    assert isinstance(PDGains(T_s=1).T_s, float) and isinstance(PDGains(psi_d=1).psi_d, float)


# --- plans ---------------------------------------------------------------------------------


def test_plan_constants():
    from trajlib.sim.controllers import plans, tracking

    assert plans.PLAN_SAMPLES == 2001
    assert plans.STANCE_PLAN_CHANNELS == STANCE_CH
    assert plans.FLIGHT_PLAN_CHANNELS == FLIGHT_CH
    assert tracking.MIN_TOUCHDOWN_SINK_SPEED == 1e-6


def test_sampled_plan_interpolates_a_table():
    import trajlib as tl

    a = np.array([0.0, 1.0, 4.0, 9.0, 16.0])
    b = np.array([5.0, 4.0, 3.0, 2.0, 1.0])
    plan = tl.SampledPlan(1.0, 0.4, {"a": a, "b": b}, ["b", "a"])
    assert (plan.t0, plan.T, plan.n, plan.names) == (1.0, 0.4, 5, ("b", "a"))
    assert plan.h == pytest.approx(0.1, abs=1e-15)
    assert plan.end == pytest.approx(1.4, abs=1e-15)
    assert plan.rows == [[5.0, 0.0], [4.0, 1.0], [3.0, 4.0], [2.0, 9.0], [1.0, 16.0]]
    np.testing.assert_allclose(plan.at(1.25), [2.5, 6.5], atol=1e-12)
    np.testing.assert_allclose(plan.at(1.0 + 0.1 * 0.25), [4.75, 0.25], atol=1e-12)
    np.testing.assert_allclose(plan.at(1.35), [1.5, 12.5], atol=1e-12)  # last interval
    np.testing.assert_allclose(plan.at(1.2), [3.0, 4.0], atol=1e-12)
    assert plan.at(1.0) == [5.0, 0.0]
    assert plan.at(-3.0) == [5.0, 0.0]  # clamped before the start
    assert plan.at(1.4) == pytest.approx([1.0, 16.0], abs=1e-12)
    assert plan.at(9.0) == [1.0, 16.0]  # clamped after the end


def test_sampled_plan_from_trajectory_and_containers():
    import trajlib as tl

    traj = LinearTraj(0.3, {"u": 1.0, "v": -2.0}, {"u": 2.0, "v": 5.0})
    plan = tl.SampledPlan.from_trajectory(traj, 0.5, ("v", "u"))
    assert plan.n == 2001 and plan.t0 == 0.5 and plan.T == 0.3
    assert plan.h == pytest.approx(0.3 / 2000, rel=1e-14)
    assert plan.rows[1000] == pytest.approx([-2.0 + 5 * 0.15, 1.0 + 2 * 0.15], abs=1e-14)
    three = tl.SampledPlan.from_trajectory(traj, 0.5, ("u",), n=3)
    np.testing.assert_allclose(three.rows, [[1.0], [1.3], [1.6]], rtol=0, atol=1e-14)
    sp = tl.StancePlan(traj)
    assert sp.trajectory is traj and sp.info == {} and sp.log == {}
    flight = LinearTraj(0.4, {"gamma": 0.1, "dgamma": -0.5, "tau": 0.0}, {"gamma": -0.5})
    ref = tl.FlightPlanRef.from_trajectory(flight, 2.0, info={"x": 1.0}, log={"y": 2})
    assert ref.gamma_d == pytest.approx(0.1 - 0.5 * 0.4, abs=1e-14)
    assert ref.dgamma_td == -0.5 and isinstance(ref.gamma_d, float)
    assert ref.plan.names == FLIGHT_CH and ref.plan.t0 == 2.0 and ref.plan.n == 2001
    assert ref.info == {"x": 1.0} and ref.log == {"y": 2}
    bare = tl.FlightPlanRef(0.1, 0.2, None)
    assert bare.info == {} and bare.log == {}


# --- the tracker: feedback ----------------------------------------------------------------


def _stance_tracker(gains=None, **cfg):
    import trajlib as tl

    config = tl.TrackingConfig(gains=gains or tl.FeedbackGains(filter_time=0.0), **cfg)
    c = _tracker(params=_odd(), config=config)
    c.stance = True
    c.plan_psi0 = 0.07
    v0, v1 = _stance_start(), _stance_start(F_act=3.5, tau=-0.2, l=0.49, gamma=-0.03)
    values = {k: np.array([v0[k], v1[k]]) for k in STANCE_CH}
    c.plan = tl.SampledPlan(2.0, 0.25, values, STANCE_CH)
    plan_at = {k: v0[k] + 0.4 * (v1[k] - v0[k]) for k in STANCE_CH}  # at t = 2.1
    return c, plan_at


def test_stance_feedback_by_hand():
    import trajlib as tl

    g = tl.FeedbackGains(
        kp_l=3.0, kd_l=5.0, kp_gamma=7.0, kd_gamma=11.0, kp_psi=13.0, kd_psi=17.0,
        filter_time=0.0,
    )  # fmt: skip
    c, pl = _stance_tracker(g, friction_cone=False)
    o = _obs(t=2.1, stance=True, l=0.47, dl=-0.1, gamma=0.02, dgamma=0.3, psi=0.2, dpsi=-0.5)
    e = [
        o.l - pl["l"], o.dl - pl["dl"], o.gamma - pl["gamma"], o.dgamma - pl["dgamma"],
        o.psi - (0.07 + pl["psi"]), o.dpsi - pl["dpsi"],
    ]  # fmt: skip
    F, tau = c.command(o)
    m = 1.7
    assert F == pytest.approx(pl["F_act"] - m * (3.0 * e[0] + 5.0 * e[1]), abs=1e-11)
    ref = pl["tau"] - m * pl["l"] ** 2 * (7.0 * e[2] + 11.0 * e[3]) + 13.0 * e[4] + 17.0 * e[5]
    assert tau == pytest.approx(ref, abs=1e-11)


@pytest.mark.parametrize(
    ("channel", "F_gain", "tau_gain"),
    [
        ("l", 100.0, 0.0),
        ("dl", 20.0, 0.0),
        ("gamma", 0.0, 100.0),
        ("dgamma", 0.0, 20.0),
        ("psi", 0.0, 0.0),
        ("dpsi", 0.0, 0.0),
    ],
)
def test_stance_feedback_default_gains_one_error_at_a_time(channel, F_gain, tau_gain):
    c, pl = _stance_tracker(friction_cone=False)
    on_plan = dict(
        l=pl["l"], dl=pl["dl"], gamma=pl["gamma"], dgamma=pl["dgamma"],
        psi=0.07 + pl["psi"], dpsi=pl["dpsi"],
    )  # fmt: skip
    F0, tau0 = c.command(_obs(t=2.1, stance=True, **on_plan))
    assert F0 == pytest.approx(pl["F_act"], abs=1e-12)
    assert tau0 == pytest.approx(pl["tau"], abs=1e-12)
    err = 0.013
    o = _obs(t=2.1, stance=True, **(on_plan | {channel: on_plan[channel] + err}))
    F, tau = c.command(o)
    assert F == pytest.approx(pl["F_act"] - 1.7 * F_gain * err, abs=1e-11)
    assert tau == pytest.approx(pl["tau"] - 1.7 * pl["l"] ** 2 * tau_gain * err, abs=1e-11)


def test_open_loop_stance_and_the_plans_ends():
    import trajlib as tl

    c, pl = _stance_tracker(feedback=False)
    o = _obs(t=2.1, stance=True, l=0.3, dl=2.0, gamma=0.4, dgamma=3.0, psi=1.0, dpsi=1.0)
    F, tau = c.command(o)
    assert (F, tau) == (pytest.approx(pl["F_act"], abs=1e-12), pytest.approx(pl["tau"], abs=1e-12))
    end = c.plan.end
    assert c.command(o._replace(t=end)) == pytest.approx([3.5, -0.2], abs=1e-12)
    assert c.command(o._replace(t=np.nextafter(end, np.inf))) == (0.0, 0.0)
    c.plan = None
    assert c.command(o) == (0.0, 0.0)
    # no feedback: no cone either, even for a torque far outside it
    c2, _ = _stance_tracker(feedback=False)
    c2.plan = _const_plan(0.0, 0.2, _stance_start(tau=50.0), STANCE_CH)
    assert c2.command(o._replace(t=0.1))[1] == 50.0
    assert tl.TrackingConfig().feedback is True


def test_feedback_filter_first_order_steps_and_default_dt():
    import trajlib as tl

    c, pl = _stance_tracker(tl.FeedbackGains(filter_time=0.0005), friction_cone=False)
    assert c.dt == 1e-4  # before start
    a = 1e-4 / (0.0005 + 1e-4)
    base = dict(gamma=pl["gamma"], dgamma=pl["dgamma"], dl=pl["dl"], psi=0.0, dpsi=0.0)
    F1 = c.command(_obs(t=2.1, stance=True, l=pl["l"] + 0.02, **base))[0]
    ef = a * 0.02
    assert F1 == pytest.approx(pl["F_act"] - 1.7 * 100.0 * ef, abs=1e-11)
    F2 = c.command(_obs(t=2.1, stance=True, l=pl["l"] - 0.01, **base))[0]
    ef = ef + a * (-0.01 - ef)
    assert F2 == pytest.approx(pl["F_act"] - 1.7 * 100.0 * ef, abs=1e-11)
    c.dt = 2e-4
    F3 = c.command(_obs(t=2.1, stance=True, l=pl["l"], **base))[0]
    ef = ef + 2e-4 / (0.0005 + 2e-4) * (0.0 - ef)
    assert F3 == pytest.approx(pl["F_act"] - 1.7 * 100.0 * ef, abs=1e-11)


def test_feedback_filter_default_time_constant():
    c, pl = _stance_tracker(None, friction_cone=False)
    import trajlib as tl

    c.cfg = tl.TrackingConfig(friction_cone=False)  # default gains: filter_time 0.01 s
    c.dt = 1e-4
    base = dict(gamma=pl["gamma"], dgamma=pl["dgamma"], dl=pl["dl"], psi=0.0, dpsi=0.0)
    F = c.command(_obs(t=2.1, stance=True, l=pl["l"] + 0.02, **base))[0]
    assert F == pytest.approx(pl["F_act"] - 1.7 * 100.0 * 0.02 * 1e-4 / 0.0101, abs=1e-11)


def _flight_tracker(gains=None, feedback=True):
    import trajlib as tl

    cfg = tl.TrackingConfig(feedback=feedback, gains=gains or tl.FeedbackGains(filter_time=0.0))
    c = _tracker(params=_odd(), config=cfg)
    c.gamma_d, c.dgamma_td = 0.12, -0.8
    values = {"gamma": np.array([-0.1, 0.1]), "dgamma": np.array([0.5, -0.5])}
    values["tau"] = np.array([0.3, 0.1])
    c.plan = tl.SampledPlan(1.0, 0.5, values, FLIGHT_CH)
    return c


def test_flight_feedback_in_the_plan():
    c = _flight_tracker()
    F, tau = c.command(_obs(t=1.25, gamma=0.03, dgamma=0.2))
    # plan at t = 1.25: γ 0, γ̇ 0, τ 0.2
    assert F == 0.0
    assert tau == pytest.approx(0.2 - 0.13 * (100.0 * 0.03 + 20.0 * 0.2), abs=1e-12)
    at_end = c.command(_obs(t=1.5, gamma=0.1, dgamma=-0.5))[1]
    assert at_end == pytest.approx(0.1, abs=1e-12)
    open_loop = _flight_tracker(feedback=False)
    assert open_loop.command(_obs(t=1.25, gamma=0.4, dgamma=2.0)) == (
        0.0,
        pytest.approx(0.2, abs=1e-12),
    )


def test_flight_grace_then_hold_at_their_limits():
    import trajlib as tl

    c = _flight_tracker()
    end = c.plan.end
    t = np.nextafter(end, np.inf)  # one ulp into the grace
    tau = c.command(_obs(t=t, gamma=0.1, dgamma=-0.5))[1]
    gam = 0.12 - 0.8 * (t - 1.0 - 0.5)
    ref = -0.13 * (100.0 * (0.1 - gam) + 20.0 * (-0.5 + 0.8))
    assert tau == pytest.approx(ref, abs=1e-12)
    t = end + 0.013
    tau = c.command(_obs(t=t, gamma=0.0, dgamma=0.0))[1]
    gam = 0.12 - 0.8 * 0.013
    assert tau == pytest.approx(-0.13 * (100.0 * -gam + 20.0 * 0.8), abs=1e-9)
    t_last = end + 0.02  # the grace's last instant
    tau = c.command(_obs(t=t_last, gamma=0.0, dgamma=0.0))[1]
    gam = 0.12 - 0.8 * (t_last - 1.5)
    assert tau == pytest.approx(-0.13 * (100.0 * -gam + 20.0 * 0.8), abs=1e-9)
    hold = c.command(_obs(t=np.nextafter(t_last, np.inf), gamma=0.05, dgamma=0.3))
    assert hold[0] == 0.0
    assert hold[1] == pytest.approx(-0.13 * (400.0 * (0.05 - 0.12) + 40.0 * 0.3), abs=1e-12)
    # open loop: the grace applies τ = 0, the hold stays on
    ol = _flight_tracker(feedback=False)
    assert ol.command(_obs(t=end + 0.01, gamma=0.5, dgamma=1.0)) == (0.0, 0.0)
    h = ol.command(_obs(t=end + 0.03, gamma=0.05, dgamma=0.3))[1]
    assert h == pytest.approx(-0.13 * (400.0 * (0.05 - 0.12) + 40.0 * 0.3), abs=1e-12)
    # chosen hold gains and grace time; no plan at all holds at once
    g = tl.FeedbackGains(kp_hold=9.0, kd_hold=2.0, grace_time=0.001, filter_time=0.0)
    c = _flight_tracker(g)
    h = c.command(_obs(t=end + 0.0015, gamma=0.0, dgamma=0.1))[1]
    assert h == pytest.approx(-0.13 * (9.0 * -0.12 + 2.0 * 0.1), abs=1e-12)
    c.plan = None
    h = c.command(_obs(t=0.0, gamma=0.2, dgamma=0.0))[1]
    assert h == pytest.approx(-0.13 * 9.0 * (0.2 - 0.12), abs=1e-12)


def test_flight_filter_uses_the_filter():
    import trajlib as tl

    c = _flight_tracker(tl.FeedbackGains(filter_time=0.01))
    c.dt = 1e-4
    a = 1e-4 / 0.0101
    tau = c.command(_obs(t=1.25, gamma=0.03, dgamma=0.0))[1]
    assert tau == pytest.approx(0.2 - 0.13 * 100.0 * a * 0.03, abs=1e-12)


# --- the tracker: friction cone -------------------------------------------------------------


def _ground(p, o, F_act, tau):
    """(N, T) of the static leg (docs/conventions.md): F e_l + (τ/l) e_γ."""
    F = p.k * (p.l0 - o.l) - p.c * o.dl + F_act
    s, c = math.sin(o.gamma), math.cos(o.gamma)
    return F * c - tau / o.l * s, -F * s - tau / o.l * c


def _cone_bounds(p, o, F_act, mu, off):
    """τ interval of |T| ≤ μ(N − off) for |tan γ| < 1/μ, solved by hand."""
    F = p.k * (p.l0 - o.l) - p.c * o.dl + F_act
    s, c = math.sin(o.gamma), math.cos(o.gamma)
    lo = -o.l * (F * (s + mu * c) - mu * off) / (c - mu * s)
    hi = o.l * (F * (mu * c - s) - mu * off) / (c + mu * s)
    return lo, hi


@pytest.mark.parametrize("gamma", [0.12, -0.09, 0.0])
def test_friction_cone_clip_inside_at_and_outside(gamma):
    import trajlib as tl

    p = _odd()
    c = _tracker(params=p)
    mu, off = 0.8 - 0.05, 0.025 * 1.7 * 9.7  # the default reserve and offset
    o = _obs(stance=True, l=0.45, dl=0.3, gamma=gamma)
    lo, hi = _cone_bounds(p, o, 2.0, mu, off)
    assert lo < 0 < hi
    for tau in (lo, hi):  # the bounds are on the cone
        N, T = _ground(p, o, 2.0, tau)
        assert abs(T) == pytest.approx(mu * (N - off), rel=1e-12)
    # the static leg (τ = 0): N = F cos γ, T = −F sin γ, inside
    N, T = _ground(p, o, 2.0, 0.0)
    assert abs(T) < mu * (N - off)
    assert c._inside_friction_cone(o, 2.0, 0.0, 0.0) == 0.0
    assert c._inside_friction_cone(o, 2.0, 0.3 * hi, 0.0) == 0.3 * hi
    assert c._inside_friction_cone(o, 2.0, hi, 0.0) == pytest.approx(hi, rel=1e-12)
    assert c._inside_friction_cone(o, 2.0, hi + 0.5, 0.0) == pytest.approx(hi, rel=1e-12)
    assert c._inside_friction_cone(o, 2.0, lo - 0.5, 0.0) == pytest.approx(lo, rel=1e-12)
    # the plan outside the cone is admitted, the feedback beyond it is not
    tp = hi + 0.3
    assert c._inside_friction_cone(o, 2.0, hi + 0.1, tp) == hi + 0.1
    assert c._inside_friction_cone(o, 2.0, hi + 0.5, tp) == tp
    assert c._inside_friction_cone(o, 2.0, lo - 0.2, tp) == pytest.approx(lo, rel=1e-12)
    tp = lo - 0.3
    assert c._inside_friction_cone(o, 2.0, lo - 0.5, tp) == tp
    assert c._inside_friction_cone(o, 2.0, lo - 0.1, tp) == lo - 0.1
    assert c._inside_friction_cone(o, 2.0, hi + 0.2, tp) == pytest.approx(hi, rel=1e-12)
    strict = _tracker(params=p, config=tl.TrackingConfig(cone_admits_plan=False))
    assert strict._inside_friction_cone(o, 2.0, hi + 0.1, hi + 0.3) == pytest.approx(hi, rel=1e-12)
    assert strict._inside_friction_cone(o, 2.0, lo - 0.5, tp) == pytest.approx(lo, rel=1e-12)
    assert strict._inside_friction_cone(o, 2.0, 0.1 * lo, tp) == 0.1 * lo


def test_friction_cone_chosen_reserve_and_offset():
    import trajlib as tl

    p = _odd()
    cfg = tl.TrackingConfig(friction_reserve=0.2, cone_offset=0.1)
    c = _tracker(params=p, config=cfg)
    o = _obs(stance=True, l=0.44, dl=-0.5, gamma=0.1)
    lo, hi = _cone_bounds(p, o, -1.0, 0.6, 0.1 * 1.7 * 9.7)
    assert c._inside_friction_cone(o, -1.0, 9.0, 0.0) == pytest.approx(hi, rel=1e-12)
    assert c._inside_friction_cone(o, -1.0, -9.0, 0.0) == pytest.approx(lo, rel=1e-12)
    zero = _tracker(params=p, config=tl.TrackingConfig(friction_reserve=0.0, cone_offset=0.0))
    lo, hi = _cone_bounds(p, o, -1.0, 0.8, 0.0)
    assert zero._inside_friction_cone(o, -1.0, 9.0, 0.0) == pytest.approx(hi, rel=1e-12)
    assert zero._inside_friction_cone(o, -1.0, -9.0, 0.0) == pytest.approx(lo, rel=1e-12)


@pytest.mark.parametrize("gamma", [1.0, -1.0])
def test_friction_cone_steep_leg_bounds_one_side(gamma):
    p = _odd()
    c = _tracker(params=p)
    mu, off = 0.75, 0.025 * 1.7 * 9.7
    o = _obs(stance=True, l=0.45, dl=0.0, gamma=gamma)
    F = p.k * (p.l0 - o.l) + 1.0
    s, co = math.sin(gamma), math.cos(gamma)
    # both constraints bound τ from one side: above for γ > 0, below for γ < 0
    t1 = o.l * (F * (s + mu * co) - mu * off) / (mu * s - co)
    t2 = o.l * (F * (mu * co - s) - mu * off) / (co + mu * s)
    if gamma > 0:
        bound = min(t1, t2)
        assert c._inside_friction_cone(o, 1.0, -50.0, 0.0) == -50.0
        assert c._inside_friction_cone(o, 1.0, 50.0, -60.0) == pytest.approx(bound, rel=1e-12)
    else:
        bound = max(t1, t2)
        assert c._inside_friction_cone(o, 1.0, 50.0, 0.0) == 50.0
        assert c._inside_friction_cone(o, 1.0, -50.0, 60.0) == pytest.approx(bound, rel=1e-12)
    N, T = _ground(p, o, 1.0, bound)
    assert abs(T) == pytest.approx(mu * (N - off), rel=1e-9)


def test_friction_cone_edge_along_the_torque_direction():
    # tan γ = 1/μ to the last bit: one side of the cone does not depend on τ at all
    import trajlib as tl

    mu = 0.7933881884310126
    p = tl.HopperParams(mu=mu)
    c = _tracker(params=p, config=tl.TrackingConfig(friction_reserve=0.0))
    o = _obs(stance=True, l=0.45, dl=0.0, gamma=0.9001)
    s, co = math.sin(0.9001), math.cos(0.9001)
    assert -co / 0.45 - mu * (-s / 0.45) == 0.0
    F = p.k * (p.l0 - 0.45) + 1.0
    off = 0.025 * 9.81
    hi = 0.45 * (F * (mu * co - s) - mu * off) / (co + mu * s)
    assert c._inside_friction_cone(o, 1.0, 40.0, -50.0) == pytest.approx(hi, rel=1e-12)
    assert c._inside_friction_cone(o, 1.0, -40.0, 0.0) == -40.0


def test_friction_cone_empty_gives_the_plan_or_the_midpoint():
    import trajlib as tl

    p = _odd()
    o = _obs(stance=True, l=0.52, dl=0.0, gamma=0.12)
    mu, off = 0.75, 0.025 * 1.7 * 9.7
    lo, hi = _cone_bounds(p, o, 0.1, mu, off)
    assert lo > hi  # N below the offset: no admissible torque
    c = _tracker(params=p)
    assert c._inside_friction_cone(o, 0.1, 3.0, 0.017) == 0.017
    strict = _tracker(params=p, config=tl.TrackingConfig(cone_admits_plan=False))
    out = strict._inside_friction_cone(o, 0.1, 3.0, 0.017)
    assert out == pytest.approx(0.5 * (lo + hi), rel=1e-12, abs=1e-15)


def test_stance_command_clips_the_feedback_with_the_commanded_force():
    import trajlib as tl

    c, pl = _stance_tracker(tl.FeedbackGains(filter_time=0.0))
    assert c.cfg.friction_cone is True and c.cfg.cone_admits_plan is True
    o = _obs(t=2.1, stance=True, l=pl["l"] + 0.01, dl=pl["dl"], gamma=pl["gamma"] - 0.5)
    o = o._replace(dgamma=pl["dgamma"], psi=0.07 + pl["psi"], dpsi=pl["dpsi"])
    F, tau = c.command(o)
    F_ref = pl["F_act"] - 1.7 * 100.0 * 0.01
    assert F == pytest.approx(F_ref, abs=1e-11)
    free = pl["tau"] - 1.7 * pl["l"] ** 2 * 100.0 * -0.5
    lo, hi = _cone_bounds(c.p, o, F_ref, 0.75, 0.025 * 1.7 * 9.7)
    assert free > hi > pl["tau"]
    assert tau == pytest.approx(hi, rel=1e-11)
    off, _ = _stance_tracker(tl.FeedbackGains(filter_time=0.0), friction_cone=False)
    assert off.command(o)[1] == pytest.approx(free, abs=1e-11)


# --- the tracker: configuration, guard, records -------------------------------------------


def test_tracking_config_checks_and_defaults():
    import trajlib as tl

    cfg = tl.TrackingConfig()
    assert (cfg.feasibility_guard, cfg.friction_cone, cfg.cone_admits_plan) == (True,) * 3
    assert (cfg.cone_offset, cfg.friction_reserve, cfg.leg_length_reserve) == (0.025, 0.05, 0.01)
    assert (cfg.k_dx, cfg.T_s) == (0.05, None)
    for name in ("friction_reserve", "leg_length_reserve", "cone_offset"):
        with pytest.raises(tl.ParameterError, match=f"`{name}` must be >= 0"):
            tl.TrackingConfig(**{name: -1e-12})
        tl.TrackingConfig(**{name: 0.0})
    for f in ("kp_l", "kd_l", "kp_gamma", "kd_gamma", "kp_psi", "kd_psi", "filter_time"):
        with pytest.raises(tl.ParameterError, match=rf"`gains\.{f}` must be >= 0"):
            tl.FeedbackGains(**{f: -1.0})
    for f in ("kp_hold", "kd_hold", "grace_time"):
        with pytest.raises(tl.ParameterError, match=rf"`gains\.{f}`"):
            tl.FeedbackGains(**{f: -1.0})
    assert tl.FeedbackGains(kp_l=2).kp_l == 2.0 and isinstance(tl.FeedbackGains(kp_l=2).kp_l, float)


def test_friction_reserve_must_be_below_mu():
    import trajlib as tl

    with pytest.raises(tl.ParameterError, match=r"`friction_reserve` must be < mu = 0\.8"):
        _tracker(config=tl.TrackingConfig(friction_reserve=0.8))
    c = _tracker(config=tl.TrackingConfig(friction_reserve=float(np.nextafter(0.8, 0))))
    assert c.p.mu == 0.8


def test_tracker_placement_defaults_and_state():
    import trajlib as tl

    c = _tracker(params=_odd())
    T_s = math.pi * math.sqrt(1.7 / 260.0)
    assert c.T_s == pytest.approx(T_s, abs=1e-15) and c.k_dx == 0.05
    assert c.target_angle(0.9) == pytest.approx(raibert(0.9, 0.4, T_s, 0.05, 0.52), abs=TOL)
    c = _tracker(config=tl.TrackingConfig(T_s=0.3, k_dx=0.01), gait=tl.GaitTarget(dx=0.2))
    assert c.target_angle(0.9) == pytest.approx(raibert(0.9, 0.2, 0.3, 0.01, 0.5), abs=TOL)
    assert (c.plan, c.stance, c.gamma_d, c.dgamma_td, c.plan_psi0) == (None, False, 0.0, 0.0, 0.0)
    assert c.solves == [] and c._ef == [0.0] * 6 and c.name == "fixed"
    assert tl.PlanTracker.name == "tracker"


def _report(feasible, friction, leg_length):
    return SimpleNamespace(
        feasible=feasible, margins={"friction": friction, "leg_length": leg_length}
    )


def test_guard_decision_at_the_reserves(monkeypatch):
    import trajlib as tl
    from trajlib.sim.controllers import tracking

    seen = []

    def fake(report):
        def feas(traj):
            seen.append(traj)
            return report

        monkeypatch.setattr(tracking, "feasibility", feas)

    c = _tracker()
    below = np.nextafter
    cases = [
        ((True, 0.05, 0.01), True),
        ((True, 0.05, 0.3), True),
        ((True, 0.3, 0.01), True),
        ((True, below(0.05, 0), 0.3), False),
        ((True, 0.3, below(0.01, 0)), False),
        ((False, 0.3, 0.3), False),
    ]
    for args, safe in cases:
        fake(_report(*args))
        assert bool(c.plan_is_safe("traj")) is safe, args
    assert seen == ["traj"] * len(cases)
    zero = _tracker(config=tl.TrackingConfig(friction_reserve=0.0, leg_length_reserve=0.0))
    for args, safe in [
        ((True, 0.0, 0.0), True),
        ((True, -5e-324, 0.0), False),
        ((True, 0.0, -5e-324), False),
    ]:
        fake(_report(*args))
        assert bool(zero.plan_is_safe("traj")) is safe, args


def test_guard_on_a_real_plan():
    import trajlib as tl

    p = tl.HopperParams()
    b = tl.stance_boundary(tl.nominal_touchdown(p), p)
    traj = tl.closed_form_stance(b, 0.26, p)
    rep = tl.feasibility(traj)
    c = _tracker()
    assert bool(c.plan_is_safe(traj)) is True
    tight = tl.TrackingConfig(leg_length_reserve=rep.margins["leg_length"] + 1e-6)
    assert bool(_tracker(config=tight).plan_is_safe(traj)) is False
    fr = float(rep.margins["friction"])
    assert bool(_tracker(config=tl.TrackingConfig(friction_reserve=fr)).plan_is_safe(traj)) is True
    up = float(np.nextafter(fr, 1))
    assert bool(_tracker(config=tl.TrackingConfig(friction_reserve=up)).plan_is_safe(traj)) is False


def test_touchdown_record_and_late():
    import trajlib as tl

    traj = LinearTraj(0.25, _stance_start(), {"F_act": 4.0})
    c = _tracker(traj=traj, info={"plan_feasible": 1.0}, log={"seed": "x"})
    c._ef = [1.0] * 6
    o = _obs(t=3.0, stance=True, psi=0.3)
    info = c.start(o, 2e-4)
    assert c.dt == 2e-4 and c.seen == [o]
    assert set(info) == {"solve_time", "plan_duration", "plan_feasible"}
    assert info["plan_duration"] == 0.25 and info["plan_feasible"] == 1.0
    assert 0 <= info["solve_time"] < 1.0
    assert c.solves == [
        {"kind": "stance", "t": 3.0, "time": info["solve_time"], "duration": 0.25, "seed": "x"}
    ]
    assert c.stance is True and c._ef == [0.0] * 6 and c.plan_psi0 == 0.3
    assert (c.plan.t0, c.plan.T, c.plan.n, c.plan.names) == (3.0, 0.25, 2001, STANCE_CH)
    assert c.plan.at(3.125)[0] == pytest.approx(1.5 + 4.0 * 0.125, abs=1e-12)
    # late: after a flight plan that ended before the touchdown
    c.stance = False
    c.plan = _const_plan(1.0, 0.5, {"gamma": 0.0, "dgamma": 0.0, "tau": 0.0}, FLIGHT_CH)
    info = c.on_touchdown(o._replace(t=1.53))
    assert info["late"] == pytest.approx(0.03, abs=1e-14)
    assert set(info) == {"late", "solve_time", "plan_duration", "plan_feasible"}
    c.stance = False
    c.plan = _const_plan(1.0, 0.5, {"gamma": 0.0, "dgamma": 0.0, "tau": 0.0}, FLIGHT_CH)
    assert "late" not in c.on_touchdown(o._replace(t=1.5))  # exactly on time
    assert "late" not in c.on_touchdown(o._replace(t=9.0))  # after a stance plan
    c.plan, c.stance = None, False
    assert "late" not in c.on_touchdown(o._replace(t=9.0))
    assert tl.StancePlan(traj).info == {}


def test_liftoff_record_cut_and_overrun():
    import trajlib as tl

    fplan = _const_plan(0.0, 0.4, {"gamma": 0.1, "dgamma": 0.0, "tau": 0.0}, FLIGHT_CH)
    ref = tl.FlightPlanRef(0.11, -0.7, fplan, {"flight_plan_ok": 1.0}, {"success": True})
    c = _tracker(flight=ref)
    c.stance = True
    c.plan = _const_plan(1.0, 0.25, _stance_start(), STANCE_CH)
    c._ef = [1.0] * 6
    info = c.on_liftoff(_obs(t=1.2))
    assert set(info) == {"cut", "gamma_d", "flight_plan_ok", "solve_time", "plan_duration"}
    assert info["cut"] == pytest.approx(0.05, abs=1e-14)
    assert info["gamma_d"] == 0.11 and info["plan_duration"] == 0.4
    assert (c.gamma_d, c.dgamma_td, c.plan, c.stance) == (0.11, -0.7, fplan, False)
    assert c._ef == [0.0] * 6
    assert c.solves[-1] == {
        "kind": "flight", "t": 1.2, "time": info["solve_time"], "duration": 0.4, "success": True
    }  # fmt: skip
    for t, key, value in ((1.3, "overrun", 0.05), (1.25, "overrun", 0.0)):
        c.stance = True
        c.plan = _const_plan(1.0, 0.25, _stance_start(), STANCE_CH)
        info = c.on_liftoff(_obs(t=t))
        assert info[key] == pytest.approx(value, abs=1e-14) and "cut" not in info
    c.stance = False  # after a flight plan: neither
    info = c.on_liftoff(_obs(t=5.0))
    assert "cut" not in info and "overrun" not in info
    c.plan, c.stance = None, True
    assert "overrun" not in c.on_liftoff(_obs(t=5.0))
    # no flight plan: hold at once, no solve recorded
    c.flight = tl.FlightPlanRef(0.2, 0.3, None, {"flight_plan_ok": 0.0})
    n = len(c.solves)
    c.stance = True
    c.plan = _const_plan(1.0, 0.25, _stance_start(), STANCE_CH)
    info = c.on_liftoff(_obs(t=1.2))
    assert info == {"cut": pytest.approx(0.05, abs=1e-14), "gamma_d": 0.2, "flight_plan_ok": 0.0}
    assert len(c.solves) == n and c.plan is None and c.dgamma_td == 0.3


def test_time_stats_and_summary():
    from trajlib.sim.controllers.tracking import _time_stats

    assert _time_stats([]) == {"count": 0}
    s = _time_stats([0.3, 0.1, 0.9, 0.2])
    assert s == {
        "count": 4,
        "median_s": pytest.approx(0.25, abs=1e-15),
        "max_s": 0.9,
        "total_s": pytest.approx(1.5, abs=1e-15),
    }
    assert type(s["count"]) is int and type(s["max_s"]) is float
    c = _tracker()
    assert c.summary() == {"stance_solves": {"count": 0}, "flight_plans": {"count": 0}}
    c.solves = [
        {"kind": "stance", "time": 0.5},
        {"kind": "flight", "time": 0.1},
        {"kind": "stance", "time": 0.3},
    ]
    got = c.summary()
    assert got["stance_solves"] == {"count": 2, "median_s": 0.4, "max_s": 0.5, "total_s": 0.8}
    assert got["flight_plans"] == {"count": 1, "median_s": 0.1, "max_s": 0.1, "total_s": 0.1}


def test_closed_form_flight_by_hand():
    p = _odd()
    c = _tracker(params=p)
    c.dt = 1e-4
    o = _obs(t=0.5, y=0.6, dx=0.45, dy=1.2, gamma=-0.09, dgamma=-0.5)
    T_s = math.pi * math.sqrt(1.7 / 260.0)
    gd = raibert(0.45, 0.4, T_s, 0.05, 0.52)
    y_td = 0.52 * math.cos(gd)
    T = (1.2 + math.sqrt(1.2**2 + 2 * 9.7 * (0.6 - y_td))) / 9.7
    dy_td = 1.2 - 9.7 * T
    dg_td = -(0.45 * math.cos(gd) + dy_td * math.sin(gd)) / 0.52
    ref = c.closed_form_flight(o)
    assert ref.gamma_d == pytest.approx(gd, abs=TOL)
    assert ref.dgamma_td == pytest.approx(dg_td, abs=1e-10)
    assert ref.info == {"flight_plan_ok": 1.0} and ref.log == {"success": True, "status": 0}
    plan = ref.plan
    assert plan.t0 == 0.5 and plan.T == pytest.approx(T, rel=1e-12) and plan.n == 2001
    assert plan.names == FLIGHT_CH
    co = quintic([-0.09, -0.5, 0.0], [gd, dg_td, 0.0], T).coef
    for k in (0, 1, 700, 1333, 2000):
        t = T * k / 2000
        powers = np.array([t**i for i in range(6)])
        gam = co @ powers
        dgam = co[1:] @ (np.arange(1, 6) * powers[:5])
        ddgam = co[2:] @ (np.arange(2, 6) * np.arange(1, 5) * powers[:4])
        got = plan.rows[k]
        assert got == pytest.approx([gam, dgam, 0.13 * ddgam], abs=1e-9)
    assert c.plan_flight(o).gamma_d == ref.gamma_d


def test_closed_form_flight_without_a_flight():
    import trajlib as tl

    c = _tracker()
    c.dgamma_td = 0.123
    c.dt = 1e-4
    below = _obs(y=0.3, dy=-0.1, dx=0.4)  # apex under the touchdown height
    ref = c.closed_form_flight(below)
    assert ref.plan is None and ref.dgamma_td == 0.123 and ref.info == {"flight_plan_ok": 0.0}
    assert ref.gamma_d == pytest.approx(c.target_angle(0.4), abs=1e-15) and ref.log == {}
    o = _obs(y=0.5, dy=0.02, dx=0.4)
    T = float(tl.flight_time(0.5, 0.02, 0.5 * math.cos(c.target_angle(0.4)), c.p))
    c.dt = T
    assert c.closed_form_flight(o).plan is None
    c.dt = float(np.nextafter(T, 0))
    assert c.closed_form_flight(o).plan is not None


# --- the liftoff-angle shift ----------------------------------------------------------------


def _planner(**cfg):
    import trajlib as tl
    from trajlib.sim.controllers import BVPControllerConfig

    p, gait = _odd(), tl.GaitTarget(dx=0.35, apex=0.78)
    c = tl.BVPController(p, gait, BVPControllerConfig(**cfg))
    return c.shifts, c


def test_shift_constants():
    from trajlib.sim.controllers import liftoff_shift as ls

    assert (ls.SECANT_ITERATIONS, ls.SECANT_STEP, ls.SECANT_TOLERANCE) == (4, 0.01, 1e-9)
    assert ls.REPLAN_FRACTION == 0.5


def test_touchdown_clamps_the_sink_speed():
    from trajlib.sim.controllers.liftoff_shift import LiftoffShiftPlanner

    td = LiftoffShiftPlanner.touchdown(_obs(gamma=0.1, dx=0.3, dy=0.2), 1e-6)
    assert (td.gamma, td.dx, td.dy) == (0.1, 0.3, -1e-6)
    assert LiftoffShiftPlanner.touchdown(_obs(dy=-2.0), 1e-6).dy == -2.0
    assert LiftoffShiftPlanner.touchdown(_obs(dy=-1e-7), 1e-6).dy == -1e-6
    assert LiftoffShiftPlanner.touchdown(_obs(dy=-0.5), 0.7).dy == -0.7


def test_boundary_with_a_shift_by_hand():
    import trajlib as tl

    pl, c = _planner()
    p = pl.p
    td = tl.TouchdownState(0.09, 0.42, -2.3)
    plain = tl.stance_boundary(td, p, pl.gait)
    b0 = pl.boundary(td, 0.0)
    assert np.array_equal(b0.start, plain.start) and np.array_equal(b0.end, plain.end)
    b = pl.boundary(td, 0.04)
    assert np.array_equal(b.start, plain.start) and b.convention == "consistent"
    g = -0.09 + 0.04
    dy = math.sqrt(2 * 9.7 * (0.78 - 0.52 * math.cos(g)))
    dl = -0.35 * math.sin(g) + dy * math.cos(g)
    dgam = -(0.35 * math.cos(g) + dy * math.sin(g)) / 0.52
    ddl = 0.52 * dgam**2 - 9.7 * math.cos(g)
    ddgam = (9.7 * math.sin(g) - 2 * dl * dgam) / 0.52
    np.testing.assert_allclose(b.end, [0.52, g, dl, dgam, ddl, ddgam], rtol=0, atol=1e-12)
    paper, _ = _planner(convention="paper")
    pb = paper.boundary(td, 0.0)
    ref = tl.stance_boundary(td, p, pl.gait, "paper")
    assert pb.convention == "paper" and np.array_equal(pb.end, ref.end)
    assert not np.allclose(ref.end, plain.end)


def test_stance_times():
    import trajlib as tl

    pl, _ = _planner(free_time=False, stance_time=0.27)
    assert pl.fixed_time() == 0.27
    b = pl.boundary(tl.TouchdownState(0.09, 0.42, -2.3), 0.0)
    assert pl.closed_form_time(b) == 0.27
    pl, _ = _planner(free_time=False)
    assert pl.fixed_time() == pytest.approx(tl.nominal_stance_time(pl.p, pl.gait), rel=1e-14)
    c = tl.BVPController()
    assert c.shifts.fixed_time() == pytest.approx(0.2638, abs=5e-5)
    free, _ = _planner()
    from trajlib.planning.bvp import StanceProblem

    prob = StanceProblem(b, free.p, free.cfg.cost)
    T = free.closed_form_time(b)
    assert T == pytest.approx(tl.optimal_free_time(b, prob.rho_t, prob.weights), rel=1e-14)
    assert abs(T - 0.27) > 1e-3


def test_predicted_psi_by_hand():
    import trajlib as tl

    pl, _ = _planner()
    p = pl.p
    td = tl.TouchdownState(0.09, 0.42, -2.3)
    o = _obs(stance=True, psi=0.05, dpsi=-0.3)
    for shift in (0.0, 0.03):
        b = pl.boundary(td, shift)
        T = pl.closed_form_time(b)
        ch = tl.closed_form_stance(b, T, p, -0.3).evaluate([T], ("psi", "dpsi"))
        g_lo, dl, dg = b.end[1], b.end[2], b.end[3]
        dy = dl * math.cos(g_lo) - 0.52 * dg * math.sin(g_lo)
        g_next = math.asin(0.35 * pl.p.stance_half_period / 2 / 0.52)
        y0, y1 = 0.52 * math.cos(g_lo), 0.52 * math.cos(g_next)
        T_f = (dy + math.sqrt(dy**2 + 2 * 9.7 * (y0 - y1))) / 9.7
        swing = -(0.13 / 0.6) * (g_next - g_lo - dg * T_f)
        ref = 0.05 + float(ch["psi"][0]) + float(ch["dpsi"][0]) * T_f + swing
        assert pl.predicted_psi(td, o, shift) == pytest.approx(ref, abs=1e-12)


def _secant(f, goal, lim, iterations=4, step=0.01, tol=1e-9):
    """The documented search, replayed: secant from 0 and ``step``, clipped, stops early."""
    a, fa, b = 0.0, f(0.0) - goal, step
    for _ in range(iterations):
        fb = f(b) - goal
        if fb == fa:
            break
        a, fa, b = b, fb, b - fb * (b - a) / (fb - fa)
        b = min(max(b, -lim), lim)
        if abs(fa) < tol:
            break
    return b


def _spy(pl, f):
    calls = []

    def fake(td, obs, shift):
        calls.append(shift)
        return f(shift)

    pl.predicted_psi = fake
    return calls


def test_shift_secant_on_a_line():
    import trajlib as tl

    pl, _ = _planner()
    td = tl.TouchdownState(0.09, 0.42, -2.3)
    o = _obs(stance=True, psi=0.2)
    calls = _spy(pl, lambda d: 0.15 + 2.0 * d)
    # goal = ψ + 0.5 (ψ_d − ψ) = 0.1 (ψ_d = 0)
    d = pl.shift(td, o)
    assert d == pytest.approx((0.1 - 0.15) / 2.0, abs=1e-15) and type(d) is float
    assert calls[:2] == [0.0, 0.01] and len(calls) == 3
    pl2, _ = _planner(attitude_gain=0.25, psi_d=0.04)
    _spy(pl2, lambda d: 0.15 + 2.0 * d)
    goal = 0.2 + 0.25 * (0.04 - 0.2)
    assert pl2.shift(td, o) == pytest.approx((goal - 0.15) / 2.0, abs=1e-15)
    for gain, goal in ((0.0, 0.2), (1.0, 0.04)):
        pl3, _ = _planner(attitude_gain=gain, psi_d=0.04)
        _spy(pl3, lambda d: 0.15 + 2.0 * d)
        assert pl3.shift(td, o) == pytest.approx((goal - 0.15) / 2.0, abs=1e-15)


def test_shift_clip_and_flat_objective():
    import trajlib as tl

    pl, _ = _planner()
    td = tl.TouchdownState(0.09, 0.42, -2.3)
    o = _obs(stance=True, psi=0.2)
    calls = _spy(pl, lambda d: 0.6 + 2.0 * d)  # root at −0.25, beyond the bound
    assert pl.shift(td, o) == -0.1
    assert calls == [0.0, 0.01, -0.1, -0.1]
    _spy(pl, lambda d: -0.6 + 2.0 * d)
    assert pl.shift(td, o) == 0.1
    small, _ = _planner(max_liftoff_shift=0.05)
    _spy(small, lambda d: -0.6 + 2.0 * d)
    assert small.shift(td, o) == 0.05
    _spy(small, lambda d: 0.1 + 2.0 * d)  # root at 0, inside the bound
    assert small.shift(td, o) == pytest.approx(0.0, abs=1e-17)
    calls = _spy(pl, lambda d: 0.3)
    assert pl.shift(td, o) == 0.01 and calls == [0.0, 0.01]


def test_shift_secant_iterations_on_a_curve():
    import trajlib as tl

    pl, _ = _planner()
    td = tl.TouchdownState(0.09, 0.42, -2.3)
    o = _obs(stance=True, psi=0.0)

    def f(d):
        return math.exp(40 * d) - 2.5

    calls = _spy(pl, f)
    got = pl.shift(td, o)
    ref = _secant(f, 0.0, 0.1)
    assert got == ref
    assert len(calls) == 5  # the objective at 0, the step and three secant points
    for it in (3, 5):
        assert abs(_secant(f, 0.0, 0.1, iterations=it) - ref) > 1e-12
    assert abs(_secant(f, 0.0, 0.1, step=0.02) - ref) > 1e-12
    assert abs(ref - math.log(2.5) / 40) < 1e-4
    # the tolerance stops the search: a root reached to 1e-9 within 3 points
    calls = _spy(pl, lambda d: 1e-3 * d + 5e-10 * (d > 0.005))
    pl.shift(td, o)
    assert len(calls) == 3


def test_shift_tolerance_is_strict():
    import trajlib as tl

    pl, _ = _planner()
    td = tl.TouchdownState(0.09, 0.42, -2.3)
    values = {0.0: 1.0, 0.01: 1e-9}  # the step lands exactly on the tolerance
    calls = _spy(pl, lambda d: values.get(d, 0.0))
    pl.shift(td, _obs(stance=True, psi=0.0))
    assert len(calls) == 3  # not below it: one more secant point


def test_shift_off_without_attitude_or_with_the_paper_convention():
    import trajlib as tl

    td = tl.TouchdownState(0.09, 0.42, -2.3)
    o = _obs(stance=True, psi=0.2)
    for cfg in ({"attitude": "none"}, {"convention": "paper"}):
        pl, _ = _planner(**cfg)
        calls = _spy(pl, lambda d: 1.0 + d)
        assert pl.shift(td, o) == 0.0 and calls == []


def test_shift_on_the_real_objective_against_bisection():
    import trajlib as tl

    c = tl.BVPController()
    p = c.p
    td0 = tl.nominal_touchdown(p)
    o = _obs(t=0.0, stance=True, y=0.5 * math.cos(td0.gamma), dx=td0.dx, dy=td0.dy)
    o = o._replace(gamma=td0.gamma, psi=0.01, dpsi=-0.05)
    td = c.shifts.touchdown(o, 1e-6)

    def f(d):
        return c.shifts.predicted_psi(td, o, d) - 0.005

    lo, hi = -0.1, 0.1
    assert f(lo) < 0 < f(hi)
    for _ in range(45):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) < 0 else (lo, mid)
    assert c.shifts.shift(td, o) == pytest.approx(lo, abs=1e-10)


def test_solve_builds_the_shifted_problem(monkeypatch):
    import trajlib as tl
    from trajlib.sim.controllers import liftoff_shift

    got = {}

    def fake(problem, options, warm_start=None):
        got.update(problem=problem, options=options, warm=warm_start)
        return "solution"

    monkeypatch.setattr(liftoff_shift, "solve_stance", fake)
    solver = tl.SolverOptions(tol=1e-5)
    pl, _ = _planner(solver=solver, cost=tl.StanceCost(rho_u=3.0))
    td = tl.TouchdownState(0.09, 0.42, -2.3)
    assert pl.solve(td, _obs(dpsi=0.37), 0.03, "warm") == "solution"
    prob = got["problem"]
    assert got["options"] is solver and got["warm"] == "warm"
    assert prob.T is None and prob.dpsi0 == 0.37 and prob.params is pl.p
    assert prob.cost.rho_u == 3.0
    np.testing.assert_array_equal(prob.boundary.end, pl.boundary(td, 0.03).end)
    fixed, _ = _planner(free_time=False, stance_time=0.29)
    fixed.solve(td, _obs(), 0.0, None)
    assert got["problem"].T == 0.29 and got["warm"] is None


def test_guard_shifts_and_first_safe_plan():
    from trajlib.sim.controllers.liftoff_shift import first_safe_plan, guard_shifts

    assert guard_shifts(0.06, True) == [0.06, 0.03, 0.0]
    assert guard_shifts(-0.06, True) == [-0.06, -0.03, 0.0]
    assert guard_shifts(0.06, False) == [0.06]
    assert guard_shifts(0.0, True) == [0.0]
    asked = []

    def plan_at(d):
        asked.append(d)
        return ("plan", d)

    r = first_safe_plan([0.06, 0.03, 0.0], plan_at, None)
    assert (r.plan, r.shift, r.replans, r.safe) == (("plan", 0.06), 0.06, 0, None)
    assert asked == [0.06]
    for n_bad, replans in ((0, 0), (1, 1), (2, 2)):
        asked.clear()
        r = first_safe_plan(
            [0.06, 0.03, 0.0], plan_at, lambda pl, k=n_bad: pl[1] in (0.06, 0.03, 0.0)[k:]
        )
        assert (r.plan, r.replans, r.safe) == (("plan", (0.06, 0.03, 0.0)[n_bad]), replans, True)
        assert r.shift == (0.06, 0.03, 0.0)[n_bad] and len(asked) == replans + 1
    r = first_safe_plan([0.06, 0.03, 0.0], plan_at, lambda pl: 0)
    assert (r.plan, r.shift, r.replans, r.safe) == (("plan", 0.0), 0.0, 2, False)
    assert r.safe is False
    r = first_safe_plan([0.06, 0.03, 0.0], plan_at, lambda pl: pl[1] == 0.03 and 1)
    assert r.safe is True and r.replans == 1
    r = first_safe_plan([0.06, 0.03], lambda d: None, lambda pl: True)
    assert (r.plan, r.shift, r.replans, r.safe) == (None, 0.06, 0, None)


# --- the online BVP controller --------------------------------------------------------------


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"attitude": "psi"}, r"`attitude` must be 'liftoff-angle' or 'none'"),
        ({"attitude_gain": -1e-9}, r"`attitude_gain` must lie in \[0, 1\]"),
        ({"attitude_gain": 1.0 + 1e-9}, r"`attitude_gain` must lie in \[0, 1\]"),
        ({"max_liftoff_shift": -1e-9}, r"`max_liftoff_shift` must be >= 0"),
        ({"psi_d": math.inf}, r"`psi_d` must be finite"),
        ({"stance_time": 0.0}, r"`stance_time` must be > 0"),
        ({"friction_reserve": -1.0}, r"`friction_reserve`"),
    ],
)
def test_bvp_config_checks(options, match):
    import trajlib as tl
    from trajlib.sim.controllers import BVPControllerConfig

    with pytest.raises(tl.ParameterError, match=match):
        BVPControllerConfig(**options)


def test_bvp_config_defaults_and_limits():
    from trajlib.sim.controllers import BVPControllerConfig

    cfg = BVPControllerConfig()
    assert (cfg.convention, cfg.free_time, cfg.stance_time) == ("consistent", True, None)
    assert (cfg.attitude, cfg.attitude_gain, cfg.max_liftoff_shift, cfg.psi_d) == (
        "liftoff-angle", 0.5, 0.1, 0.0,
    )  # fmt: skip
    assert cfg.cost.rho_u == 0.0 and cfg.feasibility_guard is True
    for ok in (
        {"attitude": "none"},
        {"attitude_gain": 0.0},
        {"attitude_gain": 1.0},
        {"max_liftoff_shift": 0.0},
    ):
        BVPControllerConfig(**ok)


def _sol(success, traj=None, **kw):
    """A stand-in StanceSolution (NumPy bool and IntEnum status, as the solver's)."""
    import trajlib as tl

    status = tl.SolveStatus.CONVERGED if success else tl.SolveStatus.BC_TOLERANCE
    base = dict(status=status, solve_time=0.0125, seed="warm", method="collocation")
    return SimpleNamespace(success=np.bool_(success), trajectory=traj, **(base | kw))


def _bvp_with_fakes(shift, outcomes, safe, **cfg):
    """A BVP controller with the shift, the solves and the guard's answers given."""
    import trajlib as tl
    from trajlib.sim.controllers import BVPControllerConfig

    c = tl.BVPController(config=BVPControllerConfig(**cfg))
    c._shifts.shift = lambda td, obs: shift
    calls = []

    def solve(td, obs, d, warm):
        calls.append((d, warm, td.dy))
        return outcomes[min(len(calls), len(outcomes)) - 1](d)

    c._shifts.solve = solve
    checked = []

    def is_safe(traj):
        checked.append(traj)
        return safe(traj)

    c.plan_is_safe = is_safe
    return c, calls, checked


def _td_obs(**kw):
    import trajlib as tl

    td = tl.nominal_touchdown(tl.HopperParams())
    o = _obs(t=0.0, stance=True, y=0.5 * math.cos(td.gamma), dx=td.dx, dy=td.dy, l=0.5)
    return o._replace(gamma=td.gamma, **kw)


def test_bvp_plan_stance_first_safe_plan():
    c, calls, checked = _bvp_with_fakes(
        0.04, [lambda d: _sol(True, f"traj{d}", seed="exact")], lambda t: True
    )
    sp = c.plan_stance(_td_obs(dy=0.3))
    assert sp.trajectory == "traj0.04"
    assert sp.info == {
        "solve_ok": 1.0, "fallback": 0, "liftoff_shift": 0.04, "replans": 0, "plan_feasible": 1.0
    }  # fmt: skip
    assert sp.log == {
        "success": True, "status": 0, "solver_time": 0.0125, "seed": "exact",
        "method": "collocation",
    }  # fmt: skip
    assert type(sp.log["success"]) is bool and type(sp.log["status"]) is int
    assert type(sp.info["solve_ok"]) is float and type(sp.info["plan_feasible"]) is float
    assert calls == [(0.04, None, -1e-6)] and checked == ["traj0.04"]
    sol = c._warm
    c.plan_stance(_td_obs())
    assert calls[-1][1] is sol and sol.trajectory == "traj0.04"


def test_bvp_guard_replans_halve_then_zero():
    c, calls, checked = _bvp_with_fakes(
        0.04, [lambda d: _sol(True, f"traj{d}")], lambda t: t == "traj0.02"
    )
    sp = c.plan_stance(_td_obs())
    assert [d for d, _, _ in calls] == [0.04, 0.02] and sp.trajectory == "traj0.02"
    assert (sp.info["replans"], sp.info["liftoff_shift"], sp.info["plan_feasible"]) == (
        1, 0.02, 1.0,
    )  # fmt: skip
    c, calls, _ = _bvp_with_fakes(0.04, [lambda d: _sol(True, f"traj{d}")], lambda t: False)
    sp = c.plan_stance(_td_obs())
    assert [d for d, _, _ in calls] == [0.04, 0.02, 0.0] and sp.trajectory == "traj0.0"
    assert (sp.info["replans"], sp.info["liftoff_shift"], sp.info["plan_feasible"]) == (
        2, 0.0, 0.0,
    )  # fmt: skip
    c, calls, checked = _bvp_with_fakes(
        0.04, [lambda d: _sol(True, "t")], lambda t: False, feasibility_guard=False
    )
    sp = c.plan_stance(_td_obs())
    assert len(calls) == 1 and checked == [] and math.isnan(sp.info["plan_feasible"])
    assert sp.info["replans"] == 0 and sp.info["liftoff_shift"] == 0.04


def test_bvp_failed_solve_falls_back_to_the_closed_form():
    import trajlib as tl

    c, calls, _ = _bvp_with_fakes(
        0.03, [lambda d: _sol(False, None, seed="exact", method="shooting")], lambda t: True
    )
    c._warm = "before"
    o = _td_obs(dpsi=0.2)
    sp = c.plan_stance(o)
    assert sp.info["solve_ok"] == 0.0 and sp.info["fallback"] == 1
    assert sp.log["success"] is False and sp.log["status"] == 3 and sp.log["method"] == "shooting"
    assert c._warm == "before"
    td = c.shifts.touchdown(o, 1e-6)
    b = c.shifts.boundary(td, 0.03)
    T = c.shifts.closed_form_time(b)
    assert sp.trajectory.duration == pytest.approx(T, rel=1e-14)
    end = sp.trajectory.evaluate([T], ("gamma", "dpsi"))
    assert end["gamma"][0] == pytest.approx(-td.gamma + 0.03, abs=1e-12)
    ref = tl.closed_form_stance(b, T, c.p, 0.2).evaluate([T], ("dpsi",))["dpsi"][0]
    assert end["dpsi"][0] == pytest.approx(ref, abs=1e-12)


def test_bvp_summary_counts():
    import trajlib as tl

    c = tl.BVPController()
    assert c.name == "bvp" and c.shifts is c._shifts
    c.solves = [
        {"kind": "stance", "time": 0.1, "success": True, "seed": "warm", "method": "collocation"},
        {"kind": "flight", "time": 0.2, "success": True},
        {"kind": "stance", "time": 0.3, "success": False, "seed": "exact", "method": "shooting"},
        {"kind": "stance", "time": 0.2, "success": True, "seed": "warm", "method": "collocation"},
    ]
    s = c.summary()
    assert set(s) == {
        "stance_solves", "flight_plans", "stance_failures", "stance_seeds", "stance_methods"
    }  # fmt: skip
    assert s["stance_failures"] == 1
    assert s["stance_seeds"] == {"warm": 2, "exact": 1}
    assert s["stance_methods"] == {"collocation": 2, "shooting": 1}
    assert s["stance_solves"]["count"] == 3 and s["flight_plans"]["count"] == 1


def test_bvp_real_touchdown_record():
    import trajlib as tl

    c = tl.BVPController()
    info = c.start(_td_obs(), 1e-4)
    assert set(info) == {
        "solve_time", "plan_duration", "solve_ok", "fallback", "liftoff_shift", "replans",
        "plan_feasible",
    }  # fmt: skip
    assert (info["solve_ok"], info["fallback"], info["replans"], info["plan_feasible"]) == (
        1.0, 0, 0, 1.0,
    )  # fmt: skip
    assert 0.0 < abs(info["liftoff_shift"]) <= 0.1
    assert c.solves[0]["success"] is True and c.solves[0]["kind"] == "stance"
    assert set(c.solves[0]) == {
        "kind", "t", "time", "duration", "success", "status", "solver_time", "seed", "method"
    }  # fmt: skip


# --- the library controller -----------------------------------------------------------------


class FakeSource:
    """A trajectory source: answers (or exceptions) in turn, the last one for ever."""

    names = ("gamma", "dx", "dl")

    def __init__(self, *answers):
        self.answers, self.calls = list(answers), []

    def query(self, point, *, dpsi0, psi0, liftoff_shift):
        self.calls.append((dict(point), dpsi0, psi0, liftoff_shift))
        a = self.answers[min(len(self.calls), len(self.answers)) - 1]
        if isinstance(a, BaseException):
            raise a
        return a


class Unreachable(Exception):
    pass


class Timeout(Unreachable):
    pass


def _real_traj(shift=0.0):
    import trajlib as tl

    p = tl.HopperParams()
    td = tl.nominal_touchdown(p)
    b = tl.stance_boundary(td, p)
    return tl.closed_form_stance(b, 0.26 + shift, p)


def _answer(feasible=True, traj=None):
    return SimpleNamespace(trajectory=traj if traj is not None else _real_traj(), feasible=feasible)


def _lib(source, *, online=None, shift=None, errors=None, **cfg):
    """A library controller on ``source`` with the online solve (and δ) given."""
    from trajlib.sim.controllers import LibraryController, LibraryControllerConfig

    c = LibraryController(source, config=LibraryControllerConfig(**cfg), source_errors=errors)
    solves = []
    if online is not None:

        def solve(td, obs, d, warm):
            solves.append((d, warm))
            out = online(d)
            if isinstance(out, BaseException):
                raise out
            return out

        c._shifts.solve = solve
    if shift is not None:
        c._shifts.shift = lambda td, obs: shift
    return c, solves


def test_library_constants_and_config_defaults():
    import trajlib as tl
    from trajlib.sim.controllers import LibraryControllerConfig
    from trajlib.sim.controllers import library_controller as lc

    assert lc.DEFAULT_DEADLINE == 0.01 and lc.DEFAULT_LIBRARY_RHO_U == 1e4
    assert lc.PLAN_SOURCES == ("library", "online", "pd")
    assert lc.FALLBACK_CAUSES == (
        "outside_grid", "unconverged_cell", "infeasible", "invalid_point", "unreachable",
        "deadline", "source_error", "online_failed",
    )  # fmt: skip
    assert lc._SOURCE_DOWN == ("unreachable", "deadline", "source_error")
    assert lc._POINT_INPUTS == ("gamma", "dx", "dy", "dl", "dpsi0")
    cfg = LibraryControllerConfig()
    assert cfg.cost.rho_u == 1e4 and cfg.cost.rho_t is None and cfg.deadline == 0.01
    assert cfg.require_feasible is True and cfg.pd_gains == tl.PDGains()
    assert cfg.attitude == "liftoff-angle" and cfg.max_liftoff_shift == 0.1
    with pytest.raises(tl.ParameterError, match="`deadline` must be > 0"):
        LibraryControllerConfig(deadline=0.0)
    with pytest.raises(tl.ParameterError, match="attitude_gain"):
        LibraryControllerConfig(attitude_gain=2.0)


def test_library_config_from_library():
    import trajlib as tl
    from trajlib.sim.controllers import LibraryControllerConfig

    spec = {
        "cost": {"w_l": 2.0, "w_gamma": 3.0, "rho_u": 50.0, "rho_t": 7.0, "extra": 1},
        "solver": {"tol": 1e-4, "max_nodes": 900, "time_limit": 2.0, "method": "collocation"},
    }
    lib = SimpleNamespace(grid_spec=spec, convention="paper")
    cfg = LibraryControllerConfig.from_library(lib, deadline=0.5)
    assert cfg.convention == "paper" and cfg.deadline == 0.5
    assert cfg.cost == tl.StanceCost(w_l=2.0, w_gamma=3.0, rho_u=50.0, rho_t=7.0)
    assert cfg.solver == tl.SolverOptions(tol=1e-4, max_nodes=900, time_limit=2.0)
    lib.grid_spec = {"cost": {"rho_u": 5.0}, "solver": {}}
    cfg = LibraryControllerConfig.from_library(lib, convention="consistent")
    assert cfg.convention == "consistent" and cfg.cost == tl.StanceCost(rho_u=5.0)
    assert cfg.deadline == 0.01 and type(cfg) is LibraryControllerConfig


def test_library_controller_construction():
    import trajlib as tl
    from trajlib.sim.controllers import LibraryController
    from trajlib.sim.controllers.library_controller import source_axis_names

    c = LibraryController(FakeSource())
    assert c.name == "library" and c.axis_names == ("gamma", "dx", "dl")
    assert c.source_errors == () and c.sources == {} and c.fallbacks == {}
    assert c._pd.gains == tl.PDGains() and c._pd.p is c.p and c._pd.gait is c.gait
    info = SimpleNamespace(library_info=lambda: {"axes": [{"name": "dx"}, {"name": "dl"}]})
    assert source_axis_names(info) == ("dx", "dl")
    with pytest.raises(tl.ParameterError, match=r"`source_errors` must be one of \("):
        LibraryController(FakeSource(), source_errors={KeyError: "gone"})
    bad = FakeSource()
    bad.names = ("gamma", "speed")
    with pytest.raises(tl.ParameterError, match=r"`source axes` must be among \('gamma'"):
        LibraryController(bad)
    ok = LibraryController(FakeSource(), source_errors={Timeout: "deadline"})
    assert ok.source_errors == ((Timeout, "deadline"),)


def test_library_query_point():
    from trajlib.sim.controllers import LibraryController

    src = FakeSource()
    src.names = ("dpsi0", "dl", "dy", "dx", "gamma")
    c = LibraryController(src)
    td = c._shifts.touchdown(_obs(gamma=0.1, dx=0.4, dy=-2.4), 1e-6)
    pt = c.point(td, 0.3)
    assert list(pt) == ["dpsi0", "dl", "dy", "dx", "gamma"]
    dl = -2.4 * math.cos(0.1) - 0.4 * math.sin(0.1)
    assert pt == {"dpsi0": 0.3, "dl": pytest.approx(dl, abs=1e-15), "dy": -2.4, "dx": 0.4,
                  "gamma": 0.1}  # fmt: skip
    assert all(type(v) is float for v in pt.values())
    assert LibraryController(FakeSource()).point(td, 0.3).keys() == {"gamma", "dx", "dl"}


def _cause_cases():
    from trajlib.library.lookup import (
        InfeasibleCellError,
        OnlineSolveError,
        OutsideGridError,
        UnconvergedCellError,
    )
    from trajlib.model.errors import ParameterError, TrajlibError

    return [
        (OutsideGridError("x", "gamma", 1.0, (0.0, 0.5), 0), "outside_grid"),
        (UnconvergedCellError("x", (0, 0, 0), 0), "unconverged_cell"),
        (InfeasibleCellError("x", (0, 0, 0), 0, {}), "infeasible"),
        (ParameterError("point", 1.0, "bad"), "invalid_point"),
        (OnlineSolveError("x", 3, "no"), "source_error"),
        (TrajlibError("x"), "source_error"),
        (Unreachable("down"), "unreachable"),
        (Timeout("late"), "deadline"),
        (_answer(feasible=False), "infeasible"),
    ]


@pytest.mark.parametrize("case", range(9))
def test_library_fallback_causes_then_online(case):
    exc, cause = _cause_cases()[case]
    src = FakeSource(exc)
    online = _sol(True, _real_traj(0.01))
    errors = {Timeout: "deadline", Unreachable: "unreachable"}
    c, solves = _lib(src, online=lambda d: online, shift=0.0, errors=errors, deadline=1.0)
    o = _td_obs(dpsi=0.25, psi=0.3)
    sp = c.plan_stance(o)
    assert sp.trajectory is online.trajectory and c._warm is online
    assert len(src.calls) == 1 and solves == [(0.0, None)]
    point, dpsi0, psi0, shift = src.calls[0]
    assert (dpsi0, psi0, shift) == (0.25, 0.0, 0.0) and list(point) == ["gamma", "dx", "dl"]
    assert sp.info["fallback"] == 1 and sp.info["plan_source"] == 1
    assert sp.log["source"] == "online" and sp.log["cause"] == cause
    assert c.sources == {"online": 1} and c.fallbacks == {cause: 1}
    s = c.summary()
    assert s["plan_sources"] == {"library": 0, "online": 1, "pd": 0}
    assert s["fallbacks"] == {k: int(k == cause) for k in s["fallbacks"]}
    assert list(s["fallbacks"]) == [
        "outside_grid", "unconverged_cell", "infeasible", "invalid_point", "unreachable",
        "deadline", "source_error", "online_failed",
    ]  # fmt: skip


def test_library_unknown_source_error_is_raised():
    c, _ = _lib(FakeSource(KeyError("boom")), online=lambda d: _sol(True, _real_traj()), shift=0)
    with pytest.raises(KeyError):
        c.plan_stance(_td_obs())
    # an injected class is checked before trajlib's own
    from trajlib.model.errors import ParameterError

    src = FakeSource(ParameterError("point", 1, "bad"))
    c, _ = _lib(src, online=lambda d: _sol(True, _real_traj()), shift=0.0,
                errors={ParameterError: "unreachable"})  # fmt: skip
    assert c.plan_stance(_td_obs()).log["cause"] == "unreachable"


def test_library_require_feasible_off_accepts_the_answer():
    ans = _answer(feasible=False)
    c, solves = _lib(FakeSource(ans), online=lambda d: 1 / 0, shift=0.0, require_feasible=False,
                     deadline=1.0)  # fmt: skip
    sp = c.plan_stance(_td_obs())
    assert sp.trajectory is ans.trajectory and solves == []
    assert sp.info["plan_source"] == 0 and sp.info["fallback"] == 0 and sp.log["cause"] is None


@pytest.mark.parametrize(
    ("exc", "cause", "asked"),
    [
        (Unreachable("down"), "unreachable", 1),
        (Timeout("late"), "deadline", 1),
        (None, "source_error", 1),
        ("outside", "outside_grid", 3),
    ],
)
def test_library_source_down_is_not_asked_again(exc, cause, asked):
    from trajlib.library.lookup import OutsideGridError
    from trajlib.model.errors import TrajlibError

    if exc is None:
        exc = TrajlibError("500")
    elif exc == "outside":
        exc = OutsideGridError("x", "dx", 9.0, (0, 1), 0)
    src = FakeSource(exc)
    errors = {Timeout: "deadline", Unreachable: "unreachable"}
    c, solves = _lib(src, online=lambda d: _sol(True, f"t{d}"), shift=0.06, errors=errors)
    c.plan_is_safe = lambda traj: False
    sp = c.plan_stance(_td_obs())
    assert len(src.calls) == asked
    assert [d for d, _ in solves] == [0.06, 0.03, 0.0]
    assert sp.trajectory == "t0.0" and sp.info["replans"] == 2 and sp.info["plan_feasible"] == 0.0
    assert sp.log["cause"] == cause and c.fallbacks == {cause: 1}
    c.plan_stance(_td_obs())  # the next touchdown asks again
    assert len(src.calls) == 2 * asked
    assert c.fallbacks == {cause: 2} and c.sources == {"online": 2}


def test_library_guard_asks_again_with_the_smaller_shift():
    t1, t2 = _real_traj(0.0), _real_traj(0.01)
    src = FakeSource(_answer(traj=t1), _answer(traj=t2))
    c, solves = _lib(src, online=lambda d: 1 / 0, shift=0.05, deadline=1.0)
    c.plan_is_safe = lambda traj: traj is t2
    sp = c.plan_stance(_td_obs())
    assert [call[3] for call in src.calls] == [0.05, 0.025] and solves == []
    assert sp.trajectory is t2
    assert sp.info == {
        "fallback": 0, "plan_source": 0, "source_time": sp.info["source_time"],
        "liftoff_shift": 0.025, "replans": 1, "plan_feasible": 1.0,
    }  # fmt: skip
    assert c.sources == {"library": 1} and c.fallbacks == {}
    c2, _ = _lib(FakeSource(_answer()), shift=0.05, deadline=1.0, feasibility_guard=False)
    c2.plan_is_safe = lambda traj: 1 / 0
    sp = c2.plan_stance(_td_obs())
    assert math.isnan(sp.info["plan_feasible"]) and sp.info["liftoff_shift"] == 0.05


class Clock:
    """perf_counter ticks in turn (the last for ever)."""

    def __init__(self, *ticks):
        self.ticks, self.n = ticks, 0

    def perf_counter(self):
        self.n += 1
        return self.ticks[min(self.n, len(self.ticks)) - 1]


def test_library_deadline_exactly_and_one_ulp_past(monkeypatch):
    from trajlib.sim.controllers import library_controller as lc

    c, _ = _lib(FakeSource(_answer()), shift=0.0)  # default deadline 10 ms
    o = _td_obs()
    monkeypatch.setattr(lc, "time", Clock(0.0, 0.01))
    result, cause, latency = c._ask_source({}, o, 0.0)
    assert cause is None and latency == 0.01 and result.feasible
    monkeypatch.setattr(lc, "time", Clock(0.0, float(np.nextafter(0.01, 1))))
    result, cause, latency = c._ask_source({}, o, 0.0)
    assert cause == "deadline" and result is not None
    # a refused late answer keeps its refusal, a late infeasible one is "deadline"
    from trajlib.library.lookup import OutsideGridError

    c, _ = _lib(FakeSource(OutsideGridError("x", "dx", 9.0, (0, 1), 0)), shift=0.0)
    monkeypatch.setattr(lc, "time", Clock(0.0, 1.0))
    assert c._ask_source({}, o, 0.0)[1] == "outside_grid"
    c, _ = _lib(FakeSource(_answer(feasible=False)), shift=0.0)
    monkeypatch.setattr(lc, "time", Clock(0.0, 1.0))
    assert c._ask_source({}, o, 0.0)[1] == "deadline"


def test_library_latency_records(monkeypatch):
    from trajlib.library.lookup import OutsideGridError
    from trajlib.sim.controllers import library_controller as lc

    ans = _answer()
    c, _ = _lib(FakeSource(ans), shift=0.0, deadline=1.0)
    monkeypatch.setattr(lc, "time", Clock(2.0, 2.25))
    sp = c.plan_stance(_td_obs(dpsi=0.1))
    assert sp.info["source_time"] == 0.25 and sp.log["source_time"] == 0.25
    assert sp.log == {
        "source": "library", "cause": None, "source_time": 0.25,
        "point": c.point(c._shifts.touchdown(_td_obs(), 1e-6), 0.1), "dpsi0": 0.1,
        "liftoff_shift": 0.0,
    }  # fmt: skip
    src = FakeSource(OutsideGridError("x", "dx", 9.0, (0, 1), 0))
    online = _sol(True, _real_traj())
    c, _ = _lib(src, online=lambda d: online, shift=0.0, deadline=1.0)
    monkeypatch.setattr(lc, "time", Clock(1.0, 1.5, 3.0, 3.125))
    sp = c.plan_stance(_td_obs())
    assert sp.info["source_time"] == 0.125 and sp.log["source_time"] == 0.125


def test_library_point_with_a_body_rate_axis():
    src = FakeSource(_answer())
    src.names = ("gamma", "dx", "dpsi0")
    c, _ = _lib(src, shift=0.0, deadline=1.0)
    sp = c.plan_stance(_td_obs(dpsi=0.35, psi=0.1))
    sent = src.calls[0][0]
    assert sent["dpsi0"] == 0.35 and src.calls[0][1:] == (0.35, 0.0, 0.0)
    assert sp.log["point"] == sent and sp.log["dpsi0"] == 0.35


def test_library_online_failure_flies_the_pd():
    import trajlib as tl
    from trajlib.library.lookup import OutsideGridError
    from trajlib.model.errors import TrajlibError

    src = FakeSource(OutsideGridError("x", "dx", 9.0, (0, 1), 0))
    for fail in (_sol(False, None), TrajlibError("no problem")):
        gains = tl.PDGains(kp_stance=2.0, kv_stance=0.5)
        c, solves = _lib(src, online=lambda d, f=fail: f, shift=0.05, pd_gains=gains)
        c._warm = "w"
        o = _td_obs(t=1.0, dl=-1.0, psi=0.2, dpsi=0.3)
        info = c.on_touchdown(o)
        assert solves == [(0.05, "w")]  # the guard does not re-plan a PD stance
        assert set(info) == {
            "fallback", "plan_source", "source_time", "liftoff_shift", "replans",
            "plan_feasible", "solve_time",
        }  # fmt: skip
        assert (info["fallback"], info["plan_source"], info["replans"]) == (1, 2, 0)
        assert info["liftoff_shift"] == 0.05 and math.isnan(info["plan_feasible"])
        assert c.plan is None and c._pd_phase is True and c._warm == "w"
        assert c.sources == {"pd": 1}
        assert c.fallbacks == {"outside_grid": 1, "online_failed": 1}
        entry = c.solves[-1]
        assert entry["kind"] == "stance" and entry["t"] == 1.0 and "duration" not in entry
        assert entry["time"] == info["solve_time"] and entry["source"] == "pd"
        assert entry["cause"] == "outside_grid"
        assert c._pd.t_touchdown == 1.0
        # the PD's stance law (its own gains): passive in compression, k_p,s ψ + k_v,s ψ̇
        assert c.command(o) == (0.0, pytest.approx(2.0 * 0.2 + 0.5 * 0.3, abs=1e-15))
        s = c.summary()
        assert s["plan_sources"] == {"library": 0, "online": 0, "pd": 1}
        assert s["fallbacks"]["online_failed"] == 1 and s["fallbacks"]["outside_grid"] == 1
        assert s["source_time"]["pd"]["count"] == 1 and s["source_time"]["online"] == {"count": 0}
        # liftoff: the PD learns the stance time, the tracker flies again
        lo = _obs(t=1.25, y=0.5, dy=2.0, dx=0.4, gamma=-0.08, l=0.5)
        c.on_liftoff(lo)
        assert c._pd_phase is False and c._pd.T_s == pytest.approx(0.25, abs=1e-15)
        assert c.plan is not None
        assert c.command(lo._replace(t=1.26)) != c._pd.command(lo._replace(t=1.26))


def test_library_pd_stance_reports_a_late_touchdown():
    # the flight plan ended 50 ms before the touchdown, and no stance plan can be made:
    # the PD flies the stance, and the touchdown still reports "late" (it was dropped)
    from trajlib.library.lookup import OutsideGridError

    src = FakeSource(OutsideGridError("x", "dx", 9.0, (0, 1), 0))
    c, _ = _lib(src, online=lambda d: _sol(False, None), shift=0.0)
    c.plan = _const_plan(0.0, 0.4, {"gamma": 0.0, "dgamma": 0.0, "tau": 0.0}, FLIGHT_CH)
    info = c.on_touchdown(_td_obs(t=0.45))
    assert info["plan_source"] == 2 and info["late"] == pytest.approx(0.05, abs=1e-15)
    c.on_liftoff(_obs(t=0.7, y=0.5, dy=2.0))
    on_time = c.on_touchdown(_td_obs(t=c.plan.end))
    assert on_time["plan_source"] == 2 and "late" not in on_time


def test_library_online_success_warm_start_and_next_touchdown():
    from trajlib.library.lookup import OutsideGridError

    src = FakeSource(OutsideGridError("x", "dx", 9.0, (0, 1), 0), _answer())
    first = _sol(True, _real_traj())
    c, solves = _lib(src, online=lambda d: first, shift=0.0, deadline=1.0)
    info = c.on_touchdown(_td_obs(t=0.5))
    assert info["plan_source"] == 1 and c._pd_phase is False and c.plan is not None
    assert c._warm is first
    c.on_liftoff(_obs(t=0.76, y=0.5, dy=2.0))
    info = c.on_touchdown(_td_obs(t=1.3))
    assert info["plan_source"] == 0 and info["fallback"] == 0
    assert c.sources == {"online": 1, "library": 1} and c.fallbacks == {"outside_grid": 1}
    s = c.summary()
    assert set(s) == {
        "stance_solves", "flight_plans", "plan_sources", "fallbacks", "source_time",
        "max_abs_liftoff_shift",
    }  # fmt: skip
    assert s["plan_sources"] == {"library": 1, "online": 1, "pd": 0}
    assert set(s["source_time"]) == {"library", "online", "pd"}
    assert s["source_time"]["library"]["count"] == 1 and s["source_time"]["pd"] == {"count": 0}
    assert s["max_abs_liftoff_shift"] == 0.0 and s["stance_solves"]["count"] == 2


def test_library_summary_empty_and_max_shift():
    c, _ = _lib(FakeSource())
    s = c.summary()
    assert s["plan_sources"] == {"library": 0, "online": 0, "pd": 0}
    assert s["fallbacks"] == dict.fromkeys(s["fallbacks"], 0) and len(s["fallbacks"]) == 8
    assert s["max_abs_liftoff_shift"] == 0.0 and type(s["max_abs_liftoff_shift"]) is float
    assert s["source_time"] == {"library": {"count": 0}, "online": {"count": 0}, "pd": {"count": 0}}
    c.solves = [
        {
            "kind": "stance",
            "time": 0,
            "source": "library",
            "source_time": 0.2,
            "liftoff_shift": 0.03,
        },
        {"kind": "flight", "time": 0},
        {
            "kind": "stance",
            "time": 0,
            "source": "library",
            "source_time": 0.4,
            "liftoff_shift": -0.07,
        },
        {
            "kind": "stance",
            "time": 0,
            "source": "online",
            "source_time": 0.1,
            "liftoff_shift": 0.01,
        },
    ]
    s = c.summary()
    assert s["max_abs_liftoff_shift"] == 0.07
    assert s["source_time"]["library"] == {
        "count": 2, "median_s": pytest.approx(0.3), "max_s": 0.4, "total_s": pytest.approx(0.6)
    }  # fmt: skip
    assert s["source_time"]["online"]["count"] == 1


def test_library_in_process_lookup_flies_the_library():
    import trajlib as tl
    from trajlib.sim.controllers import LibraryController, LibraryControllerConfig

    lib = tl.read_library(DATA / "stance-library-1.1.0.h5")
    lookup = tl.StanceLookup(lib)
    cfg = LibraryControllerConfig.from_library(lib, deadline=1.0)
    gait = tl.GaitTarget(dx=lib.constants["gait_dx"], apex=lib.constants["gait_apex"])
    c = LibraryController(lookup, lib.params, gait, cfg)
    o = _td_obs(dpsi=0.05, psi=0.01)
    info = c.start(o, 1e-4)
    td = c._shifts.touchdown(o, 1e-6)
    d = info["liftoff_shift"]
    assert d == c._shifts.shift(td, o) and d != 0.0
    ref = lookup.query(c.point(td, 0.05), dpsi0=0.05, liftoff_shift=d).trajectory
    assert info["plan_source"] == 0 and info["fallback"] == 0 and info["plan_feasible"] == 1.0
    assert info["plan_duration"] == ref.duration and 0 < info["source_time"] < 1.0
    ch = ref.evaluate([0.1], ("F_act", "tau"))
    got = c.plan.at(o.t + 0.1)
    assert got[:2] == pytest.approx([ch["F_act"][0], ch["tau"][0]], abs=1e-6)
    pt = c.solves[0]["point"]
    assert list(pt) == ["gamma", "dx", "dl"] and pt["gamma"] == o.gamma
    assert pt["dl"] == pytest.approx(o.dy * math.cos(o.gamma) - o.dx * math.sin(o.gamma))


@pytest.mark.parametrize(
    ("field", "value", "reason"),
    [("k_dx", -0.01, "must be >= 0"), ("T_s", 0.0, "must be > 0"), ("T_s", -0.2, "must be > 0")],
)
def test_tracking_config_refuses_a_negative_gain_or_a_stance_time_not_above_zero(
    field, value, reason
):
    import trajlib as tl

    with pytest.raises(tl.ParameterError) as info:
        tl.TrackingConfig(**{field: value})
    assert (info.value.field, info.value.value, info.value.reason) == (field, value, reason)
    assert tl.TrackingConfig(k_dx=0.0).k_dx == 0.0 and tl.TrackingConfig(T_s=0.2).T_s == 0.2
