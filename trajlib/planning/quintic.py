"""Closed-form minimum-jerk quintics, vectorised over many boundary-condition sets.

For a fixed duration T and the pure jerk cost (ρ_u = 0), the optimum of each flat output
is the quintic that meets position, velocity and acceleration at both ends. Written in
normalised time s = t/T ∈ [0, 1], it is linear in the boundary conditions.

Every function broadcasts over leading axes, so 10⁶ sets are one call.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["quintic_coefficients", "quintic_eval", "quintic_jerk_cost", "quintic_costates"]


def quintic_coefficients(start, end, T):
    """Coefficients of the min-jerk quintic in normalised time.

    Parameters
    ----------
    start, end : array_like, shape (3, ...)
        [position, velocity, acceleration] at t = 0 and t = T, in physical units
        (e.g. m, m/s, m/s²).
    T : array_like, shape (...)
        Duration, s.

    Returns
    -------
    coef : ndarray, shape (6, ...)
        c0..c5 of p(s) = Σ c_k s^k, in the position's unit.
    """
    start = np.asarray(start, dtype=float)
    end = np.asarray(end, dtype=float)
    T = np.asarray(T, dtype=float)
    p0, v0, a0 = start[0], start[1] * T, start[2] * T**2
    p1, v1, a1 = end[0], end[1] * T, end[2] * T**2
    d = p1 - p0
    c3 = 10 * d - 6 * v0 - 4 * v1 - (3 * a0 - a1) / 2
    c4 = -15 * d + 8 * v0 + 7 * v1 + (3 * a0 - 2 * a1) / 2
    c5 = 6 * d - 3 * (v0 + v1) - (a0 - a1) / 2
    return np.stack(np.broadcast_arrays(p0, v0, a0 / 2, c3, c4, c5))


_FALLING = [[float(math.perm(j, k)) for j in range(6)] for k in range(6)]  # j!/(j-k)!


def quintic_eval(coef, s, order: int = 3):
    """Derivatives of the quintic with respect to normalised time.

    Parameters
    ----------
    coef : array_like, shape (6, ...)
        From :func:`quintic_coefficients`.
    s : array_like
        Normalised times; broadcast against the trailing shape of ``coef``.
    order : int
        Highest derivative returned (0..5).

    Returns
    -------
    ndarray, shape (order + 1, ...)
        d^k p / ds^k for k = 0..order. Divide the k-th by T^k for time derivatives.
    """
    c = np.asarray(coef, dtype=float)
    s = np.asarray(s, dtype=float)
    out = []
    # Horner on the k-th derivative polynomial, with the falling factorials j!/(j-k)!.
    for k in range(order + 1):
        acc = np.zeros(np.broadcast_shapes(c.shape[1:], s.shape))
        for j in range(5, k - 1, -1):
            acc = acc * s + _FALLING[k][j] * c[j]
        out.append(acc)
    return np.stack(out)


def quintic_jerk_cost(coef, T):
    """∫₀ᵀ p⃛(t)² dt of the quintic, exactly.

    Parameters
    ----------
    coef : array_like, shape (6, ...)
    T : array_like, shape (...)
        Duration, s.

    Returns
    -------
    ndarray, shape (...)
        In (unit of p)²/s⁵.
    """
    c = np.asarray(coef, dtype=float)
    # p⃛_s = A + B s + C s²
    A, B, C = 6 * c[3], 24 * c[4], 60 * c[5]
    integral = A**2 + A * B + (B**2 + 2 * A * C) / 3 + B * C / 2 + C**2 / 5
    return integral / np.asarray(T, dtype=float) ** 5


def quintic_costates(coef, T, weight):
    """Costates of the min-jerk Hamiltonian consistent with the quintic.

    From w = −W⁻¹BᵀP/2 and Ṗ = −AᵀP: P_acc = −2Wj, P_vel = 2Wj′, P_pos = −2Wj″, with j
    the jerk. solve_bvp needs these in its initial guess; zero costates make it fail.

    Parameters
    ----------
    coef : array_like, shape (6, ...)
    T : float
        Duration, s.
    weight : float or array_like
        Jerk weight W of this output.

    Returns
    -------
    callable
        ``f(s) -> ndarray, shape (3, ...)``: [P_pos, P_vel, P_acc] at normalised times s.
    """
    coef = np.asarray(coef, dtype=float)

    def at(s):
        d = quintic_eval(coef, s, order=5)
        j, j1, j2 = d[3] / T**3, d[4] / T**4, d[5] / T**5
        return np.stack([-2 * weight * j2, 2 * weight * j1, -2 * weight * j])

    return at
