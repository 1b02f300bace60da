"""Equations of motion of the hopper, as pure vectorised functions.

States have time (or any batch) on the trailing axis.

Stance (foot pinned, massless leg, mass at the hip; paper Sec. III-A.2)::

    x = [l, γ, l̇, γ̇]
    l̈ = l γ̇² − g cos γ + u1,        u1 = F/m
    γ̈ = (g sin γ − 2 l̇ γ̇)/l + u2/l², u2 = τ/m

with the leg force F = k(l0 − l) − c l̇ + F_act (spring, damper, actuator).

Flight (ballistic CoM, leg held at l0, leg inertia J_leg about the hip)::

    x = [x_cm, y_cm, ẋ, ẏ, γ, γ̇, ψ, ψ̇]
    ẍ = 0, ÿ = −g, J_leg γ̈ = τ, I_b ψ̈ = −τ
"""

from __future__ import annotations

import numpy as np

from .flatness import stance_accelerations
from .params import HopperParams

__all__ = ["stance_rhs", "flight_rhs", "passive_leg_force"]


def passive_leg_force(l, dl, params: HopperParams):
    """Spring and damper force along the leg, k(l0 − l) − c l̇, N (positive extends)."""
    return params.k * (params.l0 - l) - params.c * dl


def stance_rhs(x, u, params: HopperParams):
    """Time derivative of the stance state.

    Parameters
    ----------
    x : array_like, shape (4, ...)
        [l, γ, l̇, γ̇] in m, rad, m/s, rad/s.
    u : array_like, shape (2, ...)
        [F_act, τ]: actuator leg force beyond spring and damper (N) and hip torque (N·m).
    params : HopperParams

    Returns
    -------
    ndarray, shape (4, ...)
    """
    l, gam, dl, dgam = x
    u1 = (passive_leg_force(l, dl, params) + u[0]) / params.m
    u2 = u[1] / params.m
    ddl, ddgam = stance_accelerations(l, gam, dl, dgam, u1, u2, params)
    return np.stack(np.broadcast_arrays(dl, dgam, ddl, ddgam))


def flight_rhs(x, tau, params: HopperParams):
    """Time derivative of the flight state.

    Parameters
    ----------
    x : array_like, shape (8, ...)
        [x_cm, y_cm, ẋ, ẏ, γ, γ̇, ψ, ψ̇] in m, m, m/s, m/s, rad, rad/s, rad, rad/s.
    tau : array_like
        Hip torque on the leg, N·m (the body feels −τ).
    params : HopperParams
    """
    x = np.asarray(x, dtype=float)
    tau = np.asarray(tau, dtype=float)
    zero = np.zeros_like(x[0])
    return np.stack(
        np.broadcast_arrays(
            x[2], x[3], zero, zero - params.g, x[5], tau / params.J_leg, x[7], -tau / params.I_b
        )
    )
