"""The answer of a stance lookup as arrays, and the steps shared by every source of one.

:func:`serve_nodes` turns node data of m stance plans (the corrected interpolation of a
library, or a fresh solve) into the channels served at the requested times, with the
feasibility of those samples; :func:`sample_times` checks and normalises the requested
times; :func:`trajlib.model.params.real_array` is the strict number check applied throughout.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from functools import reduce

import numpy as np

from ..model.errors import ParameterError
from ..model.params import real_array
from ..planning.feasibility import MARGIN_CHANNELS, extremes, margins_from_extremes
from ..planning.trajectory import SampledBackend, Trajectory, derived_channels
from .sampling import hermite_sample, integrate_attitude_nodes
from .schema import ERROR_CHANNELS

__all__ = [
    "StanceAnswer",
    "serve_nodes",
    "sample_times",
    "MIN_SAMPLES",
    "MAX_SAMPLES",
    "TIME_TOLERANCE",
]

TIME_TOLERANCE = 1e-12  # relative slack on t ∈ [0, T] for explicit times
MIN_SAMPLES = 2  # a sample count covers both ends
MAX_SAMPLES = 10_001  # samples per point: caps the work and the answer's size


@dataclass(frozen=True)
class StanceAnswer:
    """Boundary-exact answers at m points, as arrays.

    Attributes
    ----------
    duration : ndarray, shape (m,)
        Stance time T, s.
    t : ndarray, shape (m, n)
        Sample times from touchdown, s.
    channels : dict of str to ndarray, shape (m, n)
        The channels asked for (units in :data:`trajlib.CHANNEL_UNITS`).
    cell : ndarray, shape (m, d), int
        Lower-corner index of each point's cell.
    feasible : ndarray, shape (m,), bool
        Every corner of the cell is feasible and the served samples meet every margin.
    margins : dict of str to ndarray, shape (m,)
        Margins of the served samples (interior samples; NaN where there are none).
    cell_margins : dict of str to ndarray, shape (m,)
        The smallest margin over the cell's corners.
    error : ndarray, shape (m, len(ERROR_CHANNELS))
        The library's held-out error estimate of the cell; NaN where it has none.
    s_nodes : ndarray, shape (N,)
        The library's normalised-time nodes.
    flat_nodes : ndarray, shape (m, 2, 4, N)
        Corrected d^k/ds^k of [l, γ] at the nodes.
    psi_nodes : ndarray, shape (m, 3, N)
        ψ − ψ0, dψ/ds, d²ψ/ds² at the nodes (rad).
    psi0 : ndarray, shape (m,)
        Body angle at touchdown, rad.
    passed : ndarray, shape (m,), bool
        The served samples meet every margin (True where unchecked).
    source : str
        ``"library"`` or ``"solver"``.
    """

    duration: np.ndarray
    t: np.ndarray
    channels: dict[str, np.ndarray]
    cell: np.ndarray
    feasible: np.ndarray
    margins: dict[str, np.ndarray]
    cell_margins: dict[str, np.ndarray]
    error: np.ndarray
    s_nodes: np.ndarray
    flat_nodes: np.ndarray
    psi_nodes: np.ndarray
    psi0: np.ndarray
    passed: np.ndarray
    source: str = "library"

    def trajectory(self, i: int, params) -> Trajectory:
        """Point ``i``'s answer as a :class:`~trajlib.Trajectory` (quintic Hermite on the nodes)."""
        backend = SampledBackend(self.s_nodes, self.flat_nodes[i, :, :3], self.psi_nodes[i])
        return Trajectory(backend, float(self.duration[i]), params, "stance", float(self.psi0[i]))

    def error_estimate(self, i: int) -> dict[str, float | None]:
        """Point ``i``'s error estimate per channel of ERROR_CHANNELS (None: no estimate)."""
        return {
            ch: (float(v) if np.isfinite(v) else None)
            for ch, v in zip(ERROR_CHANNELS, self.error[i], strict=True)
        }


def sample_times(nodes: np.ndarray, T: np.ndarray, samples, times) -> np.ndarray | None:
    """Normalised sample times, shape (m, n); None for the nodes themselves.

    Parameters
    ----------
    nodes : ndarray, shape (N,)
        The normalised-time nodes of the answer.
    T : ndarray, shape (m,)
        Durations, s.
    samples : int or None
        Uniform samples over [0, T], ends included.
    times : array_like or None
        Explicit times from touchdown, s, each in [0, T] of every point.

    Raises
    ------
    ParameterError
        Naming ``samples`` or ``times``.
    """
    if times is not None:
        if samples is not None:
            raise ParameterError("times", times, "cannot be given together with `samples`")
        t = real_array("times", times)
        if t.ndim != 1 or not 1 <= t.size <= MAX_SAMPLES:
            raise ParameterError("times", t.shape, f"must be a list of 1 to {MAX_SAMPLES} times, s")
        s = t[None, :] / T[:, None]
        bad = (s < -TIME_TOLERANCE) | (s > 1 + TIME_TOLERANCE)
        if np.any(bad):
            i, j = np.argwhere(bad)[0]
            raise ParameterError(
                "times", float(t[j]), f"must lie in [0, T = {float(T[i])!r}] s (point {int(i)})"
            )
        return np.minimum(np.maximum(s, 0.0), 1.0)
    if samples is None:
        return None
    if isinstance(samples, bool) or not isinstance(samples, numbers.Integral):
        raise ParameterError("samples", samples, "must be an integer")
    if not MIN_SAMPLES <= int(samples) <= MAX_SAMPLES:
        raise ParameterError("samples", samples, f"must lie in [{MIN_SAMPLES}, {MAX_SAMPLES}]")
    n = int(samples)
    uniform = np.linspace(0.0, 1.0, n)
    if n == nodes.size and np.array_equal(nodes, uniform):
        return None
    return np.broadcast_to(uniform, (T.size, n))


def serve_nodes(
    nodes: np.ndarray,
    T: np.ndarray,
    flat: np.ndarray,
    psi_lin: np.ndarray,
    dddpsi_lin: np.ndarray,
    params,
    names: tuple[str, ...],
    *,
    psi0: np.ndarray,
    dpsi0: np.ndarray,
    s: np.ndarray | None,
    cell: np.ndarray | None,
    cell_feasible: np.ndarray,
    cell_margins: dict[str, np.ndarray],
    error: np.ndarray,
    source: str = "library",
    uniform_samples: bool = False,
) -> StanceAnswer:
    """Channels and feasibility of m stance plans given at the nodes.

    Parameters
    ----------
    nodes : ndarray, shape (N,)
    T : ndarray, shape (m,)
        Durations, s.
    flat : ndarray, shape (m, 2, 4, N)
        d^k/ds^k of [l, γ] at the nodes, k = 0..3: the plan's flat outputs.
    psi_lin, dddpsi_lin : ndarray, shapes (m, 3, N) and (m, N)
        A reference body angle without the touchdown drift (ψ − ψ0 − ψ̇0·T·s, dψ/ds −
        ψ̇0·T, d²ψ/ds²) and its d³ψ/ds³, whose ψ'' may differ from the plan's: the
        double integral of the difference is added by quadrature, so a reference equal
        to the plan's own is returned unchanged.
    params : HopperParams
    names : tuple of str
        Channels to serve.
    psi0, dpsi0 : ndarray, shape (m,)
        Body angle (rad) and rate (rad/s) at touchdown.
    s : ndarray, shape (m, n), or None
        Normalised sample times (:func:`sample_times`); None serves the nodes.
    cell, cell_feasible, cell_margins, error, source
        Passed through to the answer (``cell_feasible`` is and-ed into ``feasible``).
    uniform_samples : bool
        ``s`` is a uniform grid from 0 to 1 (its ends are the stance's ends).
    """
    m, N = T.size, nodes.size
    p = params
    wanted = tuple(dict.fromkeys(names + MARGIN_CHANNELS + ("ddpsi", "dddpsi")))
    powers = T[:, None] ** np.arange(4)[None, :]  # (m, 4)
    Yn = (flat / powers[:, None, :, None]).transpose(1, 2, 0, 3)  # (2, 4, m, N)
    ch = derived_channels("stance", Yn, 0.0, 0.0, p, wanted)
    # ψ'' = −(m/I_b)·u2·T² is nonlinear in the flat outputs, but its double integral is
    # linear in ψ'': the reference integrates its own ψ'' exactly, and the quadrature
    # only integrates the difference (zero at a library node).
    f = ch["ddpsi"] * (T**2)[:, None]
    extra_pos, extra_rate = integrate_attitude_nodes(
        f - psi_lin[:, 2], ch["dddpsi"] * (T**3)[:, None] - dddpsi_lin, np.diff(nodes), 0.0 * T
    )
    drift = (dpsi0 * T)[:, None]
    pos = psi_lin[:, 0] + extra_pos + drift * nodes
    rate = psi_lin[:, 1] + extra_rate + drift
    psi_nodes = np.stack([pos, rate, f], axis=1)  # (m, 3, N)
    uniform = s is None or uniform_samples
    if s is None:
        s = np.broadcast_to(nodes, (m, N))
        ch["psi"], ch["dpsi"] = psi0[:, None] + pos, rate / T[:, None]
    else:
        values = np.concatenate([flat[:, :, :3], psi_nodes[:, None]], axis=1)  # (m, 3, 3, N)
        v = hermite_sample(nodes, values, s, 3)  # (m, 3, 4, n)
        d = (v[:, :2] / powers[:, None, :, None]).transpose(1, 2, 0, 3)
        psi, dpsi = psi0[:, None] + v[:, 2, 0], v[:, 2, 1] / T[:, None]
        ch = derived_channels("stance", d, psi, dpsi, p, wanted)
    # Feasibility of what is served, on the interior samples.
    if uniform:  # the ends are the first and last samples
        inner = {c: ch[c][:, 1:-1] for c in MARGIN_CHANNELS}
        margins = margins_from_extremes(extremes("stance", inner, p), p)
    else:
        interior = (s > TIME_TOLERANCE) & (s < 1 - TIME_TOLERANCE)
        margins = margins_from_extremes(extremes("stance", ch, p, interior), p)
    passed = ~(reduce(np.fmin, margins.values()) < 0)  # NaN (unchecked) passes
    return StanceAnswer(
        duration=T,
        t=s * T[:, None],
        channels={c: ch[c] for c in names},
        cell=cell,
        feasible=cell_feasible & passed,
        margins=margins,
        cell_margins=cell_margins,
        error=error,
        s_nodes=nodes,
        flat_nodes=flat,
        psi_nodes=psi_nodes,
        psi0=psi0,
        passed=passed,
        source=source,
    )
