"""Benchmarks (`make bench`): model/maps build and evaluation, and the design solvers.

Every measurement runs in a fresh subprocess, so "cold start" includes the
Python and CasADi imports, and a run that exceeds its time cap is reported as
such instead of stalling the benchmark; a solver that hits the cap at one N
is not run at the larger ones.

The design solvers run on the reference study with the T criterion (the Ipopt
QCQP baseline's) at the nominal theta, in two settings: ``paper`` (fixed step bound 0.5 Nm,
stop on the relative change of J below E_stop = 1e-3, as in the paper) and
``default`` (the study's: optimality stop rule, adaptive step bound).  The
growth exponent is the least-squares slope of log(time per iteration)
against log N.  The ``ipopt`` section runs the reference study's design with the
T criterion (the QCQP baseline's) as ``oed design`` does and the Ipopt baseline
from the same starts, both on the nonlinear output limits, at the nominal and
at the preliminary theta_hat.  The ``warm`` section runs 8 PRBS starts of the
reference study as ``oed design`` poses it (the A criterion at theta_hat, the
lab prior) and of its T problem at the nominal, each with and without the
linear warm start (:mod:`oed.design.warm_start`).

    python benchmarks/run.py [--quick] [--cap SECONDS] [--sizes N ...] [--only SECTION]
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "priess2015.yaml"


def study_for(N: int, tmpdir: Path, criterion: str | None = None,
              noise: str | None = None) -> Path:
    """The reference study at another length: max_lag = N/2, a PRBS register long enough
    (and another criterion or ``information.noise``, if given)."""
    data = yaml.safe_load(STUDY.read_text())
    data["name"] = f"bench{N}"
    if criterion is not None:
        data["information"]["criterion"] = criterion
    if noise is not None:
        data["information"]["noise"] = noise
        if noise == "sensor":
            # the linear maps' information, with no motor-noise covariance to factor
            data["estimator"] = "linear"
    data["model"] = str(ROOT / "models" / "seated_balance.yaml")
    data["experiment"]["N"] = N
    clock = data["baseline"]["clock_period"]
    data["baseline"]["register_bits"] = max(data["baseline"]["register_bits"],
                                            math.ceil(math.log2(N / clock + 1)))
    data["design"]["autocorrelation"]["max_lag"] = N // 2
    path = tmpdir / f"bench{N}{criterion or ''}{noise or ''}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


# ------------------------------------------------------------------ workers (subprocess)
def worker_maps(study_path: str) -> dict:
    t0 = time.perf_counter()
    import numpy as np

    from oed.app.config import load_study
    from oed.experiment.setup import Experiment

    t_import = time.perf_counter() - t0
    study = load_study(study_path)
    t1 = time.perf_counter()
    exp = Experiment.from_study(study)
    t_build = time.perf_counter() - t1
    u = exp.baseline()
    t2 = time.perf_counter()
    at = exp.maps.at(study.model.nominal)
    t_eval = time.perf_counter() - t2
    t3 = time.perf_counter()
    F = at.fim(u)
    t_fim = time.perf_counter() - t3
    t4 = time.perf_counter()
    Q = at.Q()
    t_q = time.perf_counter() - t4
    assert np.isfinite(F).all() and np.isfinite(Q).all()
    return {"import": t_import, "build": t_build, "maps_eval": t_eval, "fim": t_fim, "Q": t_q,
            "cold_total": time.perf_counter() - t0, "model": study.model.name,
            "states": exp.model.n_states, "p": exp.model.n_params, "N": study.N}


def worker_memory(study_path: str) -> dict:
    """`oed fim` (maps with the x0 derivatives, F of the PRBS): wall time and peak RSS."""
    import resource

    t0 = time.perf_counter()
    from oed.app.stages import fim_report

    r = fim_report(study_path)
    return {"N": r["N"], "seconds": time.perf_counter() - t0, "trace": r["trace"],
            "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def worker_design(study_path: str, method: str, setting: str = "paper",
                  starts: str = "1") -> dict:
    t0 = time.perf_counter()
    from oed.app.config import load_study
    from oed.design import (QCQPOptions, SCPOptions, build_problem, prbs_starts, run_multistart,
                            solve_qcqp, successive_qp)
    from oed.experiment.setup import Experiment

    study = load_study(study_path)
    exp = Experiment.from_study(study)
    at = exp.maps.at(study.model.nominal)
    # the nonlinear check as `oed design` runs it (the virtual subject compiled)
    problem = build_problem(at, study.design, exp.baseline(), compile_check=True)
    t_setup = time.perf_counter() - t0
    d = study.design
    if method == "ipopt":
        solve, opts = solve_qcqp, QCQPOptions()
    elif setting == "paper":
        solve, opts = successive_qp, SCPOptions.paper(solver=method,
                                                      max_iterations=d.max_iterations)
    else:
        solve, opts = successive_qp, SCPOptions.from_config(d, solver=method)
    if int(starts) > 1:
        res = run_multistart(problem, solve, opts, prbs_starts(problem, study.prbs, int(starts)))
    else:
        res = solve(problem, opts)
    total = time.perf_counter() - t0
    per_it = res.seconds / max(res.iterations, 1)
    out = {"method": method, "setting": setting, "N": study.N, "wall_incl_build": total,
           "setup": t_setup, "solve": res.seconds, "iterations": res.iterations,
           "per_iteration": per_it, "qp_seconds": res.qp_seconds, "ratio": res.ratio,
           "status": res.status, "max_violation": max(res.max_violation.values()),
           "fallbacks": res.qp_stats.get("fallbacks", 0) if res.qp_stats else 0}
    if res.multistart:
        out["multistart"] = {k: res.multistart[k] for k in ("ratios", "labels", "wall_seconds")}
    return out


def worker_nonlinear_baseline(study_path: str, theta_source: str) -> dict:
    """The design as `oed design` runs it (multistart successive QP) and the Ipopt baseline
    from the same starts, both on the nonlinear output limits, checked on the virtual
    subject (1 ms peaks); at the nominal or at results/.../prelim/theta_hat.json."""
    t0 = time.perf_counter()
    import numpy as np

    from oed.app.config import load_study
    from oed.design import (QCQPOptions, SCPOptions, build_problem, prbs_starts, run_multistart,
                            solve_qcqp, successive_qp)
    from oed.experiment.setup import Experiment

    study = load_study(study_path)
    exp = Experiment.from_study(study)
    if theta_source == "nominal":
        theta = np.asarray(study.model.nominal, dtype=float)
    else:
        est = json.loads(Path(theta_source).read_text())["theta"]
        theta = np.array([est[k] for k in study.model.names], dtype=float)
    problem = build_problem(exp.maps.at(theta), study.design, exp.baseline(),
                            compile_check=True)
    starts = prbs_starts(problem, study.prbs, study.design.multistart)
    out = {"N": study.N, "setup": time.perf_counter() - t0, "starts": len(starts)}
    for name, solve, opts in (("scp", successive_qp, SCPOptions.from_config(study.design)),
                              ("ipopt", solve_qcqp, QCQPOptions())):
        t1 = time.perf_counter()
        res = run_multistart(problem, solve, opts, starts)
        ms = res.multistart
        out[name] = {"wall": time.perf_counter() - t1, "ratio": res.ratio,
                     "ratios": ms["ratios"], "iterations": ms["iterations"],
                     "seconds": ms["seconds"], "status": ms["status"],
                     "max_violation": ms["max_violation"],
                     "best_violation": max(problem.violations(res.u).values()),
                     "nonlinear": res.nonlinear if name == "ipopt" else None}
    return out


def worker_warm_start(study_path: str, theta_spec: str, starts: str = "8") -> dict:
    """Each of ``starts`` PRBS starts of the study's design, as `oed design` poses it (its
    theta -- 'nominal' or the prelim's theta_hat --, motor noise and lab prior), without
    and with the linear warm start; one start after the other, in this process."""
    from dataclasses import replace

    from oed.app.config import load_study
    from oed.app.stages.common import assumed_motor, design_theta
    from oed.design import SCPOptions, prbs_starts, successive_qp
    from oed.experiment.setup import Experiment
    from oed.studies.design import design_problem

    root = str(ROOT / "results")
    study = load_study(study_path)
    motor, _ = assumed_motor(study, study_path, root)
    exp = Experiment.from_study(study, motor=motor)
    theta, source = design_theta(study, study_path, None if theta_spec == "theta_hat"
                                 else theta_spec, root)
    problem, _ = design_problem(study, exp.maps.at(theta), exp.baseline(), study_path)
    opts = SCPOptions.from_config(study.design)
    problem.nonlinear.evaluate(problem.u0)          # the compiled check, built before timing
    rows = []
    for label, u0 in prbs_starts(problem, study.prbs, int(starts)):
        row = {"label": label}
        for name, warm in (("none", "none"), ("linear", "linear")):
            res = successive_qp(problem.with_start(u0), replace(opts, warm_start=warm))
            row[name] = {"seconds": res.seconds, "iterations": res.iterations,
                         "status": res.status, "J": res.J, "ratio": res.ratio,
                         "max_violation": max(res.max_violation.values()),
                         "warm_iterations": (res.warm_start or {}).get("iterations")}
        rows.append(row)
    return {"criterion": study.design.criterion, "theta": source, "N": study.N, "rows": rows}


def growth_exponent(points) -> float:
    """Slope of log(time per iteration) against log N (least squares); nan if < 2 points."""
    import numpy as np

    pts = [(n, t) for n, t in points if t > 0]
    if len(pts) < 2:
        return float("nan")
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


def run_sub(args: list, cap: float) -> dict:
    cmd = [sys.executable, __file__, "--worker", *args]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=cap, check=True)
    except subprocess.TimeoutExpired:
        return {"error": f"timeout after {cap:g} s"}
    except subprocess.CalledProcessError as exc:
        return {"error": exc.stderr.strip().splitlines()[-1] if exc.stderr else "failed"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def _maps_section(args, sizes: list, studies: dict) -> None:
    """The model build and the maps' evaluation against N, then every shipped study."""
    print("== model + experiment maps (fresh process each; seconds) ==")
    print(f"{'N':>6} {'import':>8} {'build':>8} {'maps':>8} {'F(u)':>8} {'Q':>8} "
          f"{'cold total':>11}")
    for N in [n for n in (300, 1200) if n in sizes] or sizes:
        r = run_sub(["maps", str(studies[N])], args.cap)
        if "error" in r:
            print(f"{N:>6} {r['error']}")
            continue
        print(f"{N:>6} {r['import']:8.3f} {r['build']:8.3f} {r['maps_eval']:8.3f} "
              f"{r['fim']:8.4f} {r['Q']:8.4f} {r['cold_total']:11.3f}")
    print()
    print("== model file -> closed loop + maps, every shipped study (fresh process "
          "each) ==")
    print(f"{'study':>18} {'model':>17} {'states':>6} {'p':>3} {'N':>5} {'build':>7} "
          f"{'cold total':>11}")
    for path in sorted((ROOT / "studies").glob("*.yaml")):
        r = run_sub(["maps", str(path)], args.cap)
        if "error" in r:
            print(f"{path.stem:>18} {r['error']}")
            continue
        print(f"{path.stem:>18} {r['model']:>17} {r['states']:>6} {r['p']:>3} "
              f"{r['N']:>5} {r['build']:7.3f} {r['cold_total']:11.3f}")


def _memory_section(args, studies: dict, tmp: Path) -> None:
    """The peak memory of `oed fim` against N: the linear estimator's information with the
    sensor noise (the full noise's factors a dense (2N, 2N) output covariance and stops at
    N = 2000)."""
    mem_sizes = [300, 2000] if args.quick else [300, 2000, 5000, 10000, 20000]
    print()
    print("== peak memory of `oed fim` against N (the linear estimator, information.noise: "
          "sensor; fresh process each; FFT products above N = 1024) ==")
    print(f"{'N':>6} {'seconds':>8} {'peak MB':>8}")
    for N in mem_sizes:
        r = run_sub(["memory", str(study_for(N, tmp, noise="sensor"))], args.cap)
        if "error" in r:
            print(f"{N:>6} {r['error']}")
            continue
        print(f"{N:>6} {r['seconds']:8.2f} {r['peak_mb']:8.0f}")
        sys.stdout.flush()


def _design_run(args, N: int, study: Path, method: str, setting: str, timed_out: set,
                per_it: dict, last_wall: dict) -> None:
    """One design run of the table (skipped when the cap would be hit), printed."""
    key = (method, setting)
    if key in timed_out:
        print(f"{N:>6} {method:>8} {setting:>8} skipped (hit the cap at a smaller N)")
        return
    prev = last_wall.get(key)
    if prev is not None and 4 * prev[1] > args.cap:
        # even quadratic growth from the last N would exceed the cap
        print(f"{N:>6} {method:>8} {setting:>8} skipped ({prev[1]:.0f} s at N = "
              f"{prev[0]}; x4 for doubling N exceeds the cap)")
        timed_out.add(key)
        return
    r = run_sub(["design", str(study), method, setting], args.cap)
    if "error" in r:
        print(f"{N:>6} {method:>8} {setting:>8} {r['error']}")
        if "timeout" in r["error"]:
            timed_out.add(key)
        return
    per_it.setdefault(key, []).append((N, r["per_iteration"]))
    last_wall[key] = (N, r["wall_incl_build"])
    print(f"{N:>6} {method:>8} {setting:>8} {r['wall_incl_build']:8.2f} "
          f"{r['setup']:7.2f} {r['iterations']:6d} {r['per_iteration']:8.3f} "
          f"{r['qp_seconds']:7.2f} {r['ratio']:7.4f} {r['max_violation']:9.2g} "
          f"{r['fallbacks']:5d}  {r['status']}")
    sys.stdout.flush()


def _design_section(args, sizes: list, studies: dict) -> None:
    """The input design's wall time per QP backend against N, its growth, the multistart."""
    print()
    print(f"== input design: the reference study, criterion T, nominal theta, one start "
          f"(wall time incl. model build; cap {args.cap:g} s per run) ==")
    print(f"{'N':>6} {'method':>8} {'setting':>8} {'wall(s)':>8} {'setup':>7} {'iters':>6} "
          f"{'s/iter':>8} {'QP s':>7} {'ratio':>7} {'max viol':>9} {'fallb':>5}  status")
    runs = [(m, "paper") for m in ("dual", "highs", "daqp", "qpoases", "osqp")] + \
           [(m, "default") for m in ("dual", "highs", "daqp", "qpoases")] + [("ipopt", "-")]
    timed_out: set = set()
    per_it: dict = {}
    last_wall: dict = {}
    for N in sizes:
        for method, setting in runs:
            _design_run(args, N, studies[N], method, setting, timed_out, per_it, last_wall)
    print()
    print("== growth exponent of time per iteration in N (slope of log-log fit) ==")
    for key, pts in per_it.items():
        print(f"{key[0]:>8} {key[1]:>8}  {growth_exponent(pts):5.2f}   "
              f"(N = {', '.join(str(n) for n, _ in pts)})")
    if 300 in sizes:
        print()
        print("== multistart: N = 300, default setting, dual, 4 starts on the available cores ==")
        r = run_sub(["design", str(studies[300]), "dual", "default", "4"], args.cap)
        if "error" in r:
            print(r["error"])
        else:
            ms = r["multistart"]
            print(f"wall {r['wall_incl_build']:.2f} s (starts {ms['wall_seconds']:.2f} s); "
                  f"best ratio {r['ratio']:.4f}; all: "
                  + ", ".join(f"{lab} {x:.4f}" for lab, x in zip(ms["labels"], ms["ratios"])))


def _nonlinear_baseline_section(args) -> None:
    """The successive QP against Ipopt on the same nonlinear-limit problem (the reference
    study with the T criterion, the QCQP's, N = 300), at the nominal and at the
    preliminary theta_hat."""
    print()
    print(f"== successive QP vs Ipopt on the nonlinear output limits (reference study, T "
          f"criterion, N = {args.ipopt_n}, multistart as `oed design`; cap "
          f"{args.ipopt_cap:g} s per theta) ==")
    print(f"{'theta':>9} {'method':>6} {'wall(s)':>8} {'ratio':>7} {'iters per start':>16} "
          f"{'VS viol':>8}  status")
    theta_hat = ROOT / "results" / "priess2015" / "prelim" / "theta_hat.json"
    with tempfile.TemporaryDirectory() as tmp:
        # the QCQP baseline is the paper's T-optimal problem
        study = study_for(args.ipopt_n, Path(tmp), criterion="T")
        for label, source in (("nominal", "nominal"), ("theta_hat", str(theta_hat))):
            r = run_sub(["nonlinear_baseline", str(study), source], args.ipopt_cap)
            _nonlinear_baseline_rows(label, r)


def _nonlinear_baseline_rows(label: str, r: dict) -> None:
    """The two rows (successive QP, Ipopt) of one theta of the `ipopt` section."""
    if "error" in r:
        print(f"{label:>9} {r['error']}")
        return
    for name in ("scp", "ipopt"):
        q = r[name]
        its = "/".join(str(i) for i in q["iterations"])
        print(f"{label:>9} {name:>6} {q['wall']:8.1f} {q['ratio']:7.3f} {its:>16} "
              f"{max(q['max_violation']):8.2g}  {', '.join(sorted(set(q['status'])))}")
    nl = r["ipopt"]["nonlinear"] or {}
    print(f"{'':>9} ipopt rows {nl.get('rows')}, {nl.get('solves')} solve(s) of the best "
          f"start, back-off {nl.get('backoff')}, fine-grid overshoot bound "
          f"{nl.get('overshoot_bound')}")
    sys.stdout.flush()


def _warm_start_section(args) -> None:
    """8 starts of the reference design (A at theta_hat) and of its T problem at the
    nominal, without and with the linear warm start."""
    print()
    print("== the linear warm start: 8 PRBS starts, each without and with it (reference "
          "study as `oed design` poses it, and its T problem at the nominal; one process) ==")
    print(f"{'problem':>12} {'start':>13} {'warm':>6} {'seconds':>8} {'iters':>5} "
          f"{'(linear)':>8} {'J':>12} {'ratio':>7} {'viol':>6}  status")
    with tempfile.TemporaryDirectory() as tmp:
        cases = (("A theta_hat", STUDY, "theta_hat"),
                 ("T nominal", study_for(300, Path(tmp), criterion="T"), "nominal"))
        for name, study, theta in cases:
            r = run_sub(["warm_start", str(study), theta, "8"], 40 * args.cap)
            if "error" in r:
                print(f"{name:>12} {r['error']}")
                continue
            for row in r["rows"]:
                for warm in ("none", "linear"):
                    q = row[warm]
                    wi = "" if q["warm_iterations"] is None else str(q["warm_iterations"])
                    print(f"{name:>12} {row['label']:>13} {warm:>6} {q['seconds']:8.2f} "
                          f"{q['iterations']:5d} {wi:>8} {q['J']:12.6g} {q['ratio']:7.4f} "
                          f"{q['max_violation']:6.2g}  {q['status']}")
            for warm in ("none", "linear"):
                qs = [row[warm] for row in r["rows"]]
                n = len(qs)
                conv = sum(q["status"] == "converged" for q in qs)
                print(f"{name:>12} {'mean of ' + str(n):>13} {warm:>6} "
                      f"{sum(q['seconds'] for q in qs) / n:8.2f} "
                      f"{sum(q['iterations'] for q in qs) / n:5.1f} {'':>8} "
                      f"{sum(q['J'] for q in qs) / n:12.6g} "
                      f"{sum(q['ratio'] for q in qs) / n:7.4f} {'':>6}  {conv} of {n} converged; "
                      f"best J {min(q['J'] for q in qs):.6g}")
            sys.stdout.flush()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true", help="N = 150 and 300 only")
    ap.add_argument("--cap", type=float, default=150.0, help="time cap per run (s)")
    ap.add_argument("--ipopt-cap", type=float, default=3600.0,
                    help="time cap of each theta of the `ipopt` section (s)")
    ap.add_argument("--ipopt-n", type=int, default=300,
                    help="samples of the `ipopt` section (300: the reference study itself)")
    ap.add_argument("--sizes", type=int, nargs="+", default=None, help="override the N list")
    ap.add_argument("--only", choices=["maps", "memory", "design", "robust", "ipopt", "warm"],
                    help="run one section only")
    args = ap.parse_args()
    if args.worker:
        kind, *rest = args.worker
        res = {"maps": worker_maps, "memory": worker_memory,
               "nonlinear_baseline": worker_nonlinear_baseline,
               "warm_start": worker_warm_start}.get(kind, worker_design)(*rest)
        print(json.dumps(res))
        return

    if args.only == "robust":               # the robust design's cost against K (robust.py)
        subprocess.run([sys.executable, str(Path(__file__).parent / "robust.py"), "--study",
                        str(STUDY)] + (["--K", "1", "5"] if args.quick else []), check=True)
        return
    sizes = args.sizes or ([150, 300] if args.quick else [150, 300, 600, 1200, 2400])
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        studies = {N: study_for(N, tmp) for N in sizes}
        if args.only in (None, "maps"):
            _maps_section(args, sizes, studies)
        if args.only in (None, "memory"):
            _memory_section(args, studies, tmp)
        if args.only in (None, "design"):
            # the T criterion, so that the Ipopt QCQP (the paper's T-optimal problem)
            # solves the same problem as the successive QP
            _design_section(args, sizes, {N: study_for(N, tmp, criterion="T") for N in sizes})
        if args.only in (None, "ipopt"):
            _nonlinear_baseline_section(args)
        if args.only in (None, "warm"):
            _warm_start_section(args)


if __name__ == "__main__":
    main()
