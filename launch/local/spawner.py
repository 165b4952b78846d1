"""A zygote for the fleet's pieces: `python -m launch.local.spawner SCENARIO [--set K=V ...]`.

Starting 64 robots as 64 fresh interpreters costs 64 times the imports (numpy, CasADi, Zenoh:
~0.35 s of CPU each) and the building of each robot's problem (~0.1 s): half a minute of CPU
on 2 cores. The spawner does both once (it imports, then builds every robot's controller,
which fills the process's caches of compiled problems and laws), and then forks one child per
request: a child starts with everything loaded and only opens its Zenoh session. One OS
process per robot still; the spawner opens no session itself (forking after zenoh.open hangs
the child) and runs no thread (OPENBLAS_NUM_THREADS=1 from the launcher).

Protocol, one JSON object per line: the launcher writes {"name", "args", "log"} to the
spawner's stdin; the spawner answers {"started": name, "pid"} and, when a child ends,
{"exit": pid, "code", "cpu_s", "maxrss_mb"} (code as subprocess reports it: -N for a signal).
A child is a new session (its own process group, as with start_new_session), writes stdout
and stderr to its log, and dies with the spawner (PR_SET_PDEATHSIG); the spawner dies with the
launcher, and when its stdin closes it stops its children (SIGTERM) and exits.
"""

from __future__ import annotations

import signal
import sys

signal.signal(signal.SIGINT, signal.SIG_DFL)  # as every entry point (launch/cli.py): until ready, a stop just ends it
signal.signal(signal.SIGTERM, signal.SIG_DFL)

import json  # noqa: E402
import os  # noqa: E402
import select  # noqa: E402


def _child(request: dict) -> None:
    """In the forked child: become the piece the request names, then exit with its code."""
    code = 1
    try:
        os.setsid()
        log = os.open(request["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        os.dup2(log, 1)
        os.dup2(log, 2)
        os.close(log)
        os.close(devnull)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        from protocol.lifecycle import PARENT_ENV

        os.environ[PARENT_ENV] = str(os.getppid())  # die_with_parent: the spawner is the parent
        from launch.cli import main

        sys.argv = ["fleet", *request["args"]]
        code = main(request["args"])
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else 1
    except BaseException:  # noqa: BLE001 (a child must never return into the spawner's loop)
        import traceback

        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def _warm(scenario_path: str, overrides: list[str]) -> None:
    """Import what the pieces import and build every robot's controller once."""
    import agents.process  # noqa: F401
    import world.process  # noqa: F401
    from agents.factory import build_controller
    from protocol.scenario import load

    scenario = load(scenario_path, overrides)
    for robot in scenario.robots:
        build_controller(scenario, robot.id)


def _say(message: dict) -> None:
    sys.stdout.write(json.dumps(message) + "\n")
    sys.stdout.flush()


def serve(scenario_path: str, overrides: list[str]) -> int:
    from protocol.lifecycle import die_with_parent, settle_memory

    die_with_parent()
    _warm(scenario_path, overrides)
    settle_memory(collect=True)  # the children inherit a frozen heap: no collection walks it again
    children: set[int] = set()
    _say({"ready": os.getpid()})
    stdin = sys.stdin.buffer
    pending = b""
    try:
        while True:
            readable, _, _ = select.select([stdin], [], [], 0.05)
            if readable:
                chunk = os.read(stdin.fileno(), 65536)
                if not chunk:
                    return 0  # the launcher is gone
                pending += chunk
                while b"\n" in pending:
                    line, pending = pending.split(b"\n", 1)
                    request = json.loads(line)
                    pid = os.fork()
                    if pid == 0:
                        _child(request)
                    children.add(pid)
                    _say({"started": request["name"], "pid": pid})
            while children:
                pid, status, usage = os.wait4(-1, os.WNOHANG)
                if pid == 0:
                    break
                children.discard(pid)
                _say({"exit": pid, "code": os.waitstatus_to_exitcode(status), "cpu_s": usage.ru_utime + usage.ru_stime,
                      "maxrss_mb": usage.ru_maxrss / 1024.0})
    finally:
        for pid in children:
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass


if __name__ == "__main__":
    arguments = sys.argv[1:]
    overrides = [arguments[i + 1] for i, a in enumerate(arguments) if a == "--set"]
    sys.exit(serve(arguments[0], overrides))
