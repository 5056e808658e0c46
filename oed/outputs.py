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

The next stage calls :func:`verify_set` before it reads: a file that does
not match the manifest (changed, truncated or deleted after the stage wrote
it) is a :class:`~oed.io.DataError` naming the file and the stage to rerun.

:func:`check_output_dir` and :func:`check_output_file` run before the
computation, so that a read-only location or a file where a directory should
be (or the reverse) fails in a second rather than after the work.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
import tempfile
from pathlib import Path

from .io import DataError, _umask

__all__ = ["MANIFEST", "OutputSet", "check_output_dir", "check_output_file", "recover",
           "verify_set", "sha256"]

log = logging.getLogger(__name__)

#: The manifest of an output set: {"stage": ..., "files": {name: sha256}}; written last.
MANIFEST = "manifest.json"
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
    return path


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
    return path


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

    Use ``with OutputSet(out, names, stage) as s:`` and write each file to
    ``s.path(name)``; on a clean exit the manifest is written and the set
    renamed into place, on an exception (or a signal) the temporary directory
    is removed and the previous set stays as it was.
    """

    def __init__(self, final, names, stage: str, replaces=()):
        self.final = Path(final)
        self.names = tuple(names)
        self.replaces = tuple(replaces)
        self.stage = stage
        self.tmp: Path | None = None

    def __enter__(self) -> "OutputSet":
        check_output_dir(self.final, self.names + self.replaces, self.stage)
        self.final.parent.mkdir(parents=True, exist_ok=True)
        recover(self.final)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.final.name}.tmp-{os.getpid()}-",
                                         dir=self.final.parent))
        return self

    def path(self, name: str) -> Path:
        """Where to write the file ``name`` of the set."""
        if name not in self.names:
            raise ValueError(f"{name!r} is not one of the files of {self.stage}: {self.names}")
        return self.tmp / name

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return False
        try:
            self._commit()
        except BaseException:
            shutil.rmtree(self.tmp, ignore_errors=True)
            raise
        return False

    def _commit(self) -> None:
        missing = [n for n in self.names if not (self.tmp / n).is_file()]
        if missing:
            raise RuntimeError(f"{self.stage}: {missing[0]} was not written")
        manifest = {"stage": self.stage,
                    "files": {n: sha256(self.tmp / n) for n in sorted(self.names)}}
        (self.tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n",
                                         encoding="utf-8")
        os.chmod(self.tmp, 0o777 & ~_umask())       # mkdtemp makes 0700
        old = None
        try:
            if self.final.exists():
                old = Path(tempfile.mkdtemp(prefix=f".{self.final.name}.old-{os.getpid()}-",
                                            dir=self.final.parent))
                os.rmdir(old)
                os.rename(self.final, old)
            os.rename(self.tmp, self.final)
        except BaseException:
            # interrupted between the two renames: put the previous set back
            if old is not None and old.exists() and not self.final.exists():
                os.rename(old, self.final)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        log.info("%s: committed %d files to %s", self.stage, len(self.names), self.final)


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
        The directory or a needed file is missing, or a file does not match the
        set's manifest (changed, truncated or deleted since ``stage`` wrote it).
        A set without a manifest (written before manifests existed) is accepted
        and its files are validated by their readers.
    """
    directory = Path(directory)
    recover(directory)
    hint = f"run `{stage} {study_path}`" if study_path else f"rerun `{stage}`"
    for name in needed:
        if not (directory / name).is_file():
            raise DataError(f"{directory / name}: missing; {hint} first")
    mpath = directory / MANIFEST
    if not mpath.exists():
        log.warning("%s: no %s (a set written before manifests); its files are only "
                    "validated by content", directory, MANIFEST)
        return directory
    from .reader import ConfigError, read_json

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
