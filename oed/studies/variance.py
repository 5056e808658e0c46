"""The variance table: estimates under the PRBS vs the optimal input (the paper's Table 1).

Plain pandas/numpy over an estimates frame; no files.  Confidence intervals
on a sample variance use the chi-square law of ``(n - 1) s^2 / sigma^2`` and
on a ratio of two independent sample variances the F law (both assume
normally distributed estimates, which the Cramer-Rao regime implies); on a
bias (mean - truth) Student's t; on the ratio of two mean squared errors a
percentile bootstrap (:data:`BOOTSTRAP` resamples of each input's trials,
fixed seed, so the table is reproducible to the bit).

With a lab's prior (the study's ``lab_prior``) the predicted variances are posterior
bounds, ``(F_prior + F)^-1``, and the table holds per parameter the prior's relative
std beside each input's Monte-Carlo and posterior relative std, and which parameters
the experiment informs (posterior std below :data:`INFORMED_RATIO` times the prior's).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from oed.design.baselines import LABELS as label
from oed.experiment.information import cramer_rao
from oed.experiment.noise import (TotalWhitener, motor_output_covariance, noise_bounds,
                                  total_output_covariance)

__all__ = ["variance_table", "to_markdown", "findings", "baseline_names", "summary_line",
           "crb_variances", "design_bounds", "at_bound", "EstimatorTable", "estimator_tables",
           "TRIAL_SETS", "AT_BOUND_RTOL", "INFORMED_RATIO"]

#: Bootstrap resamples of the MSE-ratio interval, and their seed.
BOOTSTRAP = 2000
_BOOTSTRAP_SEED = 0
#: An estimate is at its box bound within this fraction of the box's width in ln|theta|.
AT_BOUND_RTOL = 1e-6
#: The experiment informs a parameter with a prior when its posterior relative std is
#: below this fraction of the prior's (else the prior alone does, nearly).
INFORMED_RATIO = 0.5


def at_bound(values, lower, upper, rtol: float = AT_BOUND_RTOL) -> np.ndarray:
    """Which estimates lie at a bound of their box.

    The estimator works in ``z = ln(theta / theta_ref)`` and clips into the box, so a fit
    the box stopped ends with ``ln|theta|`` at ``ln|lower|`` or ``ln|upper|`` to rounding.
    An estimate counts as at a bound when ``ln|theta|`` lies within ``rtol`` times the
    box's width ``|ln|upper| - ln|lower||`` of either end (or beyond it).

    Parameters
    ----------
    values : (n, p) or (p,) estimates
    lower, upper : (p,) the box (one sign per parameter, ``lower < upper``)
    rtol : the tolerance, a fraction of the box's log width

    Returns
    -------
    bool array of the shape of ``values``; False for NaN estimates.
    """
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.log(np.abs(np.asarray(values, dtype=float)))
        a, b = np.log(np.abs(lower)), np.log(np.abs(upper))
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    tol = rtol * (hi - lo)
    return (x <= lo + tol) | (x >= hi - tol)


def _var_ci(s2, n, level):
    a = 1.0 - level
    from scipy import stats      # here, not at the top: scipy.stats takes ~0.7 s to import

    lo = (n - 1) * s2 / stats.chi2.ppf(1 - a / 2, n - 1)
    hi = (n - 1) * s2 / stats.chi2.ppf(a / 2, n - 1)
    return lo, hi


def _mse_ratio_ci(x_num, x_den, truth, level):
    """Percentile-bootstrap interval of mse(x_num) / mse(x_den) about ``truth``."""
    if x_num.size < 2 or x_den.size < 2:
        return np.nan, np.nan
    rng = np.random.default_rng(_BOOTSTRAP_SEED)
    a = (x_num - truth) ** 2
    b = (x_den - truth) ** 2
    ia = rng.integers(0, a.size, (BOOTSTRAP, a.size))
    ib = rng.integers(0, b.size, (BOOTSTRAP, b.size))
    with np.errstate(divide="ignore", invalid="ignore"):
        r = a[ia].mean(axis=1) / b[ib].mean(axis=1)
    q = 0.5 * (1.0 - level)
    lo, hi = np.quantile(r, [q, 1.0 - q])
    return float(lo), float(hi)


def _ratio_ci(r, n_num, n_den, level):
    a = 1.0 - level
    from scipy import stats

    lo = r / stats.f.ppf(1 - a / 2, n_num - 1, n_den - 1)
    hi = r / stats.f.ppf(a / 2, n_num - 1, n_den - 1)
    return lo, hi


def variance_table(estimates: pd.DataFrame, names, units, theta_true, crb_var: dict,
                   level: float = 0.95, published: dict | None = None,
                   bounds: dict | None = None, box: tuple | None = None,
                   design_bound: dict | None = None, prior=None) -> pd.DataFrame:
    """Per parameter: true value, mean and variance under each input, ratios and intervals.

    Parameters
    ----------
    estimates : DataFrame with columns ``input`` (prbs|optimal), ``converged`` and one
        column per parameter; only converged fits enter the statistics
    names, units : parameter names and units
    theta_true : (p,) the virtual subject
    crb_var : {'prbs': (p,), 'optimal': (p,), ...} Cramer-Rao variances of one trial;
        further keys (the labs' baselines, e.g. 'prts') add their columns and
        ``ratio_optimal_vs_KEY = var_optimal / var_KEY`` with its interval,
        ``ratio_KEY_vs_prbs`` and ``crb_ratio_optimal_vs_KEY``
    level : confidence level of the intervals
    published : {name: (variance under the PRBS, variance under u*)}, optional
        Variances a publication reports (the reference study: the paper's Table 1,
        given in the study file); their ratio is the ``paper_ratio`` column
    bounds : {bound: {input: (p,)}}, optional
        Further predicted variances of one trial (``crb_total``, ``sandwich``): the
        columns ``{bound}_var_{input}``
    box : (lower (p,), upper (p,)), optional
        The estimator's box (the model file's ``lower``, ``upper``). Adds, per input k,
        ``fits_{k}`` (all its fits, converged or not), ``at_bound_{k}`` (those of them with
        THIS parameter at a bound, :func:`at_bound`) and ``fits_at_bound_{k}`` (those with
        any parameter at a bound; the same in every row). All fits count, not only the
        converged ones: a fit that ends on the box is one a lab must repeat or question,
        whether or not the optimizer called it converged. None: no such columns.
    design_bound : {input: (p,)}, optional
        The Cramer-Rao variances the design's own information predicts at the design's
        theta (:func:`design_bounds`): the columns ``design_bound_var_{input}``
    prior : GaussianPrior, optional
        The lab's prior; ``crb_var`` are then the posterior bounds ``(F_prior + F)^-1``
        (:func:`crb_variances`). Adds the prior's columns (:func:`_prior_columns`).

    Returns
    -------
    DataFrame, one row per parameter; ``ratio = var_optimal / var_prbs``.
    """
    est = estimates[estimates["converged"].astype(bool)]
    groups = {k: est[est["input"] == k] for k in ("prbs", "optimal")}
    # further inputs (the labs' baselines): those with a CRB, in its order
    extra = {k: est[est["input"] == k] for k in crb_var if k not in groups}
    if design_bound is not None:
        bounds = {**(bounds or {}), "design_bound": design_bound}
    hits = _bound_hits(estimates, [*groups, *extra], names, box)
    rows = []
    for i, (name, unit) in enumerate(zip(names, units)):
        row = {"parameter": name, "unit": unit, "true": float(theta_true[i])}
        for k, g in groups.items():
            _input_columns(row, g, k, name, i, crb_var, level, bounds)
            _bound_columns(row, hits, k, i)
        r = row["var_optimal"] / row["var_prbs"]
        row["ratio"] = r
        row["ratio_ci_low"], row["ratio_ci_high"] = (
            _ratio_ci(r, row["n_optimal"], row["n_prbs"], level)
            if row["n_optimal"] > 1 and row["n_prbs"] > 1 else (np.nan, np.nan))
        row["crb_ratio"] = row["crb_var_optimal"] / row["crb_var_prbs"]
        row["mse_ratio"] = row["mse_optimal"] / row["mse_prbs"]
        row["mse_ratio_ci_low"], row["mse_ratio_ci_high"] = _mse_ratio_ci(
            groups["optimal"][name].to_numpy(dtype=float),
            groups["prbs"][name].to_numpy(dtype=float), row["true"], level)
        pv = (published or {}).get(name)
        row["paper_ratio"] = pv[1] / pv[0] if pv else np.nan
        for k in extra:
            _input_columns(row, extra[k], k, name, i, crb_var, level, bounds)
            _bound_columns(row, hits, k, i)
            r = row["var_optimal"] / row[f"var_{k}"]
            row[f"ratio_optimal_vs_{k}"] = r
            row[f"ratio_optimal_vs_{k}_ci_low"], row[f"ratio_optimal_vs_{k}_ci_high"] = (
                _ratio_ci(r, row["n_optimal"], row[f"n_{k}"], level)
                if row["n_optimal"] > 1 and row[f"n_{k}"] > 1 else (np.nan, np.nan))
            row[f"ratio_{k}_vs_prbs"] = row[f"var_{k}"] / row["var_prbs"]
            row[f"crb_ratio_optimal_vs_{k}"] = row["crb_var_optimal"] / row[f"crb_var_{k}"]
        if prior is not None:
            _prior_columns(row, name, [*groups, *extra], prior)
        rows.append(row)
    return pd.DataFrame(rows)


def _prior_columns(row: dict, name: str, inputs: list, prior) -> None:
    """The prior's columns of :func:`variance_table`, into ``row``.

    ``prior_relative_std``: the prior's std of ``ln|theta|`` (about its CV; NaN for a
    parameter without a prior); per input k ``relative_std_{k}`` (the Monte-Carlo std /
    |true|), ``crb_relative_std_{k}`` (the posterior bound's), ``posterior_to_prior_{k}``
    (that over the prior's) and ``informed_by_{k}``: 'experiment' (ratio <
    :data:`INFORMED_RATIO`), 'prior', or 'no prior'.
    """
    std = dict(zip(prior.names, map(float, prior.std))).get(name, np.nan)
    row["prior_relative_std"] = std
    scale = abs(row["true"])
    for k in inputs:
        row[f"relative_std_{k}"] = float(np.sqrt(row[f"var_{k}"])) / scale
        post = float(np.sqrt(row[f"crb_var_{k}"])) / scale
        row[f"crb_relative_std_{k}"] = post
        ratio = post / std if np.isfinite(std) else np.nan
        row[f"posterior_to_prior_{k}"] = ratio
        row[f"informed_by_{k}"] = ("no prior" if not np.isfinite(std) else
                                   "experiment" if ratio < INFORMED_RATIO else "prior")


def _bound_hits(estimates: pd.DataFrame, inputs: list, names, box) -> dict:
    """``{input: (fits, p) bool}``: which estimates of each input's fits (converged or not)
    lie at a bound of ``box`` (:func:`at_bound`); {} without a box."""
    if box is None:
        return {}
    lower, upper = (np.asarray(b, dtype=float).reshape(-1) for b in box)
    p = len(names)
    if lower.shape != (p,) or upper.shape != (p,):
        raise ValueError(f"box: lower and upper must have {p} entries (one per parameter), "
                         f"got {lower.size} and {upper.size}")
    return {k: at_bound(estimates.loc[estimates["input"] == k, list(names)]
                        .to_numpy(dtype=float), lower, upper) for k in inputs}


def _bound_columns(row: dict, hits: dict, k: str, i: int) -> None:
    """The fits of input ``k`` and those at a bound (parameter ``i``, any), into ``row``."""
    if k not in hits:
        return
    h = hits[k]
    row[f"fits_{k}"] = int(h.shape[0])
    row[f"at_bound_{k}"] = int(h[:, i].sum())
    row[f"fits_at_bound_{k}"] = int(h.any(axis=1).sum())


def _input_columns(row: dict, g: pd.DataFrame, k: str, name: str, i: int, crb_var: dict,
                   level: float, bounds: dict | None = None) -> None:
    """Mean, bias, MSE, variance with its interval and the CRB of one input, into ``row``."""
    from scipy import stats

    x = g[name].to_numpy(dtype=float)
    n = x.size
    row[f"n_{k}"] = n
    row[f"mean_{k}"] = float(np.mean(x)) if n else np.nan
    row[f"bias_{k}"] = row[f"mean_{k}"] - row["true"]
    half = stats.t.ppf(0.5 + level / 2, n - 1) * np.std(x, ddof=1) / np.sqrt(n) \
        if n > 1 else np.nan
    row[f"bias_{k}_ci_low"], row[f"bias_{k}_ci_high"] = row[f"bias_{k}"] - half, \
        row[f"bias_{k}"] + half
    row[f"mse_{k}"] = float(np.mean((x - row["true"]) ** 2)) if n else np.nan
    s2 = float(np.var(x, ddof=1)) if n > 1 else np.nan
    row[f"var_{k}"] = s2
    lo, hi = _var_ci(s2, n, level) if n > 1 else (np.nan, np.nan)
    row[f"var_{k}_ci_low"], row[f"var_{k}_ci_high"] = lo, hi
    row[f"crb_var_{k}"] = float(crb_var[k][i])
    # robust statistics: the median and 1.4826 x the median absolute deviation (the std of
    # a normal law), which a tail of far-off fits does not inflate
    row[f"median_{k}"] = float(np.median(x)) if n else np.nan
    row[f"robust_sd_{k}"] = float(1.4826 * np.median(np.abs(x - np.median(x)))) if n else np.nan
    for b, per_input in (bounds or {}).items():
        row[f"{b}_var_{k}"] = float(per_input[k][i]) if k in per_input else np.nan


def baseline_names(table: pd.DataFrame) -> list:
    """The further inputs (the labs' baselines) a variance table compares u* with."""
    return [c[len("ratio_optimal_vs_"):] for c in table.columns
            if c.startswith("ratio_optimal_vs_") and not c.endswith(("_ci_low", "_ci_high"))]


def _inputs_of(table: pd.DataFrame) -> list:
    """The inputs of a variance table: the PRBS, the labs' baselines, u*."""
    return ["prbs", *baseline_names(table), "optimal"]


def _bound_findings(table: pd.DataFrame) -> dict:
    """``{'inputs': {input: {'fits', 'fits_at_bound', 'fits_at_bound_fraction'}}}`` of a
    table with the box's columns (:func:`variance_table` ``box``), else {}: the fits of each
    input, converged or not, and how many of them (and which fraction; None without fits)
    end with any parameter at a bound of the box."""
    out = {}
    for k in _inputs_of(table):
        if f"fits_{k}" not in table.columns:
            continue
        n, m = int(table[f"fits_{k}"].iloc[0]), int(table[f"fits_at_bound_{k}"].iloc[0])
        out[k] = {"fits": n, "fits_at_bound": m,
                  "fits_at_bound_fraction": m / n if n else None}
    return {"inputs": out} if out else {}


def _finite_or_none(x):
    """x with every non-finite float (a statistic of a set with fewer than two converged
    fits) replaced by None, recursively: findings.json holds no NaN."""
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def findings(table: pd.DataFrame) -> dict:
    """Counts a reader needs to judge the claim: where u* lowers the variance, and by how much.

    ``optimal_lower_variance_than_all``: the parameters whose variance under u* is lower than
    under every other input of the table (the PRBS and each lab baseline). With the box's
    columns, ``inputs`` gives per input its fits (converged or not) and those that end with
    any parameter at a bound (``fits_at_bound``, ``fits_at_bound_fraction`` of all fits).
    """
    lower = table["ratio"] < 1
    others = [k for k in _inputs_of(table) if k != "optimal"]
    lowest = np.logical_and.reduce([table["var_optimal"] < table[f"var_{k}"] for k in others])
    sig = table["ratio_ci_high"] < 1
    crb_lower = table["crb_ratio"] < 1
    within = (table["var_prbs_ci_low"] <= table["crb_var_prbs"]) & \
             (table["crb_var_prbs"] <= table["var_prbs_ci_high"])
    within_opt = (table["var_optimal_ci_low"] <= table["crb_var_optimal"]) & \
                 (table["crb_var_optimal"] <= table["var_optimal_ci_high"])
    extra_bounds = sorted({c[:-len("_var_prbs")] for c in table.columns
                           if c.endswith("_var_prbs") and c not in ("crb_var_prbs",)
                           and not c.startswith(("var_", "mean_"))})
    inside = {f"{b}_inside_ci_{k}": int(((table[f"var_{k}_ci_low"] <= table[f"{b}_var_{k}"])
                                        & (table[f"{b}_var_{k}"] <= table[f"var_{k}_ci_high"]))
                                       .sum())
              for b in extra_bounds for k in ("prbs", "optimal")}
    # the median's standard error is sqrt(pi / 2) sigma / sqrt(n) for a normal law
    median_ok = {k: int((np.abs(table[f"median_{k}"] - table["true"])
                         <= 1.96 * np.sqrt(np.pi / 2) * table[f"robust_sd_{k}"]
                         / np.sqrt(table[f"n_{k}"])).sum()) for k in ("prbs", "optimal")}
    unbiased = {k: int(((table[f"bias_{k}_ci_low"] <= 0) & (table[f"bias_{k}_ci_high"] >= 0))
                       .sum()) for k in ("prbs", "optimal")}
    return _finite_or_none({
        "n_parameters": int(len(table)),
        "lower_mse": int((table["mse_ratio"] < 1).sum()),
        "significantly_lower_mse": int((table["mse_ratio_ci_high"] < 1).sum()),
        "significantly_higher_mse": int((table["mse_ratio_ci_low"] > 1).sum()),
        "bias_not_significant_prbs": unbiased["prbs"],
        "bias_not_significant_optimal": unbiased["optimal"],
        "median_bias_not_significant_prbs": median_ok["prbs"],
        "median_bias_not_significant_optimal": median_ok["optimal"],
        "larger_bias": int((table["bias_optimal"].abs() > table["bias_prbs"].abs()).sum()),
        "lower_variance": int(lower.sum()),
        "optimal_lower_variance_than_all": int(lowest.sum()),
        "significantly_lower": int(sig.sum()),
        "crb_predicts_lower": int(crb_lower.sum()),
        "median_ratio": float(np.median(table["ratio"])),
        "geometric_mean_ratio": float(np.exp(np.mean(np.log(table["ratio"])))),
        "crb_inside_ci_prbs": int(within.sum()),
        "crb_inside_ci_optimal": int(within_opt.sum()),
        **inside,
        "paper_lower_variance": int((table["paper_ratio"] < 1).sum()),
        **({"lab_baselines": {k: {
            "optimal_lower_variance": int((table[f"ratio_optimal_vs_{k}"] < 1).sum()),
            "optimal_significantly_lower": int((table[f"ratio_optimal_vs_{k}_ci_high"] < 1).sum()),
            "median_ratio_optimal_vs": float(np.median(table[f"ratio_optimal_vs_{k}"])),
            "crb_predicts_optimal_lower": int((table[f"crb_ratio_optimal_vs_{k}"] < 1).sum()),
            "lower_variance_than_prbs": int((table[f"ratio_{k}_vs_prbs"] < 1).sum()),
            "median_ratio_vs_prbs": float(np.median(table[f"ratio_{k}_vs_prbs"])),
        } for k in baseline_names(table)}} if baseline_names(table) else {}),
        **_bound_findings(table),
        **_prior_findings(table),
    })


def _prior_findings(table: pd.DataFrame) -> dict:
    """``{'lab_prior': ...}`` of a table with the prior's columns (:func:`variance_table`
    ``prior``), else {}: per input the parameters with a prior that the experiment informs
    (posterior relative std < :data:`INFORMED_RATIO` x the prior's) and those the prior
    alone does."""
    if "prior_relative_std" not in table.columns:
        return {}
    with_prior = table["prior_relative_std"].notna()
    by = {w: {k: table.loc[table[f"informed_by_{k}"] == w, "parameter"].tolist()
              for k in _inputs_of(table)} for w in ("experiment", "prior")}
    return {"lab_prior": {
        "parameters": table.loc[with_prior, "parameter"].tolist(),
        "informed_ratio": INFORMED_RATIO,
        "informed_by_experiment": by["experiment"], "informed_by_prior": by["prior"],
        "bounds": "posterior: (F_prior + F)^-1 at the truth"}}


def summary_line(f: dict) -> str:
    """The one line a lab reads first (from :func:`findings`)."""
    n = f["n_parameters"]
    return (f"u* gives a lower MSE for **{f['lower_mse']} of {n}** parameters "
            f"({f['significantly_lower_mse']} significantly, {f['significantly_higher_mse']} "
            f"significantly higher); the bias is not significant for "
            f"{f['bias_not_significant_prbs']} (PRBS) and {f['bias_not_significant_optimal']} "
            f"(u*) of {n} (of the median: {f['median_bias_not_significant_prbs']} and "
            f"{f['median_bias_not_significant_optimal']}); the Cramer-Rao variance lies "
            f"inside the 95 % interval of the "
            f"Monte-Carlo variance for {f['crb_inside_ci_prbs']} (PRBS) and "
            f"{f['crb_inside_ci_optimal']} (u*)"
            + "".join(f"; the {_BOUND_WORDS.get(b, b)} for {f[f'{b}_inside_ci_prbs']} (PRBS) "
                      f"and {f[f'{b}_inside_ci_optimal']} (u*)"
                      for b in _BOUND_WORDS if f"{b}_inside_ci_prbs" in f)
            + _prior_clause(f) + ".")


def _prior_clause(f: dict) -> str:
    """The summary line's clause on a lab's prior ('' without one)."""
    lp = f.get("lab_prior")
    if not lp:
        return ""
    k = len(lp["parameters"])
    return (f"; of the {k} parameters with a lab prior u* informs "
            f"{len(lp['informed_by_experiment']['optimal'])} (the PRBS "
            f"{len(lp['informed_by_experiment']['prbs'])}), the prior alone the rest")


#: How the summary line names the further bounds of :func:`variance_table`.
_BOUND_WORDS = {"crb_total": "Cramer-Rao variance with the motor noise's output covariance",
                "sandwich": "estimator's predicted (sandwich) variance",
                "design_bound": "Cramer-Rao variance the design predicted at its own theta"}


def to_markdown(table: pd.DataFrame, title: str, published_source: str = "") -> str:
    """A readable Markdown table (no extra dependency)."""
    cols = [("parameter", "param"), ("true", "true"), ("bias_prbs", "bias PRBS (95% CI)"),
            ("var_prbs", "var PRBS"), ("bias_optimal", "bias u* (95% CI)"),
            ("var_optimal", "var u*"),
            ("ratio", "ratio u*/PRBS"), ("ratio_ci", "95% CI"), ("crb_ratio", "CRB ratio"),
            ("mse_ratio", "MSE ratio (95% CI)"),
            ("crb_var_prbs", "CRB var PRBS"), ("crb_var_optimal", "CRB var u*"),
            ("paper_ratio", "paper ratio")]
    has_paper = bool(table["paper_ratio"].notna().any())
    if not has_paper:
        cols = cols[:-1]
    for b, head in (("crb_total", "CRB+motor"), ("sandwich", "sandwich")):
        if f"{b}_var_prbs" in table.columns:
            at = len(cols) - (1 if has_paper else 0)
            cols[at:at] = [(f"{b}_var_prbs", f"{head} var PRBS"),
                           (f"{b}_var_optimal", f"{head} var u*")]
    lines = [f"### {title}", "", "| " + " | ".join(h for _, h in cols) + " |",
             "|" + "|".join("---" for _ in cols) + "|"]
    for _, r in table.iterrows():
        cells = []
        for key, _ in cols:
            if key == "parameter":
                cells.append(f"{r['parameter']} ({r['unit']})" if r["unit"] else r["parameter"])
            elif key == "ratio_ci":
                cells.append(f"[{r['ratio_ci_low']:.3g}, {r['ratio_ci_high']:.3g}]")
            elif key in ("bias_prbs", "bias_optimal"):
                sig = not (r[f"{key}_ci_low"] <= 0 <= r[f"{key}_ci_high"])
                cell = (f"{r[key]:.3g} [{r[f'{key}_ci_low']:.3g}, {r[f'{key}_ci_high']:.3g}]")
                cells.append(f"**{cell}**" if sig else cell)
            elif key == "mse_ratio":
                cells.append(f"{r['mse_ratio']:.3g} [{r['mse_ratio_ci_low']:.3g}, "
                             f"{r['mse_ratio_ci_high']:.3g}]")
            else:
                cells.append(f"{r[key]:.4g}")
        lines.append("| " + " | ".join(cells) + " |")
    n = int(table["n_prbs"].iloc[0]), int(table["n_optimal"].iloc[0])
    pem = "estimator" in table.columns and (table["estimator"] == "pem").all()
    noise = ("with the sensor and the motor noise's output covariance: the prediction-error "
             "estimator's bound" if pem else "sensor noise only")
    lines += ["", f"{n[0]} PRBS and {n[1]} optimal-input fits (converged only). ratio = variance "
              "under u* / variance under the PRBS (< 1: u* is better); CRB = Cramer-Rao variance "
              f"of one trial predicted by F at the virtual subject ({noise}); CRB+motor = the same with "
              "the output covariance the motor noise adds (through the linearized loop); "
              "sandwich = the output-error estimator's predicted variance under that noise; bias = mean - true value, bold where its "
              "95 % interval excludes 0; MSE ratio = mean squared error about the "
              "true value (variance + bias^2), u* / PRBS, with a bootstrap 95 % interval"
              + (f"; paper ratio = {published_source or 'the published variances'}."
                 if has_paper else ".")]
    extra = baseline_names(table)
    if extra:
        lines += ["", _baselines_markdown(table, extra)]
    else:
        lines += ["", _spread_markdown(table, ["prbs", "optimal"])]
    if "prior_relative_std" in table.columns:
        lines += ["", _prior_markdown(table, _inputs_of(table))]
    return "\n".join(lines) + "\n"


def _prior_markdown(table: pd.DataFrame, inputs: list) -> str:
    """Per parameter the lab prior's relative std beside each input's Monte-Carlo and
    posterior relative std, and whether the experiment or only the prior informs it."""
    def num(v) -> str:
        return f"{v:.3g}" if np.isfinite(v) else ""

    heads = ["param", "prior rel std",
             *[f"{h} {label.get(k, k)}" for k in inputs
               for h in ("MC rel std", "posterior rel std", "informed by")]]
    lines = ["The lab's prior beside the spread of the MAP estimates:", "",
             "| " + " | ".join(heads) + " |", "|" + "|".join("---" for _ in heads) + "|"]
    for _, r in table.iterrows():
        cells = [r["parameter"], num(r["prior_relative_std"])]
        for k in inputs:
            cells += [num(r[f"relative_std_{k}"]), num(r[f"crb_relative_std_{k}"]),
                      "" if r[f"informed_by_{k}"] == "no prior" else r[f"informed_by_{k}"]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines + ["", (
        "prior rel std = the lab prior's std of ln|theta| (about its CV; empty: no prior); "
        "MC rel std = the std of the estimates / |true value|; posterior rel std = the "
        "Cramer-Rao bound with the prior's information, sqrt((F_prior + F)^-1) / |true| "
        "(every CRB of this table is that posterior bound); informed by = 'experiment' "
        f"where the posterior std is below {INFORMED_RATIO:g} x the prior's, else 'prior'. "
        "At one fixed subject the MAP estimates spread less than the posterior bound "
        "where the prior dominates: the prior's share of the posterior is no noise of "
        "these trials, it shows as a bias towards the prior median instead.")])


def _baselines_markdown(table: pd.DataFrame, extra: list) -> str:
    """The variances under every input side by side, with u* against each lab baseline."""
    heads = ["param", "var PRBS", *[f"var {label.get(k, k)}" for k in extra], "var u*",
             *[f"u*/{label.get(k, k)} (95% CI)" for k in extra],
             *[f"CRB u*/{label.get(k, k)}" for k in extra]]
    lines = ["The labs' baselines (each at its largest feasible amplitude) beside the PRBS "
             "and u*:", "", "| " + " | ".join(heads) + " |", "|" + "|".join("---" for _ in heads)
             + "|"]
    for _, r in table.iterrows():
        cells = [r["parameter"], f"{r['var_prbs']:.4g}",
                 *[f"{r[f'var_{k}']:.4g}" for k in extra], f"{r['var_optimal']:.4g}",
                 *[f"{r[f'ratio_optimal_vs_{k}']:.3g} [{r[f'ratio_optimal_vs_{k}_ci_low']:.3g}, "
                   f"{r[f'ratio_optimal_vs_{k}_ci_high']:.3g}]" for k in extra],
                 *[f"{r[f'crb_ratio_optimal_vs_{k}']:.3g}" for k in extra]]
        lines.append("| " + " | ".join(cells) + " |")
    counts = ", ".join(f"{int(table[f'n_{k}'].iloc[0])} {label.get(k, k)}" for k in extra)
    lines += ["", f"{counts} fits (converged only); u*/X = variance under u* / variance under "
              "X (< 1: u* is better); CRB u*/X = the Cramer-Rao prediction of that ratio.",
              "", _spread_markdown(table, ["prbs", *extra, "optimal"])]
    return "\n".join(lines)


def _spread_markdown(table: pd.DataFrame, inputs: list) -> str:
    """Per input the robust spread, the fits at a bound of the box and the variance the
    design predicted (the last two when the table has their columns)."""
    at = all(f"at_bound_{k}" in table.columns for k in inputs)
    design = all(f"design_bound_var_{k}" in table.columns for k in inputs)
    def num(v) -> str:
        return f"{v:.4g}" if np.isfinite(v) else "–"

    groups = [("robust var", lambda r, k: num(r[f"robust_sd_{k}"] ** 2))]
    if at:
        groups.append(("at bound", lambda r, k: f"{int(r[f'at_bound_{k}'])}"))
    if design:
        groups.append(("design CRB var", lambda r, k: num(r[f"design_bound_var_{k}"])))
    heads = ["param", *[f"{g} {label.get(k, k)}" for g, _ in groups for k in inputs]]
    lines = ["Spread per input" + (", fits at a bound of the box" if at else "")
             + (" and the design's own prediction" if design else "") + ":", "",
             "| " + " | ".join(heads) + " |", "|" + "|".join("---" for _ in heads) + "|"]
    for _, r in table.iterrows():
        lines.append("| " + " | ".join([r["parameter"], *[cell(r, k) for _, cell in groups
                                                           for k in inputs]]) + " |")
    notes = ["robust var = (1.4826 x the median absolute deviation)^2, the variance of a "
             "normal law of that spread: a tail of far-off fits inflates var, hardly this"]
    if at:
        fits = ", ".join(f"{label.get(k, k)} {int(table[f'fits_at_bound_{k}'].iloc[0])} of "
                         f"{int(table[f'fits_{k}'].iloc[0])}" for k in inputs)
        notes.append(f"at bound = the fits (all, converged or not) with this parameter at a "
                     f"bound of the box (ln|theta| closer to an end than {AT_BOUND_RTOL:g} of "
                     f"the box's width in ln|theta|, or past it); with any parameter at a "
                     f"bound: {fits}")
    if design:
        notes.append("design CRB var = the Cramer-Rao variance of one trial that the "
                     "design's own information predicts at the theta the design used "
                     "(its linearized maps, with the noise of its information.noise)")
    return "\n".join(lines + ["", "; ".join(notes) + "."])


# ------------------------------------------------------------------ the tables of `oed table`
#: the trial sets of trials/estimates.csv (column ``set``), in the table's order
TRIAL_SETS = ("paper", "montecarlo")


def crb_variances(exp, kind: str, theta, inputs: dict) -> tuple:
    """Predicted variances of one trial per input, at theta, for the ``kind`` estimator.

    Returns ``(crb, bounds)``: ``crb = {input: (p,)}`` the Cramer-Rao variances from
    the Fisher information of the estimator's model (the linearized maps, or the
    nonlinear closed loop along its trajectory), sensor noise only -- for ``kind =
    'pem'`` with the subject's full output covariance (``F_tot``, the bound of that
    estimator; ``bounds`` is then empty); ``bounds`` =
    ``{'crb_total': {...}, 'sandwich': {...}}`` when the study simulates motor noise:
    the Cramer-Rao variances with the output covariance the motor noise adds
    (:func:`oed.experiment.noise.fisher_total`) and the estimator's asymptotic variance under
    it (:func:`oed.experiment.noise.sandwich`), from the same sensitivities.
    """
    study = exp.study
    Fp = _prior_information(study, theta)
    pred = exp.predictor() if kind in ("nonlinear", "pem") else None
    tot = None
    if study.motor is not None:
        motor = motor_output_covariance(exp.model, theta, study.T, study.N, study.motor)
        tot = total_output_covariance(study.Sigma, study.N, motor,
                                      len(exp.model.measured))
    if kind == "pem":
        # the prediction-error estimator's bound: F_tot of the subject's own noise
        white = TotalWhitener(tot, len(exp.model.measured))
        return {name: np.diag(cramer_rao(_plus(white.fisher(pred.sensitivity(theta, u)), Fp), theta,
                                         study.scaling).covariance)
                for name, u in inputs.items()}, {}
    crb, bounds = {}, {"crb_total": {}, "sandwich": {}} if tot is not None else {}
    # the output-error estimators whiten by the sensor noise alone
    at = exp.maps.at(theta) if pred is None else None
    for name, u in inputs.items():
        F = pred.fim(theta, u) if pred is not None else at.fim(u, sensor_only=True)
        crb[name] = np.diag(cramer_rao(_plus(F, Fp), theta, study.scaling).covariance)
        if tot is not None:
            S = at.sensitivity(u) if pred is None else pred.sensitivity(theta, u)
            nb = noise_bounds(S, theta, study.Sigma, tot, study.scaling)
            total, sand = _posterior_noise(nb, theta, study)
            bounds["crb_total"][name] = np.diag(total)
            bounds["sandwich"][name] = np.diag(sand)
    return crb, bounds


def _prior_information(study, theta) -> np.ndarray | None:
    """The study's lab prior's information at theta in its scaling, or None without one."""
    prior = getattr(study, "lab_prior", None)
    return None if prior is None else prior.information(np.asarray(theta, dtype=float),
                                                        study.scaling)


def _plus(F, Fp):
    """F + Fp, or F itself when Fp is None (no prior: the bounds are F's, to the bit)."""
    return F if Fp is None else F + Fp


def _posterior_noise(nb, theta, study) -> tuple:
    """(``crb_total``, ``sandwich``) covariances (raw) of the MAP estimator under the
    study's lab prior: ``(F_tot + F_prior)^-1`` and ``A^-1 B A^-1`` with ``A = F_sensor +
    F_prior`` and the output-error meat ``B = F_sensor Cov_sandwich F_sensor``; without a
    prior ``nb.total`` and ``nb.sandwich``."""
    prior = getattr(study, "lab_prior", None)
    if prior is None:
        return nb.total, nb.sandwich
    theta = np.asarray(theta, dtype=float)

    def inv(M):             # the equilibrated inverse of a raw (p, p) matrix
        return cramer_rao(M, theta, "none").covariance

    Fp = prior.fisher_absolute(theta)
    Fs = inv(nb.sensor)
    Ai = inv(Fs + Fp)
    sand = Ai @ Fs @ nb.sandwich @ Fs @ Ai
    return inv(inv(nb.total) + Fp), 0.5 * (sand + sand.T)


def design_bounds(exp, theta, inputs: dict) -> dict:
    """The Cramer-Rao variances of one trial per input that the design's own information
    predicts at the design's theta (its linearized maps, whitened as the study's
    ``information.noise`` says: with the assumed motor noise under 'total').

    Parameters
    ----------
    exp : oed.experiment.setup.Experiment of the study
    theta : (p,) the design's theta (theta_hat)
    inputs : {input: (N,) signal}

    Returns
    -------
    {input: (p,) variances}: ``diag(cramer_rao(F(u), theta, scaling).covariance)`` with
    ``F(u) = exp.maps.at(theta).fim(u)``, plus the study's lab prior's information when it
    has one (the posterior bound, as the design's criterion).
    """
    at = exp.maps.at(theta)
    Fp = _prior_information(exp.study, theta)
    return {k: np.diag(cramer_rao(_plus(at.fim(u), Fp), theta, exp.study.scaling).covariance)
            for k, u in inputs.items()}


@dataclass
class EstimatorTable:
    """The variance table of one estimator and trial set, and what it finds.

    Attributes
    ----------
    estimator : the estimator's name; set_name : 'paper' or 'montecarlo'
    title : what the set is (the Markdown table's title)
    table : the table (:func:`variance_table`, with the columns ``table`` and ``estimator``
        in front)
    findings : :func:`findings` of it
    """

    estimator: str
    set_name: str
    title: str
    table: pd.DataFrame
    findings: dict


def estimator_tables(est: pd.DataFrame, kinds: list, model, truth, crbs: dict, bounds: dict,
                     trials, box: tuple | None = None,
                     design_bound: dict | None = None, prior=None) -> list:
    """The variance tables of each estimator ``kinds`` and trial set of ``est``.

    Parameters
    ----------
    est : trials/estimates.csv (columns ``estimator``, ``set``, ``input``, the parameters)
    kinds : the estimators, in order
    model : the model file (parameter names and units)
    truth : (p,) the virtual subject
    crbs, bounds : per estimator, :func:`crb_variances` at the truth
    trials : the study's trials section (set sizes, published variances)
    box : (lower, upper) of the estimator (the model file's), optional: the at-bound
        columns of :func:`variance_table`
    design_bound : {input: (p,)}, optional: :func:`design_bounds` at the design's theta
        (the same for every estimator)
    prior : GaussianPrior, optional: the lab's prior (the prior columns of
        :func:`variance_table`)

    Returns
    -------
    list of EstimatorTable, per estimator its sets in :data:`TRIAL_SETS` order (empty
    sets left out)
    """
    titles = {"paper": f"{trials.paper_trials} trials each (as the paper's Table 1)",
              "montecarlo": f"{trials.monte_carlo} Monte-Carlo trials each"}
    out = []
    for kind in kinds:
        ek = est[est["estimator"] == kind]
        for set_name in TRIAL_SETS:
            sub = ek[ek["set"] == set_name]
            if sub.empty:
                continue
            t = variance_table(sub, model.names, model.units, truth, crbs[kind],
                               published=trials.published, bounds=bounds[kind], box=box,
                               design_bound=design_bound, prior=prior)
            t.insert(0, "estimator", kind)
            t.insert(0, "table", set_name)
            out.append(EstimatorTable(kind, set_name, titles[set_name], t, findings(t)))
    return out

