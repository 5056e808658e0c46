"""Euler-Lagrange equations of motion for any model file (CasADi SX).

The model file gives the kinetic energy ``T(q, q')``, the potential energy
``V(q)`` and the generalized forces ``Q(q, q', signals)`` as expressions
(:mod:`oed.model.file`); :func:`derive_mechanics` parses them and derives

    d/dt dL/dq' - dL/dq = Q,   L = T - V,
    M(q) q'' = Q - (d/dq dL/dq') q' + dL/dq,

solved for ``q''`` symbolically.  The state is ``x = [q; q']``.  Nothing of
a particular model is typed in here: names and sizes come from the file.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from oed.model.expressions import parse
from oed.model.file import ModelConfig

__all__ = ["Mechanics", "derive_mechanics", "parameter_symbols"]


def parameter_symbols(config: ModelConfig, theta: ca.SX | None = None) -> tuple[ca.SX, dict]:
    """The estimable-parameter symbol theta (p,) and a name -> SX table of every parameter
    (fixed ones as constants)."""
    if theta is None:
        theta = ca.SX.sym("theta", len(config.params))
    table = {n: ca.SX(float(v)) for n, v in config.fixed.items()}
    table.update({p.name: theta[i] for i, p in enumerate(config.params)})
    return theta, table


@dataclass
class Mechanics:
    """The mechanics of a model: ``x' = f(x, signals; theta)``.

    Attributes
    ----------
    q, dq : SX (nq,)  coordinates and velocities (the model's units)
    x : SX (2 nq,)  the state [q; dq]
    coordinates, velocities : list of str (nq,)
    inputs : list of str  the loop signals the forces use (e.g. u_r, u_h)
    signals : SX (len(inputs),)  their symbols
    xdot : SX (2 nq,)  [dq; q''] as a function of x, signals and theta
    mass : SX (nq, nq)  M(q) = d2T/dq'^2
    kinetic, potential : SX  T and V
    forces : SX (nq,)  Q
    """

    q: ca.SX
    dq: ca.SX
    x: ca.SX
    coordinates: list
    velocities: list
    inputs: list
    signals: ca.SX
    xdot: ca.SX
    mass: ca.SX
    kinetic: ca.SX
    potential: ca.SX
    forces: ca.SX


def derive_mechanics(config: ModelConfig, params: dict) -> Mechanics:
    """Parse the energies and forces of ``config`` and derive the equations of motion.

    Parameters
    ----------
    config : ModelConfig
    params : dict  name -> SX of every parameter (see :func:`parameter_symbols`)
    """
    names = [q for q, _ in config.coordinates]
    q = ca.SX.sym("q", len(names))
    dq = ca.SX.sym("dq", len(names))
    states = {n: q[i] for i, n in enumerate(names)}
    states.update({"d" + n: dq[i] for i, n in enumerate(names)})
    energy = {**params, **states}
    T = parse(config.kinetic, energy).value
    V = parse(config.potential, energy).value
    # every other name the definitions and forces use is a loop signal (or the input)
    known_signals = [config.input_name, *(b.output for b in config.blocks)]
    signal_syms = {s: ca.SX.sym(s) for s in known_signals}
    table = {**params, **states, **signal_syms}
    for dname, text in config.definitions:
        table[dname] = parse(text, table).value
    Q = [parse(text, table).value for _, text in config.forces]
    Q = ca.vertcat(*Q)
    inputs = [s for s in known_signals if ca.depends_on(Q, signal_syms[s])]
    sig = ca.vertcat(*[signal_syms[s] for s in inputs]) if inputs else ca.SX(0, 1)

    L = T - V
    dL_ddq = ca.gradient(L, dq)
    M = ca.jacobian(dL_ddq, dq)
    rest = ca.mtimes(ca.jacobian(dL_ddq, q), dq) - ca.gradient(L, q)
    ddq = ca.solve(M, Q - rest)
    return Mechanics(q=q, dq=dq, x=ca.vertcat(q, dq), coordinates=names,
                     velocities=["d" + n for n in names], inputs=inputs, signals=sig,
                     xdot=ca.vertcat(dq, ddq), mass=M, kinetic=T, potential=V, forces=Q)
