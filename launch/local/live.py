"""`fleet view RUN_DIR`, `fleet run --view` and the `live-server` piece: a run's live view
(world/recording/live.py says what it is).

The viewer is the user's window, not a piece of the run: `fleet view` replaces itself with it
(exec), and the one `fleet run --view` opens is started in a session of its own and left open
when the run ends, as rerun's own spawn() leaves it (its pid is printed); closing it changes
nothing in the run. Without a display (no DISPLAY or WAYLAND_DISPLAY), `--view` prints the
command that serves the view to a browser instead.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path
from urllib.parse import quote

from world.recording.live import MEMORY, port_of, server_command, viewer_command


def serve(port: int, memory: str | None) -> int:
    """The live-server piece: this process becomes Rerun's gRPC server (same pid, so the
    supervisor's stop and rss sampling reach it)."""
    command = server_command(port, memory or MEMORY)
    os.execv(command[0], command)
    return 1  # not reached


def serving(url: str) -> bool:
    with socket.socket() as probe:
        probe.settimeout(0.5)
        return probe.connect_ex(("127.0.0.1", port_of(url))) == 0


def view(run_dir: Path, web_port: int | None) -> int:
    """fleet view RUN_DIR [--web PORT]: 2 if the run was not served live, 1 if its view is gone."""
    try:
        url = json.loads((run_dir / "run.json").read_text()).get("live")
    except (OSError, ValueError):
        print(f"fleet view: {run_dir} is not a run directory (no readable run.json)", file=sys.stderr)
        return 2
    if url is None:
        print(f"fleet view: the run in {run_dir} is not served live (start it with `fleet run ... --live` or --view)", file=sys.stderr)
        return 2
    if not serving(url):
        print(f"fleet view: the run's live view ({url}) is gone, the run has ended; its recording: rerun {run_dir}/run*.rrd",
              file=sys.stderr)
        return 1
    command = viewer_command(url, web_port=web_port)
    if web_port is not None:
        print(f"fleet view: the live view in a browser at http://127.0.0.1:{web_port}/?url={quote(url, safe='')} (Ctrl-C ends it)",
              file=sys.stderr)
    os.execv(command[0], command)
    return 1  # not reached


def open_viewer(run_dir: Path, url: str) -> None:
    """`fleet run --view`: the native viewer on the run's live view, if there is a display."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print(f"no display for a viewer: `fleet view {run_dir}` (or with --web PORT, for a browser) attaches one", file=sys.stderr)
        return
    viewer = subprocess.Popen(viewer_command(url), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
                              start_new_session=True)
    print(f"viewer (pid {viewer.pid}) on the live view {url}; it stays open after the run", file=sys.stderr)
