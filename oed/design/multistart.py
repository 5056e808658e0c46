"""Multistart: the same design from several feasible starts, in parallel, best kept.

The design problem has many local optima (the successive QP and Ipopt end
up to 16 Nm apart, with sign flips).  The starts are the study's PRBS and
re-seeded PRBSs of the same amplitude, clock period and register: a
maximum-length LFSR visits every nonzero state, so another seed is the same
binary sequence shifted by some clocks, with (nearly) the same
autocorrelation.  Starts that violate a constraint are skipped (in seed
order), so the list is deterministic.  Every start keeps the study's PRBS as
the autocorrelation reference and as the denominator of the ratio.

Each run is single-threaded and independent, so the best design (lowest
criterion J -- for the T criterion the largest trace F ratio -- ties to the
lower start index) is the same for any number of worker processes; with more
than one worker the runs are forked processes.

Early stop (``early_stop=True``, a study's ``design.multistart_early_stop``):
after each accepted iteration i >= :data:`PACE_WINDOW`, start k is compared
with the starts before it *at the same iteration* (or at their last, if they
stopped sooner): if even its largest recent decrease of J per iteration,
kept up for every iteration its budget has left, would not take it below the
best of them by ``optimality_tolerance`` (relative), it stops with status
``outpaced``.  An earlier start's J only falls, so the comparison is with a
value the best start has already reached.  Start 0 never stops early; start
k waits, if need be, until the earlier starts have reached iteration i, so
the decisions -- and every result -- are the same for any number of workers.
The rule is a projection, not a bound: a start it stops could in principle
have sped up again and won.  It pays where the starts outnumber the workers
(a start that cannot win gives its core to the next); with a worker per
start the wall time is the slowest useful start's either way.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import time

import numpy as np

from oed.experiment.signals import prbs
from oed.parallel import default_workers, fork_map
from oed.design.problem import DesignProblem

__all__ = ["prbs_starts", "run_multistart", "PACE_WINDOW"]

log = logging.getLogger(__name__)

#: Early stop: the accepted iterations whose decreases of J project a start's remaining
#: gain (their largest, times the iterations its budget has left), and the first
#: iteration at which a start may be stopped.
PACE_WINDOW = 5

#: Seconds between two looks of a start at the earlier starts' progress.
_POLL = 0.002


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


class _Pace:
    """The starts' J after each accepted iteration, shared with forked workers.

    Parameters
    ----------
    starts : int, number of starts
    max_iterations : int, the budget of every start
    tolerance : float, relative margin by which a start must be able to beat the best
    """

    def __init__(self, starts: int, max_iterations: int, tolerance: float):
        self.m, self.tol = int(max_iterations), float(tolerance)
        # lock-free shared memory (fork inherits it): one writer per row
        self.J = np.frombuffer(mp.RawArray("d", starts * (self.m + 1)), dtype=float)
        self.J = self.J.reshape(starts, self.m + 1)
        self.last = np.frombuffer(mp.RawArray("l", starts), dtype=np.int64)
        self.done = np.frombuffer(mp.RawArray("b", starts), dtype=np.int8)
        self.J[:] = np.nan
        self.last[:] = -1

    def monitor(self, k: int):
        """The callback of start k: ``monitor(it, J, final) -> 'outpaced' or None``."""
        def watch(it: int, J: float, final: bool = False):
            if it > self.m:
                return None
            self.J[k, it] = J
            self.last[k] = it               # written after its value
            if final or k == 0 or it < PACE_WINDOW:
                return None
            while not all(self.done[j] or self.last[j] >= it for j in range(k)):
                time.sleep(_POLL)
            seen = [self.J[j, min(it, self.last[j])] for j in range(k) if self.last[j] >= 0]
            if not seen:
                return None
            best = min(seen)
            own = self.J[k, it - PACE_WINDOW:it + 1]
            gain = max(float(np.max(own[:-1] - own[1:])), 0.0) * (self.m - it)
            if J - gain > best - self.tol * abs(best):
                log.info("multistart: start %d stopped at iteration %d: J %.6g, at most %.3g "
                         "to gain in %d iterations, start(s) before it at %.6g", k, it, J,
                         gain, self.m - it, best)
                return "outpaced"
            return None
        return watch

    def finished(self, k: int) -> None:
        """Start k will publish no more iterations."""
        self.done[k] = 1


def run_multistart(problem: DesignProblem, solve, options, starts: list,
                   workers: int | None = None, early_stop: bool | None = None):
    """Run ``solve(problem_from_start, options)`` from every start; the best result, annotated.

    Parameters
    ----------
    problem : DesignProblem  (its ``u_ref`` stays the reference)
    solve : callable(DesignProblem, options) -> DesignResult (successive_qp or solve_qcqp)
    starts : list of (label, u (N,)) from :func:`prbs_starts`
    workers : processes (default :func:`oed.parallel.default_workers`); 1 runs here
    early_stop : bool or None
        Stop a start that cannot beat the starts before it (module docstring);
        ``solve`` must take ``monitor=`` (:func:`.scp.successive_qp` does) and
        ``options`` must have ``max_iterations`` and ``optimality_tolerance``.
        None: ``options.early_stop`` (:class:`.scp.SCPOptions`; False for options
        without it, e.g. Ipopt's).

    Returns
    -------
    DesignResult of the best start (lowest J), with ``multistart`` = {starts, labels,
    ratios, J, iterations, seconds, status, max_violation, best, best_label,
    ratio_min, ratio_max, spread, wall_seconds, workers, early_stop}
    """
    t0 = time.perf_counter()
    workers = default_workers() if workers is None else int(workers)
    workers = max(1, min(workers, len(starts)))
    if early_stop is None:
        early_stop = bool(getattr(options, "early_stop", False))
    if early_stop and len(starts) > 1:
        pace = _Pace(len(starts), options.max_iterations, options.optimality_tolerance)

        def run(i):
            try:
                return solve(problem.with_start(starts[i][1]), options, monitor=pace.monitor(i))
            finally:
                pace.finished(i)
    else:
        def run(i):
            return solve(problem.with_start(starts[i][1]), options)
    # tasks go to the workers in start order, so the starts a start waits for have begun
    results = fork_map(run, len(starts), workers)
    ratios = [r.ratio for r in results]
    # the best by the criterion the design minimizes (not by trace F: an A or D design
    # may trade trace for spread)
    best = min(range(len(results)), key=lambda i: (results[i].J, i))
    res = results[best]
    res.multistart = {
        "starts": len(starts), "labels": [s[0] for s in starts], "ratios": ratios,
        "J": [r.J for r in results],
        "iterations": [r.iterations for r in results], "seconds": [r.seconds for r in results],
        "status": [r.status for r in results],
        "max_violation": [max(r.max_violation.values()) for r in results],
        "best": best, "best_label": starts[best][0], "ratio_min": min(ratios),
        "ratio_max": max(ratios), "spread": max(ratios) - min(ratios),
        "wall_seconds": time.perf_counter() - t0, "workers": workers,
        "early_stop": bool(early_stop)}
    log.info("multistart (%d starts, %d workers): ratios %s; best %s (%.4g), %.2f s",
             len(starts), workers, ", ".join(f"{x:.4g}" for x in ratios), starts[best][0],
             ratios[best], res.multistart["wall_seconds"])
    return res
