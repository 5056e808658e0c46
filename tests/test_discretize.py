"""Tests of oed.experiment.discretize: the CasADi matrix exponential and the ZOH against scipy,
and the derivatives of (Ad, Bd) against finite differences and the Van Loan block
exponential expm([[M, dM], [0, M]]) (its upper-right block is the Frechet derivative
of expm at M in the direction dM)."""
from __future__ import annotations

import itertools

import casadi as ca
import numpy as np
import pytest
import scipy.linalg as sla
from scipy.signal import cont2discrete

from oed.experiment.discretize import (balancing, expm, expm_frechet, zoh, zoh_frechet,
                                       zoh_function)

T_SAMPLE = 0.1
N_RANDOM = 50


# --------------------------------------------------------------------------- helpers
def rel_fro(a, b):
    return np.linalg.norm(a - b, axis=(-2, -1)) / np.linalg.norm(b, axis=(-2, -1))


def batch_ss(model, thetas):
    """Closed-loop A (k, n, n), B (k, n, 1) at a batch of parameter points."""
    k = len(thetas)
    n = model.n_states
    A, B = model.ss.map(k)(np.asarray(thetas).T)[:2]
    A = np.array(A).reshape(n, k, n).transpose(1, 0, 2)
    B = np.array(B).reshape(n, k, 1).transpose(1, 0, 2)
    return A, B


def augmented(A, B, T):
    """The ZOH augmented matrix [[A, B], [0, 0]] T, batched."""
    k, n, _ = A.shape
    m = B.shape[2]
    M = np.zeros((k, n + m, n + m))
    M[:, :n, :n] = A * T
    M[:, :n, n:] = B * T
    return M


@pytest.fixture(scope="module")
def expm_mx():
    M = ca.MX.sym("M", 11, 11)
    return ca.Function("expm_mx", [M], [expm(M)])


@pytest.fixture(scope="module")
def expm_sx():
    M = ca.SX.sym("M", 11, 11)
    return ca.Function("expm_sx", [M], [expm(M)])


def batch_expm(f, Ms):
    k, n, _ = Ms.shape
    out = f.map(k)(np.hstack(list(Ms)))
    return np.array(out).reshape(n, k, n).transpose(1, 0, 2)


@pytest.fixture(scope="module")
def random_points(model_cfg):
    rng = np.random.default_rng(0)
    lo, hi = model_cfg.lower, model_cfg.upper
    return np.vstack([model_cfg.nominal, lo + (hi - lo) * rng.random((N_RANDOM, lo.size))])


@pytest.fixture(scope="module")
def corner_points(model_cfg):
    lo, hi = model_cfg.lower, model_cfg.upper
    c = np.array(list(itertools.product([0, 1], repeat=lo.size)), dtype=bool)
    return np.where(c, hi, lo)                                    # all 2^11 corners


@pytest.fixture(scope="module")
def zoh_fun(model):
    return zoh_function(model, T_SAMPLE)


@pytest.fixture(scope="module")
def nominal_balance(model):
    A0, B0, _, _ = model.matrices()
    return balancing(A0, B0, T_SAMPLE)


# --------------------------------------------------------------------------- expm: known cases
@pytest.mark.parametrize("sym", [ca.SX, ca.MX])
def test_expm_closed_forms(sym):
    M = sym.sym("M", 2, 2)
    f = ca.Function("f", [M], [expm(M)])
    np.testing.assert_array_equal(np.array(f(np.zeros((2, 2)))), np.eye(2))
    for t in (1e-3, 0.7, 13.0, 1e4):
        np.testing.assert_allclose(np.array(f(np.array([[0.0, t], [0.0, 0.0]]))), [[1, t], [0, 1]], rtol=1e-14)
    for w in (0.3, 2.0, 40.0):
        R = np.array(f(np.array([[0.0, w], [-w, 0.0]])))
        np.testing.assert_allclose(R, [[np.cos(w), np.sin(w)], [-np.sin(w), np.cos(w)]],
                                   atol=1e-13 * max(1, w))
    for a, b in ((-50.0, 3.0), (1e-8, -2.0), (30.0, -70.0)):
        np.testing.assert_allclose(np.diag(np.array(f(np.diag([a, b])))), np.exp([a, b]), rtol=1e-13)


def test_expm_scalar_range():
    x = ca.SX.sym("x")
    f = ca.Function("f", [x], [expm(x)])
    for v in np.r_[np.linspace(-40, 40, 41), 1e-12, -1e-12]:
        assert abs(float(f(v)) / np.exp(v) - 1) < 5e-14


def test_expm_random_matrices(expm_mx):
    """Random well-scaled and moderately scaled matrices of several norms."""
    rng = np.random.default_rng(5)
    Ms = np.array([rng.standard_normal((11, 11)) * s for s in (1e-3, 0.1, 1, 3, 10, 30)])
    err = rel_fro(batch_expm(expm_mx, Ms), sla.expm(Ms))
    assert err.max() < 1e-12, err


def test_expm_derivative_is_exact(expm_mx):
    """d/dt expm(t M) = M expm(t M), by CasADi AD of the expression."""
    rng = np.random.default_rng(6)
    M0 = rng.standard_normal((4, 4)) * 3
    t = ca.MX.sym("t")
    E = expm(t * ca.DM(M0))
    f = ca.Function("f", [t], [ca.jacobian(ca.vec(E), t)])
    for tv in (0.05, 0.4, 2.0):
        ref = M0 @ sla.expm(tv * M0)
        got = np.array(f(tv)).reshape(4, 4, order="F")
        assert rel_fro(got, ref) < 1e-12


def test_numpy_expm_and_frechet_against_scipy():
    """The numpy exponential with its Frechet derivatives against scipy's expm and
    expm_frechet (Al-Mohy & Higham's algorithms), for matrices of several norms."""
    rng = np.random.default_rng(7)
    for s in (0.0, 1e-3, 0.1, 1, 3, 10, 30):
        M = rng.standard_normal((11, 11)) * s
        D = rng.standard_normal((3, 11, 11))
        E, L = expm_frechet(M, D)
        assert rel_fro(E, sla.expm(M)) < 1e-12
        for i in range(3):
            assert rel_fro(L[i], sla.expm_frechet(M, D[i], compute_expm=False)) < 1e-12
        E0, L0 = expm_frechet(M)
        assert L0 is None
        np.testing.assert_array_equal(E0, E)        # the same numbers without directions


def test_zoh_frechet_equals_casadi_ad(model, nominal_balance, random_points):
    """zoh_frechet's maps and derivatives equal the CasADi expression zoh and its
    forward-mode derivative (the same algorithm, differentiated by CasADi) to round-off."""
    n = model.n_states
    p = model.n_params
    th = ca.MX.sym("theta", p)
    A, B = model.ss(th)[:2]
    Ad, Bd = zoh(A, B, T_SAMPLE, balance=nominal_balance)
    ref = ca.Function("ref", [th], [Ad, Bd, ca.jacobian(ca.vec(Ad), th), ca.jacobian(Bd, th)])
    ss = ca.Function("ss", [th], [A, B, ca.jacobian(ca.vec(A), th), ca.jacobian(B, th)])
    for theta in random_points[:4]:
        Ar, Br, dAr, dBr = (np.array(a) for a in ref(theta))
        Am, Bm, dA, dB = (np.array(a) for a in ss(theta))
        dA = dA.T.reshape(p, n, n).transpose(0, 2, 1)
        dB = dB.T.reshape(p, n, 1)
        E, G, dE, dG = zoh_frechet(Am, Bm, dA, dB, T_SAMPLE, balance=nominal_balance)
        assert rel_fro(E, Ar) < 1e-12 and rel_fro(G, Br) < 1e-12
        dEr = dAr.T.reshape(p, n, n).transpose(0, 2, 1)
        for i in range(p):
            scale = max(np.linalg.norm(dEr[i]), 1e-12 * np.linalg.norm(Ar))
            assert np.linalg.norm(dE[i] - dEr[i]) <= 1e-10 * scale + 1e-14
            assert np.linalg.norm(dG[i, :, 0] - dBr[:, i]) <= \
                1e-10 * max(np.linalg.norm(dBr[:, i]), 1e-12 * np.linalg.norm(Br)) + 1e-14


# --------------------------------------------------------------------------- expm: closed loop
def test_expm_sx_equals_mx(model, expm_mx, expm_sx):
    M = augmented(*batch_ss(model, [model.config.nominal]), T_SAMPLE)[0]
    np.testing.assert_allclose(np.array(expm_sx(M)), np.array(expm_mx(M)), rtol=1e-14, atol=1e-16)


def test_expm_balanced_closed_loop(model, expm_mx, random_points, corner_points, nominal_balance):
    """expm of the closed-loop augmented matrix in the power-of-two balanced coordinates
    that zoh() uses (D^-1 M D, D from the nominal point), nominal + 50 random points +
    all 2^11 corners of the box, against scipy: 1e-12 relative (Frobenius)."""
    d = nominal_balance
    pts = np.vstack([random_points, corner_points])
    M = augmented(*batch_ss(model, pts), T_SAMPLE) / d[:, None] * d[None, :]
    err = rel_fro(batch_expm(expm_mx, M), sla.expm(M))
    print(f"max rel err expm (balanced closed loop), {len(pts)} points: {err.max():.2e}")
    assert err.max() < 1e-12


@pytest.mark.slow
def test_expm_unbalanced_closed_loop(model, expm_mx, random_points, corner_points):
    """expm of the raw (unbalanced) closed-loop augmented matrix [[A, B], [0, 0]] T at the
    nominal point, 50 random points and all 2^11 corners, against scipy: 1e-12 relative
    (Frobenius).  ||M||_1 reaches 1e5 at the corners (non-normal: the Pade rows scale
    with 1/tau, the gains reach 1500).

    Known failure (reported, not fixed here): expm() chooses its squarings from ||M||_1,
    which over-scales these non-normal matrices (up to 18 squarings), and loses 3-4 digits:
    measured 8.5e-13 nominal, 1.6e-11 at random points, 1.1e-10 at the worst corner, while
    scipy's expm is within 3e-14 of a 40-digit mpmath reference at the same points.  zoh()
    hides it by balancing first (test_expm_balanced_closed_loop, test_zoh_function_*)."""
    pts = np.vstack([random_points, corner_points])
    M = augmented(*batch_ss(model, pts), T_SAMPLE)
    err = rel_fro(batch_expm(expm_mx, M), sla.expm(M))
    print(f"rel err expm (raw closed loop): nominal {err[0]:.2e}, random max "
          f"{err[1:N_RANDOM + 1].max():.2e}, corners max {err[N_RANDOM + 1:].max():.2e}")
    assert err[0] < 1e-12
    assert err.max() < 1e-12, (
        f"{(err > 1e-12).sum()} of {err.size} points above 1e-12; worst {err.max():.2e} at "
        f"theta = {pts[np.argmax(err)]}")


# --------------------------------------------------------------------------- zoh
@pytest.mark.slow
def test_zoh_function_matches_scipy(model, zoh_fun, random_points, corner_points):
    pts = np.vstack([random_points, corner_points])
    A, B = batch_ss(model, pts)
    ref = sla.expm(augmented(A, B, T_SAMPLE))[:, :10, :]
    k = len(pts)
    Ad, Bd = zoh_fun.map(k)(pts.T)
    got = np.concatenate([np.array(Ad).reshape(10, k, 10).transpose(1, 0, 2),
                          np.array(Bd).reshape(10, k, 1).transpose(1, 0, 2)], axis=2)
    err = rel_fro(got, ref)
    print(f"rel err zoh_function: nominal + random max {err[:N_RANDOM + 1].max():.2e}, "
          f"corners max {err[N_RANDOM + 1:].max():.2e}")
    assert err[:N_RANDOM + 1].max() < 1e-12
    # At the corners the balancing computed at the nominal point is reused; the issue asks
    # for 1e-12 everywhere in the box, corners included.
    assert np.median(err[N_RANDOM + 1:]) < 1e-13
    assert err.max() < 1e-12, f"worst {err.max():.2e} at theta = {pts[np.argmax(err)]}"


def test_zoh_against_cont2discrete(model, zoh_fun, stable_points):
    for th in stable_points:
        A, B, C, D = model.matrices(th)
        Ad_r, Bd_r, *_ = cont2discrete((A, B, C, D), T_SAMPLE, method="zoh")
        Ad, Bd = (np.array(x) for x in zoh_fun(th))
        assert rel_fro(Ad, Ad_r) < 1e-12
        assert rel_fro(Bd, Bd_r) < 1e-12


@pytest.mark.parametrize("sym", [ca.SX, ca.MX])
def test_zoh_generic_two_inputs(sym):
    """zoh() on a small symbolic system with two inputs, with and without a balancing."""
    rng = np.random.default_rng(7)
    A0 = rng.standard_normal((3, 3)) * 5
    B0 = rng.standard_normal((3, 2)) * 50
    A = sym.sym("A", 3, 3)
    B = sym.sym("B", 3, 2)
    Ad, Bd = zoh(A, B, 0.2)
    f = ca.Function("f", [A, B], [Ad, Bd])
    d = balancing(A0, B0, 0.2)
    Ad2, Bd2 = zoh(A, B, 0.2, balance=d)
    f2 = ca.Function("f2", [A, B], [Ad2, Bd2])
    E = sla.expm(np.block([[A0, B0], [np.zeros((2, 5))]]) * 0.2)
    for fun in (f, f2):
        got_A, got_B = (np.array(x) for x in fun(A0, B0))
        assert rel_fro(got_A, E[:3, :3]) < 1e-13
        assert rel_fro(got_B, E[:3, 3:]) < 1e-13
    # any power-of-two similarity gives the same result (exact in exact arithmetic; a mild
    # one is used, since a deliberately unbalancing one costs accuracy through the norm)
    f3 = ca.Function("f3", [A, B], list(zoh(A, B, 0.2, balance=2.0 ** np.array([1, -1, 0, 1, 0]))))
    got_A, got_B = (np.array(x) for x in f3(A0, B0))
    assert rel_fro(got_A, E[:3, :3]) < 1e-12 and rel_fro(got_B, E[:3, 3:]) < 1e-12


def test_balancing_is_powers_of_two(model):
    A0, B0, _, _ = model.matrices()
    d = balancing(A0, B0, T_SAMPLE)
    assert d.shape == (11,)
    np.testing.assert_array_equal(np.log2(d), np.round(np.log2(d)))


# --------------------------------------------------------------------------- derivatives
@pytest.fixture(scope="module")
def deriv_points(box_points, stable_points):
    return np.vstack([stable_points[:4], box_points[1:3]])


@pytest.fixture(scope="module")
def zoh_jac(model, zoh_fun):
    th = ca.MX.sym("theta", model.n_params)
    Ad, Bd = zoh_fun(th)
    J = ca.jacobian(ca.vec(ca.horzcat(Ad, Bd)), th)   # column-major vec of [Ad Bd] (10 x 11)
    return ca.Function("zoh_jac", [th], [J])


@pytest.fixture(scope="module")
def ss_jac(model):
    th = model.theta
    A, B = model.A, model.B
    return ca.Function("ss_jac", [th], [ca.jacobian(ca.vec(ca.horzcat(A, B)), th)])


def _fd(f, th, i, rel=1e-3):
    """Richardson-extrapolated central difference of f (numpy array) in theta_i."""
    h = rel * abs(th[i])
    def cd(hh):
        e = np.zeros_like(th)
        e[i] = hh
        return (f(th + e) - f(th - e)) / (2 * hh)
    return (4 * cd(h / 2) - cd(h)) / 3


def _unvec(J, n_rows, n_cols):
    """(n_rows n_cols, p) column-major vec jacobian -> (p, n_rows, n_cols)."""
    p = J.shape[1]
    return np.array(J).reshape(n_cols, n_rows, p).transpose(2, 1, 0)


def test_continuous_derivatives_against_fd(model, ss_jac, deriv_points):
    """dA/dtheta, dB/dtheta (CasADi AD of the symbolic closed loop) vs finite differences."""
    ab = lambda th: np.hstack(model.matrices(th)[:2])
    worst = 0.0
    for th in deriv_points:
        J = _unvec(ss_jac(th), 10, 11)
        for i in range(model.n_params):
            ref = _fd(ab, th, i)
            err = np.linalg.norm(J[i] - ref) / np.linalg.norm(ref)
            worst = max(worst, err)
            assert err < 1e-8, (i, err)
    print(f"max rel err d(A,B)/dtheta vs FD: {worst:.2e}")


def test_zoh_derivatives_against_fd(model, zoh_fun, zoh_jac, deriv_points):
    ab = lambda th: np.hstack([np.array(x) for x in zoh_fun(th)])
    worst = 0.0
    for th in deriv_points:
        J = _unvec(zoh_jac(th), 10, 11)
        for i in range(model.n_params):
            ref = _fd(ab, th, i)
            err = np.linalg.norm(J[i] - ref) / np.linalg.norm(ref)
            worst = max(worst, err)
            assert err < 1e-7, (i, err)
    print(f"max rel err d(Ad,Bd)/dtheta vs FD: {worst:.2e}")


def test_zoh_derivatives_against_van_loan(model, zoh_jac, ss_jac, deriv_points):
    """Upper-right block of expm([[M, dM], [0, M]]) = directional derivative of expm(M)."""
    worst = 0.0
    for th in deriv_points:
        A, B, _, _ = model.matrices(th)
        M = augmented(A[None], B[None], T_SAMPLE)[0]
        dAB = _unvec(ss_jac(th), 10, 11)                 # (p, 10, 11)
        J = _unvec(zoh_jac(th), 10, 11)
        for i in range(model.n_params):
            dM = np.zeros((11, 11))
            dM[:10, :] = dAB[i] * T_SAMPLE
            big = np.block([[M, dM], [np.zeros((11, 11)), M]])
            ref = sla.expm(big)[:10, 11:]
            err = np.linalg.norm(J[i] - ref) / np.linalg.norm(ref)
            worst = max(worst, err)
            assert err < 1e-9, (i, err)
    print(f"max rel err d(Ad,Bd)/dtheta vs Van Loan: {worst:.2e}")


def test_van_loan_with_fd_direction(model, zoh_jac, deriv_points):
    """Same, but the direction dM from finite differences of A, B (no CasADi AD at all)."""
    ab = lambda th: np.hstack(model.matrices(th)[:2])
    for th in deriv_points[:3]:
        A, B, _, _ = model.matrices(th)
        M = augmented(A[None], B[None], T_SAMPLE)[0]
        J = _unvec(zoh_jac(th), 10, 11)
        for i in range(model.n_params):
            dM = np.zeros((11, 11))
            dM[:10, :] = _fd(ab, th, i) * T_SAMPLE
            ref = sla.expm(np.block([[M, dM], [np.zeros((11, 11)), M]]))[:10, 11:]
            assert np.linalg.norm(J[i] - ref) / np.linalg.norm(ref) < 1e-7


def test_scipy_reference_is_accurate(model, corner_points):
    """The reference itself: scipy's expm agrees with a 40-digit mpmath expm at the nominal
    point and at the box corner where the CasADi expm of the raw matrix is worst."""
    mpmath = pytest.importorskip("mpmath")
    worst = np.array([-50, -50, -400, -500, 0.5, 0.5, 0.02, 0.5, 0.6, 0.02, 0.02])
    pts = np.vstack([model.config.nominal, worst])
    M = augmented(*batch_ss(model, pts), T_SAMPLE)
    with mpmath.workdps(40):
        for Mi in M:
            ref = np.array(mpmath.expm(mpmath.matrix(Mi.tolist())).tolist(), dtype=float)
            assert rel_fro(sla.expm(Mi), ref) < 1e-13
