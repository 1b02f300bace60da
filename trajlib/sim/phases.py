"""The hybrid model of the simulator as data: phases, their dynamics, guards and resets.

Continuous states (tuples, or arrays with time on the trailing axis)::

    flight  x = [x_cm, y_cm, ẋ, ẏ, γ, γ̇, ψ, ψ̇]        (m, m, m/s, m/s, rad, rad/s, rad, rad/s)
    stance  x = [l, γ, l̇, γ̇, ψ, ψ̇, x_foot]            (m, rad, m/s, rad/s, rad, rad/s, m)

Inputs u = [F_act, τ]: actuator leg force beyond spring and damper (N) and hip torque (N·m).

Flight: ballistic CoM, leg held at l0, J_leg γ̈ = τ, I_b ψ̈ = −τ (as
:func:`trajlib.model.dynamics.flight_rhs`). Stance: foot pinned at ``x_foot``, massless
leg, leg force k(l0 − l) − c l̇ + F_act (as :func:`trajlib.model.dynamics.stance_rhs`),
and the body again I_b ψ̈ = −τ.

Four phases, two per contact state, so that every guard is a stateless function of (x, u):

============  =======  ===========================================================
phase         contact  guards (→ next phase)
============  =======  ===========================================================
``ascent``    flight   apex ẏ ↓ 0 (→ descent, marker); touchdown (→ loading)
``descent``   flight   touchdown: foot height y − l0 cos γ ↓ 0 (→ loading)
``loading``   stance   normal force ↑ N_on (→ loaded, marker); leg ↑ l0 (→ ascent)
``loaded``    stance   normal force ↓ N_off while l̇ > 0 (→ ascent); leg ↑ l0 (→ ascent)
============  =======  ===========================================================

A *marker* guard changes only the phase label: the dynamics on both sides are the same, so
the step is not split. The normal-force guards are *input-driven*: the force jumps with the
held input at each step boundary, so they also fire when already past their level at the
start of a step (a crossing test alone missed the "loaded" marker under noise, and the
liftoff test was then never armed). The normal force is about 0 at the instant of touchdown, so the
liftoff test on it is armed only after it has exceeded N_on ("loading" → "loaded").

Resets: at touchdown l = l0, (l̇, γ̇) follow from the CoM velocity (the leg's own angular
momentum J_leg γ̇ is absorbed by the ground), ψ and ψ̇ are kept and the foot is fixed at
x_cm + l0 sin γ. At liftoff the CoM position and velocity follow from the leg state and the
leg snaps to l0 (it is massless); γ, γ̇, ψ and ψ̇ are kept. With
``ContactModel(leg_momentum="body")`` both resets instead conserve the angular momentum
of leg and body about the hip, J_leg γ̇ + I_b ψ̇, by passing the leg's J_leg γ̇ to (at
touchdown) or from (at liftoff) the body's ψ̇; docs/conventions.md gives the argument for
the default and the drift of each.

**Terrain** (:class:`Terrain`): the ground height is a piecewise-constant function of the
horizontal position (0 everywhere by default). Flight positions are absolute; the stance
state is relative to the foot, whose height is the ground's at ``x_foot``. Touchdown is
the foot reaching the ground under it, y − l0 cos γ = h(x + l0 sin γ); at liftoff the
CoM height is h(x_foot) + l cos γ; the sensors read absolute heights. A controller that
assumes flat ground (all of them) therefore meets a step of h at touchdown: early for a
step up, late for a step down (the model mismatch of ``hopper-study``).

**Actuation** (:func:`actuate`, :class:`Actuation`): the plant applies what the actuators
and the contact can deliver, not whatever is commanded. The hip torque saturates at
±τ_max; in stance F_act saturates so that the total leg force stays within ±F_max (the
limit :class:`trajlib.HopperParams` defines); and the contact is unilateral: a command
that would pull on the ground (N < 0) is not transmitted: the massless leg, unloaded, passes
no force and no torque (F = τ = 0, so N = T = 0) for that step.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..model.coords import cartesian_to_polar, polar_to_cartesian
from ..model.dynamics import passive_leg_force
from ..model.errors import ParameterError
from ..model.flatness import stance_accelerations
from ..model.params import HopperParams, check_positive

__all__ = [
    "FLIGHT_DIM",
    "STANCE_DIM",
    "LEG_MOMENTUM_MODELS",
    "ACTUATION_FLAGS",
    "ContactModel",
    "Terrain",
    "Actuation",
    "actuate",
    "Guard",
    "Phase",
    "phase_table",
    "flight_derivative",
    "stance_derivative",
    "stance_forces",
    "foot_height",
    "touchdown_reset",
    "liftoff_reset",
    "touchdown_reset_body",
    "liftoff_reset_body",
    "mechanical_energy",
    "measure_flight",
    "measure_stance",
    "PHASE_CODES",
]

FLIGHT_DIM = 8
STANCE_DIM = 7
PHASE_CODES = {"ascent": 0, "descent": 1, "loading": 2, "loaded": 3}

NORMAL_ON_FRACTION = 0.1  # of m·g: the normal force must exceed this to arm liftoff
NORMAL_OFF_FRACTION = 0.01  # of m·g: liftoff when the normal force falls below this
# who takes the leg's angular momentum J_leg γ̇ at a contact change (docs/conventions.md)
LEG_MOMENTUM_MODELS = ("ground", "body")
# of m·g: a normal force above −this is the round-off of a planned N = 0 (the consistent
# plans start stance with F = τ = 0, which gives N ≈ −4e-16 N), not a pull on the ground
PULL_TOLERANCE = 1e-9
# bits of the per-step actuation flags in the record
ACTUATION_FLAGS = {"F_act_saturated": 1, "tau_saturated": 2, "unloaded": 4}


@dataclass(frozen=True)
class ContactModel:
    """Thresholds of the liftoff test on the normal ground force.

    Attributes
    ----------
    normal_on : float
        Arming threshold as a fraction of m·g (dimensionless).
    normal_off : float
        Liftoff threshold as a fraction of m·g (dimensionless), below ``normal_on``.
    leg_momentum : {"ground", "body"}
        Who takes the leg's angular momentum J_leg γ̇ when the leg's inertia appears
        (liftoff) or vanishes (touchdown): the ground (default; γ̇ and ψ̇ are kept at
        liftoff) or the body (J_leg γ̇ + I_b ψ̇ is conserved through both resets).
    """

    normal_on: float = NORMAL_ON_FRACTION
    normal_off: float = NORMAL_OFF_FRACTION
    leg_momentum: str = "ground"

    def __post_init__(self) -> None:
        on = check_positive("contact.normal_on", self.normal_on)
        off = check_positive("contact.normal_off", self.normal_off)
        if not off < on:
            raise ParameterError("contact.normal_off", off, f"must be < normal_on = {on}")
        if self.leg_momentum not in LEG_MOMENTUM_MODELS:
            raise ParameterError(
                "contact.leg_momentum", self.leg_momentum, f"must be one of {LEG_MOMENTUM_MODELS}"
            )
        object.__setattr__(self, "normal_on", on)
        object.__setattr__(self, "normal_off", off)


# m: |ground height| allowed, far above the studied steps (±2 cm) and far below l0
MAX_TERRAIN_HEIGHT = 0.1


@dataclass(frozen=True)
class Terrain:
    """Piecewise-constant ground height h(x).

    Attributes
    ----------
    edges : tuple of float
        Strictly increasing horizontal positions where the height changes, m.
    heights : tuple of float
        Ground height on each of the ``len(edges) + 1`` intervals, m:
        ``heights[i]`` on [edges[i−1], edges[i]) (unbounded at both ends).
    """

    edges: tuple = ()
    heights: tuple = (0.0,)

    def __post_init__(self) -> None:
        edges = tuple(float(e) for e in self.edges)
        heights = tuple(float(h) for h in self.heights)
        if not all(math.isfinite(v) for v in edges + heights):
            raise ParameterError("terrain", (edges, heights), "must be finite")
        if any(b <= a for a, b in zip(edges, edges[1:], strict=False)):
            raise ParameterError("terrain.edges", edges, "must be strictly increasing")
        if len(heights) != len(edges) + 1:
            raise ParameterError(
                "terrain.heights", len(heights), f"must have len(edges) + 1 = {len(edges) + 1}"
            )
        if any(abs(h) > MAX_TERRAIN_HEIGHT for h in heights):
            raise ParameterError("terrain.heights", heights, f"must lie in ±{MAX_TERRAIN_HEIGHT} m")
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "heights", heights)

    @property
    def flat(self) -> bool:
        """Whether the ground is at 0 everywhere."""
        return all(h == 0.0 for h in self.heights)

    def height(self, x: float) -> float:
        """Ground height at horizontal position ``x`` (m), m."""
        return self.heights[bisect.bisect_right(self.edges, x)]

    @classmethod
    def steps(
        cls, step: float, length: float, count: int, seed: int = 0, start: float | None = None
    ) -> Terrain:
        """Ground of ``count`` segments of ``length`` m, each at +``step`` or −``step`` m.

        The sign of each segment is random (seeded). The ground is flat (0) before
        ``start`` (default ``length``/2, so the first touchdown from the default apex
        is on flat ground) and after the last segment. ``step`` = 0 is flat.
        """
        check_positive("terrain.length", length)
        if int(count) < 1:
            raise ParameterError("terrain.count", count, "must be >= 1")
        x0 = 0.5 * length if start is None else float(start)
        signs = np.random.default_rng(seed).choice((-1.0, 1.0), size=int(count))
        edges = tuple(x0 + length * np.arange(int(count) + 1))
        return cls(edges, (0.0, *(float(step) * signs), 0.0))


@dataclass(frozen=True)
class Actuation:
    """What the plant does with a command (see :func:`actuate`).

    Attributes
    ----------
    saturate : bool
        Saturate the hip torque at ±τ_max and, in stance, F_act so that |F| ≤ F_max.
    unilateral : bool
        The ground cannot pull: a stance command giving N < 0 is not transmitted.
    """

    saturate: bool = True
    unilateral: bool = True


def actuate(contact: str, x, u, params: HopperParams, actuation: Actuation):
    """The input the plant applies for a command, and which limits acted.

    Parameters
    ----------
    contact : {"flight", "stance"}
    x : sequence of float
        The state at the start of the step, in ``contact``'s layout.
    u : tuple of float
        Commanded [F_act (N), τ (N·m)], actuator noise included.
    params : HopperParams
        Its ``tau_max`` (N·m) and ``F_max`` (N, on the total leg force) are the limits.
    actuation : Actuation

    Returns
    -------
    (F_act, τ), flags
        The applied input, and the sum of the :data:`ACTUATION_FLAGS` bits that acted
        (0: applied as commanded). F_act has no effect in flight and is passed on as is.
    """
    F_act, tau = u
    flags = 0
    if actuation.saturate:
        lim = params.tau_max
        if abs(tau) > lim:
            tau, flags = math.copysign(lim, tau), ACTUATION_FLAGS["tau_saturated"]
    if contact == "flight":
        return (F_act, tau), flags
    passive = passive_leg_force(x[0], x[2], params)
    if actuation.saturate:
        lo, hi = -params.F_max - passive, params.F_max - passive
        if not lo <= F_act <= hi:
            F_act = min(max(F_act, lo), hi)
            flags |= ACTUATION_FLAGS["F_act_saturated"]
    if actuation.unilateral:
        _, n, _ = stance_forces(x, (F_act, tau), params)
        if n < -PULL_TOLERANCE * params.m * params.g:
            return (-passive, 0.0), flags | ACTUATION_FLAGS["unloaded"]
    return (F_act, tau), flags


# --- dynamics ---------------------------------------------------------------------------
# flight_derivative, stance_derivative and stance_forces are the scalar fast path of the
# per-step RK4 loop; they restate trajlib.model.dynamics.flight_rhs / stance_rhs and
# trajlib.model.flatness.ground_reaction, which build arrays and cost far more on Python floats
# (measured per call: 37 vs 0.45 µs, 18 vs 2.9 µs, 6.1 vs 1.8 µs). With the core
# functions in the loop a noise-free 10-hop PD run took 12.9 s of CPU instead of 2.6 s;
# ground_reaction alone adds ~10 %. The stance ones share the core's passive_leg_force and
# stance_accelerations; tests/test_simulate.py checks all three against the core
# functions on random vectorised states.


def flight_derivative(x, u, params: HopperParams):
    """Time derivative of the flight state.

    Parameters
    ----------
    x : sequence, length 8
        [x_cm, y_cm, ẋ, ẏ, γ, γ̇, ψ, ψ̇]; each entry a float or an array (trailing time axis).
    u : sequence, length 2
        [F_act, τ] in N and N·m (F_act has no effect in flight).
    params : HopperParams

    Returns
    -------
    tuple of 8
        Derivatives, broadcast like the inputs.
    """
    tau = u[1]
    return (
        x[2],
        x[3],
        0.0 * x[2],
        -params.g + 0.0 * x[3],
        x[5],
        tau / params.J_leg,
        x[7],
        -tau / params.I_b,
    )


def stance_derivative(x, u, params: HopperParams):
    """Time derivative of the stance state.

    Parameters
    ----------
    x : sequence, length 7
        [l, γ, l̇, γ̇, ψ, ψ̇, x_foot] in m, rad, m/s, rad/s, rad, rad/s, m.
    u : sequence, length 2
        [F_act, τ] in N and N·m.
    params : HopperParams

    Returns
    -------
    tuple of 7
    """
    l, gam, dl, dgam = x[0], x[1], x[2], x[3]
    u1 = (passive_leg_force(l, dl, params) + u[0]) / params.m
    ddl, ddgam = stance_accelerations(l, gam, dl, dgam, u1, u[1] / params.m, params)
    return (dl, dgam, ddl, ddgam, x[5], -u[1] / params.I_b + 0.0 * x[5], 0.0 * x[6])


def stance_forces(x, u, params: HopperParams):
    """Leg force and ground reaction in stance, N.

    The massless leg passes F along the leg and τ/l across it (as
    :func:`trajlib.model.flatness.ground_reaction`).

    Returns
    -------
    F, normal, tangential
        Total leg force (positive extends), vertical and horizontal ground force on the
        foot; vectorised like ``x``.
    """
    l, gam = x[0], x[1]
    F = passive_leg_force(l, x[2], params) + u[0]
    ft = u[1] / l
    s, c = np.sin(gam), np.cos(gam)
    return F, F * c - ft * s, -F * s - ft * c


# --- guards ---------------------------------------------------------------------------


def foot_height(x, u, params: HopperParams):
    """Height of the foot above the ground in flight, y − l0 cos γ, m."""
    return x[1] - params.l0 * np.cos(x[4])


def vertical_speed(x, u, params: HopperParams):
    """ẏ in flight, m/s: its downward zero is the apex."""
    return x[3]


def leg_extension(x, u, params: HopperParams):
    """l − l0 in stance, m: its upward zero ends stance."""
    return x[0] - params.l0


def _normal_force(x, u, params: HopperParams):
    return stance_forces(x, u, params)[1]


def _extending(x, u, params: HopperParams) -> bool:
    return x[2] > 0.0


@dataclass(frozen=True)
class Guard:
    """An event function with a direction, the phase it leads to and its reset.

    Attributes
    ----------
    name : str
        Event name, e.g. ``"touchdown"``.
    fn : callable
        ``fn(x, u, params) -> float``; the event is its zero crossing.
    direction : int
        −1 fires on a downward crossing, +1 on an upward one.
    target : str
        Next phase.
    reset : callable or None
        ``reset(x, params) -> x'``; ``None`` for a marker (same dynamics, no split step).
    level : float
        The crossing level in ``fn``'s unit (``fn − level`` is root-found).
    enabled : callable or None
        ``enabled(x, u, params) -> bool``, checked at the crossing (e.g. leg extending).
    input_driven : bool
        ``fn`` depends on the input u (the normal force does, through F_act and τ). The
        input is held over each step and changes between steps, so such a value can jump
        past its level at a step boundary with no crossing inside any step; the simulator
        therefore also fires it when it is already past at the start of a step.
    """

    name: str
    fn: Callable
    direction: int
    target: str
    reset: Callable | None = None
    level: float = 0.0
    enabled: Callable | None = None
    input_driven: bool = False

    def value(self, x, u, params: HopperParams) -> float:
        """Signed event value ``direction·(fn − level)``: the event is its rise through 0."""
        return self.direction * (self.fn(x, u, params) - self.level)


@dataclass(frozen=True)
class Phase:
    """One phase of the hybrid model.

    Attributes
    ----------
    name : str
    contact : {"flight", "stance"}
    derivative : callable
        ``derivative(x, u, params) -> tuple``.
    guards : tuple of Guard
    measure : callable
        ``measure(x, params) -> list`` of the true values of
        :data:`trajlib.sim.noise.MEASURED_SIGNALS` (x, y, ẋ, ẏ, l, γ, l̇, γ̇, ψ, ψ̇).
    """

    name: str
    contact: str
    derivative: Callable
    guards: tuple
    measure: Callable

    @property
    def code(self) -> int:
        return PHASE_CODES[self.name]


# --- what the sensors see ---------------------------------------------------------------


def measure_flight(x, params: HopperParams) -> list:
    """[x, y, ẋ, ẏ, l, γ, l̇, γ̇, ψ, ψ̇] from the flight state (l = l0, l̇ = 0)."""
    return [x[0], x[1], x[2], x[3], params.l0, x[4], 0.0, x[5], x[6], x[7]]


def measure_stance(x, params: HopperParams) -> list:
    """[x, y, ẋ, ẏ, l, γ, l̇, γ̇, ψ, ψ̇] from the stance state (scalar floats)."""
    rx, ry, dx, dy = polar_to_cartesian(x[0], x[1], x[2], x[3])
    return [x[6] + float(rx), float(ry), float(dx), float(dy), *x[:6]]


# --- resets ---------------------------------------------------------------------------


def touchdown_reset(x, params: HopperParams):
    """Flight state at touchdown → stance state (see the module docstring)."""
    gam = x[4]
    rx, ry = -params.l0 * np.sin(gam), params.l0 * np.cos(gam)
    _, _, dl, dgam = cartesian_to_polar(rx, ry, x[2], x[3])
    return (params.l0, gam, float(dl), float(dgam), x[6], x[7], x[0] - rx)


def liftoff_reset(x, params: HopperParams):
    """Stance state at liftoff → flight state (see the module docstring)."""
    rx, ry, dx, dy = polar_to_cartesian(x[0], x[1], x[2], x[3])
    return (x[6] + float(rx), float(ry), float(dx), float(dy), x[1], x[3], x[4], x[5])


def touchdown_reset_body(x, params: HopperParams):
    """:func:`touchdown_reset` with the leg's momentum J_leg γ̇ passed to the body.

    J_leg γ̇ + I_b ψ̇ before = I_b ψ̇ after (the stance leg is massless).
    """
    out = touchdown_reset(x, params)
    return (*out[:5], x[7] + params.J_leg / params.I_b * x[5], out[6])


def liftoff_reset_body(x, params: HopperParams):
    """:func:`liftoff_reset` with the leg's new momentum J_leg γ̇ taken from the body.

    I_b ψ̇ before = J_leg γ̇ + I_b ψ̇ after, γ̇ kept.
    """
    out = liftoff_reset(x, params)
    return (*out[:7], x[5] - params.J_leg / params.I_b * x[3])


class _FootClearance:
    """Foot height above the ground under it, y − l0 cos γ − h(x + l0 sin γ), m."""

    def __init__(self, terrain: Terrain):
        self.terrain = terrain

    def __call__(self, x, u, params: HopperParams):
        ground = self.terrain.height(x[0] + params.l0 * math.sin(x[4]))
        return x[1] - params.l0 * math.cos(x[4]) - ground


class _OnTerrain:
    """A liftoff reset or a stance measurement with the foot's ground height added to y."""

    def __init__(self, fn: Callable, terrain: Terrain, y_index: int):
        self.fn, self.terrain, self.y_index = fn, terrain, y_index

    def __call__(self, x, params: HopperParams):
        out = self.fn(x, params)
        i = self.y_index
        y = out[i] + self.terrain.height(x[6])  # x[6]: the foot's x, in the stance layout
        return type(out)((*out[:i], y, *out[i + 1 :]))


def phase_table(
    params: HopperParams, contact: ContactModel | None = None, terrain: Terrain | None = None
) -> dict[str, Phase]:
    """The four phases with their dynamics, guards and resets.

    Parameters
    ----------
    params : HopperParams
        Sets the normal-force levels N_on, N_off (fractions of m·g).
    contact : ContactModel, optional
    terrain : Terrain, optional
        Default flat ground at 0 (the guards and resets of flat ground, unchanged).
    """
    contact = contact or ContactModel()
    mg = params.m * params.g
    if contact.leg_momentum == "body":
        td_reset, lo_reset = touchdown_reset_body, liftoff_reset_body
    else:
        td_reset, lo_reset = touchdown_reset, liftoff_reset
    clearance, measure_st = foot_height, measure_stance
    if terrain is not None and not terrain.flat:
        clearance = _FootClearance(terrain)
        lo_reset = _OnTerrain(lo_reset, terrain, 1)  # flight y
        measure_st = _OnTerrain(measure_stance, terrain, 1)  # measured y
    touchdown = Guard("touchdown", clearance, -1, "loading", td_reset)
    full_leg = Guard("liftoff", leg_extension, +1, "ascent", lo_reset)
    return {
        "ascent": Phase(
            "ascent",
            "flight",
            flight_derivative,
            (Guard("apex", vertical_speed, -1, "descent"), touchdown),
            measure_flight,
        ),
        "descent": Phase("descent", "flight", flight_derivative, (touchdown,), measure_flight),
        "loading": Phase(
            "loading",
            "stance",
            stance_derivative,
            (
                Guard(
                    "loaded",
                    _normal_force,
                    +1,
                    "loaded",
                    level=contact.normal_on * mg,
                    input_driven=True,
                ),
                full_leg,
            ),
            measure_st,
        ),
        "loaded": Phase(
            "loaded",
            "stance",
            stance_derivative,
            (
                Guard(
                    "liftoff",
                    _normal_force,
                    -1,
                    "ascent",
                    lo_reset,
                    level=contact.normal_off * mg,
                    enabled=_extending,
                    input_driven=True,
                ),
                full_leg,
            ),
            measure_st,
        ),
    }


def mechanical_energy(contact: str, x, params: HopperParams, include_leg: bool = True):
    """Total mechanical energy, J (vectorised).

    Flight: ½m(ẋ² + ẏ²) + m g y + ½ J_leg γ̇² (if ``include_leg``) + ½ I_b ψ̇².
    Stance: ½m(l̇² + l² γ̇²) + m g l cos γ + ½ k (l0 − l)² + ½ I_b ψ̇².
    """
    p = params
    if contact == "flight":
        e = 0.5 * p.m * (x[2] ** 2 + x[3] ** 2) + p.m * p.g * x[1] + 0.5 * p.I_b * x[7] ** 2
        return e + (0.5 * p.J_leg * x[5] ** 2 if include_leg else 0.0)
    l, gam, dl, dgam = x[0], x[1], x[2], x[3]
    return (
        0.5 * p.m * (dl**2 + l**2 * dgam**2)
        + p.m * p.g * l * np.cos(gam)
        + 0.5 * p.k * (p.l0 - l) ** 2
        + 0.5 * p.I_b * x[5] ** 2
    )
