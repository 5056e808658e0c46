"""Typed, located access to YAML data: every error names the file and the dotted field.

:class:`Reader` wraps one YAML mapping and knows its file and field path, so
that a missing, misspelt or out-of-range value is a :class:`ConfigError`
``file: field 'a.b': problem``.  :func:`read_yaml` loads a file safely.

The fields a file may hold are declared once, as data: a :class:`Field` gives a
field's type, range, choices, default, title and unit, a :class:`Section` the
fields of one mapping.  A :class:`Reader` built over a section takes every range,
choice and default it does not get from its caller from that table (a caller
passes only the bounds that depend on other fields, e.g. ``hi=N``), and refuses to
read a field the table does not declare; :meth:`Section.json_schema` turns the same
table into a JSON Schema (:mod:`oed.app.schema`).
"""
from __future__ import annotations

import copy
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from oed.errors import ConfigError

__all__ = ["ConfigError", "Reader", "Field", "Section", "OPTIONAL", "read_yaml", "read_text",
           "read_json", "UniqueKeyLoader"]


def _short(value, width: int = 24) -> str:
    """A value for a message, long numbers shortened (``1000...000 (401 digits)``)."""
    text = str(value)
    if len(text) <= width:
        return text
    return f"{text[:8]}...{text[-4:]} ({len(text)} characters)"


class _Optional:
    """The default of a field that may be absent and has no fixed default."""

    def __repr__(self):
        return "OPTIONAL"


#: :attr:`Field.default` of a field that may be left out (the reader then uses a value
#: that depends on other fields, or leaves the feature off)
OPTIONAL = _Optional()

#: Field kinds and the :class:`Reader` methods that read them
_KINDS = ("number", "integer", "string", "boolean", "choice", "names", "expression",
          "numbers", "section", "map", "list", "any_of")


@dataclass(frozen=True)
class Field:
    """One field of a YAML mapping: its kind, range, choices, default and documentation.

    Parameters
    ----------
    name : the key in the mapping (for a variant of ``any_of``: the variant's name)
    kind : 'number', 'integer', 'string', 'boolean', 'choice' (one of ``choices``),
        'names' (a list of distinct strings, from ``choices`` if given), 'expression'
        (a string or number parsed by :mod:`oed.model.expressions`), 'numbers' (a list
        of ``length`` numbers in the range), 'section' (a mapping of the fields
        ``fields``), 'map' (names the file chooses, each value an ``of``), 'list' (of
        ``of``) or 'any_of' (one of the fields ``variants``)
    title : a few words (the editor's tooltip title)
    unit : the unit of a number, shown in the description
    doc : a sentence or two
    default : the value when absent; ``...``: required; :data:`OPTIONAL`: may be absent
    lo, hi, lo_open, hi_open : the range of a number or integer (open ends excluded)
    choices : the allowed values of a 'choice' (or the items of 'names')
    fields : the fields of a 'section'
    of : the value of each entry of a 'map' or each item of a 'list'
    variants : the alternatives of an 'any_of'
    tag, tagged : a 'section' whose further fields depend on the value of its field
        ``tag``: ``tagged[value]`` holds them
    length : the number of items of 'numbers'
    empty : a 'section' that may be given empty (the feature is then off) although
        it has required fields
    """

    name: str
    kind: str
    title: str = ""
    unit: str = ""
    doc: str = ""
    default: Any = ...
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple = ()
    fields: tuple = ()
    of: "Field | None" = None
    variants: tuple = ()
    tag: str | None = None
    tagged: dict = field(default_factory=dict)
    length: int | None = None
    empty: bool = False

    def __post_init__(self):
        if self.kind not in _KINDS:
            raise ValueError(f"field {self.name!r}: unknown kind {self.kind!r}")
        object.__setattr__(self, "choices", tuple(self.choices))

    @property
    def required(self) -> bool:
        """Must the field be given?  A section left out reads as empty, so one with a
        required field is required too (unless it may be :attr:`empty`)."""
        if self.default is ...:
            return True
        return (self.kind == "section" and self.default == {} and not self.empty
                and any(f.required for f in self.fields))

    def names(self) -> tuple[str, ...]:
        """The keys a 'section' declares (without the tagged ones)."""
        return tuple(f.name for f in self.fields)

    def lookup(self, key, data=None) -> "Field | None":
        """The field ``key`` of a 'section' holding ``data`` (its tag picks the tagged
        fields), of a 'map' (every key: :attr:`of`); None if not declared."""
        if self.kind == "map":
            return self.of
        for f in self.fields:
            if f.name == key:
                return f
        if self.tag is not None and isinstance(data, dict):
            try:
                tagged = self.tagged.get(data.get(self.tag), ())
            except TypeError:             # an unhashable tag value: no tagged fields
                tagged = ()
            for f in tagged:
                if f.name == key:
                    return f
        return None

    def variant(self, name=None, kind=None) -> "Field":
        """The variant ``name`` of an 'any_of' (or its only variant of ``kind``)."""
        if self.kind != "any_of":
            return self
        found = [v for v in self.variants
                 if (name is None or v.name == name) and (kind is None or v.kind in kind)]
        if len(found) != 1:
            raise LookupError(f"field {self.name!r}: no single variant {name or kind!r} "
                              f"among {[v.name for v in self.variants]}")
        return found[0]

    # ----------------------------------------------------------------- JSON Schema
    def json_schema(self) -> dict:
        """This field as a JSON Schema (draft 2020-12) fragment."""
        out = {}
        if self.title:
            out["title"] = self.title
        desc = self.doc
        if self.unit:
            desc = f"{desc} Unit: {self.unit}." if desc else f"Unit: {self.unit}."
        if desc:
            out["description"] = desc
        if not self.required and self.default is not OPTIONAL:
            out["default"] = list(self.default) if isinstance(self.default, tuple) \
                else self.default
        out.update(self._shape())
        return out

    def _range(self) -> dict:
        out = {}
        if self.lo is not None and math.isfinite(self.lo):
            out["exclusiveMinimum" if self.lo_open else "minimum"] = self.lo
        if self.hi is not None and math.isfinite(self.hi):
            out["exclusiveMaximum" if self.hi_open else "maximum"] = self.hi
        return out

    def _shape(self) -> dict:
        k = self.kind
        if k in ("number", "integer"):
            return {"type": k, **self._range()}
        if k == "string":
            return {"type": "string"}
        if k == "boolean":
            return {"type": "boolean"}
        if k == "choice":
            return {"enum": list(self.choices)}
        if k == "expression":
            return {"type": ["string", "number"]}
        if k == "names":
            items = {"enum": list(self.choices)} if self.choices else {"type": "string"}
            return {"type": "array", "items": items, "uniqueItems": True}
        if k == "numbers":
            return {"type": "array", "items": {"type": "number", **self._range()},
                    "minItems": self.length, "maxItems": self.length}
        if k == "list":
            items = self.of.json_schema()
            if items.get("type") == ["object", "null"]:
                items["type"] = "object"          # a list item is a mapping, never empty
            return {"type": "array", "items": items}
        if k == "map":
            return {"type": ["object", "null"], "additionalProperties": self.of.json_schema()}
        if k == "any_of":
            return {"anyOf": [v.json_schema() for v in self.variants]}
        # a section
        if self.tag is None:
            return _object(self.fields, self.empty)
        return {"type": ["object", "null"], "anyOf": [
            _object([f if f.name != self.tag else
                     Field(f.name, "choice", f.title, doc=f.doc, choices=(value,))
                     for f in self.fields] + list(extra))
            for value, extra in self.tagged.items()]}


def _object(fields, empty: bool = False) -> dict:
    """The JSON Schema of a mapping of ``fields`` (no other key allowed; ``empty``: it may
    also be empty, its required fields required only in a mapping that is not)."""
    required = [f.name for f in fields if f.required]
    # an empty entry (``key:``) reads as an empty mapping: valid only without required fields
    out = {"type": "object" if required and not empty else ["object", "null"],
           "properties": {f.name: f.json_schema() for f in fields},
           "additionalProperties": False}
    if required and empty:
        out["if"] = {"type": "object", "minProperties": 1}
        out["then"] = {"required": required}
    elif required:
        out["required"] = required
    return out


def Section(name: str, title: str, fields, doc: str = "", default=..., **kw) -> Field:
    """A 'section' :class:`Field`: a mapping of ``fields`` (a tuple of Field)."""
    return Field(name, "section", title, doc=doc, default=default, fields=tuple(fields), **kw)


class Reader:
    """Typed access to a YAML mapping that reports ``file: field: problem``.

    Parameters
    ----------
    data : the mapping (anything else is an error naming ``path``)
    file : the file, for messages
    path : the dotted field path of ``data``, for messages
    spec : the :class:`Field` that declares ``data`` (a 'section', 'map' or 'any_of');
        None: no declaration (every range and choice comes from the caller)
    """

    def __init__(self, data: Any, file: str, path: str = "", spec: Field | None = None):
        self.file = file
        self.path = path
        if not isinstance(data, dict):
            self.fail(f"expected a mapping, got {type(data).__name__}")
        self.data = data
        self.spec = spec
        self._used: set[str] = set()

    def _name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def fail(self, msg: str, key: str | None = None):
        where = self._name(key) if key is not None else (self.path or "<top level>")
        raise ConfigError(f"{self.file}: field '{where}': {msg}")

    def variant(self, name: str) -> "Reader":
        """This mapping read as the variant ``name`` of its 'any_of' declaration."""
        return Reader(self.data, self.file, self.path, self.spec.variant(name))

    def _field(self, key, kinds=None) -> Field | None:
        """The declaration of ``key`` (its variant of ``kinds``); None if undeclared.

        Reading a key that the declaration of this mapping does not hold is a bug
        of the reader (the table and the code disagree), not of the file.
        """
        if self.spec is None:
            return None
        f = self.spec.lookup(key, self.data)
        if f is None:
            raise LookupError(f"{self._name(key)}: read but not declared in the field table")
        if kinds is not None and f.kind == "any_of":
            try:
                f = f.variant(kind=kinds)
            except LookupError:
                raise LookupError(f"{self._name(key)}: read as {kinds}, declared as "
                                  f"{f.kind}") from None
        if kinds is not None and f.kind not in kinds:
            raise LookupError(f"{self._name(key)}: declared as {f.kind}, read as {kinds}")
        return f

    def _bounds(self, f, lo, hi, lo_open, hi_open, lo0, hi0):
        """The caller's bounds, else the declaration's, else ``lo0``/``hi0``."""
        def pick(given, declared, fallback):
            return given if given is not None else (
                declared if declared is not None else fallback)
        return (pick(lo, f and f.lo, lo0), pick(hi, f and f.hi, hi0),
                pick(lo_open, f and f.lo_open, False), pick(hi_open, f and f.hi_open, False))

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ..., _kinds=None):
        if _kinds is not None:
            self._field(key, _kinds)
        f = self._field(key)
        if default is ... and f is not None and f.default is not OPTIONAL:
            default = copy.copy(f.default)          # a table's {} or [] is never shared
        self._used.add(key)
        if key not in self.data:
            if default is ...:
                self.fail("is missing (required)", key)
            return default
        return self.data[key]

    def sub(self, key: str, default: Any = ...) -> "Reader":
        val = self.raw(key, default)
        return Reader({} if val is None else val, self.file, self._name(key),
                      self._child(key, ("section", "map")))

    def _child(self, key, kinds):
        """The declaration of the mapping ``key`` (the only variant of ``kinds`` if the
        declaration is an 'any_of' with one, else the 'any_of' itself)."""
        f = self._field(key)
        if f is not None and f.kind == "any_of":
            try:
                return f.variant(kind=kinds)
            except LookupError:
                return f
        return f

    def number(self, key, default=..., lo=None, hi=None, lo_open=None, hi_open=None):
        val = self.raw(key, default, ("number",))
        lo, hi, lo_open, hi_open = self._bounds(self._field(key, ("number",)), lo, hi,
                                                lo_open, hi_open, -math.inf, math.inf)
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            self.fail(f"expected a number, got {val!r}", key)
        rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        try:
            val = float(val)
        except OverflowError:
            self.fail(f"value {_short(val)} is outside the allowed range {rng}", key)
        bad = (not math.isfinite(val) or val < lo or val > hi
               or (lo_open and val == lo) or (hi_open and val == hi))
        if bad:
            self.fail(f"value {val:g} is outside the allowed range {rng}", key)
        return val

    def integer(self, key, default=..., lo=None, hi=None):
        val = self.raw(key, default, ("integer",))
        lo, hi, _, _ = self._bounds(self._field(key, ("integer",)), lo, hi, None, None,
                                    -(2**63), 2**63)
        if isinstance(val, bool) or not isinstance(val, int):
            self.fail(f"expected an integer, got {val!r}", key)
        if val < lo or val > hi:
            self.fail(f"value {_short(val)} is outside the allowed range [{lo}, {hi}]", key)
        return int(val)

    def choice(self, key, options=None, default=...):
        val = self.raw(key, default, ("choice",))
        if options is None:
            options = self._field(key, ("choice",)).choices
        if val not in options:
            self.fail(f"value {val!r} is not one of {sorted(options)}", key)
        return val

    def string(self, key, default=...):
        val = self.raw(key, default, ("string",))
        if not isinstance(val, str):
            self.fail(f"expected a string, got {val!r}", key)
        return val

    def boolean(self, key, default=...):
        val = self.raw(key, default, ("boolean",))
        if not isinstance(val, bool):
            self.fail(f"expected true or false, got {val!r}", key)
        return val

    def mapping(self, key, default=...) -> dict:
        """A sub-mapping as a plain dict (keys must be strings)."""
        val = self.raw(key, default, ("map", "section"))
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
        f = self._field(key)
        of = f.of if f is not None else None
        return [(k, Reader({} if v is None else v, self.file, f"{self._name(key)}.{k}", of))
                for k, v in val.items()]

    def sequence(self, key, default=...) -> list:
        """``Reader`` for each element (a mapping) of a list, paths ``key[i]``."""
        val = self.raw(key, default, ("list",))
        if not isinstance(val, list):
            self.fail(f"expected a list, got {type(val).__name__}", key)
        f = self._field(key)
        of = f.of if f is not None else None
        return [Reader(v, self.file, f"{self._name(key)}[{i}]", of) for i, v in enumerate(val)]

    def names(self, key, default=...) -> list:
        """A list of distinct names (strings)."""
        val = self.raw(key, default, ("names",))
        if not isinstance(val, list) or not all(isinstance(v, str) for v in val):
            self.fail(f"expected a list of names, got {val!r}", key)
        dup = [v for i, v in enumerate(val) if v in val[:i]]
        if dup:
            self.fail(f"name {dup[0]!r} is listed twice", key)
        return list(val)

    def only(self, allowed=None) -> None:
        """Reject keys outside ``allowed`` (default: the declared fields) up front (a
        misspelt section name is then reported as unknown rather than as a missing
        required one)."""
        if allowed is None:
            allowed = self.spec.names()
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


#: libyaml's parser where PyYAML was built with it (ten times faster than the pure-Python
#: one: a study and its model file load in a few ms instead of a few hundred); the safe
#: constructor and resolver are PyYAML's either way
_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class UniqueKeyLoader(_SAFE_LOADER):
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


class _NotANumber:
    """Stands for a NaN or Infinity literal while a JSON file is parsed (then reported)."""

    def __init__(self, name: str):
        self.name = name


def _first_constant(data, path=()):
    """(dotted key, literal) of the first :class:`_NotANumber` in ``data``, in document
    order (a depth-first walk of mappings and lists in their order); None if none."""
    if isinstance(data, _NotANumber):
        return ".".join(path) or "<top level>", data.name
    items = data.items() if isinstance(data, dict) else enumerate(data) \
        if isinstance(data, list) else ()
    for k, v in items:
        hit = _first_constant(v, (*path, str(k)))
        if hit is not None:
            return hit
    return None


#: a JSON string (skipped) or a NaN / Infinity literal, for the line of the first literal
_JSON_CONSTANT = re.compile(r'"(?:[^"\\]|\\.)*"|(-?Infinity|NaN)')


def read_json(path, what: str = "JSON file", error=ConfigError) -> Any:
    """Load a JSON file strictly: UTF-8, no duplicate keys, no NaN/Infinity literals.

    Raises ``error`` (ConfigError by default) naming the file, the line and the problem
    (for a NaN or Infinity: its line and its dotted key).
    """
    text = read_text(path, error, what)

    def unique(pairs):
        out = {}
        for k, v in pairs:
            if k in out:
                raise ValueError(f"field {k!r}: duplicate key; each field may be given once")
            out[k] = v
        return out

    try:
        data = json.loads(text, object_pairs_hook=unique, parse_constant=_NotANumber)
    except json.JSONDecodeError as exc:
        raise error(f"{path}: line {exc.lineno}: invalid {what}: {exc.msg}") from exc
    except (ValueError, RecursionError) as exc:
        raise error(f"{path}: invalid {what}: {exc}") from exc
    try:
        hit = _first_constant(data)
    except RecursionError:                      # nested deeper than the walk goes
        hit = ("<deeply nested>", "NaN or Infinity")
    if hit is not None:
        m = next((m for m in _JSON_CONSTANT.finditer(text) if m.group(1)), None)
        line = text[:m.start()].count("\n") + 1 if m else 1
        raise error(f"{path}: line {line}, field '{hit[0]}': {hit[1]} is not a JSON number "
                    f"(write a finite number) in the {what}")
    return data
