"""Tests of oed.experiment.subject: the nonlinear exact-delay virtual subject.

Measured values (nominal subject, T = 0.1 s, dt = 1 ms, recorded when the
tests were written) next to each bound:

* 0.1 Nm PRBS, N = 100, relative RMS against the linearized [5/5] Pade model:
  a1 8.0e-6, a2 8.1e-6, delta 8.0e-6, u_h 3.0e-5 (nonlinearity dominates the
  angles; the Pade error dominates u_h).
* 1e-4 Nm (linear regime) against Pade 5 / Pade 8: a1 1.1e-7 / 1.9e-9,
  a2 2.0e-7 / 3.1e-9, u_h 3.0e-5 / 6.3e-6.
* 6 Nm reference PRBS, N = 300: a1 0.0259, a2 0.0267, delta 0.0261, u_h 0.0288.
* the residual at 0.2 Nm / at 0.1 Nm: 4.00 (cubic nonlinearity).
* halving dt (100 -> 200 substeps) at 6 Nm: max relative change 1e-10.
* fractional delay (tau = 0.0825 s, 82.5 steps) vs integer (99 steps of T/120):
  max relative difference 1.2e-6.
"""
from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np
import pytest

from oed.app.config import ConfigError, load_model, load_study
from oed.experiment.maps import ExperimentMaps
from oed.model.closed_loop import build_model
from oed.experiment.signals import prbs
from oed.experiment.subject import VirtualSubject, choose_substeps

MODEL = "models/seated_balance.yaml"
STUDY = "studies/priess2015.yaml"
T = 0.1


@pytest.fixture(scope="module")
def cfg():
    return load_model(MODEL)


@pytest.fixture(scope="module")
def subject(cfg):
    return VirtualSubject(cfg, cfg.nominal, T, sigma=0.003)


@pytest.fixture(scope="module")
def ref_input():
    return prbs(300, 6.0, 5, 6, 1)


def _with_pade_order(cfg, order):
    if order is None:
        return cfg
    blocks = tuple(replace(b, fields={**b.fields, "pade_order": order}) if b.type == "delay"
                   else b for b in cfg.blocks)
    return replace(cfg, blocks=blocks)


def _linear(cfg, u, pade_order=None, theta=None):
    model = build_model(_with_pade_order(cfg, pade_order))
    theta = cfg.nominal if theta is None else theta
    return ExperimentMaps(model, u.size, T, 0.003).at(theta, derivatives=False).outputs(u)


def _rel_rms(a, b):
    """Relative RMS difference per output column."""
    return np.sqrt(np.mean((a - b) ** 2, axis=0) / np.mean(b ** 2, axis=0))


def _rel_max(a, b):
    return np.max(np.abs(a - b), axis=0) / np.max(np.abs(b), axis=0)


# --------------------------------------------------------------------------- method
def test_substeps_make_delay_integer():
    assert choose_substeps(0.1, 0.08) == 100
    assert choose_substeps(0.1, 0.0825) == 120          # 99 steps of 1/1.2 ms
    assert choose_substeps(0.1, 0.0834) == 100          # none up to 400: fractional fallback
    assert choose_substeps(0.1, 0.08, max_step=5e-4) == 200


def test_subject_layout(subject):
    assert subject.substeps == 100
    assert subject.dt == pytest.approx(1e-3)
    assert subject.delay_steps == 80.0


def test_zero_input_stays_at_rest(subject):
    clean, peak = subject.simulate_clean(np.zeros(50))
    assert np.all(clean == 0.0) and np.all(peak == 0.0)


def test_invalid_arguments(cfg):
    bad = cfg.nominal.copy()
    bad[9] = 0.5                                        # tau outside its box
    with pytest.raises(ConfigError):
        VirtualSubject(cfg, bad, T)
    with pytest.raises(ValueError, match="dt"):
        VirtualSubject(cfg, cfg.nominal, T, substeps=1)  # dt = 0.1 s > tau
    with pytest.raises(ValueError):
        VirtualSubject(cfg, cfg.nominal, T, sigma=-1.0)


# --------------------------------------------------------------------------- against the linear model
def test_small_input_matches_linearized_pade_model(cfg, subject):
    u = prbs(100, 0.1, 5, 6, 1)
    clean, _ = subject.simulate_clean(u)
    rel = _rel_rms(clean, _linear(cfg, u))
    assert np.all(rel < 1e-4), rel                      # measured (8.0, 8.1, 8.0, 30) e-6


def test_difference_shrinks_with_pade_order(cfg, subject):
    """In the linear regime only the delay approximation separates the two."""
    u = prbs(100, 1e-4, 5, 6, 1)
    clean, _ = subject.simulate_clean(u)
    r5 = _rel_rms(clean, _linear(cfg, u, pade_order=5))
    r8 = _rel_rms(clean, _linear(cfg, u, pade_order=8))
    assert np.all(r5[:3] < 1e-6), r5                    # measured ~1-2e-7
    assert np.all(r8[:3] < r5[:3] / 10), (r5, r8)       # measured factor ~60
    assert r8[3] < r5[3] / 2, (r5, r8)                  # u_h: factor 4.7


def test_nonlinearity_is_cubic(cfg, subject):
    """The angle residual of the linear model grows like amplitude^2 (odd nonlinearity)."""
    r = []
    for amp in (0.1, 0.2):
        u = prbs(100, amp, 5, 6, 1)
        r.append(_rel_rms(subject.simulate_clean(u)[0], _linear(cfg, u))[:3])
    ratio = r[1] / r[0]
    assert np.all((3.0 < ratio) & (ratio < 5.0)), ratio


def test_reference_amplitude_difference(cfg, subject, ref_input):
    """6 Nm PRBS: the truth is close to, but measurably not, the estimator's model."""
    clean, peak = subject.simulate_clean(ref_input)
    rel = _rel_rms(clean, _linear(cfg, ref_input))
    print("relative RMS nonlinear exact-delay vs linear Pade-5 at 6 Nm:", rel)
    assert np.all(rel < 0.04), rel                      # measured (0.0259, 0.0267, 0.0261, 0.0288)
    assert np.all(rel > 0.015), rel
    assert 0.2 < peak[0] < 0.26                         # close to, not beyond, the stops


# --------------------------------------------------------------------------- numerics
def test_converged_in_dt(cfg, subject, ref_input):
    fine = VirtualSubject(cfg, cfg.nominal, T, substeps=200)
    a, _ = subject.simulate_clean(ref_input)
    b, _ = fine.simulate_clean(ref_input)
    assert np.all(_rel_max(a, b) < 1e-6), _rel_max(a, b)   # measured ~1e-10


def test_fractional_delay_agrees_with_integer_delay(cfg, ref_input):
    theta = cfg.nominal.copy()
    theta[9] = 0.0825
    exact = VirtualSubject(cfg, theta, T)                 # 120 substeps, 99 steps of delay
    frac = VirtualSubject(cfg, theta, T, substeps=100)    # 82.5 steps: interpolated
    assert exact.substeps == 120 and exact.delay_steps == 99.0
    assert frac.delay_steps == pytest.approx(82.5)
    a, _ = exact.simulate_clean(ref_input)
    b, _ = frac.simulate_clean(ref_input)
    assert np.all(_rel_max(b, a) < 1e-5), _rel_max(b, a)


# --------------------------------------------------------------------------- noise and seeds
def test_noise_statistics(subject, ref_input):
    assert np.array_equal(subject.sigma, [0.003, 0.003])
    sigma = 0.003
    e = []
    for seed in range(5):
        tr = subject.simulate(ref_input, seed)
        assert np.array_equal(tr.y_clean, tr.clean[:, :2])
        np.testing.assert_allclose(tr.y - tr.clean[:, :2], tr.sensor_noise, rtol=0, atol=1e-15)
        e.append(tr.y - tr.clean[:, :2])
    e = np.concatenate(e)                               # (1500, 2)
    n = e.size
    assert abs(e.std() / sigma - 1) < 5 / np.sqrt(2 * n)           # about 6 %
    assert np.all(np.abs(e.mean(axis=0)) < 5 * sigma / np.sqrt(e.shape[0]))
    assert abs(np.corrcoef(e.T)[0, 1]) < 5 / np.sqrt(e.shape[0])


def test_same_seed_identical(subject, ref_input):
    a = subject.simulate(ref_input, 7)
    b = subject.simulate(ref_input, 7)
    c = subject.simulate(ref_input, np.random.default_rng(7))
    d = subject.simulate(ref_input, 8)
    for tr in (b, c):
        assert np.array_equal(a.y, tr.y) and np.array_equal(a.clean, tr.clean)
    assert not np.array_equal(a.y, d.y)
    assert np.array_equal(a.clean, d.clean)              # the truth itself is deterministic
    np.testing.assert_allclose(a.t, T * np.arange(1, 301))


def test_motor_noise(cfg, subject, ref_input):
    off = subject.simulate(ref_input, 3)
    assert np.all(off.motor_noise == 0.0)
    on = subject.simulate(ref_input, 3, motor_noise=2.0)
    assert np.array_equal(on.sensor_noise, off.sensor_noise)    # drawn first, unchanged
    assert abs(on.motor_noise.std() / 2.0 - 1) < 0.25
    assert not np.allclose(on.clean, off.clean)
    again = subject.simulate(ref_input, 3, motor_noise=2.0)
    assert np.array_equal(on.y, again.y)
    # the motor noise enters the loop as documented: same as simulate_clean with that w
    clean, _ = subject.simulate_clean(ref_input, on.motor_noise)
    assert np.array_equal(clean, on.clean)


def test_stops_flagged_not_clipped(subject, caplog):
    u = prbs(300, 8.0, 5, 6, 1)
    with caplog.at_level(logging.WARNING, logger="oed.experiment.subject"):
        tr = subject.simulate(u, 0)
    assert tr.hit_stops and tr.finite
    assert tr.peak[0] > 0.26
    assert np.max(np.abs(tr.clean[:, 0])) > 0.26         # not clipped
    assert any("stops" in r.getMessage() for r in caplog.records)


def test_reference_does_not_hit_stops(subject, ref_input, caplog):
    with caplog.at_level(logging.WARNING, logger="oed.experiment.subject"):
        tr = subject.simulate(ref_input, 0)
    assert not tr.hit_stops
    assert not caplog.records


def test_from_study():
    study = load_study(STUDY)
    vs = VirtualSubject.from_study(study)
    assert tuple(vs.sigma) == study.sigma and vs.T == study.T
    assert vs.motor == study.motor and vs.motor_noise == pytest.approx(1.0)
    assert vs.stop_outputs == ("a1",) and vs.stops.tolist() == [0.26]


# --------------------------------------------------------------------------- speed
def test_time_per_trial(cfg, ref_input):
    t0 = time.perf_counter()
    vs = VirtualSubject(cfg, cfg.nominal, T, sigma=0.003)
    build = time.perf_counter() - t0
    vs.simulate(ref_input, 0)                            # first call wraps mapaccum for N
    times = []
    for seed in range(5):
        t0 = time.perf_counter()
        vs.simulate(ref_input, seed)
        times.append(time.perf_counter() - t0)
    print(f"build {build:.3f} s, time per 30 s trial {np.median(times) * 1e3:.1f} ms")
    assert np.median(times) < 2.0
    assert build < 20.0


def test_per_interval_peaks(subject, ref_input):
    """Column k of the per-interval peaks (over (kT, (k+1)T]) bounds |y| at the sample that
    ends the interval, and their max is the trial peak."""
    clean, peak = subject.simulate_clean(ref_input)
    _, pk = subject.simulate_clean(ref_input, per_interval=True)
    assert pk.shape == (len(subject.stop_outputs), ref_input.size)
    np.testing.assert_array_equal(pk.max(axis=1), peak)
    for j, name in enumerate(subject.stop_outputs):
        y = np.abs(clean[:, subject.model.outputs.index(name)])
        assert np.all(pk[j] >= y - 1e-15)
        assert np.any(pk[j] > y + 1e-6)                  # it sees between the samples


@pytest.mark.parametrize("theta", ["nominal", "drawn"])
def test_compiled_subject_is_the_virtual_machine_to_the_bit(cfg, ref_input, theta, monkeypatch,
                                                             tmp_path):
    """``compile=True`` runs the sample function as C (-O0, no contraction): every trial,
    clean output and interval peak equals the virtual machine's bit for bit, with motor
    noise, for the nominal subject (integer delay) and a drawn one (fractional delay)."""
    monkeypatch.setenv("OED_COMPILE", "1")
    monkeypatch.setenv("OED_CACHE", str(tmp_path))
    study = load_study(STUDY)
    th = None if theta == "nominal" else study.theta_true
    vm = VirtualSubject.from_study(study, theta=th, sigma=0.003, motor_noise=1.0)
    fast = VirtualSubject.from_study(study, theta=th, sigma=0.003, motor_noise=1.0, compile=True)
    rng = np.random.default_rng(5)
    for k, u in enumerate([ref_input, 8.0 * np.tanh(rng.standard_normal(ref_input.size))]):
        a, b = vm.simulate(u, seed=k), fast.simulate(u, seed=k)
        assert np.array_equal(a.y, b.y) and np.array_equal(a.clean, b.clean)
        assert np.array_equal(a.peak, b.peak)
        pa = vm.simulate_clean(u, np.full(u.size, 0.5), per_interval=True)
        pb = fast.simulate_clean(u, np.full(u.size, 0.5), per_interval=True)
        assert np.array_equal(pa[0], pb[0]) and np.array_equal(pa[1], pb[1])
    assert fast._fast.class_name() == "External"        # it did run compiled
    assert vm._fast is None and vm._sample.class_name() == "SXFunction"
