"""Tests of the motor noise model, the full-noise information and the prediction-error
estimator: against explicit dense numpy formulas, finite differences and brute-force
likelihoods written here."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.optimize import minimize_scalar

from oed.app.config import load_study
from oed.experiment.maps import ExperimentMaps
from oed.experiment.noise import (MotorNoise, TotalWhitener, fisher_total, motor_factor,
                                  motor_impulse_response, motor_output_covariance,
                                  total_output_covariance, total_whitener)
from oed.experiment.setup import Experiment
from oed.experiment.signals import prbs
from oed.experiment.subject import VirtualSubject
from oed.identification.estimator import estimator_for
from oed.identification.pem import PEMEstimator, motor_noise_ml
from oed.model.closed_loop import build_model

REPO = Path(__file__).resolve().parents[1]
STUDY = REPO / "studies" / "priess2015.yaml"
T = 0.1


@pytest.fixture(scope="module")
def study():
    """The reference study with the pem estimator and the full-noise information."""
    import dataclasses
    return dataclasses.replace(load_study(STUDY), estimator="pem", information_noise="total")


@pytest.fixture(scope="module")
def loop(study):
    return build_model(study.model)


# --------------------------------------------------------------------------- the noise model
def test_spectral_density_and_per_sample_level():
    """White held noise: s = sqrt(psd / (2 T)); the shaped process keeps its 0 Hz density
    2 T s^2 (1 + a) / (1 - a) = psd at every T."""
    assert MotorNoise(0.2).std(0.1) == pytest.approx(1.0, rel=1e-15)
    assert MotorNoise.from_std(1.0, 0.1).psd == pytest.approx(0.2, rel=1e-15)
    for T_ in (0.01, 0.05, 0.1, 0.2):
        m = MotorNoise(0.3, 0.25)
        a, s = m.pole(T_), m.std(T_)
        assert a == pytest.approx(math.exp(-T_ / 0.25))
        assert 2 * T_ * s * s * (1 + a) / (1 - a) == pytest.approx(0.3, rel=1e-12)
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="psd"):
            MotorNoise(bad)
        with pytest.raises(ValueError, match="time_constant"):
            MotorNoise(0.1, bad)


def test_shaped_sequence_is_the_stationary_ar1_process():
    """Sample covariance of many sequences against s^2 a^|j - l| (a stationary start), and
    the white case bit for bit ``s xi``."""
    m = MotorNoise(0.2, 0.15)
    rng = np.random.default_rng(3)
    xi = rng.standard_normal((6000, 12))
    W = np.array([m.sequence(x, T) for x in xi])
    s, a = m.std(T), m.pole(T)
    ref = s * s * a ** np.abs(np.subtract.outer(np.arange(12), np.arange(12)))
    C = np.cov(W.T)
    # the standard error of a sample covariance entry is about s^2 sqrt(2 / n)
    assert np.abs(C - ref).max() < 5 * s * s * math.sqrt(2 / 6000)
    x = rng.standard_normal(50)
    w = MotorNoise(0.2).sequence(x, T)
    assert np.array_equal(w, MotorNoise(0.2).std(T) * x)


def test_motor_factor_is_the_explicit_product(loop, study):
    """G = T_w M (the held-noise Toeplitz matrix times the AR(1) filter matrix) for shaped
    noise, and G G^T the white covariance of a per-sample std."""
    N = 40
    th = study.theta_true
    g = motor_impulse_response(loop, th, T, N)
    c = g.shape[1]
    Tw = np.zeros((N * c, N))
    for k in range(1, N + 1):
        for j in range(k):
            Tw[(k - 1) * c:k * c, j] = g[k - 1 - j]
    m = MotorNoise(0.3, 0.2)
    a, s = m.pole(T), m.std(T)
    M = np.zeros((N, N))
    for k in range(N):
        M[k, 0] = a ** k
        for j in range(1, k + 1):
            M[k, j] = math.sqrt(1 - a * a) * a ** (k - j)
    G = motor_factor(loop, th, T, N, m)
    np.testing.assert_allclose(G, s * Tw @ M, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(motor_output_covariance(loop, th, T, N, 1.3),
                               1.69 * Tw @ Tw.T, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(motor_output_covariance(loop, th, T, N, MotorNoise.from_std(1.3, T)),
                               1.69 * Tw @ Tw.T, rtol=1e-12, atol=1e-18)


def test_output_variance_converges_with_the_sample_rate(loop, study):
    """One MotorNoise at T = 0.1, 0.05 and 0.025 s: the stationary motor-noise variance of
    a1 converges as T shrinks (the hold's sinc^2 roll-off is the only difference: the
    gap halves at least with each halving of T) and is within 6 % at T = 0.1 s."""
    th = study.theta_true
    m = MotorNoise(0.2)
    var = []
    for T_ in (0.1, 0.05, 0.025):
        N = int(round(30.0 / T_))
        S = motor_output_covariance(loop, th, T_, N, m)
        n_last = int(round(5.0 / T_))                  # the last 5 s (stationary)
        var.append(np.diag(S)[-2 * n_last::2].mean())
    assert abs(var[1] - var[2]) < 0.5 * abs(var[0] - var[1])
    assert var[0] == pytest.approx(var[2], rel=0.06)


def test_total_whitener_solves_and_its_adjoint(loop, study):
    N = 30
    Sig = total_output_covariance(study.Sigma, N, motor_output_covariance(
        loop, study.theta_true, T, N, MotorNoise(0.2)), 2)
    w = TotalWhitener(Sig, 2)
    X = np.random.default_rng(0).standard_normal((N, 2, 3))
    Li = np.linalg.inv(np.linalg.cholesky(Sig))
    np.testing.assert_allclose(w.apply(X).reshape(2 * N, 3), Li @ X.reshape(2 * N, 3),
                               rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(w.adjoint(X).reshape(2 * N, 3), Li.T @ X.reshape(2 * N, 3),
                               rtol=1e-9, atol=1e-9)
    assert w.logdet == pytest.approx(np.linalg.slogdet(Sig)[1], rel=1e-12)
    with pytest.raises(ValueError, match="cannot whiten"):
        w.apply(np.zeros((N + 1, 2)))


# --------------------------------------------------------------------------- the maps
@pytest.fixture(scope="module")
def total_maps(loop, study):
    return ExperimentMaps(loop, 40, T, study.Sigma, "relative", motor=MotorNoise(0.25, 0.1))


def test_maps_information_is_the_dense_formula(total_maps, loop, study):
    at = total_maps.at(study.theta_true)
    u = np.random.default_rng(1).standard_normal(40)
    Sig = total_output_covariance(study.Sigma, 40, motor_output_covariance(
        loop, study.theta_true, T, 40, MotorNoise(0.25, 0.1)), 2)
    S = at.sensitivity(u).reshape(-1, loop.n_params)
    ref = S.T @ np.linalg.solve(Sig, S)
    np.testing.assert_allclose(at.fim(u), ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())
    np.testing.assert_allclose(fisher_total(S, Sig), ref, rtol=1e-8,
                               atol=1e-8 * np.abs(ref).max())
    # the sensor-only maps: less information than without the motor noise
    sensor = ExperimentMaps(loop, 40, T, study.Sigma, "relative").at(study.theta_true).fim(u)
    assert np.linalg.eigvalsh(sensor - at.fim(u)).min() > -1e-9 * np.abs(sensor).max()


def test_maps_gradient_and_Q_with_the_motor_noise(total_maps, study):
    at = total_maps.at(study.theta_true)
    rng = np.random.default_rng(2)
    u = rng.standard_normal(40)
    W = rng.standard_normal((11, 11))
    g = at.fim_gradient(u, W)
    Ws = 0.5 * (W + W.T)
    eps = 1e-6
    fd = np.array([(np.sum(Ws * at.fim(u + eps * e)) - np.sum(Ws * at.fim(u - eps * e))) / (2 * eps)
                   for e in np.eye(40)])
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-7 * np.abs(fd).max())
    U = np.r_[np.zeros(total_maps.n), u]
    assert U @ at.Q() @ U == pytest.approx(np.trace(at.fim(u)), rel=1e-9)


def test_experiment_builds_total_maps_only_when_asked(study):
    exp = Experiment.from_study(study)
    assert study.information_noise == "total" and exp.maps.motor == study.motor
    other = MotorNoise(0.5)
    assert Experiment.from_study(study, motor=other).maps.motor == other


# --------------------------------------------------------------------------- the estimator
@pytest.fixture(scope="module")
def small_exp(study):
    """The reference study at N = 60 (fast), with its motor noise."""
    import dataclasses
    st = dataclasses.replace(study, N=60)
    return Experiment.from_study(st)


def test_pem_residual_is_the_whitened_output_error(small_exp, study):
    """The PEM's residual is L^-1 (yhat - y) with Sigma_tot = L L^T at the noise model's
    theta; its Jacobian matches central differences."""
    exp = small_exp
    est = PEMEstimator(exp.maps, study.motor, exp.predictor(compile=False))
    th = study.theta_true
    u = prbs(60, 6.0, 5, 6, 1)
    y = exp.predictor().outputs(th, u)[:, list(exp.model.measured_index)]
    y = y + 0.004 * np.random.default_rng(5).standard_normal(y.shape)
    prob = est.problem(u, y, th)
    z = prob.to_z(th * 1.05)
    r = prob.residual(z)
    Sig = total_output_covariance(study.Sigma, 60, motor_output_covariance(
        exp.model, th, T, 60, study.motor), 2)
    yhat = exp.predictor().outputs(th * 1.05, u)[:, list(exp.model.measured_index)]
    ref = np.linalg.solve(np.linalg.cholesky(Sig), (yhat - y).reshape(-1))
    np.testing.assert_allclose(r, ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())
    J = prob.jacobian(z)
    h = 1e-6
    fd = np.column_stack([(prob.residual(z + h * e) - prob.residual(z - h * e)) / (2 * h)
                          for e in np.eye(prob.p)])
    np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def test_pem_fits_noise_free_data_exactly_and_its_bound(small_exp, study):
    exp = small_exp
    est = PEMEstimator(exp.maps, study.motor, exp.predictor(compile=False))
    th = study.theta_true
    u = prbs(60, 6.0, 5, 6, 1)
    y = exp.predictor().outputs(th, u)[:, list(exp.model.measured_index)]
    fit = est.fit(u, y, theta0=study.model.nominal, multistarts=1)
    assert fit.converged
    np.testing.assert_allclose(fit.theta, th, rtol=1e-5)
    # its bound: S^T Sigma_tot^-1 S of the nonlinear sensitivities (dense reference)
    Sig = total_output_covariance(study.Sigma, 60, motor_output_covariance(
        exp.model, th, T, 60, study.motor), 2)
    S = exp.predictor().sensitivity(th, u).reshape(-1, 11)          # relative scaling
    F = S.T @ np.linalg.solve(Sig, S)
    np.testing.assert_allclose(est.fisher(th, u, "relative"), F, rtol=1e-8,
                               atol=1e-8 * np.abs(F).max())
    np.testing.assert_allclose(exp.fim_report(u, th, "pem")["fim"], F, rtol=1e-8,
                               atol=1e-8 * np.abs(F).max())


def test_pem_estimator_is_the_study_default_and_needs_motor_noise(small_exp, study):
    assert study.estimator == "pem"
    est = estimator_for(small_exp)
    assert est.kind == "pem" and est.motor == study.motor
    with pytest.raises(ValueError, match="spectral density"):
        PEMEstimator(small_exp.maps, MotorNoise(0.0), small_exp.predictor(compile=False))


def test_pem_on_diverging_data_is_a_non_converged_fit(small_exp, study):
    exp = small_exp
    # 30 iterations (of the default 200) are enough to walk far into the box
    est = PEMEstimator(exp.maps, study.motor, exp.predictor(compile=False), max_iterations=30)
    u = prbs(60, 6.0, 5, 6, 1)
    y = np.cumsum(np.ones((60, 2)), axis=0)                           # runs away
    fit = est.fit(u, y, theta0=study.model.nominal, multistarts=1)
    assert np.all(np.isfinite(fit.theta)) and np.isfinite(fit.cost)
    assert not fit.converged
    with pytest.raises(ValueError, match="non-finite"):
        est.fit(u, np.full((60, 2), np.nan), theta0=study.model.nominal, multistarts=1)


def test_motor_noise_ml_matches_the_dense_likelihood(small_exp, study):
    """Data drawn exactly from N(yhat, Sigma_s + lam Sigma_w1): the estimate equals the
    brute-force dense likelihood's minimizer, and lies within 4 standard errors of lam."""
    exp = small_exp
    est = estimator_for(exp, "nonlinear")
    th = study.theta_true
    m = 8
    U = np.array([prbs(60, 6.0, 5, 6, s) for s in range(1, m + 1)])
    Y0 = np.stack([exp.predictor().outputs(th, u)[:, list(exp.model.measured_index)] for u in U])
    lam = 0.35
    S1 = motor_output_covariance(exp.model, th, T, 60, MotorNoise(1.0))
    Ss = total_output_covariance(study.Sigma, 60, None, 2)
    L = np.linalg.cholesky(Ss + lam * S1)
    rng = np.random.default_rng(11)
    Y = Y0 + (L @ rng.standard_normal((120, m))).T.reshape(m, 60, 2)
    res = motor_noise_ml(est, th, U, Y)
    R = (Y - Y0).reshape(m, -1)

    def dense(rho):
        Sig = Ss + math.exp(rho) * S1
        c = sla.cho_factor(Sig)
        return float(np.sum(R * sla.cho_solve(c, R.T).T) + m * np.linalg.slogdet(Sig)[1])

    ref = math.exp(minimize_scalar(dense, bounds=(math.log(1e-4), math.log(1e2)),
                                   method="bounded", options={"xatol": 1e-9}).x)
    assert res.psd == pytest.approx(ref, rel=1e-5)
    assert abs(math.log(res.psd / lam)) < 4 * res.log_std
    assert res.ci[0] < res.psd < res.ci[1]
    assert res.per_sample_std == pytest.approx(math.sqrt(res.psd / (2 * T)))


def test_virtual_subject_draws_the_shaped_noise(study):
    """The subject's motor noise is MotorNoise.sequence of its second draw (after the
    sensor noise), bit for bit."""
    m = MotorNoise(0.2, 0.2)
    vs = VirtualSubject(study.model, study.theta_true, T, sigma=study.sigma, motor_noise=m)
    tr = vs.simulate(np.zeros(40), seed=9)
    rng = np.random.default_rng(9)
    rng.standard_normal((40, 2))
    assert np.array_equal(tr.motor_noise, m.sequence(rng.standard_normal(40), T))
    assert vs.motor_noise == pytest.approx(m.std(T))


# --------------------------------------------------------------------------- the noise sweep
def test_remnant_fraction_and_its_density(loop, study, tmp_path):
    """The remnant of a density, by hand from the variances; the density of a remnant is
    its inverse; ranks and the summed relative MSE of small hand-made frames; the figure."""
    import pandas as pd
    from oed.report.noise import noise_sweep_figure
    from oed.studies import noise_sweep as ns
    subject = VirtualSubject(study.model, study.theta_true, T, sigma=study.sigma)
    u = prbs(300, 6.0, 5, 6, 1)
    V_u, V_w1, s2 = var = ns.output_variances(subject, loop, study.theta_true, u, T, study.sigma)
    clean, _ = subject.simulate_clean(u)
    np.testing.assert_allclose(V_u, clean[:, :2].var(axis=0))
    S = motor_output_covariance(loop, study.theta_true, T, 300, MotorNoise(1.0))
    np.testing.assert_allclose(V_w1, [np.diag(S)[0::2].mean(), np.diag(S)[1::2].mean()])
    r = ns.remnant_fraction(var, 0.2)
    assert r == pytest.approx(0.2 * V_w1.sum() / (V_u.sum() + 0.2 * V_w1.sum() + s2.sum()))
    assert ns.remnant_fraction(var, ns.density_for_remnant(var, 0.1)) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="remnant"):
        ns.density_for_remnant(var, 1.0)
    table = pd.DataFrame({"parameter": ["a", "b"], "var_prbs": [4.0, 1.0],
                          "var_prts": [3.0, 2.0], "var_multisine": [2.0, 3.0],
                          "var_optimal": [1.0, 4.0]})
    ranks = ns.parameter_ranks(table)
    assert ranks.loc["a"].tolist() == [4, 3, 2, 1] and ranks.loc["b"].tolist() == [1, 2, 3, 4]
    est = pd.DataFrame({"input": ["prbs", "prbs", "optimal"], "a": [1.0, 3.0, 2.0],
                        "b": [10.0, 10.0, 12.0]})
    got = ns.summed_relative_mse(est, ["a", "b"], [2.0, 10.0])
    assert got == pytest.approx({"prbs": 0.25, "optimal": 0.04})
    levels = [{"label": f"{f}x", "psd": f, "remnant": f / 10, "ranks": ranks,
               "rmse": {"prbs": f, "prts": f, "multisine": f, "optimal": f / 2}}
              for f in (0.3, 1.0)]
    path = noise_sweep_figure(levels, tmp_path / "sweep.png")
    assert path.stat().st_size > 10_000


def test_docstring_examples_run():
    import doctest
    import oed.experiment.noise as mod
    res = doctest.testmod(mod, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert res.attempted >= 2 and res.failed == 0
