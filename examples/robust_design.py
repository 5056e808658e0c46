"""A robust design over a small prior on the reference study, against the local design.

The data flow of ``oed design`` with ``design.robust: {mode: expected}`` written out
in Python, on the reference study (studies/priess2015.yaml):

1. load the study and build its Experiment and the local design problem at the
   model's nominal theta (the design theta);
2. run the local design (successive QP at the nominal only);
3. take a handful of samples of the study's prior (``prior:``, the same draws
   :func:`oed.population.prior.prior_samples` gives, fewer of them) with the design
   theta as sample 0, and run the robust design
   (:func:`oed.design.safety.robust_design`) that maximizes the expected criterion
   (the mean trace F over the samples) while keeping the output limits for every
   sample on its nonlinear closed loop.  The study's safety cover (200 further
   draws) is left out to keep the example short;
4. print, at every sample, trace F and the peak of each limited output relative to
   its limit under the PRBS, the local design and the robust design; save
   ``robust_design.png``, the inputs (``u_local.csv``, ``u_robust.csv``) and the
   samples (``samples.csv``).

Run from the repository root::

    python examples/robust_design.py [--quick] [--out DIR]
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
DEFAULT_OUT = REPO / "examples" / "output" / "robust_design"
#: draws of the prior besides the design theta (the study's prior has 10)
SAMPLES = 3
#: --quick: samples N, draws of the prior, design iterations and multistart starts
QUICK = {"N": 100, "samples": 2, "max_iterations": 8, "multistart": 1}


def parse_args(argv=None) -> argparse.Namespace:
    """Command-line options: ``--quick``, ``--out DIR``, ``--samples K``, ``--mode``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help=f"a {QUICK['N'] // 10} s experiment (N = {QUICK['N']}), "
                         f"{QUICK['samples']} draws, at most {QUICK['max_iterations']} "
                         "iterations, one start")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT,
                    help=f"output directory (default {DEFAULT_OUT.relative_to(REPO)})")
    ap.add_argument("--samples", type=int, default=None,
                    help=f"draws of the prior (default {SAMPLES}, with --quick "
                         f"{QUICK['samples']}); the design theta is one more sample")
    ap.add_argument("--mode", default="expected", choices=["expected", "worst_case"],
                    help="the robust criterion: the mean over the samples (default) or the "
                         "worst sample's")
    return ap.parse_args(argv)


def small_prior_study(study, samples: int, N: int | None = None,
                      max_iterations: int | None = None, multistart: int | None = None):
    """The study with ``samples`` draws of its prior and no safety cover; with N, the
    autocorrelation lags capped at N / 2; optionally a smaller iteration and start budget
    (a :func:`dataclasses.replace` copy)."""
    d = study.design
    design = dataclasses.replace(
        d, max_iterations=d.max_iterations if max_iterations is None else max_iterations,
        multistart=d.multistart if multistart is None else multistart,
        max_lag=d.max_lag if N is None else min(d.max_lag, N // 2))
    prior = dataclasses.replace(study.prior, samples=samples, safety=None)
    return dataclasses.replace(study, N=study.N if N is None else N, design=design,
                               prior=prior)


@dataclasses.dataclass
class Designs:
    """The local and the robust design of one study, and the prior samples they serve.

    Attributes
    ----------
    exp : oed.experiment.setup.Experiment
    u_prbs : (N,) the study's PRBS, Nm
    local : the local design's result (successive QP at the design theta)
    robust : the robust design's result
    problem : the robust problem (its ``K`` samples, their FIMs and output peaks)
    thetas : (K, p) the samples; row 0 is the design theta
    prior : str, a description of the prior the samples were drawn from
    """

    exp: object
    u_prbs: np.ndarray
    local: object
    robust: object
    problem: object
    thetas: np.ndarray
    prior: str


def study_for(args: argparse.Namespace):
    """The reference study with the draws (and, with ``--quick``, the budget) of ``args``."""
    from oed.app.config import load_study

    study = load_study(STUDY)
    samples = args.samples if args.samples is not None else \
        QUICK["samples"] if args.quick else SAMPLES
    if args.quick:
        return small_prior_study(study, samples, QUICK["N"], QUICK["max_iterations"],
                                 QUICK["multistart"])
    return small_prior_study(study, samples)


def run_designs(study, mode: str) -> Designs:
    """The local design at the model's nominal theta, then the robust design (``mode``)
    over the study's prior samples, both from the study's PRBS starts."""
    from oed.design import (SCPOptions, build_problem, prbs_starts, run_multistart,
                            successive_qp)
    from oed.design.safety import robust_design
    from oed.experiment.setup import Experiment
    from oed.population.prior import prior_samples

    d = study.design
    exp = Experiment.from_study(study)
    theta = study.model.nominal.copy()                # the design theta
    u_prbs = exp.baseline()
    local = build_problem(exp.maps.at(theta), d, u_prbs, source=str(STUDY))
    options = SCPOptions.from_config(d)

    def starts(problem):
        return prbs_starts(problem, study.prbs, d.multistart)

    res_local = run_multistart(local, successive_qp, options, starts(local))
    thetas, desc = prior_samples(study, theta)        # sample 0: the design theta
    cres = robust_design(local, exp.maps, thetas, mode, options, starts)
    return Designs(exp, u_prbs, res_local, cres.result, cres.problem, thetas, desc)


def sample_scores(designs: Designs) -> tuple[dict, dict]:
    """Per sample, trace F and the largest peak / effective limit of each input.

    Returns
    -------
    trace : {"PRBS", "local", "robust"} -> (K,) trace F at every sample
    worst : the same keys -> (K,) the largest nonlinear peak / effective limit over the
        limited outputs at every sample
    """
    rp = designs.problem
    inputs = {"PRBS": designs.u_prbs, "local": designs.local.u, "robust": designs.robust.u}
    trace = {k: np.trace(rp.sample_fims(u), axis1=1, axis2=2) for k, u in inputs.items()}
    peaks = {k: rp.output_summary(u) for k, u in inputs.items()}
    outs = list(peaks["PRBS"])
    # per sample: the largest peak / effective limit over the limited outputs
    worst = {k: np.max([np.asarray(p[o]["nonlinear_peak_per_sample"]) / p[o]["effective_limit"]
                        for o in outs], axis=0) for k, p in peaks.items()}
    return trace, worst


def print_results(study, designs: Designs, mode: str, trace: dict, worst: dict) -> None:
    """Print the study, both designs' runs, the per-sample table and the summaries."""
    d, rp = study.design, designs.problem
    print(f"study: {study.name}, N = {study.N} samples of T = {study.T:g} s, criterion "
          f"{d.criterion} (maximize trace F), {len(study.model.names)} parameters")
    print(f"prior: {designs.prior} ({rp.K} samples; the design theta is sample 0)")
    for name, r in (("local", designs.local), ("robust", designs.robust)):
        print(f"{name} design: {r.status} after {r.iterations} iterations, {r.seconds:.1f} s")
    print(f"robust mode: {mode}; the limits hold for every sample on its nonlinear "
          "closed loop (no safety cover)")
    print(f"{'sample':>6} {'trF PRBS':>10} {'trF local':>10} {'trF robust':>10} "
          f"{'peak/limit PRBS':>15} {'local':>6} {'robust':>6}")
    for k in range(rp.K):
        print(f"{k:>6} {trace['PRBS'][k]:10.4g} {trace['local'][k]:10.4g} "
              f"{trace['robust'][k]:10.4g} {worst['PRBS'][k]:15.3f} {worst['local'][k]:6.3f} "
              f"{worst['robust'][k]:6.3f}")
    for k in ("local", "robust"):
        mean = float(np.mean(trace[k]))
        print(f"{k}: mean trace F {mean:.5g} ({mean / np.mean(trace['PRBS']):.3f} "
              f"x the PRBS's), worst sample {np.min(trace[k]):.5g}; samples past a limit: "
              f"{int(np.sum(worst[k] > 1.0 + 1e-9))} of {rp.K}")


def write_csvs(out: Path, model, designs: Designs) -> None:
    """Write ``u_local.csv`` and ``u_robust.csv`` (t in s, the input in Nm) and
    ``samples.csv`` (one prior sample per row, one column per parameter) into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    t = designs.exp.times
    np.savetxt(out / "u_local.csv", np.column_stack([t, designs.local.u]), delimiter=",",
               header=f"t,{model.input_name}", comments="", fmt="%.17g")
    np.savetxt(out / "u_robust.csv", np.column_stack([t, designs.robust.u]), delimiter=",",
               header=f"t,{model.input_name}", comments="", fmt="%.17g")
    np.savetxt(out / "samples.csv", designs.thetas, delimiter=",",
               header=",".join(model.names), comments="", fmt="%.17g")


def draw_figure(path: Path, study, designs: Designs, mode: str, trace: dict,
                worst: dict) -> None:
    """Save the figure: both inputs; trace F per sample relative to the PRBS's; the
    largest peak / effective limit per sample under the PRBS and both designs."""
    model, rp, t = study.model, designs.problem, designs.exp.times
    fig, axes = plt.subplots(3, 1, figsize=(9, 9), constrained_layout=True)
    ax = axes[0]
    ax.step(t, designs.local.u, where="post", color="C1", lw=1, label="local (nominal)")
    ax.step(t, designs.robust.u, where="post", color="C0", lw=1.2, label=f"robust ({mode})")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"{model.input_name} ({model.input_unit})")
    ax.set_title(f"{study.name}: local vs robust design over {rp.K} prior samples")
    ax.legend(fontsize=8, loc="upper right")
    x = np.arange(rp.K)
    w = 0.38
    ax = axes[1]
    for j, k in enumerate(("local", "robust")):
        ax.bar(x + (j - 0.5) * w, trace[k] / trace["PRBS"], w, color=("C1", "C0")[j], label=k)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_ylabel("trace F / trace F(PRBS)")
    ax.set_xticks(x, ["0 (design theta)", *map(str, x[1:])])
    ax.legend(fontsize=8)
    ax = axes[2]
    for j, k in enumerate(("PRBS", "local", "robust")):
        ax.bar(x + (j - 1) * 0.27, worst[k], 0.27, color=("0.6", "C1", "C0")[j], label=k)
    ax.axhline(1.0, color="C3", ls="--", lw=1)
    ax.set_ylabel("largest peak / effective limit\n(nonlinear loop)")
    ax.set_xticks(x, ["0 (design theta)", *map(str, x[1:])])
    ax.set_xlabel("prior sample")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    """Run the local and the robust design, print the results, save the figure; 0."""
    args = parse_args(argv)
    t_start = time.perf_counter()
    study = study_for(args)
    designs = run_designs(study, args.mode)
    trace, worst = sample_scores(designs)
    print_results(study, designs, args.mode, trace, worst)
    write_csvs(args.out, study.model, designs)
    draw_figure(args.out / "robust_design.png", study, designs, args.mode, trace, worst)
    print(f"figure: {args.out / 'robust_design.png'} ({time.perf_counter() - t_start:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
