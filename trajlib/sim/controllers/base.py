"""The interface every controller implements, and what it observes.

The simulator calls, in this order:

1. :meth:`Controller.start` once, with the initial observation and the control step;
2. :meth:`Controller.command` at every control step, which returns ``(F_act, τ)``: the
   actuator leg force beyond spring and damper (N, stance only) and the hip torque (N·m);
3. :meth:`Controller.on_touchdown` / :meth:`Controller.on_liftoff` at each contact change,
   with the observation just after the reset. They return a dict of numbers (e.g. the
   target angle, the solve time) that the simulator stores with the event.

Controllers see an :class:`Observation`: the state with measurement noise, never the
plant's own state.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import NamedTuple

from ...model.placement import target_angle

__all__ = ["Observation", "Controller", "RaibertPlacement"]


class Observation(NamedTuple):
    """What the controller measures at one instant (noise included).

    Attributes
    ----------
    t : float
        Time, s.
    stance : bool
        Whether the foot is on the ground.
    x, y : float
        CoM position, m (y above the ground).
    dx, dy : float
        CoM velocity, m/s.
    l : float
        Leg length, m (l0 in flight).
    gamma : float
        Leg angle from the vertical, rad.
    dl : float
        Leg rate, m/s (0 in flight).
    dgamma : float
        Leg angular rate, rad/s.
    psi, dpsi : float
        Body angle (rad) and rate (rad/s).
    """

    t: float
    stance: bool
    x: float
    y: float
    dx: float
    dy: float
    l: float
    gamma: float
    dl: float
    dgamma: float
    psi: float
    dpsi: float


class RaibertPlacement:
    """The touchdown-angle choice the PD and BVP controllers share.

    Uses the controller's model ``p``, its ``gait``, the expected stance time ``T_s`` (s)
    and the speed gain ``k_dx`` (s).
    """

    def target_angle(self, dx: float) -> float:
        """Touchdown angle γ_d from the forward speed, rad (:func:`trajlib.target_angle`)."""
        return target_angle(dx, self.gait.dx, self.T_s, self.p, k_dx=self.k_dx)


class Controller(ABC):
    """Base class of the hopper controllers."""

    name = "controller"

    def start(self, obs: Observation, dt: float) -> dict:
        """Called once before the first step; ``dt`` is the control step, s."""
        self.dt = dt
        return self.on_liftoff(obs) if not obs.stance else self.on_touchdown(obs)

    @abstractmethod
    def on_touchdown(self, obs: Observation) -> dict:
        """The foot has just landed; returns numbers to store with the event."""

    @abstractmethod
    def on_liftoff(self, obs: Observation) -> dict:
        """The foot has just left the ground; returns numbers to store with the event."""

    @abstractmethod
    def command(self, obs: Observation) -> tuple[float, float]:
        """(F_act in N, τ in N·m) for the next control step."""

    def summary(self) -> dict:
        """Run totals of the controller (e.g. solve times), JSON-ready."""
        return {}
