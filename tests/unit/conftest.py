"""The unit room: maths, controllers, scenarios, messages and in-process runs; no process started
(a test that starts one fails here and belongs in tests/fleet). The C compiler that world/buffered.py
runs once per machine for the compiled CasADi functions is the one exception."""

from __future__ import annotations

import os
import subprocess

import pytest

from protocol.scenario import parse
from tests.support import run_summarised
from world import buffered


@pytest.fixture(autouse=True)
def no_processes(monkeypatch):
    popen_init = subprocess.Popen.__init__
    compiler = buffered.compiler()

    def guarded_init(self, args, *rest, **kw):
        program = args[0] if isinstance(args, (list, tuple)) else str(args).split()[0]
        if compiler is None or os.path.realpath(str(program)) != os.path.realpath(compiler):
            raise AssertionError(f"a unit test started a process ({args!r}): it belongs in tests/fleet")
        popen_init(self, args, *rest, **kw)

    def guarded_fork():
        raise AssertionError("a unit test forked a process: it belongs in tests/fleet")

    monkeypatch.setattr(subprocess.Popen, "__init__", guarded_init)
    monkeypatch.setattr(os, "fork", guarded_fork)


@pytest.fixture
def run_raw():
    return lambda raw: run_summarised(parse(raw))
