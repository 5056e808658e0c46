"""``oed population``: the population comparison of a study, written to results/STUDY/population/."""
from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd

from oed.app.config import load_study
from oed.app.stages import results_dir
from oed.experiment.setup import Experiment
from oed.files.formats import write_csv, write_json
from oed.files.outputs import OutputSet, check_output_dir, study_sources
from oed.parallel import default_workers, parse_workers
from oed.report.population import population_figures, population_readme
from oed.studies.population import (DESIGNS, check_population_args, coverage, population_subjects,
                                    run_population, shared_designs, slowest_pole, summarize)

__all__ = ["run_population_stage", "POPULATION_FILES"]

log = logging.getLogger(__name__)

#: The files of results/STUDY/population/
POPULATION_FILES = ("subjects.csv", "inputs.csv", "inputs_theta_hat.csv", "per_subject.csv",
                    "trials.csv", "summary.json", "criterion.png", "errors.png", "README.md")


def run_population_stage(study_path, subjects: int = 50, trials: int = 4,
                         prelim_trials: int = 3, workers=None, seed=None, out_dir=None,
                         root="results", progress: bool = True, solver=None) -> dict:
    """The population comparison of a study; writes results/STUDY/population/.

    Parameters
    ----------
    study_path : the study YAML (with a drawn ``prior``)
    subjects : number of virtual subjects; trials : noisy trials per subject and input;
    prelim_trials : PRBS trials of each subject's prelim session
    workers : processes (default $OED_WORKERS, else all cores)
    seed : the population's seed (default: ``trials.seed``; must differ from ``prior.seed``)
    out_dir : default results/STUDY/population

    Returns
    -------
    dict : the summary written to summary.json
    """
    t0 = time.perf_counter()
    study = load_study(study_path)
    seed = check_population_args(study, subjects, trials, prelim_trials, seed)
    workers = default_workers() if workers is None else parse_workers(workers)
    out = Path(out_dir) if out_dir else results_dir(study_path, root) / "population"
    check_output_dir(out, POPULATION_FILES, "oed population")
    names = study.model.names
    exp = Experiment.from_study(study)
    if study.estimator == "nonlinear":
        exp.predictor()                    # compile (or load) once, before the workers
    thetas = population_subjects(study, subjects, seed)
    t_design = time.perf_counter()
    inputs, info = shared_designs(exp, solver, workers)
    t_design = time.perf_counter() - t_design
    res = run_population(study, thetas, inputs, seed, trials, prelim_trials, workers,
                         progress, solver)
    sub = pd.DataFrame([r["subject"] for r in res])
    per = pd.DataFrame([row for r in res for row in r["rows"]])
    fits = pd.DataFrame([row for r in res for row in r["trials"]])
    times = np.arange(study.N) * study.T
    inp = pd.DataFrame({"t": times, **{d: inputs[d] for d in DESIGNS if d in inputs}})
    inp_hat = pd.DataFrame({"t": times, **{f"subject_{r['subject']['subject']}":
                                           r["u_theta_hat"] for r in res}})
    summ = summarize(per, names, study.design.criterion)
    sub["slowest_pole"] = [slowest_pole(exp.model, th) for th in thetas]
    summ["coverage"] = coverage(exp, thetas, {
        d: per.loc[per["design"] == d].sort_values("subject")["clean_past_stops"].to_numpy()
        for d in ("robust_expected", "robust_worst_case")})
    wall = time.perf_counter() - t0
    command = (f"oed population {study_path} --subjects {subjects} --trials {trials} "
               f"--prelim-trials {prelim_trials} --workers {workers}")
    summary = {
        "study": str(study_path),
        "settings": {"study": str(study_path), "subjects": subjects, "trials": trials,
                     "prelim_trials": prelim_trials, "seed": seed,
                     "cv": sorted(set(map(float, study.prior.cv))),
                     "prior_seed": study.prior.seed, "prior_samples": study.prior.samples,
                     "criterion": study.design.criterion, "estimator": study.estimator,
                     "motor_noise": study.trials.motor_noise, "workers": workers,
                     "fit_start": "the subject's theta_hat (its prelim joint fit)",
                     "wall_seconds": wall, "shared_design_seconds": t_design,
                     "command": command},
        "designs_info": info,
        **summ,
        "theta_hat_unusable": int((~sub["theta_hat_used"]).sum()),
        "note": "criterion and trace F: the linear maps' Fisher information at each subject's "
                "true theta (noise-free); relmse: mean over the subject's trials of "
                "(estimate / truth - 1)^2; past stops: the noise-free nonlinear simulation "
                "of the subject (clean) and the noisy trials (hit_stops)",
    }
    with OutputSet(out, POPULATION_FILES, "oed population", sources=study_sources(study)) as s:
        write_csv(s.path("subjects.csv"), sub)
        write_csv(s.path("inputs.csv"), inp)
        write_csv(s.path("inputs_theta_hat.csv"), inp_hat)
        write_csv(s.path("per_subject.csv"), per)
        write_csv(s.path("trials.csv"), fits)
        write_json(s.path("summary.json"), summary)
        population_figures(per, names, summ, s.path("criterion.png"), s.path("errors.png"))
        s.path("README.md").write_text(population_readme(summary, names, command), encoding="utf-8")
    log.info("population: %d subjects x %d designs x %d trials in %.0f s -> %s", subjects,
             len(DESIGNS), trials, wall, out)
    return summary
