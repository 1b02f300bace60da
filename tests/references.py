"""Independent references shared by the reference-test files (no trajlib code in here)."""

from __future__ import annotations

import math

import numpy as np
from numpy.polynomial import Polynomial

# Every parameter away from 1 and off the defaults: at m = I_b = 1 a division by the mass
# or the inertia and a multiplication by it give the same number, so they test nothing.
ODD_HOPPER = dict(m=1.7, k=260.0, c=1.4, l0=0.52, I_b=0.6, J_leg=0.13, g=9.7)

# The measurement noise's σ at level 1, as documented in trajlib.sim.noise (m, m/s, rad,
# rad/s, N, N·m).
NOISE_SIGMA = {
    "position": 1e-4,
    "velocity": 1e-2,
    "length": 1e-4,
    "length_rate": 1e-2,
    "angle": 1e-4,
    "rate": 1e-2,
    "force": 1e-2,
    "torque": 1e-3,
}


def quintic(start, end, duration) -> Polynomial:
    """The quintic in t on [0, duration] with [p, ṗ, p̈] = ``start`` at 0 and ``end`` at the
    end: a 6 × 6 linear solve of its boundary conditions (coefficients in increasing powers).
    """
    rows = []
    for x in (0.0, duration):
        for k in range(3):
            rows.append([math.perm(j, k) * x ** (j - k) if j >= k else 0.0 for j in range(6)])
    return Polynomial(np.linalg.solve(np.array(rows), np.r_[start, end].astype(float)))
