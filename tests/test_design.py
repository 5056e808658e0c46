"""The successive convex QP, its subproblem, the QCQP baseline and the criteria loop."""
from pathlib import Path

import numpy as np
import pytest

from oed.app.config import ConfigError, load_study
from oed.design import (InfeasibleStartError, SCPOptions, build_problem, scaled_baseline,
                        solve_qcqp, successive_qp)
from oed.experiment.setup import Experiment
from oed.experiment.signals import autocorr

SMALL = Path(__file__).parent / "data" / "small.yaml"


@pytest.fixture(scope="module")
def small():
    study = load_study(SMALL)
    exp = Experiment.from_study(study)
    at = exp.maps.at(study.model.nominal)
    return study, exp, at


def _problem(small, criterion=None, nonlinear=None):
    study, exp, at = small
    return build_problem(at, study.design, exp.baseline(), criterion, nonlinear=nonlinear)


def _run(problem, paper=False, **kw):
    iterates = []
    opts = SCPOptions.paper(max_iterations=60, **kw) if paper else SCPOptions(max_iterations=60, **kw)
    res = successive_qp(problem, opts, progress=lambda row, u: iterates.append(u.copy()))
    return res, iterates


@pytest.fixture(scope="module")
def paper_runs(small):
    """The paper's setting (fixed 0.5 Nm bound, E_stop = 1e-3) with every QP backend.

    On the linear output limits: the backends solve the same QPs only there (the
    nonlinear check's rejections depend on the last digits of each step).
    """
    out = {}
    for solver in ("dual", "highs", "daqp", "qpoases", "osqp"):
        problem = _problem(small, nonlinear=False)
        out[solver] = (problem, *_run(problem, paper=True, solver=solver))
    return out


@pytest.mark.parametrize("solver", ["dual", "highs", "daqp", "qpoases", "osqp"])
def test_scp_monotone_and_feasible(paper_runs, solver):
    problem, res, iterates = paper_runs[solver]
    J = np.array([row["J"] for row in res.history])
    assert res.status == "converged"
    assert np.all(np.diff(J) <= 0.0), "J increased"
    assert res.ratio > 1.5
    for u in iterates:                       # every accepted iterate, true autocorrelation too
        assert problem.max_violation(u) == 0.0
        assert np.max(np.abs(autocorr(u, 30) - autocorr(problem.u0, 30))) <= 0.1
        assert np.max(np.abs(u)) <= 8.0
    steps = np.abs(np.diff(np.vstack([problem.u0] + iterates), axis=0)).max(axis=1)
    assert np.all(steps <= 0.5 + 1e-12)      # Eq. 9
    # the history's trace F is the recomputed one
    assert res.history[-1]["trace_F"] == pytest.approx(np.trace(problem.fim(res.u)), rel=1e-12)


@pytest.mark.parametrize("solver", ["dual", "highs", "daqp", "osqp"])
def test_backends_reproduce_qpoases_in_the_paper_setting(paper_runs, solver):
    """Same iterations and the same design as the qpOASES path (to the QP accuracy)."""
    _, ref, _ = paper_runs["qpoases"]
    _, res, _ = paper_runs[solver]
    assert res.iterations == ref.iterations
    tol = 1e-4 if solver == "osqp" else 1e-6      # OSQP: ADMM accuracy, margin 1e-5
    assert res.ratio == pytest.approx(ref.ratio, rel=tol)
    assert np.max(np.abs(res.u - ref.u)) < (1e-3 if solver == "osqp" else 1e-5)


@pytest.mark.slow
def test_optimality_stop_and_adaptive_step_go_further(small, paper_runs):
    """The default (adaptive bound, optimality stop) ends at a stationary point past the paper's stop."""
    problem = _problem(small)
    res, iterates = _run(problem, warm_start="none")
    _, paper, _ = paper_runs["dual"]
    assert res.status == "converged"
    assert res.optimality < 1e-6
    assert res.ratio > paper.ratio
    J = np.array([row["J"] for row in res.history])
    assert np.all(np.diff(J) <= 0.0)
    for u in iterates:
        assert problem.max_violation(u) == 0.0
    steps = np.abs(np.diff(np.vstack([problem.u0] + iterates), axis=0)).max(axis=1)
    assert steps.max() > 0.5 + 1e-9                # the bound grew ...
    assert np.all(steps <= 4.0 * (1 + 1e-12))      # ... but never past max_step_bound
    bounds = [row["step_bound"] for row in res.history[1:]]
    assert all(b in (0.5 * 2.0 ** k for k in range(-30, 4)) for b in bounds)


def test_bad_stop_rule():
    with pytest.raises(ValueError, match="unknown stop rule 'sometime'"):
        SCPOptions(stop_rule="sometime")


def test_linearization_majorizes_T_criterion(small):
    problem = _problem(small)
    rng = np.random.default_rng(3)
    u = problem.u0 + rng.uniform(-1, 1, problem.N)
    J, g, _ = problem.objective_and_gradient(u)
    # gradient against central differences
    eps = 1e-4
    idx = rng.choice(problem.N, 8, replace=False)
    for k in idx:
        e = np.zeros(problem.N)
        e[k] = eps
        fd = (problem.objective(u + e) - problem.objective(u - e)) / (2 * eps)
        assert fd == pytest.approx(g[k], rel=1e-6, abs=1e-6 * np.abs(g).max())
    # J concave: the linearization is a global upper bound (majorizer), with a positive gap
    for _ in range(20):
        d = rng.uniform(-0.5, 0.5, problem.N)
        gap = J + g @ d - problem.objective(u + d)
        assert gap >= -1e-9 * abs(J)
    d = rng.uniform(-0.5, 0.5, problem.N)
    assert J + g @ d - problem.objective(u + d) > 0


@pytest.mark.slow
def test_qcqp_baseline_is_feasible_and_improves(small):
    problem = _problem(small, nonlinear=False)   # the nonlinear rows: test_qcqp_nonlinear.py
    q = solve_qcqp(problem)
    assert q.status == "Solve_Succeeded"
    assert max(q.max_violation.values()) == 0.0
    assert q.ratio > 1.5


def test_scaled_baseline(small):
    problem = _problem(small)
    sb = scaled_baseline(problem)
    assert sb["alpha"] > 1.0
    scaled = sb["alpha"] * problem.u0
    assert problem.constraints.max_violation(scaled) <= 1e-12
    # the binding constraint is exactly active after scaling
    rep = problem.constraints.report(scaled)[sb["binding"]]
    assert rep["max_abs"] == pytest.approx(rep["bound"], rel=1e-12)
    assert sb["trace_F"] == pytest.approx(sb["alpha"] ** 2 * np.trace(problem.fim(problem.u0)),
                                          rel=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("crit", ["D", "A"])
def test_other_criteria_decrease_true_criterion(small, crit):
    problem = _problem(small, crit)
    res, iterates = _run(problem)
    J = np.array([row["J"] for row in res.history])
    assert len(J) > 2
    assert np.all(np.diff(J) <= 0.0)
    assert J[-1] < J[0]
    for u in iterates:
        assert problem.max_violation(u) == 0.0
    assert problem.criterion.value(problem.fim(res.u)) == pytest.approx(res.J, rel=1e-12)


def test_infeasible_start_names_the_constraint(small):
    study, exp, at = small
    from dataclasses import replace
    design = replace(study.design, output_limits={**study.design.output_limits, "a1": 0.1})
    problem = build_problem(at, design, exp.baseline())
    with pytest.raises(InfeasibleStartError, match=r"'a1' constraint by 0\.12"):
        successive_qp(problem)


def test_bad_solver_name(small, tmp_path):
    problem = _problem(small)
    with pytest.raises(ValueError, match="unknown QP solver 'cplex'.*qpoases"):
        successive_qp(problem, SCPOptions(solver="cplex"))
    text = SMALL.read_text().replace("solver: qpoases", "solver: cplex").replace(
        "../../models", str(SMALL.parent.parent.parent / "models"))
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match=r"bad\.yaml: field 'design\.solver'.*'cplex'"):
        load_study(bad)


#: A compliant subject (the reference study's theta_hat of its drawn subject): its optimal
#: input rides the autocorrelation band, which the linearized QP rows follow tangentially.
COMPLIANT = np.array([-488.408, -506.501, -116.908, -120.400, 4.10886, 1.55562, 0.138333,
                      0.219289, 0.250665, 0.0627942, 0.127793])


@pytest.mark.slow
def test_band_second_order_correction_keeps_the_step(small):
    """On the band edge the QP's linear rows let a step leave the true band by O(d^2); the
    second-order correction keeps the step radius from collapsing (before it: 67 shrinks
    and 'step_too_small' at ratio 5.0 here), so the run gets close to Ipopt's QCQP."""
    from dataclasses import replace

    study, exp, _ = small
    des = replace(study.design, adaptive_step=True, stop_rule="optimality")
    problem = build_problem(exp.maps.at(COMPLIANT), des, exp.baseline(), nonlinear=False)
    res = successive_qp(problem, SCPOptions.from_config(des))
    q = solve_qcqp(problem)
    assert res.status == "converged", res.status
    assert max(res.max_violation.values()) == 0.0
    assert res.ratio >= 0.9 * q.ratio, (res.ratio, q.ratio)
    assert res.shrinks <= 30
