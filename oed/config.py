"""Validated configuration: model files (models/*.yaml) and study files (studies/*.yaml).

Every value read from YAML passes through :class:`_Reader`, which knows the file
and the dotted field path, so that a missing, misspelt or out-of-range field is a
:class:`ConfigError` naming the file, the field and the allowed range.  Nothing is
clipped or defaulted silently except the documented defaults below.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

__all__ = [
    "ConfigError",
    "ParamSpec",
    "ModelConfig",
    "StudyConfig",
    "load_model",
    "load_study",
    "load_theta",
    "PARAMETER_ORDER",
    "FIXED_NAMES",
]

#: The estimated parameters, in the spec's (the paper's Table 1) order.
PARAMETER_ORDER = ("K1", "K2", "K3", "K4", "J1", "J2", "l1", "l12", "l2", "tau", "T_w")
#: The fixed parameters of the seated-balance model.
FIXED_NAMES = ("g", "M1", "M2", "k_h", "c_h", "k_r", "c_r")
#: Output groups of the closed loop.
OUTPUT_NAMES = ("a1", "a2", "delta", "u_h")


class ConfigError(ValueError):
    """A configuration or data file is invalid; the message names file and field."""


class _Reader:
    """Typed access to a YAML mapping that reports ``file: field: problem``."""

    def __init__(self, data: Any, file: str, path: str = ""):
        self.file = file
        self.path = path
        if not isinstance(data, dict):
            self.fail(f"expected a mapping, got {type(data).__name__}")
        self.data = data
        self._used: set[str] = set()

    def _name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def fail(self, msg: str, key: str | None = None):
        where = self._name(key) if key is not None else (self.path or "<top level>")
        raise ConfigError(f"{self.file}: field '{where}': {msg}")

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...):
        self._used.add(key)
        if key not in self.data:
            if default is ...:
                self.fail("is missing (required)", key)
            return default
        return self.data[key]

    def sub(self, key: str, default: Any = ...) -> "_Reader":
        val = self.raw(key, default)
        return _Reader({} if val is None else val, self.file, self._name(key))

    def number(self, key, default=..., lo=-math.inf, hi=math.inf, lo_open=False, hi_open=False):
        val = self.raw(key, default)
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            self.fail(f"expected a number, got {val!r}", key)
        val = float(val)
        rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        bad = (not math.isfinite(val) or val < lo or val > hi
               or (lo_open and val == lo) or (hi_open and val == hi))
        if bad:
            self.fail(f"value {val:g} is outside the allowed range {rng}", key)
        return val

    def integer(self, key, default=..., lo=-(2**63), hi=2**63):
        val = self.raw(key, default)
        if isinstance(val, bool) or not isinstance(val, int):
            self.fail(f"expected an integer, got {val!r}", key)
        if val < lo or val > hi:
            self.fail(f"value {val} is outside the allowed range [{lo}, {hi}]", key)
        return int(val)

    def choice(self, key, options, default=...):
        val = self.raw(key, default)
        if val not in options:
            self.fail(f"value {val!r} is not one of {sorted(options)}", key)
        return val

    def string(self, key, default=...):
        val = self.raw(key, default)
        if not isinstance(val, str):
            self.fail(f"expected a string, got {val!r}", key)
        return val

    def boolean(self, key, default=...):
        val = self.raw(key, default)
        if not isinstance(val, bool):
            self.fail(f"expected true or false, got {val!r}", key)
        return val

    def done(self, allowed_extra: tuple[str, ...] = ()):
        """Reject unknown (e.g. misspelt) keys."""
        extra = set(self.data) - self._used - set(allowed_extra)
        if extra:
            key = sorted(extra)[0]
            known = sorted(self._used | set(allowed_extra))
            self.fail(f"unknown field (misspelt?); known fields here: {known}", key)


def _read_yaml(path: Path) -> Any:
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read file: {exc}") from exc
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: invalid YAML: {exc}") from exc


# --------------------------------------------------------------------------- model
@dataclass(frozen=True)
class ParamSpec:
    """One estimated parameter: nominal value, box and unit."""

    name: str
    nominal: float
    lower: float
    upper: float
    unit: str


@dataclass(frozen=True)
class ModelConfig:
    """The validated model file.

    Attributes
    ----------
    fixed : dict
        Fixed parameters (SI units), keys :data:`FIXED_NAMES`.
    params : tuple of ParamSpec
        Estimated parameters in :data:`PARAMETER_ORDER`.
    pade_order : int
        Order of the Pade approximant of the sensory delay.
    """

    name: str
    fixed: dict
    params: tuple
    pade_order: int = 5
    source: str = "<memory>"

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
        return [p.unit for p in self.params]

    def check_theta(self, theta, where: str = "theta") -> np.ndarray:
        """Return theta as a float array, or raise ConfigError if outside the box."""
        theta = np.asarray(theta, dtype=float).reshape(-1)
        if theta.shape != (len(self.params),):
            raise ConfigError(f"{where}: expected {len(self.params)} parameters, got {theta.size}")
        for p, v in zip(self.params, theta):
            if not (np.isfinite(v) and p.lower <= v <= p.upper):
                raise ConfigError(
                    f"{where}: field '{p.name}': value {v:g} is outside the allowed range "
                    f"[{p.lower:g}, {p.upper:g}] {p.unit}")
        return theta


def load_model(path) -> ModelConfig:
    """Load and validate a model YAML file (see models/seated_balance.yaml)."""
    path = Path(path)
    r = _Reader(_read_yaml(path), str(path))
    name = r.string("name", default=path.stem)
    fx = r.sub("fixed")
    fixed = {}
    for key in FIXED_NAMES:
        entry = fx.sub(key)
        lo = 0.0
        fixed[key] = entry.number("value", lo=lo, lo_open=key not in ("k_h", "c_h", "k_r", "c_r"))
        entry.string("unit", default="")
        entry.done()
    fx.done()
    pr = r.sub("parameters")
    order = list(pr.data.keys())
    missing = [n for n in PARAMETER_ORDER if n not in pr.data]
    if missing:
        pr.fail("is missing (required)", missing[0])
    if order != list(PARAMETER_ORDER):
        unknown = [n for n in order if n not in PARAMETER_ORDER]
        if unknown:
            pr.fail(f"unknown parameter (misspelt?); allowed: {list(PARAMETER_ORDER)}", unknown[0])
        pr.fail(f"parameters must be listed in the order {list(PARAMETER_ORDER)}")
    params = []
    for key in PARAMETER_ORDER:
        e = pr.sub(key)
        lower = e.number("lower")
        upper = e.number("upper")
        if not lower < upper:
            e.fail(f"lower ({lower:g}) must be < upper ({upper:g})", "lower")
        if key.startswith("K"):
            if upper >= 0:
                e.fail(f"gains are negative (u_h = K z); upper {upper:g} must be < 0", "upper")
        elif lower <= 0:
            e.fail(f"value {lower:g} is outside the allowed range (0, inf) for a physical quantity", "lower")
        nominal = e.number("nominal", lo=lower, hi=upper)
        unit = e.string("unit", default="")
        e.done()
        params.append(ParamSpec(key, nominal, lower, upper, unit))
    pr.done(allowed_extra=tuple(PARAMETER_ORDER))
    lp = r.sub("loop", default={})
    # orders above 8 make the Gramians of the balanced realization numerically singular
    pade_order = lp.integer("pade_order", default=5, lo=1, hi=8)
    lp.done()
    r.done()
    return ModelConfig(name=name, fixed=fixed, params=tuple(params), pade_order=pade_order,
                       source=str(path))


def load_theta(spec, model: ModelConfig) -> np.ndarray:
    """Parse a ``--theta`` argument: ``nominal`` or a JSON file ``{name: value}``.

    The JSON may also hold ``{"theta": {name: value}}`` (the layout of
    prelim/theta_hat.json). Every parameter must be given and inside the box.
    """
    import json

    if spec is None or spec == "nominal":
        return model.nominal.copy()
    path = Path(spec)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read parameter JSON: {exc}") from exc
    if isinstance(data, dict) and isinstance(data.get("theta"), dict):
        data = data["theta"]
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a JSON object mapping parameter names to values")
    unknown = sorted(set(data) - set(model.names))
    if unknown:
        raise ConfigError(f"{path}: field '{unknown[0]}': unknown parameter; allowed: {model.names}")
    values = []
    for n in model.names:
        if n not in data:
            raise ConfigError(f"{path}: field '{n}': is missing (required)")
        v = data[n]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{path}: field '{n}': expected a number, got {v!r}")
        values.append(float(v))
    return model.check_theta(values, where=str(path))


# --------------------------------------------------------------------------- study
@dataclass(frozen=True)
class PRBSConfig:
    """Maximum-length PRBS: levels +-amplitude, clock period in samples, LFSR."""

    amplitude: float = 6.0
    clock_period: int = 5
    register_bits: int = 6
    seed: int = 1


@dataclass(frozen=True)
class DesignConfig:
    criterion: str = "T"
    solver: str = "dual"
    input_limit: float = 8.0
    output_limits: dict = field(default_factory=lambda: {"a1": 0.26, "a2": 0.26, "delta": 0.5, "u_h": 60.0})
    beta: float = 0.1
    gamma: float = 0.01
    max_lag: int = 150
    step_bound: float = 0.5
    stop_tolerance: float = 1e-3
    max_iterations: int = 200
    qcqp_baseline: bool = True
    # absent from a study file: the paper's algorithm (fixed bound, relative-change
    # stop), so older study files reproduce; the reference study opts in to the rest
    stop_rule: str = "relative_change"
    optimality_tolerance: float = 1e-6
    adaptive_step: bool = False
    max_step_bound: float = 4.0
    multistart: int = 1


#: QP backends of the successive QP (oed.design.subproblem.QP_BACKENDS)
DESIGN_SOLVERS = ["dual", "highs", "daqp", "qpoases", "osqp"]


@dataclass(frozen=True)
class TrialsConfig:
    prelim_trials: int = 10
    paper_trials: int = 10
    monte_carlo: int = 200
    seed: int = 2015
    motor_noise: float = 0.0
    multistarts: int = 3


@dataclass(frozen=True)
class StudyConfig:
    """The validated study file; ``model`` is the loaded :class:`ModelConfig`."""

    name: str
    model: ModelConfig
    N: int
    T: float
    sigma: float
    scaling: str
    prbs: PRBSConfig
    design: DesignConfig
    trials: TrialsConfig
    source: str = "<memory>"


def load_study(path) -> StudyConfig:
    """Load and validate a study YAML file (see studies/priess2015.yaml).

    The ``model`` field is a path relative to the study file (or absolute).
    """
    path = Path(path)
    r = _Reader(_read_yaml(path), str(path))
    name = r.string("name", default=path.stem)
    model_rel = r.string("model")
    model_path = (path.parent / model_rel) if not Path(model_rel).is_absolute() else Path(model_rel)
    if not model_path.exists():
        r.fail(f"model file {str(model_path)!r} does not exist", "model")
    model = load_model(model_path)

    ex = r.sub("experiment")
    N = ex.integer("N", lo=8, hi=20000)
    T = ex.number("T", lo=0.0, hi=10.0, lo_open=True)
    sigma = ex.number("sigma", lo=0.0, lo_open=True)
    x0 = ex.choice("x0", ["zero"], default="zero")
    del x0
    ex.done()

    info = r.sub("information", default={})
    scaling = info.choice("scaling", ["relative", "none"], default="relative")
    criterion = info.choice("criterion", ["T", "D", "A", "E"], default="T")
    info.done()

    b = r.sub("baseline")
    b.choice("type", ["prbs"], default="prbs")
    amplitude = b.number("amplitude", lo=0.0, lo_open=True)
    clock = b.integer("clock_period", lo=1, hi=N)
    bits = b.integer("register_bits", lo=2, hi=32)
    seed = b.integer("seed", lo=1, hi=2**bits - 1)
    b.done()
    prbs = PRBSConfig(amplitude, clock, bits, seed)

    d = r.sub("design", default={})
    solver = d.choice("solver", DESIGN_SOLVERS, default="dual")
    input_limit = d.number("input_limit", lo=0.0, lo_open=True)
    if input_limit < amplitude:
        b.fail(f"value {amplitude:g} is outside the allowed range (0, {input_limit:g}] "
               "(design.input_limit)", "amplitude")
    ol = d.sub("output_limits")
    limits = {k: ol.number(k, lo=0.0, lo_open=True) for k in OUTPUT_NAMES}
    ol.done()
    ac = d.sub("autocorrelation")
    beta = ac.number("beta", lo=0.0, hi=2.0, lo_open=True)
    gamma = ac.number("gamma", lo=0.0, hi=beta, lo_open=True, hi_open=True)
    max_lag = ac.integer("max_lag", default=N // 2, lo=1, hi=N - 1)
    ac.done()
    step = d.number("step_bound", lo=0.0, lo_open=True)
    stop = d.number("stop_tolerance", lo=0.0, hi=1.0, lo_open=True)
    maxit = d.integer("max_iterations", default=200, lo=1, hi=100000)
    qcqp = d.boolean("qcqp_baseline", default=True)
    stop_rule = d.choice("stop_rule", ["optimality", "relative_change"], default="relative_change")
    opt_tol = d.number("optimality_tolerance", default=1e-6, lo=0.0, hi=1.0, lo_open=True)
    adaptive = d.boolean("adaptive_step", default=False)
    max_step = d.number("max_step_bound", default=min(max(4.0, step), 2.0 * input_limit),
                        lo=min(step, 2.0 * input_limit), hi=2.0 * input_limit)
    starts = d.integer("multistart", default=1, lo=1, hi=64)
    d.done()
    design = DesignConfig(criterion, solver, input_limit, limits, beta, gamma, max_lag, step, stop,
                          maxit, qcqp, stop_rule, opt_tol, adaptive, max_step, starts)

    t = r.sub("trials", default={})
    trials = TrialsConfig(
        prelim_trials=t.integer("prelim_trials", default=10, lo=1, hi=10000),
        paper_trials=t.integer("paper_trials", default=10, lo=2, hi=10000),
        monte_carlo=t.integer("monte_carlo", default=200, lo=0, hi=100000),
        seed=t.integer("seed", default=2015, lo=0, hi=2**32 - 1),
        motor_noise=t.number("motor_noise", default=0.0, lo=0.0),
        multistarts=t.integer("multistarts", default=3, lo=1, hi=100),
    )
    t.done()
    r.done()
    return StudyConfig(name=name, model=model, N=N, T=T, sigma=sigma, scaling=scaling, prbs=prbs,
                       design=design, trials=trials, source=str(path))
