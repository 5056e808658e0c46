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

__all__ = ["expm", "zoh", "balancing", "zoh_function"]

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
