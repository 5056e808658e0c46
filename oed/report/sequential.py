"""The figures of the sequential redesign (`oed sequential`): one noise realization
(:func:`sequential_figure`) and the Monte-Carlo over noise seeds (:func:`monte_carlo_figure`).
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from oed.report.style import STUDY_DPI, SEQUENTIAL_LABELS
from oed.studies.sequential_mc import METRICS, PAIRS

__all__ = ["sequential_figure", "monte_carlo_figure"]


def sequential_figure(df: pd.DataFrame, criterion: str, path) -> None:
    """Per round: RMS relative parameter error and the criterion at the truth, per strategy.

    ``df``: rounds.csv of `oed sequential` (columns strategy, trials, rms_rel_error,
    criterion_at_truth); ``criterion``: its name; ``path``: the target PNG.
    """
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
    fig.savefig(path, dpi=STUDY_DPI)


def monte_carlo_figure(mc: dict, criterion: str, path) -> None:
    """The Monte-Carlo at a glance: per round, each strategy's mean with its interval
    (left) and the paired differences sequential - repeat / - PRBS (middle, right), with
    the replicates as dots and the win counts; top the criterion, bottom the error.

    ``mc``: the ``monte_carlo`` block of summary.json
    (:func:`oed.studies.sequential_mc.summarize_replicates`) with ``differences``
    ``{pair: {metric: (rounds, replicates) lists}}``; ``path``: the target PNG.
    """
    from matplotlib.figure import Figure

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
        ax.set(xlabel="trials so far", ylabel=SEQUENTIAL_LABELS[m].format(crit=criterion),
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
    fig.savefig(path, dpi=STUDY_DPI)
