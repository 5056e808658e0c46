"""Every docstring example of the package runs and prints what it says (doctest), from the
repository root (the examples load the shipped model files by their relative paths)."""
from __future__ import annotations

import doctest
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODULES = sorted(
    ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
    for p in (ROOT / "oed").rglob("*.py")
    if ">>>" in p.read_text(encoding="utf-8"))


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name, monkeypatch):
    monkeypatch.chdir(ROOT)
    mod = importlib.import_module(name)
    res = doctest.testmod(mod, optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS)
    assert res.attempted > 0 and res.failed == 0, f"{name}: {res}"


def test_the_new_population_modules_have_examples():
    assert {"oed.population.gaussian", "oed.population.lab", "oed.population.draws"} <= set(MODULES)
