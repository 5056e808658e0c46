"""The text of the results: what the command line prints and the Markdown the stages write.

* :func:`model_text`, :func:`fim_text`, :func:`design_text`, :func:`sequential_text`,
  :func:`population_text` -- the one-screen reports of `oed model`, `oed fim`,
  `oed design`, `oed sequential --replicates R` and `oed population`;
* :func:`variance_markdown` -- table/variance.md of `oed table`;
* :func:`results_readme` -- results/STUDY/README.md.

Every function takes the dicts the stages return (or write as JSON) and returns a string.
"""
from __future__ import annotations

from oed.design.baselines import LABELS
from oed.studies.variance import summary_line, to_markdown

__all__ = ["model_text", "fim_text", "design_text", "sequential_text", "population_text",
           "variance_markdown", "results_readme", "design_lines"]


# ------------------------------------------------------------------ command-line reports
def model_text(r: dict) -> str:
    """`oed model`: the states, outputs, poles (1/s) and DC gains of :func:`model_report`."""
    lines = [f"model {r['model']}: {len(r['states'])} states {r['states']}",
             f"outputs {r['outputs']}", "poles (1/s):"]
    lines += [f"  {re:+.6g} {im:+.6g}j" for re, im in r["poles"]]
    lines.append(f"DC gain from {r['inputs'][0]}: " +
                 ", ".join(f"{k} {v:.4g}" for k, v in r["dc_gain"].items()))
    return "\n".join(lines)


def fim_text(r: dict) -> str:
    """`oed fim`: trace and log det F and the Cramer-Rao standard deviations."""
    lines = [f"Fisher information of {r['input']} ({r['estimator']} model; N = {r['N']}, "
             f"T = {r['T']} s, sigma = {r['sigma']}, scaling = {r['scaling']})",
             f"trace F = {r['trace']:.6g}   log det F = "
             + (f"{r['logdet']:.6g}" if r["logdet"] is not None else
                f"-inf (rank {r['rank']} of {len(r['parameters'])}: not identifiable)")]
    if r["logdet"] is None:
        return "\n".join(lines)
    lines.append("Cramer-Rao standard deviations:")
    for name in r["parameters"]:
        lines.append(f"  {name:>4}: {r['theta'][name]:>10.4g}  +- {r['crb_std'][name]:.4g} "
                     f"({100 * r['crb_relative_std'][name]:.3g} %)")
    return "\n".join(lines)


def design_text(s: dict) -> str:
    """`oed design`: the design's status, its ratios and violations (design/summary.json)."""
    lines = [f"design ({s['solver']}): {s['status']} after {s['iterations']} iterations, "
             f"{s['seconds']:.2f} s",
             *([f"criterion {s['criterion']} (minimized): {s['J0']:.4g} at the PRBS, "
                f"{s['J_opt']:.4g} at u*{_noise_words(s)}"] if s.get("criterion", "T") != "T"
               else []),
             f"trace F ratio vs PRBS {s['ratio']:.4g}; vs the largest feasible PRBS scaling "
             f"(x{s['scaled_prbs']['alpha']:.3g}, bound by {s['scaled_prbs']['binding']}) "
             f"{s['ratio_vs_scaled_prbs']:.4g}",
             "max violation: " + ", ".join(f"{k} {v:.2g}" for k, v in s["max_violation"].items())]
    w = s.get("warm_start")
    if w and w.get("used"):
        lines.append(f"warm start: the design on the linear limits ({w['status']} after "
                     f"{w['iterations']} iterations, {w['seconds']:.2f} s) x {w['alpha']:.4g}, "
                     f"J {w['J_start']:.4g} -> {w['J_scaled']:.4g}")
    elif w:
        lines.append("warm start: not used (" + (
            "the start is outside the linear limits)" if w["status"] ==
            "start_outside_linear_limits" else "the scaled design is no better than the start)"))
    if s.get("multistart") and s["multistart"]["starts"] > 1:
        ms = s["multistart"]
        lines.append(f"multistart: {ms['starts']} starts, ratios "
                     + ", ".join(f"{r:.4g}" for r in ms["ratios"])
                     + f" (best: {ms['best_label']}; spread {ms['spread']:.3g})")
    if s["qcqp"]:
        q = s["qcqp"]
        lines.append(f"QCQP (Ipopt): {q['status']} after {q['iterations']} iterations, "
                     f"{q['seconds']:.2f} s, ratio {q['ratio']:.4g}, max violation "
                     f"{max(q['max_violation'].values()):.2g}")
    return "\n".join(lines)


def _round_cells(mc: dict, m: str, k: float, j: int, n: int) -> list:
    """The cells of round ``j`` of metric ``m`` (scaled by ``k``): per strategy its mean and
    interval, then (rounds >= 1) per pair the paired difference and its wins."""
    cells = []
    for st, v in mc["per_strategy"].items():
        d = v[m]
        ci = (f" [{k * d['low'][j]:.4g}, {k * d['high'][j]:.4g}]"
              if d["low"][j] is not None else "")
        cells.append(f"{st} {k * d['mean'][j]:.4g}{ci}")
    if j > 0:
        for p, v in mc["paired"].items():
            d = v[m]
            ci = (f" [{k * d['low'][j - 1]:+.3g}, {k * d['high'][j - 1]:+.3g}]"
                  if d["low"][j - 1] is not None else "")
            cells.append(f"{p} {k * d['mean'][j - 1]:+.3g}{ci} wins "
                         f"{d['wins'][j - 1]}/{n}")
    return cells


def sequential_text(s: dict) -> str:
    """The Monte-Carlo of `oed sequential --replicates R` per round, as a lab reads it."""
    mc = s["monte_carlo"]
    n, conf = mc["replicates"], round(100 * mc["confidence"])
    lines = [f"sequential redesign, criterion {s['criterion']}: {n} replicates (paired noise "
             f"seeds), mean [{conf} % interval]; differences sequential - other, < 0: "
             "sequential better, wins of n"]
    for m, label, k in (("criterion_at_truth", f"criterion {s['criterion']} at the truth", 1),
                        ("rms_rel_error", "RMS relative error (%)", 100)):
        lines.append(f"{label}:")
        for j, t in enumerate(mc["trials"]):
            lines.append(f"  {t} trials: " + "; ".join(_round_cells(mc, m, k, j, n)))
    lines.append("trials past the stops (rounds >= 1): " + ", ".join(
        f"{st} {v['trials']} of {v['of']}" for st, v in mc["trials_past_stops"].items())
        + f"; round-0 PRBS {mc['round0_past_stops']['trials']} of "
          f"{mc['round0_past_stops']['of']}")
    return "\n".join(lines)


def population_text(s: dict) -> str:
    """`oed population`: one line per design (trace F at the truth, the subjects past the
    stops, the worst usable subject's trace F, the median RMS relative error), after the
    settings and checks (printed as JSON)."""
    return "\n".join(
        f"{d:>18}: trace F at truth median {v['trace_F']['median']:.4g}, min "
        f"{v['trace_F']['min']:.4g}; past stops {v['subjects_past_stops_clean']} "
        f"(noise-free), {v['subjects_with_trial_past_stops']} (noisy trials) of "
        f"{v['subjects']}; worst usable subject's trace F "
        + ("none" if v["worst_usable_subject"]["trace_F"] is None else
           f"{v['worst_usable_subject']['trace_F']:.4g}")
        + f"; median RMS relative error {v['rms_relmse_median']:.3g}"
        for d, v in s["designs"].items())


# ------------------------------------------------------------------ the variance table
def _g(x) -> str:
    """A ratio of the findings, or 'n/a' where it is None (fewer than two converged fits)."""
    return "n/a" if x is None else f"{x:.3g}"


def _findings_lines(kind: str, set_name: str, f: dict) -> list:
    """The prose of one table's findings (``f``: :func:`oed.studies.variance.findings`)."""
    lines = [f"**Summary ({kind} estimator, {set_name}):** " + summary_line(f) + "\n",
             f"u* lowers the variance of {f['lower_variance']} of {f['n_parameters']} "
             f"parameters ({f['significantly_lower']} with the 95 % interval of the "
             f"ratio below 1); the Cramer-Rao bound predicts "
             f"{f['crb_predicts_lower']}; median ratio {_g(f['median_ratio'])}; the "
             f"bias is larger under u* for {f['larger_bias']}.\n"]
    for k, b in f.get("lab_baselines", {}).items():
        lines.append(f"Against the {LABELS.get(k, k)}: u* lowers the variance of "
                     f"{b['optimal_lower_variance']} of {f['n_parameters']} parameters "
                     f"({b['optimal_significantly_lower']} significantly; the Cramer-Rao "
                     f"bound predicts {b['crb_predicts_optimal_lower']}), median ratio "
                     f"{_g(b['median_ratio_optimal_vs'])}; the {LABELS.get(k, k)} itself "
                     f"has a lower variance than the PRBS for "
                     f"{b['lower_variance_than_prbs']} (median ratio "
                     f"{_g(b['median_ratio_vs_prbs'])}).\n")
    if f.get("lab_baselines"):
        lines.append(f"u* has a lower variance than every other input for "
                     f"{f['optimal_lower_variance_than_all']} of {f['n_parameters']} "
                     "parameters.\n")
    if f.get("inputs"):
        lines.append("Fits that end with a parameter at a bound of the box (of all fits, "
                     "converged or not): " + ", ".join(
                         f"{LABELS.get(k, k)} {v['fits_at_bound']} of {v['fits']}"
                         + (f" ({100 * v['fits_at_bound_fraction']:.3g} %)"
                            if v["fits_at_bound_fraction"] is not None else "")
                         for k, v in f["inputs"].items()) + ".\n")
    return lines


def variance_markdown(study, source: str, kinds: list, tables: list,
                      remnant: dict | None = None) -> str:
    """table/variance.md: per estimator and trial set its table and findings.

    Parameters
    ----------
    study : oed.app.config.StudyConfig
    source : where the fits' start theta_hat came from
    kinds : the estimators with estimates, in order (a heading each when more than one)
    tables : list of :class:`oed.studies.variance.EstimatorTable`
    remnant : {input: fraction}, optional: the motor noise's share of the output variance
        under each input (:func:`oed.studies.noise_sweep.remnant_fraction`)
    """
    tr = study.trials
    md = [f"# Variance of the estimates: {study.name}", "",
          f"Virtual subject theta_true = "
          f"{tr.truth.describe(study.model.names)}; fits start at "
          f"theta_hat ({source}). The predicted variances (Cramer-Rao, and "
          f"with motor noise the sandwich) are at the truth, from the "
          f"sensitivities of each estimator's model.", ""]
    if study.motor is not None:
        unit = study.model.motor_noise_unit
        md += [f"Motor noise of the subject: {study.motor.describe(unit or '')} "
               f"({study.motor.std(study.T):.3g} {unit or ''} per sample held over T)"
               + ("; its remnant, the share of the output variance it causes: "
                  + ", ".join(f"{LABELS.get(k, k)} {100 * v:.2g} %" for k, v in remnant.items())
                  if remnant else "") + ".", ""]
    for kind in kinds:
        if len(kinds) > 1:
            md += [f"## The {kind} estimator", ""]
        for t in (t for t in tables if t.estimator == kind):
            md.append(to_markdown(t.table, f"{t.title}, {kind} estimator", tr.published_source))
            md += _findings_lines(kind, t.set_name, t.findings)
    return "\n".join(md)


# ------------------------------------------------------------------ results/STUDY/README.md
def design_lines(s: dict) -> list:
    """The README lines of a design summary (design/summary.json)."""
    sp = s["scaled_prbs"]
    lines = ["## Input design", "",
             f"- trace F(u*) / trace F(PRBS) = **{s['ratio']:.3f}** ({s['solver']}, "
             f"{s['iterations']} iterations, {s['seconds']:.2f} s, {s['status']}); "
             f"design theta: {s['theta_source']}",
             f"- largest feasible PRBS scaling x{sp['alpha']:.3f} (bound by "
             f"{sp['binding']}); u* vs that scaled PRBS: "
             f"**{s['ratio_vs_scaled_prbs']:.3f}**",
             "- max violation: " + ", ".join(f"{k} {v:.2g}"
                                             for k, v in s["max_violation"].items()),
             "- active samples: " + ", ".join(f"{k} {v}" for k, v in s["active"].items())]
    if s.get("criterion", "T") != "T":
        lines.insert(3, f"- criterion {s['criterion']} (minimized): {s['J0']:.4g} at the PRBS, "
                        f"**{s['J_opt']:.4g}** at u*" + _noise_words(s))
    if s.get("lab_prior"):
        lp = s["lab_prior"]
        ratio = lp["trace_ratio_prior_to_data_opt"]
        lines.insert(3, f"- the lab's prior on {', '.join(lp['parameters'])} is part of the "
                        "design's information (F_prior + F(u); every J and trace F above "
                        "includes it): trace F_prior / trace F(u*) = "
                        + ("n/a" if ratio is None else f"**{ratio:.3g}**"))
    if s.get("qcqp"):
        q = s["qcqp"]
        lines.append(f"- Ipopt QCQP baseline: ratio {q['ratio']:.3f} (vs scaled PRBS "
                     f"{q['ratio_vs_scaled_prbs']:.3f}), {q['iterations']} iterations, "
                     f"{q['seconds']:.1f} s, {q['status']}, max violation "
                     f"{max(q['max_violation'].values()):.2g}")
    for k, b in s.get("lab_baselines", {}).items():
        lines.append(f"- {LABELS.get(k, k)} at its largest feasible amplitude "
                     f"{b['amplitude']:.3g} (bound by {b['binding']}, crest factor "
                     f"{b['crest_factor']:.3g}): trace F / trace F(PRBS) = "
                     f"**{b['ratio']:.3f}**; u* vs it: **{b['ratio_optimal_vs']:.3f}**")
    lines += ["", "![Fig. 4](design/figure4.png)", "", "![Fig. 5](design/figure5.png)", ""]
    if s.get("lab_baselines"):
        lines += ["![the compared inputs](design/baselines.png)", ""]
    return lines


def _noise_words(s: dict) -> str:
    """How the design's information treated the noise (design/summary.json)."""
    info = s.get("information_noise") or {}
    m = info.get("motor_noise")
    if info.get("noise") != "total" or not m:
        return ""
    return (f", of the information with the sensor and the motor noise (its spectral "
            f"density {m['psd']:.4g}, from {m['source']})")


def results_readme(study, variance_md: str, design_summary: dict | None = None) -> str:
    """The text of results/STUDY/README.md: what the run found, figures and table.

    ``design_summary``: design/summary.json when the design ran (its lines come first);
    a malformed one raises KeyError, TypeError, ValueError or IndexError.
    """
    lines = [f"# Results of the study `{study.name}`", "",
             f"Written by `oed table` from the files of this directory (`make all "
             f"STUDY={study.source}`); regenerate them rather than editing by hand.", ""]
    if design_summary is not None:
        lines += design_lines(design_summary)
    lines += ["## Identification", "", "![estimates](table/variance.png)", "",
              "![the estimators against the truth](table/estimators.png)", "",
              "![the estimates under each input](table/inputs.png)", "",
              variance_md.replace("# Variance of the estimates", "## Variance of the estimates")]
    return "\n".join(lines) + "\n"
