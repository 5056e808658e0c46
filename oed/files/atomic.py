"""Atomic files: a file or an output set is replaced only by a complete one.

:func:`atomic_path` yields a temporary sibling of the target and renames it
onto the target when the body succeeds, so a crash never leaves a
half-written file.  :func:`recover` removes what a killed run left beside a
target (temporary files and directories of dead processes) and puts back a
previous output set parked by a run killed between its two renames.
"""
from __future__ import annotations

import hashlib
import logging
import os
import re
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

from oed.errors import DataError

__all__ = ["atomic_path", "recover", "sha256", "umask"]

log = logging.getLogger(__name__)

_STALE = re.compile(r"^\.(?P<name>.+)\.(?P<kind>tmp|old)-(?P<pid>\d+)-[A-Za-z0-9_]+(\.[A-Za-z0-9]+)?$")


def sha256(path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:      # someone else's live process
        return True
    return True


def recover(path) -> None:
    """Clean what a killed run left beside the output directory ``path``.

    Temporary directories of dead processes are removed; a previous set parked
    by a run killed between its two renames is restored if ``path`` is missing.
    """
    path = Path(path)
    parent = path.parent
    if not parent.is_dir():
        return
    for entry in sorted(parent.iterdir()):
        m = _STALE.match(entry.name)
        if not m or m["name"] not in (path.name, "oed-probe") or _alive(int(m["pid"])):
            continue
        if m["kind"] == "old" and not path.exists() and entry.is_dir():
            log.warning("restoring the previous complete output set %s (a run was killed "
                        "while replacing it)", path)
            os.rename(entry, path)
            continue
        log.info("removing %s (left by a killed run)", entry)
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            try:
                entry.unlink()
            except OSError:
                pass


@contextmanager
def atomic_path(path, suffix=None):
    """Yield a temporary path next to ``path``; rename it onto ``path`` on success.

    Raises
    ------
    DataError
        The temporary file cannot be created or cannot replace ``path`` (an OS error:
        permissions, an immutable file); ``path`` is left as it was.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        recover(path)              # temporary files of killed runs
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-{os.getpid()}-",
                                   suffix=suffix or path.suffix, dir=path.parent)
    except OSError as exc:
        raise DataError(f"{path}: cannot write a file in {path.parent} "
                        f"({exc.strerror or exc}); choose another output path") from None
    os.close(fd)
    try:
        yield Path(tmp)
        try:
            os.chmod(tmp, 0o666 & ~umask())   # mkstemp makes 0600; give the usual permissions
            os.replace(tmp, path)
        except OSError as exc:
            raise DataError(f"{path}: cannot replace it ({exc.strerror or exc}); it is "
                            "unchanged") from None
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def umask() -> int:
    """The process umask, read without changing it (os.umask is not thread safe)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return 0o022
