"""Fit a C3D recording of a virtual trial with the reference study's estimator.

The data flow of ``oed fit --data TRIAL.c3d`` written out in Python:

1. load the reference study (studies/priess2015.yaml) and build its Experiment;
2. simulate one PRBS trial on the study's virtual subject (``trials.truth``, with
   its sensor and motor noise) on a fine analog grid of ``--rate`` Hz, as a lab's
   acquisition system records it;
3. write the trial as a C3D file with ezc3d, with the channel labels and units of
   the study's ``recordings.c3d`` section (angles in degrees, torque in N.m);
4. read it back with :func:`oed.app.recordings.read_c3d_trial` (unit conversion and
   decimation to the study's sample time) and fit it with the study's estimator
   (:func:`oed.identification.estimator.estimator_for`), started at the nominal;
5. print the estimate against the truth with the Cramer-Rao standard deviation of the
   estimator's model (for the reference study's ``pem`` estimator with the sensor and
   the motor noise; for an output-error estimator also its standard deviation under
   both, the sandwich), and save ``fit_c3d.png``.

Run from the repository root::

    python examples/fit_c3d.py [--quick] [--out DIR]
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
STUDY = REPO / "studies" / "priess2015.yaml"
DEFAULT_OUT = REPO / "examples" / "output" / "fit_c3d"
#: analog rate of the recording (Hz)
RATE = 100.0
#: --quick: samples (the study's T = 0.1 s) and analog rate (Hz)
QUICK = {"N": 100, "rate": 20.0}


def parse_args(argv=None) -> argparse.Namespace:
    """Command-line options: ``--quick``, ``--out DIR``, ``--rate HZ``, ``--seed S``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help=f"a {QUICK['N'] // 10} s trial (N = {QUICK['N']}) recorded at "
                         f"{QUICK['rate']:g} Hz")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT,
                    help=f"output directory (default {DEFAULT_OUT.relative_to(REPO)})")
    ap.add_argument("--rate", type=float, default=None,
                    help="analog rate of the recording, Hz (a whole multiple of 1/T; default "
                         f"{RATE:g}, with --quick {QUICK['rate']:g})")
    ap.add_argument("--seed", type=int, default=2015, help="seed of the trial's noise")
    return ap.parse_args(argv)


def simulate_recording(study, theta, u, rate: float, seed: int):
    """One trial of the virtual subject on the analog grid of a recording.

    Parameters
    ----------
    study : oed.app.config.StudyConfig
    theta : (p,) the subject's parameters
    u : (N,) input, Nm, held over each sample of ``study.T`` s
    rate : analog rate (Hz); ``r = rate T`` frames per sample, a whole number
    seed : seed of the motor noise (held over each sample, as the study simulates it)
        and of the sensor noise (independent per frame)

    Returns
    -------
    frames_u : (N r + 1,) the input at every frame, Nm (the last frame: 0, after the trial)
    frames_y : (N r + 1, m) the measured angles at every frame, rad, at rest at frame 0
    r : int, frames per sample
    """
    from oed.experiment.subject import VirtualSubject

    r = int(round(rate * study.T))
    if r < 1 or abs(r - rate * study.T) > 1e-9:
        raise SystemExit(f"--rate {rate:g} Hz is not a whole multiple of 1/T = "
                         f"{1 / study.T:g} Hz")
    fine = VirtualSubject(study.model, theta, study.T / r)          # noise added here
    rng = np.random.default_rng(seed)
    # the study's motor noise, held over each sample T (its density fixes the level)
    w = study.motor.sequence(rng.standard_normal(u.size), study.T) if study.motor is not None \
        else np.zeros(u.size)
    clean, peak = fine.simulate_clean(np.repeat(u, r), motor=np.repeat(w, r))
    if not np.all(np.isfinite(clean)) or np.any(peak > fine.stops):
        raise SystemExit("the virtual subject passed the seat's stops in this trial; "
                         "try another --seed")
    y = np.vstack([np.zeros((1, clean.shape[1])), clean])[:, list(fine.measured_index)]
    y = y + np.asarray(study.sigma) * rng.standard_normal(y.shape)
    return np.append(np.repeat(u, r), 0.0), y, r


def write_c3d(path: Path, study, frames_u, frames_y, rate: float) -> Path:
    """An analog-only C3D file of one trial, labelled as the study's ``recordings.c3d``.

    Parameters
    ----------
    path : the .c3d file to write
    study : the study (its channel map names the labels and units)
    frames_u : (F,) input, Nm
    frames_y : (F, m) measured angles, rad, in the model's ``measured`` order
    rate : analog rate (Hz)
    """
    import ezc3d

    ch = study.recordings.channels
    to_unit = {"N.m": 1.0, "Nm": 1.0, "rad": 1.0, "deg": 180.0 / np.pi}
    signals = [study.model.input_name, *study.model.measured]
    values = [frames_u, *frames_y.T]
    labels = [ch[s].label for s in signals]
    units = [ch[s].unit for s in signals]
    data = np.vstack([v * to_unit[unit] for v, unit in zip(values, units)])
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = ("origin",)
    pts = np.zeros((4, 1, data.shape[1]))
    pts[3] = 1.0                                   # one marker at the origin
    c["data"]["points"] = pts
    c["parameters"]["ANALOG"]["RATE"]["value"] = [rate]
    c["parameters"]["ANALOG"]["LABELS"]["value"] = tuple(labels)
    c.add_parameter("ANALOG", "UNITS", units)
    c["data"]["analogs"] = data[None, :, :]
    c.write(str(path))
    return path


@dataclasses.dataclass
class Recording:
    """One trial as recorded and as read back at the study's sample time.

    Attributes
    ----------
    path : the C3D file
    frames : int, analog frames in the file (N r + 1)
    r : int, frames per sample
    u : (N,) the input read back, Nm
    y : (N, m) the measured angles read back, rad, in the model's ``measured`` order
    """

    path: Path
    frames: int
    r: int
    u: np.ndarray
    y: np.ndarray


@dataclasses.dataclass
class Fit:
    """The estimator's fit of one recording and its standard deviations.

    Attributes
    ----------
    estimator : the study's estimator (:func:`oed.identification.estimator.estimator_for`)
    result : its fit (``theta``, ``cost``, ``converged``, ``n_iterations``, ``seconds``)
    crb_std : (p,) Cramer-Rao standard deviation at the estimate of the estimator's model
        (for ``pem`` with the sensor and the motor noise, else sensor noise only)
    sandwich_std : (p,) the output-error estimator's standard deviation under sensor plus
        motor noise (the sandwich), or None (no motor noise, the ``pem`` estimator, or no
        nonlinear predictor)
    """

    estimator: object
    result: object
    crb_std: np.ndarray
    sandwich_std: np.ndarray | None


def study_and_rate(args: argparse.Namespace):
    """The reference study (``--quick``: N shortened) and the analog rate (Hz) of ``args``."""
    from oed.app.config import load_study

    study = load_study(STUDY)
    rate = args.rate if args.rate is not None else QUICK["rate"] if args.quick else RATE
    if args.quick:
        study = dataclasses.replace(study, N=QUICK["N"])
    return study, rate


def record_trial(study, u, out: Path, rate: float, seed: int) -> Recording:
    """Simulate one trial of input ``u`` (N,) on the virtual subject at ``study.theta_true``,
    write it as ``out/trial.c3d`` and read it back as the study's ``recordings`` say."""
    from oed.app.recordings import read_c3d_trial

    model = study.model
    out.mkdir(parents=True, exist_ok=True)
    frames_u, frames_y, r = simulate_recording(study, study.theta_true, u, rate, seed)
    c3d = write_c3d(out / "trial.c3d", study, frames_u, frames_y, rate)
    signals = {model.input_name: model.input_unit,
               **{n: model.output(n).unit for n in model.measured}}
    stops = {n: v for n, v in model.stops.items() if n in model.measured}
    u_rec, y_rec = read_c3d_trial(c3d, study.recordings, study.source, signals, study.N,
                                  study.T, stops)
    return Recording(c3d, frames_u.size, r, u_rec, y_rec)


def fit_recording(study, exp, rec: Recording) -> Fit:
    """Fit the recording with the study's estimator, started at the nominal, and its
    Cramer-Rao and (with motor noise) sandwich standard deviations at the estimate."""
    from oed.experiment.noise import (motor_output_covariance, noise_bounds,
                                      total_output_covariance)
    from oed.identification.estimator import estimator_for

    model = study.model
    est = estimator_for(exp)
    fit = est.fit(rec.u, rec.y, theta0=model.nominal, multistarts=study.trials.multistarts)
    theta = fit.theta
    crb_std = np.sqrt(np.diag(est.covariance(theta, rec.u)))
    sw_std = None
    if study.motor is not None and est.kind == "nonlinear":
        motor = motor_output_covariance(exp.model, theta, study.T, study.N, study.motor)
        tot = total_output_covariance(study.Sigma, study.N, motor, len(model.measured))
        S = est.predictor.sensitivity(theta, rec.u)
        sw_std = noise_bounds(S, theta, study.Sigma, tot, study.scaling).std()["sandwich"]
    return Fit(est, fit, crb_std, sw_std)


def print_results(study, rate: float, rec: Recording, f: Fit) -> None:
    """Print the recording, the fit, one row per parameter (truth, estimate, standard
    deviations, error / std) and how many estimates lie within 2 std of the truth."""
    names, truth = study.model.names, study.theta_true
    est, fit, crb_std, sw_std = f.estimator, f.result, f.crb_std, f.sandwich_std
    theta = fit.theta
    print(f"recording: {rec.path.name}, {rec.frames} frames at {rate:g} Hz "
          f"({rec.r} per sample), N = {study.N} samples of T = {study.T:g} s")
    print(f"fit ({est.kind} estimator, start at the nominal): cost {fit.cost:.6g}, "
          f"converged {fit.converged}, {fit.n_iterations} iterations, {fit.seconds:.2f} s")
    head = f"{'parameter':>9} {'truth':>11} {'estimate':>11} {'CRB std':>10}"
    head += f" {'sandwich std':>12}" if sw_std is not None else ""
    print(head + f" {'error/std':>9}")
    std = sw_std if sw_std is not None else crb_std
    for i, n in enumerate(names):
        line = f"{n:>9} {truth[i]:11.5g} {theta[i]:11.5g} {crb_std[i]:10.3g}"
        line += f" {sw_std[i]:12.3g}" if sw_std is not None else ""
        print(line + f" {(theta[i] - truth[i]) / std[i]:9.2f}")
    within = int(np.sum(np.abs(theta - truth) <= 2 * std))
    print(f"within 2 std of the truth: {within} of {len(names)} parameters "
          f"({'sandwich' if sw_std is not None else 'Cramer-Rao'} std)")


def draw_figure(path: Path, study, exp, rate: float, rec: Recording, f: Fit) -> None:
    """Save the figure: the recorded angles with the fit's prediction; the estimates'
    relative errors with their +-2 std bars."""
    model, names, truth = study.model, study.model.names, study.theta_true
    est, theta, crb_std, sw_std = f.estimator, f.result.theta, f.crb_std, f.sandwich_std
    y_hat = est.predictor.outputs(theta, rec.u) if est.predictor is not None else \
        exp.maps.at(theta, derivatives=False).outputs(rec.u)
    idx = [exp.model.outputs.index(n) for n in model.measured]
    t = exp.times + study.T
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(9, 7), constrained_layout=True)
    for j, n in enumerate(model.measured):
        line, = ax0.plot(t, np.degrees(rec.y[:, j]), ".", ms=3, label=f"{n} recorded")
        ax0.plot(t, np.degrees(y_hat[:, idx[j]]), "-", color=line.get_color(), lw=1,
                 label=f"{n} predicted at the estimate")
    ax0.set_xlabel("t (s)")
    ax0.set_ylabel("angle (deg)")
    ax0.set_title(f"C3D trial ({rate:g} Hz, decimated to {1 / study.T:g} Hz) and the "
                  f"{est.kind} fit")
    ax0.legend(fontsize=8, ncol=2)
    x = np.arange(len(names))
    rel = (theta - truth) / np.abs(truth)
    if sw_std is not None:
        ax1.errorbar(x, 100 * rel, yerr=200 * sw_std / np.abs(truth), fmt="none", capsize=3,
                     color="C1", label="+-2 std, sensor and motor noise (sandwich)")
    ax1.errorbar(x, 100 * rel, yerr=200 * crb_std / np.abs(truth), fmt="o", capsize=3,
                 color="C0", lw=2, label="estimate - truth, +-2 Cramer-Rao std (sensor noise)")
    ax1.axhline(0.0, color="k", lw=0.8)
    ax1.set_xticks(x, names)
    ax1.set_ylabel("relative error (%)")
    ax1.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    """Record, read back and fit one trial; print the results, save the figure; 0."""
    args = parse_args(argv)
    t_start = time.perf_counter()
    from oed.experiment.setup import Experiment

    study, rate = study_and_rate(args)
    exp = Experiment.from_study(study)
    u = exp.baseline()                               # the study's PRBS
    rec = record_trial(study, u, args.out, rate, args.seed)
    fit = fit_recording(study, exp, rec)
    print_results(study, rate, rec, fit)
    draw_figure(args.out / "fit_c3d.png", study, exp, rate, rec, fit)
    print(f"figure: {args.out / 'fit_c3d.png'} ({time.perf_counter() - t_start:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
