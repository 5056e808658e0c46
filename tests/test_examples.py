"""The scripts of examples/ run (``--quick``), write their figure and print what they promise.

Each script runs in a fresh interpreter, as a user runs it; its printed numbers are
checked against an independent computation from the files it writes (the input it
designed, the samples it used, the C3D file it recorded).
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from oed.app.config import load_study
from oed.experiment.maps import ExperimentMaps
from oed.experiment.signals import prbs
from oed.model.closed_loop import build_model

# end-to-end runs of whole commands: `make test-slow` (CI runs them)
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"
PNG = b"\x89PNG\r\n\x1a\n"
NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"


def run_example(name: str, out: Path) -> str:
    """Run examples/NAME --quick --out OUT; its stdout (the test fails on a nonzero exit)."""
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(REPO),
           "OED_COMPILE": os.environ.get("OED_COMPILE", "0")}
    p = subprocess.run([sys.executable, str(EXAMPLES / name), "--quick", "--out", str(out)],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, f"{name} exited {p.returncode}:\n{p.stdout}\n{p.stderr[-3000:]}"
    return p.stdout


def figure_ok(path: Path) -> None:
    assert path.is_file(), f"{path} was not written"
    data = path.read_bytes()
    assert data[:8] == PNG and len(data) > 10_000, f"{path} is not a PNG figure"


def search(pattern: str, text: str) -> tuple:
    m = re.search(pattern, text, re.MULTILINE)
    assert m, f"no line matching {pattern!r} in:\n{text}"
    return m.groups()


def maps_of(study, N: int) -> ExperimentMaps:
    """The study's experiment maps for N samples (with the motor noise under
    ``information.noise: total``), built here, not through the examples."""
    return ExperimentMaps(build_model(study.model), N, study.T, sigma=study.Sigma,
                          scaling=study.scaling, motor=study.design_motor)


def read_input(path: Path, T: float) -> np.ndarray:
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    np.testing.assert_allclose(data[:, 0], T * np.arange(len(data)), atol=1e-12)
    return data[:, 1]


def test_design_trunk(tmp_path):
    out = run_example("design_trunk.py", tmp_path)
    figure_ok(tmp_path / "design_trunk.png")
    study = load_study(REPO / "studies" / "seated_trunk.yaml")
    N = int(search(r"N = (\d+) samples", out)[0])
    tr_opt, tr_prbs, ratio = map(float, search(
        rf"^trace F: u\* ({NUM}), PRBS ({NUM}), ratio ({NUM})$", out))
    u = read_input(tmp_path / "u_opt.csv", study.T)
    assert u.shape == (N,)
    assert np.max(np.abs(u)) <= study.design.input_limit * (1 + 1e-9)
    # trace F of the written u* and of the PRBS, recomputed at the nominal theta
    p = study.prbs
    at = maps_of(study, N).at(study.model.nominal)
    F_opt = np.trace(at.fim(u))
    F_prbs = np.trace(at.fim(prbs(N, p.amplitude, p.clock_period, p.register_bits, p.seed)))
    assert F_opt == pytest.approx(tr_opt, rel=1e-5)
    assert F_prbs == pytest.approx(tr_prbs, rel=1e-5)
    assert F_opt / F_prbs == pytest.approx(ratio, rel=1e-3)
    assert ratio > 1.0                       # the design beats the PRBS it started from
    vs_scaled = float(search(rf"u\* vs it: ({NUM})$", out)[0])
    assert vs_scaled > 1.0                   # and the PRBS at its largest feasible amplitude
    for name, limit in study.design.output_limits.items():
        peak = float(search(rf"^output {name}: peak ({NUM}) \(nonlinear\)", out)[0])
        assert 0.0 < peak <= limit * (1 + 1e-9)
    rows = re.findall(rf"^\s*(\w+)\s+({NUM})%\s+({NUM})%$", out, re.MULTILINE)
    assert [r[0] for r in rows] == study.model.names
    assert all(float(b) < float(a) for _, a, b in rows)   # u* lowers every predicted std


def test_robust_design(tmp_path):
    out = run_example("robust_design.py", tmp_path)
    figure_ok(tmp_path / "robust_design.png")
    study = load_study(REPO / "studies" / "priess2015.yaml")
    N = int(search(r"N = (\d+) samples", out)[0])
    K = int(search(r"\((\d+) samples; the design theta is sample 0\)", out)[0])
    rows = re.findall(rf"^\s*(\d+)\s+({NUM})\s+({NUM})\s+({NUM})\s+({NUM})\s+({NUM})\s+({NUM})$",
                      out, re.MULTILINE)
    assert [int(r[0]) for r in rows] == list(range(K)) and K >= 2
    table = np.array([[float(x) for x in r[1:]] for r in rows])
    thetas = np.loadtxt(tmp_path / "samples.csv", delimiter=",", skiprows=1, ndmin=2)
    assert thetas.shape == (K, len(study.model.names))
    np.testing.assert_array_equal(thetas[0], study.model.nominal)     # the design theta
    maps = maps_of(study, N)
    for col, name in ((1, "u_local.csv"), (2, "u_robust.csv")):
        u = read_input(tmp_path / name, study.T)
        assert np.max(np.abs(u)) <= study.design.input_limit * (1 + 1e-9)
        # trace F at every sample, recomputed from the written input and samples
        tr = [np.trace(maps.at(th).fim(u)) for th in thetas]
        np.testing.assert_allclose(tr, table[:, col], rtol=1e-3)
    # the robust design keeps every sample inside its limits (printed to 3 decimals)
    assert np.all(table[:, 5] <= 1.0005)
    robust_past = int(search(r"^robust: .*samples past a limit: (\d+) of", out)[0])
    assert robust_past == 0
    # the summary lines agree with the table
    mean_robust = float(search(rf"^robust: mean trace F ({NUM})", out)[0])
    assert mean_robust == pytest.approx(np.mean(table[:, 2]), rel=1e-3)


def test_fit_c3d(tmp_path):
    ezc3d = pytest.importorskip("ezc3d")
    out = run_example("fit_c3d.py", tmp_path)
    figure_ok(tmp_path / "fit_c3d.png")
    study = load_study(REPO / "studies" / "priess2015.yaml")
    frames, rate, r, N = search(rf"^recording: trial\.c3d, (\d+) frames at ({NUM}) Hz "
                                r"\((\d+) per sample\), N = (\d+) samples", out)
    frames, r, N = int(frames), int(r), int(N)
    assert r == round(float(rate) * study.T) and frames == N * r + 1
    # the C3D file, read here with ezc3d: the study's channel labels and units, N r + 1 frames
    c = ezc3d.c3d(str(tmp_path / "trial.c3d"))
    analog = c["parameters"]["ANALOG"]
    labels = [s.strip() for s in analog["LABELS"]["value"]]
    units = [s.strip() for s in analog["UNITS"]["value"]]
    ch = study.recordings.channels
    for s in ("u", "a1", "a2"):
        assert ch[s].label in labels and units[labels.index(ch[s].label)] == ch[s].unit
    assert np.asarray(c["data"]["analogs"]).shape[-1] == frames
    seat = np.asarray(c["data"]["analogs"])[0, labels.index(ch["a1"].label)]
    assert 0.5 < np.max(np.abs(seat)) < np.degrees(study.model.stops["a1"])   # deg, moving
    # estimate vs truth with the std of the estimator's model (the pem estimator's bound
    # includes the motor noise; an output-error estimator adds the sandwich std)
    sandwich = study.estimator != "pem"
    cols = 5 if sandwich else 4
    rows = re.findall(rf"^\s*(\w+)" + rf"\s+({NUM})" * cols + "$", out, re.MULTILINE)
    assert [row[0] for row in rows] == study.model.names
    vals = np.array([[float(x) for x in row[1:]] for row in rows])
    if sandwich:
        truth, est, crb, sw, z = vals.T
    else:
        truth, est, crb, z = vals.T
        sw = crb
        assert "sandwich" not in out
    np.testing.assert_allclose(truth, study.theta_true, rtol=1e-4)     # printed to 5 digits
    assert np.all(np.isfinite(est)) and np.all(crb > 0) and np.all(sw > 0)
    lo, hi = study.model.lower, study.model.upper
    assert np.all((est >= lo) & (est <= hi))
    np.testing.assert_allclose(z, (est - truth) / sw, rtol=0.05, atol=0.02)
    assert np.all(np.abs(z) < 5.0)           # the fit is near the truth, in its own std
