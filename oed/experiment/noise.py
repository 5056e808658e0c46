"""Output covariance of the motor noise, and the bounds of an estimator under it.

The virtual subject (:mod:`oed.experiment.subject`) can carry human motor noise ``w``
inside the loop: ``w(t) = w_k`` on ``[kT, (k+1)T)``, ``w_k ~ N(0, q^2)``
i.i.d. (``q = trials.motor_noise``, in the unit of the model's
``motor_noise.signal``), added to that signal.  Through the *linearized*
closed loop (exact ZOH of the motor-noise column ``Bw``, ``Dw`` of
:class:`oed.model.closed_loop.ClosedLoopModel`) it adds to the measured outputs
``y_k`` (t = kT, k = 1..N, from rest; the indexing of :mod:`oed.experiment.maps`)

    y_k^w = sum_{j=0}^{k-1} g_{k-j} w_j,   g_1 = C Bwd + Dw,  g_m = C Ad^(m-1) Bwd,

i.e. ``Y^w = T_w w`` with ``T_w`` the (c N x N) block lower-triangular
Toeplitz matrix of the impulse response ``g`` (c measured outputs, rows
sample-major: row ``(k-1) c + i`` is output ``i`` at sample ``k``), and

    Sigma_w = q^2 T_w T_w^T                       (c N x c N),
    Sigma_tot = I_N (x) Sigma_sensor + Sigma_w.

``Sigma_w`` is not itself Toeplitz: the trial starts at rest, so the motor
noise's output variance grows over the first second or so before it is
stationary.

Bounds, for an output sensitivity matrix ``S`` (c N x p, unwhitened; from any
predictor, e.g. ``maps.at(theta).sensitivity(u, whiten=False)`` reshaped,
which gives ``dy/dln(theta)`` under the relative scaling):

* :func:`fisher_total`: ``F_tot = S^T Sigma_tot^-1 S``, the Fisher information
  with the full output covariance; ``F_tot^-1`` is the Cramer-Rao bound of an
  estimator that knew the noise model (never above the sandwich: the
  Gauss-Markov theorem);
* :func:`sandwich`: ``(S^T W S)^-1 S^T W Sigma_tot W S (S^T W S)^-1`` with
  ``W = I_N (x) Sigma_sensor^-1``, the asymptotic covariance of the output-error
  estimator that assumes white sensor noise (ours) while the truth has
  ``Sigma_tot``: the variance the Monte-Carlo trials should show.

Covariances are in the parameterization of ``S``: with relative sensitivities
they are covariances of ``ln theta``; :func:`raw_covariance` maps them to the
raw parameters.  Large solves use a Cholesky factor of ``Sigma_tot`` (no
explicit inverse); the p x p inverses are taken after equilibration (unit
diagonal), as :func:`oed.experiment.information.cramer_rao` does.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.linalg as sla

from oed.experiment.maps import _noise_whitener
from oed.model.closed_loop import ClosedLoopModel, build_model

__all__ = ["motor_impulse_response", "motor_output_covariance", "sensor_covariance",
           "total_output_covariance", "fisher_total", "sandwich", "raw_covariance",
           "NoiseBounds", "noise_bounds", "stack_sensitivity"]

log = logging.getLogger(__name__)


def _model(model) -> ClosedLoopModel:
    return model if isinstance(model, ClosedLoopModel) else build_model(model)


def _zoh_column(A: np.ndarray, b: np.ndarray, T: float):
    """Exact ZOH ``(Ad, bd)`` of ``x' = A x + b w`` by the augmented exponential (balanced)."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A * T
    M[:n, n:] = b.reshape(n, 1) * T
    _, (d, _) = sla.matrix_balance(M, permute=False, separate=True)
    E = sla.expm(M * np.outer(1.0 / d, d)) * np.outer(d, 1.0 / d)
    return E[:n, :n], E[:n, n]


def motor_impulse_response(model, theta, T: float, N: int) -> np.ndarray:
    """Impulse response ``g_m``, m = 1..N, from the held motor noise to the measured outputs.

    Parameters
    ----------
    model : ClosedLoopModel or ModelConfig
        Must name a ``motor_noise.signal``.
    theta : array_like (p,)
        Parameters of the linearization (the model's order and units).
    T : float
        Sample time (s).
    N : int
        Number of samples.

    Returns
    -------
    ndarray (N, c)
        ``g[m - 1, i]``: output ``i`` (the model's measured outputs) at ``t = m T``
        per unit of ``w_0`` held on ``[0, T)`` (output unit per motor-noise unit).
    """
    model = _model(model)
    if model.config.motor_noise_signal is None:
        raise ValueError(f"model {model.config.name!r} names no motor_noise signal")
    theta = np.asarray(theta, dtype=float).reshape(-1)
    A, _, C, _ = (np.array(m) for m in model.ss(theta))
    fw = ca.Function("motor_columns", [model.theta], [ca.densify(model.Bw), ca.densify(model.Dw)])
    Bw, Dw = (np.array(m).reshape(-1) for m in fw(theta))
    idx = list(model.measured_index)
    Cm, Dwm = C[idx], Dw[idx]
    Ad, bd = _zoh_column(A, Bw, float(T))
    g = np.empty((int(N), len(idx)))
    x = bd
    for m in range(int(N)):
        g[m] = Cm @ x
        x = Ad @ x
    g[0] += Dwm           # y_k = C x_k + Dw w_(k-1): sampled at the interval's end, w held
    return g


def _block_toeplitz(g: np.ndarray) -> np.ndarray:
    """``T_w`` (c N x N): row (k-1) c + i, column j holds g[k-1-j, i] for j <= k-1."""
    N, c = g.shape
    lag = np.arange(N)[:, None] - np.arange(N)[None, :]          # (N, N): k - 1 - j
    Tw = np.where(lag[:, None, :] >= 0, g[np.clip(lag, 0, None)].transpose(0, 2, 1), 0.0)
    return Tw.reshape(N * c, N)


def motor_output_covariance(model, theta, T: float, N: int, motor_noise: float) -> np.ndarray:
    """Covariance of the measured outputs over a trial caused by the motor noise.

    Parameters
    ----------
    model : ClosedLoopModel or ModelConfig
    theta : array_like (p,)
    T : float, sample time (s)
    N : int, samples
    motor_noise : float
        Standard deviation ``q`` of the held motor noise ``w_k`` (the unit of the
        model's motor-noise signal, Nm for seated balance).

    Returns
    -------
    ndarray (c N, c N)
        ``q^2 T_w T_w^T`` in the outputs' units squared, rows sample-major (the
        layout of ``sensitivity(...).reshape(N * c, p)``).
    """
    q = float(motor_noise)
    if not (np.isfinite(q) and q >= 0):
        raise ValueError(f"motor_noise must be a finite number >= 0, got {motor_noise!r}")
    Tw = _block_toeplitz(motor_impulse_response(model, theta, T, N))
    return (q * q) * (Tw @ Tw.T)


def sensor_covariance(sensor, c: int) -> np.ndarray:
    """Per-sample sensor covariance (c, c) from a std (float), c stds or a (c, c) matrix."""
    _noise_whitener(sensor, c)                     # validates (positive, symmetric, shape)
    s = np.asarray(sensor, dtype=float)
    return s.copy() if s.ndim == 2 else np.diag(np.broadcast_to(s, (c,)) ** 2)


def total_output_covariance(sensor, N: int, motor_cov=None, c: int | None = None) -> np.ndarray:
    """``Sigma_tot = I_N (x) Sigma_sensor + Sigma_w``: (c N, c N).

    Parameters
    ----------
    sensor : float, (c,) or (c, c)
        Sensor noise as the maps take it (a std for every channel, a std per
        channel, or the per-sample covariance); ``study.Sigma``.
    N : int, samples
    motor_cov : (c N, c N) array, optional
        :func:`motor_output_covariance` (None: sensor noise only).
    c : int, optional
        Number of measured outputs (needed only if ``sensor`` is a float and
        ``motor_cov`` is None).
    """
    if c is None:
        if np.ndim(sensor):
            c = int(np.shape(sensor)[0])
        elif motor_cov is not None:
            c = motor_cov.shape[0] // int(N)
        else:
            raise ValueError("the number of measured outputs is unknown: pass c")
    tot = np.kron(np.eye(int(N)), sensor_covariance(sensor, c))
    if motor_cov is not None:
        if motor_cov.shape != tot.shape:
            raise ValueError(f"motor_cov must be {tot.shape}, got {motor_cov.shape}")
        tot = tot + motor_cov
    return tot


def stack_sensitivity(S) -> np.ndarray:
    """An (N, c, p) sensitivity (the maps' layout) as (c N, p), rows sample-major."""
    S = np.asarray(S, dtype=float)
    return S.reshape(-1, S.shape[-1]) if S.ndim == 3 else S


def _inv_equilibrated(F: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive definite (p, p) matrix, equilibrated, by Cholesky."""
    F = 0.5 * (F + F.T)
    s = np.sqrt(np.diag(F))
    if not np.all(s > 0):
        raise ValueError("a parameter has no effect on the outputs (zero information)")
    E = F / np.outer(s, s)
    Ei = sla.cho_solve(sla.cho_factor(E, lower=True), np.eye(F.shape[0]))
    Fi = Ei / np.outer(s, s)
    return 0.5 * (Fi + Fi.T)


def fisher_total(S, Sigma_tot) -> np.ndarray:
    """Fisher information with the full output covariance, ``S^T Sigma_tot^-1 S``: (p, p).

    Parameters
    ----------
    S : (c N, p) or (N, c, p)
        Unwhitened output sensitivities (any scaling: the result is in the same).
    Sigma_tot : (c N, c N)
        Output covariance (:func:`total_output_covariance`), positive definite.
    """
    S = stack_sensitivity(S)
    L = sla.cholesky(Sigma_tot, lower=True)
    X = sla.solve_triangular(L, S, lower=True)
    F = X.T @ X
    return 0.5 * (F + F.T)


def _channels(S, sensor, channels) -> int:
    """The number c of measured outputs: from a per-channel sensor, an (N, c, p) S or
    ``channels``."""
    if channels is not None:
        return int(channels)
    if np.ndim(sensor):
        return int(np.shape(sensor)[0])
    if np.ndim(S) == 3:
        return int(np.shape(S)[1])
    raise ValueError("the number of measured outputs is unknown: pass S as (N, c, p), the "
                     "sensor noise per channel, or channels=c")


def sandwich(S, sensor, Sigma_tot, channels: int | None = None) -> np.ndarray:
    """Asymptotic covariance of the white-noise output-error estimator under ``Sigma_tot``.

    ``(S^T W S)^-1 S^T W Sigma_tot W S (S^T W S)^-1``, ``W = I_N (x) Sigma_sensor^-1``.

    Parameters
    ----------
    S : (N, c, p) or (c N, p)
        Unwhitened output sensitivities at the truth (rows sample-major).
    sensor : float, (c,) or (c, c)
        The sensor noise the estimator assumes (as the maps take it; ``study.Sigma``).
    Sigma_tot : (c N, c N)
        The true output covariance.
    channels : int, optional
        c, if neither S (2-D) nor a scalar ``sensor`` tells it.

    Returns
    -------
    ndarray (p, p), in the scaling of ``S``.

    Notes
    -----
    With the per-sample whitener ``Wh`` (``Wh^T Wh = Sigma_sensor^-1``) and
    ``Sw = (I (x) Wh) S``, the bread is ``Sw^T Sw`` (p x p, inverted after
    equilibration) and the meat ``Sw^T (I (x) Wh) Sigma_tot (I (x) Wh)^T Sw``:
    no inverse of the (c N x c N) matrix is needed.
    """
    c = _channels(S, sensor, channels)
    S = stack_sensitivity(S)
    cN, p = S.shape
    if cN % c or Sigma_tot.shape != (cN, cN):
        raise ValueError(f"S ({cN} rows) and Sigma_tot {Sigma_tot.shape} do not fit {c} channels")
    N = cN // c
    Wh = _noise_whitener(sensor, c)
    Sw = np.einsum("ij,kjp->kip", Wh, S.reshape(N, c, p)).reshape(cN, p)
    Sig = np.einsum("ij,kjlm,nm->kiln", Wh, Sigma_tot.reshape(N, c, N, c), Wh).reshape(cN, cN)
    Ai = _inv_equilibrated(Sw.T @ Sw)
    V = Ai @ (Sw.T @ Sig @ Sw) @ Ai
    return 0.5 * (V + V.T)


def raw_covariance(cov, theta, scaling: str = "relative") -> np.ndarray:
    """Map a covariance in the maps' scaling to the raw parameters (units of theta_i theta_j)."""
    if scaling not in ("relative", "none"):
        raise ValueError(f"unknown scaling {scaling!r}")
    theta = np.asarray(theta, dtype=float)
    return cov * np.outer(theta, theta) if scaling == "relative" else np.array(cov)


@dataclass
class NoiseBounds:
    """Covariances of the estimates at one input, in the raw parameters (p, p).

    Attributes
    ----------
    sensor : the sensor-noise-only Cramer-Rao bound (the table's CRB today)
    total : ``F_tot^-1``, the Cramer-Rao bound with the motor noise's output covariance
    sandwich : the white-noise estimator's asymptotic covariance under sensor + motor noise
    """

    sensor: np.ndarray
    total: np.ndarray
    sandwich: np.ndarray

    def std(self) -> dict:
        """Standard deviations ``{'sensor', 'total', 'sandwich'}: (p,)`` each."""
        return {k: np.sqrt(np.diag(getattr(self, k))) for k in ("sensor", "total", "sandwich")}


def noise_bounds(S, theta, sensor, Sigma_tot, scaling: str = "relative",
                 channels: int | None = None) -> NoiseBounds:
    """The three covariances of :class:`NoiseBounds` from sensitivities S at theta.

    Parameters
    ----------
    S : (N, c, p) or (c N, p), unwhitened sensitivities in ``scaling``
    theta : (p,), the parameters S was evaluated at (the truth)
    sensor : the sensor noise (float, (c,) or (c, c); ``study.Sigma``)
    Sigma_tot : (c N, c N) :func:`total_output_covariance`
    scaling : the scaling of S ('relative': dy/dln theta; 'none')
    channels : c, if neither S nor ``sensor`` tells it
    """
    c = _channels(S, sensor, channels)
    S = stack_sensitivity(S)
    sens = total_output_covariance(sensor, S.shape[0] // c, None, c)
    out = (_inv_equilibrated(fisher_total(S, sens)), _inv_equilibrated(fisher_total(S, Sigma_tot)),
           sandwich(S, sensor, Sigma_tot, c))
    return NoiseBounds(*(raw_covariance(v, theta, scaling) for v in out))
