"""Sequential redesign: the next input, designed with the information already collected.

Round r >= 1 of a visit designs its input at the current estimate theta_hat with
the information the earlier trials already hold as a prior,

    F_total(u) = F_prior + F(u),   F_prior = sum_{i < r} F(u_i)   (both at theta_hat),

so the criterion and its gradient act on F_total (:class:`InformedProblem`).
:mod:`oed.studies.sequential` runs the whole loop of a visit on a virtual subject.

A lab's prior (the study's ``lab_prior``, a
:class:`oed.population.gaussian.GaussianPrior`) is information held before any trial:
its ``F_lab`` (:func:`lab_information`, in the study's scaling at the design theta) joins
``F_prior`` in every round, and the local design of ``oed design`` is the informed problem
``F_lab + F(u)`` (:func:`lab_prior_summary` says how much the prior brought).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from oed.design import SCPOptions, build_problem, prbs_starts, run_multistart, successive_qp
from oed.design.problem import DesignProblem
from oed.design.robust import feasible_start
from oed.experiment.information import cramer_rao

__all__ = ["InformedProblem", "informed_problem", "design_next", "lab_information",
           "lab_prior_summary"]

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


def lab_information(study, theta):
    """``F_lab`` (p, p) of the study's ``lab_prior`` in the study's scaling at ``theta``
    (:meth:`oed.population.gaussian.GaussianPrior.information`), or None without one."""
    prior = getattr(study, "lab_prior", None)
    if prior is None:
        return None
    return prior.information(np.asarray(theta, dtype=float).reshape(-1), study.scaling)


def _relative_std(F, theta, scaling) -> list | None:
    """The Cramer-Rao relative std of F (None where F is singular)."""
    try:
        return [float(v) for v in cramer_rao(F, theta, scaling).relative_std]
    except ValueError:
        return None


def lab_prior_summary(prior, theta, scaling: str, F_data, F_data_ref=None) -> dict:
    """The ``lab_prior`` block of a design summary: that the prior's information was
    included, how large it is beside the input's, and the spread it leaves.

    Parameters
    ----------
    prior : GaussianPrior
    theta : (p,) the design's theta; scaling : the study's ('relative' or 'none')
    F_data : (p, p) F(u*) of the designed input alone, in ``scaling``
    F_data_ref : (p, p), optional, F of the reference input (the PRBS) alone

    Returns
    -------
    dict (JSON-ready): ``trace_F_prior``, ``trace_F_data_opt``,
    ``trace_ratio_prior_to_data_opt`` = tr F_prior / tr F(u*), per parameter with a prior
    its prior relative std, the relative Cramer-Rao std of one trial of u* with and
    without the prior (None where F(u*) alone is singular) and the prior's share of its
    diagonal information, ``F_prior,ii / (F_prior,ii + F_ii(u*))`` (the trace ratio is
    dominated by the best-informed parameters; the share is per parameter).
    """
    theta = np.asarray(theta, dtype=float).reshape(-1)
    Fp = prior.information(theta, scaling)
    tp, td = float(np.trace(Fp)), float(np.trace(F_data))
    post = _relative_std(F_data + Fp, theta, scaling)
    alone = _relative_std(F_data, theta, scaling)
    pick = list(prior.index)
    out = {
        "included": True, "source": prior.source, "parameters": list(prior.names),
        "scaling": scaling, "trace_F_prior": tp, "trace_F_data_opt": td,
        "trace_ratio_prior_to_data_opt": tp / td if td > 0 else None,
        "prior_relative_std": dict(zip(prior.names, map(float, prior.std))),
        "posterior_relative_std_opt": None if post is None else
        dict(zip(prior.names, [post[i] for i in pick])),
        "data_relative_std_opt": None if alone is None else
        dict(zip(prior.names, [alone[i] for i in pick])),
        "prior_share_of_information": dict(zip(prior.names, [
            float(Fp[i, i] / (Fp[i, i] + F_data[i, i])) for i in pick])),
        "note": "the design's criterion acts on F_prior + F(u): every J and trace F of this "
                "summary includes the prior's information (F_prior, the lab's prior on "
                "these parameters' logs); _data_: F(u) alone",
    }
    if F_data_ref is not None:
        out["trace_F_data_prbs"] = float(np.trace(F_data_ref))
    return out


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

    The study's ``lab_prior``, if any, adds its information (:func:`lab_information`) to
    that of the inputs already run.
    """
    study = exp.study
    at = exp.maps.at(theta_hat)
    F_prior = sum((at.fim(u) for u in past_inputs), np.zeros((len(theta_hat),) * 2))
    F_lab = lab_information(study, theta_hat)
    if F_lab is not None:
        F_prior = F_prior + F_lab
    local = build_problem(at, study.design, exp.baseline(), criterion_name, study.source)
    # at a theta_hat where the PRBS itself passes a limit, start from its feasible scaling
    prob = feasible_start(informed_problem(local, F_prior))
    starts = prbs_starts(prob, study.prbs, study.design.multistart)
    res = run_multistart(prob, successive_qp, SCPOptions.from_config(study.design, solver),
                         starts, workers=1)
    return res.u, res
