"""Sequential redesign (oed.sequential, oed sequential / oed next): the prior information
enters the criterion and its gradient; the loop runs >= 3 rounds; `oed next` writes the
next input of a recorded trial file."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from oed.cli import main
from oed.config import load_study
from oed.design import build_problem
from oed.experiment import Experiment
from oed.sequential import informed_problem

SMALL = Path(__file__).parent / "data" / "small.yaml"


def _linear_study(tmp_path):
    d = yaml.safe_load(SMALL.read_text())
    d["model"] = str((SMALL.parent / d["model"]).resolve())
    d["estimator"] = "linear"              # fast fits for the tests
    d.pop("estimation", None)
    d["trials"]["truth"] = {"draw": {"cv": 0.1, "seed": 3}}
    p = tmp_path / "seq.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


@pytest.mark.parametrize("crit", ["D", "A"])
def test_prior_information_enters_the_criterion_and_its_gradient(crit):
    study = load_study(SMALL)
    exp = Experiment.from_study(study)
    at = exp.maps.at(study.model.nominal)
    u_prev = exp.baseline()
    local = build_problem(at, study.design, u_prev, crit, nonlinear=False)
    F_prior = at.fim(u_prev)
    prob = informed_problem(local, F_prior)
    u = 0.5 * u_prev + 0.4 * np.sin(0.7 * np.arange(study.N))
    J, g, F = prob.objective_and_gradient(u)
    np.testing.assert_allclose(F, F_prior + at.fim(u), rtol=1e-13)
    assert J == pytest.approx(local.criterion.value(F_prior + at.fim(u)), rel=1e-13)
    h = 1e-3
    for i in (0, 11, 30, 58):
        e = np.zeros(study.N)
        e[i] = h
        fd = (prob.objective(u + e) - prob.objective(u - e)) / (2 * h)
        assert g[i] == pytest.approx(fd, rel=2e-4, abs=1e-4 * np.max(np.abs(g)))
    # the prior changes the design's gradient (not only its value) for D and A
    assert not np.allclose(g, local.objective_and_gradient(u)[1])


def test_sequential_stage_and_next(tmp_path):
    study = _linear_study(tmp_path)
    res = tmp_path / "r"
    assert main(["sequential", str(study), "--rounds", "3", "--criterion", "D",
                 "--results", str(res)]) == 0
    out = res / "seq" / "sequential"
    s = json.loads((out / "summary.json").read_text())
    assert s["rounds"] == 3 and set(s["final"]) == {"sequential", "repeat", "prbs"}
    rounds = __import__("pandas").read_csv(out / "rounds.csv")
    assert sorted(rounds["round"].unique()) == [0, 1, 2, 3]
    # the same noise per round: round 0 is shared by every strategy
    r0 = rounds[rounds["round"] == 0]
    assert r0["rms_rel_error"].nunique() == 1
    # the designed strategies collect more information than the PRBS (criterion at the truth)
    fin = rounds[rounds["round"] == 3].set_index("strategy")["criterion_at_truth"]
    assert fin["sequential"] < fin["prbs"] and fin["repeat"] < fin["prbs"]
    assert (out / "sequential.png").stat().st_size > 0
    assert (out / "manifest.json").exists() or any(out.glob("*manifest*"))

    # lab mode: the recorded trials in the format of `oed fit`
    st = load_study(study)
    exp = Experiment.from_study(st)
    from oed.simulate import VirtualSubject
    from oed.stages import trials_frame
    subj = VirtualSubject.from_study(st, st.theta_true)
    u = 0.8 * exp.baseline()         # the full PRBS takes this subject past its stops
    y = [subj.simulate(u, seed=k).y for k in range(2)]
    trials_frame([u, u], y, st.T, st.model).to_csv(tmp_path / "rec.csv", index=False)
    assert main(["next", str(study), "--data", str(tmp_path / "rec.csv"), "--theta", "nominal",
                 "--results", str(res)]) == 0
    nxt = res / "seq" / "next"
    sm = json.loads((nxt / "summary.json").read_text())
    assert sm["trials"] == 2 and sm["J_total"] < sm["J_total_prbs"]
    un = __import__("pandas").read_csv(nxt / "input.csv")
    assert len(un) == st.N and np.max(np.abs(un["u"])) <= st.design.input_limit
    assert (nxt / "robot_input.csv").exists()


def test_next_rejects_a_bad_trial_file(tmp_path, capsys):
    study = _linear_study(tmp_path)
    (tmp_path / "bad.csv").write_text("trial,t,u,a1,a2\n0,0,1,0,0\n")
    assert main(["next", str(study), "--data", str(tmp_path / "bad.csv"),
                 "--results", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "bad.csv" in err and "N = 60" in err and err.count("\n") == 1
