"""Physical parameters of the hopper and weights of the stance cost.

All quantities are SI. Each field's unit is given in its comment and docstring; every
field is validated on construction, so a misspelled or NaN parameter fails loudly
instead of silently becoming a default. Use :func:`dataclasses.replace` for sweeps.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, fields

import numpy as np

from .errors import ParameterError

__all__ = [
    "real",
    "real_array",
    "PARAM_UNITS",
    "HopperParams",
    "StanceCost",
    "GaitTarget",
    "check_finite",
    "check_positive",
]


def check_finite(name: str, value: float) -> float:
    """Return ``value`` as float, raising :class:`ParameterError` if it is not finite."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(name, value, "must be a real number") from None
    if not math.isfinite(v):
        raise ParameterError(name, value, "must be finite")
    return v


def real(name: str, value) -> float:
    """A finite real number (not a bool), or ParameterError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ParameterError(name, value, "must be a finite real number")
    try:
        x = float(value)
    except (OverflowError, ValueError):
        raise ParameterError(name, value, "must be a finite real number") from None
    if not math.isfinite(x):
        raise ParameterError(name, value, "must be a finite real number")
    return x


def real_array(name: str, value) -> np.ndarray:
    """A float array of finite values, or ParameterError naming ``name``.

    Finite reals only: bools, strings, complex numbers, None, objects and integers too
    large for a float are refused, in sequences too.
    """
    if isinstance(value, np.ndarray) and value.dtype == np.float64:
        if not np.isfinite(value).all():
            raise ParameterError(name, value, "must be finite real numbers")
        return value
    if type(value) is float:
        if not math.isfinite(value):
            raise ParameterError(name, value, "must be a finite real number")
        return np.asarray(value)
    if isinstance(value, numbers.Real | bool) or value is None:
        return np.asarray(real(name, value))
    if isinstance(value, list | tuple):
        try:
            arr = np.asarray(value, dtype=object)
        except ValueError:  # ragged
            raise ParameterError(name, value, "must be finite real numbers") from None
        flat = [real(name, v) for v in arr.ravel()]
        return np.asarray(flat, dtype=float).reshape(arr.shape)
    try:
        arr = np.asarray(value)
    except (OverflowError, ValueError, TypeError):
        raise ParameterError(name, value, "must be finite real numbers") from None
    if arr.dtype.kind not in "iuf" or arr.dtype.kind == "b":
        if arr.dtype == object:
            flat = [real(name, v) for v in arr.ravel()]
            arr = np.asarray(flat, dtype=float).reshape(arr.shape)
        else:
            raise ParameterError(name, value, "must be finite real numbers")
    with np.errstate(over="ignore"):  # a long double beyond float64 becomes inf: refused below
        arr = arr.astype(float)
    if not np.all(np.isfinite(arr)):
        raise ParameterError(name, value, "must be finite real numbers")
    return arr


def check_positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    """Return ``value`` as float, raising unless it is finite and > 0 (or >= 0)."""
    v = check_finite(name, value)
    if v < 0 or (v == 0 and not allow_zero):
        raise ParameterError(name, value, "must be >= 0" if allow_zero else "must be > 0")
    return v


PARAM_UNITS = {
    "m": "kg",
    "k": "N/m",
    "c": "N*s/m",
    "l0": "m",
    "l_min": "m",
    "I_b": "kg*m^2",
    "J_leg": "kg*m^2",
    "g": "m/s^2",
    "mu": "1",
    "F_max": "N",
    "tau_max": "N*m",
}  # unit of each HopperParams field, for file headers and the service's metadata


@dataclass(frozen=True)
class HopperParams:
    """Physical parameters of the planar monopod hopper.

    Defaults are the values of the paper's own simulation code (see docs/conventions.md);
    the limits are chosen to admit the nominal hop with margin.

    Attributes
    ----------
    m : float
        Body mass, kg. The mass sits at the hip (the paper's L = 0).
    k : float
        Leg spring stiffness, N/m.
    c : float
        Leg damping, N·s/m.
    l0 : float
        Rest leg length, m. Also the leg length held throughout flight.
    l_min : float
        Shortest admissible leg length, m (mechanical stop).
    I_b : float
        Body pitch inertia about the hip, kg·m².
    J_leg : float
        Leg inertia about the hip, kg·m². Used in flight only; in stance the leg is massless.
    g : float
        Gravitational acceleration, m/s² (positive number, gravity points down).
    mu : float
        Coulomb friction coefficient at the foot, dimensionless.
    F_max : float
        Limit on the total leg force magnitude, N.
    tau_max : float
        Limit on the hip torque magnitude, N·m.
    """

    m: float = 1.0  # kg
    k: float = 200.0  # N/m
    c: float = 1.0  # N·s/m
    l0: float = 0.5  # m
    l_min: float = 0.25  # m
    I_b: float = 1.0  # kg·m²
    J_leg: float = 0.1  # kg·m²
    g: float = 9.81  # m/s²
    mu: float = 0.8  # 1
    F_max: float = 100.0  # N
    tau_max: float = 5.0  # N·m

    def __post_init__(self) -> None:
        for f in fields(self):
            allow_zero = f.name in ("c",)
            object.__setattr__(
                self, f.name, check_positive(f.name, getattr(self, f.name), allow_zero=allow_zero)
            )
        if not self.l_min < self.l0:
            raise ParameterError("l_min", self.l_min, f"must be < l0 = {self.l0} m")

    @property
    def stance_half_period(self) -> float:
        """Half-period of the undamped leg spring, π√(m/k), s."""
        return math.pi * math.sqrt(self.m / self.k)

    def to_dict(self) -> dict[str, float]:
        """Field name → value, for file headers and JSON."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class GaitTarget:
    """The gait the stance plan steers towards (the liftoff target).

    Attributes
    ----------
    dx : float
        Desired forward speed at liftoff, m/s.
    apex : float
        Desired apex height of the centre of mass above the ground, m.
    """

    dx: float = 0.4  # m/s
    apex: float = 0.8  # m

    def __post_init__(self) -> None:
        object.__setattr__(self, "dx", check_finite("gait.dx", self.dx))
        object.__setattr__(self, "apex", check_positive("gait.apex", self.apex))


@dataclass(frozen=True)
class StanceCost:
    """Weights of the stance cost J = ∫ (wᵀ W w + ρ_u·e(y) + ρ_t) dt.

    ``w`` is the jerk of the flat outputs (l⃛ in m/s³, γ⃛ in rad/s³) and
    W = diag(w_l, w_gamma·l0²), so both terms are in m²/s⁶ and ``w_l``, ``w_gamma`` are
    dimensionless. ``e`` is the squared actuator effort per unit mass, m²/s⁴ (see
    :func:`trajlib.model.flatness.effort`).

    Attributes
    ----------
    w_l, w_gamma : float
        Dimensionless jerk weights of leg length and leg angle.
    rho_u : float
        Effort weight, 1/s² (so ρ_u·e is in m²/s⁶). 0 is the paper's pure minimum jerk.
    rho_t : float or None
        Running time cost, m²/s⁶. ``None`` means the default of
        :func:`trajlib.planning.bvp.default_rho_t` (−dJ*/dT of the pure min-jerk nominal stance at
        T_nom). Only used with a free final time.
    """

    w_l: float = 1.0
    w_gamma: float = 1.0
    rho_u: float = 0.0  # 1/s²
    rho_t: float | None = None  # m²/s⁶

    def __post_init__(self) -> None:
        object.__setattr__(self, "w_l", check_positive("cost.w_l", self.w_l))
        object.__setattr__(self, "w_gamma", check_positive("cost.w_gamma", self.w_gamma))
        object.__setattr__(self, "rho_u", check_positive("cost.rho_u", self.rho_u, allow_zero=True))
        if self.rho_t is not None:
            object.__setattr__(
                self, "rho_t", check_positive("cost.rho_t", self.rho_t, allow_zero=True)
            )

    def jerk_weights(self, params: HopperParams) -> tuple[float, float]:
        """Diagonal of W, (w_l, w_gamma·l0²), in m²/(m²) and m²/rad²."""
        return (self.w_l, self.w_gamma * params.l0**2)
