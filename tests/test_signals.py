"""Tests of oed.experiment.signals: PRBS properties and the autocorrelation with its derivatives."""
from __future__ import annotations

import numpy as np
import pytest

from oed.experiment import signals
from oed.experiment.signals import (autocorr, autocorr_band, autocorr_hessian, autocorr_jacobian, prbs,
                         toeplitz_shift)

BITS = [2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16]


def _bits(b: int, n: int, seed: int = 1) -> np.ndarray:
    """The raw 0/1 register output (clock period 1)."""
    return (prbs(n, 1.0, 1, b, seed) > 0).astype(int)


# --------------------------------------------------------------------------- tap table
def _polymulmod(a: int, b: int, p: int, deg: int) -> int:
    """a * b mod p over GF(2), polynomials as int bit masks."""
    r = 0
    while b:
        if b & 1:
            r ^= a
        b >>= 1
        a <<= 1
        if a >> deg & 1:
            a ^= p
    return r


def _x_pow(e: int, p: int, deg: int) -> int:
    result, base = 1, 0b10
    while e:
        if e & 1:
            result = _polymulmod(result, base, p, deg)
        base = _polymulmod(base, base, p, deg)
        e >>= 1
    return result


def _prime_factors(m: int) -> set[int]:
    out, q = set(), 2
    while q * q <= m:
        while m % q == 0:
            out.add(q)
            m //= q
        q += 1
    if m > 1:
        out.add(m)
    return out


@pytest.mark.parametrize("n", sorted(signals.PRBS_TAPS))
def test_tap_polynomial_is_primitive(n):
    taps = signals.PRBS_TAPS[n]
    assert max(taps) == n
    p = 1
    for t in taps:
        p |= 1 << t
    order = 2**n - 1
    assert _x_pow(order, p, n) == 1
    for q in _prime_factors(order):
        assert _x_pow(order // q, p, n) != 1, f"x has order dividing {order // q}"


def test_tap_table_covers_2_to_32():
    assert sorted(signals.PRBS_TAPS) == list(range(2, 33))


# --------------------------------------------------------------------------- PRBS
@pytest.mark.parametrize("b", BITS)
def test_prbs_maximal_length(b):
    P = 2**b - 1
    x = _bits(b, 2 * P + b, seed=1)
    assert np.array_equal(x[:P + b], x[P:2 * P + b]), "not periodic with 2**b - 1"
    for d in range(1, P):
        if P % d == 0:
            assert not np.array_equal(x[:P], np.roll(x[:P], -d)), f"shorter period {d}"
    # every window of b consecutive bits of one period is a distinct nonzero state
    windows = np.lib.stride_tricks.sliding_window_view(x[:P + b - 1], b)
    states = windows @ (1 << np.arange(b))
    assert len(set(states.tolist())) == P
    assert 0 not in set(states.tolist())


@pytest.mark.parametrize("b", BITS)
def test_prbs_balance(b):
    P = 2**b - 1
    x = _bits(b, P, seed=3 % P or 1)
    assert x.sum() == 2**(b - 1)
    assert (x == 0).sum() == 2**(b - 1) - 1


@pytest.mark.parametrize("b", [3, 5, 6, 8, 10])
def test_prbs_periodic_autocorrelation(b):
    P = 2**b - 1
    s = prbs(P, 1.0, 1, b, 1)
    r = np.array([s @ np.roll(s, -j) for j in range(P)]) / P
    assert r[0] == 1.0
    np.testing.assert_allclose(r[1:], -1.0 / P, rtol=0, atol=1e-15)


def test_prbs_levels_clock_and_repeat():
    amp, clock, b, n = 6.0, 5, 4, 200
    u = prbs(n, amp, clock, b, 9)
    assert u.shape == (n,)
    assert set(np.unique(u).tolist()) == {-amp, amp}
    held = u[: n // clock * clock].reshape(-1, clock)
    assert np.all(held == held[:, :1])
    P = 2**b - 1
    np.testing.assert_array_equal(u[P * clock:], u[: n - P * clock])
    np.testing.assert_array_equal(u[::clock] > 0, _bits(b, -(-n // clock), 9).astype(bool))


def test_prbs_starts_with_seed_bits_and_truncates():
    # first b output bits are the seed, most significant first
    assert _bits(6, 6, seed=0b101101).tolist() == [1, 0, 1, 1, 0, 1]
    u = prbs(7, 2.0, 3, 3, 0b110)   # bits 1,1,0 -> clocks of 3 samples, truncated
    assert u.tolist() == [2, 2, 2, 2, 2, 2, -2]


def test_prbs_deterministic_and_seed_dependent():
    a = prbs(300, 6.0, 5, 6, 1)
    b = prbs(300, 6.0, 5, 6, 1)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, prbs(300, 6.0, 5, 6, 2))


def test_prbs_32_bits_short():
    u = prbs(50, 1.0, 1, 32, 2**32 - 1)
    assert u.shape == (50,) and np.all(u[:32] == 1.0)


@pytest.mark.parametrize("kwargs, name", [
    (dict(seed=0), "seed"),
    (dict(seed=64), "seed"),
    (dict(seed=-1), "seed"),
    (dict(seed=1.5), "seed"),
    (dict(register_bits=1), "register_bits"),
    (dict(register_bits=33), "register_bits"),
    (dict(clock_period=0), "clock_period"),
    (dict(n_samples=0), "n_samples"),
    (dict(amplitude=0.0), "amplitude"),
    (dict(amplitude=-6.0), "amplitude"),
    (dict(amplitude=np.nan), "amplitude"),
])
def test_prbs_bad_arguments(kwargs, name):
    args = dict(n_samples=100, amplitude=6.0, clock_period=5, register_bits=6, seed=1)
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        prbs(**args)


def test_prbs_seed_message_gives_range():
    with pytest.raises(ValueError, match=r"\[1, 63\]"):
        prbs(100, 6.0, 5, 6, 0)


# --------------------------------------------------------------------------- autocorrelation
def test_toeplitz_shift():
    T = toeplitz_shift(5, 2)
    expected = np.zeros((5, 5))
    for k in range(3):
        expected[k, k + 2] = 1.0
    np.testing.assert_array_equal(T, expected)
    with pytest.raises(ValueError, match="j"):
        toeplitz_shift(5, 5)


@pytest.mark.parametrize("which", ["random", "prbs"])
def test_autocorr_matches_quadratic_form(which):
    rng = np.random.default_rng(0)
    u = rng.normal(size=60) if which == "random" else prbs(60, 6.0, 5, 6, 1)
    N, L = u.size, 30
    expected = []
    for j in range(1, L + 1):
        T = np.zeros((N, N))
        for k in range(N - j):
            T[k, k + j] = 1.0
        expected.append(u @ T @ u / (u @ u))
    np.testing.assert_allclose(autocorr(u, L), expected, rtol=1e-12, atol=1e-14)


def test_autocorr_2d_and_full_lag_range():
    rng = np.random.default_rng(1)
    U = rng.normal(size=(3, 40))
    R = autocorr(U, 39)
    assert R.shape == (3, 39)
    for i in range(3):
        np.testing.assert_allclose(R[i], autocorr(U[i], 39), rtol=1e-13)
    np.testing.assert_allclose(R[:, -1], U[:, 0] * U[:, -1] / np.sum(U**2, axis=1))


def test_autocorr_scale_invariant():
    u = prbs(60, 1.0, 5, 6, 1)
    np.testing.assert_allclose(autocorr(6.0 * u, 30), autocorr(u, 30), rtol=1e-14)


def test_autocorr_zero_signal_raises():
    with pytest.raises(ValueError, match="zero"):
        autocorr(np.zeros(60), 30)
    with pytest.raises(ValueError, match="zero"):
        autocorr(np.vstack([np.ones(60), np.zeros(60)]), 30)
    with pytest.raises(ValueError, match="zero"):
        autocorr_jacobian(np.zeros(60), 30)
    with pytest.raises(ValueError, match="zero"):
        autocorr_hessian(np.zeros(60), 3)


@pytest.mark.parametrize("max_lag", [0, 60, 2.0])
def test_autocorr_bad_max_lag(max_lag):
    with pytest.raises(ValueError, match="max_lag"):
        autocorr(np.ones(60), max_lag)


def test_autocorr_band():
    u = prbs(60, 6.0, 5, 6, 1)
    lo, hi = autocorr_band(u, 30, 0.1)
    np.testing.assert_allclose(lo, autocorr(u, 30) - 0.1)
    np.testing.assert_allclose(hi, autocorr(u, 30) + 0.1)
    with pytest.raises(ValueError, match="beta"):
        autocorr_band(u, 30, 0.0)


# --------------------------------------------------------------------------- derivatives
H_FD = 1e-6


def _signals_for_derivatives():
    rng = np.random.default_rng(2)
    return {"random": rng.normal(size=60), "prbs": prbs(60, 6.0, 5, 6, 1)}


@pytest.mark.parametrize("which", ["random", "prbs"])
def test_autocorr_jacobian_finite_differences(which):
    u = _signals_for_derivatives()[which]
    L = 30
    J = autocorr_jacobian(u, L)
    assert J.shape == (L, u.size)
    fd = np.empty_like(J)
    for k in range(u.size):
        e = np.zeros(u.size)
        e[k] = H_FD
        fd[:, k] = (autocorr(u + e, L) - autocorr(u - e, L)) / (2 * H_FD)
    # atol: cancellation error of a central difference of O(1) values, ~eps / h
    np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-9)


def test_autocorr_jacobian_full_lag_range():
    u = np.random.default_rng(3).normal(size=8)
    J = autocorr_jacobian(u, 7)
    r0 = u @ u
    for j in range(1, 8):
        T = toeplitz_shift(8, j)
        rho = u @ T @ u / r0
        np.testing.assert_allclose(J[j - 1], ((T + T.T) @ u - 2 * rho * u) / r0, rtol=1e-12,
                                   atol=1e-15)


@pytest.mark.parametrize("which, j", [("random", 1), ("random", 7), ("random", 59),
                                      ("prbs", 1), ("prbs", 12)])
def test_autocorr_hessian_finite_differences(which, j):
    u = _signals_for_derivatives()[which]
    H = autocorr_hessian(u, j)
    assert H.shape == (u.size, u.size)
    np.testing.assert_allclose(H, H.T, rtol=0, atol=1e-15)
    fd = np.empty_like(H)
    for k in range(u.size):
        e = np.zeros(u.size)
        e[k] = H_FD
        fd[:, k] = (autocorr_jacobian(u + e, j)[j - 1] - autocorr_jacobian(u - e, j)[j - 1]) / (2 * H_FD)
    scale = np.abs(H).max()
    np.testing.assert_allclose(H, fd, rtol=1e-6, atol=1e-7 * scale)


def test_autocorr_hessian_lag_zero_vanishes():
    u = np.random.default_rng(4).normal(size=10)
    np.testing.assert_allclose(autocorr_hessian(u, 0), 0.0, atol=1e-15)
