"""Virtual subjects drawn from a population around a model's nominal parameters.

A lab's model file gives literature values (``nominal``); a real subject is
not that prior.  :func:`draw_subjects` draws ``n`` parameter vectors from a
log-normal population around the nominal:

    |theta_i| = |nominal_i| exp(s_i z_i),   z_i ~ N(0, 1),   s_i = sqrt(ln(1 + c_i^2)),

with ``c_i`` the coefficient of variation (std / mean) of parameter ``i``.
Every estimable parameter is sign-definite (its box excludes 0: gains are
negative, inertias and lengths positive), so the magnitude is drawn and the
sign kept.  The **median** of each parameter equals its nominal value (the
mean is ``nominal sqrt(1 + c^2)``, 2 % above it at c = 0.2): the population
is centred on the nominal in log coordinates, the coordinates the estimator
works in (:mod:`oed.identification.estimator`), so a draw is as likely to be a factor ``r``
above the nominal as a factor ``r`` below it.

Each draw is clipped into the model's box and kept only if the linearized
closed loop is asymptotically stable (:meth:`oed.model.closed_loop.ClosedLoopModel.is_stable`:
an unstable subject would fall); otherwise the subject is redrawn from the
same generator.  Subjects are drawn one after another from one
``numpy.random.default_rng(seed)``, each attempt consuming ``p`` standard
normals (also for parameters with ``c_i = 0``), so

* the same ``(model, cv, n, seed)`` gives the same array bit for bit;
* the first ``k`` subjects of ``n`` do not depend on ``n``;
* a parameter's draw does not depend on the cv of the others.

Used by the study field ``trials.truth: {draw: {cv, seed}}`` (one subject)
and by populations of virtual subjects.
"""
from __future__ import annotations

import logging
import math
from collections.abc import Mapping

import numpy as np

from oed.model.closed_loop import ClosedLoopModel, build_model
from oed.model.file import ModelConfig

__all__ = ["draw_subjects", "cv_vector", "log_std", "PopulationError", "MAX_CV",
           "MAX_ATTEMPTS"]

log = logging.getLogger(__name__)

#: Largest coefficient of variation accepted (200 %).
MAX_CV = 2.0
#: Draws tried per subject before giving up (each rejected draw is unstable).
MAX_ATTEMPTS = 1000


class PopulationError(ValueError):
    """A population cannot be drawn (bad cv, or no stable subject within the attempts)."""


def log_std(cv) -> np.ndarray:
    """Log-standard deviation ``sqrt(ln(1 + cv^2))`` of a log-normal with CV ``cv``.

    Parameters
    ----------
    cv : float or array_like
        Coefficient(s) of variation (std / mean, dimensionless, >= 0).

    Returns
    -------
    ndarray, the same shape as ``cv``
    """
    return np.sqrt(np.log1p(np.square(np.asarray(cv, dtype=float))))


def cv_vector(model_cfg: ModelConfig, cv) -> np.ndarray:
    """The coefficient of variation of each estimable parameter, (p,).

    Parameters
    ----------
    model_cfg : ModelConfig
    cv : float, mapping or array_like (p,)
        One CV for every parameter; ``{name: cv}`` (parameters not named get
        0: they stay at their nominal value); or p values in the model's order.

    Raises
    ------
    PopulationError
        An unknown parameter name, a wrong length, or a CV outside [0, MAX_CV].
    """
    names = model_cfg.names
    if isinstance(cv, Mapping):
        unknown = [k for k in cv if k not in names]
        if unknown:
            raise PopulationError(f"cv: unknown parameter {unknown[0]!r}; estimable parameters "
                                  f"of model {model_cfg.name!r}: {names}")
        vals = [cv.get(n, 0.0) for n in names]
    elif np.ndim(cv) == 0:
        vals = [cv] * len(names)
    else:
        vals = list(np.asarray(cv).reshape(-1))
        if len(vals) != len(names):
            raise PopulationError(f"cv: expected {len(names)} values (one per parameter "
                                  f"{names}), got {len(vals)}")
    out = np.empty(len(names))
    for i, (n, v) in enumerate(zip(names, vals)):
        ok = not isinstance(v, bool) and isinstance(v, (int, float, np.integer, np.floating))
        v = float(v) if ok else math.nan
        if not (ok and math.isfinite(v) and 0.0 <= v <= MAX_CV):
            raise PopulationError(f"cv of {n!r}: value {vals[i]!r} is outside the allowed range "
                                  f"[0, {MAX_CV:g}]")
        out[i] = v
    return out


def draw_subjects(model_cfg, cv, n: int, seed, *, max_attempts: int | None = None
                  ) -> np.ndarray:
    """Draw ``n`` stable virtual subjects from a log-normal population around the nominal.

    Parameters
    ----------
    model_cfg : ModelConfig or ClosedLoopModel
        The model (restricted to the estimated parameters, as a study's
        ``study.model``); its nominal values are the population's medians and
        its box clips the draws.
    cv : float, mapping {name: cv} or array_like (p,)
        Coefficient of variation per parameter (see :func:`cv_vector`).
    n : int
        Number of subjects (>= 1).
    seed : int, numpy SeedSequence or Generator
        Source of the draws (``numpy.random.default_rng(seed)``); a Generator is
        advanced in place.
    max_attempts : int, optional
        Draws tried per subject before :class:`PopulationError` (default
        :data:`MAX_ATTEMPTS`).

    Returns
    -------
    ndarray (n, p)
        One subject per row, in the model's parameter order and units; every
        row inside the box and with a stable linearized closed loop.

    Raises
    ------
    PopulationError
        A bad ``cv`` or ``n``, or ``max_attempts`` unstable draws in a row.
    """
    model = model_cfg if isinstance(model_cfg, ClosedLoopModel) else build_model(model_cfg)
    cfg = model.config
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise PopulationError(f"n: expected a number of subjects >= 1, got {n!r}")
    max_attempts = MAX_ATTEMPTS if max_attempts is None else max_attempts
    if int(max_attempts) < 1:
        raise PopulationError(f"max_attempts must be >= 1, got {max_attempts!r}")
    c = cv_vector(cfg, cv)
    s = log_std(c)
    nominal = cfg.nominal
    sign, mag = np.sign(nominal), np.abs(nominal)
    lo, hi = cfg.lower, cfg.upper
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    out = np.empty((int(n), nominal.size))
    rejected = 0
    for i in range(int(n)):
        for attempt in range(int(max_attempts)):
            z = rng.standard_normal(nominal.size)
            theta = np.clip(sign * mag * np.exp(s * z), lo, hi)
            if model.is_stable(theta):
                out[i] = theta
                break
            rejected += 1
        else:
            raise PopulationError(
                f"subject {i + 1} of {n}: no stable closed loop in {max_attempts} draws of "
                f"model {cfg.name!r} ({cfg.source}) at cv {dict(zip(cfg.names, c.tolist()))}; "
                "lower the cv (or widen the stable region of the model)")
    log.info("drew %d subject(s) of model %r (cv %s), %d unstable draw(s) rejected", n,
             cfg.name, np.unique(c).tolist(), rejected)
    return out
