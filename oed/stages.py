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
from .identification import TrialTask, run_trials, trial_seed
from .design import (QCQPOptions, SCPOptions, build_problem, prbs_starts, run_multistart,
                     scaled_baseline, solve_qcqp,
                     successive_qp)
from .experiment import Experiment
from .io import (DataError, read_input_csv, read_numeric_csv, write_csv, write_input_csv,
                 write_json, write_text)
from .signals import autocorr

__all__ = ["results_dir", "design_theta", "run_design", "run_prelim", "run_trials_stage",
           "run_table", "run_fit", "read_trials_csv"]

log = logging.getLogger(__name__)


def results_dir(study_path, root="results") -> Path:
    """results/<study file stem>/"""
    return Path(root) / Path(study_path).stem


def design_theta(study, study_path, spec=None, root="results"):
    """The parameter vector a design uses, and where it came from.

    ``spec``: 'nominal', a JSON file, or None = results/STUDY/prelim/theta_hat.json
    when it exists, else the model's nominal values.
    """
    if spec is None:
        hat = results_dir(study_path, root) / "prelim" / "theta_hat.json"
        if hat.exists():
            log.info("design theta: %s", hat)
            return load_theta(str(hat), study.model), str(hat)
        log.info("design theta: the model's nominal values (no %s yet)", hat)
        return study.model.nominal.copy(), "nominal"
    log.info("design theta: %s", spec)
    return load_theta(spec, study.model), str(spec)


def _block(res, scaled) -> dict:
    """A DesignResult as a summary.json block, with the scaled-PRBS comparison."""
    s = res.summary()
    s["J_opt"] = s.pop("J")
    s["trace_F_opt"] = s.pop("trace_F")
    s["trace_F_prbs"] = s.pop("trace_F0")
    s["ratio_vs_scaled_prbs"] = s["trace_F_opt"] / scaled["trace_F"]
    return s


def run_design(study_path, theta_spec=None, out_dir=None, solver=None, qcqp=None,
               root="results") -> dict:
    """Optimize the input of a study and write design/ (input, history, summary, figures).

    Parameters
    ----------
    study_path : path of the study YAML
    theta_spec : 'nominal', a JSON file, or None (see :func:`design_theta`)
    out_dir : output directory (default results/STUDY/design)
    solver : override of design.solver ('dual' | 'highs' | 'daqp' | 'qpoases' | 'osqp')
    qcqp : override of design.qcqp_baseline (run the Ipopt QCQP too)

    Returns
    -------
    dict : the summary written to summary.json
    """
    from . import report

    study = load_study(study_path)
    theta, source = design_theta(study, study_path, theta_spec, root)
    out = Path(out_dir) if out_dir else results_dir(study_path, root) / "design"
    exp = Experiment.from_study(study)
    at = exp.maps.at(theta)
    u_prbs = exp.baseline()
    problem = build_problem(at, study.design, u_prbs)
    d = study.design
    starts = prbs_starts(problem, study.prbs, d.multistart)
    res = run_multistart(problem, successive_qp, SCPOptions.from_config(d, solver), starts)
    scaled = scaled_baseline(problem)
    summary = {
        "study": str(study_path), "theta_source": source,
        "theta": dict(zip(study.model.names, theta)),
        "criterion": problem.criterion.name, "scaling": study.scaling, "sigma": study.sigma,
        "N": study.N, "T": study.T, "model_build_seconds": exp.build_seconds,
        **_block(res, scaled),
        "scaled_prbs": {k: scaled[k] for k in ("alpha", "binding", "trace_F", "J", "alphas")},
        "constraints": problem.constraints.report(res.u),
    }
    run_qcqp = d.qcqp_baseline if qcqp is None else qcqp
    if run_qcqp and problem.criterion.name == "T":
        q = run_multistart(problem, solve_qcqp, QCQPOptions(), starts)   # the same starts
        summary["qcqp"] = _block(q, scaled)
    else:
        summary["qcqp"] = None

    # figures and tables, all computed before anything is written
    t = exp.times
    hist = pd.DataFrame(res.history, columns=["iteration", "J", "trace_F", "step",
                                              "max_autocorr_violation", "seconds", "step_bound",
                                              "optimality"])
    y_opt = at.outputs(res.u)
    y_prbs = at.outputs(u_prbs)
    lags = np.arange(1, d.max_lag + 1)
    out.mkdir(parents=True, exist_ok=True)
    write_input_csv(out / "input.csv", res.u, study.T)
    write_input_csv(out / "baseline.csv", u_prbs, study.T)
    write_csv(out / "history.csv", hist)
    report.figure4(t, res.u, u_prbs, hist, out / "figure4.png", input_limit=d.input_limit,
                   multistart=res.multistart)
    report.figure5(t + study.T, y_opt, d.output_limits, lags, autocorr(res.u, d.max_lag),
                   autocorr(u_prbs, d.max_lag), d.beta, out / "figure5.png", y_prbs=y_prbs)
    write_json(out / "summary.json", summary)
    log.info("design: trace F ratio %.4g (vs scaled PRBS %.4g) in %d iterations, %.2f s -> %s",
             summary["ratio"], summary["ratio_vs_scaled_prbs"], res.iterations, res.seconds, out)
    return summary



# ------------------------------------------------------------------ trial data files
#: Long trial format, one row per sample: t = k T (k = 0..N-1) is the start of
#: sample interval k, u the torque held on [t, t + T) (Nm), a1 and a2 the angles
#: sampled at its end, t + T (rad) -- the pairing (u_k, y_k+1) of the maps.
TRIAL_COLUMNS = ("trial", "t", "u", "a1", "a2")


def trials_frame(u_list, y_list, T: float) -> pd.DataFrame:
    """Long-format frame of trials (see TRIAL_COLUMNS)."""
    parts = []
    for j, (u, y) in enumerate(zip(u_list, y_list)):
        N = u.size
        parts.append(pd.DataFrame({"trial": j, "t": np.arange(N) * T, "u": u,
                                   "a1": y[:, 0], "a2": y[:, 1]}))
    return pd.concat(parts, ignore_index=True)


def read_trials_csv(path, N: int, T: float, stops: dict):
    """Read recorded trials (columns trial, t, u, a1, a2; angles in rad) and validate them.

    Returns (trial ids, inputs (m, N), outputs (m, N, 2)). A sample time that differs
    from the study's, a gap, a NaN, a trial of the wrong length or an angle beyond the
    seat's stops is a :class:`DataError` naming the file, the trial and the row.
    """
    num = read_numeric_csv(path, TRIAL_COLUMNS)
    ids, inputs, outputs = [], [], []
    for trial, g in num.groupby("trial", sort=True):
        rows = g.index.to_numpy() + 2
        t = g["t"].to_numpy()
        if len(g) != N:
            raise DataError(f"{path}: trial {trial:g} has {len(g)} samples, the study needs "
                            f"N = {N}")
        dt = np.diff(t)
        if np.any(np.abs(dt - T) > 1e-6 * T):
            k = int(np.argmax(np.abs(dt - T) > 1e-6 * T))
            kind = "a gap" if dt[k] > T else "a sample time"
            raise DataError(f"{path}: trial {trial:g}, row {rows[k + 1]}: {kind} -- t steps by "
                            f"{dt[k]:g} s where the study's sample time is T = {T:g} s")
        if abs(t[0]) > 1e-6 * T:
            raise DataError(f"{path}: trial {trial:g}, row {rows[0]}: t must start at 0, "
                            f"got {t[0]:g} s")
        y = g[["a1", "a2"]].to_numpy()
        for c, name in enumerate(("a1", "a2")):
            over = np.abs(y[:, c]) > stops[name]
            if over.any():
                k = int(np.argmax(over))
                raise DataError(f"{path}: trial {trial:g}, row {rows[k]}: {name} = "
                                f"{y[k, c]:g} rad is beyond the seat's stops +-{stops[name]:g} rad "
                                "(a trial that hits the stops cannot be fitted by this model)")
        ids.append(trial)
        inputs.append(g["u"].to_numpy())
        outputs.append(y)
    return ids, np.array(inputs), np.array(outputs)


def _estimates_frame(results, names) -> pd.DataFrame:
    rows = [r["row"] for r in results]
    cols = ["input", "set", "trial", *names, "cost", "converged", "seed", "hit_stops", "peak_a1"]
    return pd.DataFrame(rows)[cols]


def _stage_inputs(exp, study, study_path, root: Path) -> dict:
    """The two inputs the trials compare: the baseline PRBS and the designed u*."""
    path = root / "design" / "input.csv"
    if not path.exists():
        raise DataError(f"{path}: missing; run `oed design {study_path}` first")
    return {"prbs": exp.baseline(), "optimal": read_input_csv(path, study.N, study.T)}


def _theta_json(theta, names, **extra) -> dict:
    return {"theta": dict(zip(names, map(float, theta))), **extra}


# ------------------------------------------------------------------ prelim
def run_prelim(study_path, out_dir=None, workers=None, progress=True, root="results") -> dict:
    """10 (prelim_trials) PRBS trials on the virtual subject, one fit each; theta_hat = mean.

    Writes prelim/trials.csv, prelim/estimates.csv, prelim/theta_hat.json.
    """
    study = load_study(study_path)
    names = study.model.names
    out = Path(out_dir) if out_dir else results_dir(study_path, root) / "prelim"
    exp = Experiment.from_study(study)
    u = exp.baseline()
    theta_true = study.model.nominal
    tr = study.trials
    tasks = [TrialTask("prbs", "prelim", i, trial_seed(tr.seed, "prelim", "prbs", "prelim", i))
             for i in range(tr.prelim_trials)]
    res = run_trials(study_path, tasks, {"prbs": u}, theta_true, study.model.nominal,
                     tr.multistarts, workers, keep_data=True, progress=progress, desc="prelim")
    est = _estimates_frame(res, names).drop(columns=["input", "set"])
    ok = est[est["converged"]]
    if ok.empty:
        raise RuntimeError("no preliminary fit converged; theta_hat cannot be formed")
    theta_hat = ok[names].to_numpy().mean(axis=0)
    data = trials_frame([u] * len(res), [r["y"] for r in res], study.T)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "trials.csv", data)
    write_csv(out / "estimates.csv", est)
    summary = _theta_json(theta_hat, names, source="mean of the converged preliminary fits",
                          n_trials=len(est), n_converged=int(len(ok)),
                          theta_true=dict(zip(names, map(float, theta_true))))
    write_json(out / "theta_hat.json", summary)
    log.info("prelim: %d/%d fits converged -> %s", len(ok), len(est), out / "theta_hat.json")
    return summary


# ------------------------------------------------------------------ trials
def run_trials_stage(study_path, out_dir=None, workers=None, progress=True,
                     root="results") -> pd.DataFrame:
    """Simulated trials of the PRBS and of u* (paper set and Monte-Carlo set), each fitted.

    Fits start from prelim/theta_hat.json (or nominal without it); the subject is
    theta_true = the model's nominal values. Writes trials/estimates.csv.
    """
    study = load_study(study_path)
    names = study.model.names
    root = results_dir(study_path, root)
    out = Path(out_dir) if out_dir else root / "trials"
    exp = Experiment.from_study(study)
    theta0, source = design_theta(study, study_path, None, root.parent)
    inputs = _stage_inputs(exp, study, study_path, root)
    tr = study.trials
    tasks = [TrialTask(k, s, i, trial_seed(tr.seed, "trials", k, s, i))
             for s, n in (("paper", tr.paper_trials), ("montecarlo", tr.monte_carlo))
             for k in ("prbs", "optimal") for i in range(n)]
    res = run_trials(study_path, tasks, inputs, study.model.nominal, theta0, tr.multistarts,
                     workers, progress=progress, desc="trials")
    est = _estimates_frame(res, names)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "estimates.csv", est)
    log.info("trials: %d fits (%d converged), fits started at %s -> %s", len(est),
             int(est["converged"].sum()), source, out / "estimates.csv")
    return est


# ------------------------------------------------------------------ table
def run_table(study_path, out_dir=None, root="results") -> dict:
    """table/variance.csv, table/variance.md and table/variance.png from trials/estimates.csv."""
    from . import report
    from .information import cramer_rao
    from .variance import findings, to_markdown, variance_table

    study = load_study(study_path)
    cfg = study.model
    root = results_dir(study_path, root)
    out = Path(out_dir) if out_dir else root / "table"
    est_path = root / "trials" / "estimates.csv"
    if not est_path.exists():
        raise DataError(f"{est_path}: missing; run `oed trials {study_path}` first")
    est = pd.read_csv(est_path)
    theta_hat, source = design_theta(study, study_path, None, root.parent)
    exp = Experiment.from_study(study)
    at = exp.maps.at(theta_hat)
    inputs = _stage_inputs(exp, study, study_path, root)
    crb = {k: np.diag(cramer_rao(at.fim(u), theta_hat, study.scaling).covariance)
           for k, u in inputs.items()}
    tables, md, facts = [], [f"# Variance of the estimates: {study.name}", "",
                             f"Virtual subject theta_true = the nominal model; fits start at "
                             f"theta_hat ({source}); Cramer-Rao variances at theta_hat.", ""], {}
    tr = study.trials
    for set_name, title in (("paper", f"{tr.paper_trials} trials each (as the paper's Table 1)"),
                            ("montecarlo", f"{tr.monte_carlo} Monte-Carlo trials each")):
        sub = est[est["set"] == set_name]
        if sub.empty:
            continue
        t = variance_table(sub, cfg.names, cfg.units, cfg.nominal, crb)
        t.insert(0, "table", set_name)
        tables.append(t)
        facts[set_name] = findings(t)
        f = facts[set_name]
        md.append(to_markdown(t, title))
        md.append(f"u* lowers the variance of {f['lower_variance']} of {f['n_parameters']} "
                  f"parameters ({f['significantly_lower']} with the 95 % interval of the ratio "
                  f"below 1); the Cramer-Rao bound predicts {f['crb_predicts_lower']}; median "
                  f"ratio {f['median_ratio']:.3g}; the mean squared error (bias included) is "
                  f"lower for {f['lower_mse']}, and the bias larger under u* for "
                  f"{f['larger_bias']}. The CRB lies inside the 95 % interval of the "
                  f"measured variance for {f['crb_inside_ci_prbs']} (PRBS) and "
                  f"{f['crb_inside_ci_optimal']} (u*) parameters.\n")
    table = pd.concat(tables, ignore_index=True)
    big = est[est["set"] == ("montecarlo" if (est["set"] == "montecarlo").any() else "paper")]
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "variance.csv", table)
    write_text(out / "variance.md", "\n".join(md))
    report.variance_figure(big[big["converged"].astype(bool)], cfg.nominal, cfg.names,
                           out / "variance.png", crb_var=crb, units=cfg.units)
    write_json(out / "findings.json", facts)
    _write_results_readme(root, study, "\n".join(md))
    return facts


def _write_results_readme(root: Path, study, variance_md: str) -> None:
    """results/STUDY/README.md: what the run found, with the figures and the table."""
    import json

    lines = [f"# Results of the study `{study.name}`", "",
             f"Written by `oed table` from the files of this directory (`make all "
             f"STUDY={study.source}`); regenerate them rather than editing by hand.", ""]
    summ = root / "design" / "summary.json"
    if summ.exists():
        s = json.loads(summ.read_text())
        sp = s["scaled_prbs"]
        lines += ["## Input design", "",
                  f"- trace F(u*) / trace F(PRBS) = **{s['ratio']:.3f}** ({s['solver']}, "
                  f"{s['iterations']} iterations, {s['seconds']:.2f} s, {s['status']}); "
                  f"design theta: {s['theta_source']}",
                  f"- largest feasible PRBS scaling x{sp['alpha']:.3f} (bound by "
                  f"{sp['binding']}); u* vs that scaled PRBS: "
                  f"**{s['ratio_vs_scaled_prbs']:.3f}**",
                  "- max violation: " + ", ".join(f"{k} {v:.2g}"
                                                  for k, v in s["max_violation"].items()),
                  "- active samples: " + ", ".join(f"{k} {v}" for k, v in s["active"].items())]
        if s.get("qcqp"):
            q = s["qcqp"]
            lines.append(f"- Ipopt QCQP baseline: ratio {q['ratio']:.3f} (vs scaled PRBS "
                         f"{q['ratio_vs_scaled_prbs']:.3f}), {q['iterations']} iterations, "
                         f"{q['seconds']:.1f} s, {q['status']}, max violation "
                         f"{max(q['max_violation'].values()):.2g}")
        lines += ["", "![Fig. 4](design/figure4.png)", "", "![Fig. 5](design/figure5.png)", ""]
    lines += ["## Identification", "", "![estimates](table/variance.png)", "",
              variance_md.replace("# Variance of the estimates", "## Variance of the estimates")]
    write_text(root / "README.md", "\n".join(lines) + "\n")


# ------------------------------------------------------------------ fit (lab data)
def run_fit(study_path, data_path, out_dir=None, theta_spec=None, root="results") -> dict:
    """Fit recorded trials with the study's estimator: estimates.csv and theta.json."""
    from .estimate import Estimator

    study = load_study(study_path)
    names = study.model.names
    lim = study.design.output_limits
    ids, U, Y = read_trials_csv(data_path, study.N, study.T, {"a1": lim["a1"], "a2": lim["a2"]})
    theta0, source = design_theta(study, study_path, theta_spec, root)
    exp = Experiment.from_study(study)
    est = Estimator(exp.maps)
    rows = []
    for j, (u, y) in enumerate(zip(U, Y)):
        fit = est.fit(u, y, theta0=theta0, multistarts=study.trials.multistarts, seed=j)
        rows.append({"trial": ids[j], **fit.to_dict()})
    joint = est.fit(U, Y, theta0=theta0, multistarts=study.trials.multistarts, seed=0)
    df = pd.DataFrame(rows)
    out = Path(out_dir) if out_dir else results_dir(study_path, root) / "fit" / Path(data_path).stem
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "estimates.csv", df)
    ok = df[df["converged"]]
    summary = _theta_json(joint.theta, names, source=f"joint fit of all {len(ids)} trials",
                          cost=joint.cost, converged=bool(joint.converged),
                          mean_of_trials=dict(zip(names, ok[names].mean().tolist())) if len(ok)
                          else None,
                          n_trials=len(ids), n_converged=int(len(ok)), start=source,
                          data=str(data_path))
    write_json(out / "theta.json", summary)
    return summary


# ------------------------------------------------------------------ CLI registration
def _design_cmd(args):
    s = run_design(args.study, args.theta, args.out, args.solver,
                   False if args.no_qcqp else None, root=args.results)
    lines = [f"design ({s['solver']}): {s['status']} after {s['iterations']} iterations, "
             f"{s['seconds']:.2f} s",
             f"trace F ratio vs PRBS {s['ratio']:.4g}; vs the largest feasible PRBS scaling "
             f"(x{s['scaled_prbs']['alpha']:.3g}, bound by {s['scaled_prbs']['binding']}) "
             f"{s['ratio_vs_scaled_prbs']:.4g}",
             "max violation: " + ", ".join(f"{k} {v:.2g}" for k, v in s["max_violation"].items())]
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
    print("\n".join(lines))


def _register_design(sub):
    p = sub.add_parser("design", help="optimize the input (successive QP) and write design/")
    p.add_argument("study")
    p.add_argument("--theta", default=None,
                   help="'nominal' or a JSON file (default: prelim/theta_hat.json if present)")
    p.add_argument("--out", default=None, help="output directory (default results/STUDY/design)")
    p.add_argument("--solver", choices=["dual", "highs", "daqp", "qpoases", "osqp"], default=None,
                   help="QP solver (default: the study's design.solver)")
    p.add_argument("--no-qcqp", action="store_true", help="skip the Ipopt QCQP baseline")
    p.set_defaults(func=_design_cmd)


def _print_json(d):
    import json

    from .io import to_jsonable
    print(json.dumps(to_jsonable(d), indent=2))


def _register_pipeline(sub):
    p = sub.add_parser("prelim", help="preliminary PRBS trials on the virtual subject -> theta_hat")
    p.add_argument("study")
    p.add_argument("--out", default=None)
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.set_defaults(func=lambda a: _print_json(run_prelim(a.study, a.out, a.workers, root=a.results)))

    p = sub.add_parser("trials", help="simulated trials of the PRBS and u*, each fitted")
    p.add_argument("study")
    p.add_argument("--out", default=None)
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")

    def _trials(a):
        est = run_trials_stage(a.study, a.out, a.workers, root=a.results)
        print(f"{len(est)} fits, {int(est['converged'].sum())} converged")
    p.set_defaults(func=_trials)

    p = sub.add_parser("table", help="variance table and figure from the trials")
    p.add_argument("study")
    p.add_argument("--out", default=None)
    p.set_defaults(func=lambda a: _print_json(run_table(a.study, a.out, root=a.results)))

    p = sub.add_parser("fit", help="fit recorded trials (CSV: trial,t,u,a1,a2)")
    p.add_argument("study")
    p.add_argument("--data", required=True, help="CSV with columns trial,t,u,a1,a2 (rad)")
    p.add_argument("--out", default=None, help="default results/STUDY/fit/DATA")
    p.add_argument("--theta", default=None, help="first start: 'nominal' or a JSON file "
                   "(default: prelim/theta_hat.json if present)")
    p.set_defaults(func=lambda a: _print_json(run_fit(a.study, a.data, a.out, a.theta, root=a.results)))


def _register_all():
    from . import cli

    for reg in (_register_design, _register_pipeline):
        if reg not in [getattr(r, "__wrapped__", r) for r in cli._EXTRA_COMMANDS]:
            cli._EXTRA_COMMANDS.append(_with_results_option(reg))


def _with_results_option(register):
    """Every stage subcommand takes --results ROOT (default: results)."""
    def wrapped(sub):
        before = set(sub.choices)
        register(sub)
        for name in set(sub.choices) - before:
            sub.choices[name].add_argument("--results", default="results",
                                           help="results root (default: results)")
    wrapped.__wrapped__ = register
    return wrapped


_register_all()
