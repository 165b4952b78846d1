"""Starting the fleet through the launcher, as a user would, and checking what it leaves."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas  # noqa: F401  (rerun's reader returns DataFusion frames; to_pandas needs it)

from conftest import scenario_path

FLEET = [sys.executable, "-m", "launch.cli"]


def alive(pid: int) -> bool:
    """True if pid runs (a zombie, waiting to be reaped, counts as gone)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[-1][0] != "Z"
    except OSError:
        return False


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


def run_fleet(run_dir: Path, name: str, *args: str, timeout: float = 180.0) -> subprocess.CompletedProcess:
    """`fleet run` of a shipped scenario into run_dir; checks that no child outlives it."""
    command = [*FLEET, "run", str(scenario_path(name)), "--run-dir", str(run_dir), "--quiet", *args]
    try:
        result = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
    finally:
        assert_none_left(run_dir)
    return result


def summary_of(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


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
