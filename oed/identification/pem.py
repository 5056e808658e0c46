"""The prediction-error estimator of a subject with motor noise, and the motor noise's own
maximum-likelihood estimate.

Model: for trial ``j`` (input ``u_j``, from rest) the measured outputs are

    y_j = yhat(theta; u_j) + v_j,   v_j ~ N(0, Sigma_tot),
    Sigma_tot = I_N (x) Sigma_sensor + Sigma_w(theta_n, motor),

``yhat`` the nonlinear closed loop's noise-free outputs (its exact predictor,
:class:`oed.experiment.predictor.NonlinearPredictor`) and ``Sigma_w`` the output covariance
of the motor noise propagated through the loop linearized at ``theta_n``
(:mod:`oed.experiment.noise`).  The predictor of ``y_jk`` from the past outputs is the
nonlinear trajectory corrected by the Kalman filter of that linear noise model, and its
normalized innovations are

    e_j = L^-1 (y_j - yhat(theta; u_j)),   Sigma_tot = L L^T,

the time-varying Kalman filter from rest written as one triangular solve (exact for the
start at rest, where a steady-state gain is not).  The estimate minimizes
``0.5 sum_j ||e_j||^2`` (the Gaussian likelihood of the innovations) with the projected
Levenberg-Marquardt of :mod:`oed.identification.estimator`, its Jacobian
``-L^-1 dyhat/dtheta`` exact by algorithmic differentiation of the compiled predictor.

The noise model is held fixed during a fit: ``theta_n`` is the fit's first start (in
the pipeline theta_hat) and the motor noise is the preliminary fits' estimate
(:func:`motor_noise_ml`).  So the estimate is the generalized least-squares (Markov)
estimate of the output-error model under the full noise covariance: consistent for any
positive-definite ``Sigma_tot``, with the asymptotic covariance ``F_tot^-1``,
``F_tot = S^T Sigma_tot^-1 S``, when ``Sigma_tot`` is the subject's -- the bound the
design optimizes (``information.noise: total``).  What it gives up against a Kalman gain
that moves with theta (an extended Kalman filter re-linearized along the trajectory at
every iterate): the information in the noise covariance's own dependence on theta, and
the noise's propagation through the nonlinear rather than the linearized loop; what it
gains: one Cholesky factor per fit (cached across fits with the same noise model), a
residual that costs one triangular solve, and the estimator's bound in closed form.  The
dense factor limits a trial to :data:`oed.experiment.noise.MAX_TOTAL_ROWS` outputs.

The motor noise's spectral density is estimated by maximum likelihood with theta held
at a fit (:func:`motor_noise_ml`): in the eigenbasis of
``Sigma_sensor^-1/2 Sigma_w1 Sigma_sensor^-1/2`` (``Sigma_w1`` at unit density) the
likelihood is a sum of scalar terms, minimized over ``ln psd`` exactly, and its Fisher
information gives the standard error.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from oed.experiment.information import cramer_rao
from oed.experiment.noise import MotorNoise, motor_factor, total_whitener
from oed.identification.estimator import ESTIMATORS, Estimator, OutputErrorProblem, _inputs

__all__ = ["PEMEstimator", "MotorNoiseEstimate", "motor_noise_ml"]

log = logging.getLogger(__name__)

#: noise models (Cholesky factors) a PEM estimator keeps, most recently used last
_CACHE_SIZE = 4


class PEMEstimator(Estimator):
    """The prediction-error estimator (``estimator: pem``): an :class:`Estimator` whose
    residuals are the Kalman innovations of the full noise model (module docstring).

    Parameters
    ----------
    maps : ExperimentMaps of the study (any information noise: only its N, T, sensor
        noise and scaling are used)
    motor : MotorNoise
        The motor noise the predictor assumes (the preliminary fits' estimate).
    predictor : NonlinearPredictor of the same model, N, T and sensor noise
    noise_theta : (p,), optional
        The linearization of the noise model; default each fit's first start.
    options : as :class:`Estimator` (box, tolerances, method, ...)
    """

    def __init__(self, maps, motor: MotorNoise, predictor, noise_theta=None, **options):
        if not isinstance(motor, MotorNoise) or not motor.psd > 0:
            raise ValueError(f"the pem estimator needs motor noise with a spectral density "
                             f"> 0, got {motor!r}")
        if predictor is None:
            raise ValueError("the pem estimator predicts with the nonlinear closed loop: "
                             "pass its predictor")
        super().__init__(maps, predictor=predictor, **options)
        self.kind = "pem"
        self.motor = motor
        self.noise_theta = None if noise_theta is None else self.check_theta(noise_theta,
                                                                             "noise_theta")
        self._whiteners: dict = {}

    def whitener(self, theta):
        """The :class:`~oed.experiment.noise.TotalWhitener` of the noise model at theta
        (cached)."""
        theta = np.asarray(theta, dtype=float)
        key = (theta.tobytes(), self.motor)
        w = self._whiteners.pop(key, None)
        if w is None:
            m = self.maps
            w = total_whitener(m.model, theta, m.T, m.N, m.sigma, self.motor)
        self._whiteners[key] = w
        while len(self._whiteners) > _CACHE_SIZE:
            self._whiteners.pop(next(iter(self._whiteners)))
        return w

    def problem(self, inputs, outputs, theta0=None) -> OutputErrorProblem:
        """The innovations' least-squares problem, its noise model at ``noise_theta``
        (else ``theta0``, else the reference)."""
        th = self.noise_theta if self.noise_theta is not None else \
            (self.theta_ref if theta0 is None else np.asarray(theta0, dtype=float))
        return OutputErrorProblem(self.maps, inputs, outputs, self.lower, self.upper,
                                  self.theta_ref, self.predictor, whitener=self.whitener(th),
                                  prior=self.prior)

    def fisher(self, theta, inputs, scaling: str = "none", posterior: bool = True) -> np.ndarray:
        """``F_tot = sum_j S_j^T Sigma_tot^-1 S_j`` at theta (the noise model at theta and
        this estimator's motor noise): the inverse of this estimator's asymptotic
        covariance when the noise model is the subject's; with a prior and ``posterior``
        the posterior information ``F_tot + F_prior``."""
        if scaling not in ("none", "relative"):
            raise ValueError(f"scaling must be 'none' or 'relative', got {scaling!r}")
        theta = np.asarray(theta, dtype=float).reshape(-1)
        u = _inputs(self.maps, inputs)
        uniq, counts = np.unique(u, axis=0, return_counts=True)
        white = self.whitener(theta)
        F = sum(c * white.fisher(self.predictor.sensitivity(theta, uj))
                for uj, c in zip(uniq, counts))
        if self.predictor.scaling != scaling:
            d = theta if scaling == "relative" else 1.0 / theta
            F = F * np.outer(d, d)
        F = 0.5 * (F + F.T)
        return self.with_prior(F, theta, scaling) if posterior else F

    def covariance(self, theta, inputs, posterior: bool = True) -> np.ndarray:
        """``F_tot^-1`` of the raw parameters (p, p), inverted in the relative scaling (with
        a prior and ``posterior``: ``(F_tot + F_prior)^-1``)."""
        theta = np.asarray(theta, dtype=float).reshape(-1)
        return cramer_rao(self.fisher(theta, inputs, "relative", posterior), theta,
                          "relative").covariance


@ESTIMATORS.register("pem", "prediction error: the nonlinear closed loop's trajectory "
                     "corrected by the Kalman filter of the motor and sensor noise model")
def _pem(exp, **options) -> PEMEstimator:
    motor = exp.motor
    if motor is None:
        raise ValueError(f"{exp.study.source}: the pem estimator needs the subject's motor "
                         "noise (noise.motor or trials.motor_noise > 0)")
    return PEMEstimator(exp.maps, motor, exp.predictor(), **options)


@dataclass
class MotorNoiseEstimate:
    """The maximum-likelihood motor noise of a set of trials, theta held.

    Attributes
    ----------
    motor : MotorNoise, the estimate (the assumed time constant, the estimated density)
    psd : its spectral density ((signal unit)^2/Hz)
    log_std : standard error of ln psd (from the Fisher information)
    ci : (low, high) 95 % interval of psd (``exp(ln psd -+ 1.96 log_std)``)
    per_sample_std : the held per-sample std at the study's T
    n_trials : trials used
    """

    motor: MotorNoise
    psd: float
    log_std: float
    ci: tuple
    per_sample_std: float
    n_trials: int

    def to_dict(self, unit: str = "") -> dict:
        return {"psd": self.psd, "unit": f"{unit}^2/Hz" if unit else "",
                "time_constant": self.motor.time_constant, "log_std": self.log_std,
                "ci95": list(self.ci), "per_sample_std": self.per_sample_std,
                "n_trials": self.n_trials,
                "method": "maximum likelihood of the innovations with theta held at the fit"}


def motor_noise_ml(est: Estimator, theta, inputs, outputs, time_constant: float = 0.0,
                   bracket: tuple = (1e-8, 1e4)) -> MotorNoiseEstimate:
    """Maximum-likelihood spectral density of the motor noise, with theta held.

    Parameters
    ----------
    est : an Estimator with a nonlinear predictor (its maps give N, T, the sensor noise)
    theta : (p,) the fit the residuals are taken at (also the noise model's linearization),
        or (m, p): each trial's own fit (the noise model at their mean)
    inputs : (N,) or (m, N); outputs : (N, c) or (m, N, c)
    time_constant : the assumed low-pass of the motor noise (s; 0: white)
    bracket : (lowest, highest) density searched ((signal unit)^2/Hz)

    Returns
    -------
    MotorNoiseEstimate

    Notes
    -----
    With ``D = I_N (x) Sigma_sensor`` and ``D^-1/2 Sigma_w1 D^-1/2 = V diag(mu) V^T``,
    ``-2 ln L(lambda) = sum_j sum_i rt_ji^2 / (1 + lambda mu_i) + m sum_i ln(1 + lambda mu_i)``
    + const, ``rt_j = V^T D^-1/2 r_j``, ``r_j = y_j - yhat(theta; u_j)``; the Fisher
    information of ``ln lambda`` is ``(m / 2) sum_i (lambda mu_i / (1 + lambda mu_i))^2``.
    """
    if est.predictor is None:
        raise ValueError("motor_noise_ml needs an estimator with the nonlinear predictor")
    prob = OutputErrorProblem(est.maps, inputs, outputs, est.lower, est.upper, est.theta_ref,
                              est.predictor)
    thetas = np.asarray(theta, dtype=float)
    if thetas.ndim == 2:
        # each trial's residual at its own fit; the noise model at their mean
        if thetas.shape != (prob.m, est.p):
            raise ValueError(f"theta must be (p,) or one row per trial ({prob.m}, {est.p}), got "
                             f"{thetas.shape}")
        yhat = np.stack([prob.predict(t)[j] for j, t in enumerate(thetas)])
        theta = thetas.mean(axis=0)
    else:
        theta = thetas.reshape(-1)
        yhat = prob.predict(theta)
    if not np.all(np.isfinite(yhat)):
        raise ValueError("the prediction at theta is not finite: no motor-noise estimate")
    r = (prob.outputs - yhat)                                         # (m, N, c)
    m, N, c = r.shape
    maps = est.maps
    unit = MotorNoise(1.0, float(time_constant))
    G = motor_factor(maps.model, theta, maps.T, N, unit)              # Sigma_w1 = G G^T
    Wh = np.asarray(maps.whitener, dtype=float)                       # (c, c): Wh^T Wh = S^-1
    Gt = np.einsum("ij,kjl->kil", Wh, G.reshape(N, c, -1)).reshape(N * c, -1)
    mu, V = sla.eigh(Gt @ Gt.T)
    mu = np.clip(mu, 0.0, None)
    rw = np.einsum("ij,mkj->mki", Wh, r).reshape(m, N * c)
    rt2 = ((rw @ V) ** 2).sum(axis=0)                                 # (cN,)

    def nll(rho):
        d = 1.0 + math.exp(rho) * mu
        return float(np.sum(rt2 / d) + m * np.sum(np.log(d)))

    from scipy.optimize import minimize_scalar      # here: scipy.optimize takes ~0.4 s to import

    lo, hi = math.log(bracket[0]), math.log(bracket[1])
    opt = minimize_scalar(nll, bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-10, "maxiter": 500})
    rho = float(opt.x)
    if rho - lo < 1e-3 or hi - rho < 1e-3:
        log.warning("motor noise: the likelihood is largest at the end of the searched range "
                    "[%g, %g]", *bracket)
    lam = math.exp(rho)
    a = lam * mu / (1.0 + lam * mu)
    info = 0.5 * m * float(np.sum(a * a))
    se = 1.0 / math.sqrt(info) if info > 0 else math.inf
    motor = MotorNoise(lam, float(time_constant))
    return MotorNoiseEstimate(motor, lam, se, (lam * math.exp(-1.96 * se),
                                               lam * math.exp(1.96 * se)),
                              motor.std(maps.T), m)
