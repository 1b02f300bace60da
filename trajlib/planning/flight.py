"""Flight-phase planning: the paper's 6-ODE minimum-jerk problem and its exact closed form.

In flight the leg is held at l0 and only γ is planned (paper Sec. III-B: v1 = w1 = 0).
The duration is fixed by projectile motion, so the problem is linear-quadratic and its
optimum is one quintic in γ. :func:`plan_flight` uses the closed form; the Hamiltonian BVP
:func:`solve_flight_bvp` exists to test it.

Boundary conditions (``"consistent"``): from the liftoff angle and rate, with γ̈ = 0 so the
hip torque τ = J_leg γ̈ is continuous with the stance plan's τ = 0, to the touchdown angle
γ_d, arriving with the rate γ̇ that the touchdown CoM velocity implies (so touchdown
needs no impulsive change of leg rate) and γ̈ = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_bvp

from ..model.boundary import TouchdownState, flat_state_at_contact
from ..model.errors import ParameterError
from ..model.params import HopperParams, check_finite
from ..model.placement import flight_time
from .quintic import quintic_coefficients, quintic_costates, quintic_eval
from .trajectory import SampledBackend, Trajectory, integrate_attitude

__all__ = ["LiftoffState", "FlightPlan", "plan_flight", "flight_quintic", "solve_flight_bvp"]

_FLIGHT_NODES = 21  # tabulation nodes of ψ for the flight trajectory


@dataclass(frozen=True)
class LiftoffState:
    """State at the instant the foot leaves the ground (leg at l0).

    Attributes
    ----------
    gamma : float
        Leg angle, rad.
    dgamma : float
        Leg angular rate, rad/s.
    dx, dy : float
        CoM velocity, m/s (dy > 0 rising).
    ddgamma : float
        Leg angular acceleration at the start of the flight plan, rad/s² (0 keeps τ = 0).
    y : float or None
        CoM height above the ground at the start of the plan, m. ``None`` means the
        liftoff height l0·cos γ; give it to plan from a later instant (e.g. the apex).
    """

    gamma: float
    dgamma: float
    dx: float
    dy: float
    ddgamma: float = 0.0
    y: float | None = None

    def __post_init__(self) -> None:
        for name in ("gamma", "dgamma", "dx", "dy", "ddgamma"):
            object.__setattr__(self, name, check_finite(f"liftoff.{name}", getattr(self, name)))
        if self.y is not None:
            object.__setattr__(self, "y", check_finite("liftoff.y", self.y))


@dataclass(frozen=True)
class FlightPlan:
    """A planned flight: the leg-angle trajectory, its duration and the predicted touchdown."""

    trajectory: Trajectory
    duration: float  # s
    touchdown: TouchdownState
    dgamma_td: float  # rad/s, leg rate that the touchdown velocity implies


def flight_quintic(gamma0, dgamma0, ddgamma0, gamma1, dgamma1, ddgamma1, T):
    """Coefficients (6, ...) of the min-jerk γ(s) in flight; vectorised."""
    return quintic_coefficients([gamma0, dgamma0, ddgamma0], [gamma1, dgamma1, ddgamma1], T)


def plan_flight(
    liftoff: LiftoffState,
    gamma_d: float,
    params: HopperParams,
    psi0: float = 0.0,
    dpsi0: float = 0.0,
) -> FlightPlan:
    """Plan the flight from liftoff to a touchdown at leg angle ``gamma_d``, in closed form.

    Parameters
    ----------
    liftoff : LiftoffState
    gamma_d : float
        Desired touchdown leg angle, rad (e.g. from :func:`trajlib.touchdown_angle`).
    params : HopperParams
    psi0, dpsi0 : float
        Body angle (rad) and rate (rad/s) at liftoff.

    Raises
    ------
    ParameterError
        If the apex would not clear the touchdown height.
    """
    gamma_d = check_finite("gamma_d", gamma_d)
    if abs(gamma_d) >= np.pi / 2:
        raise ParameterError("gamma_d", gamma_d, "must lie in (−π/2, π/2) rad")
    y_lo = params.l0 * np.cos(liftoff.gamma) if liftoff.y is None else liftoff.y
    y_td = params.l0 * np.cos(gamma_d)
    T = float(flight_time(y_lo, liftoff.dy, y_td, params))
    dy_td = liftoff.dy - params.g * T
    dgamma_td = float(flat_state_at_contact(gamma_d, liftoff.dx, dy_td, params)[3])
    coef = flight_quintic(
        liftoff.gamma, liftoff.dgamma, liftoff.ddgamma, gamma_d, dgamma_td, 0.0, T
    )

    def flat(s):
        s = np.atleast_1d(s)
        g = quintic_eval(coef[:, None], s, order=3)
        l = np.zeros_like(g)
        l[0] = params.l0
        return np.stack([l, g])

    s = np.linspace(0.0, 1.0, _FLIGHT_NODES)
    psi = integrate_attitude(flat, s, T, "flight", params, dpsi0)
    traj = Trajectory(SampledBackend(s, flat(s)[:, :3], psi), T, params, "flight", psi0)
    td = TouchdownState(gamma=gamma_d, dx=liftoff.dx, dy=dy_td)
    return FlightPlan(traj, T, td, dgamma_td)


def solve_flight_bvp(start, end, T: float, tol: float = 1e-8, max_nodes: int = 5000):
    """The paper's 6-ODE flight BVP for γ at fixed T, by solve_bvp.

    States [γ, γ̇, γ̈, P_pos, P_vel, P_acc] with w = −P_acc/2 (W = 1: the weight does not
    change the optimum of a single output).

    Parameters
    ----------
    start, end : array_like, shape (3,)
        [γ, γ̇, γ̈] at t = 0 and t = T.
    T : float
        Duration, s.

    Returns
    -------
    scipy.optimize.OptimizeResult
        solve_bvp's result, in normalised time s = t/T.
    """
    start = np.asarray(start, dtype=float)
    end = np.asarray(end, dtype=float)

    def fun(s, Z):
        return T * np.vstack([Z[1], Z[2], -0.5 * Z[5], np.zeros_like(Z[0]), -Z[3], -Z[4]])

    def bc(Za, Zb):
        return np.concatenate([Za[:3] - start, Zb[:3] - end])

    A = np.zeros((6, 6))
    A[0, 1] = A[1, 2] = 1.0
    A[2, 5] = -0.5
    A[4, 3] = A[5, 4] = -1.0

    def fun_jac(s, Z):
        return np.repeat((T * A)[:, :, None], Z.shape[1], axis=2)

    coef = quintic_coefficients(start, end, T)
    s = np.linspace(0.0, 1.0, 9)
    d = quintic_eval(coef[:, None], s, order=3)
    Z0 = np.concatenate(
        [d[:3] / T ** np.arange(3)[:, None], quintic_costates(coef[:, None], T, 1.0)(s)]
    )
    return solve_bvp(fun, bc, s, Z0, fun_jac=fun_jac, tol=tol, max_nodes=max_nodes)
