"""The labs' own baseline signals (PRTS, multisine), scored like the PRBS and u*.

Postural-control labs perturb with pseudo-random ternary sequences (Peterka)
and multisines (van der Kooij) rather than with a PRBS.  :func:`lab_signals`
generates the ones a study asks for (``lab_baselines`` in the study file) and
:func:`score_lab_baselines` scales each to its largest feasible amplitude
under the design's input box and output limits and scores it on the same
Fisher information as the PRBS and u*.

The autocorrelation band (the paper's Eq. 7) is *not* applied to these
baselines: it is defined around the PRBS's autocorrelation, to keep u* as
unpredictable as the PRBS, and a PRTS or a multisine has its own, different
autocorrelation by design (a multisine's is periodic and large at many
lags), so it would reject them at any amplitude.  Their deviation from the
band is reported (``autocorrelation`` in their ``constraints`` block), not
enforced.  Units: torques in Nm.
"""
from __future__ import annotations

import logging

import numpy as np

from oed.design.scaled import scaled_baseline
from oed.experiment.signals import crest_factor, multisine, prts

__all__ = ["lab_signals", "score_lab_baselines", "LABELS"]

log = logging.getLogger(__name__)

#: Display names of the inputs compared by the stages.
LABELS = {"prbs": "PRBS", "optimal": "u*", "prts": "PRTS", "multisine": "multisine"}


def lab_signals(study) -> dict:
    """The study's lab baselines at unit peak, ``{name: (N,) array}`` (dimensionless).

    Parameters
    ----------
    study : oed.app.config.StudyConfig
        Its ``lab_baselines`` section says which signals and how.
    """
    lb = study.lab_baselines
    out = {}
    if lb.prts is not None:
        p = lb.prts
        out["prts"] = prts(study.N, 1.0, p.clock_period, p.register_digits, p.seed)
    if lb.multisine is not None:
        m = lb.multisine
        out["multisine"] = multisine(study.N, study.T, m.f_min, m.f_max, m.crest_iterations,
                                     m.odd_only)
    return out


def score_lab_baselines(problem, signals: dict, u_opt, u_prbs) -> tuple[dict, dict]:
    """Scale each signal to its largest feasible amplitude and score it.

    Parameters
    ----------
    problem : oed.design.DesignProblem
        The design problem (maps at the design theta, constraints).
    signals : dict
        ``{name: (N,) signal}`` of any scale (see :func:`lab_signals`).
    u_opt, u_prbs : (N,) arrays
        The optimal input and the study's PRBS (Nm).

    Returns
    -------
    scaled : dict
        ``{name: (N,) input in Nm}``, each at its largest feasible amplitude.
    summary : dict
        Per name: ``alpha`` (the factor applied), ``amplitude`` (peak, Nm),
        ``rms`` (Nm), ``crest_factor``, ``binding`` constraint, ``alphas`` (the
        bound each constraint sets), ``trace_F``, ``ratio`` (trace F / trace
        F(PRBS)), ``ratio_optimal_vs`` (trace F(u*) / trace F(it)) and the
        ``constraints`` report (the autocorrelation entry is informative only).
    """
    tr_prbs = float(np.trace(problem.fim(u_prbs)))
    tr_opt = float(np.trace(problem.fim(u_opt)))
    scaled, summary = {}, {}
    for name, u in signals.items():
        s = scaled_baseline(problem, u)
        v = s["u"]
        scaled[name] = v
        summary[name] = {
            "alpha": s["alpha"], "amplitude": float(np.max(np.abs(v))),
            "rms": float(np.sqrt(np.mean(v * v))), "crest_factor": crest_factor(v),
            "binding": s["binding"], "alphas": s["alphas"], "trace_F": s["trace_F"],
            "J": s["J"], "ratio": s["trace_F"] / tr_prbs, "ratio_optimal_vs": tr_opt / s["trace_F"],
            "constraints": problem.constraints.report(v),
        }
        log.info("%s: amplitude %.3g Nm (bound by %s), trace F ratio vs PRBS %.3g, u* vs it %.3g",
                 LABELS.get(name, name), summary[name]["amplitude"], s["binding"],
                 summary[name]["ratio"], summary[name]["ratio_optimal_vs"])
    return scaled, summary
