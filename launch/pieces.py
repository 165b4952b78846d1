"""The bodies of `fleet router | world | agent | record | ros2-sim`: one process of a distributed run each.

Each installs its stop handling first (a stop may come at any moment from then on), dies with
its parent, opens its Zenoh session (router endpoint, credentials, TLS) and runs its loop.
Exit codes as the cli's: 0 done, 1 failed, 2 bad arguments, 128 + signal when stopped.
"""

from __future__ import annotations

import json
import signal
import sys
import time

from protocol.lifecycle import Stop, StopFlag, die_with_parent, install_stop_handlers, process_logger


def run_piece(args, scenario) -> int:
    """One process of a distributed run: router, world, agent or recorder."""
    name = args.command if args.command != "agent" else f"agent-{args.robot}"
    log = process_logger(name)
    stop_flag = StopFlag()  # the recorder's loop winds down on it
    if (args.command == "agent" and args.robot in scenario.faults.ignore_stop) or getattr(args, "ignore_stop", False):
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # test double: a process that ignores SIGINT and SIGTERM
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    elif args.command == "record":  # rerun swallows exceptions raised inside its calls: use a flag
        install_stop_handlers(deadline=1.5, on_stop=stop_flag)
    else:
        install_stop_handlers()
    try:  # at once: a stop may come at any moment from here on
        die_with_parent()
        if args.command == "router":
            from launch.local.router import run_router

            run_router(listen=args.listen, log=log, config=args.config)
            return 0
        if args.command == "ros2-sim":  # simulated ROS 2 robots: no Zenoh, only ROS 2
            from world.ros2.sim import run_sim

            run_sim(scenario, args.robot or [r.id for r in scenario.robots], log)
            return 0
        session = _connect(args, scenario, log)
        if session is None:
            return 1
        from protocol.keys import Keys

        body = {"world": _world, "agent": _agent, "record": _record}[args.command]
        with session:
            return body(args, scenario, session=session, keys=Keys(args.run), log=log, stop=stop_flag)
    except Stop as stop:
        log.info("stopped by %s", stop)
        return 128 + stop.signum


def _connect(args, scenario, log):
    """The piece's client session to the run's router, or None (logged) when it cannot be reached."""
    from launch.security.access import read_credentials
    from protocol.bus import CONNECT_TIMEOUT_S, ConnectError, client_session
    from protocol.messages import set_clock_offset

    offset = scenario.faults.clock_offset(args.robot if args.command == "agent" else args.command)
    if offset:
        log.warning("test double (faults.clock_offset): this process's stamps are %+.1f s off", offset)
        set_clock_offset(offset)
    auth = read_credentials(args.auth) if args.auth else None
    tls = None
    if args.tls:
        tls = {"root_ca_certificate": str(args.tls / "ca.pem"), "connect_certificate": str(args.tls / "client.pem"),
               "connect_private_key": str(args.tls / "client.key"), "enable_mtls": True}
    try:
        return client_session(args.connect, auth, tls)
    except ConnectError as error:
        log.error("cannot reach the router at %s within %.0f s (a wrong password or certificate looks the same): %s",
                  args.connect, CONNECT_TIMEOUT_S, error)
        return None


def _world(args, scenario, *, session, keys, log, stop) -> int:
    from world.process import World, WorldAbort

    plant = None
    if scenario.plant.ros2:
        from world.ros2.bridge import Ros2Plant

        plant = Ros2Plant(scenario, log)
    try:
        world = World(scenario=scenario, keys=keys, session=session, log=log, mode=args.mode, rtf=args.rtf, expect=tuple(args.expect),
                      plant=plant)
    except ValueError as error:
        if plant is not None:
            plant.close()
        print(f"fleet world: {error}", file=sys.stderr)
        return 2
    try:
        world.run()
    except WorldAbort as error:
        log.error("%s", error)
        return 1
    finally:
        if args.timing is not None:
            args.timing.write_text(json.dumps(world.timing()) + "\n")
    log.info("done")
    return 0


def _agent(args, scenario, *, session, keys, log, stop) -> int:
    from agents.process import Agent, AgentAbort, DuplicateRobot

    if args.robot not in {r.id for r in scenario.robots}:
        print(f"fleet agent: --robot {args.robot!r} is not a robot of {scenario.name}", file=sys.stderr)
        return 2
    try:
        outcome = Agent(scenario=scenario, robot_id=args.robot, keys=keys, session=session, log=log, mode=args.mode, rtf=args.rtf).run()
    except AgentAbort as error:
        log.error("%s", error)
        return 1
    except DuplicateRobot as error:
        print(f"fleet agent: {error}", file=sys.stderr)
        return 2
    if args.robot in scenario.faults.ignore_stop:
        log.warning("%s; test double: hanging instead of exiting", outcome)
        while True:  # a process that will not stop: only SIGKILL ends it
            time.sleep(3600)
    if outcome == "done":
        log.info("done")
        return 0
    log.error("%s: stopped commanding, exiting", outcome)
    return 1


def _record(args, scenario, *, session, keys, log, stop) -> int:
    from world.recording.recorder import Recorder

    outcome = Recorder(scenario=scenario, keys=keys, session=session, log=log, path=str(args.out), stop=stop, live=args.live).run()
    log.info("recording %s closed (%s)", args.out, outcome)
    return 0
