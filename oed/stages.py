"""Pipeline stages: files in, files out (the output contract of the spec).

Each stage is a plain function over a study file that computes everything
first and only then writes its files (each atomically), so a failed stage
never leaves a half-written result.  The CLI subcommands of the same names
are thin wrappers registered at the bottom of this module.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from .config import load_study, load_theta
from .design import (QCQPOptions, SCPOptions, build_problem, scaled_baseline, solve_qcqp,
                     successive_qp)
from .experiment import Experiment
from .io import write_csv, write_input_csv, write_json
from .signals import autocorr

__all__ = ["results_dir", "design_theta", "run_design"]

log = logging.getLogger(__name__)


def results_dir(study_path, root="results") -> Path:
    """results/<study file stem>/"""
    return Path(root) / Path(study_path).stem


def design_theta(study, study_path, spec=None):
    """The parameter vector a design uses, and where it came from.

    ``spec``: 'nominal', a JSON file, or None = results/STUDY/prelim/theta_hat.json
    when it exists, else the model's nominal values.
    """
    if spec is None:
        hat = results_dir(study_path) / "prelim" / "theta_hat.json"
        if hat.exists():
            log.info("design theta: %s", hat)
            return load_theta(str(hat), study.model), str(hat)
        log.info("design theta: the model's nominal values (no %s yet)", hat)
        return study.model.nominal.copy(), "nominal"
    log.info("design theta: %s", spec)
    return load_theta(spec, study.model), str(spec)


def _block(res, trF_prbs, scaled) -> dict:
    s = res.summary()
    s["J_opt"] = s.pop("J")
    s["trace_F_opt"] = s.pop("trace_F")
    s["trace_F_prbs"] = trF_prbs
    s["ratio_vs_scaled_prbs"] = s["trace_F_opt"] / scaled["trace_F"]
    return s


def run_design(study_path, theta_spec=None, out_dir=None, solver=None, qcqp=None) -> dict:
    """Optimize the input of a study and write design/ (input, history, summary, figures).

    Parameters
    ----------
    study_path : path of the study YAML
    theta_spec : 'nominal', a JSON file, or None (see :func:`design_theta`)
    out_dir : output directory (default results/STUDY/design)
    solver : override of design.solver ('qpoases' | 'osqp')
    qcqp : override of design.qcqp_baseline (run the Ipopt QCQP too)

    Returns
    -------
    dict : the summary written to summary.json
    """
    from . import report

    study = load_study(study_path)
    theta, source = design_theta(study, study_path, theta_spec)
    out = Path(out_dir) if out_dir else results_dir(study_path) / "design"
    exp = Experiment.from_study(study)
    at = exp.maps.at(theta)
    u_prbs = exp.baseline()
    problem = build_problem(at, study.design, u_prbs)
    problem.check_start()
    d = study.design
    opts = SCPOptions(solver=solver or d.solver, step_bound=d.step_bound,
                      stop_tolerance=d.stop_tolerance, max_iterations=d.max_iterations)
    res = successive_qp(problem, opts)
    scaled = scaled_baseline(problem)
    summary = {
        "study": str(study_path), "theta_source": source,
        "theta": dict(zip(study.model.names, theta)),
        "criterion": problem.criterion.name, "scaling": study.scaling, "sigma": study.sigma,
        "N": study.N, "T": study.T, "model_build_seconds": exp.build_seconds,
        **_block(res, res.trace_F0, scaled),
        "scaled_prbs": {k: scaled[k] for k in ("alpha", "binding", "trace_F", "J", "alphas")},
        "constraints": problem.constraints.report(res.u),
    }
    run_qcqp = d.qcqp_baseline if qcqp is None else qcqp
    if run_qcqp and problem.criterion.name == "T":
        q = solve_qcqp(problem, QCQPOptions())
        summary["qcqp"] = _block(q, q.trace_F0, scaled)
    else:
        summary["qcqp"] = None

    # figures and tables, all computed before anything is written
    t = exp.times
    hist = pd.DataFrame(res.history, columns=["iteration", "J", "trace_F", "step",
                                              "max_autocorr_violation", "seconds"])
    y_opt = at.outputs(res.u)
    y_prbs = at.outputs(u_prbs)
    lags = np.arange(1, d.max_lag + 1)
    out.mkdir(parents=True, exist_ok=True)
    write_input_csv(out / "input.csv", res.u, study.T)
    write_input_csv(out / "baseline.csv", u_prbs, study.T)
    write_csv(out / "history.csv", hist)
    report.figure4(t, res.u, u_prbs, hist, out / "figure4.png", input_limit=d.input_limit)
    report.figure5(t + study.T, y_opt, d.output_limits, lags, autocorr(res.u, d.max_lag),
                   autocorr(u_prbs, d.max_lag), d.beta, out / "figure5.png", y_prbs=y_prbs)
    write_json(out / "summary.json", summary)
    log.info("design: trace F ratio %.4g (vs scaled PRBS %.4g) in %d iterations, %.2f s -> %s",
             summary["ratio"], summary["ratio_vs_scaled_prbs"], res.iterations, res.seconds, out)
    return summary


# ------------------------------------------------------------------ CLI registration
def _design_cmd(args):
    s = run_design(args.study, args.theta, args.out, args.solver,
                   False if args.no_qcqp else None)
    lines = [f"design ({s['solver']}): {s['status']} after {s['iterations']} iterations, "
             f"{s['seconds']:.2f} s",
             f"trace F ratio vs PRBS {s['ratio']:.4g}; vs the largest feasible PRBS scaling "
             f"(x{s['scaled_prbs']['alpha']:.3g}, bound by {s['scaled_prbs']['binding']}) "
             f"{s['ratio_vs_scaled_prbs']:.4g}",
             "max violation: " + ", ".join(f"{k} {v:.2g}" for k, v in s["max_violation"].items())]
    if s["qcqp"]:
        q = s["qcqp"]
        lines.append(f"QCQP (Ipopt): {q['status']} after {q['iterations']} iterations, "
                     f"{q['seconds']:.2f} s, ratio {q['ratio']:.4g}, max violation "
                     f"{max(q['max_violation'].values()):.2g}")
    print("\n".join(lines))


def _register_design(sub):
    p = sub.add_parser("design", help="optimize the input (successive QP) and write design/")
    p.add_argument("study")
    p.add_argument("--theta", default=None,
                   help="'nominal' or a JSON file (default: prelim/theta_hat.json if present)")
    p.add_argument("--out", default=None, help="output directory (default results/STUDY/design)")
    p.add_argument("--solver", choices=["qpoases", "osqp"], default=None,
                   help="QP solver (default: the study's design.solver)")
    p.add_argument("--no-qcqp", action="store_true", help="skip the Ipopt QCQP baseline")
    p.set_defaults(func=_design_cmd)


def _register_all():
    from . import cli

    for reg in (_register_design,):
        if reg not in cli._EXTRA_COMMANDS:
            cli._EXTRA_COMMANDS.append(reg)


_register_all()
