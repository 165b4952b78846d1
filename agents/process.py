"""`fleet agent --robot ID`: one robot in its own OS process, wired to Zenoh.

Per step k (the Algorithm's step, see agents/dualmode.py):
  receive pose q_j(k) from the world        -> publish state q_j(k) for j's followers (1a)
  receive the leader's state q_i(k) and its plan u_hat_i(.; k) (sent at k-1; zeros at k = 0)
  decide with the robot's controller        -> publish cmd u_j(k) to the world,
                                               plan u_hat_j(.; k+1) to j's followers (2d),
                                               telemetry (mode, J*, solve time, errors, ...)
Only what arrives over Zenoh is used. Lockstep waits for every input of step k, so a run is
deterministic.

Real time: the robot waits for its leader at most `wait` seconds (wall) after its own pose.
Then it uses the last plan it has, shifted to step k with its last input held as the tail
(the leader's terminal input cannot be computed here), and the leader's state predicted from
its last state along that plan: telemetry says leader_plan "shifted", leader_state
"predicted". After H such steps in a row the last plan is used up: the robot is in degraded
mode (leader_plan "lost"), following a virtual leader that dead-reckons on the last input it
knew, until its leader's messages come back. Messages older than `max_age` (three control
periods) when they are handled are rejected as "stale", never applied.

The world's liveliness token is watched: when it vanishes (world killed, or the router gone)
the robot stops commanding and exits with an error within a few milliseconds.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import zenoh

from agents.geometry import formation_errors
from agents.plans import initial_plan
from agents.types import Observation
from launch.controllers import build_controller
from launch.scenario import LINK_FAMILIES, Scenario
from protocol.bus import APPEARED, VANISHED, DelayLine, FaultyPublisher, Inbox, Rejections
from protocol.keys import WORLD, Keys
from protocol.messages import Cmd, MessageError, Plan, State, Telemetry, decode, encode, now_ns
from protocol.process import instance_id
from world.model import rollout_poses


class AgentAbort(RuntimeError):
    pass


class Agent:
    AHEAD = 10  # steps: messages stamped further in the future are not kept
    WORLD_GRACE = 0.25  # s: the world's "done" may arrive just after its token vanishes

    def __init__(self, *, scenario: Scenario, robot_id: str, keys: Keys, session: zenoh.Session, log: logging.Logger,
                 mode: str = "lockstep", rtf: float = 1.0, timeout: float = 60.0):
        self.scenario, self.robot_id, self.keys, self.session, self.log = scenario, robot_id, keys, session, log
        self.mode, self.timeout = mode, timeout
        period = scenario.dt / rtf
        self.wait = 0.5 * period
        self.max_age_ns = int(3 * period * 1e9)
        self.robot = scenario.robot(robot_id)
        self.leader = self.robot.leader
        self.controller = build_controller(scenario, robot_id)
        self.leader_plan_length = scenario.plan_length(self.leader) if self.leader else None
        self.rejections = Rejections(log)
        self.inbox = Inbox(self.rejections)
        self.k = 0  # the step this robot acts on next
        self.poses: dict[int, tuple] = {}
        self.leader_states: dict[int, np.ndarray] = {}
        self.leader_plans: dict[int, np.ndarray] = {}  # by the first step a plan covers
        self.finished: str | None = None  # "done" or "abort: ..."
        self.world_vanished_at: float | None = None
        self.shifted_in_a_row = 0
        self.controller_cpu_s = 0.0
        self.stalls = {s.step: s.seconds for s in scenario.faults.stalls if s.robot == robot_id}
        self._pose_seen_at: float | None = None

    # ------------------------------------------------------------ bus
    def _declare(self):
        keys, rid = self.keys, self.robot_id
        self.inbox.subscribe(self.session, keys.pose(rid))
        self.inbox.subscribe(self.session, keys.clock)
        self.inbox.watch_liveliness(self.session, keys.alive_role("world"))
        if self.leader:
            self.inbox.subscribe(self.session, keys.robot(self.leader, "state"))
            self.inbox.subscribe(self.session, keys.robot(self.leader, "plan"))
        block = zenoh.CongestionControl.BLOCK
        faults = self.scenario.faults
        rng = np.random.default_rng([faults.seed, *map(ord, rid)])
        delay_line = DelayLine() if any(faults.link(f) and faults.link(f).delay for f in LINK_FAMILIES) else None
        self.pub = {}
        for family in ("state", "plan", "cmd", "telemetry"):
            publisher = self.session.declare_publisher(keys.robot(rid, family), congestion_control=block)
            link = faults.link(family)
            self.pub[family] = publisher if link is None else FaultyPublisher(publisher, link, rng, delay_line)

    def _handle(self, item) -> None:
        key, payload, _ = item
        if payload is APPEARED or payload is VANISHED:
            if self.keys.parse_alive(key) is not None:
                self.world_vanished_at = None if payload is APPEARED else time.monotonic()
            return
        parsed = self.keys.parse(key)
        if parsed is None:
            return
        family, subject = parsed
        try:
            if family == "clock":
                clock = decode(payload, expect="clock", subject=WORLD)
                if clock.phase in ("done", "abort"):
                    self.finished = clock.phase if clock.phase == "done" else f"abort: {clock.detail}"
            elif family == "pose" and subject == self.robot_id:
                pose = self._fresh(decode(payload, expect="pose", subject=subject))
                self._check_pose_step(pose)
                self.poses[pose.k] = pose.pose
            elif family == "state" and subject == self.leader:
                state = self._fresh(decode(payload, expect="state", subject=subject))
                self._check_step(state.k, state.k >= self.k and state.k not in self.leader_states)
                self.leader_states[state.k] = np.array(state.pose)
            elif family == "plan" and subject == self.leader:
                plan = self._fresh(decode(payload, expect="plan", subject=subject, plan_length=self.leader_plan_length))
                self._check_step(plan.k, plan.k >= self.k and plan.k not in self.leader_plans)
                self.leader_plans[plan.k] = np.array(plan.plan)
        except MessageError as error:
            self.rejections.add(error, key)

    def _fresh(self, message):
        """Real time: reject a message that is older than max_age when it is handled."""
        if self.mode == "realtime" and now_ns() - message.stamp_ns > self.max_age_ns:
            raise MessageError("stale", f"step {message.k} message is {(now_ns() - message.stamp_ns) / 1e6:.0f} ms old")
        return message

    def _check_step(self, k: int, ok: bool) -> None:
        """The past, a replay or a duplicate; or more than AHEAD steps beyond the newest pose."""
        newest = max(self.k, max(self.poses, default=self.k))
        if self.mode == "realtime" and self.k == 0 and not self.poses:
            newest = self.scenario.steps  # a robot (re)started mid-run does not know the step yet
        if not ok or k > newest + self.AHEAD:
            raise MessageError("step", f"message for step {k} while robot {self.robot_id} is at step {self.k}")

    def _check_pose_step(self, pose) -> None:
        """Lockstep: the next steps only. Real time: any later step of the run, so that a robot
        that hung or was restarted catches up (the pose has passed the age check already, so
        it is the world's current one)."""
        ok = self.k <= pose.k <= self.scenario.steps and pose.k not in self.poses
        if self.mode == "lockstep" or not ok:
            self._check_step(pose.k, ok)

    # ------------------------------------------------------------ run
    def run(self) -> str:
        self._declare()
        token = self.session.liveliness().declare_token(self.keys.alive("robot", self.robot_id, instance_id()))
        try:
            return self._loop()
        finally:
            token.undeclare()
            self.log.info("cpu %.3f s (controller %.3f s) over %d steps; rejected %s",
                          time.process_time(), self.controller_cpu_s, self.k, self.rejections.nonzero())

    def _loop(self) -> str:
        last_progress = time.monotonic()
        while True:
            item = self.inbox.get(0.05 if self.poses else 0.5)
            while item is not None:
                self._handle(item)
                item = self.inbox.get(0)
            if self.finished is not None:
                return self.finished
            if self.world_vanished_at is not None and time.monotonic() - self.world_vanished_at > self.WORLD_GRACE:
                return "abort: the world's liveliness token vanished (world or router lost)"
            if self._try_step():
                last_progress = time.monotonic()
            elif time.monotonic() - last_progress > self.timeout:
                raise AgentAbort(f"no progress at step {self.k} for {self.timeout:.0f} s")

    def _try_step(self) -> bool:
        if self.k not in self.poses:
            newer = [k for k in self.poses if k > self.k]
            if self.mode != "realtime" or not newer:
                return False
            self.k = max(newer)  # real time: it fell behind, act on the newest pose
            self._pose_seen_at = None
        if self.k >= self.scenario.steps:
            return False  # the world's final pose: nothing to decide
        k, q_j = self.k, np.array(self.poses[self.k])
        if self._pose_seen_at is None:
            self._pose_seen_at = time.monotonic()
            self.pub["state"].put(encode(State(k=k, t=k * self.scenario.dt, sender=self.robot_id, stamp_ns=now_ns(), pose=tuple(q_j))))
        leader_pose, leader_plan, plan_source, state_source = self._leader_inputs(k)
        if self.leader and leader_pose is None:
            newer = [s for s in self.poses if s > k]
            overdue = self._pose_seen_at is not None and time.monotonic() - self._pose_seen_at > self.wait
            if self.mode == "realtime" and newer and overdue:  # this step cannot complete: move on to the newest pose
                self.k, self._pose_seen_at = max(newer), None
            return False  # still waiting for the leader
        if k in self.stalls:
            time.sleep(self.stalls.pop(k))  # test double: a control loop that hangs inside a step
        started, cpu0 = time.perf_counter(), time.process_time()
        obs = Observation(k=k, pose=q_j, leader_pose=leader_pose, leader_plan=leader_plan)
        decision = self.controller.step(obs)
        step_ms = (time.perf_counter() - started) * 1e3
        self.controller_cpu_s += time.process_time() - cpu0
        self._publish(k, q_j, obs, decision, plan_source, state_source, step_ms)
        self.k += 1
        self._pose_seen_at = None
        for store in (self.poses, self.leader_states, self.leader_plans):  # keep the newest of each: it may be all we get
            for old in [s for s in store if s < self.k - 1 and s != max(store)]:
                del store[old]
        return True

    def _leader_inputs(self, k: int):
        """(q_i(k), u_hat_i(.; k), plan source, state source), or (None, ...) to keep waiting."""
        if not self.leader:
            return None, None, "none", "none"
        plan = initial_plan(self.leader_plan_length) if k == 0 else self.leader_plans.get(k)
        state = self.leader_states.get(k)
        if plan is not None and state is not None:
            self.shifted_in_a_row = 0
            return state, plan, "zeros" if k == 0 else "received", "received"
        overdue = self.mode == "realtime" and time.monotonic() - self._pose_seen_at > self.wait
        if not overdue:
            return None, None, "", ""
        plan_source, state_source = "received", "received"
        if plan is None:
            plan = self._shifted_plan(k)
            self.shifted_in_a_row += 1
            plan_source = "shifted" if self.shifted_in_a_row <= self.leader_plan_length else "lost"
        else:
            self.shifted_in_a_row = 0
        if state is None:
            state, state_source = self._predicted_state(k), "predicted"
        if plan is None or state is None:
            return None, None, "", ""
        return state, plan, plan_source, state_source

    def _last(self, store: dict, k: int):
        older = [s for s in store if s < k]
        return (max(older), store[max(older)]) if older else (None, None)

    def _shifted_plan(self, k: int) -> np.ndarray | None:
        """The last plan advanced to step k, its last input held; zeros before any plan."""
        start, plan = self._last(self.leader_plans, k)
        if plan is None:
            return initial_plan(self.leader_plan_length)
        shift = min(k - start, len(plan))
        return np.vstack([plan[shift:], np.repeat(plan[-1:], shift, axis=0)])

    def _predicted_state(self, k: int) -> np.ndarray | None:
        """The leader's last state rolled forward to step k along the plan it had for that step."""
        start, state = self._last(self.leader_states, k)
        if state is None:
            return None
        inputs = self.leader_plans[start] if start in self.leader_plans else self._shifted_plan(start)
        steps = k - start
        inputs = np.vstack([inputs, np.repeat(inputs[-1:], max(0, steps - len(inputs)), axis=0)])[:steps]
        return rollout_poses(state, inputs, self.scenario.dt)[-1]

    def _publish(self, k, q_j, obs, decision, plan_source, state_source, step_ms) -> None:
        rid, t = self.robot_id, k * self.scenario.dt
        self.pub["cmd"].put(encode(Cmd(k=k, t=t, sender=rid, stamp_ns=now_ns(), u=tuple(map(float, decision.u)))))
        plan = tuple(tuple(map(float, u)) for u in decision.plan)
        self.pub["plan"].put(encode(Plan(k=k + 1, t=t, sender=rid, stamp_ns=now_ns(), plan=plan)))
        errors = None
        if self.leader:
            errors = formation_errors(obs.leader_pose, q_j, self.robot.setpoint.cartesian, self.robot.setpoint.polar)
        telemetry = Telemetry(
            k=k, t=t, sender=rid, stamp_ns=now_ns(), mode=decision.mode, cost=decision.cost, solve_ms=decision.solve_ms,
            status=decision.status[:256], errors=errors, leader_plan=plan_source, leader_state=state_source,
            step_ms=step_ms, cpu_s=time.process_time(), rejected=self.rejections.nonzero(),
        )
        self.pub["telemetry"].put(encode(telemetry))
