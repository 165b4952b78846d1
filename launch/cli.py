"""The `fleet` command.

    fleet list                                   the shipped scenarios (SCENARIO may be one's name)
    fleet figures RUN_DIR [--out DIR]            trajectories, errors and inputs as PNG and PDF
    fleet check SCENARIO                         validate a scenario
    fleet run SCENARIO [--in-process | --mode lockstep|realtime] [--record PATH] [--summary PATH] [--run-dir DIR]
              [--place HOST=ID,ID,... --listen ENDPOINT [--keys DIR]]   pieces on other hosts
    fleet keys HOST... [--dir DIR]               host credentials, made once (several hosts)
    fleet host --name HOST --key FILE --connect ENDPOINT [--work DIR]   a host's daemon
    fleet router --listen ENDPOINT               one piece by hand (several hosts):
    fleet world  SCENARIO --connect ENDPOINT --run RUN [--mode ...] [--rtf X] [--expect recorder]
    fleet agent  SCENARIO --connect ENDPOINT --run RUN --robot ID [--mode ...]
    fleet record SCENARIO --connect ENDPOINT --run RUN --out PATH
    fleet ros2-sim SCENARIO [--robot ID ...]     simulated ROS 2 robots for a scenario's [plant] kind = "ros2"
    fleet run SCENARIO ... --live | --view        also serve its recording live (--view: and open a viewer on it)
    fleet view RUN_DIR [--web PORT]              a viewer on a run served live
    fleet ctl RUN_DIR status                     a running fleet: each robot's mode, errors, leader, liveness
    fleet ctl RUN_DIR reshape|route FILE [--at STEP]   change it: new leaders and set points, or a root's route
    fleet compare SUMMARY SUMMARY                equal cmd_sha256 and final poses, robot by robot?
    fleet montecarlo SCENARIO [--trials M] [--seed S] [--offset R] [--heading A] [--workers W] [--out DIR]
    fleet encounters SCENARIO [--trials M] [--seed S] [--angles A B] [--offset D] [--lone a|b] [--workers W] [--out DIR]

Exit codes: 0 success; 2 bad scenario or arguments (one line naming the field, nothing
started); 1 a run or process failed; 130 / 143 stopped by SIGINT / SIGTERM.
"""

from __future__ import annotations

import signal
import sys

# Until a command installs its own stop handling (protocol.lifecycle), SIGINT and SIGTERM end the
# process at once, from the kernel: no KeyboardInterrupt traceback out of whatever import was
# running (the imports take a large part of a second), and nothing to lose yet. An exception
# raised by a handler is not safe here: importlib ignores it inside its own callbacks.
signal.signal(signal.SIGINT, signal.SIG_DFL)
signal.signal(signal.SIGTERM, signal.SIG_DFL)

import argparse  # noqa: E402  (after the signal dispositions, on purpose)
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from launch.scenarios import resolve  # noqa: E402
from protocol.lifecycle import Stop  # noqa: E402
from protocol.scenario import ScenarioError, load  # noqa: E402

MODES = ("lockstep", "realtime")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fleet", description="Leader-follower formations under dual-mode MPC")
    sub = parser.add_subparsers(dest="command", required=True)
    _run_parsers(sub)
    _host_parsers(sub)
    _piece_parsers(sub)
    _analysis_parsers(sub)
    return parser


def _scenario_args(p) -> None:
    p.add_argument("scenario", help="scenario TOML file, or the name of a shipped one (fleet list)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a scenario value (TOML syntax), e.g. scenario.dt=0.1 or robots.2.mpc.H=8")


def _bus_args(p) -> None:
    p.add_argument("--connect", required=True, metavar="ENDPOINT", help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--run", required=True, metavar="RUN", help="run id shared by every process of the run")
    p.add_argument("--auth", type=Path, help="credentials file (JSON: user, password) for the router's access control")
    p.add_argument("--tls", type=Path, metavar="DIR", help="directory with ca.pem, client.pem, client.key (mutual TLS)")


def _run_parsers(sub) -> None:
    check = sub.add_parser("check", help="validate a scenario file")
    _scenario_args(check)
    run = sub.add_parser("run", help="run a scenario: the fleet over Zenoh, or --in-process")
    _scenario_args(run)
    run.add_argument("--in-process", action="store_true", help="the single-process reference runner")
    run.add_argument("--mode", choices=MODES, help="default: lockstep, or realtime for ROS 2 robots ([plant] kind = \"ros2\")")
    run.add_argument("--rtf", type=float, default=1.0, help="real-time factor in realtime mode (2 = twice as fast)")
    run.add_argument("--ros2-sim", action="store_true", help="also start simulated ROS 2 robots (fleet ros2-sim) for a ROS 2 plant")
    run.add_argument("--record", type=Path, help="recording path (default RUN_DIR/run.rrd; with --in-process, only when given)")
    run.add_argument("--summary", type=Path, help="summary JSON path (default RUN_DIR/summary.json)")
    run.add_argument("--run-dir", type=Path, help="run directory (default runs/<scenario>-<timestamp>-<id>/)")
    run.add_argument("--quiet", action="store_true", help="print no progress")
    run.add_argument("--live", action="store_true", help="serve the recording live on loopback, for `fleet view RUN_DIR`")
    run.add_argument("--view", action="store_true", help="--live, and open a viewer on it now")
    run.add_argument("--insecure", action="store_true", help="no authentication or access control on the router")
    run.add_argument("--tls", action="store_true", help="the router listens on mutual TLS with a per-run CA")
    run.add_argument("--place", action="append", default=[], metavar="HOST=ID,ID,...",
                     help="run these robots (or world, recorder) on HOST, whose `fleet host` daemon serves the run; replaces [placement]")
    run.add_argument("--listen", metavar="ENDPOINT", help="where other hosts reach this host's router, e.g. tcp/192.0.2.10:7447")
    run.add_argument("--keys", type=Path, metavar="DIR", help="the hosts' key files (default ~/.config/formation-fleet/hosts)")


def _host_parsers(sub) -> None:
    keys = sub.add_parser("keys", help="make host credentials for a fleet over several hosts (once)")
    keys.add_argument("hosts", nargs="+", metavar="HOST")
    keys.add_argument("--dir", type=Path, help="where (default ~/.config/formation-fleet/hosts)")
    host = sub.add_parser("host", help="a host's daemon: starts and stops this host's pieces for a launcher")
    host.add_argument("--name", required=True)
    host.add_argument("--key", type=Path, required=True, help="this host's key file (from `fleet keys`)")
    host.add_argument("--connect", required=True, metavar="ENDPOINT", help="the launcher's --listen endpoint")
    host.add_argument("--work", type=Path, help="run directories (default ~/.local/state/formation-fleet/host/NAME)")


def _piece_parsers(sub) -> None:
    router = sub.add_parser("router", help="a Zenoh router (Python session in router mode)")
    router.add_argument("--listen", action="append", required=True, metavar="ENDPOINT")
    router.add_argument("--config", help="json5 router configuration (authentication, access control)")
    router.add_argument("--ignore-stop", action="store_true", help=argparse.SUPPRESS)  # test double: faults.ignore_stop = ["router"]
    world = sub.add_parser("world", help="the world process (plant)")
    _scenario_args(world)
    _bus_args(world)
    world.add_argument("--mode", choices=MODES, default="lockstep")
    world.add_argument("--rtf", type=float, default=1.0)
    world.add_argument("--expect", action="append", default=[], choices=["recorder"], help="wait for this role before step 0")
    world.add_argument("--timing", type=Path, help="write per-step timing (JSON) here at the end")
    agent = sub.add_parser("agent", help="one robot")
    _scenario_args(agent)
    _bus_args(agent)
    agent.add_argument("--robot", required=True)
    agent.add_argument("--mode", choices=MODES, default="lockstep")
    agent.add_argument("--rtf", type=float, default=1.0, help="real-time factor (sets how long it waits for its leader)")
    record = sub.add_parser("record", help="record a run into a Rerun .rrd file")
    _scenario_args(record)
    _bus_args(record)
    record.add_argument("--out", type=Path, required=True)
    record.add_argument("--live", metavar="URL", help="also stream the recording to this live view's server (rerun+http://...)")
    live = sub.add_parser("live-server", help="a run's live view: Rerun's gRPC server on a loopback port (world/recording/live.py)")
    live.add_argument("--port", type=int, required=True)
    live.add_argument("--memory", default=None, help="what it keeps for late viewers (default 1GiB)")
    sim = sub.add_parser("ros2-sim", help="simulated ROS 2 robots: cmd_vel in, odom out (world/ros2/sim.py)")
    _scenario_args(sim)
    sim.add_argument("--robot", action="append", default=[], help="simulate only this robot (repeatable; default all)")


def _analysis_parsers(sub) -> None:
    sub.add_parser("list", help="the shipped scenarios and what they show")
    figures = sub.add_parser("figures", help="the paper's kind of figures (PNG and PDF) from a run directory")
    figures.add_argument("run_dir", type=Path)
    figures.add_argument("--out", type=Path, help="output directory (default: the run directory)")
    mc = sub.add_parser("montecarlo", help="a scenario over random initial poses, in-process: convergence and Lemma 4.3")
    _scenario_args(mc)
    mc.add_argument("--trials", type=int, default=200)
    mc.add_argument("--seed", type=int, default=1)
    mc.add_argument("--offset", type=float, default=30.0, help="followers start uniformly in a disc of this radius around their slots")
    mc.add_argument("--heading", type=float, default=0.6, help="and with a heading offset uniform in [-heading, heading] (rad)")
    mc.add_argument("--workers", type=int, default=0, help="worker processes (default: one per core)")
    mc.add_argument("--out", type=Path, help="output directory (default runs/montecarlo-<scenario>-seed<S>/)")
    enc = sub.add_parser("encounters", help="two formations meeting at random angles, in-process: smallest distances, re-forming")
    _scenario_args(enc)
    enc.add_argument("--trials", type=int, default=200)
    enc.add_argument("--seed", type=int, default=1)
    enc.add_argument("--angles", type=float, nargs=2, default=[0.0, 180.0], metavar=("LO", "HI"),
                     help="degrees between the two courses (180: head-on)")
    enc.add_argument("--offset", type=float,
                     help="lateral offsets of the second formation in [-offset, offset] (default 10); obstacle fields: of the obstacles (default 20)")
    enc.add_argument("--speeds", type=float, nargs=2, metavar=("LO", "HI"), help="its root's speed (default: its own +-10%%)")
    enc.add_argument("--lone", choices=("a", "b"), help="one formation's root alone, a formation meeting a single robot: "
                     "a (ranked first: the formation gives way to it) or b (ranked second: it gives way)")
    enc.add_argument("--workers", type=int, default=0, help="worker processes (default: one per core)")
    enc.add_argument("--out", type=Path, help="output directory (default runs/encounters-<scenario>-seed<S>/)")
    ctl = sub.add_parser("ctl", help="a running fleet: status (each robot's mode, errors, leader, liveness); "
                                     "reshape FILE (new leaders and set points), route FILE (a root's script or waypoints)")
    ctl.add_argument("run_dir", type=Path)
    ctl.add_argument("action", choices=["status", "reshape", "route"])
    ctl.add_argument("file", type=Path, nargs="?", help="reshape, route: [robots.<id>] tables with the fields that change")
    ctl.add_argument("--at", type=int, metavar="STEP", help="the step it takes effect at (default: as soon as it can be announced)")
    view = sub.add_parser("view", help="a viewer on a run served live (fleet run --live)")
    view.add_argument("run_dir", type=Path)
    view.add_argument("--web", type=int, metavar="PORT", help="serve the web viewer on this loopback port instead, for a browser")
    compare = sub.add_parser("compare", help="are two runs' commands and final poses identical?")
    compare.add_argument("summaries", type=Path, nargs=2)



def cmd_check(args) -> int:
    scenario = load(args.scenario, args.overrides)
    print(f"{args.scenario}: ok ({len(scenario.robots)} robots, {scenario.steps} steps of {scenario.dt})")
    for robot in scenario.robots:
        if robot.controller == "dual-mode":
            m = robot.mpc
            kept = (f"its closed loop kept in X_f for {m.invariance_steps} steps after x(k+H)" if m.invariance_steps
                    else "x(k+H) in X_f alone")
            print(f"  robot {robot.id}: {_terminal_set_line(robot, scenario.dt)}, terminal law {robot.terminal}, {kept} (H = {m.horizon})"
                  + (", u(k+H-1) within the rate limits of u^T(x(k+H))" if m.terminal_rates else ""))
        if (a := robot.avoid) is not None:
            from protocol.scenario.ranges import describe, escapes, top_speed

            ahead = scenario.gives_way_to(robot.id)
            against, obstacle, fastest = escapes(scenario, robot)
            needs = f"needs {against.range:.1f} against a robot at {top_speed(scenario.robot(fastest)):g} coming straight at it ({describe(against)})"
            if obstacle is not None:
                needs += f", {obstacle.range:.1f} against an obstacle ({describe(obstacle)})"
            print(f"  robot {robot.id}: avoids robots and obstacles within {a.range:g} (safety radius "
                  f"{robot.safety_radius:g}, margin {a.margin:g}; {needs}{'; short range accepted' if a.accept_short_range else ''}); "
                  f"gives way to (avoids the predicted paths of) {', '.join(ahead) or 'nobody'}, avoids the others as they stand")
            if (relying := scenario.relying_on(robot.id)) and a.compatible is not None:
                print(f"  robot {robot.id}: with {', '.join(sorted(relying))} in range (they avoid its predicted path), its input keeps "
                      f"within {a.compatible[0]:g} in v and {a.compatible[1]:g} in w of the plan it sent")
        if robot.route is not None and robot.route.clearance > 0 and scenario.obstacles:
            import numpy as np

            from agents.routes import route_path

            path = route_path(robot.pose, robot.route, scenario.obstacles)
            length = float(np.hypot(*np.diff(path, axis=0).T).sum())
            print(f"  robot {robot.id}: route planned round the obstacles, {robot.route.clearance:g} from their edges: "
                  f"{len(path)} points, {length:.1f} long ({' '.join(f'({x:.0f}, {y:.0f})' for x, y in path)})")
    return 0


def _terminal_set_line(robot, dt: float) -> str:
    from agents.invariance import terminal_set
    from agents.tracking import SlotTrackingLaw

    m = robot.mpc
    if m.terminal_shape is None:
        return f"X_f = |x_e|_Q <= {m.terminal_radius:g}"
    lead = robot.tracking.leader_motion(m.bounds)
    found = terminal_set(SlotTrackingLaw(robot.tracking, robot.setpoint, dt=dt), m.bounds, lead)
    d, beta = m.terminal_shape
    dv, dw = found.worst_change
    rates = m.bounds.rates
    binding = "" if rates is None else (" (within the rate limits: they do not bind in X_f)" if dv <= rates[0] and dw <= rates[1]
                                        else f" (beyond the rate limits {rates[0]:g}, {rates[1]:g}: they may bind in X_f)")
    return (f"X_f = |[E, {beta:g} d dtheta]| <= {m.terminal_radius:g} (d = {d:g}; computed: on {found.checked} sampled states "
            f"x leader inputs u^T is inside U by >= {found.worst_input_margin:.3f} and |t(x+)|^2 <= {found.worst_growth:.3f} r^2, "
            f"for a leader keeping its plan with v in [{lead.v_lo:g}, {lead.v_hi:g}], |w| <= {lead.w_max:g}; "
            f"u^T changes by at most {dv:.3g} in v and {dw:.3g} in w from one step to the next{binding})")


def cmd_run(args) -> int:
    scenario = load(args.scenario, args.overrides)
    if args.in_process:
        if args.live or args.view:
            return _usage("fleet run: --live and --view serve a fleet's recorder; the in-process runner writes its recording at the end")
        return _in_process(args, scenario)
    if not args.rtf > 0:
        return _usage("fleet run: --rtf must be > 0")
    if scenario.plant.ros2:
        if args.mode == "lockstep":
            return _usage("fleet run: ROS 2 robots run in real time only (they cannot be held still for the slowest agent): "
                          "--mode realtime, or leave --mode out")
        if args.rtf != 1.0:
            return _usage("fleet run: ROS 2 robots run on the wall clock: --rtf must be 1")
        args.mode = "realtime"
    elif args.ros2_sim:
        return _usage('fleet run: --ros2-sim needs a scenario with [plant] kind = "ros2"')
    args.mode = args.mode or "lockstep"
    if args.place:
        scenario = _placed(scenario, args.place)
    if scenario.placement and not args.listen:
        return _usage("fleet run: --listen ENDPOINT is needed to place pieces on other hosts (where they reach this host)")
    if scenario.placement and args.insecure:
        return _usage("fleet run: --insecure cannot place pieces on other hosts (their channel needs the host keys)")
    if (args.live or args.view) and scenario.host_of("recorder") is not None:
        return _usage("fleet run: --live and --view need the recorder on this host (placement.recorder): the live view "
                      "listens on loopback only, having no credentials")
    if args.listen and not _endpoint_ok(args.listen):
        return _usage(f"fleet run: --listen {args.listen!r} must be tcp/ADDRESS:PORT or tls/ADDRESS:PORT")
    if args.listen and args.tls != args.listen.startswith("tls/"):
        return _usage("fleet run: --listen must be tls/... with --tls, and tcp/... without")
    from launch.hosts.keys import HostKeyError
    from launch.local.fleet import run_fleet

    try:
        return run_fleet(scenario=scenario, scenario_path=str(args.scenario), overrides=args.overrides, mode=args.mode,
                         rtf=args.rtf, run_dir=args.run_dir, record=args.record, summary_path=args.summary, quiet=args.quiet,
                         secure=not args.insecure, tls=args.tls, listen=args.listen, key_dir=args.keys, ros2_sim=args.ros2_sim,
                         live=args.live, view=args.view)
    except HostKeyError as error:
        return _usage(f"fleet run: {error}")


def _usage(line: str) -> int:
    """A bad command line: one line on stderr, exit code 2, nothing started."""
    print(line, file=sys.stderr)
    return 2


def _in_process(args, scenario) -> int:
    from launch.analysis.runner import run_in_process
    from launch.analysis.summary import build_summary, format_summary

    progress = None if args.quiet else _progress
    if args.record is not None:  # the recording the fleet's recorder would write, from this one process
        from launch.analysis.record import record_in_process

        args.record.parent.mkdir(parents=True, exist_ok=True)
        record = record_in_process(scenario, str(args.record), progress=progress)
        print(f"recording written to {args.record}")
    else:
        record = run_in_process(scenario, progress=progress)
    summary = build_summary(scenario, record, mode="in-process")
    print(format_summary(summary))
    if args.summary is not None:
        args.summary.parent.mkdir(parents=True, exist_ok=True)
        args.summary.write_text(json.dumps(summary, indent=2) + "\n")
        print(f"summary written to {args.summary}")
    return 0


def _study_setup(args, scenario, kind: str) -> tuple[int, Path]:
    """A study's worker count (0: one per core) and its output directory, made."""
    import os

    out = args.out or Path("runs") / f"{kind}-{scenario.name}-seed{args.seed}"
    out.mkdir(parents=True, exist_ok=True)
    return args.workers or os.cpu_count() or 1, out


def _progress(done: int, total: int, what: str = "step") -> None:
    if done == total or done % max(1, total // 20) == 0:
        print(f"\r  {what} {done}/{total}", end="" if done < total else "\n", file=sys.stderr, flush=True)


def _placed(scenario, flags: list[str]):
    """The scenario with its placement replaced by --place HOST=ID,ID,... flags."""
    import dataclasses

    from protocol.scenario import parse_placement

    table: dict[str, list[str]] = {}
    for flag in flags:
        host, sep, pieces = flag.partition("=")
        if not sep or not pieces:
            raise ScenarioError(f"--place {flag}", "must be HOST=ID,ID,...")
        table.setdefault(host, []).extend(p.strip() for p in pieces.split(","))
    return dataclasses.replace(scenario, placement=parse_placement(table, {r.id for r in scenario.robots}, where="--place"))


def _endpoint_ok(endpoint: str) -> bool:
    scheme, _, rest = endpoint.partition("/")
    address, _, port = rest.rpartition(":")
    return scheme in ("tcp", "tls") and bool(address) and port.isdigit() and 0 < int(port) < 65536


def cmd_piece(args) -> int:
    """fleet router | world | agent | record | ros2-sim: launch/pieces.py."""
    from launch.pieces import run_piece

    scenario = None if args.command == "router" else load(args.scenario, args.overrides)
    if args.command == "ros2-sim":
        if not scenario.plant.ros2:
            return _usage(f'fleet ros2-sim: {args.scenario} has no [plant] kind = "ros2"')
        if unknown := [r for r in args.robot if r not in {x.id for x in scenario.robots}]:
            return _usage(f"fleet ros2-sim: --robot {unknown[0]!r} is not a robot of {scenario.name}")
    return run_piece(args, scenario)


def cmd_ctl(args) -> int:
    if args.action == "status":
        if args.file is not None or args.at is not None:
            return _usage("fleet ctl: status takes no FILE and no --at")
        from launch.local.status import status

        return status(args.run_dir)
    if args.file is None:
        return _usage(f"fleet ctl: {args.action} needs a FILE of [robots.<id>] tables")
    from launch.local.operate import operate

    return operate(args.run_dir, args.action, args.file, args.at)


def cmd_view(args) -> int:
    from launch.local.live import view

    return view(args.run_dir, args.web)


def cmd_live_server(args) -> int:
    from launch.local.live import serve

    return serve(args.port, args.memory)


def cmd_keys(args) -> int:
    from launch.hosts.keys import HostKeyError, default_key_dir, make_keys

    directory = args.dir or default_key_dir()
    try:
        written = make_keys(directory, args.hosts)
    except HostKeyError as error:
        return _usage(f"fleet keys: {error}")
    for path in written:
        print(f"{path}: copy it to host {path.stem} (mode 0600) and start `fleet host --name {path.stem} --key FILE --connect ...` there")
    kept = [h for h in args.hosts if directory / f"{h}.host" not in written]
    if kept:
        print(f"kept the existing keys of {', '.join(kept)} in {directory}")
    return 0


def cmd_host(args) -> int:
    from launch.hosts.daemon import run_host
    from launch.hosts.keys import HostKeyError
    from protocol.lifecycle import install_stop_handlers, process_logger

    if not _endpoint_ok(args.connect):
        return _usage(f"fleet host: --connect {args.connect!r} must be tcp/ADDRESS:PORT or tls/ADDRESS:PORT")
    log = process_logger(f"host-{args.name}")
    install_stop_handlers(deadline=8.0)  # closing a run stops its pieces (1.5 s), the spawner (1.5 s) and the router
    try:
        return run_host(name=args.name, key_path=args.key, connect=args.connect, work=args.work, log=log)
    except (HostKeyError, ValueError) as error:
        return _usage(f"fleet host: {error}")
    except Stop as stop:
        log.info("stopped by %s", stop)
        return 128 + stop.signum


def cmd_list(args) -> int:
    from launch.scenarios import shipped

    for name, description in shipped():
        print(f"{name:<28} {description}")
    return 0


def cmd_figures(args) -> int:
    from launch.analysis.figures import write_figures

    try:
        written = write_figures(args.run_dir, args.out)
    except ScenarioError as error:
        return _usage(f"fleet figures: {error}")
    print("\n".join(str(p) for p in written))
    return 0


def cmd_compare(args) -> int:
    a, b = (json.loads(p.read_text()) for p in args.summaries)
    same = a["robots"].keys() == b["robots"].keys()
    for rid in a["robots"]:
        ra, rb = a["robots"][rid], b["robots"].get(rid, {})
        equal = ra["cmd_sha256"] == rb.get("cmd_sha256") and ra["final_pose"] == rb.get("final_pose")
        same &= equal
        print(f"robot {rid}: {'identical' if equal else 'DIFFERENT'} ({a['mode']} vs {b['mode']}, cmd_sha256 {ra['cmd_sha256'][:16]}...)")
    print("bit-identical" if same else "the runs differ")
    return 0 if same else 1


def cmd_montecarlo(args) -> int:
    from launch.analysis.montecarlo import Draw, format_table, picture, run_study, table
    from protocol.scenario import load_raw, parse

    for name in ("trials", "offset", "heading"):
        if not getattr(args, name) > 0:
            return _usage(f"fleet montecarlo: --{name} must be > 0")
    if args.workers < 0:
        return _usage("fleet montecarlo: --workers must be >= 0 (0: one per core)")
    raw = load_raw(args.scenario, args.overrides)
    scenario = parse(raw)
    workers, out = _study_setup(args, scenario, "montecarlo")
    draw = Draw(offset=args.offset, heading=args.heading)
    print(f"{scenario.name}: {args.trials} trials, seed {args.seed}, offsets up to {draw.offset:g} and "
          f"{draw.heading:g} rad around the slots, {workers} workers")
    started = time.perf_counter()
    results = run_study(raw, trials=args.trials, seed=args.seed, draw=draw, workers=workers,
                        progress=lambda done, total: _progress(done, total, "trial"))
    rows = table(results)
    print(format_table(rows))
    (out / "montecarlo.json").write_text(json.dumps({
        "scenario": scenario.name, "trials": args.trials, "seed": args.seed, "offset": draw.offset, "heading": draw.heading,
        "overrides": args.overrides, "summary": rows, "results": results}, indent=1) + "\n")
    picture(results, out / "violations.png", f"{scenario.name}: {args.trials} trials, seed {args.seed}")
    print(f"{time.perf_counter() - started:.0f} s; {out / 'montecarlo.json'}, {out / 'violations.png'}")
    return 0


def cmd_encounters(args) -> int:
    from launch.analysis.encounters import EncounterDraw, FieldDraw, encounter_picture, encounter_table, kind, run_encounters
    from protocol.scenario import load_raw, parse

    if not args.trials > 0 or (args.offset is not None and args.offset < 0) or args.workers < 0 or not 0 <= args.angles[0] <= args.angles[1] <= 180:
        return _usage("fleet encounters: --trials > 0, --offset >= 0, --workers >= 0 and 0 <= --angles LO <= HI <= 180")
    raw = load_raw(args.scenario, args.overrides)
    scenario = parse(raw)
    what = kind(raw)
    if what is None:
        return _usage(f"fleet encounters: {args.scenario} needs two waypoint roots (crossing-formations' kind) "
                      "or one and obstacles (obstacle-field's)")
    if args.lone is not None and what != "formations":
        return _usage(f"fleet encounters: --lone needs two waypoint roots (crossing-formations' kind), {args.scenario} has one")
    workers, out = _study_setup(args, scenario, f"encounters-lone-{args.lone}" if args.lone else "encounters")
    if what == "formations":
        draw = EncounterDraw(angles=tuple(args.angles), offset=10.0 if args.offset is None else args.offset,
                             speeds=tuple(args.speeds) if args.speeds else None, lone=args.lone)
        print(f"{scenario.name}: {args.trials} encounters{f' with {args.lone} alone' if args.lone else ''} at "
              f"{args.angles[0]:g}-{args.angles[1]:g} degrees, lateral offsets up to {draw.offset:g}, seed {args.seed}, {workers} workers")
    else:
        draw = FieldDraw() if args.offset is None else FieldDraw(lateral=args.offset)
        print(f"{scenario.name}: {args.trials} random obstacle fields ({len(scenario.obstacles)} obstacles within {draw.lateral:g} "
              f"of the route, each run as long after its target arrives as the scenario), seed {args.seed}, {workers} workers")
    started = time.perf_counter()
    results = run_encounters(raw, trials=args.trials, seed=args.seed, draw=draw, workers=workers,
                             progress=lambda done, total: _progress(done, total, "encounter"))
    summary = encounter_table(results)
    print(f"pairs under the safety distance: {summary['unsafe_trials']} of {summary['trials']} trials "
          f"(besides {summary['unsafe_at_start']} drawn that close at the start); formations not re-formed: "
          f"{summary['not_reformed']} ({summary['not_reformed_standing']} with a follower standing for good)"
          + (f"; the others re-formed at {summary['reformed_at_median']:.1f} s (median), {summary['reformed_by']:.1f} s at the latest"
             if summary["reformed_by"] is not None else "")
          + f"; smallest distance / safety distance {summary['smallest_ratio']:.3f}"
          + (f"; unsafe at angles {summary['unsafe_angles']}" if summary["unsafe_angles"] else "")
          + (f"; {summary['no_route']} fields left no way through (not run)" if summary["no_route"] else ""))
    (out / "encounters.json").write_text(json.dumps({"scenario": scenario.name, "trials": args.trials, "seed": args.seed, "lone": args.lone,
                                                      "angles": args.angles, "offset": draw.offset if what == "formations" else draw.lateral,
                                                      "overrides": args.overrides,
                                                      "summary": summary, "results": results}, indent=1) + "\n")
    safety = 2 * scenario.robots[0].safety_radius
    encounter_picture(results, out / "encounters.png", f"{scenario.name}: {args.trials} encounters, seed {args.seed}", safety)
    print(f"{time.perf_counter() - started:.0f} s; {out / 'encounters.json'}, {out / 'encounters.png'}")
    return 0


COMMANDS = {"check": cmd_check, "run": cmd_run, "keys": cmd_keys, "host": cmd_host, "router": cmd_piece, "world": cmd_piece,
            "agent": cmd_piece, "record": cmd_piece, "ros2-sim": cmd_piece, "list": cmd_list, "figures": cmd_figures, "montecarlo": cmd_montecarlo, "encounters": cmd_encounters,
            "compare": cmd_compare, "view": cmd_view, "live-server": cmd_live_server, "ctl": cmd_ctl}


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if getattr(args, "scenario", None) is not None:
            args.scenario = str(resolve(args.scenario))
        return COMMANDS[args.command](args)
    except ScenarioError as error:
        print(f"scenario error: {error}", file=sys.stderr)
        return 2
    except Stop as stop:  # a stop that came before the command's own handling began (start-up)
        print(f"fleet {args.command}: stopped by {stop} while starting", file=sys.stderr)
        return 128 + stop.signum


if __name__ == "__main__":
    sys.exit(main())
