"""Input design: the problem, the successive convex QP and the Ipopt QCQP baseline.

* :mod:`.problem`       -- DesignProblem: objective J(u) = criterion(F(u)) and constraints
* :mod:`.qp.subproblem` -- the convex QP of one iteration and its backends (QP_BACKENDS)
* :mod:`.scp`           -- the successive convex QP (the paper's Sec. 3.3)
* :mod:`.qcqp`          -- the full nonconvex QCQP solved by Ipopt (baseline)
* :mod:`.scaled`        -- the largest feasible scaling of the PRBS (a fair second baseline)
* :mod:`.qp.dual`       -- purpose-built exact QP solver (identity Hessian + box + few rows)
* :mod:`.multistart`    -- the design from several feasible starts, in parallel, best kept
* :mod:`.warm_start`    -- a start from the design on the linear limits, scaled into the nonlinear ones
"""
from oed.design.problem import DesignProblem, InfeasibleStartError, build_problem
from oed.design.scp import SCPOptions, DesignResult, successive_qp
from oed.design.qcqp import QCQPOptions, solve_qcqp
from oed.design.scaled import scaled_baseline
from oed.design.multistart import prbs_starts, run_multistart

__all__ = ["DesignProblem", "InfeasibleStartError", "build_problem", "SCPOptions", "DesignResult",
           "successive_qp", "QCQPOptions", "solve_qcqp", "scaled_baseline", "prbs_starts",
           "run_multistart"]
