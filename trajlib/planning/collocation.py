"""Chebyshev collocation with Newton's method for smooth two-point BVPs.

The stance Hamiltonian system is analytic on a short interval, so a single global
polynomial converges spectrally: 17–33 Chebyshev–Gauss–Lobatto nodes reach residuals far
below solve_bvp's at a fraction of its cost (see bench/bench_solver.py). This module is
generic; :mod:`trajlib.planning.bvp` supplies the stance system.

Formulation, in normalised time s ∈ [0, 1] with unknown nodal values Z (n × (N+1)) and,
for a free final time, the duration T:

* the ODE Z′ = T f(Z) is imposed at every node;
* each component's ODE is imposed at N of the N+1 nodes, as a degree-N polynomial needs:
  components fixed at s = 0 drop their row at s = 0 for that condition, the others drop
  their row at s = 1 and carry the conditions at s = 1 (row replacement; requires as
  many conditions as components);
* a free T adds one scalar condition (H(1) = 0) and one unknown.

Accuracy is checked afterwards on the θ-midpoints between nodes, as the relative residual
|Z′ − T f| / (1 + max|T f| + max|Z|) per component: solve_bvp's normalisation, taken over
each component's scale. (A pure rate scale fails for a large constant costate, whose
spectral derivative carries round-off of N²·ε·|Z|.) If it exceeds ``tol`` the solve is
repeated on a finer polynomial, warm-started from the coarse one.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.linalg
from threadpoolctl import ThreadpoolController

from ..model.errors import SolveTimeout

_log = logging.getLogger(__name__)
__all__ = [
    "cgl_nodes",
    "cheb_diff_matrix",
    "ChebyshevInterpolant",
    "CollocationResult",
    "solve_collocation",
    "DEGREES",
    "clenshaw_curtis_weights",
]

DEGREES = (16, 28, 40, 56, 64)  # polynomial degrees tried in turn
MAX_NEWTON = 25  # Newton iterations per degree
NEWTON_STEP_TOL = 1e-10  # converged when max |Δx| / (1 + |x|) falls below this
QUADRATIC_STOP = 1e-6  # a full step this small ends the iteration (error ~ step²)
MAX_HALVINGS = 10  # line-search step halvings
# The dense Newton systems are a few hundred unknowns: one BLAS thread is fastest, and
# several threads oversubscribe the cores when solves already run in parallel processes.
_BLAS_THREADS = 1
_threadpools: ThreadpoolController | None = None


def _single_threaded_blas():
    global _threadpools
    if _threadpools is None:
        _threadpools = ThreadpoolController()
    return _threadpools.limit(limits=_BLAS_THREADS, user_api="blas")


def cgl_nodes(N: int) -> np.ndarray:
    """N+1 Chebyshev–Gauss–Lobatto nodes on [0, 1], increasing."""
    return (1 - np.cos(np.pi * np.arange(N + 1) / N)) / 2


def _bary_weights(N: int) -> np.ndarray:
    w = (-1.0) ** np.arange(N + 1)
    w[0] *= 0.5
    w[-1] *= 0.5
    return w


def cheb_diff_matrix(N: int) -> np.ndarray:
    """Differentiation matrix on :func:`cgl_nodes` (d/ds on [0, 1]), shape (N+1, N+1)."""
    x = cgl_nodes(N)
    w = _bary_weights(N)
    dx = x[:, None] - x[None, :]
    np.fill_diagonal(dx, 1.0)
    D = (w[None, :] / w[:, None]) / dx
    np.fill_diagonal(D, 0.0)
    np.fill_diagonal(D, -D.sum(axis=1))
    return D


class ChebyshevInterpolant:
    """The polynomial through nodal values on CGL nodes, evaluated by the barycentric formula.

    Parameters
    ----------
    values : ndarray, shape (n, N+1)
        Values at :func:`cgl_nodes` (N).
    """

    def __init__(self, values: np.ndarray):
        self.values = np.asarray(values, dtype=float)
        self.N = self.values.shape[1] - 1
        self.nodes = cgl_nodes(self.N)
        self._w = _bary_weights(self.N)

    def matrix(self, s) -> np.ndarray:
        """Interpolation matrix from nodal values to points ``s``, shape (len(s), N+1)."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        d = s[:, None] - self.nodes[None, :]
        exact = d == 0
        d[exact] = 1.0
        c = self._w[None, :] / d
        M = c / c.sum(axis=1, keepdims=True)
        rows = exact.any(axis=1)
        M[rows] = exact[rows].astype(float)
        return M

    def __call__(self, s) -> np.ndarray:
        """Values at ``s``, shape (n, len(s))."""
        return self.values @ self.matrix(s).T


@dataclass
class CollocationResult:
    """Outcome of :func:`solve_collocation`.

    ``status`` follows solve_bvp's codes: 0 converged, 1 not accurate at the largest
    degree, 2 singular Jacobian, 3 Newton did not converge.
    """

    status: int
    message: str
    Z: np.ndarray
    T: float
    niter: int
    residual: float
    bc_residual: float

    @property
    def interpolant(self) -> ChebyshevInterpolant:
        return ChebyshevInterpolant(self.Z)

    @property
    def nodes(self) -> np.ndarray:
        return cgl_nodes(self.Z.shape[1] - 1)


@lru_cache(maxsize=16)
def _discretisation_D(N):
    return cheb_diff_matrix(N)


@lru_cache(maxsize=32)
def _discretisation(N, n, left, right, free_time):
    return _Discretisation(N, n, left, right, free_time)


class _Discretisation:
    def __init__(self, N, n, left, right, free_time):
        self.N, self.n, self.m = N, n, N + 1
        self.D = _discretisation_D(N)
        self.KD = np.kron(np.eye(n), self.D)
        self.left = np.asarray(left, dtype=int)
        self.right = np.asarray(right, dtype=int)
        others = np.setdiff1d(np.arange(n), self.left)
        if self.left.size + self.right.size != n or others.size != self.right.size:
            raise ValueError(
                f"need one boundary condition per component: {n} components, "
                f"{self.left.size} left and {self.right.size} right conditions"
            )
        self.right_rows = others  # components whose s = 1 row carries a right condition
        self.free = free_time
        self.bc_rows = np.concatenate([self.left * self.m, others * self.m + N])
        self.bc_cols = np.concatenate([self.left * self.m, self.right * self.m + N])
        i, k, j = np.meshgrid(np.arange(n), np.arange(n), np.arange(self.m), indexing="ij")
        self.blk_rows = (i * self.m + j).ravel()
        self.blk_cols = (k * self.m + j).ravel()


def solve_collocation(
    rhs: Callable[[np.ndarray], np.ndarray],
    jac: Callable[[np.ndarray], np.ndarray],
    bc_left: tuple[np.ndarray, np.ndarray],
    bc_right: tuple[np.ndarray, np.ndarray],
    guess: Callable[[np.ndarray], np.ndarray],
    T: float,
    free_time: bool,
    terminal: tuple[Callable, Callable] | None = None,
    tol: float = 1e-6,
    deadline: float = np.inf,
    degrees: tuple[int, ...] = DEGREES,
) -> CollocationResult:
    """Solve Z′(s) = T·rhs(Z) on [0, 1] with separated boundary conditions.

    Parameters
    ----------
    rhs : callable
        ``rhs(Z) -> (n, m)``, the physical-time right-hand side at m points.
    jac : callable
        ``jac(Z) -> (n, n, m)``, its Jacobian.
    bc_left, bc_right : (indices, values)
        Components fixed at s = 0 and s = 1 and their values.
    guess : callable
        ``guess(s) -> (n, len(s))``, the initial guess.
    T : float
        Duration (fixed) or its initial guess (free), s.
    free_time : bool
    terminal : (h, grad_h), optional
        With a free time: the scalar condition h(Z(1)) = 0 and its gradient (n,).
    tol : float
        Relative ODE residual required (solve_bvp's normalisation).
    deadline : float
        ``time.perf_counter()`` value after which :class:`SolveTimeout` is raised.
    degrees : tuple of int
        Polynomial degrees tried in turn.
    """
    with _single_threaded_blas():
        return _solve(
            rhs, jac, bc_left, bc_right, guess, T, free_time, terminal, tol, deadline, degrees
        )


def _solve(rhs, jac, bc_left, bc_right, guess, T, free_time, terminal, tol, deadline, degrees):
    li, lv = (np.asarray(a) for a in bc_left)
    ri, rv = (np.asarray(a) for a in bc_right)
    n = li.size + ri.size  # one boundary condition per state (checked by _Discretisation)
    total_iter = 0
    status, message = 1, "residual above tol at the largest degree"
    Z = None
    res = np.inf
    for N in degrees:
        disc = _discretisation(N, n, tuple(li.tolist()), tuple(ri.tolist()), free_time)
        s = cgl_nodes(N)
        Z = guess(s) if Z is None else ChebyshevInterpolant(Z)(s)
        Z, T, it, ok, msg = _newton(disc, rhs, jac, lv, rv, Z, T, terminal, deadline)
        total_iter += it
        if not ok:
            status, message = (2 if "singular" in msg else 3), msg
            break
        res = _residual(Z, T, rhs, N)
        _log.debug("degree %d: residual %.3e after %d Newton iterations", N, res, it)
        if res <= tol:
            status, message = 0, f"converged at degree {N}"
            break
    bc_res = max(np.max(np.abs(Z[li, 0] - lv)), np.max(np.abs(Z[ri, -1] - rv)))
    if free_time and terminal is not None:
        bc_res = max(bc_res, abs(float(terminal[0](Z[:, -1]))))
    return CollocationResult(status, message, Z, float(T), total_iter, float(res), float(bc_res))


def _residual(Z, T, rhs, N) -> float:
    interp = ChebyshevInterpolant(Z)
    theta = np.pi * (np.arange(N) + 0.5) / N
    s = (1 - np.cos(theta)) / 2
    M = interp.matrix(s)
    Zs = Z @ M.T
    dZs = (Z @ _discretisation_D(N).T) @ M.T
    f = T * rhs(Zs)
    scale = 1 + np.max(np.abs(f), axis=1) + np.max(np.abs(Z), axis=1)
    return float(np.max(np.abs(dZs - f) / scale[:, None]))


def _assemble(disc, rhs, jac, lv, rv, Z, T, terminal, want_jac=True):
    n, m, N = disc.n, disc.m, disc.N
    F = rhs(Z)
    R = Z @ disc.D.T - T * F
    R[disc.left, 0] = Z[disc.left, 0] - lv
    R[disc.right_rows, N] = Z[disc.right, N] - rv
    r = R.ravel()
    if disc.free:
        r = np.append(r, terminal[0](Z[:, N]))
    if not want_jac:
        return r, None
    size = n * m + int(disc.free)
    A = np.zeros((size, size))
    A[: n * m, : n * m] = disc.KD
    A[disc.blk_rows, disc.blk_cols] -= T * jac(Z).ravel()
    if disc.free:
        A[: n * m, -1] = -F.ravel()
        A[-1, np.arange(n) * m + N] = terminal[1](Z[:, N])
    A[disc.bc_rows] = 0.0
    A[disc.bc_rows, disc.bc_cols] = 1.0
    return r, A


def _newton(disc, rhs, jac, lv, rv, Z, T, terminal, deadline):
    """Damped Newton; the line search measures each residual row against its own scale.

    Rows mix states (~1) and costates (~1e6), so the plain 2-norm is blind to the state
    rows. Each row is divided by 1 + Σ_j |A_ij x_j| (the size of its terms) at the start
    of the iteration.
    """
    n, m = disc.n, disc.m

    def pack(Z, T):
        return np.append(Z.ravel(), T) if disc.free else Z.ravel()

    def unpack(x):
        return x[: n * m].reshape(n, m), (x[-1] if disc.free else T)

    x = pack(Z, T)
    r, A = _assemble(disc, rhs, jac, lv, rv, Z, T, terminal)
    for it in range(1, MAX_NEWTON + 1):
        weight = 1.0 / (1.0 + np.abs(A) @ np.abs(x))
        if time.perf_counter() > deadline:
            raise SolveTimeout("collocation solve exceeded its time limit")
        try:
            # Rows mix states (~1) and costates (~1e6): the raw condition number is
            # ~1e17 by scaling alone, which partial pivoting tolerates.
            dx = scipy.linalg.lu_solve(
                scipy.linalg.lu_factor(A, check_finite=False), -r, check_finite=False
            )
        except (np.linalg.LinAlgError, scipy.linalg.LinAlgError):
            return Z, T, it, False, "singular Jacobian"
        if not np.all(np.isfinite(dx)):
            return Z, T, it, False, "singular Jacobian (non-finite step)"
        step = np.max(np.abs(dx) / (1 + np.abs(x)))
        if step < NEWTON_STEP_TOL:
            return Z, T, it, True, "converged"
        norm = np.linalg.norm(weight * r)
        alpha = 1.0
        for _ in range(MAX_HALVINGS):
            x_new = x + alpha * dx
            Zn, Tn = unpack(x_new)
            if not disc.free or Tn > 0:
                r_new, _ = _assemble(disc, rhs, jac, lv, rv, Zn, Tn, terminal, want_jac=False)
                norm_new = np.linalg.norm(weight * r_new)
                if np.isfinite(norm_new) and norm_new <= norm:
                    break
            alpha /= 2
        else:
            return Z, T, it, False, "line search failed"
        x = x_new
        Z, T = unpack(x)
        if alpha == 1.0 and step < QUADRATIC_STOP:
            # Newton converges quadratically here: the error left is about step², far
            # below NEWTON_STEP_TOL, so one more factorisation would only confirm it.
            # (The residual check on the θ-midpoints still guards the result.)
            return Z, T, it, True, "converged"
        r, A = _assemble(disc, rhs, jac, lv, rv, Z, T, terminal)
    return Z, T, MAX_NEWTON, False, "Newton iteration did not converge"


def clenshaw_curtis_weights(N: int) -> np.ndarray:
    """Quadrature weights on :func:`cgl_nodes` (N) for ∫₀¹ f ds, exact for degree ≤ N.

    Clenshaw–Curtis (Trefethen, *Spectral Methods in MATLAB*, ``clencurt``), mapped to
    [0, 1]; the weights are symmetric, so the order of the nodes does not matter.
    """
    if int(N) < 1:
        raise ValueError(f"`N` is expected to be >= 1, but got {N!r}.")
    N = int(N)
    theta = np.pi * np.arange(N + 1) / N
    w = np.zeros(N + 1)
    v = np.ones(N - 1)
    inner = theta[1:-1]
    if N % 2 == 0:
        w[0] = w[N] = 1.0 / (N**2 - 1)
        for k in range(1, N // 2):
            v -= 2 * np.cos(2 * k * inner) / (4 * k**2 - 1)
        v -= np.cos(N * inner) / (N**2 - 1)
    else:
        w[0] = w[N] = 1.0 / N**2
        for k in range(1, (N - 1) // 2 + 1):
            v -= 2 * np.cos(2 * k * inner) / (4 * k**2 - 1)
    w[1:-1] = 2 * v / N
    return w / 2
