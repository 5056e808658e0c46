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

A model with a ``population:`` section (:mod:`oed.model.population`) has a
population of its own: :func:`draw_population` draws its quantities (stature,
gain factors, correlated in their logs) and residuals, and keeps a subject
only if it lies in the box and its slowest closed-loop pole is at most
``-stability_margin``; :func:`draw` takes that population when no CV is given.
Its attempts consume ``q + P`` standard normals each (q quantities, P estimable
parameters of the model file), in the same one-generator order, so the same
three properties hold.
"""
from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from oed.model.closed_loop import ClosedLoopModel, build_model
from oed.model.file import ModelConfig

__all__ = ["draw_subjects", "draw_population", "draw", "rejection_draws", "PopulationDraw",
           "cv_vector",
           "log_std", "PopulationError", "MAX_CV", "MAX_ATTEMPTS"]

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


@dataclass(frozen=True)
class PopulationDraw:
    """Subjects drawn from a model's population (:func:`draw_population`).

    Attributes
    ----------
    theta : ndarray (n, p)
        The subjects' estimated parameters, in the study model's order.
    log_quantities : ndarray (n, q)
        Their drawn quantities' logs (e.g. ln stature), in the population's order.
    attempts : int
        Draws made; ``attempts - n`` were rejected.
    unstable : int
        Rejected: a closed loop slower than the stability margin (or unstable).
    outside_box : int
        Rejected: a parameter outside the model's box.
    """

    theta: np.ndarray
    log_quantities: np.ndarray
    attempts: int
    unstable: int
    outside_box: int

    @property
    def rejection_rate(self) -> float:
        """The fraction of draws rejected."""
        return (self.unstable + self.outside_box) / self.attempts if self.attempts else 0.0


#: Attempts evaluated together (the draws are the same for any block size).
_BLOCK = 64


def rejection_draws(rng, n: int, width: int, propose, lower, upper, stable, max_attempts: int,
                    fail) -> tuple:
    """Rejection sampling of ``n`` subjects in blocks of :data:`_BLOCK` attempts.

    Each attempt consumes ``width`` standard normals of ``rng``, in order, so the
    accepted subjects do not depend on the block size and the first k of n not on n.

    Parameters
    ----------
    propose : callable ``Z (B, width) -> (theta (B, p), *extras)``: the candidates of a
        block of normals (each extra, e.g. the drawn quantities, kept with its theta)
    lower, upper : (p,) the box; a candidate outside it is rejected
    stable : callable ``theta (p,) -> bool``; a candidate it refuses is rejected
    max_attempts : rejected candidates in a row before :class:`PopulationError`
    fail : callable ``(accepted so far, outside so far, unstable so far) -> str``: its
        message

    Returns
    -------
    (arrays, attempts, unstable, outside)
        ``arrays``: the accepted theta (n, p) and each extra (n, ...), in proposal order.
    """
    kept, attempts, unstable, outside, run = [], 0, 0, 0, 0
    while len(kept) < n:
        block = propose(rng.standard_normal((_BLOCK, width)))
        inbox = np.all((block[0] >= lower) & (block[0] <= upper), axis=1)
        for k in range(_BLOCK):
            attempts += 1
            if not inbox[k]:
                outside += 1
                run += 1
            elif not stable(block[0][k]):
                unstable += 1
                run += 1
            else:
                kept.append(tuple(a[k] for a in block))
                run = 0
                if len(kept) == n:
                    break
            if run >= max_attempts:
                raise PopulationError(fail(len(kept), outside, unstable))
    arrays = tuple(np.array([row[i] for row in kept]) for i in range(len(kept[0])))
    return arrays, attempts, unstable, outside


def draw_population(model_cfg, n: int, seed, *, max_attempts: int | None = None
                    ) -> PopulationDraw:
    """Draw ``n`` subjects from the model's ``population:`` section.

    Parameters
    ----------
    model_cfg : ModelConfig or ClosedLoopModel
        The (study's) model; its ``population`` gives every estimable parameter of
        the model file, of which the study's estimated ones are returned (the held ones
        keep their held values in the subject's closed loop).
    n : int
        Number of subjects (>= 1).
    seed : int, SeedSequence or Generator
    max_attempts : int, optional
        Draws tried per subject before :class:`PopulationError` (default
        :data:`MAX_ATTEMPTS`).

    Returns
    -------
    PopulationDraw

    Raises
    ------
    PopulationError
        The model has no population, a bad ``n``, or ``max_attempts`` rejected draws in a
        row (naming the model file and its ``population`` section).

    Examples
    --------
    >>> from oed.model.file import load_model
    >>> m = load_model("models/seated_balance.yaml")
    >>> d = draw_population(m, 3, seed=1)
    >>> d.theta.shape, d.log_quantities.shape
    ((3, 11), (3, 3))
    """
    model = model_cfg if isinstance(model_cfg, ClosedLoopModel) else build_model(model_cfg)
    cfg = model.config
    pop = cfg.population
    if pop is None:
        raise PopulationError(f"model {cfg.name!r} ({cfg.source}) has no 'population' section; "
                              "give a cv (a log-normal population around the nominal)")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise PopulationError(f"n: expected a number of subjects >= 1, got {n!r}")
    max_attempts = MAX_ATTEMPTS if max_attempts is None else int(max_attempts)
    if max_attempts < 1:
        raise PopulationError(f"max_attempts must be >= 1, got {max_attempts!r}")
    cols = [list(pop.names).index(nm) for nm in cfg.names]
    q, P = len(pop.quantities), len(pop.names)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

    def propose(Z):
        lq = pop.log_quantities(Z[:, :q])
        return pop.theta(lq, Z[:, q:])[:, cols], lq

    def fail(got, outside, unstable):
        return (f"{pop.source}: field 'population': subject {got + 1} of {n}: no draw in "
                f"the box with a closed loop faster than -{pop.stability_margin:g} 1/s in "
                f"{max_attempts} draws ({outside} outside the box, {unstable} too slow or "
                "unstable so far); widen the box, lower the spreads or the stability_margin")

    (theta, logq), attempts, unstable, outside = rejection_draws(
        rng, int(n), q + P, propose, cfg.lower, cfg.upper,
        lambda th: _stable_with_margin(model, th, pop.stability_margin), max_attempts, fail)
    log.info("drew %d subject(s) of the population of model %r: %d of %d draws rejected "
             "(%.1f %%: %d too slow or unstable, %d outside the box)", n, cfg.name,
             attempts - n, attempts, 100.0 * (attempts - n) / attempts, unstable, outside)
    return PopulationDraw(theta, logq, attempts, unstable, outside)


def _stable_with_margin(model: ClosedLoopModel, theta, margin: float) -> bool:
    with np.errstate(all="ignore"):
        ev = model.poles(theta)
    return bool(np.all(np.isfinite(ev)) and np.max(ev.real) <= -margin
                and (margin > 0 or np.max(ev.real) < 0))


def draw(model_cfg, n: int, seed, cv=None) -> np.ndarray:
    """``n`` subjects, (n, p): of the model's population when ``cv`` is None (or empty),
    else of the log-normal population around the nominal with that ``cv``."""
    if cv is None or (np.ndim(cv) == 1 and len(cv) == 0):
        return draw_population(model_cfg, n, seed).theta
    return draw_subjects(model_cfg, cv, n, seed)
