"""The maximum-a-posteriori estimators with a lab's Gaussian prior: against an independent
scipy least-squares solve of the stacked (data + prior) residual written here, finite
differences, the prior's limit of a tight prior, and the posterior information."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import least_squares

from oed.experiment.maps import ExperimentMaps
from oed.experiment.signals import prbs
from oed.identification.estimator import Estimator, estimator_for
from oed.population.gaussian import GaussianPrior

SIGMA = 0.003
#: a stable subject away from the nominal one (as tests/test_estimate.py)
FACTORS = np.array([1.15, 1.10, 1.10, 0.90, 1.10, 0.90, 0.90, 1.05, 1.05, 0.90, 0.90])
#: the parameters the lab's prior speaks of: K1, K4, l12
WITH_PRIOR = (0, 3, 7)


@pytest.fixture(scope="module")
def maps60(model):
    return ExperimentMaps(model, 60, 0.1, SIGMA, "relative")


@pytest.fixture(scope="module")
def data(maps60, model_cfg):
    """One noisy PRBS trial of the subject nominal * FACTORS."""
    th = model_cfg.nominal * FACTORS
    u = prbs(60, 6.0, 3, 6, 1)
    y = maps60.at(th, derivatives=False).outputs(u)[:, :2]
    return u, y + SIGMA * np.random.default_rng(2).standard_normal(y.shape)


def _prior(cfg, cv, shift=1.0):
    """A prior at the nominal values (times ``shift``) of K1, K4, l12 with this CV."""
    return GaussianPrior.independent(
        cfg.names, {cfg.names[i]: (shift * cfg.nominal[i], cv) for i in WITH_PRIOR})


def _reference_map(maps, cfg, u, y, values: dict):
    """The MAP estimate by scipy's least_squares on the stacked residual, written here from
    the maps' outputs and the log-normal law (no OutputErrorProblem, no GaussianPrior), in
    x = ln|theta| with finite-difference Jacobians."""
    sign = np.sign(cfg.nominal)
    idx = [cfg.names.index(n) for n in values]
    med = np.log([abs(values[n][0]) for n in values])
    sd = np.sqrt(np.log1p(np.square([values[n][1] for n in values])))

    def resid(x):
        th = sign * np.exp(x)
        yhat = maps.at(th, derivatives=False).outputs(u)[:, :2]
        return np.concatenate([((yhat - y) / SIGMA).reshape(-1), (x[idx] - med) / sd])

    lo, hi = np.log(np.abs(cfg.lower)), np.log(np.abs(cfg.upper))
    res = least_squares(resid, np.log(np.abs(cfg.nominal)), bounds=(np.minimum(lo, hi),
                        np.maximum(lo, hi)), method="trf", x_scale=1.0, jac="3-point",
                        ftol=1e-15, xtol=1e-15, gtol=1e-15)
    return sign * np.exp(res.x), 0.5 * float(res.fun @ res.fun)


def test_map_estimate_is_the_stacked_least_squares_solution(maps60, model_cfg, data):
    u, y = data
    cfg = model_cfg
    values = {cfg.names[i]: (cfg.nominal[i], 0.05) for i in WITH_PRIOR}
    prior = GaussianPrior.independent(cfg.names, values)
    # the minimizer itself, to the reference's precision: the statistical stop (which ends
    # a noisy fit a few thousandths of a standard error short of it) is off
    est = Estimator(maps60, prior=prior, offset_tol=0.0)
    fit = est.fit(u, y, multistarts=1)
    assert fit.converged, fit.message
    ref_theta, ref_cost = _reference_map(maps60, cfg, u, y, values)
    np.testing.assert_allclose(fit.theta, ref_theta, rtol=1e-5)
    assert fit.cost == pytest.approx(ref_cost, rel=1e-9)
    assert fit.prior_cost == pytest.approx(prior.neg_log_density(fit.theta), rel=1e-12)
    assert 0 < fit.prior_cost < fit.cost
    assert fit.diagnostics()["prior_cost"] == fit.prior_cost
    # the prior moved the estimate: the ML fit of the same data is elsewhere
    ml = Estimator(maps60).fit(u, y, multistarts=1)
    assert ml.converged and ml.prior_cost is None and "prior_cost" not in ml.diagnostics()
    assert np.max(np.abs(np.log(ml.theta / fit.theta))) > 0.05
    # both optimizers agree on the MAP optimum
    trf = Estimator(maps60, prior=prior, method="trf").fit(u, y, multistarts=1)
    np.testing.assert_allclose(trf.theta, fit.theta, rtol=1e-5)


def test_a_tight_prior_pins_its_parameters_at_the_prior_median(maps60, model_cfg, data):
    """CV 1e-4 on K1, K4, l12 at 1.03 x nominal: the MAP estimate sits at that median (the
    data, whose Cramer-Rao std of these is 5-17 %, move them by far less than the prior's
    std 1e-4), the other parameters are still fitted."""
    u, y = data
    prior = _prior(model_cfg, 1e-4, shift=1.03)
    fit = Estimator(maps60, prior=prior).fit(u, y, multistarts=1)
    assert fit.converged, fit.message
    idx = list(WITH_PRIOR)
    np.testing.assert_allclose(np.abs(fit.theta[idx]), prior.median, rtol=2e-5)
    ml = Estimator(maps60).fit(u, y, multistarts=1)
    assert np.all(np.abs(ml.theta[idx] / (1.03 * model_cfg.nominal[idx]) - 1) > 1e-3)


@pytest.mark.parametrize("scaling", ["relative", "none"])
def test_prior_rows_of_the_residual_and_jacobian(model, model_cfg, data, scaling):
    """The residual is the data's followed by (ln|theta_P| - mean) / std; the Jacobian rows
    match central differences (d ln|theta| / dz = I for z = ln(theta / theta_ref)); the
    normal equations are J^T J and J^T r of the stacked Jacobian."""
    u, y = data
    maps = ExperimentMaps(model, 60, 0.1, SIGMA, scaling)
    cov = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.02], [0.0, 0.02, 0.01]])
    names = tuple(model_cfg.names[i] for i in WITH_PRIOR)
    prior = GaussianPrior(names, WITH_PRIOR, 11, np.log(np.abs(model_cfg.nominal[[0, 3, 7]])),
                          cov)
    prob = Estimator(maps, prior=prior).problem(u, y)
    bare = Estimator(maps).problem(u, y)
    th = model_cfg.nominal * FACTORS
    z = prob.to_z(th)
    r = prob.residual(z)
    assert r.shape == (prob.n_residuals + 3,) and prob.n_prior == 3
    np.testing.assert_array_equal(r[:-3], bare.residual(z))
    L = np.linalg.cholesky(cov)
    np.testing.assert_allclose(r[-3:], np.linalg.solve(L, np.log(np.abs(th[[0, 3, 7]]))
                                                       - prior.mean), rtol=1e-12)
    J = prob.jacobian(z)
    h = 1e-6
    fd = np.column_stack([(prob.residual(z + h * e) - prob.residual(z - h * e)) / (2 * h)
                          for e in np.eye(prob.p)])
    np.testing.assert_allclose(J[-3:], fd[-3:], rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    H, g = prob.normal_equations(z, r)
    np.testing.assert_allclose(H, J.T @ J, rtol=1e-12, atol=1e-12 * np.abs(H).max())
    np.testing.assert_allclose(g, J.T @ r, rtol=1e-10, atol=1e-12 * np.abs(g).max())


def test_posterior_information_and_covariance(maps60, model_cfg, data):
    """fisher/covariance of a MAP estimator: F_data + F_prior in either scaling (the prior's
    information on theta is diag(1/theta) F_prior,rel diag(1/theta)); posterior=False: the
    data's alone."""
    u, _ = data
    prior = _prior(model_cfg, 0.05)
    est, bare = Estimator(maps60, prior=prior), Estimator(maps60)
    th = model_cfg.nominal * FACTORS
    Fp = np.zeros((11, 11))
    idx = list(WITH_PRIOR)
    Fp[idx, idx] = 1.0 / np.log1p(0.05 ** 2)
    np.testing.assert_allclose(est.fisher(th, u, "relative"), bare.fisher(th, u, "relative")
                               + Fp, rtol=1e-12)
    np.testing.assert_allclose(est.fisher(th, u, "none"), bare.fisher(th, u, "none")
                               + Fp / np.outer(th, th), rtol=1e-12)
    np.testing.assert_array_equal(est.fisher(th, u, posterior=False), bare.fisher(th, u))
    C = est.covariance(th, u)
    np.testing.assert_allclose(np.linalg.inv(C) * np.outer(th, th),
                               bare.fisher(th, u, "relative") + Fp, rtol=1e-6)
    # the prior can only narrow the bound, most where the data say least
    assert np.all(np.diag(C) <= np.diag(bare.covariance(th, u)) * (1 + 1e-9))


def test_empty_prior_and_no_prior_fit_bit_for_bit(maps60, model_cfg, data):
    """A prior on no parameter adds no row: the fit equals the maximum-likelihood one to
    the bit (the path without a prior is the one the estimator always had)."""
    u, y = data
    a = Estimator(maps60).fit(u, y, multistarts=2)
    b = Estimator(maps60, prior=GaussianPrior.independent(model_cfg.names, {})).fit(
        u, y, multistarts=2)
    assert np.array_equal(a.theta, b.theta) and a.cost == b.cost
    assert np.array_equal(a.start_costs, b.start_costs) and a.nfev_total == b.nfev_total


def test_a_prior_for_other_parameters_is_refused(maps60):
    wrong = GaussianPrior.independent(["a", "b"], {"a": (1.0, 0.1)})
    with pytest.raises(ValueError, match="does not fit the estimated parameters"):
        Estimator(maps60, prior=wrong)


def test_estimators_of_a_study_take_its_lab_prior(model_cfg):
    """estimator_for passes the study's lab_prior to every estimator kind it builds (the
    preliminary fits, `oed fit`, `oed next` and the trials build theirs through it)."""
    from pathlib import Path

    from oed.app.config import load_study
    from oed.experiment.setup import Experiment

    study = load_study(Path(__file__).parent / "data" / "small.yaml")
    prior = _prior(study.model, 0.05)
    exp = Experiment.from_study(dataclasses.replace(study, lab_prior=prior))
    for kind in ("linear", "nonlinear"):
        assert estimator_for(exp, kind).prior is prior
    assert estimator_for(Experiment.from_study(study), "linear").prior is None
    assert estimator_for(exp, "linear", prior=None).prior is None


def test_pem_estimator_is_map_with_a_prior(model_cfg):
    """The prediction-error estimator's problem carries the prior's rows below the
    innovations, and its information is F_tot + F_prior."""
    from pathlib import Path

    from oed.app.config import load_study
    from oed.experiment.setup import Experiment

    study = load_study(Path(__file__).parent / "data" / "small_pem.yaml")
    prior = _prior(study.model, 0.05)
    exp = Experiment.from_study(dataclasses.replace(study, lab_prior=prior))
    est = estimator_for(exp)
    assert est.kind == "pem" and est.prior is prior
    th = study.theta_true
    u = exp.baseline()
    y = exp.predictor().outputs(th, u)[:, list(exp.model.measured_index)]
    prob = est.problem(u, y, th)
    z = prob.to_z(th * 1.02)
    r = prob.residual(z)
    assert r.shape == (prob.n_residuals + 3,)
    np.testing.assert_allclose(r[-3:], prior.residual(th * 1.02), rtol=1e-12)
    J = prob.jacobian(z)
    np.testing.assert_allclose(J[-3:], prior.jacobian_log(), rtol=0, atol=0)
    F = est.fisher(th, u, "relative")
    np.testing.assert_allclose(F - est.fisher(th, u, "relative", posterior=False),
                               prior.fisher(), rtol=1e-9, atol=1e-9 * np.abs(F).max())


def test_monte_carlo_trials_of_a_study_with_a_prior_are_map_fits(model_cfg):
    """run_trials (the prelim and trials stages) fits each simulated trial with the
    study's prior: every row is the MAP fit of that trial's data."""
    from pathlib import Path

    from oed.app.config import load_study
    from oed.experiment.setup import Experiment
    from oed.identification.trials import TrialTask, run_trials

    study = load_study(Path(__file__).parent / "data" / "small.yaml")
    prior = _prior(study.model, 0.05, shift=1.05)
    st = dataclasses.replace(study, lab_prior=prior)
    exp = Experiment.from_study(st)
    u = exp.baseline()
    tasks = [TrialTask("prbs", "prelim", i, 100 + i) for i in range(2)]
    res = run_trials(st, tasks, {"prbs": u}, st.theta_true, st.model.nominal, 1, workers=1,
                     keep_data=True, progress=False, estimators=("linear",))
    est = Estimator(exp.maps, prior=prior)
    bare = Estimator(exp.maps)
    for r, t in zip(res, tasks):
        fit = est.fit(u, r["y"], theta0=st.model.nominal, multistarts=1, seed=t.index)
        got = np.array([r["row"][n] for n in st.model.names])
        np.testing.assert_array_equal(got, fit.theta)
        assert r["row"]["cost"] == fit.cost
        ml = bare.fit(u, r["y"], theta0=st.model.nominal, multistarts=1, seed=t.index)
        assert not np.array_equal(got, ml.theta)
