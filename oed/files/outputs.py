"""A stage's output files as one unit: checked before the run, committed as a whole.

Every stage writes a directory of files (``design/``: input.csv, baseline.csv,
history.csv, summary.json, figures).  :class:`OutputSet` writes them into a
temporary sibling directory ``.design.tmp-PID-XXXX``, adds ``manifest.json``
(the SHA-256 of every file, written last) and then swaps the directory into
place with two renames.  A kill at any moment leaves either the previous
complete set or the new complete set under the final name -- never a mix --
plus, at worst, a stale hidden sibling, which the next run cleans up
(:func:`recover`): a temporary directory of a dead process is removed, and a
previous set parked as ``.design.old-PID-XXXX`` is put back if the kill came
between the two renames.

Beside the set directory ``design/`` live two hidden files of its own:

* ``.design.state.json``, written atomically in each commit, records that the set
  was written with a manifest (its format); it survives deleting ``manifest.json``,
  so a set whose manifest is gone is refused rather than trusted.  A set without
  either (written before manifests existed) is accepted with a warning.
* ``.design.lock``, which a run holds (``fcntl.flock``) from its output check before
  the computation to the end of its commit: a second run on the same directory is
  refused at once, naming the process that holds it.  The kernel releases the lock
  of a killed process, so there is no stale lock; the file is removed on release.

The next stage calls :func:`verify_set` before it reads: a file that does
not match the manifest (changed, truncated or deleted after the stage wrote
it), or a missing manifest of a set that had one, is a
:class:`~oed.errors.DataError` naming the file and the stage to rerun.

:meth:`OutputSet.reserve` (with :func:`check_output_dir` and
:func:`check_output_file`) runs before the computation, so that a read-only or
immutable location, a file where a directory should be (or the reverse) or a set
another run is writing fails in a second rather than after the work; an OS error
while committing is a one-line DataError too, and the previous set stays as it was.
"""
from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import tempfile
import weakref
from pathlib import Path

from oed import __version__
from oed.errors import ConfigError, DataError
from oed.files.atomic import atomic_path, recover, sha256, umask
from oed.reader import read_json

__all__ = ["MANIFEST", "SET_FORMAT", "OutputSet", "check_output_dir", "check_output_file",
           "recover", "verify_set", "sha256", "source_entry", "study_sources", "check_sources",
           "state_path", "lock_path"]

log = logging.getLogger(__name__)

#: The manifest of an output set: {"stage": ..., "files": {name: sha256}}; written last.
MANIFEST = "manifest.json"
#: The format of the sets this version writes (recorded beside the set, see :func:`state_path`).
SET_FORMAT = 1
#: chattr flags (linux/fs.h) that forbid replacing or removing a file: immutable, append-only
_FS_IOC_GETFLAGS, _FS_NO_REPLACE = 0x80086601, 0x00000010 | 0x00000020


def state_path(directory) -> Path:
    """The state file of the set in ``directory``: ``.NAME.state.json`` beside it."""
    directory = Path(directory)
    return directory.parent / f".{directory.name}.state.json"


def lock_path(directory) -> Path:
    """The lock file of the set in ``directory``: ``.NAME.lock`` beside it."""
    directory = Path(directory)
    return directory.parent / f".{directory.name}.lock"


def _oserror(exc: OSError) -> str:
    return exc.strerror or str(exc) or type(exc).__name__


def _no_replace(path: Path) -> bool:
    """True if ``path`` carries the immutable or append-only flag (``chattr +i`` / ``+a``)."""
    try:
        import array
        import fcntl

        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0))
    except (ImportError, OSError):
        return False
    try:
        flags = array.array("l", [0])
        fcntl.ioctl(fd, _FS_IOC_GETFLAGS, flags)
        return bool(flags[0] & _FS_NO_REPLACE)
    except OSError:          # a file system without these flags
        return False
    finally:
        os.close(fd)


def _nearest_existing(path: Path) -> Path:
    p = path
    while not (p.exists() or p.is_symlink()) and p != p.parent:
        p = p.parent
    return p


def _probe_writable(directory: Path, target: Path, what: str) -> None:
    """Create and delete a file in ``directory``; DataError if that is impossible."""
    try:
        fd, probe = tempfile.mkstemp(prefix=f".oed-probe.tmp-{os.getpid()}-", dir=directory)
    except OSError as exc:
        raise DataError(f"{target}: cannot write {what} here: {directory} is not writable "
                        f"({exc.strerror or exc}); choose another output path") from None
    os.close(fd)
    os.unlink(probe)


def _check_parents(target: Path, what: str) -> None:
    anc = _nearest_existing(target.parent)
    if not anc.is_dir():
        raise DataError(f"{target}: cannot write {what}: {anc} is a file, not a directory")
    _probe_writable(anc, target, what)


def check_output_file(path, what: str = "the output file") -> Path:
    """Before the computation: ``path`` can be written as a file.

    Raises
    ------
    DataError
        ``path`` is a directory, a parent is a file, or the directory is not writable.
    """
    path = Path(path)
    if path.is_dir():
        raise DataError(f"{path}: is a directory where {what} (a file) should be written; "
                        "give a file name")
    _check_parents(path, what)
    if path.is_file() and _no_replace(path):
        raise DataError(f"{path}: is immutable or append-only (chattr +i / +a), so {what} "
                        "cannot replace it; remove the flag or choose another output path")
    return path


def _check_replaceable(path: Path, what: str) -> None:
    """The existing set directory ``path`` can be renamed away and its files removed."""
    entries = [path, *path.iterdir()]
    fixed = next((p for p in entries if _no_replace(p)), None)
    if fixed is not None:
        raise DataError(f"{fixed}: is immutable or append-only (chattr +i / +a), so {what} "
                        "cannot replace it; remove the flag or choose another --out")
    if not os.access(path, os.W_OK | os.X_OK):
        raise DataError(f"{path}: is not writable, so {what} cannot replace its files; make "
                        "it writable or choose another --out")


def check_output_dir(path, names=(), stage: str = "the stage") -> Path:
    """Before the computation: ``path`` can be replaced by the output set of ``stage``.

    ``names`` are the files the stage writes; a directory that holds anything
    else (not written by this stage) is refused rather than replaced.

    Raises
    ------
    DataError
        ``path`` is a file, a parent is a file, the location is not writable,
        or the existing directory holds files the stage did not write.
    """
    path = Path(path)
    what = f"the output directory of {stage}"
    if (path.exists() or path.is_symlink()) and not path.is_dir():
        raise DataError(f"{path}: is a file where {what} should be; remove it or choose "
                        "another --out")
    _check_parents(path, what)
    if path.is_dir():
        allowed = set(names) | {MANIFEST}
        foreign = sorted(p.name for p in path.iterdir() if p.name not in allowed)
        if names and foreign:
            raise DataError(f"{path}: holds {foreign[0]!r}, which {stage} did not write; the "
                            "stage replaces its directory as a whole: choose a new or empty "
                            "--out")
        _check_replaceable(path, what)
    return path


# ------------------------------------------------------------------ the lock of a set
#: the sets this process holds the lock of: real path -> [fd, lock file, holders, the
#: directories made for the lock file (removed again if still empty)]
_HELD: dict = {}


def _holder(fd: int) -> str:
    try:
        text = os.pread(fd, 200, 0).decode("utf-8", "replace").split()
    except OSError:
        text = []
    return f"pid {text[0]}" if text and text[0].isdigit() else "a process that is starting"


def _try_lock(path: Path, final: Path, stage: str):
    """The fd of ``path`` locked by this process; None when its holder just removed it."""
    import fcntl

    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666 & ~umask())
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        who = _holder(fd)
        os.close(fd)
        if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES):
            raise DataError(f"{final}: another run ({who}) is writing this output set; "
                            f"wait for it to end, or run {stage} with another --out") from None
        log.warning("%s: cannot lock %s (%s); a second run on the same set is not detected",
                    final, path, _oserror(exc))
        return -1
    try:
        same = os.path.samestat(os.fstat(fd), os.stat(path))
    except FileNotFoundError:
        same = False
    if not same:             # locked the file its previous holder removed: try again
        os.close(fd)
        return None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()} {stage}\n".encode(), 0)
    return fd


def _make_parents(directory: Path) -> list:
    """``mkdir -p directory``; the directories it made, deepest first."""
    made, p = [], directory
    while not (p.exists() or p.is_symlink()) and p != p.parent:
        made.append(p)
        p = p.parent
    directory.mkdir(parents=True, exist_ok=True)
    return made


def _lock(final: Path, stage: str) -> str:
    """Take the lock of the set ``final`` (re-entrant in this process); its key."""
    key = os.path.realpath(final)
    if key in _HELD:
        _HELD[key][2] += 1
        return key
    path, made = lock_path(final), []
    try:
        for _ in range(20):
            try:
                made += _make_parents(path.parent)
                fd = _try_lock(path, final, stage)
            except FileNotFoundError:       # its directory was just removed: again
                continue
            if fd is not None:
                _HELD[key] = [fd, path, 1, made]
                return key
    except ImportError:  # pragma: no cover - no fcntl (not POSIX)
        _HELD[key] = [-1, path, 1, made]
        return key
    except OSError as exc:
        raise DataError(f"{path}: cannot create the lock file of the output set "
                        f"({_oserror(exc)}); choose another --out") from None
    raise DataError(f"{final}: cannot lock the output set: its lock file keeps being "
                    "replaced; another run is writing it")


def _unlock(key: str) -> None:
    held = _HELD.get(key)
    if held is None:
        return
    held[2] -= 1
    if held[2] > 0:
        return
    del _HELD[key]
    fd, path, made = held[0], held[1], held[3]
    if fd >= 0:
        try:
            os.unlink(path)     # while still holding it (see _try_lock)
        except OSError:
            pass
        os.close(fd)
    for d in made:              # a run that wrote nothing leaves no directory behind
        try:
            os.rmdir(d)
        except OSError:
            break


class OutputSet:
    """Write a stage's files into a temporary sibling and commit them as one unit.

    Parameters
    ----------
    final : the output directory (e.g. results/STUDY/design)
    names : the files the stage writes (all must be written)
    stage : the command, for messages and the manifest (e.g. ``oed design``)
    replaces : further files the directory may hold and the set replaces (those the
        same stage writes in another mode, e.g. ``oed sequential`` with and without
        ``--replicates``); they are not written
    sources : {role: path} of the files the set was computed from (``study``, ``model``);
        the manifest records each one's path and SHA-256 and the package version, so
        that a set can be checked against the files it claims to come from
        (:func:`check_sources`)

    Notes
    -----
    Use ``with OutputSet(out, names, stage) as s:`` and write each file to
    ``s.path(name)``; on a clean exit the manifest is written and the set
    renamed into place, on an exception (or a signal) the temporary directory
    is removed and the previous set stays as it was.
    """

    def __init__(self, final, names, stage: str, replaces=(), sources=None):
        self.final = Path(final)
        self.names = tuple(names)
        self.replaces = tuple(replaces)
        self.stage = stage
        self.sources = {role: source_entry(path) for role, path in (sources or {}).items()}
        self.tmp: Path | None = None
        self._release = None

    def reserve(self) -> "OutputSet":
        """Before the computation: check the output path and take the set's lock.

        Raises
        ------
        DataError
            The path cannot hold the set (see :func:`check_output_dir`; also an
            immutable or unwritable existing set), or another run holds the set's lock
            (the message names its pid).  The lock is held until the set is committed
            or abandoned (``with`` exits, the object is collected, or the process ends).
        """
        if self._release is None or not self._release.alive:
            check_output_dir(self.final, self.names + self.replaces, self.stage)
            self._release = weakref.finalize(self, _unlock, _lock(self.final, self.stage))
        return self

    def __enter__(self) -> "OutputSet":
        self.reserve()
        try:
            self.final.parent.mkdir(parents=True, exist_ok=True)
            recover(self.final)
            self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.final.name}.tmp-{os.getpid()}-",
                                             dir=self.final.parent))
        except OSError as exc:
            self._release()
            raise DataError(f"{self.final.parent}: cannot write the output set of "
                            f"{self.stage} here ({_oserror(exc)})") from None
        return self

    def path(self, name: str) -> Path:
        """Where to write the file ``name`` of the set."""
        if name not in self.names:
            raise ValueError(f"{name!r} is not one of the files of {self.stage}: {self.names}")
        return self.tmp / name

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None:
                self._commit()
        finally:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self._release()
        return False

    def _commit(self) -> None:
        missing = [n for n in self.names if not (self.tmp / n).is_file()]
        if missing:
            raise RuntimeError(f"{self.stage}: {missing[0]} was not written")
        try:
            self._write_manifest()
            self._swap()
        except OSError as exc:
            where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
            raise DataError(f"{self.final}: cannot commit the output set of {self.stage}: "
                            f"{_oserror(exc)}{where}; the previous set is unchanged") from None
        log.info("%s: committed %d files to %s", self.stage, len(self.names), self.final)

    def _write_manifest(self) -> None:
        manifest = {"stage": self.stage, "version": __version__, "sources": self.sources,
                    "files": {n: sha256(self.tmp / n) for n in sorted(self.names)}}
        (self.tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n",
                                         encoding="utf-8")
        os.chmod(self.tmp, 0o777 & ~umask())       # mkdtemp makes 0700
        state = {"format": SET_FORMAT, "stage": self.stage, "version": __version__,
                 "manifest": MANIFEST}
        # before the swap: a kill between the two leaves the previous set, refused if
        # it has no manifest (rerun), never a new set whose manifest is not required
        with atomic_path(state_path(self.final)) as tmp:
            tmp.write_text(json.dumps(state, indent=2) + "\n", encoding="utf-8")

    def _swap(self) -> None:
        old = None
        try:
            if self.final.exists():
                old = Path(tempfile.mkdtemp(prefix=f".{self.final.name}.old-{os.getpid()}-",
                                            dir=self.final.parent))
                os.rmdir(old)
                os.rename(self.final, old)
            os.rename(self.tmp, self.final)
        except BaseException:
            # failed or interrupted between the two renames: put the previous set back
            if old is not None and old.exists() and not self.final.exists():
                os.rename(old, self.final)
            raise
        if old is not None:
            shutil.rmtree(old, onerror=self._left_behind)

    def _left_behind(self, func, path, exc_info) -> None:   # noqa: ARG002
        log.warning("%s: the previous set's %s could not be removed (%s); the new set is "
                    "committed", self.final, path, _oserror(exc_info[1]))


def source_entry(path) -> dict:
    """``{"path": path, "sha256": digest}`` of a source file, its path normalized.

    A relative path stays relative (to the directory the command ran in), so that a
    result set committed in a repository names the repository's files.
    """
    path = Path(os.path.normpath(path))
    return {"path": path.as_posix(), "sha256": sha256(path)}


def study_sources(study) -> dict:
    """The sources of a set computed from a study: the study file and its model file."""
    return {"study": study.source, "model": study.model.source}


def check_sources(directory, root=".") -> list[str]:
    """The sources of the set in ``directory`` that no longer match their files.

    Returns one line per mismatch (a missing file, another SHA-256, no ``sources``
    in the manifest), empty when the set matches the files under ``root`` it was
    computed from.
    """
    mpath = Path(directory) / MANIFEST
    manifest = read_json(mpath, "manifest")
    sources = manifest.get("sources") if isinstance(manifest, dict) else None
    if not sources:
        return [f"{mpath}: records no sources (written before sources were recorded)"]
    problems = []
    for role, entry in sources.items():
        f = Path(root) / entry["path"]
        if not f.is_file():
            problems.append(f"{mpath}: {role} {entry['path']} does not exist")
        elif sha256(f) != entry["sha256"]:
            problems.append(f"{mpath}: {role} {entry['path']} has changed since the set was "
                            "written (SHA-256 differs): regenerate the set")
    return problems


def verify_set(directory, needed, stage: str, study_path=None) -> Path:
    """Check an output set before a later stage reads it.

    Parameters
    ----------
    directory : the set's directory (e.g. results/STUDY/design)
    needed : the files the reader needs
    stage : the command that writes the set (``oed design``), for the message
    study_path : the study, for the rerun hint

    Raises
    ------
    DataError
        The directory or a needed file is missing, a file does not match the
        set's manifest (changed, truncated or deleted since ``stage`` wrote it), or
        the manifest is missing while the set's state file records one.  A set
        without either (written before manifests existed) is accepted with a
        warning and its files are validated by their readers.
    """
    directory = Path(directory)
    recover(directory)
    hint = f"run `{stage} {study_path}`" if study_path else f"rerun `{stage}`"
    for name in needed:
        if not (directory / name).is_file():
            raise DataError(f"{directory / name}: missing; {hint} first")
    mpath = directory / MANIFEST
    if not mpath.exists():
        state = state_path(directory)
        if state.exists() or state.is_symlink():
            raise DataError(f"{mpath}: missing, but the set was written with a manifest "
                            f"(recorded in {state.name} beside it); its files cannot be "
                            f"checked: {hint} again")
        log.warning("%s: no %s (a set written before manifests); its files are only "
                    "validated by content", directory, MANIFEST)
        return directory
    try:
        manifest = read_json(mpath, "manifest")
    except ConfigError as exc:
        raise DataError(f"{exc}; {hint} again") from None
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(files, dict):
        raise DataError(f"{mpath}: field 'files': missing or not a mapping; {hint} again")
    for name in needed:
        if name not in files:
            raise DataError(f"{mpath}: field 'files.{name}': missing; {hint} again")
    for name, digest in files.items():
        f = directory / str(name)
        if not f.is_file():
            raise DataError(f"{f}: missing from the output set of {stage} (listed in "
                            f"{MANIFEST}); {hint} again")
        if sha256(f) != digest:
            raise DataError(f"{f}: does not match {MANIFEST} of its output set (changed or "
                            f"truncated after {stage} wrote it); {hint} again")
    return directory
