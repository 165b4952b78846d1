"""`fleet run SCENARIO --in-process --record PATH`: the single-process reference run written as
the same Rerun recording the fleet's recorder writes (world/recording/writer.py), with each
robot's decision as its agent would have published it (no latency: nothing travels)."""

from __future__ import annotations

import secrets
import time

from agents.geometry import formation_errors
from launch.analysis.runner import RunRecord, run_in_process
from protocol.messages import Decision
from protocol.scenario import Scenario
from protocol.scenario.changes import apply
from world.recording.writer import Recording


def record_in_process(scenario: Scenario, path: str, *, progress=None) -> RunRecord:
    """Run the scenario in process, writing every step to the recording at `path`."""
    recording = Recording(scenario, path, recording_id=f"{scenario.name}-in-process-{secrets.token_hex(3)}")
    index = {r.id: n for n, r in enumerate(scenario.robots)}
    holder: list[RunRecord] = []  # the record being filled (run_in_process's started)
    current = [scenario]  # the scenario in effect (the run's changes, as they take effect)

    def inspect(k, controllers, decisions) -> None:
        for change in holder[0].changes[len(current) - 1:]:
            current.append(apply(current[-1], change))
            recording.adopt(current[-1])
        poses = holder[0].poses[k]
        messages = []
        for n, (robot, d) in enumerate(zip(current[-1].robots, decisions)):
            errors = None
            if robot.leader is not None:
                errors = formation_errors(poses[index[robot.leader]], poses[n], robot.setpoint.cartesian, robot.setpoint.polar)
            messages.append(Decision(k=k, t=k * scenario.dt, sender=robot.id, stamp_ns=time.time_ns(), u=tuple(map(float, d.u)),
                                     plan=d.plan, mode=d.mode, cost=d.cost, solve_ms=d.solve_ms, status=d.status[:256], errors=errors,
                                     leader_plan="none" if robot.leader is None else "received", step_ms=0.0, cpu_s=0.0, rejected={},
                                     avoid=d.avoid, clearance=d.clearance))
        recording.add(k, time.time_ns(), poses, messages, {})

    try:
        record = run_in_process(scenario, progress=progress, inspect=inspect, started=holder.append)
        recording.add(scenario.steps, time.time_ns(), record.poses[-1], [None] * len(scenario.robots), {})
        recording.event("done")
    finally:
        recording.close()
    return record
