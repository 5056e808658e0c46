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
from typing import Protocol

import casadi as ca
import numpy as np

from oed.design.qp.dual import DualQPFailure, dual_active_set
from oed.registry import Registry

__all__ = ["QPBackend", "QP_BACKENDS", "StepQP", "SubproblemSolver", "QPFailure",
           "HotStartQP", "check_data"]

log = logging.getLogger(__name__)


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
    method: str = "full"
    fallback: str | None = None


#: The QP backends, in the order the messages list them (a new backend is one
#: registered :class:`QPBackend`).  ``method``: 'full' poses every row in one Opti
#: QP; 'cg' solves by constraint generation over the general rows
#: (:class:`ConstraintGeneration`), the inner QP by ``plugin``, retried with
#: ``fallback`` (another registered name) when the plugin reports a failure.
QP_BACKENDS = Registry("QP backend")

# purpose-built: dual Newton over the working rows, box by clipping (.dual);
# its KKT tolerance 1e-10 acts on unit-norm rows
QP_BACKENDS.register(
    "dual", "purpose-built dual active-set QP by constraint generation (DAQP retries)",
    QPBackend("dual", {"tol": 1e-10, "max_iter": 500}, 1e-9, False, "cg", "daqp"))
# HiGHS's feasibility tolerance acts on the normalized rows; its solution
# can sit ~1e-9 outside, hence the larger margin.  Its QP solver can cycle
# on these problems (seen at N = 300): an iteration limit turns that into a
# reported failure, and DAQP retries
QP_BACKENDS.register(
    "highs", "HiGHS by constraint generation (DAQP retries)",
    QPBackend("highs", {"error_on_fail": False,
                        "highs": {"output_flag": False,
                                  "primal_feasibility_tolerance": 1e-9,
                                  "dual_feasibility_tolerance": 1e-9,
                                  "qp_iteration_limit": 20000}},
              1e-7, False, "cg", "daqp"))
# DAQP's default iteration limit (1000) is too small at N >= 600
QP_BACKENDS.register(
    "daqp", "DAQP by constraint generation (HiGHS retries)",
    QPBackend("daqp", {"error_on_fail": False, "daqp": {"iter_limit": 10**7}},
              1e-9, False, "cg", "highs"))
# qpOASES: every row scaled to unit 2-norm (the output-limit rows have norms of 4e-4
# to 2e-2 against a Hessian of order 1e-3; unscaled, its TQ and Cholesky factorizations
# divide by zero on the reference study even from a cold start) and its dense linear
# algebra (the sparse variant breaks down where the dense one does not, when a hot start
# refactorizes the previous working set for a new step radius); a failed hot start is
# retried from a cold start (:class:`HotStartQP`)
QP_BACKENDS.register(
    "qpoases", "qpOASES on every row (unit-norm), hot-started from the previous working set",
    QPBackend("qpoases", {"printLevel": "none", "error_on_fail": False, "nWSR": 100000,
                          "sparse": False, "enableFarBounds": False}, 1e-9, True))
QP_BACKENDS.register(
    "osqp", "OSQP (ADMM) on the screened rows",
    QPBackend("osqp", {"error_on_fail": False,
                       "osqp": {"verbose": False, "eps_abs": 1e-7, "eps_rel": 1e-7,
                                "max_iter": 50000, "polish": True, "adaptive_rho": True}},
              1e-5, False))

_BUCKET = 32


class StepQP(Protocol):
    """The QP of one successive-QP iteration, as :mod:`oed.design.scp` uses it.

    A design problem provides it (:meth:`oed.design.problem.DesignProblem.step_qp`)
    for the linear model ``lin`` of its criterion that ``objective_and_gradient``
    returns: the gradient (N,) of a smooth criterion (:class:`SubproblemSolver`),
    or another model the problem defines (the worst case's pieces,
    :class:`oed.design.robust.EpigraphQP`).

    Attributes
    ----------
    backend : QPBackend  (its ``margin`` is the default tightening of the rows)
    n_solves : int  QPs solved
    stats : dict  the backend's counters
    """

    backend: QPBackend
    n_solves: int
    stats: dict

    def normalized(self, lin):
        """``lin`` scaled so that its largest gradient entry is one (the QP is scale
        invariant in it, and the solvers' tolerances act on numbers of order one)."""

    def decrease(self, lin, d) -> float:
        """The decrease of J that the linear model ``lin`` predicts for the step d (N,)."""

    def solve(self, lin, rho, lbd, ubd, fixed_bounds=None, var_rows=None) -> np.ndarray:
        """The step d (N,) of the QP with linear model ``lin`` (normalized); see
        :meth:`SubproblemSolver.solve`.  Raises :class:`QPFailure`."""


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

    * Hot-starting backends (qpOASES): every row, scaled to unit norm, in one
      ``casadi.conic`` whose structure never changes, so that the solver restarts
      from the previous working set; a failed hot start is repeated from a cold
      start (:class:`HotStartQP`).
    * Constraint-generation backends (dual, HiGHS, DAQP): see
      :class:`ConstraintGeneration`; only the working rows reach the solver.
    * Other backends (OSQP): screened-out rows are removed and the remaining
      rows are a parameter matrix padded to a bucket of 32 rows (zero rows,
      infinite bounds), so that a handful of Opti functions serve the run.

    Parameters
    ----------
    N : int  number of input samples
    A_fixed : (m_f, N) array
    m_var : int  number of parameter rows
    solver : str  a name in :data:`QP_BACKENDS`
    """

    def __init__(self, N: int, A_fixed, m_var: int, solver: str = "qpoases"):
        if solver not in QP_BACKENDS:
            raise ValueError(f"unknown QP solver {solver!r}; allowed: {list(QP_BACKENDS)}")
        self.solver = str(solver)
        self.backend = QP_BACKENDS[self.solver]
        self.N, self.m_var = int(N), int(m_var)
        self.A_fixed = np.asarray(A_fixed, dtype=float).reshape(-1, self.N)
        self._cache: dict[int, ca.Function] = {}
        self.n_solves = 0
        self._cg = None
        self._hot = None
        if self.backend.method == "cg":
            self._cg = ConstraintGeneration(self.N, self.A_fixed, self.backend)
        elif self.backend.hot_start:
            self._hot = HotStartQP(self.N, self.A_fixed, self.m_var, self.backend)

    @staticmethod
    def normalized(g) -> np.ndarray:
        """The gradient g (N,) divided by max |g|: the linear term :meth:`solve` takes."""
        return g / max(float(np.max(np.abs(g))), 1e-300)

    @staticmethod
    def decrease(g, d) -> float:
        """The decrease ``-g^T d`` of J that the linear model g (N,) predicts for d (N,)."""
        return -float(g @ d)

    @property
    def n_builds(self) -> int:
        if self._cg is not None:
            return len(self._cg.cache)
        return self._hot.builds if self._hot is not None else len(self._cache)

    @property
    def stats(self) -> dict:
        """Counters of the constraint-generation and hot-starting backends (empty for OSQP)."""
        if self._cg is not None:
            return dict(self._cg.stats)
        return {} if self._hot is None else dict(self._hot.stats)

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
        g, rho = np.asarray(g, float), float(rho)
        lbd, ubd = np.asarray(lbd, float), np.asarray(ubd, float)
        check_data(g, rho, lbd, ubd, fixed_bounds, var_rows)
        if self._cg is not None or self._hot is not None:
            d = (self._cg or self._hot).solve(g, rho, lbd, ubd, fixed_bounds, var_rows)
            self.n_solves += 1
            if not np.all(np.isfinite(d)):       # the backends check; never pass one on
                raise QPFailure(f"{self.solver} returned a non-finite step")
            return d
        f, args = self._args_screened(g, rho, lbd, ubd, fixed_bounds, var_rows)
        try:
            with _quiet_stdout():
                d = f(*args)
        except RuntimeError as exc:
            raise QPFailure(f"{self.solver} failed: {exc}") from exc
        self.n_solves += 1
        d = np.array(d, dtype=float).ravel()
        if not np.all(np.isfinite(d)):
            raise QPFailure(f"{self.solver} returned a non-finite step")
        return d


def check_data(g, rho, lbd, ubd, fixed_bounds=None, var_rows=None) -> None:
    """Raise :class:`QPFailure` naming the first non-finite or inconsistent QP datum.

    ``g``, ``rho``, the step bounds and the row matrices must be finite, ``rho > 0``
    and ``lbd <= ubd``; row bounds may be infinite (a screened-out row) but not NaN.
    A solver given a NaN may return a plausible-looking answer (qpOASES reports success
    on a NaN gradient), so the data are checked before any backend sees them.
    """
    if not np.all(np.isfinite(g)):
        raise QPFailure(f"non-finite data: the linear term has {int(np.sum(~np.isfinite(g)))} "
                        "non-finite entries")
    if not (np.isfinite(rho) and rho > 0.0):
        raise QPFailure(f"non-finite data: the proximal weight is {rho!r} (needs > 0)")
    if not (np.all(np.isfinite(lbd)) and np.all(np.isfinite(ubd))):
        raise QPFailure("non-finite data: the step bounds are not finite")
    if np.any(lbd > ubd):
        raise QPFailure(f"infeasible step bounds at {int(np.sum(lbd > ubd))} samples "
                        "(lower above upper)")
    bounds = [] if fixed_bounds is None else list(fixed_bounds)
    if var_rows is not None:
        if not np.all(np.isfinite(var_rows[0])):
            raise QPFailure("non-finite data: the autocorrelation rows are not finite")
        bounds += [var_rows[1], var_rows[2]]
    if any(np.any(np.isnan(b)) for b in bounds):
        raise QPFailure("non-finite data: a row bound is NaN")


class HotStartQP:
    """qpOASES on every row, restarted from the previous call's working set.

    Every row (``A_fixed`` and the ``m_var`` parameter rows) is scaled to unit 2-norm,
    so that qpOASES's absolute tolerances and pivot tests act on numbers of order one.
    The solver is one ``casadi.conic`` kept across calls, which qpOASES restarts from
    its previous working set (a homotopy from the previous QP).  When a call fails --
    qpOASES cannot refactorize the previous working set, or any other reported
    failure -- the instance is dropped and the same QP is solved from a cold start;
    a failed instance would fail every later hot start ("previous QP is not solved").

    Parameters
    ----------
    N : int  number of input samples
    A_fixed : (m_f, N) array  the rows constant over the run
    m_var : int  number of rows that change at every call
    backend : QPBackend  plugin and options

    Attributes
    ----------
    stats : dict  ``cold_starts`` (the first call included), ``restarts`` (hot starts
        that failed and were repeated cold), ``iterations`` (qpOASES working-set changes)
    builds : int  solver instances created
    """

    def __init__(self, N: int, A_fixed, m_var: int, backend: QPBackend):
        self.N, self.m_var, self.backend = int(N), int(m_var), backend
        A_fixed = np.asarray(A_fixed, dtype=float).reshape(-1, self.N)
        scale = np.linalg.norm(A_fixed, axis=1)
        scale[scale == 0.0] = 1.0
        self.scale_fixed = scale
        self.A_fixed = A_fixed / scale[:, None]
        self.m = self.A_fixed.shape[0] + self.m_var
        self._solver = None
        self.builds = 0
        self.stats = {"cold_starts": 0, "restarts": 0, "iterations": 0}

    def _new_solver(self) -> ca.Function:
        sp = {"h": ca.Sparsity.diag(self.N), "a": ca.Sparsity.dense(self.m, self.N)}
        with _quiet_stdout():
            f = ca.conic(f"hot_{self.backend.plugin}", self.backend.plugin, sp,
                         dict(self.backend.options))
        self.builds += 1
        log.debug("built %s QP: N = %d, %d rows", self.backend.plugin, self.N, self.m)
        return f

    def _rows(self, fixed_bounds, var_rows):
        mats, los, his = [self.A_fixed], [np.zeros(0)], [np.zeros(0)]
        if self.A_fixed.shape[0]:
            los = [np.asarray(fixed_bounds[0], float) / self.scale_fixed]
            his = [np.asarray(fixed_bounds[1], float) / self.scale_fixed]
        if self.m_var:
            Av = np.asarray(var_rows[0], float)
            sv = np.linalg.norm(Av, axis=1)
            sv[sv == 0.0] = 1.0
            mats.append(Av / sv[:, None])
            los.append(np.asarray(var_rows[1], float) / sv)
            his.append(np.asarray(var_rows[2], float) / sv)
        return np.vstack(mats), np.concatenate(los), np.concatenate(his)

    def solve(self, g, rho, lbd, ubd, fixed_bounds=None, var_rows=None) -> np.ndarray:
        """The step d (N,); see :meth:`SubproblemSolver.solve`.  Raises :class:`QPFailure`."""
        A, lo, hi = self._rows(fixed_bounds, var_rows)
        H = ca.DM(ca.Sparsity.diag(self.N), rho)
        status = "?"
        for attempt in ("hot", "cold"):
            if self._solver is None:
                self._solver = self._new_solver()
                self.stats["cold_starts"] += 1
                attempt = "cold"
            try:
                with _quiet_stdout():
                    r = self._solver(h=H, g=g, a=A, lba=lo, uba=hi, lbx=lbd, ubx=ubd)
                st = self._solver.stats()
                ok, status = bool(st.get("success", False)), str(st.get("return_status", "?"))
                self.stats["iterations"] += int(st.get("iter_count", 0))
            except RuntimeError as exc:
                ok, status = False, (str(exc).splitlines() or ["error"])[-1]
            if ok:
                d = np.array(r["x"], dtype=float).ravel()
                if np.all(np.isfinite(d)):
                    return d
                ok, status = False, "non-finite solution"
            self._solver = None          # a failed instance cannot hot-start again
            if attempt == "cold":
                break
            self.stats["restarts"] += 1
            log.info("%s: hot start failed (%s); solving from a cold start",
                     self.backend.plugin, status)
        raise QPFailure(f"{self.backend.plugin} failed: {status}")


class ConstraintGeneration:
    """The iteration QP by constraint generation over its general rows.

    The Hessian is ``rho I`` and the box is simple bounds, so without the
    general rows the solution is the clip ``clip(-g / rho, lbd, ubd)``; only a
    few dozen to a few hundred of the rows can be active.  Starting from the
    rows active at the previous call and the rows that the clipped step
    violates, the QP is solved with only the working rows; rows that its
    solution violates are added, and so on until none is violated.  The
    restricted QP has a larger feasible set than the full one, so a solution
    of it that satisfies every row is the exact solution of the full QP.

    The inner QP is a ``casadi.conic`` (Hessian sparsity diagonal, rows
    dense, padded with free zero rows to a power-of-two bucket so that a
    handful of solver instances serve the run).  It is posed with
    ``casadi.conic`` directly rather than through ``Opti.to_function``:
    Opti's symbolic set-up of a dense (m, N) parameter matrix costs 2.3 s at
    N = 1200, m = 256 and 28 s at N = 2400, m = 512; ``conic`` costs 5 ms.
    Working rows are scaled to unit 2-norm, so the solver's absolute
    tolerances act on numbers of order one.

    Parameters
    ----------
    N : int
        Number of input samples (step dimension).
    A_fixed : (m_f, N) array
        Rows that are constant over the run (output limits, rad/Nm or Nm/Nm).
    backend : QPBackend
        ``plugin`` solves the inner QP; ``fallback`` (a key of
        :data:`QP_BACKENDS`) retries it when the plugin reports a failure.
    """

    #: rounds of constraint generation before giving up (each adds >= 1 row)
    max_rounds = 200

    def __init__(self, N: int, A_fixed, backend: QPBackend):
        self.N = int(N)
        self.A_fixed = np.asarray(A_fixed, dtype=float).reshape(-1, self.N)
        self.backend = backend
        fb = QP_BACKENDS[backend.fallback] if backend.fallback else None
        self.plugins = [(backend.plugin, backend.options)] + \
            ([(fb.plugin, fb.options)] if fb is not None else [])
        self.cache: dict = {}
        self._lam = None             # row multipliers of the previous solution (m_f + m_v,)
        self.stats = {"rounds": 0, "inner_solves": 0, "fallbacks": 0, "max_rows": 0}

    def _solve_dual(self, options, g, rho, lbd, ubd, Aw, lw, uw, lam0):
        """The purpose-built inner solver on unit-norm rows; returns (d, lam) or raises."""
        hi_ok, lo_ok = np.isfinite(uw), np.isfinite(lw)
        A2 = np.vstack([Aw[hi_ok], -Aw[lo_ok]])
        b2 = np.concatenate([uw[hi_ok], -lw[lo_ok]])
        mu0 = np.concatenate([np.maximum(lam0, 0.0)[hi_ok], np.maximum(-lam0, 0.0)[lo_ok]])
        d, mu, its = dual_active_set(g, rho, lbd, ubd, A2, b2, mu0=mu0, **options)
        self.stats["dual_iterations"] = self.stats.get("dual_iterations", 0) + its
        lam = np.zeros(Aw.shape[0])
        lam[hi_ok] += mu[: int(hi_ok.sum())]
        lam[lo_ok] -= mu[int(hi_ok.sum()):]
        return d, lam

    def _solver(self, plugin: str, options: dict, m: int) -> ca.Function:
        key = (plugin, m)
        if key not in self.cache:
            sp = {"h": ca.Sparsity.diag(self.N), "a": ca.Sparsity.dense(m, self.N)}
            with _quiet_stdout():
                self.cache[key] = ca.conic(f"cg_{plugin}_{m}", plugin, sp, dict(options))
            log.debug("built %s inner QP: N = %d, %d row slots", plugin, self.N, m)
        return self.cache[key]

    def _inner(self, g, rho, lbd, ubd, A, lo, hi, lam0=None):
        """Solve the QP with rows A (m, N); returns (d (N,), lam_a (m,)).

        ``lam0`` (m,): multipliers of a previous solution (warm start of 'dual').
        """
        m = A.shape[0]
        lam0 = np.zeros(m) if lam0 is None else lam0
        mb = max(_BUCKET, 1 << (m - 1).bit_length())
        scale = np.linalg.norm(A, axis=1)
        scale[scale == 0.0] = 1.0
        Aw = np.zeros((mb, self.N))
        Aw[:m] = A / scale[:, None]
        lw = np.full(mb, -np.inf)
        uw = np.full(mb, np.inf)
        lw[:m], uw[:m] = lo / scale, hi / scale
        H = ca.DM(ca.Sparsity.diag(self.N), rho)
        errors = []
        for k, (plugin, options) in enumerate(self.plugins):
            if plugin == "dual":
                self.stats["inner_solves"] += 1
                try:
                    d, lam = self._solve_dual(options, g, rho, lbd, ubd, Aw[:m], lw[:m], uw[:m],
                                              lam0 * scale)
                except DualQPFailure as exc:
                    errors.append(f"dual: {exc}")
                    continue
                if np.all(np.isfinite(d)) and np.all(np.isfinite(lam)):
                    return d, lam / scale
                errors.append("dual: non-finite solution")
                continue
            f = self._solver(plugin, options, mb)
            try:
                with _quiet_stdout():
                    r = f(h=H, g=g, a=Aw, lba=lw, uba=uw, lbx=lbd, ubx=ubd)
                st = f.stats()
                ok = bool(st.get("success", False))
                status = st.get("return_status", "?")
            except RuntimeError as exc:
                ok, status = False, str(exc).splitlines()[-1] if str(exc) else "error"
            self.stats["inner_solves"] += 1
            if ok:
                d = np.array(r["x"], dtype=float).ravel()
                lam = np.array(r["lam_a"], dtype=float).ravel()[:m] / scale
                if np.all(np.isfinite(d)) and np.all(np.isfinite(lam)):
                    if k:
                        self.stats["fallbacks"] += 1
                        log.info("%s; %s solved the QP", errors[0], plugin)
                    return d, lam
                status = "non-finite solution"
            errors.append(f"{plugin}: {status}")
        raise QPFailure("constraint generation: " + "; ".join(errors))

    def solve(self, g, rho, lbd, ubd, fixed_bounds=None, var_rows=None) -> np.ndarray:
        """The exact QP step d (N,); see :meth:`SubproblemSolver.solve` for the arguments."""
        mats, los, his = [], [], []
        if self.A_fixed.shape[0]:
            mats.append(self.A_fixed)
            los.append(np.asarray(fixed_bounds[0], float))
            his.append(np.asarray(fixed_bounds[1], float))
        if var_rows is not None and np.asarray(var_rows[0]).size:
            mats.append(np.asarray(var_rows[0], float))
            los.append(np.asarray(var_rows[1], float))
            his.append(np.asarray(var_rows[2], float))
        m_f = self.A_fixed.shape[0]
        lo = np.concatenate(los) if los else np.zeros(0)
        hi = np.concatenate(his) if his else np.zeros(0)
        m = lo.size

        def rows_times(d):
            return np.concatenate([A @ d for A in mats]) if mats else np.zeros(0)

        def rows(idx):
            fi, vi = idx[idx < m_f], idx[idx >= m_f] - m_f
            parts = []
            if fi.size:
                parts.append(self.A_fixed[fi])
            if vi.size:
                parts.append(mats[-1][vi])
            return np.vstack(parts)

        d = np.clip(-g / rho, lbd, ubd)
        finite = np.isfinite(lo) | np.isfinite(hi)
        work = np.zeros(m, dtype=bool)
        lam_all = np.zeros(m)
        if self._lam is not None and self._lam.size == m:
            lam_all = np.where(finite, self._lam, 0.0)
            work |= lam_all != 0.0
        lam = np.zeros(0)
        for _ in range(self.max_rounds):
            if work.any():
                idx = np.flatnonzero(work)
                d, lam = self._inner(g, rho, lbd, ubd, rows(idx), lo[idx], hi[idx], lam_all[idx])
                lam_all[idx] = lam
                # the solvers meet simple bounds to their tolerance (~1e-12); the
                # step bound is checked exactly, so project onto them
                d = np.clip(d, lbd, ubd)
            r = rows_times(d)
            new = ((r > hi) | (r < lo)) & ~work
            if not new.any():
                break
            work |= new
            self.stats["rounds"] += 1
        else:
            raise QPFailure(f"constraint generation did not settle in {self.max_rounds} rounds")
        if not np.all(np.isfinite(d)):
            raise QPFailure("constraint generation: non-finite step")
        self.stats["max_rows"] = max(self.stats["max_rows"], int(work.sum()))
        self._lam = lam_all
        return d
