"""Shared fixtures: the default hopper and its nominal hop."""

import pytest

import trajlib as tl


@pytest.fixture(scope="session")
def params():
    return tl.HopperParams()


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


@pytest.fixture(autouse=True)
def _restore_sigterm():
    """A job's ``main()`` called in-process installs a SIGTERM handler; keep it to its test."""
    import signal

    before = signal.getsignal(signal.SIGTERM)
    yield
    signal.signal(signal.SIGTERM, before)
