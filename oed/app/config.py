"""Validated configuration: model files (models/*.yaml) and study files (studies/*.yaml).

Every value read from YAML passes through :class:`oed.reader.Reader`, which
knows the file and the dotted field path, so that a missing, misspelt or
out-of-range field is a :class:`ConfigError` naming the file, the field and
the allowed range.  Nothing is clipped or defaulted silently except the
documented defaults below.  Model files are read by :mod:`oed.model.file`;
a study picks the model, the parameters it estimates and the experiment.

:data:`STUDY` declares every field of a study file once (type, range, choices from
the registries, default, title, unit); the reader takes from it what the code does
not pass (the bounds that depend on other fields), and :mod:`oed.app.schema` turns
it into the JSON Schema editors use.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from oed.app.recordings import UNITS, recorded_signals, unit_factor
from oed.design.qp.subproblem import QP_BACKENDS
from oed.design.robust import ROBUST_MODES
from oed.experiment.information import CRITERIA
from oed.experiment.noise import MotorNoise
from oed.experiment.signals import SIGNALS
from oed.identification.estimator import ESTIMATORS
import oed.identification.pem  # noqa: F401  (registers the 'pem' estimator)
from oed.model.closed_loop import build_model
from oed.model.file import ModelConfig, OutputSpec, ParamSpec, load_model
from oed.population.draws import (MAX_CV, PopulationError, cv_vector, draw_population,
                                  draw_subjects)
from oed.population.gaussian import GaussianPrior
from oed.population.lab import LabPriorSpec
from oed.reader import OPTIONAL, ConfigError, Field, Reader, Section, read_json, read_yaml

__all__ = [
    "ConfigError",
    "ParamSpec",
    "OutputSpec",
    "ModelConfig",
    "StudyConfig",
    "STUDY",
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
    #: stop a start that cannot beat the starts before it (oed.design.multistart)
    multistart_early_stop: bool = False
    #: 'linear': start from the design on the linear limits, scaled into the nonlinear
    #: ones (oed.design.warm_start); 'none': from the PRBS starts as they are
    warm_start: str = "none"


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


@dataclass(frozen=True)
class TruthConfig:
    """Who the virtual subject is (``trials.truth``), resolved.

    ``kind``: ``nominal`` (the model's nominal values), ``values`` (given in the
    study file), ``population`` (one subject of the model's population,
    :func:`oed.population.draws.draw_population`, with ``seed``) or ``draw`` (one subject
    of :func:`oed.population.draws.draw_subjects` with per-parameter ``cv`` and ``seed``).  ``theta``: the resolved values of
    the estimated parameters, in the model's order (empty for ``nominal``).
    """

    kind: str = "nominal"
    theta: tuple = ()
    cv: tuple = ()
    seed: int | None = None
    #: ``population``: the subject's drawn quantities, ((name, value, unit), ...)
    quantities: tuple = ()

    def describe(self, names=()) -> str:
        """One line for reports: where the truth comes from."""
        if self.kind == "population":
            q = ", ".join(f"{n} {v:.4g}{' ' + u if u else ''}" for n, v, u in self.quantities)
            return f"drawn from the model's population (seed {self.seed}; {q})"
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
    it the rate must be 1/T.  ``rate``: the analog rate every file must have.
    """

    channels: dict = field(default_factory=dict)
    resample: bool = False
    #: the analog rate the files must have (Hz; None: any that fits T and resample)
    rate: float | None = None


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
    #: the fits' relative-offset stop (Bates and Watts); 0: the numerical stops only
    offset_tol: float = 1e-3
    #: the prior a robust design averages or guards over (``prior:``); None: no prior
    prior: PriorConfig | None = None
    #: what the lab knows of the subject before the experiment (``lab_prior:``): a Gaussian
    #: prior on some parameters' logs; the estimators are then MAP and the design's
    #: information is F_prior + F(u).  None: no such prior
    lab_prior: GaussianPrior | None = None
    #: the ``lab_prior`` section as written (what the lab measures of every subject), to
    #: give another subject of the population its own prior; None: no section
    lab_prior_spec: LabPriorSpec | None = None
    #: the subject's motor noise (``noise.motor``, or ``trials.motor_noise`` as white held
    #: noise); None: none
    motor: MotorNoise | None = None
    #: the noise the design's information and the Cramer-Rao bounds use: 'total' (sensor
    #: and motor noise, ``F = S^T Sigma_tot^-1 S``) or 'sensor'
    information_noise: str = "sensor"

    @property
    def design_motor(self):
        """The motor noise the experiment maps whiten with (None under ``information.noise:
        sensor`` or without motor noise)."""
        return self.motor if self.information_noise == "total" else None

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


#: Most samples a prior may give a robust design (each costs a set of maps and, with the
#: nonlinear check, a nonlinear simulation per candidate step).
MAX_PRIOR_SAMPLES = 200

#: Most safety samples of a prior's cover (each costs a nonlinear simulation per check)
MAX_SAFETY_SAMPLES = 5000


# --------------------------------------------------------------------------- the fields
def _num(name, title, unit="", doc="", default=..., **kw):
    return Field(name, "number", title, unit, doc, default, **kw)


def _int(name, title, doc="", default=..., **kw):
    return Field(name, "integer", title, doc=doc, default=default, **kw)


def _choice(name, title, choices, doc="", default=...):
    return Field(name, "choice", title, doc=doc, default=default, choices=choices)


def _bool(name, title, doc="", default=...):
    return Field(name, "boolean", title, doc=doc, default=default)


def _cv(title):
    """A coefficient of variation for every estimated parameter, or one per parameter;
    absent: the model's own population (its ``population:`` section)."""
    one = _num("one", "one CV for every estimated parameter", lo=0.0, hi=MAX_CV)
    return Field("cv", "any_of", title, doc="the coefficient of variation of a log-normal "
                 "population around the nominal: one number, or {parameter: cv} (0 for one "
                 "not given); absent: the model's own population (its 'population' section)",
                 default=OPTIONAL, variants=(one, Field("per_parameter", "map", "a CV per parameter",
                                      of=_num("cv", "CV", lo=0.0, hi=MAX_CV))))


_SEED63 = dict(lo=0, hi=2**63 - 1)
_TRUTH = Field(
    "truth", "any_of", "the virtual subject",
    doc="'nominal' (the model's nominal values), {parameter: value} for every estimated "
        "parameter, {draw: {seed}} (one subject of the model's population) or {draw: {cv, "
        "seed}} (one subject of a log-normal population around the nominal)",
    default="nominal",
    variants=(
        _choice("nominal", "the model's nominal values", ("nominal",)),
        Field("values", "map", "every estimated parameter's value (in its box)",
              of=_num("value", "value", unit="the parameter's unit")),
        Section("draw", "one subject drawn from the population", (
            Section("draw", "the population", (
                _cv("CV of the drawn subject"),
                _int("seed", "seed of the draw", **_SEED63),
            )),
        )),
    ))

#: The signals of the study's ``baseline`` (its ``type``) and of ``lab_baselines`` (its
#: sections), each a name of :data:`oed.experiment.signals.SIGNALS`
BASELINE_SIGNALS = tuple(n for n in SIGNALS.names() if n == "prbs")
LAB_SIGNALS = tuple(n for n in SIGNALS.names() if n not in BASELINE_SIGNALS)

_LAB_FIELDS = {
    "prts": Section("prts", "PRTS baseline", (
        _int("clock_period", "samples each digit is held (at most N)", lo=1),
        _int("register_digits", "base-3 stages of the shift register", default=4, lo=2, hi=10),
        _int("seed", "initial register state (at most 3**register_digits - 1)", default=1, lo=1),
    ), doc="a maximum-length pseudo-random ternary sequence", default=OPTIONAL),
    "multisine": Section("multisine", "multisine baseline", (
        Field("band", "numbers", "[f_min, f_max]", "Hz", "the band of the lines, "
              "0 < f_min <= f_max < 1/(2T); it must hold a DFT line (spaced 1/(N T))",
              lo=0.0, lo_open=True, length=2),
        _int("crest_iterations", "crest-factor iterations", default=200, lo=0, hi=100000),
        _bool("odd_only", "odd lines only", default=False),
    ), doc="equal-amplitude lines over a band, low crest factor", default=OPTIONAL),
}

_PRIOR_FILE = Section("file", "samples from a file", (
    Field("file", "string", "CSV or JSON of parameter samples (relative to the study file)"),
    _int("samples", "the first that many samples (0: all)", default=0, lo=0,
         hi=MAX_PRIOR_SAMPLES),
    Section("safety", "the scenario cover of the robust design", (
        _int("samples", "safety samples: the file's rows after the criterion's (0: all)",
             default=0, lo=0, hi=MAX_SAFETY_SAMPLES),
        _num("level", "fraction of the safety samples kept inside the limits", default=1.0,
             lo=0.5, hi=1.0),
    ), default=OPTIONAL),
))
_PRIOR_DRAW = Section("draw", "samples drawn from a log-normal population", (
    _cv("CV of the prior"),
    _int("seed", "seed of the draws", **_SEED63),
    _int("samples", "samples drawn", default=10, lo=1, hi=MAX_PRIOR_SAMPLES),
    Section("safety", "the scenario cover of the robust design", (
        _int("samples", "safety samples drawn", default=200, lo=1, hi=MAX_SAFETY_SAMPLES),
        _int("seed", "seed of the safety draws (default: the prior's seed + 1)",
             default=OPTIONAL, **_SEED63),
        _num("level", "fraction of the safety samples kept inside the limits", default=1.0,
             lo=0.5, hi=1.0),
    ), default=OPTIONAL),
))

_LAB_PRIOR = Section("lab_prior", "what the lab knows of the subject before the experiment", (
    Field("measured", "map", "measured quantities of the model's population",
          doc="{quantity: {value, std}}, e.g. stature; the parameters they determine (segment "
          "lengths, inertias) get the population's regression and its residual as a prior. "
          "value absent: the virtual subject's own (trials.truth drawn from the population)",
          default={}, of=Section("measurement", "a measured quantity", (
              _num("value", "the measured value", "the quantity's unit", default=OPTIONAL,
                   lo=0.0, lo_open=True),
              _num("std", "the measurement's standard deviation", "the quantity's unit",
                   lo=0.0, lo_open=True),
          ))),
    Field("parameters", "names", "the parameters the measurements inform",
          doc="default: every estimated parameter whose population expression uses a "
          "measured quantity and no other", default=OPTIONAL),
    Field("values", "map", "direct priors", doc="{parameter: {value, cv}}: a log-normal of "
          "median value and coefficient of variation cv", default={},
          of=Section("value", "a direct prior", (
              _num("value", "prior median", "the parameter's unit"),
              _num("cv", "coefficient of variation", lo=0.0, lo_open=True, hi=MAX_CV),
          ))),
), doc="the estimators are then maximum a posteriori and the design's information is "
       "F_prior + F(u)", default=OPTIONAL)


def _sensor_noise(name: str, doc: str) -> Field:
    """A sensor-noise field: one std for every measured output, or one per output."""
    return Field(name, "any_of", "sensor noise std", doc=doc, default=OPTIONAL,
                 variants=(_num("all", "one std for every measured output",
                                "the output's unit", lo=0.0, lo_open=True),
                           Field("per_output", "map", "a std per measured output",
                                 of=_num("std", "std", "the output's unit", lo=0.0,
                                         lo_open=True))))


#: Every field of a study file: what :func:`load_study` reads and the JSON Schema shows
STUDY = Section("study", "oed study file", (
    Field("name", "string", "name of the study", doc="default: the file's name",
          default=OPTIONAL),
    Field("model", "string", "model file", doc="path of the model file (models/*.yaml), "
          "relative to the study file"),
    Field("estimate", "names", "estimated parameters", doc="estimable parameters of the "
          "model the study estimates, in theta's order (default: all)", default=OPTIONAL),
    Field("held", "map", "held parameters", doc="{parameter: value} for estimable parameters "
          "not estimated (default: their nominal values)", default={},
          of=_num("value", "held value", unit="the parameter's unit")),
    Section("experiment", "the experiment", (
        _int("N", "samples of a trial", lo=8, hi=20000),
        _num("T", "sample time", "s", lo=0.0, hi=10.0, lo_open=True),
        _sensor_noise("sigma", "one std for every measured output, or {output: std} "
                      "(default: the model's noise of each measured output)"),
        _choice("x0", "initial state", ("zero",), "the subject at rest, upright",
                default="zero"),
    )),
    Section("information", "the information criterion", (
        _choice("scaling", "scaling of the sensitivities", ("relative", "none"),
                "relative: dy/dln(theta); none: dy/dtheta", default="relative"),
        _choice("criterion", "design criterion", CRITERIA.names(),
                "; ".join(f"{n}: {CRITERIA.summary(n)}" for n in CRITERIA), default="T"),
        _choice("noise", "noise of the information", ("total", "sensor"),
                "total: F = S^T Sigma_tot^-1 S with the sensor and the motor noise's output "
                "covariance; sensor: the sensor noise only (default: total with the pem "
                "estimator, else sensor)", default=OPTIONAL),
    ), default={}),
    Section("noise", "the noise model", (
        _sensor_noise("sensor", "one std for every measured output, or {output: std} "
                      "(instead of experiment.sigma)"),
        Section("motor", "human motor noise at the model's motor_noise.signal", (
            _num("psd", "one-sided power spectral density at 0 Hz", "unit^2/Hz", lo=0.0),
            Field("unit", "string", "unit of psd", doc="the motor-noise signal's unit "
                  "squared per Hz, e.g. Nm^2/Hz"),
            _num("time_constant", "first-order low-pass time constant (0: white)", "s",
                 default=0.0, lo=0.0, hi=100.0),
        ), default=OPTIONAL),
    ), default={}),
    Section("baseline", "the baseline signal (a maximum-length PRBS)", (
        _choice("type", "signal", BASELINE_SIGNALS, default="prbs"),
        _num("amplitude", "amplitude (at most design.input_limit)", "the input's unit",
             lo=0.0, lo_open=True),
        _int("clock_period", "samples each bit is held (at most N)", lo=1),
        _int("register_bits", "stages of the shift register", lo=2, hi=32),
        _int("seed", "initial register state (at most 2**register_bits - 1)", lo=1),
    )),
    Section("design", "the optimal design", (
        _choice("solver", "QP backend of the successive QP", QP_BACKENDS.names(),
                default="dual"),
        _num("input_limit", "input limit |u_k|", "the input's unit", lo=0.0, lo_open=True),
        Field("output_limits", "map", "output limits", doc="{output: limit on |y|}, in the "
              "output's unit", of=_num("limit", "limit on |y|", "the output's unit", lo=0.0,
                                       lo_open=True)),
        Section("autocorrelation", "autocorrelation band of the input", (
            _num("beta", "band half-width, relative to the energy", lo=0.0, hi=2.0,
                 lo_open=True),
            _num("gamma", "lag-0 band half-width (less than beta)", lo=0.0, hi=2.0,
                 lo_open=True, hi_open=True),
            _int("max_lag", "largest constrained lag (at most N - 1; default N / 2)", lo=1,
                 default=OPTIONAL),
        )),
        _num("step_bound", "trust region |u - u_bar|_inf", "the input's unit", lo=0.0,
             lo_open=True),
        _num("stop_tolerance", "E_stop of the relative_change rule", lo=0.0, hi=1.0,
             lo_open=True),
        _int("max_iterations", "most iterations", default=200, lo=1, hi=100000),
        _bool("qcqp_baseline", "also solve the Ipopt QCQP baseline", default=True),
        _choice("stop_rule", "stop rule", ("optimality", "relative_change"),
                default="relative_change"),
        _num("optimality_tolerance", "stop when the QP predicts less than this times |J|",
             default=1e-6, lo=0.0, hi=1.0, lo_open=True),
        _bool("adaptive_step", "double the bound after full steps", default=False),
        _num("max_step_bound", "largest adaptive step bound (at most 2 input_limit)",
             "the input's unit", default=OPTIONAL, lo=0.0, lo_open=True),
        _int("multistart", "starts of the design", default=1, lo=1, hi=64),
        _bool("multistart_early_stop", "stop a start that cannot beat the starts before it",
              default=False),
        Field("output_margin", "any_of", "room kept inside the output limits",
              doc="one margin for every limited output, or {output: margin}; each less "
                  "than its limit", default=OPTIONAL,
              variants=(_num("all", "one margin", "the output's unit", lo=0.0),
                        Field("per_output", "map", "a margin per limited output",
                              of=_num("margin", "margin", "the output's unit", lo=0.0)))),
        _bool("nonlinear_check", "enforce the limits on the nonlinear closed loop",
              default=True),
        _choice("warm_start", "start from the design on the linear limits, scaled into the "
                "nonlinear ones", ("none", "linear"), default="none"),
        Section("robust", "robust design over the study's prior", (
            _choice("mode", "robust mode", ROBUST_MODES.names()),
            _bool("include_design_theta", "the design theta is one more sample",
                  default=True),
        ), default=OPTIONAL),
    ), default={}),
    Section("trials", "the simulated trials", (
        _int("prelim_trials", "preliminary trials", default=10, lo=1, hi=10000),
        _int("paper_trials", "trials per input", default=10, lo=2, hi=10000),
        _int("monte_carlo", "Monte-Carlo trials", default=200, lo=0, hi=100000),
        _int("seed", "seed of the trials", default=2015, lo=0, hi=2**32 - 1),
        _num("motor_noise", "motor noise std per sample (white, held; or noise.motor)",
             "the motor noise signal's unit", default=0.0, lo=0.0),
        _int("multistarts", "starts of each fit", default=3, lo=1, hi=100),
        Section("published", "variances a publication reports", (
            Field("source", "string", "the publication"),
            Field("variances", "map", "variances per parameter",
                  of=Field("pair", "numbers", "[variance under the PRBS, variance under u*]",
                           lo=0.0, lo_open=True, length=2)),
        ), default={}, empty=True),
        _TRUTH,
    ), default={}),
    Section("lab_baselines", "further baselines scored at their largest feasible amplitude",
            tuple(_LAB_FIELDS[n] for n in LAB_SIGNALS), default={}),
    Section("robot", "the robot", (
        _num("rate", "robot sample rate (an integer multiple of 1/T; default 1/T)", "Hz",
             default=OPTIONAL, lo=0.0, hi=1e6, lo_open=True),
    ), default={}),
    Section("recordings", "recorded trials", (
        Section("c3d", "C3D files", (
            Field("channels", "map", "channels", doc="{signal: {label, unit}}",
                  of=Section("channel", "one recorded channel", (
                      Field("label", "string", "its label in the file"),
                      Field("unit", "string", "its expected unit", default=OPTIONAL),
                  ))),
            _bool("resample", "decimate an analog rate that is a multiple of 1/T",
                  default=False),
            _num("rate", "analog rate of the files (a whole multiple of 1/T; 1/T without "
                 "resample)", "Hz", doc="default: the file's rate, checked when it is read",
                 default=OPTIONAL, lo=0.0, hi=1e6, lo_open=True),
        ), default=OPTIONAL),
    ), default={}),
    _choice("estimator", "estimator", ESTIMATORS.names(),
            "; ".join(f"{n}: {ESTIMATORS.summary(n)}" for n in ESTIMATORS)
            + " (default: pem with motor noise, else nonlinear)", default=OPTIONAL),
    Section("estimation", "estimation options", (
        Field("compare", "names", "further estimators of the trials",
              choices=ESTIMATORS.names(), default=[]),
        _int("substeps", "RK4 steps per sample of the nonlinear predictor", default=2, lo=1,
             hi=64),
        _num("offset_tol", "the fits' relative-offset stop",
             doc="a fit stops, converged, once the remaining Gauss-Newton step is this "
                 "fraction of its confidence region's radius (Bates and Watts); 0: only "
                 "the numerical stops", default=1e-3, lo=0.0, hi=0.1),
    ), default={}),
    Field("prior", "any_of", "the prior of a robust design",
          doc="{cv, seed, samples} (a drawn population) or {file, samples}",
          default=OPTIONAL, variants=(_PRIOR_DRAW, _PRIOR_FILE)),
    _LAB_PRIOR,
))


def load_study(path) -> StudyConfig:
    """Load and validate a study YAML file (see studies/priess2015.yaml and :data:`STUDY`).

    The ``model`` field is a path relative to the study file (or absolute).
    """
    path = Path(path)
    r = Reader(read_yaml(path), str(path), spec=STUDY)
    r.only()
    name = r.string("name", default=path.stem)
    full, model = _study_model(r, path)
    N, T, sigma = _experiment(r.sub("experiment"), model)
    info = r.sub("information")
    scaling = info.choice("scaling")
    criterion = info.choice("criterion")
    nz = r.sub("noise")
    sigma = _noise_sensor(nz, r.sub("experiment"), model, sigma)
    b = r.sub("baseline")
    prbs = _baseline(b, N)
    d = r.sub("design")
    design = _design(d, N, criterion, b, prbs.amplitude, model)
    trials = _trials(r.sub("trials"), model, full)
    motor = _motor(nz, r.sub("trials"), model, trials, T)
    nz.done()
    lab = _lab_baselines(r.sub("lab_baselines"), N, T)
    robot_rate = _robot(r.sub("robot"), T)
    recordings = _recordings(r.sub("recordings"), model, T)
    estimator, compare, substeps, offset_tol = _estimation(r, motor is not None)
    info_noise = info.choice("noise", default="total" if estimator == "pem" else "sensor")
    if info_noise == "total" and motor is None:
        info.fail("'total' needs motor noise (noise.motor or trials.motor_noise > 0); use "
                  "'sensor'", "noise")
    info.done()
    prior = _prior(r, model, path) if r.has("prior") else None
    lab_spec, lab_prior = _lab_prior(r.sub("lab_prior"), model, trials.truth) \
        if r.has("lab_prior") else (None, None)
    if design.robust is not None and prior is None:
        d.fail("a robust design needs the study's 'prior' section (cv and seed, or a file of "
               "parameter samples)", "robust")
    r.done()
    return StudyConfig(name=name, model=model, N=N, T=T, sigma=sigma, scaling=scaling, prbs=prbs,
                       design=design, trials=trials, source=str(path), full_model=full,
                       lab_baselines=lab, robot_rate=robot_rate, recordings=recordings,
                       estimator=estimator, compare_estimators=compare, substeps=substeps,
                       offset_tol=offset_tol,
                       prior=prior, motor=motor, information_noise=info_noise,
                       lab_prior=lab_prior, lab_prior_spec=lab_spec)


def _study_model(r: Reader, path: Path) -> tuple:
    """``model``, ``estimate`` and ``held``: the model file as written and the model
    restricted to the estimated parameters."""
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
    held_r = r.sub("held")
    box = {p.name: p for p in full.params}
    held = {}
    for k in held_r.data:
        if k not in box:
            why = " (a fixed parameter of the model)" if k in full.fixed else ""
            held_r.fail(f"cannot hold {k!r}: not an estimable parameter of model "
                        f"{full.name!r} ({full.source}){why}; estimable: {full.names}", str(k))
        if k in estimate:
            held_r.fail(f"{k!r} is both estimated (field 'estimate') and held at a value", k)
        held[k] = held_r.number(k, lo=box[k].lower, hi=box[k].upper)
    return full, full.restrict(estimate, held, where=f"{path}: field 'estimate'",
                               held_source=str(path))


def _experiment(ex: Reader, model: ModelConfig) -> tuple:
    """``experiment``: (N, T, sigma)."""
    N = ex.integer("N")
    T = ex.number("T")
    sigma = _sigma(ex, model)
    ex.choice("x0")
    ex.done()
    return N, T, sigma


def _baseline(b: Reader, N: int) -> PRBSConfig:
    """``baseline``: the maximum-length PRBS (its clock at most N samples)."""
    b.choice("type")
    amplitude = b.number("amplitude")
    clock = b.integer("clock_period", hi=N)
    bits = b.integer("register_bits")
    seed = b.integer("seed", hi=2**bits - 1)
    b.done()
    return PRBSConfig(amplitude, clock, bits, seed)


def _design(d: Reader, N: int, criterion: str, b: Reader, amplitude: float,
            model: ModelConfig) -> DesignConfig:
    """``design``: the successive QP's options, limits and robust mode (``b``: the baseline,
    whose ``amplitude`` must lie inside the input limit)."""
    solver = d.choice("solver")
    input_limit = d.number("input_limit")
    if input_limit < amplitude:
        b.fail(f"value {amplitude:g} is outside the allowed range (0, {input_limit:g}] "
               "(design.input_limit)", "amplitude")
    ol = d.sub("output_limits")
    for k in ol.data:
        if k not in model.output_names:
            ol.fail(f"unknown output (misspelt?); outputs of model {model.name!r}: "
                    f"{model.output_names}", k)
    limits = {k: ol.number(k) for k in model.output_names if ol.has(k)}
    ol.done()
    ac = d.sub("autocorrelation")
    beta = ac.number("beta")
    gamma = ac.number("gamma", hi=beta)
    max_lag = ac.integer("max_lag", default=N // 2, hi=N - 1)
    ac.done()
    step = d.number("step_bound")
    stop = d.number("stop_tolerance")
    maxit = d.integer("max_iterations")
    qcqp = d.boolean("qcqp_baseline")
    stop_rule = d.choice("stop_rule")
    opt_tol = d.number("optimality_tolerance")
    adaptive = d.boolean("adaptive_step")
    max_step = d.number("max_step_bound", default=min(max(4.0, step), 2.0 * input_limit),
                        lo=min(step, 2.0 * input_limit), hi=2.0 * input_limit, lo_open=False)
    starts = d.integer("multistart")
    early = d.boolean("multistart_early_stop")
    margins = _output_margin(d, limits)
    nonlinear_check = d.boolean("nonlinear_check")
    warm = d.choice("warm_start")
    robust = _robust(d) if d.has("robust") else None
    d.done()
    return DesignConfig(criterion, solver, input_limit, limits, beta, gamma, max_lag, step, stop,
                        maxit, qcqp, stop_rule, opt_tol, adaptive, max_step, starts, margins,
                        nonlinear_check, robust, multistart_early_stop=early, warm_start=warm)


def _trials(t: Reader, model: ModelConfig, full: ModelConfig) -> TrialsConfig:
    """``trials``: counts, seed, motor noise, published variances and the virtual subject."""
    trials = TrialsConfig(
        prelim_trials=t.integer("prelim_trials"),
        paper_trials=t.integer("paper_trials"),
        monte_carlo=t.integer("monte_carlo"),
        seed=t.integer("seed"),
        motor_noise=t.number("motor_noise"),
        multistarts=t.integer("multistarts"),
        **_published(t.sub("published"), full),
        truth=_truth(t, model),
    )
    if trials.motor_noise > 0 and model.motor_noise_signal is None:
        t.fail(f"model {model.name!r} ({model.source}) names no motor_noise signal; "
               "motor noise needs one", "motor_noise")
    t.done()
    return trials


def _estimation(r: Reader, has_motor: bool) -> tuple:
    """``estimator`` and ``estimation``: (estimator, compared estimators, substeps,
    offset_tol); the estimator defaults to 'pem' when the subject has motor noise, else
    'nonlinear'."""
    estimator = r.choice("estimator", default="pem" if has_motor else "nonlinear")
    if estimator == "pem" and not has_motor:
        r.fail("'pem' needs the subject's motor noise (noise.motor or trials.motor_noise > 0): "
               "without it use 'nonlinear'", "estimator")
    es = r.sub("estimation")
    compare = tuple(es.names("compare"))
    allowed = list(ESTIMATORS.names())
    for k in compare:
        if k not in allowed or k == estimator:
            es.fail(f"{k!r} is not allowed: list estimators other than the study's "
                    f"estimator {estimator!r}, from {allowed}", "compare")
    substeps = es.integer("substeps")
    offset_tol = es.number("offset_tol")
    es.done()
    return estimator, compare, substeps, offset_tol


def _noise_sensor(nz: Reader, ex: Reader, model: ModelConfig, sigma: tuple) -> tuple:
    """``noise.sensor`` (instead of ``experiment.sigma``): the sensor std per measured
    output."""
    if not nz.has("sensor"):
        return sigma
    if ex.has("sigma"):
        nz.fail("is given twice: give the sensor noise either here or in experiment.sigma",
                "sensor")
    return _sigma(nz, model, key="sensor")


def _motor(nz: Reader, t: Reader, model: ModelConfig, trials: TrialsConfig,
           T: float) -> MotorNoise | None:
    """``noise.motor`` {psd, unit, time_constant}, or ``trials.motor_noise`` (a per-sample
    std of white held noise, psd = 2 T std^2); None without motor noise."""
    if not nz.has("motor"):
        return MotorNoise.from_std(trials.motor_noise, T) if trials.motor_noise > 0 else None
    mr = nz.sub("motor")
    if trials.motor_noise > 0:
        t.fail("is given twice: give the motor noise either here (a per-sample std) or as "
               "noise.motor (a spectral density)", "motor_noise")
    if model.motor_noise_signal is None:
        mr.fail(f"model {model.name!r} ({model.source}) names no motor_noise signal; motor "
                "noise needs one", "psd")
    psd = mr.number("psd")
    want = f"{model.motor_noise_unit}^2/Hz" if model.motor_noise_unit else None
    unit = mr.string("unit") if mr.has("unit") else None
    if unit is None:
        mr.fail(f"is missing: psd needs its unit ({want or 'the signal unit^2/Hz'})", "unit")
    if want is not None and unit.replace(" ", "") != want.replace(" ", ""):
        mr.fail(f"{unit!r} is not the unit of a spectral density of the model's motor noise "
                f"signal ({model.motor_noise_unit}): use {want!r}", "unit")
    tc = mr.number("time_constant")
    if tc > 0 and not tc >= T / 50:
        mr.fail(f"value {tc:g} s is outside the allowed range: 0 (white) or at least T/50 = "
                f"{T / 50:g} s", "time_constant")
    mr.done()
    return MotorNoise(psd, tc) if psd > 0 else None


def _sigma(ex: Reader, model: ModelConfig, key: str = "sigma") -> tuple:
    """Sensor noise per measured output: the study's ``experiment.sigma`` (a number for
    every channel, or a mapping per channel), else the model's ``noise``."""
    measured = [model.output(m) for m in model.measured]
    if ex.has(key) and isinstance(ex.data[key], dict):
        sr = ex.sub(key)
        vals = tuple(sr.number(o.name) if sr.has(o.name) or o.noise is None
                     else o.noise for o in measured)
        sr.done()
        return vals
    if ex.has(key):
        s = ex.number(key)
        return tuple(s for _ in measured)
    missing = [o.name for o in measured if o.noise is None]
    if missing:
        ex.fail(f"is missing: the model gives no noise for the measured output {missing[0]!r}",
                key)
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


def _cv_of(p: Reader, model: ModelConfig, missing=None):
    """``cv``: one number, or {parameter: cv} (``missing``: the CV of a parameter not
    given; None: only the given ones, as a dict)."""
    if p.has("cv") and isinstance(p.data["cv"], dict):
        cr = p.sub("cv")
        for k in cr.data:
            if k not in model.names:
                cr.fail(f"unknown parameter; estimated parameters: {model.names}", str(k))
        if missing is None:
            cv = {k: cr.number(k) for k in model.names if cr.has(k)}
        else:
            cv = tuple(cr.number(n) if cr.has(n) else missing for n in model.names)
        cr.done()
        return cv
    c = p.number("cv")
    return c if missing is None else tuple(c for _ in model.names)


def _truth(t: Reader, model: ModelConfig) -> TruthConfig:
    """``trials.truth``: ``nominal`` (default), ``{param: value}`` for every estimated
    parameter, or ``{draw: {cv: c | {param: c}, seed: int}}``; the subject must be stable."""
    raw = t.raw("truth")
    if raw == "nominal":
        return TruthConfig()
    if not isinstance(raw, dict):
        t.fail(f"expected 'nominal', a mapping {{parameter: value}} of every estimated "
               f"parameter {model.names}, or {{draw: {{cv: ..., seed: ...}}}}; got {raw!r}",
               "truth")
    tr = t.sub("truth")
    if "draw" in raw:
        tr.only(("draw",))
        d = tr.variant("draw").sub("draw")
        seed = d.integer("seed")
        if not d.has("cv"):
            return _population_truth(d, model, seed)
        cv = _cv_of(d, model)
        d.done()
        try:
            c = cv_vector(model, cv)
            theta = draw_subjects(model, c, 1, seed)[0]
        except PopulationError as exc:
            d.fail(str(exc))
        return TruthConfig("draw", tuple(map(float, theta)), tuple(map(float, c)), seed)
    tr = tr.variant("values")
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


def _population_truth(d: Reader, model: ModelConfig, seed: int) -> TruthConfig:
    """``trials.truth: {draw: {seed}}``: the first subject of the model's population."""
    if model.population is None:
        d.fail(f"model {model.name!r} ({model.source}) has no 'population' section: give "
               "cv (a log-normal population around the nominal)", "cv")
    d.done()
    try:
        dr = draw_population(model, 1, seed)
    except PopulationError as exc:
        d.fail(str(exc))
    pop = model.population
    qs = tuple((q.name, float(v), q.unit)
               for q, v in zip(pop.quantities, np.exp(dr.log_quantities[0])))
    return TruthConfig("population", tuple(map(float, dr.theta[0])), (), seed, qs)


def _robust(d: Reader) -> RobustConfig:
    """``design.robust``: ``{mode: expected | worst_case, include_design_theta: bool}``."""
    rb = d.sub("robust")
    out = RobustConfig(rb.choice("mode"), rb.boolean("include_design_theta"))
    rb.done()
    return out


def _prior(r: Reader, model: ModelConfig, path: Path) -> PriorConfig:
    """``prior``: ``{cv: c | {param: c}, seed: int, samples: K}`` or ``{file: F, samples: K}``.

    A drawn prior is validated here (the CV range); a file is only named here and read
    when a design uses it (it may be written by an earlier stage, e.g. prelim/estimates.csv).
    """
    p = r.sub("prior")
    if p.has("file"):
        p = p.variant("file")
        p.only()
        rel = p.string("file")
        f = Path(rel) if Path(rel).is_absolute() else path.parent / rel
        out = PriorConfig("file", p.integer("samples"), file=str(f), safety=_safety(p, None))
        p.done()
        return out
    p = p.variant("draw")
    if p.has("cv"):
        cv = _cv_of(p, model, missing=0.0)
    elif model.population is None:
        p.fail(f"model {model.name!r} ({model.source}) has no 'population' section: give "
               "cv (a log-normal population around the nominal)", "cv")
    else:
        cv = ()
    seed = p.integer("seed")
    out = PriorConfig("draw", p.integer("samples"), cv, seed, safety=_safety(p, seed))
    p.done()
    return out


def _lab_prior(lp: Reader, model: ModelConfig, truth: TruthConfig) -> tuple:
    """``lab_prior``: (its spec, the Gaussian prior of the study's subject or None)."""
    pop = model.population
    measured = []
    own = {n: v for n, v, _ in truth.quantities}
    ms = lp.sub("measured")
    for qname, e in lp.items("measured"):
        if pop is None:
            lp.fail(f"model {model.name!r} ({model.source}) has no 'population' section, so "
                    "no quantity to measure; give direct 'values'", "measured")
        if qname not in pop.quantity_names:
            ms.fail(f"unknown quantity; the population's quantities: {pop.quantity_names}",
                    qname)
        value = e.number("value") if e.has("value") else None
        if value is None and qname not in own:
            e.fail("is missing: give the measured value (it may be left out only when "
                   "trials.truth is drawn from the model's population: the subject's own)",
                   "value")
        measured.append((qname, value, e.number("std")))
        e.done()
    values = []
    vs = lp.sub("values")
    for n, e in lp.items("values"):
        if n not in model.names:
            vs.fail(f"not an estimated parameter; estimated: {model.names}", n)
        p = model.params[model.names.index(n)]
        values.append((n, e.number("value", lo=p.lower, hi=p.upper), e.number("cv")))
        e.done()
    params = tuple(lp.names("parameters")) if lp.has("parameters") else None
    for n in params or ():
        if n not in model.names:
            lp.fail(f"{n!r} is not an estimated parameter; estimated: {model.names}",
                    "parameters")
    lp.done()
    spec = LabPriorSpec(tuple(measured), params, tuple(values))
    try:
        return spec, spec.prior(model, own)
    except ValueError as exc:
        lp.fail(str(exc))


def _safety(p: Reader, prior_seed: int | None) -> "SafetyConfig | None":
    """``prior.safety``: ``{samples: M, seed: S, level: L}`` (see :class:`SafetyConfig`);
    ``prior_seed`` None: a file prior (no draws, no seed)."""
    if not p.has("safety"):
        return None
    s = p.sub("safety")
    if prior_seed is None:
        s.only()
        samples = s.integer("samples")
        seed = None
    else:
        samples = s.integer("samples")
        seed = s.integer("seed") if s.has("seed") else prior_seed + 1
    level = s.number("level")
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
        out = {k: (m.number(k, hi=v, hi_open=True) if m.has(k) else 0.0)
               for k, v in limits.items()}
        m.done()
        return out
    if not limits:
        d.fail("there is no output limit to take a margin off (design.output_limits is empty)",
               "output_margin")
    # one number for every limited output, each in its own unit
    value = d.number("output_margin", hi=min(limits.values()), hi_open=True)
    return {k: value for k in limits}


def _lab_baselines(lb: Reader, N: int, T: float) -> LabBaselinesConfig:
    """``lab_baselines``: the PRTS and the multisine, each optional."""
    prts = multisine = None
    if lb.has("prts"):
        p = lb.sub("prts")
        digits = p.integer("register_digits")
        prts = PRTSConfig(clock_period=p.integer("clock_period", hi=N),
                          register_digits=digits,
                          seed=p.integer("seed", hi=3**digits - 1))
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
                                    m.integer("crest_iterations"), m.boolean("odd_only"))
        m.done()
    lb.done()
    return LabBaselinesConfig(prts, multisine)


def _robot(rb: Reader, T: float) -> float | None:
    """``robot.rate``: the robot's sample rate in Hz (an integer multiple of 1/T), or None."""
    robot_rate = rb.number("rate") if rb.has("rate") else None
    if robot_rate is not None:
        ratio = robot_rate * T
        if abs(ratio - round(ratio)) > 1e-9 * max(ratio, 1.0) or round(ratio) < 1:
            rb.fail(f"value {robot_rate:g} Hz is not an integer multiple of 1/T = {1 / T:g} Hz "
                    "(the input is held for whole robot samples)", "rate")
    rb.done()
    return robot_rate


def _recordings(rec: Reader, model: ModelConfig, T: float) -> RecordingsConfig:
    """``recordings.c3d``: the channel of each model signal in the C3D files, checked here
    (not only when a file is read): the model's input and every measured output, each
    a label of its own that is not empty, a known unit, and an analog ``rate`` that is
    a whole multiple of 1/T (1/T itself without ``resample``)."""
    channels, resample, rate = {}, False, None
    if rec.has("c3d"):
        c = rec.sub("c3d")
        ch = c.sub("channels")
        signals = recorded_signals(model)
        for key in ch.data:
            if key not in signals:
                ch.fail(f"unknown signal; the C3D channels map the model's input and its "
                        f"measured outputs: {list(signals)}", str(key))
        for key in signals:
            if key not in ch.data:
                ch.fail(f"is missing: a C3D trial needs the input and every measured output "
                        f"{list(signals)}", key)
        taken = {}
        for key, target in signals.items():
            channels[key] = _channel(ch.sub(key), key, target, taken, model)
        ch.done(allowed_extra=tuple(channels))
        resample = c.boolean("resample")
        rate = _c3d_rate(c, T, resample) if c.has("rate") else None
        c.done()
    rec.done()
    return RecordingsConfig(channels, resample, rate)


def _channel(e: Reader, key: str, target: str | None, taken: dict,
             model: ModelConfig) -> ChannelSpec:
    """``recordings.c3d.channels.<key>``: its label (not empty, not another signal's) and
    its unit (one of :data:`oed.app.recordings.UNITS` for the signal's SI unit)."""
    label = e.string("label").strip()
    if not label:
        e.fail("is empty: give the label of the signal's analog channel in the C3D files",
               "label")
    if label in taken:
        e.fail(f"{label!r} is already the channel of {taken[label]!r} (recordings.c3d."
               f"channels.{taken[label]}.label); each signal needs a channel of its own",
               "label")
    taken[label] = key
    if target is None:
        unit = model.input_unit if key == model.input_name else model.output(key).unit
        e.fail(f"the model gives {key!r} in {unit!r}; C3D channels are read for signals in "
               f"{sorted(UNITS)}", "label")
    unit = e.string("unit") if e.has("unit") else None
    if unit is not None and unit_factor(unit, target) is None:
        e.fail(f"unknown unit {unit!r}; allowed for {target}: {sorted(UNITS[target])}", "unit")
    e.done()
    return ChannelSpec(label, unit)


def _c3d_rate(c: Reader, T: float, resample: bool) -> float:
    """``recordings.c3d.rate``: the analog rate of the files, a whole multiple of 1/T."""
    rate = c.number("rate")
    ratio = rate * T
    r = round(ratio)
    if r < 1 or abs(ratio - r) > 1e-9 * max(ratio, 1.0):
        c.fail(f"value {rate:g} Hz is not a whole multiple of 1/T = {1 / T:g} Hz (rate * T = "
               f"{ratio:g}; each sample must span whole analog frames)", "rate")
    if r != 1 and not resample:
        c.fail(f"value {rate:g} Hz is {r} frames per sample; allowed without "
               f"recordings.c3d.resample: 1/T = {1 / T:g} Hz (set resample: true to decimate)",
               "rate")
    return rate
