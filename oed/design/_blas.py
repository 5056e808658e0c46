"""Single-threaded BLAS for the design loop.

The design's linear algebra is many small products and factorizations
((m, N) rows, (m, m) Gram matrices with m of a few hundred).  Multithreaded
OpenBLAS is slower there than one thread, and on a loaded machine much
slower: a 226 x 226 Cholesky factorization took 40 ms with two threads on
the shared 2-core machine and well under 1 ms with one, which made a
captured N = 1200 subproblem take 87 s instead of 0.5 s.  The multistart
runs its starts in parallel processes, so one thread per process is also
the right split of the cores.

:func:`single_threaded_blas` sets the thread count of every loaded OpenBLAS
(numpy's and scipy's bundled copies) to one and restores it afterwards, the
way threadpoolctl does (via ``*openblas_set_num_threads*``); it is a no-op
where no OpenBLAS is found.  Results do not depend on it beyond round-off
order, and within a run the count is always one, so a design is the same
for any number of worker processes.
"""
from __future__ import annotations

import ctypes
import logging
from contextlib import contextmanager

__all__ = ["single_threaded_blas"]

log = logging.getLogger(__name__)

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
