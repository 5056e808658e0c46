"""The nonlinear predictor: a model's nonlinear closed loop, sampled, with exact sensitivities.

The linear estimator predicts the measured outputs with the experiment maps
(the closed loop linearized at upright, :mod:`oed.experiment.maps`).  This module
predicts them with the model file's **nonlinear** closed loop
``x' = f(x, u, 0; theta)``, ``y = h(x, u, 0; theta)`` (:mod:`oed.model.closed_loop`: the
Lagrangian equations of motion, the Pade delay, the muscle lag, the robot),
from rest, the input ``u_k`` held on ``[kT, (k+1)T)`` and the outputs sampled
at ``t = kT``, ``k = 1..N``, as ``y_k = h(x_k, u_(k-1))`` -- the sampling of
:class:`oed.experiment.maps.ExperimentMaps` and of the virtual subject.

Numerical method: an exponential (integrating-factor) Runge-Kutta scheme
------------------------------------------------------------------------
Write the loop as its linearization plus the remainder,

    x' = A(theta) x + B(theta) u + g(x, u; theta),
    g = f(x, u, 0; theta) - A x - B u        (g = O(|x|^2 + |u|^2)).

The Pade block's poles are fast (|s| = 146 1/s at the nominal of the seated
model, 740 1/s at the box's short-delay corner), which would force an
explicit scheme to steps of a millisecond.  The linear part is instead
propagated exactly: with ``h = T / substeps`` and the zero-order-hold maps
``E_t = exp(A t)``, ``G_t = int_0^t exp(A s) ds B`` (evaluated once per theta for t = h / 2
by :func:`oed.experiment.discretize.zoh_frechet`, and for t = h as their square),
each substep is Lawson's integrating-factor RK4 (Lawson 1967; Hochbruck &
Ostermann 2010, Acta Numerica, sec. 2.2) of the affine flow
``phi_t(x) = E_t x + G_t u``:

    k1 = g(x)
    k2 = g(phi_h/2(x) + h/2 E_h/2 k1)
    k3 = g(phi_h/2(x) + h/2 k2)
    k4 = g(phi_h(x) + h E_h/2 k3)
    x+ = phi_h(x) + h/6 (E_h k1 + 2 E_h/2 (k2 + k3) + k4).

It is exact for a linear model (g = 0: the predictor then equals the
experiment maps to round-off, which the tests check), fourth order in the
remainder, and as stable as the exact linear flow for the stiff Pade modes
(the remainder lives in the slow mechanics).  ``substeps = 2`` (50 ms at
T = 0.1 s) keeps the integration error below 1e-6 rad against a 0.05 ms
reference under the designed input (see the tests and
``benchmarks/run.py --only nonlinear``).

Sensitivities ``dy_k / dtheta`` are the forward sensitivities of the scheme, exact
for it and checked against finite differences in the tests:

* the maps' theta-derivatives are the Frechet derivatives of the exponential in the
  p parameter directions, computed with it (:func:`oed.experiment.discretize.expm_frechet`:
  the Taylor scaling and squaring of :func:`oed.experiment.discretize.expm`,
  differentiated by hand, in numpy: about 1 ms per theta for the seated model);
* each sample carries ``[x, dx/dtheta]`` (n, 1 + p) through the scheme with the chain
  rule written out as dense (n, p) products (:meth:`NonlinearPredictor._sensitivity_step`),
  the remainder's and the outputs' derivatives by CasADi's forward mode in p directions
  at once.  This costs 0.4 of CasADi's forward mode through the whole trajectory and
  the exponentials (11 ms instead of 28 ms for N = 300 and the seated model, of which the
  exponentials' derivatives 1.1 ms instead of 8.5 ms), for the same numbers to round-off.

Blocks: the trajectory runs in blocks of at most :data:`MAX_BLOCK` samples, each block
one call of the same function, carrying the state and its sensitivity ``dx / dtheta``
from block to block, so that a call's work space and outputs stay those of one block
at any N.  The blocks are the same chain rule, split: the results equal the one-call
trajectory to round-off (the tests check it).

Compiled code: the trajectory and its Jacobian are one CasADi function each,
generated as C and compiled with the machine's C compiler once; the shared
library is cached under ``$OED_CACHE`` (default ``~/.cache/oed``) keyed by the
SHA-256 of the generated source, so that a rerun -- or every worker of a
process pool -- loads it instead of recompiling.  Without a compiler (or with
``compile=False``) the CasADi virtual machine evaluates the same functions,
about ten times slower.
"""
from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from oed.experiment.discretize import balancing, zoh_frechet
from oed.fastcall import FastCall
from oed.experiment.maps import _noise_whitener, output_groups
from oed.model.closed_loop import ClosedLoopModel

__all__ = ["NonlinearPredictor", "cache_dir", "compiled", "compile_default", "lawson_rk4"]

log = logging.getLogger(__name__)

#: Default substeps per sample period (see the module docstring).
DEFAULT_SUBSTEPS = 2
#: Most samples per call of the compiled trajectory (see "Blocks" in the module docstring).
MAX_BLOCK = 1000
_CFLAGS = ["-O2", "-fPIC", "-shared", "-fno-math-errno"]


def cache_dir() -> Path:
    """Where compiled predictor libraries are cached: ``$OED_CACHE`` or ``~/.cache/oed``."""
    env = os.environ.get("OED_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "oed"


def compile_default() -> bool:
    """Compile the predictor unless ``$OED_COMPILE`` is ``0`` (or false/no/off)."""
    return os.environ.get("OED_COMPILE", "1").strip().lower() not in ("0", "false", "no", "off")


def _compiler() -> str | None:
    return os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")


def compiled(fun: ca.Function, enabled: bool = True, flags=None) -> ca.Function:
    """``fun`` as compiled C, loaded from the cache (compiled and stored on a miss).

    ``flags``: the compiler's flags (default ``-O2 -fPIC -shared -fno-math-errno``); they
    are part of the cache key.

    Falls back to ``fun`` itself (CasADi's virtual machine) when ``enabled`` is
    false, no C compiler is found, or the compilation fails (logged).  The cache
    key is the SHA-256 of the generated source and the compiler flags; the
    library is written to a temporary name and renamed into place, so that
    concurrent processes never load a half-written file.
    """
    if not enabled:
        return fun
    flags = list(_CFLAGS if flags is None else flags)
    cc = _compiler()
    if cc is None:
        log.warning("no C compiler found: %s runs in CasADi's virtual machine (slower); "
                    "set CC or install gcc", fun.name())
        return fun
    with tempfile.TemporaryDirectory(prefix="oed-cg-") as tmp:
        src = Path(tmp) / f"{fun.name()}.c"
        cg = ca.CodeGenerator(src.name, {"with_header": False})
        cg.add(fun)
        cg.generate(tmp + os.sep)
        code = src.read_bytes()
        key = hashlib.sha256(code + " ".join([cc, *flags]).encode()).hexdigest()[:24]
        lib = cache_dir() / f"{fun.name()}-{key}.so"
        if not lib.exists():
            t0 = time.perf_counter()
            lib.parent.mkdir(parents=True, exist_ok=True)
            part = lib.with_name(f"{lib.name}.{os.getpid()}.part")
            try:
                subprocess.run([cc, *flags, str(src), "-o", str(part), "-lm"], check=True,
                               capture_output=True, text=True)
                os.replace(part, lib)
            except (OSError, subprocess.CalledProcessError) as exc:
                part.unlink(missing_ok=True)
                detail = getattr(exc, "stderr", "") or exc
                log.warning("compiling %s failed (%s): CasADi's virtual machine is used",
                            fun.name(), str(detail).strip().splitlines()[-1:] or exc)
                return fun
            log.info("compiled %s in %.1f s -> %s", fun.name(), time.perf_counter() - t0, lib)
    return ca.external(fun.name(), str(lib))


def lawson_rk4(g, x, u, h: float, Eh, Gh, Eh2, Gh2):
    """One integrating-factor RK4 step of length h (the scheme of the module docstring).

    Parameters
    ----------
    g : callable x -> the remainder f(x, u) - A x - B u at the held input (CasADi)
    x : (n,) state at the start of the step;  u : the held input
    h : step (s)
    Eh, Gh, Eh2, Gh2 : the zero-order-hold maps (E_t, G_t) for t = h and t = h / 2

    Returns
    -------
    (n,) the state after the step (same CasADi type as x)
    """
    xa = ca.mtimes(Eh2, x) + Gh2 * u
    xb = ca.mtimes(Eh, x) + Gh * u
    k1 = g(x)
    k2 = g(xa + 0.5 * h * ca.mtimes(Eh2, k1))
    k3 = g(xa + 0.5 * h * k2)
    k4 = g(xb + h * ca.mtimes(Eh2, k3))
    return xb + h / 6.0 * (ca.mtimes(Eh, k1) + 2.0 * ca.mtimes(Eh2, k2 + k3) + k4)


class NonlinearPredictor:
    """Sampled outputs of a model's nonlinear closed loop and their exact theta-derivatives.

    Parameters
    ----------
    model : ClosedLoopModel
    N : int, samples per trial
    T : float, sample time (s)
    sigma : float, (m,) or (m, m)
        Sensor noise of the measured outputs (for the whitened sensitivities and
        the Fisher information), as in :class:`oed.experiment.maps.ExperimentMaps`.
    scaling : {'relative', 'none'}
        ``relative``: sensitivities with respect to ln(theta).
    substeps : int
        Integrating-factor RK4 steps per sample period.
    compile : bool
        Generate C and compile it (cached; see :func:`compiled`).
    max_block : int
        Most samples per call of the trajectory (default :data:`MAX_BLOCK`); the N samples
        run in ``ceil(N / max_block)`` blocks of equal length ``K`` (the last padded with
        zero input, whose outputs are dropped).

    Attributes
    ----------
    groups : output groups (as the maps'); ``p``, ``n``, ``ny``
    block, blocks : samples per block ``K`` and the number of blocks
    build_seconds : time to build (and compile or load) the functions (s)
    """

    def __init__(self, model: ClosedLoopModel, N: int, T: float, sigma=1.0,
                 scaling: str = "relative", substeps: int = DEFAULT_SUBSTEPS,
                 compile: bool = True, max_block: int = MAX_BLOCK):
        t0 = time.perf_counter()
        if scaling not in ("relative", "none"):
            raise ValueError(f"scaling must be 'relative' or 'none', got {scaling!r}")
        if int(N) != N or N < 1:
            raise ValueError(f"N must be a positive integer, got {N!r}")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        if int(max_block) != max_block or max_block < 1:
            raise ValueError(f"max_block must be a positive integer, got {max_block!r}")
        self.model, self.N, self.T = model, int(N), float(T)
        self.blocks = -(-self.N // int(max_block))
        self.block = -(-self.N // self.blocks)
        self.scaling, self.substeps = scaling, int(substeps)
        self.compile = bool(compile)
        self._rows_fun = None              # the input Jacobian's rows (built on first use)
        self.sigma = sigma
        self.groups = output_groups(model)
        self.measured = list(self.groups["measured"])
        self.whitener = _noise_whitener(sigma, len(self.measured))
        self.p, self.n, self.ny = model.n_params, model.n_states, model.n_outputs
        self._mats_cache = None            # (theta bytes, mats, dmats or None)
        sim, jac = self._build()
        self._sim = compiled(sim, compile)
        self._jac = compiled(jac, compile)
        # the same functions, called on numpy buffers (no DM conversions, see oed.fastcall)
        self._fast = {k: FastCall(f) for k, f in (("sim", self._sim), ("jac", self._jac),
                                                   ("ss", self._ss))}
        self.build_seconds = time.perf_counter() - t0
        log.info("nonlinear predictor: N=%d (%d blocks of %d), %d substeps of %g s, built in "
                 "%.2f s", self.N, self.blocks, self.block, self.substeps,
                 self.T / self.substeps, self.build_seconds)

    # ------------------------------------------------------------------ CasADi
    def _remainder(self):
        """SX symbols ``x`` (n,), ``u``, ``theta`` (p,) and the loop's remainder
        ``g = f(x, u, 0) - A x - B u`` and outputs ``y = h(x, u, 0)`` in them."""
        m = self.model
        xs, ts = ca.SX.sym("x", self.n), ca.SX.sym("theta", self.p)
        us = ca.SX.sym("u")
        A, B = (ca.substitute(M, m.theta, ts) for M in (m.A, m.B))
        return xs, us, ts, m.f(xs, us, 0, ts) - ca.mtimes(A, xs) - B * us, m.h(xs, us, 0, ts)

    def _step(self) -> ca.Function:
        """One sample period: (x, u, theta, Eh, Gh, Eh2, Gh2) -> (x+, y+).

        An MX graph over one SX function of the remainder g (and one of the outputs), so
        that its derivatives call one generated derivative of g instead of inlining eight
        copies of it per sample: the compiled code stays small.
        """
        n, p = self.n, self.p
        xs, us, ts, gx, yx = self._remainder()
        g = ca.Function("nl_remainder", [xs, us, ts], [gx])
        hy = ca.Function("nl_output", [xs, us, ts], [yx])
        x, th = ca.MX.sym("x", n), ca.MX.sym("theta", p)
        u = ca.MX.sym("u")
        Eh, Eh2 = ca.MX.sym("Eh", n, n), ca.MX.sym("Eh2", n, n)
        Gh, Gh2 = ca.MX.sym("Gh", n), ca.MX.sym("Gh2", n)
        h = self.T / self.substeps
        xk = x
        for _ in range(self.substeps):
            xk = lawson_rk4(lambda xx: g(xx, u, th), xk, u, h, Eh, Gh, Eh2, Gh2)
        return ca.Function("nl_step", [x, u, th, Eh, Gh, Eh2, Gh2], [xk, hy(xk, u, th)])

    def _sensitivity_step(self) -> ca.Function:
        """One sample period with its forward sensitivities, the chain rule written out.

        ``(X, u, theta, Eh, Gh, Eh2, Gh2, DEh, DGh, DEh2, DGh2) -> (X+, y+, dy+)`` with
        ``X = [x, dx/dtheta]`` (n, 1 + p), ``DE = [dE/dtheta_1; ...; dE/dtheta_p]``
        (n p, n) and ``DG = [dG/dtheta_1, ..., dG/dtheta_p]`` (n, p): each line of
        :func:`lawson_rk4` carries its derivative, e.g. ``d(E x) = E dx + [dE_i x]_i``, and
        the remainder's ``dg = g_x dxi + g_theta`` is CasADi's forward derivative of the SX
        remainder in p directions at once.  Dense (n, p) matrix products instead of p
        forward sweeps through the MX graph: the same derivative, 1.7 times faster.
        """
        n, p = self.n, self.p
        xs, us, ts, g, y = self._remainder()
        dxs = ca.SX.sym("dx", n, p)
        gdir = ca.Function("nl_remainder_fwd", [xs, us, ts, dxs],
                           [g, ca.jtimes(g, ca.vertcat(xs, ts), ca.vertcat(dxs, ca.SX.eye(p)))])
        ym = y[self.measured]
        hdir = ca.Function("nl_output_fwd", [xs, us, ts, dxs],
                           [y, ca.jtimes(ym, ca.vertcat(xs, ts), ca.vertcat(dxs, ca.SX.eye(p)))])
        X, u, th = ca.MX.sym("X", n, 1 + p), ca.MX.sym("u"), ca.MX.sym("theta", p)
        Eh, Eh2 = ca.MX.sym("Eh", n, n), ca.MX.sym("Eh2", n, n)
        Gh, Gh2 = ca.MX.sym("Gh", n), ca.MX.sym("Gh2", n)
        DE, DE2 = ca.MX.sym("DEh", n * p, n), ca.MX.sym("DEh2", n * p, n)
        DG, DG2 = ca.MX.sym("DGh", n, p), ca.MX.sym("DGh2", n, p)
        h = self.T / self.substeps

        def each(D, v):                    # [dE_1 v, ..., dE_p v]: (n, p)
            return ca.reshape(ca.mtimes(D, v), n, p)

        def gg(xi, dxi):
            return gdir(xi, u, th, dxi)

        x, S = X[:, 0], X[:, 1:]
        for _ in range(self.substeps):
            xa = ca.mtimes(Eh2, x) + Gh2 * u
            dxa = ca.mtimes(Eh2, S) + each(DE2, x) + DG2 * u
            xb = ca.mtimes(Eh, x) + Gh * u
            dxb = ca.mtimes(Eh, S) + each(DE, x) + DG * u
            k1, dk1 = gg(x, S)
            k2, dk2 = gg(xa + 0.5 * h * ca.mtimes(Eh2, k1),
                         dxa + 0.5 * h * (ca.mtimes(Eh2, dk1) + each(DE2, k1)))
            k3, dk3 = gg(xa + 0.5 * h * k2, dxa + 0.5 * h * dk2)
            k4, dk4 = gg(xb + h * ca.mtimes(Eh2, k3),
                         dxb + h * (ca.mtimes(Eh2, dk3) + each(DE2, k3)))
            x_next = xb + h / 6.0 * (ca.mtimes(Eh, k1) + 2.0 * ca.mtimes(Eh2, k2 + k3) + k4)
            S = dxb + h / 6.0 * (ca.mtimes(Eh, dk1) + each(DE, k1)
                                 + 2.0 * (ca.mtimes(Eh2, dk2 + dk3) + each(DE2, k2 + k3))
                                 + dk4)
            x = x_next
        yk, dyk = hdir(x, u, th, S)
        return ca.Function("nl_sens_step", [X, u, th, Eh, Gh, Eh2, Gh2, DE, DG, DE2, DG2],
                           [ca.horzcat(x, S), yk, dyk])

    def _build(self):
        """Two functions to compile: one block of the trajectory, without and with its
        forward sensitivities (only the sample loop: small C code).

        The trajectory takes its start state and the matrices, ``w = [x0; theta; vec(Eh,
        Gh, Eh2, Gh2)]``, and returns its outputs and end state.  The sensitivities'
        block takes the start state with its sensitivity ``[x0, dx0/dtheta]``, theta, the
        matrices and their theta-derivatives (:meth:`_sensitivity_step`), and returns the
        outputs, the measured outputs' sensitivities and the end state with its
        sensitivity: the chain rule through the exponentials and the previous blocks.
        The matrices themselves are numbers (:meth:`_matrices`).
        """
        m, n, p, K = self.model, self.n, self.p, self.block
        step = self._step()
        acc = step.mapaccum("nl_trajectory", K)
        # A(theta), B(theta) and their theta-Jacobians, for the ZOH maps (CasADi VM: small)
        self._ss = ca.Function("nl_ss", [m.theta],
                               [m.A, m.B, ca.jacobian(ca.vec(m.A), m.theta),
                                ca.jacobian(m.B, m.theta)])
        A0, B0, _, _ = m.matrices()
        self._balance = balancing(A0, B0, 0.5 * self.T / self.substeps)
        nm = 2 * (n * n + n)
        w = ca.MX.sym("w", n + p + nm)
        U = ca.MX.sym("u", 1, K)
        x0, tz, mz = w[:n], w[n:n + p], w[n + p:]
        o = 0
        parts = []
        for shape in ((n, n), (n, 1), (n, n), (n, 1)):
            k = shape[0] * shape[1]
            parts.append(ca.reshape(mz[o:o + k], *shape))
            o += k
        X, Y = acc(x0, U, tz, *parts)                          # X, Y: (n, K), (ny, K)
        sim = ca.Function("nl_sim", [U, w], [Y, X[:, K - 1]], ["u", "w"], ["y", "x"])
        sens = self._sensitivity_step()
        X0 = ca.MX.sym("X0", n, 1 + p)
        args = [ca.MX.sym(sens.name_in(i), sens.sparsity_in(i)) for i in range(2, sens.n_in())]
        XX, YY, DY = sens.mapaccum("nl_sens_trajectory", K)(X0, U, *args)
        jac = ca.Function("nl_sens", [U, X0, *args], [YY, DY, XX[:, (K - 1) * (1 + p):]],
                          ["u", "x0", *[a.name() for a in args]], ["y", "dy", "x"])
        return sim, jac

    def _padded(self, u):
        """The input in blocks: (blocks, K), zero after the N samples."""
        U = np.zeros(self.blocks * self.block)
        U[:self.N] = u
        return U.reshape(self.blocks, self.block)

    # ------------------------------------------------------------------ numeric
    def _args(self, theta, u):
        theta = np.asarray(theta, dtype=float).reshape(-1)
        if theta.shape != (self.p,):
            raise ValueError(f"theta must have {self.p} entries, got {theta.size}")
        u = np.asarray(u, dtype=float).reshape(-1)
        if u.shape != (self.N,):
            raise ValueError(f"input must have N = {self.N} samples, got {u.size}")
        return theta, u

    def _matrices(self, theta, derivatives: bool):
        """The ZOH maps of the substeps at theta, ``vec(Eh, Gh, Eh2, Gh2)``, and, if asked,
        their theta-derivatives ``(DEh, DGh, DEh2, DGh2)`` in the layout of
        :meth:`_sensitivity_step`; the last theta's are kept (a fit evaluates the
        trajectory and then its Jacobian there).

        Numbers, not CasADi: the half step's exponential and its Frechet derivatives in
        the p parameter directions (:func:`oed.experiment.discretize.zoh_frechet`, the
        algorithm of the CasADi expression, differentiated by hand), and the full step
        as its square, ``E_h = E_(h/2)^2``, ``G_h = E_(h/2) G_(h/2) + G_(h/2)`` (the flow's
        semigroup property), with the product rule for the derivatives.
        """
        key = theta.tobytes()
        cached = self._mats_cache
        if cached is not None and cached[0] == key and (cached[2] is not None
                                                         or not derivatives):
            return cached[1], cached[2]
        n, p = self.n, self.p
        A, B, dA, dB = self._fast["ss"](theta)
        if derivatives:
            dA = dA.T.reshape(p, n, n).transpose(0, 2, 1)      # (p, n, n) from vec columns
            dB = dB.T.reshape(p, n, 1)
        else:
            dA = dB = None
        h2 = 0.5 * self.T / self.substeps
        E2, G2, dE2, dG2 = zoh_frechet(A, B, dA, dB, h2, balance=self._balance)
        E, G = E2 @ E2, E2 @ G2 + G2
        mats = np.concatenate([E.ravel(order="F"), G.ravel(), E2.ravel(order="F"), G2.ravel()])
        dmats = None
        if derivatives:
            dE = dE2 @ E2 + E2 @ dE2
            dG = dE2 @ G2 + E2 @ dG2 + dG2
            dmats = (dE.reshape(p * n, n), dG[:, :, 0].T, dE2.reshape(p * n, n),
                     dG2[:, :, 0].T)
        self._mats_cache = (key, mats, dmats)
        return mats, dmats

    def outputs(self, theta, u) -> np.ndarray:
        """Noise-free outputs y_1..y_N of every model output: (N, ny)."""
        theta, u = self._args(theta, u)
        mats = self._matrices(theta, derivatives=False)[0]
        x = np.zeros(self.n)
        Y = []
        for ub in self._padded(u):
            yb, x = self._fast["sim"](ub, np.concatenate([x.ravel(), theta, mats]))
            Y.append(yb)
        return np.hstack(Y)[:, :self.N].T

    def outputs_and_sensitivity(self, theta, u, whiten: bool = False):
        """Outputs (N, ny) and measured-output sensitivities dy_k/dtheta (scaled): (N, m, p).

        The scaling is the predictor's (``relative``: columns times theta_i);
        ``whiten=True`` premultiplies by Sigma^-1/2 so that F = S^T S.
        """
        theta, u = self._args(theta, u)
        mats, dmats = self._matrices(theta, derivatives=True)
        c, K, n, p = len(self.measured), self.block, self.n, self.p
        E, G = mats[:n * n].reshape(n, n, order="F"), mats[n * n:n * n + n]
        E2 = mats[n * n + n:2 * n * n + n].reshape(n, n, order="F")
        G2 = mats[2 * n * n + n:]
        X = np.zeros((n, 1 + p))
        Y, S = [], []
        for ub in self._padded(u):
            yb, dyb, X = self._fast["jac"](ub, X, theta, E, G, E2, G2, *dmats)
            Y.append(yb)
            S.append(dyb.reshape(c, K, p).transpose(1, 0, 2))   # (c, K p): sample-major
        Y = np.hstack(Y)[:, :self.N].T
        S = np.concatenate(S)[:self.N]
        if self.scaling == "relative":
            S = S * theta
        if whiten:
            S = np.einsum("ij,kjp->kip", self.whitener, S)
        return Y, S

    def sensitivity(self, theta, u, whiten: bool = False) -> np.ndarray:
        """Measured-output sensitivities (N, m, p); see :meth:`outputs_and_sensitivity`."""
        return self.outputs_and_sensitivity(theta, u, whiten)[1]

    def fim(self, theta, u) -> np.ndarray:
        """Fisher information along the nonlinear trajectory, sum_k S_k^T Sigma^-1 S_k: (p, p)."""
        S = self.sensitivity(theta, u, whiten=True).reshape(-1, self.p)
        F = S.T @ S
        return 0.5 * (F + F.T)

    # ------------------------------------------------------------------ input Jacobian
    #: adjoint directions per call of the compiled adjoint recursion
    ROW_BATCH = 32

    def _rows_functions(self):
        """Three compiled functions for the input Jacobian's rows, built once per model and N:

        * ``states``: (u (1, N), z) -> x_1..x_N (n, N), the trajectory's states;
        * ``local``: the step's Jacobians at every sample, (x_0..x_(N-1), u, z) ->
          (Fx (n, n N), Fu (n, N), Hx (ny, n N), Hu (ny, N)) with
          ``x_(k+1) = F(x_k, u_k)``, ``y_k = H(x_(k+1), u_k)`` (Hu: the direct term);
        * ``adjoint``: the backward recursion over the samples (a ``mapaccum`` over the
          reversed sequences), (mu (n, B), Fx, Fu, Hx, Hu, W (ny, B) per sample) ->
          (mu_k, row_k (1, B)) with ``mu_(k+1) += W_k Hx_k``, ``row_k = mu_(k+1) Fu_k
          + W_k Hu_k``, ``mu_k = mu_(k+1) Fx_k``: reverse-mode AD of the trajectory,
          with the chain rule through the samples written out, so that one evaluation of
          the step Jacobians serves every row.
        """
        if self._rows_fun is None:
            n, p, N, ny, B = self.n, self.p, self.N, self.ny, self.ROW_BATCH
            step = self._step()
            nm = 2 * (n * n + n)
            z = ca.MX.sym("z", p + nm)
            o, parts = p, []
            for shape in ((n, n), (n, 1), (n, n), (n, 1)):
                k = shape[0] * shape[1]
                parts.append(ca.reshape(z[o:o + k], *shape))
                o += k
            U = ca.MX.sym("u", 1, N)
            X, _ = step.mapaccum("nl_trajectory", N)(ca.DM.zeros(n), U, z[:p], *parts)
            states = ca.Function("nl_states", [U, z], [X], ["u", "z"], ["x"])
            x, u = ca.MX.sym("x", n), ca.MX.sym("u")
            x1, _ = step(x, u, z[:p], *parts)
            # H's Jacobians are taken at x_(k+1): the mapped function gets the shifted states
            x1s = ca.MX.sym("x1", n)
            y1 = self.model.h(x1s, u, 0, z[:p])
            loc = ca.Function("nl_local", [x, x1s, u, z],
                              [ca.jacobian(x1, x), ca.jacobian(x1, u),
                               ca.jacobian(y1, x1s), ca.jacobian(y1, u)])
            Xp, Um = ca.MX.sym("xp", n, N), ca.MX.sym("um", 1, N)
            X1 = ca.MX.sym("x1n", n, N)
            mapped = loc.map(N)(Xp, X1, Um, ca.repmat(z, 1, N))
            local = ca.Function("nl_local_jacobians", [Xp, X1, Um, z], list(mapped),
                                ["x", "x1", "u", "z"], ["fx", "fu", "hx", "hu"])
            mu = ca.MX.sym("mu", B, n)
            Fx, Fu = ca.MX.sym("fx", n, n), ca.MX.sym("fu", n, 1)
            Hx, Hu = ca.MX.sym("hx", ny, n), ca.MX.sym("hu", ny, 1)
            Wk = ca.MX.sym("w", B, ny)
            mu1 = mu + ca.mtimes(Wk, Hx)
            row = ca.mtimes(mu1, Fu) + ca.mtimes(Wk, Hu)
            back = ca.Function("nl_adjoint_step", [mu, Fx, Fu, Hx, Hu, Wk],
                               [ca.mtimes(mu1, Fx), row])
            adjoint = back.mapaccum("nl_adjoint", N)
            self._rows_fun = {k: FastCall(compiled(f, self.compile)) for k, f in
                              (("states", states), ("local", local), ("adjoint", adjoint))}
        return self._rows_fun

    def input_jacobian_rows(self, theta, u, outputs, samples) -> np.ndarray:
        """Rows of the input Jacobian of the noise-free trajectory: (K, N).

        Row i is ``d y[samples[i]][outputs[i]] / d u``, the derivative of output
        ``outputs[i]`` (an index into the model's outputs) at sample ``samples[i]``
        (0-based: t = (samples[i] + 1) T) with respect to the inputs u_0..u_(N-1),
        by reverse-mode algorithmic differentiation of the integrating-factor
        scheme (exact for it): the step's Jacobians at every sample once, then one
        backward recursion per :data:`ROW_BATCH` rows.  The rows are causal:
        entries j > samples[i] are zero.
        """
        theta, u = self._args(theta, u)
        outputs = np.asarray(outputs, dtype=int).reshape(-1)
        samples = np.asarray(samples, dtype=int).reshape(-1)
        if outputs.shape != samples.shape:
            raise ValueError("outputs and samples must have the same length")
        if np.any((outputs < 0) | (outputs >= self.ny)) or \
                np.any((samples < 0) | (samples >= self.N)):
            raise ValueError("output or sample index out of range")
        f = self._rows_functions()
        n, N, ny, B = self.n, self.N, self.ny, self.ROW_BATCH
        zv = np.concatenate([theta, self._matrices(theta, derivatives=False)[0]])
        X = f["states"](u.reshape(1, -1), zv)[0]                     # x_1..x_N
        Xp = np.hstack([np.zeros((n, 1)), X[:, :-1]])                # x_0..x_(N-1)
        Fx, Fu, Hx, Hu = f["local"](Xp, X, u.reshape(1, -1), zv)
        # the recursion runs backwards: the per-sample blocks in reversed order
        rev = np.arange(N)[::-1]
        Fx_r = Fx.reshape(n, N, n)[:, rev].reshape(n, N * n, order="C")
        Fu_r, Hu_r = Fu[:, rev], Hu[:, rev]
        Hx_r = Hx.reshape(ny, N, n)[:, rev].reshape(ny, N * n, order="C")
        K = outputs.size
        rows = np.zeros((K, N))
        for start in range(0, K, B):            # batches of adjoint directions, not samples
            idx = np.arange(start, min(start + B, K))
            W = np.zeros((B, N, ny))                                  # seeds per sample
            W[np.arange(idx.size), N - 1 - samples[idx], outputs[idx]] = 1.0
            _, R = f["adjoint"](np.zeros((B, n)), Fx_r, Fu_r, Hx_r, Hu_r,
                                W.reshape(B, N * ny))
            rows[idx] = R[:idx.size, ::-1]
        return rows

