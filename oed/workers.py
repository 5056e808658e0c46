"""Worker processes: how many, and that they end with their parent.

:func:`default_workers` reads ``$OED_WORKERS`` strictly (an integer >= 1);
:func:`parse_workers` validates a ``--workers`` value.  :func:`bind_to_parent`
runs first in every worker of the trial pool: on Linux it asks the kernel to
send SIGKILL to the worker when its parent dies (``prctl(PR_SET_PDEATHSIG)``),
and on every platform a watchdog thread ends the worker once its parent
process is gone (re-parenting changes ``os.getppid()``), so that a SIGKILL or
SIGTERM of ``oed trials`` never leaves workers running that hold the
caller's pipes.  The worker also ignores SIGINT: the parent handles Ctrl-C
and shuts the pool down.
"""
from __future__ import annotations

import logging
import os
import signal
import sys
import threading

from .reader import ConfigError

__all__ = ["parse_workers", "default_workers", "bind_to_parent", "PR_SET_PDEATHSIG"]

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
        import ctypes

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
