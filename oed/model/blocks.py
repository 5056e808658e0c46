"""Symbolic state-space blocks with named signals, and :func:`connect`.

A :class:`Block` is ``x' = A x + B w, y = C x + D w`` with CasADi SX matrices
(possibly depending on the parameter symbol) and names for its inputs ``w``,
outputs ``y`` and states.  :func:`connect` wires blocks by signal name, in the
spirit of MATLAB's ``connect``: every block input is either an external input
or the output of exactly one block; the result is one :class:`Block` from the
chosen external inputs to the chosen outputs.
"""
from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import casadi as ca
import numpy as np
import scipy.linalg as sla

from oed.registry import Registry
from oed.model.expressions import parse

__all__ = ["Block", "connect", "static_gain", "first_order_lag", "pade_coefficients", "pade",
           "SISO", "BLOCK_TYPES", "siso_block"]


@dataclass
class Block:
    """A named continuous-time state-space block (CasADi SX matrices)."""

    name: str
    A: ca.SX
    B: ca.SX
    C: ca.SX
    D: ca.SX
    inputs: list
    outputs: list
    states: list

    def __post_init__(self):
        # explicit zeros become structural zeros, so that connect() sees the loop structure
        self.A, self.B, self.C, self.D = (ca.sparsify(ca.SX(m)) for m in (self.A, self.B, self.C, self.D))
        n, m, p = len(self.states), len(self.inputs), len(self.outputs)
        want = {"A": (n, n), "B": (n, m), "C": (p, n), "D": (p, m)}
        for key, shape in want.items():
            got = getattr(self, key).shape
            if n == 0 and key in "ABC":
                continue
            if got != shape:
                raise ValueError(f"block {self.name!r}: {key} has shape {got}, expected {shape}")
        if n == 0:
            self.A, self.B, self.C = ca.SX(0, 0), ca.SX(0, m), ca.SX(p, 0)


def static_gain(name, inputs, outputs, D) -> Block:
    """A memoryless block ``y = D w``."""
    return Block(name, ca.SX(0, 0), ca.SX(0, len(inputs)), ca.SX(len(outputs), 0), D,
                 list(inputs), list(outputs), [])


def first_order_lag(name, inp, out, time_constant) -> Block:
    """``1 / (T s + 1)`` from ``inp`` to ``out``; its state is the output itself."""
    return Block(name, -1 / time_constant, 1 / time_constant, 1, 0, [inp], [out], [out])


def pade_coefficients(order: int):
    """Numerator and denominator of the [n/n] Pade approximant of exp(-x), x = tau s.

    Returns coefficient arrays in ascending powers of x, normalized so that the
    constant term is 1 (the same polynomial as python-control's ``pade(tau, n)``
    after substituting s = x / tau).
    """
    n = order
    den = np.array([factorial(2 * n - k) * factorial(n) / (factorial(2 * n) * factorial(k)
                    * factorial(n - k)) for k in range(n + 1)])
    num = den * (-1.0) ** np.arange(n + 1)
    return num, den


def _balanced_unit_pade(order: int):
    """A balanced real realization (A1, B1, C1, D1) of the Pade approximant at tau = 1.

    The companion form is badly conditioned (cond(A) ~ 1e10 for n = 5 at
    tau = 0.08), so the realization is balanced once, numerically; the delay
    enters as A = A1 / tau, B = B1 / tau (time scaling), which keeps the
    realization equally well conditioned for every tau.
    """
    num, den = pade_coefficients(order)
    # controllable canonical form of num(x)/den(x), descending powers, monic denominator
    a = den[::-1] / den[-1]
    b = num[::-1] / den[-1]
    n = order
    D1 = b[0]
    bb = b[1:] - D1 * a[1:]
    A1 = np.zeros((n, n))
    A1[0, :] = -a[1:]
    A1[1:, :-1] = np.eye(n - 1)
    B1 = np.zeros((n, 1))
    B1[0, 0] = 1.0
    C1 = bb.reshape(1, n)
    Wc = sla.solve_continuous_lyapunov(A1, -B1 @ B1.T)
    Wo = sla.solve_continuous_lyapunov(A1.T, -C1.T @ C1)
    Lc = sla.cholesky((Wc + Wc.T) / 2, lower=True)
    Lo = sla.cholesky((Wo + Wo.T) / 2, lower=True)
    U, s, Vt = sla.svd(Lo.T @ Lc)
    Tinv = np.diag(s ** -0.5) @ U.T @ Lo.T   # z = Tinv x
    T = Lc @ Vt.T @ np.diag(s ** -0.5)
    return Tinv @ A1 @ T, Tinv @ B1, C1 @ T, np.array([[D1]])


def pade(name, inp, out, tau, order: int = 5) -> Block:
    """The [n/n] Pade approximant of the delay exp(-tau s), well-scaled realization."""
    A1, B1, C1, D1 = _balanced_unit_pade(order)
    states = [f"{name}{i + 1}" for i in range(order)]
    return Block(name, ca.SX(ca.DM(A1)) / tau, ca.SX(ca.DM(B1)) / tau, ca.DM(C1), ca.DM(D1),
                 [inp], [out], states)


def _selection(signals, producer, yoff, ny_all, inputs, what):
    """0/1 matrices (S, E) with ``signals = S yall + E uext``.

    ``signals``: (signal name, owning block or None) pairs; a name must be a
    block output (``producer``) or an external input.
    """
    S = np.zeros((len(signals), ny_all))
    E = np.zeros((len(signals), len(inputs)))
    for row, (sig, owner) in enumerate(signals):
        if sig in producer:
            bi, oi = producer[sig]
            S[row, yoff[bi] + oi] = 1.0
        elif sig in inputs:
            E[row, list(inputs).index(sig)] = 1.0
        else:
            where = f"{what} {owner!r}" if owner else what
            raise ValueError(f"connect: {where} {sig!r} is neither an external input nor any "
                             "block's output")
    return S, E


def connect(blocks, inputs, outputs, name="closed_loop") -> Block:
    """Interconnect blocks by signal name into one block.

    Parameters
    ----------
    blocks : sequence of Block
    inputs : sequence of str
        External inputs of the result; every block input that no block
        outputs must be one of these.
    outputs : sequence of str
        Signals (block outputs or external inputs) that the result outputs.

    Returns
    -------
    Block
        States are the blocks' states in order.  Algebraic loops (a loop of
        direct feedthrough) are rejected.
    """
    producer = {}
    for bi, blk in enumerate(blocks):
        for oi, sig in enumerate(blk.outputs):
            if sig in producer or sig in inputs:
                raise ValueError(f"connect: signal {sig!r} is produced more than once")
            producer[sig] = (bi, oi)
    # stacked block matrices: xdot = Ab x + Bb w, yall = Cb x + Db w
    Ab = ca.diagcat(*[b.A for b in blocks])
    Bb = ca.diagcat(*[b.B for b in blocks])
    Cb = ca.diagcat(*[b.C for b in blocks])
    Db = ca.diagcat(*[b.D for b in blocks])
    yoff = np.cumsum([0] + [len(b.outputs) for b in blocks])
    ny_all, nw = int(yoff[-1]), int(sum(len(b.inputs) for b in blocks))
    # w = S yall + E uext: each block input is some block's output or an external input
    block_inputs = [(sig, blk.name) for blk in blocks for sig in blk.inputs]
    S, E = _selection(block_inputs, producer, yoff, ny_all, inputs, "input of block")
    # (I - S Db) w = S Cb x + E uext; S Db is nilpotent without algebraic loops,
    # so the inverse is the finite Neumann series (exact, no symbolic division).
    N = ca.mtimes(ca.DM(S), Db)
    inv = ca.SX.eye(nw)
    power = ca.SX.eye(nw)
    for _ in range(nw):
        power = ca.mtimes(power, N)
        if ca.sparsify(power).nnz() == 0:
            break
        inv = inv + power
    else:
        raise ValueError("connect: algebraic loop (a loop of direct feedthrough) is not supported")
    Wx = ca.mtimes(inv, ca.mtimes(ca.DM(S), Cb))
    Wu = ca.mtimes(inv, ca.DM(E))
    sel, selu = _selection([(sig, None) for sig in outputs], producer, yoff, ny_all, inputs,
                           "output")
    A = Ab + ca.mtimes(Bb, Wx)
    B = ca.mtimes(Bb, Wu)
    C = ca.mtimes(ca.DM(sel), Cb + ca.mtimes(Db, Wx))
    D = ca.mtimes(ca.DM(sel), ca.mtimes(Db, Wu)) + ca.DM(selu)
    states = [s for b in blocks for s in b.states]
    return Block(name, ca.simplify(A), ca.simplify(B), ca.simplify(C), ca.simplify(D),
                 list(inputs), list(outputs), states)


# --------------------------------------------------------------------------- model-file blocks
@dataclass
class SISO:
    """A model-file loop block: a scalar input expression through SISO linear dynamics.

    ``input`` is an SX expression over signal symbols and parameters; the
    output is ``y = C z + D input`` with ``z' = A z + B input`` (``A`` (n, n),
    ``B`` (n, 1), ``C`` (1, n), ``D`` (1, 1), SX in the parameters).  A static
    block has n = 0 and D = 1.
    """

    name: str
    output: str
    input: ca.SX
    A: ca.SX
    B: ca.SX
    C: ca.SX
    D: ca.SX
    states: list
    kind: str

    @property
    def n_states(self) -> int:
        return len(self.states)

    @property
    def feedthrough(self) -> bool:
        return not (ca.SX(self.D).is_zero())


def _static(inp):
    return inp, ca.SX(0, 0), ca.SX(0, 1), ca.SX(1, 0), ca.SX(1.0), []


def _siso_static(spec, ex):
    return _static(ex(spec.fields["expression"]))


def _siso_gain(spec, ex):
    terms = [ex(g) * ex(s) for s, g in spec.fields["gains"].items()]
    return _static(sum(terms[1:], terms[0]))


def _siso_spring_damper(spec, ex):
    f = spec.fields
    inp = ex(f["input"]) - ex(f["stiffness"]) * ex(f["angle"]) - ex(f["damping"]) * ex(f["rate"])
    return _static(inp)


def _siso_delay(spec, ex):
    blk = pade(spec.name, "input", spec.output, ex(spec.fields["time"]),
               spec.fields.get("pade_order", 5))
    return ex(spec.fields["input"]), blk.A, blk.B, blk.C, blk.D, blk.states


def _siso_lag(spec, ex):
    T = ex(spec.fields["time_constant"])
    gain = ex(spec.fields.get("gain", "1"))
    return (ex(spec.fields["input"]), ca.reshape(-1 / T, 1, 1), ca.reshape(gain / T, 1, 1),
            ca.SX(1.0), ca.SX(0.0), [spec.output])


#: Block types of model files: name -> function ``(spec, ex) -> (input, A, B, C, D, states)``
#: (a new type is one function here and one entry in :data:`oed.model.file.BLOCK_FIELDS`).
BLOCK_TYPES = Registry("block type")
BLOCK_TYPES.register("static", "y = expression of signals and parameters", _siso_static)
BLOCK_TYPES.register("gain", "y = sum of gain * signal", _siso_gain)
BLOCK_TYPES.register("spring_damper", "y = input - stiffness * angle - damping * rate",
                     _siso_spring_damper)
BLOCK_TYPES.register("delay", "y = input delayed by time (balanced Pade approximation)",
                     _siso_delay)
BLOCK_TYPES.register("lag", "first-order lag: time_constant y' = gain * input - y", _siso_lag)


def siso_block(spec, symbols: dict) -> SISO:
    """Build the :class:`SISO` block of a model-file ``BlockSpec`` over ``symbols``
    (parameter and signal names -> SX)."""
    def ex(text):
        return parse(text, symbols).value

    inp, A, B, C, D, states = BLOCK_TYPES[spec.type](spec, ex)
    return SISO(spec.name, spec.output, inp, ca.SX(A), ca.SX(B), ca.SX(C), ca.SX(D),
                list(states), spec.type)
