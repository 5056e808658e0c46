"""The input design of a study, as ``oed design`` writes it: the designed input, its
baselines (the PRBS, its largest feasible scaling, the labs' baselines, the Ipopt QCQP)
and the summary that compares them.

:func:`design_study` computes everything and writes nothing; the figures of the run are
drawn by :func:`oed.report.figures.design_jobs`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from oed.design import (QCQPOptions, SCPOptions, build_problem, prbs_starts, run_multistart,
                        scaled_baseline, solve_qcqp, successive_qp)
from oed.design.baselines import lab_signals, score_lab_baselines
from oed.errors import DataError
from oed.design.safety import prior_safety_cover, robust_design
from oed.design.sequential import informed_problem, lab_information, lab_prior_summary
from oed.population.prior import prior_samples

__all__ = ["DesignRun", "design_study", "design_problem", "check_start_information",
           "HISTORY_COLUMNS"]

#: The columns of design/history.csv (one row per accepted iterate).
HISTORY_COLUMNS = ["iteration", "J", "trace_F", "step", "max_autocorr_violation", "seconds",
                   "step_bound", "optimality"]


@dataclass
class DesignRun:
    """One design of a study and what it is compared with.

    Attributes
    ----------
    exp : oed.experiment.setup.Experiment
        The study's experiment (model, maps, times).
    at : the maps at the design's theta (``exp.maps.at(theta)``).
    problem : oed.design.DesignProblem
        The problem solved (the robust one when the study designs robustly).
    result : oed.design.DesignResult
        The design: ``result.u`` (N,) is u* (input units).
    u_prbs : numpy.ndarray, shape (N,)
        The baseline PRBS (the design's start).
    lab_inputs : dict
        ``{name: (N,) input}`` of the study's lab baselines at their largest feasible
        amplitude.
    lab_summary : dict
        Their scores (``ratio`` etc., see :func:`oed.design.baselines.score_lab_baselines`).
    summary : dict
        The content of design/summary.json.
    history : pandas.DataFrame
        design/history.csv (:data:`HISTORY_COLUMNS`).
    """

    exp: object
    at: object
    problem: object
    result: object
    u_prbs: np.ndarray
    lab_inputs: dict = field(default_factory=dict)
    lab_summary: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)
    history: pd.DataFrame | None = None


def check_start_information(at, u0, study, study_path) -> None:
    """The design starts from the baseline PRBS: its F must be finite and carry information.

    Raises
    ------
    DataError
        F(u0) overflows, or trace F(u0) = 0 (e.g. T or the amplitude so small that every
        sensitivity underflows): the ratio to the baseline would be undefined.
    """
    with np.errstate(all="ignore"):
        tr = float(np.trace(at.fim(u0)))
    fields = (f"experiment.T = {study.T:g} s, experiment.sigma = {study.noise}, "
              f"baseline.amplitude = {study.prbs.amplitude:g}")
    if not np.isfinite(tr):
        raise DataError(f"{study_path}: the Fisher information of the baseline PRBS is not "
                        f"finite (an overflow; {fields}); use values of physical size")
    if not tr > 0:
        raise DataError(f"{study_path}: the baseline PRBS carries no information (trace F = 0; "
                        f"{fields}): the design has no start to improve on")


def _block(res, scaled) -> dict:
    """A DesignResult as a summary.json block, with the scaled-PRBS comparison."""
    s = res.summary()
    s["J_opt"] = s.pop("J")
    s["trace_F_opt"] = s.pop("trace_F")
    s["trace_F_prbs"] = s.pop("trace_F0")
    s["ratio_vs_scaled_prbs"] = s["trace_F_opt"] / scaled["trace_F"]
    return s


def _robust(study, exp, problem, theta, solver):
    """The robust design over the study's prior: (result, problem, robust summary block)."""
    d = study.design
    thetas, prior_desc = prior_samples(study, theta)
    cover, cover_desc = prior_safety_cover(study, problem)
    cres = robust_design(problem, exp.maps, thetas, d.robust.mode,
                         SCPOptions.from_config(d, solver),
                         lambda p: prbs_starts(p, study.prbs, d.multistart), cover,
                         prior=study.lab_prior)
    res, problem = cres.result, cres.problem
    cover_summary = None if cover is None else {**cres.summary(), "cover": cover_desc}
    return res, problem, {**problem.summary(res.u), "prior": prior_desc,
                          "safety_cover": cover_summary}


def _summary(run: DesignRun, study, study_path, theta, source, scaled, robust) -> dict:
    """design/summary.json of a run (the QCQP block is added by :func:`design_study`)."""
    problem, res = run.problem, run.result
    return {
        "study": str(study_path), "theta_source": source,
        "theta": dict(zip(study.model.names, theta)),
        "criterion": problem.criterion.name, "scaling": study.scaling, "sigma": study.noise,
        "N": study.N, "T": study.T, "model_build_seconds": run.exp.build_seconds,
        **_block(res, scaled),
        "scaled_prbs": {k: scaled[k] for k in ("alpha", "binding", "trace_F", "J", "alphas")},
        "constraints": problem.report(res.u),
        # per limited output: limit, margin, linear and nonlinear peak (the design's
        # criterion stays the linear trace F, reported as trace_F_opt)
        "output_limits": res.outputs,
        "nonlinear_check": res.nonlinear,
        "trace_F": res.trace_F,
        "lab_baselines": run.lab_summary,
        "robust": robust,
    }


def design_problem(study, at, u0, study_path):
    """The local design problem of a study as ``oed design`` poses it.

    The study's ``design`` block at the maps ``at`` from the start ``u0`` (the PRBS), the
    output limits checked on the compiled virtual subject, and with the study's
    ``lab_prior`` its information added (:func:`oed.design.sequential.informed_problem`).

    Parameters
    ----------
    study : oed.app.config.StudyConfig
    at : the experiment maps at the design theta (``exp.maps.at(theta)``)
    u0 : (N,) the start input and reference (Nm)
    study_path : the study file (named by the errors)

    Returns
    -------
    (DesignProblem, F_lab (p, p) or None)
    """
    # the design's starts check a hundred candidates or more on the virtual subject
    problem = build_problem(at, study.design, u0, source=str(study_path), compile_check=True)
    F_lab = lab_information(study, at.theta)
    if F_lab is not None:
        problem = informed_problem(problem, F_lab)
    return problem, F_lab


def design_study(study, exp, theta, source, study_path, solver=None, qcqp=None) -> DesignRun:
    """Design the input of a study at ``theta`` and compare it with its baselines.

    With the study's ``lab_prior`` the criterion acts on ``F_prior + F(u)`` (the local
    problem is :func:`oed.design.sequential.informed_problem`, every robust sample adds
    its prior information), every J and trace F of the summary includes ``F_prior``, and
    the summary's ``lab_prior`` block says how much it brought
    (:func:`oed.design.sequential.lab_prior_summary`).

    Parameters
    ----------
    study : oed.app.config.StudyConfig
    exp : oed.experiment.setup.Experiment
        ``Experiment.from_study(study)``.
    theta : numpy.ndarray, shape (p,)
        The design's parameter vector; ``source`` says where it came from.
    study_path : the study file (named in the summary and the errors)
    solver : override of design.solver (a name of ``oed.design.qp.subproblem.QP_BACKENDS``)
    qcqp : override of design.qcqp_baseline (run the Ipopt QCQP too; T criterion, not robust)

    Returns
    -------
    DesignRun
    """
    at = exp.maps.at(theta)
    u_prbs = exp.baseline()
    check_start_information(at, u_prbs, study, study_path)
    problem, F_lab = design_problem(study, at, u_prbs, study_path)
    d = study.design
    robust = None
    starts = None
    if d.robust is not None:          # robust over the study's prior (oed.design.robust)
        res, problem, robust = _robust(study, exp, problem, theta, solver)
    else:
        starts = prbs_starts(problem, study.prbs, d.multistart)
        res = run_multistart(problem, successive_qp, SCPOptions.from_config(d, solver), starts)
    scaled = scaled_baseline(problem)
    lab_u, lab_summary = score_lab_baselines(problem, lab_signals(study), res.u, u_prbs)
    run = DesignRun(exp, at, problem, res, u_prbs, lab_u, lab_summary)
    run.summary = _summary(run, study, study_path, theta, source, scaled, robust)
    if F_lab is not None:
        run.summary["lab_prior"] = lab_prior_summary(study.lab_prior, theta, study.scaling,
                                                     at.fim(res.u), at.fim(u_prbs))
    run_qcqp = d.qcqp_baseline if qcqp is None else qcqp
    if run_qcqp and problem.criterion.name == "T" and d.robust is None:
        q = run_multistart(problem, solve_qcqp, QCQPOptions(), starts)   # the same starts
        run.summary["qcqp"] = _block(q, scaled)
    else:
        run.summary["qcqp"] = None
    run.history = pd.DataFrame(res.history, columns=HISTORY_COLUMNS)
    return run
