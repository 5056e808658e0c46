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
from oed.app.schema import SCHEMA_KINDS, schema_json
from oed.design.problem import InfeasibleStartError
from oed.design.qp.subproblem import QP_BACKENDS
from oed.experiment.information import CRITERIA
from oed.files.formats import DataError, json_text, write_json
from oed.files.outputs import check_output_file
from oed.identification.estimator import ESTIMATORS
from oed.parallel import parse_workers
from oed.report import text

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


# ------------------------------------------------------------------ commands
def cmd_model(a) -> None:
    if a.out:
        check_output_file(a.out, "the model JSON")
    _emit(stages.model_report(a.model, a.theta), a.json, a.out, text.model_text)


def cmd_fim(a) -> None:
    if a.out:
        check_output_file(a.out, "the FIM JSON")
    _emit(stages.fim_report(a.study, a.input, a.theta, a.estimator), a.json, a.out,
          text.fim_text)


def cmd_design(a) -> None:
    print(text.design_text(stages.run_design(a.study, a.theta, a.out, a.solver,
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


def cmd_sequential(a) -> None:
    s = stages.run_sequential_stage(a.study, a.rounds, a.criterion, a.out, root=a.results,
                             replicates=a.replicates, workers=a.workers,
                             progress=not a.no_progress)
    if a.replicates == 1:
        _print_json(s)
    else:
        print(text.sequential_text(s))


def cmd_population(a) -> None:
    s = stages.run_population_stage(a.study, a.subjects, a.trials, a.prelim_trials, a.workers,
                                    a.seed, a.out, root=a.results, progress=not a.no_progress,
                                    route_cover=a.route_cover,
                                    design_iterations=a.design_iterations,
                                    restart_iterations=a.restart_iterations)
    print(json_text({k: s[k] for k in ("settings", "checks")}), end="")
    print(text.population_text(s))


def cmd_next(a) -> None:
    _print_json(stages.run_next(a.study, a.data, a.criterion, a.out, a.theta, root=a.results,
                                robust=a.robust))


def cmd_schema(a) -> None:
    out = schema_json(a.kind)
    print(out, end="" if out.endswith("\n") else "\n")


# ------------------------------------------------------------------ parser
_THETA_HELP = "'nominal' or a JSON file {name: value}"
_WORKERS_HELP = "processes, an integer >= 1 (default: $OED_WORKERS, else all cores)"


def _names(registry) -> list[str]:
    """The names of a registry, as the command line spells them."""
    return list(registry.names())


def _solvers() -> list[str]:
    return _names(QP_BACKENDS)


def _criteria() -> list[str]:
    return _names(CRITERIA)


def _estimators() -> list[str]:
    return _names(ESTIMATORS)


def _stage(sub, name: str, help_: str, func) -> argparse.ArgumentParser:
    """A subcommand over a study file, with its --results root."""
    s = sub.add_parser(name, help=help_)
    s.add_argument("study", help="study YAML file")
    s.add_argument("--results", default="results", help="results root (default: results)")
    s.set_defaults(func=func)
    return s


def _add_model_and_fim(sub) -> None:
    m = sub.add_parser("model", help="closed-loop state-space model at theta")
    m.add_argument("model", help="model YAML file (e.g. models/seated_balance.yaml)")
    m.add_argument("--theta", default="nominal", help=_THETA_HELP)
    m.add_argument("--json", action="store_true", help="print JSON")
    m.add_argument("--out", help="also write the JSON to this file")
    m.set_defaults(func=cmd_model)

    f = sub.add_parser("fim", help="Fisher information of an input")
    f.add_argument("study", help="study YAML file")
    f.add_argument("--input", help="input CSV with columns t and the model's input "
                                   "(default: the baseline PRBS)")
    f.add_argument("--theta", default="nominal", help=_THETA_HELP)
    f.add_argument("--estimator", choices=_estimators(),
                   help="F of the nonlinear closed loop or of the linearized model "
                        "(default: the study's estimator)")
    f.add_argument("--json", action="store_true", help="print JSON")
    f.add_argument("--out", help="also write the JSON to this file")
    f.set_defaults(func=cmd_fim)


def _add_design(sub) -> None:
    d = _stage(sub, "design", "optimize the input (successive QP) and write design/", cmd_design)
    d.add_argument("--theta", default=None,
                   help=_THETA_HELP + " (default: prelim/theta_hat.json if present)")
    d.add_argument("--out", default=None, help="output directory (default results/STUDY/design)")
    d.add_argument("--solver", choices=_solvers(), default=None,
                   help="QP solver (default: the study's design.solver)")
    d.add_argument("--no-qcqp", action="store_true", help="skip the Ipopt QCQP baseline")


def _add_trials_and_table(sub) -> None:
    for name, help_, func in (
            ("prelim", "preliminary PRBS trials on the virtual subject -> theta_hat", cmd_prelim),
            ("trials", "simulated trials of the PRBS and u*, each fitted", cmd_trials)):
        s = _stage(sub, name, help_, func)
        s.add_argument("--out", default=None)
        s.add_argument("--workers", type=_workers, default=None, help=_WORKERS_HELP)
        s.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="run the trials on Dask: 'local' (a LocalCluster of --workers "
                            "processes) or a scheduler address tcp://HOST:PORT (default: "
                            "$OED_SCHEDULER, else the local process pool)")
    _stage(sub, "table", "variance table and figure from the trials", cmd_table).add_argument(
        "--out", default=None)


def _add_fit_and_next(sub) -> None:
    s = _stage(sub, "fit", "fit recorded trials (CSV: trial, t, the input, the measured "
                           "outputs; or one C3D trial)", cmd_fit)
    s.add_argument("--data", required=True, nargs="+", metavar="FILE",
                   help="CSV with columns trial,t,<input>,<measured outputs> (seated balance: "
                        "trial,t,u,a1,a2), or a .c3d file of one trial (channels mapped by the "
                        "study's recordings.c3d); several files are fitted together")
    s.add_argument("--out", default=None, help="default results/STUDY/fit/DATA")
    s.add_argument("--theta", default=None, help="first start: " + _THETA_HELP +
                   " (default: prelim/theta_hat.json if present)")

    s = _stage(sub, "next", "fit the recorded trials and write the next input (designed with "
                            "their information as a prior)", cmd_next)
    s.add_argument("--data", required=True, metavar="FILE",
                   help="CSV of the recorded trials, the format of `oed fit`")
    s.add_argument("--criterion", choices=_criteria(), default=None,
                   help="criterion of the design (default: the study's)")
    s.add_argument("--theta", default=None, help="start of the fit: " + _THETA_HELP +
                   " (default: prelim/theta_hat.json if present)")
    s.add_argument("--robust", nargs="?", const="expected", default=None,
                   choices=("expected", "worst_case"),
                   help="design robustly over the joint fit's posterior (its K = prior.samples "
                        "samples, kept inside the limits for prior.safety's posterior draws): "
                        "expected (the default mode) or worst_case")
    s.add_argument("--out", default=None, help="default results/STUDY/next")


def _add_sequential(sub) -> None:
    s = _stage(sub, "sequential", "sequential redesign on the virtual subject, against "
                                  "repeating u* and the PRBS", cmd_sequential)
    s.add_argument("--rounds", type=_rounds, default=3,
                   help="designed rounds after the PRBS trial, 1..20 (default 3)")
    s.add_argument("--criterion", choices=_criteria(), default=None,
                   help="criterion of the redesign (default: the study's)")
    s.add_argument("--replicates", type=_int_range("--replicates", 1, 1000), default=1,
                   help="noise realizations of the whole loop (paired across the strategies), "
                        "1..1000 (default 1: one realization, the study's seed)")
    s.add_argument("--workers", type=_workers, default=None,
                   help="processes for the replicates, an integer >= 1 (default: "
                        "$OED_WORKERS, else all cores); the results do not depend on it")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--out", default=None, help="default results/STUDY/sequential")


def _add_population(sub) -> None:
    s = _stage(sub, "population", "compare the PRBS, PRTS, multisine, the local and the robust "
                                  "designs and the prelim-then-robust route on virtual "
                                  "subjects drawn from the study's prior", cmd_population)
    s.add_argument("--subjects", type=_int_range("--subjects", 1, 1000), default=50,
                   help="virtual subjects, 1..1000 (default 50)")
    s.add_argument("--trials", type=_int_range("--trials", 1, 100), default=4,
                   help="noisy trials per subject and design, 1..100 (default 4)")
    s.add_argument("--prelim-trials", type=_int_range("--prelim-trials", 1, 20), default=3,
                   help="PRBS trials of each subject's prelim session, 1..20 (default 3)")
    s.add_argument("--seed", type=_int_range("--seed", 0, 2 ** 32 - 1), default=None,
                   help="the population's seed (default: trials.seed; not the prior's)")
    s.add_argument("--route-cover", type=_int_range("--route-cover", 0, 1000), default=None,
                   help="safety samples of each subject's posterior cover in the prelim_robust "
                        "route, 0..1000 (default: the study's prior.safety.samples; 0: none)")
    s.add_argument("--design-iterations", type=_int_range("--design-iterations", 1, 1000),
                   default=None, help="cap on the iterations of the shared design runs "
                                      "of the comparison, 1..1000 (default: "
                                      "design.max_iterations)")
    s.add_argument("--restart-iterations", type=_int_range("--restart-iterations", 1, 1000),
                   default=None, help="cap on the iterations of the design runs that "
                                      "start from another design (the per-subject designs, "
                                      "the safety covers' later rounds), 1..1000 (default: "
                                      "as --design-iterations)")
    s.add_argument("--workers", type=_workers, default=None, help=_WORKERS_HELP)
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.add_argument("--out", default=None, help="default results/STUDY/population")


def _add_schema(sub) -> None:
    s = sub.add_parser("schema", help="the JSON schema of a study or a model file")
    s.add_argument("kind", choices=list(SCHEMA_KINDS), help="which file's schema")
    s.set_defaults(func=cmd_schema)


def build_parser() -> argparse.ArgumentParser:
    """The ``oed`` argument parser: one subcommand per stage, and ``schema``."""
    p = _Parser(prog="oed", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv: debug)")
    sub = p.add_subparsers(dest="command", required=True)
    _add_model_and_fim(sub)
    _add_design(sub)
    _add_trials_and_table(sub)
    _add_fit_and_next(sub)
    _add_sequential(sub)
    _add_population(sub)
    _add_schema(sub)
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
