"""The comparison of the inputs across motor-noise levels (`make noise-sweep`).

The study's whole pipeline (prelim -> design -> trials -> table, each as `make all` runs
it, in a temporary directory) at 0.3x, 1x and 3x the study's motor-noise density and at
the density that makes the remnant under the PRBS 10 % of the output variance
(:mod:`oed.studies.noise_sweep`), with fewer Monte-Carlo trials.  Writes
results/STUDY/noise_sweep/: sweep.csv (per level and input: density, remnant, summed
relative MSE, the trials past the stops, the fraction of converged fits, the variance's
rank per parameter), sweep.md and sweep.png.

    python benchmarks/noise_sweep.py [--study studies/priess2015.yaml] [--monte-carlo 50]
"""
from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import pandas as pd
import yaml

ROOT = Path(__file__).resolve().parents[1]
FACTORS = (0.3, 1.0, 3.0)
REMNANT = 0.10
FILES = ("sweep.csv", "sweep.md", "sweep.png")


def _study_copy(study_path: Path, psd: float, mc: int, where: Path) -> Path:
    """The study with another motor-noise density and ``mc`` Monte-Carlo trials."""
    d = yaml.safe_load(study_path.read_text())
    model = Path(d["model"])
    d["model"] = str(model if model.is_absolute() else (study_path.parent / model).resolve())
    if isinstance(d.get("prior"), dict) and "file" in d["prior"]:
        d["prior"]["file"] = str((study_path.parent / d["prior"]["file"]).resolve())
    d.setdefault("noise", {}).setdefault("motor", {})["psd"] = float(psd)
    d["trials"].update(monte_carlo=int(mc), paper_trials=2)
    d["name"] = study_path.stem
    path = where / study_path.name
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    return path


def _run_level(study_path: Path, psd: float, mc: int, workers) -> tuple:
    """The pipeline at one density: (variance table of the Monte-Carlo set, estimates)."""
    from oed.app.stages import run_design, run_prelim, run_table, run_trials_stage
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        path = _study_copy(study_path, psd, mc, tmp)
        root = tmp / "results"
        run_prelim(path, workers=workers, progress=False, root=root)
        run_design(path, root=root)
        run_trials_stage(path, workers=workers, progress=False, root=root)
        run_table(path, root=root)
        out = root / study_path.stem
        table = pd.read_csv(out / "table" / "variance.csv")
        est = pd.read_csv(out / "trials" / "estimates.csv")
    return table, est


def _level(study, label: str, psd: float, remnant: float, table, est) -> dict:
    """One level's summary from its variance table and estimates (the Monte-Carlo set of
    the study's estimator)."""
    from oed.studies import noise_sweep as ns
    mc = table[(table["table"] == "montecarlo") & (table["estimator"] == study.estimator)]
    est = est[(est["set"] == "montecarlo") & (est["estimator"] == study.estimator)]
    by = est.groupby("input")
    return {"label": label, "psd": psd, "remnant": remnant,
            "rmse": ns.summed_relative_mse(est, study.model.names, study.theta_true),
            "ranks": ns.parameter_ranks(mc),
            "past_stops": by["hit_stops"].sum().astype(int).to_dict(),
            "converged": by["converged"].mean().to_dict()}


def _rows(d: dict) -> list:
    """sweep.csv's rows of one level, one per input."""
    return [{"level": d["label"], "psd": d["psd"], "remnant": d["remnant"], "input": k,
             "summed_relative_mse": d["rmse"][k],
             "trials_past_stops": d["past_stops"].get(k, 0),
             "converged_fraction": d["converged"].get(k, float("nan")),
             **{f"rank_{p}": int(v) for p, v in d["ranks"][k].items()}}
            for k in d["ranks"].columns]


def _markdown(levels: list, failed: list, mc: int, seconds: float) -> str:
    from oed.design.baselines import LABELS
    names = list(levels[0]["ranks"].index)
    lines = ["# Inputs across motor-noise levels", "",
             f"{mc} Monte-Carlo trials per input and level, the study's default estimator; "
             f"rank = the input's Monte-Carlo variance among the four (1 = lowest); past stops = "
             f"the trials that took the subject past the seat's stops (fitted all the same). "
             f"{seconds / 60:.1f} min.", "",
             "| level | density | remnant | input | summed rel. MSE | past stops | "
             + " | ".join(names) + " |", "|" + "---|" * (6 + len(names))]
    for d in levels:
        for k in d["ranks"].columns:
            lines.append(f"| {d['label']} | {d['psd']:.3g} | {100 * d['remnant']:.2g} % | "
                         f"{LABELS.get(k, k)} | {d['rmse'][k]:.3g} | "
                         f"{d['past_stops'].get(k, 0)} | "
                         + " | ".join(str(v) for v in d["ranks"][k]) + " |")
    best = [f"{d['label']}: {int((d['ranks']['optimal'] == 1).sum())} of {len(names)}"
            for d in levels]
    lines += ["", "u* has the lowest variance of the four for " + "; ".join(best) + "."]
    for f in failed:
        lines += ["", f"At {f['label']} ({f['psd']:.3g}, remnant {100 * f['remnant']:.2g} %) "
                  f"the pipeline stopped: {f['reason']}"]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--study", default=str(ROOT / "studies" / "priess2015.yaml"))
    ap.add_argument("--monte-carlo", type=int, default=50)
    ap.add_argument("--workers", default=None)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from oed.app.config import load_study
    from oed.experiment.setup import Experiment
    from oed.experiment.subject import VirtualSubject
    from oed.app.config import ConfigError
    from oed.files.formats import DataError, write_csv, write_text
    from oed.model.closed_loop import UnstableModelError
    from oed.files.outputs import OutputSet, study_sources
    from oed.report.noise import noise_sweep_figure
    from oed.studies import noise_sweep as ns

    t0 = time.perf_counter()
    study_path = Path(args.study).resolve()
    study = load_study(study_path)
    if study.motor is None:
        raise SystemExit(f"{study_path}: the study has no motor noise to sweep")
    out = ROOT / "results" / study_path.stem / "noise_sweep"
    outset = OutputSet(out, FILES, "noise sweep", sources=study_sources(study)).reserve()
    exp = Experiment.from_study(study)
    subject = VirtualSubject.from_study(study, study.theta_true)
    var = ns.output_variances(subject, exp.model, study.theta_true, exp.baseline(), study.T,
                              study.sigma)
    base = study.motor.psd
    plan = [(f"{f:g}x", f * base) for f in FACTORS]
    plan.append((f"{100 * REMNANT:g} % remnant", ns.density_for_remnant(var, REMNANT)))
    levels, rows, failed = [], [], []
    for label, psd in sorted(plan, key=lambda x: x[1]):
        print(f"== {label}: {psd:.4g} {study.model.motor_noise_unit}^2/Hz ==", flush=True)
        try:
            table, est = _run_level(study_path, psd, args.monte_carlo, args.workers)
        except (DataError, ConfigError, UnstableModelError, ValueError) as exc:
            # the pipeline a lab would run stops at this level: recorded, not hidden
            reason = str(exc).split(": ", 1)[-1]
            failed.append({"label": label, "psd": psd,
                           "remnant": ns.remnant_fraction(var, psd), "reason": reason})
            print(f"   the pipeline stopped: {reason}", flush=True)
            continue
        d = _level(study, label, psd, ns.remnant_fraction(var, psd), table, est)
        levels.append(d)
        rows += _rows(d)
        print(f"   remnant {100 * d['remnant']:.2g} %, summed relative MSE "
              + ", ".join(f"{k} {v:.3g}" for k, v in d["rmse"].items()), flush=True)
    if not levels:
        raise SystemExit("the pipeline stopped at every level")
    with outset as s:
        write_csv(s.path("sweep.csv"), pd.DataFrame(rows))
        write_text(s.path("sweep.md"), _markdown(levels, failed, args.monte_carlo,
                                                 time.perf_counter() - t0))
        noise_sweep_figure(levels, s.path("sweep.png"))
    print(f"wrote {out} in {(time.perf_counter() - t0) / 60:.1f} min")


if __name__ == "__main__":
    main()
