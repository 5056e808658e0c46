"""JSON Schemas (draft 2020-12) of study and model files, for editors.

The schemas are generated from the field tables the readers are driven by
(:data:`oed.app.config.STUDY`, :data:`oed.model.file.MODEL`): one declaration of
each field's type, range, choices, default, title and unit gives both the
validation of :func:`~oed.app.config.load_study` / :func:`~oed.model.file.load_model`
and the schema, so the two cannot drift apart.  schemas/*.schema.json are copies
written by :func:`schema_json` (``oed schema study > schemas/study.schema.json``).

Why a small declarative layer (:class:`oed.reader.Field`) and not pydantic: the
reader's one-line messages (``file: field 'a.b': problem``, tested word for word)
and its checks that depend on other fields (``clock_period <= N``, ``gamma < beta``,
parameter names from the model file, the model built and a subject drawn while
validating) would all have to be re-expressed as custom pydantic validators and
error translations, with pydantic as a new runtime dependency; the table is a few
hundred lines of plain data that the existing :class:`~oed.reader.Reader` methods
consult, and the schema is a walk over it.  What a schema cannot say (a bound that
depends on another field, a name the model defines) stays in the reader and is
named in the field's title.
"""
from __future__ import annotations

import json

from oed.app.config import STUDY
from oed.model.file import MODEL
from oed.reader import Field

__all__ = ["SCHEMA_KINDS", "schema", "schema_json"]

#: The file kinds with a schema: kind -> (field table, schema file name)
SCHEMA_KINDS = {"study": (STUDY, "study.schema.json"), "model": (MODEL, "model.schema.json")}

_DRAFT = "https://json-schema.org/draft/2020-12/schema"


def schema(kind: str) -> dict:
    """The JSON Schema of a ``kind`` ('study' or 'model') file, as a dict.

    Raises
    ------
    ValueError
        An unknown kind.
    """
    try:
        table, name = SCHEMA_KINDS[kind]
    except KeyError:
        raise ValueError(f"unknown schema {kind!r}; allowed: {list(SCHEMA_KINDS)}") from None
    body = _top(table)
    return {"$schema": _DRAFT, "$id": name, **body}


def _top(table: Field) -> dict:
    """The schema of a whole file: a mapping (never empty), its fields only."""
    out = table.json_schema()
    out["type"] = "object"
    return out


def schema_json(kind: str) -> str:
    """The JSON Schema of a ``kind`` ('study' or 'model') file as JSON text (indented 2,
    ending in a newline): what schemas/<kind>.schema.json holds."""
    return json.dumps(schema(kind), indent=2, ensure_ascii=False) + "\n"
