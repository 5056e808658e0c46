"""A small, safe parser from model-file expressions to CasADi SX.

Model files write energies, generalized forces, loop blocks and outputs as
plain formulas (``0.5 * (J1 + M1*l1^2) * da1^2``).  They are parsed with
Python's :mod:`ast` into a syntax tree, and only a whitelist of nodes is
turned into CasADi operations; nothing is ever evaluated by Python
(no ``eval``, no attribute access, no calls other than the functions below).

Allowed:

* numbers (integers and decimals, ``1e-3``), names of known symbols;
* ``+ - * /``, unary ``-`` and ``+``, powers written ``**`` or ``^``;
* the functions ``sin cos tan exp log sqrt tanh``, each with one argument.

An expression is at most :data:`MAX_LENGTH` characters, :data:`MAX_NESTING` nested
parentheses or signs in a row, and :data:`MAX_DEPTH` levels of operators.

Everything else (attribute access, subscripts, comparisons, keyword
arguments, strings, lambdas, ...) is a :class:`ExpressionError` that names
the offending token.  The caller turns it into a ``ConfigError`` that also
names the file and the field.
"""
from __future__ import annotations

import ast
from dataclasses import dataclass

import casadi as ca

__all__ = ["ExpressionError", "Parsed", "parse", "FUNCTIONS", "MAX_LENGTH", "MAX_NESTING",
           "MAX_DEPTH"]

#: The functions an expression may call (one argument each).
FUNCTIONS = {"sin": ca.sin, "cos": ca.cos, "tan": ca.tan, "exp": ca.exp, "log": ca.log,
             "sqrt": ca.sqrt, "tanh": ca.tanh}



def _power(a, b):
    """a ** b; a constant exponent becomes a constant power, whose derivative carries no
    log(a) term (log(0) * 0 would make the Jacobian NaN at a = 0)."""
    b = ca.SX(b)
    if b.is_constant():
        return ca.constpow(a, ca.SX(float(ca.DM(b))))
    return a ** b


_BINARY = {ast.Add: lambda a, b: a + b, ast.Sub: lambda a, b: a - b,
           ast.Mult: lambda a, b: a * b, ast.Div: lambda a, b: a / b,
           ast.Pow: _power}
_UNARY = {ast.USub: lambda a: -a, ast.UAdd: lambda a: a}
#: Most characters of one expression.
MAX_LENGTH = 10000
#: Most nested parentheses, and most signs in a row (``- - x``), of one expression (Python's
#: parser allows 200 parentheses and runs out of memory on a few thousand signs).
MAX_NESTING = 100
#: Most levels of the expression's tree (``a + b + c`` is three: a sum of 500 terms is at
#: the limit); far more than a formula needs, few enough for the parser's stack.
MAX_DEPTH = 500


class ExpressionError(ValueError):
    """An expression does not parse, uses a disallowed construct or an unknown name."""


@dataclass(frozen=True)
class Parsed:
    """A parsed expression: its CasADi value and the names it uses (in order of appearance)."""

    value: ca.SX
    names: tuple


def _token(node: ast.AST, text: str) -> str:
    seg = ast.get_source_segment(text, node)
    return seg if seg else type(node).__name__


def parse(text, symbols: dict) -> Parsed:
    """Parse ``text`` into an SX expression over ``symbols``.

    Parameters
    ----------
    text : str or number
        The expression.  A plain number (YAML may give one) is accepted.
    symbols : dict
        Name -> SX (or float) that a name in the expression stands for.

    Returns
    -------
    Parsed
        ``value`` (SX scalar) and ``names``: the symbol names used.

    Raises
    ------
    ExpressionError
        Naming the token: ``unknown name 'l3'``, ``disallowed construct
        'x.y' (Attribute)``, ``does not parse: ...``.
    """
    if isinstance(text, bool):
        raise ExpressionError(f"expected an expression, got {text!r}")
    if isinstance(text, (int, float)):
        return Parsed(ca.SX(float(text)), ())
    if not isinstance(text, str):
        raise ExpressionError(f"expected an expression (a string), got {text!r}")
    if len(text) > MAX_LENGTH:
        raise ExpressionError(f"expression is {len(text)} characters long; allowed: at most "
                              f"{MAX_LENGTH}")
    # '^' is a power here (as in most formula languages), bound like '**'; Python's
    # bitwise '^' would bind looser than '+', so it is rewritten before parsing
    src = text.strip().replace("^", "**")
    if not src:
        raise ExpressionError("empty expression")
    tree = _syntax_tree(src)
    used: list[str] = []

    def walk(node, depth=0):
        if depth > MAX_DEPTH:
            raise ExpressionError(_too_deep())
        depth += 1
        if isinstance(node, ast.Expression):
            return walk(node.body, depth)
        if isinstance(node, ast.Constant):
            v = node.value
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ExpressionError(f"disallowed constant {_token(node, src)!r}")
            return ca.SX(float(v))
        if isinstance(node, ast.Name):
            if node.id not in symbols:
                raise ExpressionError(f"unknown name {node.id!r}")
            if node.id not in used:
                used.append(node.id)
            return symbols[node.id]
        if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
            return _BINARY[type(node.op)](walk(node.left, depth), walk(node.right, depth))
        if isinstance(node, ast.UnaryOp) and type(node.op) in _UNARY:
            return _UNARY[type(node.op)](walk(node.operand, depth))
        if isinstance(node, ast.Call):
            fn = node.func.id if isinstance(node.func, ast.Name) else None
            if fn not in FUNCTIONS:
                raise ExpressionError(f"disallowed function {_token(node.func, src)!r}; "
                                      f"allowed: {sorted(FUNCTIONS)}")
            if node.keywords or len(node.args) != 1 or isinstance(node.args[0], ast.Starred):
                raise ExpressionError(f"function {fn!r} takes exactly one argument: "
                                      f"{_token(node, src)!r}")
            return FUNCTIONS[fn](walk(node.args[0], depth))
        raise ExpressionError(f"disallowed construct {_token(node, src)!r} "
                              f"({type(node).__name__})")

    try:
        value = walk(tree)
    except RecursionError:
        raise ExpressionError(_too_deep()) from None
    return Parsed(ca.SX(value), tuple(used))


def _syntax_tree(src: str) -> ast.Expression:
    """Python's syntax tree of ``src`` (its nesting bounded first); else an ExpressionError."""
    _check_nesting(src)
    try:
        return ast.parse(src, mode="eval")
    except SyntaxError as exc:
        where = f" at column {exc.offset}" if exc.offset else ""
        raise ExpressionError(f"does not parse{where}: {_short(src)!r}") from None
    except (MemoryError, RecursionError):        # the parser's own stack: nested too deeply
        raise ExpressionError(_too_deep()) from None


def _short(text: str, n: int = 60) -> str:
    """``text``, cut to ``n`` characters (an error message stays one short line)."""
    return text if len(text) <= n else text[:n] + "..."


def _too_deep() -> str:
    return f"expression is nested too deeply; allowed: at most {MAX_DEPTH} levels of operators"


def _check_nesting(src: str) -> None:
    """Refuse, before Python parses it, an expression with more than :data:`MAX_NESTING`
    nested parentheses or a run of more than :data:`MAX_NESTING` signs (``- - - x``): the
    parser would run out of memory on them."""
    depth = run = 0
    for i, c in enumerate(src):
        if c == "(":
            depth += 1
        elif c == ")":
            depth -= 1
        if c in "+-":
            run += 1
        elif not c.isspace():
            run = 0
        if depth > MAX_NESTING or run > MAX_NESTING:
            what = "nested parentheses" if depth > MAX_NESTING else "signs in a row"
            raise ExpressionError(f"expression is nested too deeply: more than {MAX_NESTING} "
                                  f"{what} at column {i + 1}; allowed: at most {MAX_NESTING}")
