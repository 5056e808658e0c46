"""Tests of oed.model.closed_loop: the closed loop against an independent python-control build.

The reference closed loop is assembled here from the spec alone:
* the plant from the spec's closed-form M, C, K (robot spring-damper closed),
* the human gains v = K z, z = [a1, a2, a1', a2'],
* the delay: control.pade(1, n) realized by control.tf2ss, diagonally balanced with
  scipy's gebal (matrix_balance) and time-scaled to tau (A/tau, B/tau) -- a different,
  well-conditioned realization from the code's Gramian balancing (the companion form of
  control.pade(0.08, 5) has cond ~ 1e10 and would add realization round-off),
* the muscle lag 1/(T_w s + 1), and delta = a2 - a1,
wired with control.interconnect.  A second reference needs no realization at all: the
frequency response from the second-order form
    q(s) = [M s^2 + C s + K - e_h L(s) (K_p + s K_v)]^-1 e_u u(s),
    L(s) = pade(s) / (T_w s + 1)
evaluated with control.pade's polynomials.  Only realization-invariant quantities are
compared: poles, DC gains, frequency responses and discrete Markov parameters.
"""
from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.linalg as sla
from scipy.optimize import linear_sum_assignment
from scipy.signal import cont2discrete

from dataclasses import replace

from oed.experiment.maps import ExperimentMaps
from oed.model.closed_loop import build_model

#: The estimated parameters in the spec's (the paper's Table 1) order.
PARAMETER_ORDER = ("K1", "K2", "K3", "K4", "J1", "J2", "l1", "l12", "l2", "tau", "T_w")

T_SAMPLE = 0.1
N_MARKOV = 50
OMEGA = np.logspace(-2, 3, 120)   # rad/s


# --------------------------------------------------------------------------- reference
def spec_mck(theta, fixed):
    """The spec's closed-form M, C, K (typed in from seated-balance-model.md)."""
    p = dict(zip(PARAMETER_ORDER, np.asarray(theta, dtype=float)))
    g, M1, M2 = fixed["g"], fixed["M1"], fixed["M2"]
    k_h, c_h, k_r, c_r = fixed["k_h"], fixed["c_h"], fixed["k_r"], fixed["c_r"]
    J1, J2, l1, l12, l2 = p["J1"], p["J2"], p["l1"], p["l12"], p["l2"]
    M = np.array([[J1 + M1 * l1**2 + M2 * l12**2, M2 * l12 * l2], [M2 * l12 * l2, J2 + M2 * l2**2]])
    C = np.array([[c_r + c_h, -c_h], [-c_h, c_h]])
    K = np.array([[k_r + k_h - g * (M1 * l1 + M2 * l12), -k_h], [-k_h, k_h - g * M2 * l2]])
    return M, C, K


def ref_pade_ss(tau, n):
    """Well-scaled realization of control.pade(tau, n): balanced at tau = 1, time-scaled."""
    sys1 = control.tf2ss(*control.pade(1.0, n))
    A1, T = sla.matrix_balance(np.asarray(sys1.A), permute=False)   # A1 = T^-1 A T
    B1 = np.linalg.solve(T, np.asarray(sys1.B))
    C1 = np.asarray(sys1.C) @ T
    return A1 / tau, B1 / tau, C1, np.asarray(sys1.D)


def ref_closed_loop(theta, fixed, n_pade=5):
    """The closed loop from u to (a1, a2, delta, u_h) via control.interconnect."""
    th = dict(zip(PARAMETER_ORDER, np.asarray(theta, dtype=float)))
    M, C, K = spec_mck(theta, fixed)
    Mi = np.linalg.inv(M)
    Ap = np.block([[np.zeros((2, 2)), np.eye(2)], [-Mi @ K, -Mi @ C]])
    Bp = np.vstack([np.zeros((2, 2)), Mi @ np.array([[1.0, -1.0], [0.0, 1.0]])])
    z = ["a1", "a2", "da1", "da2"]
    plant = control.ss(Ap, Bp, np.eye(4), np.zeros((4, 2)), inputs=["u", "u_h"], outputs=z,
                       name="plant")
    gains = control.ss([], [], [], [[th["K1"], th["K2"], th["K3"], th["K4"]]], inputs=z,
                       outputs=["v"], name="gains")
    Ad, Bd, Cd, Dd = ref_pade_ss(th["tau"], n_pade)
    delay = control.ss(Ad, Bd, Cd, Dd, inputs=["v"], outputs=["vd"], name="delay")
    Tw = th["T_w"]
    lag = control.ss([[-1 / Tw]], [[1 / Tw]], [[1.0]], [[0.0]], inputs=["vd"], outputs=["u_h"],
                     name="muscle")
    diff = control.ss([], [], [], [[-1.0, 1.0]], inputs=["a1", "a2"], outputs=["delta"], name="diff")
    sys = control.interconnect([plant, gains, delay, lag, diff], inplist=["u"],
                               outlist=["a1", "a2", "delta", "u_h"])
    return tuple(np.asarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D))


def ref_freq_response(theta, fixed, s, n_pade=5):
    """Realization-free closed-loop frequency response (len(s), 4) from the second-order form."""
    th = dict(zip(PARAMETER_ORDER, np.asarray(theta, dtype=float)))
    M, C, K = spec_mck(theta, fixed)
    num, den = control.pade(th["tau"], n_pade)
    Kp = np.array([th["K1"], th["K2"]])
    Kv = np.array([th["K3"], th["K4"]])
    eu, eh = np.array([1.0, 0.0]), np.array([-1.0, 1.0])
    out = []
    for si in s:
        L = np.polyval(num, si) / np.polyval(den, si) / (th["T_w"] * si + 1)
        Z = M * si**2 + C * si + K - L * np.outer(eh, Kp + si * Kv)
        q = np.linalg.solve(Z, eu)
        uh = L * (Kp + si * Kv) @ q
        out.append([q[0], q[1], q[1] - q[0], uh])
    return np.array(out)


def ref_dc_gain(theta, fixed):
    th = dict(zip(PARAMETER_ORDER, np.asarray(theta, dtype=float)))
    _, _, K = spec_mck(theta, fixed)
    Kp = np.array([th["K1"], th["K2"]])
    q = np.linalg.solve(K - np.outer([-1.0, 1.0], Kp), [1.0, 0.0])
    return np.array([q[0], q[1], q[1] - q[0], Kp @ q])


def freq_response(A, B, C, D, s):
    n = A.shape[0]
    return np.array([(C @ np.linalg.solve(si * np.eye(n) - A, B) + D).ravel() for si in s])


def markov(A, B, C, T, N):
    """h_m = C Ad^(m-1) Bd, m = 1..N, by scipy's exact ZOH (expm of the augmented matrix)."""
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = A * T, B * T
    E = sla.expm(aug)
    Ad, Bd = E[:n, :n], E[:n, n:]
    h, x = [], Bd
    for _ in range(N):
        h.append((C @ x).ravel())
        x = Ad @ x
    return np.array(h)


def pole_match(a, b):
    """Max relative pole distance after optimal pairing."""
    cost = np.abs(a[:, None] - b[None, :])
    r, c = linear_sum_assignment(cost)
    return np.max(np.abs(a[r] - b[c]) / np.abs(b[c]))


def markov_err(h, href):
    """Per-sample relative error: |h_m - href_m| / |href_m| (vector 2-norm over outputs),
    which is meaningful for stable and unstable points alike."""
    return np.max(np.linalg.norm(h - href, axis=1) / np.linalg.norm(href, axis=1))


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def all_points(box_points, stable_points):
    return np.vstack([box_points, stable_points[1:]])


# --------------------------------------------------------------------------- structure
def test_structure(model):
    assert model.n_states == 10
    assert model.n_params == 11
    assert list(model.outputs) == ["a1", "a2", "delta", "u_h"]
    assert tuple(model.measured) == ("a1", "a2") and model.measured_index == (0, 1)
    assert model.states[:4] == ["a1", "a2", "da1", "da2"]
    assert model.states[-1] == "u_h"
    A, B, C, D = model.matrices()
    assert A.shape == (10, 10) and B.shape == (10, 1) and C.shape == (4, 10) and D.shape == (4, 1)


def test_no_feedthrough(model, all_points):
    for th in all_points:
        np.testing.assert_array_equal(model.matrices(th)[3], 0.0)


def test_linear_model_is_the_jacobian_of_the_nonlinear_loop(model, box_points):
    """(A, B, C) equal central differences of the nonlinear closed loop f, h at upright."""
    n = model.n_states
    h = 1e-6
    for th in box_points:
        A, B, C, _ = model.matrices(th)
        J = np.zeros((n, n))
        Jc = np.zeros((model.n_outputs, n))
        for i in range(n):
            e = np.zeros(n)
            e[i] = h
            J[:, i] = (np.array(model.f(e, 0, 0, th)).ravel()
                       - np.array(model.f(-e, 0, 0, th)).ravel()) / (2 * h)
            Jc[:, i] = (np.array(model.h(e, 0, 0, th)).ravel()
                        - np.array(model.h(-e, 0, 0, th)).ravel()) / (2 * h)
        bu = (np.array(model.f(np.zeros(n), h, 0, th)).ravel()
              - np.array(model.f(np.zeros(n), -h, 0, th)).ravel()) / (2 * h)
        np.testing.assert_allclose(A, J, rtol=1e-6, atol=1e-7 * np.abs(J).max())
        np.testing.assert_allclose(B[:, 0], bu, rtol=1e-7, atol=1e-9 * np.abs(bu).max())
        np.testing.assert_allclose(C, Jc, rtol=1e-7, atol=1e-9)
        np.testing.assert_array_equal(np.array(model.f(np.zeros(n), 0, 0, th)).ravel(), 0.0)


def test_motor_noise_enters_after_the_delay(model, box_points):
    """w is added to v_delayed: it drives only the muscle state, with gain 1/T_w."""
    i = model.states.index("u_h")
    n = model.n_states
    for th in box_points:
        bw = np.array(model.f(np.zeros(n), 0, 1.0, th)).ravel()
        expect = np.zeros(n)
        expect[i] = 1.0 / th[PARAMETER_ORDER.index("T_w")]
        np.testing.assert_allclose(bw, expect, rtol=1e-14)


# --------------------------------------------------------------------------- vs python-control
def test_poles_against_python_control(model, model_cfg, all_points):
    worst = 0.0
    for th in all_points:
        ref = np.linalg.eigvals(ref_closed_loop(th, model_cfg.fixed)[0])
        got = model.poles(th)
        err = pole_match(got, ref)
        worst = max(worst, err)
        assert err < 1e-7, (th, err)
    print(f"max rel pole error vs python-control: {worst:.2e}")


def test_poles_sorted(model, box_points):
    for th in box_points:
        p = model.poles(th)
        for a, b in zip(p[:-1], p[1:]):
            assert a.real < b.real or (a.real == b.real and a.imag <= b.imag), p


def test_dc_gain_against_references(model, model_cfg, all_points):
    worst = 0.0
    for th in all_points:
        ref = ref_dc_gain(th, model_cfg.fixed)
        A, B, C, D = ref_closed_loop(th, model_cfg.fixed)
        ref_ct = (D - C @ np.linalg.solve(A, B)).ravel()
        got = model.dc_gain(th)
        np.testing.assert_allclose(ref_ct, ref, rtol=1e-9)        # the two references agree
        err = np.abs(got - ref).max() / np.abs(ref).max()
        worst = max(worst, err)
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    print(f"max rel DC gain error: {worst:.2e}")


def test_frequency_response(model, model_cfg, all_points):
    """Model FR = realization-free second-order-form FR = python-control interconnect FR."""
    s = 1j * OMEGA
    worst = 0.0
    for th in all_points:
        got = freq_response(*model.matrices(th), s)
        ref = ref_freq_response(th, model_cfg.fixed, s)
        ref_ct = freq_response(*ref_closed_loop(th, model_cfg.fixed), s)
        scale = np.abs(ref).max(axis=0)
        assert np.max(np.abs(ref_ct - ref) / scale) < 1e-9
        err = np.max(np.abs(got - ref) / scale)
        worst = max(worst, err)
        assert err < 1e-9, (th, err)
        # pointwise relative on the measured angles where they are not tiny
        big = np.abs(ref) > 1e-6 * scale
        assert np.max(np.abs(got - ref)[big] / np.abs(ref)[big]) < 1e-7
    print(f"max rel FR error: {worst:.2e}")


def test_markov_parameters(model, model_cfg, all_points):
    """C Ad^(m-1) Bd, m = 1..50, T = 0.1: the model's realization vs the reference one
    (both discretized by scipy), and the reference by expm vs cont2discrete."""
    worst = 0.0
    for th in all_points:
        A, B, C, _ = ref_closed_loop(th, model_cfg.fixed)
        href = markov(A, B, C, T_SAMPLE, N_MARKOV)
        Ad, Bd, Cd, _, _ = cont2discrete((A, B, C, np.zeros((4, 1))), T_SAMPLE, method="zoh")
        h2 = np.array([(Cd @ np.linalg.matrix_power(Ad, m) @ Bd).ravel() for m in range(N_MARKOV)])
        assert markov_err(h2, href) < 1e-9
        Am, Bm, Cm, _ = model.matrices(th)
        got = markov(Am, Bm, Cm, T_SAMPLE, N_MARKOV)
        err = markov_err(got, href)
        worst = max(worst, err)
        assert err < 1e-7, (th, err)
    print(f"max rel Markov error (model realization): {worst:.2e}")


def test_markov_parameters_through_experiment_maps(model, model_cfg, stable_points):
    """The whole chain (model -> CasADi ZOH -> Markov parameters of ExperimentMaps) against
    the independent reference, at stable points (per-output scale = max over m)."""
    maps = ExperimentMaps(model, N_MARKOV, T_SAMPLE, sigma=1.0)
    worst = 0.0
    for th in stable_points:
        A, B, C, _ = ref_closed_loop(th, model_cfg.fixed)
        href = markov(A, B, C, T_SAMPLE, N_MARKOV)
        got = maps.at(th, derivatives=False).h
        assert got.shape == (N_MARKOV, 4)
        err = np.max(np.abs(got - href) / np.abs(href).max(axis=0))
        worst = max(worst, err, markov_err(got, href))
        assert err < 1e-7 and markov_err(got, href) < 1e-7, (th, err)
    print(f"max rel Markov error (ExperimentMaps): {worst:.2e}")


def with_pade_order(cfg, order):
    blocks = tuple(replace(b, fields={**b.fields, "pade_order": order}) if b.type == "delay"
                   else b for b in cfg.blocks)
    return replace(cfg, blocks=blocks)


@pytest.mark.parametrize("order", [1, 3, 6])
def test_other_pade_orders(model_cfg, stable_points, order):
    m = build_model(with_pade_order(model_cfg, order))
    assert m.n_states == 4 + order + 1
    s = 1j * OMEGA
    for th in stable_points[:3]:
        A, B, C, _ = ref_closed_loop(th, model_cfg.fixed, n_pade=order)
        assert pole_match(m.poles(th), np.linalg.eigvals(A)) < 1e-7
        ref = ref_freq_response(th, model_cfg.fixed, s, n_pade=order)
        got = freq_response(*m.matrices(th), s)
        assert np.max(np.abs(got - ref) / np.abs(ref).max(axis=0)) < 1e-9
        np.testing.assert_allclose(m.dc_gain(th), ref_dc_gain(th, model_cfg.fixed), rtol=1e-9)


def test_pade_order_from_config(model_cfg):
    m = build_model(with_pade_order(model_cfg, 2))
    assert m.n_states == 4 + 2 + 1


# --------------------------------------------------------------------------- the spec's facts
def _close(value, stated):
    """|value - stated| within half a unit of the stated value's last digit (2 significant)."""
    digits = 10.0 ** (np.floor(np.log10(abs(stated))) - 1)
    return abs(value - stated) <= 0.5 * digits * 1.001


def test_spec_facts_poles(model):
    p = model.poles()
    assert p.real.max() < 0                       # stable
    slow = p[np.isclose(p.real, p.real.max())]
    assert slow.size == 2
    assert abs(slow.real[0] - (-1.84)) < 0.005
    assert abs(abs(slow.imag[0]) - 10.2) < 0.05
    np.testing.assert_allclose(slow, [-1.83680387 - 10.21544717j, -1.83680387 + 10.21544717j],
                               rtol=1e-7)


def test_spec_facts_dc_gains(model):
    dc = model.dc_gain()
    for v, stated in zip(dc, (0.0353, -0.0197, -0.0550, -3.18)):
        assert abs(v - stated) <= 0.5 * 10 ** (np.floor(np.log10(abs(stated))) - 2) * 1.001, (v, stated)


def test_spec_facts_first_markov(model):
    h1 = markov(*model.matrices()[:3], T_SAMPLE, 1)[0]
    for v, stated in zip(h1, (9.1e-4, -3.9e-4, -1.3e-3, -9.8e-3)):
        assert _close(v, stated), (v, stated)


def test_spec_facts_independent_reference(model_cfg):
    """The facts hold for the independent reference too (so the spec and the reference agree)."""
    th = model_cfg.nominal
    A, B, C, D = ref_closed_loop(th, model_cfg.fixed)
    p = np.linalg.eigvals(A)
    top = p[np.argmax(p.real)]
    assert abs(top.real + 1.84) < 0.005 and abs(abs(top.imag) - 10.2) < 0.05
    dc = ref_dc_gain(th, model_cfg.fixed)
    np.testing.assert_allclose(dc, (0.0353, -0.0197, -0.0550, -3.18), rtol=3e-3)
    h1 = markov(A, B, C, T_SAMPLE, 1)[0]
    for v, stated in zip(h1, (9.1e-4, -3.9e-4, -1.3e-3, -9.8e-3)):
        assert _close(v, stated)
