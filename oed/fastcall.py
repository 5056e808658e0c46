"""Calling a CasADi Function on numpy arrays without the DM conversions.

``fun(numpy...)`` converts every argument to a DM and every result back
(``np.array(DM)`` walks the elements in Python): for the fits' functions --
a trajectory Jacobian of 600 x 11, the Markov parameters' 1200 x 11 -- that
was up to 0.8 ms per call, as much as the linear estimator's model
evaluation itself.  :class:`FastCall` evaluates through CasADi's
``Function.buffer()`` on preallocated arrays instead: the arguments are
copied in as column-major vectors, the results copied out (dense, in the
Function's shapes).  Same numbers, bit for bit: only the conversions go.
"""
from __future__ import annotations

import numpy as np

__all__ = ["FastCall"]


class FastCall:
    """``FastCall(fun)(*arrays)`` -> list of numpy arrays, as ``[np.array(r) for r in fun(...)]``.

    Inputs must be dense symbols (every input of the Functions it wraps); results
    may be sparse (scattered into zeros).  Not thread-safe (one buffer per object);
    pickles as the Function alone (the buffer is rebuilt on first use).
    """

    def __init__(self, fun):
        self.fun = fun
        self._buf = None

    def __getstate__(self):
        return {"fun": self.fun}

    def __setstate__(self, state):
        self.fun = state["fun"]
        self._buf = None

    def _setup(self):
        f = self.fun
        self._in, self._shape_in = [], []
        for i in range(f.n_in()):
            sp = f.sparsity_in(i)
            if not sp.is_dense():
                raise ValueError(f"FastCall: input {i} of {f.name()} is not dense")
            self._in.append(np.zeros(sp.nnz()))
            self._shape_in.append(sp.shape)
        self._out, self._scatter = [], []
        for i in range(f.n_out()):
            sp = f.sparsity_out(i)
            self._out.append(np.zeros(sp.nnz()))
            if sp.is_dense():
                self._scatter.append((sp.shape, None))
            else:
                rows, cols = sp.get_triplet()
                self._scatter.append((sp.shape, (np.asarray(rows, int), np.asarray(cols, int))))
        buf, trigger = f.buffer()
        for i, a in enumerate(self._in):
            buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self._out):
            buf.set_res(i, memoryview(a))
        self._buf, self._trigger = buf, trigger

    def __call__(self, *args) -> list:
        if self._buf is None:
            self._setup()
        if len(args) != len(self._in):
            raise ValueError(f"{self.fun.name()} takes {len(self._in)} arguments, got {len(args)}")
        for a, x, shape in zip(self._in, args, self._shape_in):
            x = np.asarray(x, dtype=float)
            if x.size != a.size:
                raise ValueError(f"{self.fun.name()}: an argument of shape {x.shape} for an "
                                 f"input of shape {shape}")
            a[:] = x.reshape(shape).ravel(order="F") if x.ndim == 2 else x.reshape(-1)
        self._trigger()
        if self._buf.ret() != 0:
            raise RuntimeError(f"evaluation of {self.fun.name()} failed")
        out = []
        for a, (shape, tri) in zip(self._out, self._scatter):
            if tri is None:
                out.append(a.reshape(shape, order="F").copy())
            else:
                d = np.zeros(shape)
                d[tri[0], tri[1]] = a
                out.append(d)
        return out
