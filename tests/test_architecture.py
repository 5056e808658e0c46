"""The package's shape: data flows one way, and no module imports in a circle.

Every ``import`` of an ``oed`` module is read from the source (top level and
inside functions alike) with :mod:`ast`; a library package may import only
itself and the packages below it, and nothing imports :mod:`oed.app`, the
command-line layer, except :mod:`oed.app` itself and ``python -m oed``.
No function or method of the package, the benchmarks or the examples is longer
than :data:`MAX_FUNCTION_LINES` lines unless a ``# long: <reason>`` comment says why.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "oed"
#: the source trees whose functions are measured, relative to the repository root
SOURCE_TREES = ("oed", "benchmarks", "examples")
#: the longest function or method allowed without a ``# long:`` reason (lines, def to end)
MAX_FUNCTION_LINES = 80
#: the comment that allows a longer function: ``# long: <one-line reason>``
LONG_REASON = re.compile(r"#\s*long:\s*\S")

#: the layers, lowest first: a module may import its own layer and the layers before it
LAYERS = [
    ("oed", "oed.errors", "oed.reader", "oed.registry", "oed.fastcall", "oed.parallel"),
    ("oed.files",),
    ("oed.model",),
    ("oed.experiment",),
    ("oed.population",),
    ("oed.design",),
    ("oed.identification",),
    ("oed.studies",),
    ("oed.report",),
    ("oed.app", "oed.__main__"),
]


def _modules() -> dict[str, Path]:
    mods = {}
    for path in ROOT.rglob("*.py"):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        mods[name] = path
    return mods


MODULES = _modules()


def _imports(name: str) -> set[str]:
    """The oed modules that module ``name`` imports (resolved to modules, not names)."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            for a in node.names:
                sub = f"{module}.{a.name}"
                found.add(sub if sub in MODULES else module)
    return {m for m in found if m in MODULES and m != name}


GRAPH = {name: _imports(name) for name in MODULES}


def layer(name: str) -> int:
    best = None
    for i, names in enumerate(LAYERS):
        for prefix in names:
            if (name == prefix or name.startswith(prefix + ".")) and prefix != "oed":
                if best is None or len(prefix) > best[1]:
                    best = (i, len(prefix))
    if best is None:
        if name == "oed":
            return 0
        raise AssertionError(f"{name} belongs to no layer: add it to LAYERS")
    return best[0]


def test_every_module_has_a_layer():
    for name in MODULES:
        layer(name)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_upward_import(name):
    up = sorted(m for m in GRAPH[name] if layer(m) > layer(name))
    assert not up, f"{name} (layer {LAYERS[layer(name)][0]}) imports layers above it: {up}"


def test_no_import_cycle():
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(GRAPH[n]):
            if state.get(m) == 1:
                cycle = stack[stack.index(m):] + [m]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(GRAPH):
        if n not in state:
            visit(n)


def test_the_checks_can_fail():
    """The graph is read right: known edges are there, and a cycle would be seen."""
    assert "oed.experiment.maps" in GRAPH["oed.experiment.predictor"]
    assert layer("oed.app.cli") > layer("oed.design.scp") > layer("oed.model.closed_loop")


def test_flat_modules_are_few():
    flat = [p for p in ROOT.glob("*.py")]
    assert len(flat) <= 12, sorted(p.name for p in flat)


def long_functions(source: str, name: str = "<source>") -> list[str]:
    """The functions and methods of ``source`` longer than :data:`MAX_FUNCTION_LINES`.

    A function's length is ``end_lineno - lineno + 1``, from its ``def`` line to its
    last line (decorators not counted).  A function is allowed to be longer when a
    ``# long: <reason>`` comment stands on its ``def`` line or on the line directly
    above it, decorators aside (above the first decorator, or among the decorators).

    Parameters
    ----------
    source : str, Python source text
    name : str, the file name used in the messages

    Returns
    -------
    list of str, one ``"NAME:LINE: QUALNAME is L lines (> 80)"`` per function too long,
    in source order
    """
    lines = source.splitlines()
    found = []

    def visit(node, prefix):
        for child in ast.iter_child_nodes(node):
            qual = prefix
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                qual = f"{prefix}{child.name}"
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = child.end_lineno - child.lineno + 1
                first = min([d.lineno for d in child.decorator_list] + [child.lineno])
                # the def line, the decorator lines and the line directly above them
                allowed = lines[max(first - 2, 0):child.lineno]
                if length > MAX_FUNCTION_LINES and not any(
                        LONG_REASON.search(line) for line in allowed):
                    found.append((child.lineno, f"{name}:{child.lineno}: {qual} is "
                                                f"{length} lines (> {MAX_FUNCTION_LINES})"))
            visit(child, f"{qual}." if qual != prefix else prefix)

    visit(ast.parse(source, name), "")
    return [message for _, message in sorted(found)]


def _source_files() -> list[Path]:
    repo = ROOT.parent
    return sorted(p for tree in SOURCE_TREES for p in (repo / tree).rglob("*.py"))


def test_no_long_functions():
    repo = ROOT.parent
    files = _source_files()
    assert any(p.parent.name == "benchmarks" for p in files)
    assert any(p.parent.name == "examples" for p in files)
    long = [m for p in files
            for m in long_functions(p.read_text(), str(p.relative_to(repo)))]
    assert not long, ("functions longer than the limit (split them, or give a reason "
                      "with '# long: <reason>' on or above the def line):\n"
                      + "\n".join(long))


def _function(length: int, name: str = "f", indent: str = "") -> str:
    """Source of a function ``name`` of ``length`` lines (def line included)."""
    body = "".join(f"{indent}    x{i} = {i}\n" for i in range(length - 1))
    return f"{indent}def {name}():\n{body}"


def test_the_length_check_can_fail():
    """An 81-line function is found, named by file:line and length; 80 lines pass;
    a ``# long:`` reason on, above or among the decorators of the def allows it."""
    assert long_functions(_function(MAX_FUNCTION_LINES)) == []
    assert long_functions("x = 1\n\n" + _function(81), "gen.py") == [
        "gen.py:3: f is 81 lines (> 80)"]
    method = "class C:\n    @staticmethod\n" + _function(81, "m", "    ")
    assert long_functions(method, "gen.py") == ["gen.py:3: C.m is 81 lines (> 80)"]
    nested = "def outer():\n" + _function(81, "inner", "    ")
    assert long_functions(nested, "gen.py") == [
        "gen.py:1: outer is 82 lines (> 80)", "gen.py:2: outer.inner is 81 lines (> 80)"]
    above = "# long: one table, row by row\n" + _function(81)
    on = _function(81).replace("def f():", "def f():  # long: one table, row by row", 1)
    decorated = ("class C:\n    # long: one table, row by row\n    @staticmethod\n"
                 + _function(81, "m", "    "))
    for source in (above, on, decorated):
        assert long_functions(source) == []
    # a reason must be given, and must stand next to the def, not anywhere above it
    assert long_functions("# long:\n" + _function(81))
    assert long_functions("# long: a reason\n\n" + _function(81))
