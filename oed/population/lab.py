"""What a lab knows of its subject before the experiment, as a Gaussian prior.

A lab measures its subject's stature (a quantity of the model's population,
:mod:`oed.model.population`) and reads the segment lengths and inertias off the
population's regressions; it may also hold literature values with their
uncertainty.  :func:`lab_prior` turns both into one
:class:`~oed.population.gaussian.GaussianPrior` on ``ln|theta|``:

* **measured quantities**: ``ln q_m ~ N(ln value, (std / value)^2)``; the other
  quantities follow their population distribution conditioned on the measured
  ones (Gaussian conditioning of the correlated logs);
* the parameters the measurement determines -- by default those whose population
  expression depends on no unmeasured quantity -- get the first-order
  distribution of ``ln|theta(ln q, z)|`` about ``(ln q_m, 0)``: mean
  ``ln|theta|`` of the measured subject with zero residuals (the regression's
  prediction), covariance ``J Sigma J^T`` with ``J`` the exact (CasADi) Jacobian
  in ``(ln q, z)`` and ``Sigma`` the quantities' conditional covariance beside
  the unit residuals: the regression's residual scatter, the propagated
  measurement error and their correlations through shared quantities;
* **direct values** ``{name: (value, cv)}``: independent log-normals.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import casadi as ca
import numpy as np

from oed.population.gaussian import GaussianPrior

__all__ = ["lab_prior", "determined_parameters", "LabPriorSpec"]

log = logging.getLogger(__name__)


def determined_parameters(population, measured) -> list[str]:
    """The population's parameters whose expressions use a quantity of ``measured`` and no
    other quantity (directly or through earlier parameters), in the population's ``names``
    order: the ones a measurement of those quantities determines up to their residuals."""
    fn = population.theta_function()
    lnq, z = ca.SX.sym("lnq", len(population.quantities)), ca.SX.sym("z", len(population.names))
    theta = fn(lnq, z)
    free = [i for i, q in enumerate(population.quantity_names) if q not in measured]
    given = [i for i, q in enumerate(population.quantity_names) if q in measured]
    out = []
    for j, n in enumerate(population.names):
        uses = [i for i in range(lnq.numel()) if ca.depends_on(theta[j], lnq[i])]
        if any(i in given for i in uses) and not any(i in free for i in uses):
            out.append(n)
    return out


def _conditional(population, measured: dict) -> tuple[np.ndarray, np.ndarray]:
    """Mean (q,) and covariance (q, q) of ``ln q`` given the measurements
    ``{name: (value, std)}``."""
    names = population.quantity_names
    s = population.log_std
    S = population.correlation * np.outer(s, s)
    mu = population.log_median.copy()
    m = [names.index(k) for k in measured]
    f = [i for i in range(len(names)) if i not in m]
    y = np.array([np.log(measured[names[i]][0]) for i in m])
    R = np.diag([(measured[names[i]][1] / measured[names[i]][0]) ** 2 for i in m])
    mean, cov = mu.copy(), np.zeros_like(S)
    if m:
        mean[m] = y
        cov[np.ix_(m, m)] = R
    if f and m:
        # the unmeasured quantities given the measured ones (exact values), then the
        # measurement's error propagated through the regression of f on m
        G = S[np.ix_(f, m)] @ np.linalg.inv(S[np.ix_(m, m)])
        mean[f] = mu[f] + G @ (y - mu[m])
        cov[np.ix_(f, f)] = S[np.ix_(f, f)] - G @ S[np.ix_(m, f)] + G @ R @ G.T
        cov[np.ix_(f, m)] = G @ R
        cov[np.ix_(m, f)] = (G @ R).T
    elif f:
        cov[np.ix_(f, f)] = S[np.ix_(f, f)]
    return mean, cov


def _measured_block(population, names, measured: dict, parameters) -> tuple:
    """(parameters, mean (k,), covariance (k, k)) of the measurements' prior."""
    if population is None:
        raise ValueError("measured quantities need the model's population section")
    unknown = [k for k in measured if k not in population.quantity_names]
    if unknown:
        raise ValueError(f"unknown quantity {unknown[0]!r}; the population's quantities: "
                         f"{population.quantity_names}")
    chosen = [n for n in determined_parameters(population, measured) if n in names] \
        if parameters is None else list(parameters)
    bad = [n for n in chosen if n not in names]
    if bad:
        raise ValueError(f"parameter {bad[0]!r} is not estimated; estimated: {names}")
    if not chosen:
        log.warning("the measured quantities %s determine none of the estimated parameters "
                    "%s: they add no prior", list(measured), names)
        return None
    mean_q, cov_q = _conditional(population, measured)
    P = len(population.names)
    lnq, z = ca.SX.sym("lnq", mean_q.size), ca.SX.sym("z", P)
    rows = [list(population.names).index(n) for n in chosen]
    phi = ca.log(ca.fabs(population.theta_function()(lnq, z)[rows]))
    fn = ca.Function("prior_jacobian", [lnq, z], [phi, ca.jacobian(phi, ca.vertcat(lnq, z))])
    m0, J = (np.array(v, dtype=float) for v in fn(mean_q, np.zeros(P)))
    Sigma = np.zeros((J.shape[1], J.shape[1]))
    Sigma[: mean_q.size, : mean_q.size] = cov_q
    Sigma[mean_q.size:, mean_q.size:] = np.eye(P)
    return chosen, m0.reshape(-1), J @ Sigma @ J.T


def lab_prior(population, names, measured: dict | None = None, parameters=None,
              values: dict | None = None, source: str = "") -> GaussianPrior:
    """The Gaussian prior on ``ln|theta|`` of what the lab measured and knows.

    Parameters
    ----------
    population : oed.model.population.Population or None
        The model's population (None: only ``values`` may be given).
    names : sequence of str
        The study's estimated parameters, in theta's order (p).
    measured : dict, optional
        ``{quantity: (value, std)}``: measured quantities of the population (value > 0,
        std > 0, in the quantity's unit).
    parameters : sequence of str, optional
        The parameters that get the measurement's prior (default:
        :func:`determined_parameters` among ``names``).
    values : dict, optional
        ``{parameter: (value, cv)}``: direct priors (independent log-normals).
    source : str
        For reports.

    Returns
    -------
    GaussianPrior, or None
        None when the measurements determine none of ``names`` and no value is given
        (logged as a warning: such a study's prior adds nothing).

    Raises
    ------
    ValueError
        An unknown quantity or parameter, a parameter given twice, or no parameter at all.

    Examples
    --------
    >>> from oed.model.file import load_model
    >>> pop = load_model("models/seated_balance.yaml").population
    >>> pr = lab_prior(pop, pop.names, measured={"H": (1.75, 0.01)})
    >>> pr.names
    ('J1', 'J2', 'l1', 'l12', 'l2')
    >>> [round(float(v), 3) for v in pr.median]
    [2.5, 2.0, 0.1, 0.25, 0.3]
    """
    names = list(names)
    measured, values = dict(measured or {}), dict(values or {})
    blocks_names, means, covs = [], [], []
    block = _measured_block(population, names, measured, parameters) if measured else None
    if block is not None:
        blocks_names += block[0]
        means.append(block[1])
        covs.append(block[2])
    for n, (v, cv) in values.items():
        if n not in names:
            raise ValueError(f"parameter {n!r} is not estimated; estimated: {names}")
        if n in blocks_names:
            raise ValueError(f"parameter {n!r} has a prior from the measurements and a value")
        blocks_names.append(n)
        means.append(np.array([np.log(abs(float(v)))]))
        covs.append(np.array([[np.log1p(float(cv) ** 2)]]))
    if not blocks_names:
        if not (measured or values):
            raise ValueError("the prior speaks of no estimated parameter: give measured "
                             "quantities or values")
        return None
    k = len(blocks_names)
    mean = np.concatenate(means)
    cov = np.zeros((k, k))
    i = 0
    for c in covs:
        cov[i:i + c.shape[0], i:i + c.shape[0]] = c
        i += c.shape[0]
    order = sorted(range(k), key=lambda j: names.index(blocks_names[j]))
    return GaussianPrior(tuple(blocks_names[j] for j in order),
                         tuple(names.index(blocks_names[j]) for j in order), len(names),
                         mean[order], cov[np.ix_(order, order)], source)


@dataclass(frozen=True)
class LabPriorSpec:
    """A study's ``lab_prior`` as written: what the lab measures and knows, to be turned
    into a :class:`GaussianPrior` for one subject (:meth:`prior`).

    Attributes
    ----------
    measured : tuple of (name, value or None, std)
        Measured quantities of the model's population; value None: the subject's own.
    parameters : tuple of str or None
        The parameters the measurements inform (None: those they determine).
    values : tuple of (name, value, cv)
        Direct priors.
    """

    measured: tuple = ()
    parameters: tuple | None = None
    values: tuple = ()

    def prior(self, model_cfg, quantities: dict | None = None, own: bool = False
              ) -> GaussianPrior | None:
        """The Gaussian prior for a subject whose drawn quantities are ``quantities``
        ({name: value}): a measured value left out (or every one, with ``own`` -- a lab
        measuring each subject of a population) is the subject's own.

        Raises
        ------
        ValueError
            A measured value that is neither given nor among ``quantities``, or what
            :func:`lab_prior` refuses.
        """
        quantities = dict(quantities or {})
        measured = {}
        for name, value, std in self.measured:
            if (own or value is None) and name in quantities:
                value = float(quantities[name])
            if value is None:
                raise ValueError(f"the measured {name!r} has no value (and the subject none "
                                 "of its own)")
            measured[name] = (float(value), float(std))
        values = {n: (v, c) for n, v, c in self.values}
        src = "; ".join([*(f"measured {q} {v:.4g} +- {sd:.2g}" for q, (v, sd) in
                           measured.items()),
                         *(f"{n} {v:.4g} (CV {c:g})" for n, (v, c) in values.items())])
        return lab_prior(model_cfg.population, model_cfg.names, measured, self.parameters,
                         values, source=src)
