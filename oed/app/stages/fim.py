"""``oed fim``: the Fisher information of an input of a study."""
from __future__ import annotations

import numpy as np

from oed.app.config import load_study, load_theta
from oed.app.stages.common import finite_or_fail
from oed.experiment.setup import Experiment
from oed.files.formats import read_input_csv
from oed.files.outputs import source_entry, study_sources

__all__ = ["fim_report"]


def fim_report(study_path, input_csv=None, theta_spec=None, estimator=None) -> dict:
    """The Fisher information of an input (default: the study's baseline PRBS), of the
    ``estimator``'s model ('linear', 'nonlinear' or 'pem'; default: the study's
    estimator), with the study's own noise (``noise``; 'pem' and 'linear' under
    ``information.noise: total`` include the motor noise).

    Returns
    -------
    dict
        The report of :meth:`oed.experiment.setup.Experiment.fim_report` with ``input``
        (where the input came from), ``u`` (the input itself, (N,)), ``theta``
        ``{name: value}`` and ``sources`` (the study and model files read, each
        ``{"path", "sha256"}``).
    """
    study = load_study(study_path)
    estimator = study.estimator if estimator is None else estimator
    theta = load_theta(theta_spec, study.model)
    if input_csv:
        u = read_input_csv(input_csv, study.N, study.T, study.model.input_name)
        source = str(input_csv)
    exp = Experiment.from_study(study)          # the study's own noise (no prelim needed)
    exp.model.check_stable(theta, str(theta_spec or "nominal"),
                           "the Fisher information (of an output that grows without bound)")
    if not input_csv:
        u = exp.baseline()
        source = "baseline PRBS"
    try:
        rep = exp.fim_report(u, theta, estimator)
    except FloatingPointError:
        finite_or_fail(np.inf, f"{source if input_csv else study_path}",
                       f"the Fisher information (max |u| = {np.max(np.abs(u)):.3g}, sigma = "
                       f"{study.noise} from field 'experiment.sigma' of {study_path})")
    rep["input"] = source
    rep["u"] = u              # the input itself (N,): so that others can recompute F
    rep["theta"] = dict(zip(study.model.names, rep["theta"]))
    rep["sources"] = {role: source_entry(p) for role, p in study_sources(study).items()}
    return rep
