"""Flatness maps of the stance and flight phases, and the actuator-effort term.

The flat outputs are y1 = l (leg length, m) and y2 = γ (leg angle, rad). Everything is
written for stacked arrays ``Y`` of shape (6, ...) holding

    Y = [l, γ, l̇, γ̇, l̈, γ̈]

with any trailing shape (usually time). Inputs per unit mass (paper Sec. III-A.2):

    u1 = l̈ − l γ̇² + g cos γ                       (F = m u1, N)
    u2 = l² γ̈ + 2 l l̇ γ̇ − g l sin γ               (τ = m u2, N·m)

The body angle is the Liouvillian part: I_b ψ̈ = −τ (the paper writes +τ; the hip
torque acts on leg and body with opposite signs).
"""

from __future__ import annotations

import numpy as np

from .params import HopperParams

__all__ = [
    "stance_inputs",
    "actuator_force",
    "ground_reaction",
    "effort",
    "effort_gradient",
    "effort_hessian",
    "stance_accelerations",
    "u2_gradient",
    "u2_hessian",
    "phase_inputs",
    "phase_input_rate",
]


def stance_inputs(Y, params: HopperParams):
    """Inputs per unit mass in stance from the flat outputs.

    Parameters
    ----------
    Y : array_like, shape (6, ...)
        [l, γ, l̇, γ̇, l̈, γ̈] in m, rad, m/s, rad/s, m/s², rad/s².
    params : HopperParams

    Returns
    -------
    u1 : ndarray
        Leg force per unit mass F/m, m/s².
    u2 : ndarray
        Hip torque per unit mass τ/m, m²/s².
    """
    l, gam, dl, dgam, ddl, ddgam = Y
    g = params.g
    u1 = ddl - l * dgam**2 + g * np.cos(gam)
    u2 = l**2 * ddgam + 2 * l * dl * dgam - g * l * np.sin(gam)
    return u1, u2


def stance_accelerations(l, gamma, dl, dgamma, u1, u2, params: HopperParams):
    """Forward stance dynamics: (l̈, γ̈) from state and inputs per unit mass.

    The inverse of :func:`stance_inputs`; used for forward integration and for the
    accelerations that make F = τ = 0 at a phase change.

    Returns
    -------
    ddl : ndarray
        m/s².
    ddgamma : ndarray
        rad/s².
    """
    g = params.g
    ddl = l * dgamma**2 - g * np.cos(gamma) + u1
    ddgamma = (g * np.sin(gamma) - 2 * dl * dgamma) / l + u2 / l**2
    return ddl, ddgamma


def actuator_force(Y, params: HopperParams, u1=None):
    """Leg force beyond the passive spring and damper, N.

    F_act = F − k (l0 − l) + c l̇, where the passive leg pushes with k (l0 − l) − c l̇.
    ``u1`` (the leg force per unit mass, m/s²) may be passed when already known.
    """
    if u1 is None:
        u1, _ = stance_inputs(Y, params)
    l, dl = Y[0], Y[2]
    return params.m * u1 - params.k * (params.l0 - l) + params.c * dl


def ground_reaction(Y, params: HopperParams, u=None):
    """Ground reaction force on the foot, N.

    With e_l = (−sin γ, cos γ) pointing from the foot to the CoM and e_γ = ∂e_l/∂γ, the
    massless leg passes F e_l + (τ/l) e_γ to the ground.

    ``u = (u1, u2)``, the inputs per unit mass, may be passed when already known.

    Returns
    -------
    normal : ndarray
        Vertical (normal) component, positive pushing up, N.
    tangential : ndarray
        Horizontal component, N (positive in +x).
    """
    u1, u2 = stance_inputs(Y, params) if u is None else u
    l, gam = Y[0], Y[1]
    s, c = np.sin(gam), np.cos(gam)
    F = params.m * u1
    Ft = params.m * u2 / l  # force perpendicular to the leg
    normal = F * c - Ft * s
    tangential = -F * s - Ft * c
    return normal, tangential


# --- actuator effort e(y) per unit mass and its derivatives -------------------------
# a1 = u1 − (k/m)(l0 − l) + (c/m) l̇   actuator force per mass, m/s²
# a2 = u2 / l0                          hip torque per mass, scaled by l0, m/s²
# e  = a1² + a2²                        m²/s⁴


def _effort_terms(Y, params: HopperParams):
    u1, u2 = stance_inputs(Y, params)
    return actuator_force(Y, params, u1) / params.m, u2 / params.l0


def effort(Y, params: HopperParams):
    """Squared actuator effort per unit mass e = a1² + a2², m²/s⁴.

    a1 is the actuator's leg force per unit mass (beyond spring and damper), a2 the hip
    torque per unit mass divided by l0.
    """
    a1, a2 = _effort_terms(Y, params)
    return a1**2 + a2**2


def _a1_gradient(Y, params: HopperParams):
    l, gam, dgam = Y[0], Y[1], Y[3]
    one = np.ones_like(l)
    zero = np.zeros_like(l)
    return np.stack(
        [
            -(dgam**2) + params.k / params.m * one,
            -params.g * np.sin(gam),
            params.c / params.m * one,
            -2 * l * dgam,
            one,
            zero,
        ]
    )


def u2_gradient(Y, params: HopperParams):
    """∂u2/∂Y, shape (6, ...), in the units of u2 per unit of each component."""
    l, gam, dl, dgam, _, ddgam = Y
    g = params.g
    return np.stack(
        [
            2 * l * ddgam + 2 * dl * dgam - g * np.sin(gam),
            -g * l * np.cos(gam),
            2 * l * dgam,
            2 * l * dl,
            np.zeros_like(l),
            l**2,
        ]
    )


def u2_hessian(Y, params: HopperParams):
    """∂²u2/∂Y², shape (6, 6, ...)."""
    l, gam, dl, dgam, _, ddgam = Y
    g = params.g
    H = np.zeros((6, 6) + np.shape(l))
    H[0, 0] = 2 * ddgam
    H[0, 1] = H[1, 0] = -g * np.cos(gam)
    H[0, 2] = H[2, 0] = 2 * dgam
    H[0, 3] = H[3, 0] = 2 * dl
    H[0, 5] = H[5, 0] = 2 * l
    H[1, 1] = g * l * np.sin(gam)
    H[2, 3] = H[3, 2] = 2 * l
    return H


def effort_gradient(Y, params: HopperParams):
    """∇_Y e, shape (6, ...). e depends on Ÿ, and through the damper on l̇."""
    a1, a2 = _effort_terms(Y, params)
    return 2 * a1 * _a1_gradient(Y, params) + 2 * a2 * u2_gradient(Y, params) / params.l0


def effort_hessian(Y, params: HopperParams):
    """∇²_Y e, shape (6, 6, ...)."""
    a1, a2 = _effort_terms(Y, params)
    l, gam, dgam = Y[0], Y[1], Y[3]
    ga1 = _a1_gradient(Y, params)
    ga2 = u2_gradient(Y, params) / params.l0
    H1 = np.zeros((6, 6) + np.shape(l))
    H1[0, 3] = H1[3, 0] = -2 * dgam
    H1[1, 1] = -params.g * np.cos(gam)
    H1[3, 3] = -2 * l
    H2 = u2_hessian(Y, params) / params.l0
    outer = np.einsum("i...,j...->ij...", ga1, ga1) + np.einsum("i...,j...->ij...", ga2, ga2)
    return 2 * (outer + a1 * H1 + a2 * H2)


def phase_input_rate(phase: str, Y, jerk, params: HopperParams):
    """Time derivative of u2, m²/s³, from the flat state and the jerk of γ.

    Stance: u̇2 = l²γ⃛ + 4 l l̇ γ̈ + 2 (l̇² + l l̈) γ̇ − g (l̇ sin γ + l γ̇ cos γ).
    Flight: u̇2 = J_leg γ⃛ / m. Gives the body's ψ⃛ = −(m/I_b)·u̇2.
    """
    if phase == "flight":
        return params.J_leg * np.asarray(jerk[1], dtype=float) / params.m
    l, gam, dl, dgam, ddl, ddgam = Y
    return (
        l**2 * jerk[1]
        + 4 * l * dl * ddgam
        + 2 * (dl**2 + l * ddl) * dgam
        - params.g * (dl * np.sin(gam) + l * dgam * np.cos(gam))
    )


def phase_inputs(phase: str, Y, params: HopperParams):
    """Inputs per unit mass (u1, u2) in either phase.

    In stance see :func:`stance_inputs`. In flight the leg is held at l0 (u1 = 0) and the
    hip torque swings the leg: τ = J_leg γ̈, so u2 = J_leg γ̈ / m. In both phases the body
    obeys I_b ψ̈ = −τ = −m u2.
    """
    if phase == "stance":
        return stance_inputs(Y, params)
    if phase == "flight":
        ddgam = np.asarray(Y[5], dtype=float)
        return np.zeros_like(ddgam), params.J_leg * ddgam / params.m
    raise ValueError(f"`phase` must be 'stance' or 'flight', but got {phase!r}.")
