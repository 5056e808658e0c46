"""Pipeline stages: files in, files out (the output contract of the spec).

Each stage is a plain function over a study (or model) file that computes
everything first and only then writes its files (each atomically), so a
failed stage never leaves a half-written result.  The command line
(:mod:`oed.app.cli`) is built in one place over these functions.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from oed.identification.estimator import estimator_for
from oed.app.config import ESTIMATORS, ConfigError, load_model, load_study, load_theta
from oed.identification.trials import TrialTask, run_trials, trial_seed
from oed.design import (QCQPOptions, SCPOptions, build_problem, prbs_starts, run_multistart,
                     scaled_baseline, solve_qcqp,
                     successive_qp)
from oed.design.baselines import LABELS, lab_signals, score_lab_baselines
from oed.experiment.setup import Experiment
from oed.app.export import write_robot_input
from oed.files.formats import (DataError, read_input_csv, read_numeric_csv, write_csv, write_input_csv,
                 write_json, write_text)
from oed.parallel import default_workers
from oed.files.outputs import OutputSet, check_output_dir, study_sources, check_output_file, verify_set
from oed.reader import read_json
from oed.experiment.signals import autocorr

__all__ = ["results_dir", "design_theta", "model_report", "fim_report", "run_design",
           "run_prelim", "run_trials_stage", "run_table", "run_fit", "read_trials_csv",
           "trial_columns", "trials_frame", "read_estimates_csv", "MAX_DESIGN_N"]

log = logging.getLogger(__name__)

#: The files of each stage's output set (committed as one unit, see :mod:`oed.files.outputs`).
DESIGN_FILES = ("input.csv", "baseline.csv", "history.csv", "summary.json", "figure4.png",
                "figure5.png")
PRELIM_FILES = ("trials.csv", "estimates.csv", "theta_hat.json")
ROBOT_FILES = ("robot_input.csv", "robot_input.json")
TRIALS_FILES = ("estimates.csv", "fits.json")
TABLE_FILES = ("variance.csv", "variance.md", "variance.png", "findings.json",
               "estimators.png")
FIT_FILES = ("estimates.csv", "theta.json")
#: The largest N the design runs: its QP data is dense (an (N, N) Toeplitz block per output
#: limit; N = 2400 takes 87 s with the default dual backend), see README "Performance".
MAX_DESIGN_N = 2400


def _finite_or_fail(values, where: str, what: str) -> None:
    """DataError if ``values`` has a NaN or an infinity (an overflow), naming the cause."""
    if not np.all(np.isfinite(np.asarray(values, dtype=float))):
        raise DataError(f"{where}: {what} is not finite (an overflow: the numbers are too large "
                        "or too small for double precision); use values of physical size")


def design_files(study) -> tuple:
    """The design's output set: DESIGN_FILES, the robot's input file and its sidecar, and
    for each of the study's lab baselines its input (and one figure of them all)."""
    lab = tuple(f"{k}.csv" for k in study.lab_baselines.names)
    return DESIGN_FILES + ROBOT_FILES + lab + (("baselines.png",) if lab else ())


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
            verify_set(hat.parent, ("theta_hat.json",), "oed prelim", study_path)
            log.info("design theta: %s", hat)
            return load_theta(str(hat), study.model), str(hat)
        log.info("design theta: the model's nominal values (no %s yet)", hat)
        return study.model.nominal.copy(), "nominal"
    log.info("design theta: %s", spec)
    return load_theta(spec, study.model), str(spec)


# ------------------------------------------------------------------ model, fim
def model_report(model_path, theta_spec=None) -> dict:
    """The continuous-time closed loop at theta: states, outputs, A, B, C, D, poles."""
    from oed.model.closed_loop import build_model

    cfg = load_model(model_path)
    theta = load_theta(theta_spec, cfg)
    model = build_model(cfg)
    model.check_stable(theta, str(theta_spec or "nominal"),
                       "its DC gain and every result at this theta")
    A, B, C, D = model.matrices(theta)
    poles = model.poles(theta)
    return {
        "model": cfg.name,
        "parameters": dict(zip(cfg.names, theta)),
        "states": model.states,
        "outputs": list(model.outputs),
        "inputs": [cfg.input_name],
        "A": A, "B": B, "C": C, "D": D,
        "poles": [[float(p.real), float(p.imag)] for p in poles],
        "dc_gain": dict(zip(model.outputs, model.dc_gain(theta))),
    }


def fim_report(study_path, input_csv=None, theta_spec=None, estimator=None) -> dict:
    """The Fisher information of an input (default: the study's baseline PRBS), of the
    ``estimator``'s model ('linear' or 'nonlinear'; default: the study's estimator)."""
    study = load_study(study_path)
    estimator = study.estimator if estimator is None else estimator
    theta = load_theta(theta_spec, study.model)
    if input_csv:
        u = read_input_csv(input_csv, study.N, study.T, study.model.input_name)
        source = str(input_csv)
    exp = Experiment.from_study(study)
    exp.model.check_stable(theta, str(theta_spec or "nominal"),
                           "the Fisher information (of an output that grows without bound)")
    if not input_csv:
        u = exp.baseline()
        source = "baseline PRBS"
    try:
        rep = exp.fim_report(u, theta, estimator)
    except FloatingPointError:
        _finite_or_fail(np.inf, f"{source if input_csv else study_path}",
                        f"the Fisher information (max |u| = {np.max(np.abs(u)):.3g}, sigma = "
                        f"{study.noise} from field 'experiment.sigma' of {study_path})")
    rep["input"] = source
    rep["u"] = u              # the input itself (N,): so that others can recompute F
    rep["theta"] = dict(zip(study.model.names, rep["theta"]))
    return rep


def _check_start_information(at, u0, study, study_path) -> None:
    """The design starts from the baseline PRBS: its F must be finite and carry information.

    Raises
    ------
    DataError
        F(u0) overflows, or trace F(u0) = 0 (e.g. T or the amplitude so small that every
        sensitivity underflows): the ratio to the baseline would be undefined.
    """
    with np.errstate(all="ignore"):
        tr = float(np.trace(at.fim(u0)))
    fields = (f"experiment.T = {study.T:g} s, experiment.sigma = {study.noise}, "
              f"baseline.amplitude = {study.prbs.amplitude:g}")
    if not np.isfinite(tr):
        raise DataError(f"{study_path}: the Fisher information of the baseline PRBS is not "
                        f"finite (an overflow; {fields}); use values of physical size")
    if not tr > 0:
        raise DataError(f"{study_path}: the baseline PRBS carries no information (trace F = 0; "
                        f"{fields}): the design has no start to improve on")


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
    from oed.report import figures as report
    study = load_study(study_path)
    if study.N > MAX_DESIGN_N:
        raise ConfigError(f"{study_path}: field 'experiment.N': value {study.N} is outside the "
                          f"range the design runs, [8, {MAX_DESIGN_N}]: its QP data is dense (an "
                          "N x N Toeplitz block per output limit; N = 2400 takes 87 s with the "
                          "dual backend); `oed fim`, prelim, trials and fit take N up to 20000")
    theta, source = design_theta(study, study_path, theta_spec, root)
    out = Path(out_dir) if out_dir else results_dir(study_path, root) / "design"
    files = design_files(study)
    check_output_dir(out, files, "oed design")
    exp = Experiment.from_study(study)
    exp.model.check_stable(theta, source, "the design (the output limits of an unstable "
                                          "model)")
    at = exp.maps.at(theta)
    u_prbs = exp.baseline()
    _check_start_information(at, u_prbs, study, study_path)
    problem = build_problem(at, study.design, u_prbs, source=str(study_path))
    d = study.design
    prior_desc = None
    if d.robust is not None:          # robust over the study's prior (oed.design.robust)
        from oed.design.safety import prior_safety_cover, robust_design
        from oed.population.prior import prior_samples

        thetas, prior_desc = prior_samples(study, theta)
        cover, cover_desc = prior_safety_cover(study, problem)
        cres = robust_design(problem, exp.maps, thetas, d.robust.mode,
                             SCPOptions.from_config(d, solver),
                             lambda p: prbs_starts(p, study.prbs, d.multistart), cover)
        res, problem = cres.result, cres.problem
        cover_summary = None if cover is None else {**cres.summary(), "cover": cover_desc}
        starts = None
    else:
        starts = prbs_starts(problem, study.prbs, d.multistart)
        res = run_multistart(problem, successive_qp, SCPOptions.from_config(d, solver), starts)
    scaled = scaled_baseline(problem)
    lab_u, lab_summary = score_lab_baselines(problem, lab_signals(study), res.u, u_prbs)
    summary = {
        "study": str(study_path), "theta_source": source,
        "theta": dict(zip(study.model.names, theta)),
        "criterion": problem.criterion.name, "scaling": study.scaling, "sigma": study.noise,
        "N": study.N, "T": study.T, "model_build_seconds": exp.build_seconds,
        **_block(res, scaled),
        "scaled_prbs": {k: scaled[k] for k in ("alpha", "binding", "trace_F", "J", "alphas")},
        "constraints": problem.report(res.u),
        # per limited output: limit, margin, linear and nonlinear peak (the design's
        # criterion stays the linear trace F, reported as trace_F_opt)
        "output_limits": res.outputs,
        "nonlinear_check": res.nonlinear,
        "trace_F": res.trace_F,
        "lab_baselines": lab_summary,
        "robust": None if d.robust is None else {**problem.summary(res.u), "prior": prior_desc,
                                                 "safety_cover": cover_summary},
    }
    run_qcqp = d.qcqp_baseline if qcqp is None else qcqp
    if run_qcqp and problem.criterion.name == "T" and d.robust is None:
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
    with OutputSet(out, files, "oed design", sources=study_sources(study)) as s:
        write_input_csv(s.path("input.csv"), res.u, study.T, study.model.input_name)
        write_input_csv(s.path("baseline.csv"), u_prbs, study.T, study.model.input_name)
        for name, u in lab_u.items():
            write_input_csv(s.path(f"{name}.csv"), u, study.T, study.model.input_name)
        write_csv(s.path("history.csv"), hist)
        jobs = [
            (report.figure4, (t, res.u, u_prbs, hist, s.path("figure4.png")),
             dict(input_limit=d.input_limit, multistart=res.multistart,
                  input_name=study.model.input_name, input_unit=study.model.input_unit)),
            (report.figure5, (t + study.T, y_opt, d.output_limits, lags,
                              autocorr(res.u, d.max_lag), autocorr(u_prbs, d.max_lag), d.beta,
                              s.path("figure5.png")),
             dict(y_prbs=y_prbs,
                  rho_others={k: autocorr(v, d.max_lag) for k, v in lab_u.items()},
                  outputs=exp.model.outputs, units=exp.model.output_units,
                  measured=exp.model.measured))]
        if lab_u:
            compare = {"prbs": u_prbs, **lab_u, "optimal": res.u}
            seat = exp.model.measured[0]             # the first measured output (the seat angle)
            jobs.append((report.baselines_figure, (
                t, compare, {k: at.outputs(v)[:, exp.model.outputs.index(seat)]
                             for k, v in compare.items()},
                {"prbs": 1.0, **{k: v["ratio"] for k, v in lab_summary.items()},
                 "optimal": summary["ratio"]},
                d.input_limit, d.output_limits.get(seat), s.path("baselines.png")),
                dict(output_name=seat, input_name=study.model.input_name,
                     input_unit=study.model.input_unit,
                     output_unit=study.model.output(seat).unit)))
        report.draw(jobs, workers=default_workers())      # the figures at the same time
        write_json(s.path("summary.json"), summary)
        write_robot_input(s.tmp, res.u, study, theta, source, summary)
    log.info("design: trace F ratio %.4g (vs scaled PRBS %.4g) in %d iterations, %.2f s -> %s",
             summary["ratio"], summary["ratio_vs_scaled_prbs"], res.iterations, res.seconds, out)
    return summary



# ------------------------------------------------------------------ trial data files
def trial_columns(model) -> tuple:
    """Long trial format, one row per sample: ``trial, t, <input>, <measured outputs>``.

    ``t = k T`` (k = 0..N-1) is the start of sample interval k, the input is held
    on ``[t, t + T)``, the measured outputs are sampled at its end, ``t + T`` -- the
    pairing (u_k, y_k+1) of the maps.  For seated balance: trial, t, u, a1, a2.
    """
    return ("trial", "t", model.input_name, *model.measured)


def trials_frame(u_list, y_list, T: float, model) -> pd.DataFrame:
    """Long-format frame of trials (see :func:`trial_columns`)."""
    parts = []
    for j, (u, y) in enumerate(zip(u_list, y_list)):
        N = u.size
        cols = {"trial": j, "t": np.arange(N) * T, model.input_name: u}
        cols.update({name: y[:, c] for c, name in enumerate(model.measured)})
        parts.append(pd.DataFrame(cols))
    return pd.concat(parts, ignore_index=True)


def read_trials_csv(path, N: int, T: float, model):
    """Read recorded trials (columns :func:`trial_columns`) and validate them.

    Returns (trial ids, inputs (m, N), outputs (m, N, c)). A sample time that differs
    from the study's, a gap, a NaN, a trial of the wrong length or a measured output
    beyond its mechanical stops is a :class:`DataError` naming the file, the trial and
    the row.
    """
    num = read_numeric_csv(path, trial_columns(model))
    measured = list(model.measured)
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
        y = g[measured].to_numpy()
        for c, name in enumerate(measured):
            o = model.output(name)
            if o.stops is None:
                continue
            over = np.abs(y[:, c]) > o.stops
            if over.any():
                k = int(np.argmax(over))
                raise DataError(f"{path}: trial {trial:g}, row {rows[k]}: {name} = "
                                f"{y[k, c]:g} {o.unit} is beyond its stops +-{o.stops:g} "
                                "(a trial that hits the stops cannot be fitted by this model)")
        ids.append(trial)
        inputs.append(g[model.input_name].to_numpy())
        outputs.append(y)
    return ids, np.array(inputs), np.array(outputs)


def read_estimates_csv(path, names) -> pd.DataFrame:
    """Read trials/estimates.csv for the table: the columns it needs, every value valid.

    Raises
    ------
    DataError
        Empty or header-only file, a missing column, a parameter value that is
        not a finite number, or a ``converged`` value that is not true/false.
    """
    num = read_numeric_csv(path, ("trial", *names))
    df = pd.read_csv(path)
    for col in ("input", "set", "converged"):
        if col not in df.columns:
            raise DataError(f"{path}: missing column '{col}' (need input, set, trial, "
                            f"{', '.join(names)}, converged)")
    conv = df["converged"].astype(str).str.lower()
    bad = ~conv.isin(["true", "false"])
    if bad.any():
        r = int(np.argmax(bad.to_numpy()))
        raise DataError(f"{path}: row {r + 2}, column 'converged': {df['converged'].iloc[r]!r} "
                        "is not true or false")
    df[list(num.columns)] = num
    df["converged"] = conv == "true"
    if "estimator" not in df.columns:
        df.insert(3, "estimator", "linear")      # files written before the nonlinear estimator
    bad = ~df["estimator"].isin(ESTIMATORS)
    if bad.any():
        r = int(np.argmax(bad.to_numpy()))
        raise DataError(f"{path}: row {r + 2}, column 'estimator': {df['estimator'].iloc[r]!r} "
                        f"is not one of {list(ESTIMATORS)}")
    return df


def _estimates_frame(results, model) -> pd.DataFrame:
    """One row per trial and estimator (the timings go to fits.json: they are not
    reproducible to the bit, the estimates are)."""
    rows = [row for r in results for row in r["rows"]]
    cols = ["input", "set", "trial", "estimator", *model.names, "cost", "converged", "seed",
            "hit_stops", *(f"peak_{name}" for name in model.stops)]
    return pd.DataFrame(rows)[cols]


def _fit_times(results, study) -> dict:
    """Per estimator: fits, converged, median / mean / max wall time per fit (s)."""
    out = {}
    for k in study.estimators:
        rows = [row for r in results for row in r["rows"] if row["estimator"] == k]
        if not rows:
            continue
        t = np.array([row["seconds"] for row in rows])
        out[k] = {"fits": len(rows), "converged": int(sum(row["converged"] for row in rows)),
                  "median_seconds": float(np.median(t)), "mean_seconds": float(t.mean()),
                  "max_seconds": float(t.max()), "multistarts": study.trials.multistarts}
    return {"estimators": out, "note": "wall time per fit (all starts) in the worker "
            "processes, on this machine"}


def _stage_inputs(exp, study, study_path, root: Path) -> dict:
    """The inputs the trials compare: the baseline PRBS, the designed u* and the
    study's lab baselines (design/prts.csv, design/multisine.csv) as the design scaled them."""
    files = {"optimal": "input.csv", **{k: f"{k}.csv" for k in study.lab_baselines.names}}
    inputs = {"prbs": exp.baseline()}
    verify_set(root / "design", tuple(files.values()), "oed design", study_path)
    for name, file in files.items():
        path = root / "design" / file
        inputs[name] = read_input_csv(path, study.N, study.T, study.model.input_name)
    return inputs


def _theta_json(theta, names, **extra) -> dict:
    return {"theta": dict(zip(names, map(float, theta))), **extra}


# ------------------------------------------------------------------ prelim
def run_prelim(study_path, out_dir=None, workers=None, progress=True, root="results",
               scheduler=None) -> dict:
    """10 (prelim_trials) PRBS trials on the virtual subject, one fit each; theta_hat = mean.

    Writes prelim/trials.csv, prelim/estimates.csv, prelim/theta_hat.json.
    """
    study = load_study(study_path)
    names = study.model.names
    out = Path(out_dir) if out_dir else results_dir(study_path, root) / "prelim"
    check_output_dir(out, PRELIM_FILES, "oed prelim")
    exp = Experiment.from_study(study)
    u = exp.baseline()
    theta_true = study.theta_true          # the virtual subject (trials.truth)
    exp.model.check_stable(theta_true, "nominal" if study.trials.truth.kind == "nominal"
                           else f"{study_path}: field 'trials.truth'",
                           "the virtual subject (it would fall)")
    tr = study.trials
    tasks = [TrialTask("prbs", "prelim", i, trial_seed(tr.seed, "prelim", "prbs", "prelim", i))
             for i in range(tr.prelim_trials)]
    # the fits start at the model's nominal (a lab's literature prior), never at the truth
    res = run_trials(study, tasks, {"prbs": u}, theta_true, study.model.nominal,
                     tr.multistarts, workers, keep_data=True, progress=progress, desc="prelim",
                     scheduler=scheduler, estimators=(study.estimator,))
    est = _estimates_frame(res, study.model).drop(columns=["input", "set"])
    ok = est[est["converged"]]
    if ok.empty:
        raise DataError(f"{study_path}: none of the {len(est)} preliminary fits converged "
                        "(field 'trials.prelim_trials'); theta_hat cannot be formed")
    theta_hat = ok[names].to_numpy().mean(axis=0)
    data = trials_frame([u] * len(res), [r["y"] for r in res], study.T, study.model)
    summary = _theta_json(theta_hat, names, source="mean of the converged preliminary fits",
                          estimator=study.estimator,
                          n_trials=len(est), n_converged=int(len(ok)),
                          theta_true=dict(zip(names, map(float, theta_true))),
                          truth=study.trials.truth.describe(names))
    with OutputSet(out, PRELIM_FILES, "oed prelim", sources=study_sources(study)) as s:
        write_csv(s.path("trials.csv"), data)
        write_csv(s.path("estimates.csv"), est)
        write_json(s.path("theta_hat.json"), summary)
    log.info("prelim: %d/%d fits converged -> %s", len(ok), len(est), out / "theta_hat.json")
    return summary


# ------------------------------------------------------------------ trials
def run_trials_stage(study_path, out_dir=None, workers=None, progress=True,
                     root="results", scheduler=None) -> pd.DataFrame:
    """Simulated trials of the PRBS, of u* and of the study's lab baselines (paper set and
    Monte-Carlo set), each fitted; ``scheduler``: see :func:`oed.identification.trials.run_trials`.

    Fits start from prelim/theta_hat.json (or nominal without it); the subject is
    theta_true = the study's ``trials.truth``. Writes trials/estimates.csv.
    """
    study = load_study(study_path)
    root = results_dir(study_path, root)
    out = Path(out_dir) if out_dir else root / "trials"
    check_output_dir(out, TRIALS_FILES, "oed trials")
    exp = Experiment.from_study(study)
    theta0, source = design_theta(study, study_path, None, root.parent)
    theta_true = study.theta_true
    exp.model.check_stable(theta_true, "nominal" if study.trials.truth.kind == "nominal"
                           else f"{study_path}: field 'trials.truth'",
                           "the virtual subject (it would fall)")
    exp.model.check_stable(theta0, source, "fits started there")
    inputs = _stage_inputs(exp, study, study_path, root)
    tr = study.trials
    tasks = [TrialTask(k, s, i, trial_seed(tr.seed, "trials", k, s, i))
             for s, n in (("paper", tr.paper_trials), ("montecarlo", tr.monte_carlo))
             for k in inputs for i in range(n)]
    res = run_trials(study, tasks, inputs, theta_true, theta0, tr.multistarts,
                     workers, progress=progress, desc="trials", scheduler=scheduler,
                     estimators=study.estimators)
    est = _estimates_frame(res, study.model)
    fits = _fit_times(res, study)
    for k, v in fits["estimators"].items():
        log.info("trials: %s estimator: %d fits, %d converged, %.3f s per fit (median; "
                 "max %.3f s)", k, v["fits"], v["converged"], v["median_seconds"],
                 v["max_seconds"])
    with OutputSet(out, TRIALS_FILES, "oed trials", sources=study_sources(study)) as s:
        write_csv(s.path("estimates.csv"), est)
        write_json(s.path("fits.json"), fits)
    log.info("trials: %d fits (%d converged), fits started at %s -> %s", len(est),
             int(est["converged"].sum()), source, out / "estimates.csv")
    return est


# ------------------------------------------------------------------ table
def run_table(study_path, out_dir=None, root="results") -> dict:
    """table/variance.csv, variance.md, variance.png, estimators.png and findings.json from
    trials/estimates.csv: one table per estimator and trial set (findings.json:
    ``{estimator: {set: findings}}``)."""
    from oed.report import figures as report
    from oed.studies.variance import findings, summary_line, to_markdown, variance_table

    study = load_study(study_path)
    cfg = study.model
    root = results_dir(study_path, root)
    out = Path(out_dir) if out_dir else root / "table"
    check_output_dir(out, TABLE_FILES, "oed table")
    check_output_file(root / "README.md", "the results README")
    est_path = root / "trials" / "estimates.csv"
    verify_set(est_path.parent, ("estimates.csv",), "oed trials", study_path)
    est = read_estimates_csv(est_path, cfg.names)
    theta_hat, source = design_theta(study, study_path, None, root.parent)
    exp = Experiment.from_study(study)
    exp.model.check_stable(theta_hat, source, "its Cramer-Rao bounds")
    inputs = _stage_inputs(exp, study, study_path, root)
    truth = study.theta_true
    exp.model.check_stable(truth, "the study's virtual subject", "its Cramer-Rao bounds")
    kinds = [k for k in (*study.estimators, *ESTIMATORS) if (est["estimator"] == k).any()]
    kinds = list(dict.fromkeys(kinds))
    crbs, bounds = {}, {}
    for k in kinds:
        # at the truth: the variances the Monte-Carlo trials should show (the design's own
        # prediction, at theta_hat, is in design/summary.json)
        crbs[k], bounds[k] = _crb_variances(exp, k, truth, inputs)
    tables, md, facts = [], [f"# Variance of the estimates: {study.name}", "",
                             f"Virtual subject theta_true = "
                             f"{study.trials.truth.describe(cfg.names)}; fits start at "
                             f"theta_hat ({source}). The predicted variances (Cramer-Rao, and "
                             f"with motor noise the sandwich) are at the truth, from the "
                             f"sensitivities of each estimator's model.", ""], {}
    tr = study.trials
    for kind in kinds:
        ek = est[est["estimator"] == kind]
        if len(kinds) > 1:
            md += [f"## The {kind} estimator", ""]
        facts[kind] = {}
        for set_name, title in (
                ("paper", f"{tr.paper_trials} trials each (as the paper's Table 1)"),
                ("montecarlo", f"{tr.monte_carlo} Monte-Carlo trials each")):
            sub = ek[ek["set"] == set_name]
            if sub.empty:
                continue
            t = variance_table(sub, cfg.names, cfg.units, truth, crbs[kind],
                               published=tr.published, bounds=bounds[kind])
            t.insert(0, "estimator", kind)
            t.insert(0, "table", set_name)
            tables.append(t)
            facts[kind][set_name] = f = findings(t)
            md.append(to_markdown(t, f"{title}, {kind} estimator", tr.published_source))
            md.append(f"**Summary ({kind} estimator, {set_name}):** " + summary_line(f) + "\n")
            md.append(f"u* lowers the variance of {f['lower_variance']} of {f['n_parameters']} "
                      f"parameters ({f['significantly_lower']} with the 95 % interval of the "
                      f"ratio below 1); the Cramer-Rao bound predicts "
                      f"{f['crb_predicts_lower']}; median ratio {f['median_ratio']:.3g}; the "
                      f"bias is larger under u* for {f['larger_bias']}.\n")
            for k, b in f.get("lab_baselines", {}).items():
                md.append(f"Against the {LABELS.get(k, k)}: u* lowers the variance of "
                          f"{b['optimal_lower_variance']} of {f['n_parameters']} parameters "
                          f"({b['optimal_significantly_lower']} significantly; the Cramer-Rao "
                          f"bound predicts {b['crb_predicts_optimal_lower']}), median ratio "
                          f"{b['median_ratio_optimal_vs']:.3g}; the {LABELS.get(k, k)} itself "
                          f"has a lower variance than the PRBS for "
                          f"{b['lower_variance_than_prbs']} (median ratio "
                          f"{b['median_ratio_vs_prbs']:.3g}).\n")
    if not tables:
        raise DataError(f"{est_path}: has no rows of the sets 'paper' or 'montecarlo' "
                        "(column 'set'); rerun `oed trials`")
    table = pd.concat(tables, ignore_index=True)
    big_set = "montecarlo" if (est["set"] == "montecarlo").any() else "paper"
    big = est[(est["set"] == big_set) & est["converged"].astype(bool)]
    primary = kinds[0]
    readme = _results_readme(root, study, "\n".join(md))
    with OutputSet(out, TABLE_FILES, "oed table", sources=study_sources(study)) as s:
        write_csv(s.path("variance.csv"), table)
        write_text(s.path("variance.md"), "\n".join(md))
        report.variance_figure(big[big["estimator"] == primary], truth, cfg.names,
                               s.path("variance.png"), crb_var=crbs[primary], units=cfg.units)
        report.estimator_figure(big, truth, cfg.names, s.path("estimators.png"),
                                units=cfg.units)
        write_json(s.path("findings.json"), facts)
    write_text(root / "README.md", readme)
    return facts


def _crb_variances(exp, kind: str, theta, inputs: dict) -> tuple:
    """Predicted variances of one trial per input, at theta, for the ``kind`` estimator.

    Returns ``(crb, bounds)``: ``crb = {input: (p,)}`` the Cramer-Rao variances from
    the Fisher information of the estimator's model (the linearized maps, or the
    nonlinear closed loop along its trajectory), sensor noise only; ``bounds`` =
    ``{'crb_total': {...}, 'sandwich': {...}}`` when the study simulates motor noise:
    the Cramer-Rao variances with the output covariance the motor noise adds
    (:func:`oed.experiment.noise.fisher_total`) and the estimator's asymptotic variance under
    it (:func:`oed.experiment.noise.sandwich`), from the same sensitivities.
    """
    from oed.experiment.information import cramer_rao
    from oed.experiment.noise import motor_output_covariance, noise_bounds, total_output_covariance

    study = exp.study
    pred = exp.predictor() if kind == "nonlinear" else None
    q = study.trials.motor_noise
    tot = None
    if q > 0:
        motor = motor_output_covariance(exp.model, theta, study.T, study.N, q)
        tot = total_output_covariance(study.Sigma, study.N, motor,
                                      len(exp.model.measured))
    crb, bounds = {}, {"crb_total": {}, "sandwich": {}} if q > 0 else {}
    at = exp.maps.at(theta) if pred is None else None
    for name, u in inputs.items():
        F = at.fim(u) if pred is None else pred.fim(theta, u)
        crb[name] = np.diag(cramer_rao(F, theta, study.scaling).covariance)
        if tot is not None:
            S = at.sensitivity(u) if pred is None else pred.sensitivity(theta, u)
            nb = noise_bounds(S, theta, study.Sigma, tot, study.scaling)
            bounds["crb_total"][name] = np.diag(nb.total)
            bounds["sandwich"][name] = np.diag(nb.sandwich)
    return crb, bounds


def _results_readme(root: Path, study, variance_md: str) -> str:
    """The text of results/STUDY/README.md: what the run found, figures and table."""
    lines = [f"# Results of the study `{study.name}`", "",
             f"Written by `oed table` from the files of this directory (`make all "
             f"STUDY={study.source}`); regenerate them rather than editing by hand.", ""]
    summ = root / "design" / "summary.json"
    if summ.exists():
        s = read_json(summ, "design summary", DataError)
        try:
            lines += _design_lines(s)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise DataError(f"{summ}: field {exc}: missing or malformed; rerun `oed design "
                            f"{study.source}`") from None
    lines += ["## Identification", "", "![estimates](table/variance.png)", "",
              "![the estimators against the truth](table/estimators.png)", "",
              variance_md.replace("# Variance of the estimates", "## Variance of the estimates")]
    return "\n".join(lines) + "\n"


def _design_lines(s: dict) -> list:
    """The README lines of a design summary."""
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


# ------------------------------------------------------------------ fit (lab data)
def _read_recorded(path, study):
    """(trial ids, inputs (m, N), outputs (m, N, c)) of one CSV or C3D file (one C3D = one trial)."""
    model = study.model
    if Path(path).suffix.lower() == ".c3d":
        from oed.app.recordings import read_c3d_trial

        signals = {model.input_name: model.input_unit,
                   **{n: model.output(n).unit for n in model.measured}}
        stops = {n: v for n, v in model.stops.items() if n in model.measured}
        u, y = read_c3d_trial(path, study.recordings, study.source, signals, study.N, study.T,
                              stops)
        return [0], u[None, :], y[None, :, :]
    return read_trials_csv(path, study.N, study.T, model)


def run_fit(study_path, data_path, out_dir=None, theta_spec=None, root="results") -> dict:
    """Fit recorded trials with the study's estimator (``estimator:``, default the nonlinear
    one): estimates.csv and theta.json.

    ``data_path``: a CSV (trial, t, u, a1, a2) or a C3D file of one trial, or a list of
    such files, fitted together (then estimates.csv has a ``file`` column).
    """
    study = load_study(study_path)
    names = study.model.names
    paths = [data_path] if isinstance(data_path, (str, Path)) else list(data_path)
    parts = [_read_recorded(p, study) for p in paths]
    ids = [i for part in parts for i in part[0]]
    files = [Path(p).name for p, part in zip(paths, parts) for _ in part[0]]
    U = np.concatenate([part[1] for part in parts])
    Y = np.concatenate([part[2] for part in parts])
    stem = Path(paths[0]).stem + (f"_and_{len(paths) - 1}_more" if len(paths) > 1 else "")
    out = Path(out_dir) if out_dir else results_dir(study_path, root) / "fit" / stem
    check_output_dir(out, FIT_FILES, "oed fit")
    theta0, source = design_theta(study, study_path, theta_spec, root)
    exp = Experiment.from_study(study)
    exp.model.check_stable(theta0, source, "fits started there")
    est = estimator_for(exp)
    rows = []
    for j, (u, y) in enumerate(zip(U, Y)):
        fit = est.fit(u, y, theta0=theta0, multistarts=study.trials.multistarts, seed=j)
        _finite_or_fail(fit.cost, f"{paths[0] if len(paths) == 1 else files[j]}: trial {ids[j]:g}",
                        f"the fit's cost (max |{study.model.input_name}| = "
                        f"{np.max(np.abs(u)):.3g})")
        rows.append({**({"file": files[j]} if len(paths) > 1 else {}), "trial": ids[j],
                     **fit.to_dict()})
    joint = est.fit(U, Y, theta0=theta0, multistarts=study.trials.multistarts, seed=0)
    df = pd.DataFrame(rows)
    ok = df[df["converged"]]
    summary = _theta_json(joint.theta, names, source=f"joint fit of all {len(ids)} trials",
                          estimator=est.kind,
                          cost=joint.cost, converged=bool(joint.converged),
                          mean_of_trials=dict(zip(names, ok[names].mean().tolist())) if len(ok)
                          else None,
                          n_trials=len(ids), n_converged=int(len(ok)), start=source,
                          data=str(paths[0]) if len(paths) == 1 else [str(p) for p in paths])
    with OutputSet(out, FIT_FILES, "oed fit", sources=study_sources(study)) as s:
        write_csv(s.path("estimates.csv"), df)
        write_json(s.path("theta.json"), summary)
    return summary
