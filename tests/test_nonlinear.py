"""The nonlinear predictor and estimator (oed.experiment.predictor, oed.identification.estimator with a predictor).

References, all independent of the predictor's scheme: central finite differences of
its own outputs (the exact AD sensitivities), the experiment maps (exact ZOH of the
linearization: the small-signal limit), the virtual subject (RK4 with an exact delay),
a linear model written in the test (the scheme must be exact there), and the CLI.
"""
from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np
import pytest

from oed.experiment import predictor as nonlinear
from oed.app.cli import main
from oed.app.config import load_model, load_study
from oed.identification.estimator import Estimator, fisher
from oed.experiment.maps import ExperimentMaps
from oed.model.closed_loop import build_model
from oed.experiment.predictor import NonlinearPredictor
from oed.experiment.signals import prbs
from oed.experiment.subject import VirtualSubject

REPO = Path(__file__).resolve().parents[1]

N, T, SIGMA = 60, 0.1, 0.003


@pytest.fixture(scope="module")
def seated():
    model = build_model(load_model(REPO / "models" / "seated_balance.yaml"))
    return model, NonlinearPredictor(model, N, T, SIGMA, compile=False)


@pytest.fixture(scope="module")
def u_big():
    """A 6 Nm PRBS: seat excursions of ~0.15 rad, well inside the nonlinearity."""
    return prbs(N, 6.0, 3, 5, 7)


def test_sensitivities_match_central_differences(seated, u_big):
    model, P = seated
    rng = np.random.default_rng(3)
    th0 = model.config.nominal
    for theta in (th0, th0 * np.exp(0.08 * rng.standard_normal(th0.size))):
        assert model.is_stable(theta)
        _, S = P.outputs_and_sensitivity(theta, u_big)            # (N, 2, p), d/dln theta
        idx = list(P.measured)
        for i in range(P.p):
            h = 1e-6
            up, dn = theta.copy(), theta.copy()
            up[i] *= np.exp(h)
            dn[i] *= np.exp(-h)
            fd = (P.outputs(up, u_big)[:, idx] - P.outputs(dn, u_big)[:, idx]) / (2 * h)
            scale = np.abs(S[:, :, i]).max()
            assert np.abs(fd - S[:, :, i]).max() <= 1e-6 * scale, model.config.names[i]


def _casadi_forward_reference(model, P):
    """The sampled trajectory and its theta-Jacobian by CasADi's own forward mode: the
    scheme's step iterated by ``mapaccum``, the ZOH maps the CasADi expression
    :func:`oed.experiment.discretize.zoh` of A(theta), B(theta), one ``jacobian`` of it all."""
    import casadi as ca
    from oed.experiment.discretize import balancing, zoh
    th = ca.MX.sym("theta", P.p)
    A, B = model.ss(th)[:2]
    h = P.T / P.substeps
    A0, B0, _, _ = model.matrices()
    Eh, Gh = zoh(A, B, h, balance=balancing(A0, B0, h))
    Eh2, Gh2 = zoh(A, B, 0.5 * h, balance=balancing(A0, B0, 0.5 * h))
    U = ca.MX.sym("u", 1, P.N)
    _, Y = P._step().mapaccum("ref", P.N)(ca.DM.zeros(P.n), U, th, Eh, Gh, Eh2, Gh2)
    Ym = Y[P.measured, :]
    return ca.Function("ref", [U, th], [Y, ca.jacobian(ca.vec(Ym), th)])


def test_sensitivities_equal_casadi_forward_mode(seated, u_big):
    """The chain rule written out per sample, with the exponentials' Frechet derivatives
    in numpy, gives CasADi's forward-mode derivative of the whole trajectory (through
    the CasADi matrix exponential) to round-off: the same derivative, computed apart."""
    model, P = seated
    ref = _casadi_forward_reference(model, P)
    rng = np.random.default_rng(11)
    th0 = model.config.nominal
    for theta in (th0, th0 * np.exp(0.08 * rng.standard_normal(th0.size))):
        Y, S = P.outputs_and_sensitivity(theta, u_big)                # (N, 2, p) d/dln theta
        Yr, J = (np.array(a) for a in ref(u_big.reshape(1, -1), theta))
        Sr = J.reshape(P.N, len(P.measured), P.p) * theta            # vec: sample-major
        np.testing.assert_allclose(Y, Yr.T, rtol=0, atol=1e-12 * np.abs(Yr).max())
        np.testing.assert_allclose(S, Sr, rtol=0, atol=1e-10 * np.abs(Sr).max())


def test_matrix_derivatives_match_central_differences(seated):
    """The ZOH maps' theta-derivatives (Frechet derivatives of the exponential, the full
    step by the product rule) against central differences of the maps themselves."""
    model, P = seated
    n, p = P.n, P.p
    theta = model.config.nominal * np.exp(0.05 * np.random.default_rng(4).standard_normal(p))
    P._mats_cache = None
    m, (DE, DG, DE2, DG2) = P._matrices(theta, derivatives=True)
    h = 1e-6
    for i in range(p):
        up, dn = theta.copy(), theta.copy()
        up[i] += h * theta[i]
        dn[i] -= h * theta[i]
        P._mats_cache = None
        mu = P._matrices(up, derivatives=False)[0]
        P._mats_cache = None
        md = P._matrices(dn, derivatives=False)[0]
        fd = (mu - md) / (2 * h * theta[i])
        got = np.concatenate([DE[i * n:(i + 1) * n].ravel(order="F"), DG[:, i],
                              DE2[i * n:(i + 1) * n].ravel(order="F"), DG2[:, i]])
        scale = np.abs(got).max() + np.abs(m).max() / abs(theta[i])
        assert np.abs(fd - got).max() <= 1e-7 * scale, model.config.names[i]
    P._mats_cache = None


def test_small_signal_limit_is_the_linear_maps(seated, u_big):
    """y_nl(eps u) / eps -> the maps' y(u); the seated loop's remainder is cubic."""
    model, P = seated
    theta = model.config.nominal
    maps = ExperimentMaps(model, N, T, SIGMA)
    at = maps.at(theta)
    y_lin = at.outputs(u_big)
    for eps, tol in ((1e-2, 2e-4), (1e-3, 2e-6)):
        y = P.outputs(theta, eps * u_big) / eps
        assert np.abs(y - y_lin).max() <= tol * np.abs(y_lin).max(), eps
    # and the sensitivities: the nonlinear F(eps u) / eps^2 -> the maps' F(u)
    F_nl = P.fim(theta, 1e-3 * u_big) / 1e-6
    F_lin = at.fim(u_big)
    np.testing.assert_allclose(F_nl, F_lin, rtol=1e-4, atol=1e-4 * np.abs(F_lin).max())
    # at 6 Nm the two models differ by far more than the round-off (about 5 %)
    d = np.abs(P.outputs(theta, u_big) - y_lin).max() / np.abs(y_lin).max()
    assert 0.01 < d < 0.2, d


LINEAR = textwrap.dedent("""\
    name: linear_oscillator
    input: {name: torque, unit: Nm}
    coordinates:
      q: {unit: rad}
    parameters:
      J: {nominal: 0.8, lower: 0.1, upper: 5.0, unit: kg m^2}
      k: {nominal: 30.0, lower: 1.0, upper: 200.0, unit: Nm/rad}
      K: {nominal: -10.0, lower: -100.0, upper: -1.0, unit: Nm/rad}
      tau: {nominal: 0.1, lower: 0.02, upper: 0.3, unit: s}
    mechanics:
      kinetic: 0.5*J*dq^2
      potential: 0.5*k*q^2
      forces:
        q: torque - 2*dq + act
    loop:
      - {name: fb, type: gain, gains: {q: K}, output: v}
      - {name: delay, type: delay, input: v, time: tau, pade_order: 4, output: act}
    outputs:
      q: {expression: q, unit: rad, measured: true, noise: 0.002}
    """)


def test_exact_for_a_linear_model(tmp_path):
    """No remainder: the exponential scheme is the exact ZOH, whatever the step count."""
    (tmp_path / "lin.yaml").write_text(LINEAR)
    model = build_model(load_model(tmp_path / "lin.yaml"))
    u = prbs(N, 1.0, 2, 5, 3)
    maps = ExperimentMaps(model, N, T, 0.002)
    theta = model.config.nominal
    at = maps.at(theta)
    for m in (1, 3):
        P = NonlinearPredictor(model, N, T, 0.002, substeps=m, compile=False)
        y, S = P.outputs_and_sensitivity(theta, u)
        scale = np.abs(at.outputs(u)).max()
        assert np.abs(y - at.outputs(u)).max() <= 1e-11 * scale
        Sl = at.sensitivity(u)
        assert np.abs(S - Sl).max() <= 1e-9 * np.abs(Sl).max()


def test_agrees_with_the_virtual_subject(seated, u_big):
    """The Pade predictor vs RK4 with an exact delay (a different integrator and delay)."""
    model, P = seated
    theta = model.config.nominal
    clean, _ = VirtualSubject(model, theta, T).simulate_clean(u_big)
    y = P.outputs(theta, u_big)
    idx = list(P.measured)
    err = np.abs(y[:, idx] - clean[:, idx]).max()
    assert err <= 1e-5, err              # 1/300 of the sensor noise
    # more substeps change nothing that matters: the scheme has converged
    fine = NonlinearPredictor(model, N, T, SIGMA, substeps=8, compile=False)
    assert np.abs(fine.outputs(theta, u_big)[:, idx] - y[:, idx]).max() <= 2e-6


@pytest.mark.slow
def test_compiled_equals_the_virtual_machine_and_is_cached(tmp_path, monkeypatch):
    """Generated C gives the VM's numbers; a second build loads the cached library."""
    monkeypatch.setenv("OED_CACHE", str(tmp_path / "cache"))
    model = build_model(load_model(REPO / "models" / "seated_trunk.yaml"))
    n = 30
    u = prbs(n, 2.0, 2, 5, 3)
    theta = model.config.nominal
    vm = NonlinearPredictor(model, n, T, SIGMA, compile=False)
    cc = NonlinearPredictor(model, n, T, SIGMA, compile=True)
    libs = sorted((tmp_path / "cache").glob("*.so"))
    if not libs:
        pytest.skip("no C compiler on this machine")
    assert len(libs) == 2
    y0, S0 = vm.outputs_and_sensitivity(theta, u)
    y1, S1 = cc.outputs_and_sensitivity(theta, u)
    np.testing.assert_allclose(y1, y0, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(S1, S0, rtol=1e-10, atol=1e-12 * np.abs(S0).max())

    def no_compiler(*a, **k):
        raise AssertionError("recompiled although the library is cached")

    monkeypatch.setattr(nonlinear.subprocess, "run", no_compiler)
    again = NonlinearPredictor(model, n, T, SIGMA, compile=True)
    np.testing.assert_array_equal(again.outputs(theta, u), y1)


def test_compile_failure_falls_back_to_the_vm(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("OED_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    model = build_model(load_model(REPO / "models" / "seated_trunk.yaml"))
    P = NonlinearPredictor(model, 20, T, SIGMA, compile=True)
    assert "failed" in caplog.text
    assert not list((tmp_path / "cache").glob("*.so"))
    vm = NonlinearPredictor(model, 20, T, SIGMA, compile=False)
    u = prbs(20, 2.0, 2, 5, 3)
    np.testing.assert_array_equal(P.outputs(model.config.nominal, u),
                                  vm.outputs(model.config.nominal, u))


@pytest.mark.slow
def test_nonlinear_fit_recovers_the_subject(seated):
    """Data from the nonlinear exact-delay subject: the nonlinear fit lands within a few
    Cramer-Rao std of the truth; the linearized fit's residual cost is larger."""
    model, _ = seated
    n = 150
    u = prbs(n, 6.0, 4, 6, 1)
    theta = model.config.nominal
    maps = ExperimentMaps(model, n, T, SIGMA)
    P = NonlinearPredictor(model, n, T, SIGMA, compile=False)
    trial = VirtualSubject(model, theta, T, sigma=SIGMA).simulate(u, seed=4)
    start = np.clip(theta * np.exp(0.1 * np.random.default_rng(1).standard_normal(theta.size)),
                    model.config.lower, model.config.upper)
    nl = Estimator(maps, predictor=P).fit(u, trial.y, theta0=start, multistarts=1)
    lin = Estimator(maps).fit(u, trial.y, theta0=start, multistarts=1)
    assert nl.converged and lin.converged
    assert Estimator(maps, predictor=P).kind == "nonlinear"
    cov = np.linalg.inv(fisher(maps, theta, u, predictor=P))
    z = (nl.theta - theta) / np.sqrt(np.diag(cov))
    assert np.all(np.abs(z) < 4.0), dict(zip(model.config.names, z.round(2)))
    # a correct model's cost is about (m N - p) / 2; the linearized model's is above
    assert nl.cost < lin.cost
    assert abs(nl.cost - (2 * n - P.p) / 2) < 4 * np.sqrt(2 * n) / 2 + 10


def test_estimator_rejects_a_mismatched_predictor(seated):
    model, P = seated
    maps = ExperimentMaps(model, N + 1, T, SIGMA)
    with pytest.raises(ValueError, match="does not match"):
        Estimator(maps, predictor=P)
    maps = ExperimentMaps(model, N, T, 2 * SIGMA)
    with pytest.raises(ValueError, match="Sigma"):
        Estimator(maps, predictor=P)


@pytest.mark.slow
def test_fim_cli_computes_either_estimator(capsys, tmp_path):
    study_path = REPO / "tests" / "data" / "small.yaml"
    study = load_study(study_path)
    model = build_model(study.model)
    u = prbs(study.N, study.prbs.amplitude, study.prbs.clock_period, study.prbs.register_bits,
             study.prbs.seed)
    out = {}
    for kind in ("linear", "nonlinear"):
        assert main(["fim", str(study_path), "--estimator", kind, "--json"]) == 0
        out[kind] = json.loads(capsys.readouterr().out)
        assert out[kind]["estimator"] == kind
    maps = ExperimentMaps(model, study.N, study.T, study.Sigma)
    P = NonlinearPredictor(model, study.N, study.T, study.Sigma, compile=False)
    theta = study.model.nominal
    np.testing.assert_allclose(out["linear"]["fim"], maps.at(theta).fim(u), rtol=1e-10)
    np.testing.assert_allclose(out["nonlinear"]["fim"], P.fim(theta, u), rtol=1e-10)
    # the default is the study's estimator (small.yaml: nonlinear)
    assert main(["fim", str(study_path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["estimator"] == "nonlinear"


def test_matrix_cache_gives_the_uncached_results(seated, u_big):
    """The predictor keeps the last theta's ZOH matrices (the trajectory needs them without
    their Jacobian, the sensitivities with it): any order of calls at any thetas gives the
    numbers of a fresh predictor, bit for bit."""
    model, P = seated
    th0 = model.config.nominal
    th1 = th0 * np.exp(0.05 * np.random.default_rng(5).standard_normal(th0.size))
    fresh = NonlinearPredictor(model, N, T, SIGMA, compile=False)
    calls = [("y", th0), ("s", th0), ("y", th0), ("y", th1), ("s", th1), ("s", th0), ("y", th1)]
    for kind, th in calls:
        if kind == "y":
            got = P.outputs(th, u_big)
            fresh._mats_cache = None
            want = fresh.outputs(th, u_big)
            np.testing.assert_array_equal(got, want)
        else:
            got = P.outputs_and_sensitivity(th, u_big)
            fresh._mats_cache = None
            want = fresh.outputs_and_sensitivity(th, u_big)
            for a, b in zip(got, want):
                np.testing.assert_array_equal(a, b)
    # the matrices without their derivatives are the same numbers as with them
    P._mats_cache = None
    m0, d0 = P._matrices(th1, derivatives=False)
    P._mats_cache = None
    m, d = P._matrices(th1, derivatives=True)
    assert d0 is None and len(d) == 4
    np.testing.assert_array_equal(m0, m)


def test_trajectory_in_blocks_equals_one_call(seated, u_big):
    """The trajectory in blocks (the state and its sensitivity carried from block to
    block, the last block padded) gives the one-call trajectory's outputs and
    sensitivities to round-off, with the work space of one block."""
    model, P = seated                                   # N = 60: one block
    B = NonlinearPredictor(model, N, T, SIGMA, compile=False, max_block=25)
    assert (B.blocks, B.block, P.blocks, P.block) == (3, 20, 1, 60)
    B7 = NonlinearPredictor(model, N, T, SIGMA, compile=False, max_block=7)
    assert B7.blocks * B7.block > N                     # 9 blocks of 7: the last padded
    th = model.config.nominal * np.exp(0.05 * np.random.default_rng(8).standard_normal(P.p))
    y1 = P.outputs(th, u_big)
    Y1, S1 = P.outputs_and_sensitivity(th, u_big, whiten=True)
    for Q in (B, B7):
        np.testing.assert_allclose(Q.outputs(th, u_big), y1, rtol=1e-12, atol=1e-14)
        Y, S = Q.outputs_and_sensitivity(th, u_big, whiten=True)
        np.testing.assert_allclose(Y, Y1, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(S, S1, rtol=1e-11, atol=1e-11 * np.abs(S1).max())
        np.testing.assert_allclose(Q.fim(th, u_big), P.fim(th, u_big), rtol=1e-11)
    # the derivative's work space is that of one block, not of all N samples
    assert B7._jac.sz_w() < P._jac.sz_w() / 5
