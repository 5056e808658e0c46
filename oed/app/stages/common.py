"""What the stages share: where results go, which theta a stage uses, the stages' file
names, and the readers and writers of the trial and estimate files.

Every name here is also re-exported by :mod:`oed.app.stages`.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from oed.app.config import ESTIMATORS, load_theta
from oed.experiment.noise import MotorNoise
from oed.files.formats import DataError, read_input_csv, read_numeric_csv
from oed.files.outputs import verify_set
from oed.reader import read_json

__all__ = ["results_dir", "design_theta", "assumed_motor", "design_files", "trial_columns",
           "trials_frame", "read_trials_csv", "read_estimates_csv", "estimates_frame",
           "stage_inputs",
           "theta_json", "finite_or_fail", "output_dir", "MAX_DESIGN_N", "DESIGN_FILES",
           "PRELIM_FILES", "ROBOT_FILES", "TRIALS_FILES", "TABLE_FILES", "FIT_FILES"]

log = logging.getLogger(__name__)

#: The files of each stage's output set (committed as one unit, see :mod:`oed.files.outputs`).
DESIGN_FILES = ("input.csv", "baseline.csv", "history.csv", "summary.json", "figure4.png",
                "figure5.png")
PRELIM_FILES = ("trials.csv", "estimates.csv", "theta_hat.json")
ROBOT_FILES = ("robot_input.csv", "robot_input.json")
TRIALS_FILES = ("estimates.csv", "fits.json")
TABLE_FILES = ("variance.csv", "variance.md", "variance.png", "findings.json",
               "estimators.png", "inputs.png")
FIT_FILES = ("estimates.csv", "theta.json")
#: The largest N the design runs: its QP data is dense (an (N, N) Toeplitz block per output
#: limit; N = 2400 takes 87 s with the default dual backend), see README "Performance".
MAX_DESIGN_N = 2400


def finite_or_fail(values, where: str, what: str) -> None:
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


def assumed_motor(study, study_path, root="results"):
    """The motor noise the design and the estimators assume, and where it came from.

    The preliminary fits' estimate (``motor_noise`` of results/STUDY/prelim/theta_hat.json)
    when it exists, else the study's own (``noise.motor``); ``(None, 'none')`` for a study
    without motor noise.
    """
    if study.motor is None:
        return None, "none"
    hat = results_dir(study_path, root) / "prelim" / "theta_hat.json"
    if hat.exists():
        verify_set(hat.parent, ("theta_hat.json",), "oed prelim", study_path)
        mn = read_json(hat, "preliminary estimate", DataError).get("motor_noise")
        if isinstance(mn, dict):
            try:
                m = MotorNoise(float(mn["psd"]), float(mn.get("time_constant", 0.0)))
            except (KeyError, TypeError, ValueError) as exc:
                raise DataError(f"{hat}: field 'motor_noise.psd': missing or not a number >= 0 "
                                f"({exc}); rerun `oed prelim {study.source}`") from None
            return m, f"{hat} (motor_noise)"
    return study.motor, f"{study.source} (noise.motor)"


def output_dir(out_dir, study_path, root, name: str) -> Path:
    """The stage's output directory: ``out_dir`` if given, else results/STUDY/``name``."""
    return Path(out_dir) if out_dir else results_dir(study_path, root) / name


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


def estimates_frame(results, model) -> pd.DataFrame:
    """One row per trial and estimator (the timings go to fits.json: they are not
    reproducible to the bit, the estimates are)."""
    rows = [row for r in results for row in r["rows"]]
    cols = ["input", "set", "trial", "estimator", *model.names, "cost", "converged", "seed",
            "hit_stops", *(f"peak_{name}" for name in model.stops)]
    return pd.DataFrame(rows)[cols]


def stage_inputs(exp, study, study_path, root: Path) -> dict:
    """The inputs the trials compare: the baseline PRBS, the designed u* and the
    study's lab baselines (design/prts.csv, design/multisine.csv) as the design scaled them."""
    files = {"optimal": "input.csv", **{k: f"{k}.csv" for k in study.lab_baselines.names}}
    inputs = {"prbs": exp.baseline()}
    verify_set(root / "design", tuple(files.values()), "oed design", study_path)
    for name, file in files.items():
        path = root / "design" / file
        inputs[name] = read_input_csv(path, study.N, study.T, study.model.input_name)
    return inputs


def theta_json(theta, names, **extra) -> dict:
    """``{"theta": {name: value}, **extra}``: a theta file of the stages."""
    return {"theta": dict(zip(names, map(float, theta))), **extra}
