"""Sequential redesign: the loop a lab runs in one visit of a subject.

Round 0 is a PRBS trial, fitted with the study's estimator.  Round r >= 1
designs its input at the current estimate theta_hat with the information the
earlier trials already hold as a prior,

    F_total(u) = F_prior + F(u),   F_prior = sum_{i < r} F(u_i)   (both at theta_hat),

so the criterion and its gradient act on F_total (:class:`InformedProblem`);
the trial is run, every trial so far is refitted jointly, and the next round
designs again.  For comparison the same number of trials is run with

* ``repeat``: u* designed once, at the round-0 fit, and repeated;
* ``prbs``: the PRBS every round;

with the same noise seeds per round, so that the strategies differ only by
their inputs.  Per round: the joint estimate, its relative error against the
truth and the study's criterion of the information collected, at the truth.
:mod:`oed.studies.sequential_mc` repeats the whole loop over noise seeds (a paired
Monte-Carlo) and aggregates it.

A computation that returns data: the ``oed sequential`` stage writes the files.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from oed.design.sequential import design_next
from oed.experiment.information import criterion as make_criterion
from oed.experiment.subject import VirtualSubject
from oed.identification.estimator import estimator_for

__all__ = ["run_sequential", "STRATEGIES", "RoundResult", "rounds_frame", "inputs_frame",
           "sequential_summary"]

log = logging.getLogger(__name__)

#: The compared strategies of :func:`run_sequential`
STRATEGIES = ("sequential", "repeat", "prbs")


@dataclass
class RoundResult:
    """One round of one strategy."""

    strategy: str
    round: int
    theta_hat: np.ndarray
    rel_error: np.ndarray
    criterion: float
    trace_F: float
    hit_stops: bool
    design_seconds: float = 0.0
    fit_seconds: float = 0.0
    u: np.ndarray = field(default=None, repr=False)

    def row(self, names) -> dict:
        return {"strategy": self.strategy, "round": self.round, "trials": self.round + 1,
                **{f"{n}": float(v) for n, v in zip(names, self.theta_hat)},
                **{f"relerr_{n}": float(v) for n, v in zip(names, self.rel_error)},
                "rms_rel_error": float(np.sqrt(np.mean(self.rel_error ** 2))),
                "criterion_at_truth": self.criterion, "trace_F_at_truth": self.trace_F,
                "hit_stops": self.hit_stops, "design_seconds": self.design_seconds,
                "fit_seconds": self.fit_seconds}


def run_sequential(exp, theta_true, rounds: int = 3, seed: int = 0, criterion_name=None,
                   strategies=STRATEGIES, solver=None) -> list:
    """Run the strategies on the virtual subject ``theta_true`` for ``rounds`` rounds after
    the PRBS trial; returns a list of :class:`RoundResult` (round 0 shared by all).

    The trial of round r has the noise seed ``(seed, r)`` under every strategy.
    """
    study = exp.study
    crit = make_criterion(criterion_name or study.design.criterion)
    subject = VirtualSubject.from_study(study, theta_true)
    est = estimator_for(exp)
    at_true = exp.maps.at(theta_true)
    u_prbs = exp.baseline()
    names = study.model.names

    def trial(u, r):
        return subject.simulate(u, seed=np.random.SeedSequence([seed, r]))

    def fit(U, Y, start):
        t0 = time.perf_counter()
        f = est.fit(np.array(U), np.array(Y), theta0=start,
                    multistarts=study.trials.multistarts, seed=0)
        return f.theta, time.perf_counter() - t0

    def record(strategy, r, theta_hat, inputs, hit, dts=0.0, dtf=0.0, u=None):
        F = sum(at_true.fim(v) for v in inputs)
        return RoundResult(strategy, r, theta_hat, (theta_hat - theta_true) / np.abs(theta_true),
                           float(crit.value(F)), float(np.trace(F)), hit, dts, dtf, u)

    t0 = trial(u_prbs, 0)
    theta0, dtf = fit([u_prbs], [t0.y], study.model.nominal)
    out = [record(s, 0, theta0, [u_prbs], t0.hit_stops, 0.0, dtf, u_prbs) for s in strategies]
    u_repeat = None
    for strategy in strategies:
        U, Y, theta_hat = [u_prbs], [t0.y], theta0
        for r in range(1, rounds + 1):
            ts = time.perf_counter()
            if strategy == "sequential":
                u, _ = design_next(exp, theta_hat, U, criterion_name, solver)
            elif strategy == "repeat":
                if u_repeat is None:
                    u_repeat, _ = design_next(exp, theta0, [], criterion_name, solver)
                u = u_repeat
            else:
                u = u_prbs
            dts = time.perf_counter() - ts
            tr = trial(u, r)
            U.append(u)
            Y.append(tr.y)
            theta_hat, dtf = fit(U, Y, theta_hat)
            out.append(record(strategy, r, theta_hat, U, tr.hit_stops, dts, dtf, u))
            log.info("%s round %d: rms relative error %.4f, criterion %.6g", strategy, r,
                     out[-1].row(names)["rms_rel_error"], out[-1].criterion)
    return out


# ------------------------------------------------------------------ the files of one run
def rounds_frame(results, names) -> pd.DataFrame:
    """rounds.csv: one row per strategy and round (:meth:`RoundResult.row`)."""
    return pd.DataFrame([r.row(names) for r in results])


def inputs_frame(results, N: int, T: float) -> pd.DataFrame:
    """inputs.csv: t (s) and every round's input, the PRBS of round 0 once.

    ``results``: the :class:`RoundResult` list of one run; N, T: the study's samples
    and sample time (s).
    """
    return pd.DataFrame({"t": np.arange(N) * T,
                         **{f"{r.strategy}_{r.round}": r.u for r in results
                            if r.round > 0 or r.strategy == STRATEGIES[0]}})


def sequential_summary(study, study_path, df: pd.DataFrame, rounds: int, criterion: str,
                       seed: int) -> dict:
    """summary.json of one noise realization: the final and per-round metrics per strategy.

    ``df``: :func:`rounds_frame` of the run.
    """
    names = study.model.names
    last = df[df["round"] == rounds].set_index("strategy")
    return {
        "study": str(study_path), "rounds": rounds, "trials": rounds + 1,
        "criterion": criterion, "estimator": study.estimator, "seed": seed,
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
