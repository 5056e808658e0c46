"""The pipeline with the prediction-error estimator on a small study with motor noise:
prelim estimates the motor noise, the design and the trials assume that estimate, the
table predicts with the estimator's full-noise bound (files rechecked here)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from oed.app.config import load_study
from oed.app.stages import run_design, run_prelim, run_table, run_trials_stage
from oed.experiment.noise import MotorNoise
from oed.experiment.setup import Experiment
from oed.identification.estimator import estimator_for
from oed.identification.pem import motor_noise_ml

pytestmark = pytest.mark.slow

SMALL = Path(__file__).resolve().parent / "data" / "small_pem.yaml"


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    root = tmp_path_factory.mktemp("results")
    run_prelim(SMALL, workers=1, progress=False, root=root)
    run_design(SMALL, root=root)
    run_trials_stage(SMALL, workers=2, progress=False, root=root)
    run_table(SMALL, root=root)
    return root / "small_pem"


def test_prelim_estimates_the_motor_noise(chain):
    study = load_study(SMALL)
    hat = json.loads((chain / "prelim" / "theta_hat.json").read_text())
    mn = hat["motor_noise"]
    assert hat["estimator"] == "pem" and mn["truth"] == 0.2 and mn["unit"] == "Nm^2/Hz"
    assert mn["ci95"][0] < mn["psd"] < mn["ci95"][1]
    # recomputed here: each converged pem fit's residuals, by the same likelihood
    est = pd.read_csv(chain / "prelim" / "estimates.csv")
    tr = pd.read_csv(chain / "prelim" / "trials.csv")
    ok = est["converged"].to_numpy(bool)
    m = tr["trial"].nunique()
    U = tr["u"].to_numpy().reshape(m, study.N)
    Y = tr[["a1", "a2"]].to_numpy().reshape(m, study.N, 2)
    again = motor_noise_ml(estimator_for(Experiment.from_study(study), "nonlinear"),
                           est[study.model.names].to_numpy()[ok], U[ok], Y[ok])
    assert again.psd == pytest.approx(mn["psd"], rel=1e-9)


def test_design_and_trials_assume_the_prelim_motor_noise(chain):
    hat = json.loads((chain / "prelim" / "theta_hat.json").read_text())
    summ = json.loads((chain / "design" / "summary.json").read_text())
    info = summ["information_noise"]
    assert info["noise"] == "total" and summ["criterion"] == "A"
    assert info["motor_noise"]["psd"] == hat["motor_noise"]["psd"]
    assert summ["J_opt"] < summ["J0"]
    fits = json.loads((chain / "trials" / "fits.json").read_text())
    assert fits["motor_noise_assumed"]["psd"] == hat["motor_noise"]["psd"]
    assert set(fits["estimators"]) == {"pem"}


def test_table_predicts_with_the_full_noise_bound(chain):
    """The table's CRB of the pem estimator is F_tot^-1 at the truth with the subject's own
    motor noise, recomputed from the design's input."""
    study = load_study(SMALL)
    v = pd.read_csv(chain / "table" / "variance.csv")
    v = v[(v["table"] == "montecarlo") & (v["estimator"] == "pem")]
    u = pd.read_csv(chain / "design" / "input.csv")["u"].to_numpy()
    exp = Experiment.from_study(study, motor=MotorNoise(0.2))
    F = exp.fim_report(u, study.theta_true, "pem")["fim"]
    theta = study.theta_true
    crb = np.diag(np.linalg.inv(F)) * theta ** 2
    np.testing.assert_allclose(v["crb_var_optimal"].to_numpy(), crb, rtol=1e-6)
    assert (chain / "table" / "inputs.png").stat().st_size > 10_000
