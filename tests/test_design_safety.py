"""The safety cover of robust designs (oed.design.safety, prior.safety) and the successive
QP's handling of a prior sample whose nonlinear loop runs away (oed.design.scp)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from oed.app.config import ConfigError, load_study
from oed.design import SCPOptions, build_problem, successive_qp
from oed.design.nonlinear_limits import NonlinearState
from oed.design.robust import SampleOutputs, build_robust_problem
from oed.design.safety import SafetyCover, covered_design, robust_design
from oed.experiment.setup import Experiment
from oed.population.draws import draw_subjects
from oed.design.safety import prior_safety_cover as safety_cover
from oed.population.prior import prior_samples, safety_samples
from oed.experiment.subject import VirtualSubject

HERE = Path(__file__).parent
SMALL = HERE / "data" / "small.yaml"
REFERENCE = HERE.parent / "studies" / "priess2015.yaml"


@pytest.fixture(scope="module")
def small():
    study = load_study(SMALL)
    exp = Experiment.from_study(study)
    local = build_problem(exp.maps.at(study.model.nominal), study.design, exp.baseline())
    limits = {c.name: c.limit for c in local.constraints.outputs}
    return study, exp, local, limits


def _opt(study):
    opt = SCPOptions.from_config(study.design, "dual")
    opt.max_iterations = 200
    return opt


def _peak_ratio(study, theta, u, limits):
    """Independent check: a fresh VirtualSubject at theta, its largest |y| / limit."""
    vs = VirtualSubject(study.model, theta, study.T)
    clean, peaks = vs.simulate_clean(u)
    r = 0.0
    for j, name in enumerate(vs.model.outputs):
        if name in limits:
            top = np.max(np.abs(clean[:, j]))
            if name in vs.stop_outputs:
                top = max(top, peaks[vs.stop_outputs.index(name)])
            r = max(r, top / limits[name])
    return r


@pytest.mark.slow
def test_cover_keeps_every_safety_sample_inside_its_limits(small):
    study, exp, local, limits = small
    thetas = draw_subjects(study.model, 0.2, 2, 3)          # the criterion's samples
    safety = draw_subjects(study.model, 0.2, 10, 21)        # the cover's, drawn apart
    cover = SafetyCover(study.model, safety, study.T, limits)
    opt = _opt(study)
    plain = robust_design(local, exp.maps, thetas, "worst_case", opt,
                          lambda p: [("start", p.u0)], None)
    # without the cover the design takes some of the safety samples past a limit ...
    before = [_peak_ratio(study, th, plain.result.u, limits) for th in safety]
    assert sum(r > 1.0 for r in before) >= 2
    got = robust_design(local, exp.maps, thetas, "worst_case", opt,
                        lambda p: [("start", p.u0)], cover)
    # ... with it none, on independently built simulators; the criterion samples stay safe
    after = [_peak_ratio(study, th, got.result.u, limits) for th in np.vstack([thetas, safety])]
    assert max(after) <= 1.0 + 1e-12
    s = got.summary()
    assert s["violated_all"] == 0 and s["discarded"] == [] and s["rounds"] >= 1
    assert set(s["added_to_constraints"]) >= {i for i, r in enumerate(before) if r > 1.0}
    np.testing.assert_allclose(got.ratios, after[2:], rtol=1e-9)
    # the added samples bring only limits: the criterion is still over the 2 samples
    assert got.problem.K == 2 and len(got.problem.constraint_thetas) == len(got.added)
    assert got.result.status == "converged"


def test_cover_level_leaves_out_the_samples_the_design_violates_most():
    class Cover:                     # a stand-in: fixed peak ratios per input
        M, level = 10, 0.8
        n_discard = 2

        def __init__(self):
            self.calls = 0

        def ratios(self, u):
            self.calls += 1
            base = np.array([0.5, 3.0, 0.7, np.inf, 1.2, 0.9, 0.1, 0.95, 1.1, 0.3])
            return base * float(u[0])

    class Problem:
        def __init__(self, u0):
            self.u0 = np.asarray(u0, float)

    class Result:
        def __init__(self, u):
            self.u = np.asarray(u, float)

    built = []

    def build(indices, start):
        built.append(list(indices))
        # a start scaled into the added samples' limits (1 at the design's start)
        return Problem([1.0] if start is None else [0.8])

    cover = Cover()
    res = covered_design(build, lambda p, first: Result(p.u0), cover)
    # sample 3 diverges and sample 1 needs the most: left out; 4 and 8 pass at 1, join
    assert res.discarded == [1, 3]
    assert built == [[], [4, 8]] and res.added == [4, 8] and res.rounds == 1
    assert res.summary()["violated_kept"] == 0 and res.summary()["violated_all"] == 2


def test_a_runaway_sample_only_marks_its_own_outputs():
    class Fake:
        def __init__(self, finite):
            self.limits = {"a1": 0.2}
            self.build_seconds = 0.0
            self.finite = finite
            self.evaluations, self.seconds = 0, 0.0

        def evaluate(self, u):
            y = np.full(3, 0.1 if self.finite else np.nan)
            return NonlinearState({"a1": y}, {"a1": 0.1 if self.finite else np.inf},
                                  self.finite)

    so = SampleOutputs([Fake(True), Fake(False), Fake(True)])
    st = so.evaluate(np.zeros(3))
    assert not st.finite
    assert so.violations(st) == {"a1[0]": 0.0, "a1[1]": np.inf, "a1[2]": 0.0}


@pytest.mark.slow
def test_expected_design_leaves_its_start_despite_a_near_unstable_sample():
    """The reference study's prior holds samples whose nonlinear loop runs away under
    a step the linear rows allow (slowest pole -0.06 1/s); the expected design used to
    stop at iteration 0 (every candidate rejected, the rows shifted by the runaway)."""
    study = load_study(REFERENCE)
    exp = Experiment.from_study(study)
    nominal = study.model.nominal
    thetas, _ = prior_samples(study, nominal)
    local = build_problem(exp.maps.at(nominal), study.design, exp.baseline())
    prob = build_robust_problem(local, exp.maps, thetas, "expected")
    opt = SCPOptions.from_config(study.design, "dual")
    opt.max_iterations = 3
    res = successive_qp(prob, opt)
    assert res.iterations == 3 and res.status == "max_iterations"
    assert res.J < prob.objective(prob.u0)
    assert max(res.max_violation.values()) <= 0.0


# ------------------------------------------------------------------ the study section
def _study(tmp_path, prior, name="s.yaml"):
    d = yaml.safe_load(SMALL.read_text())
    d["model"] = str((SMALL.parent / d["model"]).resolve())
    d["prior"] = prior
    p = tmp_path / name
    p.write_text(yaml.safe_dump(d))
    return p


@pytest.mark.slow
def test_safety_section_defaults_and_draws(tmp_path, small):
    st = load_study(_study(tmp_path, {"cv": 0.2, "seed": 4, "samples": 2,
                                      "safety": {"samples": 5, "level": 0.9}}))
    sc = st.prior.safety
    assert (sc.samples, sc.seed, sc.level) == (5, 5, 0.9)        # seed: the prior's + 1
    thetas, desc = safety_samples(st)
    np.testing.assert_array_equal(thetas, draw_subjects(st.model, 0.2, 5, 5))
    assert "seed 5" in desc and "0.9" in desc
    assert safety_samples(load_study(SMALL)) is None
    cover, _ = safety_cover(st, small[2])
    assert cover.M == 5 and cover.n_discard == 0 and cover.limits == small[3]
    st2 = load_study(_study(tmp_path, {"cv": 0.2, "seed": 4,
                                       "safety": {"samples": 20, "seed": 9, "level": 0.9}}))
    assert st2.prior.safety.seed == 9
    cover2 = SafetyCover(st2.model, draw_subjects(st2.model, 0.2, 20, 9), st2.T, small[3], 0.9)
    assert cover2.n_discard == 2


def test_safety_rows_of_a_prior_file(tmp_path):
    st = load_study(SMALL)
    th = draw_subjects(st.model, 0.1, 5, 2)
    rows = [",".join(st.model.names)] + [",".join(repr(float(x)) for x in t) for t in th]
    (tmp_path / "e.csv").write_text("\n".join(rows) + "\n")
    s = load_study(_study(tmp_path, {"file": "e.csv", "samples": 2, "safety": {"level": 1}}))
    got, desc = safety_samples(s)
    np.testing.assert_array_equal(got, th[2:])
    s0 = load_study(_study(tmp_path, {"file": "e.csv", "safety": {}}))
    with pytest.raises(ConfigError, match=r"prior\.safety.*no rows"):
        safety_samples(s0)


@pytest.mark.parametrize("safety, fragments", [
    ({"samples": 0}, ["prior.safety.samples", "5000"]),
    ({"samples": 10, "level": 0.2}, ["prior.safety.level", "0.5"]),
    ({"samples": 10, "level": 1.5}, ["prior.safety.level", "1"]),
    ({"samples": 10, "lvl": 0.9}, ["prior.safety", "lvl"]),
    ({"samples": 10, "seed": -1}, ["prior.safety.seed"]),
])
def test_bad_safety_section_is_a_one_line_error(tmp_path, safety, fragments):
    with pytest.raises(ConfigError) as e:
        load_study(_study(tmp_path, {"cv": 0.2, "seed": 4, "safety": safety}))
    msg = str(e.value)
    assert "\n" not in msg and "s.yaml" in msg
    for f in fragments:
        assert f in msg, (f, msg)


def test_bad_safety_section_exits_2(tmp_path, capsys):
    from oed.app.cli import main

    p = _study(tmp_path, {"cv": 0.2, "seed": 4, "safety": {"samples": 10, "level": 2}})
    assert main(["fim", str(p)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "prior.safety.level" in err


def test_population_seed_must_differ_from_the_safety_seed(tmp_path):
    from oed.studies.population import check_population_args

    st = load_study(_study(tmp_path, {"cv": 0.2, "seed": 4, "safety": {"samples": 10}}))
    with pytest.raises(ConfigError, match=r"--seed.*prior\.safety\.seed"):
        check_population_args(st, 3, 1, 1, seed=5)


@pytest.mark.slow
def test_design_stage_writes_the_safety_cover(tmp_path):
    from oed.app.cli import main

    d = yaml.safe_load(SMALL.read_text())
    d["model"] = str((SMALL.parent / d["model"]).resolve())
    d["prior"] = {"cv": 0.2, "seed": 3, "samples": 1, "safety": {"samples": 3, "seed": 21}}
    d["design"]["robust"] = {"mode": "worst_case"}
    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump(d))
    assert main(["design", str(p), "--theta", "nominal", "--no-qcqp",
                 "--results", str(tmp_path / "r")]) == 0
    import json
    s = json.loads((tmp_path / "r" / "s" / "design" / "summary.json").read_text())
    sc = s["robust"]["safety_cover"]
    assert sc["samples"] == 3 and sc["violated_kept"] == 0 and "seed 21" in sc["cover"]
    # every safety draw inside the limits on its own simulator
    study = load_study(p)
    u = np.loadtxt(tmp_path / "r" / "s" / "design" / "input.csv", delimiter=",",
                   skiprows=1)[:, -1]
    limits = {k: v - study.design.output_margin.get(k, 0.0)
              for k, v in study.design.output_limits.items()}
    for th in draw_subjects(study.model, 0.2, 3, 21):
        assert _peak_ratio(study, th, u, limits) <= 1.0 + 1e-12
