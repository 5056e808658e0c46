"""Multistart: the same design from several feasible starts, in parallel, best kept.

The design problem has many local optima (the successive QP and Ipopt end
up to 16 Nm apart, with sign flips).  The starts are the study's PRBS and
re-seeded PRBSs of the same amplitude, clock period and register: a
maximum-length LFSR visits every nonzero state, so another seed is the same
binary sequence shifted by some clocks, with (nearly) the same
autocorrelation.  Starts that violate a constraint are skipped (in seed
order), so the list is deterministic.  Every start keeps the study's PRBS as
the autocorrelation reference and as the denominator of the ratio.

Each run is single-threaded and independent, so the best design (largest
trace F ratio, ties to the lower start index) is the same for any number of
worker processes; with more than one worker the runs are forked processes.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from oed.experiment.signals import prbs
from oed.parallel import default_workers, fork_map
from oed.design.problem import DesignProblem

__all__ = ["prbs_starts", "run_multistart"]

log = logging.getLogger(__name__)


def prbs_starts(problem: DesignProblem, prbs_config, count: int) -> list:
    """Up to ``count`` feasible starts: the PRBS ``problem.u_ref`` and re-seeded PRBSs.

    Parameters
    ----------
    problem : DesignProblem  (its constraints decide feasibility)
    prbs_config : oed.app.config.PRBSConfig  amplitude (Nm), clock period, register bits, seed
    count : int >= 1

    Returns
    -------
    list of (label, u (N,)) with label 'prbs' or 'prbs seed S'
    """
    p = prbs_config
    # the start of the problem: the PRBS, or its feasible scaling (a robust design whose
    # prior holds subjects the PRBS takes past a limit, see .robust.feasible_start)
    same = np.array_equal(problem.u0, problem.u_ref)
    starts = [("prbs" if same else "scaled prbs", problem.u0.copy())]
    period = 2 ** p.register_bits - 1
    for k in range(1, period):
        if len(starts) >= count:
            break
        seed = (p.seed - 1 + k) % period + 1
        u = prbs(problem.N, p.amplitude, p.clock_period, p.register_bits, seed)
        if problem.max_violation(u) <= 0.0:       # nonlinear outputs too, if checked
            starts.append((f"prbs seed {seed}", u))
    if len(starts) < count:
        log.warning("multistart: only %d of %d requested starts are feasible", len(starts), count)
    return starts


def run_multistart(problem: DesignProblem, solve, options, starts: list,
                   workers: int | None = None):
    """Run ``solve(problem_from_start, options)`` from every start; the best result, annotated.

    Parameters
    ----------
    problem : DesignProblem  (its ``u_ref`` stays the reference)
    solve : callable(DesignProblem, options) -> DesignResult (successive_qp or solve_qcqp)
    starts : list of (label, u (N,)) from :func:`prbs_starts`
    workers : processes (default :func:`oed.parallel.default_workers`); 1 runs here

    Returns
    -------
    DesignResult of the best start, with ``multistart`` = {starts, labels,
    ratios, iterations, seconds, best, best_label, ratio_min, ratio_max,
    spread, wall_seconds, workers}
    """
    t0 = time.perf_counter()
    workers = default_workers() if workers is None else int(workers)
    workers = max(1, min(workers, len(starts)))
    results = fork_map(lambda i: solve(problem.with_start(starts[i][1]), options),
                       len(starts), workers)
    ratios = [r.ratio for r in results]
    best = max(range(len(results)), key=lambda i: (ratios[i], -i))
    res = results[best]
    res.multistart = {
        "starts": len(starts), "labels": [s[0] for s in starts], "ratios": ratios,
        "iterations": [r.iterations for r in results], "seconds": [r.seconds for r in results],
        "status": [r.status for r in results],
        "max_violation": [max(r.max_violation.values()) for r in results],
        "best": best, "best_label": starts[best][0], "ratio_min": min(ratios),
        "ratio_max": max(ratios), "spread": max(ratios) - min(ratios),
        "wall_seconds": time.perf_counter() - t0, "workers": workers}
    log.info("multistart (%d starts, %d workers): ratios %s; best %s (%.4g), %.2f s",
             len(starts), workers, ", ".join(f"{x:.4g}" for x in ratios), starts[best][0],
             ratios[best], res.multistart["wall_seconds"])
    return res
