"""Batch lookups against one-point lookups (issue 14).

A library of 4 × 2 × 2 entries has three γ cells: (0, 0, 0) with a failed corner,
(1, 0, 0) good and feasible, (2, 0, 0) with an infeasible corner. Batches mix points of
every kind; the reference for each point is the same lookup asked about that point alone.
Good points must come back bitwise as they do alone, bad ones refused as they are alone.
"""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

import trajlib as tl
from client.protocol import problem_type
from server import ServiceSettings, create_app
from trajlib.library.lookup import GROUP_MIN_POINTS

SPEC = Path(__file__).parent / "data" / "tiny.toml"
FAILED_CELL, GOOD_CELL, INFEASIBLE_CELL = (0, 0, 0), (1, 0, 0), (2, 0, 0)
FAILED = [0.08, 0.40, -2.45]
INFEASIBLE = [0.12, 0.40, -2.45]
OUTSIDE = [0.14, 0.40, -2.45]
NODE = [0.09, 0.35, -2.5]  # a grid node of the good cell, on the failed cell's face
RNG = np.random.default_rng(14)
GOOD = [NODE] + [
    [float(g), float(dx), float(dl)]
    for g, dx, dl in zip(
        RNG.uniform(0.091, 0.109, 5),
        RNG.uniform(0.35, 0.45, 5),
        RNG.uniform(-2.5, -2.4, 5),
        strict=True,
    )
]
CHANNELS = ("l", "ddl", "dddgamma", "psi", "dpsi", "F", "tau", "F_act", "grf_n", "grf_t")


@pytest.fixture(scope="module")
def damaged(tmp_path_factory):
    """The tiny spec with a fourth γ node (0.13), built; entry (0, 0, 0) failed, (3, 1, 1)
    infeasible. Written and read back, so the failed entry's NaNs come from the file."""
    from jobs.build_library import main

    d = tmp_path_factory.mktemp("batches")
    spec = d / "four.toml"
    text = SPEC.read_text()
    assert "stop = 0.11\ncount = 3" in text
    spec.write_text(text.replace("stop = 0.11\ncount = 3", "stop = 0.13\ncount = 4"))
    built = d / "four.h5"
    assert main(["build", str(spec), "--out", str(built), "--no-progress"]) == 0
    lib = tl.read_library(built)
    assert lib.shape == (4, 2, 2) and np.all(lib.converged)
    rec = {k: v.copy() for k, v in lib.records.items()}
    flat, psi, T = lib.flat.copy(), lib.psi.copy(), lib.duration.copy()
    rec["status"][0, 0, 0] = tl.SolveStatus.TIMEOUT
    flat[0, 0, 0], psi[0, 0, 0], T[0, 0, 0] = np.nan, np.nan, np.nan
    rec["feasible"][3, 1, 1], rec["margin_friction"][3, 1, 1] = 0, -0.05
    out = d / "damaged.h5"
    tl.write_library(out, replace(lib, records=rec, flat=flat, psi=psi, duration=T))
    return out


@pytest.fixture(scope="module")
def look(damaged):
    look = tl.StanceLookup(tl.read_library(damaged))
    assert not look.cell_ok[FAILED_CELL] and look.cell_ok[GOOD_CELL]
    assert look.cell_feasible[GOOD_CELL] and not look.cell_feasible[INFEASIBLE_CELL]
    return look


@pytest.fixture(scope="module")
def strict_look(look):
    return tl.StanceLookup(look.library, require_feasible=True)


def _refusal(call):
    """The LookupFailed a call raises, or None."""
    try:
        call()
    except tl.LookupFailed as exc:
        return exc
    return None


def _same_refusal(batch_exc, single_exc, index):
    assert batch_exc is not None and single_exc is not None
    assert type(batch_exc) is type(single_exc)
    assert batch_exc.index == index and single_exc.index == 0
    if isinstance(single_exc, tl.OutsideGridError):
        assert (batch_exc.axis, batch_exc.value, batch_exc.bounds) == (
            single_exc.axis,
            single_exc.value,
            single_exc.bounds,
        )
    else:
        assert batch_exc.cell == single_exc.cell


def _assert_rows_bitwise(batch, i, single):
    assert batch.duration[i] == single.duration[0]
    np.testing.assert_array_equal(batch.flat_nodes[i], single.flat_nodes[0])
    np.testing.assert_array_equal(batch.t[i], single.t[0])
    for c in CHANNELS:
        np.testing.assert_array_equal(batch.channels[c][i], single.channels[c][0], err_msg=c)
    assert batch.feasible[i] == single.feasible[0]
    np.testing.assert_array_equal(batch.cell[i], single.cell[0])
    for m in tl.MARGIN_NAMES:
        assert batch.margins[m][i] == single.margins[m][0], m
        assert batch.cell_margins[m][i] == single.cell_margins[m][0], m


def test_single_point_refusals_are_as_documented(look):
    """Reference: each bad point alone is refused with its own cell and error class."""
    assert isinstance(_refusal(lambda: look.query(FAILED)), tl.UnconvergedCellError)
    assert look.query(INFEASIBLE).feasible is False
    strict = _refusal(lambda: look.answer([INFEASIBLE], require_feasible=True))
    assert isinstance(strict, tl.InfeasibleCellError) and strict.cell == INFEASIBLE_CELL
    assert isinstance(_refusal(lambda: look.query(OUTSIDE)), tl.OutsideGridError)
    for p in GOOD:
        r = look.query(p)
        assert r.cell == GOOD_CELL and r.feasible


def test_good_and_flagged_points_come_back_bitwise(look):
    """Good points and an infeasible-cell point (flagged): each row equals its lone answer."""
    batch = [GOOD[0], INFEASIBLE, *GOOD[1:]]
    a = look.answer(batch, samples=41)
    for i, p in enumerate(batch):
        _assert_rows_bitwise(a, i, look.answer([p], samples=41))
    assert list(a.feasible) == [p is not INFEASIBLE for p in batch]
    trajs = look.trajectories(batch)
    for p, traj in zip(batch, trajs, strict=True):
        t = np.linspace(0.0, traj.duration, 17)
        alone = look.query(p).trajectory
        assert traj.duration == alone.duration
        for c, v in traj.evaluate(t, CHANNELS).items():
            np.testing.assert_array_equal(v, alone.evaluate(t, (c,))[c], err_msg=c)


def test_grouped_batches_agree_with_single_points(look):
    """Above GROUP_MIN_POINTS the lookup interpolates cell by cell: same answers, to round-off.

    Not bitwise: the grouped matrix product sums in another order (1e-16 relative in the
    node data), which the jerk channels amplify to ~3e-11 of their range (measured).
    """
    rng = np.random.default_rng(3)
    n = GROUP_MIN_POINTS + 8
    x = np.column_stack(
        [rng.uniform(0.09, 0.13, n), rng.uniform(0.35, 0.45, n), rng.uniform(-2.5, -2.4, n)]
    )
    x[:2] = [NODE, INFEASIBLE]
    a = look.answer(x, samples=21)
    for i in range(n):
        one = look.answer(x[i : i + 1], samples=21)
        assert a.duration[i] == pytest.approx(one.duration[0], rel=1e-14, abs=0)
        np.testing.assert_array_equal(a.cell[i], one.cell[0])
        assert a.feasible[i] == one.feasible[0]
        for c in CHANNELS:
            ref = one.channels[c][0]
            scale = max(np.max(np.abs(ref)), 1e-300)
            np.testing.assert_allclose(a.channels[c][i], ref, rtol=0, atol=1e-9 * scale)
    # A grid node comes back bitwise in either path (its weights are exactly 0 and 1).
    _assert_rows_bitwise(a, 0, look.answer([NODE], samples=21))


BAD_KINDS = {"failed": FAILED, "infeasible": INFEASIBLE, "outside": OUTSIDE}


@pytest.mark.parametrize("size", [len(GOOD) + 1, GROUP_MIN_POINTS + 4])
@pytest.mark.parametrize("where", ["first", "middle", "last"])
@pytest.mark.parametrize("kind", list(BAD_KINDS))
def test_a_bad_point_refuses_the_batch_as_it_refuses_alone(look, strict_look, kind, where, size):
    """Reference: the same point queried alone; the batch error names its position."""
    bad = BAD_KINDS[kind]
    goods = [GOOD[i % len(GOOD)] for i in range(size - 1)]
    index = {"first": 0, "middle": size // 2, "last": size - 1}[where]
    batch = goods[:index] + [bad] + goods[index:]
    strict = kind == "infeasible"  # an infeasible cell is refused under require_feasible only
    lk = strict_look if strict else look
    single = _refusal(lambda: lk.answer([bad]))
    _same_refusal(_refusal(lambda: lk.answer(batch)), single, index)
    _same_refusal(_refusal(lambda: lk.interpolate(batch)), single, index)
    _same_refusal(_refusal(lambda: lk.trajectories(batch)), single, index)
    # A second bad point later on: still the first one is named.
    _same_refusal(_refusal(lambda: lk.answer([*batch, bad])), single, index)


def test_a_batch_with_every_kind_names_a_bad_point_correctly(look):
    """All bad kinds in one batch: the error is one of them, and that point's own error."""
    batch = [GOOD[1], FAILED, GOOD[2], INFEASIBLE, GOOD[3], OUTSIDE, GOOD[0]]
    for strict in (False, True):
        exc = _refusal(lambda s=strict: look.answer(batch, require_feasible=s))
        assert exc is not None and batch[exc.index] in (FAILED, INFEASIBLE, OUTSIDE)
        alone = [batch[exc.index]]
        single = _refusal(lambda s=strict, p=alone: look.answer(p, require_feasible=s))
        _same_refusal(exc, single, exc.index)
    # Without the outside point, the failed one is refused (infeasible is only flagged).
    inside = [p for p in batch if p is not OUTSIDE]
    exc = _refusal(lambda: look.answer(inside))
    assert isinstance(exc, tl.UnconvergedCellError) and inside[exc.index] is FAILED


def test_feasibility_and_error_estimates_per_point(look):
    """feasibility() and error_estimate() of a batch: each entry as for the point alone."""
    batch = [FAILED, *GOOD[:3], INFEASIBLE, GOOD[3]]
    feas, margins = look.feasibility(batch)
    est = look.error_estimate(batch)
    for i, p in enumerate(batch):
        f1, m1 = look.feasibility([p])
        assert feas[i] == f1[0]
        for m in tl.MARGIN_NAMES:
            assert margins[m][i] == m1[m][0] or (np.isnan(margins[m][i]) and np.isnan(m1[m][0]))
        assert est[i] == look.error_estimate([p])[0]
    assert list(feas) == [False, True, True, True, False, True]
    with pytest.raises(tl.OutsideGridError) as info:
        look.feasibility([*GOOD[:2], OUTSIDE])
    assert info.value.index == 2


# --- the same through the HTTP batch endpoint ---------------------------------------------


@pytest.fixture(scope="module")
def client(damaged):
    return TestClient(create_app(ServiceSettings(library=damaged)))


def _pt(p):
    return dict(zip(("gamma", "dx", "dl"), p, strict=True))


def test_http_batch_rows_equal_single_answers_bitwise(client):
    """Reference: /v1/stance for each point alone (JSON floats round-trip exactly)."""
    batch = [GOOD[0], INFEASIBLE, *GOOD[1:4]]
    r = client.post(
        "/v1/stance/batch", json={"queries": [{"point": _pt(p)} for p in batch], "samples": 21}
    )
    assert r.status_code == 200, r.text
    body = r.json()
    for i, p in enumerate(batch):
        one = client.post("/v1/stance", json={"point": _pt(p), "samples": 21})
        assert one.status_code == 200, one.text
        one = one.json()
        assert body["duration"][i] == one["duration"]
        assert body["cell"][i] == one["cell"] and body["feasible"][i] == one["feasible"]
        for c in CHANNELS:
            assert body["channels"][c][i] == one["channels"][c], c
        for m in tl.MARGIN_NAMES:
            assert body["margins"][m][i] == one["margins"][m], m
    assert body["feasible"] == [True, False, True, True, True]


@pytest.mark.parametrize("kind", list(BAD_KINDS))
def test_http_batch_refuses_a_bad_point_as_the_single_endpoint(client, kind):
    """Reference: /v1/stance's problem for the point alone (type, cell); index = position."""
    bad = BAD_KINDS[kind]
    strict = kind == "infeasible"
    batch = [GOOD[0], GOOD[1], bad, GOOD[2]]
    single = client.post("/v1/stance", json={"point": _pt(bad), "require_feasible": strict})
    r = client.post(
        "/v1/stance/batch",
        json={"queries": [{"point": _pt(p)} for p in batch], "require_feasible": strict},
    )
    assert single.status_code == r.status_code == 422, (single.text, r.text)
    one, many = single.json(), r.json()
    slug = {"failed": "unconverged-cell", "infeasible": "infeasible", "outside": "outside-grid"}
    assert one["type"] == many["type"] == problem_type(slug[kind])
    if kind == "outside":  # refused by the request schema, which names the query
        assert one["field"] == "point.gamma" and many["field"] == "queries.2.point.gamma"
        assert one["value"] == many["value"] == bad[0]
    else:
        assert one["cell"] == many["cell"] and one["index"] == 0 and many["index"] == 2
