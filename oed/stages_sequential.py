"""Stages of sequential redesign: ``oed sequential`` (virtual subject) and ``oed next`` (lab).

* :func:`run_sequential_stage` -- results/STUDY/sequential/: rounds.csv (one row per
  strategy and round: the joint estimate, its relative error, the criterion of
  the information collected at the truth), inputs.csv (every round's input),
  summary.json and sequential.png;
* :func:`run_next` -- results/STUDY/next/: the next input after the recorded
  trials (input.csv as the design stage writes it, the robot file and its
  sidecar), theta.json (the joint fit) and summary.json.

Each output set is committed atomically with a manifest (:mod:`oed.outputs`).
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from .config import load_study
from .experiment import Experiment
from .export import write_robot_input
from .io import DataError, write_csv, write_input_csv, write_json
from .outputs import OutputSet, check_output_dir
from .sequential import STRATEGIES, design_next, run_sequential
from .stages import design_theta, read_trials_csv, results_dir

__all__ = ["run_sequential_stage", "run_next", "SEQUENTIAL_FILES", "NEXT_FILES"]

log = logging.getLogger(__name__)

SEQUENTIAL_FILES = ("rounds.csv", "inputs.csv", "summary.json", "sequential.png")
NEXT_FILES = ("input.csv", "robot_input.csv", "robot_input.json", "theta.json", "summary.json")


def _figure(df: pd.DataFrame, criterion: str, path) -> None:
    """Per round: RMS relative parameter error and the criterion at the truth, per strategy."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 3.6))
    ax1, ax2 = fig.subplots(1, 2)
    for s, g in df.groupby("strategy", sort=False):
        ax1.plot(g["trials"], 100 * g["rms_rel_error"], marker="o", label=s)
        ax2.plot(g["trials"], g["criterion_at_truth"], marker="o", label=s)
    ax1.set(xlabel="trials so far", ylabel="RMS relative error of theta_hat (%)",
            title="joint estimate vs the truth")
    ax2.set(xlabel="trials so far", ylabel=f"criterion {criterion} (lower is better)",
            title="information collected (at the truth)")
    ax1.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def run_sequential_stage(study_path, rounds: int = 3, criterion=None, out_dir=None,
                         root="results", seed=None) -> dict:
    """Sequential redesign on the study's virtual subject against repeating u* and the PRBS.

    Parameters
    ----------
    study_path : the study YAML
    rounds : designed rounds after the PRBS trial (>= 1); the budget is rounds + 1 trials
    criterion : override of the study's criterion (T, D, A, E)
    seed : the noise seed (default: the study's trials.seed)
    """
    study = load_study(study_path)
    out = Path(out_dir) if out_dir else results_dir(study_path, root) / "sequential"
    check_output_dir(out, SEQUENTIAL_FILES, "oed sequential")
    exp = Experiment.from_study(study)
    theta_true = study.theta_true
    crit = criterion or study.design.criterion
    seed = study.trials.seed if seed is None else int(seed)
    res = run_sequential(exp, theta_true, rounds, seed, crit)
    names = study.model.names
    df = pd.DataFrame([r.row(names) for r in res])
    inputs = pd.DataFrame({"t": np.arange(study.N) * study.T,
                           **{f"{r.strategy}_{r.round}": r.u for r in res
                              if r.round > 0 or r.strategy == STRATEGIES[0]}})
    last = df[df["round"] == rounds].set_index("strategy")
    summary = {
        "study": str(study_path), "rounds": rounds, "trials": rounds + 1, "criterion": crit,
        "estimator": study.estimator, "seed": seed,
        "truth": study.trials.truth.describe(names),
        "final": {s: {"rms_rel_error": float(last.loc[s, "rms_rel_error"]),
                      "criterion_at_truth": float(last.loc[s, "criterion_at_truth"])}
                  for s in last.index},
        "per_round": {s: {"rms_rel_error": g["rms_rel_error"].tolist(),
                          "criterion_at_truth": g["criterion_at_truth"].tolist()}
                      for s, g in df.groupby("strategy", sort=False)},
        "hit_stops": {s: int(g["hit_stops"].sum()) for s, g in df.groupby("strategy")},
        "note": "one noise realization per round (the same seeds under every strategy); "
                "the criterion is the study's (or --criterion) of the summed Fisher "
                "information of the trials so far, at the truth",
    }
    with OutputSet(out, SEQUENTIAL_FILES, "oed sequential") as s:
        write_csv(s.path("rounds.csv"), df)
        write_csv(s.path("inputs.csv"), inputs)
        write_json(s.path("summary.json"), summary)
        _figure(df, crit, s.path("sequential.png"))
    log.info("sequential: %d rounds -> %s", rounds, out)
    return summary


def run_next(study_path, data_path, criterion=None, out_dir=None, theta_spec=None,
             root="results") -> dict:
    """Fit the recorded trials jointly and write the next input, designed at the joint
    estimate with their information as a prior (F_total = F_prior + F(u)).

    ``data_path``: a CSV in the format of ``oed fit`` (trial, t, the input, the measured
    outputs; :func:`oed.stages.read_trials_csv`).
    """
    study = load_study(study_path)
    out = Path(out_dir) if out_dir else results_dir(study_path, root) / "next"
    check_output_dir(out, NEXT_FILES, "oed next")
    ids, U, Y = read_trials_csv(data_path, study.N, study.T, study.model)
    if not ids:
        raise DataError(f"{data_path}: no trial")
    theta0, source = design_theta(study, study_path, theta_spec, root)
    exp = Experiment.from_study(study)
    exp.model.check_stable(theta0, source, "fits started there")
    fit = exp.estimator().fit(U, Y, theta0=theta0, multistarts=study.trials.multistarts, seed=0)
    if not np.all(np.isfinite(fit.theta)) or not exp.model.is_stable(fit.theta):
        raise DataError(f"{data_path}: the joint fit of the {len(ids)} trial(s) gives no stable "
                        "estimate; the next input cannot be designed there")
    u, res = design_next(exp, fit.theta, list(U), criterion)
    names = study.model.names
    theta_json = {"theta": dict(zip(names, map(float, fit.theta))),
                  "source": f"joint fit of the {len(ids)} recorded trial(s)",
                  "estimator": study.estimator, "cost": float(fit.cost),
                  "converged": bool(fit.converged), "start": source, "data": str(data_path)}
    summary = {"study": str(study_path), "data": str(data_path), "trials": len(ids),
               "criterion": criterion or study.design.criterion,
               "J_total": res.J, "J_total_prbs": res.J0,
               "trace_F_total": res.trace_F, "trace_F_total_prbs": res.trace_F0,
               "status": res.status, "iterations": res.iterations,
               "output_limits": res.outputs,
               "note": "J_total and trace_F_total: the criterion of the recorded trials' "
                       "information plus the next input's, at the joint estimate; _prbs: with "
                       "the PRBS as the next input"}
    with OutputSet(out, NEXT_FILES, "oed next") as s:
        write_input_csv(s.path("input.csv"), u, study.T, study.model.input_name)
        write_json(s.path("theta.json"), theta_json)
        write_json(s.path("summary.json"), summary)
        write_robot_input(s.tmp, u, study, fit.theta, "joint fit of the recorded trials",
                          summary)
    return summary
