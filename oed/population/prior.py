"""The samples of a study's prior (``prior:``), for the robust designs.

A prior is either drawn -- ``samples`` subjects of the model's population
(:func:`oed.population.draws.draw_population`, when the prior gives no CV) or of
:func:`oed.population.draws.draw_subjects` around the model's nominal (median =
nominal) with the study's per-parameter CV, with the study's seed, so that the same
study gives the same samples bit for bit -- or read from a file of parameter samples:

* CSV with one column per estimated parameter (other columns are ignored;
  with a ``converged`` column only the converged rows count), e.g. a
  prelim/estimates.csv;
* JSON: a list of ``{name: value}`` objects, or ``{"samples": [...]}``.

Every sample must lie in the model's box and have a stable closed loop
(:class:`oed.files.formats.DataError` naming the file, the row and the parameter).
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pandas as pd

from oed.errors import ConfigError, DataError
from oed.model.closed_loop import build_model
from oed.population.draws import draw

__all__ = ["prior_samples", "read_prior_file", "safety_samples", "population_name"]

log = logging.getLogger(__name__)


def read_prior_file(path, model_cfg) -> np.ndarray:
    """The parameter samples of a CSV or JSON file, (K, p) in the model's order.

    Raises
    ------
    DataError
        Unreadable file, a missing parameter, a value that is not a finite number,
        outside the box, or a sample with an unstable closed loop.
    """
    path = Path(path)
    names = list(model_cfg.names)
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(path.read_text())
            data = data.get("samples") if isinstance(data, dict) else data
            if not isinstance(data, list) or not all(isinstance(d, dict) for d in data):
                raise DataError(f"{path}: expected a list of {{parameter: value}} objects "
                                "(or {\"samples\": [...]})")
            df = pd.DataFrame(data)
        else:
            df = pd.read_csv(path)
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: cannot read the prior's samples: "
                        f"{' '.join(str(exc).split())}") from None
    row0 = 2 if path.suffix.lower() != ".json" else 1
    if "converged" in df.columns:
        keep = df["converged"].astype(str).str.lower() == "true"
        df = df[keep.to_numpy()]
    missing = [n for n in names if n not in df.columns]
    if missing:
        raise DataError(f"{path}: missing column '{missing[0]}' (the prior needs every estimated "
                        f"parameter: {names})")
    if df.empty:
        raise DataError(f"{path}: no sample (no row{', converged' if 'converged' in df else ''})")
    values = df[names].apply(pd.to_numeric, errors="coerce").to_numpy(dtype=float)
    model = build_model(model_cfg)
    for i, (idx, th) in enumerate(zip(df.index, values)):
        where = f"{path}: row {int(idx) + row0}"
        for j, n in enumerate(names):
            p = model_cfg.params[j]
            if not np.isfinite(th[j]):
                raise DataError(f"{where}, column '{n}': not a finite number")
            if not p.lower <= th[j] <= p.upper:
                raise DataError(f"{where}, column '{n}': value {th[j]:g} is outside the allowed "
                                f"range [{p.lower:g}, {p.upper:g}]")
        if not model.is_stable(th):
            raise DataError(f"{where}: the closed loop of this sample is unstable")
    return values


def population_name(prior) -> str:
    """What a drawn prior draws from, in a few words: "the model's population" or "a
    log-normal population around the nominal (CV 0.2)"."""
    if not prior.cv:
        return "the model's population"
    cvs = sorted(set(prior.cv))
    cv = f"CV {cvs[0]:g}" if len(cvs) == 1 else "CV per parameter"
    return f"a log-normal population around the nominal ({cv})"


def prior_samples(study, theta_design=None) -> tuple[np.ndarray, str]:
    """The robust design's samples of ``study.prior``, (K, p), and a one-line description.

    Parameters
    ----------
    study : oed.app.config.StudyConfig with a ``prior``
    theta_design : (p,) or None
        With ``design.robust.include_design_theta`` (the default), the design theta
        (theta_hat) is the first sample.

    Raises
    ------
    ConfigError
        The study has no prior, its prior file does not exist, or ``prior.samples``
        asks for more samples than the file's usable rows.
    DataError
        A bad prior file (see :func:`read_prior_file`).
    """
    prior = study.prior
    if prior is None:
        raise ConfigError(f"{study.source}: field 'prior': is missing (a robust design needs it)")
    if prior.kind == "draw":
        thetas = draw(study.model, prior.samples, prior.seed, prior.cv or None)
        desc = f"{prior.samples} draws of {population_name(prior)}, seed {prior.seed}"
    else:
        if not Path(prior.file).is_file():
            raise ConfigError(f"{study.source}: field 'prior.file': {prior.file!r} does not exist "
                              "or is not a file")
        thetas = read_prior_file(prior.file, study.model)
        if prior.samples > len(thetas):
            raise ConfigError(f"{study.source}: field 'prior.samples': {prior.samples} samples "
                              f"asked, but the prior file {prior.file!r} has {len(thetas)} "
                              f"usable row(s); allowed: 0 (all) to {len(thetas)}")
        if prior.samples:
            thetas = thetas[: prior.samples]
        desc = f"{len(thetas)} samples of {prior.file}"
    rb = study.design.robust
    if theta_design is not None and (rb is None or rb.include_design_theta):
        thetas = np.vstack([np.asarray(theta_design, float)[None, :], thetas])
        desc += " and the design theta"
    log.info("prior: %s", desc)
    return thetas, desc


def safety_samples(study) -> tuple[np.ndarray, str] | None:
    """The safety samples of ``study.prior.safety`` (M, p) and a description, or None.

    A drawn prior draws them from its population with the safety seed; a file
    prior takes the file's rows after the criterion's ``samples`` (all of the
    rest when ``safety.samples`` is 0).

    Raises
    ------
    ConfigError
        A file prior with no rows left for the safety samples, or fewer than
        ``prior.safety.samples``.
    """
    prior = study.prior
    if prior is None or prior.safety is None:
        return None
    sc = prior.safety
    if prior.kind == "draw":
        thetas = draw(study.model, sc.samples, sc.seed, prior.cv or None)
        desc = f"{sc.samples} safety draws (seed {sc.seed}), level {sc.level:g}"
    else:
        rows = read_prior_file(prior.file, study.model)
        rest = rows[prior.samples:] if prior.samples else rows[:0]
        if not len(rest):
            raise ConfigError(f"{study.source}: field 'prior.safety': the prior file "
                              f"{prior.file!r} has no rows after the first {prior.samples} "
                              "(the criterion's samples) to serve as safety samples")
        if sc.samples > len(rest):
            raise ConfigError(f"{study.source}: field 'prior.safety.samples': {sc.samples} "
                              f"safety samples asked, but the prior file {prior.file!r} has "
                              f"{len(rest)} usable row(s) after the first {prior.samples}; "
                              f"allowed: 0 (all) to {len(rest)}")
        if sc.samples:
            rest = rest[: sc.samples]
        thetas = rest
        desc = f"{len(rest)} safety rows of {prior.file}, level {sc.level:g}"
    log.info("prior safety cover: %s", desc)
    return thetas, desc

