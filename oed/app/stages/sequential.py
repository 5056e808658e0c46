"""Stages of sequential redesign: ``oed sequential`` (virtual subject) and ``oed next`` (lab).

* :func:`run_sequential_stage` -- results/STUDY/sequential/: one noise realization
  (``replicates=1``): rounds.csv (one row per strategy and round: the joint
  estimate, its relative error, the criterion of the information collected at
  the truth), inputs.csv (every round's input), summary.json and sequential.png;
  a Monte-Carlo over noise seeds (``replicates > 1``, :mod:`oed.studies.sequential_mc`):
  replicates.csv (one row per replicate x strategy x round), inputs.csv (replicate
  0's inputs), summary.json (per round and strategy the mean and Student-t
  interval, the paired differences against sequential and the win counts) and
  sequential.png (mean and interval per strategy; the paired differences);
* :func:`run_next` -- results/STUDY/next/: the next input after the recorded
  trials (input.csv as the design stage writes it, the robot file and its
  sidecar), theta.json (the joint fit) and summary.json.

Each output set is committed atomically with a manifest (:mod:`oed.files.outputs`).
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from oed.identification.estimator import estimator_for
from oed.app.config import load_study
from oed.experiment.setup import Experiment
from oed.app.export import write_robot_input
from oed.files.formats import DataError, write_csv, write_input_csv, write_json
from oed.files.outputs import OutputSet, check_output_dir, study_sources
from oed.design.sequential import design_next
from oed.studies.sequential import STRATEGIES, run_sequential
from oed.app.stages import design_theta, read_trials_csv, results_dir

__all__ = ["run_sequential_stage", "run_next", "SEQUENTIAL_FILES", "MONTE_CARLO_FILES",
           "NEXT_FILES"]

log = logging.getLogger(__name__)

SEQUENTIAL_FILES = ("rounds.csv", "inputs.csv", "summary.json", "sequential.png")
#: The files of the Monte-Carlo (``replicates > 1``); none of them holds a wall time, so
#: they are the same bit for bit for any number of workers
MONTE_CARLO_FILES = ("replicates.csv", "inputs.csv", "summary.json", "sequential.png")
#: either set replaces the other in the same directory
_BOTH = tuple(dict.fromkeys(SEQUENTIAL_FILES + MONTE_CARLO_FILES))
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


def _inputs_frame(study, res) -> pd.DataFrame:
    """inputs.csv: t (s) and every round's input (Nm), the PRBS of round 0 once."""
    return pd.DataFrame({"t": np.arange(study.N) * study.T,
                         **{f"{r.strategy}_{r.round}": r.u for r in res
                            if r.round > 0 or r.strategy == STRATEGIES[0]}})


_LABELS = {"criterion_at_truth": "criterion {crit} at the truth (lower is better)",
           "rms_rel_error": "RMS relative error of theta_hat (%)"}


def _mc_figure(mc: dict, criterion: str, path) -> None:
    """The Monte-Carlo at a glance: per round, each strategy's mean with its interval
    (left) and the paired differences sequential - repeat / - PRBS (middle, right), with
    the replicates as dots and the win counts; top the criterion, bottom the error."""
    from matplotlib.figure import Figure

    from oed.studies.sequential_mc import METRICS, PAIRS

    n, conf = mc["replicates"], mc["confidence"]
    trials = np.asarray(mc["trials"])
    pct = {"criterion_at_truth": 1.0, "rms_rel_error": 100.0}
    fig = Figure(figsize=(13, 7.2))
    axes = fig.subplots(2, 1 + len(PAIRS))
    for row, m in zip(axes, METRICS):
        k = pct[m]
        ax = row[0]
        for s, st in mc["per_strategy"].items():
            mean = k * np.asarray(st[m]["mean"], dtype=float)
            lo = np.array([np.nan if v is None else k * v for v in st[m]["low"]])
            hi = np.array([np.nan if v is None else k * v for v in st[m]["high"]])
            line, = ax.plot(trials, mean, marker="o", label=s)
            ax.fill_between(trials, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
        ax.set(xlabel="trials so far", ylabel=_LABELS[m].format(crit=criterion),
               title=f"mean and {100 * conf:.0f} % interval, {n} replicates")
        ax.set_xticks(trials)
        if m == METRICS[0]:
            ax.legend()
        for ax, (a, b) in zip(row[1:], PAIRS):
            d = mc["paired"][f"{a}-{b}"][m]
            dots = mc["differences"][f"{a}-{b}"][m]        # (rounds, n)
            tt = trials[1:]
            for j, t in enumerate(tt):           # the replicates, left of their mean
                x = t - 0.08 - np.linspace(0.0, 0.22, n)
                ax.plot(x, k * np.asarray(dots[j]), ".", color="0.55", ms=4,
                        label="replicates" if j == 0 else None)
            mean = k * np.asarray(d["mean"], dtype=float)
            err = None
            if d["low"][0] is not None:
                err = np.vstack([mean - k * np.asarray(d["low"]), k * np.asarray(d["high"]) - mean])
            ax.errorbar(tt + 0.06, mean, yerr=err, fmt="o", color="C3", capsize=4, lw=2,
                        label=f"mean, {100 * conf:.0f} % interval")
            ax.axhline(0, color="k", lw=0.8)
            for t, w in zip(tt, d["wins"]):      # the win counts along the top
                ax.text(t, 0.97, f"wins {w}/{n}", transform=ax.get_xaxis_transform(),
                        ha="center", va="top", fontsize=8, color="C3")
            unit = " (% points)" if m == "rms_rel_error" else ""
            ax.set(xlabel="trials so far", ylabel=f"{a} - {b}{unit}; < 0: {a} better",
                   title=f"paired: {a} - {b}")
            ax.set_xticks(tt)
            ax.set_xlim(tt[0] - 0.45, tt[-1] + 0.6)
            lo_, hi_ = ax.get_ylim()
            ax.set_ylim(lo_, hi_ + 0.12 * (hi_ - lo_))          # room for the win counts
            if m == METRICS[0] and b == PAIRS[0][1]:
                ax.legend(loc="lower left", fontsize=8)
    fig.suptitle(f"sequential redesign vs repeating u* vs the PRBS: {n} noise replicates, "
                 f"paired (the same seeds per round); criterion {criterion} at the truth (top), "
                 "RMS relative error (bottom)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _monte_carlo_stage(study_path, study, out, rounds, crit, seed, replicates, workers,
                       progress) -> dict:
    """``oed sequential --replicates R`` (R > 1): run, aggregate and write the output set."""
    import time

    from oed.studies.sequential_mc import (PAIRS, replicate_seeds, replicates_frame, run_replicates,
                                summarize_replicates)

    seeds = replicate_seeds(seed, replicates)
    t0 = time.perf_counter()
    results = run_replicates(study, seeds, rounds, crit, workers, progress)
    log.info("sequential: %d replicates in %.1f s", replicates, time.perf_counter() - t0)
    names = study.model.names
    df = replicates_frame(results, seeds, names)
    mc = summarize_replicates(df, rounds)
    # the paired differences themselves, per round (rounds, replicates), for the figure
    diffs = {}
    for a, b in PAIRS:
        diffs[f"{a}-{b}"] = {}
        for m in ("criterion_at_truth", "rms_rel_error"):
            va = df[df["strategy"] == a].pivot(index="round", columns="replicate", values=m)
            vb = df[df["strategy"] == b].pivot(index="round", columns="replicate", values=m)
            diffs[f"{a}-{b}"][m] = (va - vb).loc[1:].to_numpy().tolist()
    last = df[df["round"] == rounds]
    stops = mc["trials_past_stops"]
    summary = {
        "study": str(study_path), "rounds": rounds, "trials": rounds + 1, "criterion": crit,
        "estimator": study.estimator, "seed": seed, "replicates": replicates,
        "replicate_seeds": seeds,
        "truth": study.trials.truth.describe(names),
        "final": {s: {"rms_rel_error": float(g["rms_rel_error"].mean()),
                      "criterion_at_truth": float(g["criterion_at_truth"].mean())}
                  for s, g in last.groupby("strategy", sort=False)},
        "final_paired": {p: {m: {k: v[-1] for k, v in d[m].items()} for m in d}
                         for p, d in mc["paired"].items()},
        "hit_stops": {s: stops[s]["trials"] for s in stops},
        "monte_carlo": mc,
        "note": f"{replicates} replicates of the whole loop, each with its own noise seed "
                "(replicate_seeds; replicate 0 is the single-realization run), shared by the "
                "three strategies round by round (paired); final: the means after the last "
                "trial; final_paired and monte_carlo.paired: the paired differences "
                "sequential - other (< 0: sequential better), mean with the Student-t "
                f"{100 * mc['confidence']:.0f} % interval, wins = replicates with sequential "
                "better; per_strategy lists run over the rounds 0..rounds (trials 1..rounds+1),"
                " paired ones over the rounds 1..rounds; hit_stops and trials_past_stops: "
                "trials of the rounds >= 1 past the stops (of all replicates); the criterion "
                "is the study's (or --criterion) of the summed Fisher information of the "
                "trials so far, at the truth",
    }
    with OutputSet(out, MONTE_CARLO_FILES, "oed sequential", replaces=_BOTH, sources=study_sources(study)) as s:
        write_csv(s.path("replicates.csv"), df)
        write_csv(s.path("inputs.csv"), _inputs_frame(study, results[0]))
        write_json(s.path("summary.json"), summary)
        _mc_figure({**mc, "differences": diffs}, crit, s.path("sequential.png"))
    log.info("sequential: %d rounds x %d replicates -> %s", rounds, replicates, out)
    return summary


def run_sequential_stage(study_path, rounds: int = 3, criterion=None, out_dir=None,
                         root="results", seed=None, replicates: int = 1,
                         workers: int | None = None, progress: bool = False) -> dict:
    """Sequential redesign on the study's virtual subject against repeating u* and the PRBS.

    Parameters
    ----------
    study_path : the study YAML
    rounds : designed rounds after the PRBS trial (>= 1); the budget is rounds + 1 trials
    criterion : override of the study's criterion (T, D, A, E)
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
    out = Path(out_dir) if out_dir else results_dir(study_path, root) / "sequential"
    crit = criterion or study.design.criterion
    seed = study.trials.seed if seed is None else int(seed)
    if replicates > 1:
        check_output_dir(out, _BOTH, "oed sequential")
        return _monte_carlo_stage(study_path, study, out, rounds, crit, seed, replicates,
                                  workers, progress)
    check_output_dir(out, _BOTH, "oed sequential")
    exp = Experiment.from_study(study)
    theta_true = study.theta_true
    res = run_sequential(exp, theta_true, rounds, seed, crit)
    names = study.model.names
    df = pd.DataFrame([r.row(names) for r in res])
    inputs = _inputs_frame(study, res)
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
    with OutputSet(out, SEQUENTIAL_FILES, "oed sequential", replaces=_BOTH, sources=study_sources(study)) as s:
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
    outputs; :func:`oed.app.stages.read_trials_csv`).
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
    fit = estimator_for(exp).fit(U, Y, theta0=theta0, multistarts=study.trials.multistarts, seed=0)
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
    with OutputSet(out, NEXT_FILES, "oed next", sources=study_sources(study)) as s:
        write_input_csv(s.path("input.csv"), u, study.T, study.model.input_name)
        write_json(s.path("theta.json"), theta_json)
        write_json(s.path("summary.json"), summary)
        write_robot_input(s.tmp, u, study, fit.theta, "joint fit of the recorded trials",
                          summary)
    return summary
