"""Models as data: a model file written inside a test runs through fim, design and a fit;
the shipped one-segment and standing models match closed forms written here; an estimated
subset's Fisher information is the sub-block of the full one; model-level errors.

Closed-form references (realization-free frequency responses with control.pade's
polynomials, L(s) = pade(s) / (T_w s + 1)):

* seated trunk: a/u = 1 / ((J + m l^2) s^2 + c_r s + k_r - m g l - L (Kp + Kd s)),
  u_h = L (Kp + Kd s) a;
* standing: [J s^2 + c_p s + k_p - m g h - L (Kp + Kd s)] BS = (k_p - L Kp W) tilt,
  ankle = BS - tilt, u_h = L (Kp (BS - W tilt) + Kd s BS).
"""
from __future__ import annotations

import json
import textwrap
from pathlib import Path

import control
import numpy as np
import pytest

from oed.app.cli import main
from oed.app.config import ConfigError, load_model, load_study
from oed.identification.estimator import Estimator, covariance
from oed.experiment.setup import Experiment
from oed.experiment.maps import ExperimentMaps
from oed.model.closed_loop import build_model
from oed.experiment.subject import VirtualSubject
from oed.app.stages import run_design, trials_frame

REPO = Path(__file__).resolve().parents[1]
OMEGA = np.logspace(-2, 2.5, 80)

PENDULUM = textwrap.dedent("""\
    # A damped pendulum with delayed PD feedback through a lag: written in the test, no Python.
    name: pendulum
    input: {name: torque, unit: Nm}
    coordinates:
      phi: {unit: rad}
    parameters:
      g:   {value: 9.81, unit: m/s^2}
      m:   {value: 5.0, unit: kg}
      c:   {value: 1.0, unit: Nms/rad}
      L:   {nominal: 0.5, lower: 0.2, upper: 1.0, unit: m}
      K:   {nominal: -20.0, lower: -200.0, upper: -1.0, unit: Nm/rad}
      D:   {nominal: -3.0, lower: -40.0, upper: -0.1, unit: Nms/rad}
      tau: {nominal: 0.06, lower: 0.02, upper: 0.15, unit: s}
      Tm:  {nominal: 0.05, lower: 0.01, upper: 0.2, unit: s}
    mechanics:
      kinetic: 0.5*m*L^2*dphi^2
      potential: -m*g*L*cos(phi)          # hanging
      forces:
        phi: torque - c*dphi + act
    loop:
      - {name: feedback, type: gain, gains: {phi: K, dphi: D}, output: v}
      - {name: delay, type: delay, input: v, time: tau, pade_order: 5, output: vd}
      - {name: lag, type: lag, input: vd, time_constant: Tm, output: act}
    outputs:
      phi: {expression: phi, unit: rad, measured: true, noise: 0.002}
      act: {expression: act, unit: Nm}
    """)

PENDULUM_STUDY = textwrap.dedent("""\
    name: pendulum
    model: pendulum.yaml
    experiment: {N: 80, T: 0.05, x0: zero}
    baseline: {type: prbs, amplitude: 2.0, clock_period: 3, register_bits: 5, seed: 3}
    design:
      input_limit: 3.0
      output_limits: {phi: 0.25, act: 20.0}
      autocorrelation: {beta: 0.1, gamma: 0.01, max_lag: 40}
      step_bound: 0.2
      stop_tolerance: 1.0e-3
      max_iterations: 40
      qcqp_baseline: false
    trials: {prelim_trials: 2, paper_trials: 2, monte_carlo: 0, seed: 5, multistarts: 1}
    """)


@pytest.fixture()
def pendulum(tmp_path):
    (tmp_path / "pendulum.yaml").write_text(PENDULUM)
    study = tmp_path / "study.yaml"
    study.write_text(PENDULUM_STUDY)
    return study


def _rel(a, b):
    return np.max(np.abs(a - b) / np.abs(b).max(axis=0))


def _fr(model, theta, s):
    A, B, C, D = model.matrices(theta)
    n = A.shape[0]
    return np.array([(C @ np.linalg.solve(si * np.eye(n) - A, B) + D).ravel() for si in s])


def _lag_pade(tau, T_w, order, s):
    num, den = control.pade(tau, order)
    return np.polyval(num, s) / np.polyval(den, s) / (T_w * s + 1)


# --------------------------------------------------------------------------- a new model, no Python
@pytest.mark.slow
def test_a_model_written_in_the_test_runs_fim_design_and_fit(pendulum, tmp_path, capsys):
    study = load_study(pendulum)
    assert study.model.names == ["L", "K", "D", "tau", "Tm"]
    exp = Experiment.from_study(study)
    assert exp.model.is_stable() and exp.model.states == [
        "phi", "dphi", "delay1", "delay2", "delay3", "delay4", "delay5", "act"]

    # fim, through the command line
    out = tmp_path / "fim.json"
    assert main(["fim", str(pendulum), "--estimator", "linear", "--json", "--out", str(out)]) == 0
    fim = json.loads(out.read_text())
    assert fim["parameters"] == ["L", "K", "D", "tau", "Tm"] and fim["rank"] == 5
    F = np.array(fim["fim"])
    np.testing.assert_allclose(F, exp.maps.at(study.model.nominal).fim(exp.baseline()),
                               rtol=1e-12)

    # design: every limit of the linear model holds, trace F grows
    s = run_design(pendulum, "nominal", tmp_path / "design", qcqp=False)
    assert s["ratio"] > 1.2 and max(s["max_violation"].values()) == 0.0
    assert set(s["max_violation"]) == {"input", "phi", "act", "autocorrelation"}
    u = np.loadtxt(tmp_path / "design" / "input.csv", delimiter=",", skiprows=1)
    assert open(tmp_path / "design" / "input.csv").readline().strip() == "t,torque"

    # fit: trials of the exact-delay subject at a theta that is not the nominal one
    theta_true = study.model.nominal * np.array([1.15, 0.9, 1.1, 0.85, 1.2])
    subject = VirtualSubject(study.model, theta_true, study.T, sigma=study.sigma)
    U = [u[:, 1], exp.baseline(), u[:, 1], exp.baseline()]
    Y = [subject.simulate(ui, seed=k).y for k, ui in enumerate(U)]
    data = tmp_path / "trials.csv"
    trials_frame(U, Y, study.T, study.model).to_csv(data, index=False)
    assert main(["fit", str(pendulum), "--data", str(data), "--out", str(tmp_path / "fit"),
                 "--theta", "nominal"]) == 0
    capsys.readouterr()
    fit = json.loads((tmp_path / "fit" / "theta.json").read_text())
    assert fit["converged"] and fit["n_trials"] == 4
    est = np.array([fit["theta"][n] for n in study.model.names])
    sd = np.sqrt(np.diag(covariance(exp.maps, theta_true, np.array(U))))
    z = (est - theta_true) / sd
    assert np.all(np.abs(z) < 4.0), z          # within 4 Cramer-Rao std of the truth


def test_unknown_estimated_parameter_is_one_line_exit_2(pendulum, capsys):
    text = pendulum.read_text().replace("name: pendulum\n", "name: pendulum\nestimate: [L, K9]\n")
    pendulum.write_text(text)
    assert main(["fim", str(pendulum)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(pendulum) in err and "'estimate'" in err and "'K9'" in err


def test_misspelt_energy_symbol_is_one_line_exit_2(pendulum, capsys):
    model = pendulum.parent / "pendulum.yaml"
    model.write_text(PENDULUM.replace("0.5*m*L^2*dphi^2", "0.5*m*LL^2*dphi^2"))
    assert main(["fim", str(pendulum)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(model) in err and "mechanics.kinetic" in err
    assert "'LL'" in err


@pytest.mark.parametrize("old, new, fragments", [
    ("time: tau,", "time: 0,", ["loop[1].time", "delay time must be > 0", "is 0"]),
    ("time_constant: Tm,", "time_constant: 0,", ["loop[2].time_constant", "> 0"]),
    ("time: tau,", "time: tau - 0.05,", ["loop[1].time", "lower-box", "-0.03"]),
    ("time_constant: Tm,", "time_constant: -Tm,", ["loop[2].time_constant", "nominal", "-0.05"]),
    ("phi: torque - c*dphi + act", "phi: " + "-" * 9000 + "torque - c*dphi + act",
     ["mechanics.forces.phi", "nested too deeply", "100 signs"]),
    ("phi: torque - c*dphi + act", "phi: torque - c*dphi + act" + " + 0*c" * 600,
     ["mechanics.forces.phi", "nested too deeply", "500 levels"]),
    ("time_constant: Tm,", "time_constant: 0.05,", ["parameters.Tm", "appears in no expression"]),
])
def test_bad_block_times_deep_expressions_unused_parameters_exit_2(pendulum, capsys, old, new,
                                                                  fragments):
    """A zero delay or time constant (numbers, or parameter expressions at the nominal or
    a corner of the box), an expression nested too deeply, an estimable parameter in no
    expression: one line naming the model file and the field, exit 2 (not a traceback)."""
    model = pendulum.parent / "pendulum.yaml"
    assert old in PENDULUM
    model.write_text(PENDULUM.replace(old, new))
    assert main(["fim", str(pendulum)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    for f in (f"{model}: field '", *fragments):
        assert f in err, (f, err)


def test_an_unused_fixed_parameter_is_a_warning(tmp_path, caplog):
    p = tmp_path / "m.yaml"
    p.write_text(PENDULUM.replace("  c:   {value: 1.0, unit: Nms/rad}\n",
                                  "  c:   {value: 1.0, unit: Nms/rad}\n  z: {value: 2.0}\n"))
    with caplog.at_level("WARNING", logger="oed.model.file"):
        cfg = load_model(p)
    assert cfg.fixed["z"] == 2.0
    assert [r.getMessage() for r in caplog.records] == [
        f"{p}: field 'parameters.z': the fixed parameter 'z' appears in no expression (unused)"]
    caplog.clear()
    with caplog.at_level("WARNING", logger="oed.model.file"):
        load_model(REPO / "models" / "seated_balance.yaml")
    assert not caplog.records


def test_not_an_equilibrium(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text(PENDULUM.replace("phi: torque - c*dphi + act", "phi: torque - c*dphi + act + 0.1"))
    with pytest.raises(ConfigError, match=r"m\.yaml: field 'mechanics': .*not an equilibrium"):
        build_model(load_model(p))


def test_output_offset_at_rest(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text(PENDULUM.replace("act: {expression: act,", "act: {expression: act + 1,"))
    with pytest.raises(ConfigError, match=r"field 'outputs\.act': the output is 1"):
        build_model(load_model(p))


def test_algebraic_loop(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text(PENDULUM.replace(
        "- {name: feedback, type: gain, gains: {phi: K, dphi: D}, output: v}",
        "- {name: feedback, type: gain, gains: {phi: K, w2: D}, output: v}\n"
        "  - {name: back, type: static, expression: 0.5*v, output: w2}"))
    with pytest.raises(ConfigError, match=r"field 'loop': blocks .*algebraic loop"):
        build_model(load_model(p))


def test_motor_noise_signal_optional(tmp_path):
    p = tmp_path / "m.yaml"
    p.write_text(PENDULUM)
    cfg = load_model(p)
    assert cfg.motor_noise_signal is None
    with pytest.raises(ValueError, match="names no motor_noise"):
        VirtualSubject(cfg, None, 0.05, motor_noise=1.0)


# --------------------------------------------------------------------------- shipped models
def test_seated_trunk_against_closed_form():
    cfg = load_model(REPO / "models" / "seated_trunk.yaml")
    model = build_model(cfg)
    f = cfg.fixed
    s = 1j * OMEGA
    rng = np.random.default_rng(3)
    pts = [cfg.nominal] + [cfg.nominal * rng.uniform(0.8, 1.2, cfg.nominal.size) for _ in range(3)]
    for th in pts:
        p = dict(zip(cfg.names, th))
        L = _lag_pade(p["tau"], p["T_w"], 5, s)
        inertia = p["J"] + f["m"] * p["l"] ** 2
        a = 1 / (inertia * s**2 + f["c_r"] * s + f["k_r"] - f["m"] * f["g"] * p["l"]
                 - L * (p["Kp"] + p["Kd"] * s))
        ref = np.column_stack([a, L * (p["Kp"] + p["Kd"] * s) * a])
        assert _rel(_fr(model, th, s), ref) < 1e-9
    assert model.is_stable() and model.outputs == ("a", "u_h") and model.measured == ("a",)


def test_standing_balance_against_closed_form():
    cfg = load_model(REPO / "models" / "standing_balance.yaml")
    model = build_model(cfg)
    f = cfg.fixed
    s = 1j * OMEGA
    rng = np.random.default_rng(4)
    pts = [cfg.nominal] + [cfg.nominal * rng.uniform(0.85, 1.15, cfg.nominal.size)
                           for _ in range(3)]
    for th in pts:
        p = dict(zip(cfg.names, th))
        L = _lag_pade(p["tau"], p["T_w"], 5, s)
        den = (p["J"] * s**2 + f["c_p"] * s + f["k_p"] - f["m"] * f["g"] * p["h"]
               - L * (p["Kp"] + p["Kd"] * s))
        bs = (f["k_p"] - L * p["Kp"] * p["W"]) / den
        uh = L * (p["Kp"] * (bs - p["W"]) + p["Kd"] * s * bs)
        ref = np.column_stack([bs, bs - 1.0, uh])
        assert _rel(_fr(model, th, s), ref) < 1e-9
    assert model.is_stable() and cfg.input_name == "tilt"


def test_standing_subject_matches_the_linear_model_at_small_tilts():
    """The exact-delay subject of the standing model (input: an angle; the delay input
    jumps with the tilt) against the linear Pade-5 model at 0.01 degree (measured: BS and
    ankle 1.4e-5 and 1.0e-5 relative RMS, u_h 2.3e-3: a Pade approximant follows a delayed
    jump poorly, and u_h, one lag after the delay, shows it; before the simulator kept
    the one-sided limits of a jumping delay input, BS was off by 1.6e-3)."""
    cfg = load_model(REPO / "models" / "standing_balance.yaml")
    model = build_model(cfg)
    u = 1.7e-4 * np.sign(np.sin(np.arange(200) * 0.37))
    clean, _ = VirtualSubject(model, None, 0.1).simulate_clean(u)
    lin = ExperimentMaps(model, u.size, 0.1, 0.001).at(cfg.nominal, derivatives=False).outputs(u)
    rel = np.sqrt(np.mean((clean - lin) ** 2, axis=0) / np.mean(lin**2, axis=0))
    assert np.all(rel[:2] < 5e-5) and rel[2] < 1e-2, rel


# --------------------------------------------------------------------------- estimated subsets
def test_subset_fim_is_the_sub_block_of_the_full_fim():
    full = load_study(REPO / "tests" / "data" / "small.yaml")
    names = ["K1", "K2", "K3", "K4", "tau", "T_w"]
    sub = full.model.restrict(names)
    u = Experiment.from_study(full).baseline()
    F_full = ExperimentMaps(build_model(full.model), full.N, full.T, full.Sigma).at(
        full.model.nominal).fim(u)
    F_sub = ExperimentMaps(build_model(sub), full.N, full.T, full.Sigma).at(sub.nominal).fim(u)
    idx = [full.model.names.index(n) for n in names]
    np.testing.assert_allclose(F_sub, F_full[np.ix_(idx, idx)], rtol=1e-10)


def test_subset_fit_holds_the_others():
    """A fit of the gains-only study moves only the estimated parameters; the virtual
    subject of a held value other than the nominal is fitted to it."""
    study = load_study(REPO / "studies" / "priess2015-gains.yaml")
    assert study.model.names == ["K1", "K2", "K3", "K4", "tau", "T_w"]
    small = load_study(REPO / "tests" / "data" / "small.yaml")
    sub = small.model.restrict(study.model.names)
    exp_maps = ExperimentMaps(build_model(sub), small.N, small.T, small.Sigma)
    u = Experiment.from_study(small).baseline()
    theta_true = sub.nominal * np.array([1.1, 0.95, 1.05, 0.9, 1.1, 0.9])
    y = exp_maps.at(theta_true, derivatives=False).outputs(u)[:, :2]
    fit = Estimator(exp_maps).fit(u, y, multistarts=1)
    assert fit.converged
    np.testing.assert_allclose(fit.theta, theta_true, rtol=1e-8)
