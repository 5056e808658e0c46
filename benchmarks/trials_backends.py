"""Fits per second of the simulated trials: local process pool vs Dask LocalCluster.

    python benchmarks/trials_backends.py [--study STUDY.yaml] [--fits 40] [--workers 1 2]

Each configuration runs the same ``--fits`` PRBS trials of the study (virtual
subject + multistart fit, the work of `oed trials`) from a cold start: the
time includes starting the workers (process pool) or the cluster (Dask) and
each worker's model build, as a user of `oed trials` sees it.  Beside the
wall time it reports the CPU time per fit, summed over this process and every
process it started (getrusage of the reaped children: the pool's workers, the
cluster's nannies and workers), which a shared machine disturbs much less than
the wall time.  The estimates of every configuration are checked to be
identical.
"""
from __future__ import annotations

import argparse
import logging
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default=str(ROOT / "studies" / "priess2015.yaml"))
    ap.add_argument("--fits", type=int, default=40)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    from oed.app.config import load_study
    from oed.experiment.setup import Experiment
    from oed.identification.trials import TrialTask, run_trials, trial_seed

    study = load_study(args.study)
    u = Experiment.from_study(study).baseline()
    tr = study.trials
    tasks = [TrialTask("prbs", "montecarlo", i, trial_seed(tr.seed, "trials", "prbs",
                                                           "montecarlo", i))
             for i in range(args.fits)]
    rows, ref = [], None
    for backend, scheduler in (("process pool", None), ("Dask LocalCluster", "local")):
        for w in args.workers:
            c0 = _cpu()
            t0 = time.perf_counter()
            res = run_trials(study, tasks, {"prbs": u}, study.model.nominal,
                             study.model.nominal, tr.multistarts, workers=w, progress=False,
                             scheduler=scheduler)
            dt = time.perf_counter() - t0
            cpu = (_cpu() - c0) / args.fits
            out = [r["row"] for r in res]
            same = ref is None or out == ref
            ref = ref or out
            rows.append((backend, w, dt, args.fits / dt, cpu, same))
            print(f"{backend:18s} workers={w}: {dt:7.2f} s, {args.fits / dt:6.2f} fits/s, "
                  f"{cpu:5.2f} CPU s/fit, identical={same}", flush=True)
    print()
    print(f"| backend | workers | wall time ({args.fits} fits, N = {study.N}) | fits/s | "
          "CPU s per fit |")
    print("|---|---|---|---|---|")
    for b, w, dt, fps, cpu, _ in rows:
        print(f"| {b} | {w} | {dt:.1f} s | {fps:.2f} | {cpu:.2f} |")
    return 0 if all(r[5] for r in rows) else 1


def _cpu() -> float:
    """User + system CPU seconds of this process and of its reaped descendants."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


if __name__ == "__main__":
    sys.exit(main())
