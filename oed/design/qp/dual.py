"""A purpose-built exact solver for "identity Hessian + box + a few rows".

The QP in the step ``d`` (N,) is

    minimize    g^T d + (rho / 2) ||d||^2
    subject to  l <= d <= u                 (box: handled by clipping)
                A d <= b                    (m one-sided general rows, m << N)

For multipliers ``mu >= 0`` (m,) of the rows the box-constrained minimizer
of the Lagrangian is the clip ``d(mu) = clip(-(g + A^T mu) / rho, l, u)``,
so only the m multipliers are unknown.  They maximize the dual

    psi(mu) = g^T d(mu) + (rho / 2) ||d(mu)||^2 + mu^T (A d(mu) - b),   mu >= 0,

a concave, continuously differentiable, piecewise-quadratic function with
gradient ``A d(mu) - b`` and generalized Hessian ``-A_F A_F^T / rho`` (F:
the coordinates that are not clipped).  A projected Newton method finds
it: rows with ``mu_i = 0`` that are satisfied (and rows the Newton step
would push below zero) are held at zero, the Newton system of the others is
one (m_R, m_R) Cholesky factorization (regularized where few coordinates
are free), and the step length is the exact maximizer of the dual along the
ray (:func:`_ray_maximum`: the derivative along a ray is piecewise linear,
its breakpoints -- coordinates entering or leaving the box -- are sorted
once).  On the final piece the full step is exact.  No N x N matrix is ever
formed; each iteration costs a few (m, N) products.

A point is returned only when the KKT conditions hold to ``tol`` (rows
feasible to ``tol``, complementary, ``mu >= 0``; the box holds exactly by
construction), so the answer is the exact solution up to ``tol``; otherwise
:class:`DualQPFailure` is raised and the caller retries with a general
solver.  The method never returns or iterates on a non-finite number: data
that are not finite, a dual that rises without bound along a ray (the rows
cannot all hold inside the box: the ray is a Farkas certificate), a singular
Newton system and multipliers that overflow each raise at once, naming the
breakdown.
"""
from __future__ import annotations

import logging

import numpy as np
from scipy.linalg.lapack import dpotrf, dpotrs

__all__ = ["DualQPFailure", "dual_active_set"]

log = logging.getLogger(__name__)


class DualQPFailure(RuntimeError):
    """The dual Newton method did not reach a KKT point."""


def dual_active_set(g, rho, l, u, A, b, mu0=None, tol=1e-10, max_iter=200):
    """Solve the QP above; returns ``(d (N,), mu (m,), iterations)``.

    Every array operation is vectorized over the N coordinates; the loop is
    over Newton iterations (a few dozen).

    Parameters
    ----------
    g : (N,) linear term;  rho : float > 0, the Hessian ``rho I``
    l, u : (N,) box on d (l <= u)
    A : (m, N) one-sided rows ``A d <= b``, best scaled to unit 2-norm
        (``tol`` is absolute on ``A d``)
    b : (m,) right-hand sides (finite)
    mu0 : (m,) start multipliers >= 0 (a warm start), default zero
    tol : KKT tolerance on the rows
    max_iter : Newton iterations before :class:`DualQPFailure`

    Raises
    ------
    DualQPFailure
        Non-finite data, rows infeasible within the box, a singular Newton system,
        a numerical breakdown, or no KKT point within ``max_iter`` iterations.
    """
    A = np.asarray(A, dtype=float)
    g = np.asarray(g, dtype=float)
    b = np.asarray(b, dtype=float)
    l, u = np.asarray(l, dtype=float), np.asarray(u, dtype=float)
    m = A.shape[0]
    mu = np.zeros(m) if mu0 is None else np.maximum(np.asarray(mu0, dtype=float), 0.0)
    _check_data(g, rho, l, u, A, b, mu)

    def evaluate(mu):
        with np.errstate(over="ignore", invalid="ignore"):      # overflow is checked below
            z = -(g + A.T @ mu) / rho
            d = np.clip(z, l, u)
            c = A @ d - b
            psi = float(g @ d + 0.5 * rho * (d @ d) + mu @ c)
        if not (np.isfinite(psi) and np.all(np.isfinite(c))):
            raise DualQPFailure("numerical breakdown: the multipliers overflow "
                                f"(largest {float(np.max(mu, initial=0.0)):.3g})")
        return z, d, c, psi

    _check_rows(A, b, l, u, tol)
    z, d, c, psi = evaluate(mu)
    for it in range(1, max_iter + 1):
        if _residual(c, mu) <= tol:
            return d, mu, it
        _farkas(mu, -(rho * z + g), b, l, u, tol)
        step = _direction(A, c, rho, (z > l) & (z < u), mu)
        # exact search along the ray mu + a step, up to the first mu_i reaching zero
        neg = step < 0
        a_max = float(np.min(mu[neg] / -step[neg])) if neg.any() else np.inf
        a = _ray_maximum(z, l, u, -(A.T @ step) / rho, rho, float(step @ c), a_max)
        if a == np.inf:
            # step >= 0 and the dual rises linearly for ever: with every coordinate at
            # the box vertex that minimizes step^T A d, step^T (A d - b) > 0 -- no d in
            # the box satisfies the rows (Farkas)
            raise DualQPFailure(f"the {int(np.sum(step > 0))} working rows are infeasible "
                                "within the box (the dual is unbounded)")
        if not a > 0.0:
            break
        trial = mu + a * step
        if a == a_max:
            trial[neg & (mu + a_max * step <= 1e-15 * np.abs(mu))] = 0.0
        trial = np.maximum(trial, 0.0)
        zt, dt, ct, pt = evaluate(trial)
        if np.array_equal(trial, mu):
            break
        mu, z, d, c, psi = trial, zt, dt, ct, pt
    res = _residual(c, mu)
    if res <= tol:
        return d, mu, max_iter
    raise DualQPFailure(f"no KKT point after {max_iter} Newton iterations (residual {res:.3g})")


def _residual(c, mu) -> float:
    """The KKT residual: the largest row violation and complementarity gap (NaN stays NaN)."""
    return max(float(np.max(c, initial=0.0)), float(np.max(np.abs(c[mu > 0]), initial=0.0)))


def _direction(A, c, rho, free, mu):
    """The projected Newton direction (m,) at the multipliers mu, or the projected
    gradient where the Newton direction is no ascent."""
    # rows held at zero: mu_i = 0 and satisfied (the gradient points out of mu >= 0)
    hold = (mu <= 0.0) & (c < 0.0)
    step = _newton_step(A, c, rho, free, ~hold)
    # rows at mu_i = 0 that the step would push negative are held too (once;
    # components still negative at zero are then dropped from the direction)
    bad = (mu <= 0.0) & (step < 0.0) & ~hold
    if bad.any():
        step = _newton_step(A, c, rho, free, ~(hold | bad))
        step[(mu <= 0.0) & (step < 0.0)] = 0.0
    if not float(step @ c) > 0.0:
        # no ascent: the projected gradient (always an ascent direction here)
        step = np.where((mu <= 0.0) & (c < 0.0), 0.0, c)
    return step


def _check_data(g, rho, l, u, A, b, mu) -> None:
    """Raise :class:`DualQPFailure` naming the first non-finite or inconsistent datum."""
    for name, x in (("g", g), ("l", l), ("u", u), ("A", A), ("b", b), ("mu0", mu)):
        if not np.all(np.isfinite(x)):
            raise DualQPFailure(f"non-finite data: {int(np.sum(~np.isfinite(x)))} entries of "
                                f"{name}")
    if not (np.isfinite(rho) and rho > 0.0):
        raise DualQPFailure(f"non-finite data: rho = {rho!r} (needs a finite rho > 0)")
    if np.any(l > u):
        raise DualQPFailure(f"infeasible box: l > u at {int(np.sum(l > u))} coordinates")


def _check_rows(A, b, l, u, tol) -> None:
    """Raise if a single row cannot hold anywhere in the box: ``min_box A_i d > b_i``."""
    low = np.minimum(A * l, A * u).sum(axis=1) - b
    bad = low > tol
    if bad.any():
        i = int(np.argmax(low))
        raise DualQPFailure(f"{int(bad.sum())} rows are infeasible within the box (row {i} "
                            f"needs {b[i]:.6g}, its least value in the box is "
                            f"{low[i] + b[i]:.6g})")


def _farkas(mu, w, b, l, u, tol) -> None:
    """Raise if the multipliers mu (m,) >= 0 certify that the rows are infeasible.

    ``w = A^T mu``.  For every d in the box ``mu^T (A d - b) >= min_box w^T d - mu^T b``;
    a positive bound contradicts ``A d <= b``.  When the rows are infeasible the dual
    rises without bound and ``mu / |mu|`` tends to such a certificate.
    """
    total = float(mu.sum())
    if total <= 0.0:
        return
    gap = float(np.minimum(w * l, w * u).sum() - mu @ b)
    if gap > 10.0 * tol * total:
        raise DualQPFailure(f"the {int(np.sum(mu > 0))} working rows are infeasible within "
                            f"the box (a Farkas certificate: {gap / total:.3g} per unit of "
                            "multiplier)")


def _newton_step(A, c, rho, free, rows):
    """Newton direction of the dual on ``rows`` (bool, m): (A_RF A_RF^T / rho) x = c_R."""
    step = np.zeros(c.size)
    R = np.nonzero(rows)[0]
    if not R.size:
        return step
    # the working rows' free columns (a gather: take, then compress, is the cheapest way)
    ARF = A.take(R, axis=0).compress(free, axis=1)
    M = ARF @ ARF.T / rho
    # rows scaled to unit norm: 1 / rho is the diagonal of a row with every
    # coordinate free; the floor keeps the system solvable when few are
    eps = max(1e-13 * float(M.trace()) / R.size, 1e-10 / rho)
    M.flat[::R.size + 1] += eps
    # LAPACK's Cholesky directly (what scipy.linalg.cho_factor / cho_solve call, without
    # their per-call checks: this runs tens of thousands of times in a design)
    L, info = dpotrf(M, lower=1, clean=0)
    if info != 0:
        raise DualQPFailure(f"singular Newton system of {R.size} rows")
    cR = c.take(R)
    x, _ = dpotrs(L, cR, lower=1)
    x += dpotrs(L, cR - M @ x, lower=1)[0]                  # one refinement
    if not np.isfinite(x).all():
        raise DualQPFailure(f"singular Newton system of {R.size} rows (non-finite direction)")
    step[R] = x
    return step


def _ray_maximum(z, l, u, dz, rho, slope0, a_max):
    """Maximizer over [0, a_max] of psi along a ray, exactly.

    Along ``mu + a step`` the dual's derivative is
    ``phi'(a) = slope0 - rho sum_j dz_j (clip(z_j + a dz_j, l_j, u_j) - clip(z_j, l_j, u_j))``,
    piecewise linear and nonincreasing in ``a``; its breakpoints are where a
    coordinate enters or leaves the box.  Sweep them in order and return the
    root (or ``a_max``).
    """
    if slope0 <= 0.0:
        return 0.0
    nz = dz != 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = np.where(nz, (l - z) / dz, np.inf)
        t2 = np.where(nz, (u - z) / dz, np.inf)
    ta, tb = np.minimum(t1, t2), np.maximum(t1, t2)     # coordinate j free for a in (ta, tb)
    w = rho * dz * dz                                   # slope contribution while free
    # events: at ta the slope drops by w (if ta > 0), at tb it rises back by w
    ok = (tb > 0) & (w > 0) & np.isfinite(tb)
    enter = ok & (ta > 0)
    ev_t = np.concatenate([ta[enter], tb[ok]])
    ev_w = np.concatenate([-w[enter], w[ok]])
    slope0_ = -float(np.sum(w[ok & (ta <= 0)]))          # slope of phi' at a = 0+
    if a_max < np.inf:
        # only the events before a_max matter; dropping the others first sorts fewer
        # (a stable sort of the kept ones is the same order)
        keep = ev_t < a_max
        ev_t, ev_w = ev_t[keep], ev_w[keep]
    order = np.argsort(ev_t, kind="stable")
    ev_t, ev_w = ev_t[order], ev_w[order]
    # slope on [t_(k-1), t_k] is slopes[k]; values at the breakpoints by cumulative sums
    slopes = slope0_ + np.concatenate([[0.0], np.cumsum(ev_w)])
    knots = np.concatenate([[0.0], ev_t])
    gaps = knots[1:] - knots[:-1]
    vals = slope0 + np.concatenate([[0.0], np.cumsum(slopes[:-1] * gaps)])
    hit = np.nonzero(vals[1:] <= 0.0)[0]
    if hit.size:
        k = int(hit[0])                      # root on [knots[k], knots[k + 1]]
        return float(knots[k] + vals[k] / -slopes[k]) if slopes[k] < 0 else float(knots[k])
    if slopes[-1] < 0.0:
        return float(min(knots[-1] + vals[-1] / -slopes[-1], a_max))
    return a_max
