"""File input/output shared by the stages: atomic writes and validated input CSVs.

Library modules never touch paths; the stages and the CLI call these.  Every
write goes to a temporary file in the target directory and is renamed into
place, so a crash never leaves a half-written file and an existing file is
only replaced by a complete one.
"""
from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from oed.errors import DataError
from oed.files.atomic import atomic_path
from oed.reader import read_text

__all__ = ["atomic_path", "write_json", "write_csv", "write_text", "read_numeric_csv",
           "read_input_csv", "write_input_csv", "DataError", "to_jsonable", "json_text"]


def to_jsonable(obj):
    """Convert numpy scalars/arrays (recursively) to plain Python for JSON."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _first_nonfinite(obj, where=""):
    """The dotted key of the first NaN or infinite float in ``obj`` (plain Python), or None."""
    if isinstance(obj, float):
        return None if math.isfinite(obj) else (where or "<top level>")
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, (list, tuple)):
        items = ((f"[{i}]", v) for i, v in enumerate(obj))
    else:
        return None
    for k, v in items:
        key = f"{where}{k}" if str(k).startswith("[") else (f"{where}.{k}" if where else str(k))
        bad = _first_nonfinite(v, key)
        if bad is not None:
            return bad
    return None


def json_text(data, path="<json>") -> str:
    """``data`` as strict JSON text (indent 2, newline at the end).

    Raises
    ------
    DataError
        A value is NaN or infinite (JSON has no such number; Python would
        write ``NaN``/``Infinity``): the message names the file and the key.
    """
    plain = to_jsonable(data)
    bad = _first_nonfinite(plain)
    if bad is not None:
        raise DataError(f"{path}: field '{bad}': the value is not a finite number (an "
                        "overflow?); refusing to write NaN or Infinity into JSON")
    return json.dumps(plain, indent=2, allow_nan=False) + "\n"


def write_json(path, data) -> None:
    """Write ``data`` as strict JSON (see :func:`json_text`), atomically."""
    text = json_text(data, path)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_text(path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_csv(path, frame: pd.DataFrame) -> None:
    with atomic_path(path) as tmp:
        frame.to_csv(tmp, index=False, float_format="%.17g")


def write_input_csv(path, u, T: float, column: str = "u") -> None:
    """Write an input sequence as columns ``t, <column>`` with t_k = k T (s)."""
    u = np.asarray(u, dtype=float)
    write_csv(path, pd.DataFrame({"t": np.arange(u.size) * T, column: u}))


def _to_float(col: pd.Series) -> pd.Series:
    """A column as floats; what is not a number becomes NaN (reported by the caller)."""
    try:
        return pd.to_numeric(col, errors="coerce").astype(float)
    except (OverflowError, ValueError, TypeError):       # e.g. an integer of 400 digits

        def one(v):
            try:
                return float(v)
            except (ValueError, TypeError, OverflowError):
                return np.nan

        return col.map(one).astype(float)


def read_numeric_csv(path, columns) -> pd.DataFrame:
    """Read a CSV and return its ``columns`` as floats, every value finite.

    Raises
    ------
    DataError
        Unreadable file, a missing column, or a value that is not a finite
        number (named by file line and column).
    """
    path = Path(path)
    text = read_text(path, DataError, "CSV file")
    try:
        df = pd.read_csv(io.StringIO(text))
    except (ValueError, IndexError, OverflowError) as exc:   # pandas' parser and empty-file errors
        msg = " ".join(str(exc).split()) or type(exc).__name__
        raise DataError(f"{path}: cannot read CSV: {msg}") from exc
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise DataError(f"{path}: missing column(s) {missing} (need {list(columns)}; "
                        f"found {list(df.columns)})")
    if df.empty:
        raise DataError(f"{path}: has its header but no data rows (need columns "
                        f"{list(columns)}, one row per sample)")
    dup = [c for c in columns if f"{c}.1" in df.columns]
    if dup:
        raise DataError(f"{path}: column '{dup[0]}' is given twice in the header")
    num = df[list(columns)].apply(_to_float)
    bad = ~np.isfinite(num.to_numpy())
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise DataError(f"{path}: row {r + 2}, column '{columns[c]}': "
                        f"{df[columns[c]].iloc[r]!r} is not a finite number")
    return num


def read_input_csv(path, N: int, T: float, column: str = "u") -> np.ndarray:
    """Read an input CSV (columns ``t`` and the model's input, e.g. ``u``) and validate it.

    Raises
    ------
    DataError
        Missing column, wrong number of rows (must be N), a NaN or non-number,
        or sample times that are not 0, T, 2T, ...
    """
    df = read_numeric_csv(path, ("t", column))
    if len(df) != N:
        raise DataError(f"{path}: has {len(df)} rows, the study needs N = {N} samples")
    t = df["t"].to_numpy()
    expected = np.arange(N) * T
    k = np.flatnonzero(np.abs(t - expected) > 1e-6 * max(T, 1.0))
    if k.size:
        raise DataError(f"{path}: column 't' row {k[0] + 2} is {t[k[0]]:g} s, expected "
                        f"{expected[k[0]]:g} s (t_k = k T with T = {T:g} s)")
    return df[column].to_numpy()
