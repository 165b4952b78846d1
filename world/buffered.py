"""Calling a CasADi Function on numbers fast: as machine code, without per-call conversions.

`compiled(f)` is f as a shared library: CasADi writes C for the expression graph, the system C
compiler builds it once into a cache that every process of the machine shares (keyed by the
SHA-256 of the source and the flags), and `casadi.external` loads it. The C code performs the
graph's operations one by one, in order, in IEEE double precision (no fast-math, no fused
multiply-add), so it returns what CasADi's virtual machine returns, bit for bit (tested), at a
tenth of the time for the SQP's linearisation (measured: docs/performance.md). Without a C
compiler, or with FLEET_COMPILE=0, it returns f itself (the virtual machine).

`Buffered(f)` calls f through `Function.buffer()` on fixed numpy arrays.

`remembered(kind, material, compute)` keeps a computed result (a terminal set, say:
agents/invariance.py) in the same cache, so the I/O stays here and the controllers stay pure.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

FLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math")
_log = logging.getLogger("fleet.compiled")


def cache_dir() -> Path:
    root = os.environ.get("FLEET_CACHE") or os.path.join(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache", "formation-fleet")
    return Path(root) / f"casadi-{ca.__version__}"


def compiler() -> str | None:
    """The C compiler to build with, or None (none on the machine, or FLEET_COMPILE=0)."""
    if os.environ.get("FLEET_COMPILE", "1") == "0":
        return None
    return shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")


def compiled(function: ca.Function) -> ca.Function:
    """`function` as compiled machine code (see the module docstring), or itself."""
    cc = compiler()
    if cc is None:
        return function
    name = function.name()
    with tempfile.TemporaryDirectory() as tmp:
        generator = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        generator.add(function)
        source_path = Path(generator.generate(tmp + os.sep))
        source = source_path.read_bytes()
        digest = hashlib.sha256(source + " ".join(FLAGS).encode()).hexdigest()[:20]
        directory = cache_dir()
        directory.mkdir(parents=True, exist_ok=True)
        library = directory / f"{name}-{digest}.so"
        if not library.exists():
            with open(directory / f"{name}-{digest}.lock", "w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)  # one process compiles, the others wait for it
                if not library.exists():
                    partial = directory / f"{library.name}.{os.getpid()}.tmp"
                    result = subprocess.run([cc, *FLAGS, str(source_path), "-o", str(partial), "-lm"],
                                            capture_output=True, text=True)
                    if result.returncode != 0:
                        _log.warning("compiling %s failed (%s): using CasADi's virtual machine", name, result.stderr.strip()[-300:])
                        return function
                    os.replace(partial, library)
    return ca.external(name, str(library))


def remembered(kind: str, material: bytes, compute) -> dict:
    """compute() -> a JSON-able dict, kept in the cache above under the hash of `material` (what it
    depends on): computed once per machine, read by every later process. An unreadable or
    unwritable cache means computing again, never a failure."""
    path = cache_dir() / kind / f"{hashlib.sha256(material).hexdigest()[:24]}.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        pass
    value = compute()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(f".{os.getpid()}.tmp")
        partial.write_text(json.dumps(value))
        os.replace(partial, path)
    except OSError:
        pass
    return value


class Buffered:
    """A CasADi Function called through `Function.buffer()`: fixed numpy arrays in and out.

    A plain call converts every argument and result (~8 us each); this does not. Inputs and
    outputs are dense, matrices column-major. `inputs` may hand in arrays to read from
    (another Buffered's outputs, say). The returned arrays are overwritten by the next call.
    """

    def __init__(self, function: ca.Function, inputs: dict[int, np.ndarray] | None = None):
        self.function = function
        self._buffer, self.trigger = function.buffer()
        inputs = inputs or {}
        self.args = [inputs.get(i, np.zeros(function.nnz_in(i))) for i in range(function.n_in())]
        self.out = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        for i, a in enumerate(self.args):
            self._buffer.set_arg(i, memoryview(a))
        for i, o in enumerate(self.out):
            self._buffer.set_res(i, memoryview(o))

    def __call__(self, *values) -> list[np.ndarray]:
        for arg, value in zip(self.args, values):
            arg[:] = value
        self.trigger()
        return self.out
