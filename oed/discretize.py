"""Exact zero-order-hold discretization as a differentiable CasADi expression.

The PyPI casadi wheel has no expm plugin, so the matrix exponential is built
here from elementary operations (scaling and squaring with a Taylor
polynomial), which CasADi differentiates exactly.  For the ZOH,

    expm([[A, B], [0, 0]] T) = [[Ad, Bd], [0, I]].

Scaling: ``s = max(0, ceil(log2(||M||_1 / theta_max)))`` is computed inside the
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

#: Taylor degree and the scaled-norm bound: the truncation error is below
#: theta_max^(deg+1)/(deg+1)! = 0.5^19/19! ~ 2e-23, far under double precision.
_TAYLOR_DEGREE = 18
_THETA_MAX = 0.5
#: Number of conditional squarings available: covers ||M||_1 up to 0.5 * 2^48.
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
    norm1 = ca.mmax(ca.sum1(ca.fabs(M)))
    s = ca.fmax(0, ca.ceil(ca.log(norm1 / _THETA_MAX) / math.log(2.0)))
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
