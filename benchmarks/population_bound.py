"""What one safe input can reach on a population: the worst-case design over the population
itself (`make population-bound`).

    python benchmarks/population_bound.py [--study studies/priess2015.yaml]

The population comparison (``oed population``) asks whether the robust worst-case
design's worst subject gets at least the information of the local designs' worst
subjects, and whether the robust designs keep every subject inside the stops.  This
script measures how far the two can hold together: it designs the worst-case input
over the population's own true parameters (read from results/STUDY/population/
subjects.csv; no lab holds them -- an oracle), with every subject's output limits on
its own nonlinear closed loop, from the PRBS scaled into them.  Its worst subject's
criterion bounds (locally: the successive QP finds a local optimum) what any single
input that keeps the whole population inside the stops can give the worst subject.

Writes results/STUDY/population_bound.json (beside the population/ output set, which
its stage replaces as a whole).
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def run(study_path, out_path=None) -> dict:
    import pandas as pd

    from oed.app.config import load_study
    from oed.design import SCPOptions, build_problem, successive_qp
    from oed.design.robust import build_robust_problem
    from oed.experiment.setup import Experiment
    from oed.files.formats import write_json
    from oed.app.stages import results_dir

    study = load_study(study_path)
    pop_dir = results_dir(study_path, ROOT / "results") / "population"
    subjects = pd.read_csv(pop_dir / "subjects.csv")
    thetas = subjects[study.model.names].to_numpy(float)
    exp = Experiment.from_study(study)
    local = build_problem(exp.maps.at(study.model.nominal), study.design, exp.baseline(),
                          source=str(study.source))
    t0 = time.perf_counter()
    prob = build_robust_problem(local, exp.maps, thetas, "worst_case")
    setup = time.perf_counter() - t0
    opt = SCPOptions.from_config(study.design, "dual")
    res = successive_qp(prob, opt)
    tr = np.array([float(np.trace(at.fim(res.u))) for at in prob.samples_at])
    peaks = prob.output_summary(res.u)
    out = {
        "study": str(study_path), "subjects": int(len(thetas)),
        "what": "worst-case design over the population's own true parameters (an oracle), "
                "every subject's limits on its nonlinear loop; a local bound on what one "
                "input that keeps the population inside the stops gives its worst subject",
        "status": res.status, "iterations": int(res.iterations),
        "setup_seconds": setup, "design_seconds": float(res.seconds),
        "start_scale_of_prbs": float(np.max(np.abs(prob.u0)) /
                                     np.max(np.abs(prob.u_ref))),
        "worst_trace_F": float(tr.min()), "worst_subject": int(np.argmin(tr)),
        "median_trace_F": float(np.median(tr)),
        "worst_criterion": float(-tr.min()) if study.design.criterion == "T" else None,
        "largest_nonlinear_peaks": {k: v["nonlinear_peak"] for k, v in peaks.items()},
        "subjects_file": str(pop_dir / "subjects.csv"),
    }
    write_json(Path(out_path) if out_path else pop_dir.parent / "population_bound.json", out)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--study", default=str(ROOT / "studies" / "priess2015.yaml"))
    ap.add_argument("--out", default=None, help="default: results/STUDY/population_bound.json")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    for n in ("oed.experiment.subject", "oed.experiment.predictor"):
        logging.getLogger(n).setLevel(logging.WARNING)
    out = run(args.study, args.out)
    print(json.dumps({k: v for k, v in out.items() if k != "what"}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
