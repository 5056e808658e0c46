"""Worker processes and threads: how many, one process pool, Dask, and BLAS threads.

* :func:`default_workers` reads ``$OED_WORKERS`` strictly (an integer >= 1);
  :func:`parse_workers` validates a ``--workers`` value.
* One layer starts every worker process of the package: :func:`run_pool` and
  :func:`run_tasks` (trials, population, sequential replicates: spawned processes)
  and :func:`fork_map` (the design's multistart: forked processes, the state
  inherited, not pickled).  A worker is bound to its parent (:func:`bind_to_parent`)
  before it runs anything else: on Linux the kernel sends it SIGKILL when the parent
  dies (``prctl(PR_SET_PDEATHSIG)``), it exits at once if the parent died before
  that, and on every platform a watchdog thread ends it once the parent is gone
  (re-parenting changes ``os.getppid()``).  A spawned worker imports nothing but
  this module before the binding (neither the parent's ``__main__`` nor the task's
  modules), so a SIGKILL of a command at any moment leaves no worker that holds the
  caller's pipes for longer than a Python start-up.  The workers ignore SIGINT: the
  parent handles Ctrl-C and SIGTERM and ends its workers (SIGTERM, then SIGKILL)
  before it raises.  Tasks go over one pipe per worker; there are no helper threads
  or locks in the parent that a signal could interrupt half-way.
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
import time
from contextlib import contextmanager

from oed.errors import ConfigError

__all__ = ["parse_workers", "default_workers", "bind_to_parent", "PR_SET_PDEATHSIG",
           "run_pool", "run_tasks", "fork_map", "WorkerError", "default_scheduler", "dask_client",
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

    Sets ``PR_SET_PDEATHSIG`` on Linux (the kernel sends SIGKILL when the thread that
    started this process ends; the pools here start and end their workers in one call
    of one thread), exits at once if ``parent`` is already gone (it died before the
    binding took effect), starts a daemon watchdog thread that exits once the parent
    pid changes (every platform), ignores SIGINT (the parent owns Ctrl-C) and restores
    the default SIGTERM and SIGHUP (a forked worker inherits the parent's handlers,
    which would turn the parent's SIGTERM of the worker into an exception).
    """
    parent = os.getppid() if parent is None else int(parent)
    _set_pdeathsig()
    if os.getppid() != parent:       # the parent died before prctl took effect
        os._exit(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for name in ("SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_DFL)
    threading.Thread(target=_watch, args=(parent, interval), daemon=True,
                     name="oed-parent-watchdog").start()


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
    """``[fn(*args) for args in arglists]`` on spawned worker processes, in order.

    Each worker is bound to this process (:func:`bind_to_parent`) before it imports
    anything beyond :mod:`oed.parallel`, then runs ``initializer(*initargs)`` and its
    tasks; one BLAS thread per worker (the parallelism is across tasks).  Each finished
    task updates ``bar``.  On any exception (a failed task, SIGINT/SIGTERM) the
    workers are ended at once and the exception is raised here.
    """
    setup = pickle.dumps((fn, initializer, initargs))
    with one_blas_thread_in_children():
        return _run_workers("spawn", setup, arglists, workers, lambda i: bar.update())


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


def fork_map(fn, n: int, workers: int) -> list:
    """``[fn(i) for i in range(n)]``, in forked worker processes when ``workers > 1``.

    The workers inherit this process's state (``fn`` and what it closes over are not
    pickled) and are bound to it (:func:`bind_to_parent`) before they run a task.
    Serial with one worker or where the platform cannot fork.  Results in order; an
    exception in any task is raised here, after the workers have been ended.
    """
    workers = max(1, min(int(workers), int(n)))
    if workers == 1 or "fork" not in mp.get_all_start_methods():
        return [fn(i) for i in range(n)]
    _FORK["fn"] = fn
    try:
        return _run_workers("fork", None, [(i,) for i in range(n)], workers, None)
    finally:
        _FORK.clear()


# ------------------------------------------------------------------ the worker processes
#: what forked workers inherit: the function of :func:`fork_map`
_FORK: dict = {}
#: seconds a worker has to end after SIGTERM before it is killed
_END_GRACE = 2.0


class WorkerError(RuntimeError):
    """A worker process ended without sending its result (killed, out of memory, a crash)."""


class _RemoteTraceback(Exception):
    """The traceback of an exception raised in a worker (the ``__cause__`` raised here)."""

    def __str__(self):
        return str(self.args[0]) if self.args else ""


def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling, else a RuntimeError with its text."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:          # noqa: BLE001 - any pickling failure
        return RuntimeError(f"{type(exc).__name__}: {exc}")


def _failure(i: int, exc: BaseException) -> tuple:
    import traceback

    return ("err", i, (_portable(exc), traceback.format_exc()))


def _raise_failure(reply: tuple) -> tuple:
    """``reply`` of a worker; its exception raised here if it is a failure."""
    if reply[0] == "err":
        exc, text = reply[2]
        raise exc from _RemoteTraceback(text)
    return reply


def _worker_main(conn, parent: int, setup) -> None:
    """A worker process: bound to ``parent`` first, then set up, then tasks until told to end.

    ``setup`` is the pickle of ``(fn, initializer, initargs)`` for spawned workers --
    unpickled only after the binding, as it imports the modules the tasks need -- or
    None for forked workers, which inherit ``fn`` in ``_FORK``.  Tasks ``(i, args)``
    arrive on ``conn``, ``("ok", i, fn(*args))`` or ``("err", i, ...)`` goes back;
    ``None`` or a closed pipe ends the worker.
    """
    bind_to_parent(parent)
    try:
        if setup is None:
            fn = _FORK["fn"]
        else:
            fn, initializer, initargs = pickle.loads(setup)
            if initializer is not None:
                initializer(*initargs)
    except BaseException as exc:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(_failure(-1, exc))
        os._exit(1)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            msg = None
        if msg is None:
            os._exit(0)
        i, args = msg
        try:
            reply = ("ok", i, fn(*args))
        except BaseException as exc:  # noqa: BLE001
            reply = _failure(i, exc)
        try:
            conn.send(reply)
        except (pickle.PicklingError, TypeError, AttributeError) as exc:
            conn.send(_failure(i, RuntimeError(f"the result of task {i} cannot be sent to "
                                               f"the parent process: {exc}")))


@contextmanager
def _no_main_in_children(enabled: bool = True):
    """Spawned processes do not re-run the parent's ``__main__`` before their own code.

    multiprocessing's spawn imports the parent's main module in every child before the
    child runs anything of its own; run as the ``oed`` console script that is the whole
    package (seconds), a time in which the child is not yet bound to its parent.  The
    workers' functions all live in ``oed`` modules, so they need no main module
    (``enabled`` False keeps it: a caller's task defined in ``__main__``).
    """
    from multiprocessing import spawn

    real = getattr(spawn, "get_preparation_data", None)
    if real is None or not enabled:
        yield
        return

    def preparation(name):
        data = real(name)
        data.pop("init_main_from_path", None)
        data.pop("init_main_from_name", None)
        return data

    spawn.get_preparation_data = preparation
    try:
        yield
    finally:
        spawn.get_preparation_data = real


class _Workers:
    """Worker processes, each with a pipe; started bound to this process, ended by :meth:`end`."""

    def __init__(self, method: str):
        self.ctx = mp.get_context(method)
        self.procs: list = []
        self.conns: list = []

    def start(self, count: int, setup) -> None:
        parent = os.getpid()
        with _no_main_in_children(setup is None or b"__main__" not in setup):
            for k in range(count):
                ours, theirs = self.ctx.Pipe()
                self.conns.append(ours)
                p = self.ctx.Process(target=_worker_main, args=(theirs, parent, setup),
                                     name=f"oed-worker-{k + 1}")
                self.procs.append(p)
                p.start()
                theirs.close()

    def run(self, arglists, done) -> list:
        """Each task to the next idle worker; the results in task order."""
        from multiprocessing.connection import wait

        results: list = [None] * len(arglists)
        idle, busy, nxt = list(reversed(self.conns)), {}, 0
        while nxt < len(arglists) or busy:
            while idle and nxt < len(arglists):
                conn = idle.pop()
                try:
                    conn.send((nxt, arglists[nxt]))
                except OSError:           # the worker is gone: its last word, or WorkerError
                    _raise_failure(self._receive(conn, nxt))
                busy[conn] = nxt
                nxt += 1
            for conn in wait(list(busy)):
                _, i, value = _raise_failure(self._receive(conn, busy[conn]))
                results[i] = value
                del busy[conn]
                idle.append(conn)
                if done is not None:
                    done(i)
        return results

    def _receive(self, conn, task: int) -> tuple:
        """The reply on ``conn``; WorkerError when its worker ended without one."""
        try:
            return conn.recv()
        except (EOFError, OSError):
            p = self.procs[self.conns.index(conn)]
            p.join(1.0)
            raise WorkerError(f"worker process {p.pid} ended (exit code {p.exitcode}) while "
                              f"running task {task}") from None

    def end(self, now: bool) -> None:
        """End every started worker: asked to (``now`` False) or SIGTERM, then SIGKILL."""
        for conn in self.conns:
            if not now:
                try:
                    conn.send(None)
                except OSError:
                    pass
            conn.close()
        started = [p for p in self.procs if p.pid is not None]
        if now:
            for p in started:
                if p.is_alive():
                    p.terminate()
        deadline = time.monotonic() + (_END_GRACE if now else 10.0)
        for p in started:
            p.join(max(0.0, deadline - time.monotonic()))
        for p in started:
            if p.is_alive():
                p.kill()
                p.join(1.0)


def _run_workers(method: str, setup, arglists, workers: int, done) -> list:
    """Start ``workers`` processes (``method`` spawn or fork), run the tasks, end them."""
    arglists = list(arglists)
    pool = _Workers(method)
    try:
        pool.start(max(1, min(int(workers), len(arglists))), setup)
        results = pool.run(arglists, done)
    except BaseException:
        pool.end(now=True)
        raise
    pool.end(now=False)
    return results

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
                _no_main_in_children(), LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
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
