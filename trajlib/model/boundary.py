"""Boundary conditions of the stance and flight problems, under named conventions.

Flat-output states are stacked as Y = [l, γ, l̇, γ̇, l̈, γ̈] (m, rad, m/s, rad/s, m/s²,
rad/s²).

Conventions (see docs/conventions.md):

``"consistent"`` (default)
    Touchdown: l = l0, (l̇, γ̇) from the real CoM velocity, and (l̈, γ̈) such that the leg
    force and hip torque are zero, so the total leg force is continuous. Liftoff: the
    desired gait (speed ẋ_d, apex height h_d) mapped to the liftoff state at the angle
    γ_lo = −γ_td, again with F = τ = 0.
``"paper"``
    Sec. III-B.2 of the paper, for reproduction only: l̈ = γ̇ = γ̈ = 0 at both ends,
    γ_lo = −γ_td, l̇_lo = −l̇_td. It puts a step of about m·g·cos γ into the leg force at
    both ends and discards the tangential touchdown velocity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .coords import polar_rates
from .errors import ConventionError, ParameterError
from .flatness import stance_accelerations
from .params import GaitTarget, HopperParams, check_finite
from .placement import apex_vertical_speed, foot_placement, touchdown_angle

__all__ = [
    "CONVENTIONS",
    "TouchdownState",
    "StanceBoundary",
    "flat_state_at_contact",
    "stance_boundary",
    "stance_boundary_arrays",
    "nominal_touchdown",
]

CONVENTIONS = ("consistent", "paper")


@dataclass(frozen=True)
class TouchdownState:
    """The state of the hopper at the instant the foot lands.

    Attributes
    ----------
    gamma : float
        Leg angle from the vertical, rad (positive: foot ahead when hopping in +x).
    dx : float
        Forward CoM speed, m/s.
    dy : float
        Vertical CoM speed, m/s (negative when falling).
    """

    gamma: float  # rad
    dx: float  # m/s
    dy: float  # m/s

    def __post_init__(self) -> None:
        g = check_finite("touchdown.gamma", self.gamma)
        if abs(g) >= np.pi / 2:
            raise ParameterError("touchdown.gamma", self.gamma, "must lie in (−π/2, π/2) rad")
        object.__setattr__(self, "gamma", g)
        object.__setattr__(self, "dx", check_finite("touchdown.dx", self.dx))
        dy = check_finite("touchdown.dy", self.dy)
        if dy >= 0:
            raise ParameterError("touchdown.dy", self.dy, "must be < 0 m/s (falling)")
        object.__setattr__(self, "dy", dy)


@dataclass(frozen=True)
class StanceBoundary:
    """Flat-output states at touchdown (``start``) and liftoff (``end``), each shape (6,)."""

    start: np.ndarray
    end: np.ndarray
    convention: str

    def __post_init__(self) -> None:
        for name in ("start", "end"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (6,):
                raise ParameterError(f"boundary.{name}", v.shape, "is expected to have shape (6,)")
            if not np.all(np.isfinite(v)):
                raise ParameterError(f"boundary.{name}", v, "must be finite")
            v.setflags(write=False)
            object.__setattr__(self, name, v)


def flat_state_at_contact(gamma, dx, dy, params: HopperParams):
    """Flat state with l = l0 from a CoM velocity, with F = τ = 0.

    Vectorised: ``gamma``, ``dx`` and ``dy`` broadcast together.

    Returns
    -------
    ndarray, shape (6, ...)
        [l0, γ, l̇, γ̇, l̈, γ̈] with l̇ = −ẋ sin γ + ẏ cos γ, l γ̇ = −(ẋ cos γ + ẏ sin γ), and
        the accelerations of the unforced stance dynamics.
    """
    gamma = np.asarray(gamma, dtype=float)
    out = np.empty((6,) + np.broadcast_shapes(gamma.shape, np.shape(dx), np.shape(dy)))
    out[0], out[1] = params.l0, gamma
    out[2], out[3] = polar_rates(out[0], out[1], dx, dy)
    out[4], out[5] = stance_accelerations(out[0], out[1], out[2], out[3], 0.0, 0.0, params)
    return out


def stance_boundary(
    touchdown: TouchdownState,
    params: HopperParams,
    gait: GaitTarget | None = None,
    convention: str = "consistent",
) -> StanceBoundary:
    """Boundary conditions of one stance phase.

    Parameters
    ----------
    touchdown : TouchdownState
        Measured (or planned) state at touchdown.
    params : HopperParams
    gait : GaitTarget, optional
        Liftoff target for the ``"consistent"`` convention; default ``GaitTarget()``.
    convention : {"consistent", "paper"}

    Raises
    ------
    ConventionError
        For an unknown convention.
    """
    gait = gait or GaitTarget()
    start, end = stance_boundary_arrays(
        touchdown.gamma, touchdown.dx, touchdown.dy, params, gait.dx, gait.apex, convention
    )
    return StanceBoundary(start, end, convention)


def stance_boundary_arrays(
    gamma,
    dx,
    dy,
    params: HopperParams,
    gait_dx,
    gait_apex,
    convention: str = "consistent",
    liftoff_shift=0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised :func:`stance_boundary`: touchdown and liftoff flat states of m stances.

    Parameters
    ----------
    gamma, dx, dy : array_like, broadcast to shape (m,) or scalars
        Touchdown leg angle (rad) and CoM velocity (m/s, ``dy`` < 0).
    params : HopperParams
    gait_dx, gait_apex : array_like
        Liftoff target speed (m/s) and apex height (m).
    convention : {"consistent", "paper"}
    liftoff_shift : array_like
        δ in the liftoff angle γ_lo = −γ_td + δ, rad (0: the mirror liftoff).

    Returns
    -------
    start, end : ndarray, shape (6,) + broadcast shape
        [l, γ, l̇, γ̇, l̈, γ̈] at touchdown and at liftoff. Inputs are not validated here
        (see :class:`TouchdownState`).
    """
    if convention not in CONVENTIONS:
        raise ConventionError("convention", convention, f"must be one of {CONVENTIONS}")
    gamma, shift = np.asarray(gamma, dtype=float), np.asarray(liftoff_shift, dtype=float)
    gamma_lo = shift - gamma
    if convention == "paper":
        # every argument broadcasts, as in the consistent branch (gait_dx is unused here)
        shape = np.broadcast_shapes(gamma_lo.shape, np.shape(dx), np.shape(dy), np.shape(gait_dx))
        dl = flat_state_at_contact(gamma, dx, dy, params)[2]
        start, end = np.zeros((6, *shape)), np.zeros((6, *shape))
        start[0], start[1], start[2] = params.l0, gamma, dl
        end[0], end[1], end[2] = params.l0, gamma_lo, -dl
        return start, end
    dy_lo = apex_vertical_speed(gait_apex, params.l0 * np.cos(gamma_lo), params)
    # Both contacts in one call: the same map at touchdown and at liftoff.
    shape = np.broadcast_shapes(
        gamma.shape, np.shape(dx), np.shape(dy), np.shape(gait_dx), dy_lo.shape
    )

    pairs = np.empty((3, 2, *shape))  # (γ, ẋ, ẏ) × (touchdown, liftoff)
    pairs[0, 0], pairs[0, 1], pairs[1, 0], pairs[1, 1] = gamma, gamma_lo, dx, gait_dx
    pairs[2, 0], pairs[2, 1] = dy, dy_lo
    both = flat_state_at_contact(pairs[0], pairs[1], pairs[2], params)
    return both[:, 0], both[:, 1]


def nominal_touchdown(params: HopperParams, gait: GaitTarget | None = None) -> TouchdownState:
    """Touchdown state of the steady gait: speed ẋ_d, apex h_d, foot at ẋ_d·T_s/2.

    T_s is the spring half-period π√(m/k). At the defaults: γ = 0.089 rad,
    ẏ = −2.43 m/s.
    """
    gait = gait or GaitTarget()
    x_f = foot_placement(gait.dx, gait.dx, params.stance_half_period)
    gamma = float(touchdown_angle(x_f, params))
    dy = -float(apex_vertical_speed(gait.apex, params.l0 * np.cos(gamma), params))
    return TouchdownState(gamma=gamma, dx=gait.dx, dy=dy)
