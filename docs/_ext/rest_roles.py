"""Griffe extension for the API reference: reST roles in docstrings as inline code.

The package's numpydoc docstrings cross-reference with Sphinx roles
(``:func:`name```, ``:mod:`.module```, ...), which Markdown would show as
literal text.  This extension rewrites each role to its target as inline code
(``name``, ``.module``; a leading ``~`` is dropped) before the docstring is
parsed; it changes nothing else.
"""
from __future__ import annotations

import re

import griffe

_ROLE = re.compile(r":(?:py:)?(?:func|meth|mod|class|data|attr|exc|obj|const|ref|term):`~?([^`]+)`")


def _plain(text: str) -> str:
    """``text`` with every reST role replaced by its target as inline code."""
    return _ROLE.sub(lambda m: f"`{m.group(1)}`", text)


class RestRoles(griffe.Extension):
    """Rewrite reST roles in every loaded docstring (see the module docstring)."""

    def _fix(self, obj) -> None:
        if obj.docstring is not None:
            obj.docstring.value = _plain(obj.docstring.value)

    def on_instance(self, *, obj, **kwargs) -> None:  # griffe >= 1.0
        self._fix(obj)
