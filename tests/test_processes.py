"""Processes and output sets under kills, locks and OS errors, end to end.

* A SIGKILL of a stage at a random moment -- the design while it draws its figures,
  the design during its forked multistart, the trials with spawned workers, a command
  run as a script that imports the package (as the ``oed`` console script does) --
  leaves nothing of its process group alive 2 s later, and the caller's
  ``communicate()`` returns.
* A second run on the same output set is refused, naming the pid of the first; the
  lock of a killed run is gone with it.
* A set whose ``manifest.json`` was deleted is refused; a set from before manifests is
  accepted with a warning.
* An immutable or unwritable output location is refused before the work; an OS error
  at the commit is one line and keeps the previous set.
* The design's iteration log holds no ``nan`` for a prediction it does not make.

The waits are generous but bounded and poll, so that a busy machine (the suite runs
on pytest-xdist) slows the tests down rather than failing them.
"""
from __future__ import annotations

import logging
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from oed.app.cli import main
from oed.experiment.signals import prbs
from oed.files.formats import DataError, write_input_csv
from oed.files.outputs import MANIFEST, OutputSet, lock_path, state_path, verify_set
from oed.parallel import WorkerError, fork_map, run_pool

# end-to-end runs of whole commands: `make test-slow` (CI runs them)
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
SMALL = REPO / "tests" / "data" / "small.yaml"
PYTHON = sys.executable
#: how long a killed command's process group may outlive it (s)
SURVIVAL = 2.0
#: the generous bound on reaching a phase of a run on a busy machine (s)
PHASE_TIMEOUT = 180.0

needs_proc = pytest.mark.skipif(not Path("/proc/self/stat").exists(),
                                reason="needs /proc (Linux)")


# ------------------------------------------------------------------ helpers
def _stat(pid) -> list | None:
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text.rsplit(")", 1)[1].split()      # state, ppid, pgrp, ...


def group(pgid: int) -> list[int]:
    """The live (not zombie) processes of the process group ``pgid``."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            f = _stat(d.name)
            if f is not None and int(f[2]) == pgid and f[0] != "Z":
                out.append(int(d.name))
    return out


def children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            f = _stat(d.name)
            if f is not None and int(f[1]) == pid and f[0] != "Z":
                out.append(int(d.name))
    return out


def poll(predicate, timeout: float, step: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(step)
    return predicate()


def start(argv, cwd=REPO, **kw) -> subprocess.Popen:
    """A command in a new session (its own process group), its pipes to us."""
    env = dict(os.environ, OED_WORKERS="2", PYTHONPATH=str(REPO))
    return subprocess.Popen([PYTHON, *map(str, argv)], cwd=cwd, env=env, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)


def kill_and_check(p: subprocess.Popen, what: str, delay: float) -> None:
    """SIGKILL the command; its caller's communicate() returns and its group is empty
    within SURVIVAL s."""
    time.sleep(delay)
    before = group(p.pid)
    os.kill(p.pid, signal.SIGKILL)
    t0 = time.monotonic()
    try:
        gone = poll(lambda: not group(p.pid), SURVIVAL)
        left = group(p.pid)
        waited = time.monotonic() - t0
        p.communicate(timeout=30)     # would hang while a survivor holds the pipes
    finally:
        for pid in group(p.pid):
            os.kill(pid, signal.SIGKILL)
        if p.poll() is None:
            p.kill()
    assert p.returncode == -signal.SIGKILL
    assert gone, (f"{what}: {left} of the process group {before} still alive {waited:.1f} s "
                  f"after SIGKILL (killed {delay:.2f} s into the phase)")


def small_variant(tmp_path: Path, change=lambda s: s, name="variant.yaml") -> Path:
    src = SMALL.read_text().replace("../../models", str(REPO / "models"))
    p = tmp_path / name
    p.write_text(change(src))
    return p


def legacy_design(root: Path) -> Path:
    """results/small/design with the inputs the trials read and no manifest."""
    d = root / "small" / "design"
    for name in ("input.csv", "prts.csv", "multisine.csv"):
        write_input_csv(d / name, prbs(60, 6.0, 3, 5, 7), 0.1)
    return d


def manifest_design(root: Path) -> Path:
    """results/small/design as this version writes it (manifest, state file)."""
    d = root / "small" / "design"
    names = ("input.csv", "prts.csv", "multisine.csv")
    with OutputSet(d, names, "oed design") as s:
        for n in names:
            write_input_csv(s.path(n), prbs(60, 6.0, 3, 5, 7), 0.1)
    return d


def cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def one_error_line(capsys, argv, *needles) -> str:
    rc, _, err = cli(capsys, *argv)
    assert rc == 2, err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.startswith("oed: error:")]
    assert len(lines) == 1, err
    for n in needles:
        assert str(n) in lines[0], f"{n!r} not in {lines[0]!r}"
    return lines[0]


def chattr(flag: str, path: Path) -> bool:
    """chattr +i / -i; False where it is not available (no tool, not root, the file system)."""
    if shutil.which("chattr") is None:
        return False
    return subprocess.run(["chattr", flag, str(path)], capture_output=True).returncode == 0


# ------------------------------------------------------------------ 1. kills
@needs_proc
def test_sigkill_of_design_while_it_draws_its_figures(tmp_path):
    """Killed while its output set is being written (the figures): no process survives."""
    p = start(["-m", "oed", "design", SMALL, "--results", tmp_path, "--no-qcqp"])
    parent = tmp_path / "small"
    writing = lambda: parent.is_dir() and any(q.name.startswith(".design.tmp-")   # noqa: E731
                                               for q in parent.iterdir())
    assert poll(writing, PHASE_TIMEOUT, 0.005) or p.poll() is not None, "no output set opened"
    kill_and_check(p, "oed design (figures)", random.uniform(0.0, 0.5))
    assert not (parent / "design").exists()


@needs_proc
def test_sigkill_of_design_during_its_multistart(tmp_path):
    """The multistart's forked workers end with the design."""
    v = small_variant(tmp_path, lambda s: s.replace("qcqp_baseline: true",
                                                    "qcqp_baseline: false\n  multistart: 2"))
    p = start(["-m", "oed", "design", v, "--results", tmp_path / "r"])
    assert poll(lambda: len(children(p.pid)) >= 2, PHASE_TIMEOUT, 0.005), \
        f"the multistart did not fork (rc {p.poll()})"
    kill_and_check(p, "oed design (multistart)", random.uniform(0.0, 0.8))


@needs_proc
def test_sigkill_right_after_spawning_workers_from_a_script(tmp_path):
    """Run as a script that imports the package (as the ``oed`` console script does),
    the spawned workers do not re-import that script before they are bound: killed
    while they start, none of them outlives the parent."""
    script = tmp_path / "run.py"
    script.write_text("import time\nimport oed.app.cli  # noqa: F401  (as the console script)\n"
                      "from oed.parallel import run_pool\n\n\nclass Bar:\n"
                      "    def update(self):\n        pass\n\n\n"
                      "run_pool(time.sleep, [(60,), (60,)], 2, None, (), Bar())\n")
    p = start([script], cwd=tmp_path)
    assert poll(lambda: len(children(p.pid)) >= 2, PHASE_TIMEOUT, 0.002), \
        f"no workers (rc {p.poll()}): {p.stderr.read().decode() if p.poll() else ''}"
    kill_and_check(p, "a script's spawned workers", random.uniform(0.0, 0.2))


def test_a_dead_worker_is_an_error_and_no_worker_outlives_the_call():
    with pytest.raises(WorkerError, match="exit code -9"):
        fork_map(lambda i: os.kill(os.getpid(), signal.SIGKILL) if i == 1 else i, 3, 2)
    with pytest.raises(ZeroDivisionError):
        fork_map(lambda i: 1 / (i - 2), 4, 2)
    pids = fork_map(lambda i: (i * i, os.getpid()), 5, 2)
    assert [r[0] for r in pids] == [0, 1, 4, 9, 16]
    workers = {r[1] for r in pids} - {os.getpid()}
    assert workers and not [w for w in workers if (_stat(w) or ["Z"])[0] != "Z"]


class _Bar:
    def update(self):
        pass


def test_spawned_workers_run_in_order_and_raise_here():
    assert run_pool(np.sqrt, [(4.0,), (9.0,), (16.0,)], 2, None, (), _Bar()) == [2, 3, 4]
    with pytest.raises(ValueError, match="math domain"):
        import math

        run_pool(math.sqrt, [(1.0,), (-1.0,)], 2, None, (), _Bar())


# ------------------------------------------------------------------ 2. one run per set
def test_a_second_run_on_the_same_set_is_refused_naming_the_first(tmp_path):
    """Two real processes: one holds the set's lock, the other's `oed design` is refused
    before its work; a killed holder leaves no stale lock."""
    out = tmp_path / "r" / "small" / "design"
    holder = start(["-c", "import sys; from oed.files.outputs import OutputSet\n"
                          f"s = OutputSet({str(out)!r}, ('input.csv',), 'oed design').reserve()\n"
                          "print('locked', flush=True); sys.stdin.read()"],
                   stdin=subprocess.PIPE)
    try:
        assert holder.stdout.readline().decode().strip() == "locked"
        r = subprocess.run([PYTHON, "-m", "oed", "design", str(SMALL), "--results",
                            str(tmp_path / "r"), "--no-qcqp"], capture_output=True, text=True,
                           cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), timeout=300)
        assert r.returncode == 2, r.stderr
        lines = [ln for ln in r.stderr.splitlines() if ln.startswith("oed: error:")]
        assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
        assert f"pid {holder.pid}" in lines[0] and str(out) in lines[0], lines[0]
        assert not out.exists()
    finally:
        holder.kill()
        holder.communicate(timeout=30)
    # the kernel dropped the killed holder's lock: this process takes it
    with OutputSet(out, ("input.csv",), "oed design") as s:
        s.path("input.csv").write_text("t,u\n")
    assert (out / "input.csv").is_file() and not lock_path(out).exists()


def test_the_lock_is_held_from_the_check_to_the_commit(tmp_path):
    out = tmp_path / "design"
    first = OutputSet(out, ("a.txt",), "oed test").reserve()
    probe = [PYTHON, "-c", "from oed.files.outputs import OutputSet\n"
             f"OutputSet({str(out)!r}, ('a.txt',), 'oed test').reserve()"]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    r = subprocess.run(probe, capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode != 0 and f"pid {os.getpid()}" in r.stderr, r.stderr
    with first as s:
        s.path("a.txt").write_text("1")
    r = subprocess.run(probe, capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == [".design.state.json", "design"]


# ------------------------------------------------------------------ 3. the manifest check stays on
def test_deleting_the_manifest_does_not_switch_off_the_check(capsys, tmp_path):
    root = tmp_path / "res"
    d = manifest_design(root)
    assert state_path(d).is_file()
    (d / MANIFEST).unlink()
    write_input_csv(d / "input.csv", 0.5 * prbs(60, 6.0, 3, 5, 7), 0.1)
    one_error_line(capsys, ["trials", SMALL, "--results", root, "--workers", "1"],
                   str(d / MANIFEST), "missing", "oed design")
    assert not (root / "small" / "trials").exists()
    with pytest.raises(DataError, match="written with a manifest"):
        verify_set(d, ("input.csv",), "oed design")


def test_a_set_from_before_manifests_is_accepted_with_a_warning(tmp_path, caplog):
    d = legacy_design(tmp_path)
    with caplog.at_level(logging.WARNING):
        verify_set(d, ("input.csv",), "oed design")
    assert "before manifests" in caplog.text


# ------------------------------------------------------------------ 4. OS errors: before and at the commit
@pytest.mark.parametrize("where", ["set", "parent"])
def test_an_immutable_location_is_refused_before_the_work(capsys, tmp_path, where):
    out = tmp_path / "keep" / "design"
    out.mkdir(parents=True)
    for n in ("input.csv", MANIFEST):
        (out / n).write_text("old")
    target = out if where == "set" else out.parent
    if not chattr("+i", target):
        pytest.skip("chattr +i is not available here")
    try:
        t0 = time.perf_counter()
        one_error_line(capsys, ["design", SMALL, "--out", out, "--no-qcqp", "--results",
                                tmp_path / "r"], str(target), "immutable" if where == "set"
                       else "not writable")
        assert time.perf_counter() - t0 < 10, "checked after the computation?"
    finally:
        chattr("-i", target)
    assert (out / "input.csv").read_text() == "old"
    assert sorted(p.name for p in out.parent.iterdir()) == ["design"]


def test_an_unwritable_set_is_refused_before_the_work(capsys, tmp_path, monkeypatch):
    """A read-only set directory (its files could not be removed), emulated for root."""
    import oed.files.outputs as outputs

    out = tmp_path / "design"
    out.mkdir()
    (out / "input.csv").write_text("old")
    real = os.access
    monkeypatch.setattr(outputs.os, "access",
                        lambda p, mode: False if Path(p) == out else real(p, mode))
    one_error_line(capsys, ["design", SMALL, "--out", out, "--no-qcqp", "--results",
                            tmp_path / "r"], str(out), "not writable")
    assert (out / "input.csv").read_text() == "old"


@pytest.mark.parametrize("failing", [1, 2], ids=["final_to_old", "tmp_to_final"])
def test_an_os_error_at_the_commit_is_one_line_and_keeps_the_old_set(tmp_path, monkeypatch,
                                                                     failing):
    import oed.files.outputs as outputs

    out = tmp_path / "design"
    with OutputSet(out, ("a.txt",), "oed test") as s:
        s.path("a.txt").write_text("previous")
    real, calls = os.rename, []

    def rename(a, b):
        calls.append((a, b))
        if len(calls) == failing:
            raise PermissionError(1, "Operation not permitted", str(a))
        return real(a, b)

    monkeypatch.setattr(outputs.os, "rename", rename)
    with pytest.raises(DataError) as e:
        with OutputSet(out, ("a.txt",), "oed test") as s:
            s.path("a.txt").write_text("new")
    msg = str(e.value)
    assert "\n" not in msg and str(out) in msg and "Operation not permitted" in msg
    assert "previous set is unchanged" in msg
    monkeypatch.undo()
    assert (out / "a.txt").read_text() == "previous"
    verify_set(out, ("a.txt",), "oed test")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".design.state.json", "design"]


def test_an_os_error_replacing_an_output_file_is_one_line(capsys, tmp_path, monkeypatch):
    import oed.files.atomic as atomic

    out = tmp_path / "m.json"
    out.write_text("old")

    def replace(a, b):
        raise PermissionError(1, "Operation not permitted", str(b))

    monkeypatch.setattr(atomic.os, "replace", replace)
    one_error_line(capsys, ["model", REPO / "models" / "seated_balance.yaml", "--out", out],
                   str(out), "Operation not permitted")
    monkeypatch.undo()
    assert out.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["m.json"]


# ------------------------------------------------------------------ 5. honest logs
def test_the_iteration_log_has_no_nan_for_a_prediction_not_made(caplog):
    from oed.app.config import load_study
    from oed.design import SCPOptions, build_problem, successive_qp
    from oed.experiment.setup import Experiment

    study = load_study(SMALL)
    exp = Experiment.from_study(study)
    problem = build_problem(exp.maps.at(study.model.nominal), study.design, exp.baseline())
    for rule in ("relative_change", "optimality"):
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="oed.design.scp"):
            successive_qp(problem, SCPOptions(stop_rule=rule, max_iterations=3))
        lines = [r.getMessage() for r in caplog.records if "rel. change" in r.getMessage()]
        assert lines, "no iteration lines logged"
        assert not any("nan" in ln.lower() for ln in lines), lines[0]
        assert all(("predicted" in ln) == (rule == "optimality") for ln in lines), lines[0]
