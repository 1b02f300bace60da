"""Shared, cached simulation runs for the simulator, controller and metrics tests.

Each run is computed once per test session (they are the expensive part of the suite).
"""

from __future__ import annotations

from functools import cache

from trajlib.sim.controllers import BVPController, PDController
from trajlib.sim.noise import NoiseModel
from trajlib.sim.simulate import SimConfig, simulate

LONG_HOPS = 50  # the stability horizon
NOISY_HOPS = 6  # enough stances for the jerk comparison
NOISE_SEED = 7


@cache
def run(controller: str, hops: int = LONG_HOPS, noise_level: float = 0.0, seed: int = 0):
    """A cached run of the named controller at the defaults."""
    make = {"pd": PDController, "bvp": BVPController}[controller]
    return simulate(
        make(), config=SimConfig(hops=hops), noise=NoiseModel().scaled(noise_level), seed=seed
    )
