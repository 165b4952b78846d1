"""The Gauss-Newton SQP of agents/sqp.py on problems small enough to solve by hand."""

import casadi as ca
import numpy as np

from agents.sqp import GaussNewtonSQP


def _two_slacks(rho_d: float) -> GaussNewtonSQP:
    """min (x - 10)^2 + 1e4 s + s^2 + rho_d a + a^2  s.t.  12 - x <= s,  x - 3 <= a,  |x| <= 10.

    The first constraint (like the MPC's terminal set, out of reach) cannot hold in the box; the
    second (like a distance) can, at x = 3."""
    z, p = ca.SX.sym("z", 3), ca.SX.sym("p", 0)
    x, s, a = z[0], z[1], z[2]
    return GaussNewtonSQP(z=z, p=p, residuals=[x - 10.0, s, a], linear_cost=1e4 * s + rho_d * a,
                          constraints=[(None, 12.0 - x - s), (None, x - 3.0 - a)],
                          lbz=[-10.0, 0.0, 0.0], ubz=[10.0, np.inf, np.inf], max_iter=30, elastic=(1, 2), name="test_two_slacks")


def test_a_slack_that_is_not_needed_stays_at_zero_and_its_constraint_hard():
    """The unreachable constraint's slack is freed; the other's is not, however cheap it would be
    to use (rho_d = 1 is far below the multiplier 14 of x <= 3): freed together, the solver traded
    a = 7 for tracking (x = 10)."""
    result = _two_slacks(1.0).solve(np.zeros(3), np.zeros(0))
    x, s, a = result.z
    assert result.success and a == 0.0 and x <= 3.0 + 1e-9 and abs(x - 3.0) < 1e-6 and abs(s - 9.0) < 1e-6, result.z


def test_a_slack_is_freed_where_its_own_constraint_cannot_hold():
    """With x <= 3 made unreachable too (x >= 12 hard, its slack held last), both slacks are freed in
    turn and the problem is solved as the exact penalty says."""
    z, p = ca.SX.sym("z", 3), ca.SX.sym("p", 0)
    x, s, a = z[0], z[1], z[2]
    solver = GaussNewtonSQP(z=z, p=p, residuals=[x - 10.0, s, a], linear_cost=1e4 * s + 1e4 * a,
                            constraints=[(None, 12.0 - x - s), (None, 20.0 - x - a)],
                            lbz=[-10.0, 0.0, 0.0], ubz=[10.0, np.inf, np.inf], max_iter=30, elastic=(1, 2), name="test_both_slacks")
    result = solver.solve(np.zeros(3), np.zeros(0))
    x, s, a = result.z
    assert result.success and abs(x - 10.0) < 1e-6 and abs(s - 2.0) < 1e-6 and abs(a - 10.0) < 1e-6, result.z
