"""Design an input for the one-segment seated trunk and compare it with the PRBS.

The data flow of ``oed design studies/seated_trunk.yaml`` written out in Python:

1. load the study (studies/seated_trunk.yaml, on models/seated_trunk.yaml);
2. build its Experiment (the closed loop and the experiment maps for N, T, sigma);
3. build the design problem at the model's nominal theta (the T criterion, the input
   box, the seat-angle and muscle-torque limits checked on the nonlinear closed
   loop, the autocorrelation band around the PRBS);
4. run the successive QP from the study's PRBS starts (multistart, best kept);
5. print trace F of u* against the PRBS (and against the PRBS scaled to its largest
   feasible amplitude), the predicted relative standard deviations under both, and
   save ``design_trunk.png`` and the input ``u_opt.csv``.

Run from the repository root::

    python examples/design_trunk.py [--quick] [--out DIR]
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
STUDY = REPO / "studies" / "seated_trunk.yaml"
DEFAULT_OUT = REPO / "examples" / "output" / "design_trunk"
#: --quick: samples, design iterations and multistart starts
QUICK = {"N": 100, "max_iterations": 40, "multistart": 1}


def parse_args(argv=None) -> argparse.Namespace:
    """Command-line options: ``--quick`` and ``--out DIR``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help=f"a 10 s experiment (N = {QUICK['N']}), at most "
                         f"{QUICK['max_iterations']} iterations, one start")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT,
                    help=f"output directory (default {DEFAULT_OUT.relative_to(REPO)})")
    return ap.parse_args(argv)


def quick_study(study, N: int, max_iterations: int, multistart: int):
    """The study with N samples, the autocorrelation lags capped at N / 2 and a smaller
    iteration and start budget (a :func:`dataclasses.replace` copy)."""
    d = study.design
    design = dataclasses.replace(d, max_lag=min(d.max_lag, N // 2),
                                 max_iterations=max_iterations, multistart=multistart)
    return dataclasses.replace(study, N=N, design=design)


def main(argv=None) -> int:
    """Run the design, print the results, save the figure; the exit status 0."""
    args = parse_args(argv)
    t_start = time.perf_counter()
    from oed.app.config import load_study
    from oed.design import (SCPOptions, build_problem, prbs_starts, run_multistart,
                            scaled_baseline, successive_qp)
    from oed.experiment.setup import Experiment

    study = load_study(STUDY)
    if args.quick:
        study = quick_study(study, **QUICK)
    d = study.design
    model = study.model
    exp = Experiment.from_study(study)
    theta = model.nominal.copy()                     # the design theta: the model's nominal
    at = exp.maps.at(theta)
    u_prbs = exp.baseline()
    problem = build_problem(at, d, u_prbs, source=str(STUDY))
    starts = prbs_starts(problem, study.prbs, d.multistart)
    res = run_multistart(problem, successive_qp, SCPOptions.from_config(d), starts)
    scaled = scaled_baseline(problem)

    rep_prbs = exp.fim_report(u_prbs, theta)
    rep_opt = exp.fim_report(res.u, theta)
    print(f"study: {study.name} (model {model.name}), N = {study.N} samples of "
          f"T = {study.T:g} s, estimated {', '.join(model.names)}")
    print(f"successive QP ({res.solver}): {res.status} after {res.iterations} iterations, "
          f"{res.seconds:.2f} s; {len(starts)} start(s), best: "
          f"{res.multistart['best_label']}")
    print(f"trace F: u* {res.trace_F:.6g}, PRBS {res.trace_F0:.6g}, "
          f"ratio {res.ratio:.4f}")
    print(f"PRBS scaled by {scaled['alpha']:.3f} (bound by {scaled['binding']}): trace F "
          f"{scaled['trace_F']:.6g}; u* vs it: {res.trace_F / scaled['trace_F']:.4f}")
    print(f"max |u*| = {np.max(np.abs(res.u)):.3f} {model.input_unit} "
          f"(limit {d.input_limit:g})")
    for name, o in res.outputs.items():
        print(f"output {name}: peak {o['nonlinear_peak']:.4g} (nonlinear), "
              f"{o['linear_peak']:.4g} (linear), limit {o['limit']:g}")
    print(f"{'parameter':>9} {'CRB rel. std PRBS':>18} {'CRB rel. std u*':>16}")
    for n in model.names:
        print(f"{n:>9} {100 * rep_prbs['crb_relative_std'][n]:17.2f}% "
              f"{100 * rep_opt['crb_relative_std'][n]:15.2f}%")

    args.out.mkdir(parents=True, exist_ok=True)
    t = exp.times
    np.savetxt(args.out / "u_opt.csv", np.column_stack([t, res.u]), delimiter=",",
               header=f"t,{model.input_name}", comments="", fmt="%.17g")
    seat = model.measured[0]
    k = exp.model.outputs.index(seat)
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(9, 6), sharex=True, constrained_layout=True)
    ax0.step(t, u_prbs, where="post", color="0.6", lw=1, label="PRBS")
    ax0.step(t, res.u, where="post", color="C0", lw=1.2, label="u*")
    for s in (-1, 1):
        ax0.axhline(s * d.input_limit, color="k", ls=":", lw=0.8)
    ax0.set_ylabel(f"{model.input_name} ({model.input_unit})")
    ax0.set_title(f"{study.name}: u* (trace F x{res.ratio:.2f} the PRBS's)")
    ax0.legend(fontsize=8, loc="upper right")
    ax1.plot(t + study.T, at.outputs(u_prbs)[:, k], color="0.6", lw=1, label="PRBS")
    ax1.plot(t + study.T, at.outputs(res.u)[:, k], color="C0", lw=1.2, label="u*")
    lim = d.output_limits.get(seat)
    if lim is not None:
        for s in (-1, 1):
            ax1.axhline(s * lim, color="C3", ls="--", lw=0.8)
    ax1.set_xlabel("t (s)")
    ax1.set_ylabel(f"{seat} ({model.output(seat).unit}, linearized)")
    ax1.legend(fontsize=8, loc="upper right")
    fig.savefig(args.out / "design_trunk.png", dpi=120)
    plt.close(fig)
    print(f"figure: {args.out / 'design_trunk.png'} ({time.perf_counter() - t_start:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
