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
