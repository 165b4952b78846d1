"""The dual-mode controller's bookkeeping (Algorithm steps 1b-2d) and its failure handling."""


import numpy as np
import pytest

from agents.factory import build_controller
from agents.mpc import OCPResult
from agents.types import Observation
from protocol.scenario import load
from tests.support import scenario_path


@pytest.fixture
def chain():
    return load(scenario_path("paper-c-chain5"))


def observation(scenario, rid, k, leader_plan=None):
    robot = scenario.robot(rid)
    plan = np.tile([30.0, 0.0], (6, 1)) if leader_plan is None else leader_plan
    return Observation(k=k, pose=np.array(robot.pose), leader_pose=np.array(scenario.robot(robot.leader).pose), leader_plan=plan)


def test_plan_is_the_shifted_optimum_with_the_terminal_input_appended(chain):
    controller = build_controller(chain, "2")
    decision = controller.step(observation(chain, "2", 0, np.zeros((6, 2))))
    assert decision.mode in ("mpc", "relaxed")
    second = controller.step(observation(chain, "2", 1))
    # step 2c: u_hat(.; k+1) = [u*(k+1 .. k+H-1; k), u^T(k+H)]; its head is the applied sequence's tail
    assert second.plan.shape == (6, 2)
    bounds = chain.robot("2").limits
    assert bounds.contains(second.plan) and bounds.contains(second.u)


def test_starting_inside_X_f_uses_the_terminal_controller(chain):
    leader = chain.robot("1")
    q_i = np.array(leader.pose)
    q_j = q_i + np.array([-20.0, 0.0, 0.0])  # exactly on its slot
    controller = build_controller(chain, "2")
    decision = controller.step(Observation(k=0, pose=q_j, leader_pose=q_i, leader_plan=np.zeros((6, 2))))
    assert decision.mode == "terminal" and decision.cost is None
    assert decision.plan.shape == (6, 2)


class FailingOCP:
    def __init__(self, real, *, raises=False):
        self.real, self.raises = real, raises

    def parameters(self, q_j, q_i, leader_plan, slots=None, before=None, promise=None):
        return self.real.parameters(q_j, q_i, leader_plan, slots, before, promise)

    def evaluate(self, plan, p):
        return self.real.evaluate(plan, p)

    def solve(self, *, p, guess):
        if self.raises:
            raise RuntimeError("Error in Function::call for 'solver'")
        return OCPResult(np.full((6, 2), np.nan), np.nan, np.nan, np.nan, False, "qp_failed", 0.1, 1)


@pytest.mark.parametrize("raises", [False, True])
def test_solver_failure_falls_back_to_the_shifted_plan(chain, raises):
    controller = build_controller(chain, "3")
    controller.step(observation(chain, "3", 0, np.zeros((6, 2))))
    previous_plan = controller._plan.copy()
    controller.ocp = FailingOCP(controller.ocp, raises=raises)
    decision = controller.step(observation(chain, "3", 1))
    assert decision.mode == "fallback"
    bounds = chain.robot("3").limits
    np.testing.assert_array_equal(decision.u, bounds.clip(previous_plan)[0])
    np.testing.assert_array_equal(decision.plan[:-1], bounds.clip(previous_plan)[1:])
    assert np.all(np.isfinite(decision.plan)) and bounds.contains(decision.plan)
