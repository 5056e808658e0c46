"""One registry per concept: the names a study, the command line and the docs may use.

A :class:`Registry` maps a name (``"T"``, ``"daqp"``, ``"worst_case"``) to the unit
that implements it and a one-line summary.  The unit registers itself where it is
defined, so a new criterion, QP backend, estimator, robust mode, block or signal
type is one new small unit; the study reader, the command line's choices, the
JSON Schemas and the docs all read the registry, and the code that uses a unit
looks it up by name instead of knowing it.

>>> from oed.registry import Registry
>>> shapes = Registry("shape")
>>> @shapes.register("square", "four equal sides")
... def square(a):
...     return a * a
>>> shapes["square"](3), shapes.names()
(9, ('square',))
>>> shapes["circle"]
Traceback (most recent call last):
...
KeyError: "unknown shape 'circle' (allowed: 'square')"
"""
from __future__ import annotations

from collections.abc import Mapping

__all__ = ["Registry"]


class Registry(Mapping):
    """Named units of one concept, in registration order.

    Parameters
    ----------
    concept : what the units are, for messages (``"criterion"``, ``"QP backend"``)
    """

    def __init__(self, concept: str):
        self.concept = concept
        self._units: dict = {}
        self._summaries: dict[str, str] = {}

    def register(self, name: str, summary: str = "", unit=None):
        """Register ``unit`` under ``name``; without ``unit``, a decorator.

        Raises
        ------
        ValueError
            ``name`` is already registered.
        """
        def add(obj):
            if name in self._units:
                raise ValueError(f"{self.concept} {name!r} is already registered")
            self._units[name] = obj
            self._summaries[name] = summary
            return obj

        return add if unit is None else add(unit)

    def __getitem__(self, name):
        try:
            return self._units[name]
        except (KeyError, TypeError):
            raise KeyError(f"unknown {self.concept} {name!r} (allowed: {self.allowed()})") \
                from None

    def __iter__(self):
        return iter(self._units)

    def __len__(self) -> int:
        return len(self._units)

    def names(self) -> tuple[str, ...]:
        """The registered names, in registration order."""
        return tuple(self._units)

    def summary(self, name: str) -> str:
        """The one-line summary ``name`` was registered with."""
        self[name]
        return self._summaries[name]

    def allowed(self) -> str:
        """The names as a message lists them: ``'T', 'D', 'A', 'E'``."""
        return ", ".join(repr(n) for n in self._units)

    def __repr__(self) -> str:
        return f"Registry({self.concept!r}: {self.allowed()})"
