"""The boundary-exact lookup: node answers, boundary conditions, fresh solves, bad input."""

from dataclasses import replace

import numpy as np
import pytest

import trajlib as tl
from jobs.assemble import channel_errors

RANDOM_POINTS = 50
COVERAGE = 0.95  # fraction of fresh points whose error the estimate must bound
BC_TOL = 1e-9


@pytest.fixture(scope="module")
def lib(tiny_library):
    return tl.read_library(tiny_library)


@pytest.fixture(scope="module")
def look(lib):
    return tl.StanceLookup(lib)


def _random_points(lib, n, seed=0):
    rng = np.random.default_rng(seed)
    lo = np.array([a.values[0] for a in lib.axes])
    hi = np.array([a.values[-1] for a in lib.axes])
    return lo + (hi - lo) * rng.random((n, len(lo)))


def _targets(lib, x, shift=0.0):
    g, dx, dl = x.T
    dy = (dl + dx * np.sin(g)) / np.cos(g)
    c = lib.constants
    return tl.stance_boundary_arrays(
        g, dx, dy, lib.params, c["gait_dx"], c["gait_apex"], lib.convention, shift
    )


def test_node_query_returns_the_stored_entry(lib, look):
    for idx in [(0, 0, 0), (1, 1, 0), (2, 1, 1)]:
        point = [a.values[i] for a, i in zip(lib.axes, idx, strict=True)]
        a = look.answer([point])
        assert a.duration[0] == lib.duration[idx]
        np.testing.assert_array_equal(a.flat_nodes[0], lib.flat[idx])
        T = lib.duration[idx]
        d = (lib.flat[idx] / T ** np.arange(4)[:, None])[:, :, None, :]
        names = ("l", "dl", "ddl", "gamma", "dgamma", "ddgamma", "F", "tau", "F_act", "grf_n")
        ref = tl.derived_channels("stance", d, 0.0, 0.0, lib.params, names + ("grf_t", "u2"))
        for c in (*names, "grf_t", "u2"):
            np.testing.assert_allclose(a.channels[c], ref[c], rtol=1e-12, atol=1e-12, err_msg=c)
        # ψ: the stored rows (ψ̇0 = 0 here, so no drift).
        np.testing.assert_allclose(a.channels["psi"][0], lib.psi[idx][0], rtol=0, atol=1e-15)
        np.testing.assert_allclose(a.channels["dpsi"][0], lib.psi[idx][1] / T, rtol=1e-12)


def test_off_node_answers_meet_both_boundaries(lib, look):
    x = _random_points(lib, RANDOM_POINTS)
    a = look.answer(x)
    start, end = _targets(lib, x)
    names = ("l", "gamma", "dl", "dgamma", "ddl", "ddgamma")
    for k, c in enumerate(names):
        np.testing.assert_allclose(a.channels[c][:, 0], start[k], rtol=0, atol=BC_TOL, err_msg=c)
        np.testing.assert_allclose(a.channels[c][:, -1], end[k], rtol=0, atol=BC_TOL, err_msg=c)
    # Consistent convention: no force and no torque at either end.
    for c in ("F", "tau"):
        assert np.max(np.abs(a.channels[c][:, [0, -1]])) < BC_TOL
    # The plain multilinear interpolation does not: the correction is doing the work.
    raw = look.interpolate(x)
    miss = np.abs(raw.flat[:, 0, 1, 0] / raw.duration - start[2])
    assert np.max(miss) > 1e3 * BC_TOL


def test_liftoff_shift_moves_the_liftoff_angle_only(lib, look):
    x = _random_points(lib, 8, seed=1)
    shift = np.linspace(-0.05, 0.05, 8)
    a = look.answer(x, liftoff_shift=shift)
    start, end = _targets(lib, x, shift)
    np.testing.assert_allclose(a.channels["gamma"][:, -1], shift - x[:, 0], atol=BC_TOL)
    np.testing.assert_allclose(a.channels["dgamma"][:, -1], end[3], atol=BC_TOL)
    np.testing.assert_allclose(a.channels["dl"][:, 0], start[2], atol=BC_TOL)


def test_off_node_answers_within_the_error_estimate_of_a_fresh_solve(lib, look):
    x = _random_points(lib, RANDOM_POINTS, seed=2)
    spec = lib.grid_spec
    covered = 0
    for row in x:
        inputs = {**lib.constants, **dict(zip(lib.axis_names, row, strict=True))}
        problem = tl.problem_from_inputs(
            inputs, lib.params, tl.StanceCost(**spec["cost"]), lib.convention, False
        )
        sol = tl.solve_stance(problem, tl.SolverOptions(**spec["solver"]))
        assert sol.success, sol.message
        fresh = sol.trajectory.resampled(lib.s.size)
        r = look.query(row)
        err = channel_errors(r.trajectory, fresh, lib.s)
        est = np.array([r.error_estimate[c] for c in tl.ERROR_CHANNELS], dtype=float)
        covered += bool(np.all(err <= est))
    assert covered >= COVERAGE * RANDOM_POINTS, f"{covered} of {RANDOM_POINTS} covered"


def test_samples_and_times_agree_with_the_trajectory(lib, look):
    x = _random_points(lib, 5, seed=3)
    a = look.answer(x, samples=57)
    b = look.answer(x, times=[0.0, 0.05, 0.1, 0.15])
    for i in range(5):
        traj = a.trajectory(i, lib.params)
        for ans in (a, b):
            ref = traj.evaluate(ans.t[i])
            for c in ("l", "dl", "ddl", "gamma", "F", "tau", "psi", "dpsi", "grf_t"):
                np.testing.assert_allclose(ans.channels[c][i], ref[c], rtol=1e-10, atol=1e-10)


def test_served_feasibility_is_that_of_the_samples(lib, look):
    x = _random_points(lib, 10, seed=4)
    a = look.answer(x, samples=201)
    for i in range(10):
        rep = tl.feasibility(a.trajectory(i, lib.params), n=201)
        # Same samples except the report's extra end-zone points: the report is stricter.
        for m in tl.MARGIN_NAMES:
            assert a.margins[m][i] >= rep.margins[m] - 1e-9


def test_batch_refuses_a_failed_cell_even_beside_good_points(lib, look):
    status = lib.records["status"].copy()
    status[0, 0, 0] = tl.SolveStatus.TIMEOUT
    flat, T = lib.flat.copy(), lib.duration.copy()
    flat[0, 0, 0], T[0, 0, 0] = np.nan, np.nan
    broken = tl.StanceLookup(
        replace(lib, records={**lib.records, "status": status}, flat=flat, duration=T)
    )
    good, bad = [0.10, 0.40, -2.45], [0.08, 0.40, -2.45]
    with pytest.raises(tl.UnconvergedCellError, match="did not converge") as info:
        broken.answer([good, bad])
    assert info.value.index == 1 and info.value.cell == (0, 0, 0)
    assert np.all(np.isfinite(broken.answer([good]).channels["F"]))


def test_online_solve_at_a_node_matches_the_entry(lib, look):
    idx = (1, 0, 1)
    point = [a.values[i] for a, i in zip(lib.axes, idx, strict=True)]
    on = look.solve(point)
    node = look.answer([point])
    assert on.source == "solver" and on.cell is None
    assert abs(on.duration[0] - node.duration[0]) < 1e-6
    for c in ("l", "gamma", "F", "tau", "psi"):
        np.testing.assert_allclose(on.channels[c], node.channels[c], rtol=0, atol=1e-5, err_msg=c)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"psi0": float("nan")}, "psi0"),
        ({"psi0": float("inf")}, "psi0"),
        ({"psi0": None}, "psi0"),
        ({"psi0": "0.1"}, "psi0"),
        ({"psi0": 1j}, "psi0"),
        ({"psi0": 10**400}, "psi0"),
        ({"psi0": object()}, "psi0"),
        ({"dpsi0": float("nan")}, "dpsi0"),
        ({"liftoff_shift": True}, "liftoff_shift"),
        ({"samples": 1}, "samples"),
        ({"samples": 2.5}, "samples"),
        ({"times": [0.0, 99.0]}, "times"),
        ({"channels": ["F", "nope"]}, "channels"),
    ],
)
def test_bad_options_raise_parameter_error_naming_the_field(look, kwargs, field):
    with pytest.raises(tl.ParameterError) as info:
        look.answer([[0.09, 0.4, -2.45]], **kwargs)
    assert info.value.field == field


@pytest.mark.parametrize(
    "point",
    [
        [0.09, 0.4, float("nan")],
        ["0.09", 0.4, -2.45],
        [0.09, 0.4, None],
        [0.09, 1j, -2.45],
        [0.09, 0.4, 10**400],
        [[True, 0.4, -2.45]],
        {"gamma": 0.09, "dx": 0.4},
        {"gamma": "x", "dx": 0.4, "dl": -2.45},
    ],
)
def test_bad_points_raise_parameter_error(look, point):
    with pytest.raises(tl.ParameterError):
        look.query(point)


def test_trajectory_rejects_bad_times(look):
    traj = look.query([0.09, 0.4, -2.45]).trajectory
    for bad in (float("nan"), "0.1", None, [0.1, float("inf")]):
        with pytest.raises(tl.TrajlibError):
            traj.evaluate(bad)


def test_trajectory_rejects_bad_counts_and_angles(look):
    traj = look.query([0.09, 0.4, -2.45]).trajectory
    for bad in ("5", 2.5, True, 1, float("nan")):
        with pytest.raises(tl.ParameterError, match="`n`"):
            traj.sample(bad)
        with pytest.raises(tl.ParameterError, match="`n`"):
            traj.resampled(bad)
    assert traj.sample(np.int64(5))[0].size == 5
    for bad in (float("nan"), float("inf"), "0.1", None):
        with pytest.raises(tl.ParameterError, match="psi0"):
            tl.Trajectory(traj.backend, traj.duration, traj.params, "stance", bad)


@pytest.fixture(scope="module")
def t_only_library(tmp_path_factory):
    """tests/data/t_only.toml: the stance time the only axis, every boundary input constant."""
    from pathlib import Path

    from jobs.build_library import main

    out = tmp_path_factory.mktemp("t-only") / "t_only.h5"
    spec = Path(__file__).parent / "data" / "t_only.toml"
    assert main(["build", str(spec), "--out", str(out), "--no-progress"]) == 0
    return tl.read_library(out)


def test_a_library_whose_boundary_inputs_are_all_constants_answers_exactly(t_only_library):
    """One boundary vector serves every point (a regression: scaling it in place failed)."""
    lib = t_only_library
    look = tl.StanceLookup(lib)
    a = look.answer({"T": 0.18})
    c, p = lib.constants, lib.params
    flat = a.flat_nodes[0] / 0.18 ** np.arange(4)[:, None]  # d^k/dt^k
    assert a.duration[0] == pytest.approx(0.18, abs=1e-15)
    np.testing.assert_allclose(
        [flat[0, 0, 0], flat[1, 0, 0], flat[0, 1, 0]], [p.l0, c["gamma"], c["dl"]], atol=1e-12
    )
    node = look.answer({"T": 0.17})  # a node: the stored solution itself
    np.testing.assert_array_equal(node.flat_nodes[0], lib.flat[0])
