"""The Ipopt baseline on the nonlinear output limits: its rows, their Jacobian, its design."""
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from oed.app.config import load_study
from oed.design import QCQPOptions, build_problem, solve_qcqp
from oed.design.qcqp import trajectory_for
from oed.experiment.setup import Experiment
from oed.experiment.subject import VirtualSubject

SMALL = Path(__file__).parent / "data" / "small.yaml"     # N = 60, the reference limits


@pytest.fixture(scope="module")
def small():
    study = load_study(SMALL)
    exp = Experiment.from_study(study)
    return study, exp, exp.maps.at(study.model.nominal)


@pytest.fixture(scope="module")
def problem(small):
    study, exp, at = small
    return build_problem(at, study.design, exp.baseline())


@pytest.fixture(scope="module")
def solved(problem):
    """A few Ipopt iterations (the iterates stay feasible on the rows; 39 to converge)."""
    return solve_qcqp(problem, QCQPOptions(max_iterations=20, rounds=2))


def _input(problem, seed=3):
    rng = np.random.default_rng(seed)
    return 7.0 * np.tanh(rng.standard_normal(problem.N))


def test_constraint_jacobian_matches_finite_differences(problem):
    traj = trajectory_for(problem)
    u = _input(problem)
    v, J = traj.jacobian(u)
    assert J.shape == (traj.m, problem.N) and v.shape == (traj.m,)
    # the Jacobian Ipopt is given (the NLP's CasADi expression) is the same matrix
    x = ca.MX.sym("u", problem.N)
    vals, Jx = traj.casadi_jacobian(x)
    np.testing.assert_allclose(np.array(ca.Function("j", [x], [Jx])(u)), J, rtol=0, atol=1e-12)
    eps = 1e-5
    for j in (0, 7, 31, problem.N - 1):
        du = np.zeros(problem.N)
        du[j] = eps
        fd = (traj.values(u + du) - traj.values(u - du)) / (2 * eps)
        scale = max(np.max(np.abs(J[:, j])), 1e-3)
        assert np.max(np.abs(fd - J[:, j])) <= 1e-6 * scale + 1e-9, j
    # causal: a row never depends on a later input
    for sl in traj.rows.values():
        block = J[sl]
        for i in range(0, block.shape[0], problem.N):
            assert np.max(np.abs(np.triu(block[i:i + problem.N], 1))) == 0.0


def test_rows_follow_the_exact_delay_subject(problem):
    """The rows (Pade delay, 10 ms RK4) against the virtual subject (exact delay, 1 ms)."""
    traj = trajectory_for(problem)
    u = _input(problem)
    vs = VirtualSubject(problem.maps_at.maps.model, problem.maps_at.theta, problem.maps_at.maps.T)
    clean, peak = vs.simulate_clean(u)
    v = traj.values(u)
    outputs = list(vs.model.outputs)
    for name, sl in traj.rows.items():
        at_samples = v[sl][-problem.N:]
        ref = clean[:, outputs.index(name)]
        assert np.max(np.abs(at_samples - ref)) <= 2e-3 * np.max(np.abs(ref)), name
        assert np.all(np.diff(traj.points[name][-problem.N:]) > 0)
    # the fine grid sees the between-sample peak to within its overshoot bound (+ delay model)
    k = list(vs.stop_outputs).index("a1")
    grid, bound = traj.peaks(u)["a1"], traj.overshoot_bound(u)["a1"]
    assert 0.0 < bound < 1e-3
    assert peak[k] <= grid + bound + 2e-3 * peak[k]
    assert grid > np.max(np.abs(v[traj.rows["a1"]][-problem.N:])) - 1e-15


def test_ipopt_design_meets_the_nonlinear_limits_on_the_subject(problem, solved):
    res = solved
    assert res.nonlinear is not None and res.nonlinear["rows"] > 4 * problem.N
    assert res.status in ("Solve_Succeeded", "Maximum_Iterations_Exceeded"), res.status
    assert res.iterations <= 40
    # checked as the successive QP's designs are: the virtual subject, 1 ms peaks
    assert max(res.max_violation.values()) <= 1e-6, res.max_violation
    state = problem.nonlinear.evaluate(res.u)
    for name, limit in problem.nonlinear.limits.items():
        assert state.peak[name] <= limit + 1e-6, name
    assert np.max(np.abs(res.u)) <= problem.constraints.box.limit
    assert res.ratio > 1.5
    assert res.outputs["a1"]["checked_on"] == "nonlinear"


def test_linear_rows_without_the_nonlinear_check(small):
    study, exp, at = small
    p = build_problem(at, study.design, exp.baseline(), nonlinear=False)
    res = solve_qcqp(p, QCQPOptions(max_iterations=5))
    assert res.nonlinear is None and res.iterations <= 5
