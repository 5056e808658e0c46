"""The population comparison's figures and its README.

* :func:`population_figures` -- trace F at each subject's truth per design (box plot), and
  the subjects each design takes past the stops; the RMS relative error per design.
* :func:`population_readme` -- the Markdown table of the comparison's summary.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from oed.report.style import DESIGN_COLORS, DESIGN_LABELS, STUDY_DPI

__all__ = ["population_figures", "criterion_figure", "errors_figure", "population_readme"]


def population_figures(per_subject: pd.DataFrame, names, summary: dict, crit_path,
                       err_path) -> None:
    """criterion.png (trace F at each subject's truth per design; the subjects past the
    stops) and errors.png (per parameter, the subjects' RMS relative errors per design).

    ``per_subject``: per_subject.csv of `oed population`; ``names``: the p parameter names;
    ``summary``: the comparison's summary (``designs``: per design its counts).
    """
    criterion_figure(per_subject, summary, crit_path)
    errors_figure(per_subject, names, err_path)


def criterion_figure(per_subject: pd.DataFrame, summary: dict, path) -> None:
    """criterion.png: trace F at each subject's truth per design (box plot, log scale, with
    the worst usable subject's), the subjects each design takes past the stops (noise-free,
    and in a noisy trial) and the median RMS relative error of the noisy trials' fits."""

    from matplotlib.figure import Figure

    labels = DESIGN_LABELS
    s = summary["designs"]
    DESIGNS = list(s)
    colors = [DESIGN_COLORS[d] for d in DESIGNS]
    n_sub = s[DESIGNS[0]]["subjects"]
    fig = Figure(figsize=(16, 4.8))
    ax1, ax2, ax3 = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.6, 1, 1]})
    data = [per_subject.loc[per_subject["design"] == d, "trace_F_at_truth"].to_numpy()
            for d in DESIGNS]
    bp = ax1.boxplot(data, whis=(0, 100), patch_artist=True, widths=0.6)
    for patch, col in zip(bp["boxes"], colors):
        patch.set_facecolor(col)
        patch.set_alpha(0.6)
    labelled = False
    for k, (d, v) in enumerate(zip(DESIGNS, data)):
        past = per_subject.loc[per_subject["design"] == d, "clean_past_stops"].to_numpy(bool)
        xs = np.full(v.size, k + 1) + np.linspace(-0.15, 0.15, v.size)
        ax1.plot(xs[~past], v[~past], ".", ms=3, color="k", alpha=0.5)
        if past.any():
            ax1.plot(xs[past], v[past], "x", ms=4, color="firebrick", alpha=0.8,
                     label=None if labelled else "subject past the stops (noise-free)")
            labelled = True
    ax1.set_yscale("log")
    for k, d in enumerate(DESIGNS):
        w = s[d]["worst_usable_subject"]["trace_F"]
        if w is not None:
            ax1.plot([k + 0.7, k + 1.3], [w, w], "-", color="k", lw=1.5,
                     label=None if k else "worst usable subject")
    ax1.legend(fontsize=7, loc="upper right")
    ax1.set_xticks(range(1, len(DESIGNS) + 1),
                   [f"{labels[d]}\n{s[d]['subjects_past_stops_clean']}/{n_sub} past stops"
                    for d in DESIGNS], fontsize=7, rotation=30, ha="right")
    ax1.set(ylabel="trace F at the subject's true θ (log)",
            title=f"information over {n_sub} subjects (whiskers: min-max)")
    x = np.arange(len(DESIGNS))
    clean = [s[d]["subjects_past_stops_clean"] for d in DESIGNS]
    noisy = [s[d]["subjects_with_trial_past_stops"] for d in DESIGNS]
    ax2.bar(x - 0.2, clean, 0.4, color=colors, label="noise-free simulation")
    ax2.bar(x + 0.2, noisy, 0.4, color=colors, alpha=0.45, hatch="//",
            label="≥ 1 noisy trial")
    for xi, (a, b) in enumerate(zip(clean, noisy)):
        ax2.text(xi - 0.2, a, str(a), ha="center", va="bottom", fontsize=8)
        ax2.text(xi + 0.2, b, str(b), ha="center", va="bottom", fontsize=8)
    ax2.set_xticks(x, [labels[d] for d in DESIGNS], rotation=30, ha="right", fontsize=8)
    ax2.set(ylabel="subjects taken past the stops", ylim=(0, n_sub * 1.08),
            title="safety")
    ax2.legend(fontsize=8)
    med = [s[d]["rms_relmse_median"] for d in DESIGNS]
    ax3.bar(x, med, 0.6, color=colors)
    for xi, m in enumerate(med):
        ax3.text(xi, m, f"{m:.3g}", ha="center", va="bottom", fontsize=7)
    ax3.set_xticks(x, [labels[d] for d in DESIGNS], rotation=30, ha="right", fontsize=8)
    ax3.set(ylabel="median over subjects of the RMS relative error",
            title="estimation error (noisy trials)")
    fig.tight_layout()
    fig.savefig(path, dpi=STUDY_DPI)


def errors_figure(per_subject: pd.DataFrame, names, path) -> None:
    """errors.png: per parameter, the subjects' RMS relative errors per design (box plots,
    log scale)."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    from oed.studies.population import designs_of

    labels = DESIGN_LABELS
    DESIGNS = designs_of(per_subject["design"].unique())
    colors = [DESIGN_COLORS[d] for d in DESIGNS]
    p = len(names)
    cols = 4
    rows = -(-p // cols)
    fig = Figure(figsize=(12, 2.6 * rows + 0.6))
    axes = np.atleast_1d(fig.subplots(rows, cols, sharey=True)).ravel()
    for ax, n in zip(axes, names):
        vals = [np.sqrt(per_subject.loc[per_subject["design"] == d, f"relmse_{n}"].dropna()
                        .to_numpy()) for d in DESIGNS]
        bp = ax.boxplot(vals, whis=(5, 95), patch_artist=True, widths=0.6, showfliers=False)
        for patch, col in zip(bp["boxes"], colors):
            patch.set_facecolor(col)
            patch.set_alpha(0.6)
        ax.set_yscale("log")
        ax.set_title(n, fontsize=9)
        ax.set_xticks(range(1, len(DESIGNS) + 1), [""] * len(DESIGNS))
        ax.grid(axis="y", alpha=0.3)
    for ax in axes[p:]:
        ax.axis("off")
    handles = [Patch(facecolor=c, alpha=0.6, label=labels[d]) for d, c in zip(DESIGNS, colors)]
    axes[p if p < axes.size else -1].legend(handles=handles, loc="center", fontsize=8)
    for ax in axes[::cols]:
        ax.set_ylabel("relative RMS error", fontsize=8)
    fig.suptitle("per subject: sqrt(mean over its trials of (estimate / truth - 1)^2); "
                 "boxes: quartiles, whiskers 5-95 % of the subjects", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=STUDY_DPI)


def _worst_usable(v: dict) -> str:
    w = v["worst_usable_subject"]
    if w["criterion"] is None:
        return "none usable | -"
    return f"{w['trace_F']:.4g} | {w['criterion']:.4g} ({w['subjects_usable']} usable)"


def population_readme(summary: dict, names, command: str) -> str:
    s = summary["designs"]
    DESIGNS = list(s)
    st = summary["settings"]
    drawn = f"CV {st['cv']}" if st.get("cv") else st.get("population", "the prior")
    lines = [f"# Population comparison of {st['study']}", "",
             f"`{command}`: {st['subjects']} virtual subjects ({drawn}, seed "
             f"{st['seed']}), {st['prelim_trials']} prelim PRBS trials each (joint fit from "
             f"the nominal), {st['trials']} noisy trials per subject and input (fits started "
             f"at the subject's theta_hat); wall time {st['wall_seconds']:.0f} s with "
             f"{st['workers']} worker(s).", "",
             "Usable: a subject the design keeps inside the stops (noise-free); the worst "
             "usable subject's trace F is the smallest and its criterion the largest over them.",
             "",
             "| design | trace F at truth: median | min | subjects past stops (noise-free) "
             "| subjects with a noisy trial past stops | worst usable subject: trace F | its "
             f"criterion {st['criterion']} | median over subjects of RMS relative error |",
             "|---|---|---|---|---|---|---|---|"]
    for d in DESIGNS:
        v = s[d]
        lines.append(f"| {d} | {v['trace_F']['median']:.4g} | {v['trace_F']['min']:.4g} | "
                     f"{v['subjects_past_stops_clean']} | "
                     f"{v['subjects_with_trial_past_stops']} | {_worst_usable(v)} | "
                     f"{v['rms_relmse_median']:.3g} |")
    lines += ["", "Relative MSE per parameter, mean over subjects of mean over trials of "
              "(estimate / truth - 1)^2:", "",
              "| design | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for d in DESIGNS:
        lines.append(f"| {d} | " + " | ".join(f"{s[d]['relmse_mean'][n]:.3g}" for n in names)
                     + " |")
    c = summary["checks"]
    a, b = c["worst_case_worst_criterion_at_least_local"], \
        c["robust_designs_keep_population_inside_stops"]
    u = c["worst_case_worst_usable_criterion_at_least_local"]
    lines += ["", "Checks of the robust designs:", "",
              f"* robust worst case's worst criterion no worse than the local designs': "
              f"**{'holds' if a['holds'] else 'does not hold'}** (worst J: robust worst case "
              f"{a['robust_worst_case']:.4g}, local nominal {a['local_nominal']:.4g}, local "
              f"theta_hat {a['local_theta_hat']:.4g}; J = {st['criterion']} criterion, lower "
              "is better)",
              f"* no subject past the stops under any robust design: "
              f"**{'holds' if b['holds'] else 'does not hold'}** ("
              + "; ".join(f"{k}: {b[k]['clean']} noise-free, {b[k]['noisy_trials']} with a "
                          "noisy trial" for k in b if k != "holds") + ")",
              f"* the same comparison when a subject taken past the stops (noise-free) gets "
              f"no usable trial: **{'holds' if u['holds'] else 'does not hold'}** (worst J: "
              + ", ".join(f"{k.replace('_', ' ')} " + ("none usable" if u[k] is None else
                                                        f"{u[k]:.4g}")
                          for k in ("robust_worst_case", "local_nominal", "local_theta_hat"))
              + ")", "",
              ""]
    cov = summary.get("coverage")
    if cov:
        lines += [f"Coverage of the population by the prior ({cov['prior']}): the slowest "
                  f"closed-loop pole of the samples is at most {cov['prior_slowest_pole_max']:.3g}"
                  f" 1/s, the subjects' at most {cov['subjects_slowest_pole_max']:.3g} 1/s; "
                  f"{cov['subjects_slower_than_every_sample']} of {st['subjects']} subjects are "
                  "slower (more compliant) than every sample.", ""]
    lines += ["![criterion](criterion.png)", "", "![errors](errors.png)", ""]
    return "\n".join(lines)
