"""``oed table``: the variance tables and figures of the trials, and results/STUDY/README.md."""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from oed.app.config import ESTIMATORS, load_study
from oed.app.stages.common import (TABLE_FILES, assumed_motor, design_theta, read_estimates_csv,
                                   results_dir, stage_inputs)
from oed.experiment.setup import Experiment
from oed.experiment.subject import VirtualSubject
from oed.files.formats import DataError, write_csv, write_json, write_text
from oed.files.outputs import OutputSet, check_output_file, study_sources, \
    verify_set
from oed.reader import read_json
from oed.report.text import results_readme, variance_markdown
from oed.studies.noise_sweep import output_variances, remnant_fraction
from oed.studies.variance import crb_variances, design_bounds, estimator_tables

__all__ = ["run_table"]


def _readme(root, study, variance_md: str) -> str:
    """The text of results/STUDY/README.md, with the design's lines when it ran (a
    malformed design/summary.json is a DataError)."""
    summ = root / "design" / "summary.json"
    design = read_json(summ, "design summary", DataError) if summ.exists() else None
    try:
        return results_readme(study, variance_md, design)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise DataError(f"{summ}: field {exc}: missing or malformed; rerun `oed design "
                        f"{study.source}`") from None


def _predictions(exp, study, kinds, truth, inputs) -> tuple[dict, dict]:
    """Per estimator the Cramer-Rao variances and noise bounds at the truth (the variances
    the Monte-Carlo trials should show; the design's own prediction, at theta_hat, is in
    design/summary.json)."""
    crbs, bounds = {}, {}
    for k in kinds:
        crbs[k], bounds[k] = crb_variances(exp, k, truth, inputs)
    return crbs, bounds


def _inputs_figure(path, est, set_name: str, kind: str, truth, cfg, crb: dict,
                   bound: dict) -> None:
    """table/inputs.png: every fit of the ``kind`` estimator in the set ``set_name`` per
    input, with the predicted +-1 sigma (the sandwich variance when the study simulates
    motor noise, else the Cramer-Rao variance) and the fits at a bound of the box."""
    from oed.report import figures as report

    fits = est[(est["set"] == set_name) & (est["estimator"] == kind)]
    band, label = ((bound["sandwich"], "sandwich, with the motor noise") if bound.get("sandwich")
                   else (crb, "Cramér-Rao, with the motor noise" if kind == "pem"
                         else "Cramér-Rao"))
    report.inputs_figure(fits, truth, cfg.names, path, units=cfg.units, crb_var=band,
                         box=(cfg.lower, cfg.upper), band_label=label)


def _remnants(exp, study, inputs: dict) -> dict | None:
    """{input: the motor noise's share of the output variance under it} at the truth (None
    without motor noise)."""
    if study.motor is None:
        return None
    subject = VirtualSubject.from_study(study, study.theta_true)
    return {k: remnant_fraction(output_variances(subject, exp.model, study.theta_true, u,
                                                 study.T, study.sigma), study.motor.psd)
            for k, u in inputs.items()}


def run_table(study_path, out_dir=None, root="results") -> dict:
    """table/variance.csv, variance.md, variance.png, estimators.png, inputs.png and
    findings.json from trials/estimates.csv: one table per estimator and trial set
    (findings.json: ``{estimator: {set: findings}}``), with the fits at a bound of the
    model's box and the variances the design's own information predicts at theta_hat;
    with the study's lab prior every bound is the posterior one and the tables hold the
    prior's spread beside the estimates' (:func:`oed.studies.variance.variance_table`)."""
    study = load_study(study_path)
    cfg = study.model
    root = results_dir(study_path, root)
    out = Path(out_dir) if out_dir else root / "table"
    outset = OutputSet(out, TABLE_FILES, "oed table", sources=study_sources(study)).reserve()
    check_output_file(root / "README.md", "the results README")
    est_path = root / "trials" / "estimates.csv"
    verify_set(est_path.parent, ("estimates.csv",), "oed trials", study_path)
    est = read_estimates_csv(est_path, cfg.names)
    theta_hat, source = design_theta(study, study_path, None, root.parent)
    # the design's own prediction: its theta_hat and the motor noise it assumed
    exp = Experiment.from_study(study, motor=assumed_motor(study, study_path, root.parent)[0])
    exp.model.check_stable(theta_hat, source, "its Cramer-Rao bounds")
    inputs = stage_inputs(exp, study, study_path, root)
    truth = study.theta_true
    exp.model.check_stable(truth, "the study's virtual subject", "its Cramer-Rao bounds")
    kinds = [k for k in (*study.estimators, *ESTIMATORS) if (est["estimator"] == k).any()]
    kinds = list(dict.fromkeys(kinds))
    crbs, bounds = _predictions(exp, study, kinds, truth, inputs)
    box = (cfg.lower, cfg.upper)
    tables = estimator_tables(est, kinds, cfg, truth, crbs, bounds, study.trials, box=box,
                              design_bound=design_bounds(exp, theta_hat, inputs),
                              prior=study.lab_prior)
    if not tables:
        raise DataError(f"{est_path}: has no rows of the sets 'paper' or 'montecarlo' "
                        "(column 'set'); rerun `oed trials`")
    facts = {k: {} for k in kinds}
    for t in tables:
        facts[t.estimator][t.set_name] = t.findings
    md = variance_markdown(study, source, kinds, tables, _remnants(exp, study, inputs))
    big_set = "montecarlo" if (est["set"] == "montecarlo").any() else "paper"
    big = est[(est["set"] == big_set) & est["converged"].astype(bool)]
    primary = kinds[0]
    readme = _readme(root, study, md)
    from oed.report import figures as report      # matplotlib: only for the stages that draw

    with outset as s:
        write_csv(s.path("variance.csv"), pd.concat([t.table for t in tables],
                                                    ignore_index=True))
        write_text(s.path("variance.md"), md)
        report.variance_figure(big[big["estimator"] == primary], truth, cfg.names,
                               s.path("variance.png"), crb_var=crbs[primary], units=cfg.units)
        report.estimator_figure(big, truth, cfg.names, s.path("estimators.png"),
                                units=cfg.units)
        _inputs_figure(s.path("inputs.png"), est, big_set, primary, truth, cfg,
                       crbs[primary], bounds[primary])
        write_json(s.path("findings.json"), facts)
    write_text(root / "README.md", readme)
    return facts
