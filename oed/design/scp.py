"""The successive convex QP (the paper's Sec. 3.3, Algorithm 3.3).

At the iterate ``u_bar``:

1. ``g = dJ/du(u_bar)``; output-limit rows that cannot bind within the step
   radius are screened out (exactly, by a 1-norm bound); the autocorrelation
   band is linearized about ``u_bar`` and shrunk by gamma (Eq. 8).
2. The convex QP of :mod:`.subproblem` gives a step ``d`` with
   ``|d|_inf <= radius`` (Eq. 9).
3. The candidate ``u_bar + d`` is accepted only if it satisfies every
   constraint exactly -- the true quadratic autocorrelation band included --
   and lowers the true criterion; otherwise the radius is halved and the QP
   solved again.
4. Stop when ``|J_new - J_old| / |J_old| < E_stop`` (converged) or at
   ``max_iterations``; the reason is reported.
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from .problem import DesignProblem
from .subproblem import QPFailure, SubproblemSolver

__all__ = ["SCPOptions", "DesignResult", "successive_qp"]

log = logging.getLogger(__name__)


@dataclass
class SCPOptions:
    """Options of the successive QP.

    solver : 'qpoases' | 'osqp'
    step_bound : Eq. 9 radius (Nm)
    stop_tolerance : E_stop on the relative change of J
    max_iterations : cap on accepted iterations
    prox : proximal weight relative to ||g||_inf / step_bound (keeps the QP strictly convex)
    margin : relative tightening of linear bounds in the QP, so that solver
        round-off never crosses a true limit (acceptance is checked exactly);
        None: the backend's own (see :data:`.subproblem.QP_BACKENDS`)
    max_shrinks : halvings of the radius tried before giving up at an iterate
    """

    solver: str = "qpoases"
    step_bound: float = 0.5
    stop_tolerance: float = 1e-3
    max_iterations: int = 200
    prox: float = 1e-3
    margin: float | None = None
    max_shrinks: int = 30


@dataclass
class DesignResult:
    """Outcome of a design run (JSON-serializable through :meth:`summary`)."""

    u: np.ndarray
    J: float
    J0: float
    trace_F: float
    trace_F0: float
    iterations: int
    seconds: float
    status: str
    solver: str
    history: list = field(default_factory=list)
    max_violation: dict = field(default_factory=dict)
    active: dict = field(default_factory=dict)
    qp_solves: int = 0
    qp_seconds: float = 0.0
    shrinks: int = 0

    @property
    def ratio(self) -> float:
        return self.trace_F / self.trace_F0

    def summary(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k not in ("u", "history")}
        d["ratio"] = self.ratio
        return d


def successive_qp(problem: DesignProblem, options: SCPOptions | None = None,
                  progress=None) -> DesignResult:
    """Run the successive convex QP from ``problem.u0``.

    Parameters
    ----------
    problem : DesignProblem
    options : SCPOptions
    progress : callable(row: dict, u: ndarray) or None
        Called after every accepted iterate with its history row and input.

    Returns
    -------
    DesignResult
    """
    opt = options or SCPOptions()
    problem.check_start()
    cons = problem.constraints
    t0 = time.perf_counter()
    u = problem.u0.copy()
    J, g, F = problem.objective_and_gradient(u)
    J0, trF0 = J, float(np.trace(F))
    history = [_row(0, J, F, 0.0, cons, u, t0)]
    status = "max_iterations"
    qp_time, shrinks = 0.0, 0
    log.info("iteration 0: J = %.6g, trace F = %.6g", J, trF0)
    # output limits that no input in the box can reach are dropped for good (exact)
    live = [c for c in cons.outputs if not c.can_never_bind(cons.box.limit)]
    A_fixed = np.vstack([c.G for c in live]) if live else np.zeros((0, problem.N))
    m_var = cons.autocorr.max_lag if cons.autocorr is not None else 0
    qp = SubproblemSolver(problem.N, A_fixed, m_var, opt.solver)
    margin = qp.backend.margin if opt.margin is None else opt.margin
    it = 0
    for it in range(1, opt.max_iterations + 1):
        radius = opt.step_bound
        accepted = None
        # what does not depend on the step radius is computed once per iterate
        box_lo, box_hi = cons.box.step_bounds(u, margin)
        var = cons.autocorr.linearization(u) if cons.autocorr is not None else None
        # the QP is scale invariant in g: normalize it, so that the solvers'
        # tolerances act on numbers of order one
        gn = g / max(float(np.max(np.abs(g))), 1e-300)
        for _ in range(opt.max_shrinks + 1):
            lbd, ubd = np.maximum(box_lo, -radius), np.minimum(box_hi, radius)
            rows = [c.all_rows(u, radius, margin) for c in live]
            fixed = (np.concatenate([r[1] for r in rows]), np.concatenate([r[2] for r in rows])) \
                if rows else None
            tq = time.perf_counter()
            try:
                d = qp.solve(gn, opt.prox / radius, lbd, ubd, fixed, var)
            except QPFailure as exc:
                log.warning("iteration %d: %s; shrinking the step", it, exc)
                d = None
            qp_time += time.perf_counter() - tq
            if d is not None:
                v = u + d
                Jv, gv, Fv = problem.objective_and_gradient(v)
                viol = cons.max_violation(v)
                if viol <= 0.0 and Jv <= J and np.max(np.abs(d)) <= radius * (1 + 1e-12):
                    accepted = (v, Jv, gv, Fv, d)
                    break
                log.debug("iteration %d: candidate rejected (violation %.3g, dJ %.3g); "
                          "radius %.3g -> %.3g", it, viol, Jv - J, radius, radius / 2)
            radius /= 2
            shrinks += 1
        if accepted is None:
            status = "step_too_small"
            it -= 1
            break
        v, Jv, gv, Fv, d = accepted
        rel = abs(Jv - J) / max(abs(J), 1e-300)
        u, J, g, F = v, Jv, gv, Fv
        row = _row(it, J, F, float(np.max(np.abs(d))), cons, u, t0)
        history.append(row)
        log.info("iteration %d: J = %.6g, trace F = %.6g, step %.3g, rel. change %.2e",
                 it, J, row["trace_F"], row["step"], rel)
        if progress is not None:
            progress(row, u)
        if rel < opt.stop_tolerance:
            status = "converged"
            break
    seconds = time.perf_counter() - t0
    log.info("successive QP (%s) stopped: %s after %d iterations, %.2f s (QP %.2f s); "
             "trace F ratio %.4g", opt.solver, status, it, seconds, qp_time, np.trace(F) / trF0)
    return DesignResult(u=u, J=J, J0=J0, trace_F=float(np.trace(F)), trace_F0=trF0, iterations=it,
                        seconds=seconds, status=status, solver=opt.solver, history=history,
                        max_violation=cons.violations(u), active=cons.active_counts(u),
                        qp_solves=qp.n_solves, qp_seconds=qp_time, shrinks=shrinks)


def _row(it, J, F, step, cons, u, t0) -> dict:
    return {"iteration": it, "J": J, "trace_F": float(np.trace(F)), "step": step,
            "max_autocorr_violation": cons.autocorr.violation(u) if cons.autocorr else 0.0,
            "seconds": time.perf_counter() - t0}
