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

import dataclasses
import json
import os
import secrets
import sys
import time
from pathlib import Path

from launch.analysis.summary import format_summary
from launch.hosts.keys import default_key_dir, load_keys
from launch.hosts.remote import RemoteHost, host_files
from launch.local.live import open_viewer
from launch.local.observer import BusRecord
from launch.local.report import fleet_summary, format_hosts, hosts_summary, json_default, write_trace
from launch.local.supervisor import Supervisor, free_port, wait_for_port
from launch.local.watch import Watch
from launch.security.access import Security, make_security, read_credentials
from launch.security.tls import TLSFiles, make_ca, make_tls
from protocol.bus import client_session
from protocol.keys import HostKeys, Keys
from protocol.lifecycle import Stop, install_stop_handlers, instance_id, process_logger, settle_memory
from protocol.scenario import Scenario
from world.recording import live as live_view


@dataclasses.dataclass
class Launch:
    """A run's set-up, made before any process starts: its id and files, the router's endpoint,
    credentials and certificates, and each piece's command line (here, or on its host)."""

    scenario: Scenario
    scenario_path: str
    overrides: list[str]
    mode: str
    rtf: float
    run_id: str
    run_dir: Path
    record: Path
    summary_path: Path
    port: int
    endpoint: str
    listen: str | None
    placement: dict[str, list[str]]
    host_keys: dict
    certificates: TLSFiles | None
    security: Security | None
    router_config: Path | None
    ros2_sim: bool = False
    live: str | None = None  # the live view's server (world/recording/live.py), if the run is served live
    view: bool = False  # and a viewer opened on it

    @property
    def keys(self) -> Keys:
        return Keys(self.run_id)

    @property
    def client_tls(self) -> dict | None:
        return self.certificates.client_config() if self.certificates else None

    def piece(self, piece_id: str, args: list[str], user: str) -> tuple[list[str], str | None]:
        """(args, host) of a piece: here with this host's router, or on its host with that host's
        paths and router (placeholders its daemon fills in)."""
        sets = [a for o in self.overrides for a in ("--set", o)]
        host = self.scenario.host_of(piece_id)
        if host is None:
            common = [self.scenario_path, "--connect", self.endpoint, "--run", self.run_id, *sets,
                      *(["--tls", str(self.run_dir / "tls")] if self.certificates else []),
                      *(["--auth", str(self.security.credentials[user])] if self.security else [])]
            return [*args[:1], *common, *args[1:]], None
        remote = ["{scenario}", "--connect", "{connect}", "--run", self.run_id, *sets,
                  *(["--tls", "{dir}/tls"] if self.certificates else []), "--auth", f"{{dir}}/{user}.json"]
        return [*args[:1], *remote, *args[1:]], host

    def here(self, piece_id: str, path: str, there: str) -> str:
        """`path` for a piece that runs on this host, `there` (its daemon's run directory) elsewhere."""
        return path if self.scenario.host_of(piece_id) is None else there


def run_fleet(*, scenario: Scenario, scenario_path: str, overrides: list[str], mode: str, rtf: float,
              run_dir: Path | None, record: Path | None, summary_path: Path | None, quiet: bool, secure: bool = True,
              tls: bool = False, listen: str | None = None, key_dir: Path | None = None, ros2_sim: bool = False,
              live: bool = False, view: bool = False) -> int:
    """`listen` (tcp/ADDR:PORT or tls/...): the endpoint other hosts reach this host's router at,
    needed when the scenario places pieces on other hosts; `key_dir`: their host keys; `live`:
    serve the recording live (`view`: and open a viewer on it: launch/local/live.py)."""
    placement = {host: list(pieces) for host, pieces in scenario.placement}
    host_keys = load_keys(key_dir or default_key_dir(), list(placement)) if placement else {}  # (before anything is made)
    log = process_logger("launcher")
    install_stop_handlers(deadline=6.0)  # SIGINT and SIGTERM raise Stop: the fleet is torn down in order
    launch = _prepare(scenario, scenario_path, overrides, mode=mode, rtf=rtf, run_dir=run_dir, record=record,
                      summary_path=summary_path, secure=secure, tls=tls, listen=listen, key_dir=key_dir,
                      placement=placement, host_keys=host_keys)
    launch.ros2_sim = ros2_sim
    launch.live, launch.view = (live_view.url(free_port()) if live or view else None), view
    supervisor = Supervisor(launch.run_dir)
    print(f"run {launch.run_id}: {len(scenario.robots)} robots, {mode}, router {launch.endpoint}{' and ' + listen if listen else ''}, "
          f"run directory {launch.run_dir}", file=sys.stderr)
    bus = BusRecord(scenario, launch.keys, log)
    watch = Watch(scenario, supervisor, bus, mode=mode, quiet=quiet)
    hosts: dict[str, RemoteHost] = {}
    started_at = time.monotonic()
    stopped: str | None = None  # the signal that stopped the launcher
    outcome = "incomplete"
    try:
        outcome, stopped = _run(launch, supervisor, bus, watch, hosts, log)
    except Stop as stop:
        stopped = _stopping(stop)
    except RuntimeError as error:
        print(f"fleet run: {error}", file=sys.stderr)
    finally:
        _teardown(supervisor)
    return _report(launch, supervisor, bus, watch, hosts, started_at=started_at, outcome=outcome, stopped=stopped)


def _prepare(scenario, scenario_path, overrides, *, mode, rtf, run_dir, record, summary_path, secure, tls, listen, key_dir,
             placement, host_keys) -> Launch:
    """The run directory, the router's endpoint on a free loopback port, the certificates (--tls)
    and the run's credentials and access control (unless --insecure)."""
    run_id = _run_id(scenario)
    run_dir = Path(run_dir) if run_dir is not None else Path("runs") / run_id
    run_dir.mkdir(parents=True, exist_ok=True)
    port = free_port()
    endpoint = f"{'tls' if tls else 'tcp'}/127.0.0.1:{port}"
    listen_host = listen.split("/", 1)[1].rsplit(":", 1)[0] if listen else None
    certificates = (make_tls(run_dir / "tls", hosts=("127.0.0.1", "localhost", *([listen_host] if listen_host else [])),
                             ca=make_ca(key_dir or default_key_dir()) if placement else None) if tls else None)
    security = (make_security(run_dir, run_id, [r.id for r in scenario.robots], endpoint,
                              tls=certificates.client_config() if certificates else None,
                              router_tls=certificates.router_config() if certificates else None, placement=placement,
                              hosts=list(placement), host_passwords={h: k.zenoh_password for h, k in host_keys.items()},
                              zid=_zenoh_id() if placement else None) if secure else None)
    router_config = security.router_config if security else None
    if certificates and not security:
        router_config = run_dir / "router.json5"
        router_config.write_text(json.dumps({"transport": {"link": {"tls": certificates.router_config()}}}) + "\n")
    return Launch(scenario=scenario, scenario_path=scenario_path, overrides=list(overrides), mode=mode, rtf=rtf, run_id=run_id,
                  run_dir=run_dir, record=record if record is not None else run_dir / "run.rrd",
                  summary_path=summary_path if summary_path is not None else run_dir / "summary.json", port=port,
                  endpoint=endpoint, listen=listen, placement=placement, host_keys=host_keys, certificates=certificates,
                  security=security, router_config=router_config)


def _run(launch: Launch, supervisor: Supervisor, bus: BusRecord, watch: Watch, hosts: dict, log) -> tuple[str, str | None]:
    """Start the router, then (over the launcher's own session) the hosts' runs, the recorder, the
    agents and the world; watch the run to its end. (outcome, the signal that stopped it or None)."""
    scenario, run_dir = launch.scenario, launch.run_dir
    # The pieces that need nothing of the router's start before it, on the other core: the spawner
    # (it imports and builds the controllers, ~0.5 s here), and a recorder on this host that has no
    # live view to wait for (it imports rerun, ~1.3 s in all, the last piece the world waits for).
    # A client that starts before its router waits for it (protocol/bus.py).
    supervisor.start_spawner(launch.scenario_path, launch.overrides)
    recorder = _start_recorder(launch, supervisor) if scenario.host_of("recorder") is None and not launch.live else None
    router = supervisor.start("router", ["router", "--listen", launch.endpoint, *(["--listen", launch.listen] if launch.listen else []),
                                         *(["--config", str(launch.router_config)] if launch.router_config else []),
                                         *(["--ignore-stop"] if "router" in scenario.faults.ignore_stop else [])])
    if not wait_for_port(launch.port, 20.0):
        raise RuntimeError(f"the router did not open {launch.endpoint} (see {router.log_path})")
    if launch.live:
        server = supervisor.start("live", ["live-server", "--port", str(live_view.port_of(launch.live))])
        if not wait_for_port(live_view.port_of(launch.live), 20.0):
            raise RuntimeError(f"the live view's server did not open {launch.live} (see {server.log_path})")
    _write_run_info(launch)
    credentials = read_credentials(launch.security.credentials["launcher"]) if launch.security else None
    outcome, stopped = "incomplete", None
    with client_session(launch.endpoint, credentials, launch.client_tls) as session:
        try:
            if launch.placement:
                launcher_token = session.liveliness().declare_token(HostKeys.launcher(instance_id()))  # noqa: F841 (held)
                for host, pieces in launch.placement.items():
                    hosts[host] = supervisor.hosts[host] = _open_host(host, launch, session, log, pieces=pieces)
            if recorder is None:
                recorder = _start_recorder(launch, supervisor)
            if launch.ros2_sim:  # the robots first: the world waits for their odometry
                supervisor.start("ros2-sim", ["ros2-sim", launch.scenario_path, *(a for o in launch.overrides for a in ("--set", o))],
                                 fork=True)
            for r in scenario.robots:
                args, host = launch.piece(r.id, ["agent", "--robot", r.id, "--mode", launch.mode, "--rtf", str(launch.rtf)],
                                          f"robot-{r.id}")
                supervisor.start(f"agent-{r.id}", args, fork=True, host=host)
            bus.subscribe(session)
            args, host = launch.piece("world", ["world", "--mode", launch.mode, "--rtf", str(launch.rtf), "--expect", "recorder",
                                                "--timing", launch.here("world", str(run_dir / "timing.json"), "{run}/timing.json")],
                                      "world")
            world = supervisor.start("world", args, fork=True, host=host)
            if launch.placement:
                _print_placement(scenario, hosts)
            if launch.view:
                open_viewer(launch.run_dir, launch.live)
            settle_memory()
            outcome = watch.run(world)
            if outcome == "done":
                # the pieces that end with the run (the live view's server, like the router, is stopped after the recorder)
                supervisor.wait([c for c in supervisor.children if c.name not in ("router", "recorder", "spawner", "ros2-sim", "live")],
                                timeout=10.0)
                supervisor.wait([recorder], timeout=30.0)
                bus.pump_until(lambda: bus.record_report is not None, 0.2)  # its report, put as it closed its file
        except Stop as stop:
            stopped = _stopping(stop)
        finally:
            _teardown(supervisor, router=False)  # on any outcome or stop, before this session closes
            if bus.record_report is None:
                bus.pump(0.1)  # the recorder's report, put as it closed its file (after a stop: not waited for above)
            for remote_host in hosts.values():
                remote_host.close()
    return outcome, stopped


def _start_recorder(launch: Launch, supervisor: Supervisor):
    args, host = launch.piece("recorder", ["record", "--out", launch.here("recorder", str(launch.record), "{run}/run.rrd"),
                                           *(["--live", launch.live] if launch.live else [])], "recorder")
    return supervisor.start("recorder", args, host=host)


def _write_run_info(launch: Launch) -> None:
    """run.json, for observers: written once the router listens, whole or not at all."""
    security = launch.security
    run_info = {"run": launch.run_id, "router": launch.endpoint, "listen": launch.listen, "scenario": launch.scenario.name,
                "scenario_path": str(Path(launch.scenario_path).resolve()), "overrides": list(launch.overrides),
                "mode": launch.mode, "secure": security is not None,
                "observer": str(security.observer_config) if security else None,
                "operator": str(security.observer_config.with_name("operator.json5")) if security else None, "placement": launch.placement,
                "live": launch.live}
    partial = launch.run_dir / "run.json.partial"
    partial.write_text(json.dumps(run_info) + "\n")
    os.replace(partial, launch.run_dir / "run.json")


def _report(launch: Launch, supervisor: Supervisor, bus: BusRecord, watch: Watch, hosts: dict, *, started_at: float,
            outcome: str, stopped: str | None) -> int:
    """Print the failed children, write the summary and the trace; the exit code of `fleet run`."""
    scenario = launch.scenario
    failures = supervisor.failed()
    # the run's outcome is the run's: infrastructure that hangs at close after "done" is a warning
    hung = [c for c in failures if outcome == "done" and not stopped and c.name in INFRASTRUCTURE and c.killed]
    failures = [c for c in failures if c not in hung]
    # with on_lost = "reparent" a robot's loss is what the scenario says to handle: the run goes on round it
    repaired = {c.note.split()[1]: n + 1 for n, c in enumerate(bus.changes) if c.origin == "supervision" and " lost" in c.note}
    lost = [c for c in failures if scenario.supervision.on_lost == "reparent" and outcome == "done" and not stopped
            and c.name.startswith("agent-")]
    failures = [c for c in failures if c not in lost]
    for child in failures:
        where = f" on host {child.host}" if child.host else ""
        print(f"{child.name} (pid {child.pid}{where}) ended with {child.describe_exit()}; log: {child.log_path}", file=sys.stderr)
    warnings = [f"{c.name} (pid {c.pid}) did not close within {c.stop_s or 0:.1f} s of its stop after the run was done: "
                f"{c.describe_exit()}; its threads at the kill: {c.log_path}" for c in hung]
    handled = []
    for c in lost:
        rid = c.name.removeprefix("agent-")
        how = f"the formation was repaired round it (change {repaired[rid]})" if rid in repaired else "nothing was repaired (see the events)"
        handled.append(f"{c.name} (pid {c.pid}) ended with {c.describe_exit()} and robot {rid} was lost: {how}; log: {c.log_path}")
    for warning in warnings + handled:
        print(f"warning: {warning}", file=sys.stderr)
    summary = None
    if bus.clock is not None:
        summary = fleet_summary(scenario, bus, supervisor, watch, mode=launch.mode, run_id=launch.run_id,
                                outcome=f"stopped by {stopped}" if stopped else outcome)
        summary["teardown_warnings"] = warnings
        summary["losses_handled"] = handled  # on_lost = "reparent": robots lost, and what was done
        if launch.placement:
            summary["hosts"] = hosts_summary(scenario, bus, hosts, started_at)
        launch.summary_path.write_text(json.dumps(summary, indent=2, default=json_default) + "\n")
        write_trace(launch.run_dir / "trace.npz", bus.run_record())
        print(format_summary(summary))
        if launch.placement:
            print(format_hosts(summary["hosts"]))
        recorder_host = scenario.host_of("recorder")
        where = launch.record if recorder_host is None else f"on host {recorder_host}, {hosts[recorder_host].directory}/run.rrd"
        parts = summary["recording"].get("parts", 1)
        more = f" and {parts - 1} more parts beside it (run.part1.rrd ...; `rerun run*.rrd` opens them as one)" if parts > 1 else ""
        print(f"summary: {launch.summary_path}\nrecording: {where}{more}")
    if stopped:
        return 130 if stopped == "SIGINT" else 143
    ok = outcome == "done" and not failures and summary is not None and summary["complete"]
    return 0 if ok else 1


INFRASTRUCTURE = ("router", "spawner", "live")  # carry the run, produce nothing of it: a hang of theirs at close is not the run's


def _run_id(scenario: Scenario) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = "".join(ch if ch.isalnum() or ch in "-_" else "-" for ch in scenario.name)[:40]
    return f"{base}-{stamp}-{secrets.token_hex(3)}"


def _zenoh_id() -> str:
    """A random Zenoh id for the launcher's router (hex, 16 digits; Zenoh refuses a leading 0)."""
    return f"{secrets.randbelow(15) + 1:x}{secrets.token_hex(8)[1:]}"


def _open_host(host: str, launch: Launch, session, log, *, pieces: list[str]) -> RemoteHost:
    """Wait for host's daemon, measure the channel, hand it the run (its router, files, spawner)."""
    remote = RemoteHost(host, launch.host_keys[host], session, launch.run_id, log)
    remote.wait_connected(launch.listen)
    tls_dir = launch.run_dir / "tls" if launch.certificates else None
    config, files = host_files(launch.scenario_path, launch.security, launch.run_id, host, pieces, launch.listen, tls_dir=tls_dir,
                               world_here="world" in pieces)
    remote.directory = remote.request("open", timeout=60.0, files=files, router=config, tls=tls_dir is not None,
                                      overrides=list(launch.overrides), spawn=any(p != "recorder" for p in pieces))["directory"]
    remote.round_trip = remote.round_trip_ms()
    return remote


def _print_placement(scenario: Scenario, hosts: dict[str, RemoteHost]) -> None:
    where: dict[str, list[str]] = {}
    for piece in ["world", "recorder", *(r.id for r in scenario.robots)]:
        where.setdefault(scenario.host_of(piece) or "this host", []).append(piece if piece in ("world", "recorder") else f"robot {piece}")
    for host, pieces in where.items():
        rtt = f" (channel round trip {hosts[host].round_trip:.2f} ms)" if host in hosts else ""
        print(f"  {host}: {', '.join(pieces)}{rtt}", file=sys.stderr)


def _stopping(stop: Stop) -> str:
    print(f"\nstopped by {stop}: stopping the fleet", file=sys.stderr)
    return str(stop)


def _teardown(supervisor: Supervisor, *, router: bool = True) -> None:
    """The world and the agents at once (a child that ignores the stop is killed after 1.5 s),
    then the recorder, which logs what they sent last and closes its file with the machine to
    itself, then (unless router=False) the router, which carried their traffic. Children that
    have ended already are skipped, so this may be called again."""
    children = supervisor.children
    supervisor.stop([c for c in children if c.name not in ("recorder", "router", "spawner", "live")], grace=1.5)
    supervisor.stop([c for c in children if c.name in ("recorder", "spawner")], grace=1.5)
    supervisor.stop([c for c in children if c.name == "live"], grace=1.5)  # after the recorder: it has sent everything
    if router:
        # a router takes ~0.27 s to close even when idle (measured): 1.2 s lets its own 1 s
        # watchdog act before the SIGKILL would count it as failed
        # (over several hosts 2 s: its watchdogs, not our SIGKILL, end a close that hangs, and
        # its log then says where)
        supervisor.stop([c for c in children if c.name == "router"], grace=2.0 if supervisor.hosts else 1.2)


