"""The input Jacobian of the nonlinear closed loop (the design's output-limit rows).

References: central finite differences of the predictor's own trajectory (exact
for the scheme up to the difference error) and of the virtual subject (exact
delay, 1 ms grid: the loop the check simulates).
"""
import numpy as np
import pytest

from oed.app.config import load_study
from oed.design.nonlinear_limits import NonlinearOutputs
from oed.experiment.predictor import NonlinearPredictor
from oed.experiment.setup import Experiment
from oed.experiment.signals import prbs

N = 40


@pytest.fixture(scope="module")
def setup():
    study = load_study("studies/priess2015.yaml")
    exp = Experiment.from_study(study)
    model = exp.maps.model
    theta = np.asarray(study.model.nominal, dtype=float)
    # an input that drives the loop well into its nonlinear range (10 Nm PRBS)
    u = prbs(N, 10.0, 3, 7, 5)
    return study, exp, model, theta, u


def _fd_rows(fun, u, out, ks, h=1e-4):
    """Central differences d fun(u)[k, out] / d u_j: (len(ks), N)."""
    J = np.zeros((len(ks), u.size))
    for j in range(u.size):
        e = np.zeros(u.size)
        e[j] = h
        J[:, j] = (fun(u + e)[ks, out] - fun(u - e)[ks, out]) / (2 * h)
    return J


def test_predictor_input_jacobian_matches_finite_differences(setup):
    _, _, model, theta, u = setup
    pred = NonlinearPredictor(model, N, 0.1, compile=False)
    outs = list(model.outputs)
    ks = np.array([5, 17, 30, 39])
    for name in ("a1", "a2"):
        j = outs.index(name)
        J = pred.input_jacobian_rows(theta, u, np.full(ks.size, j), ks)
        ref = _fd_rows(lambda v: pred.outputs(theta, v), u, j, ks)
        assert np.max(np.abs(J - ref)) <= 1e-6 * np.max(np.abs(ref))
        # causal: sample k (t = (k + 1) T) does not depend on u_j for j > k
        for i, k in enumerate(ks):
            assert np.all(J[i, k + 1:] == 0.0)
    # more rows than one batch of adjoint directions, in any order
    ks2 = np.arange(N)[::-1]
    J2 = pred.input_jacobian_rows(theta, u, np.zeros(N, int), ks2)
    ref2 = _fd_rows(lambda v: pred.outputs(theta, v), u, 0, ks2)
    assert np.max(np.abs(J2 - ref2)) <= 1e-6 * np.max(np.abs(ref2))


def test_predictor_input_jacobian_rejects_bad_rows(setup):
    _, _, model, theta, u = setup
    pred = NonlinearPredictor(model, N, 0.1, compile=False)
    with pytest.raises(ValueError, match="out of range"):
        pred.input_jacobian_rows(theta, u, [0], [N])
    with pytest.raises(ValueError, match="same length"):
        pred.input_jacobian_rows(theta, u, [0, 1], [3])


def test_limit_rows_follow_the_subject_better_than_the_linear_model(setup):
    """The rows the design uses are close to the derivative of what the check simulates
    (the exact-delay subject), and much closer than the linear model's Toeplitz rows."""
    study, exp, model, theta, u = setup
    nl = NonlinearOutputs(model, theta, 0.1, {"a1": 0.26, "a2": 0.26})
    st = nl.evaluate(u)
    ks = np.array([int(np.argmax(np.abs(st.samples["a1"]))), 20, 33])
    rows = nl.jacobian(u, st, {"a1": ks, "a2": ks})
    outs = list(model.outputs)
    # the linear model's rows: the leading N x N block of the causal Toeplitz map
    G = {n: exp.maps.at(theta).toeplitz(n)[:N, :N] for n in ("a1", "a2")}

    def samples(v):
        return nl.subject.simulate_clean(v)[0]

    for name in ("a1", "a2"):
        k = ks.copy()
        if name == "a1":            # stops: the row of the interval's larger end sample
            ys = np.abs(st.samples[name])
            k = np.where((k > 0) & (ys[np.maximum(k - 1, 0)] > ys[k]), k - 1, k)
        ref = _fd_rows(samples, u, outs.index(name), k)
        err_nl = np.linalg.norm(rows[name] - ref) / np.linalg.norm(ref)
        err_lin = np.linalg.norm(G[name][k] - ref) / np.linalg.norm(ref)
        assert err_nl < 0.02 and err_nl < 0.25 * err_lin, (name, err_nl, err_lin)
    assert nl.jacobian_rows == 2 * ks.size


def test_jacobian_engine_is_built_once_per_model_file(setup):
    """The safety cover builds one closed loop per subject from the same model file; they
    share one row-Jacobian engine (each build costs seconds), and the rows it gives a
    subject are those of an engine built for that subject's own closed loop."""
    from oed.design.nonlinear_limits import jacobian_engine
    from oed.model.closed_loop import build_model
    study, _, model, theta, u = setup
    other = build_model(study.model)                 # a second closed loop, same file
    assert other is not model and other.config is model.config
    assert jacobian_engine(other, N, 0.1) is jacobian_engine(model, N, 0.1)
    assert jacobian_engine(model, N + 1, 0.1) is not jacobian_engine(model, N, 0.1)
    theta2 = theta * 1.05
    nl = NonlinearOutputs(study.model, theta2, 0.1, {"a2": 0.26})   # from the file
    st = nl.evaluate(u)
    ks = np.array([3, 17, 30])
    shared = nl.jacobian(u, st, {"a2": ks})["a2"]
    own = NonlinearPredictor(nl.subject.model, N, 0.1, compile=False)
    ref = own.input_jacobian_rows(theta2, u, np.full(ks.size, list(model.outputs).index("a2")),
                                  ks)
    np.testing.assert_allclose(shared, ref, rtol=1e-10, atol=1e-12)


def test_shifted_rows_keep_the_iterate_feasible_beyond_the_limit():
    """A shift taken from a rejected candidate can put the modelled y at the iterate beyond
    the limit; the row then may only not move outwards, so d = 0 stays feasible."""
    from oed.design.constraints import OutputLimit

    N = 6
    G = np.tril(np.ones((N, N))) * 0.1
    c = OutputLimit("a1", G, 0.24)
    u = np.zeros(N)
    shift = np.array([0.0, 0.2, -0.2404, 0.2403, 0.239, -0.1])
    _, lo, hi = c.all_rows(u, 1.0, 0.0, shift=shift, tighten=1e-3)
    assert np.all(lo <= 0.0) and np.all(hi >= 0.0)
    # beyond the limit: the bound is the modelled value itself (no step outwards)
    assert lo[2] == 0.0 and hi[3] == 0.0
    # within the tightened limit: the tightened bound; between it and the limit: |y|
    assert hi[1] == pytest.approx(0.24 - 1e-3 - 0.2)
    assert hi[4] == 0.0
