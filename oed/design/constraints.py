"""Design constraints as data (the paper's Sec. 3.2 and Eqs. 7-9).

Each constraint is a small unit that reports its values and its violation
for any input ``u`` (N,), and, for the successive QP, contributes rows
``lo <= A d <= hi`` or simple bounds on the step ``d = v - u``:

* :class:`InputBox`           ``|u_k| <= L``                         (Sec. 3.2.1)
* :class:`OutputLimit`        ``|y_k| <= y_max`` for a1, a2, delta, u_h,
                              linear in u through the Toeplitz part of G (3.2.2-3)
* :class:`AutocorrelationBand` ``|rho_j(u) - rho_j(u_prbs)| <= beta``, quadratic
                              (Eq. 7), with its conservative linearization
                              with margin gamma (Eq. 8)
* :class:`StepBound`          ``|v - u|_inf <= s`` per iteration      (Eq. 9)
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from oed.experiment.signals import autocorr, autocorr_jacobian

__all__ = ["InputBox", "OutputLimit", "AutocorrelationBand", "StepBound", "ConstraintSet",
           "ACTIVE_RTOL"]

#: A row counts as active when its slack is below this fraction of its bound.
ACTIVE_RTOL = 1e-4


@dataclass
class InputBox:
    """|u_k| <= limit (Nm)."""

    limit: float
    name: str = "input"

    def values(self, u):
        return np.abs(u)

    def violation(self, u) -> float:
        return max(0.0, float(np.max(np.abs(u))) - self.limit)

    def active(self, u) -> int:
        return int(np.sum(self.limit - np.abs(u) <= ACTIVE_RTOL * self.limit))

    def step_bounds(self, u, margin: float = 0.0):
        """Bounds on d so that |u + d| <= limit (1 - margin)."""
        L = self.limit * (1.0 - margin)
        return -L - u, L - u


@dataclass
class StepBound:
    """|d|_inf <= s (Nm): keeps the linearization of Eq. 8 valid (Eq. 9)."""

    size: float
    name: str = "step"

    def violation(self, d) -> float:
        return max(0.0, float(np.max(np.abs(d))) - self.size)


@dataclass
class OutputLimit:
    """|y_k| <= limit for one output signal, y = G u + c (G: (N, N) lower Toeplitz).

    ``c`` is the free response to x0 (zero for a subject at rest).
    """

    name: str
    G: np.ndarray
    limit: float
    c: np.ndarray | None = None
    _norm1: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        self._norm1 = np.abs(self.G).sum(axis=1)
        if self.c is None:
            self.c = np.zeros(self.G.shape[0])

    def values(self, u):
        return self.G @ u + self.c

    def violation(self, u) -> float:
        return max(0.0, float(np.max(np.abs(self.values(u)))) - self.limit)

    def active(self, u) -> int:
        return int(np.sum(self.limit - np.abs(self.values(u)) <= ACTIVE_RTOL * self.limit))

    def can_never_bind(self, input_limit: float) -> bool:
        """True if no input in the box |u| <= input_limit can reach the limit (exact)."""
        return bool(np.all(np.abs(self.c) + input_limit * self._norm1 <= self.limit))

    def all_rows(self, u, radius: float, margin: float = 0.0, shift=None, tighten: float = 0.0):
        """Every row as (G, lo, hi) on the step d; rows that cannot bind get infinite bounds.

        Screening is exact: a row with ``|y_i(u)| + radius ||G_i||_1 <= limit``
        cannot be violated by any step with ``|d|_inf <= radius``.  Keeping the
        row set fixed lets the QP solver hot-start from the previous working set.

        Parameters
        ----------
        u : (N,) current iterate
        radius : step bound (input unit)
        margin : relative tightening of the limit (solver round-off)
        shift : (N,) or None
            Added to the linear outputs at ``u`` (the nonlinear-minus-linear
            difference of :mod:`oed.design.nonlinear_limits`): the rows then model
            ``y(u + d) ~ G (u + d) + c + shift``.
        tighten : float >= 0
            Subtracted from the limit (output unit).  A row that the tightened
            limit would put beyond ``|y_i(u) + shift_i|`` keeps that value as its
            bound (it must not move outwards), so that d = 0 stays feasible -- also
            where the shifted model puts y beyond the limit itself (a shift taken
            from a rejected candidate can; the iterate itself was checked exactly).
        """
        y = self.values(u)
        if shift is not None:
            y = y + shift
        L = self.limit * (1.0 - margin)
        if tighten > 0.0:
            L = np.maximum(L - tighten, np.abs(y))
        keep = np.abs(y) + radius * self._norm1 > L
        return self.G, np.where(keep, -L - y, -np.inf), np.where(keep, L - y, np.inf)


@dataclass
class AutocorrelationBand:
    """|rho_j(u) - rho_ref_j| <= beta for lags j = 1..max_lag (Eq. 7)."""

    rho_ref: np.ndarray
    beta: float
    gamma: float
    name: str = "autocorrelation"

    @property
    def max_lag(self) -> int:
        return self.rho_ref.size

    def deviation(self, u):
        return autocorr(u, self.max_lag) - self.rho_ref

    def violation(self, u) -> float:
        return max(0.0, float(np.max(np.abs(self.deviation(u)))) - self.beta)

    def active(self, u) -> int:
        return int(np.sum(self.beta - np.abs(self.deviation(u)) <= ACTIVE_RTOL * self.beta))

    def linearization(self, u):
        """Eq. 8 about u: rows (A, lo, hi) on d with the band shrunk by gamma.

        ``|rho(u) + J d - rho_ref| <= b_j`` with ``b_j = max(beta - gamma,
        |rho_j(u) - rho_ref_j|)``: the margin gamma absorbs the linearization
        error; a lag already closer than gamma to the true band (possible after
        an accepted step) is only required not to move outwards, so that d = 0
        stays feasible.  The true band is checked on every candidate step.
        """
        dev = self.deviation(u)
        b = np.maximum(self.beta - self.gamma, np.abs(dev))
        return autocorr_jacobian(u, self.max_lag), -b - dev, b - dev


@dataclass
class ConstraintSet:
    """All constraints of a design problem."""

    box: InputBox
    outputs: list
    autocorr: AutocorrelationBand | None
    step: StepBound

    def all(self):
        items = [self.box, *self.outputs]
        return items + ([self.autocorr] if self.autocorr is not None else [])

    def violations(self, u) -> dict:
        """Violation of every constraint at u (0 when satisfied), true autocorrelation included."""
        return {c.name: c.violation(u) for c in self.all()}

    def max_violation(self, u) -> float:
        return max(self.violations(u).values())

    def active_counts(self, u) -> dict:
        return {c.name: c.active(u) for c in self.all()}

    def first_violated(self, u, tol: float = 0.0):
        """(name, amount) of the worst violated constraint, or None."""
        v = self.violations(u)
        name = max(v, key=v.get)
        return (name, v[name]) if v[name] > tol else None

    def report(self, u) -> dict:
        """Per constraint: bound, largest |value|, violation, active rows."""
        out = {}
        for c in self.all():
            if isinstance(c, AutocorrelationBand):
                worst, bound = float(np.max(np.abs(c.deviation(u)))), c.beta
            elif isinstance(c, OutputLimit):
                worst, bound = float(np.max(np.abs(c.values(u)))), c.limit
            else:
                worst, bound = float(np.max(np.abs(u))), c.limit
            out[c.name] = {"bound": bound, "max_abs": worst, "violation": c.violation(u),
                           "active": c.active(u)}
        return out
