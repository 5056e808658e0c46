"""``oed prelim``: preliminary PRBS trials on the virtual subject, and theta_hat."""
from __future__ import annotations

import logging

from oed.app.config import load_study
from oed.app.stages.common import (PRELIM_FILES, estimates_frame, output_dir, theta_json,
                                   trials_frame)
from oed.experiment.setup import Experiment
from oed.files.formats import DataError, write_csv, write_json
from oed.files.outputs import OutputSet, study_sources
from oed.identification.trials import TrialTask, run_trials, trial_seed

__all__ = ["run_prelim", "check_subject"]

log = logging.getLogger(__name__)


def check_subject(exp, study, study_path) -> None:
    """The study's virtual subject (trials.truth) must be stable: it would fall."""
    exp.model.check_stable(study.theta_true, "nominal" if study.trials.truth.kind == "nominal"
                           else f"{study_path}: field 'trials.truth'",
                           "the virtual subject (it would fall)")


def run_prelim(study_path, out_dir=None, workers=None, progress=True, root="results",
               scheduler=None) -> dict:
    """10 (prelim_trials) PRBS trials on the virtual subject, one fit each; theta_hat = mean.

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
    # the fits start at the model's nominal (a lab's literature prior), never at the truth
    res = run_trials(study, tasks, {"prbs": u}, theta_true, study.model.nominal,
                     tr.multistarts, workers, keep_data=True, progress=progress, desc="prelim",
                     scheduler=scheduler, estimators=(study.estimator,))
    est = estimates_frame(res, study.model).drop(columns=["input", "set"])
    ok = est[est["converged"]]
    if ok.empty:
        raise DataError(f"{study_path}: none of the {len(est)} preliminary fits converged "
                        "(field 'trials.prelim_trials'); theta_hat cannot be formed")
    theta_hat = ok[names].to_numpy().mean(axis=0)
    data = trials_frame([u] * len(res), [r["y"] for r in res], study.T, study.model)
    summary = theta_json(theta_hat, names, source="mean of the converged preliminary fits",
                         estimator=study.estimator,
                         n_trials=len(est), n_converged=int(len(ok)),
                         theta_true=dict(zip(names, map(float, theta_true))),
                         truth=study.trials.truth.describe(names))
    with outset as s:
        write_csv(s.path("trials.csv"), data)
        write_csv(s.path("estimates.csv"), est)
        write_json(s.path("theta_hat.json"), summary)
    log.info("prelim: %d/%d fits converged -> %s", len(ok), len(est), out / "theta_hat.json")
    return summary
