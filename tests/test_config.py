"""Tests of oed.app.config: the shipped files load with the spec's values, and every kind of
bad file is a ConfigError that names the file and the field."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from oed.app.config import ConfigError, load_model, load_study, load_theta

REPO = Path(__file__).resolve().parents[1]
MODEL_FILE = REPO / "models" / "seated_balance.yaml"
STUDY_FILE = REPO / "studies" / "priess2015.yaml"

SPEC_TABLE = {  # name: (nominal, lower, upper), seated-balance-model.md
    "K1": (-330, -1000, -50), "K2": (-430, -1500, -50), "K3": (-85, -400, -5),
    "K4": (-125, -500, -5), "J1": (2.5, 0.5, 8), "J2": (2.0, 0.5, 8), "l1": (0.10, 0.02, 0.30),
    "l12": (0.25, 0.10, 0.50), "l2": (0.30, 0.10, 0.60), "tau": (0.08, 0.02, 0.20),
    "T_w": (0.10, 0.02, 0.40),
}
SPEC_FIXED = {"g": 9.81, "M1": 40.0, "M2": 40.0, "k_h": 100.0, "c_h": 10.0, "k_r": 100.0, "c_r": 20.0}
#: The estimated parameters in the spec's (the paper's Table 1) order.
PARAMETER_ORDER = ("K1", "K2", "K3", "K4", "J1", "J2", "l1", "l12", "l2", "tau", "T_w")


# --------------------------------------------------------------------------- helpers
def base_model():
    return yaml.safe_load(MODEL_FILE.read_text())


def base_study():
    """The reference study as a dict, its noise in the ``noise`` section (motor noise as a
    spectral density, the pem estimator, the full-noise information)."""
    d = yaml.safe_load(STUDY_FILE.read_text())
    d["model"] = str(MODEL_FILE)
    if "noise" not in d:
        q = d["trials"].pop("motor_noise", 0.0)
        d["noise"] = {"sensor": d["experiment"].pop("sigma"),
                      "motor": {"psd": 2 * d["experiment"]["T"] * q * q, "unit": "Nm^2/Hz"}}
        d["estimator"] = "pem"
        d["information"]["noise"] = "total"
    return d


def write(tmp_path, data, name="bad.yaml"):
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else yaml.safe_dump(data, sort_keys=False))
    return p


def expect_error(loader, path, *fragments):
    with pytest.raises(ConfigError) as exc:
        loader(path)
    msg = str(exc.value)
    assert str(path) in msg, msg
    for f in fragments:
        assert f in msg, f"{f!r} not in {msg!r}"
    return msg


# --------------------------------------------------------------------------- shipped files
def test_model_file_matches_spec(model_cfg):
    assert model_cfg.names == list(PARAMETER_ORDER)
    assert list(PARAMETER_ORDER) == ["K1", "K2", "K3", "K4", "J1", "J2", "l1", "l12", "l2", "tau", "T_w"]
    for i, n in enumerate(PARAMETER_ORDER):
        nom, lo, hi = SPEC_TABLE[n]
        assert model_cfg.nominal[i] == nom and model_cfg.lower[i] == lo and model_cfg.upper[i] == hi
    assert model_cfg.fixed == SPEC_FIXED
    delay = [b for b in model_cfg.blocks if b.type == "delay"]
    assert len(delay) == 1 and delay[0].fields["pade_order"] == 5
    assert model_cfg.output_names == ["a1", "a2", "delta", "u_h"]
    assert model_cfg.measured == ["a1", "a2"] and model_cfg.input_name == "u"
    assert model_cfg.output("a1").stops == 0.26
    assert np.all(model_cfg.lower < model_cfg.nominal) and np.all(model_cfg.nominal < model_cfg.upper)


def test_study_file_loads():
    s = load_study(STUDY_FILE)
    assert (s.N, s.T, s.sigma, s.scaling) == (300, 0.1, (0.003, 0.003), "relative")
    assert s.Sigma == 0.003 and s.noise == 0.003
    assert s.model.names == list(PARAMETER_ORDER)
    assert (s.prbs.amplitude, s.prbs.clock_period, s.prbs.register_bits, s.prbs.seed) == (6.0, 5, 6, 1)
    d = s.design
    assert d.criterion == "A" and d.solver == "dual" and d.input_limit == 8.0
    assert s.estimator == "pem" and s.information_noise == "total"
    assert s.motor.psd == pytest.approx(0.2) and s.motor.time_constant == 0.0
    assert s.motor.std(s.T) == pytest.approx(1.0)
    assert d.output_limits == {"a1": 0.26, "a2": 0.26, "delta": 0.5, "u_h": 60.0}
    assert (d.beta, d.gamma, d.max_lag) == (0.1, 0.01, 150)
    assert (d.step_bound, d.stop_tolerance) == (0.5, 1e-3)
    assert s.trials.prelim_trials == 10 and s.trials.paper_trials == 10


def test_roundtrip_of_base_dicts(tmp_path):
    """The helpers' unmodified dicts load (so every failure below is due to its mutation)."""
    load_model(write(tmp_path, base_model(), "m.yaml"))
    load_study(write(tmp_path, base_study(), "s.yaml"))


# --------------------------------------------------------------------------- bad model files
def _mut(f):
    d = base_model()
    f(d)
    return d


def _param(d, name):
    return d["parameters"][name]


def _block(d, name):
    return next(b for b in d["loop"] if b["name"] == name)


BAD_MODELS = [
    ("missing fixed value", lambda d: _param(d, "g").pop("value"), ["parameters.g.lower", "missing"]),
    ("missing nominal", lambda d: _param(d, "K1").pop("nominal"), ["parameters.K1.nominal", "missing"]),
    ("missing section", lambda d: d.pop("parameters"), ["'parameters'", "missing"]),
    ("no estimable parameter", lambda d: d.update(parameters={
        k: ({"value": v["nominal"]} if "nominal" in v else v) for k, v in d["parameters"].items()}),
     ["'parameters'", "no estimable"]),
    ("misspelt field", lambda d: _param(d, "J1").update(nomnal=_param(d, "J1")["nominal"]),
     ["parameters.J1.nomnal", "unknown"]),
    ("misspelt fixed field", lambda d: _param(d, "c_h").update(vaule=1.0), ["parameters.c_h.vaule"]),
    ("misspelt top level", lambda d: d.update(lop=d.pop("loop")), ["'lop'", "unknown"]),
    ("misspelt block field", lambda d: _block(d, "delay").update(pade_ordr=5),
     ["loop[2].pade_ordr", "unknown"]),
    ("out-of-range nominal", lambda d: _param(d, "K1").update(nominal=-2000.0),
     ["parameters.K1.nominal", "-2000", "outside the allowed range", "[-1000, -50]"]),
    ("out-of-range nominal high", lambda d: _param(d, "tau").update(nominal=0.5),
     ["parameters.tau.nominal", "[0.02, 0.2]"]),
    ("lower > upper", lambda d: _param(d, "J1").update(lower=8.0, upper=0.5), ["parameters.J1.lower"]),
    ("lower == upper", lambda d: _param(d, "l2").update(lower=0.3, upper=0.3), ["parameters.l2.lower"]),
    ("box contains zero", lambda d: _param(d, "K3").update(upper=5.0), ["parameters.K3.lower", "contains 0"]),
    ("box starts at zero", lambda d: _param(d, "l1").update(lower=0.0), ["parameters.l1.lower"]),
    ("negative mass", lambda d: _param(d, "M1").update(value=-400.0),
     ["mechanics.kinetic", "not positive definite"]),
    ("string number", lambda d: _param(d, "J2").update(nominal="two"), ["parameters.J2.nominal", "number"]),
    ("bool number", lambda d: _param(d, "J2").update(nominal=True), ["parameters.J2.nominal", "number"]),
    ("nan", lambda d: _param(d, "J2").update(nominal=float("nan")), ["parameters.J2.nominal"]),
    ("entry not a mapping", lambda d: d["parameters"].update(K1=5), ["parameters.K1", "mapping"]),
    ("parameters not a mapping", lambda d: d.update(parameters=[1, 2, 3]), ["'parameters'", "mapping"]),
    ("pade order zero", lambda d: _block(d, "delay").update(pade_order=0), ["loop[2].pade_order"]),
    ("pade order too high", lambda d: _block(d, "delay").update(pade_order=9), ["loop[2].pade_order"]),
    ("pade order float", lambda d: _block(d, "delay").update(pade_order=2.5),
     ["loop[2].pade_order", "integer"]),
    ("unit not a string", lambda d: _param(d, "K1").update(unit=3), ["parameters.K1.unit"]),
    # expressions: the file, the field and the token
    ("misspelt symbol in the kinetic energy",
     lambda d: d["mechanics"].update(kinetic=d["mechanics"]["kinetic"].replace("l12", "l13")),
     ["mechanics.kinetic", "unknown name 'l13'"]),
    ("misspelt symbol in a force", lambda d: d["mechanics"]["forces"].update(a2="tau_L5"),
     ["mechanics.forces.a2", "unknown name 'tau_L5'"]),
    ("block input nothing produces", lambda d: _block(d, "delay").update(input="vv"),
     ["loop[2].input", "unknown name 'vv'"]),
    ("gain of an unknown signal", lambda d: _block(d, "human_gains")["gains"].update(da3="K4"),
     ["loop[1].gains.da3", "unknown signal 'da3'"]),
    ("signal in a parameter field", lambda d: _block(d, "muscle").update(time_constant="T_w*a1"),
     ["loop[3].time_constant", "unknown name 'a1'"]),
    ("disallowed call", lambda d: d["mechanics"].update(potential="__import__('os')"),
     ["mechanics.potential", "disallowed function"]),
    ("attribute access", lambda d: d["mechanics"].update(potential="g.real"),
     ["mechanics.potential", "disallowed construct 'g.real'"]),
    ("does not parse", lambda d: d["mechanics"].update(potential="g*(M1 + "),
     ["mechanics.potential", "does not parse"]),
    ("comparison", lambda d: d["outputs"]["delta"].update(expression="a2 > a1"),
     ["outputs.delta.expression", "disallowed construct"]),
    ("signal produced twice", lambda d: _block(d, "muscle").update(output="v"),
     ["loop[3].output", "already defined"]),
    ("name clash with a parameter", lambda d: _block(d, "human_gains").update(output="K1"),
     ["loop[1].output", "already defined as a parameter"]),
    ("missing force", lambda d: d["mechanics"]["forces"].pop("a2"), ["mechanics.forces.a2", "missing"]),
    ("force of an unknown coordinate", lambda d: d["mechanics"]["forces"].update(a3="u"),
     ["mechanics.forces.a3", "unknown"]),
    ("unknown block type", lambda d: _block(d, "muscle").update(type="pid"), ["loop[3].type", "pid"]),
    ("nothing measured", lambda d: [(o.pop("measured", None), o.pop("noise", None))
                                    for o in d["outputs"].values()],
     ["'outputs'", "measured"]),
    ("noise on an unmeasured output", lambda d: d["outputs"]["delta"].update(noise=0.1),
     ["outputs.delta.noise"]),
    ("unknown motor-noise signal", lambda d: d["motor_noise"].update(signal="w9"),
     ["motor_noise.signal", "w9"]),
]


@pytest.mark.parametrize("label,mutate,fragments", BAD_MODELS, ids=[b[0] for b in BAD_MODELS])
def test_bad_model_file(tmp_path, label, mutate, fragments):
    path = write(tmp_path, _mut(mutate))
    msg = expect_error(load_model, path, *fragments)
    assert "\n" not in msg                     # one line


def test_model_not_a_mapping(tmp_path):
    expect_error(load_model, write(tmp_path, "- 1\n- 2\n"), "top level", "mapping")
    expect_error(load_model, write(tmp_path, "", "empty.yaml"), "mapping")


def test_model_invalid_yaml(tmp_path):
    path = write(tmp_path, "name: x\nparameters: {g: {value: 9.81\nloop: [\n")
    expect_error(load_model, path, "invalid YAML")


def test_model_missing_file(tmp_path):
    expect_error(load_model, tmp_path / "nope.yaml", "cannot read")


def test_defaults(tmp_path):
    d = base_model()
    d.pop("name")
    for k in d["parameters"]:
        d["parameters"][k].pop("unit")
    _block(d, "delay").pop("pade_order")
    cfg = load_model(write(tmp_path, d, "plain.yaml"))
    assert cfg.name == "plain" and "pade_order" not in cfg.blocks[2].fields
    from oed.model.closed_loop import build_model
    assert build_model(cfg).n_states == 10          # the default Pade order is 5


# --------------------------------------------------------------------------- estimated subset
def test_restrict_to_the_gains(model_cfg):
    sub = model_cfg.restrict(["K1", "K2", "K3", "K4", "tau", "T_w"], {"J1": 3.0})
    assert sub.names == ["K1", "K2", "K3", "K4", "tau", "T_w"]
    assert sub.fixed["J1"] == 3.0 and sub.fixed["l2"] == 0.30      # held: given / nominal
    assert sub.fixed["g"] == 9.81
    np.testing.assert_array_equal(sub.nominal, [-330, -430, -85, -125, 0.08, 0.10])


def test_study_estimate_subset(tmp_path):
    d = base_study()
    d["estimate"] = ["K1", "K2", "K3", "K4", "tau", "T_w"]
    d["held"] = {"J2": 2.2}
    s = load_study(write(tmp_path, d, "s.yaml"))
    assert s.model.names == ["K1", "K2", "K3", "K4", "tau", "T_w"]
    assert s.model.fixed["J2"] == 2.2 and s.full_model.names == list(PARAMETER_ORDER)


BAD_SUBSETS = [
    ("unknown parameter", {"estimate": ["K1", "K9"]}, ["field 'estimate'", "'K9'", "not an estimable"]),
    ("a fixed parameter", {"estimate": ["K1", "g"]}, ["'g'", "fixed parameter"]),
    ("listed twice", {"estimate": ["K1", "K1"]}, ["'estimate'", "twice"]),
    ("empty", {"estimate": []}, ["'estimate'", "at least one"]),
    ("held and estimated", {"estimate": ["K1"], "held": {"K1": -300.0}},
     ["field 'held.K1'", "both"]),
    ("held outside its box", {"estimate": ["K1"], "held": {"J1": 9.0}},
     ["field 'held.J1'", "9", "[0.5, 8]"]),
    ("held unknown", {"estimate": ["K1"], "held": {"M9": 9.0}},
     ["field 'held.M9'", "'M9'", "not an estimable"]),
    ("held fixed", {"estimate": ["K1"], "held": {"g": 9.0}},
     ["field 'held.g'", "fixed parameter"]),
]


@pytest.mark.parametrize("label,extra,fragments", BAD_SUBSETS, ids=[b[0] for b in BAD_SUBSETS])
def test_bad_estimate_subset(tmp_path, label, extra, fragments):
    d = base_study()
    d.update(extra)
    expect_error(load_study, write(tmp_path, d), *fragments)


# --------------------------------------------------------------------------- check_theta, load_theta
def test_check_theta(model_cfg):
    th = model_cfg.check_theta(model_cfg.nominal.tolist())
    np.testing.assert_array_equal(th, model_cfg.nominal)
    model_cfg.check_theta(model_cfg.lower)                    # the bounds are inside
    model_cfg.check_theta(model_cfg.upper)
    bad = model_cfg.nominal.copy()
    bad[PARAMETER_ORDER.index("l12")] = 0.7
    with pytest.raises(ConfigError, match=r"field 'l12'.*0\.7.*\[0\.1, 0\.5\]"):
        model_cfg.check_theta(bad, where="probe")
    with pytest.raises(ConfigError, match="expected 11"):
        model_cfg.check_theta(model_cfg.nominal[:10])
    bad[PARAMETER_ORDER.index("l12")] = np.inf
    with pytest.raises(ConfigError):
        model_cfg.check_theta(bad)


def _theta_dict(cfg):
    return dict(zip(cfg.names, cfg.nominal.tolist()))


def test_load_theta_good(tmp_path, model_cfg):
    np.testing.assert_array_equal(load_theta("nominal", model_cfg), model_cfg.nominal)
    np.testing.assert_array_equal(load_theta(None, model_cfg), model_cfg.nominal)
    d = _theta_dict(model_cfg)
    d["J1"] = 3.0
    p = tmp_path / "t.json"
    p.write_text(json.dumps(d))
    th = load_theta(str(p), model_cfg)
    assert th[PARAMETER_ORDER.index("J1")] == 3.0
    p2 = tmp_path / "t2.json"
    p2.write_text(json.dumps({"theta": d, "cost": 1.0}))
    np.testing.assert_array_equal(load_theta(p2, model_cfg), th)


def _bad_theta(tmp_path, model_cfg, content, *fragments):
    p = tmp_path / "theta.json"
    p.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(ConfigError) as exc:
        load_theta(str(p), model_cfg)
    msg = str(exc.value)
    assert str(p) in msg, msg
    for f in fragments:
        assert f in msg, (f, msg)


def test_load_theta_bad(tmp_path, model_cfg):
    d = _theta_dict(model_cfg)
    _bad_theta(tmp_path, model_cfg, "{not json", "JSON")
    _bad_theta(tmp_path, model_cfg, [1, 2, 3], "JSON object")
    _bad_theta(tmp_path, model_cfg, {k: v for k, v in d.items() if k != "tau"}, "'tau'", "missing")
    _bad_theta(tmp_path, model_cfg, {**d, "K9": 1.0}, "'K9'", "unknown")
    _bad_theta(tmp_path, model_cfg, {**d, "J1": "big"}, "'J1'", "number")
    _bad_theta(tmp_path, model_cfg, {**d, "J1": True}, "'J1'", "number")
    _bad_theta(tmp_path, model_cfg, {**d, "K2": 10.0}, "'K2'", "outside the allowed range")
    with pytest.raises(ConfigError, match="cannot read"):
        load_theta(str(tmp_path / "absent.json"), model_cfg)


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_load_theta_names_the_key_and_line_of_a_nan(tmp_path, model_cfg, literal):
    d = _theta_dict(model_cfg)
    text = json.dumps({"theta": d}, indent=2).replace(repr(d["J2"]), literal)
    line = next(i for i, ln in enumerate(text.splitlines(), 1) if literal in ln)
    assert line == 8
    _bad_theta(tmp_path, model_cfg, text, "line 8", "field 'theta.J2'", literal,
               "not a JSON number")
    # a string that reads "NaN" is no number either, but the literal is what is named
    text = json.dumps({"note": "NaN", **d}, indent=1).replace(repr(d["l1"]), literal)
    _bad_theta(tmp_path, model_cfg, text, "line 9", "field 'l1'")


# --------------------------------------------------------------------------- bad study files
def _smut(f):
    d = base_study()
    f(d)
    return d


BAD_STUDIES = [
    ("gamma == beta", lambda d: d["design"]["autocorrelation"].update(gamma=0.1),
     ["design.autocorrelation.gamma"]),
    ("gamma > beta", lambda d: d["design"]["autocorrelation"].update(gamma=0.5),
     ["design.autocorrelation.gamma", "outside"]),
    ("gamma zero", lambda d: d["design"]["autocorrelation"].update(gamma=0.0),
     ["design.autocorrelation.gamma"]),
    ("unknown solver", lambda d: d["design"].update(solver="cplex"), ["design.solver", "cplex"]),
    ("unknown scaling", lambda d: d["information"].update(scaling="log"), ["information.scaling"]),
    ("unknown criterion", lambda d: d["information"].update(criterion="X"), ["information.criterion"]),
    ("missing model", lambda d: d.pop("model"), ["'model'", "missing"]),
    ("model file absent", lambda d: d.update(model="../nowhere/model.yaml"), ["'model'", "does not exist"]),
    ("missing N", lambda d: d["experiment"].pop("N"), ["experiment.N", "missing"]),
    ("N too small", lambda d: d["experiment"].update(N=3), ["experiment.N"]),
    ("N not an integer", lambda d: d["experiment"].update(N=30.5), ["experiment.N", "integer"]),
    ("T zero", lambda d: d["experiment"].update(T=0.0), ["experiment.T"]),
    ("sigma negative", lambda d: d["experiment"].update(sigma=-0.003), ["experiment.sigma"]),
    ("misspelt experiment field", lambda d: d["experiment"].update(sigmaa=1.0), ["experiment.sigmaa"]),
    ("x0 other", lambda d: d["experiment"].update(x0="random"), ["experiment.x0"]),
    ("amplitude above input limit", lambda d: d["baseline"].update(amplitude=9.0), ["baseline.amplitude"]),
    ("prbs seed zero", lambda d: d["baseline"].update(seed=0), ["baseline.seed"]),
    ("prbs seed too large", lambda d: d["baseline"].update(seed=64), ["baseline.seed"]),
    ("clock period above N", lambda d: d["baseline"].update(clock_period=301), ["baseline.clock_period"]),
    ("baseline type", lambda d: d["baseline"].update(type="chirp"), ["baseline.type"]),
    ("extra output limit", lambda d: d["design"]["output_limits"].update(a3=1.0),
     ["design.output_limits.a3", "unknown output"]),
    ("output limit negative", lambda d: d["design"]["output_limits"].update(u_h=-1.0),
     ["design.output_limits.u_h"]),
    ("sigma of an unknown output", lambda d: d["experiment"].update(sigma={"a3": 0.01}),
     ["experiment.sigma.a3", "unknown"]),
    ("max_lag >= N", lambda d: d["design"]["autocorrelation"].update(max_lag=300),
     ["design.autocorrelation.max_lag"]),
    ("step bound zero", lambda d: d["design"].update(step_bound=0.0), ["design.step_bound"]),
    ("stop tolerance above one", lambda d: d["design"].update(stop_tolerance=2.0), ["design.stop_tolerance"]),
    ("qcqp not bool", lambda d: d["design"].update(qcqp_baseline="yes"), ["design.qcqp_baseline"]),
    ("paper trials one", lambda d: d["trials"].update(paper_trials=1), ["trials.paper_trials"]),
    ("misspelt top level", lambda d: d.update(trails=d.pop("trials")), ["'trails'"]),
    ("section not a mapping", lambda d: d.update(design=[1, 2]), ["'design'", "mapping"]),
    ("motor psd negative", lambda d: d["noise"]["motor"].update(psd=-0.1), ["noise.motor.psd"]),
    ("motor psd not finite", lambda d: d["noise"]["motor"].update(psd=float("nan")),
     ["noise.motor.psd"]),
    ("motor psd without unit", lambda d: d["noise"]["motor"].pop("unit"),
     ["noise.motor.unit", "missing", "Nm^2/Hz"]),
    ("motor psd in another unit", lambda d: d["noise"]["motor"].update(unit="Nm/Hz"),
     ["noise.motor.unit", "Nm^2/Hz"]),
    ("motor time constant negative", lambda d: d["noise"]["motor"].update(time_constant=-1.0),
     ["noise.motor.time_constant"]),
    ("motor time constant below T/50", lambda d: d["noise"]["motor"].update(time_constant=1e-4),
     ["noise.motor.time_constant", "T/50"]),
    ("sensor noise twice", lambda d: d["experiment"].update(sigma=0.003),
     ["noise.sensor", "twice", "experiment.sigma"]),
    ("sensor noise negative", lambda d: d["noise"].update(sensor=-0.003), ["noise.sensor"]),
    ("motor noise twice", lambda d: d["trials"].update(motor_noise=1.0),
     ["trials.motor_noise", "twice"]),
    ("pem without motor noise", lambda d: d["noise"].pop("motor"), ["'estimator'", "pem"]),
    ("total information without motor noise",
     lambda d: (d["noise"].pop("motor"), d.update(estimator="nonlinear")),
     ["information.noise", "total"]),
    ("information noise unknown", lambda d: d["information"].update(noise="all"),
     ["information.noise"]),
    ("offset stop negative", lambda d: d.setdefault("estimation", {}).update(offset_tol=-1e-3),
     ["estimation.offset_tol", "0.1"]),
    ("offset stop too loose", lambda d: d.setdefault("estimation", {}).update(offset_tol=0.5),
     ["estimation.offset_tol", "0.1"]),
]


@pytest.mark.parametrize("label,mutate,fragments", BAD_STUDIES, ids=[b[0] for b in BAD_STUDIES])
def test_bad_study_file(tmp_path, label, mutate, fragments):
    path = write(tmp_path, _smut(mutate))
    expect_error(load_study, path, *fragments)


def test_study_invalid_yaml(tmp_path):
    expect_error(load_study, write(tmp_path, "experiment: {N: 300\n  T: ]\n"), "invalid YAML")


def test_study_model_relative_to_study_file(tmp_path):
    (tmp_path / "models").mkdir()
    (tmp_path / "studies").mkdir()
    (tmp_path / "models" / "m.yaml").write_text(MODEL_FILE.read_text())
    d = base_study()
    d["model"] = "../models/m.yaml"
    s = load_study(write(tmp_path / "studies", d, "s.yaml"))
    assert s.model.source == str(tmp_path / "studies" / ".." / "models" / "m.yaml")


def test_study_reports_errors_of_its_model_file(tmp_path):
    """An invalid model file referenced by a study is reported with the model file's name."""
    bad = write(tmp_path, _mut(lambda d: d["parameters"]["K1"].update(nominal=1.0)), "model.yaml")
    d = base_study()
    d["model"] = str(bad)
    path = write(tmp_path, d, "study.yaml")
    with pytest.raises(ConfigError) as exc:
        load_study(path)
    assert str(bad) in str(exc.value) and "parameters.K1.nominal" in str(exc.value)


def test_study_defaults(tmp_path):
    d = base_study()
    d.pop("information")
    d.pop("trials")
    d["design"]["autocorrelation"].pop("max_lag")
    s = load_study(write(tmp_path, d, "s.yaml"))
    assert s.scaling == "relative" and s.design.criterion == "T"
    assert s.design.max_lag == s.N // 2
    assert s.trials.seed == 2015


def test_offset_stop_of_the_study_reaches_its_estimators(tmp_path):
    """``estimation.offset_tol`` (default 1e-3, Bates and Watts' relative offset) is the
    stop of every estimator the study builds; 0 leaves the numerical stops only."""
    from oed.experiment.setup import Experiment
    from oed.identification.estimator import DEFAULT_OFFSET_TOL, estimator_for
    d = base_study()
    s = load_study(write(tmp_path, d, "a.yaml"))
    assert s.offset_tol == DEFAULT_OFFSET_TOL == 1e-3
    d["estimation"] = {"offset_tol": 0}
    s = load_study(write(tmp_path, d, "b.yaml"))
    assert s.offset_tol == 0.0
    exp = Experiment.from_study(s)
    assert estimator_for(exp, "linear").offset_tol == 0.0
    assert estimator_for(exp, "linear", offset_tol=1e-4).offset_tol == 1e-4


def test_motor_noise_needs_a_signal(tmp_path):
    m = _mut(lambda d: d.pop("motor_noise"))
    mp = write(tmp_path, m, "m.yaml")
    d = base_study()
    d["model"] = str(mp)
    d["trials"]["motor_noise"] = 1.0
    expect_error(load_study, write(tmp_path, d, "s.yaml"), "trials.motor_noise", "names no")


def test_sigma_per_output_and_from_the_model(tmp_path):
    d = base_study()
    d["noise"].pop("sensor")
    d["experiment"]["sigma"] = {"a1": 0.002}
    s = load_study(write(tmp_path, d, "s.yaml"))
    assert s.sigma == (0.002, 0.003) and s.noise == {"a1": 0.002, "a2": 0.003}
    np.testing.assert_array_equal(s.Sigma, np.diag([0.002**2, 0.003**2]))
    d["experiment"].pop("sigma")
    assert load_study(write(tmp_path, d, "s2.yaml")).sigma == (0.003, 0.003)
    d["noise"]["sensor"] = {"a2": 0.004}
    assert load_study(write(tmp_path, d, "s3.yaml")).sigma == (0.003, 0.004)


def test_motor_noise_as_a_density_or_a_per_sample_std(tmp_path):
    """noise.motor {psd, unit, time_constant} and the older trials.motor_noise (white,
    held, psd = 2 T std^2) give the same MotorNoise; the defaults follow it."""
    d = base_study()
    d["noise"]["motor"] = {"psd": 0.1, "unit": "Nm^2/Hz", "time_constant": 0.3}
    s = load_study(write(tmp_path, d, "a.yaml"))
    assert (s.motor.psd, s.motor.time_constant) == (0.1, 0.3)
    d["noise"].pop("motor")
    d["trials"]["motor_noise"] = 1.5
    d.pop("estimator")
    d["information"].pop("noise")
    s = load_study(write(tmp_path, d, "b.yaml"))
    assert s.motor.psd == pytest.approx(2 * 0.1 * 1.5 ** 2) and s.motor.time_constant == 0.0
    assert s.estimator == "pem" and s.information_noise == "total"
    d["trials"]["motor_noise"] = 0.0
    s = load_study(write(tmp_path, d, "c.yaml"))
    assert s.motor is None and s.estimator == "nonlinear" and s.information_noise == "sensor"


# --------------------------------------------------------------------------- trials.truth
def test_truth_nominal_default(tmp_path):
    d = base_study()
    d["trials"].pop("truth", None)
    s = load_study(write(tmp_path, d, "s.yaml"))
    assert s.trials.truth.kind == "nominal"
    np.testing.assert_array_equal(s.theta_true, s.model.nominal)
    d["trials"]["truth"] = "nominal"
    np.testing.assert_array_equal(load_study(write(tmp_path, d, "s2.yaml")).theta_true,
                                  s.model.nominal)


def test_truth_explicit_values(tmp_path):
    d = base_study()
    values = {n: float(v) for n, v in zip(PARAMETER_ORDER, load_model(MODEL_FILE).nominal)}
    values["K1"] = -360.0
    d["trials"]["truth"] = values
    s = load_study(write(tmp_path, d, "s.yaml"))
    assert s.trials.truth.kind == "values" and s.theta_true[0] == -360.0
    np.testing.assert_array_equal(s.theta_true[1:], s.model.nominal[1:])
    # a subset study: the truth names the estimated parameters only
    d["estimate"] = ["K1", "K2"]
    d["trials"].pop("published")
    d["trials"]["truth"] = {"K1": -300.0, "K2": -450.0}
    s = load_study(write(tmp_path, d, "s2.yaml"))
    np.testing.assert_array_equal(s.theta_true, [-300.0, -450.0])


def test_truth_draw(tmp_path):
    from oed.population.draws import draw_subjects

    d = base_study()
    d["trials"]["truth"] = {"draw": {"cv": 0.2, "seed": 5}}
    s = load_study(write(tmp_path, d, "s.yaml"))
    assert s.trials.truth.kind == "draw" and s.trials.truth.seed == 5
    np.testing.assert_array_equal(s.theta_true, draw_subjects(s.model, 0.2, 1, 5)[0])
    assert "CV 0.2, seed 5" in s.trials.truth.describe(s.model.names)
    d["trials"]["truth"] = {"draw": {"cv": {"K1": 0.3, "tau": 0.1}, "seed": 5}}
    s = load_study(write(tmp_path, d, "s2.yaml"))
    np.testing.assert_array_equal(s.theta_true,
                                  draw_subjects(s.model, {"K1": 0.3, "tau": 0.1}, 1, 5)[0])
    assert "K1 0.3" in s.trials.truth.describe(s.model.names)


def _truth(value):
    return lambda d: d["trials"].update(truth=value)


_NOM = dict(zip(PARAMETER_ORDER, (-330.0, -430.0, -85.0, -125.0, 2.5, 2.0, 0.1, 0.25, 0.3, 0.08, 0.1)))
BAD_TRUTHS = [
    ("a string", _truth("prior"), ["trials.truth", "expected 'nominal'"]),
    ("a number", _truth(3.0), ["trials.truth", "expected 'nominal'"]),
    ("a value missing", _truth({k: v for k, v in _NOM.items() if k != "J2"}),
     ["trials.truth.J2", "missing"]),
    ("outside the box", _truth({**_NOM, "K2": -2000.0}),
     ["trials.truth.K2", "outside the allowed range [-1500, -50]"]),
    ("wrong sign", _truth({**_NOM, "tau": -0.08}), ["trials.truth.tau", "[0.02, 0.2]"]),
    ("unknown parameter", _truth({**_NOM, "K9": 1.0}), ["trials.truth.K9", "unknown parameter"]),
    ("a fixed parameter", _truth({**_NOM, "M1": 40.0}), ["trials.truth.M1", "fixed at 40"]),
    ("unstable subject", _truth({**_NOM, "K1": -50.0, "K2": -50.0}),
     ["trials.truth", "unstable"]),
    ("draw and values", _truth({"draw": {"cv": 0.2, "seed": 1}, "K1": -330.0}),
     ["trials.truth.K1", "unknown field"]),
    ("draw without a seed", _truth({"draw": {"cv": 0.2}}), ["trials.truth.draw.seed", "missing"]),
    ("negative cv", _truth({"draw": {"cv": -0.1, "seed": 1}}),
     ["trials.truth.draw.cv", "outside the allowed range [0, 2]"]),
    ("cv too large", _truth({"draw": {"cv": {"K1": 5.0}, "seed": 1}}),
     ["trials.truth.draw.cv.K1", "outside the allowed range [0, 2]"]),
    ("cv of an unknown parameter", _truth({"draw": {"cv": {"K9": 0.1}, "seed": 1}}),
     ["trials.truth.draw.cv.K9", "unknown parameter"]),
    ("negative seed", _truth({"draw": {"cv": 0.2, "seed": -1}}),
     ["trials.truth.draw.seed", "outside the allowed range"]),
    ("misspelt draw field", _truth({"draw": {"cv": 0.2, "seed": 1, "n": 3}}),
     ["trials.truth.draw.n", "unknown field"]),
]


@pytest.mark.parametrize("label,mutate,fragments", BAD_TRUTHS, ids=[b[0] for b in BAD_TRUTHS])
def test_bad_truth(tmp_path, label, mutate, fragments):
    msg = expect_error(load_study, write(tmp_path, _smut(mutate)), *fragments)
    assert "\n" not in msg


def test_truth_draw_without_a_stable_subject(tmp_path, monkeypatch):
    import oed.population.draws as population

    d = base_study()
    d["trials"]["truth"] = {"draw": {"cv": 2.0, "seed": 0}}
    # cv 2.0: most draws are unstable; with the default attempts one is found
    assert load_study(write(tmp_path, d, "s.yaml")).trials.truth.kind == "draw"
    monkeypatch.setattr(population, "MAX_ATTEMPTS", 1)
    msg = expect_error(load_study, write(tmp_path, d, "s2.yaml"), "trials.truth.draw",
                       "no stable closed loop in 1 draws", "lower the cv")
    assert "\n" not in msg


def test_an_unstable_loop_of_the_held_values_names_the_study_and_held(tmp_path, capsys):
    """Held at the edge of its box, the delay makes the loop at the nominal gains unstable:
    the error names the study file and its field 'held', not the model's nominal values."""
    from oed.app.cli import main

    d = yaml.safe_load((REPO / "tests" / "data" / "small.yaml").read_text())
    d.update(model=str(MODEL_FILE), estimate=["K1", "K2", "K3", "K4"], held={"tau": 0.2})
    p = write(tmp_path, d, "held.yaml")
    assert main(["fim", str(p), "--estimator", "linear"]) == 2
    err = capsys.readouterr().err
    for f in (f"{p}: field 'held'", "tau = 0.2", "unstable", f"nominal values of {MODEL_FILE}"):
        assert f in err, (f, err)
    # an unstable theta of its own: named, and the held values with it
    theta = tmp_path / "theta.json"
    theta.write_text(json.dumps({"K1": -50.0, "K2": -50.0, "K3": -5.0, "K4": -5.0}))
    assert main(["fim", str(p), "--estimator", "linear", "--theta", str(theta)]) == 2
    err = capsys.readouterr().err
    for f in (str(theta), "tau = 0.2", f"{p}: field 'held'", "unstable"):
        assert f in err, (f, err)
