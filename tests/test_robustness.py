"""Failure handling: each class of failure a careful user or a tester hits, end to end.

Every bad input ends with exit status 2 and one line naming the file and the
field (row, option); a signal ends the run with 130/143 and one line; a stage's
outputs are one unit (a manifest checked by the next stage, stale temporaries
cleaned); workers end with their parent; large N runs in bounded memory.
"""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from oed.experiment import maps as maps_mod
from oed.app.cli import main
from oed.app.config import load_model, load_study
from oed.files.formats import DataError, json_text, write_input_csv, write_json
from oed.model.closed_loop import UnstableModelError, build_model
from oed.files.outputs import MANIFEST, OutputSet, recover, verify_set
from oed.experiment.signals import prbs

# end-to-end runs of whole commands: `make test-slow` (CI runs them)
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "seated_balance.yaml"
SMALL = REPO / "tests" / "data" / "small.yaml"
PY = REPO / ".venv" / "bin" / "python"
PYTHON = str(PY) if PY.exists() else sys.executable
#: inside the box, closed loop unstable: weak gains and a long delay
UNSTABLE = {"K1": -60.0, "K2": -60.0, "tau": 0.2}


def run(capsys, *argv):
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:           # argparse: usage errors
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def user_error(capsys, argv, *needles, status=2) -> str:
    """Run argv in-process; assert exit 2 and one 'oed: error:' line naming every needle."""
    rc, out, err = run(capsys, *argv)
    assert rc == status, f"exit status {rc}, stderr:\n{err}"
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.startswith("oed: error:")]
    assert len(lines) == 1, err
    for n in needles:
        assert str(n) in lines[0], f"{n!r} not in {lines[0]!r}"
    return lines[0]


def small_variant(tmp_path: Path, text_change=None, name="variant.yaml") -> Path:
    src = SMALL.read_text().replace("../../models", str(REPO / "models"))
    if text_change:
        src = text_change(src)
    p = tmp_path / name
    p.write_text(src)
    return p


def theta_file(tmp_path: Path, **changes) -> Path:
    cfg = load_model(MODEL)
    th = dict(zip(cfg.names, cfg.nominal.tolist()))
    th.update(changes)
    p = tmp_path / "theta.json"
    p.write_text(json.dumps(th))
    return p


def legacy_design(root: Path, N=60, T=0.1) -> Path:
    """results/small/design with only the inputs the trials read (the baseline PRBS as u*
    and as the lab baselines), no manifest."""
    path = root / "small" / "design" / "input.csv"
    for name in ("input.csv", "prts.csv", "multisine.csv"):
        write_input_csv(path.parent / name, prbs(N, 6.0, 3, 5, 7), T)
    return path


# ------------------------------------------------------------------ 1. unstable closed loop
def test_unstable_theta_is_inside_the_box_and_unstable(model_cfg, model):
    th = model_cfg.nominal.copy()
    for k, v in UNSTABLE.items():
        th[model_cfg.names.index(k)] = v
    model_cfg.check_theta(th)
    assert not model.is_stable(th)
    with pytest.raises(UnstableModelError, match="unstable"):
        model.check_stable(th, "x.json")
    model.check_stable(model_cfg.nominal)      # the nominal loop passes


@pytest.mark.parametrize("cmd", ["model", "fim", "design"])
def test_unstable_theta_stops_model_fim_design(capsys, tmp_path, cmd):
    f = theta_file(tmp_path, **UNSTABLE)
    target = MODEL if cmd == "model" else SMALL
    extra = ["--out", tmp_path / "d", "--results", tmp_path / "r"] if cmd == "design" else []
    line = user_error(capsys, [cmd, target, "--theta", f, *extra], str(f), "unstable", "Re >= 0")
    assert "+1.144" in line           # the unstable real pole, named
    assert not (tmp_path / "d").exists() and not (tmp_path / "r").exists()


def test_unstable_nominal_is_named_nominal(capsys, tmp_path):
    """A model file whose nominal closed loop is unstable: `oed model` names 'nominal'."""
    text = MODEL.read_text()
    bad = tmp_path / "weak.yaml"
    bad.write_text(text.replace("nominal: 0.08,", "nominal: 0.2,", 1)
                   .replace("nominal: -330.0,", "nominal: -60.0,", 1)
                   .replace("nominal: -430.0,", "nominal: -60.0,", 1))
    assert load_model(bad).nominal[-2] == 0.2
    user_error(capsys, ["model", bad], "nominal", str(bad), "unstable")


def test_unstable_start_stops_fit_and_trials(capsys, tmp_path):
    f = theta_file(tmp_path, **UNSTABLE)
    lab = tmp_path / "lab.csv"
    from oed.app.stages import trials_frame

    study = load_study(SMALL)
    u = prbs(60, 6.0, 3, 5, 7)
    trials_frame([u], [np.zeros((60, 2))], 0.1, study.model).to_csv(lab, index=False)
    user_error(capsys, ["fit", SMALL, "--data", lab, "--theta", f, "--results", tmp_path / "r"],
               str(f), "unstable")
    assert not (tmp_path / "r").exists()
    # trials start their fits at prelim/theta_hat.json: an unstable one is named
    root = tmp_path / "res"
    legacy_design(root)
    hat = root / "small" / "prelim" / "theta_hat.json"
    hat.parent.mkdir(parents=True)
    hat.write_text(f.read_text())
    user_error(capsys, ["trials", SMALL, "--results", root, "--workers", "1"], str(hat),
               "unstable")
    assert not (root / "small" / "trials").exists()


def test_unstable_nominal_stops_prelim(capsys, tmp_path):
    text = MODEL.read_text()
    bad = tmp_path / "weak.yaml"
    bad.write_text(text.replace("nominal: 0.08,", "nominal: 0.2,", 1)
                   .replace("nominal: -330.0,", "nominal: -60.0,", 1)
                   .replace("nominal: -430.0,", "nominal: -60.0,", 1))
    v = small_variant(tmp_path, lambda s: s.replace(str(REPO / "models" / "seated_balance.yaml"),
                                                    str(bad)))
    user_error(capsys, ["prelim", v, "--results", tmp_path / "r", "--workers", "1"],
               "nominal", str(bad), "unstable")
    assert not (tmp_path / "r").exists()


def test_estimator_never_reports_an_unstable_estimate_as_converged(model_cfg):
    from oed.identification.estimator import Estimator
    from oed.experiment.maps import ExperimentMaps

    model = build_model(model_cfg)
    maps = ExperimentMaps(model, 60, 0.1, sigma=0.003)
    est = Estimator(maps)
    th = model_cfg.nominal.copy()
    for k, v in UNSTABLE.items():
        th[model_cfg.names.index(k)] = v
    u = prbs(60, 6.0, 3, 5, 7)
    y = maps.at(th, derivatives=False).outputs(u)[:, list(maps.groups["measured"])]
    # noise-free data of the unstable loop: the fit reproduces it exactly
    fit = est.fit(u, y, theta0=th, multistarts=1)
    assert not model.is_stable(fit.theta)
    assert not fit.converged and "unstable" in fit.message


# ------------------------------------------------------------------ 2. output sets
def test_output_set_commits_as_a_unit_and_keeps_the_old_set_on_failure(tmp_path):
    out = tmp_path / "design"
    with OutputSet(out, ("a.txt", "b.txt"), "oed test") as s:
        s.path("a.txt").write_text("1")
        s.path("b.txt").write_text("1")
    assert sorted(p.name for p in out.iterdir()) == ["a.txt", "b.txt", MANIFEST]
    with pytest.raises(RuntimeError, match="boom"):
        with OutputSet(out, ("a.txt", "b.txt"), "oed test") as s:
            s.path("a.txt").write_text("2")
            raise RuntimeError("boom")
    assert (out / "a.txt").read_text() == "1"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".design.state.json", "design"], \
        "temporary left behind"
    verify_set(out, ("a.txt",), "oed test")
    (out / "a.txt").write_text("2")                  # a mixed set
    with pytest.raises(DataError, match=r"a\.txt: does not match manifest\.json"):
        verify_set(out, ("a.txt",), "oed test")


def test_signal_between_the_two_renames_keeps_the_previous_set(tmp_path, monkeypatch):
    import oed.files.outputs as outputs

    out = tmp_path / "design"
    with OutputSet(out, ("a.txt",), "oed test") as s:
        s.path("a.txt").write_text("previous")
    calls = []
    real = os.rename

    def rename(a, b):
        calls.append((a, b))
        if len(calls) == 2:               # final -> old done, tmp -> final not yet
            raise KeyboardInterrupt
        return real(a, b)

    monkeypatch.setattr(outputs.os, "rename", rename)
    with pytest.raises(KeyboardInterrupt):
        with OutputSet(out, ("a.txt",), "oed test") as s:
            s.path("a.txt").write_text("new")
    assert len(calls) == 3, "the previous set was not put back"
    assert (out / "a.txt").read_text() == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".design.state.json", "design"]
    verify_set(out, ("a.txt",), "oed test")


def test_stale_temporaries_of_a_killed_run_are_cleaned(tmp_path):
    """A SIGKILLed run leaves .NAME.tmp-PID-*; one killed between the two renames leaves
    the previous set parked as .NAME.old-PID-*: the next run cleans / restores them."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    out = tmp_path / "design"
    tmp = tmp_path / f".design.tmp-{dead.pid}-abc123"
    tmp.mkdir()
    (tmp / "input.csv").write_text("half")
    old = tmp_path / f".design.old-{dead.pid}-xyz789"
    old.mkdir()
    (old / "input.csv").write_text("previous")
    f = tmp_path / f".fim.json.tmp-{dead.pid}-q1w2e3.json"
    f.write_text("{")
    recover(out)
    recover(tmp_path / "fim.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["design"]
    assert (out / "input.csv").read_text() == "previous"


def test_kill_after_input_csv_cannot_feed_trials_a_mixed_set(capsys, tmp_path):
    """A new input.csv beside an old set: trials refuses it."""
    root = tmp_path / "res"
    d = root / "small" / "design"
    names = ("input.csv", "prts.csv", "multisine.csv")   # what the small study's trials read
    with OutputSet(d, names, "oed design") as s:
        for n in names:
            write_input_csv(s.path(n), prbs(60, 6.0, 3, 5, 7), 0.1)
    write_input_csv(d / "input.csv", 0.5 * prbs(60, 6.0, 3, 5, 7), 0.1)
    user_error(capsys, ["trials", SMALL, "--results", root, "--workers", "1"],
               str(d / "input.csv"), "manifest", "oed design")
    assert not (root / "small" / "trials").exists()


@pytest.mark.parametrize("content,needle", [
    ("", "cannot read CSV"),
    ("input,set,trial,K1,K2,K3,K4,J1,J2,l1,l12,l2,tau,T_w,cost,converged\n", "no data rows"),
    ("input,set,trial,cost,converged\nprbs,paper,0,1,True\n", "missing column"),
], ids=["empty", "header_only", "missing_columns"])
def test_table_on_corrupt_estimates_exits_2(capsys, tmp_path, content, needle):
    root = tmp_path / "res"
    legacy_design(root)
    est = root / "small" / "trials" / "estimates.csv"
    est.parent.mkdir(parents=True)
    est.write_text(content)
    user_error(capsys, ["table", SMALL, "--results", root], str(est), needle)
    assert not (root / "small" / "table").exists()


@pytest.mark.parametrize("case", ["file_as_dir", "dir_as_file", "parent_is_file",
                                  "foreign_files", "read_only"])
def test_output_paths_checked_before_the_computation(capsys, tmp_path, case):
    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    if case == "file_as_dir":
        argv, needle = ["design", SMALL, "--out", blocker, "--no-qcqp"], "is a file"
    elif case == "dir_as_file":
        (tmp_path / "adir").mkdir()
        argv, needle = ["fim", SMALL, "--out", tmp_path / "adir"], "is a directory"
    elif case == "parent_is_file":
        argv, needle = ["model", MODEL, "--out", blocker / "m.json"], "is a file"
    elif case == "foreign_files":
        (tmp_path / "mine").mkdir()
        (tmp_path / "mine" / "notes.txt").write_text("keep me")
        argv, needle = ["design", SMALL, "--out", tmp_path / "mine", "--no-qcqp"], "notes.txt"
    else:
        argv, needle = ["model", MODEL, "--out", "/proc/oed-test/m.json"], "not writable"
    t0 = time.perf_counter()
    user_error(capsys, argv, needle)
    assert time.perf_counter() - t0 < 5, "checked after the computation?"
    assert blocker.read_text() == "x"
    if case == "foreign_files":
        assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


# ------------------------------------------------------------------ 3. workers and signals
def _children(pid: int) -> list:
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if int(fields[1]) == pid and fields[0] != "Z":
                kids.append(int(d.name))
    return kids


def _group(pgid: int) -> list:
    """The live (not zombie) processes of the process group ``pgid``."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[2]) == pgid and fields[0] != "Z":
                out.append(int(d.name))
    return out


def _ignores(pid: int, sig) -> bool:
    """Whether process ``pid`` ignores ``sig`` (its SigIgn mask in /proc)."""
    for line in (Path("/proc") / str(pid) / "status").read_text().splitlines():
        if line.startswith("SigIgn:"):
            return bool(int(line.split()[1], 16) >> (int(sig) - 1) & 1)
    return False


def _poll(predicate, timeout: float, step: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(step)
    return predicate()


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux)")
@pytest.mark.parametrize("sig,status", [(signal.SIGKILL, -9), (signal.SIGTERM, 143),
                                        (signal.SIGINT, 130)], ids=["KILL", "TERM", "INT"])
def test_trials_workers_end_with_their_parent(tmp_path, sig, status):
    """A signal at a random moment of the workers' life (from their start on): nothing
    of the command's process group is alive 2 s after the command ended, and the
    caller's communicate() returns.  The other waits are generous but bounded (a busy
    machine slows the run, it does not fail it): 3 min to start the pool, 2 min for the
    command to end."""
    root = tmp_path / "res"
    legacy_design(root)
    # the command as a shell starts it: SIGINT at its default, whatever disposition this
    # test process inherited (an ignored SIGINT is inherited through exec, and Python then
    # leaves Ctrl-C ignored, as it should for a job started with SIGINT ignored)
    p = subprocess.Popen([PYTHON, "-m", "oed", "trials", str(SMALL), "--results", str(root),
                          "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         cwd=REPO, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    delay = random.uniform(0.0, 1.5)
    try:
        # 2 workers + the resource tracker
        assert _poll(lambda: len(_children(p.pid)) >= 3 or p.poll() is not None, 180, 0.005)
        time.sleep(delay)
        kids = _children(p.pid)
        assert len(kids) >= 2, f"the pool did not start (rc {p.poll()})"
        if sig == signal.SIGINT:
            assert not _ignores(p.pid, sig), "the command ignores SIGINT"
        os.kill(p.pid, sig)
        p.wait(timeout=120)              # the command itself (TERM, INT: after its cleanup)
        ended = time.monotonic()
        gone = _poll(lambda: not _group(p.pid), 2.0)
        left, waited = _group(p.pid), time.monotonic() - ended
        out, err = p.communicate(timeout=60)       # would hang if workers held the pipe
    finally:
        for pid in _group(p.pid):
            os.kill(pid, signal.SIGKILL)
        if p.poll() is None:
            p.kill()
    assert p.returncode == status
    assert gone, (f"{left} of the process group still alive {waited:.1f} s after the command "
                  f"ended (signal {delay:.2f} s after the pool started)")
    text = err.decode()
    assert "Traceback" not in text
    if sig != signal.SIGKILL:
        lines = [ln for ln in text.splitlines() if "oed: " in ln and "SIG" in ln]
        assert len(lines) == 1 and signal.Signals(sig).name in lines[0], text
    assert not (root / "small" / "trials").exists()
    hidden = [q.name for q in (root / "small").iterdir() if q.name.startswith(".")]
    # a SIGKILL cannot remove the run's lock file (the kernel has released the lock)
    assert hidden in ([], [".trials.lock"] if sig == signal.SIGKILL else []), hidden


@pytest.mark.parametrize("env,flag", [("0", None), ("-1", None), ("abc", None), ("1.5", None),
                                      (None, "0"), (None, "-3"), (None, "x")])
def test_bad_worker_counts_exit_2(capsys, monkeypatch, tmp_path, env, flag):
    if env is None:
        monkeypatch.delenv("OED_WORKERS", raising=False)
    else:
        monkeypatch.setenv("OED_WORKERS", env)
    argv = ["prelim", SMALL, "--results", tmp_path]
    if flag is not None:
        argv += ["--workers", flag]
    line = user_error(capsys, argv, "OED_WORKERS" if env else "--workers",
                      repr(env if env else flag), "integer >= 1")
    assert not any(tmp_path.iterdir()), line


# ------------------------------------------------------------------ 4. large N
def test_fft_products_equal_the_dense_toeplitz(monkeypatch):
    rng = np.random.default_rng(3)
    N = 700
    u, h = rng.standard_normal(N), rng.standard_normal((N, 5))
    dense = maps_mod._lower_toeplitz(u) @ h
    monkeypatch.setattr(maps_mod, "DENSE_MAX_N", 100)
    fft = maps_mod._causal_convolve(u, h)
    np.testing.assert_allclose(fft, dense, rtol=0, atol=1e-11 * np.abs(dense).max())


def test_fim_and_outputs_through_fft_match_dense(monkeypatch, model_cfg, model):
    from oed.experiment.maps import ExperimentMaps

    maps = ExperimentMaps(model, 200, 0.1, sigma=0.003)
    at = maps.at(model_cfg.nominal, initial_state=False)
    u = prbs(200, 6.0, 5, 6, 1)
    F, y = at.fim(u), at.outputs(u)
    monkeypatch.setattr(maps_mod, "DENSE_MAX_N", 10)
    np.testing.assert_allclose(at.fim(u), F, rtol=1e-10)
    np.testing.assert_allclose(at.outputs(u), y, rtol=0, atol=1e-12 * np.abs(y).max())


def test_design_refuses_n_beyond_what_it_runs(capsys, tmp_path):
    v = small_variant(tmp_path, lambda s: s.replace("N: 60", "N: 5000"))
    user_error(capsys, ["design", v, "--results", tmp_path / "r"], str(v), "experiment.N",
               "2400", "dense")


# ------------------------------------------------------------------ 5. error paths
def test_duplicate_yaml_key_is_an_error(capsys, tmp_path):
    v = small_variant(tmp_path, lambda s: s.replace("N: 60,", "N: 60, N: 6000,"))
    user_error(capsys, ["fim", v], str(v), "'N'", "duplicate")


def test_duplicate_key_in_model_file(capsys, tmp_path):
    bad = tmp_path / "m.yaml"
    bad.write_text(MODEL.read_text().replace("name: seated_balance",
                                             "name: seated_balance\nname: other", 1))
    user_error(capsys, ["model", bad], str(bad), "'name'", "duplicate")


@pytest.mark.parametrize("kind", ["study", "model", "theta", "input"])
def test_non_utf8_files_exit_2(capsys, tmp_path, kind):
    latin = "# Gr\xfc\xdfe\n".encode("latin-1")
    if kind == "study":
        f = tmp_path / "s.yaml"
        f.write_bytes(latin + small_variant(tmp_path).read_bytes())
        argv = ["fim", f]
    elif kind == "model":
        f = tmp_path / "m.yaml"
        f.write_bytes(latin + MODEL.read_bytes())
        argv = ["model", f]
    elif kind == "theta":
        f = tmp_path / "t.json"
        f.write_bytes(b'{"K1": -330 \xff}')
        argv = ["model", MODEL, "--theta", f]
    else:
        f = tmp_path / "u.csv"
        f.write_bytes(b"t,u\n0,\xe96\n")
        argv = ["fim", SMALL, "--input", f]
    user_error(capsys, argv, str(f), "UTF-8")


def test_header_only_input_csv(capsys, tmp_path):
    f = tmp_path / "u.csv"
    f.write_text("t,u\n")
    user_error(capsys, ["fim", SMALL, "--input", f], str(f), "no data rows")


def test_header_only_trial_csv(capsys, tmp_path):
    f = tmp_path / "lab.csv"
    f.write_text("trial,t,u,a1,a2\n")
    user_error(capsys, ["fit", SMALL, "--data", f, "--results", tmp_path], str(f),
               "no data rows")


def test_extreme_numbers_that_overflow(capsys, tmp_path):
    f = tmp_path / "u.csv"
    write_input_csv(f, np.full(60, 1e300), 0.1)
    user_error(capsys, ["fim", SMALL, "--input", f, "--json"], str(f), "not finite")
    v = small_variant(tmp_path, lambda s: s.replace("sigma: 0.003", "sigma: 1.0e-300"))
    user_error(capsys, ["fim", v, "--out", tmp_path / "f.json"], "experiment.sigma",
               "not finite")
    assert not (tmp_path / "f.json").exists()


def test_json_never_gets_nan_or_infinity(tmp_path):
    with pytest.raises(DataError, match=r"field 'a\.b\[1\]'"):
        json_text({"a": {"b": [1.0, float("inf")]}}, "x.json")
    with pytest.raises(DataError, match="x.json"):
        write_json(tmp_path / "x.json", {"v": np.float64("nan")})
    assert not (tmp_path / "x.json").exists()
    bad = tmp_path / "t.json"
    bad.write_text('{"K1": NaN}')
    from oed.app.config import ConfigError, load_theta

    with pytest.raises(ConfigError, match="NaN is not a JSON number"):
        load_theta(str(bad), load_model(MODEL))


def test_infeasible_start_names_the_study_file_and_field(capsys, tmp_path):
    v = small_variant(tmp_path, lambda s: s.replace("a1: 0.26", "a1: 0.1"))
    user_error(capsys, ["design", v, "--theta", "nominal", "--no-qcqp", "--results",
                        tmp_path / "r"], str(v), "design.output_limits.a1")
    assert not (tmp_path / "r").exists()


def test_python_dash_m_oed_works_like_oed():
    r = subprocess.run([PYTHON, "-m", "oed", "model", str(MODEL), "--json"],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["model"] == "seated_balance"
    r = subprocess.run([PYTHON, "-m", "oed", "fim", str(SMALL / "missing.yaml")],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 2 and r.stderr.startswith("oed: error:"), r.stderr
    assert "Traceback" not in r.stderr


def test_argparse_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        main(["fim"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("oed: error:"), err


def _without_lab_baselines(text: str) -> str:
    """The small study without its lab baselines and robot rate (whose own checks, e.g. a
    multisine band that holds no DFT line when T is 1e-300, would fire first)."""
    a, b = text.index("lab_baselines:"), text.index("recordings:")
    return text[:a] + text[b:]


@pytest.mark.parametrize("old,new,needle", [
    ("T: 0.1", "T: 1.0e-300", "carries no information"),
    ("amplitude: 6.0", "amplitude: 1.0e-300", "carries no information"),
    ("sigma: 0.003", "sigma: 1.0e-300", "not finite"),
], ids=["T_tiny", "amplitude_tiny", "sigma_tiny"])
def test_design_extreme_numbers_exit_2(capsys, tmp_path, old, new, needle):
    v = small_variant(tmp_path, lambda s: _without_lab_baselines(s.replace(old, new)))
    user_error(capsys, ["design", v, "--theta", "nominal", "--no-qcqp", "--results",
                        tmp_path / "r"], str(v), new.split(":")[0], needle)
    assert not (tmp_path / "r").exists()


def test_yaml_numbers_as_people_write_them(tmp_path):
    """PyYAML (YAML 1.1) reads 1e-3 as a string; the study reader reads it as a number."""
    v = small_variant(tmp_path, lambda s: s.replace("stop_tolerance: 1.0e-3",
                                                    "stop_tolerance: 1e-3"))
    assert load_study(v).design.stop_tolerance == 1e-3
