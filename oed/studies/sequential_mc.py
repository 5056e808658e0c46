"""Monte-Carlo over noise seeds of the sequential comparison (:mod:`oed.design.sequential`).

One replicate is the whole loop of :func:`oed.studies.sequential.run_sequential` -- the
round-0 PRBS trial and fit, then every strategy's rounds -- with its own noise
seed; within a replicate the three strategies share the seeds round by round,
so the comparison is paired.  Replicate ``i`` has the seed
:func:`replicate_seed` ``(seed, i)``: replicate 0 keeps the study seed itself
(it is the single-realization run of ``oed sequential`` without
``--replicates``), replicate ``i >= 1`` the 32-bit state of
``SeedSequence(seed, spawn_key=(i,))`` (the i-th child of
``SeedSequence(seed).spawn``).  The seeds depend on the index only, not on the
number of replicates or of workers, and each replicate is one task of
:func:`oed.parallel.run_pool`, so the results are the same bit for bit
for any ``workers``.

:func:`summarize_replicates` aggregates per strategy and round (mean, standard
deviation and Student-t interval of the mean) and, for the paired differences
``sequential - repeat`` and ``sequential - prbs``, the mean difference with its
Student-t interval and how many replicates sequential wins (lower is better for
both measures: the criterion at the truth and the RMS relative error).

Library code: logs, does not print; the stage (:mod:`oed.app.stages.sequential`)
writes the files.
"""
from __future__ import annotations

import logging

import numpy as np
import pandas as pd

from oed.studies.sequential import STRATEGIES, run_sequential
from oed.experiment.setup import Experiment
from oed.parallel import default_workers, digest, parse_workers, run_tasks

__all__ = ["replicate_seed", "replicate_seeds", "run_replicate", "run_replicates",
           "mean_interval", "paired_difference", "summarize_replicates", "METRICS", "PAIRS",
           "REPLICATE_COLUMNS_DROPPED",
           "paired_differences", "monte_carlo_summary"]

log = logging.getLogger(__name__)

#: The per-round measures aggregated (both: lower is better)
METRICS = ("criterion_at_truth", "rms_rel_error")
#: The paired differences reported: (strategy, against)
PAIRS = (("sequential", "repeat"), ("sequential", "prbs"))
#: Columns of :meth:`oed.studies.sequential.RoundResult.row` left out of replicates.csv: wall
#: times, which would make the file differ from run to run
REPLICATE_COLUMNS_DROPPED = ("design_seconds", "fit_seconds")


def replicate_seed(seed: int, index: int) -> int:
    """The noise seed of replicate ``index`` (an int for :func:`run_sequential`).

    Parameters
    ----------
    seed : the base seed (the study's ``trials.seed``), an integer >= 0
    index : the replicate, an integer >= 0

    Returns
    -------
    int : ``seed`` for replicate 0; for ``index >= 1`` the first 32-bit word of
    ``SeedSequence(seed, spawn_key=(index,))``, the ``index``-th child of
    ``SeedSequence(seed).spawn(...)``
    """
    seed, index = int(seed), int(index)
    if index < 0:
        raise ValueError(f"replicate index must be >= 0, got {index}")
    if index == 0:
        return seed
    return int(np.random.SeedSequence(seed, spawn_key=(index,)).generate_state(1)[0])


def replicate_seeds(seed: int, n: int) -> list[int]:
    """The seeds of replicates ``0 .. n-1`` (:func:`replicate_seed`); a prefix of any longer list."""
    return [replicate_seed(seed, i) for i in range(int(n))]


# ------------------------------------------------------------------ one replicate
_CTX: dict = {}


def _context(study) -> dict:
    """The per-process study and experiment (built once per process and study)."""
    key = digest(study)
    if _CTX.get("key") != key:
        _CTX.clear()
        _CTX.update(key=key, study=study, exp=Experiment.from_study(study))
    return _CTX


def _init_worker(study) -> None:
    logging.getLogger("oed").setLevel(logging.ERROR)     # the parent summarizes
    _context(study)


def run_replicate(study, index: int, seed: int, rounds: int, criterion=None,
                  solver=None) -> list:
    """One replicate: :func:`oed.studies.sequential.run_sequential` on the study's virtual subject.

    Parameters
    ----------
    study : the loaded study (:class:`oed.app.config.StudyConfig`)
    index : the replicate (only logged; the noise is set by ``seed``)
    seed : the replicate's noise seed (:func:`replicate_seed`)
    rounds : designed rounds after the PRBS trial
    criterion : the redesign's criterion (T, D, A, E; default the study's)

    Returns
    -------
    list of :class:`oed.studies.sequential.RoundResult`, ``len(STRATEGIES) * (rounds + 1)``
    """
    c = _context(study)
    res = run_sequential(c["exp"], study.theta_true, rounds, int(seed), criterion,
                         solver=solver)
    log.info("replicate %d (seed %d) done", index, seed)
    return res


def run_replicates(study, seeds, rounds: int, criterion=None, workers: int | None = None,
                   progress: bool = True, solver=None) -> list:
    """:func:`run_replicate` for every seed, in replicate order.

    ``workers`` = 1 runs here; otherwise :func:`oed.parallel.run_pool` (spawn
    processes, one BLAS thread each), both by :func:`oed.parallel.run_tasks`.  Each replicate is one task with its own seed, so
    the results do not depend on ``workers``.

    Returns
    -------
    list (one per replicate) of lists of :class:`oed.studies.sequential.RoundResult`
    """
    seeds = [int(s) for s in seeds]
    workers = default_workers() if workers is None else parse_workers(workers)
    workers = max(1, min(workers, len(seeds)))
    args = [(study, i, s, int(rounds), criterion, solver) for i, s in enumerate(seeds)]
    # per-trial stop warnings are counted in the summary, not logged
    return run_tasks(run_replicate, args, workers, _init_worker, (study,),
                     desc="sequential", unit="replicate", progress=progress)


def replicates_frame(results, seeds, names) -> pd.DataFrame:
    """replicates.csv: one row per replicate x strategy x round (no wall times).

    Parameters
    ----------
    results : the output of :func:`run_replicates`
    seeds : the replicates' seeds, in the same order
    names : the model's parameter names (p,)
    """
    rows = []
    for i, (res, seed) in enumerate(zip(results, seeds)):
        for r in res:
            row = r.row(names)
            for k in REPLICATE_COLUMNS_DROPPED:
                row.pop(k, None)
            rows.append({"replicate": i, "seed": int(seed), **row})
    return pd.DataFrame(rows)


# ------------------------------------------------------------------ aggregation
def _t_half_width(sd: float, n: int, confidence: float) -> float:
    from scipy.stats import t

    return float(t.ppf(0.5 + confidence / 2, n - 1) * sd / np.sqrt(n))


def mean_interval(x, confidence: float = 0.95) -> dict:
    """Mean of ``x`` (n,) with its Student-t interval.

    Returns
    -------
    dict with ``n``, ``mean``, ``sd`` (ddof 1), ``low`` and ``high`` (mean -+
    t_{(1+confidence)/2, n-1} sd / sqrt(n)); ``sd``, ``low`` and ``high`` are None for n < 2
    """
    x = np.asarray(x, dtype=float).ravel()
    n = int(x.size)
    m = float(np.mean(x)) if n else float("nan")
    if n < 2:
        return {"n": n, "mean": m, "sd": None, "low": None, "high": None}
    sd = float(np.std(x, ddof=1))
    h = _t_half_width(sd, n, confidence)
    return {"n": n, "mean": m, "sd": sd, "low": m - h, "high": m + h}


def paired_difference(a, b, confidence: float = 0.95) -> dict:
    """The paired difference ``a - b`` (both (n,), the same replicates in the same order).

    Returns
    -------
    dict of :func:`mean_interval` of ``a - b`` plus ``wins`` (replicates with a < b: ``a``
    better, lower being better), ``losses`` (a > b) and ``ties``
    """
    d = np.asarray(a, dtype=float).ravel() - np.asarray(b, dtype=float).ravel()
    return {**mean_interval(d, confidence), "wins": int(np.sum(d < 0)),
            "losses": int(np.sum(d > 0)), "ties": int(np.sum(d == 0))}


def _lists(stats: list) -> dict:
    """[{n, mean, ...} per round] -> {mean: [...], ...} (one list per key)."""
    return {k: [s[k] for s in stats] for k in stats[0]} if stats else {}


def summarize_replicates(df: pd.DataFrame, rounds: int, confidence: float = 0.95,
                         strategies=STRATEGIES, pairs=PAIRS) -> dict:
    """Aggregate replicates.csv (:func:`replicates_frame`) per strategy and round.

    Parameters
    ----------
    df : one row per replicate x strategy x round, columns ``replicate, strategy, round,
        hit_stops`` and :data:`METRICS`
    rounds : designed rounds (the rounds are 0 .. rounds; round 0 is the shared PRBS trial)
    confidence : of the Student-t intervals

    Returns
    -------
    dict with
    ``per_strategy`` {strategy: {metric: {n, mean, sd, low, high: lists over rounds 0..rounds}}},
    ``paired`` {"a-b": {metric: {n, mean, sd, low, high, wins, losses, ties: lists over
    rounds 1..rounds}}} (round 0 is the same trial under every strategy),
    ``trials_past_stops`` {strategy: {trials, of, replicates}} over rounds 1..rounds,
    ``round0_past_stops`` {trials, of} and ``trials`` (the trial counts of the rounds).
    """
    reps = sorted(df["replicate"].unique())
    n = len(reps)

    def values(strategy, r, metric):
        g = df[(df["strategy"] == strategy) & (df["round"] == r)].set_index("replicate")
        return g.loc[reps, metric].to_numpy(dtype=float)

    per = {s: {m: _lists([mean_interval(values(s, r, m), confidence)
                          for r in range(rounds + 1)]) for m in METRICS}
           for s in strategies}
    paired = {f"{a}-{b}": {m: _lists([paired_difference(values(a, r, m), values(b, r, m),
                                                        confidence)
                                      for r in range(1, rounds + 1)]) for m in METRICS}
              for a, b in pairs if a in strategies and b in strategies}
    later = df[df["round"] >= 1]
    stops = {}
    for s in strategies:
        g = later[later["strategy"] == s]
        hit = g["hit_stops"].astype(bool)
        stops[s] = {"trials": int(hit.sum()), "of": int(len(g)),
                    "replicates": int(g.loc[hit, "replicate"].nunique())}
    r0 = df[(df["round"] == 0) & (df["strategy"] == strategies[0])]
    return {"replicates": n, "confidence": confidence,
            "trials": list(range(1, rounds + 2)), "per_strategy": per, "paired": paired,
            "trials_past_stops": stops,
            "round0_past_stops": {"trials": int(r0["hit_stops"].astype(bool).sum()),
                                  "of": int(len(r0))}}


def paired_differences(df: pd.DataFrame) -> dict:
    """The paired differences themselves, per round (rounds 1..R, replicates), for the figure:
    ``{"a-b": {metric: (R, replicates) nested lists}}`` for each pair of :data:`PAIRS`.

    ``df``: :func:`replicates_frame`.
    """
    diffs = {}
    for a, b in PAIRS:
        diffs[f"{a}-{b}"] = {}
        for m in METRICS:
            va = df[df["strategy"] == a].pivot(index="round", columns="replicate", values=m)
            vb = df[df["strategy"] == b].pivot(index="round", columns="replicate", values=m)
            diffs[f"{a}-{b}"][m] = (va - vb).loc[1:].to_numpy().tolist()
    return diffs


def monte_carlo_summary(study, study_path, df: pd.DataFrame, mc: dict, rounds: int,
                        criterion: str, seed: int, seeds: list) -> dict:
    """summary.json of the Monte-Carlo (`oed sequential --replicates R`).

    ``df``: :func:`replicates_frame`; ``mc``: :func:`summarize_replicates` of it; ``seed``
    the base seed and ``seeds`` the replicates' seeds.
    """
    names = study.model.names
    replicates = len(seeds)
    last = df[df["round"] == rounds]
    stops = mc["trials_past_stops"]
    return {
        "study": str(study_path), "rounds": rounds, "trials": rounds + 1,
        "criterion": criterion, "estimator": study.estimator, "seed": seed,
        "replicates": replicates, "replicate_seeds": seeds,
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

