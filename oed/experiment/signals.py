"""Input signals and their autocorrelation (numpy only).

* :func:`prbs` -- the baseline maximum-length pseudo-random binary sequence.
* :func:`prts` -- a maximum-length pseudo-random ternary sequence (the
  perturbation of Peterka's postural-control studies).
* :func:`multisine`, :func:`multisine_lines`, :func:`crest_factor` -- a
  periodic sum of equal-amplitude sines on the DFT lines of a band, with
  Schroeder phases optionally improved by an iterative crest-factor
  minimization.
* :func:`autocorr`, :func:`autocorr_jacobian`, :func:`autocorr_hessian` --
  the normalized autocorrelation of the paper's Eq. (6),

  .. math::

     R_{uu}(u; j) = \\sum_{k=0}^{N-1-j} u_k u_{k+j} = u^T T_j u, \\qquad
     \\rho_j(u) = R_{uu}(u; j) / R_{uu}(u; 0),

  with its exact first and second derivatives with respect to ``u`` (used by
  the linearized autocorrelation band of Eq. (8) and by the QCQP baseline).
* :func:`toeplitz_shift` -- the matrix ``T_j`` of Eq. (6).
* :func:`autocorr_band` -- the band of Eq. (7) around a reference signal.

Units: signals are input torques in Nm; autocorrelations ``rho`` are
dimensionless, so their derivatives have units 1/Nm and 1/Nm**2.
"""
from __future__ import annotations

import logging
import operator

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from oed.registry import Registry

__all__ = [
    "PRBS_TAPS",
    "prbs",
    "PRTS_TAPS",
    "prts",
    "multisine_lines",
    "multisine",
    "crest_factor",
    "autocorr",
    "autocorr_jacobian",
    "autocorr_hessian",
    "toeplitz_shift",
    "autocorr_band",
    "SIGNALS",
]

logger = logging.getLogger(__name__)

#: Feedback taps (1-based register stages) of a maximal-length Fibonacci LFSR,
#: one primitive polynomial ``x**n + ... + 1`` per register length ``n``.
#: Source: P. Alfke, "Efficient Shift Registers, LFSR Counters, and Long
#: Pseudo-Random Sequence Generators", Xilinx application note XAPP 052 (1996),
#: Table 3.  (Xilinx uses XNOR feedback; the same taps are maximal with XOR,
#: the lock-up state then being all zeros instead of all ones.)  The tests
#: check that every polynomial in this table is primitive over GF(2).
PRBS_TAPS: dict[int, tuple[int, ...]] = {
    2: (2, 1), 3: (3, 2), 4: (4, 3), 5: (5, 3), 6: (6, 5), 7: (7, 6),
    8: (8, 6, 5, 4), 9: (9, 5), 10: (10, 7), 11: (11, 9), 12: (12, 6, 4, 1),
    13: (13, 4, 3, 1), 14: (14, 5, 3, 1), 15: (15, 14), 16: (16, 15, 13, 4),
    17: (17, 14), 18: (18, 11), 19: (19, 6, 2, 1), 20: (20, 17), 21: (21, 19),
    22: (22, 21), 23: (23, 18), 24: (24, 23, 22, 17), 25: (25, 22),
    26: (26, 6, 2, 1), 27: (27, 5, 2, 1), 28: (28, 25), 29: (29, 27),
    30: (30, 6, 4, 1), 31: (31, 28), 32: (32, 22, 2, 1),
}


# --------------------------------------------------------------------------- helpers
def _int_arg(name: str, value, lo: int, hi: int | None = None) -> int:
    """Return ``value`` as an int in ``[lo, hi]`` or raise a ValueError naming it."""
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    try:
        v = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an integer, got {value!r}") from None
    if v < lo or (hi is not None and v > hi):
        allowed = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{name} must be an integer in {allowed}, got {v}")
    return v


def _signal(u, ndim: tuple[int, ...] = (1,)) -> np.ndarray:
    """Return ``u`` as a finite float array with ``ndim`` in ``ndim`` and N >= 2."""
    a = np.asarray(u, dtype=float)
    if a.ndim not in ndim:
        raise ValueError(f"u must have ndim in {ndim}, got shape {a.shape}")
    if a.shape[-1] < 2:
        raise ValueError(f"u must have at least 2 samples, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("u contains NaN or infinite values")
    return a


def _energy(u: np.ndarray) -> np.ndarray:
    """``Ruu(u; 0) = u^T u`` along the last axis; raise if any signal is all zeros."""
    r0 = np.einsum("...k,...k->...", u, u)
    if np.any(r0 == 0.0):
        rows = "" if u.ndim == 1 else f" (rows {np.flatnonzero(r0 == 0.0).tolist()})"
        raise ValueError(
            f"u is identically zero{rows}: Ruu(u; 0) = 0, so the normalized "
            "autocorrelation Ruu(u; j) / Ruu(u; 0) is undefined")
    return r0


def _lagged(u: np.ndarray, max_lag: int) -> np.ndarray:
    """Sliding view ``W[..., k, j] = u[..., k + j]`` (zero past the end), shape (..., N, max_lag+1)."""
    n = u.shape[-1]
    pad = [(0, 0)] * (u.ndim - 1) + [(0, max_lag)]
    return sliding_window_view(np.pad(u, pad), max_lag + 1, axis=-1)[..., :n, :]


def _clocked(n_samples, clock_period, amplitude):
    """Validated (n_samples, clock_period, amplitude) of a clocked sequence and its number
    of clocks ceil(n_samples / clock_period)."""
    n_samples = _int_arg("n_samples", n_samples, 1)
    clock_period = _int_arg("clock_period", clock_period, 1)
    amplitude = float(amplitude)
    if not (np.isfinite(amplitude) and amplitude > 0.0):
        raise ValueError(f"amplitude must be a finite number > 0 (Nm), got {amplitude!r}")
    return n_samples, clock_period, amplitude, -(-n_samples // clock_period)


# --------------------------------------------------------------------------- PRBS
def prbs(n_samples: int, amplitude: float, clock_period: int, register_bits: int,
         seed: int) -> np.ndarray:
    """Maximum-length pseudo-random binary sequence (like MATLAB ``idinput 'prbs'``).

    A Fibonacci linear-feedback shift register of ``register_bits`` stages with
    the primitive taps of :data:`PRBS_TAPS` is clocked once per bit.  At each
    clock the output bit is the last stage ``n``; the XOR of the tap stages is
    shifted into stage 1.  Stage ``i`` of the initial register is bit ``i - 1``
    of ``seed``, so the first ``register_bits`` output bits are the bits of
    ``seed`` from the most significant down.  The bit sequence has period
    ``2**register_bits - 1`` clocks and visits every nonzero register state
    once per period.

    Parameters
    ----------
    n_samples : int
        Number of samples ``N`` to return (>= 1).
    amplitude : float
        Signal level in Nm (> 0): bit 1 -> ``+amplitude``, bit 0 -> ``-amplitude``.
    clock_period : int
        Number of samples each register bit is held for (>= 1).
    register_bits : int
        Register length ``n`` in [2, 32].
    seed : int
        Initial register state, an integer in ``[1, 2**register_bits - 1]``.

    Returns
    -------
    u : numpy.ndarray, shape (n_samples,)
        The sequence in Nm, with values in ``{-amplitude, +amplitude}``.

    Raises
    ------
    ValueError
        If an argument is out of range; the message names it and the range.
    """
    n_samples, clock_period, amplitude, n_clocks = _clocked(n_samples, clock_period, amplitude)
    register_bits = _int_arg("register_bits", register_bits, min(PRBS_TAPS), max(PRBS_TAPS))
    period = 2**register_bits - 1
    seed = _int_arg("seed", seed, 1, period)
    n_bits = min(n_clocks, period)                    # then repeat with the period
    taps = PRBS_TAPS[register_bits]
    mask, out_stage = period, register_bits - 1
    bits = np.empty(n_bits, dtype=np.int8)
    state = seed
    for i in range(n_bits):                           # loop over clocked bits only
        bits[i] = (state >> out_stage) & 1
        feedback = 0
        for t in taps:
            feedback ^= (state >> (t - 1)) & 1
        state = ((state << 1) | feedback) & mask
    if n_clocks > n_bits:
        bits = np.tile(bits, -(-n_clocks // period))[:n_clocks]
    u = amplitude * (2.0 * np.repeat(bits, clock_period)[:n_samples] - 1.0)
    logger.debug("prbs: N=%d, amplitude=%g Nm, clock=%d, bits=%d (period %d clocks), seed=%d",
                 n_samples, amplitude, clock_period, register_bits, period, seed)
    return u


# --------------------------------------------------------------------------- PRTS
#: Recurrences of maximal-length linear shift registers over GF(3), one per
#: register length ``n``: ``a[k + n] = sum(c * a[k + i] for i, c in taps) mod 3``.
#: Each characteristic polynomial ``x**n - sum(c x**i)`` is primitive over GF(3),
#: so the digit sequence has period ``3**n - 1`` (found by an exhaustive search
#: for the sparsest such recurrence; the tests check the period of every entry).
PRTS_TAPS: dict[int, tuple[tuple[int, int], ...]] = {
    2: ((0, 1), (1, 1)), 3: ((0, 2), (1, 1)), 4: ((0, 1), (1, 1)), 5: ((0, 2), (1, 1)),
    6: ((0, 1), (1, 1)), 7: ((0, 2), (2, 1)), 8: ((0, 1), (3, 1)), 9: ((0, 2), (4, 1)),
    10: ((0, 1), (1, 1), (3, 1)),
}

#: Digit -> level of a PRTS: 0 -> 0, 1 -> +1, 2 -> -1 (the quadratic character of GF(3)).
_TERNARY_LEVELS = np.array([0.0, 1.0, -1.0])


def prts(n_samples: int, amplitude: float, clock_period: int, register_digits: int,
         seed: int = 1) -> np.ndarray:
    """Maximum-length pseudo-random ternary sequence (PRTS), levels ``{-a, 0, +a}``.

    A linear shift register of ``register_digits`` base-3 stages with the
    recurrence :data:`PRTS_TAPS` is clocked once per state; each digit is
    held for ``clock_period`` samples and mapped 0 -> 0, 1 -> +a, 2 -> -a.
    The digit sequence has period ``L = 3**n - 1`` clocks (Peterka 2002 used
    ``n = 5``, 242 states).  Over one period the level sequence ``x`` has

    * ``2 * 3**(n-1)`` nonzero states, as many ``+a`` as ``-a``;
    * the inverse-repeat property ``x[k + L/2] = -x[k]`` (so zero mean and no
      power at the even harmonics of the period);
    * the periodic autocorrelation ``sum_k x[k] x[k + j] = 2 * 3**(n-1) a**2``
      at ``j = 0``, ``-2 * 3**(n-1) a**2`` at ``j = L/2`` and exactly 0 at every
      other lag (in clocks).

    Parameters
    ----------
    n_samples : int
        Number of samples ``N`` to return (>= 1); the sequence repeats with
        its period (or is cut) to fill them.
    amplitude : float
        Nonzero level ``a`` in Nm (> 0).
    clock_period : int
        Samples each state is held for (>= 1).
    register_digits : int
        Register length ``n``, a key of :data:`PRTS_TAPS` ([2, 10]).
    seed : int
        Initial register state in ``[1, 3**n - 1]``; its base-3 digit ``i``
        (least significant first) is the ``i``-th output digit.

    Returns
    -------
    u : numpy.ndarray, shape (n_samples,)
        The sequence in Nm, values in ``{-amplitude, 0, +amplitude}``.

    Raises
    ------
    ValueError
        If an argument is out of range; the message names it and the range.
    """
    n_samples, clock_period, amplitude, n_clocks = _clocked(n_samples, clock_period, amplitude)
    n = _int_arg("register_digits", register_digits, min(PRTS_TAPS), max(PRTS_TAPS))
    period = 3**n - 1
    seed = _int_arg("seed", seed, 1, period)
    n_digits = min(n_clocks, period)
    digits = np.empty(max(n_digits, n), dtype=np.int64)
    digits[:n] = [(seed // 3**i) % 3 for i in range(n)]
    taps = PRTS_TAPS[n]
    for k in range(n, n_digits):                       # loop over clocked states only
        digits[k] = sum(c * digits[k - n + i] for i, c in taps) % 3
    digits = digits[:n_digits]
    if n_clocks > n_digits:
        digits = np.tile(digits, -(-n_clocks // period))[:n_clocks]
    u = amplitude * _TERNARY_LEVELS[np.repeat(digits, clock_period)[:n_samples]]
    logger.debug("prts: N=%d, amplitude=%g Nm, clock=%d, digits=%d (period %d clocks), seed=%d",
                 n_samples, amplitude, clock_period, n, period, seed)
    return u


# --------------------------------------------------------------------------- multisine
def multisine_lines(n_samples: int, sample_time: float, f_min: float, f_max: float,
                    odd_only: bool = False) -> np.ndarray:
    """DFT lines ``l`` (frequency ``l / (N T)``) of a band, below the Nyquist line.

    Parameters
    ----------
    n_samples : int
        Period ``N`` of the multisine in samples (>= 4).
    sample_time : float
        ``T`` in s (> 0).
    f_min, f_max : float
        Band in Hz, ``0 < f_min <= f_max``.
    odd_only : bool
        Keep only the odd lines (no power at even harmonics).

    Returns
    -------
    lines : numpy.ndarray of int, shape (K,)
        The lines ``1 <= l < N/2`` with ``f_min <= l / (N T) <= f_max``.

    Raises
    ------
    ValueError
        If the band holds no line; the message states the resolution and range.
    """
    n_samples = _int_arg("n_samples", n_samples, 4)
    T = float(sample_time)
    if not (np.isfinite(T) and T > 0):
        raise ValueError(f"sample_time must be a finite number > 0 (s), got {sample_time!r}")
    f_min, f_max = float(f_min), float(f_max)
    if not (0.0 < f_min <= f_max):
        raise ValueError(f"band must satisfy 0 < f_min <= f_max (Hz), got [{f_min:g}, {f_max:g}]")
    df = 1.0 / (n_samples * T)
    tol = 1e-9
    lo = max(1, int(np.ceil(f_min / df - tol)))
    hi = min((n_samples - 1) // 2, int(np.floor(f_max / df + tol)))
    lines = np.arange(lo, hi + 1)
    if odd_only:
        lines = lines[lines % 2 == 1]
    if lines.size == 0:
        raise ValueError(f"band [{f_min:g}, {f_max:g}] Hz holds no DFT line: the resolution is "
                         f"1/(N T) = {df:g} Hz and the lines run from {df:g} to "
                         f"{(n_samples - 1) // 2 * df:g} Hz")
    return lines


def crest_factor(u) -> float:
    """Crest factor ``max |u| / rms(u)`` (dimensionless; sqrt(2) for one sine, 1 for a PRBS)."""
    u = _signal(u)
    rms = float(np.sqrt(np.mean(u * u)))
    if rms == 0.0:
        raise ValueError("u is identically zero: the crest factor is undefined")
    return float(np.max(np.abs(u)) / rms)


def _lines_signal(n: int, lines: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """``sum_k cos(2 pi l_k t / N + phi_k)``, t = 0..N-1, by one inverse real FFT."""
    X = np.zeros(n // 2 + 1, dtype=complex)
    X[lines] = 0.5 * n * np.exp(1j * phases)
    return np.fft.irfft(X, n)


def multisine(n_samples: int, sample_time: float, f_min: float, f_max: float,
              crest_iterations: int = 0, odd_only: bool = False) -> np.ndarray:
    """Low-crest-factor multisine with unit peak over a band.

    ``u_t = c * sum_k cos(2 pi l_k t / N + phi_k)`` over the lines of
    :func:`multisine_lines`, all of equal amplitude, so that the DFT of the
    ``N`` samples has power at these lines only.  The phases start as
    Schroeder's, ``phi_k = -pi k (k - 1) / K`` (k = 1..K), which give a low
    crest factor for a flat spectrum; ``crest_iterations > 0`` then improves
    them by the time-frequency swapping iteration of Van der Ouderaa,
    Schoukens & Renneboog (1988): clip the time signal at 90 % of its peak,
    keep the phases of the clipped signal's DFT at the lines, restore the
    amplitudes, and keep the best crest factor met.  Deterministic.  ``c``
    scales the peak to 1: the study scales it to its largest feasible
    amplitude.

    Parameters
    ----------
    n_samples : int
        ``N`` (>= 4): the multisine has exactly this period.
    sample_time : float
        ``T`` (s).
    f_min, f_max : float
        Band (Hz).
    crest_iterations : int
        Iterations of the crest-factor minimization (0: Schroeder phases).
    odd_only : bool
        Use only the odd lines of the band.

    Returns
    -------
    u : numpy.ndarray, shape (n_samples,)
        The multisine (dimensionless, ``max |u| = 1``).
    """
    crest_iterations = _int_arg("crest_iterations", crest_iterations, 0, 100000)
    lines = multisine_lines(n_samples, sample_time, f_min, f_max, odd_only)
    K = lines.size
    k = np.arange(1, K + 1)
    phases = -np.pi * k * (k - 1) / K
    best = _lines_signal(n_samples, lines, phases)
    best_cf = crest_factor(best)
    x = best
    for _ in range(crest_iterations):                    # loop over iterations, not samples
        peak = np.max(np.abs(x))
        Y = np.fft.rfft(np.clip(x, -0.9 * peak, 0.9 * peak))
        phases = np.angle(Y[lines])
        x = _lines_signal(n_samples, lines, phases)
        cf = crest_factor(x)
        if cf < best_cf:
            best, best_cf = x, cf
    logger.debug("multisine: N=%d, %d lines (%g..%g Hz), crest factor %.4f after %d iterations",
                 n_samples, K, lines[0] / (n_samples * sample_time),
                 lines[-1] / (n_samples * sample_time), best_cf, crest_iterations)
    return best / np.max(np.abs(best))



#: The excitation signals a study may name: the baseline's ``type`` and the sections of
#: ``lab_baselines``; name -> generator function.
SIGNALS = Registry("signal")
SIGNALS.register("prbs", "maximum-length pseudo-random binary sequence, levels +-amplitude",
                 prbs)
SIGNALS.register("prts", "maximum-length pseudo-random ternary sequence, levels {-a, 0, +a}",
                 prts)
SIGNALS.register("multisine", "low-crest-factor multisine of equal-amplitude lines over a band",
                 multisine)


# --------------------------------------------------------------------------- autocorrelation
def toeplitz_shift(N: int, j: int) -> np.ndarray:
    """The matrix ``T_j`` of Eq. (6): ones on the ``j``-th upper off-diagonal.

    Parameters
    ----------
    N : int
        Signal length (>= 1).
    j : int
        Lag in ``[0, N - 1]``.

    Returns
    -------
    T : numpy.ndarray, shape (N, N)
        ``T[k, k + j] = 1``, zero elsewhere, so ``u @ T @ u = Ruu(u; j)``.
    """
    N = _int_arg("N", N, 1)
    j = _int_arg("j", j, 0, N - 1)
    return np.eye(N, k=j)


def autocorr(u, max_lag: int) -> np.ndarray:
    """Normalized autocorrelation ``rho_j(u) = Ruu(u; j) / Ruu(u; 0)``, j = 1..max_lag.

    Parameters
    ----------
    u : array_like, shape (N,) or (m, N)
        Signal(s) in Nm (any unit: ``rho`` is scale invariant), N >= 2.
    max_lag : int
        Largest lag, in ``[1, N - 1]``.

    Returns
    -------
    rho : numpy.ndarray, shape (max_lag,) or (m, max_lag)
        ``rho[..., j - 1] = rho_j(u)`` (dimensionless).

    Raises
    ------
    ValueError
        If a signal is identically zero (``Ruu(u; 0) = 0``), not finite, or
        ``max_lag`` is out of range.
    """
    u = _signal(u, ndim=(1, 2))
    max_lag = _int_arg("max_lag", max_lag, 1, u.shape[-1] - 1)
    r0 = _energy(u)
    r = np.einsum("...k,...kj->...j", u, _lagged(u, max_lag)[..., 1:])
    return r / r0[..., None]


def autocorr_jacobian(u, max_lag: int) -> np.ndarray:
    """Exact Jacobian ``d rho_j / d u`` for j = 1..max_lag.

    With ``R_j = u^T T_j u``, ``dR_j/du_k = u_{k+j} + u_{k-j}`` (terms outside
    ``0..N-1`` are zero) and ``dR_0/du = 2u``, so
    ``d rho_j / du = (dR_j/du - rho_j * 2u) / R_0``.

    Parameters
    ----------
    u : array_like, shape (N,)
        Signal in Nm, N >= 2, not identically zero.
    max_lag : int
        Largest lag, in ``[1, N - 1]``.

    Returns
    -------
    J : numpy.ndarray, shape (max_lag, N)
        ``J[j - 1, k] = d rho_j / d u_k`` in 1/Nm.
    """
    u = _signal(u)
    n = u.size
    max_lag = _int_arg("max_lag", max_lag, 1, n - 1)
    r0 = _energy(u)
    # W[s] = u_pad[s : s + N] with u_pad = [0]*L + u + [0]*L, i.e. u shifted by s - L.
    w = sliding_window_view(np.pad(u, max_lag), n)
    d_rj = w[max_lag + 1:] + w[max_lag - 1::-1]       # rows j: u_{k+j} + u_{k-j}
    rho = np.einsum("jk,k->j", w[max_lag + 1:], u) / r0
    return (d_rj - 2.0 * rho[:, None] * u[None, :]) / r0


def autocorr_hessian(u, j: int) -> np.ndarray:
    """Exact Hessian ``d^2 rho_j / d u^2`` of one normalized autocorrelation lag.

    Differentiating ``rho_j R_0 = R_j`` twice, with ``R_j = u^T S_j u``,
    ``S_j = (T_j + T_j^T) / 2``, ``g_0 = dR_0/du = 2u`` and ``g = d rho_j/du``::

        H = (2 S_j - 2 rho_j I - g g_0^T - g_0 g^T) / R_0

    (symmetric; zero for ``j = 0``).

    Parameters
    ----------
    u : array_like, shape (N,)
        Signal in Nm, N >= 2, not identically zero.
    j : int
        Lag in ``[0, N - 1]``.

    Returns
    -------
    H : numpy.ndarray, shape (N, N)
        ``H[k, l] = d^2 rho_j / (du_k du_l)`` in 1/Nm**2.
    """
    u = _signal(u)
    n = u.size
    j = _int_arg("j", j, 0, n - 1)
    r0 = _energy(u)
    t = toeplitz_shift(n, j)
    s2 = t + t.T                                       # 2 S_j
    rho = u @ t @ u / r0
    g = (s2 @ u - 2.0 * rho * u) / r0
    g0 = 2.0 * u
    return (s2 - 2.0 * rho * np.eye(n) - np.outer(g, g0) - np.outer(g0, g)) / r0


def autocorr_band(u_ref, max_lag: int, beta: float) -> tuple[np.ndarray, np.ndarray]:
    """Band ``rho_j(u_ref) -+ beta`` of the autocorrelation constraint, Eq. (7).

    Parameters
    ----------
    u_ref : array_like, shape (N,) or (m, N)
        Reference signal(s) in Nm (the baseline PRBS).
    max_lag : int
        Largest lag, in ``[1, N - 1]``.
    beta : float
        Half width of the band (dimensionless, > 0).

    Returns
    -------
    lower, upper : numpy.ndarray, shape (max_lag,) or (m, max_lag)
        ``autocorr(u_ref, max_lag) - beta`` and ``+ beta``.
    """
    beta = float(beta)
    if not (np.isfinite(beta) and beta > 0.0):
        raise ValueError(f"beta must be a finite number > 0, got {beta!r}")
    rho = autocorr(u_ref, max_lag)
    return rho - beta, rho + beta
