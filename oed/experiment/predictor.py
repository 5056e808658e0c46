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
``E_t = exp(A t)``, ``G_t = int_0^t exp(A s) ds B`` (the differentiable
:func:`oed.experiment.discretize.zoh`, evaluated once per theta for t = h and h / 2),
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

Sensitivities ``dy_k / dtheta`` are CasADi's forward-mode algorithmic
derivatives of the whole sampled trajectory (through the matrix exponentials
and the ``mapaccum`` over the samples): exact for the scheme, and checked
against finite differences in the tests.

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

from oed.experiment.discretize import balancing, zoh
from oed.fastcall import FastCall
from oed.experiment.maps import _noise_whitener, output_groups
from oed.model.closed_loop import ClosedLoopModel

__all__ = ["NonlinearPredictor", "cache_dir", "compiled", "compile_default", "lawson_rk4"]

log = logging.getLogger(__name__)

#: Default substeps per sample period (see the module docstring).
DEFAULT_SUBSTEPS = 2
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


def compiled(fun: ca.Function, enabled: bool = True) -> ca.Function:
    """``fun`` as compiled C, loaded from the cache (compiled and stored on a miss).

    Falls back to ``fun`` itself (CasADi's virtual machine) when ``enabled`` is
    false, no C compiler is found, or the compilation fails (logged).  The cache
    key is the SHA-256 of the generated source and the compiler flags; the
    library is written to a temporary name and renamed into place, so that
    concurrent processes never load a half-written file.
    """
    if not enabled:
        return fun
    cc = _compiler()
    if cc is None:
        log.warning("no C compiler found: the nonlinear predictor runs in CasADi's virtual "
                    "machine (slower); set CC or install gcc")
        return fun
    with tempfile.TemporaryDirectory(prefix="oed-cg-") as tmp:
        src = Path(tmp) / f"{fun.name()}.c"
        cg = ca.CodeGenerator(src.name, {"with_header": False})
        cg.add(fun)
        cg.generate(tmp + os.sep)
        code = src.read_bytes()
        key = hashlib.sha256(code + " ".join([cc, *_CFLAGS]).encode()).hexdigest()[:24]
        lib = cache_dir() / f"{fun.name()}-{key}.so"
        if not lib.exists():
            t0 = time.perf_counter()
            lib.parent.mkdir(parents=True, exist_ok=True)
            part = lib.with_name(f"{lib.name}.{os.getpid()}.part")
            try:
                subprocess.run([cc, *_CFLAGS, str(src), "-o", str(part), "-lm"], check=True,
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

    Attributes
    ----------
    groups : output groups (as the maps'); ``p``, ``n``, ``ny``
    build_seconds : time to build (and compile or load) the functions (s)
    """

    def __init__(self, model: ClosedLoopModel, N: int, T: float, sigma=1.0,
                 scaling: str = "relative", substeps: int = DEFAULT_SUBSTEPS,
                 compile: bool = True):
        t0 = time.perf_counter()
        if scaling not in ("relative", "none"):
            raise ValueError(f"scaling must be 'relative' or 'none', got {scaling!r}")
        if int(N) != N or N < 1:
            raise ValueError(f"N must be a positive integer, got {N!r}")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        self.model, self.N, self.T = model, int(N), float(T)
        self.scaling, self.substeps = scaling, int(substeps)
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
                                                   ("mats", self._mats),
                                                   ("mats0", self._mats0))}
        self.build_seconds = time.perf_counter() - t0
        log.info("nonlinear predictor: N=%d, %d substeps of %g s, built in %.2f s", self.N,
                 self.substeps, self.T / self.substeps, self.build_seconds)

    # ------------------------------------------------------------------ CasADi
    def _step(self) -> ca.Function:
        """One sample period: (x, u, theta, Eh, Gh, Eh2, Gh2) -> (x+, y+).

        An MX graph over one SX function of the remainder g (and one of the outputs), so
        that its derivatives call one generated derivative of g instead of inlining eight
        copies of it per sample: the compiled code stays small.
        """
        m = self.model
        n, p = self.n, self.p
        xs, ts = ca.SX.sym("x", n), ca.SX.sym("theta", p)
        us = ca.SX.sym("u")
        A, B = (ca.substitute(M, m.theta, ts) for M in (m.A, m.B))
        g = ca.Function("nl_remainder", [xs, us, ts],
                        [m.f(xs, us, 0, ts) - ca.mtimes(A, xs) - B * us])
        hy = ca.Function("nl_output", [xs, us, ts], [m.h(xs, us, 0, ts)])
        x, th = ca.MX.sym("x", n), ca.MX.sym("theta", p)
        u = ca.MX.sym("u")
        Eh, Eh2 = ca.MX.sym("Eh", n, n), ca.MX.sym("Eh2", n, n)
        Gh, Gh2 = ca.MX.sym("Gh", n), ca.MX.sym("Gh2", n)
        h = self.T / self.substeps
        xk = x
        for _ in range(self.substeps):
            xk = lawson_rk4(lambda xx: g(xx, u, th), xk, u, h, Eh, Gh, Eh2, Gh2)
        return ca.Function("nl_step", [x, u, th, Eh, Gh, Eh2, Gh2], [xk, hy(xk, u, th)])

    def _build(self):
        """Three functions: the ZOH matrices of the substeps and their theta-Jacobian (CasADi
        VM: a few dense matrix nodes), and the trajectory without and with its forward
        derivatives (to be compiled: only the sample loop, small C code).

        The trajectory takes the matrices as inputs, ``z = [theta; vec(Eh, Gh, Eh2, Gh2)]``,
        and its sensitivities are p forward directional derivatives seeded with
        ``[I_p; d vec(E, G) / d theta]``, i.e. the chain rule through the exponentials.
        """
        m, n, p, N = self.model, self.n, self.p, self.N
        step = self._step()
        acc = step.mapaccum("nl_trajectory", N)
        th = ca.MX.sym("theta", p)
        A, B = m.ss(th)[:2]
        h = self.T / self.substeps
        A0, B0, _, _ = m.matrices()
        Eh, Gh = zoh(A, B, h, balance=balancing(A0, B0, h))
        Eh2, Gh2 = zoh(A, B, 0.5 * h, balance=balancing(A0, B0, 0.5 * h))
        mats = ca.vertcat(ca.vec(Eh), Gh, ca.vec(Eh2), Gh2)
        nm = mats.numel()
        self._mats = ca.Function("nl_mats", [th], [mats, ca.jacobian(mats, th)],
                                 ["theta"], ["m", "dm"])
        # the matrices alone (a fifth of the cost: the trajectory needs no Jacobian of them)
        self._mats0 = ca.Function("nl_mats0", [th], [mats], ["theta"], ["m"])
        z = ca.MX.sym("z", p + nm)
        U = ca.MX.sym("u", 1, N)
        tz, mz = z[:p], z[p:]
        o = 0
        parts = []
        for shape in ((n, n), (n, 1), (n, n), (n, 1)):
            k = shape[0] * shape[1]
            parts.append(ca.reshape(mz[o:o + k], *shape))
            o += k
        _, Y = acc(ca.DM.zeros(n), U, tz, *parts)              # Y: (ny, N)
        Ym = Y[self.measured, :]
        seeds = ca.MX.sym("seeds", p + nm, p)
        dY = ca.jtimes(ca.vec(Ym), z, seeds)                   # (m N, p), vec column-major
        sim = ca.Function("nl_sim", [U, z], [Y], ["u", "z"], ["y"])
        jac = ca.Function("nl_sim_jac", [U, z, seeds], [Y, dY], ["u", "z", "seeds"],
                          ["y", "dy"])
        return sim, jac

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
        """vec(Eh, Gh, Eh2, Gh2) at theta and, if asked, its theta-Jacobian; the last
        theta's are kept (a fit evaluates the trajectory and then its Jacobian there)."""
        key = theta.tobytes()
        cached = self._mats_cache
        if cached is not None and cached[0] == key and (cached[2] is not None
                                                         or not derivatives):
            return cached[1], cached[2]
        if derivatives:
            mats, dmats = self._fast["mats"](theta)
        else:
            mats, dmats = self._fast["mats0"](theta)[0], None
        mats = mats.ravel()
        self._mats_cache = (key, mats, dmats)
        return mats, dmats

    def outputs(self, theta, u) -> np.ndarray:
        """Noise-free outputs y_1..y_N of every model output: (N, ny)."""
        theta, u = self._args(theta, u)
        mats = self._matrices(theta, derivatives=False)[0]
        return self._fast["sim"](u, np.concatenate([theta, mats]))[0].T

    def outputs_and_sensitivity(self, theta, u, whiten: bool = False):
        """Outputs (N, ny) and measured-output sensitivities dy_k/dtheta (scaled): (N, m, p).

        The scaling is the predictor's (``relative``: columns times theta_i);
        ``whiten=True`` premultiplies by Sigma^-1/2 so that F = S^T S.
        """
        theta, u = self._args(theta, u)
        mats, dmats = self._matrices(theta, derivatives=True)
        seeds = np.vstack([np.eye(self.p), dmats])
        Y, dY = self._fast["jac"](u, np.concatenate([theta, mats]), seeds)
        Y = Y.T
        c = len(self.measured)
        S = dY.reshape(self.N, c, self.p)        # vec of (c, N): index j + c k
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
