"""The posterior-robust next design (oed.design.sequential.posterior_next, `oed next --robust`):
each sample's criterion carries its own recorded information, the samples are the fit's
posterior draws, and summary.json says what the design was robust over."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from oed.app.cli import main
from oed.app.config import load_study
from oed.design.sequential import (posterior_next, posterior_robust_design,
                                   recorded_information, relative_information)
from oed.experiment.setup import Experiment
from oed.population.posterior import posterior_samples

SMALL = Path(__file__).parent / "data" / "small.yaml"


def _study(tmp_path, safety=None, iterations=4, nonlinear=True):
    d = yaml.safe_load(SMALL.read_text())
    d["model"] = str((SMALL.parent / d["model"]).resolve())
    d["estimator"] = "linear"
    d.pop("estimation", None)
    d["design"].update(max_iterations=iterations, solver="dual", nonlinear_check=nonlinear)
    d["trials"]["truth"] = {"draw": {"cv": 0.1, "seed": 3}}
    d["prior"] = {"cv": 0.1, "seed": 4, "samples": 2}
    if safety:
        d["prior"]["safety"] = safety
    p = tmp_path / "nr.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


def test_each_sample_carries_its_own_recorded_information(tmp_path):
    st = load_study(_study(tmp_path, iterations=1, nonlinear=False))
    exp = Experiment.from_study(st)
    th = st.model.nominal
    past = [exp.baseline(), 0.5 * exp.baseline()]
    F_rel = relative_information(exp, th, recorded_information(exp, exp.maps.at(th), past))
    samples = np.vstack([th, posterior_samples(st.model, th, F_rel, 2, seed=1).theta])
    cres = posterior_robust_design(exp, th, past, samples, "expected")
    u = np.sin(0.3 * np.arange(st.N))
    Fs = cres.problem.sample_fims(u)
    for k, theta in enumerate(samples):
        at = exp.maps.at(theta)
        ref = at.fim(u) + at.fim(past[0]) + at.fim(past[1])    # no lab prior in this study
        np.testing.assert_allclose(Fs[k], ref, rtol=1e-10)
    # the prior differs between samples: theta enters the recorded information
    assert not np.allclose(Fs[1] - exp.maps.at(samples[1]).fim(u),
                           Fs[2] - exp.maps.at(samples[2]).fim(u))


def test_posterior_next_is_reproducible_and_reports_its_samples(tmp_path):
    st = load_study(_study(tmp_path, iterations=2, nonlinear=False))
    exp = Experiment.from_study(st)
    th = st.model.nominal
    past = [exp.baseline()]
    a = posterior_next(exp, th, past, "worst_case", samples=2, seed=5)
    b = posterior_next(exp, th, past, "worst_case", samples=2, seed=5)
    np.testing.assert_array_equal(a[0], b[0])
    info = a[2]
    assert info["mode"] == "worst_case" and info["K"] == 3 and info["recorded_trials"] == 1
    F_rel = relative_information(exp, th, exp.maps.at(th).fim(past[0]))
    expect = posterior_samples(st.model, th, F_rel, 2, 5).theta
    np.testing.assert_array_equal(np.array(info["thetas"]), np.vstack([th, expect]))
    assert info["J_worst"] >= info["J_mean"]


@pytest.mark.slow
def test_next_robust_cli(tmp_path):
    study = _study(tmp_path, safety={"samples": 3, "seed": 9, "level": 1.0})
    st = load_study(study)
    exp = Experiment.from_study(st)
    from oed.app.stages import trials_frame
    from oed.experiment.subject import VirtualSubject
    subj = VirtualSubject.from_study(st, st.theta_true)
    u = 0.7 * exp.baseline()
    y = [subj.simulate(u, seed=k).y for k in range(2)]
    trials_frame([u, u], y, st.T, st.model).to_csv(tmp_path / "rec.csv", index=False)
    res = tmp_path / "r"
    assert main(["next", str(study), "--data", str(tmp_path / "rec.csv"), "--theta", "nominal",
                 "--robust", "--results", str(res)]) == 0
    sm = json.loads((res / "nr" / "next" / "summary.json").read_text())
    rb = sm["robust"]
    assert rb["mode"] == "expected" and rb["K"] == 3 and rb["recorded_trials"] == 2
    assert rb["seed"] == 4 and rb["safety"]["samples"] == 3 and rb["safety"]["seed"] == 9
    assert rb["safety"]["violated_kept"] == 0
    theta_hat = json.loads((res / "nr" / "next" / "theta.json").read_text())["theta"]
    assert rb["thetas"][0] == [theta_hat[n] for n in st.model.names]
