"""The pipeline stages on the small study: the output-file contract, rechecked independently.

One module-scoped chain prelim -> design -> trials -> table runs in a temporary
results root (never results/); every test reads the files the chain wrote and
recomputes what they claim (constraints, trace F, the ratio, theta_hat, the
variances) with code that does not go through the stage under test.
"""
from __future__ import annotations

import filecmp
import itertools
import json
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import yaml
from scipy import stats

from oed.app.cli import main
from oed.app.config import load_study
from oed.design import InfeasibleStartError
from oed.files.formats import to_jsonable
from oed.experiment.maps import ExperimentMaps
from oed.model.closed_loop import build_model
from oed.experiment.predictor import NonlinearPredictor
from oed.experiment.signals import prbs
from oed.app.stages import run_design, run_prelim, run_table, run_trials_stage

# end-to-end runs of whole commands: `make test-slow` (CI runs them)
pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
SMALL = REPO / "tests" / "data" / "small.yaml"
MODEL = REPO / "models" / "seated_balance.yaml"
NAMES = ["K1", "K2", "K3", "K4", "J1", "J2", "l1", "l12", "l2", "tau", "T_w"]
OUTPUTS = ["a1", "a2", "delta", "u_h"]
CONSTRAINTS = ["input", *OUTPUTS, "autocorrelation"]
LAB = ["prts", "multisine"]
HISTORY_COLUMNS = ["iteration", "J", "trace_F", "step", "max_autocorr_violation", "seconds"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------ the chain (run once)
@pytest.fixture(scope="module")
def study():
    return load_study(SMALL)


@pytest.fixture(scope="module")
def maps(study):
    """Independent maps of the small study (built here, not by a stage)."""
    return ExperimentMaps(build_model(study.model), study.N, study.T, sigma=study.sigma,
                          scaling=study.scaling)


_PREDICTORS: dict = {}


def fim_of(kind, maps, theta, u):
    """F(u) of the linear maps, or of an independently built nonlinear predictor."""
    if kind == "linear":
        return maps.at(theta).fim(u)
    if maps not in _PREDICTORS:
        _PREDICTORS[maps] = NonlinearPredictor(maps.model, maps.N, maps.T, sigma=maps.sigma,
                                               scaling=maps.scaling, compile=False)
    return _PREDICTORS[maps].fim(theta, u)


@pytest.fixture(scope="module")
def u_prbs(study):
    p = study.prbs
    return prbs(study.N, p.amplitude, p.clock_period, p.register_bits, p.seed)


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """prelim -> design (with the QCQP baseline) -> trials -> table in a temporary root."""
    root = tmp_path_factory.mktemp("results")
    # the chain's ~400 nonlinear fits run compiled (one ~10 s compilation, cached in
    # ~/.cache/oed), about ten times faster than in CasADi's virtual machine
    saved = os.environ.get("OED_COMPILE")
    os.environ["OED_COMPILE"] = "1"
    try:
        prelim = run_prelim(SMALL, workers=2, progress=False, root=root)
        design = run_design(SMALL, root=root)
        trials = run_trials_stage(SMALL, workers=2, progress=False, root=root)
        facts = run_table(SMALL, root=root)
    finally:
        if saved is None:
            os.environ.pop("OED_COMPILE", None)
        else:
            os.environ["OED_COMPILE"] = saved
    d = root / "small"
    return SimpleNamespace(root=root, dir=d, prelim=prelim, design=design, trials=trials,
                           facts=facts, prelim_dir=d / "prelim", design_dir=d / "design",
                           trials_dir=d / "trials", table_dir=d / "table")


def read_json(path):
    return json.loads(Path(path).read_text())


def theta_vec(d: dict) -> np.ndarray:
    return np.array([d[n] for n in NAMES], dtype=float)


def assert_png(path: Path):
    assert path.is_file(), path
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, path
    assert len(data) > 5000, f"{path} is suspiciously small ({len(data)} bytes)"


def no_temp_files(directory: Path):
    left = [p.name for p in directory.iterdir() if p.name.startswith(".")]
    assert not left, f"temporary files left in {directory}: {left}"


def run_cli(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def error_line(err: str) -> str:
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.startswith("oed: error:")]
    assert len(lines) == 1, f"expected exactly one error line on stderr, got:\n{err}"
    return lines[0]


# ------------------------------------------------------------------ contract: files and columns
def test_prelim_files_follow_the_contract(chain, study, u_prbs):
    d = chain.prelim_dir
    for f in ("trials.csv", "estimates.csv", "theta_hat.json"):
        assert (d / f).is_file(), f
    no_temp_files(d)
    tr = pd.read_csv(d / "trials.csv")
    assert list(tr.columns) == ["trial", "t", "u", "a1", "a2"]
    m = study.trials.prelim_trials
    assert sorted(tr["trial"].unique()) == list(range(m))
    assert len(tr) == m * study.N
    for k, g in tr.groupby("trial"):
        assert len(g) == study.N
        np.testing.assert_allclose(g["t"].to_numpy(), np.arange(study.N) * study.T,
                                   rtol=0, atol=1e-12)
        np.testing.assert_array_equal(g["u"].to_numpy(), u_prbs)
        assert np.all(np.isfinite(g[["a1", "a2"]].to_numpy()))
    # independent noise per trial
    a = [g["a1"].to_numpy() for _, g in tr.groupby("trial")]
    assert not np.allclose(a[0], a[1])

    est = pd.read_csv(d / "estimates.csv")
    for c in ["trial", *NAMES, "cost", "converged"]:
        assert c in est.columns, c
    assert sorted(est["trial"]) == list(range(m))
    assert est["converged"].dtype == bool
    lo, hi = study.model.lower, study.model.upper
    P = est[NAMES].to_numpy()
    assert np.all((P >= lo) & (P <= hi))
    assert np.all(np.isfinite(est["cost"])) and np.all(est["cost"] > 0)

    hat = read_json(d / "theta_hat.json")
    assert list(hat["theta"]) == NAMES
    assert hat == chain.prelim


def test_trials_csv_pairs_u_k_with_the_angles_at_t_plus_T(chain, study, maps):
    """a1, a2 on row k are sampled at t_k + T: they match the noise-free model output
    y_(k+1) of the virtual subject to about the sensor noise, and are far from y_k."""
    tr = pd.read_csv(chain.prelim_dir / "trials.csv")
    at = maps.at(study.model.nominal, derivatives=False)
    for _, g in tr.groupby("trial"):
        u = g["u"].to_numpy()
        y = g[["a1", "a2"]].to_numpy()
        model = at.outputs(u)[:, :2]                    # y_1..y_N (samples at (k+1) T)
        resid = (y - model).std(axis=0)
        assert np.all(resid < 2 * np.asarray(study.sigma)), resid
        late = np.vstack([np.zeros((1, 2)), model[:-1]])   # y_0..y_(N-1): at t_k
        assert np.all((y - late).std(axis=0) > 3 * resid)


def test_design_files_follow_the_contract(chain, study, u_prbs):
    d = chain.design_dir
    for f in ("input.csv", "baseline.csv", "history.csv", "summary.json"):
        assert (d / f).is_file(), f
    assert_png(d / "figure4.png")
    assert_png(d / "figure5.png")
    no_temp_files(d)
    for f in ("input.csv", "baseline.csv"):
        df = pd.read_csv(d / f)
        assert list(df.columns) == ["t", "u"], f
        assert len(df) == study.N
        np.testing.assert_allclose(df["t"], np.arange(study.N) * study.T, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(pd.read_csv(d / "baseline.csv")["u"].to_numpy(), u_prbs)

    h = pd.read_csv(d / "history.csv")
    assert [c for c in h.columns if c in HISTORY_COLUMNS] == HISTORY_COLUMNS
    s = read_json(d / "summary.json")
    assert s == json.loads(json.dumps(to_jsonable(chain.design)))     # what run_design returned
    for k in ("J0", "J_opt", "ratio", "ratio_vs_scaled_prbs", "iterations", "seconds", "solver",
              "active", "max_violation", "qcqp"):
        assert k in s, k
    assert s["solver"] == study.design.solver
    assert set(s["active"]) == set(CONSTRAINTS)
    assert set(s["max_violation"]) == set(CONSTRAINTS)
    assert all(isinstance(v, int) and v >= 0 for v in s["active"].values())
    q = s["qcqp"]
    assert q is not None, "small.yaml asks for the QCQP baseline"
    for k in ("J0", "J_opt", "ratio", "ratio_vs_scaled_prbs", "iterations", "seconds", "solver",
              "active", "max_violation"):
        assert k in q, k
    assert q["solver"] == "ipopt"
    assert set(q["max_violation"]) == set(CONSTRAINTS)
    assert set(q["active"]) == set(CONSTRAINTS)


def test_trials_estimates_follow_the_contract(chain, study):
    est = pd.read_csv(chain.trials_dir / "estimates.csv")
    no_temp_files(chain.trials_dir)
    for c in ["input", "trial", "estimator", *NAMES, "cost", "converged"]:
        assert c in est.columns, c
    inputs = {"prbs", "optimal", *LAB}                   # small.yaml asks for both lab baselines
    assert set(est["input"]) == inputs
    kinds = ("nonlinear", "linear")                      # and both estimators
    counts = est.groupby(["set", "input", "estimator"]).size().to_dict()
    n_paper, n_mc = study.trials.paper_trials, study.trials.monte_carlo
    assert counts == {**{("paper", k, e): n_paper for k in inputs for e in kinds},
                      **{("montecarlo", k, e): n_mc for k in inputs for e in kinds}}
    for (_, _, _), g in est.groupby(["set", "input", "estimator"]):
        assert sorted(g["trial"]) == list(range(len(g)))
    # both estimators fit the same simulated trial (same seed)
    a, b = (est[est["estimator"] == e].reset_index(drop=True) for e in kinds)
    assert a[["set", "input", "trial", "seed"]].equals(b[["set", "input", "trial", "seed"]])
    fits = json.loads((chain.trials_dir / "fits.json").read_text())["estimators"]
    assert sorted(fits) == sorted(kinds)
    assert all(f["fits"] == len(est) // 2 and f["median_seconds"] > 0 for f in fits.values())
    assert est["converged"].dtype == bool
    assert est["converged"].mean() >= 0.8
    P = est[NAMES].to_numpy()
    assert np.all((P >= study.model.lower) & (P <= study.model.upper))
    assert np.all(np.isfinite(est["cost"]))
    # every trial has its own noise: no two fits are identical
    assert not est.duplicated(subset=NAMES).any()
    # the nonlinear estimator (the subject's own model but for the exact delay) fits the
    # data better than the linearized one, trial by trial, on most trials
    assert (a["cost"] < b["cost"]).mean() > 0.9
    # the estimates cluster around the virtual subject (theta_true = nominal)
    ok = est[est["converged"]]
    rel = np.abs(np.median(ok[NAMES].to_numpy(), axis=0) / study.model.nominal - 1)
    assert np.all(rel < 0.5), dict(zip(NAMES, rel))


def test_table_files_follow_the_contract(chain):
    d = chain.table_dir
    for f in ("variance.csv", "variance.md"):
        assert (d / f).is_file(), f
    assert_png(d / "variance.png")
    no_temp_files(d)
    v = pd.read_csv(d / "variance.csv")
    for c in ("table", "parameter", "true", "mean_prbs", "var_prbs", "mean_optimal",
              "var_optimal", "ratio", "crb_var_prbs", "crb_var_optimal"):
        assert c in v.columns, c
    assert [c for c in v.columns if "ci" in c], "no confidence intervals in variance.csv"
    md = (d / "variance.md").read_text()
    # both estimators and sets, every row; each has the PRBS/u*, the lab-baselines and the
    # per-input spread tables
    assert md.count("| K1") == 12 and md.count("| T_w") == 12
    assert md.count("Spread per input, fits at a bound of the box and the design's own "
                    "prediction:") == 4
    assert "Monte-Carlo" in md


# ------------------------------------------------------------------ prelim recheck
def test_theta_hat_is_mean_of_converged_prelim_fits(chain):
    est = pd.read_csv(chain.prelim_dir / "estimates.csv")
    hat = read_json(chain.prelim_dir / "theta_hat.json")
    ok = est[est["converged"]]
    assert len(ok) >= 1
    np.testing.assert_allclose(theta_vec(hat["theta"]), ok[NAMES].to_numpy().mean(axis=0),
                               rtol=1e-14, atol=0)
    assert hat["n_trials"] == len(est)
    assert hat["n_converged"] == len(ok)


def test_prelim_rerun_is_byte_identical_and_independent_of_workers(capsys, chain, tmp_path):
    again = run_prelim(SMALL, workers=2, progress=False, root=tmp_path / "again")
    # the serial run goes through the CLI (`oed prelim --workers 1 --results ROOT`)
    rc, stdout, err = run_cli(capsys, "prelim", SMALL, "--workers", "1",
                              "--results", tmp_path / "serial")
    assert rc == 0, err
    serial = json.loads(stdout)
    for f in ("trials.csv", "estimates.csv", "theta_hat.json"):
        ref = chain.prelim_dir / f
        assert filecmp.cmp(ref, tmp_path / "again" / "small" / "prelim" / f, shallow=False), \
            f"rerun with the same seed changed {f}"
        assert filecmp.cmp(ref, tmp_path / "serial" / "small" / "prelim" / f, shallow=False), \
            f"workers=1 and workers=2 give different {f}"
    assert again == serial == chain.prelim
    e1 = pd.read_csv(tmp_path / "serial" / "small" / "prelim" / "estimates.csv")
    e2 = pd.read_csv(chain.prelim_dir / "estimates.csv")
    np.testing.assert_array_equal(e1[NAMES + ["cost"]].to_numpy(), e2[NAMES + ["cost"]].to_numpy())


def test_prelim_seed_is_used(chain, study, tmp_path):
    """Another trials.seed gives other noise on the same PRBS."""
    data = yaml.safe_load(SMALL.read_text())
    data["model"] = str(MODEL)
    data["trials"]["seed"] = study.trials.seed + 1
    data["trials"]["prelim_trials"] = 1
    other = tmp_path / "small.yaml"           # same stem: results land in ROOT/small
    other.write_text(yaml.safe_dump(data))
    run_prelim(other, workers=1, progress=False, root=tmp_path / "res")
    a = pd.read_csv(tmp_path / "res" / "small" / "prelim" / "trials.csv")
    b = pd.read_csv(chain.prelim_dir / "trials.csv")
    b = b[b["trial"] == 0].reset_index(drop=True)
    np.testing.assert_array_equal(a["u"], b["u"])
    assert np.abs(a["a1"] - b["a1"]).max() > study.Sigma


# ------------------------------------------------------------------ design recheck
@pytest.fixture(scope="module")
def design_check(chain, study, maps, u_prbs):
    s = read_json(chain.design_dir / "summary.json")
    hat = read_json(chain.prelim_dir / "theta_hat.json")
    u = pd.read_csv(chain.design_dir / "input.csv")["u"].to_numpy()
    theta = theta_vec(s["theta"])
    at = maps.at(theta)
    return SimpleNamespace(s=s, hat=hat, u=u, theta=theta, at=at,
                           history_path=chain.design_dir / "history.csv",
                           trF=float(np.trace(at.fim(u))), trF0=float(np.trace(at.fim(u_prbs))))


def test_design_uses_prelim_theta_hat(design_check):
    np.testing.assert_allclose(design_check.theta, theta_vec(design_check.hat["theta"]),
                               rtol=1e-15)
    assert design_check.s["theta_source"].endswith("theta_hat.json")


def normalized_autocorr(u, max_lag):
    r0 = float(u @ u)
    return np.array([u[:-j] @ u[j:] / r0 for j in range(1, max_lag + 1)])


def test_design_input_satisfies_every_constraint(design_check, study, u_prbs):
    d = study.design
    u = design_check.u
    assert np.max(np.abs(u)) <= d.input_limit
    y = design_check.at.outputs(u)                           # (N, 4): a1, a2, delta, u_h
    np.testing.assert_allclose(y[:, 2], y[:, 1] - y[:, 0], rtol=1e-9, atol=1e-12)
    # the limits hold on the nonlinear subject (an independent simulation), grid peak of a1 too
    from oed.experiment.subject import VirtualSubject
    vs = VirtualSubject(study.model, design_check.at.theta, study.T, sigma=0.0)
    y_nl, peak = vs.simulate_clean(u)
    nl_peak = np.max(np.abs(y_nl), axis=0)
    nl_peak[0] = max(nl_peak[0], peak[0])                      # a1 has stops
    for j, name in enumerate(OUTPUTS):
        assert nl_peak[j] <= d.output_limits[name], name
    dev = normalized_autocorr(u, d.max_lag) - normalized_autocorr(u_prbs, d.max_lag)
    assert np.max(np.abs(dev)) <= d.beta + 1e-12
    # the summary reports the same numbers
    c = design_check.s["constraints"]
    assert c["input"]["max_abs"] == pytest.approx(np.max(np.abs(u)), rel=1e-12)
    for j, name in enumerate(OUTPUTS):
        assert c[name]["linear_max_abs"] == pytest.approx(np.max(np.abs(y[:, j])), rel=1e-9), name
        assert c[name]["max_abs"] == pytest.approx(nl_peak[j], rel=1e-9), name
        assert c[name]["bound"] == d.output_limits[name]
        o = design_check.s["output_limits"][name]
        assert o["nonlinear_peak"] == pytest.approx(nl_peak[j], rel=1e-9)
        assert o["linear_peak"] == pytest.approx(np.max(np.abs(y[:, j])), rel=1e-9)
        assert o["margin"] == 0.0
    assert c["autocorrelation"]["max_abs"] == pytest.approx(np.max(np.abs(dev)), rel=1e-9)
    assert all(v == 0.0 for v in design_check.s["max_violation"].values())
    # active rows: slack below 1e-4 of the bound
    act = design_check.s["active"]
    assert act["input"] == int(np.sum(np.abs(u) >= d.input_limit * (1 - 1e-4)))
    for j, name in enumerate(OUTPUTS):
        lim = d.output_limits[name]
        assert act[name] == int(np.sum(np.abs(y[:, j]) >= lim * (1 - 1e-4))), name
    assert act["autocorrelation"] == int(np.sum(np.abs(dev) >= d.beta * (1 - 1e-4)))


def test_design_input_is_a_real_improvement(design_check, study, u_prbs):
    """u* is not the PRBS, uses the input range and binds some limit."""
    u = design_check.u
    assert np.max(np.abs(u - u_prbs)) > study.design.step_bound
    assert design_check.s["ratio"] > 1.2
    assert design_check.s["ratio_vs_scaled_prbs"] > 1.0
    assert sum(design_check.s["active"].values()) > 0


def test_design_ratio_and_trace_recomputed(design_check):
    s = design_check.s
    assert s["ratio"] == pytest.approx(design_check.trF / design_check.trF0, rel=1e-9)
    assert s["J_opt"] == pytest.approx(-design_check.trF, rel=1e-9)       # T: J = -trace F
    assert s["J0"] == pytest.approx(-design_check.trF0, rel=1e-9)


def test_design_ratio_vs_largest_feasible_prbs_scaling(design_check, study, u_prbs):
    d = study.design
    y0 = design_check.at.outputs(u_prbs)
    alphas = [d.input_limit / np.max(np.abs(u_prbs))]
    alphas += [d.output_limits[n] / np.max(np.abs(y0[:, j])) for j, n in enumerate(OUTPUTS)]
    alpha = min(alphas)
    # the autocorrelation is scale invariant: alpha * PRBS is feasible, trace F scales by alpha^2
    assert design_check.s["ratio_vs_scaled_prbs"] == \
        pytest.approx(design_check.trF / (alpha**2 * design_check.trF0), rel=1e-9)


def test_design_history(design_check, study):
    s = design_check.s
    h = pd.read_csv(design_check.history_path)
    assert list(h["iteration"]) == list(range(len(h)))
    assert len(h) == s["iterations"] + 1                        # iteration 0 = the start
    assert h["J"].iloc[0] == pytest.approx(s["J0"], rel=1e-12)
    assert h["trace_F"].iloc[0] == pytest.approx(design_check.trF0, rel=1e-9)
    assert h["step"].iloc[0] == 0
    assert h["J"].iloc[-1] == pytest.approx(s["J_opt"], rel=1e-12)
    assert h["trace_F"].iloc[-1] == pytest.approx(design_check.trF, rel=1e-9)
    np.testing.assert_allclose(h["J"], -h["trace_F"], rtol=1e-12)
    assert np.all(np.diff(h["J"]) <= 0), "accepted iterates must not increase J"
    assert np.all(h["step"] <= study.design.step_bound * (1 + 1e-9))
    assert np.all(h["step"].iloc[1:] > 0)
    assert np.all(h["max_autocorr_violation"] <= 0)
    assert np.all(np.diff(h["seconds"]) >= 0)                   # cumulative
    assert h["seconds"].iloc[-1] <= s["seconds"] + 1e-9
    # E_stop: stop at the first accepted iterate whose relative change of J is below it
    J = h["J"].to_numpy()
    rel = np.abs(np.diff(J)) / np.abs(J[:-1])
    assert np.all(rel[:-1] >= study.design.stop_tolerance), "should have stopped earlier"
    assert s["status"] in ("converged", "max_iterations", "step_too_small")
    if s["status"] == "converged":
        assert rel[-1] < study.design.stop_tolerance
    elif s["status"] == "max_iterations":
        assert s["iterations"] == study.design.max_iterations


def test_design_qcqp_block_is_feasible_and_consistent(design_check, study, u_prbs):
    q = design_check.s["qcqp"]
    assert q["trace_F_prbs"] == pytest.approx(design_check.trF0, rel=1e-9)
    assert q["ratio"] == pytest.approx(q["trace_F_opt"] / design_check.trF0, rel=1e-9)
    assert q["J0"] == pytest.approx(-design_check.trF0, rel=1e-9)      # u0^T Q u0 = trace F
    assert max(q["max_violation"].values()) <= 1e-6
    # the two solvers of the same problem should land near each other
    assert q["ratio"] == pytest.approx(design_check.s["ratio"], rel=0.15)


def test_design_cli_options(capsys, tmp_path, study):
    """`oed design --theta nominal --solver osqp --no-qcqp --out DIR` in-process."""
    out = tmp_path / "d"
    rc, stdout, err = run_cli(capsys, "design", SMALL, "--theta", "nominal", "--solver", "osqp",
                              "--no-qcqp", "--out", out, "--results", tmp_path / "res")
    assert rc == 0, err
    assert "ratio" in stdout
    s = read_json(out / "summary.json")
    assert s["solver"] == "osqp" and s["qcqp"] is None and s["theta_source"] == "nominal"
    np.testing.assert_array_equal(theta_vec(s["theta"]), study.model.nominal)
    assert s["ratio"] > 1.2
    assert not (tmp_path / "res").exists(), "--out given: nothing goes under --results"


def _variant(tmp_path: Path, **design_changes) -> Path:
    data = yaml.safe_load(SMALL.read_text())
    data["model"] = str(MODEL)
    for k, v in design_changes.items():
        data["design"]["output_limits"][k] = v
    path = tmp_path / "tight_a1.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_design_infeasible_start_exits_2_and_writes_nothing(capsys, tmp_path):
    variant = _variant(tmp_path, a1=0.1)
    out = tmp_path / "design_out"
    rc, stdout, err = run_cli(capsys, "design", variant, "--theta", "nominal", "--no-qcqp",
                              "--out", out, "--results", tmp_path / "res")
    assert rc == 2, err
    line = error_line(err)
    assert "'a1'" in line
    assert not out.exists() or not any(out.iterdir()), "a failed design wrote files"
    assert not (tmp_path / "res").exists()
    with pytest.raises(InfeasibleStartError, match="a1"):
        run_design(variant, "nominal", out_dir=out, qcqp=False, root=tmp_path / "res")
    assert not out.exists() or not any(out.iterdir())


# ------------------------------------------------------------------ fit (lab data)
def test_fit_on_prelim_trials_reproduces_prelim_estimates(capsys, chain, study, tmp_path):
    """prelim/trials.csv is in the lab format; fitted with the same first start
    (nominal) and the same start sets, `oed fit` must give prelim's estimates."""
    out = tmp_path / "fit"
    rc, stdout, err = run_cli(capsys, "fit", SMALL, "--data", chain.prelim_dir / "trials.csv",
                              "--theta", "nominal", "--out", out, "--results", chain.root)
    assert rc == 0, err
    fit = pd.read_csv(out / "estimates.csv")
    ref = pd.read_csv(chain.prelim_dir / "estimates.csv")
    assert list(fit["trial"]) == list(ref["trial"])
    np.testing.assert_allclose(fit[NAMES].to_numpy(), ref[NAMES].to_numpy(), rtol=1e-7)
    np.testing.assert_allclose(fit["cost"], ref["cost"], rtol=1e-9)
    assert list(fit["converged"]) == list(ref["converged"])
    th = read_json(out / "theta.json")
    assert list(th["theta"]) == NAMES
    assert th["n_trials"] == study.trials.prelim_trials
    ok = fit[fit["converged"]]
    np.testing.assert_allclose(theta_vec(th["mean_of_trials"]), ok[NAMES].mean().to_numpy(),
                               rtol=1e-12)
    assert th["converged"]
    assert json.loads(stdout) == th


def test_fit_joint_estimate_is_within_crb_of_truth(capsys, chain, study, maps, u_prbs, tmp_path):
    """The joint fit of the prelim trials (default start = prelim theta_hat) lands within
    a few Cramer-Rao standard deviations of the virtual subject."""
    out = tmp_path / "fit_joint"
    rc, stdout, err = run_cli(capsys, "fit", SMALL, "--data", chain.prelim_dir / "trials.csv",
                              "--out", out, "--results", chain.root)
    assert rc == 0, err
    th = read_json(out / "theta.json")
    assert th["start"].endswith("theta_hat.json")
    m = th["n_trials"]
    truth = study.model.nominal
    F = m * maps.at(truth).fim(u_prbs)                     # m independent PRBS trials
    std = np.sqrt(np.diag(np.diag(truth) @ np.linalg.inv(F) @ np.diag(truth)))
    z = (theta_vec(th["theta"]) - truth) / std
    assert np.all(np.abs(z) < 5), dict(zip(NAMES, np.round(z, 2)))


@pytest.fixture(scope="module")
def lab(chain):
    return pd.read_csv(chain.prelim_dir / "trials.csv")


def _write(df: pd.DataFrame, path: Path) -> Path:
    df.to_csv(path, index=False, float_format="%.17g")
    return path


def _bad_lab_files(lab: pd.DataFrame, N: int, T: float) -> dict:
    """{case: (frame, [needles in the error message])}; row numbers are file lines."""
    cases = {}
    idx = lab.index[lab["trial"] == 1]                  # trial 1: df rows N..2N-1

    d = lab.copy()                                       # a gap: t jumps by 2T at sample 30
    d.loc[idx[30:], "t"] += T
    cases["gap"] = (d, ["trial 1", f"row {idx[30] + 2}", "gap"])

    d = lab.copy()                                       # sampled at T/2 instead of T
    d.loc[idx, "t"] = np.arange(N) * T / 2
    cases["sample_time"] = (d, ["trial 1", f"row {idx[1] + 2}"])

    d = lab.copy()
    d["a2"] = d["a2"].astype(object)
    d.loc[idx[7], "a2"] = np.nan
    cases["nan"] = (d, [f"row {idx[7] + 2}", "a2"])

    d = lab.drop(index=lab.index[lab["trial"] == 2][-1])    # trial 2 one sample short
    cases["short_trial"] = (d, ["trial 2", f"{N - 1}"])

    d = lab.copy()
    d.loc[idx[12], "a1"] = 0.3                           # beyond the seat's stops (0.26 rad)
    cases["beyond_stops"] = (d, ["trial 1", f"row {idx[12] + 2}", "a1"])

    d = lab.drop(columns=["a2"])
    cases["missing_column"] = (d, ["a2"])
    return cases


@pytest.mark.parametrize("case", ["gap", "sample_time", "nan", "short_trial", "beyond_stops",
                                  "missing_column"])
def test_fit_bad_lab_file_exits_2_naming_file_and_row(capsys, tmp_path, lab, study, case):
    frame, needles = _bad_lab_files(lab, study.N, study.T)[case]
    path = _write(frame, tmp_path / f"lab_{case}.csv")
    out = tmp_path / "fit_out"
    rc, stdout, err = run_cli(capsys, "fit", SMALL, "--data", path, "--theta", "nominal",
                              "--out", out, "--results", tmp_path / "res")
    assert rc == 2, err
    line = error_line(err)
    for n in [str(path), *needles]:
        assert n in line, f"{n!r} not in {line!r}"
    assert not out.exists(), "a rejected data file must not produce results"


# ------------------------------------------------------------------ table recheck
def test_variance_table_recomputed(chain, study, maps, u_prbs):
    v = pd.read_csv(chain.table_dir / "variance.csv")
    est = pd.read_csv(chain.trials_dir / "estimates.csv")
    assert sorted(v["table"].unique()) == ["montecarlo", "paper"]
    u_opt = pd.read_csv(chain.design_dir / "input.csv")["u"].to_numpy()
    assert sorted(v["estimator"].unique()) == ["linear", "nonlinear"]
    assert sorted(est["estimator"].unique()) == ["linear", "nonlinear"]
    for kind, set_name in itertools.product(("linear", "nonlinear"), ("paper", "montecarlo")):
        # the predicted variances are at the virtual subject (small.yaml: the nominal)
        tru = study.theta_true
        crb = {k: np.diag(np.diag(tru) @ np.linalg.inv(fim_of(kind, maps, tru, u))
                          @ np.diag(tru)) for k, u in (("prbs", u_prbs), ("optimal", u_opt))}
        t = v[(v["table"] == set_name) & (v["estimator"] == kind)]
        assert list(t["parameter"]) == NAMES, set_name
        np.testing.assert_allclose(t["true"], study.model.nominal, rtol=1e-15)
        np.testing.assert_allclose(t["ratio"], t["var_optimal"] / t["var_prbs"], rtol=1e-12)
        for k in ("prbs", "optimal"):
            g = est[(est["set"] == set_name) & (est["input"] == k) & est["converged"]
                    & (est["estimator"] == kind)]
            x = g[NAMES].to_numpy()
            assert (t[f"n_{k}"] == len(g)).all()
            np.testing.assert_allclose(t[f"var_{k}"], np.var(x, axis=0, ddof=1), rtol=1e-10)
            np.testing.assert_allclose(t[f"mean_{k}"], x.mean(axis=0), rtol=1e-12)
            np.testing.assert_allclose(t[f"crb_var_{k}"], crb[k], rtol=1e-8)
            lo, hi = t[f"var_{k}_ci_low"].to_numpy(), t[f"var_{k}_ci_high"].to_numpy()
            assert np.all(lo < t[f"var_{k}"]) and np.all(t[f"var_{k}"] < hi)
            # the bias interval: Student's t, recomputed
            half = stats.t.ppf(0.975, len(g) - 1) * x.std(axis=0, ddof=1) / np.sqrt(len(g))
            bias = x.mean(axis=0) - study.model.nominal
            np.testing.assert_allclose(t[f"bias_{k}_ci_low"], bias - half, rtol=1e-9)
            np.testing.assert_allclose(t[f"bias_{k}_ci_high"], bias + half, rtol=1e-9)
        lo, hi = t["mse_ratio_ci_low"].to_numpy(), t["mse_ratio_ci_high"].to_numpy()
        assert np.all(lo <= t["mse_ratio"]) and np.all(t["mse_ratio"] <= hi)


def test_variance_md_titles_state_the_real_trial_counts(chain, study):
    """The small study has paper_trials = 4: its table must not be titled 'Ten trials'."""
    md = (chain.table_dir / "variance.md").read_text()
    titles = [ln for ln in md.splitlines() if ln.startswith("###")]
    assert len(titles) == 4, titles            # two sets per estimator
    if study.trials.paper_trials != 10:
        assert "Ten trials" not in titles[0], titles[0]
    assert f"{study.trials.paper_trials} PRBS and {study.trials.paper_trials} optimal" in md


def test_table_cli_reproduces_the_table(capsys, chain, tmp_path):
    out = tmp_path / "table"
    rc, stdout, err = run_cli(capsys, "table", SMALL, "--out", out, "--results", chain.root)
    assert rc == 0, err
    assert json.loads(stdout) == json.loads(json.dumps(to_jsonable(chain.facts)))
    assert filecmp.cmp(out / "variance.csv", chain.table_dir / "variance.csv", shallow=False)
    assert_png(out / "variance.png")


def test_table_findings_match_the_table(chain):
    v = pd.read_csv(chain.table_dir / "variance.csv")
    assert sorted(chain.facts) == ["linear", "nonlinear"]
    for kind, sets in chain.facts.items():
        for set_name, f in sets.items():
            t = v[(v["table"] == set_name) & (v["estimator"] == kind)]
            assert f["n_parameters"] == len(NAMES)
            assert f["lower_variance"] == int((t["ratio"] < 1).sum())
            assert f["median_ratio"] == pytest.approx(float(np.median(t["ratio"])), rel=1e-12)
            assert f["lower_mse"] == int((t["mse_ratio"] < 1).sum())
            assert f["significantly_lower_mse"] == int((t["mse_ratio_ci_high"] < 1).sum())
            inside = (t["bias_optimal_ci_low"] <= 0) & (t["bias_optimal_ci_high"] >= 0)
            assert f["bias_not_significant_optimal"] == int(inside.sum())
    md = (chain.table_dir / "variance.md").read_text()
    assert "## The nonlinear estimator" in md and "## The linear estimator" in md
    assert_png(chain.table_dir / "estimators.png")


def test_stage_order_errors_exit_2(capsys, tmp_path):
    """trials before design / table before trials: exit 2 naming the missing file."""
    root = tmp_path / "empty"
    rc, _, err = run_cli(capsys, "trials", SMALL, "--workers", "1", "--results", root)
    assert rc == 2
    assert "input.csv" in error_line(err)
    rc, _, err = run_cli(capsys, "table", SMALL, "--results", root)
    assert rc == 2
    assert "estimates.csv" in error_line(err)


# ------------------------------------------------------------------ the labs' baselines
def test_design_scores_lab_baselines_at_their_largest_feasible_amplitude(design_check, study,
                                                                         u_prbs):
    """prts.csv / multisine.csv: the study's signals, scaled until the first of the input box
    and the output limits binds (recomputed here from the model outputs), and their trace F."""
    from oed.experiment.signals import multisine, prts

    s, at, d = design_check.s, design_check.at, study.design
    p, m = study.lab_baselines.prts, study.lab_baselines.multisine
    raw = {"prts": prts(study.N, 1.0, p.clock_period, p.register_digits, p.seed),
           "multisine": multisine(study.N, study.T, m.f_min, m.f_max, m.crest_iterations)}
    assert set(s["lab_baselines"]) == set(LAB)
    for k in LAB:
        u = pd.read_csv(design_check.history_path.parent / f"{k}.csv")["u"].to_numpy()
        y0 = at.outputs(raw[k])
        alphas = {"input": d.input_limit / np.max(np.abs(raw[k]))}
        alphas.update({n: d.output_limits[n] / np.max(np.abs(y0[:, j]))
                       for j, n in enumerate(OUTPUTS)})
        binding = min(alphas, key=alphas.get)
        np.testing.assert_allclose(u, alphas[binding] * raw[k], rtol=1e-12, atol=0)
        b = s["lab_baselines"][k]
        assert b["binding"] == binding
        y = at.outputs(u)
        assert np.max(np.abs(u)) <= d.input_limit * (1 + 1e-12)
        for j, n in enumerate(OUTPUTS):
            assert np.max(np.abs(y[:, j])) <= d.output_limits[n] * (1 + 1e-9), (k, n)
        tr = float(np.trace(at.fim(u)))
        assert b["trace_F"] == pytest.approx(tr, rel=1e-9)
        assert b["ratio"] == pytest.approx(tr / design_check.trF0, rel=1e-9)
        assert b["ratio_optimal_vs"] == pytest.approx(design_check.trF / tr, rel=1e-9)
        assert b["crest_factor"] == pytest.approx(np.max(np.abs(u)) / np.sqrt(np.mean(u**2)))
        # the design beats both on its own criterion
        assert b["ratio_optimal_vs"] > 1.0
    assert_png(design_check.history_path.parent / "baselines.png")


def test_lab_baselines_in_trials_and_table(chain, study, maps):
    """The variance table's lab-baseline columns, recomputed from estimates.csv."""
    v = pd.read_csv(chain.table_dir / "variance.csv")
    est = pd.read_csv(chain.trials_dir / "estimates.csv")
    tru = study.theta_true
    kind = "nonlinear"
    v = v[v["estimator"] == kind]
    for k in LAB:
        u = pd.read_csv(chain.design_dir / f"{k}.csv")["u"].to_numpy()
        crb = np.diag(np.diag(tru) @ np.linalg.inv(fim_of(kind, maps, tru, u)) @ np.diag(tru))
        for set_name in ("paper", "montecarlo"):
            t = v[v["table"] == set_name]
            g = est[(est["set"] == set_name) & (est["input"] == k) & est["converged"]
                    & (est["estimator"] == kind)]
            x = g[NAMES].to_numpy()
            np.testing.assert_allclose(t[f"var_{k}"], np.var(x, axis=0, ddof=1), rtol=1e-10)
            np.testing.assert_allclose(t[f"ratio_optimal_vs_{k}"], t["var_optimal"] / t[f"var_{k}"],
                                       rtol=1e-12)
            np.testing.assert_allclose(t[f"crb_var_{k}"], crb, rtol=1e-8)
            f = chain.facts[kind][set_name]["lab_baselines"][k]
            assert f["optimal_lower_variance"] == int((t["var_optimal"] < t[f"var_{k}"]).sum())
    # the existing PRBS / u* trials are unchanged by adding inputs: seeds are per input
    seeds = est.groupby("input")["seed"].apply(set)
    assert not set.intersection(*seeds.tolist())


def test_table_counts_fits_at_a_bound_and_the_design_bound(chain, study, maps, u_prbs):
    """at_bound_K / fits_at_bound_K recounted from estimates.csv in ln|theta| against the
    model's box; design_bound_var_K = diag(diag(theta_hat) F^-1 diag(theta_hat)) of the
    independent maps at the design's theta (prelim/theta_hat.json)."""
    v = pd.read_csv(chain.table_dir / "variance.csv")
    est = pd.read_csv(chain.trials_dir / "estimates.csv")
    hat = theta_vec(read_json(chain.prelim_dir / "theta_hat.json")["theta"])
    lo, hi = np.log(np.abs(study.model.lower)), np.log(np.abs(study.model.upper))
    width = np.abs(hi - lo)
    signals = {"prbs": u_prbs, **{k: pd.read_csv(chain.design_dir / f)["u"].to_numpy()
                                  for k, f in (("optimal", "input.csv"), ("prts", "prts.csv"),
                                               ("multisine", "multisine.csv"))}}
    for k, u in signals.items():
        design = np.diag(np.diag(hat) @ np.linalg.inv(maps.at(hat).fim(u)) @ np.diag(hat))
        for (kind, set_name), t in v.groupby(["estimator", "table"]):
            np.testing.assert_allclose(t[f"design_bound_var_{k}"], design, rtol=1e-8)
            g = est[(est["estimator"] == kind) & (est["set"] == set_name) & (est["input"] == k)]
            x = np.log(np.abs(g[NAMES].to_numpy()))
            hit = (np.abs(x - lo) <= 1e-6 * width) | (np.abs(x - hi) <= 1e-6 * width)
            assert t[f"at_bound_{k}"].tolist() == hit.sum(axis=0).tolist()
            assert (t[f"fits_{k}"] == len(g)).all()
            f = chain.facts[kind][set_name]["inputs"][k]
            assert f["fits_at_bound"] == int(hit.any(axis=1).sum())
            assert f["fits_at_bound_fraction"] == pytest.approx(f["fits_at_bound"] / len(g))
    for kind, sets in chain.facts.items():
        for set_name, f in sets.items():
            t = v[(v["table"] == set_name) & (v["estimator"] == kind)]
            lowest = np.all([t["var_optimal"] < t[f"var_{k}"] for k in ("prbs", *LAB)], axis=0)
            assert f["optimal_lower_variance_than_all"] == int(lowest.sum())
    assert_png(chain.table_dir / "inputs.png")


# ------------------------------------------------------------------ the robot's input file
def test_robot_input_is_the_zero_order_hold_of_u_star(chain, study):
    import hashlib

    d = chain.design_dir
    u = pd.read_csv(d / "input.csv")["u"].to_numpy()
    r = pd.read_csv(d / "robot_input.csv")
    side = read_json(d / "robot_input.json")
    rate = study.robot_rate
    assert rate == 1000.0
    per = round(study.T * rate)
    assert list(r.columns) == ["t", "u"] and len(r) == study.N * per
    np.testing.assert_allclose(r["t"], np.arange(len(r)) / rate, rtol=0, atol=1e-12)
    # each robot sample j holds the design sample k with k T <= t_j < (k + 1) T
    k = np.floor(r["t"].to_numpy() / study.T + 1e-9).astype(int)
    np.testing.assert_array_equal(r["u"].to_numpy(), u[k])
    assert side["sample_time"] == pytest.approx(1 / rate)
    assert side["units"] == {"t": "s", "u": "Nm"}
    assert side["study"]["name"] == study.name and side["model"]["name"] == study.model.name
    np.testing.assert_allclose(theta_vec(side["theta"]), theta_vec(chain.design["theta"]),
                               rtol=1e-15)
    assert side["design"]["ratio"] == chain.design["ratio"]
    assert side["sha256"] == hashlib.sha256((d / "robot_input.csv").read_bytes()).hexdigest()


def test_robot_rate_not_a_multiple_of_1_over_T_is_a_config_error(capsys, tmp_path):
    data = yaml.safe_load(SMALL.read_text())
    data["model"] = str(MODEL)
    data["robot"] = {"rate": 1234.5}
    path = tmp_path / "bad_rate.yaml"
    path.write_text(yaml.safe_dump(data))
    rc, _, err = run_cli(capsys, "design", path, "--theta", "nominal", "--no-qcqp",
                         "--out", tmp_path / "d")
    assert rc == 2
    line = error_line(err)
    assert str(path) in line and "robot.rate" in line and "1234.5" in line


# ------------------------------------------------------------------ Dask
def test_trials_on_a_dask_cluster_are_byte_identical_to_the_process_pool(capsys, chain, tmp_path):
    """`oed trials --scheduler ADDRESS` against a running cluster (a LocalCluster started
    here, as a hand-started `dask scheduler` + `dask worker` would be) writes the same
    estimates.csv, byte for byte, as the process pool of the chain."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as cluster:
        rc, stdout, err = run_cli(capsys, "trials", SMALL, "--scheduler", cluster.scheduler_address,
                                  "--results", chain.root, "--out", tmp_path / "dask")
    assert rc == 0, err
    assert filecmp.cmp(tmp_path / "dask" / "estimates.csv", chain.trials_dir / "estimates.csv",
                       shallow=False)


def test_prelim_on_a_local_dask_cluster_of_one_worker_is_byte_identical(capsys, chain, tmp_path,
                                                                       monkeypatch):
    """OED_SCHEDULER=local: a LocalCluster of --workers 1, the same files as the pool."""
    pytest.importorskip("distributed")
    monkeypatch.setenv("OED_SCHEDULER", "local")
    rc, stdout, err = run_cli(capsys, "prelim", SMALL, "--workers", "1",
                              "--results", tmp_path / "res")
    assert rc == 0, err
    for f in ("trials.csv", "estimates.csv", "theta_hat.json"):
        assert filecmp.cmp(tmp_path / "res" / "small" / "prelim" / f, chain.prelim_dir / f,
                           shallow=False), f


def test_unreachable_scheduler_exits_2(capsys, chain, tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setenv("OED_SCHEDULER_TIMEOUT", "2s")
    rc, _, err = run_cli(capsys, "trials", SMALL, "--scheduler", "tcp://127.0.0.1:9",
                         "--results", chain.root, "--out", tmp_path / "x")
    assert rc == 2
    assert "tcp://127.0.0.1:9" in error_line(err)
    assert not (tmp_path / "x").exists()
