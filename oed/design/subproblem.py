"""The convex QP of one successive-QP iteration, posed with CasADi's Opti.

In the step ``d = v - u_bar`` (N,):

    minimize    g^T d + (rho / 2) ||d||^2
    subject to  lbd <= d <= ubd                 (input box and step bound, Eq. 9)
                lba <= A d <= uba               (screened output limits; Eq. 8 rows)

``g = dJ/du`` at ``u_bar``.  For the T criterion J is a concave quadratic, so
``J(u_bar) + g^T d`` majorizes J and adding the proximal term keeps it a
majorizer: every QP solution decreases J (the paper's monotonicity, by
construction).  The proximal weight ``rho`` makes the QP strictly convex.

The Opti problem is built once per design run, turned into a CasADi Function
with ``Opti.to_function`` and reused across iterations (see
:class:`SubproblemSolver`).
"""
from __future__ import annotations

import ctypes
import logging
import os
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from enum import Enum

import casadi as ca
import numpy as np

__all__ = ["QPSolver", "QPBackend", "QP_BACKENDS", "SubproblemSolver", "QPFailure"]

log = logging.getLogger(__name__)


class QPSolver(str, Enum):
    QPOASES = "qpoases"
    OSQP = "osqp"


class QPFailure(RuntimeError):
    """The QP solver did not return a solution."""


@dataclass(frozen=True)
class QPBackend:
    """A CasADi conic plugin, its options and the feasibility margin it needs.

    ``hot_start``: the plugin restarts from its previous working set when
    called again with the same structure (qpOASES does, OSQP here does not).
    ``margin`` tightens the QP's linear bounds (relatively) so that the
    solver's own tolerance never crosses a true limit; acceptance of a step
    is always checked exactly.
    """

    plugin: str
    options: dict
    margin: float
    hot_start: bool


#: Solver plugins (a new backend is one entry here).
QP_BACKENDS = {
    QPSolver.QPOASES: QPBackend("qpoases", {"printLevel": "none", "error_on_fail": False,
                                            "nWSR": 100000, "sparse": True,
                                            "enableFarBounds": False}, 1e-9, True),
    QPSolver.OSQP: QPBackend("osqp", {"error_on_fail": False,
                                      "osqp": {"verbose": False, "eps_abs": 1e-7, "eps_rel": 1e-7,
                                               "max_iter": 50000, "polish": True,
                                               "adaptive_rho": True}}, 1e-5, False),
}

_BUCKET = 32


@contextmanager
def _quiet_stdout():
    """Silence C-level stdout (qpOASES prints a copyright banner on first use)."""
    try:
        sys.stdout.flush()
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):   # no real stdout (e.g. captured)
        yield
        return
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), fd)
            try:
                yield
            finally:
                _libc_fflush()      # C stdio buffers must drain into /dev/null, not later
    finally:
        os.dup2(saved, fd)
        os.close(saved)


def _libc_fflush():
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # pragma: no cover - non-POSIX
        pass


class SubproblemSolver:
    """Solves the iteration QP with compiled Opti functions, built once and reused.

    The rows come in two kinds: ``A_fixed`` (m_f, N) is constant over the
    iterations (the output limits: Toeplitz rows of G at the design theta);
    ``m_var`` rows (the linearized autocorrelation band) change at every
    iteration.  Rows that screening leaves out have infinite bounds.

    * Hot-starting backends (qpOASES): ``A_fixed`` enters the QP as a
      constant and the structure never changes, so the solver restarts from
      the previous working set; one Opti function in all.
    * Other backends (OSQP): screened-out rows are removed and the remaining
      rows are a parameter matrix padded to a bucket of 32 rows (zero rows,
      infinite bounds), so that a handful of Opti functions serve the run.

    Parameters
    ----------
    N : int  number of input samples
    A_fixed : (m_f, N) array
    m_var : int  number of parameter rows
    solver : 'qpoases' | 'osqp'
    """

    def __init__(self, N: int, A_fixed, m_var: int, solver: str = "qpoases"):
        try:
            self.solver = QPSolver(solver)
        except ValueError:
            raise ValueError(f"unknown QP solver {solver!r}; allowed: "
                             f"{[s.value for s in QPSolver]}") from None
        self.backend = QP_BACKENDS[self.solver]
        self.N, self.m_var = int(N), int(m_var)
        self.A_fixed = np.asarray(A_fixed, dtype=float).reshape(-1, self.N)
        self._cache: dict[int, ca.Function] = {}
        self.n_solves = 0
        if self.backend.hot_start:
            self._f = self._build(self.A_fixed, self.m_var)

    @property
    def n_builds(self) -> int:
        return 1 if self.backend.hot_start else len(self._cache)

    def _build(self, A_const, m_param: int) -> ca.Function:
        N = self.N
        opti = ca.Opti("conic")
        d = opti.variable(N)
        g, rho = opti.parameter(N), opti.parameter()
        lbd, ubd = opti.parameter(N), opti.parameter(N)
        opti.minimize(ca.dot(g, d) + 0.5 * rho * ca.sumsqr(d))
        opti.subject_to(opti.bounded(lbd, d, ubd))
        params = [g, rho, lbd, ubd]
        if A_const is not None and A_const.shape[0]:
            lbf, ubf = opti.parameter(A_const.shape[0]), opti.parameter(A_const.shape[0])
            opti.subject_to(opti.bounded(lbf, ca.mtimes(ca.DM(A_const), d), ubf))
            params += [lbf, ubf]
        if m_param:
            Av = opti.parameter(m_param, N)
            lbv, ubv = opti.parameter(m_param), opti.parameter(m_param)
            opti.subject_to(opti.bounded(lbv, ca.mtimes(Av, d), ubv))
            params += [Av, lbv, ubv]
        opti.solver(self.backend.plugin, dict(self.backend.options))
        log.debug("built %s QP: N = %d, %d constant rows, %d parameter rows", self.backend.plugin,
                  N, 0 if A_const is None else A_const.shape[0], m_param)
        with _quiet_stdout():
            return opti.to_function("scp_qp", params, [d])

    def _args_screened(self, g, rho, lbd, ubd, fixed_bounds, var_rows):
        mats, los, his = [], [], []
        if self.A_fixed.shape[0]:
            lo, hi = fixed_bounds
            keep = np.isfinite(lo) | np.isfinite(hi)
            mats.append(self.A_fixed[keep])
            los.append(lo[keep])
            his.append(hi[keep])
        if self.m_var:
            mats.append(var_rows[0])
            los.append(var_rows[1])
            his.append(var_rows[2])
        m = sum(a.shape[0] for a in mats)
        mp = max(_BUCKET, -(-m // _BUCKET) * _BUCKET)
        mats.append(np.zeros((mp - m, self.N)))
        los.append(np.full(mp - m, -np.inf))
        his.append(np.full(mp - m, np.inf))
        if mp not in self._cache:
            self._cache[mp] = self._build(None, mp)
        return self._cache[mp], [g, rho, lbd, ubd, np.vstack(mats), np.concatenate(los),
                                 np.concatenate(his)]

    def solve(self, g, rho, lbd, ubd, fixed_bounds=None, var_rows=None) -> np.ndarray:
        """Solve the QP; returns d (N,). Raises QPFailure if no solution is returned.

        Parameters
        ----------
        g : (N,) linear term;  rho : proximal weight
        lbd, ubd : (N,) bounds on d
        fixed_bounds : (lo, hi) for the fixed rows, each (m_f,); +-inf = screened out
        var_rows : (A, lo, hi) with A (m_var, N)
        """
        if self.backend.hot_start:
            f, args = self._f, [g, rho, lbd, ubd]
            if self.A_fixed.shape[0]:
                args += list(fixed_bounds)
            if self.m_var:
                args += list(var_rows)
        else:
            f, args = self._args_screened(g, rho, lbd, ubd, fixed_bounds, var_rows)
        try:
            with _quiet_stdout():
                d = f(*args)
        except RuntimeError as exc:
            raise QPFailure(f"{self.solver.value} failed: {exc}") from exc
        self.n_solves += 1
        d = np.array(d, dtype=float).ravel()
        if not np.all(np.isfinite(d)):
            raise QPFailure(f"{self.solver.value} returned a non-finite step")
        return d
