"""Tests of oed.model.blocks: the Pade delay against python-control, connect() against
python-control's series/feedback/interconnect, and connect()'s error handling."""
from __future__ import annotations

import casadi as ca
import control
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from oed.model import blocks
from oed.model.blocks import Block, connect, first_order_lag, pade, pade_coefficients, static_gain

ORDERS = [1, 2, 3, 4, 5, 6]
TAUS = [0.02, 0.08, 0.2, 1.0]


# --------------------------------------------------------------------------- helpers
def numeric(block: Block, theta_sym=None, theta=None):
    """(A, B, C, D) of a block as numpy arrays (optionally substituting a symbol)."""
    mats = [block.A, block.B, block.C, block.D]
    if theta_sym is not None:
        f = ca.Function("f", [theta_sym], mats)
        mats = f(theta)
    else:
        mats = [ca.evalf(m) for m in mats]
    n, m, p = len(block.states), len(block.inputs), len(block.outputs)
    A, B, C, D = (np.array(ca.DM(x)) for x in mats)
    return A.reshape(n, n), B.reshape(n, m), C.reshape(p, n), D.reshape(p, m)


def ss_freq(A, B, C, D, s):
    """C (sI - A)^-1 B + D at complex points s: (len(s), p, m)."""
    n = A.shape[0]
    out = []
    for si in s:
        if n:
            out.append(C @ np.linalg.solve(si * np.eye(n) - A, B) + D)
        else:
            out.append(D.astype(complex))
    return np.array(out)


def match_roots(a, b):
    """Max relative distance after optimal pairing of two root sets."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    cost = np.abs(a[:, None] - b[None, :])
    r, c = linear_sum_assignment(cost)
    return np.max(np.abs(a[r] - b[c]) / np.abs(b[c]))


OMEGA = np.logspace(-2, 3.5, 200)


# --------------------------------------------------------------------------- Pade
@pytest.mark.parametrize("n", ORDERS)
@pytest.mark.parametrize("tau", TAUS)
def test_pade_coefficients_equal_python_control(n, tau):
    """Same polynomials as control.pade(tau, n), after s = x / tau and normalizing the
    constant term to 1."""
    num, den = pade_coefficients(n)
    assert num.shape == den.shape == (n + 1,)
    assert num[0] == 1.0 and den[0] == 1.0
    cnum, cden = (np.asarray(c, dtype=float)[::-1] for c in control.pade(tau, n))  # ascending in s
    cnum, cden = cnum / cden[0], cden / cden[0]
    powers = tau ** np.arange(n + 1)
    np.testing.assert_allclose(num * powers, cnum, rtol=1e-12)
    np.testing.assert_allclose(den * powers, cden, rtol=1e-12)


@pytest.mark.parametrize("n", ORDERS)
def test_pade_coefficients_closed_form(n):
    """[n/n] Pade of exp(-x): den_k = (2n-k)! n! / ((2n)! k! (n-k)!), num_k = (-1)^k den_k,
    and the approximant matches the Taylor series of exp(-x) through x^(2n)."""
    from math import factorial
    num, den = pade_coefficients(n)
    ref = [factorial(2 * n - k) * factorial(n) / (factorial(2 * n) * factorial(k) * factorial(n - k))
           for k in range(n + 1)]
    np.testing.assert_allclose(den, ref, rtol=1e-15)
    np.testing.assert_allclose(num, ref * (-1.0) ** np.arange(n + 1), rtol=1e-15)
    # den(x) exp(-x) - num(x) = O(x^(2n+1)): Taylor coefficients 0..2n vanish
    taylor = np.array([(-1.0) ** k / factorial(k) for k in range(2 * n + 1)])
    prod = np.convolve(den, taylor)[: 2 * n + 1]
    resid = prod - np.r_[num, np.zeros(n)]
    assert np.abs(resid).max() < 1e-15


@pytest.mark.parametrize("n", ORDERS)
@pytest.mark.parametrize("tau", TAUS)
def test_pade_block_frequency_response(n, tau):
    """The block's transfer function equals control.pade's at many frequencies (1e-9 rel)."""
    blk = pade("d", "v", "w", tau, n)
    assert blk.inputs == ["v"] and blk.outputs == ["w"] and len(blk.states) == n
    A, B, C, D = numeric(blk)
    s = 1j * OMEGA / tau
    got = ss_freq(A, B, C, D, s)[:, 0, 0]
    ref = control.tf(*control.pade(tau, n))(s)
    rel = np.abs(got - ref) / np.abs(ref)
    assert rel.max() < 1e-9, rel.max()
    # an all-pass: |H(jw)| = 1
    np.testing.assert_allclose(np.abs(got), 1.0, rtol=1e-10)


@pytest.mark.parametrize("n", ORDERS)
@pytest.mark.parametrize("tau", TAUS)
def test_pade_block_poles_zeros(n, tau):
    blk = pade("d", "v", "w", tau, n)
    A, B, C, D = numeric(blk)
    cnum, cden = control.pade(tau, n)
    poles = np.linalg.eigvals(A)
    zeros = np.linalg.eigvals(A - B @ C / D[0, 0])
    assert match_roots(poles, np.roots(cden)) < 1e-8
    assert match_roots(zeros, np.roots(cnum)) < 1e-8
    # zeros mirror the poles (all-pass) and the poles are stable
    assert match_roots(zeros, -poles.conj()) < 1e-10
    assert poles.real.max() < 0


@pytest.mark.parametrize("n", ORDERS)
def test_pade_block_symbolic_tau(n):
    """With a symbolic tau (as in the model) the block evaluates to the same response."""
    tau = ca.SX.sym("tau")
    blk = pade("d", "v", "w", tau, n)
    for t in (0.02, 0.08, 0.2):
        A, B, C, D = numeric(blk, tau, t)
        s = 1j * OMEGA / t
        got = ss_freq(A, B, C, D, s)[:, 0, 0]
        ref = control.tf(*control.pade(t, n))(s)
        assert (np.abs(got - ref) / np.abs(ref)).max() < 1e-9


@pytest.mark.parametrize("n", ORDERS)
@pytest.mark.parametrize("tau", TAUS)
def test_pade_realization_well_conditioned(n, tau):
    """cond(A tau) stays modest (the companion form has cond ~ 1e10 for n = 5, tau = 0.08),
    and the realization is balanced (at tau = 1; time-scaled for other tau)."""
    import scipy.linalg as sla
    blk = pade("d", "v", "w", tau, n)
    A, B, C, D = numeric(blk)
    assert np.linalg.cond(A * tau) < 100.0
    Wc = sla.solve_continuous_lyapunov(A, -B @ B.T)
    Wo = sla.solve_continuous_lyapunov(A.T, -C.T @ C)
    # balanced at tau = 1; an all-pass has all Hankel singular values 1, so the balanced
    # Gramians are I there, and the time scaling A/tau, B/tau gives Wc = I / tau, Wo = tau I
    np.testing.assert_allclose(Wc, np.eye(n) / tau, atol=1e-9 / tau)
    np.testing.assert_allclose(Wo, np.eye(n) * tau, atol=1e-9 * tau)
    # companion form for comparison: demonstrably worse
    if n == 5 and tau == 0.08:
        Ac = control.tf2ss(*control.pade(tau, n)).A
        assert np.linalg.cond(Ac) > 1e9
        assert np.linalg.cond(A) < 1e4


def test_pade_time_scaling():
    """A(tau) = A(1) / tau, B(tau) = B(1) / tau, C, D independent of tau."""
    A1, B1, C1, D1 = numeric(pade("d", "v", "w", 1.0, 5))
    A2, B2, C2, D2 = numeric(pade("d", "v", "w", 0.08, 5))
    np.testing.assert_allclose(A2, A1 / 0.08, rtol=1e-14)
    np.testing.assert_allclose(B2, B1 / 0.08, rtol=1e-14)
    np.testing.assert_allclose(C2, C1, rtol=1e-14)
    np.testing.assert_allclose(D2, D1, rtol=1e-14)


def test_pade_dc_gain_one():
    for n in ORDERS:
        A, B, C, D = numeric(pade("d", "v", "w", 0.08, n))
        dc = D - C @ np.linalg.solve(A, B)
        np.testing.assert_allclose(dc, 1.0, rtol=1e-12)
        np.testing.assert_allclose(D, (-1.0) ** n, rtol=1e-12)


# --------------------------------------------------------------------------- simple blocks
def test_first_order_lag():
    blk = first_order_lag("lag", "a", "b", 0.3)
    A, B, C, D = numeric(blk)
    s = 1j * OMEGA
    np.testing.assert_allclose(ss_freq(A, B, C, D, s)[:, 0, 0], 1 / (0.3 * s + 1), rtol=1e-13)
    assert blk.states == ["b"]


def test_static_gain():
    blk = static_gain("g", ["a", "b"], ["c", "d"], ca.DM([[1.0, 2.0], [3.0, 4.0]]))
    A, B, C, D = numeric(blk)
    assert A.shape == (0, 0) and B.shape == (0, 2) and C.shape == (2, 0)
    np.testing.assert_array_equal(D, [[1, 2], [3, 4]])


def test_block_shape_check():
    with pytest.raises(ValueError):
        Block("bad", ca.DM.eye(2), ca.DM.ones(2, 1), ca.DM.ones(1, 2), ca.DM.zeros(1, 1),
              ["u"], ["y"], ["x1"])            # 2 states in A but one state name


# --------------------------------------------------------------------------- connect
def _two_state():
    """A 2-state SISO block 'e' -> 'z' and the same system in python-control."""
    A = np.array([[0.0, 1.0], [-4.0, -0.8]])
    B = np.array([[0.0], [2.0]])
    C = np.array([[1.5, 0.3]])
    D = np.array([[0.0]])
    blk = Block("plant2", ca.DM(A), ca.DM(B), ca.DM(C), ca.DM(D), ["e"], ["z"], ["p1", "p2"])
    return blk, control.ss(A, B, C, D)


def _numeric_sys(blk):
    A, B, C, D = numeric(blk)
    return control.ss(A, B, C, D) if A.size else control.ss([], [], [], D)


def test_connect_series():
    p, p_ct = _two_state()
    lag = first_order_lag("lag", "z", "y", 0.25)
    sys = connect([p, lag], inputs=["e"], outputs=["y"])
    ref = control.series(p_ct, control.tf(1, [0.25, 1]))
    s = 1j * OMEGA
    got = ss_freq(*numeric(sys), s)[:, 0, 0]
    np.testing.assert_allclose(got, ref(s), rtol=1e-12, atol=1e-14)
    assert sys.states == ["p1", "p2", "y"]
    assert match_roots(np.linalg.eigvals(numeric(sys)[0]), control.poles(ref)) < 1e-12


def test_connect_feedback_equals_control_feedback():
    """r -> [sum] -> e -> plant2 -> z -> lag -> y, e = r - 3 y."""
    p, p_ct = _two_state()
    lag = first_order_lag("lag", "z", "y", 0.25)
    summ = static_gain("sum", ["r", "y"], ["e"], ca.DM([[1.0, -3.0]]))
    sys = connect([summ, p, lag], inputs=["r"], outputs=["y", "z", "e"])
    fwd = control.series(p_ct, control.tf(1, [0.25, 1]))
    ref_y = control.feedback(fwd, 3.0)
    ref_z = control.feedback(p_ct, 3.0 * control.tf(1, [0.25, 1]))
    ref_e = control.feedback(1, 3.0 * fwd)
    s = 1j * OMEGA
    got = ss_freq(*numeric(sys), s)
    np.testing.assert_allclose(got[:, 0, 0], ref_y(s), rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(got[:, 1, 0], ref_z(s), rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(got[:, 2, 0], ref_e(s), rtol=1e-11, atol=1e-14)
    assert match_roots(np.linalg.eigvals(numeric(sys)[0]), control.poles(ref_y)) < 1e-10


def test_connect_feedthrough_chain_and_external_output():
    """A chain of static gains (nilpotent feedthrough, no loop) and an external input
    routed straight to an output."""
    g1 = static_gain("g1", ["u"], ["a"], ca.DM([[2.0]]))
    g2 = static_gain("g2", ["a", "u"], ["b"], ca.DM([[3.0, 1.0]]))
    lag = first_order_lag("lag", "b", "c", 0.5)
    sys = connect([lag, g2, g1], inputs=["u"], outputs=["c", "b", "u"])
    s = 1j * OMEGA
    got = ss_freq(*numeric(sys), s)
    np.testing.assert_allclose(got[:, 0, 0], 7.0 / (0.5 * s + 1), rtol=1e-13)
    np.testing.assert_allclose(got[:, 1, 0], 7.0, rtol=1e-14)
    np.testing.assert_allclose(got[:, 2, 0], 1.0, rtol=1e-14)


def test_connect_mimo_against_interconnect():
    """A two-input two-output loop against control.interconnect with named signals."""
    p, p_ct = _two_state()
    lag = first_order_lag("lag", "z", "y", 0.25)
    summ = static_gain("sum", ["r", "y", "d"], ["e"], ca.DM([[1.0, -2.0, 0.5]]))
    sys = connect([summ, p, lag], inputs=["r", "d"], outputs=["y", "e"])
    P = control.ss(p_ct.A, p_ct.B, p_ct.C, p_ct.D, inputs="e", outputs="z", name="P")
    L = control.ss([[-4.0]], [[4.0]], [[1.0]], [[0.0]], inputs="z", outputs="y", name="L")
    S = control.summing_junction(inputs=["r", "-y2", "d2"], output="e", name="S")
    Y2 = control.ss([], [], [], [[2.0]], inputs="y", outputs="y2", name="Y2")
    D2 = control.ss([], [], [], [[0.5]], inputs="d", outputs="d2", name="D2")
    ref = control.interconnect([P, L, S, Y2, D2], inplist=["r", "d"], outlist=["y", "e"])
    s = 1j * OMEGA
    got = ss_freq(*numeric(sys), s)
    want = np.array([ss_freq(ref.A, ref.B, ref.C, ref.D, [si])[0] for si in s])
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-13)


def test_connect_rejects_algebraic_loop():
    g1 = static_gain("g1", ["r", "b"], ["a"], ca.DM([[1.0, 1.0]]))
    g2 = static_gain("g2", ["a"], ["b"], ca.DM([[0.5]]))
    with pytest.raises(ValueError, match="algebraic loop"):
        connect([g1, g2], inputs=["r"], outputs=["a"])


def test_connect_rejects_algebraic_loop_through_dynamic_block_with_feedthrough():
    """A Pade block has D != 0: closing it on itself with a static gain is an algebraic loop."""
    d = pade("delay", "v", "w", 0.1, 3)
    g = static_gain("g", ["w", "r"], ["v"], ca.DM([[0.3, 1.0]]))
    with pytest.raises(ValueError, match="algebraic loop"):
        connect([d, g], inputs=["r"], outputs=["w"])


def test_connect_loop_through_strictly_proper_block_is_fine():
    lag = first_order_lag("lag", "v", "w", 0.1)
    g = static_gain("g", ["w", "r"], ["v"], ca.DM([[-2.0, 1.0]]))
    sys = connect([lag, g], inputs=["r"], outputs=["w"])
    A, B, C, D = numeric(sys)
    np.testing.assert_allclose(A, [[-30.0]], rtol=1e-14)   # -(1 + 2) / 0.1


def test_connect_rejects_unconnected_input():
    lag = first_order_lag("lag", "v", "w", 0.1)
    g = static_gain("g", ["w", "q"], ["v"], ca.DM([[-2.0, 1.0]]))
    with pytest.raises(ValueError, match="'q'"):
        connect([lag, g], inputs=["r"], outputs=["w"])


def test_connect_rejects_double_producer_and_unknown_output():
    a = first_order_lag("a", "u", "y", 0.1)
    b = first_order_lag("b", "u", "y", 0.2)
    with pytest.raises(ValueError):
        connect([a, b], inputs=["u"], outputs=["y"])
    with pytest.raises(ValueError):     # an output that is also an external input
        connect([a], inputs=["u", "y"], outputs=["y"])
    with pytest.raises(ValueError):
        connect([a], inputs=["u"], outputs=["nope"])


def test_robot_block(model_cfg):
    """The seated model's robot: a spring_damper block u_r = u - k_r a1 - c_r da1, static."""
    spec = model_cfg.blocks[0]
    assert (spec.type, spec.output) == ("spring_damper", "u_r")
    sym = {n: ca.SX.sym(n) for n in ("u", "a1", "da1")}
    b = blocks.siso_block(spec, {**{k: ca.SX(v) for k, v in model_cfg.fixed.items()}, **sym})
    assert b.n_states == 0 and b.feedthrough
    grad = ca.Function("g", [ca.vertcat(*sym.values())],
                       [ca.jacobian(b.input, ca.vertcat(*sym.values()))])
    np.testing.assert_array_equal(np.array(grad([0.3, -0.2, 0.1])), [[1.0, -100.0, -20.0]])


def test_delay_block_of_a_model_file_is_the_pade_block(model_cfg):
    """The model file's delay block is blocks.pade (the realization tested above)."""
    spec = next(b for b in model_cfg.blocks if b.type == "delay")
    tau = 0.08
    b = blocks.siso_block(spec, {"tau": ca.SX(tau), "v": ca.SX.sym("v")})
    ref = pade("d", "v", "w", tau, 5)
    for got, want in zip((b.A, b.B, b.C, b.D), (ref.A, ref.B, ref.C, ref.D)):
        np.testing.assert_array_equal(np.array(ca.DM(got)), np.array(ca.DM(want)))
    assert b.states == ["delay1", "delay2", "delay3", "delay4", "delay5"]
