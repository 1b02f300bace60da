"""Closed forms and default time costs of the stance problem.

The min-jerk quintic and its cost in closed form, the free-time optimum at ρ_u = 0,
the passive stance time and the default ρ_t. Nothing here solves a BVP.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.integrate import solve_ivp

from ..model.boundary import StanceBoundary, nominal_touchdown, stance_boundary
from ..model.errors import IllPosedProblemError
from ..model.params import GaitTarget, HopperParams, StanceCost, check_positive
from .quintic import quintic_coefficients, quintic_eval, quintic_jerk_cost
from .trajectory import SampledBackend, Trajectory, integrate_attitude

__all__ = [
    "CLOSED_FORM_NODES",
    "min_jerk_cost",
    "jerk_cost_polynomial",
    "optimal_free_time",
    "passive_stance_time",
    "default_rho_t",
    "nominal_stance_time",
    "closed_form_stance",
]

_PASSIVE_HORIZON = 5  # half-periods searched for the passive leg to re-extend
_EVENT_ARM_TIME = 1e-6  # s: the leg starts at l0, so the re-extension event arms after this
_FD_STEP = 1e-6  # relative step of the central difference −dJ*/dT
CLOSED_FORM_NODES = 21  # nodes used to tabulate ψ for closed-form trajectories


def _quintic_coefs(boundary: StanceBoundary, T: float) -> np.ndarray:
    """Coefficients (6, 2) of the min-jerk quintic of [l, γ]."""
    start = boundary.start.reshape(3, 2)
    end = boundary.end.reshape(3, 2)
    return quintic_coefficients(start, end, T)


def min_jerk_cost(boundary: StanceBoundary, T, weights) -> np.ndarray:
    """J*(T) = Σ W_i ∫ y⃛_i² dt of the closed form (ρ_u = 0), m²/s⁵; vectorised over T."""
    T = np.asarray(T, dtype=float)
    c = _quintic_coefs(boundary, T[..., None] if T.ndim else T)
    per = quintic_jerk_cost(c, T[..., None] if T.ndim else T)
    return per @ np.asarray(weights)


def jerk_cost_polynomial(boundary: StanceBoundary, weights) -> np.ndarray:
    """Coefficients p_0..p_4 (ascending) with J*(T) = (Σ_i p_i T^i) / T⁵, for ρ_u = 0.

    In normalised time the quintic's coefficients are quadratic in T (velocities scale by
    T, accelerations by T²), so T⁵·J* is an exact quartic in T.
    """
    total = np.zeros(5)
    start, end = boundary.start.reshape(3, 2), boundary.end.reshape(3, 2)
    for i, w in enumerate(np.asarray(weights, dtype=float)):
        (p0, v0, a0), (p1, v1, a1) = start[:, i], end[:, i]
        d = p1 - p0
        c3 = np.array([10 * d, -6 * v0 - 4 * v1, -(3 * a0 - a1) / 2])
        c4 = np.array([-15 * d, 8 * v0 + 7 * v1, (3 * a0 - 2 * a1) / 2])
        c5 = np.array([6 * d, -3 * (v0 + v1), -(a0 - a1) / 2])
        A, B, C = 6 * c3, 24 * c4, 60 * c5

        def mul(x, y):
            out = np.zeros(5)
            prod = np.convolve(x, y)  # ascending coefficients, no trimming
            out[: prod.size] = prod
            return out

        integral = (
            mul(A, A) + mul(A, B) + (mul(B, B) + 2 * mul(A, C)) / 3 + mul(B, C) / 2 + mul(C, C) / 5
        )
        total += w * integral
    return total


def optimal_free_time(boundary: StanceBoundary, rho_t: float, weights) -> float:
    """T* of the pure min-jerk free-time problem, s: the minimiser of J*(T) + ρ_t·T.

    With T⁵J* = Σ p_i T^i (:func:`jerk_cost_polynomial`), stationarity −dJ*/dT = ρ_t is
    the sextic ρ_t T⁶ + Σ (i − 5) p_i T^i = 0; T* is its positive real root of least total
    cost.

    Raises
    ------
    IllPosedProblemError
        If no positive stationary point exists.
    """
    rho_t = check_positive("rho_t", rho_t)
    p = jerk_cost_polynomial(boundary, weights)
    q = np.zeros(7)
    q[:5] = (np.arange(5) - 5) * p
    q[6] = rho_t
    roots = np.polynomial.polynomial.polyroots(q)
    real = roots.real[(np.abs(roots.imag) <= 1e-9 * np.abs(roots)) & (roots.real > 0)]
    if real.size == 0:
        raise IllPosedProblemError("cost.rho_t", rho_t, "admits no finite stationary stance time")
    total = np.polynomial.polynomial.polyval(real, p) / real**5 + rho_t * real
    return float(real[np.argmin(total)])


def passive_stance_time(boundary: StanceBoundary, params: HopperParams) -> float:
    """Duration of an unactuated stance (spring and damper only) from the touchdown state, s.

    Integrates the stance EOM with F = k(l0 − l) − c l̇ and τ = 0 until the leg is back at
    l0. It gives T_nom, the nominal stance time behind the default ρ_t (the free-time
    seed comes from :func:`optimal_free_time`). Falls back to π√(m/k) if the leg never
    re-extends within 5 half-periods.
    """
    from ..model.dynamics import stance_rhs  # local: dynamics imports nothing from here

    y0 = boundary.start[:4]
    T_half = params.stance_half_period

    def leg_back(t, x):
        return x[0] - params.l0 if t > _EVENT_ARM_TIME else -1.0

    leg_back.terminal, leg_back.direction = True, 1

    sol = solve_ivp(
        lambda t, x: stance_rhs(x, np.zeros(2), params),
        (0.0, _PASSIVE_HORIZON * T_half),
        y0,
        events=leg_back,
        rtol=1e-9,
        atol=1e-12,
    )
    if sol.t_events[0].size:
        return float(sol.t_events[0][0])
    return T_half


@lru_cache(maxsize=64)
def _nominal(params: HopperParams, gait: GaitTarget) -> tuple[StanceBoundary, float]:
    b = stance_boundary(nominal_touchdown(params, gait), params, gait)
    return b, passive_stance_time(b, params)


def default_rho_t(
    params: HopperParams, cost: StanceCost | None = None, gait: GaitTarget | None = None
) -> float:
    """Default time cost ρ_t = −dJ*/dT of the nominal min-jerk stance at T_nom, m²/s⁶.

    T_nom is the passive-spring stance time of the nominal hop (0.2638 s at the defaults),
    so a pure min-jerk free-time solve of the nominal hop lands on T* = T_nom: 3.40e5 at
    the defaults. It depends on the parameters, the cost's jerk weights and the default
    gait only (not on ρ_u or ρ_t), so that every problem of a library shares one cost.
    """
    W = (cost or StanceCost()).jerk_weights(params)
    return _default_rho_t(params, tuple(W), gait or GaitTarget())


@lru_cache(maxsize=64)
def _default_rho_t(params: HopperParams, W: tuple[float, float], gait: GaitTarget) -> float:
    b, T_nom = _nominal(params, gait)
    h = _FD_STEP * T_nom
    return float(-(min_jerk_cost(b, T_nom + h, W) - min_jerk_cost(b, T_nom - h, W)) / (2 * h))


def nominal_stance_time(params: HopperParams, gait: GaitTarget | None = None) -> float:
    """T_nom, the passive stance time of the nominal hop, s."""
    return _nominal(params, gait or GaitTarget())[1]


def closed_form_stance(
    boundary: StanceBoundary, T: float, params: HopperParams, dpsi0: float = 0.0, psi0: float = 0.0
) -> Trajectory:
    """The exact ρ_u = 0, fixed-T stance optimum as a :class:`Trajectory`.

    The flat outputs are exact (a quintic Hermite reproduces a quintic); ψ is tabulated
    on :data:`CLOSED_FORM_NODES` nodes by Gauss–Legendre double integration.
    """
    T = check_positive("T", T)
    coef = _quintic_coefs(boundary, T)
    s = np.linspace(0.0, 1.0, CLOSED_FORM_NODES)
    flat_s = quintic_eval(coef[..., None], s, order=3).transpose(1, 0, 2)  # (2, 4, n)

    def flat(x):
        return quintic_eval(coef[..., None], np.atleast_1d(x), order=3).transpose(1, 0, 2)

    psi = integrate_attitude(flat, s, T, "stance", params, dpsi0)
    return Trajectory(SampledBackend(s, flat_s[:, :3], psi), T, params, "stance", psi0)
