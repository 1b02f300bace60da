"""Shared fixtures: the default hopper and its nominal hop; the mutation test's test map."""

import os

import pytest
from references import ODD_HOPPER

import trajlib as tl


@pytest.fixture(scope="session")
def params():
    return tl.HopperParams()


# ODD_HOPPER (tests/references.py): every parameter away from 1 and off the defaults.
# (Built in the fixture, not at import: mutmut checks its set-up by failing every trajlib
# call, and a conftest that cannot be imported stops the whole run.)


@pytest.fixture(scope="session", params=["default", "odd"])
def any_hopper(request):
    """The default hopper, then one with no unit parameters (:data:`ODD_HOPPER`)."""
    return tl.HopperParams(**(ODD_HOPPER if request.param == "odd" else {}))


@pytest.fixture(scope="session")
def nominal(params):
    """Consistent boundary conditions of the nominal hop at the paper's defaults."""
    return tl.stance_boundary(tl.nominal_touchdown(params), params)


@pytest.fixture(scope="session")
def tiny_library(tmp_path_factory):
    """The tiny test spec (tests/data/tiny.toml) built with this tree's job: its path."""
    from pathlib import Path

    from jobs.build_library import main

    out = tmp_path_factory.mktemp("tiny-library") / "tiny.h5"
    spec = Path(__file__).parent / "data" / "tiny.toml"
    assert main(["build", str(spec), "--out", str(out), "--no-progress"]) == 0
    return out


@pytest.fixture(scope="session")
def damaged_tiny_library(tiny_library, tmp_path_factory):
    """The tiny library with one failed entry (corner 0,0,0) and one infeasible (2,1,1)."""
    from dataclasses import replace

    import numpy as np

    lib = tl.read_library(tiny_library)
    rec = {k: v.copy() for k, v in lib.records.items()}
    flat, psi, T = lib.flat.copy(), lib.psi.copy(), lib.duration.copy()
    rec["status"][0, 0, 0] = tl.SolveStatus.TIMEOUT
    flat[0, 0, 0], psi[0, 0, 0], T[0, 0, 0] = np.nan, np.nan, np.nan
    rec["feasible"][2, 1, 1], rec["margin_friction"][2, 1, 1] = 0, -0.05
    out = tmp_path_factory.mktemp("damaged") / "damaged.h5"
    tl.write_library(out, replace(lib, records=rec, flat=flat, psi=psi, duration=T))
    return out


@pytest.fixture(autouse=True)
def _restore_sigterm():
    """A job's ``main()`` called in-process installs a SIGTERM handler; keep it to its test."""
    import signal

    before = signal.getsignal(signal.SIGTERM)
    yield
    signal.signal(signal.SIGTERM, before)


# The mutation test's map of which tests reach which function (docs/testing.md). mutmut
# records the functions called between one test's start and its teardown, so what a module-
# or session-scoped fixture calls is charged to the first test that uses it only: the other
# users are then never run against those functions' mutants, which survive them. Under
# mutmut's stats pass (MUTANT_UNDER_TEST = "stats") these two hooks keep what each shared
# fixture called and charge it to every test that uses the fixture. Elsewhere they do
# nothing.
_FIXTURE_CALLS: dict[object, set[str]] = {}


def _mutmut_calls() -> set[str] | None:
    """mutmut's set of functions called since the last test, during its stats pass only."""
    if os.environ.get("MUTANT_UNDER_TEST") != "stats":
        return None
    from mutmut.state import state

    return state()._stats


@pytest.hookimpl(hookwrapper=True)
def pytest_fixture_setup(fixturedef, request):
    calls = _mutmut_calls()
    if calls is None or fixturedef.scope == "function":
        yield
        return
    before = set(calls)
    calls.clear()
    yield
    _FIXTURE_CALLS.setdefault(fixturedef, set()).update(calls)
    calls.update(before)


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_teardown(item):
    calls = _mutmut_calls()
    if calls is None:
        return
    for defs in item._fixtureinfo.name2fixturedefs.values():
        for fixturedef in defs:
            calls.update(_FIXTURE_CALLS.get(fixturedef, ()))
