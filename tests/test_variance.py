"""The variance table's statistics on synthetic estimates with known answers."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from oed.studies.variance import (at_bound, design_bounds, estimator_tables, findings,
                                  summary_line, to_markdown, variance_table)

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


# ------------------------------------------------------------------ fits at a bound of the box
LOWER, UPPER = np.array([0.5, -4.0, 1.0]), np.array([2.0, -1.0, 10.0])


def _row(inp, values=None, converged=True, seed=0):
    """One fit near the truth (1 % noise, far inside the box), ``values`` overriding."""
    x = TRUE * (1.0 + 0.01 * np.random.default_rng(seed).standard_normal(3))
    row = {"input": inp, "converged": converged, **dict(zip(NAMES, x))}
    row.update(values or {})
    return row


def _bound_estimates():
    """Fits whose counts at a bound are known by construction (all fits count, the
    unconverged too): PRBS a 2, b 1, c 2, any 4 of 8; u* b 1, c 1, any 2 of 6; PRTS none."""
    rows = [_row("prbs", {"a": 2.0}),                              # a at its upper bound
            _row("prbs", {"b": -4.0, "c": 1.0}),                   # b and c at a bound
            _row("prbs", {"c": 10.0 * (1 - 1e-8)}),                # c, within the tolerance
            _row("prbs", {"a": 2.0 * (1 - 1e-4)}),                 # near, not at the bound
            _row("prbs", {"a": 0.5}, converged=False),             # a, an unconverged fit
            *[_row("prbs", seed=s) for s in range(1, 4)],
            _row("optimal", {"b": -1.0}),                          # b at |upper| = 1
            _row("optimal", {"c": 11.0}),                          # c past the box
            *[_row("optimal", seed=s) for s in range(10, 14)],
            _row("prts", {"a": np.nan}, converged=False),          # a failed fit: no bound
            *[_row("prts", seed=s) for s in range(20, 24)]]
    return pd.DataFrame(rows)


def test_at_bound_tolerance_is_relative_to_the_log_width():
    w = np.log(4.0)                                     # the box of a: [0.5, 2], ln 4 wide
    a = np.array([2.0 * np.exp(-0.9e-6 * w), 2.0 * np.exp(-1.1e-6 * w),
                  0.5 * np.exp(0.9e-6 * w), 0.5 * np.exp(1.1e-6 * w), 2.5, 0.4, np.nan, 1.0])
    hit = at_bound(np.column_stack([a, np.full(a.size, -2.0)]), LOWER[:2], UPPER[:2])
    assert hit[:, 0].tolist() == [True, False, True, False, True, True, False, False]
    assert not hit[:, 1].any()                          # b = -2 inside [-4, -1]
    assert at_bound([-4.0 * (1 - 1e-9)], [-4.0], [-1.0]).all()   # negative: ln|theta|


def test_fits_at_a_bound_per_input_and_parameter():
    est = _bound_estimates()
    crb = {k: np.full(3, 1e-4) for k in ("prbs", "optimal", "prts")}
    t = variance_table(est, NAMES, UNITS, TRUE, crb, box=(LOWER, UPPER))
    assert t["at_bound_prbs"].tolist() == [2, 1, 2]
    assert t["at_bound_optimal"].tolist() == [0, 1, 1]
    assert t["at_bound_prts"].tolist() == [0, 0, 0]
    assert (t["fits_prbs"] == 8).all() and (t["n_prbs"] == 7).all()   # all fits vs converged
    assert (t["fits_at_bound_prbs"] == 4).all() and (t["fits_at_bound_optimal"] == 2).all()
    f = findings(t)
    assert f["inputs"] == {
        "prbs": {"fits": 8, "fits_at_bound": 4, "fits_at_bound_fraction": 0.5},
        "optimal": {"fits": 6, "fits_at_bound": 2, "fits_at_bound_fraction": 2 / 6},
        "prts": {"fits": 5, "fits_at_bound": 0, "fits_at_bound_fraction": 0.0}}
    md = to_markdown(t, "bounds")
    assert "at bound PRBS | at bound PRTS | at bound u*" in md
    assert "| a | " in md and "with any parameter at a bound: PRBS 4 of 8, PRTS 0 of 5, u* 2 of 6" in md
    # without a box (the callers before it): no such columns, no such findings
    t0 = variance_table(est, NAMES, UNITS, TRUE, crb)
    assert not [c for c in t0.columns if "bound" in c or c.startswith("fits_")]
    assert "inputs" not in findings(t0) and "at bound" not in to_markdown(t0, "no box")


def test_the_box_must_match_the_parameters():
    with pytest.raises(ValueError, match="box"):
        variance_table(_bound_estimates(), NAMES, UNITS, TRUE,
                       {k: np.ones(3) for k in ("prbs", "optimal")}, box=(LOWER[:2], UPPER))


# ------------------------------------------------------------------ u* against every input
def _four_inputs(n=400, seed=7):
    """sd per parameter a, b, c: PRBS 0.1; PRTS 0.02, 0.2, 0.2; multisine 0.2, 0.2, 0.04;
    u* 0.05: u* is the lowest of all for b only, below the PRBS for all three."""
    rng = np.random.default_rng(seed)
    sds = {"prbs": [0.1] * 3, "prts": [0.02, 0.2, 0.2], "multisine": [0.2, 0.2, 0.04],
           "optimal": [0.05] * 3}
    rows = [{"input": k, "converged": True, **dict(zip(NAMES, r))}
            for k, sd in sds.items() for r in TRUE + np.array(sd) * rng.standard_normal((n, 3))]
    return pd.DataFrame(rows)


def test_optimal_lower_than_all_other_inputs():
    crb = {k: np.ones(3) for k in ("prbs", "optimal", "prts", "multisine")}
    f = findings(variance_table(_four_inputs(), NAMES, UNITS, TRUE, crb))
    assert f["lower_variance"] == 3
    assert f["lab_baselines"]["prts"]["optimal_lower_variance"] == 2
    assert f["lab_baselines"]["multisine"]["optimal_lower_variance"] == 2
    assert f["optimal_lower_variance_than_all"] == 1
    # with only the PRBS to beat it is the count of lower variances
    two = _four_inputs()
    two = two[two["input"].isin(["prbs", "optimal"])]
    f2 = findings(variance_table(two, NAMES, UNITS, TRUE, {"prbs": crb["prbs"],
                                                           "optimal": crb["optimal"]}))
    assert f2["optimal_lower_variance_than_all"] == f2["lower_variance"] == 3


# ------------------------------------------------------------------ the design's own bound
class _At:
    def __init__(self, F):
        self.F = F

    def fim(self, u):
        return self.F[u]


def _fake_experiment(F: dict, scaling: str, seen: list):
    """The pieces of an Experiment design_bounds reads: maps.at(theta).fim(u), study.scaling."""
    maps = SimpleNamespace(at=lambda theta: seen.append(np.array(theta)) or _At(F))
    return SimpleNamespace(maps=maps, study=SimpleNamespace(scaling=scaling))


def test_design_bounds_are_the_cramer_rao_variances_at_the_design_theta():
    rng = np.random.default_rng(2)
    A = rng.standard_normal((3, 3))
    F = {"prbs": A @ A.T + 3 * np.eye(3), "optimal": np.diag([4.0, 9.0, 16.0])}
    hat = np.array([1.5, -3.0, 4.0])
    seen = []
    d = design_bounds(_fake_experiment(F, "relative", seen), hat, {k: k for k in F})
    np.testing.assert_array_equal(seen[0], hat)            # at the design's theta
    # relative scaling: F is of ln theta, Cov(theta) = diag(theta) F^-1 diag(theta)
    np.testing.assert_allclose(d["optimal"], hat ** 2 / np.array([4.0, 9.0, 16.0]), rtol=1e-12)
    np.testing.assert_allclose(d["prbs"], np.diag(np.linalg.inv(F["prbs"])) * hat ** 2,
                               rtol=1e-10)
    raw = design_bounds(_fake_experiment(F, "none", []), hat, {"optimal": "optimal"})
    np.testing.assert_allclose(raw["optimal"], 1 / np.array([4.0, 9.0, 16.0]), rtol=1e-12)


def test_design_bound_and_box_reach_every_estimator_table():
    est = pd.concat([_bound_estimates().assign(estimator=k) for k in ("linear", "nonlinear")])
    est["set"] = "montecarlo"
    est = est[est["input"].isin(["prbs", "optimal"])]
    model = SimpleNamespace(names=NAMES, units=UNITS)
    trials = SimpleNamespace(paper_trials=10, monte_carlo=200, published={})
    crb = {k: {"prbs": np.full(3, 1e-4), "optimal": np.full(3, 1e-4)}
           for k in ("linear", "nonlinear")}
    design = {"prbs": np.array([1.0, 2.0, 3.0]), "optimal": np.array([0.5, 1.0, 1.5])}
    tabs = estimator_tables(est, ["linear", "nonlinear"], model, TRUE, crb,
                            {"linear": {}, "nonlinear": {}}, trials, box=(LOWER, UPPER),
                            design_bound=design)
    assert [(t.estimator, t.set_name) for t in tabs] == [("linear", "montecarlo"),
                                                         ("nonlinear", "montecarlo")]
    for t in tabs:
        np.testing.assert_array_equal(t.table["design_bound_var_prbs"], design["prbs"])
        np.testing.assert_array_equal(t.table["design_bound_var_optimal"], design["optimal"])
        assert t.table["at_bound_prbs"].tolist() == [2, 1, 2]
        assert "design_bound_inside_ci_prbs" in t.findings
        md = to_markdown(t.table, "design")
        assert "design CRB var PRBS | design CRB var u*" in md
        assert "robust var PRBS | robust var u*" in md
        assert "Cramer-Rao variance the design predicted" in summary_line(t.findings)
    # the robust variance in the Markdown is robust_sd squared
    r = tabs[0].table.iloc[0]
    assert f"| a | {r['robust_sd_prbs'] ** 2:.4g} | {r['robust_sd_optimal'] ** 2:.4g} | 2 | 0 " \
           f"| 1 | 0.5 |" in to_markdown(tabs[0].table, "design")


def test_a_set_with_one_converged_fit_gives_json_findings_and_prose():
    """A lab baseline with a single converged fit has no variance: its ratios are None in
    findings.json (never NaN) and 'n/a' in the prose."""
    from oed.files.formats import json_text
    from oed.report.text import _findings_lines
    est = _four_inputs(n=6)
    prts = est.index[est["input"] == "prts"]
    est.loc[prts[1:], "converged"] = False
    crb = {k: np.ones(3) for k in ("prbs", "optimal", "prts", "multisine")}
    f = findings(variance_table(est, NAMES, UNITS, TRUE, crb))
    assert f["lab_baselines"]["prts"]["median_ratio_optimal_vs"] is None
    assert "NaN" not in json_text({"f": f}, "findings.json")
    text = "".join(_findings_lines("pem", "paper", f))
    assert "median ratio n/a" in text


# ------------------------------------------------------------------ a lab's prior
def _lab_prior():
    """A prior on a (CV 0.2) and b (CV 0.01), none on c."""
    from oed.population.gaussian import GaussianPrior
    return GaussianPrior.independent(NAMES, {"a": (1.1, 0.2), "b": (-2.0, 0.01)}, "test")


def test_prior_columns_beside_the_monte_carlo_and_posterior_spread():
    """prior_relative_std = sqrt(ln(1 + cv^2)) (empty for c); the Monte-Carlo and posterior
    relative std are sd / |true|; 'experiment' where the posterior std is below half the
    prior's (a under u*: 0.08 / 0.198), 'prior' where not (a under the PRBS: 0.15 / 0.198;
    b: 0.0095 / 0.01), 'no prior' for c."""
    est = _estimates()
    # posterior CRB variances: a rel std 0.08 (u*) / 0.15 (PRBS), b 0.0095, c 0.01
    crb = {"prbs": np.array([0.15 ** 2, (0.0095 * 2) ** 2, (0.01 * 5) ** 2]),
           "optimal": np.array([0.08 ** 2, (0.0095 * 2) ** 2, (0.01 * 5) ** 2])}
    prior = _lab_prior()
    t = variance_table(est, NAMES, UNITS, TRUE, crb, prior=prior)
    sd = np.sqrt(np.log1p(np.array([0.2, 0.01]) ** 2))
    np.testing.assert_allclose(t["prior_relative_std"][:2], sd, rtol=1e-12)
    assert np.isnan(t["prior_relative_std"][2])
    for k in ("prbs", "optimal"):
        x = est[est["input"] == k][NAMES].to_numpy()
        np.testing.assert_allclose(t[f"relative_std_{k}"], x.std(axis=0, ddof=1) / np.abs(TRUE),
                                   rtol=1e-12)
        np.testing.assert_allclose(t[f"crb_relative_std_{k}"], np.sqrt(crb[k]) / np.abs(TRUE),
                                   rtol=1e-12)
    assert t["informed_by_optimal"].tolist() == ["experiment", "prior", "no prior"]
    assert t["informed_by_prbs"].tolist() == ["prior", "prior", "no prior"]
    np.testing.assert_allclose(t["posterior_to_prior_optimal"][:2], [0.08 / sd[0], 0.0095 / sd[1]],
                               rtol=1e-12)
    f = findings(t)["lab_prior"]
    assert f["parameters"] == ["a", "b"] and f["informed_ratio"] == 0.5
    assert f["informed_by_experiment"] == {"prbs": [], "optimal": ["a"]}
    assert f["informed_by_prior"] == {"prbs": ["a", "b"], "optimal": ["b"]}
    assert "of the 2 parameters with a lab prior u* informs 1 (the PRBS 0)" in \
        summary_line(findings(t))
    md = to_markdown(t, "prior")
    assert "| param | prior rel std | MC rel std PRBS | posterior rel std PRBS |" in md
    row_c = next(line for line in md.splitlines() if line.startswith("| c |  | "))
    assert row_c.endswith("|  |")                       # c: no prior, no flag
    row_a = next(line for line in md.splitlines() if line.startswith("| a | 0.198 | "))
    cells = [c.strip() for c in row_a.strip("|").split("|")]
    assert cells[3:5] == ["0.15", "prior"] and cells[6:8] == ["0.08", "experiment"]
    # without a prior: none of these columns, findings or lines (the table as before)
    t0 = variance_table(est, NAMES, UNITS, TRUE, crb)
    assert not [c for c in t0.columns if "prior" in c or c.startswith("relative_std")]
    assert "lab_prior" not in findings(t0) and "lab's prior" not in to_markdown(t0, "x")
    assert "lab prior" not in summary_line(findings(t0))


def _fake_linear_experiment(F: dict, scaling: str, prior):
    """An Experiment as crb_variances reads it for the linear estimator, sensor noise only."""
    class At(_At):
        def fim(self, u, sensor_only=False):
            return self.F[u]
    maps = SimpleNamespace(at=lambda theta, **kw: At(F))
    return SimpleNamespace(maps=maps, study=SimpleNamespace(scaling=scaling, lab_prior=prior,
                                                            motor=None))


@pytest.mark.parametrize("scaling", ["relative", "none"])
def test_cramer_rao_bounds_become_posterior_bounds(scaling):
    """With a lab prior crb_variances and design_bounds are diag((F + F_prior)^-1) (raw),
    F_prior = diag(1/std^2) on ln|theta| (absolute: divided by theta_i theta_j)."""
    from oed.studies.variance import crb_variances
    rng = np.random.default_rng(4)
    A = rng.standard_normal((3, 3))
    F = {"prbs": A @ A.T + 2 * np.eye(3), "optimal": np.diag([40.0, 90.0, 160.0])}
    prior = _lab_prior()
    th = np.array([1.2, -2.5, 4.0])
    Fp = np.diag(np.append(1.0 / prior.std ** 2, 0.0))
    if scaling == "none":
        Fp = Fp / np.outer(th, th)
    exp = _fake_linear_experiment(F, scaling, prior)
    crb, bounds = crb_variances(exp, "linear", th, {k: k for k in F})
    d = design_bounds(exp, th, {k: k for k in F})
    assert bounds == {}
    for k in F:
        cov = np.linalg.inv(F[k] + Fp)
        if scaling == "relative":
            cov = cov * np.outer(th, th)
        np.testing.assert_allclose(crb[k], np.diag(cov), rtol=1e-10)
        np.testing.assert_allclose(d[k], np.diag(cov), rtol=1e-10)
    plain, _ = crb_variances(_fake_linear_experiment(F, scaling, None), "linear", th,
                             {"optimal": "optimal"})
    assert np.all(crb["optimal"][:2] < plain["optimal"][:2])
    assert crb["optimal"][2] == pytest.approx(plain["optimal"][2], rel=1e-12)  # no prior on c


def test_map_sandwich_and_total_bound_under_motor_noise():
    """Under motor noise the MAP estimator's bounds: (S^T Sigma_tot^-1 S + F_p)^-1 and the
    sandwich A^-1 S^T W Sigma_tot W S A^-1, A = S^T W S + F_p, W = I / sigma^2 (dense)."""
    from oed.experiment.noise import noise_bounds
    from oed.studies.variance import _posterior_noise
    rng = np.random.default_rng(8)
    n, sigma = 40, 0.05
    S = rng.standard_normal((n, 3)) * np.array([1.0, 3.0, 0.2])
    G = rng.standard_normal((n, n)) * 0.02
    tot = sigma ** 2 * np.eye(n) + G @ G.T
    th = np.array([1.2, -2.5, 4.0])
    prior = _lab_prior()
    nb = noise_bounds(S, th, sigma, tot, "none", channels=1)
    total, sand = _posterior_noise(nb, th, SimpleNamespace(lab_prior=prior))
    Fp = np.diag(np.append(1.0 / prior.std ** 2, 0.0)) / np.outer(th, th)
    Ai = np.linalg.inv(S.T @ S / sigma ** 2 + Fp)
    np.testing.assert_allclose(sand, Ai @ (S.T @ tot @ S / sigma ** 4) @ Ai, rtol=1e-8)
    np.testing.assert_allclose(total, np.linalg.inv(S.T @ np.linalg.solve(tot, S) + Fp),
                               rtol=1e-8)
    t0, s0 = _posterior_noise(nb, th, SimpleNamespace(lab_prior=None))
    assert t0 is nb.total and s0 is nb.sandwich
