"""oed.fastcall: a CasADi Function on numpy buffers gives the Function's own numbers."""
from __future__ import annotations

import pickle

import casadi as ca
import numpy as np
import pytest

from oed.fastcall import FastCall


def _fun():
    x = ca.MX.sym("x", 4)
    U = ca.MX.sym("U", 1, 6)
    M = ca.MX.sym("M", 3, 2)
    y = ca.vertcat(ca.sin(x) * ca.sum2(U), ca.vec(M) ** 2)
    # a dense result, a sparse Jacobian (structural zeros) and a matrix result
    return ca.Function("f", [x, U, M], [y, ca.jacobian(y, x), ca.mtimes(M.T, M) + x[0]])


def test_equals_the_function_call_bit_for_bit():
    f = _fun()
    fast = FastCall(f)
    rng = np.random.default_rng(0)
    for _ in range(3):                       # repeated calls reuse the buffers
        x, U, M = rng.standard_normal(4), rng.standard_normal(6), rng.standard_normal((3, 2))
        want = [np.array(r) for r in f(x, U.reshape(1, -1), M)]
        got = fast(x, U, M)
        assert f.sparsity_out(1).nnz() < f.sparsity_out(1).numel()      # really sparse
        for a, b in zip(got, want):
            assert a.shape == b.shape
            np.testing.assert_array_equal(a, b)
    # results are copies: a later call does not change what an earlier one returned
    first = fast(np.ones(4), np.ones(6), np.ones((3, 2)))
    keep = [a.copy() for a in first]
    fast(np.zeros(4), np.zeros(6), np.zeros((3, 2)))
    for a, b in zip(first, keep):
        np.testing.assert_array_equal(a, b)


def test_checks_arguments_and_pickles():
    f = _fun()
    fast = FastCall(f)
    with pytest.raises(ValueError, match="takes 3 arguments"):
        fast(np.ones(4))
    with pytest.raises(ValueError, match="shape"):
        fast(np.ones(5), np.ones(6), np.ones((3, 2)))
    fast(np.ones(4), np.ones(6), np.ones((3, 2)))
    again = pickle.loads(pickle.dumps(fast))
    np.testing.assert_array_equal(again(np.ones(4), np.ones(6), np.ones((3, 2)))[0],
                                  np.array(f(np.ones(4), np.ones((1, 6)), np.ones((3, 2)))[0]))
