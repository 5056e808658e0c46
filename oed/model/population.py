"""A model's population of subjects (the ``population:`` section of a model file).

Labs do not meet a random vector of eleven independent parameters; they meet
people of some stature, whose segments follow regression tables and whose
feedback gains scale with the gravitational stiffness they must overcome.  A
model file says so as data:

.. code-block:: yaml

    population:
      quantities:                     # drawn: log-normal (median, cv), correlated in logs
        H: {median: 1.75, cv: 0.05, unit: m, description: stature}
        P: {median: 1.0, cv: 0.2, description: position-gain factor}
        D: {median: 1.0, cv: 0.2, description: rate-gain factor}
      correlation: {P: {D: 0.5}}      # of the logs; pairs not named are independent
      parameters:                     # every estimable parameter, in dependency order
        l2: {value: 0.171*H, cv: 0.05}          # a regression, absolute
        K2: {scale: P*M2*g*l2, cv: 0.1}         # nominal * scale / scale(median subject)
      stability_margin: 0.3           # 1/s: the slowest closed-loop pole at most -0.3

A parameter is ``value(q) * exp(s z)`` (``value``: an expression of the
quantities, the fixed parameters and the parameters listed before it) or
``nominal * scale(q) / scale(q_median) * exp(s z)`` (``scale``: the same,
centred on the model's nominal), with ``s = sqrt(ln(1 + cv^2))`` and ``z`` a
standard normal of its own (the residual of the regression).  The *median
subject* -- every quantity at its median, every residual 0 -- has the
``scale`` parameters at their nominal values.

:class:`Population` holds the validated section and the CasADi function
``theta(ln q, z)`` of every estimable parameter; :mod:`oed.population.draws`
draws subjects from it and :mod:`oed.population.lab` conditions it on what a
lab measured.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from oed.model.expressions import ExpressionError, parse
from oed.reader import OPTIONAL, Field, Reader, Section

__all__ = ["Quantity", "PopulationParameter", "Population", "POPULATION", "read_population",
           "MAX_POPULATION_CV"]

#: Largest coefficient of variation of a quantity or a residual (200 %).
MAX_POPULATION_CV = 2.0


@dataclass(frozen=True)
class Quantity:
    """One drawn quantity: log-normal with ``median`` (> 0) and coefficient of variation ``cv``."""

    name: str
    median: float
    cv: float
    unit: str = ""
    description: str = ""

    @property
    def log_std(self) -> float:
        return float(np.sqrt(np.log1p(self.cv ** 2)))


@dataclass(frozen=True)
class PopulationParameter:
    """One estimable parameter of the population: ``kind`` 'value' or 'scale', its
    ``expression`` and its residual ``cv``."""

    name: str
    kind: str
    expression: str
    cv: float

    @property
    def log_std(self) -> float:
        return float(np.sqrt(np.log1p(self.cv ** 2)))


@dataclass(frozen=True, eq=False)
class Population:
    """A validated ``population:`` section.

    Attributes
    ----------
    quantities : tuple of Quantity
    correlation : ndarray (q, q)
        Correlation of the quantities' logs (symmetric positive definite, unit diagonal).
    parameters : tuple of PopulationParameter
        Every estimable parameter of the model, in the file's (dependency) order.
    names : tuple of str
        The model's estimable parameters, in the model's order (theta's order of
        :meth:`theta_function`).
    stability_margin : float
        A drawn subject's slowest closed-loop pole must have real part <= -margin (1/s).
    median_theta : ndarray (P,)
        The median subject, in ``names`` order.
    source : str
        The model file.
    """

    quantities: tuple
    correlation: np.ndarray
    parameters: tuple
    names: tuple
    stability_margin: float
    median_theta: np.ndarray
    source: str = ""
    description: str = ""
    _fn: ca.Function = field(default=None, repr=False, compare=False)

    @property
    def quantity_names(self) -> list[str]:
        return [q.name for q in self.quantities]

    @property
    def log_median(self) -> np.ndarray:
        return np.log([q.median for q in self.quantities])

    @property
    def log_std(self) -> np.ndarray:
        """The quantities' log-standard deviations, (q,)."""
        return np.array([q.log_std for q in self.quantities])

    @property
    def residual_std(self) -> np.ndarray:
        """The parameters' residual log-standard deviations, in ``names`` order, (P,)."""
        by = {p.name: p.log_std for p in self.parameters}
        return np.array([by[n] for n in self.names])

    @property
    def correlation_factor(self) -> np.ndarray:
        """Lower Cholesky factor of :attr:`correlation`, (q, q)."""
        return np.linalg.cholesky(self.correlation)

    def theta_function(self) -> ca.Function:
        """``theta(ln q (q,), z (P,)) -> theta (P,)``: every estimable parameter of a
        subject with quantities ``q`` and standardized residuals ``z`` (``names`` order)."""
        return self._fn

    def log_quantities(self, zq) -> np.ndarray:
        """``ln q`` of standard normals ``zq`` (n, q): ``ln median + s * (L zq)``, (n, q)."""
        zq = np.atleast_2d(np.asarray(zq, dtype=float))
        return self.log_median + (zq @ self.correlation_factor.T) * self.log_std

    def theta(self, log_q, z) -> np.ndarray:
        """The parameters of subjects ``(ln q (n, q), z (n, P))``, (n, P)."""
        log_q, z = np.atleast_2d(log_q), np.atleast_2d(z)
        out = self._fn.map(log_q.shape[0])(log_q.T, z.T)
        return np.array(out).T


# ----------------------------------------------------------------------- the field table
def _cv_field(what: str) -> Field:
    return Field("cv", "number", f"coefficient of variation of the {what}",
                 doc="std / median of the log-normal", default=0.0, lo=0.0,
                 hi=MAX_POPULATION_CV)


POPULATION = Section("population", "the model's population of subjects", (
    Field("description", "string", "description", default=""),
    Field("quantities", "map", "drawn quantities", doc="{name: {median, cv, unit}}: "
          "log-normal, e.g. stature; correlated by 'correlation'", default={},
          of=Section("quantity", "a drawn quantity", (
              Field("median", "number", "median (> 0)", lo=0.0, lo_open=True),
              _cv_field("quantity"),
              Field("unit", "string", "its unit", default=""),
              Field("description", "string", "description", default=""),
          ))),
    Field("correlation", "map", "correlation of the quantities' logs",
          doc="{A: {B: r}}, -1 < r < 1; pairs not named are uncorrelated", default={},
          of=Field("row", "map", "correlations of one quantity",
                   of=Field("r", "number", "a correlation", lo=-1.0, hi=1.0, lo_open=True,
                            hi_open=True))),
    Field("parameters", "map", "every estimable parameter",
          doc="{name: {value | scale, cv}}: value = an expression of the quantities, the "
          "fixed parameters and the parameters listed before; scale = the same, the "
          "parameter being nominal * scale / scale(median subject); times a log-normal "
          "residual of coefficient of variation cv",
          of=Field("parameter", "any_of", "a parameter of the population", variants=(
              Section("value", "an absolute expression (a regression)", (
                  Field("value", "expression", "the parameter's median given the quantities"),
                  _cv_field("residual"),
              )),
              Section("scale", "a scaling of the nominal value", (
                  Field("scale", "expression", "what the parameter scales with"),
                  _cv_field("residual"),
              ))))),
    Field("stability_margin", "number", "stability margin of a drawn subject",
          unit="1/s", doc="the slowest closed-loop pole's real part must be <= -margin; a "
          "draw that is not is redrawn", default=0.0, lo=0.0),
), default=OPTIONAL)


# ----------------------------------------------------------------------- reading
def read_population(r: Reader, names, nominal, fixed: dict, taken: dict) -> Population:
    """Read and validate the ``population`` section ``r`` of a model file.

    Parameters
    ----------
    r : Reader of the section
    names, nominal : the model's estimable parameters and their nominal values
    fixed : {name: value} of the fixed parameters
    taken : the model's names (a quantity may not reuse one)

    Raises
    ------
    oed.reader.ConfigError
        Naming the file and the dotted field: a bad median or cv, an unknown name, a
        correlation that is not positive definite, a parameter missing or listed twice,
        an expression that does not parse, a median subject of the wrong sign.
    """
    description = r.string("description")
    quantities = _quantities(r, taken)
    corr = _correlation(r, [q.name for q in quantities])
    margin = r.number("stability_margin")
    params, fn, median = _parameters(r, quantities, list(names), np.asarray(nominal, float),
                                     fixed)
    r.done()
    return Population(tuple(quantities), corr, tuple(params), tuple(names), margin, median,
                      r.file, description, fn)


def _quantities(r: Reader, taken: dict) -> list:
    out = []
    for qname, e in r.items("quantities"):
        if qname in taken:
            r.sub("quantities").fail(f"name {qname!r} is already defined as {taken[qname]}",
                                     qname)
        out.append(Quantity(qname, e.number("median"), e.number("cv"), e.string("unit"),
                            e.string("description")))
        e.done()
    return out


def _correlation(r: Reader, qnames: list) -> np.ndarray:
    """The correlation matrix of the quantities' logs from ``{A: {B: r}}``."""
    C = np.eye(len(qnames))
    cr = r.sub("correlation")
    for a, row in [(k, cr.sub(k)) for k in cr.data]:
        if a not in qnames:
            cr.fail(f"unknown quantity {a!r}; quantities: {qnames}", a)
        for b in row.data:
            if b not in qnames:
                row.fail(f"unknown quantity {b!r}; quantities: {qnames}", b)
            if b == a:
                row.fail("a quantity's correlation with itself is 1 (give other pairs)", b)
            i, j = qnames.index(a), qnames.index(b)
            v = row.number(b)
            if C[i, j] != 0.0:
                row.fail(f"the pair {a}, {b} is given twice", b)
            C[i, j] = C[j, i] = v
        row.done()
    if len(qnames):
        ev = np.linalg.eigvalsh(C)
        if ev.min() <= 1e-9:
            r.fail(f"the correlation matrix is not positive definite (smallest eigenvalue "
                   f"{ev.min():.3g}): these correlations cannot hold together; lower them",
                   "correlation")
    return C


def _parameters(r: Reader, quantities: list, names: list, nominal: np.ndarray,
                fixed: dict) -> tuple:
    """The parameters (in file order), ``theta(ln q, z)`` and the median subject."""
    pr = r.sub("parameters")
    items = r.items("parameters")
    listed = [k for k, _ in items]
    missing = [n for n in names if n not in listed]
    if missing:
        r.fail(f"estimable parameter {missing[0]!r} is not given; the population gives "
               f"every estimable parameter: {names}", "parameters")
    logq = ca.SX.sym("lnq", len(quantities))
    z = ca.SX.sym("z", len(names))
    q_med = {q.name: q.median for q in quantities}
    syms = {q.name: ca.exp(logq[i]) for i, q in enumerate(quantities)}
    syms.update({k: float(v) for k, v in fixed.items()})
    med = {**q_med, **{k: float(v) for k, v in fixed.items()}}
    expr, median, params = {}, {}, []
    for pname, e in items:
        if pname not in names:
            pr.fail(f"{pname!r} is not an estimable parameter of the model; estimable: "
                    f"{names}", pname)
        kind = "value" if e.has("value") else "scale"
        e = e.variant(kind)
        text = e.raw(kind)
        cv = e.number("cv")
        e.done()
        f = _parse(e, kind, text, syms)
        med_f = float(ca.evalf(_parse(e, kind, text, {k: ca.SX(v) for k, v in med.items()})))
        i = names.index(pname)
        s = float(np.sqrt(np.log1p(cv ** 2)))
        if kind == "value":
            if not (np.isfinite(med_f) and med_f != 0 and np.sign(med_f) == np.sign(nominal[i])):
                e.fail(f"the median subject's value is {med_f:g}; it must have the sign of "
                       f"the nominal ({nominal[i]:g})", kind)
            expr[pname] = f * ca.exp(s * z[i])
            median[pname] = med_f
        else:
            if not (np.isfinite(med_f) and med_f > 0):
                e.fail(f"the scale of the median subject is {med_f:g}; it must be > 0", kind)
            expr[pname] = nominal[i] * f / med_f * ca.exp(s * z[i])
            median[pname] = float(nominal[i])
        syms[pname] = expr[pname]
        med[pname] = median[pname]
        params.append(PopulationParameter(pname, kind, str(text), cv))
    fn = ca.Function("population_theta", [logq, z], [ca.vertcat(*[expr[n] for n in names])],
                     ["lnq", "z"], ["theta"])
    return params, fn, np.array([median[n] for n in names])


def _parse(e: Reader, key: str, text, syms: dict):
    try:
        return parse(text, syms).value
    except ExpressionError as exc:
        e.fail(str(exc), key)
