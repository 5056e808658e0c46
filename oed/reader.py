"""Typed, located access to YAML data: every error names the file and the dotted field.

:class:`Reader` wraps one YAML mapping and knows its file and field path, so
that a missing, misspelt or out-of-range value is a :class:`ConfigError`
``file: field 'a.b': problem``.  :func:`read_yaml` loads a file safely.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import yaml

__all__ = ["ConfigError", "Reader", "read_yaml"]


class ConfigError(ValueError):
    """A configuration or data file is invalid; the message names file and field."""


class Reader:
    """Typed access to a YAML mapping that reports ``file: field: problem``."""

    def __init__(self, data: Any, file: str, path: str = ""):
        self.file = file
        self.path = path
        if not isinstance(data, dict):
            self.fail(f"expected a mapping, got {type(data).__name__}")
        self.data = data
        self._used: set[str] = set()

    def _name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def fail(self, msg: str, key: str | None = None):
        where = self._name(key) if key is not None else (self.path or "<top level>")
        raise ConfigError(f"{self.file}: field '{where}': {msg}")

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...):
        self._used.add(key)
        if key not in self.data:
            if default is ...:
                self.fail("is missing (required)", key)
            return default
        return self.data[key]

    def sub(self, key: str, default: Any = ...) -> "Reader":
        val = self.raw(key, default)
        return Reader({} if val is None else val, self.file, self._name(key))

    def number(self, key, default=..., lo=-math.inf, hi=math.inf, lo_open=False, hi_open=False):
        val = self.raw(key, default)
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            self.fail(f"expected a number, got {val!r}", key)
        val = float(val)
        rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        bad = (not math.isfinite(val) or val < lo or val > hi
               or (lo_open and val == lo) or (hi_open and val == hi))
        if bad:
            self.fail(f"value {val:g} is outside the allowed range {rng}", key)
        return val

    def integer(self, key, default=..., lo=-(2**63), hi=2**63):
        val = self.raw(key, default)
        if isinstance(val, bool) or not isinstance(val, int):
            self.fail(f"expected an integer, got {val!r}", key)
        if val < lo or val > hi:
            self.fail(f"value {val} is outside the allowed range [{lo}, {hi}]", key)
        return int(val)

    def choice(self, key, options, default=...):
        val = self.raw(key, default)
        if val not in options:
            self.fail(f"value {val!r} is not one of {sorted(options)}", key)
        return val

    def string(self, key, default=...):
        val = self.raw(key, default)
        if not isinstance(val, str):
            self.fail(f"expected a string, got {val!r}", key)
        return val

    def boolean(self, key, default=...):
        val = self.raw(key, default)
        if not isinstance(val, bool):
            self.fail(f"expected true or false, got {val!r}", key)
        return val

    def mapping(self, key, default=...) -> dict:
        """A sub-mapping as a plain dict (keys must be strings)."""
        val = self.raw(key, default)
        val = {} if val is None else val
        if not isinstance(val, dict):
            self.fail(f"expected a mapping, got {type(val).__name__}", key)
        bad = [k for k in val if not isinstance(k, str)]
        if bad:
            self.fail(f"keys must be names, got {bad[0]!r}", key)
        return val

    def items(self, key, default=...):
        """``(name, Reader)`` for each entry of a mapping of mappings (in file order)."""
        val = self.mapping(key, default)
        return [(k, Reader({} if v is None else v, self.file, f"{self._name(key)}.{k}"))
                for k, v in val.items()]

    def sequence(self, key, default=...) -> list:
        """``Reader`` for each element (a mapping) of a list, paths ``key[i]``."""
        val = self.raw(key, default)
        if not isinstance(val, list):
            self.fail(f"expected a list, got {type(val).__name__}", key)
        return [Reader(v, self.file, f"{self._name(key)}[{i}]") for i, v in enumerate(val)]

    def names(self, key, default=...) -> list:
        """A list of distinct names (strings)."""
        val = self.raw(key, default)
        if not isinstance(val, list) or not all(isinstance(v, str) for v in val):
            self.fail(f"expected a list of names, got {val!r}", key)
        dup = [v for i, v in enumerate(val) if v in val[:i]]
        if dup:
            self.fail(f"name {dup[0]!r} is listed twice", key)
        return list(val)

    def only(self, allowed) -> None:
        """Reject keys outside ``allowed`` up front (a misspelt section name is then
        reported as unknown rather than as a missing required one)."""
        extra = [k for k in self.data if k not in allowed]
        if extra:
            self.fail(f"unknown field (misspelt?); known fields here: {sorted(allowed)}",
                      str(extra[0]))

    def done(self, allowed_extra: tuple[str, ...] = ()):
        """Reject unknown (e.g. misspelt) keys."""
        extra = set(self.data) - self._used - set(allowed_extra)
        if extra:
            key = sorted(extra)[0]
            known = sorted(self._used | set(allowed_extra))
            self.fail(f"unknown field (misspelt?); known fields here: {known}", key)


def read_yaml(path: Path) -> Any:
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read file: {exc}") from exc
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: invalid YAML: {exc}") from exc
