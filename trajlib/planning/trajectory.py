"""The trajectory type shared by the solver, the library and the service.

A :class:`Trajectory` is a duration, a phase, the hopper parameters and a *backend* that
evaluates the flat outputs (l, γ) and the body angle ψ in normalised time s = t/T. Two
backends exist:

:class:`SplineBackend`
    wraps a ``scipy.integrate.solve_bvp`` solution (its C¹ cubic spline of the states and
    costates; jerk comes from the costates, w = −W⁻¹P_acc/2).
:class:`SampledBackend`
    values and first two s-derivatives at nodes, piecewise quintic Hermite between them.
    Two nodes reproduce a closed-form quintic exactly. This is what the library stores and
    the service returns.

Everything else (inputs, forces, ground reaction) is derived from the flat outputs by
:mod:`trajlib.model.flatness`, so all backends agree on the physics.
"""

from __future__ import annotations

import numbers
from typing import Protocol

import numpy as np

from ..model.errors import ExtrapolationError, ParameterError
from ..model.flatness import actuator_force, ground_reaction, phase_input_rate, phase_inputs
from ..model.params import HopperParams, check_positive, real, real_array
from .quintic import quintic_coefficients, quintic_eval

__all__ = [
    "CHANNELS",
    "CHANNEL_UNITS",
    "Trajectory",
    "TrajectoryBackend",
    "SampledBackend",
    "SplineBackend",
    "integrate_attitude",
    "derived_channels",
    "DEFAULT_SAMPLES",
]

DEFAULT_SAMPLES = 101  # nodes of a uniform normalised-time grid
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(5)
_GL_X = (_GL_NODES + 1) / 2  # on [0, 1]
_GL_W = _GL_WEIGHTS / 2

CHANNEL_UNITS = {
    "l": "m",
    "dl": "m/s",
    "ddl": "m/s^2",
    "dddl": "m/s^3",
    "gamma": "rad",
    "dgamma": "rad/s",
    "ddgamma": "rad/s^2",
    "dddgamma": "rad/s^3",
    "psi": "rad",
    "dpsi": "rad/s",
    "ddpsi": "rad/s^2",
    "dddpsi": "rad/s^3",
    "u1": "m/s^2",
    "u2": "m^2/s^2",
    "F": "N",
    "tau": "N*m",
    "F_act": "N",
    "grf_n": "N",
    "grf_t": "N",
}
CHANNELS = tuple(CHANNEL_UNITS)
_FLAT_NAMES = ("l", "dl", "ddl", "dddl", "gamma", "dgamma", "ddgamma", "dddgamma")


class TrajectoryBackend(Protocol):
    """What a backend provides, all in normalised time s ∈ [0, 1]."""

    def flat(self, s: np.ndarray) -> np.ndarray:
        """d^k/ds^k of [l, γ] for k = 0..3, shape (2, 4, n)."""

    def attitude(self, s: np.ndarray) -> np.ndarray:
        """[ψ − ψ0, dψ/ds], shape (2, n)."""


# Coefficients (rows) of the unit-interval quintic from [p0, p0', p0'', p1 − p0, p1', p1'']
# (columns): quintic_coefficients applied to the unit vectors. The difference p1 − p0 is
# formed first, as quintic_coefficients does: no cancellation between 10·p1 and 10·p0.
_ENDS = np.eye(6)
_ENDS[3, 0] = 1.0  # column 0 (p0) moves both ends: p1 = p0 + (p1 − p0)
_UNIT_QUINTIC = quintic_coefficients(_ENDS[:3], _ENDS[3:], 1.0)


class _Hermite:
    """Piecewise quintic Hermite interpolant of channels given (value, d/ds, d²/ds²)."""

    def __init__(self, nodes: np.ndarray, values: np.ndarray):
        # values: shape (3, C, N): derivative order × channel × node.
        self.nodes = np.asarray(nodes, dtype=float)
        h = np.diff(self.nodes)
        if self.nodes.ndim != 1 or self.nodes.size < 2 or np.any(h <= 0):
            raise ParameterError("nodes", nodes, "must be strictly increasing, 2 or more")
        v = np.asarray(values, dtype=float)
        # Local variable u = (s − s_i)/h: derivatives scale by h^k. The coefficients are
        # linear in both ends' vectors: one product with the unit quintic's matrix.
        scale = h ** np.arange(3)[:, None]
        ends = np.concatenate([v[:, :, :-1], v[:, :, 1:]])
        ends[3] -= ends[0]
        ends *= np.concatenate([scale, scale])[:, None, :]
        self.coef = (_UNIT_QUINTIC @ ends.reshape(6, -1)).reshape(ends.shape)
        self.h = h

    def __call__(self, s: np.ndarray, order: int) -> np.ndarray:
        """Shape (order + 1, C, n)."""
        i = np.clip(np.searchsorted(self.nodes, s, side="right") - 1, 0, self.h.size - 1)
        u = (s - self.nodes[i]) / self.h[i]
        d = quintic_eval(self.coef[:, :, i], u, order=order)
        return d / self.h[i] ** np.arange(order + 1)[:, None, None]


def _flat_time_stack(flat_s: np.ndarray, T: float) -> np.ndarray:
    """(2, 4, n) s-derivatives → Y = [l, γ, l̇, γ̇, l̈, γ̈] (6, n) plus jerk (2, n)."""
    d = flat_s / T ** np.arange(4)[None, :, None]
    return np.concatenate([d[:, 0], d[:, 1], d[:, 2]]), d[:, 3]


def _psi_ss(flat_s: np.ndarray, T: float, phase: str, params: HopperParams) -> np.ndarray:
    """d²ψ/ds² from the flat outputs: I_b ψ̈ = −m u2."""
    Y, _ = _flat_time_stack(flat_s, T)
    _, u2 = phase_inputs(phase, Y, params)
    return -params.m / params.I_b * u2 * T**2


def integrate_attitude(flat, nodes, T, phase, params: HopperParams, dpsi0: float = 0.0):
    """Body angle at ``nodes`` by double integration of ψ̈ = −(m/I_b)·u2 (the Liouvillian part).

    Five-point Gauss–Legendre on each interval, so the error is far below the flat
    outputs' own for smooth u2.

    Parameters
    ----------
    flat : callable
        ``flat(s) -> (2, 4, n)``, s-derivatives of the flat outputs.
    nodes : ndarray, shape (N,)
        Increasing normalised times starting at 0.
    T : float
        Duration, s.
    phase : {"stance", "flight"}
    params : HopperParams
    dpsi0 : float
        Body rate at s = 0, rad/s.

    Returns
    -------
    ndarray, shape (3, N)
        ψ − ψ0, dψ/ds and d²ψ/ds² at the nodes.
    """
    nodes = np.asarray(nodes, dtype=float)
    h = np.diff(nodes)
    sig = (nodes[:-1, None] + h[:, None] * _GL_X[None, :]).ravel()
    acc = _psi_ss(flat(sig), T, phase, params).reshape(h.size, _GL_X.size)
    d_rate = h * (acc @ _GL_W)
    d_pos_extra = h**2 * (acc @ (_GL_W * (1 - _GL_X)))
    rate = dpsi0 * T + np.concatenate([[0.0], np.cumsum(d_rate)])
    pos = np.concatenate([[0.0], np.cumsum(h * rate[:-1] + d_pos_extra)])
    return np.stack([pos, rate, _psi_ss(flat(nodes), T, phase, params)])


class SampledBackend:
    """Flat outputs and body angle sampled at normalised-time nodes.

    Parameters
    ----------
    nodes : array_like, shape (N,)
        Normalised times, strictly increasing from 0 to 1.
    flat : array_like, shape (2, 3, N)
        [l, γ] × [value, d/ds, d²/ds²] at the nodes (s-derivatives, i.e. time derivatives
        times T^k).
    psi : array_like, shape (3, N)
        [ψ − ψ0, dψ/ds, d²ψ/ds²] at the nodes.
    """

    def __init__(self, nodes, flat, psi):
        flat = np.asarray(flat, dtype=float)
        psi = np.asarray(psi, dtype=float)
        nodes = np.asarray(nodes, dtype=float)
        n = nodes.size
        if flat.shape != (2, 3, n):
            raise ParameterError("flat", flat.shape, f"is expected to have shape (2, 3, {n})")
        if psi.shape != (3, n):
            raise ParameterError("psi", psi.shape, f"is expected to have shape (3, {n})")
        if not np.all(np.isfinite(flat)):
            raise ParameterError("flat", "non-finite", "must be finite")
        if not np.all(np.isfinite(psi)):
            raise ParameterError("psi", "non-finite", "must be finite")
        self.nodes = nodes
        self._flat = _Hermite(nodes, flat.transpose(1, 0, 2))
        self._psi = _Hermite(nodes, psi[:, None, :])

    def flat(self, s):
        return self._flat(s, 3).transpose(1, 0, 2)

    def attitude(self, s):
        return self._psi(s, 1)[:, 0]


class SplineBackend:
    """A solve_bvp solution in normalised time.

    Parameters
    ----------
    sol : callable
        ``sol(s) -> Z`` with Z = [y (6), P (6), (ψ, ψ̇, P_ψ, P_ψ̇)] in physical units.
    T : float
        Duration, s.
    weights : tuple of float
        Jerk weights (W_l, W_γ).
    nodes : ndarray
        The solver's mesh, used to tabulate ψ when it is not a solver state.
    attitude_states : bool
        Whether Z carries ψ and ψ̇.
    phase, params, dpsi0
        For the post-hoc integration of ψ.
    """

    def __init__(self, sol, T, weights, nodes, attitude_states, phase, params, dpsi0=0.0):
        self._sol = sol
        self.T = float(T)
        self._winv = 1.0 / np.asarray(weights, dtype=float)
        self._attitude_states = attitude_states
        self.nodes = np.asarray(nodes, dtype=float)
        if not attitude_states:
            psi = integrate_attitude(self.flat, self.nodes, self.T, phase, params, dpsi0)
            self._psi = _Hermite(self.nodes, psi[:, None, :])

    def flat(self, s):
        s = np.atleast_1d(s)
        Z = self._sol(s)
        jerk = -0.5 * self._winv[:, None] * Z[10:12]
        d = np.stack([Z[0:2], Z[2:4], Z[4:6], jerk], axis=1)
        return d * self.T ** np.arange(4)[None, :, None]

    def attitude(self, s):
        s = np.atleast_1d(s)
        if self._attitude_states:
            Z = self._sol(s)
            return np.stack([Z[12], Z[13] * self.T])
        return self._psi(s, 1)[:, 0]


def _count(name: str, n) -> int:
    """A sample count: an integer (not a bool) of at least 2."""
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 2:
        raise ParameterError(name, n, "must be an integer >= 2")
    return int(n)


def derived_channels(
    phase: str, d: np.ndarray, psi: np.ndarray, dpsi: np.ndarray, params: HopperParams, names
) -> dict[str, np.ndarray]:
    """Every channel of :data:`CHANNEL_UNITS` from the flat outputs, through the flatness maps.

    The one place where a trajectory's channels are derived, for :meth:`Trajectory.evaluate`
    and for the library lookup's vectorised answers alike.

    Parameters
    ----------
    phase : {"stance", "flight"}
    d : ndarray, shape (2, 4, ...)
        Time derivatives of [l, γ] up to jerk (m·s⁻ᵏ, rad·s⁻ᵏ), any trailing shape.
    psi, dpsi : ndarray, trailing shape of ``d``
        Body angle (rad) and rate (rad/s): the Liouvillian part, integrated elsewhere.
    params : HopperParams
    names : sequence of str
        Channels to return, already checked against :data:`CHANNELS`.

    Returns
    -------
    dict of str to ndarray
        ``names`` in order, each of the trailing shape of ``d``.
    """
    names = tuple(names)
    out = dict(zip(_FLAT_NAMES, np.concatenate([d[0], d[1]]), strict=True))
    Y = np.concatenate([d[:, 0], d[:, 1], d[:, 2]])
    p = params
    u1, u2 = phase_inputs(phase, Y, p)
    out["psi"], out["dpsi"] = psi, dpsi
    out["ddpsi"] = -p.m / p.I_b * u2
    if "dddpsi" in names:
        out["dddpsi"] = -p.m / p.I_b * phase_input_rate(phase, Y, d[:, 3], p)
    out["u1"], out["u2"] = u1, u2
    out["F"], out["tau"] = p.m * u1, p.m * u2
    if phase == "stance":
        out["F_act"] = actuator_force(Y, p, u1)
        if "grf_n" in names or "grf_t" in names:
            out["grf_n"], out["grf_t"] = ground_reaction(Y, p, (u1, u2))
    else:
        zero = np.zeros_like(u1)
        out["F_act"], out["grf_n"], out["grf_t"] = zero, zero, zero
    return {c: out[c] for c in names}


class Trajectory:
    """A planned stance or flight phase, evaluable at any time in [0, T].

    Parameters
    ----------
    backend : TrajectoryBackend
    duration : float
        T, s.
    params : HopperParams
    phase : {"stance", "flight"}
    psi0 : float
        Body angle at t = 0, rad.

    Examples
    --------
    >>> t, ch = traj.sample(101)          # doctest: +SKIP
    >>> traj("F", 0.1)                    # leg force at t = 0.1 s, N  # doctest: +SKIP
    """

    def __init__(self, backend, duration, params: HopperParams, phase: str, psi0: float = 0.0):
        if phase not in ("stance", "flight"):
            raise ParameterError("phase", phase, "must be 'stance' or 'flight'")
        self.backend = backend
        self.duration = check_positive("duration", duration)
        self.params = params
        self.phase = phase
        self.psi0 = real("psi0", psi0)

    def _s(self, t, extrapolate: bool) -> np.ndarray:
        try:
            t = np.atleast_1d(real_array("t", t))
        except ParameterError as exc:
            raise ExtrapolationError(f"`t` must be finite real numbers, but got {t!r}.") from exc
        if not extrapolate:
            eps = 1e-12 * self.duration
            bad = (t < -eps) | (t > self.duration + eps)
            if np.any(bad):
                raise ExtrapolationError(
                    f"`t` must lie in [0, {self.duration:.6g}] s, but got {float(t[bad][0])!r}; "
                    "pass extrapolate=True to evaluate outside."
                )
            t = np.clip(t, 0.0, self.duration)
        return t / self.duration

    def flat(self, t, extrapolate: bool = False) -> np.ndarray:
        """Time derivatives of [l, γ] up to jerk, shape (2, 4, n): m·s⁻ᵏ and rad·s⁻ᵏ."""
        s = self._s(t, extrapolate)
        return self.backend.flat(s) / self.duration ** np.arange(4)[None, :, None]

    def evaluate(self, t, channels=None, extrapolate: bool = False) -> dict[str, np.ndarray]:
        """Named channels at times ``t`` (s); see :data:`CHANNEL_UNITS` for names and units.

        Parameters
        ----------
        t : float or array_like
            Times in [0, T], s.
        channels : sequence of str, optional
            Default: all of :data:`CHANNELS`.
        extrapolate : bool
            Allow times outside [0, T].
        """
        names = CHANNELS if channels is None else tuple(channels)
        unknown = [c for c in names if c not in CHANNEL_UNITS]
        if unknown:
            raise ParameterError("channels", unknown, f"must be among {CHANNELS}")
        s = self._s(t, extrapolate)
        d = self.backend.flat(s) / self.duration ** np.arange(4)[None, :, None]
        att = self.backend.attitude(s)
        return derived_channels(
            self.phase, d, self.psi0 + att[0], att[1] / self.duration, self.params, names
        )

    def __call__(self, channel: str, t, extrapolate: bool = False) -> np.ndarray:
        """One channel at times ``t``; a scalar time gives a shape-(1,) array."""
        return self.evaluate(t, (channel,), extrapolate)[channel]

    def uniform_times(self, n: int = DEFAULT_SAMPLES) -> np.ndarray:
        """``n`` equally spaced times from 0 to T inclusive, s."""
        return np.linspace(0.0, self.duration, _count("n", n))

    def sample(self, n: int = DEFAULT_SAMPLES, channels=None):
        """Channels on a uniform grid: ``(t, {name: values})``."""
        t = self.uniform_times(n)
        return t, self.evaluate(t, channels)

    def resampled(self, n: int = DEFAULT_SAMPLES) -> Trajectory:
        """This trajectory as a :class:`SampledBackend` on ``n`` uniform nodes."""
        s = np.linspace(0.0, 1.0, _count("n", n))
        flat = self.backend.flat(s)
        att = self.backend.attitude(s)
        psi = np.stack([att[0], att[1], _psi_ss(flat, self.duration, self.phase, self.params)])
        backend = SampledBackend(s, flat[:, :3], psi)
        return Trajectory(backend, self.duration, self.params, self.phase, self.psi0)

    def __repr__(self) -> str:
        return (
            f"Trajectory(phase={self.phase!r}, duration={self.duration:.6g} s, "
            f"backend={type(self.backend).__name__})"
        )
