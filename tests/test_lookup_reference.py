"""The lookup's bookkeeping (trajlib.library.lookup) against values written out here.

What the boundary tests leave implicit: the grid box and its round-off slack, where a point
falls on a uniform and a non-uniform axis, the options a single query and a list of
trajectories pass on (ψ0, ψ̇0 and the liftoff shift must show up in the trajectory's own
boundary values), the error estimate read per cell, the attitude flag read from the grid
spec, and the online solve's time limit. The committed 1.2.0 library is the grid
(γ × ẋ × l̇ = 3 × 2 × 2, ψ̇0 = 0, no attitude targets).
"""

from __future__ import annotations

import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import trajlib as tl
from trajlib.library import ERROR_CHANNELS, MARGIN_NAMES, read_library
from trajlib.library.answer import MAX_SAMPLES, MIN_SAMPLES, TIME_TOLERANCE, sample_times
from trajlib.library.lookup import GRID_EDGE_TOLERANCE, GROUP_MIN_POINTS, StanceLookup
from trajlib.model.errors import ParameterError
from trajlib.planning.feasibility import extremes, margins_from_extremes

COMMITTED = Path(__file__).parent / "data" / "stance-library-1.2.0.h5"


@pytest.fixture(scope="module")
def lib():
    return read_library(COMMITTED)


@pytest.fixture(scope="module")
def look(lib):
    return StanceLookup(lib)


@pytest.fixture(scope="module")
def middle(lib):
    """A point inside the first cell, off every node."""
    return np.array([a.values[0] + 0.37 * (a.values[1] - a.values[0]) for a in lib.axes])


# --- the grid box ---------------------------------------------------------------------------


@pytest.mark.parametrize("end", [0, -1])
def test_the_box_has_a_relative_slack_of_round_off(lib, look, end):
    """Inside by the slack: answered as the edge; outside by three times it: refused."""
    for j, axis in enumerate(lib.axes):
        edge = float(axis.values[end])
        out = 1.0 if end == -1 else -1.0
        slack = GRID_EDGE_TOLERANCE * max(abs(axis.values[0]), abs(axis.values[-1]))
        x = np.array([a.values[1] for a in lib.axes], dtype=float)
        for inside in (0.5 * slack, slack):  # the box's own edge included
            x[j] = edge + out * inside
            cell, frac = look.locate(x[None])
            assert frac[0, j] == (1.0 if end == -1 else 0.0)
        x[j] = edge + out * 3 * slack
        with pytest.raises(tl.OutsideGridError) as err:
            look.locate(x[None])
        assert err.value.axis == axis.name and err.value.value == x[j]
        assert err.value.bounds == (float(axis.values[0]), float(axis.values[-1]))


def _with_axis(lib, j, values):
    axes = list(lib.axes)
    axes[j] = replace(axes[j], values=np.asarray(values, dtype=float))
    return replace(lib, axes=tuple(axes))


@pytest.mark.parametrize("offset", [1e-9, 3e-12])
def test_a_nearly_uniform_axis_is_located_by_its_own_nodes(lib, offset):
    """γ's middle node moved by `offset`: the position comes from the nodes, not a step."""
    g = lib.axes[0].values
    moved = [g[0], g[1] + offset, g[2]]
    look = StanceLookup(_with_axis(lib, 0, moved))
    x = np.array([[g[1] + offset / 2, lib.axes[1].values[0], lib.axes[2].values[0]]])
    cell, frac = look.locate(x)
    assert cell[0].tolist() == [0, 0, 0]
    expected = (x[0, 0] - moved[0]) / (moved[1] - moved[0])
    assert frac[0, 0] == pytest.approx(expected, rel=0, abs=1e-15)
    assert frac[0, 0] != pytest.approx((x[0, 0] - g[0]) / (g[1] - g[0]), rel=0, abs=1e-12)


def test_a_uniform_axis_puts_a_node_on_its_node(lib, look):
    g = lib.axes[0].values
    x = np.array([[g[1] * (1 + 1e-15), lib.axes[1].values[1], lib.axes[2].values[0]]])
    cell, frac = look.locate(x)
    assert cell[0].tolist() == [1, 0, 0] and frac[0].tolist() == [0.0, 1.0, 0.0]


# --- what query and trajectories pass on ----------------------------------------------------


def test_query_carries_the_body_angle_rate_and_liftoff_shift(lib, look, middle):
    base = look.query(middle)
    r = look.query(middle, psi0=0.2, dpsi0=0.3, liftoff_shift=0.02)
    tr, T = r.trajectory, r.trajectory.duration
    assert T == base.trajectory.duration  # no attitude targets: the stance is the same
    start = tr.evaluate([0.0], ("psi", "dpsi", "gamma"))
    assert start["psi"][0] == pytest.approx(0.2, abs=1e-14)
    assert start["dpsi"][0] == pytest.approx(0.3, abs=1e-12)
    end = tr.evaluate([T], ("gamma", "psi"))
    assert end["gamma"][0] == pytest.approx(-middle[0] + 0.02, abs=1e-9)
    # ψ̇0 adds its drift ψ̇0·t; the shift changes the stance itself
    shifted = look.query(middle, liftoff_shift=0.02).trajectory
    assert end["psi"][0] == pytest.approx(
        0.2 + 0.3 * T + shifted.evaluate([T], ("psi",))["psi"][0], abs=1e-12
    )


@pytest.mark.parametrize("where", ["middle", "first interior node"])
def test_query_margins_are_those_of_its_own_nodes(lib, look, middle, where):
    """Every interior node counts: the smallest normal force is on the last interior node at
    the middle point, and on the first one at a fast touchdown (a steep l̇)."""
    if where == "middle":
        x, first = middle, False
    else:
        x = np.array(
            [
                a.values[0] + f * (a.values[-1] - a.values[0])
                for a, f in zip(lib.axes, (0.05, 0.05, 0.95), strict=True)
            ]
        )
        first = True
    r = look.query(x, liftoff_shift=0.02 if not first else 0.0)
    t = r.trajectory.uniform_times(lib.s.size)[1:-1]  # the interior nodes
    ch = r.trajectory.evaluate(t, ("l", "F", "tau", "grf_n", "grf_t"))
    assert (np.argmin(ch["grf_n"]) == 0) == first
    expected = margins_from_extremes(extremes("stance", ch, lib.params), lib.params)
    assert set(r.sample_margins) == set(MARGIN_NAMES)
    for k in MARGIN_NAMES:
        assert r.sample_margins[k] == pytest.approx(float(expected[k]), rel=1e-9, abs=1e-9), k


def test_query_refuses_two_points_and_bad_options(look, middle):
    with pytest.raises(ParameterError) as err:
        look.query(np.stack([middle, middle]))
    assert (err.value.field, err.value.value) == ("point", (2, 3))
    assert err.value.reason == "is expected to be one point"
    for name in ("psi0", "liftoff_shift"):
        with pytest.raises(ParameterError) as err:
            look.query(middle, **{name: float("nan")})
        assert err.value.field == name


def test_trajectories_carry_the_options_for_every_point(lib, look, middle):
    g = lib.axes[0].values
    points = np.stack([middle, [g[1], lib.axes[1].values[1], lib.axes[2].values[0]]])
    trs = look.trajectories(points, psi0=-0.1, dpsi0=0.25, liftoff_shift=-0.015)
    assert len(trs) == 2
    for tr, x in zip(trs, points, strict=True):
        start = tr.evaluate([0.0], ("psi", "dpsi"))
        assert start["psi"][0] == pytest.approx(-0.1, abs=1e-14)
        assert start["dpsi"][0] == pytest.approx(0.25, abs=1e-12)
        end = tr.evaluate([tr.duration], ("gamma",))["gamma"][0]
        assert end == pytest.approx(-x[0] - 0.015, abs=1e-9)


# --- the per-cell data --------------------------------------------------------------------


def test_interpolate_returns_the_stored_node_data_and_cell(lib, look):
    a = [ax.values for ax in lib.axes]
    got = look.interpolate([[a[0][2], a[1][1], a[2][0]]])
    assert got.cell.tolist() == [[1, 0, 0]]
    np.testing.assert_array_equal(got.psi[0], lib.psi[2, 1, 0])
    np.testing.assert_array_equal(got.flat[0], lib.flat[2, 1, 0])
    assert got.duration[0] == lib.duration[2, 1, 0]


def test_error_estimate_is_the_cell_s_or_none(lib, middle):
    error = np.asarray(lib.heldout.cell_error, dtype=float).copy()
    error[0, 0, 0, 1] = np.nan  # no estimate of one channel in the first cell
    error[1, 0, 0] = [1e-3 * (k + 1) for k in range(len(ERROR_CHANNELS))]
    look = StanceLookup(replace(lib, heldout=replace(lib.heldout, cell_error=error)))
    other = middle.copy()
    other[0] = lib.axes[0].values[1] + 0.5 * (lib.axes[0].values[2] - lib.axes[0].values[1])
    first, second = look.error_estimate(np.stack([middle, other]))
    assert first == {
        ch: (None if k == 1 else float(error[0, 0, 0, k])) for k, ch in enumerate(ERROR_CHANNELS)
    }
    assert second == {ch: 1e-3 * (k + 1) for k, ch in enumerate(ERROR_CHANNELS)}
    bare = StanceLookup(replace(lib, heldout=None))
    assert bare.error_estimate(np.stack([middle, other])) == [dict.fromkeys(ERROR_CHANNELS)] * 2
    assert np.isnan(bare.answer(middle[None]).error).all()


def test_the_attitude_flag_is_read_from_the_grid_spec(lib, middle):
    spec = dict(lib.grid_spec)
    with_targets = StanceLookup(replace(lib, grid_spec={**spec, "problem": {"attitude": True}}))
    with pytest.raises(ParameterError) as err:
        with_targets.answer(middle[None], dpsi0=0.5)
    assert err.value.field == "dpsi0" and "must equal the library's constant 0.0" in str(err.value)
    with_targets.answer(middle[None], dpsi0=0.0)  # the stored rate is valid
    for grid_spec in (spec, {k: v for k, v in spec.items() if k != "problem"}):
        plain = StanceLookup(replace(lib, grid_spec=grid_spec))
        assert plain.answer(middle[None], dpsi0=0.5).psi_nodes[0, 1, 0] == pytest.approx(
            0.5 * plain.answer(middle[None]).duration[0], rel=1e-12
        )


def test_a_library_with_failed_entries_builds_its_lookup_silently(lib):
    failed = lib.duration.copy()
    failed[0, 0, 0] = np.nan
    flat = lib.flat.copy()
    flat[0, 0, 0] = np.nan
    records = {**lib.records, "status": lib.records["status"].copy()}
    records["status"][0, 0, 0] = 1
    broken = replace(lib, duration=failed, flat=flat, records=records)
    assert not broken.converged[0, 0, 0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a division by a failed entry's T = 0 would warn
        look = StanceLookup(broken)
    assert not look.cell_ok[0, 0, 0] and look.cell_ok[1, 0, 0]


# --- the online solve -------------------------------------------------------------------------


def test_online_solve_keeps_its_time_limit(look, middle):
    with pytest.raises(tl.OnlineSolveError) as err:
        look.solve(middle, time_limit=1e-9)
    assert err.value.status == tl.SolveStatus.TIMEOUT
    assert err.value.detail and err.value.detail in str(err.value)
    assert look.solve(middle, time_limit=30.0).source == "solver"


# --- the served answer ----------------------------------------------------------------------


def test_an_answer_says_it_came_from_the_library_and_reads_its_estimate(lib, middle):
    error = np.asarray(lib.heldout.cell_error, dtype=float).copy()
    error[0, 0, 0, 0] = np.nan
    look = StanceLookup(replace(lib, heldout=replace(lib.heldout, cell_error=error)))
    a = look.answer(middle[None])
    assert a.source == "library"
    assert a.error_estimate(0) == {
        ch: (None if k == 0 else float(error[0, 0, 0, k])) for k, ch in enumerate(ERROR_CHANNELS)
    }


def test_margins_at_explicit_times_count_every_interior_time(lib, look, middle):
    """Explicit times are all checked when inside (0, T); only the ends are left out."""
    T = look.answer(middle[None]).duration[0]
    for times in ([0.5 * T, 0.9 * T], [0.0, 0.5 * T, T], [0.3 * T]):
        a = look.answer(middle[None], times=times)
        inner = [k for k, t in enumerate(times) if 0 < t < T]
        ch = {c: a.channels[c][:, inner] for c in ("l", "F", "tau", "grf_n", "grf_t")}
        expected = margins_from_extremes(extremes("stance", ch, lib.params), lib.params)
        for k in MARGIN_NAMES:
            assert a.margins[k][0] == expected[k][0], (times, k)


def test_the_body_angle_is_the_double_integral_of_its_acceleration(lib, look, middle):
    """ψ(t) = ψ0 + ψ̇0·t + ∫∫ ψ̈: the quadrature against Simpson on a fine resampling."""
    from scipy.integrate import cumulative_simpson

    psi0, rate0 = 0.1, -0.4
    tr = look.query(middle, psi0=psi0, dpsi0=rate0, liftoff_shift=0.02).trajectory
    t = np.linspace(0.0, tr.duration, 4001)
    ch = tr.evaluate(t, ("psi", "dpsi", "ddpsi"))
    rate = rate0 + cumulative_simpson(ch["ddpsi"], x=t, initial=0.0)
    angle = psi0 + cumulative_simpson(rate, x=t, initial=0.0)
    nodes = slice(None, None, (t.size - 1) // (lib.s.size - 1))  # the served nodes
    assert np.allclose(t[nodes] / tr.duration, lib.s, rtol=0, atol=1e-15)
    # measured: 2.5e-7 and 3.5e-8, the node quadrature's cubic Hermite against Simpson on
    # ψ̈ of the interpolated flat outputs (the same with 4x more samples)
    np.testing.assert_allclose(ch["dpsi"][nodes], rate[nodes], rtol=0, atol=1e-6)
    np.testing.assert_allclose(ch["psi"][nodes], angle[nodes], rtol=0, atol=2e-7)
    # what the quadrature adds to the interpolated corners' ψ (2e-3 rad) is far above that
    ref = look.interpolate(middle[None]).psi[0]
    T = tr.duration
    assert np.max(np.abs(psi0 + rate0 * T * lib.s + ref[0] - ch["psi"][nodes])) > 1e-3


# --- requested times --------------------------------------------------------------------------


def test_sample_times_refusals_name_the_field_value_and_range():
    nodes, T = np.linspace(0.0, 1.0, 5), np.array([0.25, 0.5])
    cases = [
        (dict(samples=5, times=[0.1]), "times", [0.1], "cannot be given together with `samples`"),
        (dict(times=[[0.1]]), "times", (1, 1), f"must be a list of 1 to {MAX_SAMPLES} times, s"),
        (dict(times=[]), "times", (0,), f"must be a list of 1 to {MAX_SAMPLES} times, s"),
        (
            dict(times=np.zeros(MAX_SAMPLES + 1)),
            "times",
            (MAX_SAMPLES + 1,),
            f"must be a list of 1 to {MAX_SAMPLES} times, s",
        ),
        (dict(times=[0.1, 0.3]), "times", 0.3, "must lie in [0, T = 0.25] s (point 0)"),
        (dict(samples=True), "samples", True, "must be an integer"),
        (dict(samples=5.0), "samples", 5.0, "must be an integer"),
        (dict(samples=1), "samples", 1, f"must lie in [{MIN_SAMPLES}, {MAX_SAMPLES}]"),
        (dict(samples=MAX_SAMPLES + 1), "samples", MAX_SAMPLES + 1, "must lie in [2, 10001]"),
    ]
    for kwargs, field, value, reason in cases:
        kwargs = {"samples": None, "times": None, **kwargs}
        with pytest.raises(ParameterError) as err:
            sample_times(nodes, T, kwargs["samples"], kwargs["times"])
        got = err.value
        assert (got.field, got.reason) == (field, reason), kwargs
        assert np.array_equal(got.value, value), kwargs
    with pytest.raises(ParameterError) as err:
        sample_times(nodes, T, None, [0.1, float("inf")])
    assert err.value.field == "times"


def test_sample_times_are_normalised_per_point_and_clipped_within_round_off():
    nodes, T = np.linspace(0.0, 1.0, 5), np.array([0.25, 0.5])
    s = sample_times(nodes, T, None, [0.0, 0.125, 0.25])
    np.testing.assert_array_equal(s, [[0.0, 0.5, 1.0], [0.0, 0.25, 0.5]])
    one = sample_times(nodes, T, None, [0.2])  # a single time is a list of one
    np.testing.assert_array_equal(one, [[0.8], [0.4]])
    tol = TIME_TOLERANCE
    inside = sample_times(nodes, T[:1], None, [-0.5 * tol * 0.25, 0.25 * (1 + 0.5 * tol)])
    np.testing.assert_array_equal(inside, [[0.0, 1.0]])  # round-off outside: clipped
    for t in (-3 * tol * 0.25, 0.25 * (1 + 3 * tol)):
        with pytest.raises(ParameterError):
            sample_times(nodes, T[:1], None, [t])
    assert sample_times(nodes, T, None, np.zeros(MAX_SAMPLES)).shape == (2, MAX_SAMPLES)


def test_sample_counts_give_uniform_times_or_the_nodes():
    uniform, T = np.linspace(0.0, 1.0, 5), np.array([0.25, 0.5])
    assert sample_times(uniform, T, None, None) is None
    assert sample_times(uniform, T, 5, None) is None  # the nodes themselves
    np.testing.assert_array_equal(sample_times(uniform, T, 3, None), [[0, 0.5, 1]] * 2)
    np.testing.assert_array_equal(sample_times(uniform, T, np.int64(2), None), [[0, 1]] * 2)
    bent = np.array([0.0, 0.1, 0.5, 0.7, 1.0])  # five nodes, not uniform
    np.testing.assert_array_equal(sample_times(bent, T, 5, None), [np.linspace(0, 1, 5)] * 2)
    assert sample_times(uniform, T, MAX_SAMPLES, None).shape == (2, MAX_SAMPLES)


# --- batches by cell --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def wide(lib):
    """The committed library with a third l̇ node (entries repeated): 2 x 1 x 2 cells."""
    take = np.array([0, 1, 0])

    def grow(a):
        return np.take(np.asarray(a), take, axis=2)

    axes = list(lib.axes)
    axes[2] = replace(axes[2], values=np.array([-2.5, -2.4, -2.3]))
    assert lib.axes[2].values.tolist() == [-2.5, -2.4]
    return replace(
        lib,
        axes=tuple(axes),
        flat=grow(lib.flat),
        psi=grow(lib.psi),
        duration=grow(lib.duration),
        records={k: grow(v) for k, v in lib.records.items()},
        heldout=None,
    )


def _multilinear(lib, x):
    """Σ over the cell's corners of the product of 1-D hat weights, per point, by hand."""
    out = []
    for p in x:
        lower, frac = [], []
        for a, v in zip(lib.axes, p, strict=True):
            i = min(int(np.searchsorted(a.values, v, side="right")) - 1, a.values.size - 2)
            lower.append(i)
            frac.append((v - a.values[i]) / (a.values[i + 1] - a.values[i]))
        acc = 0.0
        for corner in np.ndindex(2, 2, 2):
            w = np.prod([f if c else 1 - f for c, f in zip(corner, frac, strict=True)])
            acc = acc + w * lib.flat[tuple(i + c for i, c in zip(lower, corner, strict=True))]
        out.append(acc)
    return np.array(out)


@pytest.mark.parametrize("cells", ["all", "upper l̇ cells only"])
@pytest.mark.parametrize("size", [5, GROUP_MIN_POINTS + 8])
def test_a_batch_interpolates_every_point_in_its_own_cell(wide, cells, size):
    look = StanceLookup(wide)
    rng = np.random.default_rng(size)
    lo = np.array([a.values[0] for a in wide.axes])
    hi = np.array([a.values[-1] for a in wide.axes])
    x = lo + (hi - lo) * rng.uniform(0.02, 0.98, (size, 3))
    if cells != "all":
        x[:, 2] = rng.uniform(-2.39, -2.31, size)  # the cells whose entry index is odd
        x[1:, 0] = np.maximum(x[1:, 0], 0.093)
    else:
        low = x[:, 0] < 0.09
        x[low, 2] = rng.uniform(-2.39, -2.31, low.sum())  # none in the first cell...
    x[0] = [0.075, 0.4, -2.45 if cells == "all" else -2.35]  # ...but this one
    # First a batch whose every row is written (its lowest cell is the grid's first), so
    # that a row the next call leaves unwritten shows this batch's value, not stale memory
    # that happens to hold the right one.
    decoy = x.copy()
    decoy[0] = [0.08, 0.43, -2.47]
    look.interpolate(decoy)
    got = look.interpolate(x)
    counts = np.unique(got.cell, axis=0, return_counts=True)[1]
    assert counts[0] == 1
    if size > GROUP_MIN_POINTS:  # interpolated cell by cell
        assert len(counts) == (4 if cells == "all" else 2)
    np.testing.assert_allclose(got.flat, _multilinear(wide, x), rtol=1e-13, atol=1e-13)


# --- a margin met exactly -----------------------------------------------------------------------


def test_a_margin_of_exactly_zero_passes(lib, look, middle):
    peak = float(np.max(np.abs(look.answer(middle[None]).channels["tau"][0, 1:-1])))
    edge = StanceLookup(replace(lib, params=replace(lib.params, tau_max=peak)))
    a = edge.answer(middle[None])
    assert a.margins["hip_torque"][0] == 0.0 and a.passed[0]
    below = StanceLookup(replace(lib, params=replace(lib.params, tau_max=np.nextafter(peak, 0))))
    assert not below.answer(middle[None]).passed[0]


# --- refusals of a cell -------------------------------------------------------------------------


def _with_records(lib, **changes):
    records = {k: v.copy() for k, v in lib.records.items()}
    for name, (index, value) in changes.items():
        records[name][index] = value
    return replace(lib, records=records)


def test_a_failed_corner_refuses_its_cell_in_words(lib, middle):
    look = StanceLookup(_with_records(lib, status=((1, 1, 1), 1)))  # a corner of cell 0
    with pytest.raises(tl.UnconvergedCellError) as err:
        look.answer(np.stack([middle, middle]))
    point = dict(zip(look.names, middle.tolist(), strict=True))
    assert str(err.value) == (
        f"the grid cell (0, 0, 0) holding the point {point} has a corner whose solve did "
        "not converge; the library cannot answer there."
    )
    assert (err.value.cell, err.value.index) == ((0, 0, 0), 0)


def test_an_infeasible_corner_names_only_the_margins_it_misses(lib, middle):
    corner = (0, 1, 0)
    look = StanceLookup(
        _with_records(
            lib,
            feasible=(corner, 0),
            margin_hip_torque=(corner, -0.5),
            margin_friction=(corner, 0.0),  # met exactly: not missed
            margin_leg_force=(corner, 0.3),
        ),
        require_feasible=True,
    )
    assert not look.cell_feasible[0, 0, 0]
    with pytest.raises(tl.InfeasibleCellError) as err:
        look.answer(middle[None])
    assert err.value.margins == {"hip_torque": -0.5} and err.value.cell == (0, 0, 0)
    assert str(err.value).endswith(
        "has an infeasible corner (smallest margins {'hip_torque': -0.5}); require_feasible is set."
    )
    assert look.answer(middle[None], require_feasible=False).feasible.tolist() == [False]


# --- the body rate at touchdown -------------------------------------------------------------


@pytest.fixture(scope="module")
def rate_axis(lib):
    """A ψ̇0 axis (0, 0.4 rad/s): without attitude targets the stance does not depend on it."""

    def grow(a):
        return np.repeat(np.asarray(a)[..., None], 2, axis=3) if np.ndim(a) == 3 else a

    axes = (
        *lib.axes,
        replace(lib.axes[0], name="dpsi0", values=np.array([0.0, 0.4]), units="rad/s"),
    )
    return replace(
        lib,
        axes=axes,
        flat=np.repeat(lib.flat[:, :, :, None], 2, axis=3),
        psi=np.repeat(lib.psi[:, :, :, None], 2, axis=3),
        duration=np.repeat(lib.duration[..., None], 2, axis=3),
        records={k: grow(v) for k, v in lib.records.items()},
        constants={k: v for k, v in lib.constants.items() if k != "dpsi0"},
        heldout=None,
    )


def test_a_rate_axis_gives_the_rate_in_the_point(rate_axis, middle):
    look = StanceLookup(rate_axis)
    assert look.names[-1] == "dpsi0"
    x = np.array([[*middle, 0.3]])
    a = look.answer(x)
    assert a.channels["dpsi"][0, 0] == pytest.approx(0.3, abs=1e-12)
    assert look.answer(x, dpsi0=0.3).channels["dpsi"][0, 0] == a.channels["dpsi"][0, 0]
    with pytest.raises(ParameterError) as err:
        look.answer(x, dpsi0=0.25)
    assert (err.value.field, err.value.value) == ("dpsi0", 0.25)
    assert err.value.reason == "is an axis of this library; give it in the point"
    for shape in ((3,), (1, 1)):  # another shape than the points': refused by name
        with pytest.raises(ParameterError) as err:
            look.answer(x, dpsi0=np.full(shape, 0.3))
        assert (err.value.field, err.value.value) == ("dpsi0", shape), shape


def test_a_rate_constant_is_the_default_rate(lib, middle):
    look = StanceLookup(replace(lib, constants={**lib.constants, "dpsi0": 0.2}))
    assert look.answer(middle[None]).channels["dpsi"][0, 0] == pytest.approx(0.2, abs=1e-12)
    given = look.answer(middle[None], dpsi0=np.array([-0.1])).channels["dpsi"][0, 0]
    assert given == pytest.approx(-0.1, abs=1e-12)  # no attitude targets: any rate is valid
    with_targets = StanceLookup(
        replace(
            lib,
            constants={**lib.constants, "dpsi0": 0.2},
            grid_spec={**lib.grid_spec, "problem": {"attitude": True}},
        )
    )
    with pytest.raises(ParameterError) as err:
        with_targets.answer(middle[None], dpsi0=0.0)
    assert (err.value.field, err.value.value) == ("dpsi0", 0.0)
    assert err.value.reason == "must equal the library's constant 0.2"


def test_per_point_options_broadcast_or_are_refused_with_their_shape(look, middle):
    x = np.stack([middle, middle])
    a = look.answer(x, psi0=np.array([0.1, -0.2]), liftoff_shift=[0.0, 0.01])
    np.testing.assert_allclose(a.channels["psi"][:, 0], [0.1, -0.2], rtol=0, atol=1e-15)
    for name in ("psi0", "liftoff_shift", "dpsi0"):
        with pytest.raises(ParameterError) as err:
            look.answer(x, **{name: [0.1, 0.2, 0.3]})
        assert (err.value.field, err.value.value) == (name, (3,)), name
        assert err.value.reason == "must be a scalar or have shape (2,)"


def test_require_feasible_refuses_an_answer_that_misses_a_margin_on_its_samples(lib, middle):
    """The cell's corners are feasible; the served samples of the second point are not."""
    other = middle.copy()
    other[0] = lib.axes[0].values[0] + 0.1 * (lib.axes[0].values[1] - lib.axes[0].values[0])
    x = np.stack([middle, other])
    served = StanceLookup(lib).answer(x)
    peaks = np.max(np.abs(served.channels["tau"][:, 1:-1]), axis=1)
    force = np.max(np.abs(served.channels["F"][:, 1:-1]), axis=1)
    assert peaks[1] > peaks[0]
    tau_max = 0.5 * (peaks[0] + peaks[1])  # the first point keeps it, the second does not
    params = replace(lib.params, tau_max=tau_max, F_max=max(force[1], force[0]))
    look = StanceLookup(replace(lib, params=params), require_feasible=True)
    assert look.cell_feasible[0, 0, 0]  # the corners' records say feasible
    assert force[1] > force[0]  # so the second point meets F_max exactly: not missed
    with pytest.raises(tl.InfeasibleCellError) as err:
        look.answer(x)
    missed = float(tau_max - peaks[1])
    assert (err.value.index, err.value.cell, err.value.margins) == (
        1,
        (0, 0, 0),
        {"hip_torque": pytest.approx(missed, rel=1e-12)},
    )
    point = dict(zip(look.names, other.tolist(), strict=True))
    assert str(err.value) == (
        f"the answer at the point {point} misses a margin on its samples "
        f"({err.value.margins}); require_feasible is set."
    )
    assert look.answer(middle[None]).passed.tolist() == [True]


def test_online_solve_takes_the_answer_options(look, middle):
    a = look.solve(middle, samples=5, channels=("F",), psi0=0.3)
    assert a.t.shape == (1, 5) and list(a.channels) == ["F"]
    assert a.psi_nodes.shape[0] == 1 and a.psi0.tolist() == [0.3]


def test_sample_times_on_the_tolerance_itself_are_accepted():
    nodes, T = np.linspace(0.0, 1.0, 5), np.array([1.0])
    s = sample_times(nodes, T, None, [-TIME_TOLERANCE, 1 + TIME_TOLERANCE])
    np.testing.assert_array_equal(s, [[0.0, 1.0]])


def test_points_refused_by_name_or_shape(look):
    names = look.names
    for bad in ({"gamma": 0.09, "dx": 0.4}, {"gamma": 0.09, "dx": 0.4, "dl": -2.45, "T": 0.2}):
        with pytest.raises(ParameterError) as err:
            look.as_points(bad)
        assert (err.value.field, err.value.value) == ("point", bad)
        assert err.value.reason == f"must name exactly the axes {names}"
    with pytest.raises(ParameterError) as err:
        look.as_points({"gamma": 0.09, "dx": float("nan"), "dl": -2.45})
    assert err.value.field == "dx"
    with pytest.raises(ParameterError) as err:
        look.as_points([[0.09, float("inf"), -2.45]])
    assert err.value.field == "points"
    with pytest.raises(ParameterError) as err:
        look.as_points(np.zeros((0, 3)))
    assert (err.value.field, err.value.value) == ("points", (0, 3))
    assert err.value.reason == "is expected to have shape (m, 3), m >= 1"
    rows = [{"gamma": 0.09, "dx": 0.4, "dl": -2.45}, {"gamma": 0.1, "dx": 0.41, "dl": -2.44}]
    np.testing.assert_array_equal(look.as_points(rows), [[0.09, 0.4, -2.45], [0.1, 0.41, -2.44]])
    cols = look.as_points({"gamma": [0.09, 0.1], "dx": 0.4, "dl": [-2.45, -2.44]})
    np.testing.assert_array_equal(cols, [[0.09, 0.4, -2.45], [0.1, 0.4, -2.44]])
    with pytest.raises(ParameterError) as err:
        look.as_points(np.zeros((1, 2)))  # a column short
    assert (err.value.field, err.value.value) == ("points", (1, 2))
    with pytest.raises(ParameterError) as err:
        look.answer(np.array([[0.09, 0.4, -2.45]]), channels=["nope"])
    assert (err.value.field, err.value.value) == ("channels", ["nope"])
    assert err.value.reason.startswith("must be among ('l', 'dl',")


def test_the_refusal_of_a_point_outside_names_both_bounds(lib, look):
    g = lib.axes[0].values
    with pytest.raises(tl.OutsideGridError) as err:
        look.answer([[0.2, 0.4, -2.45]])
    assert (
        str(err.value)
        == f"`gamma` = 0.2 lies outside the library's grid [{float(g[0])!r}, {float(g[-1])!r}]."
    )


def test_a_non_uniform_axis_locates_edges_and_nodes_exactly(lib):
    g = lib.axes[0].values
    moved = np.array([g[0], g[1] + 1e-9, g[2]])
    look = StanceLookup(_with_axis(lib, 0, moved))
    slack = GRID_EDGE_TOLERANCE * max(abs(moved[0]), abs(moved[-1]))
    dx, dl = lib.axes[1].values[0], lib.axes[2].values[0]
    x = np.array(
        [[moved[0] - 0.5 * slack, dx, dl], [moved[2] + 0.5 * slack, dx, dl], [moved[1], dx, dl]]
    )
    cell, frac = look.locate(x)
    assert cell[:, 0].tolist() == [0, 1, 1]  # a point on an inner node: the cell above it
    assert frac[:, 0].tolist() == [0.0, 1.0, 0.0]


def test_a_rate_axis_refuses_a_non_finite_rate_by_name(rate_axis, middle):
    look = StanceLookup(rate_axis)
    with pytest.raises(ParameterError) as err:
        look.answer(np.array([[*middle, 0.3]]), dpsi0=float("nan"))
    assert err.value.field == "dpsi0"
