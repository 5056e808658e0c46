"""No QP backend returns a non-finite step; breakdowns are named and retried.

* the dual solver names non-finite data, rows infeasible within the box (checked
  against a Farkas bound computed here) and overflowing multipliers, and never
  iterates on a NaN;
* every backend refuses non-finite QP data before solving, and a backend result
  that is not finite is never passed on (a fallback solves instead);
* qpOASES recovers from a failed hot start by a cold start: on the reference study
  in the paper's setting (N = 150, where the old hot start broke down after four
  iterations) and on the two-segment standing model pushed at the pelvis
  (tests/data/standing_pelvis.yaml, where qpOASES reported success with a NaN
  solution) its iterates are those of the dual backend;
* a short design with every backend and the criteria T, D and A on the standing
  model and the shipped studies takes only finite steps.
"""
import dataclasses
import logging
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linprog

from oed.app.config import load_study
from oed.design import SCPOptions, build_problem, successive_qp
from oed.design.qp import subproblem
from oed.design.qp.dual import DualQPFailure, dual_active_set
from oed.design.qp.subproblem import QP_BACKENDS, QPFailure, SubproblemSolver
from oed.experiment.setup import Experiment

ROOT = Path(__file__).resolve().parents[1]
STANDING = ROOT / "tests" / "data" / "standing_pelvis_study.yaml"
BACKENDS = list(QP_BACKENDS)


def _random_qp(seed=0, N=40, m=6):
    rng = np.random.default_rng(seed)
    g = rng.standard_normal(N)
    A = rng.standard_normal((m, N))
    A /= np.linalg.norm(A, axis=1)[:, None]
    return g, 1e-2, -np.ones(N), np.ones(N), A, rng.uniform(0.05, 0.3, m)


# ---------------------------------------------------------------- the dual solver alone
def test_dual_names_rows_infeasible_within_the_box():
    g, rho, l, u, A, b = _random_qp()
    # row 0 asks for A_0 d <= b_0 below its minimum over the box, -||A_0||_1 (Farkas)
    b[0] = -np.abs(A[0]).sum() - 0.1
    with pytest.raises(DualQPFailure, match="infeasible within the box"):
        dual_active_set(g, rho, l, u, A, b, max_iter=10_000)
    # a feasible neighbour is solved (the detection is not a false alarm)
    b[0] = -np.abs(A[0]).sum() + 0.05
    d, mu, _ = dual_active_set(g, rho, l, u, A[:1], b[:1])
    assert A[0] @ d <= b[0] + 1e-10 and np.all(np.isfinite(mu))


@pytest.mark.parametrize("seed", range(12))
def test_dual_infeasibility_agrees_with_an_lp(seed):
    """Rows that are only jointly infeasible: the dual raises exactly when an LP
    (scipy's HiGHS, on the feasibility problem) finds no point in the box."""
    rng = np.random.default_rng(100 + seed)
    N, m = 20, 5
    A = rng.standard_normal((m, N))
    A /= np.linalg.norm(A, axis=1)[:, None]
    b = -np.abs(A).sum(axis=1) * rng.uniform(0.2, 0.6, m)    # each row alone is feasible
    g = rng.standard_normal(N)
    lp = linprog(np.zeros(N), A_ub=A, b_ub=b, bounds=[(-1, 1)] * N, method="highs")
    if lp.status == 2:
        with pytest.raises(DualQPFailure, match="infeasible within the box"):
            dual_active_set(g, 1e-2, -np.ones(N), np.ones(N), A, b, max_iter=10_000)
    else:
        assert lp.status == 0
        d, mu, _ = dual_active_set(g, 1e-2, -np.ones(N), np.ones(N), A, b, max_iter=10_000)
        assert np.all(A @ d <= b + 1e-10) and np.all(np.isfinite(d))


@pytest.mark.parametrize("what", ["g", "A", "b", "rho"])
def test_dual_names_non_finite_data(what):
    g, rho, l, u, A, b = _random_qp()
    data = dict(g=g, rho=rho, l=l, u=u, A=A, b=b)
    if what == "rho":
        data["rho"] = np.nan
    else:
        data[what] = data[what].copy()
        data[what].flat[0] = np.nan
    with pytest.raises(DualQPFailure, match="non-finite data"):
        dual_active_set(**data)


def test_dual_names_overflowing_multipliers():
    g, rho, l, u, A, b = _random_qp()
    with pytest.raises(DualQPFailure, match="overflow|non-finite"):
        dual_active_set(g, rho, l, u, A, b, mu0=np.full(A.shape[0], 1e308))


def test_dual_newton_step_names_a_singular_system():
    """The Newton system is factorized by LAPACK directly: a system that is not positive
    definite (an overflowing row product) raises a named failure, never a NaN step; a
    regular one is the solution of the regularized system."""
    from oed.design.qp.dual import _newton_step
    rng = np.random.default_rng(8)
    A = rng.standard_normal((4, 12))
    c = rng.standard_normal(4)
    free, rows = np.ones(12, bool), np.ones(4, bool)
    step = _newton_step(A, c, 0.5, free, rows)
    M = A @ A.T / 0.5
    M[np.diag_indices(4)] += max(1e-13 * np.trace(M) / 4, 1e-10 / 0.5)
    np.testing.assert_allclose(step, np.linalg.solve(M, c), rtol=1e-12)
    with pytest.raises(DualQPFailure, match="singular Newton system"), \
            np.errstate(over="ignore", invalid="ignore"):
        _newton_step(np.full((2, 3), 1e200), np.ones(2), 1.0, np.ones(3, bool), np.ones(2, bool))


# ---------------------------------------------------------------- every backend
def _one_row_qp(N=30, offset=0.1):
    """g, rho, lbd, ubd and one fixed row sum(d) / sqrt(N) >= sqrt(N) + offset - 1
    (infeasible in the box [-1, 1] for offset > 1, whose maximum of the row is sqrt(N))."""
    rng = np.random.default_rng(3)
    A = np.ones((1, N)) / np.sqrt(N)
    lo = np.array([np.sqrt(N) + offset - 1.0])
    return A, (rng.standard_normal(N), 1e-2, -np.ones(N), np.ones(N), (lo, np.array([np.inf])))


@pytest.mark.parametrize("solver", BACKENDS)
def test_every_backend_refuses_non_finite_data(solver):
    A, (g, rho, lbd, ubd, fixed) = _one_row_qp()
    g = g.copy()
    g[4] = np.nan
    with pytest.raises(QPFailure, match="non-finite data"):
        SubproblemSolver(g.size, A, 0, solver).solve(g, rho, lbd, ubd, fixed)


@pytest.mark.parametrize("solver", ["dual", "highs", "daqp", "qpoases"])
def test_infeasible_rows_fail_with_a_reason_and_no_nan(solver):
    A, args = _one_row_qp(offset=1.5)
    qp = SubproblemSolver(A.shape[1], A, 0, solver)
    with pytest.raises(QPFailure) as exc:
        qp.solve(*args)
    assert "nan" not in str(exc.value).lower()
    if solver == "dual":
        assert "infeasible within the box" in str(exc.value)
    # the same solver goes on to solve a feasible QP (qpOASES: from a cold start)
    A, args = _one_row_qp(offset=0.5)
    d = qp.solve(*args)
    assert np.all(np.isfinite(d)) and (A @ d)[0] >= args[4][0][0] - 1e-7


def test_a_non_finite_dual_result_falls_back(monkeypatch, caplog):
    """A dual result with a NaN is never used: DAQP solves the QP, and the log says why."""
    A, args = _one_row_qp(offset=0.5)
    ref = SubproblemSolver(A.shape[1], A, 0, "daqp").solve(*args)

    def broken(g, rho, l, u, A, b, mu0=None, **kw):
        return np.full(g.size, np.nan), np.zeros(A.shape[0]), 1
    monkeypatch.setattr(subproblem, "dual_active_set", broken)
    qp = SubproblemSolver(A.shape[1], A, 0, "dual")
    with caplog.at_level(logging.INFO, logger="oed.design.qp.subproblem"):
        d = qp.solve(*args)
    assert np.max(np.abs(d - ref)) < 1e-9
    assert qp.stats["fallbacks"] == 1
    assert any("dual: non-finite solution; daqp solved" in r.getMessage() for r in caplog.records)


class _FailingOnce:
    """Stands in for a qpOASES instance whose hot start breaks down."""

    def __call__(self, **kw):
        return {"x": np.zeros(kw["g"].size)}

    def stats(self):
        return {"success": False, "return_status": "Abnormal termination due to Cholesky "
                "factorisation.", "iter_count": 0}


def test_qpoases_restarts_cold_after_a_failed_hot_start(caplog):
    A, args = _one_row_qp(offset=0.5)
    qp = SubproblemSolver(A.shape[1], A, 0, "qpoases")
    d0 = qp.solve(*args)
    qp._hot._solver = _FailingOnce()
    with caplog.at_level(logging.INFO, logger="oed.design.qp.subproblem"):
        d = qp.solve(*args)
    assert np.max(np.abs(d - d0)) < 1e-9
    assert qp.stats["restarts"] == 1 and qp.stats["cold_starts"] == 2
    assert any("Cholesky" in r.getMessage() and "cold start" in r.getMessage()
               for r in caplog.records)


# ---------------------------------------------------------------- qpOASES in a design
def _problem(study):
    exp = Experiment.from_study(study)
    at = exp.maps.at(study.model.nominal)
    return build_problem(at, study.design, exp.baseline())


def _reference_at(tmp_path, N):
    """The reference study at N samples (autocorrelation lags up to N / 2)."""
    text = (ROOT / "studies" / "priess2015.yaml").read_text()
    text = text.replace("model: ../models/", f"model: {ROOT / 'models'}/")
    text = re.sub(r"\bN: 300\b", f"N: {N}", text).replace("max_lag: 150", f"max_lag: {N // 2}")
    path = tmp_path / f"priess2015_{N}.yaml"
    path.write_text(text)
    return load_study(path)


def _runs(problem, options):
    """qpOASES and the dual backend with ``options(solver)``."""
    return {s: successive_qp(problem, options(s)) for s in ("qpoases", "dual")}


def _same_iterates(runs, iterations):
    q, d = runs["qpoases"], runs["dual"]
    assert q.status == "max_iterations" and q.iterations == iterations, q.status
    assert np.max(np.abs(q.u - d.u)) < 1e-6
    assert q.ratio == pytest.approx(d.ratio, rel=1e-8)
    assert [r["J"] for r in q.history] == pytest.approx([r["J"] for r in d.history], rel=1e-8)


@pytest.mark.slow
def test_qpoases_in_the_papers_setting_on_the_reference_study(tmp_path):
    """SCPOptions.paper(solver="qpoases") at N = 150: six iterations, as the dual's."""
    runs = _runs(_problem(_reference_at(tmp_path, 150)),
                 lambda s: SCPOptions.paper(solver=s, max_iterations=6))
    _same_iterates(runs, 6)


def test_qpoases_on_the_standing_model():
    """With the study's own options qpOASES reported success with a NaN step on this
    model (D criterion) at the third iteration; a cold start recovers."""
    study = load_study(STANDING)
    runs = _runs(_problem(study), lambda s: dataclasses.replace(
        SCPOptions.from_config(study.design, solver=s), max_iterations=5))
    _same_iterates(runs, 5)


# ---------------------------------------------------------------- finite steps everywhere
def _small(path, N=60):
    study = load_study(path)
    if study.N == N:
        return study
    return dataclasses.replace(study, N=N, design=dataclasses.replace(
        study.design, max_lag=min(study.design.max_lag, N // 2)))


SWEEP = {"standing_pelvis": STANDING, "small": ROOT / "tests" / "data" / "small.yaml",
         "standing_balance": ROOT / "studies" / "standing_balance.yaml",
         "seated_trunk": ROOT / "studies" / "seated_trunk.yaml"}


@pytest.fixture(scope="module")
def experiments():
    out = {}
    for name, path in SWEEP.items():
        study = _small(path)
        exp = Experiment.from_study(study)
        out[name] = (study, exp, exp.maps.at(study.model.nominal))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("criterion", ["T", "D", "A"])
@pytest.mark.parametrize("name", list(SWEEP))
def test_no_backend_takes_a_non_finite_step(experiments, name, criterion, monkeypatch):
    study, exp, at = experiments[name]
    design = dataclasses.replace(study.design, criterion=criterion)
    problem = build_problem(at, design, exp.baseline())
    steps = []
    solve = SubproblemSolver.solve

    def recording(self, *a, **k):
        d = solve(self, *a, **k)
        steps.append(d)
        return d
    monkeypatch.setattr(SubproblemSolver, "solve", recording)
    for solver in BACKENDS:
        steps.clear()
        opt = dataclasses.replace(SCPOptions.from_config(design, solver=solver), max_iterations=2)
        r = successive_qp(problem, opt)
        assert steps and all(np.all(np.isfinite(d)) for d in steps), solver
        assert np.all(np.isfinite(r.u)) and np.isfinite(r.ratio), solver
        assert r.iterations >= 1, (solver, r.status)
