"""The seated-balance plant, derived symbolically from its Lagrangian (CasADi SX).

Coordinates ``q = [a1, a2]`` (rad, absolute from vertical), state
``x = [a1, a2, a1', a2']``.  Kinetic and potential energy and the generalized
forces of ../shared/spec/seated-balance-model.md go in; the nonlinear
equations of motion ``x' = f(x, u_r, u_h)`` and their linearization about
upright come out.  Nothing of the linear matrices is typed in by hand.

Two inputs enter the mechanics:

* ``u_r``: the total robot torque at the pivot (Nm).  The robot's virtual
  spring-damper ``u_r = u - k_r a1 - c_r a1'`` is a separate block
  (:func:`oed.blocks.robot`), closed in :mod:`oed.loop`; :attr:`Plant.eom`
  also offers the full equations with the robot already closed, as the spec
  writes them, for simulating the virtual subject.
* ``u_h``: the human's active torque at L4 (Nm).
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from .config import ModelConfig, PARAMETER_ORDER

__all__ = ["Plant", "derive_plant", "theta_symbols"]


def theta_symbols() -> tuple[ca.SX, dict]:
    """A symbolic parameter vector theta (11,) and a name -> element dict."""
    theta = ca.SX.sym("theta", len(PARAMETER_ORDER))
    return theta, {n: theta[i] for i, n in enumerate(PARAMETER_ORDER)}


@dataclass
class Plant:
    """Symbolic plant.

    Attributes
    ----------
    theta : SX (11,)
        Parameter symbol, in :data:`oed.config.PARAMETER_ORDER`.
    x : SX (4,)  state [a1, a2, a1', a2'] (rad, rad/s)
    u_r, u_h : SX scalars, robot torque at the pivot and human torque at L4 (Nm)
    xdot : SX (4,)  nonlinear right-hand side f(x, u_r, u_h; theta)
    A, B : SX (4, 4), (4, 2)  linearization at upright, inputs [u_r, u_h]
    mass, damping, stiffness : SX (2, 2)  M, C, K of M q'' + C q' + K q = ...
        for the plant with the robot spring-damper closed (the spec's form).
    f_open : Function (x, u_r, u_h, theta) -> xdot
    eom : Function (x, u, u_h, theta) -> xdot, robot spring-damper closed.
    """

    theta: ca.SX
    x: ca.SX
    u_r: ca.SX
    u_h: ca.SX
    xdot: ca.SX
    A: ca.SX
    B: ca.SX
    mass: ca.SX
    damping: ca.SX
    stiffness: ca.SX
    f_open: ca.Function
    eom: ca.Function
    fixed: dict


def _lagrange(T, V, Qgen, q, dq):
    """Euler-Lagrange: d/dt dL/dq' - dL/dq = Q, solved for q''.

    Returns (M(q), ddq expression) with d/dt dL/dq' = M q'' + (d/dq dL/dq') q'.
    """
    L = T - V
    dL_ddq = ca.gradient(L, dq)
    M = ca.jacobian(dL_ddq, dq)
    rest = ca.mtimes(ca.jacobian(dL_ddq, q), dq) - ca.gradient(L, q)
    ddq = ca.solve(M, Qgen - rest)
    return M, ddq


def derive_plant(model: ModelConfig) -> Plant:
    """Derive the nonlinear equations and the linearization from the Lagrangian.

    Parameters
    ----------
    model : ModelConfig
        Supplies the fixed parameters g, M1, M2, k_h, c_h, k_r, c_r.
    """
    fx = model.fixed
    g, M1, M2 = fx["g"], fx["M1"], fx["M2"]
    k_h, c_h, k_r, c_r = fx["k_h"], fx["c_h"], fx["k_r"], fx["c_r"]
    theta, p = theta_symbols()
    J1, J2, l1, l12, l2 = p["J1"], p["J2"], p["l1"], p["l12"], p["l2"]

    q = ca.SX.sym("q", 2)
    dq = ca.SX.sym("dq", 2)
    a1, a2 = q[0], q[1]
    da1, da2 = dq[0], dq[1]
    u_r = ca.SX.sym("u_r")
    u_h = ca.SX.sym("u_h")

    T = (0.5 * (J1 + M1 * l1**2) * da1**2 + 0.5 * J2 * da2**2
         + 0.5 * M2 * (l12**2 * da1**2 + l2**2 * da2**2 + 2 * l12 * l2 * ca.cos(a1 - a2) * da1 * da2))
    V = g * ((M1 * l1 + M2 * l12) * ca.cos(a1) + M2 * l2 * ca.cos(a2))
    tau_L4 = u_h - k_h * (a2 - a1) - c_h * (da2 - da1)
    Qgen = ca.vertcat(u_r - tau_L4, tau_L4)

    _, ddq = _lagrange(T, V, Qgen, q, dq)
    x = ca.vertcat(q, dq)
    xdot = ca.vertcat(dq, ddq)
    xdot = ca.substitute(xdot, ca.vertcat(q, dq), x)

    f_open = ca.Function("plant_open", [x, u_r, u_h, theta], [xdot],
                         ["x", "u_r", "u_h", "theta"], ["xdot"])
    u = ca.SX.sym("u")
    xdot_closed = f_open(x, u - k_r * x[0] - c_r * x[2], u_h, theta)
    eom = ca.Function("seated_balance_eom", [x, u, u_h, theta], [xdot_closed],
                      ["x", "u", "u_h", "theta"], ["xdot"])

    # Linearization about upright (x = 0, inputs 0): exact symbolic Jacobians.
    at0 = [ca.DM.zeros(4), 0, 0]
    A = ca.substitute(ca.jacobian(xdot, x), ca.vertcat(x, u_r, u_h), ca.vertcat(*at0))
    B = ca.substitute(ca.jacobian(xdot, ca.vertcat(u_r, u_h)), ca.vertcat(x, u_r, u_h),
                      ca.vertcat(*at0))
    A, B = ca.simplify(A), ca.simplify(B)

    # Second-order form of the closed (robot-included) linearization, from the Lagrangian:
    # M = d2T/dq'^2 at q = 0; K, C from the generalized forces and the potential.
    Mq = ca.substitute(ca.hessian(T, dq)[0], q, ca.DM.zeros(2))
    Qc = ca.vertcat(u - k_r * a1 - c_r * da1 - tau_L4, tau_L4)
    zero = ca.vertcat(q, dq, u, u_h)
    z0 = ca.DM.zeros(6)
    Kq = ca.substitute(ca.hessian(V, q)[0] - ca.jacobian(Qc, q), zero, z0)
    Cq = ca.substitute(-ca.jacobian(Qc, dq), zero, z0)
    return Plant(theta=theta, x=x, u_r=u_r, u_h=u_h, xdot=xdot, A=A, B=B, mass=Mq, damping=Cq,
                 stiffness=Kq, f_open=f_open, eom=eom, fixed=dict(fx))
