"""Output covariance of the motor noise, and the bounds of an estimator under it.

The virtual subject (:mod:`oed.experiment.subject`) can carry human motor noise ``w``
inside the loop: ``w(t) = w_k`` on ``[kT, (k+1)T)``, added to the model's
``motor_noise.signal``, with ``w_k ~ N(0, q^2)`` i.i.d. for white noise (a study's
``noise.motor`` gives its spectral density, :class:`MotorNoise`; ``q = sqrt(psd / (2 T))``)
or a stationary first-order process (:meth:`MotorNoise.sequence`).  Through the *linearized*
closed loop (exact ZOH of the motor-noise column ``Bw``, ``Dw`` of
:class:`oed.model.closed_loop.ClosedLoopModel`) it adds to the measured outputs
``y_k`` (t = kT, k = 1..N, from rest; the indexing of :mod:`oed.experiment.maps`)

    y_k^w = sum_{j=0}^{k-1} g_{k-j} w_j,   g_1 = C Bwd + Dw,  g_m = C Ad^(m-1) Bwd,

i.e. ``Y^w = T_w w`` with ``T_w`` the (c N x N) block lower-triangular
Toeplitz matrix of the impulse response ``g`` (c measured outputs, rows
sample-major: row ``(k-1) c + i`` is output ``i`` at sample ``k``), and

    Sigma_w = q^2 T_w T_w^T                       (c N x c N),
    Sigma_tot = I_N (x) Sigma_sensor + Sigma_w

(for shaped noise ``Sigma_w = G G^T``, ``G`` = ``T_w`` times the process's filter
matrix, :func:`motor_factor`).  :class:`TotalWhitener` holds the Cholesky factor of
``Sigma_tot``: the experiment maps whiten with it under ``information.noise: total``
and the prediction-error estimator (:mod:`oed.identification.pem`) takes its
innovations with it.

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
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.linalg as sla

from oed.model.closed_loop import ClosedLoopModel, build_model

__all__ = ["MotorNoise", "motor_impulse_response", "motor_factor", "motor_output_covariance",
           "sensor_covariance", "total_output_covariance", "TotalWhitener", "total_whitener",
           "fisher_total", "sandwich", "raw_covariance", "NoiseBounds", "noise_bounds",
           "stack_sensitivity", "square_root_factor", "MAX_TOTAL_ROWS"]

#: Most stacked output rows (c N) of a full output covariance: Sigma_tot is a dense
#: (c N, c N) matrix factored by Cholesky (128 MB and a few seconds at 4000 rows).
MAX_TOTAL_ROWS = 4000

log = logging.getLogger(__name__)


def _noise_whitener(sigma, ny: int) -> np.ndarray:
    """Return W with W^T W = Sigma^-1 for Sigma = sigma^2 I (float), diag(sigma^2) (a
    vector of ny standard deviations) or a (ny, ny) matrix."""
    s = np.asarray(sigma, dtype=float)
    if s.ndim == 0 or s.shape == (ny,) and ny > 1:
        if not np.all(np.isfinite(s) & (s > 0)):
            raise ValueError(f"sigma must be positive numbers, got {sigma!r}")
        return np.eye(ny) / s
    if s.shape != (ny, ny) or not np.allclose(s, s.T):
        raise ValueError(f"Sigma must be a symmetric ({ny}, {ny}) matrix")
    L = np.linalg.cholesky(s)            # Sigma = L L^T
    return sla.solve_triangular(L, np.eye(ny), lower=True)   # W = L^-1


def _model(model) -> ClosedLoopModel:
    return model if isinstance(model, ClosedLoopModel) else build_model(model)


@dataclass(frozen=True)
class MotorNoise:
    """Human motor noise as a spectral density, so that a subject's noise is the same at
    any sample rate.

    The motor noise is a zero-mean Gaussian process added to the model's
    ``motor_noise.signal``, with one-sided power spectral density ``psd`` (the
    signal's unit squared per Hz) at low frequency, white or shaped by a first-order
    low-pass of time constant ``time_constant`` (s).  On the sample grid of ``T`` it
    is held over each sample, ``w(t) = w_k`` on ``[kT, (k+1)T)``, with

        w_k = a w_(k-1) + sqrt(1 - a^2) s xi_k,   a = exp(-T / time_constant)
        (a = 0: white),   s^2 = psd (1 - a) / (2 T (1 + a)),

    started stationary (``w_0 = s xi_0``), ``xi_k`` i.i.d. standard normal.  The held
    sequence's spectral density at 0 Hz, ``2 T s^2 (1 + a) / (1 - a)``, is ``psd``
    at every ``T``; without the low-pass ``s = sqrt(psd / (2 T))`` (1 Nm per 0.1 s
    sample is 0.2 Nm^2/Hz).

    Parameters
    ----------
    psd : float
        One-sided power spectral density at 0 Hz, ``>= 0`` ((signal unit)^2/Hz).
    time_constant : float
        Low-pass time constant (s), ``>= 0``; 0: white.

    Examples
    --------
    >>> m = MotorNoise(0.2)
    >>> round(m.std(0.1), 12), m.pole(0.1)
    (1.0, 0.0)
    >>> round(MotorNoise.from_std(1.0, 0.1).psd, 12)
    0.2
    """

    psd: float
    time_constant: float = 0.0

    def __post_init__(self):
        for name in ("psd", "time_constant"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"motor noise {name} must be a finite number >= 0, got {v!r}")

    @classmethod
    def from_std(cls, std: float, T: float) -> "MotorNoise":
        """White motor noise of per-sample standard deviation ``std`` held over ``T``."""
        std = float(std)
        if not (np.isfinite(std) and std >= 0):
            raise ValueError(f"motor noise std must be a finite number >= 0, got {std!r}")
        return cls(2.0 * float(T) * std * std)

    def pole(self, T: float) -> float:
        """The per-sample AR(1) coefficient ``a = exp(-T / time_constant)`` (0: white)."""
        return math.exp(-float(T) / self.time_constant) if self.time_constant > 0 else 0.0

    def std(self, T: float) -> float:
        """Marginal standard deviation ``s`` of the held ``w_k`` at sample time ``T``."""
        a = self.pole(T)
        return math.sqrt(self.psd * (1.0 - a) / (2.0 * float(T) * (1.0 + a)))

    def scaled(self, factor: float) -> "MotorNoise":
        """The same shape with ``factor`` times the spectral density."""
        return MotorNoise(self.psd * float(factor), self.time_constant)

    def sequence(self, xi: np.ndarray, T: float) -> np.ndarray:
        """The held sequence ``w`` (N,) from standard normal draws ``xi`` (N,).

        White: ``s xi`` (bit for bit); shaped: the stationary AR(1) recursion, by
        ``scipy.signal.lfilter`` (no loop over samples).
        """
        s, a = self.std(T), self.pole(T)
        xi = np.asarray(xi, dtype=float)
        if a == 0.0:
            return s * xi
        import scipy.signal as sps            # here: scipy.signal takes ~1 s to import

        c = math.sqrt(1.0 - a * a)
        x = xi.copy()
        x[0] = x[0] / c                       # w_0 = s xi_0: the stationary start
        return s * sps.lfilter([c], [1.0, -a], x)

    def describe(self, unit: str = "") -> str:
        u = f" {unit}^2/Hz" if unit else ""
        shape = f", low-pass {self.time_constant:g} s" if self.time_constant > 0 else ", white"
        return f"{self.psd:.4g}{u}{shape}"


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


def _shaped_factor(g: np.ndarray, motor: "MotorNoise", T: float) -> np.ndarray:
    """``G`` (c N, N) with ``Sigma_w = G G^T``: the outputs per standard-normal draw xi_j."""
    N = g.shape[0]
    s, a = motor.std(T), motor.pole(T)
    if a == 0.0:
        return s * _block_toeplitz(g)
    c = math.sqrt(1.0 - a * a)
    # w = s M xi with M[k, 0] = a^k and M[k, j] = c a^(k - j) (1 <= j <= k): the outputs
    # per xi_j are g convolved with the AR impulse c a^m, and per xi_0 the same over c
    h = c * a ** np.arange(N)
    gs = np.stack([np.convolve(g[:, i], h)[:N] for i in range(g.shape[1])], axis=1)
    G = _block_toeplitz(gs)
    G[:, 0] /= c
    return s * G


def motor_factor(model, theta, T: float, N: int, motor) -> np.ndarray:
    """A factor ``G`` of the motor noise's output covariance, ``Sigma_w = G G^T``.

    Parameters
    ----------
    model : ClosedLoopModel or ModelConfig (with a ``motor_noise.signal``)
    theta : array_like (p,)
    T : float, sample time (s)
    N : int, samples
    motor : MotorNoise, or a float: the per-sample std of white held noise

    Returns
    -------
    ndarray (c N, N)
        Column j: the measured outputs (rows sample-major) per unit of the j-th
        standard-normal draw of :meth:`MotorNoise.sequence`.
    """
    if not isinstance(motor, MotorNoise):
        motor = MotorNoise.from_std(motor, T)
    return _shaped_factor(motor_impulse_response(model, theta, T, N), motor, float(T))


def motor_output_covariance(model, theta, T: float, N: int, motor_noise) -> np.ndarray:
    """Covariance of the measured outputs over a trial caused by the motor noise.

    Parameters
    ----------
    model : ClosedLoopModel or ModelConfig
    theta : array_like (p,)
    T : float, sample time (s)
    N : int, samples
    motor_noise : float or MotorNoise
        A float is the standard deviation ``q`` of white held motor noise ``w_k``
        (the unit of the model's motor-noise signal, Nm for seated balance); a
        :class:`MotorNoise` gives its spectral density and shape.

    Returns
    -------
    ndarray (c N, c N)
        ``G G^T`` (:func:`motor_factor`; ``q^2 T_w T_w^T`` for white noise) in the
        outputs' units squared, rows sample-major (the layout of
        ``sensitivity(...).reshape(N * c, p)``).
    """
    if not isinstance(motor_noise, MotorNoise):
        q = float(motor_noise)
        if not (np.isfinite(q) and q >= 0):
            raise ValueError(f"motor_noise must be a finite number >= 0, got {motor_noise!r}")
        Tw = _block_toeplitz(motor_impulse_response(model, theta, T, N))
        return (q * q) * (Tw @ Tw.T)
    G = motor_factor(model, theta, T, N, motor_noise)
    return G @ G.T


class TotalWhitener:
    """Whitening by the full output covariance: ``L^-1`` with ``Sigma_tot = L L^T``.

    Applied to stacked outputs (rows sample-major, c per sample), ``L^-1 (y - yhat)``
    are the normalized innovations of the linear Gaussian output model: what a
    time-varying Kalman predictor from rest produces, scaled to unit variance.

    Parameters
    ----------
    Sigma_tot : (c N, c N) positive definite
    c : int, measured outputs per sample
    factor : (c N, c N) lower triangular with a positive diagonal, optional
        ``L`` itself, when it is known (:func:`square_root_factor`); default the
        Cholesky factor of Sigma_tot

    Attributes
    ----------
    L : (c N, c N) lower Cholesky factor; N, c
    logdet : log det Sigma_tot
    """

    def __init__(self, Sigma_tot: np.ndarray, c: int, factor=None):
        cN = Sigma_tot.shape[0]
        if cN % int(c) or Sigma_tot.shape != (cN, cN):
            raise ValueError(f"Sigma_tot {Sigma_tot.shape} does not fit {c} outputs per sample")
        self.c, self.N = int(c), cN // int(c)
        if factor is None:
            self.L = sla.cholesky(Sigma_tot, lower=True, check_finite=True)
        else:
            self.L = np.asarray(factor, dtype=float)
            if self.L.shape != (cN, cN):
                raise ValueError(f"factor {self.L.shape} does not fit Sigma_tot {(cN, cN)}")
        self.logdet = 2.0 * float(np.sum(np.log(np.diag(self.L))))

    def _solve(self, X, trans: int) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        shape = X.shape
        if shape[0] == self.N and (X.ndim == 2 and shape[1] == self.c or
                                   X.ndim >= 3 and shape[1] == self.c):
            X2 = X.reshape(self.N * self.c, -1)           # (N, c, ...) -> (c N, k)
        elif shape[0] == self.N * self.c:
            X2 = X.reshape(shape[0], -1)
        else:
            raise ValueError(f"cannot whiten an array of shape {shape}: expected (N, c, ...) or "
                             f"(c N, ...) with N = {self.N}, c = {self.c}")
        out = sla.solve_triangular(self.L, X2, lower=True, trans=trans, check_finite=False)
        return out.reshape(shape)

    def apply(self, X) -> np.ndarray:
        """``L^-1 X`` for X (N, c, ...) or (c N, ...); the same shape."""
        return self._solve(X, 0)

    def adjoint(self, X) -> np.ndarray:
        """``L^-T X`` (the adjoint of :meth:`apply`); the same shape."""
        return self._solve(X, 1)

    def fisher(self, S) -> np.ndarray:
        """``S^T Sigma_tot^-1 S`` (p, p), symmetric, for unwhitened sensitivities S
        ((N, c, p) or (c N, p))."""
        X = self.apply(S).reshape(self.N * self.c, -1)
        F = X.T @ X
        return 0.5 * (F + F.T)


def total_whitener(model, theta, T: float, N: int, sensor, motor) -> TotalWhitener:
    """The :class:`TotalWhitener` of the sensor noise and the motor noise at theta.

    Parameters
    ----------
    model : ClosedLoopModel or ModelConfig
    theta : (p,) the linearization the motor noise is propagated through
    T, N : sample time (s) and samples
    sensor : float, (c,) or (c, c): the sensor noise (``study.Sigma``)
    motor : MotorNoise or per-sample std (float)

    Raises
    ------
    ValueError
        If ``c N`` exceeds :data:`MAX_TOTAL_ROWS` (the dense covariance would not fit).
    """
    model = _model(model)
    c = len(model.measured_index)
    if c * int(N) > MAX_TOTAL_ROWS:
        raise ValueError(f"the full output covariance has {c * int(N)} rows, more than "
                         f"{MAX_TOTAL_ROWS}: use at most N = {MAX_TOTAL_ROWS // c} samples with "
                         f"the motor noise's information (information.noise: total) or "
                         f"information.noise: sensor")
    G = motor_factor(model, theta, T, N, motor)
    Sigma = total_output_covariance(sensor, int(N), G @ G.T, c)
    try:
        return TotalWhitener(Sigma, c)
    except np.linalg.LinAlgError:
        # G G^T dwarfs the sensor part (a strong motor noise through a slow loop): the
        # Cholesky factorization of the sum breaks down in round-off; the QR of the
        # stacked square roots gives the same factor, backward stably
        log.info("the full output covariance is too ill-conditioned for a Cholesky "
                 "factorization (motor noise %s through the loop at theta): factored by QR "
                 "of its square roots", motor)
        return TotalWhitener(Sigma, c, factor=square_root_factor(
            G, sensor_covariance(sensor, c), int(N)))


def square_root_factor(G, sensor_cov, N: int) -> np.ndarray:
    """The lower Cholesky factor of ``I_N (x) Sigma_sensor + G G^T`` from its square roots.

    ``[G, I_N (x) C] = L Q^T`` (an RQ factorization, computed as the QR of the transpose;
    C C^T = Sigma_sensor), so ``L L^T = I_N (x) Sigma_sensor + G G^T`` with L lower
    triangular; the diagonal is made positive. Householder QR is backward stable, so L is
    the exact factor of a nearby covariance even where the sum's Cholesky factorization
    breaks down in round-off (a condition number near 1 / eps).

    Parameters
    ----------
    G : (c N, k) the motor noise's output factor (:func:`motor_factor`)
    sensor_cov : (c, c) the per-sample sensor covariance, positive definite
    N : int, samples

    Returns
    -------
    ndarray (c N, c N), lower triangular with a positive diagonal

    Examples
    --------
    >>> import numpy as np
    >>> G = np.array([[1.0], [2.0]])
    >>> L = square_root_factor(G, np.eye(1), 2)
    >>> bool(np.allclose(L @ L.T, np.eye(2) + G @ G.T)), bool(L[0, 1] == 0.0)
    (True, True)
    """
    C = np.linalg.cholesky(np.asarray(sensor_cov, dtype=float))
    A = np.vstack([np.asarray(G, dtype=float).T, np.kron(np.eye(int(N)), C).T])
    R = sla.qr(A, mode="r", check_finite=True)[0][:A.shape[1]]
    return (R * np.sign(np.diag(R))[:, None]).T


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
