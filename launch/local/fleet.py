"""`fleet run SCENARIO`: the whole fleet as separate processes over Zenoh.

Starts, in this order: a Zenoh router on a free loopback port, the recorder, one agent per
robot, then the world (which waits for every robot's and the recorder's liveliness token
before step 0). The launcher itself watches the bus (clock, poses, telemetry) for progress
and for the summary. It waits for the world's "done", lets every child exit, stops the
router, and exits 0 only if every child ended cleanly. On Ctrl-C (SIGINT or SIGTERM) it stops
world and agents, then the recorder (which closes the recording), then the router; a child
that does not stop within 1.5 s of its turn is killed. What happens when a child ends early: `Watch`.
"""

from __future__ import annotations

import json
import os
import secrets
import sys
import time
from pathlib import Path

import numpy as np

from launch.analysis.runner import RunRecord
from launch.analysis.summary import build_summary, format_summary
from launch.hosts.keys import default_key_dir, load_keys
from launch.hosts.remote import RemoteHost, host_files
from launch.local.supervisor import Supervisor, free_port, wait_for_port
from launch.security.access import make_security, read_credentials
from launch.security.tls import make_ca, make_tls
from protocol.bus import Rejections, Tap, client_session, decode_observed
from protocol.keys import HostKeys, Keys
from protocol.lifecycle import STOP_EXIT_CODES, Stop, install_stop_handlers, instance_id, process_logger, settle_memory
from protocol.messages import MessageError
from protocol.scenario import Scenario


class BusRecord:
    """Rebuilds the run from what the world and the robots published: poses and the applied
    commands from the world's Poses, modes, J* and solve times from the robots' Decisions."""

    def __init__(self, scenario: Scenario, keys: Keys, log):
        self.scenario, self.keys = scenario, keys
        self.ids = tuple(r.id for r in scenario.robots)
        K, N = scenario.steps, len(self.ids)
        self.poses = np.full((K + 1, N, 3), np.nan)
        self.applied = np.full((K, N, 2), np.nan)
        self.modes = [["missing"] * N for _ in range(K)]
        self.costs = [[None] * N for _ in range(K)]
        self.solve_ms = [[None] * N for _ in range(K)]
        self.plans = [[None] * N for _ in range(K)]
        self.avoid = [["missing"] * N for _ in range(K)]
        self.clearance = [[None] * N for _ in range(K)]
        self.rejected_by_robot: dict[str, dict[str, int]] = {}
        self.cpu_s: dict[str, list[tuple[int, float]]] = {rid: [] for rid in self.ids}  # (k, cpu_s): first and last
        self.leader_sources = {rid: ["missing"] * K for rid in self.ids}  # telemetry's leader_plan, per step
        self.latency_ms: dict[str, list[float]] = {rid: [] for rid in self.ids}  # the world's, per command
        self.clock = None  # last clock message
        self.progress = 0  # the latest step whose pose was seen
        self.progress_at: float | None = None  # and when
        self.started_at = self.finished_at = None
        self.rejections = Rejections(log)
        self.tap = Tap(self.rejections)
        self.rows = {"poses": N, **{rid: scenario.plan_length(rid) for rid in self.ids}}

    def subscribe(self, session) -> None:
        for key in (self.keys.clock, self.keys.poses, self.keys.all_decisions):
            self.tap.subscribe(session, key)

    def pump(self, wait: float) -> None:
        """Wait `wait` seconds, then take what has arrived (the launcher is an observer: it reads
        the bus in batches, off the fleet's critical path)."""
        if wait > 0:
            time.sleep(wait)
        for key, payload, _ in self.tap.drain():
            self._handle(key, payload)

    def _handle(self, key, payload) -> None:
        try:
            observed = decode_observed(self.keys, self.ids, key, payload, self.rows)
        except MessageError as error:
            self.rejections.add(error, key)
            return
        if observed is None:
            return
        family, subject, message = observed
        K = self.scenario.steps
        if family == "clock":
            self.clock = message
            if message.phase == "start":
                self.started_at = time.monotonic()
            elif message.phase in ("done", "abort"):
                self.finished_at = time.monotonic()
        elif family == "poses" and 0 <= message.k <= K:
            if message.k > self.progress:
                self.progress, self.progress_at = message.k, time.monotonic()
            self.poses[message.k] = message.poses
            for rid, ms in message.cmd_latency_ms.items():
                if rid in self.latency_ms:
                    self.latency_ms[rid].append(ms)
            if message.k > 0 and message.applied is not None:
                self.applied[message.k - 1] = message.applied
        elif family == "decision" and 0 <= message.k < K:
            n = self.ids.index(subject)
            self.modes[message.k][n] = message.mode
            self.costs[message.k][n] = message.cost
            self.solve_ms[message.k][n] = message.solve_ms
            self.plans[message.k][n] = message.plan
            self.avoid[message.k][n] = message.avoid
            self.clearance[message.k][n] = message.clearance
            self.rejected_by_robot[subject] = message.rejected
            self.leader_sources[subject][message.k] = message.leader_plan
            marks = self.cpu_s[subject]
            if len(marks) < 2:
                marks.append((message.k, message.cpu_s))
            else:
                marks[1] = max(marks[1], (message.k, message.cpu_s))

    @property
    def done(self) -> bool:
        return self.clock is not None and self.clock.phase in ("done", "abort")

    def complete(self) -> bool:
        """Every pose and every applied command of the run was seen (telemetry may have gaps,
        while a robot was lost: `missing_telemetry` per robot counts them)."""
        return bool(np.isfinite(self.poses).all() and np.isfinite(self.applied).all())

    def steps_run(self) -> int:
        """The scenario's K once the world said "done"; for a run stopped or aborted before its
        end, the steps whose poses all came in (the summary covers those)."""
        if self.clock is not None and self.clock.phase == "done":
            return self.scenario.steps
        seen = np.isfinite(self.poses).all(axis=(1, 2))
        return max(int(np.argmin(seen)) - 1, 0) if not seen.all() else self.scenario.steps

    def run_record(self) -> RunRecord:
        ran = self.steps_run()
        record = RunRecord(robot_ids=self.ids, poses=self.poses[:ran + 1], inputs=self.applied[:ran])
        record.modes, record.costs, record.solve_ms = self.modes[:ran], self.costs[:ran], self.solve_ms[:ran]
        record.plans = self.plans[:ran]
        record.avoid, record.clearance = self.avoid[:ran], self.clearance[:ran]
        if self.started_at is not None:
            record.wall_time = (self.finished_at or self.progress_at or self.started_at) - self.started_at
        return record


def _run_id(scenario: Scenario) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = "".join(ch if ch.isalnum() or ch in "-_" else "-" for ch in scenario.name)[:40]
    return f"{base}-{stamp}-{secrets.token_hex(3)}"


def run_fleet(*, scenario: Scenario, scenario_path: str, overrides: list[str], mode: str, rtf: float,
              run_dir: Path | None, record: Path | None, summary_path: Path | None, quiet: bool, secure: bool = True,
              tls: bool = False, listen: str | None = None, key_dir: Path | None = None) -> int:
    """`listen` (tcp/ADDR:PORT or tls/...): the endpoint other hosts reach this host's router at,
    needed when the scenario places pieces on other hosts; `key_dir`: their host keys."""
    placement = {host: list(pieces) for host, pieces in scenario.placement}
    host_keys = load_keys(key_dir or default_key_dir(), list(placement)) if placement else {}  # (before anything is made)
    log = process_logger("launcher")
    install_stop_handlers(deadline=6.0)  # SIGINT and SIGTERM raise Stop: the fleet is torn down in order
    run_id = _run_id(scenario)
    run_dir = Path(run_dir) if run_dir is not None else Path("runs") / run_id
    run_dir.mkdir(parents=True, exist_ok=True)
    record = record if record is not None else run_dir / "run.rrd"
    summary_path = summary_path if summary_path is not None else run_dir / "summary.json"
    keys = Keys(run_id)
    port = free_port()
    endpoint = f"{'tls' if tls else 'tcp'}/127.0.0.1:{port}"
    common = [scenario_path, "--connect", endpoint, "--run", run_id, *[a for o in overrides for a in ("--set", o)]]
    listen_host = listen.split("/", 1)[1].rsplit(":", 1)[0] if listen else None
    certificates = (make_tls(run_dir / "tls", hosts=("127.0.0.1", "localhost", *([listen_host] if listen_host else [])),
                             ca=make_ca(key_dir or default_key_dir()) if placement else None) if tls else None)
    client_tls = certificates.client_config() if certificates else None
    if certificates:
        common += ["--tls", str(run_dir / "tls")]
    security = (make_security(run_dir, run_id, [r.id for r in scenario.robots], endpoint, tls=client_tls,
                              router_tls=certificates.router_config() if certificates else None, placement=placement,
                              hosts=list(placement), host_passwords={h: k.zenoh_password for h, k in host_keys.items()},
                              zid=_zenoh_id() if placement else None) if secure else None)
    router_config = security.router_config if security else None
    if certificates and not security:
        router_config = run_dir / "router.json5"
        router_config.write_text(json.dumps({"transport": {"link": {"tls": certificates.router_config()}}}) + "\n")

    def auth(user: str) -> list[str]:
        return ["--auth", str(security.credentials[user])] if security else []
    remote = ["{scenario}", "--connect", "{connect}", "--run", run_id, *[a for o in overrides for a in ("--set", o)],
              *(["--tls", "{dir}/tls"] if certificates else [])]

    def piece(piece_id: str, args: list[str], user: str) -> tuple[list[str], str | None]:
        """(args, host) of a piece: on its host, with that host's paths and router."""
        host = scenario.host_of(piece_id)
        if host is None:
            return [*args[:1], *common, *auth(user), *args[1:]], None
        return [*args[:1], *remote, "--auth", f"{{dir}}/{user}.json", *args[1:]], host
    supervisor = Supervisor(run_dir)
    print(f"run {run_id}: {len(scenario.robots)} robots, {mode}, router {endpoint}{' and ' + listen if listen else ''}, "
          f"run directory {run_dir}", file=sys.stderr)
    stopped: str | None = None  # the signal that stopped the launcher
    outcome = "incomplete"
    bus = BusRecord(scenario, keys, log)
    watch = Watch(scenario, supervisor, bus, mode=mode, quiet=quiet)
    hosts: dict[str, RemoteHost] = {}
    started_at = time.monotonic()
    try:
        router = supervisor.start("router", ["router", "--listen", endpoint, *(["--listen", listen] if listen else []),
                                             *(["--config", str(router_config)] if router_config else [])])
        if not wait_for_port(port, 20.0):
            raise RuntimeError(f"the router did not open {endpoint} (see {router.log_path})")
        run_info = {"run": run_id, "router": endpoint, "listen": listen, "scenario": scenario.name,
                    "scenario_path": str(Path(scenario_path).resolve()), "overrides": list(overrides), "mode": mode,
                    "secure": security is not None, "observer": str(security.observer_config) if security else None,
                    "placement": placement}
        partial = run_dir / "run.json.partial"  # for observers: written once the router listens, whole or not at all
        partial.write_text(json.dumps(run_info) + "\n")
        os.replace(partial, run_dir / "run.json")
        supervisor.start_spawner(scenario_path, overrides)  # it imports and builds while the recorder starts
        with client_session(endpoint, read_credentials(security.credentials["launcher"]) if security else None, client_tls) as session:
            try:
                if placement:
                    launcher_token = session.liveliness().declare_token(HostKeys.launcher(instance_id()))  # noqa: F841 (held)
                    for host, pieces in placement.items():
                        hosts[host] = supervisor.hosts[host] = _open_host(
                            host, host_keys[host], session, run_id, log, listen=listen, scenario_path=scenario_path,
                            overrides=overrides, security=security, pieces=pieces, tls_dir=run_dir / "tls" if certificates else None)
                args, host = piece("recorder", ["record", "--out", str(record) if scenario.host_of("recorder") is None
                                                else "{run}/run.rrd"], "recorder")
                recorder = supervisor.start("recorder", args, host=host)
                for r in scenario.robots:
                    args, host = piece(r.id, ["agent", "--robot", r.id, "--mode", mode, "--rtf", str(rtf)], f"robot-{r.id}")
                    supervisor.start(f"agent-{r.id}", args, fork=True, host=host)
                bus.subscribe(session)
                args, host = piece("world", ["world", "--mode", mode, "--rtf", str(rtf), "--expect", "recorder", "--timing",
                                             str(run_dir / "timing.json") if scenario.host_of("world") is None
                                             else "{run}/timing.json"], "world")
                world = supervisor.start("world", args, fork=True, host=host)
                if placement:
                    _print_placement(scenario, hosts)
                settle_memory()
                outcome = watch.run(world)
                if outcome == "done":
                    supervisor.wait([c for c in supervisor.children if c.name not in ("router", "recorder", "spawner")], timeout=10.0)
                    supervisor.wait([recorder], timeout=30.0)
                    bus.pump(0.2)
            except Stop as stop:
                stopped = _stopping(stop)
            finally:
                _teardown(supervisor, router=False)  # on any outcome or stop, before this session closes
                for remote_host in hosts.values():
                    remote_host.close()
    except Stop as stop:
        stopped = _stopping(stop)
    except RuntimeError as error:
        print(f"fleet run: {error}", file=sys.stderr)
    finally:
        _teardown(supervisor)
    failures = supervisor.failed()
    for child in failures:
        where = f" on host {child.host}" if child.host else ""
        print(f"{child.name} (pid {child.pid}{where}) ended with {child.describe_exit()}; log: {child.log_path}", file=sys.stderr)
    summary = None
    if bus.clock is not None:
        summary = _summary(scenario, bus, supervisor, watch, mode=mode, run_id=run_id,
                           outcome=f"stopped by {stopped}" if stopped else outcome)
        if placement:
            summary["hosts"] = _hosts_summary(scenario, bus, hosts, started_at)
        summary_path.write_text(json.dumps(summary, indent=2, default=_json_default) + "\n")
        write_trace(run_dir / "trace.npz", bus.run_record())
        print(format_summary(summary))
        if placement:
            print(_format_hosts(summary["hosts"]))
        recorder_host = scenario.host_of("recorder")
        where = record if recorder_host is None else f"on host {recorder_host}, {hosts[recorder_host].directory}/run.rrd"
        print(f"summary: {summary_path}\nrecording: {where}")
    if stopped:
        return 130 if stopped == "SIGINT" else 143
    ok = outcome == "done" and not failures and summary is not None and summary["complete"]
    return 0 if ok else 1


def _zenoh_id() -> str:
    """A random Zenoh id for the launcher's router (hex, 16 digits; Zenoh refuses a leading 0)."""
    return f"{secrets.randbelow(15) + 1:x}{secrets.token_hex(8)[1:]}"


def _open_host(host, key, session, run_id, log, *, listen, scenario_path, overrides, security, pieces, tls_dir) -> RemoteHost:
    """Wait for host's daemon, measure the channel, hand it the run (its router, files, spawner)."""
    remote = RemoteHost(host, key, session, run_id, log)
    remote.wait_connected(listen)
    config, files = host_files(scenario_path, security, run_id, host, pieces, listen, tls_dir=tls_dir, world_here="world" in pieces)
    remote.directory = remote.request("open", timeout=60.0, files=files, router=config, tls=tls_dir is not None,
                                      overrides=list(overrides), spawn=any(p != "recorder" for p in pieces))["directory"]
    remote.round_trip = remote.round_trip_ms()
    return remote


def _print_placement(scenario: Scenario, hosts: dict[str, RemoteHost]) -> None:
    where: dict[str, list[str]] = {}
    for piece in ["world", "recorder", *(r.id for r in scenario.robots)]:
        where.setdefault(scenario.host_of(piece) or "this host", []).append(piece if piece in ("world", "recorder") else f"robot {piece}")
    for host, pieces in where.items():
        rtt = f" (channel round trip {hosts[host].round_trip:.2f} ms)" if host in hosts else ""
        print(f"  {host}: {', '.join(pieces)}{rtt}", file=sys.stderr)


def _hosts_summary(scenario: Scenario, bus: "BusRecord", hosts: dict[str, RemoteHost], origin: float) -> dict:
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


def _format_hosts(hosts: dict) -> str:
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


def _stopping(stop: Stop) -> str:
    print(f"\nstopped by {stop}: stopping the fleet", file=sys.stderr)
    return str(stop)


def _teardown(supervisor: Supervisor, *, router: bool = True) -> None:
    """The world and the agents at once (a child that ignores the stop is killed after 1.5 s),
    then the recorder, which logs what they sent last and closes its file with the machine to
    itself, then (unless router=False) the router, which carried their traffic. Children that
    have ended already are skipped, so this may be called again."""
    children = supervisor.children
    supervisor.stop([c for c in children if c.name not in ("recorder", "router", "spawner")], grace=1.5)
    supervisor.stop([c for c in children if c.name in ("recorder", "spawner")], grace=1.5)
    if router:
        # a router takes ~0.27 s to close even when idle (measured): 1.2 s lets its own 1 s
        # watchdog act before the SIGKILL would count it as failed
        # (over several hosts 2 s: its watchdogs, not our SIGKILL, end a close that hangs, and
        # its log then says where)
        supervisor.stop([c for c in children if c.name == "router"], grace=2.0 if supervisor.hosts else 1.2)


def _summary(scenario, bus: BusRecord, supervisor: Supervisor, watch: "Watch", *, mode, run_id, outcome) -> dict:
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
    summary["processes"] = supervisor.resources()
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


def _runs(values: list[str]) -> list[list]:
    """[[first step, last step, value], ...] of the runs of equal values."""
    runs: list[list] = []
    for k, value in enumerate(values):
        if runs and runs[-1][2] == value and runs[-1][1] == k - 1:
            runs[-1][1] = k
        else:
            runs.append([k, k, value])
    return runs


def _json_default(value):
    if isinstance(value, float) and not np.isfinite(value):
        return None
    raise TypeError(type(value))


class Watch:
    """Follows the run: progress, and what to do when a child ends before the world's "done".

    - the world, the router or the spawner ends: the run is over (failed), unless the world
      exited 0 and its "done" arrives within WORLD_DONE_GRACE (the launcher can lag behind);
    - any process ended by SIGINT/SIGTERM (protocol.lifecycle.STOP_EXIT_CODES) that the launcher
      did not stop: an operator stopped a piece of the fleet, so the whole fleet stops;
    - an agent dies otherwise (killed, crashed): it is restarted if the scenario says
      restart = "on-failure" and fewer than max_restarts happened within `window` seconds;
      otherwise the run goes on without it (the world holds it still in real time; in lockstep
      the world stops the run);
    - the recorder dies: reported; the run goes on (the recording is cut short).
    """

    WORLD_DONE_GRACE = 5.0  # s: how long the world's "done" may trail its exit code 0

    def __init__(self, scenario: Scenario, supervisor: Supervisor, bus: BusRecord, *, mode: str, quiet: bool):
        self.scenario, self.supervisor, self.bus, self.mode, self.quiet = scenario, supervisor, bus, mode, quiet
        self.restarts: dict[str, int] = {}
        self._restart_times: list[float] = []
        self._handled: set[int] = set()

    MEMORY_EVERY = 5.0  # s between samples of the children's resident memory

    def run(self, world) -> str:
        K = self.scenario.steps
        last_print, last_k, last_t = 0.0, 0, time.monotonic()
        last_memory = 0.0
        while not self.bus.done:
            self.bus.pump(0.05)
            if time.monotonic() - last_memory >= self.MEMORY_EVERY:
                self.supervisor.sample_memory()
                last_memory = time.monotonic()
            verdict = self._check_children(world)
            if verdict is not None:
                # the child's last messages may still be on their way: a world that exited 0
                # published "done" first, and a busy launcher can be behind by a second or more
                drain_until = time.monotonic() + (self.WORLD_DONE_GRACE if world.returncode == 0 else 0.1)
                while not self.bus.done and time.monotonic() < drain_until:
                    self.bus.pump(0.05)
                if not self.bus.done:
                    return verdict
            now = time.monotonic()
            if not self.quiet and self.bus.clock is not None and now - last_print > 0.25:
                k = self.bus.progress
                rate = (k - last_k) / (now - last_t) if now > last_t else 0.0
                print(f"\r  step {k}/{K}  t = {k * self.scenario.dt:7.2f}  {rate:7.1f} steps/s", end="", file=sys.stderr, flush=True)
                last_print, last_k, last_t = now, k, now
        if not self.quiet:
            print(file=sys.stderr)
        return self.bus.clock.phase if self.bus.clock.phase == "done" else f"abort: {self.bus.clock.detail}"

    def _check_children(self, world) -> str | None:
        for child in list(self.supervisor.children):
            code = self.supervisor.poll(child)
            if code is None or child.pid in self._handled or child.replaced:
                continue
            self._handled.add(child.pid)
            if code == 0 and child is not world and child.name not in ("router", "spawner"):
                continue  # it saw the world's "done" before the launcher did
            what = f"{child.name} (pid {child.pid}) {child.describe_exit()}"
            if code != 0:  # (a world that exited 0 is a failure only if its "done" never comes)
                print(f"\n{what}; log: {child.log_path}", file=sys.stderr)
            if child is world or child.name in ("router", "spawner"):
                # the agents notice by themselves (the world's token vanishes; the spawner's
                # children die with it): let them exit first, unless they wait for the world to
                # come back (supervision.rejoin_within, real time): then the teardown stops them
                waits = self.mode == "lockstep" or self.scenario.supervision.rejoin_within <= 0.25
                self.supervisor.wait([c for c in self.supervisor.children if c.name.startswith("agent-")], timeout=1.5 if waits else 0.0)
                return f"failed: {what}"
            if code in STOP_EXIT_CODES and not child.stop_requested:
                return f"stopped: {what}"
            if child.name.startswith("agent-") and self._may_restart():
                child.replaced = True
                name = child.name.split(".")[0]
                self.restarts[name] = self.restarts.get(name, 0) + 1
                self.supervisor.start(f"{name}.{self.restarts[name]}", child.args, fork=True)
                print(f"restarted {name} ({self.restarts[name]} so far)", file=sys.stderr)
        return None

    def _may_restart(self) -> bool:
        policy = self.scenario.supervision
        if policy.restart != "on-failure":
            return False
        now = time.monotonic()
        self._restart_times = [t for t in self._restart_times if now - t < policy.window]
        if len(self._restart_times) >= policy.max_restarts:
            print(f"restart limit reached ({policy.max_restarts} in {policy.window:.0f} s): not restarting", file=sys.stderr)
            return False
        self._restart_times.append(now)
        return True
