"""The full nonconvex QCQP, solved by Ipopt: the baseline of the successive QP.

The same problem as :mod:`.scp` with the *exact* quadratic autocorrelation
band and no linearization or step bound:

    minimize    J(u) = -u^T Q u / |J(u0)|           (T criterion, x0 = 0)
    subject to  |u_k| <= L
                |G_y u| <= y_max                    (rows that can bind in the box)
                R_j(u) - (rho_ref_j + beta) R_0(u) <= 0,
                R_j(u) - (rho_ref_j - beta) R_0(u) >= 0,   j = 1..max_lag

with ``R_j(u) = sum_k u_k u_(k+j)``.  Posed with CasADi's Opti, exact
Hessians by algorithmic differentiation, started from the same PRBS.

Ipopt runs with its adaptive barrier update (``mu_strategy: adaptive``, Nocedal,
Waechter & Waltz 2009) instead of the monotone Fiacco-McCormick default: on the
reference study (N = 300) the two starts took 154 and 327 iterations (ratios 10.67
and 10.70) with the monotone rule, 80 and 91 with the adaptive one (ratios 10.68 and 10.80), at the same tolerances.  Each
iteration factorizes a dense KKT matrix (the output rows are Toeplitz), so the
iteration count is the cost.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from oed.design.problem import DesignProblem
from oed.design.scp import DesignResult
from oed.design.qp.subproblem import _quiet_stdout

__all__ = ["QCQPOptions", "solve_qcqp"]

log = logging.getLogger(__name__)


@dataclass
class QCQPOptions:
    """Ipopt settings for the QCQP baseline."""

    max_iterations: int = 3000
    tolerance: float = 1e-8
    max_seconds: float = 600.0
    mu_strategy: str = "adaptive"     # Ipopt's barrier update: 'adaptive' or 'monotone'


def solve_qcqp(problem: DesignProblem, options: QCQPOptions | None = None) -> DesignResult:
    """Solve the nonconvex QCQP with Ipopt from ``problem.u0`` (T criterion only).

    Returns a :class:`DesignResult` whose ``status`` is Ipopt's return status;
    feasibility is re-checked on the result (``max_violation``).
    """
    opt = options or QCQPOptions()
    if problem.criterion.name != "T":
        raise ValueError("the QCQP baseline is the paper's T-optimal problem; "
                         f"criterion {problem.criterion.name!r} is not supported there")
    problem.check_start()
    cons = problem.constraints
    N = problem.N
    u0 = problem.u0
    t0 = time.perf_counter()
    Q = problem.maps_at.Q()
    n = Q.shape[0] - N
    Quu = Q[n:, n:]
    u_ref = problem.u_ref
    J0 = -float(u_ref @ Quu @ u_ref)
    trF0 = float(np.trace(problem.fim(u_ref)))

    opti = ca.Opti()
    u = opti.variable(N)
    opti.minimize(-ca.bilin(ca.DM(Quu), u, u) / abs(J0))   # J0 of the reference, a scale
    L = cons.box.limit
    opti.subject_to(opti.bounded(-L, u, L))
    for c in cons.outputs:
        if c.can_never_bind(L):
            continue
        opti.subject_to(opti.bounded(-c.limit, ca.mtimes(ca.DM(c.G), u) + ca.DM(c.c), c.limit))
    if cons.autocorr is not None:
        band = cons.autocorr
        scale = float(u_ref @ u_ref)
        R0 = ca.sumsqr(u)
        R = ca.vertcat(*[ca.dot(u[: N - j], u[j:]) for j in range(1, band.max_lag + 1)])
        ref = ca.DM(band.rho_ref)
        opti.subject_to((R - (ref + band.beta) * R0) / scale <= 0)
        opti.subject_to((R - (ref - band.beta) * R0) / scale >= 0)
    opti.set_initial(u, u0)
    opti.solver("ipopt", {"print_time": False, "error_on_fail": False},
                {"print_level": 0, "max_iter": opt.max_iterations, "tol": opt.tolerance,
                 "constr_viol_tol": opt.tolerance * 1e-2, "bound_relax_factor": 0.0,
                 "max_cpu_time": opt.max_seconds, "mu_strategy": opt.mu_strategy, "sb": "yes"})
    with _quiet_stdout():
        sol = opti.solve_limited()
    stats = opti.stats()
    u_opt = np.array(sol.value(u), dtype=float).ravel()
    seconds = time.perf_counter() - t0
    F = problem.fim(u_opt)
    viol = cons.violations(u_opt)
    status = str(stats.get("return_status", "unknown"))
    its = int(stats.get("iter_count", -1))
    log.info("QCQP (Ipopt) %s after %d iterations, %.2f s; trace F ratio %.4g, max violation %.3g",
             status, its, seconds, np.trace(F) / trF0, max(viol.values()))
    return DesignResult(u=u_opt, J=problem.criterion.value(F), J0=J0, trace_F=float(np.trace(F)),
                        trace_F0=trF0, iterations=its, seconds=seconds, status=status,
                        solver="ipopt", history=[], max_violation=viol,
                        active=cons.active_counts(u_opt))
