"""The designed input as the robot loads it: its own sample rate, with a JSON sidecar.

The design works at the study's sample time ``T``; the robot's controller runs
at its own rate (``robot.rate`` in the study, Hz, an integer multiple of 1/T).
:func:`robot_samples` holds each design sample for ``T * rate`` robot samples
(zero-order hold, exactly what the design's discretization assumes), and
:func:`write_robot_input` writes ``robot_input.csv`` (columns ``t`` in s,
``u`` in Nm) and ``robot_input.json``, which states the sample time, the
units, the study, the model, theta and the design's summary, with the CSV's
SHA-256 so that a loaded file can be checked against its sidecar.
"""
from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np
import pandas as pd

from oed.files.formats import write_csv, write_json

__all__ = ["robot_samples", "write_robot_input"]

log = logging.getLogger(__name__)


def robot_samples(u, T: float, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order hold of ``u`` at ``rate``.

    Parameters
    ----------
    u : array_like, shape (N,)
        Input in Nm, ``u[k]`` held on ``[k T, (k + 1) T)``.
    T : float
        Design sample time (s).
    rate : float
        Robot rate (Hz); ``T * rate`` must be a whole number ``r >= 1``.

    Returns
    -------
    t : numpy.ndarray, shape (N r,)
        Robot sample times ``j / rate`` (s), covering ``[0, N T)``.
    u_r : numpy.ndarray, shape (N r,)
        ``u_r[j] = u[j // r]`` (Nm).
    """
    u = np.asarray(u, dtype=float)
    ratio = float(T) * float(rate)
    r = int(round(ratio))
    if r < 1 or abs(ratio - r) > 1e-9 * max(ratio, 1.0):
        raise ValueError(f"robot rate {rate:g} Hz is not an integer multiple of 1/T = "
                         f"{1 / T:g} Hz")
    return np.arange(u.size * r) / float(rate), np.repeat(u, r)


def write_robot_input(out_dir, u, study, theta, theta_source: str, design: dict) -> dict:
    """Write ``robot_input.csv`` and its sidecar ``robot_input.json`` into ``out_dir``.

    Parameters
    ----------
    out_dir : path
        The design directory.
    u : (N,) array
        The designed input (Nm) at the study's sample time.
    study : oed.app.config.StudyConfig
        Its ``robot_rate`` (Hz; None: 1/T) sets the rate.
    theta : (p,) array
        The parameters the design used; ``theta_source`` says where they came from.
    design : dict
        The design's summary (the content of summary.json); its scalar entries
        and constraint report are copied into the sidecar.

    Returns
    -------
    dict : the sidecar written.
    """
    out = Path(out_dir)
    rate = study.robot_rate if study.robot_rate is not None else 1.0 / study.T
    t, ur = robot_samples(u, study.T, rate)
    csv = out / "robot_input.csv"
    name, unit = study.model.input_name, study.model.input_unit
    write_csv(csv, pd.DataFrame({"t": t, name: ur}))
    keep = ("criterion", "scaling", "solver", "status", "iterations", "ratio",
            "ratio_vs_scaled_prbs", "trace_F_opt", "trace_F_prbs", "J_opt", "max_violation",
            "active", "constraints")
    sidecar = {
        "file": csv.name,
        "sha256": hashlib.sha256(csv.read_bytes()).hexdigest(),
        "columns": {"t": "time of the robot sample (s)",
                    name: f"command of the model's input {name} ({unit})"},
        "units": {"t": "s", name: unit},
        "sample_time": 1.0 / rate, "rate_hz": rate, "n_samples": int(t.size),
        "hold": f"zero-order: {name} is constant on [t, t + sample_time); each design sample "
                f"(T = {study.T:g} s) spans {int(round(study.T * rate))} robot samples",
        "duration": float(study.N * study.T),
        "after_end": f"the file covers [0, N T); command 0 {unit} after its last sample",
        "design_sample_time": study.T, "design_samples": study.N,
        "input_limit": study.design.input_limit,
        "output_limits": dict(study.design.output_limits),
        "study": {"name": study.name, "file": study.source},
        "model": {"name": study.model.name, "file": study.model.source},
        "theta": dict(zip(study.model.names, map(float, theta))),
        "theta_units": dict(zip(study.model.names, study.model.units)),
        "theta_source": theta_source,
        "design": {k: design[k] for k in keep if k in design},
    }
    write_json(out / "robot_input.json", sidecar)
    log.info("robot input: %d samples at %g Hz -> %s", t.size, rate, csv)
    return sidecar
