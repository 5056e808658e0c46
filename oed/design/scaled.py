"""The largest feasible scaling of the start PRBS: what amplitude alone buys."""
from __future__ import annotations

import numpy as np

from oed.design.constraints import OutputLimit

__all__ = ["scaled_baseline"]


def scaled_baseline(problem, u=None) -> dict:
    """Largest alpha with alpha * u0 feasible, and trace F(alpha u0) = alpha^2 trace F(u0).

    The autocorrelation is scale invariant; the input box and the (linear,
    zero-offset) output limits each bound alpha.  ``u`` (N,) scales another
    signal than the start input ``problem.u0`` under the same box and output
    limits (its autocorrelation is not checked: see :mod:`oed.design.baselines`).
    """
    u0 = problem.u0 if u is None else np.asarray(u, dtype=float)
    cons = problem.constraints
    alphas = {cons.box.name: cons.box.limit / float(np.max(np.abs(u0)))}
    for c in cons.outputs:
        assert isinstance(c, OutputLimit)
        if np.any(c.c != 0):
            raise ValueError("scaled baseline assumes x0 = 0 (outputs linear in u)")
        peak = float(np.max(np.abs(c.values(u0))))
        alphas[c.name] = c.limit / peak if peak > 0 else np.inf
    binding = min(alphas, key=alphas.get)
    alpha = alphas[binding]
    F = problem.fim(alpha * u0)
    return {"alpha": alpha, "binding": binding, "u": alpha * u0, "trace_F": float(np.trace(F)),
            "J": problem.criterion.value(F), "alphas": alphas}
