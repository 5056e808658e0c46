"""Validated configuration: model files (models/*.yaml) and study files (studies/*.yaml).

Every value read from YAML passes through :class:`oed.reader.Reader`, which
knows the file and the dotted field path, so that a missing, misspelt or
out-of-range field is a :class:`ConfigError` naming the file, the field and
the allowed range.  Nothing is clipped or defaulted silently except the
documented defaults below.  Model files are read by :mod:`oed.model.file`;
a study picks the model, the parameters it estimates and the experiment.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from oed.model.file import ModelConfig, OutputSpec, ParamSpec, load_model
from oed.reader import ConfigError, Reader, read_json, read_yaml

__all__ = [
    "ConfigError",
    "ParamSpec",
    "OutputSpec",
    "ModelConfig",
    "StudyConfig",
    "load_model",
    "load_study",
    "load_theta",
]


def load_theta(spec, model: ModelConfig) -> np.ndarray:
    """Parse a ``--theta`` argument: ``nominal`` or a JSON file ``{name: value}``.

    The JSON may also hold ``{"theta": {name: value}}`` (the layout of
    prelim/theta_hat.json). Every parameter must be given and inside the box.
    """
    if spec is None or spec == "nominal":
        return model.nominal.copy()
    path = Path(spec)
    data = read_json(path, "parameter JSON")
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
        try:
            values.append(float(v))
        except OverflowError:
            raise ConfigError(f"{path}: field '{n}': the number {str(v)[:20]}... is too large "
                              "for a float") from None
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
    output_limits: dict = field(default_factory=dict)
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
    #: extra room per limited output {name: margin} (output units); the design
    #: enforces limit - margin
    output_margin: dict = field(default_factory=dict)
    #: enforce the output limits on the nonlinear closed loop (oed.design.nonlinear_limits)
    nonlinear_check: bool = True
    #: robust design over the study's prior (oed.design.robust); None: the local design
    robust: "RobustConfig | None" = None


#: Robust modes of a design over a prior (oed.design.robust.ROBUST_MODES)
ROBUST_MODES = ("expected", "worst_case")


@dataclass(frozen=True)
class RobustConfig:
    """``design.robust``: the criterion over the prior's samples.

    ``mode``: ``expected`` (the mean over the samples of the study's criterion)
    or ``worst_case`` (the worst sample's, max-min in epigraph form);
    ``include_design_theta``: the design theta (theta_hat) is one more sample.
    """

    mode: str = "expected"
    include_design_theta: bool = True


@dataclass(frozen=True)
class PriorConfig:
    """``prior``: where the robust design's parameter samples come from.

    ``kind``: ``draw`` (``samples`` subjects of :func:`oed.population.draws.draw_subjects`
    around the model's nominal with per-parameter ``cv`` and ``seed``) or ``file``
    (a CSV or JSON of parameter samples, ``file`` resolved against the study
    file; ``samples``: the first that many, 0 = all).
    """

    kind: str = "draw"
    samples: int = 10
    cv: tuple = ()
    seed: int = 0
    file: str | None = None
    #: ``prior.safety``: the scenario cover of the robust designs (oed.design.safety)
    safety: "SafetyConfig | None" = None


@dataclass(frozen=True)
class SafetyConfig:
    """``prior.safety``: further prior samples the robust designs keep inside the limits.

    ``samples``: M safety samples -- draws of the prior's population with their own
    ``seed`` (default: the prior's seed + 1), or, for a file prior, the file's rows
    after the criterion's ``samples`` (0: all of them); ``level``: the fraction of
    them the design must keep inside the limits (the rest, the most compliant at
    the start, are left out; 1 keeps all).
    """

    samples: int = 200
    seed: int | None = None
    level: float = 1.0


#: QP backends of the successive QP (oed.design.qp.subproblem.QP_BACKENDS)
DESIGN_SOLVERS = ["dual", "highs", "daqp", "qpoases", "osqp"]


@dataclass(frozen=True)
class TruthConfig:
    """Who the virtual subject is (``trials.truth``), resolved.

    ``kind``: ``nominal`` (the model's nominal values), ``values`` (given in the
    study file) or ``draw`` (one subject of :func:`oed.population.draws.draw_subjects`
    with per-parameter ``cv`` and ``seed``).  ``theta``: the resolved values of
    the estimated parameters, in the model's order (empty for ``nominal``).
    """

    kind: str = "nominal"
    theta: tuple = ()
    cv: tuple = ()
    seed: int | None = None

    def describe(self, names=()) -> str:
        """One line for reports: where the truth comes from."""
        if self.kind == "draw":
            cvs = sorted(set(self.cv))
            cv = f"{cvs[0]:g}" if len(cvs) == 1 else ", ".join(
                f"{n} {c:g}" for n, c in zip(names, self.cv))
            return (f"drawn from a log-normal population around the nominal (median = nominal, "
                    f"CV {cv}, seed {self.seed})")
        return "the values given in the study file" if self.kind == "values" else \
            "the model's nominal values"


@dataclass(frozen=True)
class TrialsConfig:
    prelim_trials: int = 10
    paper_trials: int = 10
    monte_carlo: int = 200
    seed: int = 2015
    motor_noise: float = 0.0
    multistarts: int = 3
    #: variances a publication reports, {name: (under the PRBS, under u*)}, and its source
    published: dict = field(default_factory=dict)
    published_source: str = ""
    truth: TruthConfig = field(default_factory=TruthConfig)


@dataclass(frozen=True)
class PRTSConfig:
    """The labs' PRTS baseline: register of ``register_digits`` base-3 stages, clock in samples."""

    clock_period: int = 5
    register_digits: int = 4
    seed: int = 1


@dataclass(frozen=True)
class MultisineConfig:
    """The labs' multisine baseline: equal-amplitude lines over ``[f_min, f_max]`` Hz."""

    f_min: float
    f_max: float
    crest_iterations: int = 200
    odd_only: bool = False


@dataclass(frozen=True)
class LabBaselinesConfig:
    """Baselines scored beside the PRBS and u*, each at its largest feasible amplitude."""

    prts: PRTSConfig | None = None
    multisine: MultisineConfig | None = None

    @property
    def names(self) -> tuple:
        return tuple(k for k in ("prts", "multisine") if getattr(self, k) is not None)


@dataclass(frozen=True)
class ChannelSpec:
    """One recorded channel: its label in the file and (optionally) its expected unit."""

    label: str
    unit: str | None = None


@dataclass(frozen=True)
class RecordingsConfig:
    """How recorded trials (C3D) map to the model: ``channels[signal] = ChannelSpec``.

    ``resample``: an analog rate that is an integer multiple of 1/T is decimated
    (input averaged over each sample interval, angles taken at its end); without
    it the rate must be 1/T.
    """

    channels: dict = field(default_factory=dict)
    resample: bool = False


@dataclass(frozen=True)
class StudyConfig:
    """The validated study file.

    ``model`` is the loaded :class:`ModelConfig` restricted to the parameters
    the study estimates (the others fixed at their held values);
    ``full_model`` is the model file as written.  ``sigma`` holds the sensor
    noise std of each measured output (in its unit), in the model's order.
    """

    name: str
    model: ModelConfig
    N: int
    T: float
    sigma: tuple
    scaling: str
    prbs: PRBSConfig
    design: DesignConfig
    trials: TrialsConfig
    source: str = "<memory>"
    full_model: ModelConfig | None = None
    lab_baselines: LabBaselinesConfig = field(default_factory=LabBaselinesConfig)
    robot_rate: float | None = None          # Hz; None: 1/T
    recordings: RecordingsConfig = field(default_factory=RecordingsConfig)
    #: the estimator of `oed fit`, the preliminary fits and the trials: 'nonlinear' | 'linear'
    estimator: str = "nonlinear"
    #: further estimators the trials also fit every trial with (the table compares them)
    compare_estimators: tuple = ()
    #: integrating-factor RK4 steps per sample of the nonlinear predictor
    substeps: int = 2
    #: the prior a robust design averages or guards over (``prior:``); None: no prior
    prior: PriorConfig | None = None

    @property
    def estimators(self) -> tuple:
        """The trials' estimators: the study's estimator first, then the compared ones."""
        return (self.estimator, *self.compare_estimators)

    @property
    def noise(self):
        """Sensor noise for reports: one std if every measured output has the same, else
        ``{output: std}``."""
        s = self.sigma
        return float(s[0]) if all(v == s[0] for v in s) else dict(zip(self.model.measured, s))

    @property
    def Sigma(self):
        """The maps' noise argument: sigma (float) if all channels agree, else diag(sigma^2)."""
        s = np.asarray(self.sigma, dtype=float)
        return float(s[0]) if np.all(s == s[0]) else np.diag(s ** 2)

    @property
    def theta_true(self) -> np.ndarray:
        """The virtual subject (``trials.truth``): the estimated parameters, (p,), in the
        model's order and units (the model's nominal values unless the study says otherwise)."""
        t = self.trials.truth.theta
        return np.array(t, dtype=float) if t else self.model.nominal.copy()


#: The estimators a study can use (oed.identification.estimator): the nonlinear closed loop, the linearized one.
ESTIMATORS = ("nonlinear", "linear")


def _sigma(ex: Reader, model: ModelConfig) -> tuple:
    """Sensor noise per measured output: the study's ``experiment.sigma`` (a number for
    every channel, or a mapping per channel), else the model's ``noise``."""
    measured = [model.output(m) for m in model.measured]
    if ex.has("sigma") and isinstance(ex.data["sigma"], dict):
        sr = ex.sub("sigma")
        vals = tuple(sr.number(o.name, lo=0.0, lo_open=True) if sr.has(o.name) or o.noise is None
                     else o.noise for o in measured)
        sr.done()
        return vals
    if ex.has("sigma"):
        s = ex.number("sigma", lo=0.0, lo_open=True)
        return tuple(s for _ in measured)
    missing = [o.name for o in measured if o.noise is None]
    if missing:
        ex.fail(f"is missing: the model gives no noise for the measured output {missing[0]!r}",
                "sigma")
    return tuple(o.noise for o in measured)


def _finite(x) -> bool:
    """True for a number that is a finite double (an int too large for a float is not)."""
    try:
        return math.isfinite(float(x))
    except OverflowError:
        return False


def _published(pr: Reader, model: ModelConfig) -> dict:
    """``trials.published``: {source: str, variances: {name: [var PRBS, var u*]}}."""
    if not pr.data:
        return {}
    source = pr.string("source")
    vr = pr.sub("variances")
    out = {}
    for name, v in vr.data.items():
        if name not in model.names:
            vr.fail(f"unknown parameter; estimable parameters of model {model.name!r}: "
                    f"{model.names}", str(name))
        ok = isinstance(v, list) and len(v) == 2 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and _finite(x)
            and x > 0 for x in v)
        if not ok:
            vr.fail(f"expected [variance under the PRBS, variance under u*], two numbers > 0, "
                    f"got {v!r}", str(name))
        out[name] = (float(v[0]), float(v[1]))
    pr.done(allowed_extra=("variances",))
    return {"published": out, "published_source": source}


def _truth(t: Reader, model: ModelConfig) -> TruthConfig:
    """``trials.truth``: ``nominal`` (default), ``{param: value}`` for every estimated
    parameter, or ``{draw: {cv: c | {param: c}, seed: int}}``; the subject must be stable."""
    from oed.model.closed_loop import build_model
    from oed.population.draws import MAX_CV, PopulationError, cv_vector, draw_subjects

    raw = t.raw("truth", default="nominal")
    if raw == "nominal":
        return TruthConfig()
    if not isinstance(raw, dict):
        t.fail(f"expected 'nominal', a mapping {{parameter: value}} of every estimated "
               f"parameter {model.names}, or {{draw: {{cv: ..., seed: ...}}}}; got {raw!r}",
               "truth")
    tr = t.sub("truth")
    if "draw" in raw:
        tr.only(("draw",))
        d = tr.sub("draw")
        seed = d.integer("seed", lo=0, hi=2**63 - 1)
        if d.has("cv") and isinstance(d.data["cv"], dict):
            cr = d.sub("cv")
            for k in cr.data:
                if k not in model.names:
                    cr.fail(f"unknown parameter; estimated parameters: {model.names}", str(k))
            cv = {k: cr.number(k, lo=0.0, hi=MAX_CV) for k in model.names if cr.has(k)}
            cr.done()
        else:
            cv = d.number("cv", lo=0.0, hi=MAX_CV)
        d.done()
        try:
            c = cv_vector(model, cv)
            theta = draw_subjects(model, c, 1, seed)[0]
        except PopulationError as exc:
            d.fail(str(exc))
        return TruthConfig("draw", tuple(map(float, theta)), tuple(map(float, c)), seed)
    for k in raw:
        if k not in model.names:
            held = model.fixed.get(k) if isinstance(k, str) else None
            why = (f"not estimated: fixed at {held:g} (by the model or the study's 'held'), "
                   "which is its truth" if held is not None else "unknown parameter")
            tr.fail(f"{why}; the truth names each estimated parameter: {model.names}", str(k))
    values = []
    for p in model.params:
        values.append(tr.number(p.name, lo=p.lower, hi=p.upper))
    tr.done()
    theta = np.array(values)
    if not build_model(model).is_stable(theta):
        t.fail("the closed loop of this subject is unstable (the virtual subject would fall); "
               "give values with a stable closed loop", "truth")
    return TruthConfig("values", tuple(values))


def load_study(path) -> StudyConfig:
    """Load and validate a study YAML file (see studies/priess2015.yaml).

    The ``model`` field is a path relative to the study file (or absolute).
    """
    path = Path(path)
    r = Reader(read_yaml(path), str(path))
    r.only(("name", "model", "estimate", "held", "experiment", "information", "baseline",
            "design", "trials", "lab_baselines", "robot", "recordings", "estimator",
            "estimation", "prior"))
    name = r.string("name", default=path.stem)
    model_rel = r.string("model")
    model_path = (path.parent / model_rel) if not Path(model_rel).is_absolute() else Path(model_rel)
    try:
        is_file = model_path.is_file()
    except (OSError, ValueError) as exc:     # a name too long, a NUL byte
        r.fail(f"cannot use {model_rel[:60]!r} as a model file: {exc}", "model")
    if not is_file:
        r.fail(f"model file {str(model_path)!r} does not exist or is not a file", "model")
    full = load_model(model_path)
    estimate = r.names("estimate", default=full.names)
    if not estimate:
        r.fail("must list at least one parameter", "estimate")
    held_r = r.sub("held", default={})
    held = {k: held_r.number(k) for k in held_r.data}
    model = full.restrict(estimate, held, where=f"{path}: field 'estimate'")

    ex = r.sub("experiment")
    N = ex.integer("N", lo=8, hi=20000)
    T = ex.number("T", lo=0.0, hi=10.0, lo_open=True)
    sigma = _sigma(ex, model)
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
    for k in ol.data:
        if k not in model.output_names:
            ol.fail(f"unknown output (misspelt?); outputs of model {model.name!r}: "
                    f"{model.output_names}", k)
    limits = {k: ol.number(k, lo=0.0, lo_open=True) for k in model.output_names if ol.has(k)}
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
    margins = _output_margin(d, limits)
    nonlinear_check = d.boolean("nonlinear_check", default=True)
    robust = _robust(d) if d.has("robust") else None
    d.done()
    design = DesignConfig(criterion, solver, input_limit, limits, beta, gamma, max_lag, step, stop,
                          maxit, qcqp, stop_rule, opt_tol, adaptive, max_step, starts, margins,
                          nonlinear_check, robust)

    t = r.sub("trials", default={})
    trials = TrialsConfig(
        prelim_trials=t.integer("prelim_trials", default=10, lo=1, hi=10000),
        paper_trials=t.integer("paper_trials", default=10, lo=2, hi=10000),
        monte_carlo=t.integer("monte_carlo", default=200, lo=0, hi=100000),
        seed=t.integer("seed", default=2015, lo=0, hi=2**32 - 1),
        motor_noise=t.number("motor_noise", default=0.0, lo=0.0),
        multistarts=t.integer("multistarts", default=3, lo=1, hi=100),
        **_published(t.sub("published", default={}), full),
        truth=_truth(t, model),
    )
    if trials.motor_noise > 0 and model.motor_noise_signal is None:
        t.fail(f"model {model.name!r} ({model.source}) names no motor_noise signal; "
               "motor noise needs one", "motor_noise")
    t.done()
    lab, robot_rate, recordings = _lab_sections(r, N, T)
    estimator = r.choice("estimator", list(ESTIMATORS), default="nonlinear")
    es = r.sub("estimation", default={})
    compare = tuple(es.names("compare", default=[]))
    for k in compare:
        if k not in ESTIMATORS or k == estimator:
            es.fail(f"{k!r} is not allowed: list estimators other than the study's "
                    f"estimator {estimator!r}, from {list(ESTIMATORS)}", "compare")
    substeps = es.integer("substeps", default=2, lo=1, hi=64)
    es.done()
    prior = _prior(r.sub("prior"), model, path) if r.has("prior") else None
    if robust is not None and prior is None:
        d.fail("a robust design needs the study's 'prior' section (cv and seed, or a file of "
               "parameter samples)", "robust")
    r.done()
    return StudyConfig(name=name, model=model, N=N, T=T, sigma=sigma, scaling=scaling, prbs=prbs,
                       design=design, trials=trials, source=str(path), full_model=full, lab_baselines=lab,
                       robot_rate=robot_rate, recordings=recordings, estimator=estimator,
                       compare_estimators=compare, substeps=substeps, prior=prior)


#: Most samples a prior may give a robust design (each costs a set of maps and, with the
#: nonlinear check, a nonlinear simulation per candidate step).
MAX_PRIOR_SAMPLES = 200


def _robust(d: Reader) -> RobustConfig:
    """``design.robust``: ``{mode: expected | worst_case, include_design_theta: bool}``."""
    rb = d.sub("robust")
    out = RobustConfig(rb.choice("mode", list(ROBUST_MODES)),
                       rb.boolean("include_design_theta", default=True))
    rb.done()
    return out


def _prior(p: Reader, model: ModelConfig, path: Path) -> PriorConfig:
    """``prior``: ``{cv: c | {param: c}, seed: int, samples: K}`` or ``{file: F, samples: K}``.

    A drawn prior is validated here (the CV range); a file is only named here and read
    when a design uses it (it may be written by an earlier stage, e.g. prelim/estimates.csv).
    """
    from oed.population.draws import MAX_CV

    if p.has("file"):
        p.only(("file", "samples", "safety"))
        rel = p.string("file")
        f = Path(rel) if Path(rel).is_absolute() else path.parent / rel
        out = PriorConfig("file", p.integer("samples", default=0, lo=0, hi=MAX_PRIOR_SAMPLES),
                          file=str(f), safety=_safety(p, None))
        p.done()
        return out
    if p.has("cv") and isinstance(p.data["cv"], dict):
        cr = p.sub("cv")
        for k in cr.data:
            if k not in model.names:
                cr.fail(f"unknown parameter; estimated parameters: {model.names}", str(k))
        cv = tuple(cr.number(n, lo=0.0, hi=MAX_CV) if cr.has(n) else 0.0 for n in model.names)
        cr.done()
    else:
        c = p.number("cv", lo=0.0, hi=MAX_CV)
        cv = tuple(c for _ in model.names)
    seed = p.integer("seed", lo=0, hi=2**63 - 1)
    out = PriorConfig("draw", p.integer("samples", default=10, lo=1, hi=MAX_PRIOR_SAMPLES),
                      cv, seed, safety=_safety(p, seed))
    p.done()
    return out


#: Most safety samples of a prior's cover (each costs a nonlinear simulation per check)
MAX_SAFETY_SAMPLES = 5000


def _safety(p: Reader, prior_seed: int | None) -> "SafetyConfig | None":
    """``prior.safety``: ``{samples: M, seed: S, level: L}`` (see :class:`SafetyConfig`);
    ``prior_seed`` None: a file prior (no draws, no seed)."""
    if not p.has("safety"):
        return None
    s = p.sub("safety")
    if prior_seed is None:
        s.only(("samples", "level"))
        samples = s.integer("samples", default=0, lo=0, hi=MAX_SAFETY_SAMPLES)
        seed = None
    else:
        samples = s.integer("samples", default=200, lo=1, hi=MAX_SAFETY_SAMPLES)
        seed = s.integer("seed", lo=0, hi=2**63 - 1) if s.has("seed") else prior_seed + 1
    level = s.number("level", default=1.0, lo=0.5, hi=1.0)
    s.done()
    return SafetyConfig(samples, seed, level)


def _output_margin(d: Reader, limits: dict) -> dict:
    """``design.output_margin``: {output: margin}, or one number for every limited output.

    A margin is in its output's unit and must lie in [0, limit); the design
    then enforces ``limit - margin``.  Only outputs with an output limit take a
    margin.  Returns {name: margin} for every limited output (0 where not given).
    """
    if not d.has("output_margin"):
        return {k: 0.0 for k in limits}
    raw = d.raw("output_margin")
    if raw is None or isinstance(raw, dict):
        m = d.sub("output_margin")
        for k in m.data:
            if k not in limits:
                m.fail(f"not a limited output (misspelt?); outputs with a limit in "
                       f"design.output_limits: {list(limits)}", str(k))
        out = {k: (m.number(k, lo=0.0, hi=v, hi_open=True) if m.has(k) else 0.0)
               for k, v in limits.items()}
        m.done()
        return out
    if not limits:
        d.fail("there is no output limit to take a margin off (design.output_limits is empty)",
               "output_margin")
    # one number for every limited output, each in its own unit
    value = d.number("output_margin", lo=0.0, hi=min(limits.values()), hi_open=True)
    return {k: value for k in limits}


def _lab_sections(r: Reader, N: int, T: float):
    """The optional sections lab_baselines, robot and recordings of a study file."""
    lb = r.sub("lab_baselines", default={})
    prts = multisine = None
    if lb.has("prts"):
        p = lb.sub("prts")
        digits = p.integer("register_digits", default=4, lo=2, hi=10)
        prts = PRTSConfig(clock_period=p.integer("clock_period", lo=1, hi=N),
                          register_digits=digits,
                          seed=p.integer("seed", default=1, lo=1, hi=3**digits - 1))
        p.done()
    if lb.has("multisine"):
        m = lb.sub("multisine")
        band = m.raw("band")
        nyquist = 0.5 / T
        if (not isinstance(band, list) or len(band) != 2
                or any(isinstance(b, bool) or not isinstance(b, (int, float)) for b in band)
                or not 0 < band[0] <= band[1] < nyquist):
            m.fail(f"expected [f_min, f_max] in Hz with 0 < f_min <= f_max < {nyquist:g} "
                   f"(the Nyquist frequency 1/(2T)), got {band!r}", "band")
        df = 1.0 / (N * T)
        if int(band[1] / df + 1e-9) < max(1, math.ceil(band[0] / df - 1e-9)):
            m.fail(f"band {band} Hz holds no DFT line: the lines are spaced 1/(N T) = {df:g} Hz",
                   "band")
        multisine = MultisineConfig(float(band[0]), float(band[1]),
                                    m.integer("crest_iterations", default=200, lo=0, hi=100000),
                                    m.boolean("odd_only", default=False))
        m.done()
    lb.done()

    rb = r.sub("robot", default={})
    robot_rate = rb.number("rate", default=None, lo=0.0, hi=1e6, lo_open=True) \
        if rb.has("rate") else None
    if robot_rate is not None:
        ratio = robot_rate * T
        if abs(ratio - round(ratio)) > 1e-9 * max(ratio, 1.0) or round(ratio) < 1:
            rb.fail(f"value {robot_rate:g} Hz is not an integer multiple of 1/T = {1 / T:g} Hz "
                    "(the input is held for whole robot samples)", "rate")
    rb.done()

    rec = r.sub("recordings", default={})
    channels, resample = {}, False
    if rec.has("c3d"):
        c = rec.sub("c3d")
        ch = c.sub("channels")
        for key in list(ch.data):
            e = ch.sub(key)
            label = e.string("label")
            unit = e.string("unit", default=None) if e.has("unit") else None
            e.done()
            channels[str(key)] = ChannelSpec(label, unit)
        ch.done(allowed_extra=tuple(channels))
        resample = c.boolean("resample", default=False)
        c.done()
    rec.done()
    return (LabBaselinesConfig(prts, multisine), robot_rate,
            RecordingsConfig(channels, resample))
