"""Robust designs over a prior (oed.design.robust, oed.population.prior): gradients against finite
differences, the epigraph QP against an independent solver, robust safety for every
sample, the study's prior and design.robust sections."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.optimize import minimize

from oed.app.config import ConfigError, load_study
from oed.design import SCPOptions, build_problem, successive_qp
from oed.design.robust import EpigraphQP, Pieces, build_robust_problem
from oed.experiment.setup import Experiment
from oed.files.formats import DataError
from oed.population.draws import draw_subjects
from oed.population.prior import prior_samples, read_prior_file

SMALL = Path(__file__).parent / "data" / "small.yaml"


@pytest.fixture(scope="module")
def setup():
    study = load_study(SMALL)
    exp = Experiment.from_study(study)
    thetas = draw_subjects(study.model, 0.1, 3, 5)
    at = exp.maps.at(study.model.nominal)
    local = build_problem(at, study.design, exp.baseline(), nonlinear=False)
    return study, exp, thetas, local


def _fd(f, u, h=1e-4, idx=(0, 7, 23, 41, 59)):
    return np.array([(f(u + h * e) - f(u - h * e)) / (2 * h)
                     for e in (np.eye(u.size)[i] for i in idx)]), list(idx)


@pytest.mark.parametrize("crit", ["T", "D", "A"])
def test_expected_gradient_matches_finite_differences(setup, crit):
    study, exp, thetas, local = setup
    local_c = build_problem(local.maps_at, study.design, local.u0, crit, nonlinear=False)
    rp = build_robust_problem(local_c, exp.maps, thetas, "expected")
    u = 0.7 * local.u0 + 0.3 * np.sin(np.arange(local.N))
    J, g, F = rp.objective_and_gradient(u)
    # the mean of the samples' criteria, each from its own maps
    ref = np.mean([local_c.criterion.value(exp.maps.at(th).fim(u)) for th in thetas])
    assert J == pytest.approx(ref, rel=1e-12)
    # trace F^-1 of an ill-conditioned F carries rounding noise: a larger step there
    fd, idx = _fd(rp.objective, u, h={"T": 1e-3, "D": 1e-3, "A": 1e-2}[crit])
    np.testing.assert_allclose(g[idx], fd, rtol=2e-4, atol=1e-4 * np.max(np.abs(g)))


def test_worst_case_pieces_are_the_samples_and_their_gradients(setup):
    study, exp, thetas, local = setup
    rp = build_robust_problem(local, exp.maps, thetas, "worst_case")
    u = 0.5 * local.u0 + 0.2 * np.cos(0.3 * np.arange(local.N))
    J, p, F = rp.objective_and_gradient(u)
    assert isinstance(p, Pieces)
    vals = [-np.trace(exp.maps.at(th).fim(u)) for th in thetas]
    np.testing.assert_allclose(p.values, vals, rtol=1e-12)
    assert J == pytest.approx(max(vals), rel=1e-12)
    assert np.trace(F) == pytest.approx(-max(vals), rel=1e-12)
    for k, th in enumerate(thetas):
        at = exp.maps.at(th)
        fd, idx = _fd(lambda v: -np.trace(at.fim(v)), u)
        np.testing.assert_allclose(p.grads[k, idx], fd, rtol=1e-5)
    d = 0.01 * np.ones(local.N)
    assert p.decrease(d) == pytest.approx(J - np.max(p.values + p.grads @ d))


@pytest.mark.parametrize("solver", ["dual", "qpoases", "highs"])
def test_epigraph_qp_matches_an_independent_solver(solver):
    rng = np.random.default_rng(3)
    N, K, m = 12, 3, 4
    grads = rng.standard_normal((K, N))
    values = rng.standard_normal(K)
    A = rng.standard_normal((m, N))
    lo, hi = -np.full(m, 0.3), np.full(m, 0.3)
    lbd, ubd = -np.full(N, 0.5), np.full(N, 0.5)
    rho = 0.2
    p = Pieces(values, grads)
    d = EpigraphQP(N, A, 0, K, solver).solve(p, rho, lbd, ubd, (lo, hi), None)

    # independent: min_d max_k (J_k + g_k d) + rho/2 |d|^2 as a smooth problem in (d, s)
    def obj(x):
        return x[-1] + 0.5 * rho * x[:-1] @ x[:-1]
    cons = [{"type": "ineq", "fun": lambda x: x[-1] - (values + grads @ x[:-1])},
            {"type": "ineq", "fun": lambda x: hi - A @ x[:-1]},
            {"type": "ineq", "fun": lambda x: A @ x[:-1] - lo}]
    x0 = np.append(np.zeros(N), values.max())
    ref = minimize(obj, x0, constraints=cons, bounds=[(-0.5, 0.5)] * N + [(None, None)],
                   method="SLSQP", options={"ftol": 1e-13, "maxiter": 500})
    assert ref.success
    np.testing.assert_allclose(d, ref.x[:-1], atol=2e-4)
    assert np.all(np.abs(d) <= 0.5 + 1e-12) and np.all(A @ d <= hi + 1e-7)


@pytest.mark.slow
def test_expected_over_one_sample_is_the_local_design(setup):
    study, exp, thetas, local = setup
    opt = SCPOptions.from_config(study.design, "dual")
    r_loc = successive_qp(local, opt)
    rp = build_robust_problem(local, exp.maps, study.model.nominal[None, :], "expected")
    r_rob = successive_qp(rp, opt)
    np.testing.assert_array_equal(r_rob.u, r_loc.u)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["expected", "worst_case"])
def test_robust_design_is_safe_for_every_sample_and_improves_its_criterion(setup, mode):
    study, exp, _, _ = setup
    at = exp.maps.at(study.model.nominal)
    local = build_problem(at, study.design, exp.baseline())        # nonlinear check on
    thetas = draw_subjects(study.model, 0.2, 3, 3)
    rp = build_robust_problem(local, exp.maps, thetas, mode)
    # small.yaml's 60 iterations are the paper's budget; the robust run needs a few more
    opt = SCPOptions.from_config(study.design, "dual")
    opt.max_iterations = 200
    res = successive_qp(rp, opt)
    assert res.status == "converged"
    # every sample's limits on its own, independently built nonlinear simulation (the
    # linear rows only steer the QP when the nonlinear check is on)
    from oed.experiment.subject import VirtualSubject
    for th in thetas:
        clean, peaks = VirtualSubject(study.model, th, study.T).simulate_clean(res.u)
        for j, name in enumerate(exp.model.outputs):
            if name in study.design.output_limits:
                assert np.max(np.abs(clean[:, j])) <= study.design.output_limits[name] + 1e-12
    v, v0 = rp.sample_values(res.u), rp.sample_values(rp.u0)
    if mode == "worst_case":
        assert v.max() < v0.max()
    else:
        assert v.mean() < v0.mean()
    s = rp.output_summary(res.u)
    assert len(s["a1"]["nonlinear_peak_per_sample"]) == 3
    assert s["a1"]["nonlinear_peak"] <= 0.26


@pytest.mark.slow
def test_worst_case_beats_expected_on_the_worst_sample(setup):
    study, exp, thetas, local = setup
    opt = SCPOptions.from_config(study.design, "dual")
    r = {m: successive_qp(p := build_robust_problem(local, exp.maps, thetas, m), opt)
         for m in ("expected", "worst_case")}
    del p
    worst = {m: build_robust_problem(local, exp.maps, thetas, "worst_case").objective(r[m].u)
             for m in r}
    assert worst["worst_case"] <= worst["expected"] * (1 - 1e-6)


# ------------------------------------------------------------------ study sections
def _study(tmp_path, **extra):
    d = yaml.safe_load(SMALL.read_text())
    d["model"] = str((SMALL.parent / d["model"]).resolve())
    for k, v in extra.items():
        if k == "robust":
            d["design"]["robust"] = v
        else:
            d[k] = v
    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


@pytest.mark.parametrize("extra, fragments", [
    ({"robust": {"mode": "expected"}}, ["design.robust", "prior"]),
    ({"robust": {"mode": "median"}, "prior": {"cv": 0.1, "seed": 1}},
     ["design.robust.mode", "expected", "worst_case"]),
    ({"prior": {"cv": 3.0, "seed": 1}}, ["prior.cv", "2"]),
    ({"prior": {"cv": 0.1}}, ["prior.seed"]),
    ({"prior": {"cv": 0.1, "seed": 1, "samples": 0}}, ["prior.samples", "200"]),
    ({"prior": {"cv": {"K9": 0.1}, "seed": 1}}, ["prior.cv.K9", "unknown"]),
    ({"prior": {"file": "x.csv", "cv": 0.1}}, ["prior", "cv"]),
])
def test_bad_prior_or_robust_section_is_a_one_line_error(tmp_path, extra, fragments):
    with pytest.raises(ConfigError) as e:
        load_study(_study(tmp_path, **extra))
    msg = str(e.value)
    assert "\n" not in msg and "s.yaml" in msg
    for f in fragments:
        assert f in msg, (f, msg)


def test_drawn_prior_is_reproducible_and_includes_the_design_theta(tmp_path):
    st = load_study(_study(tmp_path, prior={"cv": 0.2, "seed": 4, "samples": 3},
                           robust={"mode": "worst_case"}))
    a, desc = prior_samples(st, st.model.nominal)
    b, _ = prior_samples(st, st.model.nominal)
    assert a.shape == (4, len(st.model.names)) and "seed 4" in desc
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[0], st.model.nominal)
    np.testing.assert_array_equal(a[1:], draw_subjects(st.model, 0.2, 3, 4))


def test_prior_file_csv_and_json(tmp_path):
    st = load_study(SMALL)
    names = st.model.names
    th = draw_subjects(st.model, 0.1, 3, 2)
    rows = ["trial," + ",".join(names) + ",converged"]
    rows += [f"{i}," + ",".join(repr(float(x)) for x in t) + f",{'true' if i != 1 else 'false'}"
             for i, t in enumerate(th)]
    (tmp_path / "e.csv").write_text("\n".join(rows) + "\n")
    got = read_prior_file(tmp_path / "e.csv", st.model)
    np.testing.assert_array_equal(got, th[[0, 2]])          # the converged rows only
    (tmp_path / "e.json").write_text(json.dumps([dict(zip(names, map(float, t))) for t in th]))
    np.testing.assert_array_equal(read_prior_file(tmp_path / "e.json", st.model), th)
    bad = th.copy()
    bad[2, 0] = 1e6
    (tmp_path / "b.json").write_text(json.dumps({"samples": [dict(zip(names, map(float, t))) for t in bad]}))
    with pytest.raises(DataError, match=rf"b.json: row 3, column '{names[0]}'.*outside"):
        read_prior_file(tmp_path / "b.json", st.model)
    st2 = load_study(_study(tmp_path, prior={"file": "missing.csv"}))
    with pytest.raises(ConfigError, match="prior.file"):
        prior_samples(st2)


@pytest.mark.slow
def test_design_stage_writes_the_robust_block(tmp_path):
    from oed.app.cli import main

    study = _study(tmp_path, prior={"cv": 0.1, "seed": 1, "samples": 2},
                   robust={"mode": "worst_case"})
    assert main(["design", str(study), "--theta", "nominal", "--no-qcqp",
                 "--results", str(tmp_path / "r")]) == 0
    s = json.loads((tmp_path / "r" / "s" / "design" / "summary.json").read_text())
    rb = s["robust"]
    assert rb["mode"] == "worst_case" and rb["samples"] == 3 and "seed 1" in rb["prior"]
    assert rb["J_worst"] < rb["J_prbs_worst"]
    assert all(v["nonlinear_peak"] <= v["effective_limit"] for v in s["output_limits"].values())
    assert len(s["output_limits"]["a1"]["nonlinear_peak_per_sample"]) == 3
