"""A model's population as data (``population:``): its draws against the formulas written
out by hand, the shipped populations' rejection rates, the lab's prior of a measured
stature against Monte Carlo of the conditioned population, and every bad section a
one-line error naming the file and the field."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from oed.app.config import load_study
from oed.errors import ConfigError
from oed.model.closed_loop import build_model
from oed.model.file import load_model
from oed.population.draws import PopulationError, draw, draw_population
from oed.population.lab import determined_parameters, lab_prior

REPO = Path(__file__).resolve().parents[1]
SEATED = REPO / "models" / "seated_balance.yaml"
STANDING = REPO / "models" / "standing_balance.yaml"
TRUNK = REPO / "models" / "seated_trunk.yaml"
STUDY = REPO / "studies" / "priess2015.yaml"


@pytest.fixture(scope="module")
def seated():
    return build_model(load_model(SEATED))


def _model_with(tmp_path, edit, base=SEATED, name="m.yaml"):
    d = yaml.safe_load(base.read_text())
    edit(d)
    p = tmp_path / name
    p.write_text(yaml.safe_dump(d, sort_keys=False))
    return p


def _expect(path, *fragments, loader=load_model):
    with pytest.raises(ConfigError) as exc:
        loader(path)
    msg = str(exc.value)
    assert str(path) in msg and "\n" not in msg, msg
    for f in fragments:
        assert f in msg, f"{f!r} not in {msg!r}"


# ------------------------------------------------------------------ the draws, by hand
def test_median_subject_is_the_nominal_for_both_shipped_populations():
    for f in (SEATED, STANDING):
        m = load_model(f)
        pop = m.population
        assert list(pop.names) == m.names
        np.testing.assert_allclose(pop.median_theta, m.nominal, rtol=2e-4)
        th = pop.theta(pop.log_median[None, :], np.zeros((1, len(m.names))))[0]
        np.testing.assert_allclose(th, pop.median_theta, rtol=1e-12)


def test_draws_follow_the_written_formulas(seated):
    """Rebuild the first subject from the generator's normals with the model file's
    formulas typed out here (seated_balance's population)."""
    cfg = seated.config
    pop = cfg.population
    d = draw_population(seated, 1, 11)
    rng = np.random.default_rng(11)
    # redo the attempts in order until the first accepted one: the same subject
    lo, hi = cfg.lower, cfg.upper
    fx = cfg.fixed
    s = lambda cv: np.sqrt(np.log1p(cv ** 2))                          # noqa: E731
    while True:
        z = rng.standard_normal(3 + 11)
        # quantities: H independent, (P, D) correlated 0.5 -- the Cholesky factor by hand
        zq = z[:3]
        lh = np.log(1.75) + s(0.05) * zq[0]
        lp = s(0.12) * zq[1]
        ld = s(0.12) * (0.5 * zq[1] + np.sqrt(1 - 0.25) * zq[2])
        H, P, D = np.exp([lh, lp, ld])
        r = dict(zip(pop.names, z[3:]))
        e = {n: np.exp(s(c) * r[n]) for n, c in
             (("l1", .04), ("l12", .04), ("l2", .04), ("J1", .1), ("J2", .1), ("K1", .02),
              ("K2", .02), ("K3", .02), ("K4", .02), ("tau", .08), ("T_w", .12))}
        l1, l12, l2 = 0.05714 * H * e["l1"], 0.14286 * H * e["l12"], 0.17143 * H * e["l2"]
        J1 = fx["M1"] * (0.14286 * H) ** 2 * e["J1"]
        J2 = fx["M2"] * (0.12778 * H) ** 2 * e["J2"]
        g, M1, M2 = fx["g"], fx["M1"], fx["M2"]
        whole = lambda a, b, c: g * (M1 * a + M2 * (b + c))           # noqa: E731
        w0, u0 = whole(0.05714 * 1.75, 0.14286 * 1.75, 0.17143 * 1.75), M2 * g * 0.17143 * 1.75
        K1 = -330.0 * P * whole(l1, l12, l2) / w0 * e["K1"]
        K2 = -430.0 * P * M2 * g * l2 / u0 * e["K2"]
        K3 = -85.0 * D * whole(l1, l12, l2) / w0 * e["K3"]
        K4 = -125.0 * D * M2 * g * l2 / u0 * e["K4"]
        th = np.array([K1, K2, K3, K4, J1, J2, l1, l12, l2, 0.08 * e["tau"], 0.1 * e["T_w"]])
        if np.all((th >= lo) & (th <= hi)) and np.max(seated.poles(th).real) <= -0.2:
            break
    np.testing.assert_allclose(d.theta[0], th, rtol=1e-10)
    np.testing.assert_allclose(np.exp(d.log_quantities[0]), [H, P, D], rtol=1e-12)


def test_draws_are_reproducible_and_prefix_stable(seated):
    a = draw_population(seated, 5, 3).theta
    b = draw_population(seated, 5, 3).theta
    c = draw_population(seated, 80, 3).theta          # more than one block of attempts
    assert np.array_equal(a, b)
    assert np.array_equal(a, c[:5])
    assert not np.array_equal(a, draw_population(seated, 5, 4).theta)
    # draw(): no cv -> the population; a cv -> the log-normal around the nominal
    assert np.array_equal(draw(seated.config, 5, 3), a)
    assert not np.array_equal(draw(seated.config, 5, 3, cv=0.2), a)


@pytest.mark.parametrize("path", [SEATED, STANDING], ids=["seated", "standing"])
def test_shipped_populations_reject_at_most_5_percent_and_keep_their_margin(path):
    model = build_model(load_model(path))
    d = draw_population(model, 1000, 2015)
    assert d.rejection_rate <= 0.05, (d.attempts, d.unstable, d.outside_box)
    margin = model.config.population.stability_margin
    assert margin >= 0.2
    slow = np.array([np.max(model.poles(t).real) for t in d.theta])
    assert np.all(slow <= -margin)
    assert np.all((d.theta >= model.config.lower) & (d.theta <= model.config.upper))
    # the log spread of the drawn quantities is the file's CV (1000 draws: within 10 %)
    pop = model.config.population
    sd = d.log_quantities.std(axis=0)
    np.testing.assert_allclose(sd, pop.log_std, rtol=0.1)


def test_held_parameters_and_a_restricted_study_model(seated):
    """A study estimating a subset gets that subset of each accepted draw: every subject is
    a candidate of the same stream of normals, in stream order, restricted to its columns,
    and its quantities are that candidate's."""
    full = seated.config
    sub = full.restrict(["K1", "l2", "tau"])
    d_sub = draw_population(sub, 3, 5, max_attempts=1000)
    assert d_sub.theta.shape == (3, 3)
    pop = full.population
    Z = np.random.default_rng(5).standard_normal((d_sub.attempts, 3 + 11))
    lq = pop.log_quantities(Z[:, :3])
    cand = pop.theta(lq, Z[:, 3:])[:, [0, 8, 9]]
    rows = [int(np.flatnonzero(np.all(cand == t, axis=1))[0]) for t in d_sub.theta]
    assert rows == sorted(rows) and rows[-1] == d_sub.attempts - 1
    np.testing.assert_array_equal(lq[rows], d_sub.log_quantities)


# ------------------------------------------------------------------ the lab's prior
def test_lab_prior_of_a_measured_stature_matches_monte_carlo():
    pop = load_model(SEATED).population
    pr = lab_prior(pop, pop.names, measured={"H": (1.80, 0.01)})
    assert pr.names == ("J1", "J2", "l1", "l12", "l2")
    assert determined_parameters(pop, {"H": 0}) == ["J1", "J2", "l1", "l12", "l2"]
    rng = np.random.default_rng(0)
    n = 200_000
    Z = rng.standard_normal((n, 3 + 11))
    lq = pop.log_quantities(Z[:, :3])
    lq[:, 0] = np.log(1.80) + (0.01 / 1.80) * rng.standard_normal(n)
    phi = np.log(np.abs(pop.theta(lq, Z[:, 3:])[:, list(pr.index)]))
    np.testing.assert_allclose(phi.mean(axis=0), pr.mean, atol=1e-3)
    np.testing.assert_allclose(phi.std(axis=0), pr.std, rtol=0.01)
    off = lambda C: C - np.diag(np.diag(C))                      # noqa: E731
    np.testing.assert_allclose(off(np.cov(phi.T)), off(pr.cov), atol=3e-5)
    # the regression's prediction at 1.80 m: 0.17143 * 1.80 for l2
    assert pr.median[pr.names.index("l2")] == pytest.approx(0.17143 * 1.80, rel=1e-9)


def test_lab_prior_conditions_correlated_quantities():
    """Measuring P of the correlated (P, D) pair: the gains K3, K4 (which use D) still
    depend on an unmeasured quantity, so the default leaves them out; named, they get the
    conditional spread of D given P, which Monte Carlo of the joint draws confirms."""
    pop = load_model(SEATED).population
    pr = lab_prior(pop, pop.names, measured={"H": (1.75, 0.005), "P": (1.1, 0.02)})
    assert pr.names == ("K1", "K2", "J1", "J2", "l1", "l12", "l2")
    pr2 = lab_prior(pop, pop.names, measured={"H": (1.75, 1e-6), "P": (1.1, 1e-6)},
                    parameters=["K3"])
    s = np.sqrt(np.log1p(0.12 ** 2))
    # ln D | ln P = 0.5 * ln P, std s sqrt(1 - 0.25); plus K3's own residual and l's
    rng = np.random.default_rng(1)
    n = 200_000
    Z = rng.standard_normal((n, 14))
    lq = np.column_stack([np.full(n, np.log(1.75)), np.full(n, np.log(1.1)),
                          0.5 * np.log(1.1) + s * np.sqrt(0.75) * Z[:, 0]])
    phi = np.log(np.abs(pop.theta(lq, Z[:, 3:])[:, 2]))
    assert pr2.std[0] == pytest.approx(phi.std(), rel=0.01)
    assert pr2.mean[0] == pytest.approx(phi.mean(), abs=2e-3)


def test_lab_prior_direct_values_and_errors():
    pop = load_model(SEATED).population
    pr = lab_prior(pop, pop.names, values={"tau": (0.1, 0.2)})
    assert pr.names == ("tau",) and pr.index == (9,)
    assert pr.std[0] == pytest.approx(np.sqrt(np.log1p(0.04)))
    with pytest.raises(ValueError, match="unknown quantity 'W'"):
        lab_prior(pop, pop.names, measured={"W": (1, 1)})
    with pytest.raises(ValueError, match="a prior from the measurements and a value"):
        lab_prior(pop, pop.names, measured={"H": (1.7, 0.01)}, values={"l2": (0.3, 0.1)})
    with pytest.raises(ValueError, match="no estimated parameter"):
        lab_prior(pop, pop.names)
    # a study of the gains only: stature informs none of them, the prior is None
    assert lab_prior(pop, ["K1", "K2"], measured={"H": (1.7, 0.01)}) is None


def _study_with(tmp_path, edit):
    d = yaml.safe_load(STUDY.read_text())
    d["model"] = str(SEATED)
    edit(d)
    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump(d, sort_keys=False))
    return p


def test_study_truth_and_lab_prior_from_the_population(tmp_path):
    def edit(d):
        d["trials"]["truth"] = {"draw": {"seed": 1}}
        d["lab_prior"] = {"measured": {"H": {"std": 0.01}}, "values": {"tau": {"value": 0.1,
                                                                                "cv": 0.3}}}
    st = load_study(_study_with(tmp_path, edit))
    d = draw_population(st.model, 1, 1)
    assert st.trials.truth.kind == "population"
    np.testing.assert_array_equal(st.theta_true, d.theta[0])
    H = float(np.exp(d.log_quantities[0, 0]))
    assert st.trials.truth.quantities[0][:2] == ("H", H)
    assert "seed 1" in st.trials.truth.describe(st.model.names)
    lp = st.lab_prior
    assert lp.names == ("J1", "J2", "l1", "l12", "l2", "tau")
    assert lp.median[lp.names.index("l2")] == pytest.approx(0.17143 * H)


BAD_SECTIONS = [
    ("negative cv", lambda p: p["quantities"]["H"].update(cv=-0.1),
     ["population.quantities.H.cv", "outside the allowed range"]),
    ("zero median", lambda p: p["quantities"]["H"].update(median=0.0),
     ["population.quantities.H.median", "outside the allowed range"]),
    ("singular correlation", lambda p: p.update(
        quantities={**p["quantities"], "E": {"median": 1.0, "cv": 0.1}},
        correlation={"P": {"D": 0.9, "E": 0.9}, "D": {"E": -0.9}}),
     ["population.correlation", "not positive definite"]),
    ("unknown quantity in a correlation", lambda p: p.update(correlation={"P": {"X": 0.5}}),
     ["population.correlation.P.X", "unknown quantity"]),
    ("correlation of 1", lambda p: p.update(correlation={"P": {"D": 1.0}}),
     ["population.correlation.P.D", "outside the allowed range"]),
    ("a parameter missing", lambda p: p["parameters"].pop("T_w"),
     ["population.parameters", "'T_w' is not given"]),
    ("a parameter used before it is given", lambda p: p["parameters"].update(
        l1={"value": "0.3*l2", "cv": 0.05}),
     ["population.parameters.l1.value", "unknown name 'l2'"]),
    ("a fixed parameter", lambda p: p["parameters"].update(M1={"value": 40, "cv": 0.1}),
     ["population.parameters.M1", "not an estimable parameter"]),
    ("the wrong sign", lambda p: p["parameters"].update(l1={"value": "-0.057*H", "cv": 0.05}),
     ["population.parameters.l1.value", "sign"]),
    ("a quantity named like a parameter", lambda p: p["quantities"].update(
        g={"median": 9.8, "cv": 0.1}), ["population.quantities.g", "already defined"]),
    ("negative margin", lambda p: p.update(stability_margin=-1.0),
     ["population.stability_margin", "outside the allowed range"]),
]


@pytest.mark.parametrize("name,edit,fragments", BAD_SECTIONS, ids=[b[0] for b in BAD_SECTIONS])
def test_bad_population_section_names_file_and_field(tmp_path, name, edit, fragments):
    _expect(_model_with(tmp_path, lambda d: edit(d["population"])), *fragments)


def test_every_draw_unstable_is_one_line_exit_2(tmp_path):
    """A stability margin no subject reaches: the study that draws its truth from it
    fails with one line naming the model file's population section, exit 2."""
    m = _model_with(tmp_path, lambda d: d["population"].update(stability_margin=50.0))
    pop_model = load_model(m)
    with pytest.raises(PopulationError, match=r"field 'population'.* in 20 draws"):
        draw_population(pop_model, 2, 1, max_attempts=20)

    def edit(d):
        d["model"] = str(m)
        d["trials"]["truth"] = {"draw": {"seed": 1}}
    s = _study_with(tmp_path, edit)
    r = subprocess.run([sys.executable, "-m", "oed", "fim", str(s)], capture_output=True,
                       text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and str(s) in err[0] and "trials.truth.draw" in err[0] \
        and "population" in err[0], err


def test_study_errors_of_the_population_fields(tmp_path):
    # a model without a population: a truth drawn without a cv
    s = yaml.safe_load((REPO / "studies" / "seated_trunk.yaml").read_text())
    s["model"] = str(TRUNK)
    s["trials"]["truth"] = {"draw": {"seed": 1}}
    p = tmp_path / "t.yaml"
    p.write_text(yaml.safe_dump(s, sort_keys=False))
    _expect(p, "trials.truth.draw.cv", "no 'population' section", loader=load_study)
    # measured value left out without a population truth
    def nominal_truth(d):
        d["trials"]["truth"] = "nominal"
        d["lab_prior"] = {"measured": {"H": {"std": 0.01}}}
    p = _study_with(tmp_path, nominal_truth)
    _expect(p, "lab_prior.measured.H.value", "is missing", loader=load_study)


BAD_LAB_PRIORS = [
    ("unknown quantity", {"measured": {"Z": {"value": 1.0, "std": 0.01}}},
     ["lab_prior.measured.Z", "unknown quantity"]),
    ("zero std", {"measured": {"H": {"value": 1.7, "std": 0.0}}},
     ["lab_prior.measured.H.std", "outside the allowed range"]),
    ("unknown parameter", {"values": {"K9": {"value": 1.0, "cv": 0.1}}},
     ["lab_prior.values.K9", "not an estimated parameter"]),
    ("value outside the box", {"values": {"tau": {"value": 0.9, "cv": 0.1}}},
     ["lab_prior.values.tau.value", "outside the allowed range"]),
]


@pytest.mark.parametrize("name,section,fragments", BAD_LAB_PRIORS,
                         ids=[b[0] for b in BAD_LAB_PRIORS])
def test_bad_lab_prior_names_file_and_field(tmp_path, name, section, fragments):
    _expect(_study_with(tmp_path, lambda d: d.update(lab_prior=section)), *fragments,
            loader=load_study)


def test_a_subject_of_the_population_gets_its_own_measured_prior(tmp_path):
    """The study's lab_prior as written (its spec) gives another subject the prior of its
    own stature: what `oed population` uses for each subject it meets."""
    st = load_study(STUDY)
    spec = st.lab_prior_spec
    assert spec.measured == (("H", 1.78, 0.01),)
    same = spec.prior(st.model, {"H": 1.6})
    np.testing.assert_array_equal(same.mean, st.lab_prior.mean)        # the study's value
    own = spec.prior(st.model, {"H": 1.6}, own=True)
    assert own.median[own.names.index("l2")] == pytest.approx(0.17143 * 1.6)
    # the spreads are the residuals' (1 cm is a little more of 1.6 m than of 1.78 m)
    np.testing.assert_allclose(own.std, st.lab_prior.std, rtol=5e-3)
    assert np.all(own.std > st.lab_prior.std)


def test_population_subjects_get_the_prior_of_their_own_stature():
    """`oed population` on the reference study: each subject's drawn stature, and the
    subject's context (fits, designs, criterion) with the prior of that stature."""
    from oed.experiment.setup import Experiment
    from oed.studies.population import (_subject_context, population_quantities,
                                        population_subjects)
    st = load_study(STUDY)
    q = population_quantities(st, 3, 2015)
    d = draw_population(st.model, 3, 2015)
    np.testing.assert_array_equal(population_subjects(st, 3, 2015), d.theta)
    assert [x["H"] for x in q] == list(np.exp(d.log_quantities[:, 0]))
    exp = Experiment.from_study(st)
    c = _subject_context({"study": st, "exp": exp, "est": None}, q[1])
    pr = c["study"].lab_prior
    assert pr.median[pr.names.index("l2")] == pytest.approx(0.17143 * q[1]["H"])
    assert c["exp"].maps is exp.maps and c["exp"].study is c["study"]
    assert c["est"] is not None and c["est"].prior is pr
    assert _subject_context({"study": st, "exp": exp, "est": None}, None)["est"] is None


def test_population_criterion_at_the_truth_includes_the_subjects_prior():
    """A design's criterion on a subject of the reference study's population is that of
    F(u) + F_prior of the subject's own stature (and of F(u) alone without a lab prior)."""
    from dataclasses import replace as dc_replace

    from oed.experiment.information import criterion
    from oed.experiment.setup import Experiment
    from oed.experiment.subject import VirtualSubject
    from oed.studies.population import (_evaluate_design, _subject_context,
                                        population_quantities, population_subjects)
    st = load_study(STUDY)
    theta = population_subjects(st, 2, 2015)[1]
    q = population_quantities(st, 2, 2015)[1]
    exp = Experiment.from_study(st)
    crit = criterion(st.design.criterion)
    u = exp.baseline()
    at = exp.maps.at(theta)
    subject = VirtualSubject.from_study(st, theta)
    for s, quant in ((st, q), (dc_replace(st, lab_prior=None, lab_prior_spec=None), None)):
        c = _subject_context({"study": s, "exp": dc_replace(exp, study=s), "est": None,
                              "crit": crit}, quant)
        row, fits = _evaluate_design(c, subject, at, 1, "prbs", u, theta, theta, 2015, 0)
        F = at.fim(u)
        if quant is not None:
            F = F + c["study"].lab_prior.fisher()
            pr = c["study"].lab_prior
            assert pr.median[pr.names.index("J1")] == pytest.approx(
                0.14286 ** 2 * 40.0 * q["H"] ** 2, rel=1e-4)
        assert row["criterion_at_truth"] == pytest.approx(float(crit.value(F)), rel=1e-12)
        assert fits == []
