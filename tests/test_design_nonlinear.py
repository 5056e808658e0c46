"""Designs that are safe on the nonlinear subject: the check, the margin, the study fields."""
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from oed.app.config import ConfigError, load_study
from oed.design import SCPOptions, build_problem, prbs_starts, run_multistart, successive_qp

SMALL = Path(__file__).parent / "data" / "small.yaml"
MODEL = Path(__file__).resolve().parents[1] / "models" / "seated_balance.yaml"
LIMITS = {"a1": 0.26, "a2": 0.26, "delta": 0.5, "u_h": 60.0}


@pytest.fixture(scope="module")
def small(small_nonlinear):
    return small_nonlinear


def _design(small, nonlinear, **design):
    study, exp, at, _ = small
    problem = build_problem(at, replace(study.design, **design), exp.baseline(),
                            nonlinear=nonlinear)
    iterates = []
    res = successive_qp(problem, SCPOptions(max_iterations=60),
                        progress=lambda row, u: iterates.append(u.copy()))
    return problem, res, iterates


def _peak(subject, u, name):
    clean, pk = subject.simulate_clean(u)
    j = subject.model.outputs.index(name)
    top = float(np.max(np.abs(clean[:, j])))
    return max(top, float(pk[subject.stop_outputs.index(name)])) if name in subject.stop_outputs \
        else top


@pytest.mark.slow
@pytest.mark.parametrize("name,limit", [("u_h", 24.0), ("a2", 0.14)])
def test_linear_design_violates_nonlinear_safe_design_does_not(small, name, limit):
    """With a limit that binds, the linear-only design passes it on the nonlinear subject."""
    subject = small[3]
    limits = {**LIMITS, name: limit}
    _, lin, _ = _design(small, False, output_limits=limits)
    problem, safe, iterates = _design(small, True, output_limits=limits)
    assert _peak(subject, lin.u, name) > limit * (1 + 1e-3)          # the linear one does
    assert lin.outputs[name]["nonlinear_peak"] == pytest.approx(_peak(subject, lin.u, name))
    assert safe.status == "converged"
    assert safe.ratio > 1.5
    for u in iterates:                                 # every accepted iterate is safe
        for out, lim in limits.items():
            assert _peak(subject, u, out) <= lim
        assert problem.max_violation(u) == 0.0
    J = np.array([row["J"] for row in safe.history])
    assert np.all(np.diff(J) <= 0.0)
    # the linear model alone would call the safe design infeasible: the rows were corrected
    assert safe.outputs[name]["linear_peak"] > limit
    assert safe.nonlinear["evaluations"] >= safe.iterations


@pytest.mark.slow
def test_margin_is_respected_on_the_nonlinear_subject(small):
    subject = small[3]
    margin = {"a1": 0.01, "a2": 0.0, "delta": 0.0, "u_h": 0.0}
    problem, res, _ = _design(small, True, output_margin=margin)
    assert res.status == "converged" and res.converged
    assert res.ratio > 1.5
    peak = _peak(subject, res.u, "a1")
    assert peak <= 0.26 - 0.01 + 1e-12
    assert peak > 0.26 - 0.01 - 2e-3                   # and the margin is what binds
    assert res.outputs["a1"]["margin"] == 0.01
    assert res.outputs["a1"]["effective_limit"] == pytest.approx(0.25)
    assert res.outputs["a1"]["nonlinear_peak"] == pytest.approx(peak)


@pytest.mark.slow
def test_multistart_with_the_nonlinear_check(small):
    study, exp, at, subject = small
    limits = {**LIMITS, "u_h": 24.0}
    problem = build_problem(at, replace(study.design, output_limits=limits), exp.baseline(),
                            nonlinear=True)
    starts = prbs_starts(problem, study.prbs, 2)
    opts = SCPOptions(max_iterations=40)
    one = run_multistart(problem, successive_qp, opts, starts, workers=1)
    two = run_multistart(problem, successive_qp, opts, starts, workers=2)
    assert np.array_equal(one.u, two.u)
    assert max(one.max_violation.values()) == 0.0
    assert _peak(subject, one.u, "u_h") <= 24.0


def test_infeasible_start_on_the_nonlinear_subject(small):
    """A start that the nonlinear loop takes past a limit is named, with the margin to relax."""
    study, exp, at, subject = small
    peak = _peak(subject, exp.baseline(), "u_h")
    problem = build_problem(at, replace(study.design, output_limits={**LIMITS, "u_h": 23.0},
                                        output_margin={"u_h": 23.0 - 0.999 * peak}),
                            exp.baseline(), nonlinear=True)
    with pytest.raises(ValueError, match=r"'u_h' constraint.*on the nonlinear subject.*"
                                         r"output_margin"):
        successive_qp(problem)


# --------------------------------------------------------------------------- study fields
def _study(tmp_path, **design):
    d = yaml.safe_load(SMALL.read_text())
    d["model"] = str(MODEL)
    d["design"].update(design)
    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


def test_warm_start_field(tmp_path):
    assert load_study(_study(tmp_path)).design.warm_start == "none"     # the paper's algorithm
    s = load_study(_study(tmp_path, warm_start="linear"))
    assert s.design.warm_start == "linear"
    assert SCPOptions.from_config(s.design).warm_start == "linear"
    with pytest.raises(ConfigError, match=r"s\.yaml.*design\.warm_start.*'cold'.*"
                                          r"\['linear', 'none'\]"):
        load_study(_study(tmp_path, warm_start="cold"))


def test_output_margin_field(tmp_path):
    s = load_study(_study(tmp_path, output_margin={"a1": 0.01, "u_h": 2.0}))
    assert s.design.output_margin == {"a1": 0.01, "a2": 0.0, "delta": 0.0, "u_h": 2.0}
    assert s.design.nonlinear_check is True
    s = load_study(_study(tmp_path, output_margin=0.005, nonlinear_check=False))
    assert s.design.output_margin == {k: 0.005 for k in LIMITS}
    assert s.design.nonlinear_check is False
    assert load_study(SMALL).design.output_margin == {k: 0.0 for k in LIMITS}


@pytest.mark.parametrize("value,fragments", [
    ({"a3": 0.01}, ["design.output_margin.a3", "not a limited output", "['a1', 'a2', 'delta', 'u_h']"]),
    ({"a1": -0.01}, ["design.output_margin.a1", "outside the allowed range [0, 0.26)"]),
    ({"a1": 0.26}, ["design.output_margin.a1", "outside the allowed range [0, 0.26)"]),
    ({"u_h": "big"}, ["design.output_margin.u_h", "expected a number"]),
    (0.3, ["design.output_margin'", "outside the allowed range [0, 0.26)"]),
    ([0.1], ["design.output_margin'", "expected a number"]),
], ids=["unknown", "negative", "equal to limit", "not a number", "scalar too large", "list"])
def test_bad_output_margin(tmp_path, value, fragments):
    path = _study(tmp_path, output_margin=value)
    with pytest.raises(ConfigError) as exc:
        load_study(path)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg, msg
    for f in fragments:
        assert f in msg, (f, msg)


def test_near_rows_reuse_known_jacobians_and_differentiate_only_new_rows(small):
    """After a rejection the near-active set grows: the rows already differentiated at u
    keep their (secant-updated) Jacobian, only the new rows are differentiated, and those
    equal the nonlinear loop's Jacobian computed from scratch."""
    from oed.design.scp import _Run

    study, exp, at, _ = small
    problem = build_problem(at, study.design, exp.baseline(), nonlinear=True)
    run = _Run(problem, SCPOptions(), None)
    u, state, nl = run.x.u, run.x.nonlinear, problem.nonlinear
    name = "a1"
    old_rows = np.array([10, 25, 40])
    new_rows = np.array([15, 30])
    scratch = run.near_rows(u, state, {name: np.union1d(old_rows, new_rows)})
    rows, J_scratch = scratch[name]
    assert set(old_rows) | set(new_rows) <= set(rows.tolist())
    # what a secant update left on the old rows (a made-up correction, to tell them apart)
    pos = {int(k): i for i, k in enumerate(rows)}
    known_J = J_scratch[[pos[k] for k in old_rows]] + 1.0
    before = nl.jacobian_rows
    got = run.near_rows(u, state, {name: np.union1d(old_rows, new_rows)},
                        known={name: (old_rows, known_J)})
    differentiated = nl.jacobian_rows - before
    rows2, J2 = got[name]
    np.testing.assert_array_equal(rows2, rows)
    for i, k in enumerate(rows2):
        if k in old_rows:
            np.testing.assert_array_equal(J2[i], known_J[list(old_rows).index(k)])
        else:
            np.testing.assert_array_equal(J2[i], J_scratch[i])
    other = sum(r.size for n, (r, _) in got.items() if n != name)
    assert differentiated == rows2.size - old_rows.size + other
