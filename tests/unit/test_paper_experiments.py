"""The paper's experiments (Section V) and Theorem 4.5 / Remark 4.11, run in process."""

import math

import numpy as np
import pytest

from tests.criteria import CRITERIA, sbc_offset_point_errors
from tests.support import reference_run, two_robot_raw


def test_sbc_converges_behind_a_leader_moving_forward(run_raw):
    """Theorem 4.5: v_i > 0, bounded w_i, small initial relative heading: l, eta converge."""
    raw = two_robot_raw(
        follower={"pose": [-30.0, -5.0, 0.2], "setpoint": [-20.0, -10.0], "controller": "sbc"},
        script=((20.0, 0.05, 40.0),),
        defaults={"sbc": {"k1": 1.0, "k2": 1.0, "d": 10.0}},
        duration=40.0,
    )
    scenario, _, summary = run_raw(raw)
    e_l, e_eta, dtheta = sbc_offset_point_errors(scenario, summary)
    assert abs(e_l) < 1e-6 and abs(e_eta) < 1e-6
    assert abs(dtheta) < 0.1  # the internal dynamics (21) stay stable when v_i > 0


def test_sbc_fails_behind_a_leader_moving_backward():
    """Remark 4.11 reproduced on paper-b-reverse-sbc: l and eta converge, the heading flips by pi."""
    scenario, _, summary = reference_run("paper-b-reverse-sbc")
    CRITERIA["paper-b-reverse-sbc"](scenario, summary)
    assert abs(summary["robots"]["j"]["final_error"]["dtheta"]) > math.pi - 0.05


def test_robust_controller_follows_a_leader_moving_backward():
    scenario, record, summary = reference_run("paper-b-reverse-robust")
    CRITERIA["paper-b-reverse-robust"](scenario, summary)
    assert np.all(np.isfinite(record.poses)) and np.all(np.isfinite(record.inputs))


def test_conventional_mpc_tracks_stops_and_reverses():
    """Section V-A: one conventional MPC through forward, stop and backward phases."""
    scenario, record, summary = reference_run("paper-a-track-stop-reverse")
    CRITERIA["paper-a-track-stop-reverse"](scenario, summary)
    # the follower really did drive backward in the last phase
    assert np.all(record.inputs[-50:, 1, 0] < 0)


@pytest.fixture(scope="module")
def chain():
    return reference_run("paper-c-chain5")


def test_dual_mode_chain_converges_within_U(chain):
    scenario, record, summary = chain
    CRITERIA["paper-c-chain5"](scenario, summary)
    v, w = record.inputs[:, 1:, 0], record.inputs[:, 1:, 1]
    assert v.min() >= 15.0 and v.max() <= 50.0 and np.abs(w).max() <= 0.3


def test_lemma_4_3_holds_for_the_follower_of_the_scripted_leader(chain):
    """J*(k+1) - J*(k) <= -L(x_e(k+1), u*(k; k)) + tol on every step where the MPC ran at k and k+1.

    tol = 1e-9 (1 + |J*(k)|) (launch/analysis/summary.py): plant and prediction share one model, the
    warm start is re-evaluated exactly and lambda is exactly 0 inside X_f, so only rounding of
    the cost sums and lambda's quadratic onset on the 1e-6 terminal feasibility tolerance
    remain, both below 1e-12 of the cost.
    """
    _, _, summary = chain
    robot = summary["robots"]["2"]
    assert robot["lyapunov_checked"] >= 3  # the check is not vacuous
    assert robot["lyapunov_violations"] == 0
    assert robot["lyapunov_leader_changed_plan"]["checked"] == 0  # a script's plan is exact, its inputs constant here
    for rid in ("3", "4", "5"):
        # their leaders re-plan at every step the follower's MPC runs, so the Lemma's perfect model
        # (the leader keeps the plan it sent) never holds there: those steps are reported apart
        lemma = summary["robots"][rid]
        assert lemma["lyapunov_violations"] == 0
        assert lemma["lyapunov_checked"] + lemma["lyapunov_leader_changed_plan"]["checked"] > 0
