"""The fleet room's tools: `fleet run` started as a user would, watched over the bus (as the run's
observer), poked by PID, and checked afterwards: its summary, its recording, no process left."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas  # noqa: F401  (rerun's reader returns DataFusion frames; to_pandas needs it)
import zenoh

from launch.security.access import read_credentials
from protocol.bus import client_session
from protocol.keys import Keys
from tests.support import FLEET, alive, scenario_path, summary_of, wait_run_info


def child_pids(run_dir: Path) -> dict[str, int]:
    path = run_dir / "pids.json"
    return json.loads(path.read_text()) if path.exists() else {}


def assert_none_left(run_dir: Path, timeout: float = 5.0) -> None:
    pids = child_pids(run_dir)
    assert pids, "the launcher recorded no children"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and any(alive(p) for p in pids.values()):
        time.sleep(0.1)
    left = {name: pid for name, pid in pids.items() if alive(pid)}
    for pid in left.values():
        os.kill(pid, signal.SIGKILL)
    assert not left, f"processes left behind: {left}"


def assert_no_late_commands(summary: dict, run_dir: Path, *, stolen_ms: float | None = None) -> None:
    """No command late or missing; with `stolen_ms`, none but in a step where the machine's host
    took at least that much CPU from it (timing.json's steal, summed over the CPUs, in that step or
    the one before: then nothing inside the machine could have been on time; these shared
    machines' hosts took 50-150 ms of every 100-ms step of a ROS 2 run at times), and at most 2% of
    the steps so excused. Otherwise say where the time went around the worst step
    (world/process.py's timing: the world's CPU, its waits, the steal)."""
    late, missing = summary["late_commands"], summary["missing_commands"]
    if not any(late.values()) and not any(missing.values()):
        return
    timing = json.loads((Path(run_dir) / "timing.json").read_text())
    late_steps, steal = timing["overdue_steps"], timing["steal_ms"]
    stolen = [] if stolen_ms is None else [k for k in late_steps if max(steal[k] or 0.0, steal[k - 1] or 0.0 if k else 0.0) >= stolen_ms]
    if not late_steps or stolen != late_steps or len(stolen) > 0.02 * len(steal):
        worst = max(range(len(timing["lag_ms"])), key=lambda k: timing["lag_ms"][k] or 0.0)
        detail = {key: timing[key][max(0, worst - 1):worst + 2] for key in ("lag_ms", "slack_ms", "world_cpu_ms", "world_wait_ms", "steal_ms")}
        raise AssertionError(f"late commands {late}, missing {missing}; late in steps {late_steps}, of them with at least "
                             f"{stolen_ms} ms stolen {stolen}; around step {worst}: {detail}")


def fleet_run_command(run_dir: Path, name: str, *args: str) -> list[str]:
    """`fleet run SCENARIO --run-dir RUN_DIR --quiet ARGS` of a shipped scenario (or a .toml file's path)."""
    path = name if name.endswith(".toml") else str(scenario_path(name))
    return [*FLEET, "run", path, "--run-dir", str(run_dir), "--quiet", *args]


def start_fleet(run_dir: Path, name: str, *args: str) -> subprocess.Popen:
    """The launcher of `fleet run`, started (text pipes for its output)."""
    return subprocess.Popen(fleet_run_command(run_dir, name, *args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def run_fleet(run_dir: Path, name: str, *args: str, timeout: float = 180.0) -> subprocess.CompletedProcess:
    """`fleet run` of a shipped scenario into run_dir; checks that no child outlives it."""
    try:
        result = subprocess.run(fleet_run_command(run_dir, name, *args), capture_output=True, text=True, timeout=timeout)
    finally:
        assert_none_left(run_dir)
    return result


def verify_recording(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(path)],
                          capture_output=True, text=True, timeout=120)


def assert_recording_closed(run_dir: Path) -> None:
    """run.rrd passes `rerun rrd verify` (it has its footer: the recorder closed it); if not,
    say what the recorder logged and how it ended."""
    result = verify_recording(run_dir / "run.rrd")
    if result.returncode == 0:
        return
    log = run_dir / "recorder.log"
    tail = log.read_text()[-1500:] if log.exists() else "(no recorder.log)"
    summary = run_dir / "summary.json"
    ended = json.loads(summary.read_text()).get("processes", {}).get("recorder") if summary.exists() else None
    raise AssertionError(f"recording not closed: {result.stderr.strip()[-300:]}\nrecorder: {ended}\n{tail}")


def read_events(path: Path, under: str = "/events") -> list[str]:
    """Every event of a recording (of the text logs at `under` and below: "/modes" for every
    robot's mode switches), in sim-time order (the same order for equal times as logged).
    Read chunk by chunk: the dataframe reader (read_recording) keeps one row per index value, so
    two events logged at the same sim time in different batches would show as one there."""
    from rerun.chunk import RrdReader

    rows = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == under or chunk.entity_path.startswith(under + "/"):
            batch = chunk.to_record_batch()
            ids, times, texts = (batch.column(name).to_pylist() for name in ("rerun.controls.RowId", "sim_time", "TextLog:text"))
            rows += [(t, row_id, text) for t, row_id, row in zip(times, ids, texts) for text in row or ()]
    return [text for _, _, text in sorted(rows)]


def read_recording(path: Path, port: int):
    """The recording as a pandas frame indexed by sim_time (rerun's catalog reader, on loopback)."""
    import rerun as rr

    server = rr.server.Server(host="127.0.0.1", port=port, datasets={"run": [str(path)]})
    client = server.client()  # every handle stays referenced until the frame is materialised
    dataset = client.get_dataset("run")
    reader = dataset.reader(index="sim_time")
    frame = reader.to_pandas()
    del reader, dataset, client
    if hasattr(server, "shutdown"):
        server.shutdown()
    return frame


# ---------------------------------------------------------------- a fleet under test, while it runs
def session_as(run_dir: Path, user: str, endpoint: str):
    """A client session with one of the run's credentials (security/<user>.json)."""
    return client_session(endpoint, read_credentials(run_dir / "security" / f"{user}.json"))


class FleetUnderTest:
    def __init__(self, run_dir: Path, name: str, *args: str):
        self.run_dir = run_dir
        self.launcher = start_fleet(run_dir, name, *args)
        self.step = -1
        self.session = None
        self.err = ""

    def __enter__(self):
        info = self.info = wait_run_info(self.run_dir, self.launcher)
        self.session = zenoh.open(zenoh.Config.from_file(info["observer"]))  # what observer.json5 is for
        keys = Keys(info["run"])
        self.session.declare_subscriber(keys.poses, self._on_pose)
        return self

    def _on_pose(self, sample) -> None:
        import msgpack

        self.step = max(self.step, msgpack.unpackb(sample.payload.to_bytes())["k"])

    def wait_step(self, k: int, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while self.step < k:
            assert self.launcher.poll() is None, f"the launcher ended: {self.launcher.communicate()}"
            assert time.monotonic() < deadline, f"step {k} not reached"
            time.sleep(0.01)

    def pid(self, name: str) -> int:
        return child_pids(self.run_dir)[name]

    def kill(self, name: str, sig=signal.SIGKILL) -> int:
        """Send `sig` to a child; returns the time (ns) just before."""
        at = time.time_ns()
        os.kill(self.pid(name), sig)
        return at

    def finish(self, timeout: float = 120.0) -> tuple[int, str]:
        _, self.err = self.launcher.communicate(timeout=timeout)
        return self.launcher.returncode, self.err

    def __exit__(self, *exc):
        if self.session is not None:
            self.session.close()
        if self.launcher.poll() is None:
            self.launcher.kill()
            self.launcher.wait()
        assert_none_left(self.run_dir)
        return False

    @property
    def summary(self) -> dict:
        return summary_of(self.run_dir)

    def gone_within(self, seconds: float) -> bool:
        deadline = time.monotonic() + seconds
        pids = list(child_pids(self.run_dir).values()) + [self.launcher.pid]
        while time.monotonic() < deadline:
            self.launcher.poll()
            if not any(alive(p) for p in pids):
                return True
            time.sleep(0.02)
        return False
