"""Run inside a simulated host by tests/hosts/test_hosts.py: a Zenoh session with given credentials.

    python -m tests.hosts.probe connect ENDPOINT CREDENTIALS            exit 0 if it gets in, 3 if refused
    python -m tests.hosts.probe forge ENDPOINT CREDENTIALS RUN VICTIM OWN   put well-formed decisions on VICTIM's key and
                                                          declare VICTIM's token; a marked payload on OWN's key
    python -m tests.hosts.probe tap ENDPOINT CREDENTIALS RUN SECONDS OUT    count what it sees (forged plans, marked payloads) and
                                                          the tokens, into OUT (JSON)
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from launch.security.access import read_credentials
from protocol.bus import client_session
from protocol.keys import Keys
from tests.badinput import template

MARK = b"probe: robot 3 on its own key"


def main(argv: list[str]) -> int:
    mode, endpoint, credentials = argv[0], argv[1], read_credentials(Path(argv[2]))
    try:
        session = client_session(endpoint, credentials, timeout=2.0)
    except zenoh.ZError:
        return 3
    with session:
        if mode == "connect":
            return 0
        keys = Keys(argv[3])
        if mode == "forge":
            victim, own = argv[4], argv[5]
            token = session.liveliness().declare_token(keys.alive("robot", victim, "forged"))
            for k in range(400):
                decision = {**template("decision", victim, k, 6), "stamp_ns": time.time_ns(), "plan": np.full((6, 2), 50.0).tobytes()}
                session.put(keys.decision(victim), msgpack.packb(decision))
                session.put(keys.decision(own), MARK)
                time.sleep(0.005)
            time.sleep(0.5)
            token.undeclare()
            return 0
        forged_plan = np.full((6, 2), 50.0).tobytes()
        counts = {"forged": 0, "marked": 0, "payloads": 0}
        tokens = []

        def look(sample) -> None:
            payload = sample.payload.to_bytes()
            counts["payloads"] += 1
            counts["forged"] += forged_plan in payload
            counts["marked"] += payload == MARK

        subscriber = session.declare_subscriber(keys.everything, look)
        watcher = session.liveliness().declare_subscriber(keys.prefix + "/alive/**", lambda s: tokens.append(str(s.key_expr)), history=True)
        time.sleep(float(argv[4]))
        Path(argv[5]).write_text(json.dumps({**counts, "tokens": tokens}))
        del subscriber, watcher
        return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
