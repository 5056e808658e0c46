"""Tests of oed.model.expressions: the safe parser from model-file formulas to CasADi SX.

References: the same formulas evaluated by Python's math module (written here by hand),
and the parser's error messages for everything outside the whitelist.
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from oed.model.expressions import ExpressionError, parse

X, Y = ca.SX.sym("x"), ca.SX.sym("y")
SYMS = {"x": X, "y": Y, "k": ca.SX(2.5)}


def value(text, x=0.7, y=-1.3):
    e = parse(text, SYMS).value
    return float(ca.Function("f", [X, Y], [e])(x, y))


@pytest.mark.parametrize("text,ref", [
    ("1 + 2*3", 7.0),
    ("-x + +y", -0.7 - 1.3),
    ("x^2 * 3", 3 * 0.7**2),                     # ^ binds tighter than * (a power)
    ("2*x^2 + 1", 2 * 0.7**2 + 1),
    ("x**3 - y^2", 0.7**3 - 1.3**2),
    ("-x^2", -(0.7**2)),                         # as in maths and Python: -(x^2)
    ("2^3^2", 2.0**9),                           # right associative
    ("x / y / 2", 0.7 / -1.3 / 2),
    ("1e-3 * k", 2.5e-3),
    ("sin(x) + cos(y) - tan(x*y)", math.sin(0.7) + math.cos(-1.3) - math.tan(-0.91)),
    ("exp(x) * log(2 + y) / sqrt(x)", math.exp(0.7) * math.log(0.7) / math.sqrt(0.7)),
    ("tanh(x - y)", math.tanh(2.0)),
    ("x ^ y", 0.7 ** -1.3),                      # symbolic exponent
])
def test_values_against_math(text, ref):
    assert value(text) == pytest.approx(ref, rel=1e-14)


def test_numbers_and_used_names():
    p = parse(3, SYMS)
    assert float(ca.DM(p.value)) == 3.0 and p.names == ()
    p = parse("k*x + x*y", SYMS)
    assert p.names == ("k", "x", "y")


def test_constant_power_has_a_finite_derivative_at_zero():
    """d/dx x^2 at x = 0 is 0, not NaN (a symbolic exponent would give log(0) * 0)."""
    e = parse("x^2 + y^3", SYMS).value
    J = ca.Function("J", [X, Y], [ca.jacobian(e, ca.vertcat(X, Y))])(0.0, 0.0)
    np.testing.assert_array_equal(np.array(J), [[0.0, 0.0]])


@pytest.mark.parametrize("text,fragment", [
    ("x + z", "unknown name 'z'"),
    ("x.real", "disallowed construct 'x.real'"),
    ("x[0]", "disallowed construct"),
    ("x > y", "disallowed construct"),
    ("x if y else 1", "disallowed construct"),
    ("lambda: 1", "disallowed construct"),
    ("'abc'", "disallowed constant"),
    ("True * x", "disallowed constant"),
    ("1j * x", "disallowed constant"),
    ("abs(x)", "disallowed function 'abs'"),
    ("__import__('os')", "disallowed function '__import__'"),
    ("sin(x, y)", "exactly one argument"),
    ("sin(x=1)", "exactly one argument"),
    ("sin(*x)", "exactly one argument"),
    ("x % 2", "disallowed construct"),
    ("x // 2", "disallowed construct"),
    ("x & y", "disallowed construct"),
    ("(x, y)", "disallowed construct"),
    ("x +", "does not parse"),
    ("", "empty expression"),
    ("x = 1", "does not parse"),
])
def test_errors_name_the_token(text, fragment):
    with pytest.raises(ExpressionError) as exc:
        parse(text, SYMS)
    assert fragment in str(exc.value)


@pytest.mark.parametrize("bad", [None, True, [1, 2], {"a": 1}])
def test_not_an_expression(bad):
    with pytest.raises(ExpressionError, match="expected an expression"):
        parse(bad, SYMS)


def test_deep_nesting_is_an_error_not_a_crash():
    with pytest.raises(ExpressionError):
        parse("(" * 5000 + "x" + ")" * 5000, SYMS)


@pytest.mark.parametrize("text, fragment", [
    ("-" * 9000 + "x", "more than 100 signs in a row"),
    ("- " * 101 + "x", "more than 100 signs in a row"),
    ("(" * 101 + "x" + ")" * 101, "more than 100 nested parentheses"),
    ("+".join(["x"] * 501), "at most 500 levels of operators"),
    ("+".join(["x"] * 3000), "at most 500 levels of operators"),
    ("x" + "**x" * 3000, "at most 500 levels of operators"),
    ("x" + " + x" * 2500, "10001 characters long; allowed: at most 10000"),
])
def test_length_and_depth_are_bounded_with_one_line(text, fragment):
    with pytest.raises(ExpressionError) as exc:
        parse(text, SYMS)
    assert fragment in str(exc.value) and "\n" not in str(exc.value)
    assert len(str(exc.value)) < 200


def test_at_the_bounds_an_expression_parses():
    assert value("-" * 100 + "x") == 0.7
    assert value("(" * 100 + "x" + ")" * 100) == 0.7
    assert value("+".join(["x"] * 500)) == pytest.approx(500 * 0.7)
