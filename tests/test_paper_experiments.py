"""The paper's experiments (Section V) and Theorem 4.5 / Remark 4.11, run in process."""

import math

import numpy as np
import pytest

from agents.geometry import separation_bearing, wrap
from agents.sbc import offset_point
from launch.controllers import terminal_law
from conftest import reference_run, two_robot_raw


def offset_point_errors(scenario, record, robot_id="j"):
    """SBC's own outputs at the end of a run: l and eta of the offset point against its set point."""
    robot = scenario.robot(robot_id)
    law = terminal_law(robot, scenario.dt)
    i, j = record.robot_ids.index(robot.leader), record.robot_ids.index(robot_id)
    q_i, q_j = record.poses[-1, i], record.poses[-1, j]
    l_ij, eta_ij = separation_bearing(q_i, offset_point(q_j, robot.sbc.d))
    return law.l_d - l_ij, wrap(law.eta_d - eta_ij), wrap(q_i[2] - q_j[2])


def test_sbc_converges_behind_a_leader_moving_forward(run_raw):
    """Theorem 4.5: v_i > 0, bounded w_i, small initial relative heading: l, eta converge."""
    raw = two_robot_raw(
        follower={"pose": [-30.0, -5.0, 0.2], "setpoint": [-20.0, -10.0], "controller": "sbc"},
        script=((20.0, 0.05, 40.0),),
        defaults={"sbc": {"k1": 1.0, "k2": 1.0, "d": 10.0}},
        duration=40.0,
    )
    scenario, record, _ = run_raw(raw)
    e_l, e_eta, dtheta = offset_point_errors(scenario, record)
    assert abs(e_l) < 1e-6 and abs(e_eta) < 1e-6
    assert abs(dtheta) < 0.1  # the internal dynamics (21) stay stable when v_i > 0


def test_sbc_fails_behind_a_leader_moving_backward():
    """Remark 4.11 reproduced on paper-b-reverse-sbc: l and eta converge, the heading flips by pi."""
    scenario, record, summary = reference_run("paper-b-reverse-sbc")
    e_l, e_eta, dtheta = offset_point_errors(scenario, record)
    assert abs(e_l) < 1e-6 and abs(e_eta) < 1e-6
    assert abs(dtheta) > math.pi - 0.05
    assert abs(summary["robots"]["j"]["final_error"]["dtheta"]) > math.pi - 0.05


def test_robust_controller_follows_a_leader_moving_backward():
    scenario, record, summary = reference_run("paper-b-reverse-robust")
    err = summary["robots"]["j"]["final_error"]
    assert abs(err["l"]) <= 1.0
    assert abs(err["eta"]) <= 0.01
    assert abs(err["dtheta"]) <= 0.05
    assert np.all(np.isfinite(record.poses)) and np.all(np.isfinite(record.inputs))
    assert summary["robots"]["j"]["mode_steps"] == {"feedback": scenario.steps}


def test_conventional_mpc_tracks_stops_and_reverses():
    """Section V-A: one conventional MPC through forward, stop and backward phases."""
    scenario, record, summary = reference_run("paper-a-track-stop-reverse")
    follower = summary["robots"]["2"]
    ends = follower["segment_end_errors"]
    assert [e["step"] for e in ends] == [150, 300, 450]
    for end in ends:
        assert math.hypot(end["dx"], end["dy"]) <= 2.0, end
        assert abs(end["dtheta"]) <= 0.2, end
    assert follower["mode_steps"] == {"mpc": scenario.steps}
    assert follower["input_bound_violations"] == 0
    # the follower really did drive backward in the last phase
    assert np.all(record.inputs[-50:, 1, 0] < 0)


@pytest.fixture(scope="module")
def chain():
    return reference_run("paper-c-chain5")


def test_dual_mode_chain_converges_within_U(chain):
    scenario, record, summary = chain
    for rid in ("2", "3", "4", "5"):
        robot = summary["robots"][rid]
        assert robot["first_terminal_step"] is not None, rid
        err = robot["final_error"]
        assert abs(err["dx"]) <= 0.5 and abs(err["dy"]) <= 0.5, (rid, err)
        assert abs(err["dtheta"]) <= 0.05, (rid, err)
        assert robot["input_bound_violations"] == 0, rid
        assert robot["mode_steps"].get("fallback", 0) == 0, rid
    v, w = record.inputs[:, 1:, 0], record.inputs[:, 1:, 1]
    assert v.min() >= 15.0 and v.max() <= 50.0 and np.abs(w).max() <= 0.3


def test_lemma_4_3_holds_for_the_follower_of_the_scripted_leader(chain):
    """J*(k+1) - J*(k) <= -L(x_e(k+1), u*(k; k)) + tol on every step where the MPC ran at k and k+1.

    tol = 1e-9 (1 + |J*(k)|) (launch/summary.py): plant and prediction share one model, the
    warm start is re-evaluated exactly and lambda is exactly 0 inside X_f, so only rounding of
    the cost sums and lambda's quadratic onset on the 1e-6 terminal feasibility tolerance
    remain, both below 1e-12 of the cost.
    """
    _, _, summary = chain
    robot = summary["robots"]["2"]
    assert robot["lyapunov_checked"] >= 3  # the check is not vacuous
    assert robot["lyapunov_violations"] == 0
    for rid in ("3", "4", "5"):  # their leaders' plans are predictions, not exact: Lemma 4.3 does not apply
        assert summary["robots"][rid]["lyapunov_violations"] is None


def test_lemma_check_catches_a_switch_that_is_not_zero_inside_X_f(monkeypatch):
    """The failure NOTES.md describes: a sigmoid lambda, 0.5 on the boundary of X_f, makes a
    candidate that ends on the boundary pay stage cost, and the decrease (16) fails."""
    import casadi as ca

    import agents.mpc as mpc

    def sigmoid_root(x_norm2, r, band):
        return ca.sqrt(1.0 / (1.0 + ca.exp(-(ca.sqrt(x_norm2 + 1e-12) - r) * 4.0 / band)))

    monkeypatch.setattr(mpc, "switch_root", sigmoid_root)
    scenario, record, summary = reference_run.__wrapped__("paper-c-chain5")
    assert summary["robots"]["2"]["lyapunov_violations"] > 0
