"""A small Gauss-Newton SQP for least-squares problems with box bounds.

    min_z  f(z) = sum_m |r_m(z)|^2 + c' z
    s.t.   lbz <= z <= ubz,   g_c(z) = |r_c(z)|^2 + a_c(z) <= 0   (a_c affine; a few such constraints)

Each iteration solves one convex QP (CasADi's `daqp`, a dual active-set solver) built from
the exact gradient of f and the Gauss-Newton Hessian 2 J_r' J_r + sum_c mu_c 2 J_c' J_c,
positive semidefinite by construction: no indefinite Hessian to repair, unlike an
exact-Hessian SQP on the switched cost (5). A backtracking line search on the exact L1 merit
f + nu sum max(0, g) makes every accepted step a descent step. It stops when the QP predicts
a relative decrease below `rtol` with the constraints met, or after `max_iter` iterations;
either way the iterate is feasible for the bounds and no worse than the start in merit.

Speed: every symbolic piece is compiled once into a CasADi function, and every function
(the QP solver included) is called through `Function.buffer()` on preallocated numpy arrays;
the QP reads its data straight from the linearisation's output arrays. This avoids CasADi's
per-argument conversions (~8 us each). Buffered calls give no solver statistics, so the QP's
answer is checked here: a non-finite answer is a failure.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from world.buffered import Buffered


@dataclass(frozen=True)
class SQPResult:
    z: np.ndarray
    f: float
    g: np.ndarray
    success: bool
    status: str  # "converged", "max_iter" or "qp_failed"
    iterations: int


class GaussNewtonSQP:
    ARMIJO = 1e-4
    MIN_STEP = 1e-4
    REGULARISATION = 1e-8  # on the Hessian's diagonal: flat directions (lambda = 0) stay bounded
    FEASIBILITY = 1e-9  # constraint violation accepted at convergence

    def __init__(self, *, z, p, residuals, linear_cost, constraints=(), lbz, ubz, max_iter: int, rtol: float = 1e-6,
                 elastic: int | None = None):
        """residuals: SX vectors r_m; constraints: pairs (r_c, a_c) as above.

        elastic: index of a slack variable in z that relaxes the constraints. It is held at its
        lower bound (hard constraints, well-conditioned QPs) until a QP turns out infeasible;
        then it is freed up to its upper bound for the rest of the solve (elastic mode)."""
        n, m = z.shape[0], len(constraints)
        r_all = ca.vertcat(*residuals)
        f = linear_cost + ca.sumsqr(r_all)
        jac_r = ca.jacobian(r_all, z)
        mu = ca.SX.sym("mu", m)
        hess = 2 * ca.mtimes(jac_r.T, jac_r) + self.REGULARISATION * ca.SX.eye(n)
        g_parts = []
        for c, (r_c, affine) in enumerate(constraints):
            jac_c = ca.jacobian(r_c, z)
            hess += 2 * mu[c] * ca.mtimes(jac_c.T, jac_c)
            g_parts.append(ca.sumsqr(r_c) + affine)
        g = ca.vertcat(*g_parts) if g_parts else ca.SX(0, 1)
        lbz_sym, ubz_sym = ca.SX.sym("lbz", n), ca.SX.sym("ubz", n)
        linearise = ca.Function(
            "sqp_linearise", [z, p, mu, lbz_sym, ubz_sym],
            [f, ca.densify(ca.gradient(f, z)), ca.densify(hess), ca.densify(ca.jacobian(g, z)), ca.densify(-g), lbz_sym - z, ubz_sym - z],
        )
        self._linearise = Buffered(linearise)
        self._fg = Buffered(ca.Function("sqp_fg", [z, p], [f, ca.densify(g)]))
        f_out, grad, hess_out, jac_g, minus_g, lower, upper = self._linearise.out
        qp = ca.conic("sqp_qp", "daqp", {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity.dense(m, n)}, {"error_on_fail": False})
        lba = np.full(m, -np.inf)
        self._qp = Buffered(qp, {0: hess_out, 1: grad, 2: jac_g, 3: lba, 4: minus_g, 5: lower, 6: upper})
        self.n, self.m = n, m
        self.lbz, self.ubz = np.asarray(lbz, dtype=np.float64).copy(), np.asarray(ubz, dtype=np.float64).copy()
        self.max_iter, self.rtol, self.elastic = max_iter, rtol, elastic

    def _merit(self, z, p, nu: float) -> float:
        f, g = self._fg(z, p)
        return float(f[0]) + nu * float(np.maximum(g, 0.0).sum())

    def solve(self, z0, p) -> SQPResult:
        lin_args = self._linearise.args
        f_out, grad, hess, jac_g, minus_g, lower, upper = self._linearise.out
        lin_args[1][:] = p
        lin_args[3][:] = self.lbz
        lin_args[4][:] = self.ubz
        hard = self.elastic is not None
        if hard:
            lin_args[4][self.elastic] = self.lbz[self.elastic]
        z = np.minimum(np.maximum(np.asarray(z0, dtype=np.float64), lin_args[3]), lin_args[4])
        mu = np.zeros(self.m)
        nu = 0.0
        status, iteration = "max_iter", 0
        for iteration in range(1, self.max_iter + 1):
            lin_args[0][:] = z
            lin_args[2][:] = mu
            self._linearise.trigger()
            x, _, lam_a, _ = self._qp()  # reads the linearisation's outputs in place
            if not (np.isfinite(x).all() and np.isfinite(lam_a).all()):
                status = "qp_failed"
                break
            d = np.minimum(np.maximum(x, lower), upper)  # active-set round-off can stray past the box
            if hard and np.any(jac_g.reshape(self.m, self.n, order="F") @ d - minus_g > 1e-6 * (1.0 + np.abs(minus_g))):
                hard = False  # the hard QP is infeasible: free the slack and linearise again
                lin_args[4][self.elastic] = self.ubz[self.elastic]
                continue
            mu = np.maximum(lam_a, 0.0)
            f = float(f_out[0])
            gd = float(grad @ d)
            violation = float(np.maximum(-minus_g, 0.0).sum())
            predicted = -(gd + 0.5 * float(d @ hess.reshape(self.n, self.n) @ d))
            if violation <= self.FEASIBILITY and predicted <= self.rtol * (1.0 + abs(f)):
                status = "converged"
                break
            nu = max(nu, 1.1 * float(mu.max(initial=0.0)))
            phi0 = f + nu * violation
            slope = gd - nu * violation
            step = 1.0
            while self._merit(z + step * d, p, nu) > phi0 + self.ARMIJO * step * slope:
                step *= 0.5
                if step < self.MIN_STEP:
                    break
            if step < self.MIN_STEP:
                status = "converged"  # no further descent along the QP direction
                break
            z = z + step * d  # stays in the box: d is clipped to it and step <= 1
        f, g = self._fg(z, p)
        f, g = float(f[0]), g.copy()
        ok = status != "qp_failed" and bool(np.isfinite(z).all()) and np.isfinite(f)
        return SQPResult(z=z.copy(), f=f, g=g, success=ok, status=status, iterations=iteration)
