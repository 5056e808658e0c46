"""``oed sequential``: sequential redesign on the virtual subject, against repeating u* and
the PRBS, written to results/STUDY/sequential/.

* one noise realization (``replicates=1``): rounds.csv (one row per strategy and round:
  the joint estimate, its relative error, the criterion of the information collected at
  the truth), inputs.csv (every round's input), summary.json and sequential.png;
* a Monte-Carlo over noise seeds (``replicates > 1``, :mod:`oed.studies.sequential_mc`):
  replicates.csv (one row per replicate x strategy x round), inputs.csv (replicate
  0's inputs), summary.json (per round and strategy the mean and Student-t
  interval, the paired differences against sequential and the win counts) and
  sequential.png (mean and interval per strategy; the paired differences).

Each output set is committed atomically with a manifest (:mod:`oed.files.outputs`).
"""
from __future__ import annotations

import logging
import time

from oed.app.config import load_study
from oed.app.stages.common import output_dir
from oed.experiment.setup import Experiment
from oed.files.formats import write_csv, write_json
from oed.files.outputs import OutputSet, study_sources
from oed.report.sequential import monte_carlo_figure, sequential_figure
from oed.studies.sequential import (inputs_frame, rounds_frame, run_sequential,
                                    sequential_summary)
from oed.studies.sequential_mc import monte_carlo_summary, paired_differences, replicate_seeds, replicates_frame, run_replicates, summarize_replicates

__all__ = ["run_sequential_stage", "SEQUENTIAL_FILES", "MONTE_CARLO_FILES"]

log = logging.getLogger(__name__)

SEQUENTIAL_FILES = ("rounds.csv", "inputs.csv", "summary.json", "sequential.png")
#: The files of the Monte-Carlo (``replicates > 1``); none of them holds a wall time, so
#: they are the same bit for bit for any number of workers
MONTE_CARLO_FILES = ("replicates.csv", "inputs.csv", "summary.json", "sequential.png")
#: either set replaces the other in the same directory
_BOTH = tuple(dict.fromkeys(SEQUENTIAL_FILES + MONTE_CARLO_FILES))


def _monte_carlo_stage(study_path, study, outset, rounds, crit, seed, replicates, workers,
                       progress) -> dict:
    """``oed sequential --replicates R`` (R > 1): run, aggregate and write the output set."""
    seeds = replicate_seeds(seed, replicates)
    t0 = time.perf_counter()
    results = run_replicates(study, seeds, rounds, crit, workers, progress)
    log.info("sequential: %d replicates in %.1f s", replicates, time.perf_counter() - t0)
    df = replicates_frame(results, seeds, study.model.names)
    mc = summarize_replicates(df, rounds)
    summary = monte_carlo_summary(study, study_path, df, mc, rounds, crit, seed, seeds)
    with outset as s:
        write_csv(s.path("replicates.csv"), df)
        write_csv(s.path("inputs.csv"), inputs_frame(results[0], study.N, study.T))
        write_json(s.path("summary.json"), summary)
        monte_carlo_figure({**mc, "differences": paired_differences(df)}, crit,
                           s.path("sequential.png"))
    log.info("sequential: %d rounds x %d replicates -> %s", rounds, replicates, outset.final)
    return summary


def run_sequential_stage(study_path, rounds: int = 3, criterion=None, out_dir=None,
                         root="results", seed=None, replicates: int = 1,
                         workers: int | None = None, progress: bool = False) -> dict:
    """Sequential redesign on the study's virtual subject against repeating u* and the PRBS.

    Parameters
    ----------
    study_path : the study YAML
    rounds : designed rounds after the PRBS trial (>= 1); the budget is rounds + 1 trials
    criterion : override of the study's criterion (a name of
        ``oed.experiment.information.CRITERIA``)
    seed : the noise seed (default: the study's trials.seed); with ``replicates > 1`` the
        base of the replicates' seeds (:func:`oed.studies.sequential_mc.replicate_seed`)
    replicates : noise realizations of the whole loop, >= 1; 1 writes the single-run
        files (:data:`SEQUENTIAL_FILES`), more the Monte-Carlo's (:data:`MONTE_CARLO_FILES`)
    workers : processes for the replicates (default: $OED_WORKERS, else all cores)
    progress : a progress bar over the replicates (stderr)

    Returns
    -------
    dict : the summary.json written
    """
    replicates = int(replicates)
    if replicates < 1:
        raise ValueError(f"replicates must be >= 1, got {replicates}")
    study = load_study(study_path)
    out = output_dir(out_dir, study_path, root, "sequential")
    crit = criterion or study.design.criterion
    seed = study.trials.seed if seed is None else int(seed)
    outset = OutputSet(out, MONTE_CARLO_FILES if replicates > 1 else SEQUENTIAL_FILES,
                       "oed sequential", replaces=_BOTH, sources=study_sources(study)).reserve()
    if replicates > 1:
        return _monte_carlo_stage(study_path, study, outset, rounds, crit, seed, replicates,
                                  workers, progress)
    res = run_sequential(Experiment.from_study(study), study.theta_true, rounds, seed, crit)
    df = rounds_frame(res, study.model.names)
    summary = sequential_summary(study, study_path, df, rounds, crit, seed)
    with outset as s:
        write_csv(s.path("rounds.csv"), df)
        write_csv(s.path("inputs.csv"), inputs_frame(res, study.N, study.T))
        write_json(s.path("summary.json"), summary)
        sequential_figure(df, crit, s.path("sequential.png"))
    log.info("sequential: %d rounds -> %s", rounds, out)
    return summary
