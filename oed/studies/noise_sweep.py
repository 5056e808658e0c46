"""The inputs compared across motor-noise levels: remnant fractions and rankings (data in,
data out; ``benchmarks/noise_sweep.py`` runs the pipeline at each level).

The *remnant* of a trial is the part of the measured outputs that the input does not
explain: here the motor noise's share of the output variance,

    remnant = sum_i V_w,i / sum_i (V_u,i + V_w,i + sigma_i^2),

over the measured outputs ``i``, with ``V_u,i`` the variance of the noise-free response of
the nonlinear subject to the input, ``V_w,i`` the motor noise's output variance (the
linearized loop, :func:`oed.experiment.noise.motor_output_covariance`, averaged over the
trial) and ``sigma_i`` the sensor noise.  It is linear in the motor noise's density in
``V_w``, so the density of a given remnant has a closed form
(:func:`density_for_remnant`).
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from oed.experiment.noise import MotorNoise, motor_output_covariance

__all__ = ["output_variances", "remnant_fraction", "density_for_remnant", "summed_relative_mse",
           "parameter_ranks", "INPUTS"]

#: the inputs a sweep compares, in the table's order
INPUTS = ("prbs", "prts", "multisine", "optimal")


def output_variances(subject, model, theta, u, T: float, sigma) -> tuple:
    """``(V_u, V_w1, sigma^2)``, each (c,): per measured output the variance of the
    noise-free response to ``u`` (the nonlinear subject), the motor noise's output variance
    at unit density (the linearized loop at theta, averaged over the trial) and the sensor
    variance."""
    clean, _ = subject.simulate_clean(np.asarray(u, dtype=float))
    idx = list(model.measured_index)
    V_u = np.var(clean[:, idx], axis=0)
    N = np.asarray(u).size
    c = len(idx)
    S = motor_output_covariance(model, theta, T, N, MotorNoise(1.0))
    V_w1 = np.diag(S).reshape(N, c).mean(axis=0)
    s2 = np.broadcast_to(np.asarray(sigma, dtype=float) ** 2, (c,)).copy()
    return V_u, V_w1, s2


def remnant_fraction(variances: tuple, psd: float) -> float:
    """The remnant (module docstring) at density ``psd`` from :func:`output_variances`."""
    V_u, V_w1, s2 = variances
    w = psd * V_w1.sum()
    return float(w / (V_u.sum() + w + s2.sum()))


def density_for_remnant(variances: tuple, target: float) -> float:
    """The motor-noise density whose remnant is ``target`` (0 < target < 1)."""
    if not 0 < target < 1:
        raise ValueError(f"the remnant fraction must lie in (0, 1), got {target!r}")
    V_u, V_w1, s2 = variances
    return float(target * (V_u.sum() + s2.sum()) / ((1 - target) * V_w1.sum()))


def summed_relative_mse(estimates: pd.DataFrame, names, truth) -> dict:
    """``{input: sum_i mean((theta_i_hat - theta_i)^2) / theta_i^2}`` over every fit of
    each input (converged or not: a lab keeps them all)."""
    truth = np.asarray(truth, dtype=float)
    out = {}
    for k, g in estimates.groupby("input", sort=False):
        x = g[list(names)].to_numpy(dtype=float)
        out[str(k)] = float(np.sum(np.mean((x - truth) ** 2, axis=0) / truth ** 2))
    return out


def parameter_ranks(table: pd.DataFrame, inputs=INPUTS) -> pd.DataFrame:
    """Per parameter (rows) the rank of each input's Monte-Carlo variance (1 = lowest) from a
    variance table (:func:`oed.studies.variance.variance_table` columns ``var_<input>``)."""
    shown = [k for k in inputs if f"var_{k}" in table.columns]
    V = table[[f"var_{k}" for k in shown]].to_numpy(dtype=float)
    ranks = V.argsort(axis=1).argsort(axis=1) + 1
    return pd.DataFrame(ranks, columns=shown, index=table["parameter"].to_list())
