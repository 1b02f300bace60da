"""Maps between the Cartesian and polar (leg) coordinates of the centre of mass.

The CoM relative to the foot is (x, y) = (−l sin γ, l cos γ): γ is measured from the
vertical and is positive when the foot is ahead of the CoM while hopping in +x. All
functions are vectorised: any argument may be an array, broadcast together.
"""

from __future__ import annotations

import numpy as np

__all__ = ["polar_to_cartesian", "cartesian_to_polar", "polar_rates"]


def polar_to_cartesian(l, gamma, dl, dgamma):
    """CoM position and velocity relative to the foot from leg length and angle.

    Parameters
    ----------
    l : array_like
        Leg length, m.
    gamma : array_like
        Leg angle from the vertical, rad.
    dl, dgamma : array_like
        Their rates, m/s and rad/s.

    Returns
    -------
    x, y, dx, dy : ndarray
        CoM position relative to the foot (m) and CoM velocity (m/s).
    """
    s, c = np.sin(gamma), np.cos(gamma)
    x = -l * s
    y = l * c
    dx = -dl * s - l * dgamma * c
    dy = dl * c - l * dgamma * s
    return x, y, dx, dy


def cartesian_to_polar(x, y, dx, dy):
    """Leg length, angle and their rates from the CoM position relative to the foot.

    Parameters
    ----------
    x, y : array_like
        CoM position relative to the foot, m (y > 0 above the foot).
    dx, dy : array_like
        CoM velocity, m/s.

    Returns
    -------
    l, gamma, dl, dgamma : ndarray
        Leg length (m), angle (rad), and rates (m/s, rad/s). Inverse of
        :func:`polar_to_cartesian` for l > 0 and |γ| < π.
    """
    l = np.hypot(x, y)
    gamma = np.arctan2(-x, y)
    dl, dgamma = polar_rates(l, gamma, dx, dy)
    return l, gamma, dl, dgamma


def polar_rates(l, gamma, dx, dy):
    """Leg rates from the CoM velocity, at a known leg length and angle.

    Parameters
    ----------
    l : array_like
        Leg length, m (> 0).
    gamma : array_like
        Leg angle from the vertical, rad.
    dx, dy : array_like
        CoM velocity, m/s.

    Returns
    -------
    dl, dgamma : ndarray
        l̇ = −ẋ sin γ + ẏ cos γ (m/s) and γ̇ = −(ẋ cos γ + ẏ sin γ)/l (rad/s): the
        velocity part of :func:`cartesian_to_polar`.
    """
    s, c = np.sin(gamma), np.cos(gamma)
    return -dx * s + dy * c, -(dx * c + dy * s) / l
