"""Shared fixtures: the nominal model file, its closed loop, a few points of the box, and the
small design study with an independent nonlinear subject."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from oed.app.config import load_model
from oed.model.closed_loop import build_model

# The nonlinear predictor runs in CasADi's virtual machine in the tests (each new N would
# otherwise compile C for ~10 s on a fresh machine); tests/test_nonlinear.py compiles on
# purpose, into a temporary cache.
os.environ.setdefault("OED_COMPILE", "0")

REPO = Path(__file__).resolve().parents[1]
MODEL_FILE = REPO / "models" / "seated_balance.yaml"
STUDY_FILE = REPO / "studies" / "priess2015.yaml"


@pytest.fixture(scope="session")
def model_cfg():
    """The validated nominal model file (models/seated_balance.yaml)."""
    return load_model(MODEL_FILE)


@pytest.fixture(scope="session")
def model(model_cfg):
    """The symbolic closed loop built from the nominal model file."""
    return build_model(model_cfg)


@pytest.fixture(scope="session")
def box_points(model_cfg):
    """Nominal theta followed by 5 uniform random points of the box (seed 0): (6, p)."""
    rng = np.random.default_rng(0)
    lo, hi = model_cfg.lower, model_cfg.upper
    pts = lo + (hi - lo) * rng.random((5, lo.size))
    return np.vstack([model_cfg.nominal, pts])


@pytest.fixture(scope="session")
def stable_points(model_cfg, model):
    """Nominal theta followed by 5 uniform random points of the box (seed 0) whose
    closed loop is asymptotically stable (rejection sampling; about 1 % of the box is): (6, p)."""
    rng = np.random.default_rng(0)
    lo, hi = model_cfg.lower, model_cfg.upper
    pts = [model_cfg.nominal]
    while len(pts) < 6:
        th = lo + (hi - lo) * rng.random(lo.size)
        if np.linalg.eigvals(model.matrices(th)[0]).real.max() < -0.05:
            pts.append(th)
    return np.vstack(pts)


@pytest.fixture(scope="module")
def small_nonlinear():
    """The small study of tests/data (N = 60): (study, experiment, maps at the nominal, an
    independent noise-free nonlinear subject -- not the one inside the design)."""
    from oed.app.config import load_study
    from oed.experiment.setup import Experiment
    from oed.experiment.subject import VirtualSubject

    study = load_study(REPO / "tests" / "data" / "small.yaml")
    exp = Experiment.from_study(study)
    at = exp.maps.at(study.model.nominal)
    subject = VirtualSubject(study.model, study.model.nominal, study.T, sigma=0.0)
    return study, exp, at, subject
