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

from oed.design.sequential import design_next
from oed.experiment.information import criterion as make_criterion
from oed.experiment.subject import VirtualSubject
from oed.identification.estimator import estimator_for

__all__ = ["run_sequential", "STRATEGIES", "RoundResult"]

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
    subject = VirtualSubject.from_study(study, theta_true,
                                        motor_noise=study.trials.motor_noise)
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
