"""Experiment maps: Y = G(theta) U, the sensitivity maps H_i = dG/dtheta_i and Q.

For an experiment of N samples, ``U = [x0; u_0 .. u_{N-1}]`` and
``Y = [y_1; ..; y_N]`` (the paper's indexing, ``y_k`` stacked sample by
sample).  ``G = [O | T]`` with observability rows ``O_k = C Ad^k`` and the
block lower-triangular Toeplitz ``T`` of the Markov parameters
``h_m = C Ad^(m-1) Bd``.  An output with direct feedthrough (``D != 0``, e.g.
an ankle angle body sway minus the platform tilt) is sampled at the end of
its interval with the input still held, ``y_k = C x_k + D u_(k-1)``, so
``h_1 = C Bd + D``.  The Markov parameters and the observability rows are
one CasADi function of theta (built once per N, by repeated doubling, no loop
over samples); their derivatives come from CasADi's algorithmic
differentiation of that function, so ``H_i`` is exact.

Everything numeric after :meth:`ExperimentMaps.at` is numpy: the Toeplitz
structure is exploited (convolutions, and a diagonal cumulative sum for Q), so
no explicit ``H_i`` is formed unless asked for.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import casadi as ca
import numpy as np

from oed.experiment.discretize import zoh_function
from oed.experiment.noise import _noise_whitener, total_whitener
from oed.fastcall import FastCall
from oed.model.closed_loop import ClosedLoopModel

__all__ = ["ExperimentMaps", "MapsAt", "output_groups", "SCALINGS"]

log = logging.getLogger(__name__)

SCALINGS = ("relative", "none")


def output_groups(model: ClosedLoopModel) -> dict:
    """Output groups of a model: 'measured', 'all' and each output by name -> indices."""
    groups = {"measured": tuple(model.measured_index), "all": tuple(range(model.n_outputs))}
    groups.update({name: (i,) for i, name in enumerate(model.outputs)})
    return groups


def _lower_toeplitz(col: np.ndarray) -> np.ndarray:
    """Lower-triangular Toeplitz matrix (N, N) with first column ``col`` (N,)."""
    N = col.shape[0]
    idx = np.arange(N)[:, None] - np.arange(N)[None, :]
    return np.where(idx >= 0, col[np.clip(idx, 0, None)], 0.0)


#: Above this N, outputs and sensitivities use FFT products (memory O(N p)) instead of
#: the dense (N, N) Toeplitz matrix of the input (8 N^2 bytes: 3.2 GB at N = 20000).
#: At and below it the dense product is kept: it is exact to the last bit and fast.
DENSE_MAX_N = 1024


def _causal_convolve(u: np.ndarray, h: np.ndarray) -> np.ndarray:
    """y[k] = sum_{j <= k} u[k - j] h[j] for u (N,) and h (N, c): (N, c).

    Equals ``_lower_toeplitz(u) @ h``; for N > :data:`DENSE_MAX_N` it is
    computed by FFT without forming the (N, N) matrix.
    """
    N = u.shape[0]
    if N <= DENSE_MAX_N:
        return _lower_toeplitz(u) @ h
    nfft = 1 << int(np.ceil(np.log2(2 * N)))
    Fu = np.fft.rfft(u, nfft)
    Fh = np.fft.rfft(h, nfft, axis=0)
    return np.fft.irfft(Fu[:, None] * Fh, nfft, axis=0)[:N]


def _correlate_adjoint(h: np.ndarray, r: np.ndarray) -> np.ndarray:
    """g[a] = sum_c sum_{K >= a} r[K, c] h[K - a, c]: the adjoint of causal convolution.

    ``h``: (N, c) kernels, ``r``: (N, c) or (N, c, k). Returns (N,) or (N, k). FFT based.
    """
    N = h.shape[0]
    nfft = 1 << int(np.ceil(np.log2(2 * N)))
    rr = r[::-1]
    Fh = np.fft.rfft(h, nfft, axis=0)
    Fr = np.fft.rfft(rr, nfft, axis=0)
    if r.ndim == 3:
        prod = np.einsum("fc,fck->fk", Fh, Fr)
    else:
        prod = np.einsum("fc,fc->f", Fh, Fr)
    conv = np.fft.irfft(prod, nfft, axis=0)[:N]
    return conv[::-1]


class ExperimentMaps:
    """The maps G(theta), H_i(theta), Q(theta) of an N-sample experiment.

    Parameters
    ----------
    model : ClosedLoopModel
    N : int, number of samples
    T : float, sample time (s)
    sigma : float, (m,) or (m, m) array
        Sensor noise of the m measured outputs: Sigma = sigma^2 I for a float,
        diag(sigma^2) for m standard deviations, else Sigma itself (in the
        outputs' units squared).
    scaling : {'relative', 'none'}
        ``relative``: sensitivities with respect to ln(theta) (columns times theta_i).
    motor : oed.experiment.noise.MotorNoise, optional
        Human motor noise inside the loop.  Given (with a spectral density > 0), the
        whitened sensitivities, F and its gradient use the full output covariance
        ``Sigma_tot(theta)`` of the sensor and the motor noise
        (:class:`oed.experiment.noise.TotalWhitener` at each theta), so that
        ``F = S^T Sigma_tot^-1 S``; otherwise the sensor noise alone.

    Notes
    -----
    The CasADi functions (ZOH, Markov parameters and their Jacobian) are built
    in the constructor, once; :meth:`at` only evaluates them.
    """

    def __init__(self, model: ClosedLoopModel, N: int, T: float, sigma=1.0,
                 scaling: str = "relative", motor=None):
        if scaling not in SCALINGS:
            raise ValueError(f"scaling must be one of {SCALINGS}, got {scaling!r}")
        if int(N) != N or N < 1:
            raise ValueError(f"N must be a positive integer, got {N!r}")
        self.model, self.N, self.T, self.scaling = model, int(N), float(T), scaling
        self.sigma = sigma
        self.groups = output_groups(model)
        self.whitener = _noise_whitener(sigma, len(self.groups["measured"]))
        self.motor = motor if motor is not None and motor.psd > 0 else None
        if self.motor is not None and model.config.motor_noise_signal is None:
            raise ValueError(f"model {model.config.name!r} names no motor_noise signal")
        self.n = model.n_states
        self.p = model.n_params
        self.ny = model.n_outputs
        self.zoh = zoh_function(model, self.T)
        self._build()

    def _build(self):
        th = ca.MX.sym("theta", self.p)
        Ad, Bd = self.zoh(th)
        _, _, C, D = self.model.ss(th)
        K, P, L = Bd, Ad, 1            # K = [Bd, Ad Bd, ..., Ad^(L-1) Bd]
        W = ca.mtimes(C, Ad)           # W = [C Ad; C Ad^2; ...; C Ad^L]
        while L < self.N:
            K = ca.horzcat(K, ca.mtimes(P, K))
            W = ca.vertcat(W, ca.mtimes(W, P))
            P = ca.mtimes(P, P)
            L *= 2
        h = ca.mtimes(C, K[:, :self.N])                  # (ny, N)
        if not self._zero_feedthrough():
            # y_k = C x_k + D u_(k-1): the output sampled at the end of interval k - 1, the
            # input still held (the virtual subject's convention); so h_1 = C Bd + D
            h = ca.horzcat(h[:, :1] + D, h[:, 1:])
        O = W[: self.ny * self.N, :]                     # (ny N, n)
        hv, Ov = ca.vec(h), ca.vec(O)
        self.markov = ca.Function("markov", [th], [hv, Ov, Ad, Bd], ["theta"], ["h", "O", "Ad", "Bd"])
        self.markov_jac = ca.Function("markov_jac", [th],
                                      [hv, Ov, ca.jacobian(hv, th), ca.jacobian(Ov, th)],
                                      ["theta"], ["h", "O", "dh", "dO"])
        # without the initial-state rows' derivatives (most of the cost; unused when x0 = 0)
        self.markov_jac_u = ca.Function("markov_jac_u", [th], [hv, Ov, ca.jacobian(hv, th)],
                                        ["theta"], ["h", "O", "dh"])
        # called on numpy buffers (no DM conversions, see oed.fastcall): same numbers
        self._fast = {k: FastCall(getattr(self, k)) for k in ("markov", "markov_jac",
                                                               "markov_jac_u")}

    def _zero_feedthrough(self) -> bool:
        return bool(ca.SX(self.model.D).is_zero())

    def at(self, theta, derivatives: bool = True, initial_state: bool = True) -> "MapsAt":
        """Evaluate the maps at theta (p,). Returns a :class:`MapsAt` (numpy only).

        ``initial_state=False`` skips the derivatives of the x0 columns (``dO``),
        about three quarters of the cost, for uses with x0 = 0 (fits, designs).
        """
        theta = np.asarray(theta, dtype=float).reshape(-1)
        if theta.shape != (self.p,):
            raise ValueError(f"theta must have {self.p} entries, got {theta.size}")
        N, ny, n, p = self.N, self.ny, self.n, self.p
        if derivatives:
            if initial_state:
                hv, Ov, dh, dO = self._fast["markov_jac"](theta)
                # vec is column-major: O[r, s] -> index r + ny N s
                dO = dO.reshape(n, N, ny, p).transpose(1, 2, 0, 3)        # (N, ny, n, p)
            else:
                hv, Ov, dh = self._fast["markov_jac_u"](theta)
                dO = None
            # vec is column-major: h[j, m] -> index j + ny m
            dh = dh.reshape(N, ny, p)                                    # (N, ny, p)
            if self.scaling == "relative":
                dh = dh * theta
                dO = None if dO is None else dO * theta
        else:
            hv, Ov = self._fast["markov"](theta)[:2]
            dh = dO = None
        h = hv.reshape(N, ny)
        O = Ov.reshape(n, N, ny).transpose(1, 2, 0)
        return MapsAt(self, theta, h, O, dh, dO)


@dataclass
class MapsAt:
    """The experiment maps evaluated at one theta (numpy arrays).

    Attributes
    ----------
    h : (N, ny)  Markov parameters h_m, m = 1..N, of the model outputs
    O : (N, ny, n)  observability rows C Ad^k, k = 1..N
    dh : (N, ny, p)  d h / d theta (times theta_i under relative scaling)
    dO : (N, ny, n, p)  d O / d theta (likewise)
    """

    maps: ExperimentMaps
    theta: np.ndarray
    h: np.ndarray
    O: np.ndarray
    dh: np.ndarray | None
    dO: np.ndarray | None
    _white: object = None

    @property
    def total(self):
        """The :class:`oed.experiment.noise.TotalWhitener` at theta (None: sensor noise
        only); built on first use."""
        if self.maps.motor is None:
            return None
        if self._white is None:
            m = self.maps
            self._white = total_whitener(m.model, self.theta, m.T, m.N, m.sigma, m.motor)
        return self._white

    # ------------------------------------------------------------------ helpers
    def _x0(self, x0):
        n = self.maps.n
        return np.zeros(n) if x0 is None else np.asarray(x0, dtype=float).reshape(n)

    def _u(self, u):
        u = np.asarray(u, dtype=float).reshape(-1)
        if u.shape != (self.maps.N,):
            raise ValueError(f"input must have N = {self.maps.N} samples, got {u.size}")
        return u

    def _need_derivatives(self):
        if self.dh is None:
            raise ValueError("these maps were evaluated without derivatives")

    def _need_initial_state(self):
        if self.dO is None:
            raise ValueError("these maps were evaluated with initial_state=False: the x0 "
                             "columns' derivatives are not available")

    def _x0_term(self, dO, x0):
        """The x0 part of the sensitivities, dO x0 (zero without x0)."""
        if x0 is None or not np.any(x0):
            return 0.0
        self._need_initial_state()
        return np.einsum("kjsp,s->kjp", dO, self._x0(x0))

    def _whitened(self, initial_state: bool = True):
        """Measured-output sensitivities whitened by Sigma^-1/2: (N, m, p) and (N, m, n, p)."""
        self._need_derivatives()
        W = self.maps.whitener
        idx = list(self.maps.groups["measured"])
        dh = np.einsum("ij,kjp->kip", W, self.dh[:, idx, :])
        if not initial_state or self.dO is None:
            return dh, None
        dO = np.einsum("ij,kjsp->kisp", W, self.dO[:, idx, :, :])
        return dh, dO

    # ------------------------------------------------------------------ linear maps
    def G(self, group: str = "measured") -> np.ndarray:
        """Explicit G for an output group: (N * ny_g, n + N), rows sample-major."""
        idx = list(self.maps.groups[group])
        return self._explicit(self.h[:, idx], self.O[:, idx, :])

    def H(self, i: int, group: str = "measured") -> np.ndarray:
        """Explicit H_i = dG/dtheta_i (scaled as the maps say): (N * ny_g, n + N)."""
        self._need_derivatives()
        self._need_initial_state()
        idx = list(self.maps.groups[group])
        return self._explicit(self.dh[:, idx, i], self.dO[..., i][:, idx, :])

    def _explicit(self, h, O):
        N, nyg = h.shape
        blocks = np.stack([_lower_toeplitz(h[:, j]) for j in range(nyg)], axis=1)   # (N, nyg, N)
        return np.hstack([O.reshape(N * nyg, -1), blocks.reshape(N * nyg, N)])

    def toeplitz(self, group: str) -> np.ndarray:
        """The input part of G for a single-output group: (N, N) lower Toeplitz."""
        idx = self.maps.groups[group]
        if len(idx) != 1:
            raise ValueError(f"group {group!r} has {len(idx)} outputs; pick one of "
                             f"{list(self.maps.model.outputs)}")
        return _lower_toeplitz(self.h[:, idx[0]])

    def outputs(self, u, x0=None) -> np.ndarray:
        """Noise-free outputs y_1..y_N of every model output for input u (N,): (N, ny)."""
        u = self._u(u)
        # Tu @ h with Tu[k, j] = u[k - j] (FFT for large N)
        return _causal_convolve(u, self.h) + np.einsum("kjs,s->kj", self.O, self._x0(x0))

    def sensitivity(self, u, x0=None, whiten: bool = False,
                    sensor_only: bool = False) -> np.ndarray:
        """Measured-output sensitivities dy_k/dtheta (scaled): (N, m, p).

        With ``whiten=True`` they are premultiplied by Sigma^-1/2, so that
        F = S^T S: the full output covariance's factor when the maps carry motor
        noise, unless ``sensor_only`` (the per-sample sensor noise, what the
        output-error estimators assume).
        """
        u = self._u(u)
        with_x0 = x0 is not None and np.any(x0)
        if whiten and not sensor_only and self.total is not None:
            return self.total.apply(self.sensitivity(u, x0, whiten=False))
        if whiten:
            dh, dO = self._whitened(initial_state=with_x0)
        else:
            self._need_derivatives()
            idx = list(self.maps.groups["measured"])
            dh = self.dh[:, idx, :]
            dO = self.dO[:, idx, :, :] if with_x0 and self.dO is not None else None
        N, m, p = dh.shape
        S = _causal_convolve(u, dh.reshape(N, m * p)).reshape(N, m, p)
        return S + self._x0_term(dO, x0)

    # ------------------------------------------------------------------ information
    def fim(self, u, x0=None, sensor_only: bool = False) -> np.ndarray:
        """Fisher information F(u) = sum_k S_k^T Sigma^-1 S_k: (p, p) (``sensor_only``: with
        the sensor noise alone, see :meth:`sensitivity`)."""
        S = self.sensitivity(u, x0, whiten=True, sensor_only=sensor_only)
        S2 = S.reshape(-1, S.shape[-1])
        return S2.T @ S2

    def fim_gradient(self, u, weight, x0=None) -> np.ndarray:
        """Gradient of sum_ij W_ij F_ij(u) with respect to u: (N,).

        ``weight`` W is (p, p) (symmetrized here). This is the chain-rule
        building block of every criterion: dc/du = fim_gradient(u, dc/dF).
        """
        W = np.asarray(weight, dtype=float)
        W = 0.5 * (W + W.T)
        S = self.sensitivity(u, x0, whiten=True)            # (N, 2, p)
        R = S @ W                                           # (N, 2, p): sum_i W_ij S_i
        if self.total is not None:
            # F = S^T L^-T L^-1 S: the adjoint goes back through L^-T to the raw kernels
            R = self.total.adjoint(R)
            self._need_derivatives()
            dh = self.dh[:, list(self.maps.groups["measured"]), :]
        else:
            dh, _ = self._whitened(initial_state=False)
        N = dh.shape[0]
        return 2.0 * _correlate_adjoint(dh.reshape(N, -1), R.reshape(N, -1))

    def Q(self) -> np.ndarray:
        """Q = sum_i H_i^T Sigma^-1 H_i, (n + N, n + N), so that trace F = U^T Q U.

        With the motor noise (``maps.motor``) Sigma is the full output covariance and
        Q is formed from the explicit ``L^-1 H_i`` (O(p (c N)^2 N) work)."""
        self._need_initial_state()
        if self.total is not None:
            Q = 0.0
            for i in range(self.maps.p):
                X = self.total.apply(self.H(i))
                Q = Q + X.T @ X
            return 0.5 * (Q + Q.T)
        dh, dO = self._whitened()
        N, m, p = dh.shape
        n = dO.shape[2]
        D = dh.reshape(N, m * p)
        # input block: Q[a, b] = sum_{k >= max(a,b)} <D[k - a], D[k - b]>
        #             = sum_{m=0}^{N-1-b} M[m + r, m],  r = b - a >= 0, M = D D^T
        M = D @ D.T
        r = np.arange(N)[:, None]
        mm = np.arange(N)[None, :]
        diag = np.where(mm + r < N, M[np.minimum(mm + r, N - 1), mm], 0.0)
        cs = np.cumsum(diag, axis=1)                      # cs[r, L-1] = sum_{m < L}
        a = np.arange(N)[:, None]
        b = np.arange(N)[None, :]
        Quu = cs[np.abs(a - b), N - 1 - np.maximum(a, b)]
        # initial-state blocks
        Dx = dO.reshape(N, m, n, p).transpose(0, 1, 3, 2).reshape(N, m * p, n)   # (N, c, n)
        Qxx = np.einsum("kcs,kct->st", Dx, Dx)
        Qxu = _correlate_adjoint(D, Dx).T                 # (n, N)
        return np.block([[Qxx, Qxu], [Qxu.T, Quu]])
