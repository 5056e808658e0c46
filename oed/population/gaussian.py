"""A Gaussian prior on some of the estimated parameters, in the estimator's log coordinates.

What a lab knows of its subject before the experiment -- the segment lengths and
inertias from the subject's measured stature through regression tables, or a
value from the literature with its uncertainty -- is a Gaussian in the
coordinates the estimator works in, ``phi_i = ln|theta_i|``:

    phi_P ~ N(mean, cov),   P = the parameters the prior speaks of (k of the p).

The maximum-a-posteriori estimate adds the whitened prior residuals
``r = L^-1 (phi_P - mean)`` (``cov = L L^T``) to the data's, and the design's
information becomes ``F_prior + F(u)`` with ``F_prior = E^T cov^-1 E`` in the
relative scaling (``E`` selects P among the p parameters).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["GaussianPrior"]


@dataclass(frozen=True)
class GaussianPrior:
    """A Gaussian prior on ``ln|theta_i|`` for the parameters ``names`` (a subset of theta).

    Attributes
    ----------
    names : tuple of str
        The parameters with a prior, in theta's order.
    index : tuple of int
        Their positions in theta (p entries).
    p : int
        The number of estimated parameters.
    mean : ndarray (k,)
        Prior mean of ``ln|theta_i|`` (the prior's median of ``|theta_i|`` is ``exp(mean)``).
    cov : ndarray (k, k)
        Prior covariance of ``ln|theta_i|`` (symmetric positive definite); its
        diagonal square roots are the relative standard deviations (about the CVs).
    source : str
        Where the prior comes from, for reports (e.g. "stature 1.76 +- 0.01 m
        through the model's population").

    Examples
    --------
    >>> pr = GaussianPrior.independent(["a", "b", "c"], {"b": (2.0, 0.1)})
    >>> pr.names, pr.index
    (('b',), (1,))
    >>> np.round(pr.fisher(), 1)
    array([[  0. ,   0. ,   0. ],
           [  0. , 100.5,   0. ],
           [  0. ,   0. ,   0. ]])
    """

    names: tuple
    index: tuple
    p: int
    mean: np.ndarray
    cov: np.ndarray
    source: str = ""
    _chol: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        mean = np.asarray(self.mean, dtype=float).reshape(-1)
        cov = np.asarray(self.cov, dtype=float)
        k = len(self.names)
        if mean.shape != (k,) or cov.shape != (k, k) or len(self.index) != k:
            raise ValueError(f"prior: {k} names need a mean (k,) and cov (k, k); got "
                             f"{mean.shape}, {cov.shape}, {len(self.index)} indices")
        if any(not 0 <= i < self.p for i in self.index) or len(set(self.index)) != k:
            raise ValueError(f"prior: indices {self.index} are not distinct positions in "
                             f"0..{self.p - 1}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
            raise ValueError("prior: mean and covariance must be finite")
        cov = 0.5 * (cov + cov.T)
        try:
            chol = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            raise ValueError("prior: the covariance is not positive definite") from None
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "cov", cov)
        object.__setattr__(self, "_chol", chol)

    # ---------------------------------------------------------------- constructors
    @classmethod
    def independent(cls, names, values: dict, source: str = "") -> "GaussianPrior":
        """A prior of independent log-normals: ``values = {name: (value, cv)}``.

        ``value`` is the prior median of the parameter (its sign is the parameter's),
        ``cv`` its coefficient of variation (> 0): ``ln|theta|`` has std
        ``sqrt(ln(1 + cv^2))``.  ``names`` are all estimated parameters, in theta's order.
        """
        names = list(names)
        chosen = [n for n in names if n in values]
        unknown = [n for n in values if n not in names]
        if unknown:
            raise ValueError(f"prior: unknown parameter {unknown[0]!r}; estimated: {names}")
        mean = [np.log(abs(float(values[n][0]))) for n in chosen]
        std = [np.sqrt(np.log1p(float(values[n][1]) ** 2)) for n in chosen]
        return cls(tuple(chosen), tuple(names.index(n) for n in chosen), len(names),
                   np.array(mean), np.diag(np.square(std)), source)

    # ---------------------------------------------------------------- views
    @property
    def k(self) -> int:
        """Number of parameters with a prior."""
        return len(self.names)

    @property
    def std(self) -> np.ndarray:
        """Prior std of ``ln|theta_i|``, (k,): the relative spread of each parameter."""
        return np.sqrt(np.diag(self.cov))

    @property
    def median(self) -> np.ndarray:
        """The prior median ``exp(mean)`` of ``|theta_i|``, (k,)."""
        return np.exp(self.mean)

    @property
    def selector(self) -> np.ndarray:
        """``E`` (k, p): row i picks parameter ``index[i]`` of theta."""
        E = np.zeros((self.k, self.p))
        E[np.arange(self.k), list(self.index)] = 1.0
        return E

    def fisher(self) -> np.ndarray:
        """The prior's information on ``ln|theta|``, ``E^T cov^-1 E``, (p, p).

        This is ``F_prior`` in the relative scaling (dy/dln theta); in the absolute
        scaling (dy/dtheta) it is ``D F_prior D`` with ``D = diag(1/theta)``
        (:meth:`fisher_absolute`).
        """
        Li = np.linalg.inv(self._chol)
        W = Li @ self.selector
        return W.T @ W

    def fisher_absolute(self, theta) -> np.ndarray:
        """The prior's information on theta itself at ``theta``, (p, p)."""
        d = 1.0 / np.asarray(theta, dtype=float).reshape(-1)
        return self.fisher() * np.outer(d, d)

    def residual(self, theta) -> np.ndarray:
        """Whitened prior residuals ``L^-1 (ln|theta_P| - mean)``, (k,)."""
        phi = np.log(np.abs(np.asarray(theta, dtype=float).reshape(-1)[list(self.index)]))
        return np.linalg.solve(self._chol, phi - self.mean)

    def jacobian_log(self) -> np.ndarray:
        """d residual / d ln|theta|, (k, p): ``L^-1 E`` (constant)."""
        return np.linalg.solve(self._chol, self.selector)

    def neg_log_density(self, theta) -> float:
        """``0.5 |residual|^2`` (up to a constant): the prior's share of a MAP objective."""
        r = self.residual(theta)
        return 0.5 * float(r @ r)

    def information(self, theta, scaling: str) -> np.ndarray:
        """``F_prior`` (p, p) in a study's ``scaling``: :meth:`fisher` for 'relative'
        (information on ``ln|theta|``), :meth:`fisher_absolute` at ``theta`` for 'none'
        (information on theta itself).

        Raises
        ------
        ValueError
            ``scaling`` is neither 'relative' nor 'none'.
        """
        if scaling == "relative":
            return self.fisher()
        if scaling == "none":
            return self.fisher_absolute(theta)
        raise ValueError(f"scaling must be 'relative' or 'none', got {scaling!r}")

    def check_names(self, names, where: str = "the prior") -> None:
        """Raise ValueError unless this prior was built for the estimated parameters
        ``names`` (in theta's order)."""
        names = tuple(names)
        if self.p != len(names) or any(names[i] != n for n, i in zip(self.names, self.index)):
            raise ValueError(f"{where}: the prior on {list(self.names)} (of {self.p} "
                             f"parameters) does not fit the estimated parameters {list(names)}")
