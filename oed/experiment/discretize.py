"""Exact zero-order-hold discretization as a differentiable CasADi expression.

The PyPI casadi wheel has no expm plugin, so the matrix exponential is built
here from elementary operations (scaling and squaring with a Taylor
polynomial), which CasADi differentiates exactly.  For the ZOH,

    expm([[A, B], [0, 0]] T) = [[Ad, Bd], [0, I]].

Scaling: ``s = max(0, ceil(log2(alpha / theta_max)))`` with alpha from the
norms of the first powers of M (Al-Mohy & Higham 2009) is computed inside the
expression, so the accuracy is uniform over the whole parameter box; the
squarings beyond ``s`` are switched off by ``if_else`` (their derivative is
exact because ``exp(M) = exp(M / 2^s)^(2^s)`` for every integer s).
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np
import scipy.linalg as sla

__all__ = ["expm", "expm_frechet", "zoh", "zoh_frechet", "balancing", "zoh_function"]

#: Taylor degree and the bound on the scaled alpha: the truncation error is below
#: theta_max^(deg+1)/(deg+1)! = 2^25/25! ~ 2e-18, under double precision; the larger
#: theta (vs. 0.5 with degree 18) saves two squarings, whose round-off dominated at the
#: stiffest corners of the box (4.5e-12 -> below 1e-12 against scipy).
_TAYLOR_DEGREE = 24
_THETA_MAX = 2.0
#: Number of conditional squarings available: covers alpha up to 2 * 2^48.
_MAX_SQUARINGS = 48


def expm(M):
    """Matrix exponential of a square CasADi matrix (SX or MX), differentiable.

    Parameters
    ----------
    M : SX or MX (n, n)

    Returns
    -------
    SX or MX (n, n)
    """
    n = M.shape[0]
    I = ca.DM.eye(n)
    # Scaling from d_k = ||M^k||_1^(1/k) (Al-Mohy & Higham 2009, Thm 4.2): the
    # Taylor remainder is bounded through alpha_p = max(d_p, d_p+1) for any p
    # with p (p - 1) <= degree + 1, and alpha_p can be far below ||M||_1 for the
    # strongly non-normal closed loop -- fewer squarings, less round-off.
    powers = [M]
    for _ in range(4):
        powers.append(ca.mtimes(powers[-1], M))
    d = [ca.mmax(ca.sum1(ca.fabs(P))) ** (1.0 / (k + 1)) for k, P in enumerate(powers)]
    alpha = ca.fmin(ca.fmin(ca.fmax(d[0], d[1]), ca.fmax(d[1], d[2])),
                    ca.fmin(ca.fmax(d[2], d[3]), ca.fmax(d[3], d[4])))
    s = ca.fmax(0, ca.ceil(ca.log(alpha / _THETA_MAX) / math.log(2.0)))
    s = ca.fmin(s, _MAX_SQUARINGS)
    X = M * 2.0 ** (-s)
    # Horner: I + X (I + X/2 (I + X/3 (...)))
    E = I
    for k in range(_TAYLOR_DEGREE, 0, -1):
        E = I + ca.mtimes(X, E) / k
    for k in range(_MAX_SQUARINGS):
        E = ca.if_else(k < s, ca.mtimes(E, E), E, True)
    return E


def _squarings(M: np.ndarray) -> int:
    """The scaling exponent s of :func:`expm` for a numeric matrix (same rule, same cap)."""
    d, P = [], M
    for k in range(5):
        d.append(np.max(np.sum(np.abs(P), axis=0)) ** (1.0 / (k + 1)))
        P = P @ M
    alpha = min(max(d[0], d[1]), max(d[1], d[2]), max(d[2], d[3]), max(d[3], d[4]))
    if not np.isfinite(alpha):
        raise FloatingPointError("expm_frechet: the matrix is not finite")
    if alpha <= 0.0:
        return 0
    return int(min(max(0.0, math.ceil(math.log(alpha / _THETA_MAX) / math.log(2.0))),
                   _MAX_SQUARINGS))


def expm_frechet(M, D=None):
    """Matrix exponential of a numeric matrix and its Frechet derivatives, in numpy.

    The algorithm of :func:`expm` (the same scaling, Taylor degree and squarings),
    differentiated by hand: with ``X = M / 2^s`` and a direction ``D``, the Horner
    steps ``E <- I + X E / k`` carry ``L <- (D E + X L) / k`` (``D`` scaled alike) and the
    squarings ``E <- E E`` carry ``L <- L E + E L``.  ``L`` is the exact derivative of the
    computed exponential in the direction D (s is piecewise constant), i.e. the Frechet
    derivative ``L(M, D) = d/de expm(M + e D)`` to round-off.  All directions at once:
    about 1 ms for 11 x 11 and 11 directions, against about 8 ms for CasADi's Jacobian
    of :func:`expm` in its virtual machine.

    Parameters
    ----------
    M : (k, k) array
    D : (q, k, k) array of directions, or None

    Returns
    -------
    E : (k, k) ``expm(M)``
    L : (q, k, k) the derivatives in the directions D (``None`` if D is None)

    Examples
    --------
    >>> import numpy as np
    >>> E, L = expm_frechet(np.array([[0.0, 1.0], [0.0, 0.0]]), np.eye(2)[None])
    >>> np.allclose(E, [[1, 1], [0, 1]]), np.allclose(L[0], E)     # d/de exp(M + e I)
    (True, True)
    """
    M = np.asarray(M, dtype=float)
    k = M.shape[0]
    s = _squarings(M)
    scale = 2.0 ** (-s)
    X = M * scale
    I = np.eye(k)
    E = I.copy()
    L = None if D is None else np.zeros((len(D), k, k))
    Dx = None if D is None else np.asarray(D, dtype=float) * scale
    for j in range(_TAYLOR_DEGREE, 0, -1):
        if L is not None:
            L = (Dx @ E + X @ L) / j
        E = I + (X @ E) / j
    for _ in range(s):
        if L is not None:
            L = L @ E + E @ L
        E = E @ E
    return E, L


def zoh_frechet(A, B, dA, dB, T, balance=None):
    """Numeric zero-order-hold maps and their derivatives along given directions.

    Parameters
    ----------
    A, B : (n, n), (n, m) arrays
    dA, dB : (q, n, n), (q, n, m) arrays: the derivatives of A and B in q directions
        (e.g. the q parameters), or None for the maps alone
    T : float, sample time (s)
    balance : array (n + m,), optional: as :func:`zoh`

    Returns
    -------
    Ad, Bd : (n, n), (n, m);  dAd, dBd : (q, n, n), (q, n, m) (None without directions)

    Examples
    --------
    >>> import numpy as np
    >>> Ad, Bd, dAd, _ = zoh_frechet(np.array([[-2.0]]), np.array([[1.0]]),
    ...                              np.array([[[1.0]]]), np.array([[[0.0]]]), 0.5)
    >>> np.allclose([Ad[0, 0], Bd[0, 0], dAd[0, 0, 0]],
    ...             [np.exp(-1.0), (1 - np.exp(-1.0)) / 2, 0.5 * np.exp(-1.0)])
    True
    """
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = A * T, B * T
    daug = None
    if dA is not None:
        daug = np.zeros((len(dA), n + m, n + m))
        daug[:, :n, :n], daug[:, :n, n:] = np.asarray(dA) * T, np.asarray(dB) * T
    if balance is not None:
        d = np.asarray(balance, dtype=float)
        into, back = np.outer(1.0 / d, d), np.outer(d, 1.0 / d)
        E, L = expm_frechet(aug * into, None if daug is None else daug * into)
        E = E * back
        L = None if L is None else L * back
    else:
        E, L = expm_frechet(aug, daug)
    if L is None:
        return E[:n, :n], E[:n, n:], None, None
    return E[:n, :n], E[:n, n:], L[:, :n, :n], L[:, :n, n:]


def zoh(A, B, T, balance=None):
    """Zero-order-hold discretization (Ad, Bd) of x' = A x + B u with sample time T (s).

    Parameters
    ----------
    A, B : SX (n, n), (n, m)
    T : float, sample time (s)
    balance : array (n + m,), optional
        Powers of two ``d`` of a diagonal similarity: the exponential is taken
        of ``D^-1 M D`` and mapped back, which is exact in exact arithmetic and
        cuts the norm (hence the squarings and their round-off) of the badly
        scaled closed loop by orders of magnitude.
    """
    n, m = B.shape
    top = ca.horzcat(A, B) * T
    aug = ca.vertcat(top, ca.DM.zeros(m, n + m))  # SX or MX, as A
    if balance is None:
        E = expm(aug)
    else:
        d = ca.DM(np.asarray(balance, dtype=float))
        E = expm(aug * ca.mtimes(1 / d, d.T)) * ca.mtimes(d, (1 / d).T)
    return E[:n, :n], E[:n, n:]


def balancing(A, B, T) -> np.ndarray:
    """Power-of-two diagonal balancing of the augmented ZOH matrix (numeric, LAPACK gebal)."""
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = A * T
    aug[:n, n:] = B * T
    _, (scale, _) = sla.matrix_balance(aug, permute=False, separate=True)
    return scale


def zoh_function(model, T: float) -> ca.Function:
    """Compiled ``theta -> (Ad, Bd)`` for the closed loop of ``model`` at sample time T.

    The balancing is computed once at the model's nominal parameters and
    reused (a constant similarity: it does not change the derivatives).
    """
    A0, B0, _, _ = model.matrices()
    d = balancing(A0, B0, T)
    # MX graph: a few dozen dense 11 x 11 matrix nodes instead of ~1e5 scalar SX
    # operations, so that building the Jacobian is cheap (milliseconds, not seconds).
    theta = ca.MX.sym("theta", model.n_params)
    A, B = model.ss(theta)[:2]
    Ad, Bd = zoh(A, B, T, balance=d)
    return ca.Function("zoh", [theta], [Ad, Bd], ["theta"], ["Ad", "Bd"])
