"""``oed prelim``: preliminary PRBS trials on the virtual subject, and theta_hat."""
from __future__ import annotations

import logging

import numpy as np

from oed.app.config import load_study
from oed.app.stages.common import (PRELIM_FILES, estimates_frame, output_dir, theta_json,
                                   trials_frame)
from oed.experiment.setup import Experiment
from oed.files.formats import DataError, write_csv, write_json
from oed.files.outputs import OutputSet, study_sources
from oed.identification.estimator import estimator_for
from oed.identification.pem import motor_noise_ml
from oed.identification.trials import TrialTask, run_trials, trial_seed

__all__ = ["run_prelim", "check_subject"]

log = logging.getLogger(__name__)


def check_subject(exp, study, study_path) -> None:
    """The study's virtual subject (trials.truth) must be stable: it would fall."""
    exp.model.check_stable(study.theta_true, "nominal" if study.trials.truth.kind == "nominal"
                           else f"{study_path}: field 'trials.truth'",
                           "the virtual subject (it would fall)")


def _mean_fit(res, study, study_path):
    """theta_hat = the mean of the converged fits, and the estimates frame."""
    est = estimates_frame(res, study.model).drop(columns=["input", "set"])
    ok = est[est["converged"]]
    if ok.empty:
        raise DataError(f"{study_path}: none of the {len(est)} preliminary fits converged "
                        "(field 'trials.prelim_trials'); theta_hat cannot be formed")
    return ok[list(study.model.names)].to_numpy().mean(axis=0), est


def _motor_pass(exp, study, est_frame, U, Y, after: str):
    """The motor noise of the preliminary trials by maximum likelihood, each converged
    trial's residuals at its own fit (at the mean of the fits they would carry the mean's
    error as noise)."""
    ok = est_frame["converged"].to_numpy(dtype=bool)
    thetas = est_frame[list(study.model.names)].to_numpy(dtype=float)[ok]
    est = estimator_for(exp, "nonlinear")
    m = motor_noise_ml(est, thetas, U[ok], Y[ok], study.motor.time_constant)
    log.info("prelim: motor noise after the %s fits: %.4g %s^2/Hz (95 %% interval %.4g-%.4g; "
             "per sample %.4g)", after, m.psd, study.model.motor_noise_unit or "", *m.ci,
             m.per_sample_std)
    return {"after": after, "psd": m.psd, "ci95": list(m.ci)}, m


def run_prelim(study_path, out_dir=None, workers=None, progress=True, root="results",
               scheduler=None) -> dict:
    """10 (prelim_trials) PRBS trials on the virtual subject, one fit each; theta_hat = mean.

    With the pem estimator the trials are fitted twice: by output error (no noise model
    yet), then -- after the motor noise's maximum-likelihood estimate from each trial's
    residuals at its own fit -- by pem, started at the mean of the first fits;
    theta_hat.json then also holds ``motor_noise`` (the estimate at the pem fits, its 95 %
    interval, the first pass's, and the subject's true density for comparison).

    Writes prelim/trials.csv, prelim/estimates.csv, prelim/theta_hat.json.
    """
    study = load_study(study_path)
    names = study.model.names
    out = output_dir(out_dir, study_path, root, "prelim")
    outset = OutputSet(out, PRELIM_FILES, "oed prelim", sources=study_sources(study)).reserve()
    exp = Experiment.from_study(study)
    u = exp.baseline()
    theta_true = study.theta_true          # the virtual subject (trials.truth)
    check_subject(exp, study, study_path)
    tr = study.trials
    tasks = [TrialTask("prbs", "prelim", i, trial_seed(tr.seed, "prelim", "prbs", "prelim", i))
             for i in range(tr.prelim_trials)]
    run = dict(workers=workers, keep_data=True, progress=progress, desc="prelim",
               scheduler=scheduler)
    # the fits start at the model's nominal (a lab's literature prior), never at the truth
    first = "nonlinear" if study.estimator == "pem" else study.estimator
    res = run_trials(study, tasks, {"prbs": u}, theta_true, study.model.nominal,
                     tr.multistarts, estimators=(first,), **run)
    theta_hat, est = _mean_fit(res, study, study_path)
    extra = {}
    if study.estimator == "pem":
        # the lab knows neither theta nor the motor noise: the output-error fits give theta,
        # the innovations' likelihood at them the motor noise, and the pem fits (their noise
        # model at that theta and motor noise) the final theta_hat; its motor noise last
        Y = np.stack([r["y"] for r in res])
        U = np.tile(u, (len(res), 1))
        pem_theta, motor = _motor_pass(exp, study, est, U, Y, "output-error")
        res = run_trials(study, tasks, {"prbs": u}, theta_true, theta_hat, tr.multistarts,
                         estimators=("pem",), motor=motor.motor, **run)
        theta_hat, est = _mean_fit(res, study, study_path)
        _, motor = _motor_pass(exp, study, est, U, Y, "pem")
        unit = study.model.motor_noise_unit or ""
        extra["motor_noise"] = {**motor.to_dict(unit), "truth": study.motor.psd,
                                "relative_error": motor.psd / study.motor.psd - 1.0,
                                "first_pass": pem_theta}
    data = trials_frame([u] * len(res), [r["y"] for r in res], study.T, study.model)
    ok = est[est["converged"]]
    summary = theta_json(theta_hat, names, source="mean of the converged preliminary fits",
                         estimator=study.estimator,
                         n_trials=len(est), n_converged=int(len(ok)),
                         theta_true=dict(zip(names, map(float, theta_true))),
                         truth=study.trials.truth.describe(names), **extra)
    with outset as s:
        write_csv(s.path("trials.csv"), data)
        write_csv(s.path("estimates.csv"), est)
        write_json(s.path("theta_hat.json"), summary)
    log.info("prelim: %d/%d fits converged -> %s", len(ok), len(est), out / "theta_hat.json")
    return summary
