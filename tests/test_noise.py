"""Tests of oed.experiment.noise: the motor noise's output covariance against scipy's ZOH and the virtual
subject, the bounds against explicit dense numpy formulas, and the sandwich against a
Monte-Carlo of linear-model fits on linear-model data with motor noise."""
from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from scipy import signal, stats

from oed.app.config import load_study
from oed.identification.estimator import Estimator
from oed.experiment.maps import ExperimentMaps
from oed.model.closed_loop import build_model
from oed.experiment.noise import (fisher_total, motor_impulse_response, motor_output_covariance,
                       noise_bounds, raw_covariance, sandwich, sensor_covariance,
                       square_root_factor, total_output_covariance)
from oed.population.draws import draw_subjects
from oed.experiment.signals import prbs
from oed.experiment.subject import VirtualSubject

SMALL = Path(__file__).resolve().parent / "data" / "small.yaml"
T = 0.1


def _scipy_impulse(model, theta, N):
    """g_m, m = 1..N, by scipy's ZOH (cont2discrete) and dlsim of a unit w_0."""
    A, _, C, _ = model.matrices(theta)
    f = ca.Function("w", [model.theta], [ca.densify(model.Bw), ca.densify(model.Dw)])
    Bw, Dw = (np.array(x) for x in f(theta))
    idx = list(model.measured_index)
    sys = signal.cont2discrete((A, Bw, C[idx], Dw[idx]), T, method="zoh")
    w = np.zeros(N + 1)
    w[0] = 1.0
    _, y, _ = signal.dlsim((*sys[:4], T), w)
    g = y[1:].copy()
    g[0] += Dw[idx].ravel()      # the maps' convention: y_k = C x_k + D w_(k-1)
    return g, sys


@pytest.fixture(scope="module")
def subjects(model_cfg, model):
    return [model_cfg.nominal, draw_subjects(model_cfg, 0.2, 1, 8)[0]]


def test_impulse_response_matches_scipy_zoh(model, subjects):
    for th in subjects:
        g = motor_impulse_response(model, th, T, 80)
        ref, _ = _scipy_impulse(model, th, 80)
        assert g.shape == (80, 2)
        np.testing.assert_allclose(g, ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())


def test_impulse_response_matches_the_virtual_subject(model, subjects):
    """A small held pulse of w through the nonlinear exact-delay subject: the same response,
    at any pulse time (the linearization and the sample conventions agree)."""
    N, eps = 50, 1e-5
    for th in subjects:
        g = motor_impulse_response(model, th, T, N)
        vs = VirtualSubject(model, th, T)
        for j in (0, 7):
            w = np.zeros(N)
            w[j] = eps
            clean, _ = vs.simulate_clean(np.zeros(N), w)
            resp = clean[:, list(model.measured_index)] / eps
            ref = np.vstack([np.zeros((j, 2)), g[:N - j]])
            np.testing.assert_allclose(resp, ref, atol=1e-5 * np.abs(g).max())


def test_motor_covariance_is_the_explicit_sum(model, subjects):
    N, q = 25, 0.7
    th = subjects[1]
    g = motor_impulse_response(model, th, T, N)
    cov = motor_output_covariance(model, th, T, N, q)
    ref = np.zeros((2 * N, 2 * N))
    for k in range(1, N + 1):
        for ll in range(1, N + 1):
            for i in range(2):
                for j in range(2):
                    ref[2 * (k - 1) + i, 2 * (ll - 1) + j] = q * q * sum(
                        g[k - 1 - m, i] * g[ll - 1 - m, j] for m in range(min(k, ll)))
    np.testing.assert_allclose(cov, ref, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(cov, cov.T, atol=0)
    assert np.linalg.eigvalsh(cov).min() > -1e-15


def test_motor_covariance_against_monte_carlo_of_the_virtual_subject(model, subjects):
    """Small motor noise (linear regime): the sample covariance of the subject's clean outputs."""
    N, q, n = 20, 0.01, 400
    th = subjects[1]
    vs = VirtualSubject(model, th, T, motor_noise=q)
    rng = np.random.default_rng(1)
    Y = np.array([vs.simulate_clean(np.zeros(N), q * rng.standard_normal(N))[0]
                  [:, list(model.measured_index)].ravel() for _ in range(n)])
    cov = motor_output_covariance(model, th, T, N, q)
    sd = np.sqrt(np.diag(cov))
    # variances within a chi-square 99.9 % interval of n samples (jointly loose enough)
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], n) / n
    ratio = (Y ** 2).mean(axis=0) / sd ** 2
    assert np.all((ratio > lo) & (ratio < hi)), ratio
    # and the late-sample correlation of a1 and a2
    r = np.corrcoef(Y[:, -2], Y[:, -1])[0, 1]
    assert r == pytest.approx(cov[-2, -1] / (sd[-2] * sd[-1]), abs=4 / np.sqrt(n))


def test_sensor_and_total_covariance():
    assert np.array_equal(sensor_covariance(0.003, 2), np.diag([0.003 ** 2] * 2))
    np.testing.assert_allclose(sensor_covariance([0.001, 0.002], 2), np.diag([1e-6, 4e-6]))
    M = np.array([[2.0, 0.5], [0.5, 1.0]])
    np.testing.assert_array_equal(sensor_covariance(M, 2), M)
    motor = np.full((6, 6), 1e-7)
    tot = total_output_covariance([0.001, 0.002], 3, motor)
    np.testing.assert_allclose(tot, np.kron(np.eye(3), np.diag([1e-6, 4e-6])) + motor)
    with pytest.raises(ValueError, match="number of measured outputs"):
        total_output_covariance(0.003, 3)
    assert total_output_covariance(0.003, 3, c=2).shape == (6, 6)


def test_square_root_factor_is_the_cholesky_factor_and_survives_ill_conditioning():
    """The QR of the stacked square roots gives the Cholesky factor of
    I (x) Sigma_sensor + G G^T; where that sum is too ill-conditioned for Cholesky (a
    motor part ~1e17 times the sensor's), it still gives a lower-triangular factor with a
    positive diagonal that reproduces the covariance to round-off of its norm."""
    import scipy.linalg as sla
    rng = np.random.default_rng(2)
    N, c, k = 40, 2, 40
    S = np.array([[2e-6, 5e-7], [5e-7, 1e-6]])
    G = 1e-3 * rng.standard_normal((c * N, k))
    Sig = total_output_covariance(S, N, G @ G.T)
    L = square_root_factor(G, S, N)
    np.testing.assert_allclose(L, np.linalg.cholesky(Sig), rtol=1e-9, atol=1e-12 * np.abs(L).max())
    # a slow loop's response to strong motor noise: rank 8 < c N, ~1e17 x the sensor's
    G = 1e5 * np.cumsum(rng.standard_normal((c * N, 8)), axis=0)
    Sig = total_output_covariance(S, N, G @ G.T)
    with pytest.raises(np.linalg.LinAlgError):
        sla.cholesky(Sig, lower=True)
    L = square_root_factor(G, S, N)
    assert np.array_equal(L, np.tril(L)) and np.all(np.diag(L) > 0)
    np.testing.assert_allclose(L @ L.T, Sig, rtol=0, atol=1e-13 * np.abs(Sig).max())


def _dense_reference(S, sensor_cov, Sig):
    """Textbook formulas with explicit inverses (independent of the Cholesky/equilibration)."""
    N = S.shape[0] // sensor_cov.shape[0]
    W = np.kron(np.eye(N), np.linalg.inv(sensor_cov))
    A = np.linalg.inv(S.T @ W @ S)
    return S.T @ np.linalg.inv(Sig) @ S, A @ S.T @ W @ Sig @ W @ S @ A


def test_bounds_against_dense_formulas():
    rng = np.random.default_rng(3)
    N, c, p = 30, 2, 4
    S = rng.standard_normal((N * c, p)) * [1.0, 10.0, 0.1, 3.0]
    Ls = np.array([[0.002, 0.0], [0.0005, 0.001]])
    sc = Ls @ Ls.T
    G = rng.standard_normal((N * c, N)) * 1e-3
    Sig = np.kron(np.eye(N), sc) + G @ G.T
    F_ref, V_ref = _dense_reference(S, sc, Sig)
    np.testing.assert_allclose(fisher_total(S, Sig), F_ref, rtol=1e-9)
    np.testing.assert_allclose(sandwich(S, sc, Sig), V_ref, rtol=1e-9)
    np.testing.assert_allclose(sandwich(S.reshape(N, c, p), sc, Sig), V_ref, rtol=1e-9)
    # Gauss-Markov: the sandwich is never below the bound that knows Sigma_tot
    assert np.linalg.eigvalsh(sandwich(S, sc, Sig) - np.linalg.inv(F_ref)).min() > -1e-12 * \
        np.abs(V_ref).max()


def test_bounds_closed_forms():
    rng = np.random.default_rng(4)
    N, p, s = 20, 3, 0.003
    S = rng.standard_normal((2 * N, p))
    white = total_output_covariance(s, N, c=2)
    crb = np.linalg.inv(S.T @ S / s ** 2)
    # white noise only: sandwich = F_tot^-1 = the sensor-only Cramer-Rao bound
    np.testing.assert_allclose(sandwich(S, s, white, channels=2), crb, rtol=1e-10)
    np.testing.assert_allclose(np.linalg.inv(fisher_total(S, white)), crb, rtol=1e-10)
    # noise a times the assumed one: everything scales by a
    np.testing.assert_allclose(sandwich(S, s, 4.0 * white, channels=2), 4.0 * crb, rtol=1e-10)
    th = np.array([-2.0, 0.5, 3.0])
    b = noise_bounds(S, th, s, 4.0 * white, channels=2)
    np.testing.assert_allclose(b.sensor, crb * np.outer(th, th), rtol=1e-10)
    np.testing.assert_allclose(b.total, 4.0 * b.sensor, rtol=1e-10)
    np.testing.assert_allclose(b.sandwich, 4.0 * b.sensor, rtol=1e-10)
    np.testing.assert_array_equal(raw_covariance(crb, th, "none"), crb)
    with pytest.raises(ValueError, match="number of measured outputs"):
        sandwich(S, s, white)


@pytest.mark.slow
def test_sandwich_predicts_the_monte_carlo_variance_of_linear_fits():
    """Linear Pade-model data with motor noise (the motor part by scipy's dlsim), fitted by the
    linear output-error estimator: the sample variance matches the sandwich, not the
    sensor-only Cramer-Rao bound (which the motor noise exceeds about fourfold here)."""
    study = load_study(SMALL)
    cfg = study.model.restrict(["K1", "K2", "K3", "K4"], where="test")
    model = build_model(cfg)
    th = cfg.nominal
    N, sig, q, n = 60, 0.001, 0.2, 120
    maps = ExperimentMaps(model, N, T, sigma=sig)
    u = prbs(N, 6.0, 3, 5, 7)
    at = maps.at(th)
    idx = list(model.measured_index)
    y0 = at.outputs(u)[:, idx]
    _, sys = _scipy_impulse(model, th, 2)
    Sig = total_output_covariance(sig, N, motor_output_covariance(model, th, T, N, q))
    b = noise_bounds(at.sensitivity(u), th, sig, Sig)
    est = Estimator(maps)
    rng = np.random.default_rng(0)
    E = []
    for _ in range(n):
        _, yw, _ = signal.dlsim((*sys[:4], T), np.r_[q * rng.standard_normal(N), 0.0])
        fit = est.fit(u, y0 + yw[1:] + sig * rng.standard_normal((N, 2)), theta0=th,
                      multistarts=1)
        assert fit.converged
        E.append(fit.theta)
    var = np.var(np.array(E), axis=0, ddof=1)
    q_hi, q_lo = stats.chi2.ppf([0.995, 0.005], n - 1)                  # 99 % intervals
    lo, hi = (n - 1) * var / q_hi, (n - 1) * var / q_lo
    sw = np.diag(b.sandwich)
    assert np.all((lo < sw) & (sw < hi)), (var, sw)
    assert np.all(np.diag(b.sensor) < lo)
    assert np.all(np.diag(b.total) <= sw * (1 + 1e-12))
