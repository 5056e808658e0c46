"""Model files (models/*.yaml): a balance model described completely as data.

A model file gives the generalized coordinates, the parameters (fixed or
estimable), the kinetic and potential energy and the generalized forces as
expressions, the feedback loop as blocks wired by signal name, and the
outputs.  :func:`load_model` validates it -- every expression is parsed
(:mod:`oed.model.expressions`) against the names the file defines -- and returns a
:class:`ModelConfig`; :func:`oed.model.closed_loop.build_model` turns that into the
symbolic nonlinear closed loop.  The fields are documented in README
("Model files").

Names
-----
* parameters: fixed (``value``) or estimable (``nominal``, ``lower``,
  ``upper``); the box of an estimable parameter must not contain 0 (the
  estimator works in log coordinates);
* coordinates ``q`` and their velocities, named ``d`` + coordinate
  (``a1`` -> ``da1``);
* the input (the designed signal, e.g. the robot torque ``u``);
* signals: the output of every loop block;
* mechanics definitions: named helper expressions usable in the forces.

Every name is defined once; an unknown name in an expression, a block
input that nothing produces, a disallowed construct or a parse failure is a
:class:`~oed.reader.ConfigError` naming the file, the field and the token.
"""
from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import casadi as ca
import numpy as np

from oed.model.blocks import BLOCK_TYPES
from oed.model.expressions import ExpressionError, parse
from oed.model.population import POPULATION, Population, read_population
from oed.reader import OPTIONAL, ConfigError, Field, Reader, Section, read_yaml

__all__ = ["ParamSpec", "OutputSpec", "BlockSpec", "ModelConfig", "load_model", "BLOCK_FIELDS",
           "MAX_PADE_ORDER", "MODEL"]

log = logging.getLogger(__name__)

#: Orders above 8 make the Gramians of the balanced Pade realization numerically singular.
MAX_PADE_ORDER = 8
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_RESERVED = {"sin", "cos", "tan", "exp", "log", "sqrt", "tanh", "t"}

@dataclass(frozen=True)
class ParamSpec:
    """One estimable parameter: nominal value, box and unit."""

    name: str
    nominal: float
    lower: float
    upper: float
    unit: str


@dataclass(frozen=True)
class OutputSpec:
    """One model output ``y = expression(signals, parameters)``.

    ``measured``: recorded in a trial (gets sensor noise ``noise``, its std in
    ``unit``); ``stops``: a mechanical limit of the rig on |y| (the virtual
    subject flags trials that pass it).
    """

    name: str
    expression: str
    unit: str
    measured: bool = False
    noise: float | None = None
    stops: float | None = None


@dataclass(frozen=True)
class BlockSpec:
    """One loop block: its type, the signal it outputs and its fields (strings/ints)."""

    name: str
    type: str
    output: str
    fields: dict
    where: str = ""


@dataclass(frozen=True)
class ModelConfig:
    """A validated model file.

    Attributes
    ----------
    params : tuple of ParamSpec
        The estimable parameters theta, in file order (or the study's order
        after :meth:`restrict`).
    fixed : dict
        Fixed parameters, name -> value (SI units).
    all_units : dict
        Unit of every parameter, fixed and estimable.
    coordinates : tuple of (name, unit)
    input_name, input_unit : the designed input signal
    kinetic, potential : str expressions
    definitions : tuple of (name, expression)
    forces : tuple of (coordinate, expression)
    blocks : tuple of BlockSpec
    outputs : tuple of OutputSpec
    motor_noise_signal : str or None
        The signal human motor noise is added to (None: the model has none).
    """

    name: str
    params: tuple
    fixed: dict
    all_units: dict
    coordinates: tuple
    input_name: str
    input_unit: str
    kinetic: str
    potential: str
    definitions: tuple
    forces: tuple
    blocks: tuple
    outputs: tuple
    motor_noise_signal: str | None = None
    #: the unit of the motor-noise signal (``motor_noise.unit``), or None
    motor_noise_unit: str | None = None
    description: str = ""
    source: str = "<memory>"
    estimable: tuple = field(default=())
    #: the values a study holds (its ``held``: {name: value}) and that study file
    held: dict = field(default_factory=dict)
    held_source: str = ""
    #: the model's population of subjects (``population:``), over every estimable
    #: parameter of the file (:attr:`estimable`); None: the model has none
    population: Population | None = None

    # ------------------------------------------------------------------ parameters
    @property
    def names(self) -> list[str]:
        return [p.name for p in self.params]

    @property
    def nominal(self) -> np.ndarray:
        return np.array([p.nominal for p in self.params], dtype=float)

    @property
    def lower(self) -> np.ndarray:
        return np.array([p.lower for p in self.params], dtype=float)

    @property
    def upper(self) -> np.ndarray:
        return np.array([p.upper for p in self.params], dtype=float)

    @property
    def units(self) -> list[str]:
        """Units of the estimable parameters (theta's order)."""
        return [p.unit for p in self.params]

    @property
    def velocities(self) -> list[str]:
        return ["d" + q for q, _ in self.coordinates]

    @property
    def output_names(self) -> list[str]:
        return [o.name for o in self.outputs]

    @property
    def measured(self) -> list[str]:
        return [o.name for o in self.outputs if o.measured]

    @property
    def stops(self) -> dict:
        """The outputs with mechanical stops: {name: limit}, in model order."""
        return {o.name: o.stops for o in self.outputs if o.stops is not None}

    def output(self, name: str) -> OutputSpec:
        for o in self.outputs:
            if o.name == name:
                return o
        raise KeyError(name)

    def check_theta(self, theta, where: str = "theta") -> np.ndarray:
        """Return theta as a float array, or raise ConfigError if outside the box."""
        theta = np.asarray(theta, dtype=float).reshape(-1)
        if theta.shape != (len(self.params),):
            raise ConfigError(f"{where}: expected {len(self.params)} parameters {self.names}, "
                              f"got {theta.size}")
        for p, v in zip(self.params, theta):
            if not (np.isfinite(v) and p.lower <= v <= p.upper):
                raise ConfigError(
                    f"{where}: field '{p.name}': value {v:g} is outside the allowed range "
                    f"[{p.lower:g}, {p.upper:g}] {p.unit}")
        return theta

    def restrict(self, estimate, held=None, where: str = "estimate",
                 held_source: str = "") -> "ModelConfig":
        """The same model with only ``estimate`` estimable; the others are fixed.

        Parameters
        ----------
        estimate : sequence of str
            Names of estimable parameters to keep estimable, in the order
            theta will have.
        held : dict, optional
            Values for estimable parameters that are not estimated (default:
            their nominal values); each must lie in its box.
        where : str
            Prefix of error messages (the study file and field).
        held_source : str
            The file ``held`` comes from (named when the held values make the loop
            unstable).
        """
        held = dict(held or {})
        known = {p.name: p for p in self.params}
        for n in estimate:
            if n not in known:
                hint = " (it is a fixed parameter of the model)" if n in self.fixed else ""
                raise ConfigError(f"{where}: parameter {n!r} is not an estimable parameter of "
                                  f"model {self.name!r} ({self.source}){hint}; estimable: "
                                  f"{self.names}")
        for n, v in held.items():
            if n not in known:
                raise ConfigError(f"{where}: cannot hold {n!r}: not an estimable parameter of "
                                  f"model {self.name!r}; estimable: {self.names}")
            if n in estimate:
                raise ConfigError(f"{where}: {n!r} is both estimated and held at a value")
            p = known[n]
            if not (p.lower <= v <= p.upper):
                raise ConfigError(f"{where}: held value {n} = {v:g} is outside the box "
                                  f"[{p.lower:g}, {p.upper:g}] {p.unit}")
        fixed = dict(self.fixed)
        for p in self.params:
            if p.name not in estimate:
                fixed[p.name] = float(held.get(p.name, p.nominal))
        return replace(self, params=tuple(known[n] for n in estimate), fixed=fixed,
                       estimable=self.estimable or tuple(self.params),
                       held={**self.held, **{n: float(v) for n, v in held.items()}},
                       held_source=held_source or self.held_source)


# --------------------------------------------------------------------------- loading
def _check_name(r: Reader, name: str, key: str, taken: dict, what: str):
    if not _NAME.match(name) or name in _RESERVED:
        r.fail(f"{name!r} is not a valid name (letters, digits, _; not a function name)", key)
    if name in taken:
        r.fail(f"name {name!r} is already defined as {taken[name]}", key)
    taken[name] = what


def _expr(r: Reader, key, symbols, default=..., used: set | None = None):
    """Parse one expression field against ``symbols``; ConfigError names file and field.
    The names it uses are added to ``used``."""
    text = r.raw(key, default)
    try:
        parsed = parse(text, symbols)
    except ExpressionError as exc:
        r.fail(str(exc), key)
    if used is not None:
        used.update(parsed.names)
    return parsed


def _box_values(par_syms: dict, fixed: dict, params) -> list:
    """``(label, f)`` for the nominal values and the box's two corners (every estimable
    parameter at its lower, then at its upper bound), ``f(expr) -> float``: a parameter
    expression evaluated there (the fixed parameters at their values)."""
    syms = ca.vertcat(*[par_syms[n] for n in [*fixed, *(p.name for p in params)]])
    out = []
    for label, est in (("nominal", [p.nominal for p in params]),
                       ("lower-box", [p.lower for p in params]),
                       ("upper-box", [p.upper for p in params])):
        vals = [*fixed.values(), *est]
        out.append((label, lambda e, v=vals: float(ca.Function("v", [syms], [e])(v))))
    return out


def _check_positive(b: Reader, fname: str, value, corners: list, what: str) -> None:
    """A block's time (``what``) must be > 0 at the nominal values and the box's corners."""
    for label, at in corners:
        v = at(value)
        if not v > 0:
            where = "" if ca.SX(value).is_constant() else f" at the {label} parameters"
            b.fail(f"the {what} must be > 0 s; its value{where} is {v:g}"
                   + ("" if ca.SX(value).is_constant() else
                      " (it is checked at the nominal values and at the corners of the box)"),
                   fname)


def _check_mass(m: Reader, T, dq, state_syms, coords, par_syms, fixed, params):
    """The mass matrix d2T/dq'^2 at q = 0 must be positive definite (at the nominal
    values and at both corners lower/upper of the box): otherwise the energy is not a
    kinetic energy (a negative mass, a missing velocity) and q'' is undefined."""
    q = ca.vertcat(*[state_syms[c] for c, _ in coords])
    M0 = ca.substitute(ca.hessian(T, dq)[0], q, ca.DM.zeros(q.numel()))
    if ca.depends_on(M0, dq):
        m.fail("the kinetic energy is not quadratic in the velocities", "kinetic")
    syms = ca.vertcat(*[par_syms[n] for n in [*fixed, *(p.name for p in params)]])
    f = ca.Function("mass0", [syms], [M0])
    for label, est in (("nominal", [p.nominal for p in params]),
                       ("lower-box", [p.lower for p in params]),
                       ("upper-box", [p.upper for p in params])):
        M = np.array(f([*fixed.values(), *est]))
        w = np.linalg.eigvalsh(0.5 * (M + M.T)) if np.all(np.isfinite(M)) else [np.nan]
        if not np.min(w) > 0:
            m.fail(f"the mass matrix d2T/dq'^2 at q = 0 is not positive definite at the "
                   f"{label} parameters (smallest eigenvalue {np.min(w):.3g}): check the "
                   "kinetic energy and the masses and inertias", "kinetic")


#: Block fields that must be a positive time: (type, field) -> what it is.
POSITIVE_TIMES = {("delay", "time"): "delay time", ("lag", "time_constant"): "time constant"}

#: Fields of each loop block type: field -> (what, required).  ``signal`` fields are
#: expressions over signals and parameters; ``param`` fields over parameters only;
#: ``gains`` maps signal names to parameter expressions; ``int`` is an integer.
BLOCK_FIELDS = {
    "static": {"expression": ("signal", True)},
    "gain": {"gains": ("gains", True)},
    "spring_damper": {"input": ("signal", True), "angle": ("name", True), "rate": ("name", False),
                      "stiffness": ("param", True), "damping": ("param", True)},
    "delay": {"input": ("signal", True), "time": ("param", True), "pade_order": ("int", False)},
    "lag": {"input": ("signal", True), "time_constant": ("param", True), "gain": ("param", False)},
}

_EXPRESSION = {"signal": "an expression over signals and parameters",
               "param": "an expression over parameters"}


def _block_field(fname: str, what: str, required: bool) -> Field:
    """The declaration of one block field of :data:`BLOCK_FIELDS`."""
    default = ... if required else OPTIONAL
    if what in _EXPRESSION:
        return Field(fname, "expression", fname.replace("_", " "), doc=_EXPRESSION[what],
                     default=default)
    if what == "name":
        return Field(fname, "string", fname, doc="a signal name", default=default)
    if what == "int":
        return Field(fname, "integer", "order of the Pade approximation", default=default,
                     doc="default 5", lo=1, hi=MAX_PADE_ORDER)
    return Field(fname, "map", "gains", doc="{signal: gain, an expression over parameters}",
                 default=default, of=Field("gain", "expression", "gain"))


def _text(name, title, default="", doc=""):
    return Field(name, "string", title, doc=doc, default=default)


_BLOCK = Section("block", "one loop block", (
    _text("name", "name of the block", OPTIONAL, "default: its output signal"),
    Field("type", "choice", "block type", doc="; ".join(
        f"{t}: {BLOCK_TYPES.summary(t)}" for t in BLOCK_TYPES), choices=tuple(BLOCK_TYPES)),
    Field("output", "string", "the signal the block outputs"),
    _text("description", "description"),
), tag="type", tagged={t: tuple(_block_field(f, *spec) for f, spec in BLOCK_FIELDS[t].items())
                       for t in BLOCK_TYPES})

#: Every field of a model file: what :func:`load_model` reads and the JSON Schema shows
MODEL = Section("model", "oed model file", (
    _text("name", "name of the model", OPTIONAL, "default: the file's name"),
    _text("description", "description"),
    Section("input", "the designed input", (
        _text("name", "its signal name", ...),
        _text("unit", "its unit"),
        _text("description", "description"),
    )),
    Field("coordinates", "map", "generalized coordinates", doc="{name: {unit, description}}; "
          "the velocity of q is named dq", of=Section("coordinate", "a coordinate", (
              _text("unit", "its unit", "rad"),
              _text("description", "description"),
          ))),
    Field("parameters", "map", "parameters", doc="{name: fixed (value) or estimable (nominal, "
          "lower, upper)}", of=Field("parameter", "any_of", "a parameter", variants=(
              Section("fixed", "a fixed parameter", (
                  Field("value", "number", "its value"),
                  _text("unit", "its unit"),
                  _text("description", "description"),
              )),
              Section("estimable", "an estimable parameter (its box must not contain 0)", (
                  Field("nominal", "number", "nominal value (in the box)"),
                  Field("lower", "number", "lower bound of the box"),
                  Field("upper", "number", "upper bound of the box"),
                  _text("unit", "its unit"),
                  _text("description", "description"),
              ))))),
    Section("mechanics", "the mechanics, as expressions", (
        Field("kinetic", "expression", "kinetic energy", doc="over coordinates, velocities "
              "and parameters"),
        Field("potential", "expression", "potential energy", doc="over coordinates and "
              "parameters"),
        Field("definitions", "map", "helper definitions", doc="{name: expression}, usable "
              "in the forces", default={}, of=Field("definition", "expression", "definition")),
        Field("forces", "map", "generalized forces", doc="{coordinate: expression} for every "
              "coordinate", of=Field("force", "expression", "generalized force")),
    )),
    Field("loop", "list", "the feedback loop", doc="blocks wired by signal name",
          of=_BLOCK),
    Field("outputs", "map", "outputs", doc="{name: {expression, measured, noise, stops, "
          "unit}}", of=Section("output", "an output", (
              Field("expression", "expression", "y as an expression over signals and "
                    "parameters", doc="default: the signal of the output's name",
                    default=OPTIONAL),
              Field("measured", "boolean", "recorded in a trial", default=False),
              Field("noise", "number", "sensor noise std of a measured output",
                    "the output's unit", default=OPTIONAL, lo=0.0, lo_open=True),
              Field("stops", "number", "mechanical limit of the rig on |y|",
                    "the output's unit", default=OPTIONAL, lo=0.0, lo_open=True),
              _text("unit", "its unit"),
              _text("description", "description"),
          ))),
    Section("motor_noise", "human motor noise", (
        _text("signal", "the block output it is added to", OPTIONAL),
        _text("unit", "its unit"),
        _text("description", "description"),
    ), default={}),
    POPULATION,
))


def load_model(path) -> ModelConfig:
    """Load and validate a model YAML file (see models/seated_balance.yaml, README and
    :data:`MODEL`)."""
    path = Path(path)
    r = Reader(read_yaml(path), str(path), spec=MODEL)
    r.only()
    name = r.string("name", default=path.stem)
    description = r.string("description")
    taken: dict[str, str] = {}
    params, fixed, units = _parameters(r, taken)
    coords = _coordinates(r, taken)
    input_name, input_unit = _input(r, taken)

    # loop blocks: their output signals first, so that any expression may use any signal
    blocks_r = r.sequence("loop")
    outs = []
    for b in blocks_r:
        out = b.string("output")
        _check_name(b, out, "output", taken, f"the output of block {b.path}")
        outs.append(out)

    # symbols for the checks
    par_syms = {n: ca.SX.sym(n) for n in [*fixed, *(p.name for p in params)]}
    state_syms = {n: ca.SX.sym(n) for q, _ in coords for n in (q, "d" + q)}
    signal_syms = {**state_syms, input_name: ca.SX.sym(input_name),
                   **{o: ca.SX.sym(o) for o in outs}}

    used: set[str] = set()
    defs, forces = _mechanics(r, taken, coords, par_syms, state_syms, signal_syms, fixed, params,
                              used)
    corners = _box_values(par_syms, fixed, params)
    blocks = [_block(b, out, par_syms, signal_syms, corners, used)
              for b, out in zip(blocks_r, outs)]
    outputs = _outputs(r, {**par_syms, **signal_syms}, used)
    motor, motor_unit = _motor_noise(r.sub("motor_noise"), outs)
    _check_used(r, params, fixed, used)
    population = (read_population(r.sub("population"), [p.name for p in params],
                                  [p.nominal for p in params], fixed, taken)
                  if r.has("population") else None)
    r.done()
    return ModelConfig(name=name, params=tuple(params), fixed=fixed, all_units=units,
                       coordinates=tuple(coords), input_name=input_name, input_unit=input_unit,
                       kinetic=str(r.data["mechanics"]["kinetic"]),
                       potential=str(r.data["mechanics"]["potential"]),
                       definitions=tuple(defs), forces=tuple(forces), blocks=tuple(blocks),
                       outputs=tuple(outputs), motor_noise_signal=motor,
                       motor_noise_unit=motor_unit, description=description,
                       source=str(path), estimable=tuple(params), population=population)


def _check_used(r: Reader, params, fixed: dict, used: set) -> None:
    """Every estimable parameter appears in some expression (else it changes no output and
    cannot be estimated: a ConfigError); an unused fixed parameter is logged."""
    pr = r.sub("parameters")
    for p in params:
        if p.name not in used:
            pr.fail(f"estimable parameter {p.name!r} appears in no expression (mechanics, loop "
                    "or outputs): it changes no output and cannot be estimated; use it, or "
                    "give it a value (a fixed parameter)", p.name)
    for n in fixed:
        if n not in used:
            log.warning("%s: field 'parameters.%s': the fixed parameter %r appears in no "
                        "expression (unused)", r.file, n, n)


def _parameters(r: Reader, taken: dict) -> tuple:
    """``parameters``: (estimable ParamSpecs, {fixed name: value}, {name: unit})."""
    params, fixed, units = [], {}, {}
    for pname, e in r.items("parameters"):
        _check_name(r.sub("parameters"), pname, pname, taken, "a parameter")
        e = e.variant("fixed" if e.has("value") else "estimable")
        unit = e.string("unit")
        units[pname] = unit
        e.string("description")
        if e.has("value"):
            fixed[pname] = e.number("value")
            e.done()
            continue
        lower = e.number("lower")
        upper = e.number("upper")
        if not lower < upper:
            e.fail(f"lower ({lower:g}) must be < upper ({upper:g})", "lower")
        if lower <= 0 <= upper:
            e.fail(f"the box [{lower:g}, {upper:g}] contains 0; an estimable parameter keeps "
                   "one sign (the estimator works in log coordinates)", "lower")
        nominal = e.number("nominal", lo=lower, hi=upper)
        e.done()
        params.append(ParamSpec(pname, nominal, lower, upper, unit))
    if not params:
        r.fail("the model has no estimable parameter (give one nominal, lower, upper)",
               "parameters")
    return params, fixed, units


def _coordinates(r: Reader, taken: dict) -> list:
    """``coordinates``: [(name, unit)]; their velocities ``d`` + name are taken too."""
    coords = []
    for cname, e in r.items("coordinates"):
        _check_name(r.sub("coordinates"), cname, cname, taken, "a coordinate")
        coords.append((cname, e.string("unit")))
        e.string("description")
        e.done()
    if not coords:
        r.fail("at least one generalized coordinate is needed", "coordinates")
    for cname, _ in coords:
        _check_name(r.sub("coordinates"), "d" + cname, cname, taken,
                    f"the velocity of {cname}")
    return coords


def _input(r: Reader, taken: dict) -> tuple:
    """``input``: (its signal name, its unit)."""
    inp = r.sub("input")
    input_name = inp.string("name")
    _check_name(inp, input_name, "name", taken, "the input")
    input_unit = inp.string("unit")
    inp.string("description")
    inp.done()
    return input_name, input_unit


def _mechanics(r: Reader, taken, coords, par_syms, state_syms, signal_syms, fixed,
               params, used: set) -> tuple:
    """``mechanics``: the energies (parsed, the mass matrix checked), the definitions
    [(name, text)] and the forces [(coordinate, text)]."""
    m = r.sub("mechanics")
    energy_syms = {**par_syms, **state_syms}
    kin = _expr(m, "kinetic", energy_syms, used=used)
    _expr(m, "potential", energy_syms, used=used)
    dq = ca.vertcat(*[state_syms["d" + q] for q, _ in coords])
    _check_mass(m, kin.value, dq, state_syms, coords, par_syms, fixed, params)
    defs, def_syms = [], {}
    for dname, text in m.mapping("definitions").items():
        _check_name(m.sub("definitions"), dname, dname, taken, "a definition")
        dr = Reader({dname: text}, r.file, "mechanics.definitions")
        _expr(dr, dname, {**par_syms, **signal_syms, **def_syms}, used=used)
        def_syms[dname] = ca.SX.sym(dname)
        defs.append((dname, str(text)))
    forces_raw = m.mapping("forces")
    fr = Reader(forces_raw, r.file, "mechanics.forces")
    forces = []
    for q, _ in coords:
        _expr(fr, q, {**par_syms, **signal_syms, **def_syms}, used=used)
        forces.append((q, str(forces_raw[q])))
    fr.done()
    m.done()
    return defs, forces


def _block(b: Reader, out: str, par_syms: dict, signal_syms: dict, corners: list,
           used: set) -> BlockSpec:
    """One ``loop`` block: its type (:data:`oed.model.blocks.BLOCK_TYPES`) and the fields
    :data:`BLOCK_FIELDS` gives that type; a time of :data:`POSITIVE_TIMES` must be > 0
    at the nominal values and the box's corners (``corners``: :func:`_box_values`)."""
    bname = b.string("name", default=out)
    btype = b.choice("type")
    vals = {}
    for fname, (what, required) in BLOCK_FIELDS[btype].items():
        if not required and not b.has(fname):
            continue
        if what == "signal":
            _expr(b, fname, {**par_syms, **signal_syms}, used=used)
            vals[fname] = str(b.raw(fname))
        elif what == "param":
            value = _expr(b, fname, par_syms, used=used).value
            if (btype, fname) in POSITIVE_TIMES:
                _check_positive(b, fname, value, corners, POSITIVE_TIMES[btype, fname])
            vals[fname] = str(b.raw(fname))
        elif what == "int":
            vals[fname] = b.integer(fname)
        elif what == "name":
            n = b.string(fname)
            if n not in signal_syms:
                b.fail(f"unknown signal {n!r}; signals: {sorted(signal_syms)}", fname)
            vals[fname] = n
        elif what == "gains":
            g = b.mapping(fname)
            if not g:
                b.fail("needs at least one signal: gain", fname)
            gr = Reader(g, b.file, f"{b.path}.{fname}")
            for s in g:
                if s not in signal_syms:
                    gr.fail(f"unknown signal {s!r}; signals: {sorted(signal_syms)}", s)
                _expr(gr, s, par_syms, used=used)
                used.add(s)
            vals[fname] = {s: str(v) for s, v in g.items()}
    if btype == "spring_damper" and "rate" not in vals:
        rate = "d" + vals["angle"]
        if rate not in signal_syms:
            b.fail(f"no signal {rate!r}: give the rate signal of {vals['angle']!r}", "rate")
        vals["rate"] = rate
    b.string("description")
    b.done()
    return BlockSpec(bname, btype, out, vals, b.path)


def _outputs(r: Reader, out_syms: dict, used: set) -> list:
    """``outputs``: [OutputSpec], at least one measured."""
    outputs = []
    for oname, e in r.items("outputs"):
        if not _NAME.match(oname):
            r.sub("outputs").fail(f"{oname!r} is not a valid name", oname)
        _expr(e, "expression", out_syms, default=oname, used=used)
        measured = e.boolean("measured")
        noise = e.number("noise") if e.has("noise") else None
        if noise is not None and not measured:
            e.fail("only a measured output has sensor noise", "noise")
        stops = e.number("stops") if e.has("stops") else None
        outputs.append(OutputSpec(oname, str(e.raw("expression", default=oname)),
                                  e.string("unit"), measured, noise, stops))
        e.string("description")
        e.done()
    if not any(o.measured for o in outputs):
        r.fail("no output is measured (set measured: true on at least one)", "outputs")
    return outputs


def _motor_noise(mn: Reader, outs: list) -> tuple:
    """``motor_noise``: (the block output motor noise enters, or None; its unit or None)."""
    motor = None
    if mn.has("signal"):
        motor = mn.string("signal")
        if motor not in outs:
            mn.fail(f"unknown signal {motor!r}; motor noise enters a block's output, one of "
                    f"{outs}", "signal")
    unit = mn.string("unit") if mn.has("unit") else None
    mn.string("description")
    mn.done()
    return motor, unit
