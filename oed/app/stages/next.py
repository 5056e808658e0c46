"""``oed next``: the next input after the recorded trials, written to results/STUDY/next/:
input.csv (as the design stage writes it), the robot file and its sidecar, theta.json (the
joint fit) and summary.json."""
from __future__ import annotations

import numpy as np

from oed.app.config import load_study
from oed.app.export import write_robot_input
from oed.app.stages.common import assumed_motor, design_theta, output_dir, read_trials_csv
from oed.design.sequential import design_next, posterior_next
from oed.experiment.setup import Experiment
from oed.files.formats import DataError, write_input_csv, write_json
from oed.files.outputs import OutputSet, study_sources
from oed.identification.estimator import estimator_for

__all__ = ["run_next", "NEXT_FILES"]

NEXT_FILES = ("input.csv", "robot_input.csv", "robot_input.json", "theta.json", "summary.json")


def _summary(study, study_path, data_path, ids, criterion, res) -> dict:
    """summary.json of `oed next`: the criterion with the next input and with the PRBS
    (with the study's lab prior also ``lab_prior``: its information is in J_total)."""
    out = {"study": str(study_path), "data": str(data_path), "trials": len(ids),
           "criterion": criterion or study.design.criterion,
           "J_total": res.J, "J_total_prbs": res.J0,
           "trace_F_total": res.trace_F, "trace_F_total_prbs": res.trace_F0,
           "status": res.status, "iterations": res.iterations,
           "output_limits": res.outputs,
           "note": "J_total and trace_F_total: the criterion of the recorded trials' "
                   "information plus the next input's, at the joint estimate; _prbs: with "
                   "the PRBS as the next input"}
    if study.lab_prior is not None:
        out["lab_prior"] = {"included": True, "parameters": list(study.lab_prior.names),
                            "source": study.lab_prior.source,
                            "note": "J_total and trace_F_total include the lab prior's "
                                    "information F_prior (and the fit is MAP)"}
    return out


def _robust_settings(study) -> tuple:
    """(K, seed, safety (M, seed, level) or None) of a posterior-robust next design: the
    study's ``prior`` sizes and seeds (K 10, seed 0 and no cover without a drawn prior)."""
    prior = study.prior
    K = prior.samples if prior is not None and prior.samples else 10
    seed = int(prior.seed) if prior is not None and prior.kind == "draw" else 0
    sc = None if prior is None else prior.safety
    safety = None if sc is None or not sc.samples else (int(sc.samples), int(sc.seed),
                                                        float(sc.level))
    return K, seed, safety


def run_next(study_path, data_path, criterion=None, out_dir=None, theta_spec=None,
             root="results", robust=None) -> dict:
    """Fit the recorded trials jointly and write the next input, designed at the joint
    estimate with their information as a prior (F_total = F_prior + F(u)).

    ``robust`` ('expected' | 'worst_case' | None): design robustly over the fit's own
    posterior N(ln|theta_hat|, F_post^-1) instead (:func:`oed.design.sequential.posterior_next`:
    the study's ``prior.samples`` posterior samples and ``prior.safety`` cover, drawn from
    the posterior with the prior's seeds); summary.json's ``robust`` says over what.

    ``data_path``: a CSV in the format of ``oed fit`` (trial, t, the input, the measured
    outputs; :func:`oed.app.stages.read_trials_csv`).
    """
    study = load_study(study_path)
    out = output_dir(out_dir, study_path, root, "next")
    outset = OutputSet(out, NEXT_FILES, "oed next", sources=study_sources(study)).reserve()
    ids, U, Y = read_trials_csv(data_path, study.N, study.T, study.model)
    if not ids:
        raise DataError(f"{data_path}: no trial")
    theta0, source = design_theta(study, study_path, theta_spec, root)
    exp = Experiment.from_study(study, motor=assumed_motor(study, study_path, root)[0])
    exp.model.check_stable(theta0, source, "fits started there")
    fit = estimator_for(exp).fit(U, Y, theta0=theta0, multistarts=study.trials.multistarts, seed=0)
    if not np.all(np.isfinite(fit.theta)) or not exp.model.is_stable(fit.theta):
        raise DataError(f"{data_path}: the joint fit of the {len(ids)} trial(s) gives no stable "
                        "estimate; the next input cannot be designed there")
    robust_info = None
    if robust is None:
        u, res = design_next(exp, fit.theta, list(U), criterion)
    else:
        K, seed, safety = _robust_settings(study)
        rb = study.design.robust
        u, cres, robust_info = posterior_next(
            exp, fit.theta, list(U), robust, K, seed, safety, criterion,
            include_design_theta=rb is None or rb.include_design_theta)
        res = cres.result
    theta_json = {"theta": dict(zip(study.model.names, map(float, fit.theta))),
                  "source": f"joint fit of the {len(ids)} recorded trial(s)",
                  "estimator": study.estimator, "cost": float(fit.cost),
                  "converged": bool(fit.converged), "start": source, "data": str(data_path)}
    summary = _summary(study, study_path, data_path, ids, criterion, res)
    if robust_info is not None:
        summary["robust"] = robust_info
        summary["note"] += ("; robust: the design is robust over the fit's posterior "
                            "samples (J_total and trace_F_total: the robust objective and "
                            "the mean total F over them)")
    with outset as s:
        write_input_csv(s.path("input.csv"), u, study.T, study.model.input_name)
        write_json(s.path("theta.json"), theta_json)
        write_json(s.path("summary.json"), summary)
        write_robot_input(s.tmp, u, study, fit.theta, "joint fit of the recorded trials",
                          summary)
    return summary
