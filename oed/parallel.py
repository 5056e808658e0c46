"""Worker processes and threads: how many, one process pool, Dask, and BLAS threads.

* :func:`default_workers` reads ``$OED_WORKERS`` strictly (an integer >= 1);
  :func:`parse_workers` validates a ``--workers`` value.
* :func:`bind_to_parent` runs first in every worker process: on Linux it asks the
  kernel to send SIGKILL to the worker when its parent dies
  (``prctl(PR_SET_PDEATHSIG)``), and on every platform a watchdog thread ends the
  worker once its parent process is gone (re-parenting changes ``os.getppid()``), so
  that a SIGKILL or SIGTERM of a command never leaves workers running that hold the
  caller's pipes.  The worker also ignores SIGINT: the parent handles Ctrl-C and
  shuts the pool down.
* :func:`run_pool` and :func:`run_tasks` run independent tasks on a spawned process
  pool, in order, with a progress bar; :func:`fork_map` runs ``fn(i)`` for
  ``i < n`` in forked processes (the state is inherited, not pickled), for the
  design's multistart and the figures.
* :func:`dask_client` gives a Client of a new LocalCluster or of a running scheduler
  (``--scheduler`` / ``$OED_SCHEDULER``).
* BLAS threads, in two places that need two mechanisms: worker processes are
  started with ``OMP_NUM_THREADS = OPENBLAS_NUM_THREADS = 1``
  (:func:`one_blas_thread_in_children`, read by BLAS when the child loads it), and
  :func:`single_threaded_blas` sets the thread count of the BLAS already loaded in
  *this* process to one for the design loop.  The design's linear algebra is many
  small products and factorizations ((m, N) rows, (m, m) Gram matrices with m of a
  few hundred), where multithreaded OpenBLAS is slower than one thread, and the
  parallelism is across tasks.  Results do not depend on either beyond round-off
  order, and within a run the count is always one, so the results are the same
  for any number of worker processes.
"""
from __future__ import annotations

import ctypes
import hashlib
import logging
import multiprocessing as mp
import os
import pickle
import signal
import sys
import threading
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager

from oed.errors import ConfigError

__all__ = ["parse_workers", "default_workers", "bind_to_parent", "PR_SET_PDEATHSIG",
           "run_pool", "run_tasks", "fork_map", "stop_pool", "default_scheduler", "dask_client",
           "one_blas_thread_in_children", "single_threaded_blas", "digest"]

log = logging.getLogger(__name__)

#: linux/prctl.h
PR_SET_PDEATHSIG = 1


def parse_workers(value, where: str = "--workers") -> int:
    """A worker count: an integer >= 1, given as int or text.

    Raises
    ------
    ConfigError
        Not an integer >= 1 (``0``, ``-3``, ``abc``, ``1.5``); the message names ``where``.
    """
    text = str(value).strip()
    if isinstance(value, bool) or not text.lstrip("+").isdigit() or int(text) < 1:
        raise ConfigError(f"{where}: value {str(value)!r} is not a worker count (allowed: an "
                          "integer >= 1, the number of processes)")
    return int(text)


def default_workers() -> int:
    """Worker processes: ``$OED_WORKERS`` when set, else the number of usable cores.

    Raises
    ------
    ConfigError
        ``OED_WORKERS`` is set but is not an integer >= 1.
    """
    env = os.environ.get("OED_WORKERS")
    if env is not None and env.strip() != "":
        return parse_workers(env, "environment variable OED_WORKERS")
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover
        return max(1, os.cpu_count() or 1)


def _set_pdeathsig() -> bool:
    """Linux: SIGKILL this process when its parent thread ends. True if set."""
    if not sys.platform.startswith("linux"):
        return False
    try:

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):  # pragma: no cover
        return False


def _watch(parent: int, interval: float) -> None:
    while True:
        if os.getppid() != parent:
            os._exit(1)      # the parent is gone: nobody reads our results
        threading.Event().wait(interval)


def bind_to_parent(parent: int | None = None, interval: float = 0.5) -> None:
    """Make this (worker) process end when ``parent`` (default: its parent now) ends.

    Sets ``PR_SET_PDEATHSIG`` on Linux, starts a daemon watchdog thread that
    exits once the parent pid changes, and ignores SIGINT (the parent owns Ctrl-C).
    """
    parent = os.getppid() if parent is None else int(parent)
    _set_pdeathsig()
    if os.getppid() != parent:       # the parent died before prctl took effect
        os._exit(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_watch, args=(parent, interval), daemon=True,
                     name="oed-parent-watchdog").start()


def stop_pool(pool) -> None:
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


@contextmanager
def one_blas_thread_in_children():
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


def run_pool(fn, arglists, workers: int, initializer, initargs: tuple, bar) -> list:
    """``[fn(*args) for args in arglists]`` on a spawn process pool, in order.

    One BLAS thread per worker (the parallelism is across tasks); each finished
    task updates ``bar``; on any exception (a failed task, SIGINT/SIGTERM) the
    queued tasks are cancelled and the workers terminated, without waiting.
    """
    results: list = [None] * len(arglists)
    with one_blas_thread_in_children():
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=initializer,
                                 initargs=initargs) as pool:
            try:
                futures = {pool.submit(fn, *a): i for i, a in enumerate(arglists)}
                for fut in as_completed(futures):
                    results[futures[fut]] = fut.result()
                    bar.update()
            except BaseException:
                stop_pool(pool)
                raise
    return results


def run_tasks(fn, arglists, workers: int, initializer, initargs: tuple, *, desc: str,
              unit: str, progress: bool = True) -> list:
    """``[fn(*args) for args in arglists]`` with a progress bar, in order.

    ``workers`` = 1 runs here, with the simulator's per-trial warnings
    (``oed.experiment.subject``) silenced, as the pool's workers silence theirs (the caller
    summarizes them); otherwise :func:`run_pool` with ``initializer(*initargs)``
    in every worker.  The results are the same for any ``workers``.
    """
    from tqdm import tqdm

    results: list = [None] * len(arglists)
    bar = tqdm(total=len(arglists), desc=desc, unit=unit, disable=not progress, leave=False)
    try:
        if workers == 1:
            quiet = logging.getLogger("oed.experiment.subject")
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

_FORK: dict = {}


def _fork_one(i: int):
    return _FORK["fn"](i)


def _init_forked(parent: int) -> None:
    bind_to_parent(parent)


def fork_map(fn, n: int, workers: int) -> list:
    """``[fn(i) for i in range(n)]``, in forked worker processes when ``workers > 1``.

    The workers inherit this process's state (``fn`` and what it closes over are not
    pickled) and end with it (:func:`bind_to_parent`).  Serial with one worker or
    where the platform cannot fork.  Results in order; an exception in any task is
    raised here.
    """
    workers = max(1, min(int(workers), int(n)))
    if workers == 1 or "fork" not in mp.get_all_start_methods():
        return [fn(i) for i in range(n)]
    _FORK["fn"] = fn
    try:
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"),
                                 initializer=_init_forked, initargs=(os.getpid(),)) as pool:
            try:
                return list(pool.map(_fork_one, range(n)))
            except BaseException:
                stop_pool(pool)
                raise
    finally:
        _FORK.clear()


def digest(obj) -> str:
    """The SHA-256 of ``obj``'s pickle: a key for what a worker process has built from it."""
    return hashlib.sha256(pickle.dumps(obj)).hexdigest()


def default_scheduler() -> str | None:
    """The Dask scheduler from $OED_SCHEDULER ('local' or an address), else None."""
    return os.environ.get("OED_SCHEDULER") or None


@contextmanager
def dask_client(scheduler: str, workers: int):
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
        with one_blas_thread_in_children(), dask.config.set({"distributed.worker.profile.enabled": False}), \
                LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                             dashboard_address=":0", silence_logs=logging.ERROR) as cluster, \
                Client(cluster) as client:
            log.info("Dask: LocalCluster with %d workers at %s", workers,
                     cluster.scheduler_address)
            yield client
    else:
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


# ------------------------------------------------------------------ BLAS in this process
_LIBS: list | None = None


def _openblas_libs() -> list:
    """(get, set) function pairs of the OpenBLAS libraries loaded in this process."""
    global _LIBS
    if _LIBS is not None:
        return _LIBS
    import numpy  # noqa: F401  (make sure numpy's BLAS is loaded)
    import scipy.linalg  # noqa: F401
    paths = set()
    try:
        with open("/proc/self/maps") as fh:
            for line in fh:
                path = line.split()[-1]
                if "openblas" in path.lower() and ".so" in path:
                    paths.add(path)
    except OSError:  # pragma: no cover - not Linux
        pass
    libs = []
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:  # pragma: no cover
            continue
        for prefix in ("scipy_openblas", "openblas"):
            for suffix in ("64_", ""):
                get = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                set_ = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                if get is not None and set_ is not None:
                    get.restype = ctypes.c_int
                    libs.append((get, set_))
                    break
            else:
                continue
            break
    _LIBS = libs
    log.debug("OpenBLAS libraries with thread control: %d", len(libs))
    return libs


@contextmanager
def single_threaded_blas():
    """Run the body with one OpenBLAS thread (restored on exit)."""
    libs = _openblas_libs()
    saved = [get() for get, _ in libs]
    for _, set_ in libs:
        set_(1)
    try:
        yield
    finally:
        for (_, set_), n in zip(libs, saved):
            set_(n)
