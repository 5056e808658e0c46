"""The ``oed`` command line: built here, in one place, over the stage functions.

Each subcommand parses its arguments, calls one function of :mod:`oed.app.stages`
and prints the result; errors in user input (YAML, JSON, CSV) exit with
status 2 and a one-line message naming the file and the field.
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys

from oed.app import stages
from oed.app.config import ConfigError
from oed.design.problem import InfeasibleStartError
from oed.files.formats import DataError, json_text, write_json
from oed.files.outputs import check_output_file

log = logging.getLogger("oed")

#: exit status of a run ended by a signal: 128 + the signal number
EXIT_SIGINT, EXIT_SIGTERM = 128 + signal.SIGINT, 128 + signal.SIGTERM


class Terminated(BaseException):
    """Raised in the main thread when the process receives SIGTERM (or SIGHUP)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _on_signal(signum, frame):  # noqa: ARG001 (signal handler signature)
    raise Terminated(signum)


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (``oed: error: ...``, exit 2) and no usage dump."""

    def error(self, message):
        self.exit(2, f"oed: error: {self.prog}: {message} (see `{self.prog} --help`)\n")


def _workers(text: str) -> int:
    """--workers: an integer >= 1."""
    from oed.parallel import parse_workers

    try:
        return parse_workers(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc).split(": ", 1)[1]) from None


def _emit(data: dict, as_json: bool, out: str | None, text_fn) -> None:
    if out:
        write_json(out, data)
        log.info("wrote %s", out)
    if as_json:
        print(json_text(data), end="")
    elif not out:
        print(text_fn(data))


def _print_json(d) -> None:
    print(json_text(d), end="")


# ------------------------------------------------------------------ text of the reports
def _model_text(r: dict) -> str:
    lines = [f"model {r['model']}: {len(r['states'])} states {r['states']}",
             f"outputs {r['outputs']}", "poles (1/s):"]
    lines += [f"  {re:+.6g} {im:+.6g}j" for re, im in r["poles"]]
    lines.append(f"DC gain from {r['inputs'][0]}: " +
                 ", ".join(f"{k} {v:.4g}" for k, v in r["dc_gain"].items()))
    return "\n".join(lines)


def _fim_text(r: dict) -> str:
    lines = [f"Fisher information of {r['input']} ({r['estimator']} model; N = {r['N']}, "
             f"T = {r['T']} s, sigma = {r['sigma']}, scaling = {r['scaling']})",
             f"trace F = {r['trace']:.6g}   log det F = "
             + (f"{r['logdet']:.6g}" if r["logdet"] is not None else
                f"-inf (rank {r['rank']} of {len(r['parameters'])}: not identifiable)")]
    if r["logdet"] is None:
        return "\n".join(lines)
    lines.append("Cramer-Rao standard deviations:")
    for name in r["parameters"]:
        lines.append(f"  {name:>4}: {r['theta'][name]:>10.4g}  +- {r['crb_std'][name]:.4g} "
                     f"({100 * r['crb_relative_std'][name]:.3g} %)")
    return "\n".join(lines)


def _design_text(s: dict) -> str:
    lines = [f"design ({s['solver']}): {s['status']} after {s['iterations']} iterations, "
             f"{s['seconds']:.2f} s",
             f"trace F ratio vs PRBS {s['ratio']:.4g}; vs the largest feasible PRBS scaling "
             f"(x{s['scaled_prbs']['alpha']:.3g}, bound by {s['scaled_prbs']['binding']}) "
             f"{s['ratio_vs_scaled_prbs']:.4g}",
             "max violation: " + ", ".join(f"{k} {v:.2g}" for k, v in s["max_violation"].items())]
    if s.get("multistart") and s["multistart"]["starts"] > 1:
        ms = s["multistart"]
        lines.append(f"multistart: {ms['starts']} starts, ratios "
                     + ", ".join(f"{r:.4g}" for r in ms["ratios"])
                     + f" (best: {ms['best_label']}; spread {ms['spread']:.3g})")
    if s["qcqp"]:
        q = s["qcqp"]
        lines.append(f"QCQP (Ipopt): {q['status']} after {q['iterations']} iterations, "
                     f"{q['seconds']:.2f} s, ratio {q['ratio']:.4g}, max violation "
                     f"{max(q['max_violation'].values()):.2g}")
    return "\n".join(lines)


# ------------------------------------------------------------------ commands
def cmd_model(a) -> None:
    if a.out:
        check_output_file(a.out, "the model JSON")
    _emit(stages.model_report(a.model, a.theta), a.json, a.out, _model_text)


def cmd_fim(a) -> None:
    if a.out:
        check_output_file(a.out, "the FIM JSON")
    _emit(stages.fim_report(a.study, a.input, a.theta, a.estimator), a.json, a.out, _fim_text)


def cmd_design(a) -> None:
    print(_design_text(stages.run_design(a.study, a.theta, a.out, a.solver,
                                         False if a.no_qcqp else None, root=a.results)))


def cmd_prelim(a) -> None:
    _print_json(stages.run_prelim(a.study, a.out, a.workers, root=a.results,
                                  scheduler=a.scheduler))


def cmd_trials(a) -> None:
    est = stages.run_trials_stage(a.study, a.out, a.workers, root=a.results,
                                  scheduler=a.scheduler)
    print(f"{len(est)} fits, {int(est['converged'].sum())} converged")


def cmd_table(a) -> None:
    _print_json(stages.run_table(a.study, a.out, root=a.results))


def cmd_fit(a) -> None:
    _print_json(stages.run_fit(a.study, a.data if len(a.data) > 1 else a.data[0], a.out,
                               a.theta, root=a.results))


def _sequential_text(s: dict) -> str:
    """The Monte-Carlo of `oed sequential --replicates R` per round, as a lab reads it."""
    mc = s["monte_carlo"]
    n, conf = mc["replicates"], round(100 * mc["confidence"])
    lines = [f"sequential redesign, criterion {s['criterion']}: {n} replicates (paired noise "
             f"seeds), mean [{conf} % interval]; differences sequential - other, < 0: "
             "sequential better, wins of n"]
    for m, label, k in (("criterion_at_truth", f"criterion {s['criterion']} at the truth", 1),
                        ("rms_rel_error", "RMS relative error (%)", 100)):
        lines.append(f"{label}:")
        for j, t in enumerate(mc["trials"]):
            cells = []
            for st, v in mc["per_strategy"].items():
                d = v[m]
                ci = (f" [{k * d['low'][j]:.4g}, {k * d['high'][j]:.4g}]"
                      if d["low"][j] is not None else "")
                cells.append(f"{st} {k * d['mean'][j]:.4g}{ci}")
            if j > 0:
                for p, v in mc["paired"].items():
                    d = v[m]
                    ci = (f" [{k * d['low'][j - 1]:+.3g}, {k * d['high'][j - 1]:+.3g}]"
                          if d["low"][j - 1] is not None else "")
                    cells.append(f"{p} {k * d['mean'][j - 1]:+.3g}{ci} wins "
                                 f"{d['wins'][j - 1]}/{n}")
            lines.append(f"  {t} trials: " + "; ".join(cells))
    lines.append("trials past the stops (rounds >= 1): " + ", ".join(
        f"{st} {v['trials']} of {v['of']}" for st, v in mc["trials_past_stops"].items())
        + f"; round-0 PRBS {mc['round0_past_stops']['trials']} of "
          f"{mc['round0_past_stops']['of']}")
    return "\n".join(lines)


def cmd_sequential(a) -> None:
    from oed.app.stages.sequential import run_sequential_stage

    s = run_sequential_stage(a.study, a.rounds, a.criterion, a.out, root=a.results,
                             replicates=a.replicates, workers=a.workers,
                             progress=not a.no_progress)
    if a.replicates == 1:
        _print_json(s)
    else:
        print(_sequential_text(s))


def cmd_population(a) -> None:
    from oed.app.stages.population import run_population_stage

    s = run_population_stage(a.study, a.subjects, a.trials, a.prelim_trials, a.workers, a.seed,
                             a.out, root=a.results, progress=not a.no_progress)
    print(json_text({k: s[k] for k in ("settings", "checks")}), end="")
    for d, v in s["designs"].items():
        print(f"{d:>18}: trace F at truth median {v['trace_F']['median']:.4g}, min "
              f"{v['trace_F']['min']:.4g}; past stops {v['subjects_past_stops_clean']} "
              f"(noise-free), {v['subjects_with_trial_past_stops']} (noisy trials) of "
              f"{v['subjects']}; median RMS relative error {v['rms_relmse_median']:.3g}")


def cmd_next(a) -> None:
    from oed.app.stages.sequential import run_next

    _print_json(run_next(a.study, a.data, a.criterion, a.out, a.theta, root=a.results))


# ------------------------------------------------------------------ parser
def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="oed", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv: debug)")
    sub = p.add_subparsers(dest="command", required=True)
    theta_help = "'nominal' or a JSON file {name: value}"

    m = sub.add_parser("model", help="closed-loop state-space model at theta")
    m.add_argument("model", help="model YAML file (e.g. models/seated_balance.yaml)")
    m.add_argument("--theta", default="nominal", help=theta_help)
    m.add_argument("--json", action="store_true", help="print JSON")
    m.add_argument("--out", help="also write the JSON to this file")
    m.set_defaults(func=cmd_model)

    f = sub.add_parser("fim", help="Fisher information of an input")
    f.add_argument("study", help="study YAML file")
    f.add_argument("--input", help="input CSV with columns t and the model's input "
                                   "(default: the baseline PRBS)")
    f.add_argument("--theta", default="nominal", help=theta_help)
    f.add_argument("--estimator", choices=("nonlinear", "linear"),
                   help="F of the nonlinear closed loop or of the linearized model "
                        "(default: the study's estimator)")
    f.add_argument("--json", action="store_true", help="print JSON")
    f.add_argument("--out", help="also write the JSON to this file")
    f.set_defaults(func=cmd_fim)

    def stage(name, help_, func):
        s = sub.add_parser(name, help=help_)
        s.add_argument("study", help="study YAML file")
        s.add_argument("--results", default="results", help="results root (default: results)")
        s.set_defaults(func=func)
        return s

    d = stage("design", "optimize the input (successive QP) and write design/", cmd_design)
    d.add_argument("--theta", default=None,
                   help=theta_help + " (default: prelim/theta_hat.json if present)")
    d.add_argument("--out", default=None, help="output directory (default results/STUDY/design)")
    d.add_argument("--solver", choices=["dual", "highs", "daqp", "qpoases", "osqp"], default=None,
                   help="QP solver (default: the study's design.solver)")
    d.add_argument("--no-qcqp", action="store_true", help="skip the Ipopt QCQP baseline")

    for name, help_, func in (
            ("prelim", "preliminary PRBS trials on the virtual subject -> theta_hat", cmd_prelim),
            ("trials", "simulated trials of the PRBS and u*, each fitted", cmd_trials)):
        s = stage(name, help_, func)
        s.add_argument("--out", default=None)
        s.add_argument("--workers", type=_workers, default=None,
                       help="processes, an integer >= 1 (default: $OED_WORKERS, else all cores)")
        s.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="run the trials on Dask: 'local' (a LocalCluster of --workers "
                            "processes) or a scheduler address tcp://HOST:PORT (default: "
                            "$OED_SCHEDULER, else the local process pool)")

    stage("table", "variance table and figure from the trials", cmd_table).add_argument(
        "--out", default=None)

    s = stage("fit", "fit recorded trials (CSV: trial, t, the input, the measured outputs; or "
                     "one C3D trial)", cmd_fit)
    s.add_argument("--data", required=True, nargs="+", metavar="FILE",
                   help="CSV with columns trial,t,<input>,<measured outputs> (seated balance: "
                        "trial,t,u,a1,a2), or a .c3d file of one trial (channels mapped by the "
                        "study's recordings.c3d); several files are fitted together")
    s.add_argument("--out", default=None, help="default results/STUDY/fit/DATA")
    s.add_argument("--theta", default=None, help="first start: " + theta_help +
                   " (default: prelim/theta_hat.json if present)")
    s = stage("sequential", "sequential redesign on the virtual subject, against repeating "
                            "u* and the PRBS", cmd_sequential)
    s.add_argument("--rounds", type=_rounds, default=3,
                   help="designed rounds after the PRBS trial, 1..20 (default 3)")
    s.add_argument("--criterion", choices=["T", "D", "A", "E"], default=None,
                   help="criterion of the redesign (default: the study's)")
    s.add_argument("--replicates", type=_int_range("--replicates", 1, 1000), default=1,
                   help="noise realizations of the whole loop (paired across the strategies), "
                        "1..1000 (default 1: one realization, the study's seed)")
    s.add_argument("--workers", type=_workers, default=None,
                   help="processes for the replicates, an integer >= 1 (default: "
                        "$OED_WORKERS, else all cores); the results do not depend on it")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--out", default=None, help="default results/STUDY/sequential")

    s = stage("next", "fit the recorded trials and write the next input (designed with "
                      "their information as a prior)", cmd_next)
    s.add_argument("--data", required=True, metavar="FILE",
                   help="CSV of the recorded trials, the format of `oed fit`")
    s.add_argument("--criterion", choices=["T", "D", "A", "E"], default=None,
                   help="criterion of the design (default: the study's)")
    s.add_argument("--theta", default=None, help="start of the fit: " + theta_help +
                   " (default: prelim/theta_hat.json if present)")
    s.add_argument("--out", default=None, help="default results/STUDY/next")

    s = stage("population", "compare the PRBS, the local and the robust designs on virtual "
                            "subjects drawn from the study's prior", cmd_population)
    s.add_argument("--subjects", type=_int_range("--subjects", 1, 1000), default=50,
                   help="virtual subjects, 1..1000 (default 50)")
    s.add_argument("--trials", type=_int_range("--trials", 1, 100), default=4,
                   help="noisy trials per subject and design, 1..100 (default 4)")
    s.add_argument("--prelim-trials", type=_int_range("--prelim-trials", 1, 20), default=3,
                   help="PRBS trials of each subject's prelim session, 1..20 (default 3)")
    s.add_argument("--seed", type=_int_range("--seed", 0, 2 ** 32 - 1), default=None,
                   help="the population's seed (default: trials.seed; not the prior's)")
    s.add_argument("--workers", type=_workers, default=None,
                   help="processes, an integer >= 1 (default: $OED_WORKERS, else all cores)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--out", default=None, help="default results/STUDY/population")
    return p


def _int_range(name: str, lo: int, hi: int):
    """An argparse type: an integer in [lo, hi] (the message names the range)."""
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            n = lo - 1
        if not lo <= n <= hi:
            raise argparse.ArgumentTypeError(f"expected an integer in [{lo}, {hi}], got "
                                             f"{text!r}")
        return n
    parse.__name__ = name
    return parse


def _rounds(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if not 1 <= n <= 20:
        raise argparse.ArgumentTypeError(f"expected an integer in [1, 20], got {text!r}")
    return n


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose + 1, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    previous = {}
    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is None:  # pragma: no cover (Windows has no SIGHUP)
            continue
        try:
            previous[sig] = signal.signal(sig, _on_signal)
        except (ValueError, OSError, AttributeError):  # pragma: no cover (not main thread)
            pass
    try:
        if getattr(args, "workers", None) is None and hasattr(args, "workers"):
            from oed.parallel import default_workers
            default_workers()                      # a bad $OED_WORKERS fails before any work
        args.func(args)
    except (ConfigError, DataError, InfeasibleStartError) as exc:
        print(f"oed: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"oed: interrupted (SIGINT) during `oed {args.command}`; no output of this run "
              "was committed", file=sys.stderr)
        return EXIT_SIGINT
    except Terminated as exc:
        name = signal.Signals(exc.signum).name
        print(f"oed: terminated ({name}) during `oed {args.command}`; no output of this run "
              "was committed", file=sys.stderr)
        return 128 + exc.signum
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
