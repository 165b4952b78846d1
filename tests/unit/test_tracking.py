"""The slot-tracking terminal law (agents/tracking.py) and its computed X_f (agents/invariance.py):
the law does what its docstring says on the model, the set is invariant on states it was not
computed from, and the chain it drives neither chatters nor amplifies its root's manoeuvres."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.formation import SetPoint
from agents.geometry import cartesian_error
from agents.invariance import SEED, LeaderMotion, _closed_loop, _states, check, terminal_set
from agents.mpc import shape_residual
from agents.robust import RobustFormationLaw
from agents.sbc import SBCParams, SeparationBearingLaw
from agents.tracking import SlotTrackingLaw, TrackingParams
from agents.types import InputBounds
from launch.analysis.runner import run_in_process
from launch.analysis.smoothness import first_manoeuvre
from launch.analysis.summary import build_summary
from protocol.scenario import load, parse
from tests.support import reference_run, scenario_path
from world.model import unicycle_step

U = InputBounds(v_min=15.0, v_max=50.0, w_min=-0.3, w_max=0.3)
LEADER = LeaderMotion(v_lo=25.0, v_hi=35.0, w_max=0.1)


def law(setpoint=(-20.0, 0.0), k=1.0, dt=0.2):
    return SlotTrackingLaw(TrackingParams(k=k), SetPoint.from_cartesian(*setpoint), dt=dt)


def offset_error(tracking, q_i, q_j):
    """S(q_i) - P_j in the world frame."""
    s = np.array(tracking.slot_point(q_i, tracking.setpoint)).ravel()
    return s - (np.asarray(q_j[:2]) + tracking.d * np.array([math.cos(q_j[2]), math.sin(q_j[2])]))


@pytest.mark.parametrize("setpoint", [(-20.0, 0.0), (-15.0, 15.0), (0.0, -12.0)])
def test_the_offset_points_error_shrinks_by_exp_minus_k_dt_per_step_whatever_the_leader_does(setpoint):
    tracking = law(setpoint)
    step = unicycle_step(0.2)
    rng = np.random.default_rng(3)
    for _ in range(50):
        q_i = np.r_[rng.uniform(-50, 50, 2), rng.uniform(-math.pi, math.pi)]
        u_i = np.array([rng.uniform(20, 40), rng.uniform(-0.3, 0.3)])
        ex, ey, eth = rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-0.2, 0.2)
        c, s = math.cos(q_i[2]), math.sin(q_i[2])
        dx, dy = setpoint[0] - ex, setpoint[1] - ey
        q_j = np.array([q_i[0] + c * dx - s * dy, q_i[1] + s * dx + c * dy, q_i[2] - eth])
        u, status = tracking.control(q_i, q_j, tracking.initial_memory(), u_i)
        before = np.linalg.norm(offset_error(tracking, q_i, q_j))
        after = np.linalg.norm(offset_error(tracking, np.array(step(q_i, u_i)).ravel(), np.array(step(q_j, u)).ravel()))
        # to first order in dt: what is left is the arc's second-order terms, v |w| dt^2 / 2 + d (w dt)^2 / 2
        arc = 0.5 * abs(u[0] * u[1]) * 0.2**2 + 0.5 * tracking.d * (u[1] * 0.2) ** 2
        assert after == pytest.approx(tracking.decay * before, abs=arc + 1e-9)
        assert status == "ok"


def test_a_slot_straight_behind_feeds_no_leader_turn_forward():
    """d = l^d puts the slot's offset point on the leader: a leader starting a turn does not
    move the follower's w at once (the SBC's lever would, three times over: docs/paper.md)."""
    tracking = law((-20.0, 0.0))
    q_i, q_j = np.array([0.0, 0.0, 0.0]), np.array([-20.0, 0.0, 0.0])
    straight = tracking.control(q_i, q_j, tracking.initial_memory(), np.array([30.0, 0.0]))[0]
    turning = tracking.control(q_i, q_j, tracking.initial_memory(), np.array([30.0, 0.3]))[0]
    assert straight == pytest.approx([30.0, 0.0], abs=1e-12)
    # only the leader's chord over one step (v dt sin(w dt / 2) sideways) reaches it: w_j = 0.15 w_i
    assert abs(turning[1]) == pytest.approx(30.0 * 0.2 * math.sin(0.3 * 0.1) / (20.0 * 0.2), rel=1e-3)
    sbc = SeparationBearingLaw(SBCParams(k1=1.0, k2=1.0, d=5.0), SetPoint.from_cartesian(-20.0, 0.0), dt=0.2)
    assert sbc.control(q_i, q_j, sbc.initial_memory(), np.array([30.0, 0.3]))[0][1] == pytest.approx(-3.0 * 0.3)


def test_the_computed_x_f_is_invariant_on_states_it_was_not_computed_from():
    tracking = law()
    found = terminal_set(tracking, U, LEADER)
    assert found.radius is not None and found.worst_input_margin >= 0 and found.worst_growth <= 1
    rng = np.random.default_rng(SEED + 1)  # another sample than the one that chose the set
    states = _states(tracking.d, found.beta, found.radius, (20000, 10000), rng)
    loop = _closed_loop(tracking, states.shape[1])
    for u_i in [[25.0, -0.1], [25.0, 0.1], [35.0, -0.1], [35.0, 0.1], [30.0, 0.0], [27.0, 0.05]]:
        after, u = (np.array(a) for a in loop(states, np.tile(np.array(u_i)[:, None], (1, states.shape[1]))))
        assert np.all(u[0] >= U.v_min) and np.all(u[0] <= U.v_max) and np.all(np.abs(u[1]) <= U.w_max)  # (a)
        t = np.array(shape_residual(after, tracking.d, found.beta))
        assert np.max(np.sum(t * t, axis=0)) <= found.radius**2 * (1 + 1e-9)  # (b)


def test_the_papers_ball_is_not_invariant_under_the_robust_law_and_the_check_says_so():
    """The reason for the departure, kept measurable: the same check on a set that fails it."""
    assert check(law(), U, LEADER, 1.0, 8.0)[0] < 0  # a set too large for U: the law would saturate
    chain = load(scenario_path("paper-c-chain5"), ['defaults.mpc.terminal="robust"', "defaults.limits.dw=inf"])
    robust = RobustFormationLaw(chain.robot("2").robust, chain.robot("2").setpoint, dt=0.2)
    step = unicycle_step(0.2)
    rng = np.random.default_rng(1)
    left, saturated = 0, 0
    for _ in range(300):  # states in the ball |x_e|_Q <= 2 of the scenario, the leader going straight at 30
        x = rng.normal(size=3)
        x *= rng.uniform() ** (1 / 3) * 2.0 / math.sqrt(x[0] ** 2 + x[1] ** 2 + 10 * x[2] ** 2)
        q_i, q_j = np.zeros(3), np.array([-20.0 - x[0], -x[1], -x[2]])
        u, _ = robust.control(q_i, q_j, robust.memory(v=30.0, e_prev=None), None)
        saturated += not U.contains(u)
        e = cartesian_error(np.array(step(q_i, [30.0, 0.0])).ravel(), np.array(step(q_j, U.clip(u))).ravel(), (-20.0, 0.0))
        left += e[0] ** 2 + e[1] ** 2 + 10 * e[2] ** 2 > 4.0
    assert saturated > 30 and left > 0


def test_the_demo_chain_does_not_chatter_and_its_followers_converge():
    scenario, record, summary = reference_run("paper-c-chain5")
    followers = [rid for rid, r in summary["robots"].items() if r["leader"] is not None]
    for j, rid in enumerate(record.robot_ids):
        if rid not in followers:
            continue
        w = record.inputs[:, j, 1]
        inside = [k for k in range(1, record.steps) if record.modes[k][j] == record.modes[k - 1][j] == "terminal"]
        assert max(abs(w[k] - w[k - 1]) for k in inside) <= 0.15, rid  # half a jump (0.3); the paper's robust law: 0.6
        assert summary["robots"][rid]["mode_steps"].get("relaxed", 0) <= 5, rid  # the paper's: 1 / 8 / 15 / 24
    start = first_manoeuvre(scenario, "1")
    tv = {rid: np.abs(np.diff(record.inputs[start:, record.robot_ids.index(rid), 1])).sum() for rid in ("1", *followers)}
    # after the start each follower's w varies as its leader's does: no growth down the chain
    # (the paper's robust law: robot 5's 5.9 times robot 2's over the whole run)
    assert tv["5"] <= 1.1 * tv["2"] and max(tv.values()) <= 1.5 * tv["1"], tv
    assert summary["string_gain"]["max"] < 1.01  # the paper's robust law: 13.5 (robot 5)


def test_a_ten_robot_chain_does_not_amplify_its_roots_turns():
    """String gain: each follower's peak error after the root's turns over the first follower's.
    Exactly 1 is the floor a rigid slot allows: in a steady turn every link carries the same
    error, set by geometry (docs/paper.md); the paper's robust law: 20 and more."""
    from bench.bench_chains import long_chain

    scenario = parse(long_chain(10, 0.2, 60.0, np.random.default_rng(1)))
    summary = build_summary(scenario, run_in_process(scenario), mode="in-process")
    gains = [summary["robots"][str(j)]["string"]["string_gain"] for j in range(3, 11)]
    assert max(gains) < 1.01, gains
    final = [np.hypot(summary["robots"][str(j)]["final_error"]["dx"], summary["robots"][str(j)]["final_error"]["dy"])
             for j in range(2, 11)]
    assert max(final) < 0.5


def test_x_f_is_computed_within_the_rate_limits_and_the_limited_law_keeps_it():
    """With rate limits, X_f is computed so that the law's input changes within them from one
    step to the next on it (agents/invariance.py (d)), so a follower in X_f whose last input was the
    law's stays in X_f under the rate-limited law: checked here over ten steps from states the set
    was not computed from, with the demo chain's law and limit (0.15 on w; the leader jumping about
    its box, within that limit), and the limit never changes the law's input. (The X_f computed
    without (d), r = 2.58 at beta = 1, let the law change w by 0.154.)"""
    chain = load(scenario_path("paper-c-chain5"))
    robot = chain.robot("2")
    tracking = SlotTrackingLaw(robot.tracking, robot.setpoint, dt=chain.dt)
    bounds = robot.mpc.bounds
    lead = robot.tracking.leader_motion(bounds)
    found = terminal_set(tracking, bounds, lead)
    assert 0.0 < found.worst_change[1] <= bounds.rates[1], found.worst_change
    rng = np.random.default_rng(SEED + 2)
    states = _states(tracking.d, found.beta, found.radius, (4000, 2000), rng)
    loop = _closed_loop(tracking, states.shape[1])
    x, before = states, None
    for _ in range(10):
        u_i = np.vstack([rng.uniform(lead.v_lo, lead.v_hi, states.shape[1]), rng.uniform(-lead.w_max, lead.w_max, states.shape[1])])
        after, u = (np.array(a) for a in loop(x, u_i))
        if before is not None:  # within what terminal_set reported (0.135), so within the limit
            assert np.all(np.abs(u[1] - before[1]) <= found.worst_change[1]), np.abs(u[1] - before[1]).max()
            assert np.all(np.abs(u[1] - before[1]) <= bounds.rates[1])
        t = np.array(shape_residual(after, tracking.d, found.beta))
        assert np.max(np.sum(t * t, axis=0)) <= found.radius**2 * (1 + 1e-9)
        x, before = after, u
