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
it) is a :class:`~oed.files.formats.DataError` naming the file and the stage to rerun.

:func:`check_output_dir` and :func:`check_output_file` run before the
computation, so that a read-only location or a file where a directory should
be (or the reverse) fails in a second rather than after the work.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from pathlib import Path

from oed import __version__
from oed.errors import ConfigError, DataError
from oed.files.atomic import recover, sha256, umask
from oed.reader import read_json

__all__ = ["MANIFEST", "OutputSet", "check_output_dir", "check_output_file", "recover",
           "verify_set", "sha256", "source_entry", "study_sources", "check_sources"]

log = logging.getLogger(__name__)

#: The manifest of an output set: {"stage": ..., "files": {name: sha256}}; written last.
MANIFEST = "manifest.json"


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
        manifest = {"stage": self.stage, "version": __version__, "sources": self.sources,
                    "files": {n: sha256(self.tmp / n) for n in sorted(self.names)}}
        (self.tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n",
                                         encoding="utf-8")
        os.chmod(self.tmp, 0o777 & ~umask())       # mkdtemp makes 0700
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
