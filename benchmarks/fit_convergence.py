"""How the trial fits converge: their iterations, and where a statistical stop would end them.

For Monte-Carlo trials of the study's virtual subject (the trials stage's inputs, seeds,
start and assumed motor noise, from the committed ``results/STUDY``), each fitted as
``oed trials`` fits it, this records every Levenberg-Marquardt iterate and reports

* the iterations the fit took and its convergence verdict;
* the first iterate where the relative offset of Bates and Watts (Technometrics 23:179,
  1981) is at most ``--offset`` (0.001: the remaining Gauss-Newton step is 0.1 % of the
  radius of the confidence region),

      c = sqrt(g^T H^-1 g / p) / sqrt((r^T r - g^T H^-1 g) / (n - p)),

  over the coordinates not held at a bound (H = J^T J, g = J^T r of the whitened
  residuals r, n of them);
* how far that iterate lies from the fit's end, in standard errors of the end
  (``max_i |z_i - z_end,i| / sqrt((H_end^-1)_ii)``, z = ln theta).

The fits are not changed; the numbers say what such a stop would save and cost.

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


def relative_offset(prob, z, r, H, g) -> float:
    """Bates and Watts' relative offset at an iterate, on its free coordinates."""
    free = ~prob.active_set(z, g)
    if not free.any():
        return 0.0
    Hf, gf = H[np.ix_(free, free)], g[free]
    q = float(gf @ np.linalg.lstsq(Hf, gf, rcond=None)[0])
    p, n = int(free.sum()), r.size
    rest = max(float(r @ r) - q, 1e-300)
    return float(np.sqrt(q / p) / np.sqrt(rest / (n - p)))


def _spread(x) -> str:
    return f"{statistics.median(x):.0f} median, {sum(x)} in all"


def recording(est, log_rows: list):
    """``est.problem`` that records (z, r, H, g) at every Jacobian of the fit."""
    build = est.problem

    def problem(*args, **kwargs):
        prob = build(*args, **kwargs)
        normal = prob.normal_equations

        def normal_equations(z, r):
            H, g = normal(z, r)
            log_rows.append((prob, z.copy(), r[:prob.n_residuals].copy(), H, g))
            return H, g

        prob.normal_equations = normal_equations
        return prob

    return problem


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
    est = estimator_for(exp, study.estimator)
    rows: list = []
    est.problem = recording(est, rows)
    print(f"== {study.name}: {study.estimator} fits of {args.trials} Monte-Carlo trials per "
          f"input, started at {str(source).replace(str(ROOT) + '/', '')}; relative-offset "
          f"stop at {args.offset:g} ==")
    print(f"{'input':>10} {'fits':>5} {'iterations':>22} {'to the stop':>22} "
          f"{'moved (SE)':>11} {'converged':>10} {'reach it':>9} {'s/fit':>6}")
    for name in args.inputs.split(","):
        u = inputs[name]
        its, stops, moved, conv, reach, secs = [], [], [], 0, 0, []
        for i in range(args.trials):
            y = subject.simulate(u, seed=trial_seed(study.trials.seed, "trials", name,
                                                    "montecarlo", i)).y
            rows.clear()
            t0 = time.perf_counter()
            with single_threaded_blas():                  # as in the trial workers
                fit = est.fit(u, y, theta0=theta0, multistarts=1, seed=i)
            secs.append(time.perf_counter() - t0)
            z_end, H_end = rows[-1][1], rows[-1][3]
            se = np.sqrt(np.maximum(np.diag(np.linalg.pinv(H_end)), 1e-300))
            first = next((k for k, (prob, z, r, H, g) in enumerate(rows)
                          if relative_offset(prob, z, r, H, g) <= args.offset), None)
            its.append(len(rows) - 1)
            conv += bool(fit.converged)
            if first is not None:
                reach += 1
                stops.append(first)
                moved.append(float(np.max(np.abs(rows[first][1] - z_end) / se)))
            else:
                stops.append(len(rows) - 1)

        print(f"{name:>10} {len(its):>5} {_spread(its):>22} {_spread(stops):>22} "
              f"{max(moved, default=0.0):>11.1e} {conv:>10} {reach:>9} "
              f"{statistics.median(secs):>6.2f}")


if __name__ == "__main__":
    main()
