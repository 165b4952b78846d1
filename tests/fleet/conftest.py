"""The fleet room: processes on this machine, over loopback; each checks by PID that none is left."""

from __future__ import annotations

import pytest

from tests.fleet.support import run_fleet


@pytest.fixture(scope="session")
def chain_run(tmp_path_factory):
    """paper-c-chain5 through `fleet run` in lockstep, once for every test that reads its run directory."""
    run_dir = tmp_path_factory.mktemp("chain")
    result = run_fleet(run_dir, "paper-c-chain5")
    assert result.returncode == 0, result.stderr[-3000:]
    return run_dir
