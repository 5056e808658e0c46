"""The variance table's statistics on synthetic estimates with known answers."""
from __future__ import annotations

import numpy as np
import pandas as pd
from scipy import stats

from oed.studies.variance import findings, summary_line, to_markdown, variance_table

NAMES, UNITS = ["a", "b", "c"], ["m", "s", ""]
TRUE = np.array([1.0, -2.0, 5.0])


def _estimates(n=400, seed=0):
    """PRBS: unbiased, sd 0.1; u*: sd 0.05, but parameter b biased by +0.3."""
    rng = np.random.default_rng(seed)
    rows = []
    for inp, sd, bias in (("prbs", 0.1, np.zeros(3)), ("optimal", 0.05, np.array([0, 0.3, 0]))):
        x = TRUE + bias + sd * rng.standard_normal((n, 3))
        rows += [{"input": inp, "converged": True, **dict(zip(NAMES, r))} for r in x]
    return pd.DataFrame(rows)


def test_bias_mse_and_bounds():
    est = _estimates()
    crb = {"prbs": np.full(3, 0.01), "optimal": np.full(3, 0.0025)}
    bounds = {"sandwich": {"prbs": np.full(3, 0.01), "optimal": np.full(3, 0.5)},
              "crb_total": {"prbs": np.full(3, 1.0), "optimal": np.full(3, 0.0025)}}
    t = variance_table(est, NAMES, UNITS, TRUE, crb, bounds=bounds)
    for k in ("prbs", "optimal"):
        x = est[est["input"] == k][NAMES].to_numpy()
        half = stats.t.ppf(0.975, len(x) - 1) * x.std(axis=0, ddof=1) / np.sqrt(len(x))
        np.testing.assert_allclose(t[f"bias_{k}_ci_high"] - t[f"bias_{k}_ci_low"], 2 * half)
        np.testing.assert_allclose(t[f"mse_{k}"], ((x - TRUE) ** 2).mean(axis=0))
    np.testing.assert_array_equal(t["sandwich_var_optimal"], 0.5)
    f = findings(t)
    # "not significant" = the t interval covers 0 = scipy's one-sample t-test p > 0.05
    for k in ("prbs", "optimal"):
        x = est[est["input"] == k][NAMES].to_numpy()
        p = stats.ttest_1samp(x - TRUE, 0.0).pvalue
        assert f[f"bias_not_significant_{k}"] == int(np.sum(p > 0.05))
    # the bias of b under u* is 120 standard errors: flagged
    assert not (t["bias_optimal_ci_low"][1] <= 0 <= t["bias_optimal_ci_high"][1])
    # u*'s MSE: a and c 1/4 of the PRBS's (significantly lower), b ~ 9x higher
    assert f["lower_mse"] == 2 and f["significantly_lower_mse"] == 2
    assert f["significantly_higher_mse"] == 1
    # the bounds: the sensor CRB and the sandwich match the PRBS variance, crb_total not
    assert f["crb_inside_ci_prbs"] == 3 and f["sandwich_inside_ci_prbs"] == 3
    assert f["crb_total_inside_ci_prbs"] == 0 and f["sandwich_inside_ci_optimal"] == 0
    line = summary_line(f)
    assert "lower MSE for **2 of 3**" in line and "sandwich" in line
    md = to_markdown(t, "synthetic")
    assert "sandwich var u*" in md and "CRB+motor var PRBS" in md
    assert md.count("**") >= 1                       # the significant bias is bold


def test_mse_ratio_interval_is_reproducible_and_covers():
    est = _estimates(n=100, seed=3)
    crb = {"prbs": np.ones(3), "optimal": np.ones(3)}
    a = variance_table(est, NAMES, UNITS, TRUE, crb)
    b = variance_table(est, NAMES, UNITS, TRUE, crb)
    pd.testing.assert_frame_equal(a, b)                # fixed bootstrap seed: bit for bit
    assert np.all(a["mse_ratio_ci_low"] <= a["mse_ratio"])
    assert np.all(a["mse_ratio"] <= a["mse_ratio_ci_high"])
    # true MSE ratios: a, c: 0.25; b: (0.05^2 + 0.3^2) / 0.1^2 = 9.25
    truth = np.array([0.25, 9.25, 0.25])
    assert np.all((a["mse_ratio_ci_low"] < truth) & (truth < a["mse_ratio_ci_high"]))


def test_robust_statistics_ignore_a_tail():
    """5 % far-off fits inflate the std and the mean, not the median and the MAD-based sd."""
    est = _estimates(n=400, seed=5)
    sel = est.index[(est["input"] == "prbs")][:20]
    est.loc[sel, "a"] = TRUE[0] + 3.0                  # 20 of 400 PRBS fits far off
    crb = {"prbs": np.full(3, 0.01), "optimal": np.full(3, 0.0025)}
    t = variance_table(est, NAMES, UNITS, TRUE, crb)
    x = est[est["input"] == "prbs"]["a"].to_numpy()
    assert t["median_prbs"][0] == np.median(x)
    np.testing.assert_allclose(t["robust_sd_prbs"][0],
                               1.4826 * np.median(np.abs(x - np.median(x))))
    assert np.sqrt(t["var_prbs"][0]) > 5 * 0.1          # the tail dominates the std
    assert abs(t["robust_sd_prbs"][0] - 0.1) < 0.015     # but not the robust sd
    f = findings(t)
    assert f["bias_not_significant_prbs"] <= 2           # the mean of a is pulled off
    assert f["median_bias_not_significant_prbs"] >= 2    # its median hardly moves
