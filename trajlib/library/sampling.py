"""Array kernels of the lookup: boundary correction, body-angle quadrature, Hermite sampling.

Pure NumPy on stacked arrays, vectorised over any leading (query-point) axes; nothing here
knows about libraries, HTTP or trajectories.

Boundary correction
    In normalised time s = t/T the interpolated flat outputs miss the queried boundary
    conditions by e₀ (at s = 0) and e₁ (at s = 1) in value, d/ds and d²/ds². Adding the
    quintic q(s) with q⁽ᵏ⁾(0) = e₀ₖ, q⁽ᵏ⁾(1) = e₁ₖ (k = 0..2) removes the mismatch at both
    ends and changes nothing else about the interpolant's smoothness. ``correction_basis``
    tabulates the six such quintics once, so a correction is one matrix product.

Body angle
    ψ is the Liouvillian part: ψ'' = −(m/I_b)·u2·T² in s. ``integrate_attitude_nodes``
    integrates it twice from the nodal values of ψ'' and ψ''' with the cubic-Hermite
    (corrected trapezoid) rule, which is exact for cubic ψ'' and fourth order otherwise.
"""

from __future__ import annotations

import numpy as np

from ..planning.quintic import quintic_coefficients, quintic_eval

__all__ = [
    "correction_basis",
    "integrate_attitude_nodes",
    "hermite_sample",
]


def correction_basis(s: np.ndarray, order: int = 3) -> np.ndarray:
    """The six boundary quintics and their s-derivatives at ``s``.

    Parameters
    ----------
    s : ndarray, shape (n,)
        Normalised times in [0, 1].
    order : int
        Highest derivative.

    Returns
    -------
    ndarray, shape (6, order + 1, n)
        Row j is the quintic whose boundary vector [q(0), q'(0), q''(0), q(1), q'(1),
        q''(1)] is the j-th unit vector.
    """
    unit = np.eye(6)
    coef = quintic_coefficients(unit[:3], unit[3:], 1.0)  # (6 coefficients, 6 basis)
    return np.moveaxis(quintic_eval(coef[:, :, None], np.asarray(s, dtype=float), order), 1, 0)


def integrate_attitude_nodes(
    f: np.ndarray, df: np.ndarray, h: np.ndarray, rate0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """ψ − ψ0 and dψ/ds at the nodes from ψ'' and ψ''' there.

    Parameters
    ----------
    f, df : ndarray, shape (..., N)
        d²ψ/ds² and d³ψ/ds³ at the nodes (rad).
    h : ndarray, shape (N − 1,)
        Node spacing in s.
    rate0 : ndarray, shape (...)
        dψ/ds at s = 0 (ψ̇0·T, rad).

    Returns
    -------
    pos, rate : ndarray, shape (..., N)
    """
    fa, fb, da, db = f[..., :-1], f[..., 1:], df[..., :-1], df[..., 1:]
    d_rate = h / 2 * (fa + fb) + h**2 / 12 * (da - db)
    rate = np.empty(f.shape)
    rate[..., 0] = 0.0
    np.cumsum(d_rate, axis=-1, out=rate[..., 1:])
    rate += rate0[..., None]
    # ∫₀ʰ (h − τ) f dτ of the cubic Hermite f: h²(7 f_a + 3 f_b)/20 + h³(f'_a/20 − f'_b/30).
    d_pos = h * rate[..., :-1] + h**2 * (7 * fa + 3 * fb) / 20 + h**3 * (da / 20 - db / 30)
    pos = np.empty(f.shape)
    pos[..., 0] = 0.0
    np.cumsum(d_pos, axis=-1, out=pos[..., 1:])
    return pos, rate


def hermite_sample(nodes: np.ndarray, values: np.ndarray, s: np.ndarray, order: int) -> np.ndarray:
    """Piecewise quintic Hermite interpolation at per-point times.

    Parameters
    ----------
    nodes : ndarray, shape (N,)
        Strictly increasing normalised times.
    values : ndarray, shape (m, C, 3, N)
        Value, d/ds and d²/ds² of C channels at the nodes, for m points.
    s : ndarray, shape (m, n)
        Where to evaluate, in [nodes[0], nodes[-1]].
    order : int
        Highest derivative returned.

    Returns
    -------
    ndarray, shape (m, C, order + 1, n)
        d^k/ds^k, k = 0..order. Identical to :class:`trajlib.SampledBackend` on the same
        nodes: the interval of a time on a node is the one to its right.
    """
    h_all = np.diff(nodes)
    i = np.clip(np.searchsorted(nodes, s, side="right") - 1, 0, h_all.size - 1)  # (m, n)
    h = h_all[i]
    rows = np.arange(values.shape[0])[:, None]
    a = values[rows, :, :, i]  # (m, n, C, 3)
    b = values[rows, :, :, i + 1]
    a, b = np.moveaxis(a, -1, 0), np.moveaxis(b, -1, 0)  # (3, m, n, C)
    coef = quintic_coefficients(a, b, h[..., None])  # local variable u = (s − s_i)/h
    u = ((s - nodes[i]) / h)[..., None]
    scale = h[None, ..., None] ** np.arange(order + 1)[:, None, None, None]
    d = quintic_eval(coef, u, order) / scale
    return np.moveaxis(d, (0, 3), (2, 1))  # (m, C, order + 1, n)
