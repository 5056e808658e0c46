"""Multistart of the design, and the design block's new study fields."""
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from oed.app.config import ConfigError, load_study
from oed.design import (SCPOptions, build_problem, prbs_starts, run_multistart, solve_qcqp,
                        successive_qp)
from oed.experiment.setup import Experiment

SMALL = Path(__file__).parent / "data" / "small.yaml"
MODEL = Path(__file__).resolve().parents[1] / "models" / "seated_balance.yaml"


@pytest.fixture(scope="module")
def setup():
    study = load_study(SMALL)
    exp = Experiment.from_study(study)
    at = exp.maps.at(study.model.nominal)
    problem = build_problem(at, study.design, exp.baseline())
    return study, problem


def test_starts_are_feasible_distinct_and_deterministic(setup):
    study, problem = setup
    starts = prbs_starts(problem, study.prbs, 3)
    assert [s[0] for s in starts][0] == "prbs"
    assert len(starts) == 3
    assert np.array_equal(starts[0][1], problem.u0)
    for _, u in starts:
        assert problem.max_violation(u) == 0.0
        assert np.max(np.abs(u)) == pytest.approx(study.prbs.amplitude)
    assert len({u.tobytes() for _, u in starts}) == 3
    again = prbs_starts(problem, study.prbs, 3)
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(starts, again))
    # asking for more than exist returns the feasible ones (and says so in the log)
    assert len(prbs_starts(problem, study.prbs, 30)) < 30


@pytest.mark.slow
def test_multistart_is_independent_of_the_worker_count(setup):
    study, problem = setup
    starts = prbs_starts(problem, study.prbs, 3)
    opts = SCPOptions(max_iterations=40)
    one = run_multistart(problem, successive_qp, opts, starts, workers=1)
    two = run_multistart(problem, successive_qp, opts, starts, workers=2)
    assert np.array_equal(one.u, two.u)
    assert one.multistart["ratios"] == two.multistart["ratios"]
    ms = one.multistart
    assert ms["starts"] == 3 and len(ms["ratios"]) == 3
    assert one.ratio == max(ms["ratios"]) == ms["ratio_max"]
    assert ms["spread"] == pytest.approx(ms["ratio_max"] - ms["ratio_min"])
    # every start is measured against the study's PRBS, not against itself
    ref = successive_qp(problem, opts)
    assert ms["ratios"][0] == ref.ratio
    assert one.trace_F0 == ref.trace_F0
    assert max(one.max_violation.values()) == 0.0


@pytest.mark.slow
def test_qcqp_gets_the_same_starts(setup):
    study, problem = setup
    starts = prbs_starts(problem, study.prbs, 2)
    q = run_multistart(problem, solve_qcqp, None, starts, workers=1)
    assert q.multistart["labels"] == [s[0] for s in starts]
    assert q.trace_F0 == pytest.approx(np.trace(problem.fim(problem.u0)), rel=1e-12)


def _study_with(tmp_path, **design):
    data = yaml.safe_load(SMALL.read_text())
    data["model"] = str(MODEL)
    data["design"].update(design)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_design_fields_load(tmp_path):
    d = load_study(_study_with(tmp_path, solver="daqp", stop_rule="relative_change",
                               optimality_tolerance=1e-7, adaptive_step=False,
                               max_step_bound=2.0, multistart=3)).design
    assert (d.solver, d.stop_rule, d.optimality_tolerance, d.adaptive_step, d.max_step_bound,
            d.multistart) == ("daqp", "relative_change", 1e-7, False, 2.0, 3)
    opts = SCPOptions.from_config(d)
    assert (opts.solver, opts.stop_rule, opts.adaptive_step) == ("daqp", "relative_change", False)
    data = yaml.safe_load(SMALL.read_text())           # the defaults: without the fields
    data["model"] = str(MODEL)
    for k in ("stop_rule", "adaptive_step", "multistart"):
        data["design"].pop(k, None)
    (tmp_path / "plain.yaml").write_text(yaml.safe_dump(data))
    dflt = load_study(tmp_path / "plain.yaml").design
    # fields absent: the paper's algorithm (older study files reproduce)
    assert (dflt.solver, dflt.stop_rule, dflt.adaptive_step, dflt.multistart) == \
        ("qpoases", "relative_change", False, 1)              # small.yaml names qpoases
    ref = load_study(Path(__file__).resolve().parents[1] / "studies" / "priess2015.yaml").design
    assert (ref.solver, ref.stop_rule, ref.adaptive_step) == ("dual", "optimality", True)


@pytest.mark.parametrize("field,value,pattern", [
    ("stop_rule", "never", r"field 'design\.stop_rule': value 'never' is not one of"),
    ("optimality_tolerance", 0.0, r"field 'design\.optimality_tolerance': value 0 is outside "
                                  r"the allowed range \(0, 1\]"),
    ("max_step_bound", 0.1, r"field 'design\.max_step_bound': value 0\.1 is outside the allowed "
                            r"range \[0\.5, 16\]"),
    ("multistart", 0, r"field 'design\.multistart': value 0 is outside the allowed range "
                      r"\[1, 64\]"),
    ("adaptive_step", "yes", r"field 'design\.adaptive_step'"),
    ("solver", "gurobi", r"field 'design\.solver': value 'gurobi' is not one of .*'dual'"),
])
def test_bad_design_fields(tmp_path, field, value, pattern):
    with pytest.raises(ConfigError, match=r"bad\.yaml: " + pattern):
        load_study(_study_with(tmp_path, **{field: value}))


# --------------------------------------------------------------------------- early stop
class _Scripted:
    """A stand-in for a design problem: ``with_start`` keeps the start's index."""

    def __init__(self, index=None):
        self.index = index

    def with_start(self, u):
        return _Scripted(int(u[0]))


def _scripted_solve(curves, max_iterations):
    """A solver whose J after iteration i is ``curves[start](i)``; it calls the monitor as
    :func:`successive_qp` does and records where it stopped."""
    from oed.design.scp import DesignResult

    def solve(problem, options, monitor=None):
        k, status, it = problem.index, "max_iterations", 0
        if monitor is None:
            def monitor(*_):
                return None
        monitor(0, curves[k](0), False)
        for it in range(1, max_iterations + 1):
            stop = monitor(it, curves[k](it), it == max_iterations)
            if stop:
                status = stop
                break
        J = curves[k](it)
        return DesignResult(u=np.full(3, float(k)), J=J, J0=-1.0, trace_F=-J, trace_F0=1.0,
                            iterations=it, seconds=0.0, status=status, solver="scripted",
                            max_violation={"input": 0.0})
    return solve


@pytest.mark.parametrize("workers", [1, 3])
def test_early_stop_gives_up_a_start_that_cannot_catch_up(workers):
    m = 20
    curves = [lambda i: -10.0 - i,            # start 0: the pace
              lambda i: -5.0 - 0.1 * i,       # trails, slowly: given up at iteration 5
              lambda i: -10.0 - 2.0 * i,      # ahead: never given up
              lambda i: -10.0 - 2.0 * i]      # level with the best: may still beat it
    opts = SCPOptions(max_iterations=m, optimality_tolerance=1e-6, early_stop=True)
    starts = [(f"s{k}", np.full(3, float(k))) for k in range(4)]
    res = run_multistart(_Scripted(), _scripted_solve(curves, m), opts, starts,
                         workers=workers)
    ms = res.multistart
    # start 1 at iteration 5: J = -5.5, at most 0.1 x 15 = 1.5 to gain; start 0 is at -15
    assert ms["iterations"] == [m, 5, m, m]
    assert ms["status"] == ["max_iterations", "outpaced", "max_iterations", "max_iterations"]
    assert ms["early_stop"] is True and ms["best"] == 2
    # the projection is the largest recent decrease times the iterations left: a start
    # that slows down is judged by its recent pace, not by its first steps
    fast_then_slow = [lambda i: -10.0 - i,
                      lambda i: -20.0 * min(i, 3) / 3 - 0.01 * max(i - 3, 0)]
    res = run_multistart(_Scripted(), _scripted_solve(fast_then_slow, m), opts,
                         starts[:2], workers=workers)
    # iteration 5: decreases 6.67, 6.67, 6.67, 0.01, 0.01 -> still 6.67 x 15 to gain;
    # iteration 8: the last five are 0.01 each, J = -20.05 - 0.15 > -18 - 18e-6 -> kept;
    # start 0 passes it at iteration 11 (-21 < -20.08 - 0.09)
    its = res.multistart["iterations"]
    J1 = [fast_then_slow[1](i) for i in range(m + 1)]
    stop = next(i for i in range(8, m + 1)
                if J1[i] - 0.01 * (m - i) > (-10.0 - i) * (1 - 1e-6))
    assert its == [m, stop] and res.multistart["status"][1] == "outpaced"


def test_without_early_stop_every_start_runs_its_budget():
    m = 12
    curves = [lambda i: -10.0 - i, lambda i: -5.0 - 0.1 * i]
    starts = [(f"s{k}", np.full(3, float(k))) for k in range(2)]
    opts = SCPOptions(max_iterations=m, optimality_tolerance=1e-6)
    res = run_multistart(_Scripted(), _scripted_solve(curves, m), opts, starts, workers=1)
    assert res.multistart["iterations"] == [m, m] and res.multistart["early_stop"] is False


@pytest.mark.slow
def test_early_stop_is_independent_of_the_worker_count(setup):
    study, problem = setup
    starts = prbs_starts(problem, study.prbs, 3)
    # a fixed step bound: the starts move slowly, the trailing ones are given up
    opts = SCPOptions(max_iterations=30, adaptive_step=False, optimality_tolerance=1e-9,
                      early_stop=True)
    one = run_multistart(problem, successive_qp, opts, starts, workers=1)
    two = run_multistart(problem, successive_qp, opts, starts, workers=2)
    assert np.array_equal(one.u, two.u)
    for key in ("ratios", "iterations", "status"):
        assert one.multistart[key] == two.multistart[key]
    assert one.multistart["status"][0] != "outpaced"
    assert "outpaced" in one.multistart["status"]
    plain = run_multistart(problem, successive_qp, replace(opts, early_stop=False), starts,
                           workers=1)
    # a start the rule keeps runs exactly as without it
    for k, status in enumerate(one.multistart["status"]):
        if status != "outpaced":
            assert one.multistart["ratios"][k] == plain.multistart["ratios"][k]


def test_early_stop_field_loads(tmp_path):
    d = load_study(_study_with(tmp_path, multistart=3, multistart_early_stop=True)).design
    assert d.multistart_early_stop is True and SCPOptions.from_config(d).early_stop is True
    assert load_study(SMALL).design.multistart_early_stop is False
    with pytest.raises(ConfigError, match=r"bad\.yaml: field 'design\.multistart_early_stop'"):
        load_study(_study_with(tmp_path, multistart_early_stop="soon"))
