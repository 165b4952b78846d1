"""The live view of a run: its recording streamed, as the recorder writes it, to viewers that
attach at any time (`fleet run --live | --view`, `fleet view RUN_DIR`).

A run served live has one more child, `live`: Rerun's own gRPC server (`rerun --serve-grpc`, the
viewer binary of the rerun-sdk wheel), on a free loopback port. The recorder sends every batch to
two sinks at once, its file (the part being written) and that server (writer.py); the server keeps
what it received, up to MEMORY (then it drops the oldest, never the static entities), so a viewer
that attaches mid-run gets the run from its start, then each batch as it is written.

Why a server of its own and not the recorder's (rr.serve_grpc / GrpcServerSink): replacing a
stream's sinks shuts a server it hosts down, and the recorder replaces its file sink at every part
of a long run; a client sink (GrpcSink) reconnects to the same server at each part and the stream
it serves stays whole (measured: a client attached at step 60 of 200 over two parts received all
200). Rerun's server has no authentication, so it listens on loopback only: a run whose recorder
is on another host cannot be served live, and a viewer on another machine reaches a run through an
SSH tunnel to the port (docs/recording.md).

Nothing here imports rerun: these are command lines for its binary.
"""

from __future__ import annotations

from pathlib import Path

MEMORY = "1GiB"  # what the server keeps for late viewers (rerun's default)


def rerun_binary() -> str:
    """The viewer binary itself: `.venv/bin/rerun` is a Python wrapper that runs it as a child,
    so a signal to the wrapper would not reach it."""
    import rerun_cli

    return str(Path(rerun_cli.__file__).resolve().parent / "rerun")


def url(port: int) -> str:
    return f"rerun+http://127.0.0.1:{port}/proxy"


def port_of(live_url: str) -> int:
    return int(live_url.rsplit(":", 1)[1].split("/", 1)[0])


def server_command(port: int, memory: str = MEMORY) -> list[str]:
    return [rerun_binary(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port), "--server-memory-limit", memory]


def viewer_command(live_url: str, *, web_port: int | None = None) -> list[str]:
    """A viewer of the run: the native one, or (web_port) the web viewer served on loopback at
    that port, for a browser. Either binds loopback only."""
    if web_port is None:
        return [rerun_binary(), "--connect", live_url, "--bind", "127.0.0.1", "--port", "auto"]
    return [rerun_binary(), live_url, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port)]


def save_command(live_url: str, path: Path, port: int) -> list[str]:
    """A client that writes what it receives to `path` (no window): what a viewer attached now sees.
    (`rerun URL --save` also opens a server of its own: on loopback, at `port`.)"""
    return [rerun_binary(), live_url, "--save", str(path), "--bind", "127.0.0.1", "--port", str(port)]
