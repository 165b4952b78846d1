"""The suite's rooms (docs/testing.md): tests/unit starts no process; tests/fleet starts processes
on this machine (the fleet, routers, the command line, worker pools); tests/hosts runs fleets over
simulated hosts in network namespaces; tests/ros2 drives ROS 2 nodes through the bridge. Each test gets its room's marker here, by directory, so
`pytest -m "not fleet"` (make test-quick) is exactly the unit room."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOMS = {"unit": (), "fleet": ("fleet",), "hosts": ("fleet", "hosts"), "ros2": ("fleet", "ros2")}


def pytest_collection_modifyitems(config, items):
    here = Path(__file__).resolve().parent
    for item in items:
        room = Path(item.fspath).resolve().relative_to(here).parts[0]
        if room not in ROOMS:
            raise pytest.UsageError(f"{item.nodeid}: every test lives in one of tests/{', tests/'.join(ROOMS)}")
        for marker in ROOMS[room]:
            item.add_marker(marker)
