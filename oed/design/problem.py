"""The design problem at a parameter estimate: J(u), its gradient and the constraints."""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from ..constraints import AutocorrelationBand, ConstraintSet, InputBox, OutputLimit, StepBound
from ..information import Criterion, criterion as make_criterion
from ..maps import MapsAt
from ..signals import autocorr

__all__ = ["DesignProblem", "InfeasibleStartError", "build_problem"]

log = logging.getLogger(__name__)


class InfeasibleStartError(ValueError):
    """The start input violates a constraint (names it and by how much)."""


@dataclass
class DesignProblem:
    """min_u J(u) = criterion(F(u)) subject to ``constraints``; F from ``maps_at``.

    Attributes
    ----------
    maps_at : MapsAt   the experiment maps at the design's theta
    criterion : Criterion
    constraints : ConstraintSet
    u0 : (N,) start input (Nm)
    source : the study file, named by the infeasible-start message
    reference : (N,) the input the design is compared with (the baseline PRBS,
        also the autocorrelation reference); None: ``u0``.  A multistart run
        starts elsewhere but keeps the PRBS as reference.
    """

    maps_at: MapsAt
    criterion: Criterion
    constraints: ConstraintSet
    u0: np.ndarray
    source: str = "the study"
    reference: np.ndarray | None = None

    @property
    def u_ref(self) -> np.ndarray:
        return self.u0 if self.reference is None else self.reference

    def reference_values(self):
        """(J, trace F) of the reference input: the denominators of the reported ratios."""
        F = self.fim(self.u_ref)
        return self.criterion.value(F), float(np.trace(F))

    def with_start(self, u0) -> "DesignProblem":
        """The same problem (constraints, reference) from another start input."""
        return replace(self, u0=np.asarray(u0, dtype=float), reference=self.u_ref)

    @property
    def N(self) -> int:
        return self.u0.size

    def fim(self, u):
        return self.maps_at.fim(u)

    def objective(self, u) -> float:
        return self.criterion.value(self.fim(u))

    def objective_and_gradient(self, u):
        """(J(u), dJ/du (N,), F(u))."""
        F = self.fim(u)
        g = self.maps_at.fim_gradient(u, self.criterion.gradient(F))
        return self.criterion.value(F), g, F

    def check_start(self) -> None:
        """Raise InfeasibleStartError naming the violated constraint and the amount."""
        bad = self.constraints.first_violated(self.u0)
        if bad is not None:
            name, amount = bad
            c = self.constraints.report(self.u0)[name]
            field = {"input": "design.input_limit",
                     "autocorrelation": "design.autocorrelation.beta"}.get(
                         name, f"design.output_limits.{name}")
            raise InfeasibleStartError(
                f"{self.source}: field '{field}': the start input (the baseline PRBS) violates "
                f"the '{name}' constraint by {amount:.4g} (bound {c['bound']:g}, reached "
                f"{c['max_abs']:.4g}); the design needs a feasible start: relax {field} or "
                "lower baseline.amplitude")


def build_problem(maps_at: MapsAt, design, u0, criterion_name: str | None = None,
                  source: str = "the study") -> DesignProblem:
    """Assemble the constraints of a study's ``design`` block at ``maps_at``.

    Parameters
    ----------
    maps_at : MapsAt  maps at the design theta (derivatives needed for F)
    design : oed.config.DesignConfig
    u0 : (N,) start input, also the autocorrelation reference (the paper's PRBS)
    source : the study file (named by the infeasible-start message)
    """
    u0 = np.asarray(u0, dtype=float)
    outputs = []
    for name, limit in design.output_limits.items():
        lim = OutputLimit(name, maps_at.toeplitz(name), float(limit))
        if lim.can_never_bind(design.input_limit):
            log.debug("output limit %s cannot bind anywhere in the input box: screened out", name)
        outputs.append(lim)
    band = AutocorrelationBand(autocorr(u0, design.max_lag), design.beta, design.gamma)
    cons = ConstraintSet(InputBox(design.input_limit), outputs, band, StepBound(design.step_bound))
    crit = make_criterion(criterion_name or design.criterion)
    return DesignProblem(maps_at, crit, cons, u0, str(source))
