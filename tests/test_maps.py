"""Tests of oed.experiment.maps: the experiment maps G, H_i, Q and the Fisher information, against
explicit references built here (scipy ZOH, time stepping, finite differences, explicit
sums over the H_i)."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from oed.experiment.maps import ExperimentMaps

N = 40
T_SAMPLE = 0.1
SIGMA = 0.003


# --------------------------------------------------------------------------- references
def scipy_zoh(model, theta):
    A, B, C, _ = model.matrices(theta)
    n = A.shape[0]
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n], aug[:n, n:] = A * T_SAMPLE, B * T_SAMPLE
    E = sla.expm(aug)
    return E[:n, :n], E[:n, n:], C


def simulate(model, theta, u, x0):
    """y_1..y_N (N, 4) by time stepping x[k+1] = Ad x[k] + Bd u[k], y_k = C x_k."""
    Ad, Bd, C = scipy_zoh(model, theta)
    x = np.asarray(x0, dtype=float).copy()
    ys = []
    for uk in u:
        x = Ad @ x + Bd[:, 0] * uk
        ys.append(C @ x)
    return np.array(ys)


def explicit_G(model, theta, outputs=(0, 1)):
    """G with rows sample-major (row len(outputs) (k-1) + j for y_k output j), U = [x0; u]."""
    Ad, Bd, C = scipy_zoh(model, theta)
    n = Ad.shape[0]
    C = C[list(outputs)]
    ny = C.shape[0]
    G = np.zeros((N * ny, n + N))
    for k in range(1, N + 1):
        rows = slice(ny * (k - 1), ny * k)
        G[rows, :n] = C @ np.linalg.matrix_power(Ad, k)
        for j in range(k):                       # u_j enters y_k through C Ad^(k-1-j) Bd
            G[rows, n + j] = (C @ np.linalg.matrix_power(Ad, k - 1 - j) @ Bd)[:, 0]
    return G


def fd_theta(fun, theta, i, rel=1e-3):
    """Richardson-extrapolated central difference in theta_i."""
    h = rel * abs(theta[i])
    def cd(hh):
        e = np.zeros_like(theta)
        e[i] = hh
        return (fun(theta + e) - fun(theta - e)) / (2 * hh)
    return (4 * cd(h / 2) - cd(h)) / 3


def rel(a, b):
    return np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b))


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def maps_rel(model):
    return ExperimentMaps(model, N, T_SAMPLE, SIGMA, scaling="relative")


@pytest.fixture(scope="module")
def maps_raw(model):
    return ExperimentMaps(model, N, T_SAMPLE, SIGMA, scaling="none")


@pytest.fixture(scope="module")
def points(stable_points):
    return stable_points[:3]


@pytest.fixture(scope="module")
def signals():
    rng = np.random.default_rng(11)
    u = rng.uniform(-6, 6, N)
    x0 = rng.standard_normal(10) * 0.01
    return u, x0


# --------------------------------------------------------------------------- maps
def test_shapes(maps_rel, model_cfg):
    at = maps_rel.at(model_cfg.nominal)
    n, p = 10, 11
    assert at.h.shape == (N, 4) and at.O.shape == (N, 4, n)
    assert at.dh.shape == (N, 4, p) and at.dO.shape == (N, 4, n, p)
    assert at.G().shape == (2 * N, n + N)
    assert at.G("all").shape == (4 * N, n + N)
    assert at.H(3).shape == (2 * N, n + N)
    assert at.Q().shape == (n + N, n + N)


def test_markov_and_observability(maps_rel, model, points):
    for th in points:
        at = maps_rel.at(th)
        Ad, Bd, C = scipy_zoh(model, th)
        h = np.array([(C @ np.linalg.matrix_power(Ad, m - 1) @ Bd)[:, 0] for m in range(1, N + 1)])
        O = np.array([C @ np.linalg.matrix_power(Ad, k) for k in range(1, N + 1)])
        assert rel(at.h, h) < 1e-10
        assert rel(at.O, O) < 1e-10


def test_explicit_G(maps_rel, model, points):
    for th in points:
        at = maps_rel.at(th, derivatives=False)
        assert rel(at.G(), explicit_G(model, th, (0, 1))) < 1e-10
        assert rel(at.G("all"), explicit_G(model, th, (0, 1, 2, 3))) < 1e-10
        assert rel(at.G("delta"), explicit_G(model, th, (2,))) < 1e-10
        np.testing.assert_array_equal(at.toeplitz("u_h"), at.G("u_h")[:, 10:])


def test_outputs_equal_G_U_and_simulation(maps_rel, model, points, signals):
    u, x0 = signals
    for th in points:
        at = maps_rel.at(th, derivatives=False)
        U = np.r_[x0, u]
        Y = at.outputs(u, x0)
        assert Y.shape == (N, 4)
        ref = simulate(model, th, u, x0)
        assert rel(Y, ref) < 1e-10
        assert rel(at.G("all") @ U, ref.ravel()) < 1e-10
        assert rel(at.G() @ U, ref[:, :2].ravel()) < 1e-10
        # x0 defaults to zero
        assert rel(at.outputs(u), simulate(model, th, u, np.zeros(10))) < 1e-10


def test_outputs_causal_indexing(maps_rel, model_cfg):
    """y_1 = C Bd u_0 (the paper's indexing): an impulse at u_k shows first in y_(k+1)."""
    at = maps_rel.at(model_cfg.nominal, derivatives=False)
    for k in (0, 7, N - 1):
        u = np.zeros(N)
        u[k] = 1.0
        Y = at.outputs(u)
        assert np.all(Y[:k] == 0.0)
        np.testing.assert_allclose(Y[k], at.h[0], rtol=1e-14)


@pytest.mark.parametrize("scaling", ["relative", "none"])
def test_H_against_fd_of_G(maps_rel, maps_raw, points, scaling):
    maps = maps_rel if scaling == "relative" else maps_raw
    G = lambda th: maps.at(th, derivatives=False).G("all")
    worst = 0.0
    for th in points[:2]:
        at = maps.at(th)
        for i in range(11):
            ref = fd_theta(G, th, i)
            if scaling == "relative":
                ref = ref * th[i]
            err = rel(at.H(i, "all"), ref)
            worst = max(worst, err)
            assert err < 1e-6, (i, err)
            assert rel(at.H(i), ref.reshape(N, 4, -1)[:, :2].reshape(2 * N, -1)) < 1e-6
    print(f"max rel err H_i vs FD of G ({scaling}): {worst:.2e}")


def test_relative_is_raw_times_theta(maps_rel, maps_raw, points):
    for th in points:
        a, b = maps_rel.at(th), maps_raw.at(th)
        np.testing.assert_allclose(a.dh, b.dh * th, rtol=1e-14, atol=0)
        np.testing.assert_allclose(a.dO, b.dO * th, rtol=1e-14, atol=0)
        np.testing.assert_array_equal(a.h, b.h)


def test_sensitivity_against_fd(maps_rel, points, signals):
    u, x0 = signals
    Y = lambda th: maps_rel.at(th, derivatives=False).outputs(u, x0)[:, :2]
    for th in points[:2]:
        at = maps_rel.at(th)
        S = at.sensitivity(u, x0)
        assert S.shape == (N, 2, 11)
        Sw = at.sensitivity(u, x0, whiten=True)
        assert rel(Sw, S / SIGMA) < 1e-13
        U = np.r_[x0, u]
        for i in range(11):
            ref = fd_theta(Y, th, i) * th[i]
            assert rel(S[:, :, i], ref) < 1e-6
            assert rel(S[:, :, i].ravel(), at.H(i) @ U) < 1e-12


def _explicit_fim(at, U, sigma):
    HU = np.array([at.H(i) @ U for i in range(11)])        # (p, 2N)
    return HU @ HU.T / sigma**2


@pytest.mark.parametrize("scaling", ["relative", "none"])
def test_fim_explicit(maps_rel, maps_raw, points, signals, scaling):
    maps = maps_rel if scaling == "relative" else maps_raw
    u, x0 = signals
    for th in points:
        at = maps.at(th)
        for xx in (None, x0):
            F = at.fim(u, xx)
            U = np.r_[np.zeros(10) if xx is None else xx, u]
            ref = _explicit_fim(at, U, SIGMA)
            assert rel(F, ref) < 1e-12
            np.testing.assert_array_equal(F, F.T)
            ev = np.linalg.eigvalsh(F)
            assert ev.min() > -1e-12 * ev.max()


def test_fim_relative_vs_raw(maps_rel, maps_raw, points, signals):
    u, x0 = signals
    for th in points:
        Fr = maps_rel.at(th).fim(u, x0)
        Fn = maps_raw.at(th).fim(u, x0)
        D = np.diag(th)
        assert rel(Fr, D @ Fn @ D) < 1e-12


def test_fim_scales_with_sigma(model, maps_rel, points, signals):
    u, x0 = signals
    m2 = ExperimentMaps(model, N, T_SAMPLE, 2 * SIGMA, scaling="relative")
    for th in points[:2]:
        assert rel(maps_rel.at(th).fim(u, x0), 4 * m2.at(th).fim(u, x0)) < 1e-13


def test_fim_full_covariance(model, points, signals):
    """A general (2, 2) Sigma: F = sum_k S_k^T Sigma^-1 S_k."""
    u, x0 = signals
    Sigma = np.array([[4e-6, 1.5e-6], [1.5e-6, 9e-6]])
    m = ExperimentMaps(model, N, T_SAMPLE, Sigma, scaling="relative")
    Si = np.linalg.inv(Sigma)
    for th in points[:2]:
        at = m.at(th)
        S = at.sensitivity(u, x0)
        ref = np.einsum("kip,ij,kjq->pq", S, Si, S)
        assert rel(at.fim(u, x0), ref) < 1e-12


@pytest.mark.parametrize("scaling", ["relative", "none"])
def test_Q_explicit_and_trace(maps_rel, maps_raw, points, signals, scaling):
    maps = maps_rel if scaling == "relative" else maps_raw
    u, x0 = signals
    for th in points[:2]:
        at = maps.at(th)
        Q = at.Q()
        ref = sum(at.H(i).T @ at.H(i) for i in range(11)) / SIGMA**2
        assert rel(Q, ref) < 1e-12
        np.testing.assert_allclose(Q, Q.T, rtol=0, atol=1e-12 * np.abs(Q).max())
        for xx in (np.zeros(10), x0):
            U = np.r_[xx, u]
            trF = np.trace(at.fim(u, xx))
            assert abs(U @ Q @ U - trF) < 1e-11 * trF


@pytest.mark.parametrize("scaling", ["relative", "none"])
def test_fim_gradient_against_fd(maps_rel, maps_raw, points, signals, scaling):
    """d/du sum_ij W_ij F_ij(u); F is quadratic in u, so central differences are exact
    up to round-off (any step)."""
    maps = maps_rel if scaling == "relative" else maps_raw
    u, x0 = signals
    rng = np.random.default_rng(12)
    W = rng.standard_normal((11, 11))            # not symmetric: the code symmetrizes
    for th in points[:2]:
        at = maps.at(th)
        for xx in (None, x0):
            c = lambda uu: np.sum(W * at.fim(uu, xx))
            g = at.fim_gradient(u, W, xx)
            assert g.shape == (N,)
            ref = np.array([(c(u + e) - c(u - e)) / 2 for e in np.eye(N)])
            assert rel(g, ref) < 1e-9
    # the trace gradient is 2 Q_uu u + 2 Q_ux x0
    at = maps.at(points[0])
    Q = at.Q()
    g = at.fim_gradient(u, np.eye(11), x0)
    assert rel(g, 2 * (Q[10:, 10:] @ u + Q[10:, :10] @ x0)) < 1e-10


def test_errors(model, maps_rel, model_cfg):
    with pytest.raises(ValueError):
        ExperimentMaps(model, N, T_SAMPLE, SIGMA, scaling="log")
    with pytest.raises(ValueError):
        ExperimentMaps(model, 0, T_SAMPLE, SIGMA)
    with pytest.raises(ValueError):
        ExperimentMaps(model, N, T_SAMPLE, 0.0)
    with pytest.raises(ValueError):
        maps_rel.at(model_cfg.nominal[:5])
    at = maps_rel.at(model_cfg.nominal, derivatives=False)
    with pytest.raises(ValueError):
        at.H(0)
    with pytest.raises(ValueError):
        at.fim(np.zeros(N))
    with pytest.raises(ValueError):
        at.outputs(np.zeros(N + 1))
    with pytest.raises(ValueError):
        at.toeplitz("measured")
