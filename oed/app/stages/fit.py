"""``oed fit``: recorded trials (CSV or C3D) fitted with the study's estimator."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from oed.app.config import load_study
from oed.app.stages.common import (FIT_FILES, assumed_motor, design_theta, finite_or_fail,
                                   read_trials_csv, results_dir, theta_json)
from oed.experiment.setup import Experiment
from oed.files.formats import write_csv, write_json
from oed.files.outputs import OutputSet, study_sources
from oed.identification.estimator import estimator_for
from oed.identification.pem import motor_noise_ml

__all__ = ["run_fit", "read_recorded"]


def read_recorded(path, study):
    """(trial ids, inputs (m, N), outputs (m, N, c)) of one CSV or C3D file (one C3D = one trial)."""
    model = study.model
    if Path(path).suffix.lower() == ".c3d":
        from oed.app.recordings import read_c3d_trial, recorded_signals

        signals = recorded_signals(model)
        stops = {n: v for n, v in model.stops.items() if n in model.measured}
        u, y = read_c3d_trial(path, study.recordings, study.source, signals, study.N, study.T,
                              stops)
        return [0], u[None, :], y[None, :, :]
    return read_trials_csv(path, study.N, study.T, model)


def _fit_rows(est, U, Y, ids, files, paths, theta0, study) -> pd.DataFrame:
    """estimates.csv: one fit per trial (with the file's name when several were given)."""
    rows = []
    for j, (u, y) in enumerate(zip(U, Y)):
        fit = est.fit(u, y, theta0=theta0, multistarts=study.trials.multistarts, seed=j)
        finite_or_fail(fit.cost, f"{paths[0] if len(paths) == 1 else files[j]}: trial {ids[j]:g}",
                       f"the fit's cost (max |{study.model.input_name}| = "
                       f"{np.max(np.abs(u)):.3g})")
        rows.append({**({"file": files[j]} if len(paths) > 1 else {}), "trial": ids[j],
                     **fit.to_dict()})
    return pd.DataFrame(rows)


def _motor_estimate(est, joint, U, Y, study) -> dict:
    """``{'motor_noise': ...}``: the recorded trials' motor noise by maximum likelihood at the
    joint fit (pem only; ``{}`` otherwise)."""
    if est.kind != "pem" or not np.all(np.isfinite(joint.theta)):
        return {}
    m = motor_noise_ml(est, joint.theta, U, Y, est.motor.time_constant)
    return {"motor_noise": m.to_dict(study.model.motor_noise_unit or "")}


def run_fit(study_path, data_path, out_dir=None, theta_spec=None, root="results") -> dict:
    """Fit recorded trials with the study's estimator (``estimator:``, default the nonlinear
    one): estimates.csv and theta.json.

    ``data_path``: a CSV (trial, t, u, a1, a2) or a C3D file of one trial, or a list of
    such files, fitted together (then estimates.csv has a ``file`` column).
    """
    study = load_study(study_path)
    names = study.model.names
    paths = [data_path] if isinstance(data_path, (str, Path)) else list(data_path)
    parts = [read_recorded(p, study) for p in paths]
    ids = [i for part in parts for i in part[0]]
    files = [Path(p).name for p, part in zip(paths, parts) for _ in part[0]]
    U = np.concatenate([part[1] for part in parts])
    Y = np.concatenate([part[2] for part in parts])
    stem = Path(paths[0]).stem + (f"_and_{len(paths) - 1}_more" if len(paths) > 1 else "")
    out = Path(out_dir) if out_dir else results_dir(study_path, root) / "fit" / stem
    outset = OutputSet(out, FIT_FILES, "oed fit", sources=study_sources(study)).reserve()
    theta0, source = design_theta(study, study_path, theta_spec, root)
    exp = Experiment.from_study(study, motor=assumed_motor(study, study_path, root)[0])
    exp.model.check_stable(theta0, source, "fits started there")
    est = estimator_for(exp)
    df = _fit_rows(est, U, Y, ids, files, paths, theta0, study)
    joint = est.fit(U, Y, theta0=theta0, multistarts=study.trials.multistarts, seed=0)
    ok = df[df["converged"]]
    summary = theta_json(joint.theta, names, source=f"joint fit of all {len(ids)} trials",
                         estimator=est.kind,
                         cost=joint.cost, converged=bool(joint.converged),
                         mean_of_trials=dict(zip(names, ok[names].mean().tolist())) if len(ok)
                         else None,
                         n_trials=len(ids), n_converged=int(len(ok)), start=source,
                         data=str(paths[0]) if len(paths) == 1 else [str(p) for p in paths],
                         **_motor_estimate(est, joint, U, Y, study))
    with outset as s:
        write_csv(s.path("estimates.csv"), df)
        write_json(s.path("theta.json"), summary)
    return summary
