"""Typed, located access to YAML data: every error names the file and the dotted field.

:class:`Reader` wraps one YAML mapping and knows its file and field path, so
that a missing, misspelt or out-of-range value is a :class:`ConfigError`
``file: field 'a.b': problem``.  :func:`read_yaml` loads a file safely.
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import yaml

from oed.errors import ConfigError

__all__ = ["ConfigError", "Reader", "read_yaml", "read_text", "read_json",
           "UniqueKeyLoader"]


def _short(value, width: int = 24) -> str:
    """A value for a message, long numbers shortened (``1000...000 (401 digits)``)."""
    text = str(value)
    if len(text) <= width:
        return text
    return f"{text[:8]}...{text[-4:]} ({len(text)} characters)"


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
        rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        try:
            val = float(val)
        except OverflowError:
            self.fail(f"value {_short(val)} is outside the allowed range {rng}", key)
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
            self.fail(f"value {_short(val)} is outside the allowed range [{lo}, {hi}]", key)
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


class DuplicateKeyError(yaml.YAMLError):
    """A mapping of a YAML file gives one key twice."""

    def __init__(self, key, line: int, first: int):
        super().__init__(f"line {line}, field {str(key)!r}: duplicate key (first given on "
                         f"line {first}); each field may be given once")
        self.key, self.line, self.first = key, line, first


class UniqueKeyLoader(yaml.SafeLoader):
    """A SafeLoader that rejects a key given twice in one mapping.

    PyYAML keeps the last of duplicate keys silently (``N: 60`` then
    ``N: 6000`` runs with 6000); here the second one is an error naming its line.
    """

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            self.flatten_mapping(node)
            seen = {}
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                try:
                    hash(key)
                except TypeError:
                    continue      # reported by the base class as unhashable
                if key in seen:
                    raise DuplicateKeyError(key, key_node.start_mark.line + 1, seen[key])
                seen[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep=deep)


# YAML 1.1 (PyYAML) reads ``1e-3`` and ``1.0e300`` as strings: its float needs a dot and a
# signed exponent.  Study files are written by people: read them as YAML 1.2 does.
UniqueKeyLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                   |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                   |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                   |[-+]?\.(?:inf|Inf|INF)
                   |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def read_text(path, error=ConfigError, what: str = "file") -> str:
    """The text of ``path`` as UTF-8; an unreadable or non-UTF-8 file is ``error``.

    Parameters
    ----------
    path : path of the file
    error : exception class raised (ConfigError or oed.files.formats.DataError)
    what : what the file is, for the message
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise error(f"{path}: cannot read {what}: {exc.strerror or exc}") from exc
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise error(f"{path}: line {line}: not UTF-8 text (byte 0x{data[exc.start]:02x} at "
                    f"offset {exc.start}); save the {what} as UTF-8") from exc


def read_yaml(path: Path) -> Any:
    """Load a YAML file safely: UTF-8 only, no duplicate keys; errors are ConfigError."""
    text = read_text(path, ConfigError, "file")
    try:
        return yaml.load(text, Loader=UniqueKeyLoader)
    except DuplicateKeyError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    except yaml.YAMLError as exc:
        msg = " ".join(str(exc).split())
        raise ConfigError(f"{path}: invalid YAML: {msg}") from exc
    except (ValueError, TypeError, OverflowError, RecursionError) as exc:
        # e.g. an out-of-range timestamp or an unhashable key that PyYAML does not wrap
        raise ConfigError(f"{path}: invalid YAML: {type(exc).__name__}: {exc}") from exc


def read_json(path, what: str = "JSON file", error=ConfigError) -> Any:
    """Load a JSON file strictly: UTF-8, no duplicate keys, no NaN/Infinity literals.

    Raises ``error`` (ConfigError by default) naming the file, the line and the problem.
    """
    text = read_text(path, error, what)

    def unique(pairs):
        out = {}
        for k, v in pairs:
            if k in out:
                raise ValueError(f"field {k!r}: duplicate key; each field may be given once")
            out[k] = v
        return out

    def constant(name):
        raise ValueError(f"{name} is not a JSON number (write a finite number)")

    try:
        return json.loads(text, object_pairs_hook=unique, parse_constant=constant)
    except json.JSONDecodeError as exc:
        raise error(f"{path}: line {exc.lineno}: invalid {what}: {exc.msg}") from exc
    except (ValueError, RecursionError) as exc:
        raise error(f"{path}: invalid {what}: {exc}") from exc
