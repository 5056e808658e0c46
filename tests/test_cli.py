"""The ``oed model`` and ``oed fim`` subcommands, called in-process through ``oed.app.cli.main``.

Every number the commands print is recomputed here from first principles
(eigenvalues of the printed A, the DC gain from A, B, C, D, the Fisher
information from the explicit sensitivity maps H_i and from finite differences
of an independent ZOH simulation) rather than trusted; bad user input must
end with exit status 2 and a one-line message naming the file and the field.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import cont2discrete

from oed.app.cli import main
from oed.app.config import load_model, load_study
from oed.experiment.maps import ExperimentMaps
from oed.model.closed_loop import build_model
from oed.experiment.signals import prbs

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "seated_balance.yaml"
SMALL = REPO / "tests" / "data" / "small.yaml"
OED = REPO / ".venv" / "bin" / "oed"
NAMES = ["K1", "K2", "K3", "K4", "J1", "J2", "l1", "l12", "l2", "tau", "T_w"]
OUTPUTS = ["a1", "a2", "delta", "u_h"]


# ------------------------------------------------------------------ helpers
def run(capsys, *argv):
    """main(argv) in-process: (exit status, stdout, stderr)."""
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def run_json(capsys, *argv) -> dict:
    rc, out, err = run(capsys, *argv)
    assert rc == 0, err
    return json.loads(out)


def error_line(err: str) -> str:
    """The single 'oed: error:' line of stderr (log lines may precede it); no traceback."""
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.startswith("oed: error:")]
    assert len(lines) == 1, f"expected exactly one error line on stderr, got:\n{err}"
    return lines[0]


def assert_user_error(capsys, argv, *needles):
    rc, out, err = run(capsys, *argv)
    assert rc == 2, f"exit status {rc}, stderr:\n{err}"
    line = error_line(err)
    for n in needles:
        assert str(n) in line, f"{n!r} not named in the error message: {line!r}"
    return line


def nominal_theta():
    return load_model(MODEL).nominal


def write_theta(path: Path, values: dict, nested: bool = False) -> Path:
    path.write_text(json.dumps({"theta": values} if nested else values))
    return path


def match_sets(a: np.ndarray, b: np.ndarray) -> float:
    """Largest relative distance from each a_i to its nearest b_j (one-to-one greedy)."""
    b = list(b)
    worst = 0.0
    for x in sorted(a, key=lambda z: (z.real, z.imag)):
        d = [abs(x - y) for y in b]
        j = int(np.argmin(d))
        worst = max(worst, d[j] / max(abs(x), 1e-300))
        b.pop(j)
    return worst


# ------------------------------------------------------------------ oed model
@pytest.fixture(scope="module")
def model_json():
    """`oed model --json` run once through the console script (subprocess)."""
    p = subprocess.run([str(OED), "model", str(MODEL), "--json"], capture_output=True,
                       text=True, cwd=REPO, timeout=120)
    assert p.returncode == 0, p.stderr
    return strict_json(p.stdout)


def test_cli_imports_neither_plotting_nor_scipy_statistics():
    """The commands start without matplotlib, scipy.signal, scipy.stats or scipy.optimize
    (together about 3 s of imports): the stages that need them import them."""
    code = ("import sys, oed.app.cli; heavy = ('matplotlib', 'scipy.signal', 'scipy.stats', "
            "'scipy.optimize'); print([m for m in heavy if m in sys.modules])")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[]", p.stdout


def test_console_script_model_json_layout(model_json):
    r = model_json
    for key in ("states", "outputs", "A", "B", "C", "D", "poles"):
        assert key in r, key
    assert r["outputs"] == OUTPUTS
    n = len(r["states"])
    assert n == 10 and all(isinstance(s, str) for s in r["states"])
    assert len(set(r["states"])) == n
    assert np.array(r["A"]).shape == (n, n)
    assert np.array(r["B"]).shape == (n, 1)
    assert np.array(r["C"]).shape == (4, n)
    assert np.array(r["D"]).shape == (4, 1)
    poles = np.array(r["poles"])
    assert poles.shape == (n, 2)            # [re, im] pairs
    assert list(r["parameters"]) == NAMES


def test_model_poles_are_eigenvalues_of_printed_A(model_json):
    A = np.array(model_json["A"], dtype=float)
    p = np.array(model_json["poles"], dtype=float)
    poles = p[:, 0] + 1j * p[:, 1]
    ev = np.linalg.eigvals(A)
    assert match_sets(poles, ev) < 1e-9
    assert match_sets(ev, poles) < 1e-9
    # complex poles come in conjugate pairs; the nominal closed loop is stable
    assert match_sets(poles, poles.conj()) < 1e-9
    assert poles.real.max() < 0


def test_model_slowest_pole_pair(model_json):
    p = np.array(model_json["poles"], dtype=float)
    poles = p[:, 0] + 1j * p[:, 1]
    slowest = poles[poles.real >= poles.real.max() - 1e-9]     # the right-most poles
    assert slowest.size == 2, slowest
    assert np.allclose(slowest.real, -1.84, atol=0.01)
    assert sorted(slowest.imag) == pytest.approx([-10.2, 10.2], abs=0.05)


def test_model_dc_gain_from_matrices(model_json):
    A, B, C, D = (np.array(model_json[k], dtype=float) for k in ("A", "B", "C", "D"))
    dc = (D - C @ np.linalg.solve(A, B)).ravel()
    assert dc == pytest.approx([0.0353, -0.0197, -0.0550, -3.18], rel=2e-3)
    assert dc[2] == pytest.approx(dc[1] - dc[0], rel=1e-9)        # delta = a2 - a1
    printed = model_json["dc_gain"]
    assert list(printed) == OUTPUTS
    assert [printed[k] for k in OUTPUTS] == pytest.approx(dc, rel=1e-9)


def test_model_in_process_matches_console_script(capsys, model_json):
    r = run_json(capsys, "model", MODEL, "--json")
    for k in ("A", "B", "C", "D", "poles"):
        np.testing.assert_array_equal(np.array(r[k]), np.array(model_json[k]))


def test_model_text_output(capsys):
    rc, out, err = run(capsys, "model", MODEL)
    assert rc == 0, err
    assert "poles" in out and "DC gain" in out
    assert "-1.8368" in out


@pytest.mark.parametrize("nested", [False, True], ids=["flat", "theta_hat_layout"])
def test_model_theta_file_changes_A(capsys, tmp_path, model_json, nested):
    cfg = load_model(MODEL)
    theta = dict(zip(NAMES, cfg.nominal.tolist()))
    theta.update(K1=-400.0, K3=-100.0, J1=3.0, tau=0.09)   # a stable closed loop
    f = write_theta(tmp_path / "theta.json", theta, nested)
    r = run_json(capsys, "model", MODEL, "--theta", f, "--json")
    assert r["parameters"] == pytest.approx(theta)
    A = np.array(r["A"])
    A0 = np.array(model_json["A"])
    assert A.shape == A0.shape
    assert np.max(np.abs(A - A0)) > 1e-3 * np.max(np.abs(A0))
    # the printed A is the model at the file's theta, and the poles follow it
    A_ref = build_model(cfg).matrices(np.array([theta[n] for n in NAMES]))[0]
    np.testing.assert_allclose(A, A_ref, rtol=1e-12, atol=1e-12)
    p = np.array(r["poles"])
    assert match_sets(p[:, 0] + 1j * p[:, 1], np.linalg.eigvals(A)) < 1e-9


@pytest.mark.parametrize("field,change", [
    ("K1", {"K1": 10.0}),              # gains are negative: box [-1000, -50]
    ("tau", {"tau": 0.5}),             # box [0.02, 0.2]
    ("J2", {"J2": "heavy"}),           # not a number
    ("l2", {"l2": None}),              # missing entirely (None -> delete)
    ("K9", {"K9": -1.0}),              # unknown parameter
])
def test_model_bad_theta_file_exits_2(capsys, tmp_path, field, change):
    theta = dict(zip(NAMES, nominal_theta().tolist()))
    for k, v in change.items():
        if v is None:
            del theta[k]
        else:
            theta[k] = v
    f = write_theta(tmp_path / "bad_theta.json", theta)
    assert_user_error(capsys, ["model", MODEL, "--theta", f, "--json"], f, f"'{field}'")


def test_model_unreadable_theta_file_exits_2(capsys, tmp_path):
    f = tmp_path / "broken.json"
    f.write_text("{not json")
    assert_user_error(capsys, ["model", MODEL, "--theta", f], f)


def test_model_out_writes_json(capsys, tmp_path, model_json):
    out = tmp_path / "model.json"
    rc, stdout, err = run(capsys, "model", MODEL, "--out", out)
    assert rc == 0, err
    assert [p.name for p in tmp_path.iterdir()] == ["model.json"]      # no temp leftovers
    r = json.loads(out.read_text())
    np.testing.assert_array_equal(np.array(r["A"]), np.array(model_json["A"]))


# ------------------------------------------------------------------ oed fim
@pytest.fixture(scope="module")
def small():
    study = load_study(SMALL)
    model = build_model(study.model)
    maps = ExperimentMaps(model, study.N, study.T, sigma=study.sigma, scaling=study.scaling)
    p = study.prbs
    u = prbs(study.N, p.amplitude, p.clock_period, p.register_bits, p.seed)
    return study, model, maps, u


@pytest.fixture(scope="module")
def fim_json():
    """`oed fim tests/data/small.yaml --estimator linear --json` (in-process, once): the
    linearized model's F, which these tests check against its explicit maps."""
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["fim", str(SMALL), "--estimator", "linear", "--json"])
    assert rc == 0
    return json.loads(buf.getvalue())


def fim_from_explicit_H(maps, theta, u, sigma):
    """F_ij = (H_i U)^T (H_j U) / sigma^2 with U = [x0 = 0; u] and the explicit H_i."""
    at = maps.at(theta)
    U = np.concatenate([np.zeros(maps.n), u])
    S = np.column_stack([at.H(i) @ U for i in range(maps.p)])     # (2N, p)
    return S.T @ S / sigma**2


def fim_from_finite_differences(model, theta, u, T, sigma, h=1e-5):
    """F from central differences in ln(theta) of an independent ZOH simulation (scipy)."""
    def measured(th):
        A, B, C, D = model.matrices(th)
        Ad, Bd, *_ = cont2discrete((A, B, C, D), T, method="zoh")
        x = np.zeros(A.shape[0])
        ys = []
        for uk in u:                       # u_k held on [kT, (k+1)T), y sampled at (k+1)T
            x = Ad @ x + Bd[:, 0] * uk
            ys.append(C[:2] @ x)
        return np.concatenate(ys)

    S = np.empty((2 * u.size, theta.size))
    for i in range(theta.size):
        tp, tm = theta.copy(), theta.copy()
        tp[i] *= np.exp(h)
        tm[i] *= np.exp(-h)
        S[:, i] = (measured(tp) - measured(tm)) / (2 * h)
    return S.T @ S / sigma**2


def strict_json(text: str):
    """json.loads that rejects NaN / Infinity (not JSON; jq and browsers refuse them)."""
    def bad(c):
        raise ValueError(f"non-standard JSON constant {c}")
    return json.loads(text, parse_constant=bad)


def test_fim_json_layout_and_invariants(fim_json, small):
    study = small[0]
    r = fim_json
    strict_json(json.dumps(r))
    assert r["parameters"] == NAMES
    assert list(r["theta"]) == NAMES
    assert [r["theta"][n] for n in NAMES] == pytest.approx(study.model.nominal.tolist())
    assert r["N"] == study.N and r["T"] == study.T and r["sigma"] == study.Sigma
    assert r["scaling"] == "relative"
    F = np.array(r["fim"], dtype=float)
    assert F.shape == (11, 11)
    np.testing.assert_allclose(F, F.T, rtol=1e-12, atol=1e-12 * np.abs(F).max())
    assert np.all(np.linalg.eigvalsh(F) > 0)
    assert r["trace"] == pytest.approx(np.trace(F), rel=1e-12)
    sign, logdet = np.linalg.slogdet(F)
    assert sign > 0
    assert r["logdet"] == pytest.approx(logdet, rel=1e-9, abs=1e-9)
    assert r["criteria"]["T"] == pytest.approx(-np.trace(F), rel=1e-12)
    assert r["criteria"]["D"] == pytest.approx(-logdet, rel=1e-9, abs=1e-9)


def test_fim_crb_std_relative_scaling(fim_json):
    F = np.array(fim_json["fim"], dtype=float)
    theta = np.array([fim_json["theta"][n] for n in NAMES])
    cov = np.diag(theta) @ np.linalg.inv(F) @ np.diag(theta)
    std = np.sqrt(np.diag(cov))
    assert list(fim_json["crb_std"]) == NAMES
    assert [fim_json["crb_std"][n] for n in NAMES] == pytest.approx(std, rel=1e-8)
    assert [fim_json["crb_relative_std"][n] for n in NAMES] == \
        pytest.approx(std / np.abs(theta), rel=1e-8)


def test_fim_equals_explicit_sensitivity_maps(fim_json, small):
    study, model, maps, u = small
    F = np.array(fim_json["fim"], dtype=float)
    F_ref = fim_from_explicit_H(maps, study.model.nominal, u, study.Sigma)
    np.testing.assert_allclose(F, F_ref, rtol=1e-8, atol=1e-10 * np.abs(F_ref).max())


def test_fim_equals_finite_difference_sensitivities(fim_json, small):
    study, model, maps, u = small
    F = np.array(fim_json["fim"], dtype=float)
    F_fd = fim_from_finite_differences(model, study.model.nominal.copy(), u, study.T, study.Sigma)
    np.testing.assert_allclose(F, F_fd, rtol=1e-5, atol=1e-8 * np.abs(F_fd).max())


def write_input(path: Path, t, u, header="t,u") -> Path:
    lines = [header] + [f"{float(a)!r},{float(b)!r}" for a, b in zip(t, u)]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_fim_input_csv_doubled_prbs_gives_four_times_F(capsys, tmp_path, fim_json, small):
    study, _, _, u = small
    t = (np.arange(study.N) * study.T).tolist()
    same = write_input(tmp_path / "prbs.csv", t, u.tolist())
    r1 = run_json(capsys, "fim", SMALL, "--estimator", "linear", "--input", same, "--json")
    np.testing.assert_allclose(np.array(r1["fim"]), np.array(fim_json["fim"]), rtol=1e-12)
    doubled = write_input(tmp_path / "prbs2.csv", t, (2 * u).tolist())
    r2 = run_json(capsys, "fim", SMALL, "--estimator", "linear", "--input", doubled, "--json")
    F1, F2 = np.array(fim_json["fim"]), np.array(r2["fim"])
    np.testing.assert_allclose(F2, 4 * F1, rtol=1e-10, atol=1e-12 * np.abs(F1).max())
    assert r2["trace"] == pytest.approx(4 * fim_json["trace"], rel=1e-10)
    for n in NAMES:
        assert r2["crb_std"][n] == pytest.approx(fim_json["crb_std"][n] / 2, rel=1e-8)
    assert str(doubled) in r2["input"]


def test_fim_theta_option(capsys, tmp_path, small):
    study, model, maps, u = small
    theta = dict(zip(NAMES, study.model.nominal.tolist()))
    theta.update(K2=-450.0, l12=0.28)   # a stable closed loop
    f = write_theta(tmp_path / "theta.json", theta)
    r = run_json(capsys, "fim", SMALL, "--estimator", "linear", "--theta", f, "--json")
    th = np.array([theta[n] for n in NAMES])
    F_ref = fim_from_explicit_H(maps, th, u, study.Sigma)
    np.testing.assert_allclose(np.array(r["fim"]), F_ref, rtol=1e-8,
                               atol=1e-10 * np.abs(F_ref).max())


def _bad_inputs(N, T, u):
    t = np.arange(N) * T
    nan_u = u.astype(object).copy()
    nan_u[17] = ""
    return {
        "missing_column": (t, u, "t,v", "'u'"),
        "wrong_length": (t[:-1], u[:-1], "t,u", f"N = {N}"),
        "nan": (t, nan_u, "t,u", "row 19"),
        "wrong_t_spacing": (np.arange(N) * T / 2, u, "t,u", "'t'"),
    }


@pytest.mark.parametrize("case", ["missing_column", "wrong_length", "nan", "wrong_t_spacing"])
def test_fim_bad_input_csv_exits_2(capsys, tmp_path, small, case):
    study, _, _, u = small
    t, uu, header, needle = _bad_inputs(study.N, study.T, u)[case]
    path = tmp_path / f"{case}.csv"
    lines = [header] + [f"{float(a)!r},{b if isinstance(b, str) else repr(float(b))}"
                        for a, b in zip(t, uu)]
    path.write_text("\n".join(lines) + "\n")
    assert_user_error(capsys, ["fim", SMALL, "--estimator", "linear", "--input", path, "--json"], path, needle)


def _input_file(path: Path, N: int, T: float, u) -> Path:
    return write_input(path, (np.arange(N) * T).tolist(), list(u))


def test_fim_all_zero_input_does_not_crash(capsys, tmp_path, small):
    """u = 0 carries no information (F = 0): the command must say so -- either a clean
    user error (exit 2 naming the file) or a report with trace 0 and infinite
    Cramer-Rao bounds -- never an uncaught numpy.linalg.LinAlgError traceback."""
    study = small[0]
    path = _input_file(tmp_path / "zeros.csv", study.N, study.T, np.zeros(study.N))
    try:
        rc = main(["fim", str(SMALL), "--estimator", "linear", "--input", str(path), "--json"])
    except Exception as exc:  # noqa: BLE001 - the point of the test
        pytest.fail(f"oed fim crashed on an all-zero input: {type(exc).__name__}: {exc}")
    out, err = capsys.readouterr()
    if rc == 2:
        assert str(path) in error_line(err)
    else:
        assert rc == 0, err
        r = json.loads(out)
        assert r["trace"] == 0
        assert all(v is None or v == float("inf") for v in r["crb_std"].values())


def test_fim_rank_deficient_input_reports_singular_F(capsys, tmp_path, small):
    """An impulse in the last sample only excites y_N: rank F <= 2 < 11 parameters, so
    det F = 0 exactly. The report must not print a finite log det nor NaN standard
    deviations (NaN is not even valid JSON)."""
    study = small[0]
    u = np.zeros(study.N)
    u[-1] = 1.0
    path = _input_file(tmp_path / "last_impulse.csv", study.N, study.T, u)
    rc, out, err = run(capsys, "fim", SMALL, "--estimator", "linear", "--input", path, "--json")
    if rc == 2:
        assert str(path) in error_line(err)
        return
    assert rc == 0, err
    r = json.loads(out)
    F = np.array(r["fim"], dtype=float)
    assert np.linalg.matrix_rank(F) <= 2
    assert r["logdet"] is None or r["logdet"] == float("-inf"), \
        f"log det of a rank-{np.linalg.matrix_rank(F)} F reported as {r['logdet']}"
    std = [v for v in r["crb_std"].values()]
    assert not any(isinstance(v, float) and np.isnan(v) for v in std), r["crb_std"]


def test_fim_missing_input_file_exits_2(capsys, tmp_path):
    path = tmp_path / "nope.csv"
    assert_user_error(capsys, ["fim", SMALL, "--estimator", "linear", "--input", path], path)


def test_fim_out_writes_json_atomically(capsys, tmp_path, fim_json):
    out = tmp_path / "sub" / "fim.json"
    out.parent.mkdir()
    rc, stdout, err = run(capsys, "fim", SMALL, "--estimator", "linear", "--json", "--out", out)
    assert rc == 0, err
    assert out.is_file()
    assert [p.name for p in out.parent.iterdir()] == ["fim.json"]     # no temp leftovers
    written = strict_json(out.read_text())
    assert written == json.loads(stdout)
    np.testing.assert_array_equal(np.array(written["fim"]), np.array(fim_json["fim"]))
    # --out alone prints nothing on stdout and still writes the file
    out2 = tmp_path / "sub" / "fim2.json"
    rc, stdout, err = run(capsys, "fim", SMALL, "--estimator", "linear", "--out", out2)
    assert rc == 0 and stdout == "" and json.loads(out2.read_text())["trace"] == \
        pytest.approx(fim_json["trace"], rel=1e-12)


def test_fim_text_output(capsys):
    rc, out, err = run(capsys, "fim", SMALL, "--estimator", "linear")
    assert rc == 0, err
    assert "trace F" in out
    for n in NAMES:
        assert n in out


def test_bad_study_file_exits_2(capsys, tmp_path):
    text = SMALL.read_text().replace("sigma: 0.003", "sigma: -1")
    text = text.replace("../../models/seated_balance.yaml", str(MODEL))
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    assert_user_error(capsys, ["fim", bad], bad, "experiment.sigma")


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("model", "fim", "design", "prelim", "trials", "table", "fit"):
        assert cmd in out


# ------------------------------------------------------------------ provenance, choices, schema
def _sha256(path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_model_json_records_its_source(model_json):
    src = model_json["sources"]["model"]
    assert src["sha256"] == _sha256(REPO / src["path"])
    assert Path(src["path"]).name == MODEL.name


def test_fim_json_records_the_study_and_model_files(fim_json, small):
    study = small[0]
    src = fim_json["sources"]
    assert set(src) == {"study", "model"}
    assert src["study"]["sha256"] == _sha256(study.source)
    assert src["model"]["sha256"] == _sha256(study.model.source)


def test_choices_come_from_the_registries():
    from oed.app.cli import build_parser
    from oed.design.qp.subproblem import QP_BACKENDS
    from oed.experiment.information import CRITERIA
    from oed.identification.estimator import ESTIMATORS

    def choices(command, option):
        sub = next(a for a in build_parser()._actions if a.dest == "command").choices[command]
        return next(a for a in sub._actions if option in a.option_strings).choices

    assert choices("design", "--solver") == [getattr(k, "value", k) for k in QP_BACKENDS]
    for command in ("sequential", "next"):
        assert choices(command, "--criterion") == list(CRITERIA)
    assert choices("fim", "--estimator") == list(ESTIMATORS)


@pytest.mark.parametrize("kind", ["study", "model"])
def test_schema_prints_the_json_schema(capsys, kind):
    schema = pytest.importorskip("oed.app.schema")
    rc, out, err = run(capsys, "schema", kind)
    assert rc == 0, err
    assert json.loads(out) == json.loads(schema.schema_json(kind))


def test_schema_of_an_unknown_kind_exits_2(capsys):
    with pytest.raises(SystemExit) as e:
        main(["schema", "results"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'results'" in err and err.count("\n") == 1
