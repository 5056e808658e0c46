"""Fisher information criteria and the Cramer-Rao covariance.

A criterion is a small unit with ``value(F)`` (to be *minimized*, so that
every criterion reads like the paper's ``J = -trace F``) and ``gradient(F)``
(``dJ/dF``, (p, p)); the design chains it with
:meth:`oed.experiment.maps.MapsAt.fim_gradient` to get ``dJ/du``.  New criteria register
in :data:`CRITERIA`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oed.registry import Registry

__all__ = ["Criterion", "TOptimal", "DOptimal", "AOptimal", "EOptimal", "CRITERIA", "criterion",
           "cramer_rao"]


class Criterion:
    """Base class: ``value(F)`` to minimize and its gradient ``dJ/dF``."""

    name: str = ""
    description: str = ""

    def value(self, F: np.ndarray) -> float:
        raise NotImplementedError

    def gradient(self, F: np.ndarray) -> np.ndarray:
        raise NotImplementedError


def _check_pd(F, name):
    w = np.linalg.eigvalsh(0.5 * (F + F.T))
    if w[0] <= 0:
        raise np.linalg.LinAlgError(
            f"{name}-criterion needs a positive definite F; smallest eigenvalue {w[0]:.3g}")


class TOptimal(Criterion):
    """J = -trace F (the paper's Eq. 4): concave quadratic in u."""

    name, description = "T", "-trace F"

    def value(self, F):
        return -float(np.trace(F))

    def gradient(self, F):
        return -np.eye(F.shape[0])


class DOptimal(Criterion):
    """J = -log det F."""

    name, description = "D", "-log det F"

    def value(self, F):
        _check_pd(F, "D")
        return -float(np.linalg.slogdet(F)[1])

    def gradient(self, F):
        _check_pd(F, "D")
        return -np.linalg.inv(F)


class AOptimal(Criterion):
    """J = trace F^-1 (sum of the Cramer-Rao variances, in the FIM's scaling)."""

    name, description = "A", "trace F^-1"

    def value(self, F):
        _check_pd(F, "A")
        return float(np.trace(np.linalg.inv(F)))

    def gradient(self, F):
        _check_pd(F, "A")
        Fi = np.linalg.inv(F)
        return -Fi @ Fi


class EOptimal(Criterion):
    """J = -lambda_min(F) (gradient -v v^T for a simple smallest eigenvalue)."""

    name, description = "E", "-lambda_min F"

    def value(self, F):
        return -float(np.linalg.eigvalsh(0.5 * (F + F.T))[0])

    def gradient(self, F):
        w, V = np.linalg.eigh(0.5 * (F + F.T))
        v = V[:, :1]
        return -(v @ v.T)


#: The design criteria a study may name in ``information.criterion``: name -> Criterion class
CRITERIA = Registry("criterion")
for _c in (TOptimal, DOptimal, AOptimal, EOptimal):
    CRITERIA.register(_c.name, f"{_c.__name__}: minimize {_c.description}", _c)
del _c


def criterion(name: str) -> Criterion:
    """Instantiate a criterion by name (T, D, A, E)."""
    try:
        return CRITERIA[str(name)]()
    except KeyError:
        raise ValueError(f"unknown criterion {name!r}; allowed: {sorted(CRITERIA)}") from None


@dataclass
class CramerRao:
    """Cramer-Rao bound of the raw parameters.

    Attributes
    ----------
    covariance : (p, p) raw-parameter covariance F_raw^-1 (units of theta_i theta_j)
    std : (p,) standard deviations sqrt(diag(covariance))
    relative_std : (p,) std / |theta|
    """

    covariance: np.ndarray
    std: np.ndarray
    relative_std: np.ndarray


def cramer_rao(F: np.ndarray, theta: np.ndarray, scaling: str) -> CramerRao:
    """Cramer-Rao covariance of the raw parameters from F in the given scaling.

    Under ``relative`` scaling F_rel = diag(theta) F_raw diag(theta), hence
    Cov_raw = diag(theta) F_rel^-1 diag(theta).  F is equilibrated (unit
    diagonal) before it is inverted.

    Raises
    ------
    ValueError
        If F is numerically singular: the parameters are not locally
        identifiable from the experiment.
    """
    theta = np.asarray(theta, dtype=float)
    if scaling not in ("relative", "none"):
        raise ValueError(f"unknown scaling {scaling!r}")
    F = 0.5 * (F + F.T)
    s = np.sqrt(np.diag(F))
    if not np.all(s > 0):
        raise ValueError("Fisher information has a zero diagonal entry: a parameter has no "
                         "effect on the outputs for these inputs")
    E = F / np.outer(s, s)
    w = np.linalg.eigvalsh(E)
    if not w[0] > 1e-14 * w[-1]:
        raise ValueError(f"Fisher information is numerically singular (condition "
                         f"{w[-1] / max(w[0], 1e-300):.3g}); parameters are not identifiable")
    Finv = np.linalg.inv(E) / np.outer(s, s)
    cov = Finv * np.outer(theta, theta) if scaling == "relative" else Finv
    cov = 0.5 * (cov + cov.T)
    std = np.sqrt(np.diag(cov))
    return CramerRao(cov, std, std / np.abs(theta))
