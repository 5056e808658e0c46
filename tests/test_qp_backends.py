"""Every QP backend's step on captured subproblems, against qpOASES on the full QP.

The subproblems are captured from real runs (the small study and the reference study at
N = 300 with the paper's T criterion and sensor-only information, at several iterates; and
the reference study's own A-criterion design of the full-noise information); the reference
is today's
qpOASES path (every row in one dense active-set QP, no constraint
generation), which shares no code with the constraint-generation backends.
"""
import dataclasses
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from oed.app.config import load_study
from oed.design import SCPOptions, build_problem, successive_qp
from oed.design.qp import dual as dualqp
from oed.design.qp.dual import DualQPFailure, dual_active_set
from oed.design.qp.subproblem import QP_BACKENDS, SubproblemSolver
from oed.experiment.setup import Experiment

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "tests" / "data" / "small.yaml"
REFERENCE = ROOT / "studies" / "priess2015.yaml"
CG_BACKENDS = ["dual", "highs", "daqp"]


def _capture(study_path, iterations, radius=0.5, paper=False):
    """QP data (A_fixed, g, rho, lbd, ubd, fixed, var) at the given accepted iterates;
    ``paper``: with the paper's T criterion and sensor-only information (whose steps are
    unique vertices)."""
    study = load_study(study_path)
    if paper:
        study = dataclasses.replace(study, information_noise="sensor",
                                    design=dataclasses.replace(study.design, criterion="T"))
    exp = Experiment.from_study(study)
    at = exp.maps.at(study.model.nominal)
    problem = build_problem(at, study.design, exp.baseline())
    cons = problem.constraints
    iterates = {0: problem.u0.copy()}
    successive_qp(problem, SCPOptions.paper(solver="dual", max_iterations=max(iterations),
                                            stop_tolerance=1e-12),
                  progress=lambda row, u: iterates.__setitem__(row["iteration"], u.copy()))
    live = [c for c in cons.outputs if not c.can_never_bind(cons.box.limit)]
    A_fixed = np.vstack([c.G for c in live])
    out = []
    for it in iterations:
        u = iterates[it]
        _, g, _ = problem.objective_and_gradient(u)
        lo, hi = cons.box.step_bounds(u, 1e-9)
        rows = [c.all_rows(u, radius, 1e-9) for c in live]
        out.append(dict(
            name=f"{study.name}@{it}", N=problem.N, A_fixed=A_fixed, m_var=cons.autocorr.max_lag,
            args=(g / np.abs(g).max(), 1e-3 / radius, np.maximum(lo, -radius),
                  np.minimum(hi, radius),
                  (np.concatenate([r[1] for r in rows]), np.concatenate([r[2] for r in rows])),
                  cons.autocorr.linearization(u))))
    return out


@pytest.fixture(scope="module")
def small_subproblems():
    """The small study's subproblems (cheap to capture: the fast tests use these)."""
    return _capture(SMALL, [1, 4, 8])


@pytest.fixture(scope="module")
def subproblems(small_subproblems):
    """The small study's and the reference study's (20 iterations at N = 300 to capture)."""
    return small_subproblems + _capture(REFERENCE, [6, 20], paper=True)


def _qpoases_steps(subproblems):
    return [SubproblemSolver(sp["N"], sp["A_fixed"], sp["m_var"], "qpoases").solve(*sp["args"])
            for sp in subproblems]


def _objective(args, d):
    g, rho = args[0], args[1]
    return float(g @ d + 0.5 * rho * d @ d)


def _violation(sp, d):
    g, rho, lbd, ubd, fixed, var = sp["args"]
    r_f = sp["A_fixed"] @ d
    r_v = var[0] @ d
    return max(float(np.max(lbd - d)), float(np.max(d - ubd)),
               float(np.max(np.concatenate([fixed[0] - r_f, r_f - fixed[1]]))),
               float(np.max(np.concatenate([var[1] - r_v, r_v - var[2]]))))


@pytest.fixture(scope="module")
def small_reference_steps(small_subproblems):
    return _qpoases_steps(small_subproblems)


@pytest.fixture(scope="module")
def reference_steps(subproblems):
    return _qpoases_steps(subproblems)


@pytest.mark.slow
@pytest.mark.parametrize("solver", CG_BACKENDS)
def test_cg_backends_match_qpoases(subproblems, reference_steps, solver):
    for sp, ref in zip(subproblems, reference_steps):
        qp = SubproblemSolver(sp["N"], sp["A_fixed"], sp["m_var"], solver)
        d = qp.solve(*sp["args"])
        assert np.max(np.abs(d - ref)) < 1e-8, sp["name"]
        assert _objective(sp["args"], d) == pytest.approx(_objective(sp["args"], ref),
                                                          rel=1e-8), sp["name"]
        assert _violation(sp, d) <= 1e-10, sp["name"]
        # the active rows really are few: constraint generation is not solving the full QP
        assert qp.stats["max_rows"] < sp["A_fixed"].shape[0] + sp["m_var"]


@pytest.mark.slow
def test_cg_backends_on_the_reference_a_criterion_subproblem():
    """The reference study's A criterion (iterate 6): its linearized objective is nearly
    flat along some directions (only the proximal term, rho = 2e-3 after normalizing g,
    curves them), so a solver's optimality tolerance moves its step by about tol / rho.
    Every backend reaches qpOASES's objective to 1e-8 and is feasible; the active-set
    backends (dual, DAQP) also its step to 1e-8, HiGHS's interior tolerance (1e-7) to
    1e-7 / rho."""
    (sp,) = _capture(REFERENCE, [6])
    ref = SubproblemSolver(sp["N"], sp["A_fixed"], sp["m_var"], "qpoases").solve(*sp["args"])
    rho = sp["args"][1]
    for solver in CG_BACKENDS:
        d = SubproblemSolver(sp["N"], sp["A_fixed"], sp["m_var"], solver).solve(*sp["args"])
        assert _objective(sp["args"], d) == pytest.approx(_objective(sp["args"], ref),
                                                          rel=1e-8), solver
        assert _violation(sp, d) <= 1e-10, solver
        step_tol = 1e-7 / rho if solver == "highs" else 1e-8
        assert np.max(np.abs(d - ref)) < step_tol, solver


def test_osqp_matches_qpoases(small_subproblems, small_reference_steps):
    for sp, ref in zip(small_subproblems, small_reference_steps):
        d = SubproblemSolver(sp["N"], sp["A_fixed"], sp["m_var"], "osqp").solve(*sp["args"])
        assert np.max(np.abs(d - ref)) < 1e-6, sp["name"]


def _needing_rows(subproblems, steps):
    """How many of the subproblems' steps differ from the clipped gradient step (> 1e-3)."""
    n = 0
    for sp, ref in zip(subproblems, steps):
        g, rho, lbd, ubd = sp["args"][:4]
        n += np.max(np.abs(np.clip(-g / rho, lbd, ubd) - ref)) > 1e-3
    return n


def test_small_subproblems_need_rows(small_subproblems, small_reference_steps):
    """The fast tests' set is not trivial: the clipped step violates rows in most of them."""
    assert _needing_rows(small_subproblems, small_reference_steps) >= 2


@pytest.mark.slow
def test_some_subproblem_needs_rows(subproblems, reference_steps):
    """The captured set is not trivial: the clipped step violates rows in most of them."""
    assert _needing_rows(subproblems, reference_steps) >= 3


def test_fallback_when_the_primary_fails(small_subproblems, small_reference_steps, monkeypatch):
    """A failing primary ('dual') is retried with its fallback (DAQP); the step is unchanged."""
    def broken(*a, **k):
        raise DualQPFailure("forced")
    monkeypatch.setattr("oed.design.qp.subproblem.dual_active_set", broken)
    sp, ref = small_subproblems[1], small_reference_steps[1]
    qp = SubproblemSolver(sp["N"], sp["A_fixed"], sp["m_var"], "dual")
    d = qp.solve(*sp["args"])
    assert qp.stats["fallbacks"] >= 1
    assert np.max(np.abs(d - ref)) < 1e-8


def test_every_backend_is_registered():
    assert list(QP_BACKENDS) == ["dual", "highs", "daqp", "qpoases", "osqp"]
    for name in QP_BACKENDS:
        b = QP_BACKENDS[name]
        assert b.plugin == "dual" or ca.has_conic(b.plugin)
        assert 0 < b.margin < 1e-4
        assert QP_BACKENDS.summary(name)
        if b.fallback:
            assert b.fallback in QP_BACKENDS and b.fallback != name


# ---------------------------------------------------------------- the dual solver alone
def _dense_reference(g, rho, l, u, A, b):
    """qpOASES on the dense QP (a general solver; the box and rows as given)."""
    N, m = g.size, A.shape[0]
    s = ca.conic("ref", "qpoases", {"h": ca.Sparsity.dense(N, N), "a": ca.Sparsity.dense(m, N)},
                 {"printLevel": "none"})
    r = s(h=rho * np.eye(N), g=g, a=A, lba=-np.inf * np.ones(m), uba=b, lbx=l, ubx=u)
    return np.array(r["x"]).ravel()


@pytest.mark.parametrize("seed", range(6))
def test_dual_active_set_on_random_problems(seed):
    rng = np.random.default_rng(seed)
    N, m = 80, 12
    g = rng.standard_normal(N)
    rho = 10.0 ** rng.uniform(-3, 0)
    l, u = -rng.uniform(0.1, 1.0, N), rng.uniform(0.1, 1.0, N)
    A = rng.standard_normal((m, N))
    A /= np.linalg.norm(A, axis=1)[:, None]
    b = rng.uniform(0.05, 0.5, m)                  # d = 0 is feasible
    d, mu, _ = dual_active_set(g, rho, l, u, A, b)
    ref = _dense_reference(g, rho, l, u, A, b)
    assert np.max(np.abs(d - ref)) < 1e-8
    assert np.all(mu >= 0) and np.all(A @ d <= b + 1e-10)
    assert np.all((l <= d) & (d <= u))             # the box holds exactly (clipping)
    # complementarity and stationarity on the free coordinates
    assert np.all(np.abs(mu * (A @ d - b)) <= 1e-9)
    free = (d > l) & (d < u)
    assert np.max(np.abs((g + rho * d + A.T @ mu)[free]), initial=0.0) < 1e-8


def test_dual_active_set_reports_failure():
    rng = np.random.default_rng(0)
    N, m = 60, 10
    A = rng.standard_normal((m, N))
    A /= np.linalg.norm(A, axis=1)[:, None]
    g = 50 * rng.standard_normal(N)
    with pytest.raises(DualQPFailure, match="no KKT point"):
        dual_active_set(g, 1e-3, -np.ones(N), np.ones(N), A, np.full(m, 0.01), max_iter=1)


def test_ray_search_is_exact():
    """The exact line search returns the root of the piecewise-linear derivative."""
    rng = np.random.default_rng(1)
    N = 50
    z, dz = rng.uniform(-3, 3, N), rng.standard_normal(N)
    l, u, rho = -np.ones(N), np.ones(N), 0.7
    slope0 = 2.0

    def dphi(a):
        return slope0 - rho * np.sum(dz * (np.clip(z + a * dz, l, u) - np.clip(z, l, u)))
    a = dualqp._ray_maximum(z, l, u, dz, rho, slope0, np.inf)
    assert abs(dphi(a)) < 1e-10
    assert dualqp._ray_maximum(z, l, u, dz, rho, slope0, 0.5 * a) == 0.5 * a
    # a cap beyond the root: the events past it are dropped, the root is the same
    assert dualqp._ray_maximum(z, l, u, dz, rho, slope0, 1.5 * a) == a
