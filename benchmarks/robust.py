"""Cost of a robust design against the number of prior samples K (`make bench-robust`).

    python benchmarks/robust.py [--study STUDY.yaml] [--K 1 5 10 20] [--modes expected worst_case]

For each K and mode, in one process after a warm-up: the set-up of the robust
problem (K experiment maps and K nonlinear closed loops, built once), the
successive QP (the study's design options, the dual backend, the nonlinear
check of every sample), its iterations and time per iteration, and the
criterion over the samples against the PRBS.  The samples are the design theta
(the nominal) and K - 1 draws of a 20 % CV prior (seed 2026).
"""
from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def run(study_path, Ks, modes, solver="dual") -> list:
    from oed.app.config import load_study
    from oed.design import SCPOptions, build_problem, successive_qp
    from oed.design.robust import build_robust_problem
    from oed.experiment.setup import Experiment
    from oed.population.draws import draw_subjects

    study = load_study(study_path)
    exp = Experiment.from_study(study)
    theta = study.model.nominal
    local = build_problem(exp.maps.at(theta), study.design, exp.baseline())
    draws = draw_subjects(study.model, 0.2, max(Ks) - 1, 2026) if max(Ks) > 1 else None
    opt = SCPOptions.from_config(study.design, solver)
    rows = []
    for mode in modes:
        for K in Ks:
            thetas = theta[None, :] if K == 1 else np.vstack([theta[None, :], draws[: K - 1]])
            t0 = time.perf_counter()
            prob = build_robust_problem(local, exp.maps, thetas, mode)
            setup = time.perf_counter() - t0
            res = successive_qp(prob, opt)
            v, v0 = prob.sample_values(res.u), prob.sample_values(prob.u_ref)
            rows.append({"mode": mode, "K": K, "setup": setup, "seconds": res.seconds,
                         "iterations": res.iterations,
                         "per_iteration": res.seconds / max(res.iterations, 1),
                         "nonlinear_sims": (res.nonlinear or {}).get("evaluations", 0),
                         "status": res.status,
                         "mean_ratio": float(np.mean(v) / np.mean(v0)),
                         "worst_ratio": float(np.max(v) / np.max(v0))})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--study", default=str(ROOT / "studies" / "priess2015.yaml"))
    ap.add_argument("--K", type=int, nargs="+", default=[1, 5, 10, 20])
    ap.add_argument("--modes", nargs="+", default=["expected", "worst_case"])
    ap.add_argument("--solver", default="dual")
    a = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    print(f"== robust design vs K ({Path(a.study).name}, {a.solver}, nonlinear check per "
          "sample; seconds) ==")
    print(f"{'mode':>10} {'K':>3} {'setup':>7} {'design':>8} {'iters':>5} {'s/iter':>7} "
          f"{'NL sims':>7} {'J mean/PRBS':>11} {'J worst/PRBS':>12}  status")
    for r in run(a.study, a.K, a.modes, a.solver):
        print(f"{r['mode']:>10} {r['K']:>3} {r['setup']:7.2f} {r['seconds']:8.2f} "
              f"{r['iterations']:5d} {r['per_iteration']:7.3f} {r['nonlinear_sims']:7d} "
              f"{r['mean_ratio']:11.3f} {r['worst_ratio']:12.3f}  {r['status']}", flush=True)


if __name__ == "__main__":
    main()
