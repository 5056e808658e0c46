"""``oed population``: the population comparison of a study, written to results/STUDY/population/."""
from __future__ import annotations

import logging
import time
from dataclasses import replace

from oed.app.config import load_study
from oed.app.stages.common import output_dir
from oed.experiment.setup import Experiment
from oed.files.formats import write_csv, write_json
from oed.files.outputs import OutputSet, study_sources
from oed.parallel import default_workers, parse_workers
from oed.report.population import population_figures, population_readme
from oed.studies.population import (check_population_args, population_quantities,
                                    population_subjects,
                                    population_summary, population_tables, run_population,
                                    shared_designs)

__all__ = ["run_population_stage", "POPULATION_FILES"]

log = logging.getLogger(__name__)

#: The files of results/STUDY/population/
POPULATION_FILES = ("subjects.csv", "inputs.csv", "inputs_theta_hat.csv",
                    "inputs_prelim_robust.csv", "per_subject.csv", "trials.csv", "summary.json", "criterion.png", "errors.png", "README.md")


def run_population_stage(study_path, subjects: int = 50, trials: int = 4,
                         prelim_trials: int = 3, workers=None, seed=None, out_dir=None,
                         root="results", progress: bool = True, solver=None,
                         route_cover=None, design_iterations=None,
                         restart_iterations=None) -> dict:
    """The population comparison of a study; writes results/STUDY/population/.

    Parameters
    ----------
    study_path : the study YAML (with a drawn ``prior``)
    subjects : number of virtual subjects; trials : noisy trials per subject and input;
    prelim_trials : PRBS trials of each subject's prelim session
    route_cover : safety samples of the ``prelim_robust`` route's posterior cover (default:
        the study's ``prior.safety.samples``; 0: none)
    design_iterations : cap on every design run's iterations in the comparison (default:
        the study's ``design.max_iterations``)
    restart_iterations : cap on the iterations of the design runs that start from another
        design: the per-subject designs (from the shared ones) and the safety covers' later
        rounds (from the round before); default: as ``design_iterations``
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
    if design_iterations is not None:
        study = replace(study, design=replace(study.design,
                                              max_iterations=int(design_iterations)))
    workers = default_workers() if workers is None else parse_workers(workers)
    out = output_dir(out_dir, study_path, root, "population")
    outset = OutputSet(out, POPULATION_FILES, "oed population",
                       sources=study_sources(study)).reserve()
    exp = Experiment.from_study(study)
    if study.estimator == "nonlinear":
        exp.predictor()                    # compile (or load) once, before the workers
    thetas = population_subjects(study, subjects, seed)
    t_design = time.perf_counter()
    inputs, info = shared_designs(exp, solver, workers, restart_iterations)
    t_design = time.perf_counter() - t_design
    res = run_population(study, thetas, inputs, seed, trials, prelim_trials, workers,
                         progress, solver, route_cover, restart_iterations,
                         population_quantities(study, subjects, seed))
    tables, summ = population_tables(study, exp, thetas, inputs, res)
    wall = time.perf_counter() - t0
    command = (f"oed population {study_path} --subjects {subjects} --trials {trials} "
               f"--prelim-trials {prelim_trials} --workers {workers}"
               + ("" if route_cover is None else f" --route-cover {route_cover}")
               + ("" if design_iterations is None else
                  f" --design-iterations {design_iterations}")
               + ("" if restart_iterations is None else
                  f" --restart-iterations {restart_iterations}"))
    settings = {"subjects": subjects, "trials": trials, "prelim_trials": prelim_trials,
                "seed": seed, "workers": workers, "wall_seconds": wall,
                "shared_design_seconds": t_design, "command": command,
                "route_cover": route_cover,
                "design_iterations": int(study.design.max_iterations),
                "restart_iterations": int(study.design.max_iterations
                                          if restart_iterations is None else restart_iterations)}
    summary = population_summary(study, study_path, settings, info, summ, tables["subjects"])
    names = study.model.names
    with outset as s:
        for name, frame in tables.items():
            write_csv(s.path(f"{name}.csv"), frame)
        write_json(s.path("summary.json"), summary)
        population_figures(tables["per_subject"], names, summ, s.path("criterion.png"),
                           s.path("errors.png"))
        s.path("README.md").write_text(population_readme(summary, names, command), encoding="utf-8")
    log.info("population: %d subjects x %d designs x %d trials in %.0f s -> %s", subjects,
             len(summ["designs"]), trials, wall, out)
    return summary
