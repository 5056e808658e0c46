"""The design problem at a parameter estimate: J(u), its gradient and the constraints."""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from oed.design.constraints import AutocorrelationBand, ConstraintSet, InputBox, OutputLimit, StepBound
from oed.experiment.information import Criterion, criterion as make_criterion
from oed.experiment.maps import MapsAt
from oed.experiment.signals import autocorr
from oed.design.nonlinear_limits import SCREEN_FACTOR, NonlinearOutputs, NonlinearState
from oed.design.qp.subproblem import StepQP, SubproblemSolver

__all__ = ["DesignProblem", "InfeasibleStartError", "build_problem", "live_outputs"]

log = logging.getLogger(__name__)


class InfeasibleStartError(ValueError):
    """The start input violates a constraint (names it and by how much)."""


@dataclass
class DesignProblem:
    """min_u J(u) = criterion(F(u)) subject to ``constraints``; F from ``maps_at``.

    The criterion is the *linear* Fisher information (the linearized Pade
    closed loop at the design theta), also when the output limits are
    enforced on the nonlinear subject: at these amplitudes the nonlinear FIM
    differs little from it, and the linear maps (F quadratic in u, its
    gradient exact and cheap) are what makes the successive QP fast.  Only the
    output limits need the nonlinear loop, because a few mrad decide whether
    the seat reaches its stops.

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
    nonlinear : NonlinearOutputs or None
        If given, the output limits are checked on the nonlinear closed loop
        (:mod:`.nonlinear_limits`) and the linear output rows only steer the QP;
        None: on the linear model (the rows are the constraints).
    limits, margins : dict name -> float
        The study's output limits and the margins taken off them (output
        units); ``constraints.outputs`` hold the effective ``limit - margin``.
    """

    maps_at: MapsAt
    criterion: Criterion
    constraints: ConstraintSet
    u0: np.ndarray
    source: str = "the study"
    reference: np.ndarray | None = None
    nonlinear: NonlinearOutputs | None = None
    limits: dict | None = None
    margins: dict | None = None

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

    def step_qp(self, A_fixed, m_var: int, solver: str) -> StepQP:
        """The QP of one successive-QP iteration for the linear model of J that
        :meth:`objective_and_gradient` returns (here its gradient (N,)).

        Parameters
        ----------
        A_fixed : (m_f, N) array  the rows constant over the run (the live output limits)
        m_var : int  rows that change at every iteration (the autocorrelation band)
        solver : str  a name in :data:`oed.design.qp.subproblem.QP_BACKENDS`
        """
        return SubproblemSolver(self.N, A_fixed, m_var, solver)

    # ------------------------------------------------------------------ feasibility
    def nonlinear_state(self, u) -> NonlinearState | None:
        """The nonlinear outputs at u (None without the nonlinear check)."""
        return None if self.nonlinear is None else self.nonlinear.evaluate(u)

    def violations(self, u, state: NonlinearState | None = None) -> dict:
        """Violation of every constraint at u (0 when satisfied).

        The input box and the true autocorrelation band always; the output
        limits on the nonlinear loop when ``nonlinear`` is set (``state``: its
        outputs at u if already simulated), else on the linear model.
        """
        v = self.constraints.violations(u)
        if self.nonlinear is not None:
            state = self.nonlinear.evaluate(u) if state is None else state
            v.update(self.nonlinear.violations(state))
        return v

    def max_violation(self, u, state: NonlinearState | None = None) -> float:
        return max(self.violations(u, state).values())

    def report(self, u) -> dict:
        """Per constraint: bound, largest |value|, violation, active rows (see
        :meth:`oed.design.constraints.ConstraintSet.report`); with the nonlinear check
        the output entries are the nonlinear ones, with ``linear_max_abs`` beside."""
        rep = self.constraints.report(u)
        if self.nonlinear is not None:
            state = self.nonlinear.evaluate(u)
            viol = self.nonlinear.violations(state)
            for name in self.nonlinear.limits:
                rep[name] = {**rep[name], "linear_max_abs": rep[name]["max_abs"],
                             "max_abs": state.peak[name], "violation": viol[name]}
        return rep

    def output_summary(self, u) -> dict:
        """Per limited output: limit, margin, effective limit, linear and nonlinear peaks.

        ``linear_peak``: max |y_k| of the linearized Pade loop at the samples;
        ``nonlinear_peak``: max |y| of the nonlinear exact-delay loop at the
        samples and, for outputs with stops, on the simulator's internal grid
        (``nonlinear_sample_peak``: the samples only).  The nonlinear entries
        are simulated also when the design did not check them.
        """
        nl = self.nonlinear or self.__dict__.get("_report_nl")
        if nl is None:              # built once per problem, for the report only
            limits = {c.name: c.limit for c in self.constraints.outputs}
            nl = NonlinearOutputs(self.maps_at.maps.model, self.maps_at.theta,
                                  self.maps_at.maps.T, limits)
            self.__dict__["_report_nl"] = nl
        state = nl.evaluate(u)
        out = {}
        for c in self.constraints.outputs:
            margin = (self.margins or {}).get(c.name, 0.0)
            out[c.name] = {
                "limit": (self.limits or {}).get(c.name, c.limit), "margin": margin,
                "effective_limit": c.limit,
                "linear_peak": float(np.max(np.abs(c.values(u)))),
                "nonlinear_peak": state.peak[c.name],
                "nonlinear_sample_peak": float(np.max(np.abs(state.y[c.name]))),
                "checked_on": "nonlinear" if self.nonlinear is not None else "linear"}
        return out

    def check_start(self) -> None:
        """Raise InfeasibleStartError naming the violated constraint and the amount."""
        viol = self.violations(self.u0)
        name = max(viol, key=viol.get)
        if viol[name] > 0.0:
            amount = viol[name]
            c = self.report(self.u0)[name]
            nl = self.nonlinear.limits if self.nonlinear is not None else {}
            field = {"input": "design.input_limit",
                     "autocorrelation": "design.autocorrelation.beta"}.get(
                         name, f"design.output_limits.{name}")
            raise InfeasibleStartError(
                f"{self.source}: field '{field}': the start input (the baseline PRBS) violates "
                f"the '{name}' constraint by {amount:.4g} (bound {c['bound']:g}, reached "
                f"{c['max_abs']:.4g}{' on the nonlinear subject' if name in nl else ''}); "
                f"the design needs a feasible start: relax {field}"
                f"{' (or design.output_margin)' if name in nl else ''} or lower baseline.amplitude")


def build_problem(maps_at: MapsAt, design, u0, criterion_name: str | None = None,
                  source: str = "the study", nonlinear: bool | None = None,
                  compile_check: bool = False) -> DesignProblem:
    """Assemble the constraints of a study's ``design`` block at ``maps_at``.

    Parameters
    ----------
    maps_at : MapsAt  maps at the design theta (derivatives needed for F)
    design : oed.app.config.DesignConfig
    u0 : (N,) start input, also the autocorrelation reference (the paper's PRBS)
    source : the study file (named by the infeasible-start message)
    nonlinear : check the output limits on the nonlinear closed loop at
        ``maps_at.theta`` (:mod:`.nonlinear_limits`); None: ``design.nonlinear_check``
    compile_check : run that check's simulations compiled (the same design, faster where
        a run simulates a hundred candidates or more, after about a second's compilation
        per theta; :class:`.nonlinear_limits.NonlinearOutputs`)

    Notes
    -----
    Each output limit enters as ``limit - design.output_margin[name]``.
    """
    u0 = np.asarray(u0, dtype=float)
    nonlinear = getattr(design, "nonlinear_check", False) if nonlinear is None else nonlinear
    margins = {k: float(getattr(design, "output_margin", {}).get(k, 0.0))
               for k in design.output_limits}
    outputs = []
    for name, limit in design.output_limits.items():
        lim = OutputLimit(name, maps_at.toeplitz(name), float(limit) - margins[name])
        if lim.can_never_bind(design.input_limit):
            log.debug("output limit %s cannot bind anywhere in the input box: screened out", name)
        outputs.append(lim)
    band = AutocorrelationBand(autocorr(u0, design.max_lag), design.beta, design.gamma)
    cons = ConstraintSet(InputBox(design.input_limit), outputs, band, StepBound(design.step_bound))
    crit = make_criterion(criterion_name or design.criterion)
    nl = None
    if nonlinear and outputs:
        nl = NonlinearOutputs(maps_at.maps.model, maps_at.theta, maps_at.maps.T,
                              {c.name: c.limit for c in outputs}, compile=compile_check)
        log.info("output limits checked on the nonlinear closed loop (%s; built in %.2f s)",
                 ", ".join(f"{c.name} <= {c.limit:g}" for c in outputs), nl.build_seconds)
    return DesignProblem(maps_at, crit, cons, u0, str(source), nonlinear=nl,
                         limits={k: float(v) for k, v in design.output_limits.items()},
                         margins=margins)


def live_outputs(problem: DesignProblem) -> list:
    """The output limits that can bind somewhere in the input box (the others are dropped).

    Exact for the linear model; with the nonlinear check an output is
    dropped only if ``SCREEN_FACTOR`` times its linear worst case stays inside
    its limit.
    """
    cons = problem.constraints
    factor = SCREEN_FACTOR if problem.nonlinear is not None else 1.0
    return [c for c in cons.outputs if not c.can_never_bind(factor * cons.box.limit)]
