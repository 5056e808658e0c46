"""The labs' baseline signals: PRTS and multisine, checked against their defining properties.

Every reference here is computed independently of oed.experiment.signals: periods and
autocorrelations by explicit sums over np.roll, spectra by an explicit DFT
matrix, the crest factor from its definition.
"""
from __future__ import annotations

import numpy as np
import pytest

from oed.experiment.signals import PRTS_TAPS, crest_factor, multisine, multisine_lines, prts


def periodic_autocorr(x):
    """R[j] = sum_k x[k] x[(k + j) mod L], j = 0..L-1, by explicit sums."""
    return np.array([float(np.dot(x, np.roll(x, -j))) for j in range(x.size)])


def dft(x):
    n = x.size
    k = np.arange(n)
    W = np.exp(-2j * np.pi * np.outer(k, k) / n)
    return W @ x


# ------------------------------------------------------------------ PRTS
@pytest.mark.parametrize("n", sorted(PRTS_TAPS))
def test_prts_is_maximal_length(n):
    """One period visits every nonzero register state once: period 3**n - 1 and no shorter."""
    L = 3**n - 1
    x = prts(2 * L, 1.0, 1, n, seed=1)
    np.testing.assert_array_equal(x[:L], x[L:])
    digits = np.select([x[:L] == 1, x[:L] == -1], [1, 2], 0).astype(int)
    # the n-digit windows (states) of one period are all distinct and nonzero
    ext = np.concatenate([digits, digits[:n - 1]])
    states = {tuple(ext[k:k + n]) for k in range(L)}
    assert len(states) == L and (0,) * n not in states
    for d in range(1, L):
        if L % d == 0:
            assert not np.array_equal(x[:L], np.roll(x[:L], -d)), f"period {d} < {L}"


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6])
def test_prts_three_levels_balance_inverse_repeat_and_autocorrelation(n):
    L = 3**n - 1
    a = 2.5
    x = prts(L, a, 1, n, seed=1)
    assert set(np.unique(x)) == {-a, 0.0, a}
    assert np.sum(x == a) == np.sum(x == -a) == 3 ** (n - 1)
    assert np.sum(x == 0) == 3 ** (n - 1) - 1
    np.testing.assert_array_equal(x[L // 2:], -x[:L // 2])          # inverse repeat
    R = periodic_autocorr(x)
    expected = np.zeros(L)
    expected[0] = 2 * 3 ** (n - 1) * a**2
    expected[L // 2] = -expected[0]
    np.testing.assert_allclose(R, expected, rtol=0, atol=1e-9)


def test_prts_clock_period_holds_each_state_and_cuts_to_length():
    base = prts(80, 1.0, 1, 4, seed=5)
    held = prts(300, 1.0, 4, 4, seed=5)
    np.testing.assert_array_equal(held, np.repeat(base, 4)[:300])
    # another seed is a shift of the same m-sequence
    other = prts(80, 1.0, 1, 4, seed=1)
    assert any(np.array_equal(base, np.roll(other, -d)) for d in range(80))
    assert not np.array_equal(base, other)


@pytest.mark.parametrize("kwargs, needle", [
    ({"register_digits": 11}, "register_digits"),
    ({"register_digits": 1}, "register_digits"),
    ({"seed": 0}, "seed"),
    ({"seed": 81}, "seed"),
    ({"amplitude": -1.0}, "amplitude"),
    ({"clock_period": 0}, "clock_period"),
])
def test_prts_bad_arguments(kwargs, needle):
    args = {"n_samples": 10, "amplitude": 1.0, "clock_period": 1, "register_digits": 4, "seed": 1}
    args.update(kwargs)
    with pytest.raises(ValueError, match=needle):
        prts(**args)


# ------------------------------------------------------------------ multisine
@pytest.mark.parametrize("iterations", [0, 100])
def test_multisine_power_only_at_the_band_lines_with_equal_amplitudes(iterations):
    N, T, f0, f1 = 300, 0.1, 0.03, 2.0
    u = multisine(N, T, f0, f1, crest_iterations=iterations)
    f = np.arange(N) / (N * T)
    band = [k for k in range(1, N // 2) if f0 <= f[k] <= f1]
    assert band == list(range(1, 61))
    np.testing.assert_array_equal(multisine_lines(N, T, f0, f1), band)
    X = np.abs(dft(u))
    on = np.zeros(N, dtype=bool)
    on[band] = True
    on[[N - k for k in band]] = True                  # the mirrored negative frequencies
    assert np.max(X[~on]) < 1e-10 * np.max(X)
    np.testing.assert_allclose(X[band], X[band[0]], rtol=1e-9)
    assert np.max(np.abs(u)) == pytest.approx(1.0, rel=1e-15)
    # Parseval: the power is all at the lines
    assert np.sum(X[on] ** 2) / N == pytest.approx(np.sum(u**2), rel=1e-9)


def test_multisine_crest_factor_schroeder_and_minimized():
    N, T = 300, 0.1
    u0 = multisine(N, T, 0.03, 2.0, crest_iterations=0)
    u1 = multisine(N, T, 0.03, 2.0, crest_iterations=200)
    cf = [np.max(np.abs(u)) / np.sqrt(np.mean(u**2)) for u in (u0, u1)]
    assert crest_factor(u0) == pytest.approx(cf[0], rel=1e-12)
    assert crest_factor(u1) == pytest.approx(cf[1], rel=1e-12)
    # random phases give about 3 for 60 lines; Schroeder's about 1.7; the iteration lower
    assert cf[0] < 1.9
    assert cf[1] < cf[0] - 0.1
    assert cf[1] < 1.6
    # Schroeder phases are phi_k = -pi k (k - 1) / K (k = 1..K) on the band lines
    K = 60
    k = np.arange(1, K + 1)
    t = np.arange(N)
    ref = np.cos(2 * np.pi * np.outer(t, k) / N - np.pi * k * (k - 1) / K).sum(axis=1)
    np.testing.assert_allclose(u0, ref / np.max(np.abs(ref)), rtol=0, atol=1e-12)
    # deterministic
    np.testing.assert_array_equal(u1, multisine(N, T, 0.03, 2.0, crest_iterations=200))


def test_multisine_odd_lines_and_bad_band():
    u = multisine(120, 0.1, 0.05, 3.0, odd_only=True)
    X = np.abs(dft(u))
    lines = multisine_lines(120, 0.1, 0.05, 3.0, odd_only=True)
    assert np.all(lines % 2 == 1)
    even = [k for k in range(1, 60) if k % 2 == 0]
    assert np.max(X[even]) < 1e-10 * np.max(X)
    with pytest.raises(ValueError, match="holds no DFT line"):
        multisine_lines(300, 0.1, 0.011, 0.012)
    with pytest.raises(ValueError, match="band"):
        multisine_lines(300, 0.1, 2.0, 1.0)


def test_single_sine_crest_factor_is_sqrt2():
    t = np.arange(400)
    assert crest_factor(np.sin(2 * np.pi * 5 * t / 400)) == pytest.approx(np.sqrt(2), rel=1e-9)
    with pytest.raises(ValueError, match="zero"):
        crest_factor(np.zeros(10))


# ------------------------------------------------------------------ study fields
@pytest.mark.parametrize("section, needle", [
    ({"prts": {"clock_period": 0}}, "lab_baselines.prts.clock_period"),
    ({"prts": {"clock_period": 2, "register_digits": 12}}, "lab_baselines.prts.register_digits"),
    ({"prts": {"clock_period": 2, "seed": 81}}, "lab_baselines.prts.seed"),
    ({"multisine": {"band": [0.1, 6.0]}}, "lab_baselines.multisine.band"),
    ({"multisine": {"band": [0.01, 0.02]}}, "holds no DFT line"),
    ({"multisine": {"band": [0.1, 2.0], "crest": 3}}, "lab_baselines.multisine.crest"),
    ({"sweep": {}}, "lab_baselines.sweep"),
])
def test_lab_baselines_fields_are_validated(tmp_path, section, needle):
    import yaml

    from oed.app.config import ConfigError, load_study
    from tests.conftest import MODEL_FILE, REPO

    data = yaml.safe_load((REPO / "tests" / "data" / "small.yaml").read_text())
    data["model"] = str(MODEL_FILE)
    data["lab_baselines"] = section
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="s.yaml") as exc:
        load_study(path)
    assert needle in str(exc.value)


# ------------------------------------------------------------------ figures
@pytest.mark.slow
def test_baselines_figure_and_figure5_with_the_lab_baselines(tmp_path):
    from oed.report.figures import baselines_figure, figure5
    from oed.experiment.signals import autocorr

    N, T = 60, 0.1
    t = np.arange(N) * T
    u = {"prbs": prts(N, 6.0, 3, 3), "prts": prts(N, 8.0, 2, 3),
         "multisine": 8 * multisine(N, T, 0.1, 2.0), "optimal": prts(N, 8.0, 1, 4)}
    seat = {k: 0.02 * np.cumsum(v) / N for k, v in u.items()}
    ratios = dict(zip(u, (1.0, 0.9, 0.6, 1.9)))
    out = baselines_figure(t, u, seat, ratios, 8.0, 0.26, tmp_path / "b.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20000
    with pytest.raises(ValueError, match="same keys"):
        baselines_figure(t, u, {"prbs": seat["prbs"]}, ratios, 8.0, 0.26, tmp_path / "c.png")
    assert not (tmp_path / "c.png").exists()
    y = np.zeros((N, 4)) + 0.01 * np.arange(N)[:, None] / N
    rho = {k: autocorr(u[k], 20) for k in u}
    figure5(t + T, y, {"a1": 0.26, "a2": 0.26, "delta": 0.5, "u_h": 60.0}, np.arange(1, 21),
            rho["optimal"], rho["prbs"], 0.1, tmp_path / "f5.png",
            rho_others={"prts": rho["prts"], "multisine": rho["multisine"]},
            outputs=["a1", "a2", "delta", "u_h"], units=["rad", "rad", "rad", "Nm"],
            measured=["a1", "a2"])
    assert (tmp_path / "f5.png").stat().st_size > 20000
