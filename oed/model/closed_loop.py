"""The symbolic nonlinear closed loop of a model file, and its linearization.

:func:`build_model` derives the mechanics from the Lagrangian
(:mod:`oed.model.mechanics`), builds the loop blocks (:func:`oed.model.blocks.siso_block`)
and wires everything by signal name into one system

    x' = f(x, u, w; theta),    y = h(x, u, w; theta),

``x`` = [coordinates, velocities, block states in file order], ``u`` the
designed input, ``w`` the human motor noise (added to the model's
``motor_noise.signal``; zero in the design and the estimators).  The linear
model that the experiment maps use is its exact Jacobian at the upright
equilibrium ``x = 0, u = 0, w = 0`` -- checked to be one.

For the virtual subject, :attr:`ClosedLoopModel.cut` is the same loop with
every delay block cut open: its Pade states are dropped and its output is a
free input ``d``, so that the simulator can feed an exact transport delay.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from oed.model.blocks import siso_block
from oed.model.expressions import parse
from oed.model.mechanics import Mechanics, derive_mechanics, parameter_symbols
from oed.model.file import ModelConfig
from oed.reader import ConfigError

__all__ = ["ClosedLoopModel", "DelayCut", "build_model", "UnstableModelError"]

log = logging.getLogger(__name__)

_EQ_TOL = 1e-9


class UnstableModelError(ConfigError):
    """The closed loop at a parameter vector is not asymptotically stable."""


@dataclass
class DelayCut:
    """The closed loop with its delay blocks cut open (for exact-delay simulation).

    ``f(xc, u, w, d, theta) -> xc'``; ``v(xc, u, w, d, theta)`` the inputs of
    the delay blocks (they do not depend on ``d``); ``y(xc, u, w, d, theta)``
    the model outputs; ``tau(theta)`` the delay times (s).  ``states`` names
    ``xc``; ``delays`` names the cut blocks.
    """

    f: ca.Function
    v: ca.Function
    y: ca.Function
    tau: ca.Function
    states: list
    delays: list


@dataclass
class ClosedLoopModel:
    """Symbolic closed loop of one model file and its compiled evaluation.

    Attributes
    ----------
    config : ModelConfig
    mechanics : Mechanics
    theta : SX (p,)  the estimable parameters
    x : SX (n,), u, w : SX scalars
    states : list of str (n,);  outputs : tuple of str (ny,);  measured : tuple of str
    xdot, y : SX (n,), (ny,)  the nonlinear closed loop
    f : Function (x, u, w, theta) -> xdot;  h : Function (x, u, w, theta) -> y
    A, B, C, D : SX  the linearization at x = 0, u = 0, w = 0
    Bw, Dw : SX (n, 1), (ny, 1)  the motor-noise columns of that linearization
    ss : Function theta -> (A, B, C, D)
    cut : DelayCut  (no delay blocks: d is empty and it equals the full loop)
    """

    config: ModelConfig
    mechanics: Mechanics
    theta: ca.SX
    x: ca.SX
    u: ca.SX
    w: ca.SX
    states: list
    outputs: tuple
    measured: tuple
    xdot: ca.SX
    y: ca.SX
    f: ca.Function
    h: ca.Function
    A: ca.SX
    B: ca.SX
    C: ca.SX
    D: ca.SX
    Bw: ca.SX
    Dw: ca.SX
    ss: ca.Function
    blocks: list
    cut: DelayCut

    @property
    def n_states(self) -> int:
        return len(self.states)

    @property
    def n_params(self) -> int:
        return self.theta.numel()

    @property
    def n_outputs(self) -> int:
        return len(self.outputs)

    @property
    def measured_index(self) -> tuple:
        return tuple(self.outputs.index(m) for m in self.measured)

    @property
    def output_units(self) -> list:
        return [self.config.output(o).unit for o in self.outputs]

    def matrices(self, theta=None):
        """Numeric (A, B, C, D) at theta (default: nominal), as numpy arrays."""
        theta = self.config.nominal if theta is None else theta
        return tuple(np.array(m) for m in self.ss(theta))

    def poles(self, theta=None) -> np.ndarray:
        """Continuous-time closed-loop poles (1/s), sorted by real part then imag."""
        A = self.matrices(theta)[0]
        ev = np.linalg.eigvals(A)
        return ev[np.lexsort((ev.imag, ev.real))]

    def is_stable(self, theta=None) -> bool:
        """True if the linearized closed loop at theta is asymptotically stable."""
        with np.errstate(all="ignore"):
            ev = self.poles(theta)
        return bool(np.all(np.isfinite(ev)) and np.max(ev.real) < 0.0)

    def unstable_poles(self, theta=None) -> np.ndarray:
        """The closed-loop poles at theta with real part >= 0 (or not finite), sorted."""
        with np.errstate(all="ignore"):
            ev = self.poles(theta)
        return ev[~np.isfinite(ev) | (ev.real >= 0.0)]

    def check_stable(self, theta=None, source: str = "nominal", purpose: str = "") -> None:
        """Raise :class:`UnstableModelError` if the closed loop at theta is not stable.

        Parameters
        ----------
        theta : (p,) parameters (default nominal)
        source : where theta came from, for the message (a theta file or 'nominal')
        purpose : what would be meaningless, e.g. 'the Fisher information'
        """
        bad = self.unstable_poles(theta)
        if bad.size == 0:
            return
        shown = ", ".join(_pole_text(p) for p in _conjugate_once(bad)[:6])
        where = (f"nominal (the nominal values of {self.config.source})" if source == "nominal"
                 else str(source))
        poles = f"({bad.size} pole(s) with Re >= 0, 1/s: {shown})"
        meaningless = f"; {purpose} would be meaningless" if purpose else ""
        cfg = self.config
        if cfg.held:
            held = ", ".join(f"{n} = {v:g}" for n, v in cfg.held.items())
            if self._stable_without_held(theta):
                raise UnstableModelError(
                    f"{cfg.held_source}: field 'held': the closed loop of model {cfg.name!r} "
                    f"is unstable with the held values {held} at theta {where} {poles}; with "
                    f"those parameters at their nominal values it is stable{meaningless}; "
                    "hold values with a stable closed loop")
            where += f" with the held values {held} ({cfg.held_source}: field 'held')"
        raise UnstableModelError(
            f"{where}: the closed loop of model {cfg.name!r} is unstable at this theta "
            f"{poles}{meaningless}; give a theta whose closed loop is stable (e.g. stronger "
            "gains or a shorter delay)")

    def _stable_without_held(self, theta=None) -> bool:
        """True if the loop at theta is stable with the held parameters at their nominals."""
        cfg = self.config
        nominal = {p.name: p.nominal for p in cfg.estimable}
        fixed = {**cfg.fixed, **{n: nominal[n] for n in cfg.held if n in nominal}}
        free = build_model(replace(cfg, fixed=fixed, held={}))
        return free.is_stable(theta)

    def dc_gain(self, theta=None) -> np.ndarray:
        """Steady-state gain from u to the outputs, (ny,)."""
        A, B, C, D = self.matrices(theta)
        return (D - C @ np.linalg.solve(A, B)).ravel()


def _conjugate_once(poles: np.ndarray) -> list:
    """One of each complex-conjugate pair (the one with Im >= 0), and the real poles."""
    return [p for p in poles if not (np.isfinite(p) and p.imag < 0)]


def _pole_text(p: complex) -> str:
    if not np.isfinite(p):
        return str(p)
    return f"{p.real:+.4g}" + (f" +- {abs(p.imag):.4g}j" if p.imag != 0 else "")


# --------------------------------------------------------------------------- wiring
def _depends(expr, sym) -> bool:
    return bool(ca.depends_on(expr, sym))


def _resolve(blocks, sig_syms, known: dict, states: dict, cut_syms: dict, noise, w, where):
    """Values of every block output, in dependency order (no algebraic loops).

    ``known``: signal -> value of the mechanics states and the input;
    ``states``: block name -> its state vector; ``cut_syms``: delay block name -> the
    free symbol standing for its output (cut mode).
    """
    vals = dict(known)

    def produce(b, value):
        vals[b.output] = value + w if b.output == noise else value

    pending = []
    for b in blocks:
        if b.name in cut_syms:
            produce(b, cut_syms[b.name])
        elif b.n_states and not b.feedthrough:
            produce(b, ca.mtimes(b.C, states[b.name]))
        else:
            pending.append(b)
    while pending:
        ready = [b for b in pending
                 if all(s in vals for s in sig_syms if _depends(b.input, sig_syms[s]))]
        if not ready:
            names = [b.name for b in pending]
            raise ConfigError(f"{where}: field 'loop': blocks {names} form an algebraic loop "
                              "(a loop of direct feedthrough) or use a signal nothing produces")
        for b in ready:
            inp = _subst(b.input, sig_syms, vals)
            out = b.D * inp if not b.n_states else ca.mtimes(b.C, states[b.name]) + b.D * inp
            produce(b, out)
            pending.remove(b)
    return vals


def _subst(expr, sig_syms, vals):
    names = [s for s in sig_syms if s in vals]
    return ca.substitute(expr, ca.vertcat(*[sig_syms[s] for s in names]),
                         ca.vertcat(*[vals[s] for s in names]))


def _assemble(config, mech, blocks, sig_syms, par, u, w, cut: bool):
    """x, xdot, y (and, cut, the delay symbols and inputs) of the loop."""
    where = config.source
    known = {n: mech.q[i] for i, n in enumerate(mech.coordinates)}
    known.update({n: mech.dq[i] for i, n in enumerate(mech.velocities)})
    known[config.input_name] = u
    states, names, cut_syms = {}, list(mech.coordinates) + list(mech.velocities), {}
    xs = [mech.x]
    for b in blocks:
        if cut and b.kind == "delay":
            cut_syms[b.name] = ca.SX.sym(f"d_{b.name}")
        elif b.n_states:
            z = ca.SX.sym(f"z_{b.name}", b.n_states)
            states[b.name] = z
            xs.append(z)
            names += b.states
    vals = _resolve(blocks, sig_syms, known, states, cut_syms, config.motor_noise_signal, w,
                    where)
    mech_in = ca.vertcat(*[vals[s] for s in mech.inputs]) if mech.inputs else ca.SX(0, 1)
    parts = [ca.substitute(mech.xdot, mech.signals, mech_in)]
    for b in blocks:
        if b.name in states:
            inp = _subst(b.input, sig_syms, vals)
            parts.append(ca.mtimes(b.A, states[b.name]) + b.B * inp)
    x = ca.vertcat(*xs)
    xdot = ca.vertcat(*parts)
    out_syms = {**par, **sig_syms}
    y = ca.vertcat(*[_subst(parse(o.expression, out_syms).value, sig_syms, vals)
                     for o in config.outputs])
    d = ca.vertcat(*cut_syms.values()) if cut_syms else ca.SX(0, 1)
    vin = ca.vertcat(*[_subst(b.input, sig_syms, vals) for b in blocks if b.name in cut_syms]) \
        if cut_syms else ca.SX(0, 1)
    return x, names, xdot, y, d, vin, list(cut_syms)


def _check_equilibrium(config, f0, points):
    """Raise ConfigError if x = 0, u = 0 is not an equilibrium with zero outputs."""
    for label, th in points:
        xd, y0 = (np.array(v).ravel() for v in f0(th))
        if np.any(np.abs(xd) > _EQ_TOL) or not np.all(np.isfinite(xd)):
            raise ConfigError(
                f"{config.source}: field 'mechanics': the upright state x = 0 with zero input is "
                f"not an equilibrium at {label} theta (x' = {xd[np.argmax(np.abs(xd))]:.3g} in "
                "one state); the linear model is taken about an equilibrium -- check the "
                "potential energy and the forces (e.g. a constant offset)")
        if np.any(np.abs(y0) > _EQ_TOL) or not np.all(np.isfinite(y0)):
            i = int(np.argmax(np.abs(y0)))
            raise ConfigError(
                f"{config.source}: field 'outputs.{config.outputs[i].name}': the output is "
                f"{y0[i]:.3g} at the upright equilibrium; outputs must be 0 there")


def build_model(config: ModelConfig) -> ClosedLoopModel:
    """Derive the mechanics, build the loop blocks and wire the closed loop symbolically.

    Raises
    ------
    ConfigError
        If the blocks form an algebraic loop, a delay's input depends on a
        delayed signal directly, or x = 0 is not an equilibrium.
    """
    theta, par = parameter_symbols(config)
    mech = derive_mechanics(config, par)
    signals = [*mech.coordinates, *mech.velocities, config.input_name,
               *(b.output for b in config.blocks)]
    sig_syms = {s: ca.SX.sym(s) for s in signals}
    symbols = {**par, **sig_syms}
    blocks = [siso_block(spec, symbols) for spec in config.blocks]
    u, w = ca.SX.sym("u"), ca.SX.sym("w")

    x, names, xdot, y, _, _, _ = _assemble(config, mech, blocks, sig_syms, par, u, w,
                                           cut=False)
    args = [x, u, w, theta]
    f = ca.Function("f", args, [xdot], ["x", "u", "w", "theta"], ["xdot"])
    h = ca.Function("h", args, [y], ["x", "u", "w", "theta"], ["y"])
    zero = ca.vertcat(ca.DM.zeros(x.numel()), 0, 0)
    xuw = ca.vertcat(x, u, w)

    def at0(e):
        return ca.substitute(e, xuw, zero)

    A, B, Bw = at0(ca.jacobian(xdot, x)), at0(ca.jacobian(xdot, u)), at0(ca.jacobian(xdot, w))
    C, D, Dw = at0(ca.jacobian(y, x)), at0(ca.jacobian(y, u)), at0(ca.jacobian(y, w))
    ss = ca.Function("closed_loop", [theta], [ca.densify(m) for m in (A, B, C, D)],
                     ["theta"], ["A", "B", "C", "D"])
    f0 = ca.Function("equilibrium", [theta], [at0(xdot), at0(y)])
    rng = np.random.default_rng(0)
    lo, hi = config.lower, config.upper
    pts = [("nominal", config.nominal), ("lower-box", lo), ("upper-box", hi)]
    pts += [("a random", lo + (hi - lo) * rng.random(lo.size)) for _ in range(3)]
    _check_equilibrium(config, f0, pts)

    xc, cnames, xcdot, yc, d, vin, dnames = _assemble(config, mech, blocks, sig_syms,
                                                      par, u, w, cut=True)
    if d.numel() and _depends(vin, d):
        raise ConfigError(f"{config.source}: field 'loop': the input of a delay block "
                          "depends directly on a delayed signal; put a lag or a state "
                          "between them")
    cargs = [xc, u, w, d, theta]
    cnm = ["x", "u", "w", "d", "theta"]
    taus = [parse(b.fields["time"], par).value for b in config.blocks if b.type == "delay"]
    tau = ca.vertcat(*taus) if taus else ca.SX(0, 1)
    cut = DelayCut(ca.Function("f_cut", cargs, [xcdot], cnm, ["xdot"]),
                   ca.Function("v_cut", cargs, [vin], cnm, ["v"]),
                   ca.Function("y_cut", cargs, [yc], cnm, ["y"]),
                   ca.Function("tau", [theta], [tau], ["theta"], ["tau"]), cnames, dnames)
    measured = tuple(o.name for o in config.outputs if o.measured)
    return ClosedLoopModel(config, mech, theta, x, u, w, names, tuple(config.output_names),
                           measured, xdot, y, f, h, A, B, C, D, Bw, Dw, ss, blocks, cut)
