"""The two errors of bad user input, each a one-line message (the CLI exits 2 on them).

* :class:`ConfigError` -- a YAML or JSON file (model, study, theta) or an argument is
  invalid; the message names the file, the dotted field and the allowed range.
* :class:`DataError` -- a data file (CSV, C3D, an output set) is invalid; the message
  names the file, the row or column, and the problem.
"""
from __future__ import annotations

__all__ = ["ConfigError", "DataError"]


class ConfigError(ValueError):
    """A configuration or data file is invalid; the message names file and field."""


class DataError(ValueError):
    """A data file (CSV) is invalid; the message names the file and the problem."""
