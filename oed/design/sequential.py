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
import time
from dataclasses import dataclass, replace

import numpy as np

from oed.design import SCPOptions, build_problem, prbs_starts, run_multistart, successive_qp
from oed.design.problem import DesignProblem
from oed.design.robust import build_robust_problem, feasible_start
from oed.design.safety import CoverResult, SafetyCover, covered_design
from oed.experiment.information import cramer_rao
from oed.population.posterior import posterior_samples

__all__ = ["InformedProblem", "informed_problem", "design_next", "lab_information",
           "lab_prior_summary", "recorded_information", "relative_information",
           "posterior_robust_design", "posterior_next"]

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


# ------------------------------------------------------------------ posterior-robust
class _PriorMapsAt:
    """A sample's maps whose information carries a constant prior: ``F_prior + F(u)``
    (the gradient of F in u is the sample's own)."""

    def __init__(self, at, F_prior):
        self._at, self.F_prior = at, np.asarray(F_prior, dtype=float)

    def fim(self, u, *args, **kw):
        return self._at.fim(u, *args, **kw) + self.F_prior

    def __getattr__(self, name):
        if name.startswith("__") or name in ("_at", "F_prior"):
            raise AttributeError(name)
        return getattr(self._at, name)


def recorded_information(exp, at, past_inputs) -> np.ndarray:
    """The information already held at ``at``'s theta, in the study's scaling: the recorded
    inputs' ``sum_i F(u_i)`` plus the study's ``lab_prior`` (if any)."""
    p = len(at.theta)
    F = sum((at.fim(u) for u in past_inputs), np.zeros((p, p)))
    lab = exp.study.lab_prior
    if lab is None:
        return F
    return F + (lab.fisher() if exp.study.scaling == "relative" else
                lab.fisher_absolute(at.theta))


def relative_information(exp, theta, F) -> np.ndarray:
    """``F`` (the study's scaling, at ``theta``) in the relative scaling (d/d ln|theta|)."""
    if exp.study.scaling == "relative":
        return np.asarray(F, dtype=float)
    d = np.asarray(theta, dtype=float)
    return np.asarray(F, dtype=float) * np.outer(d, d)


def posterior_robust_design(exp, theta_hat, past_inputs, samples, mode: str = "expected",
                            cover=None, criterion_name=None, solver=None, start=None,
                            max_iterations: int | None = None, cover_level: float = 1.0
                            ) -> CoverResult:
    """The next input, robust over ``samples`` of the fit's posterior; each sample's
    criterion acts on its own total information ``F_prior,k + F_k(u)``
    (:func:`recorded_information` at the sample).

    Parameters
    ----------
    exp : oed.experiment.setup.Experiment
    theta_hat : (p,) the fit's estimate (the design theta: its limits and margins)
    past_inputs : list of (N,) the recorded inputs
    samples : (K, p) the posterior's samples (:func:`oed.population.posterior.posterior_samples`)
    mode : 'expected' | 'worst_case'
    cover : SafetyCover, or (M, p) safety samples (their cover is built here with the
        local problem's effective limits and ``cover_level``), or None; further samples
        that bring their limits only
    criterion_name, solver : overrides of the study's criterion and ``design.solver``
    start : (N,) or None, the first run's single start (scaled into the limits); default
        the study's PRBS multistart
    max_iterations : override of ``design.max_iterations``

    Returns
    -------
    oed.design.safety.CoverResult
    """
    study = exp.study
    local = build_problem(exp.maps.at(theta_hat), study.design, exp.baseline(), criterion_name,
                          study.source)
    if start is not None:
        local = local.with_start(start)
    limits = {c.name: c.limit for c in local.constraints.outputs}
    if cover is not None and not isinstance(cover, SafetyCover):
        cover = SafetyCover(study.model, cover, study.T, limits, cover_level) if limits else None
    options = SCPOptions.from_config(study.design, solver)
    if max_iterations is not None:
        options = replace(options, max_iterations=int(max_iterations))

    def build(indices, u_start):
        base = local if u_start is None else local.with_start(u_start)
        extra = [(cover.thetas[i], cover.outputs[i]) for i in indices] if cover else ()
        prob = build_robust_problem(base, exp.maps, samples, mode, constraint_samples=extra)
        prob.samples_at = [_PriorMapsAt(at, recorded_information(exp, at, past_inputs))
                           for at in prob.samples_at]
        return prob

    def run(problem, first):
        if first and start is None:
            st = prbs_starts(problem, study.prbs, study.design.multistart)
        else:
            st = [("previous design, scaled" if not first else "given start",
                   problem.u0.copy())]
        return run_multistart(problem, successive_qp, options, st, workers=1)

    if cover is not None:
        return covered_design(build, run, cover)
    t0 = time.perf_counter()
    prob = build([], None)
    res = run(prob, True)
    return CoverResult(res, prob, seconds=time.perf_counter() - t0, first_start=prob.u0.copy())


def posterior_next(exp, theta_hat, past_inputs, mode: str = "expected", samples: int = 10,
                   seed: int = 0, safety=None, criterion_name=None, solver=None,
                   include_design_theta: bool = True, start=None,
                   max_iterations: int | None = None) -> tuple:
    """The next input robust over the posterior of the recorded trials' fit.

    The posterior is ``N(ln|theta_hat|, F_post^-1)`` with ``F_post`` the information
    already held at ``theta_hat`` (:func:`recorded_information`) in the relative scaling.

    Parameters
    ----------
    exp, theta_hat, past_inputs, mode, criterion_name, solver, start, max_iterations :
        as :func:`posterior_robust_design`
    samples : K posterior samples for the criterion (``theta_hat`` is added first with
        ``include_design_theta``); seed : their seed
    safety : (M, seed, level) or None, the safety cover's posterior samples

    Returns
    -------
    (u (N,), CoverResult, info dict: what the design was robust over)
    """
    at = exp.maps.at(theta_hat)
    F_rel = relative_information(exp, theta_hat, recorded_information(exp, at, past_inputs))
    post = posterior_samples(exp.study.model, theta_hat, F_rel, int(samples), seed)
    thetas = np.vstack([np.asarray(theta_hat, float)[None, :], post.theta]) \
        if include_design_theta else post.theta
    names = exp.study.model.names
    info = {"mode": mode, "posterior": post.describe(), "samples": int(samples),
            "seed": seed, "include_design_theta": bool(include_design_theta),
            "K": int(len(thetas)),
            "log_std": dict(zip(names, map(float, post.log_std))),
            "lab_prior": None if exp.study.lab_prior is None else exp.study.lab_prior.source,
            "recorded_trials": len(past_inputs)}
    cover, level = None, 1.0
    if safety is not None:
        M, cseed, level = safety
        cdraw = posterior_samples(exp.study.model, theta_hat, F_rel, int(M), cseed)
        cover = cdraw.theta
        info["safety"] = {"samples": int(M), "seed": cseed, "level": float(level),
                          "posterior": cdraw.describe()}
    cres = posterior_robust_design(exp, theta_hat, past_inputs, thetas, mode, cover,
                                   criterion_name, solver, start, max_iterations, level)
    if safety is not None and cres.ratios is not None:
        info["safety"].update(cres.summary())
    rs = cres.problem.summary(cres.result.u)
    info.update({k: rs[k] for k in ("J_mean", "J_worst", "J_prbs_mean", "J_prbs_worst")})
    info["thetas"] = np.asarray(thetas).tolist()
    return cres.result.u, cres, info
