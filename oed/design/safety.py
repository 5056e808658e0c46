"""Robust safety beyond the criterion's samples: a scenario cover of the prior.

A robust design (:mod:`.robust`) keeps the output limits for its K samples.
A subject from the same prior who is not among them may still pass the seat's
stops: safety at 11 samples does not carry over to the subjects between and
beyond them.  :class:`SafetyCover` holds M further *safety samples* of the
prior (M of the order of hundreds), each with its noise-free nonlinear closed
loop (:class:`.nonlinear.NonlinearOutputs`, built once), and
:func:`covered_design` makes the design keep them inside the limits by
constraint generation:

1. design over the K samples (their criterion and their limits);
2. simulate every safety sample at the design; the samples whose peak passes
   an effective limit (``limit - margin``) join the design's *constraints*
   (not its criterion), at most ``add_per_round`` per round, worst first;
3. restart the successive QP from the previous design scaled back into the
   enlarged constraint set (:func:`.robust.feasible_start`); repeat until no
   safety sample is violated or ``max_rounds`` is spent.

The few samples that need the most of the limits can be left out by a cover
``level`` < 1: up to ``floor((1 - level) M)`` samples are discarded, each
round the ones the current design violates most (a diverging loop first),
before the next violators join -- the scenario approach with discarded
constraints (Campi & Garatti 2011).  With ``level`` = 1 every safety sample
is kept; a sample whose loop diverges at every scaling of the design then
stops it (:class:`oed.design.problem.InfeasibleStartError` from the scaled
restart), and violations left after ``max_rounds`` raise :class:`CoverError`.

What the cover buys is measured, not promised: the population comparison
(:mod:`oed.studies.population`) counts its subjects -- independent draws of the
same prior -- taken past the stops.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from oed.design.multistart import run_multistart
from oed.design.nonlinear_limits import NonlinearOutputs
from oed.design.problem import InfeasibleStartError
from oed.design.robust import build_robust_problem
from oed.design.scp import successive_qp
from oed.population.prior import safety_samples

__all__ = ["prior_safety_cover", "SafetyCover", "CoverResult", "CoverError", "covered_design", "MAX_ROUNDS",
           "ADD_PER_ROUND"]

log = logging.getLogger(__name__)

#: Rounds of constraint generation before the cover gives up (each is one design run)
MAX_ROUNDS = 8

#: Safety samples added per round (the most violated first)
ADD_PER_ROUND = 8


class CoverError(InfeasibleStartError):
    """The design cannot keep the safety samples inside the limits (the CLI: exit 2)."""


class SafetyCover:
    """M safety samples of a prior, each with its noise-free nonlinear closed loop.

    Parameters
    ----------
    model : ModelConfig or ClosedLoopModel
    thetas : (M, p) array
        The safety samples (each stable), in the model's parameter order.
    T : float
        Sample time (s).
    limits : dict name -> float
        Effective output limits (``limit - margin``, in the output's unit), those
        of the design's output constraints.
    level : float in (0, 1]
        Fraction of the samples the design must keep inside the limits.

    Attributes
    ----------
    outputs : list of M NonlinearOutputs
    build_seconds : float, time to build them (s)
    """

    def __init__(self, model, thetas, T: float, limits: dict, level: float = 1.0):
        thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
        if not 0.0 < float(level) <= 1.0:
            raise ValueError(f"level must be in (0, 1], got {level!r}")
        if not limits:
            raise ValueError("a safety cover needs at least one output limit")
        t0 = time.perf_counter()
        self.thetas = thetas
        self.level = float(level)
        self.limits = {k: float(v) for k, v in limits.items()}
        self.outputs = [NonlinearOutputs(model, th, T, self.limits) for th in thetas]
        self.build_seconds = time.perf_counter() - t0
        log.info("safety cover: %d samples built in %.1f s", len(thetas), self.build_seconds)

    @property
    def M(self) -> int:
        return len(self.outputs)

    @property
    def n_discard(self) -> int:
        """How many samples the cover level leaves out: floor((1 - level) M)."""
        return int(math.floor((1.0 - self.level) * self.M + 1e-9))

    def ratios(self, u) -> np.ndarray:
        """Peak over effective limit of every sample at u (N,), the largest over the
        limited outputs, (M,); inf for a sample whose loop diverges.  <= 1: inside."""
        out = np.empty(self.M)
        for j, nl in enumerate(self.outputs):
            st = nl.evaluate(u)
            out[j] = max(st.peak[k] / L for k, L in nl.limits.items()) if st.finite else np.inf
        return out


@dataclass
class CoverResult:
    """What :func:`covered_design` did.

    Attributes
    ----------
    result : DesignResult, the last design run
    problem : the last RobustProblem (K criterion samples plus the added safety samples)
    added : indices into the cover's samples that joined the constraints
    discarded : indices left out by the cover level
    ratios : (M,) peak ratio of every safety sample at the final design
    rounds : design runs after the first
    seconds : total wall time (s), the cover's build excluded
    first_start : (N,) the first run's start (the PRBS or its feasible scaling)
    """

    result: object
    problem: object
    added: list = field(default_factory=list)
    discarded: list = field(default_factory=list)
    ratios: np.ndarray | None = None
    rounds: int = 0
    seconds: float = 0.0
    first_start: np.ndarray | None = None

    def summary(self) -> dict:
        """A JSON-able summary: the cover's size, level, rounds and final violations."""
        r = np.asarray(self.ratios, float)
        kept = np.setdiff1d(np.arange(r.size), self.discarded)
        return {"samples": int(r.size), "discarded": [int(i) for i in self.discarded],
                "added_to_constraints": [int(i) for i in self.added], "rounds": int(self.rounds),
                "violated_kept": int(np.sum(r[kept] > 1.0)),
                "violated_all": int(np.sum(r > 1.0)),
                "max_ratio_kept": float(np.max(r[kept])) if kept.size else float("nan"),
                "max_ratio_all": float(np.max(r)),
                "seconds": float(self.seconds)}


def covered_design(build, run, cover: SafetyCover, max_rounds: int = MAX_ROUNDS,
                   add_per_round: int = ADD_PER_ROUND) -> CoverResult:
    """Constraint generation over the cover's samples (see the module docstring).

    Parameters
    ----------
    build : callable(indices (list of int), start (N,) or None) -> RobustProblem
        The robust problem whose constraints include the cover samples ``indices``
        (their ``cover.outputs``), started from ``start`` scaled into them
        (None: the problem's own start).
    run : callable(problem, first: bool) -> DesignResult
        One design run (the first may use the study's multistart).
    cover : SafetyCover
    max_rounds, add_per_round : int

    Returns
    -------
    CoverResult

    Raises
    ------
    CoverError
        A kept sample diverges, or violations remain after ``max_rounds``.
    """
    t0 = time.perf_counter()
    added: list[int] = []
    discarded: list[int] = []
    problem = build(added, None)
    first_start = problem.u0.copy()
    res = run(problem, True)
    rounds = 0
    while True:
        r = cover.ratios(res.u)
        order = [int(j) for j in np.argsort(-r, kind="stable")]      # inf first
        budget = cover.n_discard - len(discarded)
        if budget > 0:
            # the scenario approach's removal: the samples the design violates most
            # (never one already among the constraints)
            drop = [j for j in order if r[j] > 1.0 and j not in added][:budget]
            if drop:
                log.info("safety cover: level %.3g leaves out sample(s) %s (peak ratios %s)",
                         cover.level, drop, ", ".join(f"{r[j]:.3g}" for j in drop))
            discarded += drop
        bad = [j for j in order if r[j] > 1.0 and j not in discarded and j not in added]
        log.info("safety cover round %d: %d of %d kept samples past a limit (largest ratio "
                 "%.4g)", rounds, len(bad), cover.M - len(discarded),
                 max((r[j] for j in bad), default=float("nan")))
        if not bad:
            break
        if rounds >= max_rounds:
            raise CoverError(f"safety cover: {len(bad)} sample(s) still past a limit after "
                             f"{max_rounds} rounds (largest peak ratio {r[bad[0]]:.4g}); "
                             "lower the study's prior.safety.level (allowed 0.5..1) or "
                             "prior.safety.samples")
        if not np.isfinite(r[bad[0]]):
            log.info("safety cover: sample %d diverges at the design; its limits join", bad[0])
        added += bad[:add_per_round]
        problem = build(list(added), res.u)
        res = run(problem, False)
        rounds += 1
    return CoverResult(res, problem, added, sorted(discarded), r, rounds,
                       time.perf_counter() - t0, first_start)


def robust_design(local, maps, thetas, mode: str, options, starts, cover=None,
                  workers: int | None = None, prior=None) -> CoverResult:
    """A robust design over ``thetas``, kept safe for ``cover``'s samples if given.

    Parameters
    ----------
    local : DesignProblem, the local problem (criterion, constraints, effective limits)
    maps : oed.experiment.maps.ExperimentMaps
    thetas : (K, p) the criterion samples
    mode : 'expected' | 'worst_case'
    options : SCPOptions
    starts : callable(problem) -> list of (label, u (N,)), the first run's starts
        (e.g. the study's PRBS multistart, :func:`.multistart.prbs_starts`); later
        rounds restart from the previous design alone
    cover : SafetyCover or None
    workers : processes of the multistart
    prior : GaussianPrior or None, a lab's prior: every sample's criterion acts on
        ``F_prior + F_k(u)`` (:func:`.robust.build_robust_problem`)

    Returns
    -------
    CoverResult (``ratios`` None and no rounds without a cover)
    """
    def build(indices, start):
        base = local if start is None else local.with_start(start)
        extra = [(cover.thetas[i], cover.outputs[i]) for i in indices] if cover else ()
        return build_robust_problem(base, maps, thetas, mode, constraint_samples=extra,
                                    prior=prior)

    def run(problem, first):
        st = starts(problem) if first else [("previous design, scaled", problem.u0.copy())]
        return run_multistart(problem, successive_qp, options, st, workers=workers)

    if cover is None:
        t0 = time.perf_counter()
        problem = build([], None)
        res = run(problem, True)
        return CoverResult(res, problem, seconds=time.perf_counter() - t0,
                           first_start=problem.u0.copy())
    return covered_design(build, run, cover)


def prior_safety_cover(study, local):
    """The :class:`oed.design.safety.SafetyCover` of the study's prior, or None.

    Parameters
    ----------
    study : StudyConfig (``prior.safety`` decides)
    local : DesignProblem, whose output constraints give the effective limits

    Returns
    -------
    (SafetyCover, description) or (None, None) without ``prior.safety`` or output limits
    """
    got = safety_samples(study)
    limits = {c.name: c.limit for c in local.constraints.outputs}
    if got is None or not limits:
        return None, None
    thetas, desc = got
    return SafetyCover(study.model, thetas, study.T, limits, study.prior.safety.level), desc
