"""Designs with a lab's prior: the criterion of F_prior + F(u) (local, robust, sequential)
against a direct computation and finite differences, and the design summary's account of
the prior's information."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from oed.app.config import load_study
from oed.design import build_problem
from oed.design.robust import build_robust_problem
from oed.design.sequential import (InformedProblem, design_next, informed_problem,
                                   lab_information, lab_prior_summary)
from oed.experiment.setup import Experiment
from oed.population.draws import draw_subjects
from oed.population.gaussian import GaussianPrior

SMALL = Path(__file__).parent / "data" / "small.yaml"


@pytest.fixture(scope="module")
def setup():
    study = load_study(SMALL)
    prior = GaussianPrior.independent(study.model.names,
                                      {"K1": (study.model.nominal[0], 0.05),
                                       "J1": (study.model.nominal[4], 0.1),
                                       "l12": (study.model.nominal[7], 0.02)}, "test values")
    study = dataclasses.replace(study, lab_prior=prior)
    exp = Experiment.from_study(study)
    return study, exp, prior


def _fd(f, u, h, idx=(0, 7, 23, 41, 59)):
    return np.array([(f(u + h * e) - f(u - h * e)) / (2 * h)
                     for e in (np.eye(u.size)[i] for i in idx)]), list(idx)


def _diag_prior(prior, p=11):
    """E^T diag(1 / std^2) E written out for independent priors."""
    F = np.zeros((p, p))
    F[list(prior.index), list(prior.index)] = 1.0 / prior.std ** 2
    return F


@pytest.mark.parametrize("scaling", ["relative", "none"])
def test_informed_a_criterion_is_trace_of_the_posterior_inverse(setup, scaling):
    """J(u) = trace((F_prior + F(u))^-1), F_prior in the study's scaling (absolute:
    diag(1/theta) F_rel diag(1/theta)); its gradient matches central differences."""
    study, _, prior = setup
    st = dataclasses.replace(study, scaling=scaling)
    exp = Experiment.from_study(st)
    theta = st.model.nominal * 1.05
    at = exp.maps.at(theta)
    Fp = _diag_prior(prior) if scaling == "relative" else \
        _diag_prior(prior) / np.outer(theta, theta)
    np.testing.assert_allclose(lab_information(st, theta), Fp, rtol=1e-12)
    local = build_problem(at, st.design, exp.baseline(), "A", nonlinear=False)
    prob = informed_problem(local, lab_information(st, theta))
    assert isinstance(prob, InformedProblem)
    u = 0.7 * local.u0 + 0.3 * np.sin(np.arange(local.N))
    J, g, F = prob.objective_and_gradient(u)
    direct = Fp + at.fim(u)
    assert J == pytest.approx(float(np.trace(np.linalg.inv(direct))), rel=1e-10)
    np.testing.assert_allclose(F, direct, rtol=1e-12)
    # the prior changes the A criterion's value and gradient (it is no constant shift)
    J0, g0, _ = local.objective_and_gradient(u)
    assert J < J0 and np.max(np.abs(g - g0)) > 1e-3 * np.max(np.abs(g0))
    fd, idx = _fd(prob.objective, u, h=1e-2)
    np.testing.assert_allclose(g[idx], fd, rtol=2e-4, atol=1e-4 * np.max(np.abs(g)))


def test_robust_samples_add_their_prior_information(setup):
    """Every sample's criterion acts on F_prior(theta_k) + F_k(u) (absolute scaling: the
    prior's information differs per sample); the expected mode's gradient matches
    central differences."""
    study, _, prior = setup
    st = dataclasses.replace(study, scaling="none")
    exp = Experiment.from_study(st)
    thetas = draw_subjects(st.model, 0.1, 2, 5)
    at = exp.maps.at(st.model.nominal)
    local = build_problem(at, st.design, exp.baseline(), "D", nonlinear=False)
    rp = build_robust_problem(local, exp.maps, thetas, "expected", prior=prior)
    bare = build_robust_problem(local, exp.maps, thetas, "expected")
    u = 0.6 * local.u0 + 0.2 * np.cos(0.3 * np.arange(local.N))
    J, g, F = rp.objective_and_gradient(u)
    ref = [-np.linalg.slogdet(_diag_prior(prior) / np.outer(th, th)
                              + exp.maps.at(th).fim(u))[1] for th in thetas]
    assert J == pytest.approx(np.mean(ref), rel=1e-10)
    assert J < bare.objective(u)
    fd, idx = _fd(rp.objective, u, h=1e-3)
    np.testing.assert_allclose(g[idx], fd, rtol=2e-4, atol=1e-4 * np.max(np.abs(g)))
    # the worst case sees the same per-sample values
    wc = build_robust_problem(local, exp.maps, thetas, "worst_case", prior=prior)
    np.testing.assert_allclose(wc.sample_values(u), ref, rtol=1e-10)


def test_summary_block_of_the_prior(setup):
    """The block's traces and spreads from F_prior and F(u) directly."""
    study, exp, prior = setup
    theta = study.model.nominal
    at = exp.maps.at(theta)
    F = at.fim(exp.baseline())
    b = lab_prior_summary(prior, theta, "relative", F)
    Fp = _diag_prior(prior)
    assert b["included"] is True and b["parameters"] == ["K1", "J1", "l12"]
    assert b["trace_F_prior"] == pytest.approx(np.trace(Fp), rel=1e-12)
    assert b["trace_ratio_prior_to_data_opt"] == pytest.approx(np.trace(Fp) / np.trace(F),
                                                               rel=1e-12)
    post = np.sqrt(np.diag(np.linalg.inv(F + Fp)))
    alone = np.sqrt(np.diag(np.linalg.inv(F)))
    for i, n in zip(prior.index, prior.names):
        assert b["posterior_relative_std_opt"][n] == pytest.approx(post[i], rel=1e-8)
        assert b["data_relative_std_opt"][n] == pytest.approx(alone[i], rel=1e-8)
        assert b["posterior_relative_std_opt"][n] < min(b["prior_relative_std"][n], alone[i])
        assert b["prior_share_of_information"][n] == pytest.approx(
            Fp[i, i] / (Fp[i, i] + F[i, i]), rel=1e-12)


def test_design_study_optimizes_the_posterior_and_says_so(setup):
    """design_study with a lab prior: the problem is informed, the summary's J is the
    criterion of F_prior + F(u*), and its lab_prior block gives the trace ratio; without
    a prior the summary has no such block."""
    from oed.studies.design import design_study

    study, exp, prior = setup
    d = dataclasses.replace(study.design, criterion="A", max_iterations=3,
                            qcqp_baseline=False, nonlinear_check=False)
    st = dataclasses.replace(study, design=d)
    ex = Experiment.from_study(st)
    theta = st.model.nominal
    run = design_study(st, ex, theta, "nominal", "small.yaml")
    assert isinstance(run.problem, InformedProblem)
    s = run.summary
    F_u = run.at.fim(run.result.u)
    Fp = _diag_prior(prior)
    assert s["J_opt"] == pytest.approx(np.trace(np.linalg.inv(Fp + F_u)), rel=1e-9)
    blk = s["lab_prior"]
    assert blk["trace_ratio_prior_to_data_opt"] == pytest.approx(np.trace(Fp) / np.trace(F_u),
                                                                 rel=1e-9)
    assert blk["trace_F_data_prbs"] == pytest.approx(np.trace(run.at.fim(run.u_prbs)),
                                                     rel=1e-12)
    from oed.report.text import design_lines
    line = next(x for x in design_lines(s) if "lab's prior" in x)
    assert "on K1, J1, l12" in line and f"**{blk['trace_ratio_prior_to_data_opt']:.3g}**" in line
    plain = design_study(dataclasses.replace(st, lab_prior=None), ex, theta, "nominal",
                         "small.yaml")
    assert "lab_prior" not in plain.summary and not isinstance(plain.problem,
                                                               InformedProblem)
    assert not [x for x in design_lines(plain.summary) if "prior" in x]


def test_design_next_adds_the_lab_prior_to_the_trials_information(setup):
    """design_next: F_total = F_lab + sum F(u_past) + F(u); its reference value is that of
    the PRBS as the next input."""
    study, _, prior = setup
    d = dataclasses.replace(study.design, criterion="A", max_iterations=2,
                            nonlinear_check=False)
    st = dataclasses.replace(study, design=d)
    exp = Experiment.from_study(st)
    theta = st.model.nominal
    past = [exp.baseline()]
    _, res = design_next(exp, theta, past)
    at = exp.maps.at(theta)
    F0 = _diag_prior(prior) + at.fim(past[0]) + at.fim(exp.baseline())
    assert res.J0 == pytest.approx(np.trace(np.linalg.inv(F0)), rel=1e-9)


def test_robust_design_passes_the_prior_to_every_sample(setup):
    """robust_design (the robust branch of `oed design`) builds its problem with the lab
    prior: F_priors holds each sample's prior information."""
    from oed.design import SCPOptions
    from oed.design.safety import robust_design

    study, exp, prior = setup
    thetas = draw_subjects(study.model, 0.1, 2, 5)
    d = dataclasses.replace(study.design, criterion="A", max_iterations=1,
                            nonlinear_check=False)
    local = build_problem(exp.maps.at(study.model.nominal), d, exp.baseline(), "A",
                          nonlinear=False)
    cres = robust_design(local, exp.maps, thetas, "expected", SCPOptions.from_config(d),
                         lambda p: [("prbs", p.u0)], workers=1, prior=prior)
    np.testing.assert_allclose(cres.problem.F_priors, np.broadcast_to(_diag_prior(prior),
                                                                      (2, 11, 11)), rtol=1e-12)
    assert robust_design(local, exp.maps, thetas, "expected", SCPOptions.from_config(d),
                         lambda p: [("prbs", p.u0)], workers=1).problem.F_priors is None


def test_next_summary_says_the_lab_prior_is_included(setup):
    """`oed next`'s summary.json names the lab prior only when the study has one."""
    from types import SimpleNamespace

    from oed.app.stages.next import _summary

    study, _, prior = setup
    res = SimpleNamespace(J=1.0, J0=2.0, trace_F=3.0, trace_F0=4.0, status="converged",
                          iterations=5, outputs={})
    s = _summary(study, "s.yaml", "d.csv", [0], None, res)
    assert s["lab_prior"]["parameters"] == ["K1", "J1", "l12"]
    assert s["lab_prior"]["source"] == "test values"
    plain = _summary(dataclasses.replace(study, lab_prior=None), "s.yaml", "d.csv", [0], None,
                     res)
    assert "lab_prior" not in plain and plain["J_total"] == 1.0
