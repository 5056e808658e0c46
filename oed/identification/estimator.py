"""Output-error maximum-likelihood estimation of theta inside its box.

Model and noise (the seated-balance model, docs/seated-balance.md): for trial ``j`` with
input ``u_j`` (N samples, x0 = 0) the measured angles are

    y_jk = yhat_k(theta; u_j) + e_jk,   e_jk ~ N(0, Sigma) i.i.d.,  k = 1..N,

with ``yhat`` the noise-free measured outputs (for seated balance [a1, a2])
of the linearized Pade model (the maps' ``at(theta).outputs(u)``). All trials share one theta. The negative
log-likelihood, up to a theta-independent constant, is

    cost(theta) = 1/2 sum_j sum_k || W (yhat_jk(theta) - y_jk) ||^2,
    W^T W = Sigma^-1  (``maps.whitener``; W = I / sigma for Sigma = sigma^2 I),

i.e. half the chi-square of the whitened residuals. That is the ``cost`` of a
:class:`FitResult`; at the optimum of a correct model its expectation is about
``(2 m N - p) / 2``.

Method
------
* Coordinate ``z = ln(theta / theta_ref)`` (theta_ref = the model's nominal;
  every parameter's box is sign-definite: gains negative, the rest positive).
  The box becomes ``[ln(lower/ref), ln(upper/ref)]`` (ordered) and all
  coordinates are O(1). The residual Jacobian in z is exact,
  ``dr/dz = W dyhat/dtheta diag(theta)``: the whitened *relative*
  sensitivities of the maps (CasADi AD, no finite differences).
* Optimizer (``method='lm'``, default): a projected Levenberg-Marquardt on the
  box in z. Each step solves the p x p damped normal equations
  ``(J_F^T J_F + lam d I) s = -J_F^T r`` on the free coordinates (not at a
  bound with the gradient pushing out), ``d`` = running maximum of
  ``max diag(J^T J)`` (Levenberg damping in the already scaled z: a ball in
  log-parameter space, which converged in fewer steps than Marquardt's
  ``diag(J^T J)`` here), Nielsen's damping update, the step clipped into the
  box and accepted on the gain ratio of the clipped step. The Gauss-Newton
  quantities ``J^T J``, ``J^T r`` are accumulated per *distinct* input (trials
  repeating one input share their sensitivities), so the tall Jacobian is
  never factorized: only p x p linear algebra (robust to BLAS thread
  oversubscription on loaded machines, where LAPACK on the tall (2 m N, p)
  matrix can be 10-100x slower). ``method='trf'`` uses
  ``scipy.optimize.least_squares(method='trf')`` with the full Jacobian
  instead (a cross-check).
* Stops: the relative offset of Bates and Watts (Technometrics 23:179, 1981)
  on the free coordinates,

      c = sqrt(q / p) / sqrt((r^T r - q) / (n - p)),   q = g^T H^-1 g,

  at most ``offset_tol`` (1e-3; ``H = J^T J``, ``g = J^T r`` of the n whitened
  residuals, p free coordinates): the remaining Gauss-Newton step is then
  0.1 % of the radius of the estimate's confidence region, whatever the
  parameters' units and the noise level (a statistical stop: on data with
  noise the fit stops once further steps move the estimate by a negligible
  fraction of its own uncertainty). On data without noise ``r^T r - q``
  vanishes with the residual and the numerical stops end the fit: relative
  cost decrease ``<= ftol`` (1e-14), step ``||dz||_inf <= xtol (1 +
  ||z||_inf)`` (1e-12; dz is the relative change of theta), a scale-free
  projected gradient ``max_i |g_i| / (||J_i|| ||r||) <= gtol`` (1e-12), or
  zero cost; failure: ``max_iterations`` / ``max_nfev`` reached, or the
  damping exploding without a decrease.
* ``converged`` requires a success stop of the optimizer AND the final
  check at the returned point: the relative offset at most ``offset_tol``
  or the Gauss-Newton step of the free coordinates, ``max |dz|`` (=
  remaining relative change of theta), at most ``step_tol`` (1e-6), and a
  finite cost. The offset makes the verdict of a noisy fit independent of
  round-off: the step of a fit that creeps along a sloppy valley can sit a
  few 1e-6 either side of ``step_tol`` between two runs that agree to 1e-7.
* Multistart: start 0 is ``theta0`` (default: nominal); starts 1.. are a
  scrambled Halton set (fixed ``seed``) of multiplicative perturbations of
  theta0 within ``exp(+-spread)`` (``spread = ln 1.3``, +-30 % in log space),
  clipped into the box, each pulled halfway back to theta0 (up to 6 times)
  while its closed loop is unstable. The lowest cost wins (ties: the lowest
  start index). Everything is deterministic: the same call gives bit-identical
  results.

Maximum a posteriori: with a lab's prior (``prior``, a
:class:`oed.population.gaussian.GaussianPrior` on ``ln|theta_P|`` of k parameters) the
objective is ``cost(theta) + 0.5 |L^-1 (ln|theta_P| - mean)|^2``: the k whitened prior
residuals are appended to the data's and their Jacobian rows ``L^-1 E`` to the data's
(constant: ``ln|theta| = z + ln|theta_ref|``, so ``d/dz = d/dln|theta|``). The box, the
multistart, the stable starts, the stops and the final check are those of the ML fit;
the ``cost`` of a MAP fit is the whole objective (``prior_cost`` its prior share). Without
a prior nothing changes, to the bit.

Cramer-Rao: :func:`covariance` returns the raw-parameter covariance ``F^-1``,
inverted in the relative scaling for conditioning,
``Cov_raw = diag(theta) F_rel^-1 diag(theta)``.

This module only sees numpy arrays and the compiled maps (no paths, no files).
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from oed.experiment.information import cramer_rao
from oed.experiment.maps import ExperimentMaps
from oed.registry import Registry

__all__ = ["estimator_for", "ESTIMATORS", 
    "FitResult",
    "StartResult",
    "OutputErrorProblem",
    "Estimator",
    "fit",
    "fisher",
    "covariance",
    "start_points",
    "check_data",
    "METHODS",
    "DEFAULT_OFFSET_TOL",
    "relative_offset",
]

log = logging.getLogger(__name__)

#: Optimizers: the projected LM of this module, or scipy's trust-region reflective.
METHODS = ("lm", "trf")
#: Default log half-width of the multistart perturbations (+-30 % in log space).
DEFAULT_SPREAD = math.log(1.3)
#: Default relative-offset stop: the remaining Gauss-Newton step is 0.1 % of the radius of
#: the confidence region (on the reference study's 800 Monte-Carlo fits: 27 % fewer
#: iterations than the numerical stops; 798 estimates within 3e-2 standard errors of where
#: those end, two stopped on a plateau of the cost 1.4 and 1.8 away).
DEFAULT_OFFSET_TOL = 1e-3


# --------------------------------------------------------------------------- data checks
def check_data(N: int, inputs, outputs, channels=("y",)) -> tuple[np.ndarray, np.ndarray]:
    """Validate and normalize trial data to ``(m, N)`` inputs and ``(m, N, 2)`` outputs.

    ``inputs``: ``(N,)`` (one input, used for every trial) or ``(m, N)`` (Nm).
    ``outputs``: ``(N, c)`` (one trial) or ``(m, N, c)`` measured ``channels`` (the
    model's measured outputs, e.g. [a1, a2] in rad);
    sample ``k`` (0-based) is ``y_{k+1} = y(t = (k+1) T)``, the response to
    ``u_0 .. u_k`` from rest.

    Raises ValueError naming the problem (shape, trial count, NaN/inf and where).
    """
    try:
        u = np.array(inputs, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"inputs must be a numeric array of shape (N,) or (m, N): {exc}") from None
    try:
        y = np.array(outputs, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"outputs must be a numeric array of shape (N, 2) or (m, N, 2): {exc}") from None
    if y.ndim == 2:
        y = y[None]
    c = len(channels)
    if y.ndim != 3 or y.shape[2] != c:
        raise ValueError(
            f"outputs must have shape (N, {c}) or (m, N, {c}), columns {list(channels)}; "
            f"got shape {np.shape(outputs)}")
    m = y.shape[0]
    if m < 1:
        raise ValueError("outputs hold no trial (m = 0)")
    if y.shape[1] != N:
        raise ValueError(f"outputs have {y.shape[1]} samples per trial, but the experiment maps "
                         f"were built for N = {N} (build ExperimentMaps with N = {y.shape[1]})")
    if u.ndim == 1:
        u = np.broadcast_to(u, (m, u.shape[0])).copy()
    if u.ndim != 2:
        raise ValueError(f"inputs must have shape (N,) or (m, N), got shape {np.shape(inputs)}")
    if u.shape[1] != N:
        raise ValueError(f"inputs have {u.shape[1]} samples per trial, but the experiment maps "
                         f"were built for N = {N}")
    if u.shape[0] != m:
        raise ValueError(f"inputs hold {u.shape[0]} trials but outputs hold {m}: give one input "
                         f"per trial, or a single (N,) input shared by all trials")
    for name, a in (("inputs", u), ("outputs", y)):
        bad = ~np.isfinite(a)
        if bad.any():
            idx = [int(i) for i in np.argwhere(bad)[0]]
            where = f"trial {idx[0]}, sample {idx[1]}"
            if name == "outputs":
                where += f", channel {channels[idx[2]]}"
            raise ValueError(
                f"{name} contain {int(bad.sum())} non-finite value(s) (NaN/inf), the first at "
                f"{where}; remove or interpolate missing samples (or drop the trial) before "
                f"fitting")
    return u, y


# --------------------------------------------------------------------------- the problem
class OutputErrorProblem:
    """The least-squares problem in the coordinate ``z = ln(theta / theta_ref)``.

    ``residual(z)``: whitened residuals ``W (yhat - y)`` stacked as (trial,
    sample, channel), shape ``(2 m N,)``; ``jacobian(z)``: their exact
    derivative ``(2 m N, p)``; ``normal_equations(z, r)``: ``(J^T J, J^T r)``
    from the same sensitivities, accumulated per distinct input (what the LM
    optimizer uses). ``cost = 0.5 r.r``.

    With a ``prior`` (:class:`oed.population.gaussian.GaussianPrior`) the k whitened
    prior residuals ``L^-1 (ln|theta_P| - mean)`` follow the data's (``(2 m N + k,)``),
    their constant rows ``L^-1 E`` the data Jacobian's, and the normal equations hold
    both: the problem of the maximum-a-posteriori estimate.
    """

    def __init__(self, maps: ExperimentMaps, inputs, outputs, lower, upper, theta_ref,
                 predictor=None, whitener=None, prior=None):
        self.maps = maps
        #: None, or the lab's GaussianPrior (its rows follow the data's)
        self.prior = prior
        if prior is not None:
            prior.check_names(maps.model.config.names)
            self._prior_rows = prior.jacobian_log()       # d r_prior / dz, (k, p)
        self.predictor = predictor
        #: None: per-sample whitening by ``maps.whitener`` (white sensor noise); else a
        #: :class:`oed.experiment.noise.TotalWhitener` (the full output covariance, held fixed)
        self.whitener = whitener
        self.inputs, self.outputs = check_data(maps.N, inputs, outputs, maps.model.measured)
        self.m = self.inputs.shape[0]
        self.p = maps.p
        self.lower = np.asarray(lower, dtype=float)
        self.upper = np.asarray(upper, dtype=float)
        self.theta_ref = np.asarray(theta_ref, dtype=float)
        a = np.log(self.lower / self.theta_ref)
        b = np.log(self.upper / self.theta_ref)
        self.z_lower, self.z_upper = np.minimum(a, b), np.maximum(a, b)
        self.W = np.asarray(maps.whitener, dtype=float)
        self._yw = np.einsum("ij,mkj->mki", self.W, self.outputs)     # whitened data (m, N, 2)
        if whitener is not None:
            if whitener.N != maps.N or whitener.c != self.outputs.shape[2]:
                raise ValueError(f"the whitener (N = {whitener.N}, c = {whitener.c}) does not "
                                 f"fit the data (N = {maps.N}, c = {self.outputs.shape[2]})")
            self._yw = self._whiten_trials(self.outputs)
        # distinct inputs: trials repeating an input share yhat and the sensitivities
        self.unique_inputs, self.trial_input = np.unique(self.inputs, axis=0, return_inverse=True)
        self.trial_input = self.trial_input.reshape(-1)
        self._cache_key = None
        self._cache_at = None
        self._nl_key = None
        self._nl = None
        self.n_residual_evals = 0
        self.n_jacobian_evals = 0

    def _whiten_trials(self, X) -> np.ndarray:
        """``L^-1`` of each trial's (N, c[, p]) block of X (m, N, c[, p]), by one solve."""
        X = np.moveaxis(np.asarray(X, dtype=float), 0, 2)           # (N, c, m[, p])
        return np.moveaxis(self.whitener.apply(X), 2, 0)

    # -- coordinates
    def to_theta(self, z) -> np.ndarray:
        return self.theta_ref * np.exp(np.asarray(z, dtype=float))

    def to_z(self, theta) -> np.ndarray:
        return np.log(np.asarray(theta, dtype=float) / self.theta_ref)

    @property
    def n_residuals(self) -> int:
        """The data's scalar residuals (c m N); the prior's k rows are :attr:`n_prior`."""
        return len(self.maps.groups["measured"]) * self.m * self.maps.N

    @property
    def n_prior(self) -> int:
        """The prior's rows (0 without a prior)."""
        return 0 if self.prior is None else self.prior.k

    def prior_residual(self, z) -> np.ndarray:
        """The whitened prior residuals at z, (k,) (empty without a prior)."""
        if self.prior is None:
            return np.zeros(0)
        return self.prior.residual(self.to_theta(z))

    # -- model evaluations
    def _at(self, theta, derivatives):
        key = theta.tobytes()
        if self._cache_key == key and (self._cache_at.dh is not None or not derivatives):
            return self._cache_at
        at = self.maps.at(theta, derivatives=derivatives, initial_state=False)   # x0 = 0
        self._cache_key, self._cache_at = key, at
        return at

    def _nonlinear(self, theta, derivatives):
        """(yhat (n_unique, N, c), whitened sensitivities (n_unique, N, c, p) or None)
        of the nonlinear predictor at theta, cached for the last theta."""
        key = theta.tobytes()
        if self._nl_key == key and (self._nl[1] is not None or not derivatives):
            return self._nl
        idx = list(self.maps.groups["measured"])
        P = self.predictor
        if derivatives:
            white = self.whitener is None
            pairs = [P.outputs_and_sensitivity(theta, u, whiten=white)
                     for u in self.unique_inputs]
            Y = np.stack([y[:, idx] for y, _ in pairs])
            S = np.stack([s for _, s in pairs])
            if not white:
                S = self._whiten_trials(S)
            if P.scaling != "relative":
                S = S * theta                    # d/dln(theta) = theta d/dtheta
        else:
            Y = np.stack([P.outputs(theta, u)[:, idx] for u in self.unique_inputs])
            S = None
        self._nl_key, self._nl = key, (Y, S)
        return self._nl

    def predict(self, theta) -> np.ndarray:
        """Noise-free measured outputs of every trial at theta: (m, N, c)."""
        theta = np.asarray(theta, dtype=float)
        with np.errstate(all="ignore"):
            if self.predictor is not None:
                return self._nonlinear(theta, derivatives=False)[0][self.trial_input]
            at = self._at(theta, derivatives=False)
            idx = list(self.maps.groups["measured"])
            yu = np.stack([at.outputs(u)[:, idx] for u in self.unique_inputs])
        return yu[self.trial_input]

    def residual(self, z) -> np.ndarray:
        """Whitened residuals ``W (yhat - y)`` at z: (2 m N,) (may be non-finite far out),
        followed by the prior's k rows when there is a prior."""
        r = self._data_residual(z)
        if self.prior is None:
            return r
        return np.concatenate([r, self.prior_residual(z)])

    def _data_residual(self, z) -> np.ndarray:
        self.n_residual_evals += 1
        yhat = self.predict(self.to_theta(z))
        with np.errstate(all="ignore"):
            if self.whitener is not None:
                if not np.all(np.isfinite(yhat)):
                    return np.full(self.n_residuals, np.nan)
                return (self._whiten_trials(yhat) - self._yw).reshape(-1)
            r = np.einsum("ij,mkj->mki", self.W, yhat) - self._yw
        return r.reshape(-1)

    def _sensitivities(self, z) -> np.ndarray:
        """Whitened d yhat / d z for every distinct input: (n_unique, 2 N, p)."""
        self.n_jacobian_evals += 1
        theta = self.to_theta(z)
        if self.predictor is not None:
            S = self._nonlinear(theta, derivatives=True)[1]
            return S.reshape(S.shape[0], -1, self.p)
        at = self._at(theta, derivatives=True)
        if self.whitener is not None:
            S = self._whiten_trials(np.stack([at.sensitivity(u) for u in self.unique_inputs]))
        else:       # the residuals are whitened per sample, so are these
            S = np.stack([at.sensitivity(u, whiten=True, sensor_only=True)
                          for u in self.unique_inputs])
        if self.maps.scaling != "relative":
            S = S * theta                        # d/dln(theta) = theta d/dtheta
        return S.reshape(S.shape[0], -1, self.p)

    def jacobian(self, z) -> np.ndarray:
        """Exact d residual / d z: (2 m N, p) (and the prior's (k, p) rows below)."""
        J = self._sensitivities(z)[self.trial_input].reshape(-1, self.p)
        return J if self.prior is None else np.vstack([J, self._prior_rows])

    def normal_equations(self, z, r) -> tuple[np.ndarray, np.ndarray]:
        """``(H, g) = (J^T J, J^T r)`` at z for residuals r, without stacking J."""
        S = self._sensitivities(z)
        if self.prior is not None:
            r, rp = r[:self.n_residuals], r[self.n_residuals:]
        R = r.reshape(self.m, -1)
        counts = np.bincount(self.trial_input, minlength=S.shape[0]).astype(float)
        Rsum = np.zeros((S.shape[0], R.shape[1]))
        np.add.at(Rsum, self.trial_input, R)
        H = np.einsum("c,cki,ckj->ij", counts, S, S)
        g = np.einsum("cki,ck->i", S, Rsum)
        if self.prior is not None:
            Jp = self._prior_rows
            H = H + Jp.T @ Jp
            g = g + Jp.T @ rp
        return 0.5 * (H + H.T), g

    def cost(self, z) -> float:
        r = self.residual(z)
        return 0.5 * float(r @ r)

    # -- bounds and the final check
    def active_set(self, z, g) -> np.ndarray:
        """Coordinates at a bound whose gradient pushes out of the box."""
        width = self.z_upper - self.z_lower
        at_lo = z <= self.z_lower + 1e-12 * width
        at_hi = z >= self.z_upper - 1e-12 * width
        return (at_lo & (g > 0)) | (at_hi & (g < 0))

    def stationarity(self, z, H, g) -> tuple[float, float, np.ndarray]:
        """Scale-free projected gradient, the Gauss-Newton step of the free
        coordinates (inf-norm, in z, i.e. relative theta) and the active mask."""
        active = self.active_set(z, g)
        free = ~active
        if not free.any():
            return 0.0, 0.0, active
        dz = -_solve_psd(H[np.ix_(free, free)], g[free], 0.0)
        return _scaled_gradient(H, g, free, None), float(np.max(np.abs(dz))), active


def _solve_psd(H, b, lam, D2=None):
    """Solve ``(H + lam diag(D2)) x = b`` for symmetric PSD H by an equilibrated
    eigendecomposition (pseudo-inverse below 1e-14 of the largest eigenvalue)."""
    A = H + lam * np.diag(np.diag(H) if D2 is None else D2)
    d = np.sqrt(np.maximum(np.diag(A), 1e-300))
    E = A / np.outer(d, d)
    w, V = np.linalg.eigh(0.5 * (E + E.T))
    keep = w > 1e-14 * max(w[-1], 1e-300)
    x = V[:, keep] @ ((V[:, keep].T @ (b / d)) / w[keep])
    return x / d


def relative_offset(H, g, r2: float, n: int, free) -> float:
    """Bates and Watts' relative offset on the free coordinates (module docstring).

    Parameters
    ----------
    H, g : (p, p), (p,) ``J^T J`` and ``J^T r`` of the whitened residuals
    r2 : float, ``r^T r``;  n : int, the number of residuals
    free : (p,) bool, the coordinates not held at a bound

    Returns
    -------
    float : ``sqrt(q / p_f) / sqrt((r2 - q) / (n - p_f))``, ``q = g_F^T H_FF^-1 g_F``;
    0 when no coordinate is free or g_F = 0, inf when the residual lies wholly in the
    range of J (``r2 <= q``: no noise to measure the step against) or n <= p_f.

    Examples
    --------
    >>> import numpy as np
    >>> H, g = np.eye(2), np.array([0.3, 0.4])          # q = 0.25
    >>> round(relative_offset(H, g, 100.25, 102, np.ones(2, bool)), 6)
    0.353553
    """
    if not free.any():
        return 0.0
    gf = g[free]
    if not np.any(gf):
        return 0.0
    q = float(gf @ _solve_psd(H[np.ix_(free, free)], gf, 0.0))
    pf = int(free.sum())
    rest = r2 - q
    if n <= pf or not rest > 0.0:
        return math.inf
    return math.sqrt(max(q, 0.0) / pf) / math.sqrt(rest / (n - pf))


def _scaled_gradient(H, g, free, cost2):
    """max_i |g_i| / (||J_i|| ||r||) over the free set (0 if r = 0); ||J_i|| = sqrt(H_ii)."""
    col = np.sqrt(np.maximum(np.diag(H), 1e-300))
    val = np.abs(g) / col
    val = val[free]
    if cost2 is None:
        return float(np.max(val, initial=0.0))
    return float(np.max(val, initial=0.0) / math.sqrt(cost2)) if cost2 > 0 else 0.0


# --------------------------------------------------------------------------- optimizers
@dataclass
class _Opt:
    z: np.ndarray
    r: np.ndarray
    H: np.ndarray
    g: np.ndarray
    status: int         # > 0 success stop, 0 budget exhausted, < 0 failure
    message: str
    nfev: int
    njev: int
    iterations: int


def _lm(prob: OutputErrorProblem, z0, ftol, xtol, gtol, max_iterations, max_nfev,
        offset_tol=0.0) -> _Opt:
    """Projected Levenberg-Marquardt on the box in z (see the module docstring)."""
    lo, hi = prob.z_lower, prob.z_upper
    z = np.clip(np.asarray(z0, dtype=float), lo, hi)
    r = prob.residual(z)
    nfev, njev = 1, 0
    if not np.all(np.isfinite(r)):
        raise FloatingPointError("the model output is not finite at the start")
    f = 0.5 * float(r @ r)
    H, g = prob.normal_equations(z, r)
    njev += 1
    D2 = np.full(z.size, max(float(np.max(np.diag(H))), 1e-300))
    lam, nu = _LM_LAMBDA0, 2.0
    it = 0
    while True:
        if f == 0.0:
            return _Opt(z, r, H, g, 1, "zero cost", nfev, njev, it)
        active = prob.active_set(z, g)
        free = ~active
        if not free.any():
            return _Opt(z, r, H, g, 1, "every coordinate at an active bound", nfev, njev, it)
        if _scaled_gradient(H, g, free, 2.0 * f) <= gtol:
            return _Opt(z, r, H, g, 1, f"gradient below gtol = {gtol:g}", nfev, njev, it)
        if offset_tol > 0.0 and relative_offset(H, g, 2.0 * f, r.size, free) <= offset_tol:
            return _Opt(z, r, H, g, 4, f"relative offset below offset_tol = {offset_tol:g}",
                        nfev, njev, it)
        if it >= max_iterations:
            return _Opt(z, r, H, g, 0, f"max_iterations = {max_iterations} reached", nfev, njev,
                        it)
        D2 = np.full(z.size, max(float(D2[0]), float(np.max(np.diag(H)))))
        Hf, gf, Df = H[np.ix_(free, free)], g[free], D2[free]
        while True:
            if nfev >= max_nfev:
                return _Opt(z, r, H, g, 0, f"max_nfev = {max_nfev} reached", nfev, njev, it)
            s = np.zeros_like(z)
            s[free] = -_solve_psd(Hf, gf, lam, Df)
            z_new = np.clip(z + s, lo, hi)
            s = z_new - z
            if np.max(np.abs(s)) <= xtol * (1.0 + np.max(np.abs(z))):
                return _Opt(z, r, H, g, 2, f"step below xtol = {xtol:g}", nfev, njev, it)
            pred = -(g @ s + 0.5 * s @ H @ s)
            r_new = prob.residual(z_new)
            nfev += 1
            f_new = 0.5 * float(r_new @ r_new) if np.all(np.isfinite(r_new)) else math.inf
            rho = (f - f_new) / pred if (pred > 0 and np.isfinite(f_new)) else -1.0
            if rho > 1e-4:
                break
            lam *= nu
            nu *= 2.0
            if lam > 1e20:
                return _Opt(z, r, H, g, -1, "damping diverged without a cost decrease", nfev,
                            njev, it)
        # accept
        it += 1
        decrease = f - f_new
        z, r, f = z_new, r_new, f_new
        H, g = prob.normal_equations(z, r)
        njev += 1
        lam *= max(_LM_SHRINK, 1.0 - (2.0 * rho - 1.0) ** 3)
        nu = 2.0
        if decrease <= ftol * (f + decrease) and rho > 0.25:
            return _Opt(z, r, H, g, 3, f"relative cost decrease below ftol = {ftol:g}", nfev,
                        njev, it)


def _trf(prob: OutputErrorProblem, z0, ftol, xtol, gtol, max_iterations, max_nfev,
         offset_tol=0.0) -> _Opt:
    """scipy's bounded trust-region reflective with the full exact Jacobian (scipy's own
    stops; ``offset_tol`` only enters the verdict)."""
    from scipy.optimize import least_squares

    z0 = np.clip(np.asarray(z0, dtype=float), prob.z_lower, prob.z_upper)
    r0 = prob.residual(z0)
    if not np.all(np.isfinite(r0)):
        raise FloatingPointError("the model output is not finite at the start")
    res = least_squares(prob.residual, z0, jac=prob.jacobian,
                        bounds=(prob.z_lower, prob.z_upper), method="trf", x_scale=1.0,
                        tr_solver="exact", ftol=ftol, xtol=xtol, gtol=gtol,
                        max_nfev=max_nfev)
    J = res.jac
    H, g = J.T @ J, J.T @ res.fun
    return _Opt(res.x, res.fun, 0.5 * (H + H.T), g, int(res.status), str(res.message),
                int(res.nfev) + 1, int(res.njev or 0), max(int(res.njev or 1) - 1, 0))


_OPTIMIZERS = {"lm": _lm, "trf": _trf}
#: LM damping: initial lam (relative to max diag J^T J) and its largest shrink per step.
_LM_LAMBDA0 = 1e-3
_LM_SHRINK = 1.0 / 3.0


# --------------------------------------------------------------------------- results
@dataclass
class StartResult:
    """One start of the multistart: where it began and how it ended."""

    index: int
    theta0: np.ndarray
    theta: np.ndarray
    cost: float
    converged: bool
    status: int
    nfev: int
    njev: int
    n_iterations: int
    gradient: float
    step: float
    message: str
    active: np.ndarray
    offset: float = math.nan


@dataclass
class FitResult:
    """The best of the multistart fits.

    Attributes
    ----------
    theta : (p,) estimate, raw units, inside the box
    cost : negative log-likelihood up to a constant,
        ``0.5 * sum || W (yhat - y) ||^2`` (= 0.5 chi-square; for Sigma =
        sigma^2 I it is ``0.5 * sum (yhat - y)^2 / sigma^2``)
    converged : success stop of the optimizer AND, at the estimate, the relative
        offset <= ``offset_tol`` or the remaining Gauss-Newton step of the free
        coordinates <= ``step_tol`` (relative change of theta)
    n_iterations : accepted steps of the best start
    nfev, njev : residual / Jacobian evaluations of the best start
        (``nfev_total``: all starts)
    gradient : projected gradient, scale-free ``max |g_i| / ||J_i||`` (whitened units)
    step : remaining Gauss-Newton step ``max |d ln theta|``
    offset : Bates and Watts' relative offset at the estimate (module docstring)
    at_bounds : names of the parameters whose bound is active
    start_costs, start_converged : (n_starts,) per start (cost inf if it failed)
    best_start : index of the winner (0 = theta0)
    n_residuals : number of scalar residuals (2 m N; the data's, without the prior's rows)
    seconds : wall time of the whole fit
    prior_cost : the prior's share ``0.5 |L^-1 (ln|theta_P| - mean)|^2`` of ``cost`` at
        theta (a MAP fit); None: no prior (``cost`` is the data's alone)
    """

    names: tuple
    theta: np.ndarray
    cost: float
    converged: bool
    n_iterations: int
    nfev: int
    njev: int
    nfev_total: int
    gradient: float
    step: float
    at_bounds: tuple
    start_costs: np.ndarray
    start_converged: np.ndarray
    best_start: int
    message: str
    n_residuals: int
    method: str
    seconds: float
    starts: list = field(default_factory=list, repr=False)
    prior_cost: float | None = None
    offset: float = math.nan

    def to_dict(self) -> dict:
        """One CSV/JSON row: ``{name: value for each parameter, 'cost', 'converged'}``."""
        row = {n: float(v) for n, v in zip(self.names, self.theta)}
        row["cost"] = float(self.cost)
        row["converged"] = bool(self.converged)
        return row

    def diagnostics(self) -> dict:
        """The optimizer diagnostics (JSON-ready)."""
        return {
            "method": self.method, "n_iterations": self.n_iterations, "nfev": self.nfev,
            "njev": self.njev, "nfev_total": self.nfev_total, "gradient": self.gradient,
            "step": self.step, "offset": self.offset, "at_bounds": list(self.at_bounds),
            "start_costs": [float(c) for c in self.start_costs],
            "start_converged": [bool(c) for c in self.start_converged],
            "best_start": self.best_start, "message": self.message,
            "n_residuals": self.n_residuals, "seconds": self.seconds,
            **({} if self.prior_cost is None else {"prior_cost": self.prior_cost}),
        }


# --------------------------------------------------------------------------- multistart
def start_points(z0, z_lower, z_upper, n_starts: int, seed: int = 0,
                 spread: float = DEFAULT_SPREAD) -> np.ndarray:
    """Deterministic starts in z: row 0 = z0, rows 1.. = z0 + spread (2 q - 1),
    q from a scrambled Halton sequence (``seed``), clipped 0.1 % inside the box."""
    z0 = np.asarray(z0, dtype=float)
    if n_starts < 1:
        raise ValueError(f"multistarts must be >= 1, got {n_starts}")
    Z = np.tile(z0, (n_starts, 1))
    if n_starts > 1:
        from scipy.stats import qmc          # here: scipy.stats takes ~0.7 s to import

        q = qmc.Halton(d=z0.size, scramble=True, seed=seed).random(n_starts - 1)
        margin = 1e-3 * (z_upper - z_lower)
        Z[1:] = np.clip(z0 + spread * (2.0 * q - 1.0), z_lower + margin, z_upper - margin)
    return Z


# --------------------------------------------------------------------------- estimator
class Estimator:
    """Output-error ML estimator bound to one :class:`ExperimentMaps` (one N, T, Sigma).

    Parameters
    ----------
    maps : ExperimentMaps (either scaling; the estimator converts)
    lower, upper : (p,) box; default the model file's box
    theta_ref : (p,) reference of the log coordinate; default the model's nominal
    method : 'lm' (projected Levenberg-Marquardt, default) or 'trf' (scipy)
    ftol, xtol, gtol : stopping tolerances (see the module docstring)
    max_iterations, max_nfev : budget per start (default 200 and 100 p + 100)
    step_tol : the final Gauss-Newton step check (relative change of theta)
    offset_tol : Bates and Watts' relative-offset stop and check (module docstring);
        0 turns the stop off (the fit then ends on the numerical stops)
    spread : log half-width of the multistart perturbations
    predictor : None or :class:`oed.experiment.predictor.NonlinearPredictor`
        None: the linear estimator (predictions from the maps' linearized model);
        a predictor built for the same model, N, T and Sigma: the nonlinear one.
    prior : None or :class:`oed.population.gaussian.GaussianPrior`
        The lab's prior on some parameters' ``ln|theta|``: the fit is then the
        maximum-a-posteriori estimate (module docstring) and :meth:`fisher` /
        :meth:`covariance` give the posterior information ``F_data + F_prior``.

    Attributes
    ----------
    kind : 'linear' or 'nonlinear'
    """

    def __init__(self, maps: ExperimentMaps, lower=None, upper=None, theta_ref=None,
                 method: str = "lm", ftol: float = 1e-14, xtol: float = 1e-12,
                 gtol: float = 1e-12, max_iterations: int = 200, max_nfev: int | None = None,
                 step_tol: float = 1e-6, spread: float = DEFAULT_SPREAD, predictor=None,
                 prior=None, offset_tol: float = DEFAULT_OFFSET_TOL):
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        if predictor is not None:
            if predictor.N != maps.N or predictor.T != maps.T or predictor.p != maps.p:
                raise ValueError(
                    f"the predictor (N = {predictor.N}, T = {predictor.T:g}, p = {predictor.p})"
                    f" does not match the maps (N = {maps.N}, T = {maps.T:g}, p = {maps.p})")
            if not np.allclose(predictor.whitener, maps.whitener, rtol=1e-12, atol=0):
                raise ValueError("the predictor's sensor noise Sigma differs from the maps'")
        self.predictor = predictor
        self.kind = "linear" if predictor is None else "nonlinear"
        cfg = maps.model.config
        self.maps = maps
        self.names = tuple(cfg.names)
        self.p = maps.p
        self.lower = np.asarray(cfg.lower if lower is None else lower, dtype=float).reshape(-1)
        self.upper = np.asarray(cfg.upper if upper is None else upper, dtype=float).reshape(-1)
        self.theta_ref = np.asarray(cfg.nominal if theta_ref is None else theta_ref,
                                    dtype=float).reshape(-1)
        for nm, a in (("lower", self.lower), ("upper", self.upper), ("theta_ref", self.theta_ref)):
            if a.shape != (self.p,) or not np.all(np.isfinite(a)):
                raise ValueError(f"{nm} must be {self.p} finite numbers, got {a!r}")
        if not np.all(self.lower < self.upper):
            i = int(np.argmin(self.upper - self.lower))
            raise ValueError(f"box: parameter {self.names[i]}: lower {self.lower[i]:g} must be "
                             f"< upper {self.upper[i]:g}")
        sign = np.sign(self.theta_ref)
        ok = (sign != 0) & (np.sign(self.lower) == sign) & (np.sign(self.upper) == sign)
        if not ok.all():
            i = int(np.argmin(ok))
            raise ValueError(
                f"box: parameter {self.names[i]}: [{self.lower[i]:g}, {self.upper[i]:g}] and the "
                f"reference {self.theta_ref[i]:g} must share one nonzero sign (log coordinate)")
        for nm, v in (("ftol", ftol), ("xtol", xtol), ("gtol", gtol), ("step_tol", step_tol),
                      ("offset_tol", offset_tol)):
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{nm} must be a number >= 0, got {v!r}")
        self.method = method
        self.ftol, self.xtol, self.gtol = float(ftol), float(xtol), float(gtol)
        self.max_iterations = int(max_iterations)
        self.max_nfev = 100 * self.p + 100 if max_nfev is None else int(max_nfev)
        self.step_tol = float(step_tol)
        self.offset_tol = float(offset_tol)
        self.spread = float(spread)
        if prior is not None:
            prior.check_names(self.names, "the estimator's prior")
        #: None, or the lab's GaussianPrior (the fits are then MAP)
        self.prior = prior

    # ------------------------------------------------------------------ helpers
    def problem(self, inputs, outputs, theta0=None) -> OutputErrorProblem:
        """The least-squares problem of these data (validated); ``theta0``: the fit's first
        start (unused here; an estimator whose noise model is linearized uses it)."""
        return OutputErrorProblem(self.maps, inputs, outputs, self.lower, self.upper,
                                  self.theta_ref, self.predictor, prior=self.prior)

    def check_theta(self, theta, where="theta0") -> np.ndarray:
        theta = np.asarray(theta, dtype=float).reshape(-1)
        if theta.shape != (self.p,):
            raise ValueError(f"{where}: expected {self.p} parameters {list(self.names)}, "
                             f"got {theta.size}")
        bad = ~(np.isfinite(theta) & (theta >= self.lower) & (theta <= self.upper))
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"{where}: parameter {self.names[i]} = {theta[i]:g} is outside the "
                             f"box [{self.lower[i]:g}, {self.upper[i]:g}]")
        return theta

    def is_stable(self, theta) -> bool:
        """True if the continuous closed loop at theta is asymptotically stable."""
        return self.maps.model.is_stable(theta)

    def _stable_start(self, prob, z0, z, halvings: int = 6):
        """Pull a perturbed start towards z0 (halving the perturbation; deterministic)
        while the closed loop is unstable: an unstable start grows like exp(s t) over
        the trial and wastes the budget far from any sensible fit."""
        for _ in range(halvings):
            if self.is_stable(prob.to_theta(z)):
                return z
            z = z0 + 0.5 * (z - z0)
        return z

    def _run(self, prob: OutputErrorProblem, z0: np.ndarray, index: int) -> StartResult:
        theta0 = prob.to_theta(z0)
        try:
            o = _OPTIMIZERS[self.method](prob, z0, self.ftol, self.xtol, self.gtol,
                                         self.max_iterations, self.max_nfev, self.offset_tol)
        except (FloatingPointError, ValueError, np.linalg.LinAlgError) as exc:
            log.debug("start %d failed: %s", index, exc)
            return StartResult(index, theta0, theta0, math.inf, False, -1, 0, 0, 0, math.nan,
                               math.nan, f"start failed: {exc}", np.zeros(self.p, bool))
        cost = 0.5 * float(o.r @ o.r)
        theta = np.clip(prob.to_theta(o.z), self.lower, self.upper)
        if not np.isfinite(cost):
            return StartResult(index, theta0, theta, math.inf, False, o.status, o.nfev, o.njev,
                               o.iterations, math.nan, math.nan, "non-finite cost at the end",
                               np.zeros(self.p, bool))
        gnorm, step, active = prob.stationarity(o.z, o.H, o.g)
        offset = relative_offset(o.H, o.g, 2.0 * cost, o.r.size, ~active)
        ok = bool(o.status > 0 and (offset <= self.offset_tol or step <= self.step_tol))
        msg = o.message
        if o.status > 0 and not ok:
            msg += (f"; but the final Gauss-Newton step {step:.3g} > step_tol "
                    f"{self.step_tol:g} and the relative offset {offset:.3g} > offset_tol "
                    f"{self.offset_tol:g}")
        if not self.is_stable(theta):
            # an unstable closed loop is no model of a subject who kept balance
            ok = False
            msg += "; but the closed loop at the estimate is unstable (not converged)"
        return StartResult(index, theta0, theta, cost, ok, o.status, o.nfev, o.njev,
                           o.iterations, gnorm, step, msg, active, offset)

    # ------------------------------------------------------------------ public
    def fit(self, inputs, outputs, theta0=None, multistarts: int = 3, seed: int = 0) -> FitResult:
        """Fit theta to one or several trials (see the module docstring).

        inputs : (N,) or (m, N); outputs : (N, c) or (m, N, c), the c measured outputs.
        theta0 : the first start (default: the reference = the model's nominal).
        multistarts : number of starts (>= 1); seed : of the deterministic start set.
        """
        t0 = time.perf_counter()
        if isinstance(multistarts, bool) or int(multistarts) != multistarts or multistarts < 1:
            raise ValueError(f"multistarts must be an integer >= 1, got {multistarts!r}")
        theta0 = self.theta_ref.copy() if theta0 is None else self.check_theta(theta0)
        prob = self.problem(inputs, outputs, theta0)
        z0 = np.clip(prob.to_z(theta0), prob.z_lower, prob.z_upper)
        Z = start_points(z0, prob.z_lower, prob.z_upper, int(multistarts), seed, self.spread)
        for i in range(1, Z.shape[0]):
            Z[i] = self._stable_start(prob, z0, Z[i])
        starts = [self._run(prob, z, i) for i, z in enumerate(Z)]
        costs = np.array([s.cost for s in starts])
        best = starts[int(np.argmin(costs))] if np.isfinite(costs).any() else starts[0]
        result = FitResult(
            names=self.names, theta=best.theta.copy(), cost=best.cost, converged=best.converged,
            n_iterations=best.n_iterations, nfev=best.nfev, njev=best.njev,
            nfev_total=int(sum(s.nfev for s in starts)), gradient=best.gradient, step=best.step,
            at_bounds=tuple(n for n, a in zip(self.names, best.active) if a),
            start_costs=costs, start_converged=np.array([s.converged for s in starts]),
            best_start=best.index, message=best.message, n_residuals=prob.n_residuals,
            method=self.method, seconds=time.perf_counter() - t0, starts=starts,
            prior_cost=None if self.prior is None else self.prior.neg_log_density(best.theta),
            offset=best.offset)
        log.debug("fit: cost %.6g converged %s start %d/%d nfev %d (%.3f s)", result.cost,
                  result.converged, result.best_start, len(starts), result.nfev_total,
                  result.seconds)
        return result

    def fisher(self, theta, inputs, scaling: str = "none", posterior: bool = True) -> np.ndarray:
        """Fisher information of this estimator's model (see :func:`fisher`); with a prior
        and ``posterior`` the posterior information ``F_data + F_prior`` (in ``scaling``)."""
        F = fisher(self.maps, theta, inputs, scaling, self.predictor)
        return self.with_prior(F, theta, scaling) if posterior else F

    def with_prior(self, F, theta, scaling: str) -> np.ndarray:
        """``F + F_prior`` in ``scaling`` at theta (F itself without a prior)."""
        if self.prior is None:
            return F
        return F + self.prior.information(np.asarray(theta, dtype=float).reshape(-1), scaling)

    def covariance(self, theta, inputs, posterior: bool = True) -> np.ndarray:
        """Cramer-Rao covariance of this estimator's model (see :func:`covariance`); with a
        prior and ``posterior`` the posterior bound ``(F_data + F_prior)^-1``."""
        if self.prior is None or not posterior:
            return covariance(self.maps, theta, inputs, self.predictor)
        theta = np.asarray(theta, dtype=float).reshape(-1)
        F = self.fisher(theta, inputs, "relative")
        return cramer_rao(F, theta, "relative").covariance


#: the estimators a study may name in ``estimation.estimator``: name -> (exp, **options) -> Estimator
ESTIMATORS = Registry("estimator")


@ESTIMATORS.register("nonlinear", "output error, predicted by the nonlinear closed loop with "
                     "its exact sensitivities")
def _nonlinear(exp, **options) -> Estimator:
    return Estimator(exp.maps, predictor=exp.predictor(), **options)


@ESTIMATORS.register("linear", "output error, predicted by the closed loop linearized at "
                     "upright (the experiment maps)")
def _linear(exp, **options) -> Estimator:
    return Estimator(exp.maps, **options)


def estimator_for(exp, kind: str | None = None, **options) -> Estimator:
    """The :class:`Estimator` of an experiment's study, of kind 'nonlinear' or 'linear'.

    Parameters
    ----------
    exp : oed.experiment.setup.Experiment
    kind : 'nonlinear' (the nonlinear closed loop's predictor, :meth:`Experiment.predictor`)
        or 'linear' (the experiment maps); default: the study's ``estimation.estimator``
    options : passed to :class:`Estimator`; ``prior`` defaults to the study's
        ``lab_prior`` (the fits are then maximum a posteriori), ``offset_tol`` to its
        ``estimation.offset_tol``

    Raises
    ------
    ValueError
        An unknown kind.
    """
    kind = exp.study.estimator if kind is None else kind
    options.setdefault("prior", getattr(exp.study, "lab_prior", None))
    options.setdefault("offset_tol", getattr(exp.study, "offset_tol", DEFAULT_OFFSET_TOL))
    try:
        make = ESTIMATORS[kind]
    except KeyError as exc:
        raise ValueError(exc.args[0]) from None
    return make(exp, **options)


def fit(maps: ExperimentMaps, inputs, outputs, theta0=None, multistarts: int = 3, seed: int = 0,
        **options) -> FitResult:
    """Output-error ML fit of theta (one-shot wrapper of :meth:`Estimator.fit`).

    ``options`` go to :class:`Estimator` (lower, upper, theta_ref, method, ftol,
    xtol, gtol, max_iterations, max_nfev, step_tol, spread).
    """
    return Estimator(maps, **options).fit(inputs, outputs, theta0, multistarts, seed)


# --------------------------------------------------------------------------- Cramer-Rao
def _inputs(maps, inputs) -> np.ndarray:
    u = np.asarray(inputs, dtype=float)
    if u.ndim == 1:
        u = u[None]
    if u.ndim != 2 or u.shape[1] != maps.N:
        raise ValueError(f"inputs must have shape (N,) or (m, N) with N = {maps.N}, "
                         f"got shape {np.shape(inputs)}")
    if not np.all(np.isfinite(u)):
        raise ValueError("inputs contain non-finite values (NaN/inf)")
    return u


def fisher(maps: ExperimentMaps, theta, inputs, scaling: str = "none",
           predictor=None) -> np.ndarray:
    """Fisher information of all trials together, ``sum_j F(u_j)`` (p, p), in
    ``scaling`` ('none': raw theta; 'relative': ln theta), whatever the maps' scaling.

    ``predictor``: None for the linearized model's F (the maps'), or a
    :class:`oed.experiment.predictor.NonlinearPredictor` for the F of the nonlinear closed loop
    along its trajectories (the sensitivities of the nonlinear estimator).
    """
    if scaling not in ("none", "relative"):
        raise ValueError(f"scaling must be 'none' or 'relative', got {scaling!r}")
    theta = np.asarray(theta, dtype=float).reshape(-1)
    u = _inputs(maps, inputs)
    uniq, counts = np.unique(u, axis=0, return_counts=True)
    if predictor is None:
        at = maps.at(theta, derivatives=True)
        F = sum(c * at.fim(uj) for uj, c in zip(uniq, counts))
        own = maps.scaling
    else:
        F = sum(c * predictor.fim(theta, uj) for uj, c in zip(uniq, counts))
        own = predictor.scaling
    if own != scaling:
        d = theta if scaling == "relative" else 1.0 / theta
        F = F * np.outer(d, d)
    return 0.5 * (F + F.T)


def covariance(maps: ExperimentMaps, theta, inputs, predictor=None) -> np.ndarray:
    """Cramer-Rao covariance of the raw parameters, ``F_raw^-1`` (p, p), for the
    trials ``inputs`` ((N,) or (m, N)) together, at theta, with the maps' Sigma.

    Inverted in the relative scaling (equilibrated):
    ``Cov_raw = diag(theta) F_rel^-1 diag(theta)``. Raises ValueError if F is
    numerically singular (parameters not locally identifiable from these inputs).
    """
    theta = np.asarray(theta, dtype=float).reshape(-1)
    F = fisher(maps, theta, inputs, scaling="relative", predictor=predictor)
    return cramer_rao(F, theta, "relative").covariance
