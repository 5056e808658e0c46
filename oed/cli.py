"""The ``oed`` command line: thin wrappers over the package.

Each subcommand parses its arguments, calls one function of the package and
prints the result; errors in user input (YAML, JSON, CSV) exit with status 2
and a one-line message naming the file and the field.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from .config import ConfigError, load_model, load_study, load_theta
from .design.problem import InfeasibleStartError
from .io import DataError, read_input_csv, to_jsonable, write_json

log = logging.getLogger("oed")


def _emit(data: dict, as_json: bool, out: str | None, text_fn) -> None:
    if out:
        write_json(out, data)
        log.info("wrote %s", out)
    if as_json:
        print(json.dumps(to_jsonable(data), indent=2))
    elif not out:
        print(text_fn(data))


# ------------------------------------------------------------------ model
def model_report(model_path, theta_spec=None) -> dict:
    """The continuous-time closed loop at theta: states, outputs, A, B, C, D, poles."""
    from .model import build_model

    cfg = load_model(model_path)
    theta = load_theta(theta_spec, cfg)
    model = build_model(cfg)
    A, B, C, D = model.matrices(theta)
    poles = model.poles(theta)
    return {
        "model": cfg.name,
        "parameters": dict(zip(cfg.names, theta)),
        "states": model.states,
        "outputs": list(model.outputs),
        "inputs": ["u"],
        "A": A, "B": B, "C": C, "D": D,
        "poles": [[float(p.real), float(p.imag)] for p in poles],
        "dc_gain": dict(zip(model.outputs, model.dc_gain(theta))),
    }


def _model_text(r: dict) -> str:
    lines = [f"model {r['model']}: {len(r['states'])} states {r['states']}",
             f"outputs {r['outputs']}", "poles (rad/s):"]
    lines += [f"  {re:+.6g} {im:+.6g}j" for re, im in r["poles"]]
    lines.append("DC gain from u (per Nm): " +
                 ", ".join(f"{k} {v:.4g}" for k, v in r["dc_gain"].items()))
    return "\n".join(lines)


def cmd_model(args) -> None:
    _emit(model_report(args.model, args.theta), args.json, args.out, _model_text)


# ------------------------------------------------------------------ fim
def fim_report(study_path, input_csv=None, theta_spec=None) -> dict:
    """The Fisher information of an input (default: the study's baseline PRBS)."""
    from .experiment import Experiment

    study = load_study(study_path)
    theta = load_theta(theta_spec, study.model)
    exp = Experiment.from_study(study)
    if input_csv:
        u = read_input_csv(input_csv, study.N, study.T)
        source = str(input_csv)
    else:
        u = exp.baseline()
        source = "baseline PRBS"
    rep = exp.fim_report(u, theta)
    rep["input"] = source
    rep["u"] = u              # the input itself (N,), Nm: so that others can recompute F
    rep["theta"] = dict(zip(study.model.names, rep["theta"]))
    return rep


def _fim_text(r: dict) -> str:
    lines = [f"Fisher information of {r['input']} (N = {r['N']}, T = {r['T']} s, "
             f"sigma = {r['sigma']} rad, scaling = {r['scaling']})",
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


def cmd_fim(args) -> None:
    _emit(fim_report(args.study, args.input, args.theta), args.json, args.out, _fim_text)


# ------------------------------------------------------------------ parser
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="oed", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv: debug)")
    sub = p.add_subparsers(dest="command", required=True)

    m = sub.add_parser("model", help="closed-loop state-space model at theta")
    m.add_argument("model", help="model YAML file (models/seated_balance.yaml)")
    m.add_argument("--theta", default="nominal", help="'nominal' or a JSON file {name: value}")
    m.add_argument("--json", action="store_true", help="print JSON")
    m.add_argument("--out", help="also write the JSON to this file")
    m.set_defaults(func=cmd_model)

    f = sub.add_parser("fim", help="Fisher information of an input")
    f.add_argument("study", help="study YAML file")
    f.add_argument("--input", help="input CSV with columns t,u (default: the baseline PRBS)")
    f.add_argument("--theta", default="nominal", help="'nominal' or a JSON file {name: value}")
    f.add_argument("--json", action="store_true", help="print JSON")
    f.add_argument("--out", help="also write the JSON to this file")
    f.set_defaults(func=cmd_fim)

    for register in _EXTRA_COMMANDS:
        register(sub)
    return p


#: Stage subcommands register themselves here (see oed.stages).
_EXTRA_COMMANDS: list = []


def main(argv=None) -> int:
    try:
        from . import stages  # noqa: F401  (registers design/prelim/trials/table/fit)
    except ImportError as exc:  # pragma: no cover - only while a stage module is missing
        log.debug("stage commands unavailable: %s", exc)
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose + 1, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        args.func(args)
    except (ConfigError, DataError, InfeasibleStartError) as exc:
        print(f"oed: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
