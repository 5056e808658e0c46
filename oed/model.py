"""The closed loop of Fig. 3: plant, robot spring-damper, human gains, Pade delay, muscle lag.

``build_model(model_cfg)`` wires the named blocks of :mod:`oed.blocks` with
:func:`oed.blocks.connect` into one continuous-time system from the
disturbance torque ``u`` (Nm) to the outputs ``a1, a2`` (rad, measured),
``delta = a2 - a1`` (rad) and ``u_h`` (Nm), symbolic in theta.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from . import blocks
from .config import ModelConfig
from .mechanics import Plant, derive_plant

__all__ = ["SeatedBalanceModel", "build_model", "OUTPUTS", "MEASURED"]

OUTPUTS = ("a1", "a2", "delta", "u_h")
MEASURED = ("a1", "a2")


@dataclass
class SeatedBalanceModel:
    """Symbolic closed loop and its compiled evaluation.

    Attributes
    ----------
    config : ModelConfig
    plant : Plant
    theta : SX (p,)
    A, B, C, D : SX (n, n), (n, 1), (4, n), (4, 1) continuous-time closed loop
    states : list of str (n,), outputs : tuple of str (4,)
    ss : Function theta -> (A, B, C, D)
    """

    config: ModelConfig
    plant: Plant
    theta: ca.SX
    A: ca.SX
    B: ca.SX
    C: ca.SX
    D: ca.SX
    states: list
    outputs: tuple
    ss: ca.Function

    @property
    def n_states(self) -> int:
        return len(self.states)

    @property
    def n_params(self) -> int:
        return self.theta.numel()

    def matrices(self, theta=None):
        """Numeric (A, B, C, D) at theta (default: nominal), as numpy arrays."""
        theta = self.config.nominal if theta is None else theta
        return tuple(np.array(m) for m in self.ss(theta))

    def poles(self, theta=None) -> np.ndarray:
        """Continuous-time closed-loop poles (rad/s), sorted by real part then imag."""
        A = self.matrices(theta)[0]
        ev = np.linalg.eigvals(A)
        return ev[np.lexsort((ev.imag, ev.real))]

    def dc_gain(self, theta=None) -> np.ndarray:
        """Steady-state gain from u to the outputs, (4,)."""
        A, B, C, D = self.matrices(theta)
        return (D - C @ np.linalg.solve(A, B)).ravel()


def build_model(config: ModelConfig, pade_order: int | None = None) -> SeatedBalanceModel:
    """Derive the plant and wire the closed loop symbolically.

    Parameters
    ----------
    config : ModelConfig
    pade_order : int, optional
        Order of the delay approximant; default the model file's ``loop.pade_order``.
    """
    order = config.pade_order if pade_order is None else pade_order
    plant = derive_plant(config)
    th = plant.theta
    K = ca.horzcat(th[0], th[1], th[2], th[3])
    tau, T_w = th[9], th[10]
    fx = config.fixed
    parts = [
        blocks.from_plant(plant),
        blocks.robot(fx["k_r"], fx["c_r"]),
        blocks.static_gain("human_gains", ["a1", "a2", "da1", "da2"], ["v"], K),
        blocks.pade("delay", "v", "v_delayed", tau, order),
        blocks.first_order_lag("muscle", "v_delayed", "u_h", T_w),
        blocks.static_gain("difference", ["a1", "a2"], ["delta"], ca.DM([[-1.0, 1.0]])),
    ]
    sys = blocks.connect(parts, inputs=["u"], outputs=list(OUTPUTS))
    ss = ca.Function("closed_loop", [th], [ca.densify(sys.A), ca.densify(sys.B), ca.densify(sys.C),
                                          ca.densify(sys.D)],
                     ["theta"], ["A", "B", "C", "D"])
    return SeatedBalanceModel(config, plant, th, sys.A, sys.B, sys.C, sys.D, sys.states,
                              OUTPUTS, ss)
