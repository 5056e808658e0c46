"""The linear warm start: the design on the linear limits, scaled into the nonlinear ones.

With the nonlinear check (:mod:`.nonlinear_limits`) every candidate step of
the successive QP costs a simulation of the nonlinear closed loop, the rows
near a limit need its Jacobian, and a candidate that the loop's curvature
takes past a limit is rejected.  From a PRBS the design has most of its way
still to go, and it goes there in small, often rejected steps.

The warm start first solves the same problem with the output limits on the
linear model (``problem.nonlinear = None``): no simulations, no rejections,
steps up to the full step bound.  Its input ``u_lin`` then is scaled by the
largest ``alpha`` in (0, 1] that keeps every limit on the nonlinear subject,
found by bisection on the nonlinear check (the input box and the
autocorrelation band do not change under a scaling in (0, 1], up to
round-off, which the check sees too).  The design on the nonlinear limits
starts from ``alpha u_lin``, an input that already has the linear design's
structure (most samples at the input box, the limited output near its
limit) and sits within ``2**-bisections`` (relative) of the binding
nonlinear limit.  When that start is not feasible or not better than the
original start by the criterion, the original start is kept.

Over 8 PRBS starts of the reference study (``make bench`` measures it anew),
the warm-started designs end with a lower criterion on average and stop by
the optimality rule more often, in less time.
"""
from __future__ import annotations

import logging
import time
from dataclasses import replace

__all__ = ["linear_warm_start"]

log = logging.getLogger(__name__)

#: Halvings of the bracket of alpha: the start is within 2**-BISECTIONS (relative) of the
#: largest feasible scaling of the linear design.
BISECTIONS = 12


def linear_warm_start(problem, solve, bisections: int = BISECTIONS):
    """The problem from the scaled design on the linear limits, and what the warm start did.

    Parameters
    ----------
    problem : DesignProblem
        With the nonlinear check (``problem.nonlinear`` set); its ``u0`` is the start.
    solve : callable(DesignProblem) -> DesignResult
        Solves the problem on the linear limits (the successive QP without warm start).
    bisections : int >= 1
        Halvings of the bracket of the scaling.

    Returns
    -------
    (DesignProblem, dict)
        The problem with the new start (its reference input unchanged) -- or ``problem``
        itself if the scaled design is infeasible or no better than ``problem.u0`` -- and
        the summary ``{"used", "iterations", "seconds", "status", "ratio_linear", "alpha",
        "J_start", "J_scaled", "simulations"}`` (``ratio_linear``: the trace ratio of the
        linear design on the linear limits; ``J_start`` / ``J_scaled``: the criterion at
        the original and the scaled start; ``simulations``: checks of the bisection).
        A start outside the linear limits (its nonlinear outputs keep them, its linear
        ones do not) is kept as it is, with ``status`` ``'start_outside_linear_limits'``.
    """
    if problem.nonlinear is None:
        raise ValueError("the linear warm start needs a problem with the nonlinear check")
    t0 = time.perf_counter()
    linear = replace(problem, nonlinear=None)
    J_start = problem.objective(problem.u0)
    if linear.max_violation(linear.u0) > 0.0:
        # the start keeps the limits on the nonlinear subject but not on the linear model
        log.info("linear warm start skipped: the start is outside the linear limits")
        return problem, {"used": False, "iterations": 0, "seconds": time.perf_counter() - t0,
                         "status": "start_outside_linear_limits", "ratio_linear": None,
                         "alpha": None, "J_start": J_start, "J_scaled": None,
                         "simulations": 0}
    lin = solve(linear)
    u_lin = lin.u
    sims = 0

    def feasible(alpha: float) -> bool:
        nonlocal sims
        sims += 1
        return problem.max_violation(alpha * u_lin) <= 0.0

    if feasible(1.0):
        alpha = 1.0
    else:
        lo, hi = 0.0, 1.0                  # alpha = 0 (no input) keeps every limit
        for _ in range(int(bisections)):
            mid = 0.5 * (lo + hi)
            if feasible(mid):
                lo = mid
            else:
                hi = mid
        alpha = lo
    J_scaled = problem.objective(alpha * u_lin) if alpha > 0.0 else float("inf")
    used = alpha > 0.0 and J_scaled < J_start
    info = {"used": bool(used), "iterations": lin.iterations,
            "seconds": time.perf_counter() - t0, "status": lin.status,
            "ratio_linear": lin.ratio, "alpha": alpha, "J_start": J_start,
            "J_scaled": J_scaled, "simulations": sims}
    log.info("linear warm start: %s after %d iterations (trace F ratio %.4g on the linear "
             "limits), scaled by %.4f into the nonlinear ones: J %.6g -> %.6g%s, %.2f s",
             lin.status, lin.iterations, lin.ratio, alpha, J_start, J_scaled,
             "" if used else " (not better: the original start is kept)", info["seconds"])
    return (problem.with_start(alpha * u_lin) if used else problem), info
