"""Lemma 4.3 off the nominal start (launch/analysis/montecarlo.py): the failing link of the proof with the
paper's robust law and ball X_f under the terminal constraint alone, the invariance constraints
that repair it, the slot-tracking law's computed X_f that needs none, and the Monte Carlo tool's
own promises (independence from the worker count, its outputs, bad input)."""


import numpy as np

from launch.analysis.montecarlo import Draw, perturbed, run_trial, slot_poses
from protocol.scenario import load_raw
from tests.support import scenario_path

CHAIN = str(scenario_path("paper-c-chain5"))


def chain_trial(trial: int, invariance_steps: int | None, seed: int = 1, terminal: str = "robust",
                rate_limits: bool | tuple[float, float] = False) -> dict:
    """One Monte Carlo trial of the chain, without the scenario's rate limits unless asked (True:
    the scenario's; (dv, dw): these); invariance_steps None keeps the scenario's."""
    overrides = [f'defaults.mpc.terminal="{terminal}"']
    if not rate_limits:
        overrides += ["defaults.limits.dv=inf", "defaults.limits.dw=inf"]
    elif rate_limits is not True:
        overrides += [f"defaults.limits.dv={rate_limits[0]}", f"defaults.limits.dw={rate_limits[1]}"]
    if invariance_steps is not None:
        overrides.append(f"defaults.mpc.invariance_steps={invariance_steps}")
    raw = load_raw(CHAIN, overrides)
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(trial + 1)[trial])
    return run_trial(perturbed(raw, rng, Draw()))


def test_with_the_terminal_constraint_alone_the_appended_terminal_input_leaves_X_f():
    """Seed 1, trial 1, robot 2 (the follower of the scripted leader, whose plan is exact):
    at step 3 the plan applied met x(k+H) in X_f, but the terminal law's input appended to it
    (step 2c) drives x(k+H+1) out of X_f, so the candidate at k+1 is infeasible, the solver's
    answer costs more than J*(k) - L(x(k+1), u*(k)), and (16) fails by tens of units of cost."""
    robot = chain_trial(1, invariance_steps=0)["2"]
    assert robot["converged"]  # Theorem 4.4's conclusion holds here; the Lemma's decrease does not
    step = next(f for f in robot["lemma_failures"] if f["k"] == 3)
    assert step["leader_kept_plan"]
    assert step["terminal_excess_at_k"] <= 1e-6  # x(k+H; k) in X_f: (9) was met
    assert step["candidate_terminal_excess"] > 1.0  # x(k+H+1; k) = |x|_Q^2 - r^2 > 1 outside X_f
    assert step["appended_stage"] > 1.0  # so lambda > 0 there: (15)'s last term is not 0
    assert not step["candidate_feasible"] and step["failure"] == "candidate infeasible"
    assert step["excess"] > 10.0


def test_the_invariance_constraints_repair_that_trial():
    """The same start with the terminal law's closed loop kept in X_f for M = 10 steps after
    x(k+H) (agents/mpc.py): every checked step of robot 2 decreases as (16) says."""
    robot = chain_trial(1, invariance_steps=10)["2"]
    assert robot["converged"]
    assert robot["lemma_checked"] >= 5  # not vacuous
    assert robot["lemma_violations"] == 0, robot["lemma_failures"]


def test_the_tracking_laws_computed_x_f_needs_no_invariance_constraints():
    """The scenario's terminal law: X_f computed invariant under it (agents/invariance.py), so (9)
    alone is enough and the same start decreases at every checked step of robot 2; without the
    rate limit, with the scenario's (dw = 0.15), and with tight ones (dv = 3, dw = 0.1), X_f then
    within them too and the MPC's last input within them of the law's at x(k+H). (Trial 4 with the
    tight limits failed (16) at one step while X_f ignored them and the law's appended input was
    held back by them.)"""
    for robot in (chain_trial(1, invariance_steps=0, terminal="tracking")["2"],
                  chain_trial(1, invariance_steps=0, terminal="tracking", rate_limits=True)["2"],
                  chain_trial(4, invariance_steps=0, terminal="tracking", rate_limits=(3.0, 0.1))["2"]):
        assert robot["converged"]
        assert robot["lemma_checked"] >= 5
        assert robot["lemma_violations"] == 0, robot["lemma_failures"]


def test_lemma_check_catches_a_switch_that_is_not_zero_inside_X_f(monkeypatch):
    """The failure NOTES.md describes: a sigmoid lambda, 0.5 on the boundary of X_f and > 0
    inside it, makes the candidate's appended step pay stage cost, and (16) fails; the trial
    above is the positive control (0 violations with the real switch)."""
    import casadi as ca

    import agents.mpc as mpc

    def sigmoid_root(x_norm2, r, band):
        return ca.sqrt(1.0 / (1.0 + ca.exp(-(ca.sqrt(x_norm2 + 1e-12) - r) * 4.0 / band)))

    monkeypatch.setattr(mpc, "switch_root", sigmoid_root)
    monkeypatch.setattr(mpc, "_PROBLEMS", {})  # build the mutated problem, not the cached one
    robot = chain_trial(1, invariance_steps=10)["2"]
    assert robot["lemma_violations"] > 0


def test_slots_follow_the_set_points():
    raw = load_raw(CHAIN)
    slots = slot_poses(raw)
    assert np.allclose(slots["1"], [0.0, 0.0, 0.0])
    assert np.allclose(slots["5"], [-80.0, 0.0, 0.0])  # four set points [-20, 0] behind the root
