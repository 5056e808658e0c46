"""Simulated identification trials: virtual subject -> noisy data -> output-error fit.

A trial is one task ``(input name, set, index)`` with its own seed derived
from the study seed by :func:`trial_seed`, so the numbers are identical for
any number of worker processes.  :func:`run_trials` runs the tasks in
parallel (one CasADi build per worker process) with a progress bar, on a
local process pool (the default) or on a Dask cluster (``scheduler``: a new
LocalCluster, or the address of a running scheduler); the results are the
same bit for bit on either, for any number of workers.
"""
from __future__ import annotations

import hashlib
import logging
import multiprocessing as mp
import os
import pickle
import threading
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from .workers import bind_to_parent, default_workers, parse_workers

__all__ = ["TrialTask", "trial_seed", "run_trials", "default_workers", "default_scheduler",
           "parse_workers"]

log = logging.getLogger(__name__)

_STAGE_CODES = {"prelim": 1, "trials": 2}
_INPUT_CODES = {"prbs": 1, "optimal": 2, "prts": 3, "multisine": 4}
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


def _make_context(study, theta_true, theta0, inputs: dict, multistarts: int,
                  keep_data: bool, estimators=None) -> dict:
    """What a worker needs to run trials: the subject, the estimators and the inputs.

    ``study`` is a study file path or an already loaded StudyConfig (what a Dask
    worker gets, so that it needs no access to the study's files).
    ``estimators``: kinds ('nonlinear', 'linear') each trial is fitted with, the
    first being the study's; default ``(study.estimator,)``.
    """
    from .config import StudyConfig, load_study
    from .experiment import Experiment
    from .simulate import VirtualSubject

    # per-trial warnings (stops reached) are summarized once by the parent
    logging.getLogger("oed.simulate").setLevel(logging.ERROR)
    study = study if isinstance(study, StudyConfig) else load_study(study)
    exp = Experiment.from_study(study)
    kinds = (study.estimator,) if estimators is None else tuple(estimators)
    return dict(
        study=study,
        subject=VirtualSubject.from_study(study, theta=np.asarray(theta_true)),
        estimators={k: exp.estimator(k) for k in kinds},
        theta0=np.asarray(theta0), inputs={k: np.asarray(v) for k, v in inputs.items()},
        multistarts=multistarts, keep_data=keep_data)


def _init_worker(*init_args):
    _CTX.clear()
    _CTX.update(_make_context(*init_args))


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


def _run_task(task: TrialTask, ctx: dict | None = None) -> dict:
    c = _CTX if ctx is None else ctx
    u = c["inputs"][task.input_name]
    trial = c["subject"].simulate(u, seed=task.seed)
    rows = []
    for kind, est in c["estimators"].items():
        fit = est.fit(u, trial.y, theta0=c["theta0"], multistarts=c["multistarts"],
                      seed=task.index)
        rows.append({"input": task.input_name, "set": task.set_name, "trial": task.index,
                     "estimator": kind, "seed": task.seed, **fit.to_dict(),
                     "seconds": fit.seconds, "hit_stops": bool(trial.hit_stops),
                     **{f"peak_{n}": float(v)
                        for n, v in zip(c["subject"].stop_outputs, trial.peak)}})
    out = {"row": rows[0], "rows": rows}
    if c["keep_data"]:
        out["y"] = trial.y
    return out


# ------------------------------------------------------------------ Dask
#: one context per worker thread, keyed by the digest of its arguments
_DASK_CTX = threading.local()


def _dask_task(key: str, init_args: tuple, task: TrialTask) -> dict:
    """Run one trial on a Dask worker, building the worker's context on first use."""
    ctx = getattr(_DASK_CTX, "ctx", None)
    if ctx is None or ctx[0] != key:
        ctx = (key, _make_context(*init_args))
        _DASK_CTX.ctx = ctx
    return _run_task(task, ctx[1])


def default_scheduler() -> str | None:
    """The Dask scheduler from $OED_SCHEDULER ('local' or an address), else None."""
    return os.environ.get("OED_SCHEDULER") or None


@contextmanager
def _dask_client(scheduler: str, workers: int):
    """A Client of a new LocalCluster (``'local'``) or of the scheduler at an address."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise RuntimeError(f"--scheduler needs dask.distributed: {exc}") from exc
    quiet = logging.getLogger("distributed")
    level = quiet.level
    quiet.setLevel(max(level, logging.WARNING))     # its INFO lines are not oed's output
    try:
        yield from _dask_client_of(scheduler, workers, Client, LocalCluster)
    finally:
        quiet.setLevel(level)


def _dask_client_of(scheduler, workers, Client, LocalCluster):
    if scheduler == "local":
        import dask

        # one BLAS thread per worker process, as in the process pool; no statistical
        # profiler: sampling the stacks every 10 ms slowed these Python-heavy fits by ~1.5x
        with _one_blas_thread(), dask.config.set({"distributed.worker.profile.enabled": False}), \
                LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                             dashboard_address=":0", silence_logs=logging.ERROR) as cluster, \
                Client(cluster) as client:
            log.info("Dask: LocalCluster with %d workers at %s", workers,
                     cluster.scheduler_address)
            yield client
    else:
        from .config import ConfigError

        try:
            client = Client(scheduler, timeout=os.environ.get("OED_SCHEDULER_TIMEOUT", "20s"))
        except (OSError, TimeoutError, ValueError) as exc:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ConfigError(f"--scheduler / OED_SCHEDULER {scheduler!r}: cannot reach the "
                              f"Dask scheduler ({msg})") from None
        with client:
            n = len(client.scheduler_info().get("workers", {}))
            log.info("Dask: scheduler %s with %d workers", scheduler, n)
            yield client


def _run_dask(init_args: tuple, tasks: list, scheduler: str, workers: int, bar) -> list:
    from distributed import as_completed as dask_completed

    key = hashlib.sha256(pickle.dumps(init_args)).hexdigest()
    results: list = [None] * len(tasks)
    with _dask_client(scheduler, workers) as client:
        args = client.scatter([init_args], broadcast=True, hash=False)[0]    # one object
        futures = {client.submit(_dask_task, key, args, t, pure=False): i
                   for i, t in enumerate(tasks)}
        for fut in dask_completed(futures):
            results[futures[fut]] = fut.result()
            bar.update()
    return results


@contextmanager
def _one_blas_thread():
    """OMP/OpenBLAS threads = 1 for the processes started inside (restored after)."""
    saved = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    os.environ.update({k: "1" for k in saved})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# ------------------------------------------------------------------ parent side
def run_pool(fn, arglists, workers: int, initializer, initargs: tuple, bar) -> list:
    """``[fn(*args) for args in arglists]`` on a spawn process pool, in order.

    One BLAS thread per worker (the parallelism is across tasks); each finished
    task updates ``bar``; on any exception (a failed task, SIGINT/SIGTERM) the
    queued tasks are cancelled and the workers terminated, without waiting.
    """
    results: list = [None] * len(arglists)
    with _one_blas_thread():
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=initializer,
                                 initargs=initargs) as pool:
            try:
                futures = {pool.submit(fn, *a): i for i, a in enumerate(arglists)}
                for fut in as_completed(futures):
                    results[futures[fut]] = fut.result()
                    bar.update()
            except BaseException:
                _stop_pool(pool)
                raise
    return results


def run_tasks(fn, arglists, workers: int, initializer, initargs: tuple, *, desc: str,
              unit: str, progress: bool = True) -> list:
    """``[fn(*args) for args in arglists]`` with a progress bar, in order.

    ``workers`` = 1 runs here, with the simulator's per-trial warnings
    (``oed.simulate``) silenced, as the pool's workers silence theirs (the caller
    summarizes them); otherwise :func:`run_pool` with ``initializer(*initargs)``
    in every worker.  The results are the same for any ``workers``.
    """
    from tqdm import tqdm

    results: list = [None] * len(arglists)
    bar = tqdm(total=len(arglists), desc=desc, unit=unit, disable=not progress, leave=False)
    try:
        if workers == 1:
            quiet = logging.getLogger("oed.simulate")
            level = quiet.level
            quiet.setLevel(logging.ERROR)
            try:
                for i, a in enumerate(arglists):
                    results[i] = fn(*a)
                    bar.update()
            finally:
                quiet.setLevel(level)
        else:
            results = run_pool(fn, arglists, workers, initializer, initargs, bar)
    finally:
        bar.close()
    return results


def run_trials(study_path, tasks, inputs: dict, theta_true, theta0, multistarts: int,
               workers: int | None = None, keep_data: bool = False, progress: bool = True,
               desc: str = "trials", scheduler: str | None = None,
               estimators=None) -> list:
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
    estimators : kinds each trial is fitted with (default: the study's estimator);
        every fit of a trial sees the same simulated data
    scheduler : None (default: $OED_SCHEDULER, else the local process pool), ``'local'``
        (a Dask LocalCluster of ``workers`` processes) or the address of a Dask
        scheduler (``tcp://host:port``); the results are the same in every case

    Returns
    -------
    list of dict with keys ``rows`` (one estimates.csv row per estimator), ``row``
    (the first estimator's) and optionally ``y``
    """
    from tqdm import tqdm

    from .config import load_study

    tasks = list(tasks)
    study = load_study(study_path)
    estimators = (study.estimator,) if estimators is None else tuple(estimators)
    if "nonlinear" in estimators:
        # compile (or load from the cache) once here, before the workers would all do it
        from .experiment import Experiment

        Experiment.from_study(study).predictor()
    workers = default_workers() if workers is None else parse_workers(workers)
    workers = max(1, min(workers, len(tasks)))
    init_args = (str(study_path), np.asarray(theta_true).tolist(), np.asarray(theta0).tolist(),
                 {k: np.asarray(v).tolist() for k, v in inputs.items()}, int(multistarts),
                 keep_data, estimators)
    bar = tqdm(total=len(tasks), desc=desc, unit="fit", disable=not progress, leave=False)
    results: list = [None] * len(tasks)
    scheduler = default_scheduler() if scheduler is None else scheduler
    try:
        if scheduler:
            # the workers get the loaded study, not its path: they need no access to its files
            dask_args = (study, *init_args[1:])
            results = _run_dask(dask_args, tasks, scheduler, workers, bar)
        elif workers == 1:
            _init_worker(*init_args)
            for i, t in enumerate(tasks):
                results[i] = _run_task(t)
                bar.update()
        else:
            results = run_pool(_run_task, [(t,) for t in tasks], workers, _init_bound_worker,
                               (os.getpid(), *init_args), bar)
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
    fits = [row for r in results for row in r["rows"]]
    n_bad = sum(not row["converged"] for row in fits)
    if n_bad:
        log.warning("%s: %d of %d fits did not converge", desc, n_bad, len(fits))
    return results
