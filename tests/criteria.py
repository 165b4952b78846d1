"""The paper experiments' pass criteria, on a summary: the same for every way of running."""

from __future__ import annotations

import math

from agents.factory import terminal_law
from agents.geometry import separation_bearing, wrap
from agents.sbc import offset_point


def sbc_offset_point_errors(scenario, summary, robot_id="j"):
    """SBC's own outputs at the end of a run: l and eta of the offset point against its set point."""
    robot = scenario.robot(robot_id)
    law = terminal_law(robot, scenario.dt)
    q_i = summary["robots"][robot.leader]["final_pose"]
    q_j = summary["robots"][robot_id]["final_pose"]
    l_ij, eta_ij = separation_bearing(q_i, offset_point(q_j, robot.sbc.d))
    return law.l_d - l_ij, wrap(law.eta_d - eta_ij), wrap(q_i[2] - q_j[2])


def check_paper_a(scenario, summary):
    follower = summary["robots"]["2"]
    ends = follower["segment_end_errors"]
    assert [e["step"] for e in ends] == [150, 300, 450]
    for end in ends:
        assert math.hypot(end["dx"], end["dy"]) <= 2.0, end
        assert abs(end["dtheta"]) <= 0.2, end
    assert follower["mode_steps"] == {"mpc": scenario.steps}  # one controller, no switching, no fallback
    assert follower["input_bound_violations"] == 0


def check_paper_b_robust(scenario, summary):
    follower = summary["robots"]["j"]
    err = follower["final_error"]
    assert abs(err["l"]) <= 1.0 and abs(err["eta"]) <= 0.01 and abs(err["dtheta"]) <= 0.05, err
    assert all(math.isfinite(x) for r in summary["robots"].values() for x in r["final_pose"])
    assert follower["mode_steps"] == {"feedback": scenario.steps}


def check_paper_b_sbc(scenario, summary):
    """Remark 4.11: l and eta (of the offset point) converge, the heading flips by pi."""
    e_l, e_eta, dtheta = sbc_offset_point_errors(scenario, summary)
    assert abs(e_l) < 1e-6 and abs(e_eta) < 1e-6, (e_l, e_eta)
    assert abs(dtheta) > math.pi - 0.05


def check_paper_c(scenario, summary):
    for rid in ("2", "3", "4", "5"):
        robot = summary["robots"][rid]
        assert robot["first_terminal_step"] is not None, rid
        err = robot["final_error"]
        assert abs(err["dx"]) <= 0.5 and abs(err["dy"]) <= 0.5, (rid, err)
        assert abs(err["dtheta"]) <= 0.05, (rid, err)
        assert robot["input_bound_violations"] == 0, rid
        assert robot["mode_steps"].get("fallback", 0) == 0, rid
    lemma = summary["robots"]["2"]
    assert lemma["lyapunov_checked"] >= 3 and lemma["lyapunov_violations"] == 0, lemma


CRITERIA = {
    "paper-a-track-stop-reverse": check_paper_a,
    "paper-b-reverse-robust": check_paper_b_robust,
    "paper-b-reverse-sbc": check_paper_b_sbc,
    "paper-c-chain5": check_paper_c,
}
