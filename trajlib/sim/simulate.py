"""Hybrid simulation of the hopper: a thin orchestrator over the phase table.

Each control step: observe (with noise) → controller command (held over the step, with
actuator noise) → what the plant applies of it (:func:`trajlib.sim.phases.actuate`:
actuator saturation, unilateral contact) → one fixed-step RK4 step of the phase's
dynamics → failure checks → guards. A guard whose signed value rises through 0 inside the
step is located by Brent's method on the event function along the RK4 step of partial
length; a contact change then ends the step at the event, applies the reset and restarts
the grid from the event time.
Marker guards (apex, normal force armed) only relabel the phase: the step is not split,
and the new phase's guards are checked on the rest of the same step, from the marker's
event state, so a contact change in the same step is still found.

The model, guards and resets are in :mod:`trajlib.sim.phases`; the noise in
:mod:`trajlib.sim.noise`; the controllers in :mod:`trajlib.sim.controllers`.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.optimize import brentq

from ..model.errors import ParameterError
from ..model.params import GaitTarget, HopperParams, check_finite, check_positive
from .controllers.base import Controller, Observation
from .noise import NoiseModel, NoiseSource
from .phases import (
    FLIGHT_DIM,
    PHASE_CODES,
    Actuation,
    ContactModel,
    Terrain,
    actuate,
    phase_table,
    stance_forces,
)
from .record import RECORD_SCHEMA_VERSION, SimRecord, record_channels

__all__ = [
    "DEFAULT_DT",
    "HORIZON_PER_HOP",
    "FAILURE_REASONS",
    "FailureLimits",
    "SimConfig",
    "InitialState",
    "SimRecord",
    "apex_state",
    "rk4_step",
    "integrate_fixed",
    "simulate",
    "record_channels",
    "RECORD_SCHEMA_VERSION",
]

DEFAULT_DT = 1e-4  # s, the paper's time step
# s per hop, the default hard stop of a run (t_max=None): four times a nominal hop of
# ~0.75 s, so it never cuts a healthy run short
HORIZON_PER_HOP = 3.0
EVENT_XTOL = 1e-13  # s, absolute tolerance of the event time
FAILURE_REASONS = (
    "fall",  # CoM height below the limit
    "slip",  # |tangential| > μ·normal with the normal force above the deadband
    "leg_length",  # l < l_min in stance
    "leg_angle",  # |γ| above the limit
    "attitude",  # |ψ| above the limit
    "no_touchdown",  # flight lasted longer than the limit
    "stuck_in_stance",  # stance lasted longer than the limit
    "nonfinite",  # the state is no longer finite
)


@dataclass(frozen=True)
class FailureLimits:
    """Limits whose violation ends a run with a named reason (see :data:`FAILURE_REASONS`).

    Attributes
    ----------
    fall_height : float
        Minimum CoM height, m.
    gamma_max : float
        Maximum |γ|, rad.
    psi_max : float
        Maximum |ψ|, rad.
    slip_deadband : float
        Normal force (fraction of m·g) under which the friction ratio is not checked: at
        both ends of stance it is 0/0.
    max_flight_time, max_stance_time : float
        Longest flight and stance, s.
    """

    fall_height: float = 0.2  # m
    gamma_max: float = 1.0  # rad
    psi_max: float = 0.5  # rad
    slip_deadband: float = 0.05  # 1 (of m·g)
    max_flight_time: float = 3.0  # s
    max_stance_time: float = 1.5  # s

    def __post_init__(self) -> None:
        for name in asdict(self):
            object.__setattr__(self, name, check_positive(f"limits.{name}", getattr(self, name)))


@dataclass(frozen=True)
class SimConfig:
    """Run options.

    Attributes
    ----------
    dt : float
        Control and RK4 step, s.
    hops : int
        The run ends at the apex after the ``hops``-th liftoff.
    t_max : float or None
        Hard stop, s, finite and > 0 (default: :data:`HORIZON_PER_HOP` per hop).
    limits : FailureLimits
    contact : ContactModel
    actuation : Actuation
        Actuator saturation and the unilateral contact of the plant.
    terrain : Terrain
        Ground height (default flat at 0).
    """

    dt: float = DEFAULT_DT
    hops: int = 10
    t_max: float | None = None
    limits: FailureLimits = field(default_factory=FailureLimits)
    contact: ContactModel = field(default_factory=ContactModel)
    actuation: Actuation = field(default_factory=Actuation)
    terrain: Terrain = field(default_factory=Terrain)

    def __post_init__(self) -> None:
        object.__setattr__(self, "dt", check_positive("dt", self.dt))
        if int(check_finite("hops", self.hops)) < 1:
            raise ParameterError("hops", self.hops, "must be >= 1")
        object.__setattr__(self, "hops", int(self.hops))
        if self.t_max is not None:  # a NaN or t_max <= 0 would run no step at all
            object.__setattr__(self, "t_max", check_positive("t_max", self.t_max))

    @property
    def horizon(self) -> float:
        """Hard stop of the run, s."""
        return self.t_max if self.t_max is not None else HORIZON_PER_HOP * self.hops


@dataclass(frozen=True)
class InitialState:
    """Where a run starts: a phase name and its continuous state (see :mod:`trajlib.sim.phases`)."""

    phase: str
    x: tuple

    def __post_init__(self) -> None:
        if self.phase not in PHASE_CODES:
            raise ParameterError(
                "initial.phase", self.phase, f"must be one of {tuple(PHASE_CODES)}"
            )
        x = tuple(float(v) for v in self.x)
        if not all(math.isfinite(v) for v in x):
            raise ParameterError("initial.x", x, "must be finite")
        object.__setattr__(self, "x", x)


def apex_state(
    y: float,
    dx: float,
    gamma: float = 0.0,
    dgamma: float = 0.0,
    psi: float = 0.0,
    dpsi: float = 0.0,
    x: float = 0.0,
) -> InitialState:
    """A flight state at the apex (ẏ = 0), starting in ``descent``.

    Parameters
    ----------
    y : float
        Apex height, m.
    dx : float
        Forward speed, m/s.
    gamma, dgamma, psi, dpsi : float
        Leg and body angles (rad) and rates (rad/s).
    """
    return InitialState("descent", (x, y, dx, 0.0, gamma, dgamma, psi, dpsi))


# --- integration ----------------------------------------------------------------------


def rk4_step(f, x, u, h: float, params: HopperParams) -> list:
    """One classical Runge–Kutta step of ẋ = f(x, u) with u held, error O(h⁵).

    Parameters
    ----------
    f : callable
        ``f(x, u, params) -> sequence``.
    x : sequence of float
    u : sequence of float
    h : float
        Step, s.
    """
    k1 = f(x, u, params)
    k2 = f([a + 0.5 * h * b for a, b in zip(x, k1, strict=True)], u, params)
    k3 = f([a + 0.5 * h * b for a, b in zip(x, k2, strict=True)], u, params)
    k4 = f([a + h * b for a, b in zip(x, k3, strict=True)], u, params)
    h6 = h / 6.0
    return [
        a + h6 * (b + 2.0 * c + 2.0 * d + e)
        for a, b, c, d, e in zip(x, k1, k2, k3, k4, strict=True)
    ]


def integrate_fixed(f, x0, u, dt: float, n_steps: int, params: HopperParams) -> np.ndarray:
    """``n_steps`` RK4 steps from ``x0`` with a constant input; states (n_steps + 1, n)."""
    out = [list(map(float, x0))]
    x = out[0]
    for _ in range(int(n_steps)):
        x = rk4_step(f, x, u, dt, params)
        out.append(x)
    return np.array(out)


# --- failures -------------------------------------------------------------------------


def _failure(contact: str, x, u, params: HopperParams, lim: FailureLimits) -> str | None:
    """Name of the violated limit at state ``x`` (see :data:`FAILURE_REASONS`), or None.

    ``u`` is the input that acted on ``x``; ``None`` right after a reset (the new phase's
    first command is not known yet), which skips the force-based slip test.
    """
    if not math.isfinite(math.fsum(x)):
        return "nonfinite"
    if contact == "flight":
        y, gam, psi = x[1], x[4], x[6]
    else:
        l, gam, psi = x[0], x[1], x[4]
        if l < params.l_min:
            return "leg_length"
        y = l * math.cos(gam)
        _, n, t = stance_forces(x, u, params) if u is not None else (0.0, 0.0, 0.0)
        if n > lim.slip_deadband * params.m * params.g and abs(t) > params.mu * n:
            return "slip"
    if y < lim.fall_height:
        return "fall"
    if abs(gam) > lim.gamma_max:
        return "leg_angle"
    if abs(psi) > lim.psi_max:
        return "attitude"
    return None


# --- the record -----------------------------------------------------------------------
# --- the run --------------------------------------------------------------------------


def _past(guard, x, u, params) -> bool:
    """Whether ``guard`` is past its level at (x, u) and enabled there."""
    return guard.value(x, u, params) > 0 and (guard.enabled is None or guard.enabled(x, u, params))


def _enter(phase, table, x, u, t, params, events, row, pad, entering: bool):
    """Apply the markers whose level is already passed at the start of a step.

    A marker fires on a crossing, so one whose level is passed at the entry state would
    never fire: e.g. at touchdown the damper alone (c·|l̇| ≈ 2.5 N at the defaults) can
    already hold the normal force above N_on, and the liftoff test would never be armed.
    So every marker is checked on ``entering`` a phase, and the input-driven ones
    (:class:`trajlib.sim.phases.Guard`) at every step, since a new input can carry them past
    their level between steps.
    """
    for _ in table:  # a chain of markers is at most as long as the table
        past = [
            g
            for g in phase.guards
            if g.reset is None and (entering or g.input_driven) and _past(g, x, u, params)
        ]
        if not past:
            break
        events.append({"kind": past[0].name, "t": t, "row": row, "state": list(x) + pad})
        phase = table[past[0].target]
    return phase


def _observe(phase, x, t, params, noise: NoiseSource) -> Observation:
    m = phase.measure(x, params)
    if not noise.silent:
        m = [a + b for a, b in zip(m, noise.measurement(), strict=True)]
    return Observation(t, phase.contact == "stance", *m)


def _locate(phase, guard, x, u, a: float, h: float, params) -> tuple[float, list]:
    """Time into the step (in (a, h]) at which ``guard`` fires, and the state there.

    The state at time s into the step is the RK4 step of length s from the step's start
    ``x``; ``guard`` has not fired at ``a`` (0, or an earlier marker event in the step).
    """
    f = phase.derivative

    def g(s):
        return guard.value(rk4_step(f, x, u, s, params), u, params)

    s = brentq(g, a, h, xtol=EVENT_XTOL) if g(h) != 0 else h
    return s, rk4_step(f, x, u, s, params)


def _first_event(phase, x, x_a, x_new, u, a: float, h: float, params):
    """The earliest enabled guard of ``phase`` that fires in (a, h] of the step from ``x``.

    ``x_a`` is the state at time ``a`` into the step, ``x_new`` at ``h``. Returns
    ``(s, x_s, guard)`` or None.
    """
    hit = None
    for guard in phase.guards:
        if guard.value(x_a, u, params) < 0 <= guard.value(x_new, u, params):
            s, x_e = _locate(phase, guard, x, u, a, h, params)
            if guard.enabled is not None and not guard.enabled(x_e, u, params):
                continue
            if hit is None or s < hit[0]:
                hit = (s, x_e, guard)
    return hit


def simulate(
    controller: Controller,
    params: HopperParams | None = None,
    config: SimConfig | None = None,
    noise: NoiseModel | None = None,
    seed: int = 0,
    initial: InitialState | None = None,
    gait: GaitTarget | None = None,
) -> SimRecord:
    """Run the closed loop.

    Parameters
    ----------
    controller : Controller
    params : HopperParams, optional
        The plant.
    config : SimConfig, optional
    noise : NoiseModel, optional
        Default: no noise.
    seed : int
        Seed of the noise generator.
    initial : InitialState, optional
        Default: the apex of the desired gait with the leg at the nominal touchdown angle.
    gait : GaitTarget, optional
        Only used for the default initial state.

    Returns
    -------
    SimRecord
        Ends at the apex after ``config.hops`` liftoffs, at a failure (``failure`` set),
        or at ``config.horizon``.
    """
    params = params or HopperParams()
    config = config or SimConfig()
    noise = noise or NoiseModel().scaled(0.0)
    if initial is None:
        from ..model.boundary import nominal_touchdown

        gait = gait or GaitTarget()
        initial = apex_state(gait.apex, gait.dx, nominal_touchdown(params, gait).gamma)
    table = phase_table(params, config.contact, config.terrain)
    src = NoiseSource(noise, seed, config.dt)
    dt, lim = config.dt, config.limits
    wall0 = time.perf_counter()

    phase = table[initial.phase]
    x = list(initial.x)
    t = 0.0
    t_phase = 0.0
    rows: list = []
    measured: list = []  # the controller's (noisy) reading of γ at each row
    commanded: list = []  # the command (actuator noise included) before the plant's limits
    flags: list = []  # which of the plant's limits acted on each row's input
    events: list = []
    failure = None
    liftoffs = 0
    pad = [0.0] * (FLIGHT_DIM - len(x))
    obs = _observe(phase, x, t, params, src)
    events.append(
        {"kind": "start", "t": t, "row": 0, "state": x + pad, **controller.start(obs, dt)}
    )
    while t < config.horizon:
        obs = _observe(phase, x, t, params, src)
        asked = controller.command(obs)
        if not src.silent:
            e = src.process()
            asked = (asked[0] + e[0], asked[1] + e[1])
        cmd, flag = actuate(phase.contact, x, asked, params, config.actuation)
        phase = _enter(phase, table, x, cmd, t, params, events, len(rows), pad, t == t_phase)
        rows.append((t, phase.code, *x, *pad, cmd[0], cmd[1]))
        measured.append(obs.gamma)
        commanded.append(asked)
        flags.append(flag)
        x_new = rk4_step(phase.derivative, x, cmd, dt, params)
        # An input-driven contact change already past at the step's start happens now.
        hit = next(
            (
                (0.0, x, g)
                for g in phase.guards
                if g.reset is not None and g.input_driven and _past(g, x, cmd, params)
            ),
            None,
        )
        # Markers relabel the phase without splitting the step: after one, the new
        # phase's guards are checked on the rest of the same step, from the marker.
        a, x_a, done = 0.0, x, False
        while hit is None:
            hit = _first_event(phase, x, x_a, x_new, cmd, a, dt, params)
            if hit is None or hit[2].reset is not None:
                break
            s, x_e, guard = hit
            events.append(
                {"kind": guard.name, "t": t + s, "row": len(rows), "state": list(x_e) + pad}
            )
            phase = table[guard.target]
            if guard.name == "apex" and liftoffs >= config.hops:
                done = True
                break
            a, x_a, hit = s, x_e, None
        u_check = cmd
        if hit is None or done:
            x, t = x_new, t + dt
            if done:
                break
        else:
            s, x_e, guard = hit
            ev = {"kind": guard.name, "t": t + s, "row": len(rows), "state": list(x_e) + pad}
            t = t + s
            if s > 0:  # (at s = 0 the step's start row is the event's row)
                rows.append((t, phase.code, *x_e, *pad, cmd[0], cmd[1]))
                measured.append(math.nan)  # the located event state is never measured
                commanded.append(asked)
                flags.append(flag)
            ev["row"] = len(rows)
            x = list(guard.reset(x_e, params))
            phase = table[guard.target]
            pad = [0.0] * (FLIGHT_DIM - len(x))
            t_phase = t
            u_check = None
            obs = _observe(phase, x, t, params, src)
            if phase.contact == "stance":
                ev.update(controller.on_touchdown(obs))
            else:
                liftoffs += 1
                ev.update(controller.on_liftoff(obs))
            events.append(ev)
        reason = _failure(phase.contact, x, u_check, params, lim)
        if reason is None and t - t_phase > (
            lim.max_flight_time if phase.contact == "flight" else lim.max_stance_time
        ):
            reason = "no_touchdown" if phase.contact == "flight" else "stuck_in_stance"
        if reason is not None:
            failure = {"reason": reason, "t": t, "phase": phase.name}
            break
    obs = _observe(phase, x, t, params, src)
    asked = controller.command(obs)
    cmd, flag = actuate(phase.contact, x, asked, params, config.actuation)
    rows.append((t, phase.code, *x, *pad, cmd[0], cmd[1]))
    measured.append(obs.gamma)
    commanded.append(asked)
    flags.append(flag)
    arr = np.array(rows, dtype=float)
    meta = {
        "params": params.to_dict(),
        "config": {
            "dt": dt,
            "hops": config.hops,
            "horizon": config.horizon,
            "limits": asdict(lim),
            "contact": asdict(config.contact),
            "actuation": asdict(config.actuation),
            # lists, as JSON gives them back (the record's meta round-trips exactly)
            "terrain": {k: list(v) for k, v in asdict(config.terrain).items()},
        },
        "noise": noise.to_dict(),
        "seed": int(seed),
        "initial": {"phase": initial.phase, "x": list(initial.x)},
        "controller": {"name": controller.name, **controller.summary()},
        "wall_time": time.perf_counter() - wall0,
    }
    return SimRecord(
        arr[:, 0],
        arr[:, 1].astype(np.int8),
        arr[:, 2 : 2 + FLIGHT_DIM],
        arr[:, 2 + FLIGHT_DIM :],
        events,
        failure,
        meta,
        np.array(measured, dtype=float),
        np.array(commanded, dtype=float).reshape(-1, 2),
        np.array(flags, dtype=np.int8),
    )
