"""Raibert's three-part PD hopping controller (paper Sec. II-C), the baseline.

- **Forward speed** by foot placement: at liftoff (or at the start in flight) the foot
  target x_f = ẋ T_s/2 + k_ẋ(ẋ − ẋ_d) of :func:`trajlib.model.placement.foot_placement` gives the
  touchdown angle γ_d = asin(x_f/l0) (γ is absolute here, so the paper's "ψ −" is absent).
- **Leg angle in flight**: τ = −k_p,f (γ − γ_d) − k_v,f γ̇.
- **Body attitude in stance**: τ = +k_p,s (ψ − ψ_d) + k_v,s ψ̇. The sign is the paper's
  with I_b ψ̈ = −τ (the hip torque turns the body opposite to the leg).
- **Hop height by thrust**: passive spring in compression; at the bottom (first l̇ ≥ 0) a
  constant actuator force F_thr = (E_d − E_b)/(l0 − l_b) + c v̄ until liftoff, where
  E_d = m g h_d + ½ m ẋ_d² is the energy of the desired apex, E_b the measured energy at
  the bottom (spring included), and c v̄ with v̄ = (2/π) ω (l0 − l_b), ω = √(k/m), is the
  damper's mean force over the extension.

The paper's code uses k_p,f = 5, k_v,f = 1.5, k_p,s = 5, k_v,s = 1 and k_ẋ = 0.05 s; with
this plant those gains fall within 2–3 hops (the leg reaches only ~85 % of γ_d in flight,
and the SLIP's liftoff speed changes by ~20 m/s per rad of touchdown-angle error, so
k_ẋ = 0.05 s over-corrects). The defaults here were hand-tuned for 50 stable hops
(docs/simulator.md); :data:`PAPER_GAINS` keeps the paper's values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ...model.params import GaitTarget, HopperParams, check_finite, check_positive
from .base import Controller, Observation, RaibertPlacement

__all__ = ["PDGains", "PDController", "PAPER_GAINS"]


@dataclass(frozen=True)
class PDGains:
    """Gains of the Raibert PD controller.

    Attributes
    ----------
    kp_flight : float
        Leg-angle stiffness in flight, N·m/rad.
    kv_flight : float
        Leg-angle damping in flight, N·m·s/rad.
    kp_stance : float
        Body-attitude stiffness in stance, N·m/rad.
    kv_stance : float
        Body-attitude damping in stance, N·m·s/rad.
    k_dx : float
        Foot-placement speed gain, s.
    T_s : float or None
        Expected stance time in the foot placement, s. ``None`` (default) uses the
        duration of the previous stance, as Raibert does, starting from π√(m/k).
    psi_d : float
        Desired body angle, rad.
    """

    kp_flight: float = 20.0  # N·m/rad
    kv_flight: float = 2.8  # N·m·s/rad
    kp_stance: float = 1.0  # N·m/rad
    kv_stance: float = 1.0  # N·m·s/rad
    k_dx: float = 0.02  # s
    T_s: float | None = None  # s
    psi_d: float = 0.0  # rad

    def __post_init__(self) -> None:
        for name in ("kp_flight", "kv_flight", "kp_stance", "kv_stance", "k_dx"):
            object.__setattr__(
                self, name, check_positive(f"gains.{name}", getattr(self, name), allow_zero=True)
            )
        if self.T_s is not None:
            object.__setattr__(self, "T_s", check_positive("gains.T_s", self.T_s))
        object.__setattr__(self, "psi_d", check_finite("gains.psi_d", self.psi_d))


PAPER_GAINS = PDGains(
    kp_flight=5.0, kv_flight=1.5, kp_stance=5.0, kv_stance=1.0, k_dx=0.05, T_s=None
)


class PDController(RaibertPlacement, Controller):
    """The Raibert PD baseline.

    Parameters
    ----------
    params : HopperParams
        The controller's model of the hopper.
    gait : GaitTarget
        Desired apex height and forward speed.
    gains : PDGains
    """

    name = "pd"

    def __init__(
        self,
        params: HopperParams | None = None,
        gait: GaitTarget | None = None,
        gains: PDGains | None = None,
    ):
        self.p = params or HopperParams()
        self.gait = gait or GaitTarget()
        self.gains = gains or PDGains()
        self.T_s = self.gains.T_s or self.p.stance_half_period
        self.k_dx = self.gains.k_dx
        self.gamma_d = 0.0
        self.thrust: float | None = None
        self.t_touchdown: float | None = None

    def on_liftoff(self, obs: Observation) -> dict:
        if self.gains.T_s is None and self.t_touchdown is not None:
            self.T_s = obs.t - self.t_touchdown
        self.gamma_d = self.target_angle(obs.dx)
        return {"gamma_d": self.gamma_d, "T_s": self.T_s}

    def on_touchdown(self, obs: Observation) -> dict:
        self.thrust = None
        self.t_touchdown = obs.t
        return {}

    def _thrust(self, obs: Observation) -> float:
        p = self.p
        e_d = p.m * p.g * self.gait.apex + 0.5 * p.m * self.gait.dx**2
        e_b = (
            0.5 * p.m * (obs.dl**2 + obs.l**2 * obs.dgamma**2)
            + p.m * p.g * obs.l * math.cos(obs.gamma)
            + 0.5 * p.k * (p.l0 - obs.l) ** 2
        )
        stroke = max(p.l0 - obs.l, 1e-3 * p.l0)
        v_bar = 2.0 / math.pi * math.sqrt(p.k / p.m) * stroke
        return min(max((e_d - e_b) / stroke + p.c * v_bar, 0.0), p.F_max)

    def command(self, obs: Observation) -> tuple[float, float]:
        g = self.gains
        if not obs.stance:
            return 0.0, -g.kp_flight * (obs.gamma - self.gamma_d) - g.kv_flight * obs.dgamma
        if self.thrust is None and obs.dl >= 0.0:
            self.thrust = self._thrust(obs)
        tau = g.kp_stance * (obs.psi - g.psi_d) + g.kv_stance * obs.dpsi
        return (self.thrust or 0.0), tau
