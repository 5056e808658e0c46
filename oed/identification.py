"""Simulated identification trials: virtual subject -> noisy data -> output-error fit.

A trial is one task ``(input name, set, index)`` with its own seed derived
from the study seed by :func:`trial_seed`, so the numbers are identical for
any number of worker processes.  :func:`run_trials` runs the tasks in
parallel (one CasADi build per worker process) with a progress bar.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass

import numpy as np

from .workers import bind_to_parent, default_workers, parse_workers

__all__ = ["TrialTask", "trial_seed", "run_trials", "default_workers", "parse_workers"]

log = logging.getLogger(__name__)

_STAGE_CODES = {"prelim": 1, "trials": 2}
_INPUT_CODES = {"prbs": 1, "optimal": 2}
_SET_CODES = {"prelim": 0, "paper": 1, "montecarlo": 2}


def trial_seed(base: int, stage: str, input_name: str, set_name: str, index: int) -> int:
    """A 32-bit seed for one trial, independent of the order trials are run in."""
    ss = np.random.SeedSequence([int(base), _STAGE_CODES[stage], _INPUT_CODES[input_name],
                                 _SET_CODES[set_name], int(index)])
    return int(ss.generate_state(1)[0])


@dataclass(frozen=True)
class TrialTask:
    """One simulated trial: which input, which set, its index and seed."""

    input_name: str
    set_name: str
    index: int
    seed: int


# ------------------------------------------------------------------ worker side
_CTX: dict = {}


def _init_worker(study_path: str, theta_true, theta0, inputs: dict, multistarts: int,
                 keep_data: bool):
    from .config import load_study
    from .estimate import Estimator
    from .experiment import Experiment
    from .simulate import VirtualSubject

    # per-trial warnings (stops reached) are summarized once by the parent
    logging.getLogger("oed.simulate").setLevel(logging.ERROR)
    study = load_study(study_path)
    exp = Experiment.from_study(study)
    _CTX.update(
        study=study,
        subject=VirtualSubject.from_study(study, theta=np.asarray(theta_true)),
        estimator=Estimator(exp.maps),
        theta0=np.asarray(theta0), inputs={k: np.asarray(v) for k, v in inputs.items()},
        multistarts=multistarts, keep_data=keep_data)


def _init_bound_worker(parent: int, *init_args):
    """Pool initializer: end with the parent process (see :mod:`oed.workers`), then init."""
    bind_to_parent(parent)
    _init_worker(*init_args)


def _stop_pool(pool) -> None:
    """End a process pool now: cancel what is queued and terminate the workers."""
    procs = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(timeout=5)
        if p.is_alive():  # pragma: no cover
            p.kill()


def _run_task(task: TrialTask) -> dict:
    c = _CTX
    u = c["inputs"][task.input_name]
    trial = c["subject"].simulate(u, seed=task.seed)
    fit = c["estimator"].fit(u, trial.y, theta0=c["theta0"], multistarts=c["multistarts"],
                             seed=task.index)
    row = {"input": task.input_name, "set": task.set_name, "trial": task.index,
           "seed": task.seed, **fit.to_dict(), "hit_stops": bool(trial.hit_stops),
           **{f"peak_{n}": float(v) for n, v in zip(c["subject"].stop_outputs, trial.peak)}}
    out = {"row": row}
    if c["keep_data"]:
        out["y"] = trial.y
    return out


# ------------------------------------------------------------------ parent side
def run_trials(study_path, tasks, inputs: dict, theta_true, theta0, multistarts: int,
               workers: int | None = None, keep_data: bool = False, progress: bool = True,
               desc: str = "trials") -> list:
    """Simulate and fit every task; returns the results in task order.

    Parameters
    ----------
    study_path : the study YAML (each worker loads it and builds its own maps)
    tasks : sequence of TrialTask
    inputs : {input name: (N,) input, Nm}
    theta_true : (p,) the virtual subject; theta0 : (p,) first start of every fit
    multistarts : starts per fit
    workers : processes (default :func:`default_workers`); 1 runs in this process
    keep_data : also return the simulated noisy angles ``y`` (N, 2)

    Returns
    -------
    list of dict with key ``row`` (the estimates.csv row) and optionally ``y``
    """
    from tqdm import tqdm

    tasks = list(tasks)
    workers = default_workers() if workers is None else parse_workers(workers)
    workers = max(1, min(workers, len(tasks)))
    init_args = (str(study_path), np.asarray(theta_true).tolist(), np.asarray(theta0).tolist(),
                 {k: np.asarray(v).tolist() for k, v in inputs.items()}, int(multistarts),
                 keep_data)
    bar = tqdm(total=len(tasks), desc=desc, unit="fit", disable=not progress, leave=False)
    results: list = [None] * len(tasks)
    try:
        if workers == 1:
            _init_worker(*init_args)
            for i, t in enumerate(tasks):
                results[i] = _run_task(t)
                bar.update()
        else:
            # one thread of BLAS per worker: the parallelism is across trials
            saved = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
            os.environ.update({k: "1" for k in saved})
            try:
                ctx = mp.get_context("spawn")
                with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_bound_worker,
                                         initargs=(os.getpid(), *init_args)) as pool:
                    try:
                        futures = {pool.submit(_run_task, t): i for i, t in enumerate(tasks)}
                        for fut in as_completed(futures):
                            results[futures[fut]] = fut.result()
                            bar.update()
                    except BaseException:
                        # SIGINT/SIGTERM or a failed task: do not wait for the queued fits
                        _stop_pool(pool)
                        raise
            finally:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v
    finally:
        bar.close()
    for name in sorted({t.input_name for t in tasks}):
        hits = [r for r, t in zip(results, tasks) if t.input_name == name and r["row"]["hit_stops"]]
        if hits:
            peaks = {k: max(r["row"][k] for r in hits) for k in hits[0]["row"]
                     if k.startswith("peak_")}
            log.warning("%s: %d of %d %s trials took the nonlinear subject past its stops (up "
                        "to %s; flagged in hit_stops; not clipped)", desc, len(hits),
                        sum(t.input_name == name for t in tasks), name,
                        ", ".join(f"|{k[5:]}| = {v:.4g}" for k, v in peaks.items()))
    n_bad = sum(not r["row"]["converged"] for r in results)
    if n_bad:
        log.warning("%s: %d of %d fits did not converge", desc, n_bad, len(results))
    return results
