"""The end of a fleet run: its summary JSON (the in-process summary plus what only a distributed
run has: late, missing and rejected messages, losses, restarts, processes, hosts), the trace of
every pose and input for `fleet figures`, and the per-host table."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from launch.analysis.runner import RunRecord
from launch.analysis.summary import build_summary
from launch.hosts.remote import RemoteHost
from launch.local.observer import BusRecord
from launch.local.supervisor import Supervisor
from launch.local.watch import Watch
from protocol.scenario import Scenario


def fleet_summary(scenario, bus: BusRecord, supervisor: Supervisor, watch: Watch, *, mode, run_id, outcome) -> dict:
    record = bus.run_record()
    ran = record.steps
    summary = build_summary(scenario, record, mode=mode)
    summary["steps_planned"] = scenario.steps
    summary["run"] = run_id
    summary["complete"] = bus.complete()
    summary["outcome"] = outcome
    if mode == "realtime":
        summary["late_commands"] = dict(bus.clock.late)
        summary["missing_commands"] = dict(bus.clock.missing)
    summary["lost_robots"] = dict(bus.clock.lost)
    summary["rejoined_robots"] = dict(bus.clock.rejoined)
    summary["restarts"] = dict(watch.restarts)
    summary["rejected_messages"] = {**bus.rejected_by_robot, "world": dict(bus.clock.rejected), "launcher": bus.rejections.nonzero()}
    if scenario.plant.ros2:  # the boundary to the robots: rejected odometry, time-outs, what was said
        summary["plant"] = {"kind": scenario.plant.kind, "events": dict(bus.plant_counts),
                            "event_log": [{"step": k, "what": what} for k, what in bus.events[:200]]}
    summary["processes"] = supervisor.resources()
    summary["recording"] = _recording(bus.record_report)
    for rid, marks in bus.cpu_s.items():
        robot = summary["robots"][rid]
        if len(marks) == 2 and marks[1][0] > marks[0][0]:
            (k0, c0), (k1, c1) = marks
            robot["cpu_ms_per_step"] = (c1 - c0) / (k1 - k0) * 1e3
        sources = bus.leader_sources[rid][:ran]
        if scenario.robot(rid).leader is not None:
            robot["leader_inputs"] = {s: sources.count(s) for s in sorted(set(sources))}
            robot["leader_input_runs"] = _runs(sources)
        robot["missing_telemetry"] = sum(1 for row in bus.modes[:ran] if row[bus.ids.index(rid)] == "missing")
    return summary


def _recording(report) -> dict:
    """What the recorder says its file holds: the steps with poses, and those it never received."""
    if report is None:
        return {"reported": False}
    return {"reported": True, "steps_with_poses": report.logged, "steps_without_poses": sum(b - a + 1 for a, b in report.missing),
            "missing": [[a, b] for a, b in report.missing], "parts": report.parts}


def _runs(values: list[str]) -> list[list]:
    """[[first step, last step, value], ...] of the runs of equal values."""
    runs: list[list] = []
    for k, value in enumerate(values):
        if runs and runs[-1][2] == value and runs[-1][1] == k - 1:
            runs[-1][1] = k
        else:
            runs.append([k, k, value])
    return runs


def json_default(value):
    if isinstance(value, float) and not np.isfinite(value):
        return None
    raise TypeError(type(value))


def hosts_summary(scenario: Scenario, bus: BusRecord, hosts: dict[str, RemoteHost], origin: float) -> dict:
    """Per host (and "this host"): its pieces, the times it was unreachable (s since the launcher
    started), the channel's round trip and the world's command latency of its robots."""
    out = {}
    for host in ["this host", *hosts]:
        robots = [r.id for r in scenario.robots if (scenario.host_of(r.id) or "this host") == host]
        latency = [x for rid in robots for x in bus.latency_ms[rid]]
        entry = {"pieces": [p for p in ("world", "recorder") if (scenario.host_of(p) or "this host") == host] + robots,
                 "cmd_latency_ms": {"median": float(np.median(latency)), "p99": float(np.percentile(latency, 99))} if latency else None}
        if host in hosts:
            entry.update(unreachable_s=hosts[host].unreachable_s(origin), round_trip_ms=hosts[host].round_trip,
                         rejected_reports=hosts[host].rejected)
        out[host] = entry
    return out


def format_hosts(hosts: dict) -> str:
    lines = ["host        pieces                          cmd latency ms med/p99  channel rtt ms  unreachable (s)"]
    for host, entry in hosts.items():
        latency = entry["cmd_latency_ms"]
        lat = f"{latency['median']:.2f}/{latency['p99']:.2f}" if latency else "-"
        rtt = f"{entry['round_trip_ms']:.2f}" if "round_trip_ms" in entry else "-"
        away = ", ".join(f"{a}-{b if b is not None else 'end'}" for a, b in entry.get("unreachable_s", [])) or "-"
        lines.append(f"{host:<11} {', '.join(entry['pieces']):<31} {lat:>22}  {rtt:>14}  {away}")
    return "\n".join(lines)


def write_trace(path: Path, record: RunRecord) -> None:
    """Every pose, applied input and mode of the run (what `fleet figures` draws from)."""
    np.savez_compressed(path, robot_ids=np.array(record.robot_ids), poses=record.poses, inputs=record.inputs,
                        modes=np.array(record.modes, dtype="U16").reshape(record.steps, len(record.robot_ids)))
