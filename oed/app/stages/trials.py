"""``oed trials``: simulated trials of the PRBS, of u* and of the labs' baselines, each fitted."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from oed.app.config import load_study
from oed.app.stages.common import (TRIALS_FILES, assumed_motor, design_theta, estimates_frame,
                                   results_dir, stage_inputs)
from oed.app.stages.prelim import check_subject
from oed.experiment.setup import Experiment
from oed.files.formats import write_csv, write_json
from oed.files.outputs import OutputSet, study_sources
from oed.identification.trials import TrialTask, run_trials, trial_seed

__all__ = ["run_trials_stage", "fit_times"]

log = logging.getLogger(__name__)


def fit_times(results, study) -> dict:
    """fits.json: per estimator its fits, converged, median / mean / max wall time per fit (s)."""
    out = {}
    for k in study.estimators:
        rows = [row for r in results for row in r["rows"] if row["estimator"] == k]
        if not rows:
            continue
        t = np.array([row["seconds"] for row in rows])
        out[k] = {"fits": len(rows), "converged": int(sum(row["converged"] for row in rows)),
                  "median_seconds": float(np.median(t)), "mean_seconds": float(t.mean()),
                  "max_seconds": float(t.max()), "multistarts": study.trials.multistarts}
    return {"estimators": out, "note": "wall time per fit (all starts) in the worker "
            "processes, on this machine"}


def run_trials_stage(study_path, out_dir=None, workers=None, progress=True,
                     root="results", scheduler=None) -> pd.DataFrame:
    """Simulated trials of the PRBS, of u* and of the study's lab baselines (paper set and
    Monte-Carlo set), each fitted; ``scheduler``: see :func:`oed.identification.trials.run_trials`.

    Fits start from prelim/theta_hat.json (or nominal without it); the subject is
    theta_true = the study's ``trials.truth``. Writes trials/estimates.csv.
    """
    study = load_study(study_path)
    root = results_dir(study_path, root)
    out = Path(out_dir) if out_dir else root / "trials"
    outset = OutputSet(out, TRIALS_FILES, "oed trials", sources=study_sources(study)).reserve()
    motor, motor_source = assumed_motor(study, study_path, root.parent)
    exp = Experiment.from_study(study, motor=motor)
    theta0, source = design_theta(study, study_path, None, root.parent)
    theta_true = study.theta_true
    check_subject(exp, study, study_path)
    exp.model.check_stable(theta0, source, "fits started there")
    inputs = stage_inputs(exp, study, study_path, root)
    tr = study.trials
    tasks = [TrialTask(k, s, i, trial_seed(tr.seed, "trials", k, s, i))
             for s, n in (("paper", tr.paper_trials), ("montecarlo", tr.monte_carlo))
             for k in inputs for i in range(n)]
    res = run_trials(study, tasks, inputs, theta_true, theta0, tr.multistarts,
                     workers, progress=progress, desc="trials", scheduler=scheduler,
                     estimators=study.estimators, motor=motor)
    est = estimates_frame(res, study.model)
    fits = fit_times(res, study)
    if motor is not None:
        fits["motor_noise_assumed"] = {"psd": motor.psd, "time_constant": motor.time_constant,
                                       "source": motor_source}
    for k, v in fits["estimators"].items():
        log.info("trials: %s estimator: %d fits, %d converged, %.3f s per fit (median; "
                 "max %.3f s)", k, v["fits"], v["converged"], v["median_seconds"],
                 v["max_seconds"])
    with outset as s:
        write_csv(s.path("estimates.csv"), est)
        write_json(s.path("fits.json"), fits)
    log.info("trials: %d fits (%d converged), fits started at %s -> %s", len(est),
             int(est["converged"].sum()), source, out / "estimates.csv")
    return est
