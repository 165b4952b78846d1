"""`fleet router --listen ENDPOINT`: a Zenoh router, as a Python session in router mode."""

from __future__ import annotations

import time

from protocol.bus import router_session


def run_router(*, listen: list[str], log, config: str | None = None) -> None:
    """Serve until SIGINT/SIGTERM (protocol.lifecycle.Stop). `config`: a json5 router configuration
    (authentication, access control) to which the listen endpoints are added."""
    with router_session(listen, config):
        log.info("router listening on %s", ", ".join(listen))
        print(f"router listening on {', '.join(listen)}", flush=True)
        while True:
            time.sleep(3600)
