"""The look of every report figure: colours, labels and the matplotlib rc style.

Each figure module (:mod:`oed.report.figures`, :mod:`oed.report.population`,
:mod:`oed.report.sequential`) reads its colours and labels here, so that an input,
a design or an estimator looks the same on every figure.
"""
from __future__ import annotations

__all__ = ["COLORS", "EXTRA_COLORS", "SERIES", "RC_STYLE", "DPI", "INPUT_ORDER", "INPUT_LABELS",
           "SHORT_LABELS", "LEGEND_OUTSIDE", "ESTIMATOR_STYLE", "DESIGN_LABELS",
           "DESIGN_COLORS", "SEQUENTIAL_LABELS", "STUDY_DPI", "input_color", "math_label",
           "unit_text"]

#: Colours shared by all report figures.
COLORS = {
    "prbs": "#8a8a8a",      # grey: the baseline PRBS
    "optimal": "#1450b4",   # strong blue: the optimal input u*
    "a2": "#d9600c",        # orange: the second angle / second series
    "bound": "#b22222",     # dark red: constraint bounds
    "true": "#111111",      # black: true values
    "band": "#9a9a9a",      # grey fill: autocorrelation band
}
#: colours of further inputs and series, in turn
EXTRA_COLORS = ["#2a9d58", "#8e44ad", "#c0392b", "#16a0b5"]
#: the labs' baselines (oed.design.baselines) keep one colour on every figure
COLORS.update({"prts": EXTRA_COLORS[0], "multisine": EXTRA_COLORS[1]})
#: the colours of the series of one panel (Fig. 5: the measured outputs), in turn
SERIES = [COLORS["optimal"], COLORS["a2"], *EXTRA_COLORS]

#: matplotlib rc parameters of the report figures (``matplotlib.rc_context(RC_STYLE)``)
RC_STYLE = {
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "legend.fontsize": 8.5,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "axes.grid": True,
    "grid.alpha": 0.35,
    "grid.linewidth": 0.6,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "legend.framealpha": 0.9,
}
#: resolution of the report figures (dots per inch)
DPI = 150
#: resolution of the population and sequential figures (dots per inch)
STUDY_DPI = 110

#: the inputs every comparison has, in their drawing order
INPUT_ORDER = ("prbs", "optimal")
INPUT_LABELS = {"prbs": "PRBS", "optimal": r"optimal $u^\star$", "prts": "PRTS",
                "multisine": "multisine"}
SHORT_LABELS = {"prbs": "PRBS", "optimal": "optimal", "prts": "PRTS", "multisine": "multisine"}
#: legend to the right of its axes (constrained layout makes room for it)
LEGEND_OUTSIDE = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "borderaxespad": 0.0}

#: estimator styles (hatching is the second cue in grey print)
ESTIMATOR_STYLE = {"linear": {"hatch": "////", "alpha": 0.25,
                              "label": "linear (Padé, linearized)"},
                   "nonlinear": {"hatch": "", "alpha": 0.55, "label": "nonlinear output error"},
                   "pem": {"hatch": "..", "alpha": 0.7, "label": "prediction error (pem)"}}

#: the population comparison's designs (oed.studies.population.DESIGNS): labels, colours
DESIGN_LABELS = {"prbs": "PRBS", "prts": "PRTS", "multisine": "multisine",
                 "local_nominal": "local @ nominal",
                 "local_theta_hat": "local @ own θ̂", "robust_expected": "robust expected",
                 "robust_worst_case": "robust worst case",
                 "prelim_robust": "prelim, then robust @ posterior"}
DESIGN_COLORS = {"prbs": "0.6", "prts": "tab:olive", "multisine": "tab:brown",
                 "local_nominal": "tab:blue", "local_theta_hat": "tab:cyan",
                 "robust_expected": "tab:green", "robust_worst_case": "tab:red",
                 "prelim_robust": "tab:purple"}

#: axis labels of the sequential redesign's metrics ({crit}: the criterion's name)
SEQUENTIAL_LABELS = {"criterion_at_truth": "criterion {crit} at the truth (lower is better)",
                     "rms_rel_error": "RMS relative error of theta_hat (%)"}


def input_color(name: str, others: list[str]) -> str:
    """The colour of input ``name``; ``others``: the further inputs of the figure, in turn."""
    if name in COLORS and name in (*INPUT_ORDER, "prts", "multisine"):
        return COLORS[name]
    return EXTRA_COLORS[others.index(name) % len(EXTRA_COLORS)]


def math_label(name: str) -> str:
    """A math label of an output name: a1 -> alpha_1 style only for Greek names."""
    greek = {"a": r"\alpha", "delta": r"\delta", "tau": r"\tau", "theta": r"\theta"}
    head, _, tail = name.partition("_")
    if name[:-1] in greek and name[-1].isdigit():
        return rf"${greek[name[:-1]]}_{name[-1]}$"
    if name in greek:
        return rf"${greek[name]}$"
    if tail:
        return rf"${head}_{{{tail}}}$"
    return rf"${name}$" if len(name) == 1 else name


def unit_text(text: str) -> str:
    """Unit text for a title: powers as superscripts (``kg m^2`` -> ``kg m²``)."""
    return text.replace("^2", "²").replace("^3", "³").replace("^-1", "⁻¹")
