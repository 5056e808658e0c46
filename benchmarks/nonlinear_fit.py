"""Benchmark of the nonlinear predictor and estimator (`make bench`).

For the reference study (N = 300): the predictor's build with an empty compile
cache (C generation + gcc) and with a warm one; one trajectory and one
trajectory + Jacobian, compiled and in CasADi's virtual machine; and the wall
time of one fit (one start, 10 % from the subject, as from a theta_hat) of the
nonlinear and the linear estimator, and of the prediction-error estimator when the study
has motor noise (its noise model, one Cholesky factor, built once before the fits as in
the trials), on trials of the study's virtual subject, with one BLAS thread as in the trial
workers.

    python benchmarks/nonlinear_fit.py [--trials 10] [--study studies/priess2015.yaml]
"""
from __future__ import annotations

import argparse
import logging
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _time(f, repeat: int = 10) -> float:
    f()
    t0 = time.perf_counter()
    for _ in range(repeat):
        f()
    return (time.perf_counter() - t0) / repeat


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--study", default=str(ROOT / "studies" / "priess2015.yaml"))
    ap.add_argument("--trials", type=int, default=10)
    args = ap.parse_args()
    logging.getLogger("oed").setLevel(logging.ERROR)
    from oed.app.config import load_study
    from oed.identification.estimator import estimator_for
    from oed.experiment.setup import Experiment
    from oed.experiment.predictor import NonlinearPredictor
    from oed.experiment.subject import VirtualSubject
    from oed.parallel import single_threaded_blas

    study = load_study(args.study)
    exp = Experiment.from_study(study)
    model, N, T = exp.model, study.N, study.T
    print(f"== nonlinear predictor: {study.name}, N = {N}, {model.n_states} states, "
          f"p = {model.n_params}, {study.substeps} substeps ==")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["OED_CACHE"] = tmp
        t0 = time.perf_counter()
        NonlinearPredictor(model, N, T, study.Sigma, substeps=study.substeps, compile=True)
        cold = time.perf_counter() - t0
        t0 = time.perf_counter()
        P = NonlinearPredictor(model, N, T, study.Sigma, substeps=study.substeps, compile=True)
        warm = time.perf_counter() - t0
        vm = NonlinearPredictor(model, N, T, study.Sigma, substeps=study.substeps,
                                compile=False)
        u = exp.baseline()
        th = study.theta_true
        print(f"build: {cold:.1f} s with an empty cache (C generation + compilation), "
              f"{warm:.2f} s from the cache")
        for name, pr in (("compiled", P), ("CasADi VM", vm)):
            a = _time(lambda: pr.outputs(th, u))
            b = _time(lambda: pr.outputs_and_sensitivity(th, u))
            print(f"{name:>10}: trajectory {1e3 * a:6.1f} ms, trajectory + Jacobian "
                  f"{1e3 * b:6.1f} ms")
        exp._predictor = P
        subject = VirtualSubject.from_study(study, theta=th)
        rng = np.random.default_rng(0)
        start = np.clip(th * np.exp(0.1 * rng.standard_normal(th.size)), study.model.lower,
                        study.model.upper)
        kinds = ("nonlinear", "linear") + (("pem",) if exp.motor is not None else ())
        ests = {k: estimator_for(exp, k) for k in kinds}
        if "pem" in ests:
            ests["pem"].whitener(start)                   # the noise model, as in the trials
        times = {k: [] for k in kinds}
        cpu = {k: [] for k in kinds}
        its = {k: [] for k in kinds}
        for i in range(args.trials):
            y = subject.simulate(u, seed=i).y
            for kind in times:
                c0 = time.process_time()
                with single_threaded_blas():          # as in the trial workers
                    r = ests[kind].fit(u, y, theta0=start, multistarts=1)
                cpu[kind].append(time.process_time() - c0)
                times[kind].append(r.seconds)
                its[kind].append(r.n_iterations)
        motor = "none" if exp.motor is None else exp.motor.describe(
            study.model.motor_noise_unit or "")
        print(f"== one fit, one start (PRBS trials of the study's subject, motor noise "
              f"{motor}) ==")
        for kind in times:
            t = times[kind]
            print(f"{kind:>10}: median {statistics.median(t):.3f} s wall "
                  f"({statistics.median(cpu[kind]):.3f} s CPU: the wall time on an idle core), "
                  f"max {max(t):.3f} s, {statistics.median(its[kind]):.0f} iterations "
                  f"(median of {len(t)})")


if __name__ == "__main__":
    main()
