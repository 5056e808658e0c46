"""Sequential redesign: the next input, designed with the information already collected.

Round r >= 1 of a visit designs its input at the current estimate theta_hat with
the information the earlier trials already hold as a prior,

    F_total(u) = F_prior + F(u),   F_prior = sum_{i < r} F(u_i)   (both at theta_hat),

so the criterion and its gradient act on F_total (:class:`InformedProblem`).
:mod:`oed.studies.sequential` runs the whole loop of a visit on a virtual subject.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from oed.design import SCPOptions, build_problem, prbs_starts, run_multistart, successive_qp
from oed.design.problem import DesignProblem
from oed.design.robust import feasible_start

__all__ = ["InformedProblem", "informed_problem", "design_next"]

log = logging.getLogger(__name__)

@dataclass
class InformedProblem(DesignProblem):
    """A design problem whose criterion acts on ``F_prior + F(u)``.

    ``F_prior`` (p, p): the information of the trials already run, in the
    study's scaling at the design theta.  With ``F_prior = 0`` it is the local
    problem.  The reported trace F is that of the total information.
    """

    F_prior: np.ndarray | None = None

    def fim(self, u):
        F = self.maps_at.fim(u)
        return F if self.F_prior is None else F + self.F_prior

    def objective_and_gradient(self, u):
        F = self.fim(u)
        g = self.maps_at.fim_gradient(u, self.criterion.gradient(F))
        return self.criterion.value(F), g, F


def informed_problem(local: DesignProblem, F_prior) -> InformedProblem:
    """``local`` (:func:`oed.design.build_problem`) with the prior information ``F_prior``."""
    kw = {k: getattr(local, k) for k in ("maps_at", "criterion", "constraints", "u0", "source",
                                          "reference", "nonlinear", "limits", "margins")}
    return InformedProblem(**kw, F_prior=np.asarray(F_prior, dtype=float))


def design_next(exp, theta_hat, past_inputs, criterion_name=None, solver=None):
    """The next input at ``theta_hat`` given the inputs already run.

    Parameters
    ----------
    exp : oed.experiment.setup.Experiment
    theta_hat : (p,) the current estimate
    past_inputs : list of (N,) inputs already run (Nm)
    criterion_name : override of the study's criterion (T, D, A, E)
    solver : override of design.solver

    Returns
    -------
    (u (N,), DesignResult)
    """
    study = exp.study
    at = exp.maps.at(theta_hat)
    F_prior = sum((at.fim(u) for u in past_inputs), np.zeros((len(theta_hat),) * 2))
    local = build_problem(at, study.design, exp.baseline(), criterion_name, study.source)
    # at a theta_hat where the PRBS itself passes a limit, start from its feasible scaling
    prob = feasible_start(informed_problem(local, F_prior))
    starts = prbs_starts(prob, study.prbs, study.design.multistart)
    res = run_multistart(prob, successive_qp, SCPOptions.from_config(study.design, solver),
                         starts, workers=1)
    return res.u, res
