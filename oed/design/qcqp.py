"""The Ipopt baseline of the successive QP: the same design problem, solved by Ipopt.

The problem of :mod:`.scp` with the *exact* quadratic autocorrelation band and
no linearization or step bound:

    minimize    J(u) = -u^T Q u / |J(u0)|           (T criterion, x0 = 0)
    subject to  |u_k| <= L
                |y(u)| <= y_max                     (the limited outputs)
                R_j(u) - (rho_ref_j + beta) R_0(u) <= 0,
                R_j(u) - (rho_ref_j - beta) R_0(u) >= 0,   j = 1..max_lag

with ``R_j(u) = sum_k u_k u_(k+j)``, started from the same input.

Output limits: as the successive QP has them.  Without the nonlinear check
(``problem.nonlinear`` None) ``y = G u`` is the linear model's (the problem is a
QCQP, posed with CasADi's Opti, exact Hessians).  With it (a study's
``design.nonlinear_check``) ``y(u)`` is the noise-free *nonlinear* closed loop
at the design theta, :class:`.nonlinear_trajectory.NonlinearTrajectory`: every
limited output at the samples and, for outputs with stops, on a 10 ms grid
(``QCQPOptions.substeps``), with its exact Jacobian (compiled).  Its Hessian
is exact for the criterion and the band; the second derivatives of the
nonlinear output rows are left out (they would cost N second-order
sensitivities per iteration; the output rows are nearly linear in u -- the
nonlinear-minus-linear outputs are a few mrad -- so Newton's step changes
little and the KKT conditions Ipopt stops on are exact).  The rows' model
is the Pade delay on a 10 ms grid; the design is checked on the exact-delay
virtual subject at 1 ms (:mod:`.nonlinear_limits`), as the successive QP's
designs are, and if that check finds an output beyond its limit, the output's
rows are tightened by the violation seen and Ipopt solved again from there
(at most ``QCQPOptions.rounds`` solves; the result reports the rows' back-off
and the fine grid's overshoot bound ``M h^2 / 8``).

Ipopt runs with its adaptive barrier update (``mu_strategy: adaptive``, Nocedal,
Waechter & Waltz 2009) instead of the monotone Fiacco-McCormick default: on the
reference study (N = 300, linear limits) the two starts took 154 and 327 iterations
(ratios 10.67 and 10.70) with the monotone rule, 80 and 91 with the adaptive one
(ratios 10.68 and 10.80), at the same tolerances.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from oed.parallel import single_threaded_blas
from oed.design.nonlinear_trajectory import DEFAULT_FINE_SUBSTEPS, NonlinearTrajectory
from oed.design.problem import DesignProblem, live_outputs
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
    substeps: int = DEFAULT_FINE_SUBSTEPS   # nonlinear rows: RK4 steps (fine grid) per sample
    rounds: int = 3                   # nonlinear rows: Ipopt solves, back-off after each

    def ipopt(self) -> dict:
        """The Ipopt options."""
        return {"print_level": 0, "max_iter": self.max_iterations, "tol": self.tolerance,
                "constr_viol_tol": self.tolerance * 1e-2, "bound_relax_factor": 0.0,
                "max_cpu_time": self.max_seconds, "mu_strategy": self.mu_strategy,
                "sb": "yes"}


def solve_qcqp(problem: DesignProblem, options: QCQPOptions | None = None) -> DesignResult:
    """Solve the design problem with Ipopt from ``problem.u0`` (T criterion only).

    The output limits are the linear rows, or with ``problem.nonlinear`` the
    nonlinear closed loop's (see the module docstring).  Returns a
    :class:`DesignResult` whose ``status`` is Ipopt's return status (of the last
    solve); feasibility is re-checked on the result (``max_violation``: on the
    virtual subject with the nonlinear check); ``nonlinear`` holds the rows,
    solves, back-off and overshoot bound of the nonlinear case.
    """
    opt = options or QCQPOptions()
    if problem.criterion.name != "T":
        raise ValueError("the QCQP baseline is the paper's T-optimal problem; "
                         f"criterion {problem.criterion.name!r} is not supported there")
    problem.check_start()
    N = problem.N
    t0 = time.perf_counter()
    Q = problem.maps_at.Q()
    Quu = Q[Q.shape[0] - N:, Q.shape[0] - N:]
    u_ref = problem.u_ref
    J0 = -float(u_ref @ Quu @ u_ref)
    trF0 = float(np.trace(problem.fim(u_ref)))
    with single_threaded_blas():         # one core per start, as the successive QP
        if problem.nonlinear is None:
            u_opt, status, its, info = _solve_linear(problem, opt, Quu, J0)
        else:
            u_opt, status, its, info = _solve_nonlinear(problem, opt, Quu, J0)
    seconds = time.perf_counter() - t0
    F = problem.fim(u_opt)
    viol = problem.violations(u_opt)
    log.info("Ipopt baseline (%s limits) %s after %d iterations, %.2f s; trace F ratio %.4g, "
             "max violation %.3g", "linear" if info is None else "nonlinear", status, its,
             seconds, np.trace(F) / trF0, max(viol.values()))
    return DesignResult(u=u_opt, J=problem.criterion.value(F), J0=J0, trace_F=float(np.trace(F)),
                        trace_F0=trF0, iterations=its, seconds=seconds, status=status,
                        solver="ipopt", history=[], max_violation=viol,
                        active=problem.constraints.active_counts(u_opt),
                        outputs=problem.output_summary(u_opt) if info is not None else {},
                        nonlinear=info)


def _band(problem: DesignProblem, u):
    """The autocorrelation band rows (upper <= 0, lower >= 0), scaled by |u_ref|^2; or None."""
    band = problem.constraints.autocorr
    if band is None:
        return None
    N = problem.N
    scale = float(problem.u_ref @ problem.u_ref)
    R0 = ca.sumsqr(u)
    R = ca.vertcat(*[ca.dot(u[: N - j], u[j:]) for j in range(1, band.max_lag + 1)])
    ref = ca.DM(band.rho_ref)
    return (R - (ref + band.beta) * R0) / scale, (R - (ref - band.beta) * R0) / scale


def _solve_linear(problem: DesignProblem, opt: QCQPOptions, Quu, J0):
    """The QCQP with the linear output rows (Opti, exact Hessians): (u, status, iterations, None)."""
    cons = problem.constraints
    opti = ca.Opti()
    u = opti.variable(problem.N)
    opti.minimize(-ca.bilin(ca.DM(Quu), u, u) / abs(J0))   # J0 of the reference, a scale
    L = cons.box.limit
    opti.subject_to(opti.bounded(-L, u, L))
    for c in cons.outputs:
        if c.can_never_bind(L):
            continue
        opti.subject_to(opti.bounded(-c.limit, ca.mtimes(ca.DM(c.G), u) + ca.DM(c.c), c.limit))
    band = _band(problem, u)
    if band is not None:
        opti.subject_to(band[0] <= 0)
        opti.subject_to(band[1] >= 0)
    opti.set_initial(u, problem.u0)
    opti.solver("ipopt", {"print_time": False, "error_on_fail": False}, opt.ipopt())
    with _quiet_stdout():
        sol = opti.solve_limited()
    stats = opti.stats()
    u_opt = np.array(sol.value(u), dtype=float).ravel()
    return (u_opt, str(stats.get("return_status", "unknown")),
            int(stats.get("iter_count", -1)), None)


def trajectory_for(problem: DesignProblem, substeps: int = DEFAULT_FINE_SUBSTEPS):
    """The :class:`NonlinearTrajectory` of a problem's live output limits (built once per
    problem and grid, kept on its nonlinear check, which every start shares)."""
    nl = problem.nonlinear
    cache = nl.__dict__.setdefault("_trajectories", {})
    key = (problem.N, int(substeps))
    if key not in cache:
        at = problem.maps_at
        names = [c.name for c in live_outputs(problem)]
        cache[key] = NonlinearTrajectory(at.maps.model, at.theta, at.maps.T, problem.N, names,
                                         [o for o in names if o in nl.peak_index], substeps)
    return cache[key]


def _nonlinear_nlp(problem: DesignProblem, traj: NonlinearTrajectory, Quu, J0, opt):
    """The Ipopt solver of the nonlinear-row problem and the number of band rows."""
    N = problem.N
    u = ca.MX.sym("u", N)
    f = -ca.bilin(ca.DM(Quu), u, u) / abs(J0)
    band = _band(problem, u)
    g_band = ca.vertcat(*band) if band is not None else ca.MX(0, 1)
    nb = g_band.numel()
    vals, J_out = traj.casadi_jacobian(u)
    J_out = ca.project(J_out, traj.sparsity)   # causal: a lower triangle per output block
    g = ca.vertcat(g_band, traj.casadi_values(u))
    p = ca.MX.sym("p", 0)
    jac_g = ca.Function("jac_g", [u, p], [ca.vertcat(g_band, vals),
                                          ca.vertcat(ca.jacobian(g_band, u), J_out)],
                        ["x", "p"], ["g", "jac_g_x"])
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", g.numel())
    # exact for the criterion and the band; the nonlinear rows' curvature is left out
    lag = lam_f * f + (ca.dot(lam_g[:nb], g_band) if nb else 0)
    hess = ca.Function("hess_lag", [u, p, lam_f, lam_g], [ca.triu(ca.hessian(lag, u)[0])],
                       ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
    solver = ca.nlpsol("ipopt_nonlinear_limits", "ipopt", {"x": u, "f": f, "g": g},
                       {"print_time": False, "error_on_fail": False, "jac_g": jac_g,
                        "hess_lag": hess, "calc_lam_p": False, "calc_lam_x": False,
                        "ipopt": opt.ipopt()})
    return solver, nb


def _solve_nonlinear(problem: DesignProblem, opt: QCQPOptions, Quu, J0):
    """Ipopt on the nonlinear output rows, backed off after each virtual-subject check:
    (u, status, iterations, info)."""
    traj = trajectory_for(problem, opt.substeps)
    t0 = time.perf_counter()
    solver, nb = _nonlinear_nlp(problem, traj, Quu, J0, opt)
    log.debug("Ipopt baseline: NLP of %d output rows built in %.2f s", traj.m,
              time.perf_counter() - t0)
    L = problem.constraints.box.limit
    limits = problem.nonlinear.limits
    backoff = {o: 0.0 for o in traj.outputs}
    u, its, status, solves = problem.u0.copy(), 0, "not run", 0
    for _ in range(max(1, int(opt.rounds))):
        ub = np.concatenate([np.full(traj.rows[o].stop - traj.rows[o].start,
                                     limits[o] - backoff[o]) for o in traj.outputs])
        lbg = np.concatenate([np.full(nb // 2, -np.inf), np.zeros(nb - nb // 2), -ub])
        ubg = np.concatenate([np.zeros(nb // 2), np.full(nb - nb // 2, np.inf), ub])
        t1 = time.perf_counter()
        with _quiet_stdout():
            sol = solver(x0=u, lbx=-L, ubx=L, lbg=lbg, ubg=ubg)
        stats = solver.stats()
        log.debug("Ipopt solve %d: %d iterations, %.2f s; timings %s", solves + 1,
                  stats.get("iter_count", 0), time.perf_counter() - t1,
                  {k[7:]: round(v, 3) for k, v in stats.items() if k.startswith("t_wall")})
        u = np.array(sol["x"], dtype=float).ravel()
        its += int(stats.get("iter_count", 0))
        status = str(stats.get("return_status", "unknown"))
        solves += 1
        viol = problem.nonlinear.violations(problem.nonlinear.evaluate(u))
        over = {o: v for o, v in viol.items() if o in backoff and v > 0}
        if not over or not np.all(np.isfinite(list(over.values()))):
            break
        log.info("Ipopt baseline: on the virtual subject %s; rows backed off and solved again",
                 ", ".join(f"{o} beyond its limit by {v:.3g}" for o, v in over.items()))
        for o, v in over.items():
            backoff[o] += v + 1e-6 * limits[o]
    info = {"rows": traj.m, "substeps": traj.substeps, "solves": solves, "backoff": backoff,
            "overshoot_bound": traj.overshoot_bound(u), "grid_peaks": traj.peaks(u),
            "live_outputs": list(traj.outputs), "build_seconds": traj.build_seconds}
    return u, status, its, info
