"""The trajectory type: evaluation, bounds, backends, feasibility report."""

import numpy as np
import pytest

import trajlib as tl


@pytest.fixture(scope="module")
def solved(params, nominal):
    sol = tl.solve_stance(tl.StanceProblem(nominal, params, tl.StanceCost(rho_u=1e4)))
    assert sol.success, sol.message
    return sol


def test_outside_span_raises_unless_extrapolating(solved):
    traj = solved.trajectory
    with pytest.raises(tl.ExtrapolationError, match="extrapolate=True"):
        traj("l", traj.duration * 1.01)
    with pytest.raises(tl.ExtrapolationError):
        traj("l", -1e-3)
    with pytest.raises(tl.ExtrapolationError, match="finite"):
        traj("l", float("nan"))
    assert np.isfinite(traj("l", traj.duration * 1.01, extrapolate=True)[0])
    with pytest.raises(tl.ParameterError, match="channels"):
        traj.evaluate(0.0, ("leg",))


def test_uniform_sampling_and_channels(solved):
    t, ch = solved.trajectory.sample(11)
    np.testing.assert_allclose(t, np.linspace(0, solved.duration, 11))
    assert set(ch) == set(tl.CHANNELS)
    assert all(v.shape == (11,) and np.all(np.isfinite(v)) for v in ch.values())
    # F = m u1 and τ = m u2; the actuator force is F minus spring and damper.
    p = solved.trajectory.params
    np.testing.assert_allclose(ch["F"], p.m * ch["u1"])
    np.testing.assert_allclose(ch["F_act"], ch["F"] - p.k * (p.l0 - ch["l"]) + p.c * ch["dl"])
    np.testing.assert_allclose(ch["ddpsi"], -ch["tau"] / p.I_b)


@pytest.mark.parametrize("phase", ["stance", "flight"])
def test_body_jerk_is_the_derivative_of_body_acceleration(solved, params, phase):
    if phase == "stance":
        traj = solved.trajectory
    else:
        lo = tl.LiftoffState(gamma=-0.09, dgamma=-0.36, dx=0.4, dy=2.43)
        traj = tl.plan_flight(lo, 0.1, params).trajectory
    t = np.linspace(0.01, 0.99, 50) * traj.duration
    h = 1e-6 * traj.duration
    fd = (traj("ddpsi", t + h) - traj("ddpsi", t - h)) / (2 * h)
    np.testing.assert_allclose(traj("dddpsi", t), fd, rtol=1e-5, atol=1e-6 * np.max(np.abs(fd)))


def test_sampled_backend_reproduces_spline(solved):
    traj = solved.trajectory
    sampled = traj.resampled(tl.DEFAULT_SAMPLES)
    assert isinstance(sampled.backend, tl.SampledBackend)
    t = np.linspace(0, traj.duration, 997)
    a, b = traj.evaluate(t), sampled.evaluate(t)
    for name, tol in (("l", 1e-9), ("gamma", 1e-9), ("dl", 1e-6), ("psi", 1e-9), ("F", 1e-3)):
        scale = 1 + np.max(np.abs(a[name]))
        assert np.max(np.abs(a[name] - b[name])) / scale < tol, name


def test_two_node_sampled_backend_is_the_exact_quintic(params, nominal):
    T = 0.25
    coef = tl.quintic_coefficients(nominal.start.reshape(3, 2), nominal.end.reshape(3, 2), T)
    ends = tl.quintic_eval(coef[..., None], np.array([0.0, 1.0]), 2)  # (3, 2, 2): k, out, s
    backend = tl.SampledBackend([0.0, 1.0], ends.transpose(1, 0, 2), np.zeros((3, 2)))
    traj = tl.Trajectory(backend, T, params, "stance")
    s = np.linspace(0, 1, 77)
    ref = tl.quintic_eval(coef[..., None], s, 3) / T ** np.arange(4)[:, None, None]
    got = traj.flat(s * T)
    np.testing.assert_allclose(got.transpose(1, 0, 2), ref, rtol=1e-9, atol=1e-9)


def test_feasibility_report_against_limits(params, solved):
    rep = tl.feasibility(solved.trajectory)
    assert rep.feasible
    assert rep.margins["leg_force"] == pytest.approx(params.F_max - rep.peak_leg_force)
    assert rep.margins["leg_length"] == pytest.approx(rep.min_leg_length - params.l_min)
    # Peak force near the NOTES figure (≈ 46–47 N for a nominal stance).
    assert 40 < rep.peak_leg_force < 55
    tight = tl.HopperParams(F_max=20.0)
    rep2 = tl.feasibility(
        tl.Trajectory(solved.trajectory.backend, solved.duration, tight, "stance")
    )
    assert not rep2.feasible and rep2.margins["leg_force"] < 0


@pytest.mark.parametrize("gamma", [0.05, 0.12])
def test_friction_ratio_found_where_it_peaks_next_to_the_deadband(params, gamma):
    # Off-nominal touchdowns peak in |T|/N just outside the deadband at the ends of stance.
    # A fine grid is the reference; the uniform 201-sample grid alone misses 2-3% of it.
    from trajlib.planning.feasibility import FRICTION_DEADBAND

    b = tl.stance_boundary(tl.TouchdownState(gamma, 0.4, -2.43), params)
    traj = tl.solve_stance(tl.StanceProblem(b, params, tl.StanceCost(rho_u=1e4))).trajectory

    def peak_ratio(t):
        ch = traj.evaluate(t, ("grf_n", "grf_t"))
        loaded = ch["grf_n"] > FRICTION_DEADBAND * params.m * params.g
        return np.max(np.abs(ch["grf_t"][loaded]) / ch["grf_n"][loaded])

    fine = peak_ratio(np.linspace(0.0, traj.duration, 200_001)[1:-1])
    uniform = peak_ratio(traj.uniform_times(201)[1:-1])
    got = tl.feasibility(traj).max_friction_ratio
    assert fine - uniform > 0.01  # the case this refinement is for
    assert got <= fine + 1e-12
    assert fine - got < 0.25 * (fine - uniform)
