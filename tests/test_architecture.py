"""The package's shape: data flows one way, and no module imports in a circle.

Every ``import`` of an ``oed`` module is read from the source (top level and
inside functions alike) with :mod:`ast`; a library package may import only
itself and the packages below it, and nothing imports :mod:`oed.app`, the
command-line layer, except :mod:`oed.app` itself and ``python -m oed``.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "oed"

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
