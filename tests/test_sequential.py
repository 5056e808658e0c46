"""Sequential redesign (oed.design.sequential, oed sequential / oed next): the prior information
enters the criterion and its gradient; the loop runs >= 3 rounds; `oed next` writes the
next input of a recorded trial file."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from oed.app.cli import main
from oed.app.config import load_study
from oed.design import build_problem
from oed.experiment.setup import Experiment
from oed.design.sequential import informed_problem

# end-to-end runs of whole commands: `make test-slow` (CI runs them)
pytestmark = pytest.mark.slow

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
    from oed.experiment.subject import VirtualSubject
    from oed.app.stages import trials_frame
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


# ------------------------------------------------------------------ the Monte-Carlo
def test_replicate_seeds_are_fixed_distinct_and_spawned():
    from oed.studies.sequential_mc import replicate_seed, replicate_seeds

    s = replicate_seeds(11, 6)
    assert s == replicate_seeds(11, 6)                  # a rerun gives the same seeds
    assert s[0] == 11                                   # replicate 0: the single-run seed
    assert len(set(s)) == 6                             # every replicate its own noise
    assert replicate_seeds(11, 3) == s[:3]              # independent of the count
    kids = np.random.SeedSequence(11).spawn(6)
    assert s[1:] == [int(k.generate_state(1)[0]) for k in kids[1:]]
    assert replicate_seeds(12, 6)[1:] != s[1:]
    assert replicate_seed(11, 4) == s[4]
    with pytest.raises(ValueError):
        replicate_seed(11, -1)


def _fake_replicates(n=5, rounds=2, seed=0):
    """A replicates.csv-like frame with known random values."""
    import pandas as pd

    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        base = {m: rng.normal(size=rounds + 1) for m in ("criterion_at_truth", "rms_rel_error")}
        for s in ("sequential", "repeat", "prbs"):
            for r in range(rounds + 1):
                v = {m: base[m][r] + (0.0 if r == 0 else rng.normal()) for m in base}
                rows.append({"replicate": i, "seed": 100 + i, "strategy": s, "round": r, **v,
                             "hit_stops": bool(r == 0 and i == 1) or (s == "prbs" and r == 2
                                                                      and i < 2)})
    return pd.DataFrame(rows)


def test_aggregation_matches_a_hand_computation():
    from scipy import stats

    from oed.studies.sequential_mc import mean_interval, paired_difference, summarize_replicates

    # by hand: d = (-1, -2, 0.5, -0.5, 0): mean -0.6, sd sqrt(0.925), t_{0.975,4} = 2.776445
    d = paired_difference([-1, -2, 0.5, -0.5, 1.0], [0, 0, 0, 0, 1.0])
    assert d["mean"] == pytest.approx(-0.6) and d["sd"] == pytest.approx(np.sqrt(0.925))
    h = 2.7764451051977987 * np.sqrt(0.925) / np.sqrt(5)
    assert (d["low"], d["high"]) == pytest.approx((-0.6 - h, -0.6 + h), rel=1e-12)
    assert (d["wins"], d["losses"], d["ties"]) == (3, 1, 1)
    assert mean_interval([2.0])["low"] is None          # one replicate: no interval

    n, rounds = 5, 2
    df = _fake_replicates(n, rounds)
    mc = summarize_replicates(df, rounds)
    assert mc["replicates"] == n and mc["trials"] == [1, 2, 3]

    def col(s, r, m):
        return df[(df.strategy == s) & (df["round"] == r)].sort_values("replicate")[m].to_numpy()

    for m in ("criterion_at_truth", "rms_rel_error"):
        for s in ("sequential", "repeat", "prbs"):
            for r in range(rounds + 1):
                x = col(s, r, m)
                lo, hi = stats.t.interval(0.95, n - 1, loc=x.mean(), scale=stats.sem(x))
                got = mc["per_strategy"][s][m]
                assert got["mean"][r] == pytest.approx(x.mean(), rel=1e-12)
                assert (got["low"][r], got["high"][r]) == pytest.approx((lo, hi), rel=1e-10)
        for b in ("repeat", "prbs"):
            for r in range(1, rounds + 1):
                x = col("sequential", r, m) - col(b, r, m)
                lo, hi = stats.t.interval(0.95, n - 1, loc=x.mean(), scale=stats.sem(x))
                got = mc["paired"][f"sequential-{b}"][m]
                assert got["mean"][r - 1] == pytest.approx(x.mean(), rel=1e-12)
                assert (got["low"][r - 1], got["high"][r - 1]) == pytest.approx((lo, hi),
                                                                                rel=1e-10)
                assert got["wins"][r - 1] == int(np.sum(x < 0))
    # stops: rounds >= 1 only (the prbs of replicates 0 and 1 at round 2); round 0 apart
    assert mc["trials_past_stops"]["prbs"] == {"trials": 2, "of": n * rounds, "replicates": 2}
    assert mc["trials_past_stops"]["sequential"]["trials"] == 0
    assert mc["round0_past_stops"] == {"trials": 1, "of": n}


def test_monte_carlo_is_the_same_for_any_number_of_workers(tmp_path):
    import pandas as pd

    study = _linear_study(tmp_path)
    outs = {}
    for w in (1, 2):
        outs[w] = tmp_path / f"w{w}"
        assert main(["sequential", str(study), "--rounds", "1", "--criterion", "D",
                     "--replicates", "2", "--workers", str(w), "--no-progress",
                     "--out", str(outs[w])]) == 0
    names = sorted(p.name for p in outs[1].iterdir())
    assert names == ["inputs.csv", "manifest.json", "replicates.csv", "sequential.png",
                     "summary.json"]
    for n in names:
        assert (outs[1] / n).read_bytes() == (outs[2] / n).read_bytes(), n
    df = pd.read_csv(outs[1] / "replicates.csv")
    assert len(df) == 2 * 3 * 2 and sorted(df["replicate"].unique()) == [0, 1]
    # replicates differ (their own noise); within one, round 0 is shared by the strategies
    r0 = df[df["round"] == 0]
    assert r0.groupby("replicate")["rms_rel_error"].nunique().max() == 1
    assert r0.groupby("replicate")["rms_rel_error"].first().nunique() == 2
    s = json.loads((outs[1] / "summary.json").read_text())
    assert s["replicates"] == 2 and s["replicate_seeds"][0] == s["seed"]
    assert set(s["monte_carlo"]["paired"]) == {"sequential-repeat", "sequential-prbs"}
    # the single run (replicate 0's seed) replaces the Monte-Carlo's set in place, and its
    # rounds are replicate 0's
    assert main(["sequential", str(study), "--rounds", "1", "--criterion", "D",
                 "--out", str(outs[2])]) == 0
    single = pd.read_csv(outs[2] / "rounds.csv")
    assert not (outs[2] / "replicates.csv").exists()
    rep0 = df[df["replicate"] == 0].drop(columns=["replicate", "seed"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(rep0, single[rep0.columns])


@pytest.mark.parametrize("value", ["0", "-3", "x", "1001"])
def test_bad_replicates_exit_2_with_one_line(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as e:
        main(["sequential", str(SMALL), "--replicates", value, "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--replicates: expected an integer in [1, 1000]" in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()
