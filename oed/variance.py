"""The variance table: estimates under the PRBS vs the optimal input (the paper's Table 1).

Plain pandas/numpy over an estimates frame; no files.  Confidence intervals
on a sample variance use the chi-square law of ``(n - 1) s^2 / sigma^2`` and
on a ratio of two independent sample variances the F law (both assume
normally distributed estimates, which the Cramer-Rao regime implies).
"""
from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import stats

__all__ = ["variance_table", "to_markdown", "findings"]

def _var_ci(s2, n, level):
    a = 1.0 - level
    lo = (n - 1) * s2 / stats.chi2.ppf(1 - a / 2, n - 1)
    hi = (n - 1) * s2 / stats.chi2.ppf(a / 2, n - 1)
    return lo, hi


def _ratio_ci(r, n_num, n_den, level):
    a = 1.0 - level
    lo = r / stats.f.ppf(1 - a / 2, n_num - 1, n_den - 1)
    hi = r / stats.f.ppf(a / 2, n_num - 1, n_den - 1)
    return lo, hi


def variance_table(estimates: pd.DataFrame, names, units, theta_true, crb_var: dict,
                   level: float = 0.95, published: dict | None = None) -> pd.DataFrame:
    """Per parameter: true value, mean and variance under each input, ratios and intervals.

    Parameters
    ----------
    estimates : DataFrame with columns ``input`` (prbs|optimal), ``converged`` and one
        column per parameter; only converged fits enter the statistics
    names, units : parameter names and units
    theta_true : (p,) the virtual subject
    crb_var : {'prbs': (p,), 'optimal': (p,)} Cramer-Rao variances of one trial
    level : confidence level of the intervals
    published : {name: (variance under the PRBS, variance under u*)}, optional
        Variances a publication reports (the reference study: the paper's Table 1,
        given in the study file); their ratio is the ``paper_ratio`` column

    Returns
    -------
    DataFrame, one row per parameter; ``ratio = var_optimal / var_prbs``.
    """
    est = estimates[estimates["converged"].astype(bool)]
    groups = {k: est[est["input"] == k] for k in ("prbs", "optimal")}
    rows = []
    for i, (name, unit) in enumerate(zip(names, units)):
        row = {"parameter": name, "unit": unit, "true": float(theta_true[i])}
        for k, g in groups.items():
            x = g[name].to_numpy(dtype=float)
            n = x.size
            row[f"n_{k}"] = n
            row[f"mean_{k}"] = float(np.mean(x)) if n else np.nan
            row[f"bias_{k}"] = row[f"mean_{k}"] - row["true"]
            row[f"mse_{k}"] = float(np.mean((x - row["true"]) ** 2)) if n else np.nan
            s2 = float(np.var(x, ddof=1)) if n > 1 else np.nan
            row[f"var_{k}"] = s2
            lo, hi = _var_ci(s2, n, level) if n > 1 else (np.nan, np.nan)
            row[f"var_{k}_ci_low"], row[f"var_{k}_ci_high"] = lo, hi
            row[f"crb_var_{k}"] = float(crb_var[k][i])
        r = row["var_optimal"] / row["var_prbs"]
        row["ratio"] = r
        row["ratio_ci_low"], row["ratio_ci_high"] = (
            _ratio_ci(r, row["n_optimal"], row["n_prbs"], level)
            if row["n_optimal"] > 1 and row["n_prbs"] > 1 else (np.nan, np.nan))
        row["crb_ratio"] = row["crb_var_optimal"] / row["crb_var_prbs"]
        row["mse_ratio"] = row["mse_optimal"] / row["mse_prbs"]
        pv = (published or {}).get(name)
        row["paper_ratio"] = pv[1] / pv[0] if pv else np.nan
        rows.append(row)
    return pd.DataFrame(rows)


def findings(table: pd.DataFrame) -> dict:
    """Counts a reader needs to judge the claim: where u* lowers the variance, and by how much."""
    lower = table["ratio"] < 1
    sig = table["ratio_ci_high"] < 1
    crb_lower = table["crb_ratio"] < 1
    within = (table["var_prbs_ci_low"] <= table["crb_var_prbs"]) & \
             (table["crb_var_prbs"] <= table["var_prbs_ci_high"])
    within_opt = (table["var_optimal_ci_low"] <= table["crb_var_optimal"]) & \
                 (table["crb_var_optimal"] <= table["var_optimal_ci_high"])
    return {
        "n_parameters": int(len(table)),
        "lower_mse": int((table["mse_ratio"] < 1).sum()),
        "larger_bias": int((table["bias_optimal"].abs() > table["bias_prbs"].abs()).sum()),
        "lower_variance": int(lower.sum()),
        "significantly_lower": int(sig.sum()),
        "crb_predicts_lower": int(crb_lower.sum()),
        "median_ratio": float(np.median(table["ratio"])),
        "geometric_mean_ratio": float(np.exp(np.mean(np.log(table["ratio"])))),
        "crb_inside_ci_prbs": int(within.sum()),
        "crb_inside_ci_optimal": int(within_opt.sum()),
        "paper_lower_variance": int((table["paper_ratio"] < 1).sum()),
    }


def to_markdown(table: pd.DataFrame, title: str, published_source: str = "") -> str:
    """A readable Markdown table (no extra dependency)."""
    cols = [("parameter", "param"), ("true", "true"), ("mean_prbs", "mean PRBS"),
            ("var_prbs", "var PRBS"), ("mean_optimal", "mean u*"), ("var_optimal", "var u*"),
            ("ratio", "ratio u*/PRBS"), ("ratio_ci", "95% CI"), ("crb_ratio", "CRB ratio"),
            ("mse_ratio", "MSE ratio"),
            ("crb_var_prbs", "CRB var PRBS"), ("crb_var_optimal", "CRB var u*"),
            ("paper_ratio", "paper ratio")]
    has_paper = bool(table["paper_ratio"].notna().any())
    if not has_paper:
        cols = cols[:-1]
    lines = [f"### {title}", "", "| " + " | ".join(h for _, h in cols) + " |",
             "|" + "|".join("---" for _ in cols) + "|"]
    for _, r in table.iterrows():
        cells = []
        for key, _ in cols:
            if key == "parameter":
                cells.append(f"{r['parameter']} ({r['unit']})" if r["unit"] else r["parameter"])
            elif key == "ratio_ci":
                cells.append(f"[{r['ratio_ci_low']:.3g}, {r['ratio_ci_high']:.3g}]")
            else:
                cells.append(f"{r[key]:.4g}")
        lines.append("| " + " | ".join(cells) + " |")
    n = int(table["n_prbs"].iloc[0]), int(table["n_optimal"].iloc[0])
    lines += ["", f"{n[0]} PRBS and {n[1]} optimal-input fits (converged only). ratio = variance "
              "under u* / variance under the PRBS (< 1: u* is better); CRB = Cramer-Rao variance "
              "of one trial predicted by F at theta_hat; MSE ratio = mean squared error about the "
              "true value (variance + bias^2), u* / PRBS"
              + (f"; paper ratio = {published_source or 'the published variances'}."
                 if has_paper else ".")]
    return "\n".join(lines) + "\n"
