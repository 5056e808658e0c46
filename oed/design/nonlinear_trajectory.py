"""The limited outputs of the nonlinear closed loop as a function of u, with their Jacobian.

The Ipopt baseline (:mod:`.qcqp`) needs the design's output limits on the
*nonlinear* closed loop as smooth constraints ``c(u)`` with an exact
Jacobian.  :class:`NonlinearTrajectory` builds them from the model's
nonlinear closed loop at the design theta with the Pade delay, integrated as
the nonlinear predictor does (:func:`oed.experiment.predictor.lawson_rk4`:
integrating-factor RK4, exact for the linear part), from rest, the input held
over each sample:

* every limited output at the samples ``t = kT``, ``k = 1..N``;
* for outputs with mechanical stops also at the ``substeps - 1`` interior
  points ``t = (k - 1 + i / substeps) T`` of every sample interval (the fine
  grid, step ``h = T / substeps``).

Between two fine-grid points an output can exceed the larger of its two
values by at most ``M h^2 / 8``, ``M`` the largest ``|y''|`` on the interval
(at an interior extremum ``y' = 0``, and the extremum lies within ``h / 2`` of
one of the points); :meth:`NonlinearTrajectory.overshoot_bound` evaluates that
bound with ``M`` the largest ``|y''|`` on the fine grid (``y'' = d/dx (dh/dx f) f``
along the loop with the input held, by AD).

Jacobian: forward sensitivities ``S = dx / du`` (n, N) propagated with the
substep's own Jacobian, ``S+ = F_x S + F_u e_k^T``, ``dy = H_x S + H_u e_k^T``:
exact for the scheme.  One substep and its Jacobian are a small SX function,
compiled as C (:func:`oed.experiment.predictor.compiled`, cached on disk); the
loop over the samples is a ``mapaccum`` around it.  Compiling the whole
differentiated trajectory instead costs minutes of C compilation (the
substeps unrolled and differentiated in SX); compiling the substep costs
seconds and the sensitivities at N = 300, 10 substeps take a fraction of a
second (``benchmarks/run.py --only ipopt`` reports the build and evaluation
times).
"""
from __future__ import annotations

import logging
import time

import casadi as ca
import numpy as np

from oed.experiment.discretize import balancing, zoh
from oed.experiment.predictor import compiled, compile_default, lawson_rk4
from oed.fastcall import FastCall

__all__ = ["NonlinearTrajectory", "DEFAULT_FINE_SUBSTEPS"]

log = logging.getLogger(__name__)

#: Integrating-factor RK4 steps per sample, also the fine grid of outputs with stops:
#: 10 ms at T = 0.1 s.
DEFAULT_FINE_SUBSTEPS = 10


def _zoh_numeric(A, B, h):
    """(E_h, G_h) as DM constants (balanced ZOH, as the predictor takes them)."""
    E, G = zoh(ca.DM(A), ca.DM(B), h, balance=balancing(A, B, h))
    return ca.DM(ca.evalf(E)), ca.DM(ca.evalf(G))


class NonlinearTrajectory:
    """Limited outputs of the Pade nonlinear closed loop at a fixed theta, and their Jacobian.

    Parameters
    ----------
    model : ClosedLoopModel
    theta : (p,) array, the design theta
    T : float, sample time (s)
    N : int, samples
    outputs : sequence of str, the limited outputs (rows at the samples)
    fine : sequence of str, those of ``outputs`` with stops (rows also on the fine grid)
    substeps : int, RK4 steps per sample (the fine grid)
    compile : bool, compile the substep (default: unless ``OED_COMPILE=0``)

    Attributes
    ----------
    rows : dict name -> (slice of the stacked row vector, (N * k) rows: k = 1 at the
        samples, ``substeps`` on the fine grid)
    m : int, total rows
    points : dict name -> (rows,) the time (s) of every row
    build_seconds : float
    """

    def __init__(self, model, theta, T: float, N: int, outputs, fine=(),
                 substeps: int = DEFAULT_FINE_SUBSTEPS, compile: bool | None = None):
        t0 = time.perf_counter()
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        self.model, self.T, self.N, self.substeps = model, float(T), int(N), int(substeps)
        self.theta = np.asarray(theta, dtype=float).reshape(-1)
        names = list(model.outputs)
        self.outputs = list(outputs)
        self.fine = [o for o in self.outputs if o in set(fine)]
        self._index = [names.index(o) for o in self.outputs]
        self._fine_index = [names.index(o) for o in self.fine]
        self._compile = compile_default() if compile is None else compile
        self._build_trajectory()
        self.build_seconds = time.perf_counter() - t0
        log.info("nonlinear trajectory: N=%d, %d substeps of %g s, %d rows, built in %.2f s",
                 self.N, self.substeps, self.T / self.substeps, self.m, self.build_seconds)

    # ------------------------------------------------------------------ CasADi
    def _substep(self, jacobian: bool) -> ca.Function:
        """One RK4 substep, theta, A, B and the ZOH maps as inputs (one compiled library
        per model, whatever theta): (x, u, theta, A, B, Eh, Gh, Eh2, Gh2) ->
        (x+, y, y''+) and, with ``jacobian``, (F_x, F_u, H_x, H_u) after x+.

        ``y`` are the model outputs at x+ with the held u, ``y''+`` the second time
        derivatives of the stop outputs there (for the overshoot bound).  An MX graph
        over small SX functions of the remainder and its Jacobian; the Jacobian of the
        step is their chain rule through the four stages (as the C code stays small).
        """
        m, n, p = self.model, self.model.n_states, self.model.n_params
        xs, us, ts = ca.SX.sym("x", n), ca.SX.sym("u"), ca.SX.sym("theta", p)
        As, Bs = ca.SX.sym("A", n, n), ca.SX.sym("B", n)
        ge = m.f(xs, us, 0, ts) - ca.mtimes(As, xs) - Bs * us
        g = ca.Function("nl_remainder_d", [xs, us, ts, As, Bs],
                        [ge, ca.jacobian(ge, xs), ca.jacobian(ge, us)] if jacobian else [ge])
        hs, fs = m.h(xs, us, 0, ts), m.f(xs, us, 0, ts)
        ydd = ca.jtimes(ca.jtimes(hs[self._fine_index], xs, fs), xs, fs)
        out = ca.Function("nl_design_output", [xs, us, ts],
                          [hs, ydd, ca.jacobian(hs, xs), ca.jacobian(hs, us)] if jacobian
                          else [hs, ydd])
        x, u, th = ca.MX.sym("x", n), ca.MX.sym("u"), ca.MX.sym("theta", p)
        A, B = ca.MX.sym("A", n, n), ca.MX.sym("B", n)
        Eh, Eh2 = ca.MX.sym("Eh", n, n), ca.MX.sym("Eh2", n, n)
        Gh, Gh2 = ca.MX.sym("Gh", n), ca.MX.sym("Gh2", n)
        ins = [x, u, th, A, B, Eh, Gh, Eh2, Gh2]
        h = self.T / self.substeps
        if not jacobian:
            xp = lawson_rk4(lambda xx: g(xx, u, th, A, B), x, u, h, Eh, Gh, Eh2, Gh2)
            return ca.Function("nl_design_substep", ins, [xp, *out(xp, u, th)])
        # the stages and their derivatives with respect to (x, u): (n, n + 1) each
        dx0 = ca.MX.eye(n + 1)[:n, :]
        flow2, flow = ca.horzcat(Eh2, Gh2), ca.horzcat(Eh, Gh)
        xa, xb = ca.mtimes(Eh2, x) + Gh2 * u, ca.mtimes(Eh, x) + Gh * u

        def stage(z, dz):
            k, kx, ku = g(z, u, th, A, B)
            return k, ca.mtimes(kx, dz) + ca.horzcat(ca.MX.zeros(n, n), ku)

        k1, d1 = stage(x, dx0)
        k2, d2 = stage(xa + 0.5 * h * ca.mtimes(Eh2, k1), flow2 + 0.5 * h * ca.mtimes(Eh2, d1))
        k3, d3 = stage(xa + 0.5 * h * k2, flow2 + 0.5 * h * d2)
        k4, d4 = stage(xb + h * ca.mtimes(Eh2, k3), flow + h * ca.mtimes(Eh2, d3))
        xp = xb + h / 6.0 * (ca.mtimes(Eh, k1) + 2.0 * ca.mtimes(Eh2, k2 + k3) + k4)
        dxp = flow + h / 6.0 * (ca.mtimes(Eh, d1) + 2.0 * ca.mtimes(Eh2, d2 + d3) + d4)
        y, yd, Hx, Hu = out(xp, u, th)
        return ca.Function("nl_design_substep_jac", ins,
                           [xp, y, yd, dxp[:, :n], dxp[:, n], Hx, Hu])

    def _constants(self) -> list:
        """theta and the ZOH maps of the substep at the design theta (DM)."""
        A, B = (np.array(M, dtype=float) for M in self.model.ss(self.theta)[:2])
        h = self.T / self.substeps
        return [ca.DM(self.theta), ca.DM(A), ca.DM(B), *_zoh_numeric(A, B, h),
                *_zoh_numeric(A, B, 0.5 * h)]

    def _sample_body(self, jacobian: bool) -> ca.Function:
        """One sample period (MX over the compiled substep): the rows of its outputs
        (the fine points of the stop outputs, then every limited output at the sample)
        and, with ``jacobian``, their derivatives (r, N) and the sensitivity state."""
        n, N, s = self.model.n_states, self.N, self.substeps
        z = ca.MX.sym("z", n * (N + 1) if jacobian else n)
        u, e = ca.MX.sym("u"), ca.MX.sym("e", 1, N)
        x = z[:n]
        S = ca.reshape(z[n:], n, N) if jacobian else None
        rows, drows, acc = [], [], []
        consts = [ca.MX.sym(f"c{i}", *c.shape) for i, c in enumerate(self._constants())]
        sub = self._substep(jacobian)
        P = ca.MX.eye(n + 1)[:n, :]           # d x / d (x_k, u_k) within the sample
        for i in range(s):
            if jacobian:
                x, y, ydd, Fx, Fu, Hx, Hu = sub(x, u, *consts)
                P = ca.mtimes(Fx, P) + ca.horzcat(ca.MX.zeros(n, n), Fu)
            else:
                x, y, ydd = sub(x, u, *consts)
            pick = self._index if i == s - 1 else self._fine_index
            acc.append(ydd)
            if pick:
                rows.append(y[pick])
                if jacobian:
                    drows.append(ca.mtimes(Hx[pick, :], P)
                                 + ca.horzcat(ca.MX.zeros(len(pick), n), Hu[pick]))
        if jacobian:
            # once per sample: the sensitivities to the whole input, S = d x_k / d u (n, N)
            L = ca.vertcat(*drows)
            drows = [ca.mtimes(L[:, :n], S) + ca.mtimes(L[:, n], e)]
            S = ca.mtimes(P[:, :n], S) + ca.mtimes(P[:, n], e)
        order = self._row_order()
        r = ca.vertcat(*rows)[order]
        if not jacobian:
            return ca.Function("nl_design_sample", [z, u, *consts],
                               [x, r, ca.vertcat(*acc)])
        d = ca.vertcat(*drows)[order, :]
        return ca.Function("nl_design_sample_jac", [z, u, e, *consts],
                           [ca.vertcat(x, ca.vec(S)), r, d])

    def _row_order(self) -> list:
        """Permutation of one sample's collected rows into output-major order: per
        output its fine points i = 1..s-1, then its sample value (outputs without stops:
        the sample value only)."""
        s, nf = self.substeps, len(self.fine)
        pos = {}                      # (output, i) -> position in the collected order
        p = 0
        for i in range(s - 1):
            for o in self.fine:
                pos[(o, i)] = p
                p += 1
        for o in self.outputs:
            pos[(o, s - 1)] = p
            p += 1
        order = []
        for o in self.outputs:
            steps = range(s) if o in self.fine else [s - 1]
            order += [pos[(o, i)] for i in steps]
        assert len(order) == p == len(self.outputs) + nf * (s - 1)
        return order

    def _build_trajectory(self) -> None:
        """The trajectory function and its Jacobian over N samples (mapaccum), compiled
        with theta and the ZOH maps as inputs (one library per model, N and grid), then
        bound to the design theta's constants."""
        n, N, s = self.model.n_states, self.N, self.substeps
        U = ca.MX.sym("u", 1, N)
        consts = self._constants()
        csym = [ca.MX.sym(f"c{i}", *c.shape) for i, c in enumerate(consts)]
        _, R, Acc = self._sample_body(False).mapaccum("nl_design_traj", N)(
            ca.DM.zeros(n), U, *csym)
        values = compiled(ca.Function("nl_design_values", [U, *csym], [ca.vec(R.T), Acc]),
                          self._compile)
        E = ca.reshape(ca.DM.eye(N), 1, N * N)
        _, R2, D = self._sample_body(True).mapaccum("nl_design_traj_jac", N)(
            ca.DM.zeros(n * (N + 1)), U, E, *csym)
        # D: (r, N * N), entry [i, k N + j] = d row_i(sample k) / d u_j
        r = R2.shape[0]
        J = ca.vertcat(*[ca.reshape(D[i, :], N, N).T for i in range(r)])
        jac = compiled(ca.Function("nl_design_jac", [U, *csym], [ca.vec(R2.T), J]),
                       self._compile)
        v_at, J_at = jac(U, *consts)
        self._jac = ca.Function("nl_design_jac_at", [U], [v_at, J_at])
        # the rows as a Function whose derivatives are the compiled Jacobian (for Ipopt)
        nominal = ca.MX.sym("rows", v_at.shape[0])
        jac_at = ca.Function("jac_nl_design_rows", [U, nominal], [J_at])
        self._values = ca.Function("nl_design_rows", [U], [values(U, *consts)[0]],
                                   {"custom_jacobian": jac_at, "jac_penalty": 0})
        # numeric calls on numpy buffers (no DM conversion of the (m, N) Jacobian)
        self._consts = [np.array(c) for c in consts]
        self._fast_values, self._fast_jac = FastCall(values), FastCall(jac)
        self.rows, self.points, k = {}, {}, 0
        for o in self.outputs:
            c = s if o in self.fine else 1
            self.rows[o] = slice(k * N, (k + c) * N)
            t = (np.arange(N)[None, :] + (np.arange(1, s + 1)[:, None] / s if c > 1
                                          else np.ones((1, 1)))) * self.T
            self.points[o] = t.ravel()
            k += c
        self.m = k * N
        self.sparsity = ca.vertcat(*([ca.Sparsity.lower(N)] * r))
        self._row_block = r

    # ------------------------------------------------------------------ numeric
    def casadi_values(self, u) -> ca.MX:
        """The stacked rows as a CasADi expression of u (N,) (MX)."""
        return self._values(ca.reshape(u, 1, self.N))

    def casadi_jacobian(self, u):
        """(rows (m,), Jacobian (m, N)) as CasADi expressions of u (N,) (MX)."""
        vals, J = self._jac(ca.reshape(u, 1, self.N))
        return vals, J

    def _u(self, u) -> np.ndarray:
        u = np.asarray(u, dtype=float).reshape(1, -1)
        if u.shape[1] != self.N:
            raise ValueError(f"input must have N = {self.N} samples, got {u.size}")
        return u

    def values(self, u) -> np.ndarray:
        """The stacked rows (m,) at u (N,)."""
        return self._fast_values(self._u(u), *self._consts)[0].ravel()

    def jacobian(self, u):
        """(rows (m,), d rows / du (m, N)) at u (N,)."""
        v, J = self._fast_jac(self._u(u), *self._consts)
        return v.ravel(), J

    def peaks(self, u) -> dict:
        """Per output: max |y| over its rows (the samples, and the fine grid)."""
        v = self.values(u)
        return {o: float(np.max(np.abs(v[sl]))) for o, sl in self.rows.items()}

    def overshoot_bound(self, u) -> dict:
        """Per output with stops: ``M h^2 / 8``, M = max |y''| on the fine grid (see the
        module docstring): how far the output may pass its fine-grid values between them."""
        acc = np.abs(self._fast_values(self._u(u), *self._consts)[1])
        h = self.T / self.substeps
        nf = len(self.fine)         # rows of acc: output j at substep i is row j + nf i
        return {o: float(np.max(acc[j::nf])) * h * h / 8.0 for j, o in enumerate(self.fine)}
