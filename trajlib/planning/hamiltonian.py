"""The stance Hamiltonian system: right-hand side, boundary conditions and Jacobians.

The state is [y, ẏ, ÿ] per flat output and the costates P of each; see
:mod:`.bvp` for the cost and the optimality conditions.
"""

from __future__ import annotations

import time

import numpy as np

from ..model.errors import SolveTimeout
from ..model.flatness import (
    effort,
    effort_gradient,
    effort_hessian,
    stance_inputs,
    u2_gradient,
    u2_hessian,
)
from .stance_problem import StanceProblem

__all__ = ["StanceSystem"]

# --- the Hamiltonian system -----------------------------------------------------------


class StanceSystem:
    """Right-hand side, boundary conditions and their Jacobians for solve_bvp."""

    def __init__(self, problem: StanceProblem, deadline: float):
        self.pr = problem
        self.p = problem.params
        self.W = problem.weights
        self.winv = 1.0 / self.W
        self.rho_u = problem.cost.rho_u
        self.rho_t = problem.rho_t
        self.att = problem.attitude is not None
        self.n = 16 if self.att else 12
        self.kappa = self.p.m / self.p.I_b
        self.deadline = deadline

    def _check_clock(self):
        if time.perf_counter() > self.deadline:
            raise SolveTimeout("stance solve exceeded its time limit")

    def T(self, p):
        return p[0] if self.pr.free_time else self.pr.T

    def physical_rhs(self, Z):
        y, P = Z[:6], Z[6:12]
        w = -0.5 * self.winv[:, None] * P[4:6]
        dP = np.concatenate([np.zeros_like(P[0:2]), -P[0:2], -P[2:4]])
        if self.rho_u:
            dP = dP - self.rho_u * effort_gradient(y, self.p)
        parts = [y[2:4], y[4:6], w, dP]
        if self.att:
            _, u2 = stance_inputs(y, self.p)
            parts[3] = dP + self.kappa * Z[15] * u2_gradient(y, self.p)
            parts += [Z[13:14], -self.kappa * u2[None], np.zeros_like(Z[14:15]), -Z[14:15]]
        return np.concatenate(parts)

    def fun(self, s, Z, p=None):
        self._check_clock()
        return self.T(p) * self.physical_rhs(Z)

    def fun_jac(self, s, Z, p=None):
        self._check_clock()
        T = self.T(p)
        J = T * self.physical_jac(Z)
        if self.pr.free_time:
            return J, self.physical_rhs(Z)[:, None, :]
        return J

    def physical_jac(self, Z):
        m = Z.shape[1]
        J = np.zeros((self.n, self.n, m))
        i2 = np.arange(2)
        J[i2, 2 + i2] = 1.0
        J[2 + i2, 4 + i2] = 1.0
        J[4 + i2, 10 + i2] = -0.5 * self.winv[:, None]
        J[8 + i2, 6 + i2] = -1.0
        J[10 + i2, 8 + i2] = -1.0
        y = Z[:6]
        if self.rho_u:
            J[6:12, 0:6] -= self.rho_u * effort_hessian(y, self.p)
        if self.att:
            g2 = u2_gradient(y, self.p)
            J[6:12, 0:6] += self.kappa * Z[15] * u2_hessian(y, self.p)
            J[6:12, 15] = self.kappa * g2
            J[12, 13] = 1.0
            J[13, 0:6] = -self.kappa * g2
            J[15, 14] = -1.0
        return J

    def hamiltonian(self, Z):
        y, P = Z[:6], Z[6:12]
        H = -0.25 * np.sum(self.winv * P[4:6] ** 2) + self.rho_t + P[0:2] @ y[2:4] + P[2:4] @ y[4:6]
        if self.rho_u:
            H = H + self.rho_u * effort(y, self.p)
        if self.att:
            _, u2 = stance_inputs(y, self.p)
            H = H + Z[14] * Z[13] - self.kappa * Z[15] * u2
        return H

    def hamiltonian_grad(self, Z):
        y, P = Z[:6], Z[6:12]
        g = np.zeros(self.n)
        g[2:4] += P[0:2]
        g[4:6] += P[2:4]
        if self.rho_u:
            g[0:6] += self.rho_u * effort_gradient(y, self.p)
        g[6:8] = y[2:4]
        g[8:10] = y[4:6]
        g[10:12] = -0.5 * self.winv * P[4:6]
        if self.att:
            _, u2 = stance_inputs(y, self.p)
            g[0:6] -= self.kappa * Z[15] * u2_gradient(y, self.p)
            g[13] = Z[14]
            g[14] = Z[13]
            g[15] = -self.kappa * u2
        return g

    def bc(self, Za, Zb, p=None):
        b = self.pr.boundary
        res = [Za[:6] - b.start, Zb[:6] - b.end]
        if self.att:
            a = self.pr.attitude
            res.append([Za[12], Za[13] - self.pr.dpsi0, Zb[12] - a.psi_T, Zb[13] - a.dpsi_T])
        if self.pr.free_time:
            res.append([self.hamiltonian(Zb)])
        return np.concatenate(res)

    def bc_jac(self, Za, Zb, p=None):
        n, k = self.n, int(self.pr.free_time)
        Ja = np.zeros((n + k, n))
        Jb = np.zeros((n + k, n))
        Ja[0:6, 0:6] = np.eye(6)
        Jb[6:12, 0:6] = np.eye(6)
        if self.att:
            Ja[12, 12] = Ja[13, 13] = 1.0
            Jb[14, 12] = Jb[15, 13] = 1.0
        if k:
            Jb[n] = self.hamiltonian_grad(Zb)
            return Ja, Jb, np.zeros((n + k, 1))
        return Ja, Jb
