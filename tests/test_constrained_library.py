"""A library built with problem.constrained: outcomes recorded per entry, feasible answers."""

from pathlib import Path

import numpy as np

import trajlib as tl
from jobs.build_library import main

TINY = Path(__file__).parent / "data" / "tiny.toml"
FULL_SAMPLES = "library.time_samples=101"  # the default presets' sampling


def _build(out: Path, *overrides: str, force: bool = False) -> int:
    args = ["build", str(TINY), "--out", str(out), "--no-progress"]
    args += [a for o in overrides for a in ("--set", o)]
    return main(args + (["--force"] if force else []))


def test_constrained_library_is_feasible_where_the_unconstrained_is_not(tmp_path):
    assert _build(tmp_path / "u.h5", "params.mu=0.5", FULL_SAMPLES) == 0
    assert _build(tmp_path / "c.h5", "params.mu=0.5", FULL_SAMPLES, "problem.constrained=true") == 0
    u, c = tl.read_library(tmp_path / "u.h5"), tl.read_library(tmp_path / "c.h5")
    assert u.feasible.sum() < u.feasible.size  # friction fails somewhere at mu = 0.5
    assert c.converged.all() and c.feasible.all()
    assert np.all(c.records["constrained"] == tl.CONSTRAINED_CODES["converged"])
    assert np.all(u.records["constrained"] == 0)
    friction = 1 << tl.CONSTRAINT_NAMES.index("friction")
    active = (c.records["active_mask"] & friction) > 0
    assert np.all(active[u.records["margin_friction"] < 0])  # friction shaped those plans
    # A binding limit costs something, never less than the free optimum.
    assert np.all(c.records["cost"] >= u.records["cost"] * (1 - 1e-9))
    # Served from the constrained library: every cell feasible, the answers too.
    look = tl.StanceLookup(c)
    x = np.array([[0.08, 0.40, -2.45], [0.10, 0.37, -2.48], [0.075, 0.44, -2.42]])
    a = look.answer(x, require_feasible=True)
    assert np.all(a.feasible)


def test_infeasible_constrained_entries_are_recorded_not_stored(tmp_path):
    out = tmp_path / "none.h5"
    assert _build(out, "params.mu=0.001", "problem.constrained=true") == 1  # nothing converged
    assert not out.exists()
    assert _build(out, "params.mu=0.001", "problem.constrained=true", force=True) == 1
    lib = tl.read_library(out)
    assert not lib.converged.any() and np.all(np.isnan(lib.flat))
    assert np.all(lib.records["status"] == tl.SolveStatus.CONSTRAINED_INFEASIBLE)
    assert np.all(lib.records["constrained"] == tl.CONSTRAINED_CODES["infeasible"])
    friction = 1 << tl.CONSTRAINT_NAMES.index("friction")
    assert np.all(lib.records["binding_mask"] & friction)
    assert all(b"friction" in m for m in lib.records["message"].ravel())


def test_service_says_an_answer_came_from_a_constrained_library(tmp_path):
    from fastapi.testclient import TestClient

    from server import ServiceSettings, create_app

    built = tmp_path / "c.h5"
    assert _build(built, "params.mu=0.5", "problem.constrained=true") == 0
    for path, expected in ((built, True), (TINY.parent / "stance-library-1.1.0.h5", False)):
        c = TestClient(create_app(ServiceSettings(library=path)))
        assert c.get("/v1/library").json()["constrained"] is expected
        body = {"point": {"gamma": 0.09, "dx": 0.4, "dl": -2.45}, "samples": 5}
        assert c.post("/v1/stance", json=body).json()["constrained"] is expected
        batch = {"queries": [{"point": body["point"]}], "samples": 5}
        assert c.post("/v1/stance/batch", json=batch).json()["constrained"] is expected


def test_library_controller_hops_on_a_constrained_library(tmp_path):
    """Issue 13's CI smoke: 50 hops at noise level 1, every plan served feasible."""
    from trajlib.sim import LibraryController, LibraryControllerConfig, SimConfig, simulate
    from trajlib.sim.noise import NoiseModel

    out = tmp_path / "default-constrained.h5"
    args = ["build", "default", "--set", "problem.constrained=true", "--out", str(out)]
    assert main([*args, "--no-progress", "-j", "2"]) == 0
    lib = tl.read_library(out)
    assert lib.feasible.all()  # 125/125 (the unconstrained default preset: 114/125)
    gait = tl.GaitTarget(dx=lib.constants["gait_dx"], apex=lib.constants["gait_apex"])
    cfg = LibraryControllerConfig.from_library(
        lib
    )  # require_feasible: an infeasible answer is a fallback
    ctl = LibraryController(tl.StanceLookup(lib), lib.params, gait, cfg)
    rec = simulate(ctl, noise=NoiseModel(), seed=0, config=SimConfig(hops=50))
    assert rec.failure is None and rec.hops == 50
    assert ctl.fallbacks["infeasible"] == 0 and sum(ctl.fallbacks.values()) == 0
    assert ctl.sources["library"] == len(rec.events_of("touchdown"))
