"""Calling a CasADi Function on numbers without per-call conversions."""

from __future__ import annotations

import casadi as ca
import numpy as np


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
