"""The linear warm start: the design on the linear limits, scaled into the nonlinear ones."""
from dataclasses import replace

import numpy as np
import pytest

from oed.design import (DesignResult, SCPOptions, build_problem, prbs_starts, run_multistart,
                        successive_qp)
from oed.design.warm_start import BISECTIONS, linear_warm_start

# u_h binds on the nonlinear subject: the linear design takes it past 24 Nm there
LIMITS = {"a1": 0.26, "a2": 0.26, "delta": 0.5, "u_h": 24.0}
PLAIN = SCPOptions(max_iterations=60, warm_start="none")


@pytest.fixture(scope="module")
def small(small_nonlinear):
    study, exp, at, subject = small_nonlinear
    problem = build_problem(at, replace(study.design, output_limits=LIMITS), exp.baseline(),
                            nonlinear=True)
    return study, exp, at, subject, problem


def _peaks(subject, u) -> dict:
    """Every limited output's peak on an independent nonlinear subject (stops: fine grid)."""
    clean, pk = subject.simulate_clean(u)
    out = {}
    for name in LIMITS:
        j = subject.model.outputs.index(name)
        top = float(np.max(np.abs(clean[:, j])))
        out[name] = max(top, float(pk[subject.stop_outputs.index(name)])) \
            if name in subject.stop_outputs else top
    return out


def _inside(subject, u) -> bool:
    return all(v <= LIMITS[k] for k, v in _peaks(subject, u).items())


def test_start_is_the_linear_design_at_its_largest_safe_scaling(small):
    _, _, _, subject, problem = small
    warm, info = linear_warm_start(problem, lambda p: successive_qp(p, PLAIN))
    # the design on the linear limits, computed here on its own
    lin = successive_qp(replace(problem, nonlinear=None), PLAIN)
    assert not _inside(subject, lin.u)              # it passes a limit on the subject ...
    alpha = info["alpha"]
    assert info["used"] and 0.5 < alpha < 1.0       # ... so it is scaled back
    np.testing.assert_array_equal(warm.u0, alpha * lin.u)
    assert _inside(subject, warm.u0)
    # the bisection's bracket: a step of 2**-BISECTIONS more passes a limit
    assert not _inside(subject, (alpha + 2.0 ** -BISECTIONS) * lin.u)
    assert info["simulations"] == 1 + BISECTIONS
    assert info["iterations"] == lin.iterations and info["status"] == lin.status
    assert info["ratio_linear"] == pytest.approx(lin.ratio, rel=1e-12)
    assert info["J_scaled"] == pytest.approx(problem.objective(warm.u0), rel=1e-12)
    assert info["J_scaled"] < info["J_start"] == pytest.approx(problem.objective(problem.u0))
    # the reference (the PRBS: autocorrelation band, ratio denominator) stays
    np.testing.assert_array_equal(warm.u_ref, problem.u0)
    assert warm.max_violation(warm.u0) <= 0.0


def test_warm_started_design_is_safe_and_reports_its_start(small):
    _, _, _, subject, problem = small
    iterates = []
    res = successive_qp(problem, replace(PLAIN, warm_start="linear"),
                        progress=lambda row, u: iterates.append(u.copy()))
    w = res.warm_start
    assert w is not None and w["used"]
    assert res.history[0]["J"] == pytest.approx(w["J_scaled"], rel=1e-12)
    assert res.J <= w["J_scaled"]                   # the run from there only descends
    for u in iterates:
        assert _inside(subject, u)
    assert max(res.max_violation.values()) == 0.0
    assert res.seconds >= w["seconds"]
    # the ratio is still against the PRBS
    assert res.trace_F0 == pytest.approx(np.trace(problem.fim(problem.u0)), rel=1e-12)
    assert res.summary()["warm_start"]["alpha"] == w["alpha"]
    # one budget: at most half of it on the linear limits, the rest on the nonlinear ones
    assert w["iterations"] <= PLAIN.max_iterations // 2
    assert w["iterations"] + res.iterations <= PLAIN.max_iterations
    assert res.settings["max_iterations"] == PLAIN.max_iterations
    # without the warm start the same problem runs from the PRBS itself
    cold = successive_qp(problem, PLAIN)
    assert cold.warm_start is None
    assert cold.history[0]["J"] == pytest.approx(w["J_start"], rel=1e-12)


def test_a_scaled_design_worse_than_the_start_is_not_used(small):
    problem = small[4]

    def weak(p):        # a "design" far below the PRBS's information
        return replace(successive_qp(p, replace(PLAIN, max_iterations=1)), u=0.05 * p.u0)

    warm, info = linear_warm_start(problem, weak)
    assert warm is problem
    assert not info["used"] and info["J_scaled"] > info["J_start"]


def test_a_start_outside_the_linear_limits_is_kept(small):
    """The PRBS keeps a1 <= 0.2224 on the nonlinear subject (0.2211), not on the linear
    model (0.2238): the design on the linear limits cannot start from it."""
    study, exp, at, subject, _ = small
    limits = {**LIMITS, "a1": 0.2224}
    problem = build_problem(at, replace(study.design, output_limits=limits), exp.baseline(),
                            nonlinear=True)
    lin = replace(problem, nonlinear=None)
    assert lin.max_violation(problem.u0) > 0.0 and problem.max_violation(problem.u0) <= 0.0
    warm, info = linear_warm_start(problem, lambda p: pytest.fail("no linear design"))
    assert warm is problem
    assert info["status"] == "start_outside_linear_limits" and not info["used"]
    res = successive_qp(problem, replace(PLAIN, warm_start="linear", max_iterations=3))
    assert res.warm_start["status"] == "start_outside_linear_limits"


def test_the_budget_is_shared(small):
    problem = small[4]
    tight = replace(PLAIN, warm_start="linear", max_iterations=6)
    res = successive_qp(problem, tight)
    w = res.warm_start
    assert w["iterations"] == 3 and w["status"] == "max_iterations"      # half of 6
    assert res.iterations <= 3 and w["iterations"] + res.iterations <= 6
    lin = successive_qp(replace(problem, nonlinear=None), replace(PLAIN, max_iterations=3))
    assert w["ratio_linear"] == pytest.approx(lin.ratio, rel=1e-12)
    # a budget of one iteration leaves none for a warm start
    one = successive_qp(problem, replace(tight, max_iterations=1))
    assert one.warm_start is None and one.iterations <= 1


def test_linear_problems_have_no_warm_start(small):
    problem = replace(small[4], nonlinear=None)
    res = successive_qp(problem, replace(PLAIN, warm_start="linear", max_iterations=3))
    assert res.warm_start is None
    with pytest.raises(ValueError, match="needs a problem with the nonlinear check"):
        linear_warm_start(problem, lambda p: None)


def test_options():
    assert SCPOptions().warm_start == "linear"
    assert SCPOptions.paper().warm_start == "none"
    with pytest.raises(ValueError, match=r"unknown warm start 'cold'; allowed: \['none', "
                                         r"'linear'\]"):
        SCPOptions(warm_start="cold")


def test_multistart_keeps_the_lowest_criterion(small):
    """The best start is the one with the lowest J, also when another has more trace F."""
    problem = small[4]
    starts = prbs_starts(problem, small[0].prbs, 3)
    made = {0: (-5.0, 2.0), 1: (-7.0, 1.5), 2: (-6.0, 2.5)}      # start: (J, trace F)

    def fake(p, options):
        k = next(i for i, s in enumerate(starts) if np.array_equal(s[1], p.u0))
        J, trF = made[k]
        return DesignResult(u=p.u0, J=J, J0=-1.0, trace_F=trF, trace_F0=1.0, iterations=1,
                            seconds=0.0, status="converged", solver="fake",
                            max_violation={"input": 0.0})

    res = run_multistart(problem, fake, PLAIN, starts, workers=1)
    assert res.multistart["best"] == 1 and res.J == -7.0
    assert res.multistart["J"] == [-5.0, -7.0, -6.0]
    assert res.ratio == 1.5 < max(res.multistart["ratios"])


def test_design_text_names_the_warm_start():
    from oed.report.text import design_text

    s = {"solver": "dual", "status": "converged", "iterations": 11, "seconds": 2.5,
         "criterion": "T", "ratio": 1.79, "scaled_prbs": {"alpha": 1.06, "binding": "a1"},
         "ratio_vs_scaled_prbs": 1.6, "max_violation": {"a1": 0.0}, "multistart": None,
         "qcqp": None}
    warm = {"used": True, "status": "converged", "iterations": 27, "seconds": 0.61,
            "alpha": 0.98493, "J_start": -3.2e6, "J_scaled": -5.4e6}
    out = design_text({**s, "warm_start": warm})
    assert ("warm start: the design on the linear limits (converged after 27 iterations, "
            "0.61 s) x 0.9849, J -3.2e+06 -> -5.4e+06") in out
    assert "no better than the start" in design_text({**s, "warm_start": {**warm,
                                                                          "used": False}})
    assert "outside the linear limits" in design_text(
        {**s, "warm_start": {**warm, "used": False, "status": "start_outside_linear_limits"}})
    assert "warm start" not in design_text({**s, "warm_start": None})
