"""Foot placement (Raibert) and exact flight time.

One implementation, shared by the flight boundary conditions and the PD controller.
"""

from __future__ import annotations

import numpy as np

from .errors import ParameterError
from .params import HopperParams

__all__ = [
    "FOOT_PLACEMENT_GAIN",
    "foot_placement",
    "touchdown_angle",
    "target_angle",
    "MAX_PLACEMENT_FRACTION",
    "flight_time",
    "apex_vertical_speed",
]

FOOT_PLACEMENT_GAIN = 0.05  # s, k_ẋ of the paper's simulation code


def foot_placement(dx, dx_d, T_s, k_dx: float = FOOT_PLACEMENT_GAIN):
    """Raibert's forward foot placement x_f = ẋ·T_s/2 + k_ẋ(ẋ − ẋ_d).

    The paper writes t_f (the flight time) where the expected stance time T_s belongs:
    the neutral point is half the distance travelled *during stance*.

    Parameters
    ----------
    dx : array_like
        Current forward speed, m/s.
    dx_d : array_like
        Desired forward speed, m/s.
    T_s : array_like
        Expected stance duration, s.
    k_dx : float
        Speed-error gain, s.

    Returns
    -------
    ndarray
        Foot position ahead of the CoM at touchdown, m.
    """
    return np.asarray(dx) * T_s / 2 + k_dx * (np.asarray(dx) - dx_d)


def touchdown_angle(x_f, params: HopperParams):
    """Leg angle that puts the foot ``x_f`` ahead of the CoM with the leg at l0, rad.

    γ_d = asin(x_f / l0). The paper's atan(y/x_f) measures from the horizontal.

    Raises
    ------
    ParameterError
        If |x_f| ≥ l0 (the foot cannot reach).
    """
    x_f = np.asarray(x_f, dtype=float)
    if np.any(~np.isfinite(x_f)) or np.any(np.abs(x_f) >= params.l0):
        raise ParameterError("x_f", x_f, f"must be finite with |x_f| < l0 = {params.l0} m")
    return np.arcsin(x_f / params.l0)


MAX_PLACEMENT_FRACTION = 0.9  # |x_f| is clipped to this fraction of l0 by default


def target_angle(
    dx,
    dx_d,
    T_s,
    params: HopperParams,
    *,
    k_dx: float,
    max_fraction: float = MAX_PLACEMENT_FRACTION,
):
    """Touchdown angle from the forward speed: Raibert's placement, clipped, as an angle, rad.

    γ_d = asin(x_f / l0) with x_f = :func:`foot_placement` clipped to ±``max_fraction``·l0.

    Parameters
    ----------
    dx : float
        Current forward speed, m/s.
    dx_d : float
        Desired forward speed, m/s.
    T_s : float
        Expected stance duration, s.
    params : HopperParams
    k_dx : float
        Speed-error gain, s.
    max_fraction : float
        Largest |x_f| as a fraction of l0, in (0, 1); default
        :data:`MAX_PLACEMENT_FRACTION`.

    Returns
    -------
    float
    """
    x_f = float(foot_placement(dx, dx_d, T_s, k_dx))
    lim = max_fraction * params.l0
    return float(touchdown_angle(min(max(x_f, -lim), lim), params))


def flight_time(y_lo, dy_lo, y_td, params: HopperParams):
    """Exact ballistic time from liftoff height to the touchdown height on the way down, s.

    Parameters
    ----------
    y_lo : array_like
        CoM height at liftoff, m.
    dy_lo : array_like
        Vertical CoM speed at liftoff, m/s (positive up).
    y_td : array_like
        CoM height at touchdown, l0·cos γ_d, m.

    Raises
    ------
    ParameterError
        If the apex lies below the touchdown height.
    """
    disc = np.asarray(dy_lo) ** 2 + 2 * params.g * (np.asarray(y_lo) - y_td)
    if np.any(disc < 0) or np.any(~np.isfinite(disc)):
        raise ParameterError("dy_lo", dy_lo, "must carry the CoM above the touchdown height")
    return (np.asarray(dy_lo) + np.sqrt(disc)) / params.g


def apex_vertical_speed(apex, y, params: HopperParams):
    """Vertical speed at height ``y`` of a ballistic arc whose apex is ``apex``, m/s (≥ 0)."""
    h = np.asarray(apex) - np.asarray(y)
    if np.any(h < 0) or np.any(~np.isfinite(h)):
        raise ParameterError("apex", apex, f"must be at least the CoM height {y!r} m")
    return np.sqrt(2 * params.g * h)
