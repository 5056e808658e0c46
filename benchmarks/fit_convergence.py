"""How the trial fits converge: the relative-offset stop against the numerical stops alone.

For Monte-Carlo trials of the study's virtual subject (the trials stage's inputs, seeds,
start and assumed motor noise, from the committed ``results/STUDY``), each is fitted as
``oed trials`` fits it twice:

* with the estimator's default stop, the relative offset of Bates and Watts
  (Technometrics 23:179, 1981) at most ``--offset`` (0.001: the remaining Gauss-Newton
  step is 0.1 % of the radius of the confidence region),

      c = sqrt(g^T H^-1 g / p) / sqrt((r^T r - g^T H^-1 g) / (n - p)),

  over the coordinates not held at a bound (H = J^T J, g = J^T r of the n whitened
  residuals);
* without it (``offset_tol = 0``): the fit runs until the relative cost decrease falls
  below ftol = 1e-14 (or another numerical stop).

It reports, per input: the iterations and the seconds of both, how many fits each calls
converged, and how far the stopped estimate lies from the exact optimum in standard
errors of the optimum (``max_i |z_i - z_exact,i| / sqrt((F^-1)_ii)``, z = ln theta, F the
estimator's posterior information at the optimum).

A converged fit is a stationary point of its cost, not always the lowest one: each trial
is also fitted from the virtual subject's truth (for ``pem`` with the noise model held
where the fit's holds it, at its start, so that both minimize the same cost), and
``local minima`` counts the fits whose cost lies more than 1e-3 above that fit's (the
stop itself leaves about 1e-5).

    python benchmarks/fit_convergence.py [--study studies/priess2015.yaml]
        [--inputs prbs,optimal] [--trials 12] [--offset 1e-3]
"""
from __future__ import annotations

import argparse
import logging
import statistics
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _spread(x) -> str:
    return f"{statistics.median(x):.0f} median, {sum(x)} in all"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--study", default=str(ROOT / "studies" / "priess2015.yaml"))
    ap.add_argument("--inputs", default="prbs,optimal")
    ap.add_argument("--trials", type=int, default=12)
    ap.add_argument("--offset", type=float, default=1e-3)
    args = ap.parse_args()
    logging.getLogger("oed").setLevel(logging.ERROR)
    from oed.app.config import load_study
    from oed.app.stages.common import assumed_motor, design_theta, results_dir, stage_inputs
    from oed.experiment.setup import Experiment
    from oed.experiment.subject import VirtualSubject
    from oed.identification.estimator import estimator_for
    from oed.identification.trials import trial_seed
    from oed.parallel import single_threaded_blas

    study = load_study(args.study)
    root = results_dir(args.study, ROOT / "results")
    motor, _ = assumed_motor(study, args.study, ROOT / "results")
    theta0, source = design_theta(study, args.study, None, ROOT / "results")
    exp = Experiment.from_study(study, motor=motor)
    inputs = stage_inputs(exp, study, args.study, root)
    subject = VirtualSubject.from_study(study, theta=study.theta_true)
    stopped = estimator_for(exp, study.estimator, offset_tol=args.offset)
    exact = estimator_for(exp, study.estimator, offset_tol=0.0)
    same = {"noise_theta": theta0} if study.estimator == "pem" else {}
    from_truth = estimator_for(exp, study.estimator, offset_tol=args.offset, **same)
    print(f"== {study.name}: {study.estimator} fits of {args.trials} Monte-Carlo trials per "
          f"input, started at {str(source).replace(str(ROOT) + '/', '')}; relative-offset "
          f"stop at {args.offset:g} against none ==")
    print(f"{'input':>10} {'fits':>5} {'iterations, stop':>22} {'iterations, none':>22} "
          f"{'s/fit':>11} {'converged':>10} {'moved (SE)':>11} {'local minima':>13}")
    for name in args.inputs.split(","):
        u = inputs[name]
        its, its0, secs, secs0, conv, conv0, moved, local = [], [], [], [], 0, 0, [], 0
        for i in range(args.trials):
            y = subject.simulate(u, seed=trial_seed(study.trials.seed, "trials", name,
                                                    "montecarlo", i)).y
            with single_threaded_blas():                  # as in the trial workers
                t0 = time.perf_counter()
                a = stopped.fit(u, y, theta0=theta0, multistarts=1, seed=i)
                t1 = time.perf_counter()
                b = exact.fit(u, y, theta0=theta0, multistarts=1, seed=i)
                t2 = time.perf_counter()
                F = exact.fisher(b.theta, u, scaling="relative")
                truth = from_truth.fit(u, y, theta0=study.theta_true, multistarts=1, seed=i)
            local += bool(a.cost > truth.cost + 1e-3)
            se = np.sqrt(np.maximum(np.diag(np.linalg.pinv(F)), 1e-300))
            its.append(a.n_iterations)
            its0.append(b.n_iterations)
            secs.append(t1 - t0)
            secs0.append(t2 - t1)
            conv += bool(a.converged)
            conv0 += bool(b.converged)
            moved.append(float(np.max(np.abs(np.log(a.theta / b.theta)) / se)))
        print(f"{name:>10} {len(its):>5} {_spread(its):>22} {_spread(its0):>22} "
              f"{statistics.median(secs):>5.2f}/{statistics.median(secs0):<5.2f} "
              f"{conv:>4}/{conv0:<5} {max(moved):>11.1e} {local:>13}")


if __name__ == "__main__":
    main()
