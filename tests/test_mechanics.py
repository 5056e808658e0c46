"""Tests of oed.model.mechanics: the Lagrangian derivation against hand-typed references.

References written here, independently of the code under test:
* the spec's closed-form M, C, K (typed in from seated-balance-model.md);
* the linear state space A = [[0, I], [-M^-1 K, -M^-1 C]], B = [0; M^-1 [1 -1; 0 1]];
* the nonlinear equations of motion of the double pendulum, derived by hand
  (Euler-Lagrange on the spec's T and V) and written in numpy;
* the power balance dE/dt = Q . q' (E = T + V), which holds for any correct
  equations of motion whatever their derivation.
"""
from __future__ import annotations

from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest

from oed.model.mechanics import derive_mechanics, parameter_symbols

#: The estimated parameters in the spec's (the paper's Table 1) order.
PARAMETER_ORDER = ("K1", "K2", "K3", "K4", "J1", "J2", "l1", "l12", "l2", "tau", "T_w")


# --------------------------------------------------------------------------- references
def _par(theta, fixed):
    p = dict(zip(PARAMETER_ORDER, np.asarray(theta, dtype=float)))
    p.update(fixed)
    return p


def spec_mck(theta, fixed):
    """The spec's closed-form linearization (robot spring-damper closed)."""
    p = _par(theta, fixed)
    g, M1, M2 = p["g"], p["M1"], p["M2"]
    J1, J2, l1, l12, l2 = p["J1"], p["J2"], p["l1"], p["l12"], p["l2"]
    k_h, c_h, k_r, c_r = p["k_h"], p["c_h"], p["k_r"], p["c_r"]
    M = np.array([[J1 + M1 * l1**2 + M2 * l12**2, M2 * l12 * l2],
                  [M2 * l12 * l2, J2 + M2 * l2**2]])
    C = np.array([[c_r + c_h, -c_h],
                  [-c_h, c_h]])
    K = np.array([[k_r + k_h - g * (M1 * l1 + M2 * l12), -k_h],
                  [-k_h, k_h - g * M2 * l2]])
    return M, C, K


def spec_state_space(theta, fixed, robot_closed=True):
    """A (4, 4), B (4, 2) with inputs [u (or u_r), u_h] from the closed form."""
    M, C, K = spec_mck(theta, fixed)
    if not robot_closed:
        K = K - np.diag([fixed["k_r"], 0.0])
        C = C - np.diag([fixed["c_r"], 0.0])
    Mi = np.linalg.inv(M)
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-Mi @ K, -Mi @ C]])
    B = np.vstack([np.zeros((2, 2)), Mi @ np.array([[1.0, -1.0], [0.0, 1.0]])])
    return A, B


def hand_eom(x, u, u_h, theta, fixed):
    """Nonlinear equations of motion, derived by hand from the spec's T, V, Q.

    With a = J1 + M1 l1^2 + M2 l12^2, b = J2 + M2 l2^2, c = M2 l12 l2, D = a1 - a2:
        a a1'' + c cos D a2'' + c sin D a2'^2 - g (M1 l1 + M2 l12) sin a1 = Q1
        c cos D a1'' + b a2'' - c sin D a1'^2 - g M2 l2 sin a2            = Q2
    """
    p = _par(theta, fixed)
    a1, a2, d1, d2 = x
    a = p["J1"] + p["M1"] * p["l1"] ** 2 + p["M2"] * p["l12"] ** 2
    b = p["J2"] + p["M2"] * p["l2"] ** 2
    c = p["M2"] * p["l12"] * p["l2"]
    D = a1 - a2
    tau_L4 = u_h - p["k_h"] * (a2 - a1) - p["c_h"] * (d2 - d1)
    Q1 = u - p["k_r"] * a1 - p["c_r"] * d1 - tau_L4
    Q2 = tau_L4
    Mq = np.array([[a, c * np.cos(D)], [c * np.cos(D), b]])
    rhs = np.array([Q1 - c * np.sin(D) * d2**2 + p["g"] * (p["M1"] * p["l1"] + p["M2"] * p["l12"]) * np.sin(a1),
                    Q2 + c * np.sin(D) * d1**2 + p["g"] * p["M2"] * p["l2"] * np.sin(a2)])
    dd = np.linalg.solve(Mq, rhs)
    return np.array([d1, d2, dd[0], dd[1]])


def energy_and_power(x, xdot, u, u_h, theta, fixed):
    """dE/dt along xdot (by the chain rule, hand-differentiated) and the power Q . q'."""
    p = _par(theta, fixed)
    a1, a2, d1, d2 = x
    dd1, dd2 = xdot[2], xdot[3]
    a = p["J1"] + p["M1"] * p["l1"] ** 2 + p["M2"] * p["l12"] ** 2
    b = p["J2"] + p["M2"] * p["l2"] ** 2
    c = p["M2"] * p["l12"] * p["l2"]
    D = a1 - a2
    m1g = p["g"] * (p["M1"] * p["l1"] + p["M2"] * p["l12"])
    m2g = p["g"] * p["M2"] * p["l2"]
    # T = a d1^2/2 + b d2^2/2 + c cos(D) d1 d2,  V = m1g cos a1 + m2g cos a2
    dT = (a * d1 * dd1 + b * d2 * dd2 + c * np.cos(D) * (dd1 * d2 + d1 * dd2)
          - c * np.sin(D) * (d1 - d2) * d1 * d2)
    dV = -m1g * np.sin(a1) * d1 - m2g * np.sin(a2) * d2
    tau_L4 = u_h - p["k_h"] * (a2 - a1) - p["c_h"] * (d2 - d1)
    Q1 = u - p["k_r"] * a1 - p["c_r"] * d1 - tau_L4
    Q2 = tau_L4
    return dT + dV, Q1 * d1 + Q2 * d2


# --------------------------------------------------------------------------- fixtures
def derive_plant(cfg):
    """The generic mechanics of the model file, seen as the spec's plant: inputs u_r, u_h;
    the robot closed by hand (u_r = u - k_r a1 - c_r a1', as the spec writes it); M, C, K
    read off the code's own linearization (K = -M A21, C = -M A22)."""
    theta, par = parameter_symbols(cfg)
    m = derive_mechanics(cfg, par)
    assert m.inputs == ["u_r", "u_h"] and m.coordinates == ["a1", "a2"]
    x, (u_r, u_h) = m.x, (m.signals[0], m.signals[1])
    f_open = ca.Function("plant_open", [x, u_r, u_h, theta], [m.xdot])
    u = ca.SX.sym("u")
    kr, cr = cfg.fixed["k_r"], cfg.fixed["c_r"]
    eom = ca.Function("eom", [x, u, u_h, theta], [f_open(x, u - kr * x[0] - cr * x[2], u_h, theta)])
    zero = ca.vertcat(x, u_r, u_h)

    def at0(e):
        return ca.substitute(e, zero, ca.DM.zeros(6))

    A = at0(ca.jacobian(m.xdot, x))
    B = at0(ca.jacobian(m.xdot, ca.vertcat(u_r, u_h)))
    Acl = at0(ca.jacobian(eom(x, u, u_h, theta), x))
    M0 = at0(m.mass)
    return SimpleNamespace(theta=theta, x=x, A=A, B=B, f_open=f_open, eom=eom, mass=M0,
                           damping=-ca.mtimes(M0, Acl[2:, 2:]),
                           stiffness=-ca.mtimes(M0, Acl[2:, :2]))


@pytest.fixture(scope="module")
def plant(model_cfg):
    return derive_plant(model_cfg)


@pytest.fixture(scope="module")
def mck_fun(plant):
    return ca.Function("mck", [plant.theta], [plant.mass, plant.damping, plant.stiffness])


@pytest.fixture(scope="module")
def ab_fun(plant):
    return ca.Function("ab", [plant.theta], [plant.A, plant.B])


def _rel(a, b):
    return np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b))


# --------------------------------------------------------------------------- tests
def test_plant_shapes(plant):
    assert plant.theta.shape == (11, 1)
    assert plant.x.shape == (4, 1)
    assert plant.A.shape == (4, 4)
    assert plant.B.shape == (4, 2)
    for m in (plant.mass, plant.damping, plant.stiffness):
        assert m.shape == (2, 2)


def test_nominal_closed_form_values(model_cfg):
    """Spot-check the typed-in closed form itself at the nominal subject (by hand)."""
    M, C, K = spec_mck(model_cfg.nominal, model_cfg.fixed)
    # J1 + M1 l1^2 + M2 l12^2 = 2.5 + 0.4 + 2.5; J2 + M2 l2^2 = 2 + 3.6; M2 l12 l2 = 3
    np.testing.assert_allclose(M, [[5.4, 3.0], [3.0, 5.6]], rtol=1e-14)
    np.testing.assert_allclose(C, [[30.0, -10.0], [-10.0, 10.0]], rtol=1e-14)
    # 200 - 9.81 * (4 + 10) = 62.66; 100 - 9.81 * 12 = -17.72
    np.testing.assert_allclose(K, [[62.66, -100.0], [-100.0, -17.72]], rtol=1e-13)


def test_mass_damping_stiffness_equal_spec(model_cfg, box_points, mck_fun):
    for th in box_points:
        M, C, K = (np.array(m) for m in mck_fun(th))
        Ms, Cs, Ks = spec_mck(th, model_cfg.fixed)
        np.testing.assert_allclose(M, Ms, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(C, Cs, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(K, Ks, rtol=1e-13, atol=1e-12)


def test_symbolic_linearization_open_robot(model_cfg, box_points, ab_fun):
    """plant.A, plant.B: robot spring-damper open (input u_r), against the closed form."""
    for th in box_points:
        A, B = (np.array(m) for m in ab_fun(th))
        As, Bs = spec_state_space(th, model_cfg.fixed, robot_closed=False)
        assert _rel(A, As) < 1e-13
        assert _rel(B, Bs) < 1e-13


def test_robot_closed_linearization_from_open_plus_robot(model_cfg, box_points, ab_fun):
    """Closing u_r = u - k_r a1 - c_r a1' on (A, B) gives the spec's closed-form A."""
    kr, cr = model_cfg.fixed["k_r"], model_cfg.fixed["c_r"]
    for th in box_points:
        A, B = (np.array(m) for m in ab_fun(th))
        Acl = A + np.outer(B[:, 0], [-kr, 0.0, -cr, 0.0])
        As, Bs = spec_state_space(th, model_cfg.fixed, robot_closed=True)
        assert _rel(Acl, As) < 1e-13
        assert _rel(B, Bs) < 1e-13


def _fd_jacobian(f, x0, h):
    x0 = np.asarray(x0, dtype=float)
    cols = []
    for i in range(x0.size):
        e = np.zeros_like(x0)
        e[i] = h
        cols.append((f(x0 + e) - f(x0 - e)) / (2 * h))
    return np.array(cols).T


def test_fd_jacobian_of_eom_at_upright(plant, model_cfg, box_points):
    """Central differences of the full nonlinear eom at upright equal the closed-form A, B."""
    worst = 0.0
    for th in box_points:
        As, Bs = spec_state_space(th, model_cfg.fixed, robot_closed=True)
        fx = lambda x: np.array(plant.eom(x, 0.0, 0.0, th)).ravel()
        fu = lambda w: np.array(plant.eom(np.zeros(4), w[0], w[1], th)).ravel()
        A = _fd_jacobian(fx, np.zeros(4), 1e-5)
        B = _fd_jacobian(fu, np.zeros(2), 1e-3)
        worst = max(worst, _rel(A, As), _rel(B, Bs))
        assert _rel(A, As) < 1e-8
        assert _rel(B, Bs) < 1e-8
    print(f"max rel err FD Jacobian of eom vs closed form: {worst:.2e}")


def test_fd_jacobian_of_open_plant_at_upright(plant, model_cfg, box_points):
    for th in box_points[:3]:
        As, Bs = spec_state_space(th, model_cfg.fixed, robot_closed=False)
        fx = lambda x: np.array(plant.f_open(x, 0.0, 0.0, th)).ravel()
        fu = lambda w: np.array(plant.f_open(np.zeros(4), w[0], w[1], th)).ravel()
        assert _rel(_fd_jacobian(fx, np.zeros(4), 1e-5), As) < 1e-8
        assert _rel(_fd_jacobian(fu, np.zeros(2), 1e-3), Bs) < 1e-8


def test_b_columns(plant, model_cfg, box_points):
    """The input columns are exactly [0; M^-1 e1] for u and [0; M^-1 (-1, 1)] for u_h
    (the eom is affine in the inputs, so a unit difference is exact)."""
    for th in box_points:
        M, _, _ = spec_mck(th, model_cfg.fixed)
        x = np.zeros(4)
        f0 = np.array(plant.eom(x, 0.0, 0.0, th)).ravel()
        bu = np.array(plant.eom(x, 1.0, 0.0, th)).ravel() - f0
        bh = np.array(plant.eom(x, 0.0, 1.0, th)).ravel() - f0
        np.testing.assert_allclose(bu, np.r_[0, 0, np.linalg.solve(M, [1.0, 0.0])], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(bh, np.r_[0, 0, np.linalg.solve(M, [-1.0, 1.0])], rtol=1e-12, atol=1e-14)


def test_upright_is_equilibrium(plant, box_points):
    for th in box_points:
        np.testing.assert_array_equal(np.array(plant.eom(np.zeros(4), 0, 0, th)).ravel(), 0.0)


def test_nonlinear_eom_against_hand_derivation(plant, model_cfg, box_points):
    """Full nonlinear eom at far-from-upright states against the hand-derived Euler-Lagrange
    equations (numpy)."""
    rng = np.random.default_rng(1)
    worst = 0.0
    for th in box_points:
        for _ in range(10):
            x = np.r_[rng.uniform(-1.2, 1.2, 2), rng.uniform(-3, 3, 2)]
            u, uh = rng.uniform(-20, 20, 2)
            got = np.array(plant.eom(x, u, uh, th)).ravel()
            ref = hand_eom(x, u, uh, th, model_cfg.fixed)
            err = np.abs(got - ref).max() / np.abs(ref).max()
            worst = max(worst, err)
            assert err < 1e-12, (th, x, got, ref)
    print(f"max rel err nonlinear eom vs hand derivation: {worst:.2e}")


def test_open_eom_consistent_with_closed(plant, model_cfg, box_points):
    kr, cr = model_cfg.fixed["k_r"], model_cfg.fixed["c_r"]
    rng = np.random.default_rng(2)
    for th in box_points:
        x = np.r_[rng.uniform(-1, 1, 2), rng.uniform(-2, 2, 2)]
        u, uh = rng.uniform(-10, 10, 2)
        closed = np.array(plant.eom(x, u, uh, th)).ravel()
        opened = np.array(plant.f_open(x, u - kr * x[0] - cr * x[2], uh, th)).ravel()
        np.testing.assert_allclose(closed, opened, rtol=1e-13, atol=1e-13)


def test_power_balance(plant, model_cfg, box_points):
    """dE/dt = Q . q' along the eom: a derivation-independent physical check
    (E = T + V; Q the generalized forces of the spec, dissipation included)."""
    rng = np.random.default_rng(3)
    for th in box_points:
        for _ in range(10):
            x = np.r_[rng.uniform(-1.2, 1.2, 2), rng.uniform(-3, 3, 2)]
            u, uh = rng.uniform(-20, 20, 2)
            xdot = np.array(plant.eom(x, u, uh, th)).ravel()
            dE, P = energy_and_power(x, xdot, u, uh, th, model_cfg.fixed)
            scale = max(abs(P), 1.0)
            assert abs(dE - P) < 1e-10 * scale, (dE, P)


def test_eom_symmetry(plant, box_points):
    """The mechanics is odd: f(-x, -u, -u_h) = -f(x, u, u_h) (mirror symmetry of the pendulum)."""
    rng = np.random.default_rng(4)
    for th in box_points:
        x = np.r_[rng.uniform(-1, 1, 2), rng.uniform(-2, 2, 2)]
        u, uh = rng.uniform(-10, 10, 2)
        a = np.array(plant.eom(x, u, uh, th)).ravel()
        b = np.array(plant.eom(-x, -u, -uh, th)).ravel()
        np.testing.assert_allclose(a, -b, rtol=1e-13, atol=1e-13)


def test_fixed_parameters_enter(model_cfg):
    """Changing a fixed parameter in the config changes the derived stiffness as the spec says."""
    from dataclasses import replace
    fixed = dict(model_cfg.fixed)
    fixed["k_h"] = 250.0
    fixed["g"] = 1.62
    cfg2 = replace(model_cfg, fixed=fixed)
    p2 = derive_plant(cfg2)
    f = ca.Function("mck", [p2.theta], [p2.mass, p2.damping, p2.stiffness])
    th = model_cfg.nominal
    M, C, K = (np.array(m) for m in f(th))
    Ms, Cs, Ks = spec_mck(th, fixed)
    np.testing.assert_allclose(K, Ks, rtol=1e-13)
    np.testing.assert_allclose(C, Cs, rtol=1e-13)
