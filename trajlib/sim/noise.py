"""Seeded measurement and process noise of the simulator.

Model (all Gaussian, zero mean, independent):

Measurement noise, drawn afresh at every control step (every ``dt`` of the simulation) and
added to what the controller sees, never to the plant state:

==========================  ===============  =======================
signal                      σ at level 1     unit
==========================  ===============  =======================
CoM position x, y           1e-4             m
CoM velocity ẋ, ẏ           1e-2             m/s
leg length l (stance)       1e-4             m
leg rate l̇ (stance)         1e-2             m/s
leg angle γ, body angle ψ   1e-4             rad
their rates γ̇, ψ̇            1e-2             rad/s
==========================  ===============  =======================

Process noise, drawn every ``process_interval`` (1 ms) and held in between: additive
errors of the actuators, σ = 1e-2 N on the leg force and 1e-3 N·m on the hip torque.

``NoiseModel().scaled(level)`` multiplies every σ by ``level``; level 0 draws nothing.
A :class:`NoiseSource` owns one ``numpy.random.Generator`` (PCG64) seeded by the run's seed
and draws in fixed-size blocks, so the same seed gives the same run bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from ..model.params import check_positive

__all__ = ["NoiseModel", "NoiseSource", "MEASURED_SIGNALS"]

MEASURED_SIGNALS = ("x", "y", "dx", "dy", "l", "gamma", "dl", "dgamma", "psi", "dpsi")
_BLOCK = 4096  # control steps of noise drawn at once


@dataclass(frozen=True)
class NoiseModel:
    """Standard deviations of the noise, in physical units (see the module docstring).

    Attributes
    ----------
    position : float
        CoM position, m.
    velocity : float
        CoM velocity, m/s.
    length : float
        Leg length, m.
    length_rate : float
        Leg rate, m/s.
    angle : float
        Leg and body angles, rad.
    rate : float
        Leg and body angular rates, rad/s.
    force : float
        Actuator leg-force error, N.
    torque : float
        Hip-torque error, N·m.
    process_interval : float
        How often the actuator errors are redrawn, s.
    """

    position: float = 1e-4  # m
    velocity: float = 1e-2  # m/s
    length: float = 1e-4  # m
    length_rate: float = 1e-2  # m/s
    angle: float = 1e-4  # rad
    rate: float = 1e-2  # rad/s
    force: float = 1e-2  # N
    torque: float = 1e-3  # N·m
    process_interval: float = 1e-3  # s

    def __post_init__(self) -> None:
        for f in fields(self):
            allow_zero = f.name != "process_interval"
            object.__setattr__(
                self,
                f.name,
                check_positive(f"noise.{f.name}", getattr(self, f.name), allow_zero=allow_zero),
            )

    def scaled(self, level: float) -> NoiseModel:
        """Every σ times ``level`` (≥ 0); the interval is kept."""
        level = check_positive("noise level", level, allow_zero=True)
        return replace(
            self,
            **{
                f.name: getattr(self, f.name) * level
                for f in fields(self)
                if f.name != "process_interval"
            },
        )

    @property
    def silent(self) -> bool:
        return all(getattr(self, f.name) == 0 for f in fields(self) if f.name != "process_interval")

    def measurement_sigmas(self) -> np.ndarray:
        """σ of :data:`MEASURED_SIGNALS`, shape (10,)."""
        p, v, a, r = self.position, self.velocity, self.angle, self.rate
        return np.array([p, p, v, v, self.length, a, self.length_rate, r, a, r])

    def to_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class NoiseSource:
    """Draws the noise of one run.

    Parameters
    ----------
    model : NoiseModel
    seed : int
    dt : float
        Control step, s; the actuator errors are redrawn every
        round(process_interval / dt) steps.
    """

    def __init__(self, model: NoiseModel, seed: int, dt: float):
        self.model = model
        self.silent = model.silent
        self._rng = np.random.default_rng(seed)
        self._sig = model.measurement_sigmas()
        self._proc_sig = np.array([model.force, model.torque])
        self._every = max(1, round(model.process_interval / dt))
        self._block = np.empty((0, 10))
        self._i = 0
        self._step = 0
        self._proc = (0.0, 0.0)

    def _refill(self) -> None:
        self._block = (self._rng.standard_normal((_BLOCK, 10)) * self._sig).tolist()
        self._i = 0

    def measurement(self) -> list[float]:
        """The next step's measurement errors, ordered as :data:`MEASURED_SIGNALS`."""
        if self._i >= len(self._block):
            self._refill()
        row = self._block[self._i]
        self._i += 1
        return row

    def process(self) -> tuple[float, float]:
        """Actuator errors (N, N·m) for the next step."""
        if self._step % self._every == 0:
            d = self._rng.standard_normal(2) * self._proc_sig
            self._proc = (float(d[0]), float(d[1]))
        self._step += 1
        return self._proc
