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

import logging
import threading
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from oed.experiment.setup import Experiment
from oed.experiment.subject import VirtualSubject
from oed.identification.estimator import estimator_for
from oed.parallel import (dask_client, digest, default_scheduler, default_workers, parse_workers,
                          run_pool)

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
                  keep_data: bool, estimators=None, motor=None) -> dict:
    """What a worker needs to run trials: the subject, the estimators and the inputs.

    ``study`` is the loaded study (a :class:`oed.app.config.StudyConfig`): a worker
    needs no access to the study's files.
    ``estimators``: kinds ('nonlinear', 'linear') each trial is fitted with, the
    first being the study's; default ``(study.estimator,)``.
    ``motor``: the motor noise the estimators assume (default the study's); the subject
    always has the study's.
    """
    # per-trial warnings (stops reached) are summarized once by the parent
    logging.getLogger("oed.experiment.subject").setLevel(logging.ERROR)
    exp = Experiment.from_study(study, motor=motor)
    kinds = (study.estimator,) if estimators is None else tuple(estimators)
    return dict(
        study=study,
        # every worker simulates many trials of one subject: compiled (the same trials)
        subject=VirtualSubject.from_study(study, theta=np.asarray(theta_true), compile=True),
        estimators={k: estimator_for(exp, k) for k in kinds},
        theta0=np.asarray(theta0), inputs={k: np.asarray(v) for k, v in inputs.items()},
        multistarts=multistarts, keep_data=keep_data)


def _init_worker(*init_args):
    _CTX.clear()
    _CTX.update(_make_context(*init_args))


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




def _run_dask(init_args: tuple, tasks: list, scheduler: str, workers: int, bar) -> list:
    from distributed import as_completed as dask_completed

    key = digest(init_args)
    results: list = [None] * len(tasks)
    with dask_client(scheduler, workers) as client:
        args = client.scatter([init_args], broadcast=True, hash=False)[0]    # one object
        futures = {client.submit(_dask_task, key, args, t, pure=False): i
                   for i, t in enumerate(tasks)}
        for fut in dask_completed(futures):
            results[futures[fut]] = fut.result()
            bar.update()
    return results


# ------------------------------------------------------------------ parent side


def run_trials(study, tasks, inputs: dict, theta_true, theta0, multistarts: int,
               workers: int | None = None, keep_data: bool = False, progress: bool = True,
               desc: str = "trials", scheduler: str | None = None,
               estimators=None, motor=None) -> list:
    """Simulate and fit every task; returns the results in task order.

    Parameters
    ----------
    study : the loaded study (:class:`oed.app.config.StudyConfig`); each worker builds its
        own maps from it
    tasks : sequence of TrialTask
    inputs : {input name: (N,) input, Nm}
    theta_true : (p,) the virtual subject; theta0 : (p,) first start of every fit
    multistarts : starts per fit
    workers : processes (default :func:`default_workers`); 1 runs in this process
    keep_data : also return the simulated noisy angles ``y`` (N, 2)
    estimators : kinds each trial is fitted with (default: the study's estimator);
        every fit of a trial sees the same simulated data
    motor : MotorNoise the estimators assume (the preliminary fits' estimate; default the
        study's own); the simulated subject always has the study's
    scheduler : None (default: $OED_SCHEDULER, else the local process pool), ``'local'``
        (a Dask LocalCluster of ``workers`` processes) or the address of a Dask
        scheduler (``tcp://host:port``); the results are the same in every case

    Returns
    -------
    list of dict with keys ``rows`` (one estimates.csv row per estimator), ``row``
    (the first estimator's) and optionally ``y``
    """
    tasks = list(tasks)
    estimators = (study.estimator,) if estimators is None else tuple(estimators)
    if "nonlinear" in estimators or "pem" in estimators:
        # compile (or load from the cache) once here, before the workers would all do it
        Experiment.from_study(study).predictor()
    workers = default_workers() if workers is None else parse_workers(workers)
    workers = max(1, min(workers, len(tasks)))
    init_args = (study, np.asarray(theta_true).tolist(), np.asarray(theta0).tolist(),
                 {k: np.asarray(v).tolist() for k, v in inputs.items()}, int(multistarts),
                 keep_data, estimators, motor)
    bar = tqdm(total=len(tasks), desc=desc, unit="fit", disable=not progress, leave=False)
    results: list = [None] * len(tasks)
    scheduler = default_scheduler() if scheduler is None else scheduler
    try:
        if scheduler:
            results = _run_dask(init_args, tasks, scheduler, workers, bar)
        elif workers == 1:
            _init_worker(*init_args)
            for i, t in enumerate(tasks):
                results[i] = _run_task(t)
                bar.update()
        else:
            results = run_pool(_run_task, [(t,) for t in tasks], workers, _init_worker,
                               init_args, bar)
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
