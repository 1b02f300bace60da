"""The plan-tracking base class: a new controller supplies only its plans."""

from __future__ import annotations

import math

import numpy as np
import pytest

import trajlib as tl
from trajlib.sim.controllers.tracking import MIN_TOUCHDOWN_SINK_SPEED

FIXED_STANCE_TIME = 0.26  # s, near the passive stance time of the nominal hop
HOPS = 3
# |F_act(t) − F_act,plan(t)| under linear interpolation on PLAN_SAMPLES points: h²/8·|F̈|
# with h = T/2000 and |F̈| < 1e4 N/s² on this plan
INTERPOLATION_TOL = 1e-4  # N, or N·m


class ClosedFormStance(tl.PlanTracker):
    """The closed-form stance at a fixed duration: the whole of a new plan follower."""

    name = "closed-form"

    def plan_stance(self, obs):
        td = tl.TouchdownState(obs.gamma, obs.dx, min(obs.dy, -MIN_TOUCHDOWN_SINK_SPEED))
        b = tl.stance_boundary(td, self.p, self.gait)
        traj = tl.closed_form_stance(b, FIXED_STANCE_TIME, self.p, obs.dpsi)
        self.last = traj
        return tl.StancePlan(traj, {"plan_feasible": float(self.plan_is_safe(traj))})


def test_a_new_plan_follower_hops_on_its_stance_plan_alone(params):
    rec = tl.simulate(ClosedFormStance(params), params, tl.SimConfig(hops=HOPS))
    assert rec.failure is None and rec.hops == HOPS
    tds = rec.events_of("touchdown")
    assert all(e["plan_feasible"] == 1.0 and e["plan_duration"] == FIXED_STANCE_TIME for e in tds)
    # the default flight plan lands the leg on the Raibert angle, as the BVP controller's does
    err = np.abs(tl.tracking(rec)["touchdown_angle_error"]["values"])
    assert err.size == HOPS and err.max() < 1e-3
    summary = rec.meta["controller"]
    assert summary["stance_solves"]["count"] == HOPS
    assert summary["flight_plans"]["count"] == HOPS + 1  # and one at the start, in flight


def test_open_loop_tracker_applies_the_trajectory_it_was_given(params):
    # Open loop, the stance command is the plan's F_act and τ at the current time: check it
    # against the Trajectory itself at off-grid times.
    cfg = tl.TrackingConfig(feedback=False)
    c = ClosedFormStance(params, config=cfg)
    td = tl.nominal_touchdown(params)
    b = tl.stance_boundary(td, params)
    l, gam, dl, dgam = b.start[:4]
    t0 = 1.25
    obs = tl.Observation(t0, True, 0.0, l * math.cos(gam), td.dx, td.dy, l, gam, dl, dgam, 0, 0)
    info = c.start(obs, tl.DEFAULT_DT)
    assert info["plan_duration"] == FIXED_STANCE_TIME and "solve_time" in info
    ts = np.linspace(0.0, FIXED_STANCE_TIME, 37)[1:-1] + 1.3e-5
    ref = c.last.evaluate(ts, ("F_act", "tau"))
    got = np.array([c.command(obs._replace(t=t0 + t)) for t in ts])
    np.testing.assert_allclose(got[:, 0], ref["F_act"], atol=INTERPOLATION_TOL)
    np.testing.assert_allclose(got[:, 1], ref["tau"], atol=INTERPOLATION_TOL)


def test_flight_from_a_trajectory_matches_the_closed_form_flight(params):
    # FlightPlanRef.from_trajectory flies a trajlib.plan_flight Trajectory; from a liftoff
    # at y = l0 cos γ it is the same quintic as the tracker's own closed-form flight.
    c = ClosedFormStance(params)
    gam, dgam, dx, dy = -0.07, -0.6, 0.4, 2.4
    obs = tl.Observation(
        0.0, False, 0.0, params.l0 * math.cos(gam), dx, dy, params.l0, gam, 0, dgam, 0, 0
    )
    c.dt = tl.DEFAULT_DT
    own = c.closed_form_flight(obs)
    fp = tl.plan_flight(tl.LiftoffState(gam, dgam, dx, dy), own.gamma_d, params)
    ref = tl.FlightPlanRef.from_trajectory(fp.trajectory, obs.t)
    assert ref.gamma_d == pytest.approx(own.gamma_d, abs=1e-12)
    assert ref.dgamma_td == pytest.approx(own.dgamma_td, abs=1e-9)
    assert ref.plan.T == pytest.approx(own.plan.T, rel=1e-12)
    for t in np.linspace(0.0, own.plan.T, 23):
        np.testing.assert_allclose(ref.plan.at(t), own.plan.at(t), atol=1e-9)
