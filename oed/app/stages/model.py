"""``oed model``: the continuous-time closed loop of a model file at a theta."""
from __future__ import annotations

from oed.app.config import load_model, load_theta
from oed.files.outputs import source_entry
from oed.model.closed_loop import build_model

__all__ = ["model_report"]


def model_report(model_path, theta_spec=None) -> dict:
    """The continuous-time closed loop at theta: states, outputs, A, B, C, D, poles.

    Returns
    -------
    dict
        ``model``, ``parameters``, ``states``, ``outputs``, ``inputs``, the matrices
        ``A`` (n, n), ``B`` (n, 1), ``C`` (ny, n), ``D`` (ny, 1), ``poles`` as
        ``[real, imag]`` pairs (1/s), ``dc_gain`` per output, and ``sources``
        (``{"model": {"path", "sha256"}}``, the model file read).
    """
    cfg = load_model(model_path)
    theta = load_theta(theta_spec, cfg)
    model = build_model(cfg)
    model.check_stable(theta, str(theta_spec or "nominal"),
                       "its DC gain and every result at this theta")
    A, B, C, D = model.matrices(theta)
    poles = model.poles(theta)
    return {
        "model": cfg.name,
        "parameters": dict(zip(cfg.names, theta)),
        "states": model.states,
        "outputs": list(model.outputs),
        "inputs": [cfg.input_name],
        "A": A, "B": B, "C": C, "D": D,
        "poles": [[float(p.real), float(p.imag)] for p in poles],
        "dc_gain": dict(zip(model.outputs, model.dc_gain(theta))),
        "sources": {"model": source_entry(model_path)},
    }
