"""The population comparison (oed.studies.population, `oed population`): reproducible across
worker counts, stop counts against an independent simulation, CSV contents against a
recomputation, and the bad-argument errors."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from oed.app.cli import main
from oed.app.config import load_study
from oed.experiment.setup import Experiment
from oed.population.draws import draw_subjects
from oed.app.stages.population import POPULATION_FILES
from oed.studies.population import DESIGNS, PER_SUBJECT
from oed.population.prior import prior_samples
from oed.experiment.subject import VirtualSubject

# end-to-end runs of whole commands: `make test-slow` (CI runs them)
pytestmark = pytest.mark.slow

SMALL = Path(__file__).parent / "data" / "small.yaml"
FILES = ("subjects.csv", "inputs.csv", "inputs_theta_hat.csv", "inputs_prelim_robust.csv",
         "per_subject.csv", "trials.csv")


def _input(out, d, i):
    """The input design ``d`` gave subject ``i`` (its own for the per-subject designs)."""
    if d in PER_SUBJECT:
        name = "inputs_theta_hat.csv" if d == "local_theta_hat" else f"inputs_{d}.csv"
        return pd.read_csv(out / name)[f"subject_{i}"].to_numpy()
    return pd.read_csv(out / "inputs.csv")[d].to_numpy()


def _study(tmp_path, **prior):
    d = yaml.safe_load(SMALL.read_text())
    d["model"] = str((SMALL.parent / d["model"]).resolve())
    d.pop("estimation", None)
    d["design"]["max_iterations"] = 15           # a short design: this tests the plumbing
    d["trials"]["motor_noise"] = 0.5
    d["trials"]["multistarts"] = 1
    d["prior"] = prior or {"cv": 0.15, "seed": 3, "samples": 2,
                           "safety": {"samples": 2, "seed": 5, "level": 1.0}}
    p = tmp_path / "pop.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same tiny population (2 subjects, 1 trial, 1 prelim trial) with 1 and 2 workers."""
    tmp = tmp_path_factory.mktemp("pop")
    study = _study(tmp)
    out = {}
    for w in (1, 2):
        d = tmp / f"w{w}"
        assert main(["population", str(study), "--subjects", "2", "--trials", "1",
                     "--prelim-trials", "1", "--workers", str(w), "--no-progress",
                     "--out", str(d)]) == 0
        out[w] = d
    return study, out


def test_files_and_reproducible_for_any_number_of_workers(runs):
    _, out = runs
    for w in (1, 2):
        assert sorted(p.name for p in out[w].iterdir()) == sorted(POPULATION_FILES +
                                                                  ("manifest.json",))
    for f in FILES:
        assert (out[1] / f).read_bytes() == (out[2] / f).read_bytes(), f
    s1, s2 = (json.loads((out[w] / "summary.json").read_text()) for w in (1, 2))
    assert s1["designs"] == s2["designs"] and s1["checks"] == s2["checks"]


def test_subjects_are_the_seeded_draws_of_the_prior_population(runs):
    study_path, out = runs
    study = load_study(study_path)
    sub = pd.read_csv(out[1] / "subjects.csv")
    names = study.model.names
    expect = draw_subjects(study.model, 0.15, 2, study.trials.seed)
    np.testing.assert_array_equal(sub[names].to_numpy(), expect)
    prior, _ = prior_samples(study)
    assert not np.isin(sub[names].to_numpy(), prior).any()      # apart from the design's


def test_csv_contents_match_a_recomputation(runs):
    study_path, out = runs
    study = load_study(study_path)
    names = study.model.names
    exp = Experiment.from_study(study)
    sub = pd.read_csv(out[1] / "subjects.csv")
    per = pd.read_csv(out[1] / "per_subject.csv")
    fits = pd.read_csv(out[1] / "trials.csv")
    inp = pd.read_csv(out[1] / "inputs.csv")
    np.testing.assert_array_equal(inp["prbs"].to_numpy(), exp.baseline())
    assert len(per) == 2 * len(DESIGNS) and len(fits) == 2 * len(DESIGNS)
    for _, row in per.iterrows():
        i, d = int(row["subject"]), row["design"]
        theta = sub.loc[sub["subject"] == i, names].to_numpy()[0]
        u = _input(out[1], d, i)
        F = exp.maps.at(theta).fim(u)
        assert row["trace_F_at_truth"] == pytest.approx(np.trace(F), rel=1e-9)
        assert row["criterion_at_truth"] == pytest.approx(-np.trace(F), rel=1e-9)   # T
        f = fits[(fits["subject"] == i) & (fits["design"] == d)]
        for n in names:
            rel = f[n].to_numpy() / theta[names.index(n)] - 1
            np.testing.assert_allclose(f[f"relerr_{n}"], rel, rtol=1e-9, atol=1e-12)
            assert row[f"relmse_{n}"] == pytest.approx(np.mean(rel ** 2), rel=1e-9)
        assert row["trials_hit_stops"] == int(f["hit_stops"].sum())
        assert row["trials_converged"] == int(f["converged"].sum())
    s = json.loads((out[1] / "summary.json").read_text())
    for d in DESIGNS:
        g = per[per["design"] == d]
        v = s["designs"][d]
        assert v["trace_F"]["median"] == pytest.approx(np.median(g["trace_F_at_truth"]))
        assert v["trace_F"]["min"] == pytest.approx(g["trace_F_at_truth"].min())
        assert v["subjects_past_stops_clean"] == int(g["clean_past_stops"].sum())
        assert v["subjects_with_trial_past_stops"] == int((g["trials_hit_stops"] > 0).sum())
        for n in names:
            assert v["relmse_mean"][n] == pytest.approx(g[f"relmse_{n}"].mean())
    c = s["checks"]["robust_designs_keep_population_inside_stops"]
    assert c["holds"] == (sum(s["designs"][d]["subjects_past_stops_clean"] +
                              s["designs"][d]["subjects_with_trial_past_stops"]
                              for d in ("robust_expected", "robust_worst_case")) == 0)


def test_stop_counts_against_an_independent_simulation(runs):
    """The noise-free peaks and verdicts against the estimator's exponential-RK4 predictor
    (a different integrator and delay treatment from the virtual subject's)."""
    study_path, out = runs
    study = load_study(study_path)
    names = study.model.names
    exp = Experiment.from_study(study)
    pred = exp.predictor()
    sub = pd.read_csv(out[1] / "subjects.csv")
    per = pd.read_csv(out[1] / "per_subject.csv")
    inp = pd.read_csv(out[1] / "inputs.csv")
    vs = VirtualSubject.from_study(study)
    stops = dict(zip(vs.stop_outputs, map(float, vs.stops)))     # the model file's stops
    assert stops == {"a1": 0.26}
    outs = list(exp.model.outputs)
    decided = 0
    for _, row in per.iterrows():
        i, d = int(row["subject"]), row["design"]
        theta = sub.loc[sub["subject"] == i, names].to_numpy()[0]
        u = _input(out[1], d, i)
        y = pred.outputs(theta, u)
        past = False
        for n, lim in stops.items():
            sampled = float(np.max(np.abs(y[:, outs.index(n)])))
            peak = row[f"clean_peak_{n}"]
            # the grid peak is at least the sampled peak, and not far above it
            assert sampled <= peak + 1e-4 and peak <= sampled + 0.02, (i, d, n)
            past |= sampled > lim
            if abs(sampled - lim) > 0.02:        # clear of the stop: the verdicts agree
                decided += 1
                assert (peak > lim) == (sampled > lim), (i, d, n)
        if past:
            assert row["clean_past_stops"]
    assert decided >= len(per) // 2


@pytest.mark.parametrize("args, needle", [
    (["--subjects", "0"], "--subjects: expected an integer in [1, 1000]"),
    (["--trials", "101"], "--trials: expected an integer in [1, 100]"),
    (["--prelim-trials", "x"], "--prelim-trials: expected an integer in [1, 20]"),
    (["--workers", "0"], "--workers"),
    (["--seed", "3"], "--seed: value 3 equals the prior's seed"),
    (["--design-iterations", "0"], "--design-iterations: expected an integer in [1, 1000]"),
    (["--restart-iterations", "1001"], "--restart-iterations: expected an integer in [1, 1000]"),
    (["--route-cover", "1001"], "--route-cover: expected an integer in [0, 1000]"),
])
def test_bad_arguments_exit_2_with_one_line(tmp_path, capsys, args, needle):
    study = _study(tmp_path)
    with pytest.raises(SystemExit) as e:
        rc = main(["population", str(study), "--out", str(tmp_path / "o"), *args])
        raise SystemExit(rc)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def test_a_study_without_a_drawn_prior_is_refused(tmp_path, capsys):
    assert main(["population", str(SMALL), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "field 'prior'" in err and err.count("\n") == 1
    prior_file = tmp_path / "prior.json"
    prior_file.write_text(json.dumps([dict(zip(load_study(SMALL).model.names,
                                               load_study(SMALL).model.nominal.tolist()))]))
    study = _study(tmp_path, file=str(prior_file), samples=1)
    assert main(["population", str(study), "--out", str(tmp_path / "o")]) == 2
    assert "drawn prior" in capsys.readouterr().err


def test_lab_baselines_are_their_signals_at_the_largest_feasible_amplitude(runs):
    from oed.design import build_problem
    from oed.design.baselines import lab_signals
    study_path, out = runs
    study = load_study(study_path)
    exp = Experiment.from_study(study)
    inp = pd.read_csv(out[1] / "inputs.csv")
    local = build_problem(exp.maps.at(study.model.nominal), study.design, exp.baseline())
    sigs = lab_signals(study)
    assert set(sigs) == {"prts", "multisine"}
    for name, sig in sigs.items():
        u = inp[name].to_numpy()
        alpha = u[np.argmax(np.abs(sig))] / sig[np.argmax(np.abs(sig))]
        np.testing.assert_allclose(u, alpha * sig, rtol=1e-12, atol=1e-12)
        # feasible, and one limit is active: the input box or a linear output peak
        lim = [c.limit / float(np.max(np.abs(c.values(u)))) for c in local.constraints.outputs]
        box = study.design.input_limit / float(np.max(np.abs(u)))
        assert min(lim + [box]) == pytest.approx(1.0, rel=1e-9)


def test_prelim_robust_is_the_posterior_design_of_the_prelim_fit(runs):
    from oed.design.sequential import posterior_next
    study_path, out = runs
    study = load_study(study_path)
    names = study.model.names
    exp = Experiment.from_study(study)
    sub = pd.read_csv(out[1] / "subjects.csv")
    inp = pd.read_csv(out[1] / "inputs.csv")
    seed = study.trials.seed
    row = sub.iloc[0]
    assert row["prelim_robust_K"] == 3 and row["prelim_robust_cover"] == 2
    theta_hat = row[[f"theta_hat_{n}" for n in names]].to_numpy(float)
    s1, s2 = (int(v) for v in np.random.SeedSequence([seed, 0, 2]).generate_state(2))
    u, _, info = posterior_next(exp, theta_hat, [inp["prbs"].to_numpy()] * int(
        row["prelim_fitted"]), "expected", 2, s1, (2, s2, 1.0),
        start=inp["robust_expected"].to_numpy())
    np.testing.assert_allclose(_input(out[1], "prelim_robust", 0), u, rtol=0, atol=1e-12)
    s = json.loads((out[1] / "summary.json").read_text())
    assert list(s["designs"]) == list(DESIGNS)
    assert s["settings"]["route_cover"] == 2 and s["settings"]["design_iterations"] == 15
    for d, v in s["designs"].items():
        w = v["worst_usable_subject"]
        per = pd.read_csv(out[1] / "per_subject.csv")
        g = per[(per["design"] == d) & ~per["clean_past_stops"]]
        assert w["subjects_usable"] == len(g)
        if len(g):
            assert w["trace_F"] == pytest.approx(g["trace_F_at_truth"].min())

