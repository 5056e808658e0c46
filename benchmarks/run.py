"""Benchmarks (`make bench`): model/maps build and evaluation, and the design solvers.

Every measurement runs in a fresh subprocess, so "cold start" includes the
Python and CasADi imports, and a run that exceeds its time cap is reported as
such instead of stalling the benchmark.

    python benchmarks/run.py [--quick] [--cap SECONDS]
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


def study_for(N: int, tmpdir: Path) -> Path:
    """The reference study at another length: max_lag = N/2, a PRBS register long enough."""
    data = yaml.safe_load(STUDY.read_text())
    data["name"] = f"bench{N}"
    data["model"] = str(ROOT / "models" / "seated_balance.yaml")
    data["experiment"]["N"] = N
    clock = data["baseline"]["clock_period"]
    data["baseline"]["register_bits"] = max(data["baseline"]["register_bits"],
                                            math.ceil(math.log2(N / clock + 1)))
    data["design"]["autocorrelation"]["max_lag"] = N // 2
    path = tmpdir / f"bench{N}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


# ------------------------------------------------------------------ workers (subprocess)
def worker_maps(study_path: str) -> dict:
    t0 = time.perf_counter()
    import numpy as np

    from oed.config import load_study
    from oed.experiment import Experiment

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
            "cold_total": time.perf_counter() - t0}


def worker_memory(study_path: str) -> dict:
    """`oed fim` (maps with the x0 derivatives, F of the PRBS): wall time and peak RSS."""
    import resource

    t0 = time.perf_counter()
    from oed.stages import fim_report

    r = fim_report(study_path)
    return {"N": r["N"], "seconds": time.perf_counter() - t0, "trace": r["trace"],
            "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def worker_design(study_path: str, method: str) -> dict:
    t0 = time.perf_counter()
    from oed.config import load_study
    from oed.design import QCQPOptions, SCPOptions, build_problem, solve_qcqp, successive_qp
    from oed.experiment import Experiment

    study = load_study(study_path)
    exp = Experiment.from_study(study)
    at = exp.maps.at(study.model.nominal)
    problem = build_problem(at, study.design, exp.baseline())
    t_setup = time.perf_counter() - t0
    if method == "ipopt":
        res = solve_qcqp(problem, QCQPOptions())
    else:
        d = study.design
        res = successive_qp(problem, SCPOptions(solver=method, step_bound=d.step_bound,
                                                stop_tolerance=d.stop_tolerance,
                                                max_iterations=d.max_iterations))
    total = time.perf_counter() - t0
    per_it = res.seconds / max(res.iterations, 1)
    return {"method": method, "N": study.N, "wall_incl_build": total, "setup": t_setup,
            "solve": res.seconds, "iterations": res.iterations, "per_iteration": per_it,
            "qp_seconds": res.qp_seconds, "ratio": res.ratio, "status": res.status,
            "max_violation": max(res.max_violation.values())}


def run_sub(args: list, cap: float) -> dict:
    cmd = [sys.executable, __file__, "--worker", *args]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=cap, check=True)
    except subprocess.TimeoutExpired:
        return {"error": f"timeout after {cap:g} s"}
    except subprocess.CalledProcessError as exc:
        return {"error": exc.stderr.strip().splitlines()[-1] if exc.stderr else "failed"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true", help="N = 150 and 300 only")
    ap.add_argument("--cap", type=float, default=600.0, help="time cap per run (s)")
    ap.add_argument("--only", choices=["maps", "memory", "design"],
                    help="run one section only")
    args = ap.parse_args()
    if args.worker:
        kind, *rest = args.worker
        res = {"maps": worker_maps, "memory": worker_memory}.get(kind, worker_design)(*rest)
        print(json.dumps(res))
        return

    sizes = [150, 300] if args.quick else [150, 300, 600, 1200]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        studies = {N: study_for(N, tmp) for N in sizes}
        if args.only in (None, "maps"):
            print("== model + experiment maps (fresh process each; seconds) ==")
            print(f"{'N':>6} {'import':>8} {'build':>8} {'maps':>8} {'F(u)':>8} {'Q':>8} "
                  f"{'cold total':>11}")
        for N in ([n for n in (300, 1200) if n in sizes] or sizes) if args.only in (None, "maps") \
                else []:
            r = run_sub(["maps", str(studies[N])], args.cap)
            if "error" in r:
                print(f"{N:>6} {r['error']}")
                continue
            print(f"{N:>6} {r['import']:8.3f} {r['build']:8.3f} {r['maps_eval']:8.3f} "
                  f"{r['fim']:8.4f} {r['Q']:8.4f} {r['cold_total']:11.3f}")
        if args.only not in (None, "memory"):
            mem_sizes = []
        else:
            mem_sizes = [300, 2000] if args.quick else [300, 2000, 5000, 10000, 20000]
            print()
            print("== peak memory of `oed fim` against N (fresh process each; FFT products "
                  "above N = 1024) ==")
            print(f"{'N':>6} {'seconds':>8} {'peak MB':>8}")
        for N in mem_sizes:
            r = run_sub(["memory", str(studies.get(N) or study_for(N, tmp))], args.cap)
            if "error" in r:
                print(f"{N:>6} {r['error']}")
                continue
            print(f"{N:>6} {r['seconds']:8.2f} {r['peak_mb']:8.0f}")
            sys.stdout.flush()
        if args.only not in (None, "design"):
            return
        print()
        print("== input design: successive QP (qpOASES, OSQP) vs Ipopt QCQP ==")
        print(f"{'N':>6} {'method':>8} {'wall(s)':>8} {'setup':>7} {'iters':>6} {'s/iter':>8} "
              f"{'QP s':>7} {'ratio':>7} {'max viol':>9}  status")
        for N in sizes:
            for method in ("qpoases", "osqp", "ipopt"):
                r = run_sub(["design", str(studies[N]), method], args.cap)
                if "error" in r:
                    print(f"{N:>6} {method:>8} {r['error']}")
                    continue
                print(f"{N:>6} {method:>8} {r['wall_incl_build']:8.2f} {r['setup']:7.2f} "
                      f"{r['iterations']:6d} {r['per_iteration']:8.3f} {r['qp_seconds']:7.2f} "
                      f"{r['ratio']:7.4f} {r['max_violation']:9.2g}  {r['status']}")
                sys.stdout.flush()


if __name__ == "__main__":
    main()
