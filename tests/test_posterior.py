"""Samples of a fit's posterior (oed.population.posterior): the Gaussian in log coordinates
by Monte Carlo, reproducibility, and redraws (never clipping) of unstable or out-of-box
draws."""
from __future__ import annotations

import numpy as np
import pytest

from oed.population.draws import PopulationError
from oed.population.posterior import posterior_cov, posterior_samples


def _info(p, scale, seed=0):
    """An SPD information matrix with correlations; its inverse has std ~ 1/sqrt(scale)."""
    A = np.random.default_rng(seed).standard_normal((p, p))
    C = A @ A.T / p + np.eye(p)
    return scale * C


def test_log_mean_and_covariance_match_the_gaussian(model_cfg):
    th = model_cfg.nominal
    p = th.size
    F = _info(p, 4e4)                 # log std ~ 0.5 %: every draw stable and in the box
    n = 2000
    d = posterior_samples(model_cfg, th, F, n, seed=3)
    assert d.theta.shape == (n, p) and d.attempts == n
    phi = np.log(np.abs(d.theta))
    cov = np.linalg.inv(F)            # independent of the Cholesky route of the module
    se = np.sqrt(np.diag(cov) / n)
    assert np.all(np.abs(phi.mean(0) - np.log(np.abs(th))) < 4.5 * se)
    S = np.cov(phi, rowvar=False)
    # sampling error of a covariance entry: sqrt((c_ii c_jj + c_ij^2) / n)
    tol = 5 * np.sqrt((np.outer(np.diag(cov), np.diag(cov)) + cov ** 2) / n)
    assert np.all(np.abs(S - cov) < tol)
    np.testing.assert_allclose(posterior_cov(F), cov, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(d.log_std, np.sqrt(np.diag(cov)), rtol=1e-10)
    assert np.all(np.sign(d.theta) == np.sign(th))


def test_reproducible_and_prefix_stable(model_cfg):
    th, F = model_cfg.nominal, _info(model_cfg.nominal.size, 1e3, seed=1)
    a = posterior_samples(model_cfg, th, F, 70, seed=11)
    b = posterior_samples(model_cfg, th, F, 70, seed=11)
    c = posterior_samples(model_cfg, th, F, 5, seed=11)
    np.testing.assert_array_equal(a.theta, b.theta)
    np.testing.assert_array_equal(a.theta[:5], c.theta)
    assert not np.array_equal(a.theta, posterior_samples(model_cfg, th, F, 70, seed=12).theta)


def test_broad_posterior_redraws_instead_of_clipping(model_cfg, model):
    th = model_cfg.nominal
    F = np.eye(th.size) * 4.0         # log std 0.5: many draws leave the box or are unstable
    d = posterior_samples(model_cfg, th, F, 40, seed=5)
    assert d.outside_box > 0 and d.attempts == 40 + d.outside_box + d.unstable
    lo, hi = model_cfg.lower, model_cfg.upper
    assert np.all((d.theta > lo) & (d.theta < hi))       # strictly inside: nothing clipped
    assert all(model.is_stable(t) for t in d.theta)


def test_bad_information_fails_clearly(model_cfg):
    th = model_cfg.nominal
    F = np.zeros((th.size, th.size))
    with pytest.raises(PopulationError, match="not positive definite"):
        posterior_samples(model_cfg, th, F, 3, seed=0)
    with pytest.raises(PopulationError, match="no draw in the box"):
        posterior_samples(model_cfg, th, np.eye(th.size) * 1e-4, 3, seed=0, max_attempts=20)
