"""Independent references shared by the reference-test files (no trajlib code in here)."""

from __future__ import annotations

import math

import numpy as np
from numpy.polynomial import Polynomial


def quintic(start, end, duration) -> Polynomial:
    """The quintic in t on [0, duration] with [p, ṗ, p̈] = ``start`` at 0 and ``end`` at the
    end: a 6 × 6 linear solve of its boundary conditions (coefficients in increasing powers).
    """
    rows = []
    for x in (0.0, duration):
        for k in range(3):
            rows.append([math.perm(j, k) * x ** (j - k) if j >= k else 0.0 for j in range(6)])
    return Polynomial(np.linalg.solve(np.array(rows), np.r_[start, end].astype(float)))
