"""`make demo-live`: the live operations walk-through, each step printed with the command a user
would type for it (docs/operations.md).

The fleet of chain5-spare (the paper's chain, a spare beside it, on_lost = "reparent") runs in
real time, served live. On the way: `fleet ctl status`; a reshape from chain to wedge at step
100; robot 4 killed at step 200, the spare taking its slot; robot 4 started again by hand, which
makes it the spare; the summary's changes at the end. Every process it starts it stops by PID.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "chain5-spare.toml"
WEDGE = """[robots.2]
setpoint = [-20.0, 12.0]
[robots.3]
leader = "1"
setpoint = [-20.0, -12.0]
[robots.4]
leader = "2"
setpoint = [-20.0, 12.0]
[robots.5]
leader = "3"
setpoint = [-20.0, -12.0]
"""
FLEET = [sys.executable, "-m", "launch.cli"]


def say(text: str) -> None:
    print(f"\n== {text}", flush=True)


def fleet(*args: str) -> None:
    print("$ fleet " + " ".join(args), flush=True)
    subprocess.run([*FLEET, *args], timeout=60)


def main(run_dir: Path) -> int:
    import shutil

    from protocol.bus import observer_session

    shutil.rmtree(run_dir, ignore_errors=True)
    view = "--view" if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") else "--live"
    say(f"the fleet, in real time, served live: fleet run {SCENARIO.stem} --mode realtime {view} --run-dir {run_dir}")
    launcher = subprocess.Popen([*FLEET, "run", str(SCENARIO), "--mode", "realtime", view, "--run-dir", str(run_dir), "--quiet"])
    again = None
    try:
        while not (run_dir / "run.json").exists():
            if launcher.poll() is not None:
                return launcher.returncode
            time.sleep(0.1)
        info = json.loads((run_dir / "run.json").read_text())
        print(f"watch it from another terminal: .venv/bin/fleet view {run_dir}   (or --web 9090 for a browser)")
        step = [-1]
        session = observer_session(info["observer"], info["router"])
        session.declare_subscriber(f"fleet/{info['run']}/world/poses", lambda s: step.__setitem__(0, max(step[0], _k(s))))

        def wait(k: int) -> None:
            while step[0] < k:
                if launcher.poll() is not None:
                    raise SystemExit(launcher.returncode)
                time.sleep(0.05)

        wait(25)
        say("how it stands")
        fleet("ctl", str(run_dir), "status")
        (run_dir / "wedge.toml").write_text(WEDGE)
        say(f"reshape: the chain becomes a wedge at step 100 (the file: {run_dir}/wedge.toml)")
        fleet("ctl", str(run_dir), "reshape", str(run_dir / "wedge.toml"), "--at", "100")
        wait(190)
        fleet("ctl", str(run_dir), "status")
        pid = json.loads((run_dir / "pids.json").read_text())["agent-4"]
        wait(200)
        say(f"robot 4 lost: kill -9 {pid} (its process); a second later the spare 6 takes its slot")
        os.kill(pid, signal.SIGKILL)
        wait(260)
        fleet("ctl", str(run_dir), "status")
        say("robot 4 comes back, started by hand with its own credentials: it becomes the spare")
        command = [*FLEET, "agent", str(SCENARIO), "--connect", info["router"], "--run", info["run"], "--robot", "4",
                   "--auth", str(run_dir / "security" / "robot-4.json"), "--mode", "realtime"]
        print("$ fleet " + " ".join(command[3:]), flush=True)
        again = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=open(run_dir / "agent-4.again.log", "w"))
        wait(330)
        fleet("ctl", str(run_dir), "status")
        session.close()
        launcher.wait()
        say("the run's changes, from its summary")
        summary = json.loads((run_dir / "summary.json").read_text())
        for row in summary["changes"]:
            print(f"change {row['change']} at step {row['step']} ({row['origin']}{': ' + row['note'] if row['note'] else ''}): "
                  f"{row['robots']}; in X_f {row['steps_to_x_f']} steps later")
        print(f"\nthe recording: .venv/bin/rerun {run_dir}/run.rrd; the figures: .venv/bin/fleet figures {run_dir}")
        return launcher.returncode
    finally:
        for process in (again, launcher):
            if process is not None and process.poll() is None:
                process.send_signal(signal.SIGINT)
                try:
                    process.wait(10)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()


def _k(sample) -> int:
    import msgpack

    return msgpack.unpackb(sample.payload.to_bytes())["k"]


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1] if len(sys.argv) > 1 else "runs/demo-live")))
