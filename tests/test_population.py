"""Tests of oed.population.draws: log-normal virtual subjects around the nominal, in the box, stable,
deterministic for a seed."""
from __future__ import annotations

import numpy as np
import pytest

from oed.population.draws import PopulationError, cv_vector, draw_subjects, log_std


def test_log_std_closed_form():
    # a log-normal with log-std s has CV sqrt(exp(s^2) - 1)
    for c in (0.0, 0.05, 0.2, 1.0):
        s = float(log_std(c))
        assert np.sqrt(np.expm1(s * s)) == pytest.approx(c, rel=1e-12, abs=1e-15)


def test_cv_vector_forms(model_cfg):
    p = len(model_cfg.names)
    np.testing.assert_array_equal(cv_vector(model_cfg, 0.2), np.full(p, 0.2))
    v = cv_vector(model_cfg, {"K1": 0.3, "tau": 0.1})
    assert v[0] == 0.3 and v[model_cfg.names.index("tau")] == 0.1 and v.sum() == pytest.approx(0.4)
    np.testing.assert_array_equal(cv_vector(model_cfg, np.arange(p) / 10), np.arange(p) / 10)
    for bad, frag in ((-0.1, "outside"), (3.0, "outside"), ({"K9": 0.1}, "unknown"),
                      ([0.1, 0.2], "expected 11"), ({"K1": "x"}, "outside"), (float("nan"), "outside")):
        with pytest.raises(PopulationError, match=frag):
            cv_vector(model_cfg, bad)


def test_deterministic_prefix_and_shape(model_cfg, model):
    a = draw_subjects(model_cfg, 0.2, 5, seed=3)
    b = draw_subjects(model, 0.2, 5, seed=3)          # a built model works too
    assert a.shape == (5, len(model_cfg.names))
    assert a.tobytes() == b.tobytes()                  # bit for bit
    np.testing.assert_array_equal(draw_subjects(model_cfg, 0.2, 2, seed=3), a[:2])
    assert not np.array_equal(draw_subjects(model_cfg, 0.2, 5, seed=4), a)
    # a Generator is advanced in place: two calls continue the stream
    g = np.random.default_rng(3)
    np.testing.assert_array_equal(np.vstack([draw_subjects(model_cfg, 0.2, 2, g),
                                             draw_subjects(model_cfg, 0.2, 3, g)]), a)


def test_independent_reference_of_two_draws(model_cfg, model):
    """The subjects recomputed from the generator by hand (median = nominal, the magnitude
    drawn, stability from the eigenvalues of A)."""
    cv = 0.2
    rng = np.random.default_rng(11)
    s = np.sqrt(np.log(1.0 + cv * cv))
    ref = []
    while len(ref) < 2:
        z = rng.standard_normal(len(model_cfg.names))
        t = np.sign(model_cfg.nominal) * np.abs(model_cfg.nominal) * np.exp(s * z)
        t = np.minimum(np.maximum(t, model_cfg.lower), model_cfg.upper)
        if np.linalg.eigvals(model.matrices(t)[0]).real.max() < 0:
            ref.append(t)
    np.testing.assert_allclose(draw_subjects(model_cfg, cv, 2, 11), np.array(ref), rtol=1e-15)


def test_zero_cv_is_nominal_and_cv_of_one_does_not_move_another(model_cfg):
    np.testing.assert_array_equal(draw_subjects(model_cfg, 0.0, 3, 1),
                                  np.tile(model_cfg.nominal, (3, 1)))
    a = draw_subjects(model_cfg, {"K1": 0.2}, 1, 5)[0]
    b = draw_subjects(model_cfg, {"K1": 0.2, "J2": 0.3}, 1, 5)[0]
    assert a[0] == b[0] and a[1:].tolist() == model_cfg.nominal[1:].tolist()


def test_population_statistics(model_cfg, model):
    """Many draws: signs kept, inside the box, stable; median ~ nominal and the log-std
    ~ sqrt(ln(1 + cv^2)) where stability does not cut the tails (one parameter varied);
    with all varied, rejecting the unstable draws narrows the spread (K4: -14 %)."""
    cv = 0.1
    th = draw_subjects(model_cfg, cv, 400, seed=0)
    assert np.all(np.sign(th) == np.sign(model_cfg.nominal))
    assert np.all((th >= model_cfg.lower) & (th <= model_cfg.upper))
    assert all(model.is_stable(t) for t in th[:50])
    logs = np.log(th / model_cfg.nominal)
    # standard error of the median of 400 normals with s ~ 0.1: 1.25 s / 20 ~ 0.006
    np.testing.assert_allclose(np.median(logs, axis=0), 0.0, atol=0.025)
    sd = np.std(logs, axis=0, ddof=1)
    assert np.all(sd < 1.12 * log_std(cv)) and np.all(sd > 0.75 * log_std(cv))
    one = np.log(draw_subjects(model_cfg, {"J1": cv}, 400, seed=0)[:, 4] / model_cfg.nominal[4])
    assert abs(np.median(one)) < 0.025
    # std error of a sample std: s / sqrt(2 * 400) ~ 0.0035
    assert np.std(one, ddof=1) == pytest.approx(float(log_std(cv)), rel=0.1)


def test_clipped_into_the_box(model_cfg):
    th = draw_subjects(model_cfg, 2.0, 20, seed=2, max_attempts=100000)
    assert np.all((th >= model_cfg.lower) & (th <= model_cfg.upper))
    assert np.any(th == model_cfg.lower) or np.any(th == model_cfg.upper)


def test_redraws_unstable_and_fails_clearly(model_cfg, model):
    """Redraws are taken from the same generator; with one attempt an unstable draw fails."""
    cv = 1.0
    rng = np.random.default_rng(0)
    s = np.sqrt(np.log(2.0))
    nom = model_cfg.nominal
    first_stable, n_unstable = None, 0
    while first_stable is None:
        z = rng.standard_normal(nom.size)
        t = np.clip(nom * np.exp(s * z), model_cfg.lower, model_cfg.upper)
        if model.is_stable(t):
            first_stable = t
        else:
            n_unstable += 1
    assert n_unstable > 0, "pick a seed whose first draw is unstable"
    np.testing.assert_array_equal(draw_subjects(model_cfg, cv, 1, 0), first_stable[None])
    with pytest.raises(PopulationError, match="no stable closed loop in 1 draws"):
        draw_subjects(model_cfg, cv, 1, 0, max_attempts=1)
    with pytest.raises(PopulationError, match="n:"):
        draw_subjects(model_cfg, cv, 0, 0)


def test_reference_study_subject_as_documented():
    """studies/priess2015.yaml: the drawn subject its comment states, stable, and the PRBS keeps
    its seat inside the 0.26 rad stops; priess2015-nominal.yaml is nominal without motor noise."""
    from pathlib import Path

    from oed.app.config import load_study
    from oed.experiment.setup import Experiment
    from oed.experiment.subject import VirtualSubject

    studies = Path(__file__).resolve().parents[1] / "studies"
    s = load_study(studies / "priess2015.yaml")
    stated = [-365.37, -502.33, -96.021, -139.78, 2.7424, 2.1471, 0.10294, 0.25465, 0.31197,
              0.07543, 0.09807]
    np.testing.assert_allclose(s.theta_true, stated, rtol=1e-4)
    assert s.trials.truth.kind == "population" and s.trials.truth.seed == 1
    assert [round(v, 4) for _, v, _ in s.trials.truth.quantities] == [1.7805, 1.1032, 1.0869]
    assert s.motor.std(s.T) == pytest.approx(1.0)
    exp = Experiment.from_study(s)
    assert exp.model.is_stable(s.theta_true)
    clean, peak = VirtualSubject(exp.model, s.theta_true, s.T).simulate_clean(exp.baseline())
    assert 0.21 < peak[0] < 0.22 and np.abs(clean[:, :2]).max() < 0.22
    n = load_study(studies / "priess2015-nominal.yaml")
    np.testing.assert_array_equal(n.theta_true, n.model.nominal)
    assert n.trials.motor_noise == 0.0 and n.trials.truth.kind == "nominal"
    # the same experiment and design but the margin below the stops (the reference's covers
    # its motor noise, 0.02 rad, the nominal's only theta_hat's error, 0.005 rad) and the
    # criterion (the paper's T there, A of the full-noise information here)
    from dataclasses import replace

    assert (n.N, n.T, n.sigma, n.prbs) == (s.N, s.T, s.sigma, s.prbs)
    assert n.design.criterion == "T" and s.design.criterion == "A"
    assert replace(n.design, output_margin=s.design.output_margin, criterion="A",
                   max_iterations=s.design.max_iterations) == s.design
    assert n.motor is None and n.information_noise == "sensor" and n.estimator == "nonlinear"
    assert s.design.output_margin["a1"] == 0.02 and n.design.output_margin["a1"] == 0.005
