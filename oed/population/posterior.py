"""Samples of a fit's posterior, for designs robust over what the recorded trials left open.

After the joint fit of a subject's recorded trials, the estimate ``theta_hat`` and the
information ``F`` of those trials at it (in the relative scaling, dy/d ln|theta|, plus
the lab prior's information when there is one) describe the subject as the Gaussian

    phi = ln|theta| ~ N(ln|theta_hat|, F^-1)

in the coordinates the estimator works in.  :func:`posterior_samples` draws ``n``
subjects from it: ``phi = ln|theta_hat| + R^-1 z`` with ``F = R^T R`` (Cholesky) and
``z ~ N(0, I)``, the sign of each parameter kept.  A draw outside the model's box or
with an unstable linearized closed loop is redrawn, never clipped.  The draws come
from one ``numpy.random.default_rng(seed)`` in blocks, each attempt consuming ``p``
standard normals in order, so

* the same ``(theta_hat, F, n, seed)`` gives the same array bit for bit;
* the first ``k`` samples of ``n`` do not depend on ``n``.

Used by ``oed next --robust`` and by the population comparison's lab route (a short
PRBS session, then a design robust over its posterior).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from oed.model.closed_loop import ClosedLoopModel, build_model
from oed.population.draws import MAX_ATTEMPTS, PopulationError, rejection_draws

__all__ = ["PosteriorDraw", "posterior_samples", "posterior_cov"]

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class PosteriorDraw:
    """Samples of a fit's posterior (:func:`posterior_samples`).

    Attributes
    ----------
    theta : ndarray (n, p), the samples in the model's order and units
    attempts : int, draws made (``attempts - n`` rejected)
    unstable : int, rejected for an unstable closed loop
    outside_box : int, rejected for a parameter outside the model's box
    log_std : ndarray (p,), the posterior's standard deviation of each ln|theta_i|
    """

    theta: np.ndarray
    attempts: int
    unstable: int
    outside_box: int
    log_std: np.ndarray

    def describe(self) -> str:
        """One line for reports: how many, how spread, how many redrawn."""
        return (f"{len(self.theta)} draws of the fit's posterior N(ln|theta_hat|, F^-1) "
                f"(log std {np.min(self.log_std):.3g}..{np.max(self.log_std):.3g}; "
                f"{self.attempts - len(self.theta)} of {self.attempts} redrawn: "
                f"{self.unstable} unstable, {self.outside_box} outside the box)")


def _factor(F_rel) -> np.ndarray:
    """The upper Cholesky factor R of F (F = R^T R), or PopulationError."""
    F = np.asarray(F_rel, dtype=float)
    if F.ndim != 2 or F.shape[0] != F.shape[1] or not np.all(np.isfinite(F)):
        raise PopulationError(f"posterior: the information must be a finite square matrix, "
                              f"got shape {F.shape}")
    try:
        return np.linalg.cholesky(0.5 * (F + F.T)).T
    except np.linalg.LinAlgError:
        raise PopulationError("posterior: the information of the fit is not positive definite "
                              "(some parameter is not identified by the recorded trials)") from None


def posterior_cov(F_rel) -> np.ndarray:
    """The posterior covariance of ln|theta|, ``F^-1`` (p, p)."""
    Ri = np.linalg.inv(_factor(F_rel))
    return Ri @ Ri.T


def posterior_samples(model_cfg, theta_hat, F_rel, n: int, seed, *,
                      max_attempts: int | None = None) -> PosteriorDraw:
    """``n`` stable in-box samples of ``N(ln|theta_hat|, F_rel^-1)`` in log coordinates.

    Parameters
    ----------
    model_cfg : ModelConfig or ClosedLoopModel
        The study's model (its box and closed loop decide which draws are kept).
    theta_hat : (p,) the fit's estimate (each entry nonzero; the signs are kept)
    F_rel : (p, p) the information at ``theta_hat`` in the relative scaling
        (symmetric positive definite)
    n : number of samples (>= 1)
    seed : int, SeedSequence or Generator
    max_attempts : rejected draws in a row before :class:`PopulationError`
        (default :data:`oed.population.draws.MAX_ATTEMPTS`)

    Returns
    -------
    PosteriorDraw

    Raises
    ------
    PopulationError
        A bad ``n`` or ``theta_hat``, an information that is not positive definite, or
        ``max_attempts`` rejected draws in a row.
    """
    model = model_cfg if isinstance(model_cfg, ClosedLoopModel) else build_model(model_cfg)
    cfg = model.config
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise PopulationError(f"n: expected a number of samples >= 1, got {n!r}")
    theta_hat = np.asarray(theta_hat, dtype=float).reshape(-1)
    p = len(cfg.names)
    if theta_hat.shape != (p,) or not np.all(np.isfinite(theta_hat)) or np.any(theta_hat == 0):
        raise PopulationError(f"posterior: theta_hat must be {p} finite nonzero values, got "
                              f"{theta_hat.tolist()}")
    R = _factor(F_rel)
    if R.shape != (p, p):
        raise PopulationError(f"posterior: the information must be ({p}, {p}), got {R.shape}")
    max_attempts = MAX_ATTEMPTS if max_attempts is None else int(max_attempts)
    sign, mu = np.sign(theta_hat), np.log(np.abs(theta_hat))
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

    def fail(got, outside, unstable):
        return (f"posterior of model {cfg.name!r}: sample {got + 1} of {n}: no draw in the "
                f"box with a stable closed loop in {max_attempts} draws ({outside} outside "
                f"the box, {unstable} unstable so far); the recorded trials leave the "
                "parameters too uncertain for a posterior-robust design")

    (out,), attempts, unstable, outside = rejection_draws(
        rng, int(n), p, lambda Z: (sign * np.exp(mu + np.linalg.solve(R, Z.T).T),),
        cfg.lower, cfg.upper, model.is_stable, max_attempts, fail)
    log_std = np.sqrt(np.diag(posterior_cov(F_rel)))
    log.info("posterior: %d sample(s), %d of %d draws rejected (%d unstable, %d outside the "
             "box)", n, attempts - n, attempts, unstable, outside)
    return PosteriorDraw(out, attempts, unstable, outside, log_std)
