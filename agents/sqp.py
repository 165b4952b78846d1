"""A small Gauss-Newton SQP for least-squares problems with box bounds.

    min_z  f(z) = sum_m |r_m(z)|^2 + c' z
    s.t.   lbz <= z <= ubz,   g_c(z) = |r_c(z)|^2 + a_c(z) <= 0   (a_c affine; a few such constraints)
                              g_c(z) <= 0                        (any smooth g_c: only linearised)

Each iteration solves one convex QP (CasADi's `daqp`, a dual active-set solver) built from
the exact gradient of f and the Gauss-Newton Hessian 2 J_r' J_r + sum_c mu_c 2 J_c' J_c (the
second kind of constraint adds no curvature: the avoidance constraints "stay outside a circle"
are concave, and their curvature would make the Hessian indefinite), positive semidefinite by
construction: no indefinite Hessian to repair, unlike an exact-Hessian SQP on the switched cost (5). A backtracking line search on the exact L1 merit
f + nu sum max(0, g) makes every accepted step a descent step. It stops when the QP predicts
a relative decrease below `rtol` with the constraints met, or after `max_iter` iterations;
either way the iterate is feasible for the bounds and no worse than the start in merit.

Speed: every symbolic piece is one CasADi function, compiled to machine code
(world/buffered.py: `compiled`) and called through `Function.buffer()` on preallocated numpy
arrays; the QP reads its data straight from the linearisation's outputs, and one more
function (`sqp_step`) reads the QP's answer and returns everything the iteration decides on:
the step clipped to the box, the predicted decrease, the constraint violation, whether the
hard QP was infeasible, and the merit of the full step. An iteration is then three calls and a
few scalar comparisons, with no numpy arithmetic (measured: docs/performance.md). Buffered
calls give no solver statistics, so the QP's answer is checked here: a non-finite answer is
a failure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from world.buffered import Buffered, compiled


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
    HARD_TOL = 1e-6  # relative: a linearised constraint this far violated means the hard QP is infeasible
    # daqp's primal feasibility tolerance. Its default (1e-6) holds where daqp works, on the constraints
    # transformed by the Hessian's factor; with the regularised flat directions (condition ~3e11) a
    # QP that daqp called optimal broke its own linear constraint by 0.067 in input units (crossing
    # encounter 56, seed 1: |u(k) - u_hat(k; k-1)| <= 8.75 came out 8.82). At 1e-9 it holds to 1e-13.
    QP_PRIMAL_TOL = 1e-9

    def __init__(self, *, z, p, residuals, linear_cost, constraints=(), lbz, ubz, max_iter: int, rtol: float = 1e-6,
                 elastic: tuple[int, ...] = (), name: str = "sqp"):
        """residuals: SX vectors r_m; constraints: pairs (r_c, a_c) as above, or (None, g_c).

        elastic: indices of the slack variables in z that relax the constraints, in the order they
        are given up. They are held at their lower bounds (hard constraints, well-conditioned
        QPs); each time a QP turns out infeasible the next one is freed up to its upper bound for
        the rest of the solve (elastic mode), one at a time: a slack that is not needed stays at
        0, and the constraints it relaxes stay hard in every QP.
        name: prefix of the compiled functions (identical problems share them)."""
        n, m = z.shape[0], len(constraints)
        r_all = ca.vertcat(*residuals)
        f = linear_cost + ca.sumsqr(r_all)
        jac_r = ca.jacobian(r_all, z)
        mu = ca.SX.sym("mu", m)
        hess = 2 * ca.mtimes(jac_r.T, jac_r) + self.REGULARISATION * ca.SX.eye(n)
        g_parts = []
        for c, (r_c, affine) in enumerate(constraints):
            if r_c is None:
                g_parts.append(affine)
                continue
            jac_c = ca.jacobian(r_c, z)
            hess += 2 * mu[c] * ca.mtimes(jac_c.T, jac_c)
            g_parts.append(ca.sumsqr(r_c) + affine)
        g = ca.vertcat(*g_parts) if g_parts else ca.SX(0, 1)
        lbz_sym, ubz_sym = ca.SX.sym("lbz", n), ca.SX.sym("ubz", n)
        linearise = ca.Function(
            f"{name}_linearise", [z, p, mu, lbz_sym, ubz_sym],
            [f, ca.densify(ca.gradient(f, z)), ca.densify(hess), ca.densify(ca.jacobian(g, z)), ca.densify(-g), lbz_sym - z, ubz_sym - z],
        )
        fg = ca.Function(f"{name}_fg", [z, p], [f, ca.densify(g)])
        self._linearise = Buffered(compiled(linearise))
        self._fg = Buffered(compiled(fg))
        f_out, grad, hess_out, jac_g, minus_g, lower, upper = self._linearise.out
        qp = ca.conic("sqp_qp", "daqp", {"h": ca.Sparsity.dense(n, n), "a": ca.Sparsity.dense(m, n)},
                      {"error_on_fail": False, "daqp": {"primal_tol": self.QP_PRIMAL_TOL}})
        lba = np.full(m, -np.inf)
        self._qp = Buffered(qp, {0: hess_out, 1: grad, 2: jac_g, 3: lba, 4: minus_g, 5: lower, 6: upper})
        x_qp, lam_a = self._qp.out[0], self._qp.out[2]
        self._step = Buffered(compiled(self._step_function(name, n, m, fg, z, p)),
                              {0: x_qp, 1: lam_a, 2: lower, 3: upper, 4: f_out, 5: grad, 6: hess_out, 7: jac_g, 8: minus_g,
                               9: self._linearise.args[0], 10: self._linearise.args[1]})
        self.n, self.m = n, m
        self.lbz, self.ubz = np.asarray(lbz, dtype=np.float64).copy(), np.asarray(ubz, dtype=np.float64).copy()
        self.max_iter, self.rtol, self.elastic = max_iter, rtol, np.array(elastic, dtype=np.int64)

    @classmethod
    def _step_function(cls, name, n, m, fg, z, p) -> ca.Function:
        """From the QP's answer x (and multipliers lam) at the linearisation point z: the step d
        (x clipped to the box: active-set round-off can stray past it), the model's slope and
        predicted decrease, the constraint violation at z, the largest violation of a linearised
        constraint by d (> 0: the hard QP is infeasible), the merit parameter nu, the merit
        f + nu sum max(0, g) at z and at z + d, and the finiteness check of the QP's answer."""
        x, lam = ca.SX.sym("x", n), ca.SX.sym("lam", m)
        lower, upper, grad = ca.SX.sym("lower", n), ca.SX.sym("upper", n), ca.SX.sym("grad", n)
        f0, hess, jac_g, minus_g = ca.SX.sym("f0"), ca.SX.sym("hess", n, n), ca.SX.sym("jac_g", m, n), ca.SX.sym("minus_g", m)
        nu_old = ca.SX.sym("nu")
        d = ca.fmin(ca.fmax(x, lower), upper)
        gd = ca.dot(grad, d)
        predicted = -(gd + 0.5 * ca.dot(d, ca.mtimes(hess, d)))
        violation = ca.sum1(ca.fmax(-minus_g, 0)) if m else ca.SX(0)
        hard_excess = ca.mmax(ca.mtimes(jac_g, d) - minus_g - cls.HARD_TOL * (1 + ca.fabs(minus_g))) if m else ca.SX(-1)
        nu = ca.fmax(nu_old, 1.1 * ca.mmax(ca.fmax(lam, 0))) if m else nu_old
        f_full, g_full = fg(z + d, p)
        merit_full = f_full + nu * (ca.sum1(ca.fmax(g_full, 0)) if m else 0)
        finite = ca.sum1(x) + (ca.sum1(lam) if m else 0)  # not finite if any entry is not
        return ca.Function(f"{name}_step", [x, lam, lower, upper, f0, grad, hess, jac_g, minus_g, z, p, nu_old],
                           [d, gd, predicted, violation, hard_excess, nu, f0 + nu * violation, merit_full, finite])

    def _merit(self, z, p, nu: float) -> float:
        f, g = self._fg(z, p)
        return float(f[0]) + nu * float(np.maximum(g, 0.0).sum())

    def solve(self, z0, p) -> SQPResult:
        lin_args = self._linearise.args
        f_out = self._linearise.out[0]
        d, gd, predicted, violation, hard_excess, nu_out, phi0, merit_full, finite = self._step.out
        lam_a = self._qp.out[2]
        lin_args[1][:] = p
        lin_args[3][:] = self.lbz
        lin_args[4][:] = self.ubz
        held = list(self.elastic)  # the slacks still held at their lower bounds, in the order they are freed
        lin_args[4][held] = self.lbz[held]
        z = lin_args[0]
        z[:] = np.minimum(np.maximum(np.asarray(z0, dtype=np.float64), lin_args[3]), lin_args[4])
        mu = lin_args[2]
        mu[:] = 0.0
        nu = self._step.args[11]
        nu[:] = 0.0
        status, iteration = "max_iter", 0
        for iteration in range(1, self.max_iter + 1):
            self._linearise.trigger()
            self._qp.trigger()  # reads the linearisation's outputs in place
            self._step.trigger()  # reads the QP's answer in place
            if not math.isfinite(finite[0]):
                status = "qp_failed"
                break
            if held and hard_excess[0] > 0:
                freed = held.pop(0)  # the QP is infeasible with the slacks held: free the next and linearise again
                lin_args[4][freed] = self.ubz[freed]
                continue
            np.maximum(lam_a, 0.0, out=mu)
            if violation[0] <= self.FEASIBILITY and predicted[0] <= self.rtol * (1.0 + abs(f_out[0])):
                status = "converged"
                break
            nu[0] = nu_out[0]
            threshold, slope = phi0[0], gd[0] - nu[0] * violation[0]
            if merit_full[0] <= threshold + self.ARMIJO * slope:
                z += d  # the full step (it stays in the box: d is clipped to it)
                continue
            step = 0.5
            while self._merit(z + step * d, p, nu[0]) > threshold + self.ARMIJO * step * slope:
                step *= 0.5
                if step < self.MIN_STEP:
                    break
            if step < self.MIN_STEP:
                status = "converged"  # no further descent along the QP direction
                break
            z += step * d
        f, g = self._fg(z, p)
        f, g = float(f[0]), g.copy()
        ok = status != "qp_failed" and bool(np.isfinite(z).all()) and math.isfinite(f)
        return SQPResult(z=z.copy(), f=f, g=g, success=ok, status=status, iterations=iteration)
