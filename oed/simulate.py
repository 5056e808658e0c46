"""The virtual subject ("truth"): nonlinear mechanics with an exact sensory delay.

The design and the estimator use the linearized closed loop with a Pade
approximant of the delay (:mod:`oed.model`, :mod:`oed.maps`).  Simulated
trials must not come from that model, so :class:`VirtualSubject` integrates

* the full nonlinear equations of motion of the seated-balance plant with the
  robot spring-damper closed (:attr:`oed.mechanics.Plant.eom`),
  ``x' = f(x, u, u_h)``, ``x = [a1, a2, a1', a2']``;
* the human feedback ``v(t) = K1 a1 + K2 a2 + K3 a1' + K4 a2'`` through an
  **exact** transport delay ``tau`` (not a Pade approximant);
* the muscle lag ``T_w u_h' = -u_h + v(t - tau) + w(t)``, ``w`` the optional
  human motor noise;

from rest upright (``x(0) = 0``, ``u_h(0) = 0``) with zero history
(``v(t) = 0`` for ``t < 0``).  The input ``u_k`` is held on
``[kT, (k+1)T)``; the outputs are sampled at ``t = kT``, ``k = 1..N``
(``y_k``, the indexing of :class:`oed.maps.ExperimentMaps`), and the measured
angles get i.i.d. sensor noise ``e_k ~ N(0, sigma^2 I)``.

Numerical method
----------------
Classical RK4 with a fixed step ``dt = T / substeps`` on the state
``[x, u_h]``.  ``substeps`` is chosen (unless given) as the smallest integer
with ``dt <= max_step`` (default 1 ms) for which ``tau / dt`` is an integer
(searched up to four times that count); then the delayed signal is needed
only at history grid points and step midpoints.  The history of ``v`` is
stored on the grid ``t_j = j dt`` together with its one-sided derivatives
``v'(t_j+)`` and ``v'(t_{j+1}-)`` (``v' = K f(x, u, u_h)``, one-sided
because ``x''`` jumps where ``u`` jumps, which is always at a grid point).
The delayed value at any RK4 stage time is the cubic Hermite interpolant of
that history on the grid interval containing it, exact at grid points and
``O(dt^4)`` in between, so the delay costs RK4 none of its order.  The three
stages of a step see ``v(t_n - tau)``, ``v(t_n + dt/2 - tau)`` (both middle
stages) and ``v(t_n + dt - tau)``.  If ``tau / dt`` is not an integer (an
explicit ``substeps`` or no suitable count), the same Hermite interpolation
is used at fractional positions; the method is then still consistent but the
delayed kinks of ``v`` fall inside steps and convergence in ``dt`` drops to
second order (a log message says so).

Implementation: one CasADi SX function advances one sample period
(``substeps`` RK4 steps unrolled, the delay line part of its state, theta
folded in as constants); a trial of ``N`` samples is that function iterated
by ``mapaccum`` (a compiled loop), built once per ``N`` and reused across
trials.

Motor noise, when on, is ``w(t) = w_k`` on ``[kT, (k+1)T)``,
``w_k ~ N(0, motor_noise^2)`` i.i.d. (Nm), entering the muscle lag after the
sensory delay (an efferent torque-command noise).  It is off by default.

Random numbers: ``numpy.random.default_rng(seed)``; the sensor noise (N, 2)
is drawn first, then the motor noise (N,) if ``motor_noise > 0``, so the
sensor noise of a seed does not depend on whether motor noise is on.  The
same seed gives bit-for-bit identical arrays.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .config import ModelConfig, PARAMETER_ORDER
from .mechanics import derive_plant

__all__ = ["VirtualSubject", "Trial", "choose_substeps", "STOP_ANGLE", "OUTPUTS"]

log = logging.getLogger(__name__)

#: The seat's mechanical stops (rad), shared/spec/study-priess2015.md.
STOP_ANGLE = 0.26
#: The columns of :attr:`Trial.clean` (same order as :data:`oed.model.OUTPUTS`).
OUTPUTS = ("a1", "a2", "delta", "u_h")

_IDX = {n: i for i, n in enumerate(PARAMETER_ORDER)}
_INT_TOL = 1e-9


def _is_integer(r: float) -> bool:
    return abs(r - round(r)) <= _INT_TOL * max(1.0, abs(r))


def choose_substeps(T: float, tau: float, max_step: float = 1e-3, search: int = 4) -> int:
    """Number of RK4 steps per sample period.

    Parameters
    ----------
    T : float
        Sample time (s).
    tau : float
        Transport delay (s).
    max_step : float
        Largest internal step ``dt = T / substeps`` (s).
    search : int
        Counts from ``m0 = ceil(T / max_step)`` to ``search * m0`` are tried.

    Returns
    -------
    int
        The smallest ``m >= m0`` with ``tau m / T`` an integer (the delay is a
        whole number of steps), or ``m0`` if there is none in the search range.
    """
    if not (T > 0 and max_step > 0 and tau > 0):
        raise ValueError(f"T, tau and max_step must be > 0, got {T!r}, {tau!r}, {max_step!r}")
    m0 = max(1, math.ceil(T / max_step - 1e-9))
    for m in range(m0, search * m0 + 1):
        if _is_integer(tau * m / T):
            return m
    log.info("no substep count in [%d, %d] makes tau = %g s a whole number of steps of "
             "T / m; using %d with interpolated fractional delay (second-order in dt)",
             m0, search * m0, tau, m0)
    return m0


def _hermite(s: float):
    """Cubic Hermite basis (h00, h10, h01, h11) at s in [0, 1]."""
    s2, s3 = s * s, s * s * s
    return (2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2)


def _stage_taps(r: float):
    """Interpolation recipes for the delayed signal at stage offsets c = 0, 1/2, 1.

    The delay is ``r`` steps. For each c the query point is ``n + c - r``; it
    lies on the grid interval ``[n + j, n + j + 1]`` with ``j = ceil(c - r) - 1``
    and local coordinate ``s = c - r - j`` in ``(0, 1]``. Returns
    ``[(j, (h00, h10, h01, h11)), ...]`` for c = 0, 1/2, 1.
    """
    taps = []
    for c in (0.0, 0.5, 1.0):
        q = c - r
        qi = round(q)
        if abs(q - qi) <= _INT_TOL * max(1.0, abs(q)):
            q = float(qi)
        j = math.ceil(q) - 1
        s = q - j
        taps.append((j, _hermite(s)))
    return taps


@dataclass
class Trial:
    """One simulated trial.

    Attributes
    ----------
    t : (N,) sample times kT, k = 1..N (s)
    u : (N,) input u_0..u_{N-1} (Nm), u_k held on [kT, (k+1)T)
    y : (N, 2) measured angles a1, a2 at t (rad), with sensor noise
    clean : (N, 4) noise-free a1, a2, delta = a2 - a1 (rad), u_h (Nm) at t
    sensor_noise : (N, 2) the e_k added to the angles (rad)
    motor_noise : (N,) the w_k added to the muscle input (Nm); zeros if off
    peak : (2,) max |a1|, max |a2| over the internal grid of the whole trial (rad)
    hit_stops : bool, max |a1| exceeded the seat's stops (the run is not clipped)
    finite : bool, the trajectory stayed finite
    seed : the seed or generator the noise came from
    seconds : wall time of the simulation (s)
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    clean: np.ndarray
    sensor_noise: np.ndarray
    motor_noise: np.ndarray
    peak: np.ndarray
    hit_stops: bool
    finite: bool
    seed: object = None
    seconds: float = 0.0

    @property
    def y_clean(self) -> np.ndarray:
        """Noise-free measured angles (N, 2)."""
        return self.clean[:, :2]


class VirtualSubject:
    """Nonlinear, exact-delay simulator of a seated subject on the robot.

    Parameters
    ----------
    model_cfg : ModelConfig
        Fixed parameters (and the box theta is checked against).
    theta : array_like (11,), optional
        True parameters in :data:`oed.config.PARAMETER_ORDER`; default nominal.
    T : float
        Sample time (s).
    sigma : float
        Sensor-noise standard deviation on both angles (rad); 0 gives clean y.
    motor_noise : float
        Standard deviation of the human motor noise w_k (Nm); 0 (off) by default.
    substeps : int, optional
        RK4 steps per sample; default :func:`choose_substeps` (T, tau, max_step).
    max_step : float
        Largest internal step when ``substeps`` is not given (s).
    stop_angle : float
        The seat's mechanical stops on |a1| (rad).

    Attributes
    ----------
    dt : float, internal step (s)
    delay_steps : float, tau / dt
    build_seconds : float, time spent building the CasADi sample function (s)

    Notes
    -----
    The method is described in the module docstring (:mod:`oed.simulate`).
    """

    def __init__(self, model_cfg: ModelConfig, theta=None, T: float = 0.1, *, sigma: float = 0.0,
                 motor_noise: float = 0.0, substeps: int | None = None, max_step: float = 1e-3,
                 stop_angle: float = STOP_ANGLE):
        t0 = time.perf_counter()
        theta = model_cfg.nominal if theta is None else theta
        self.theta = model_cfg.check_theta(theta, where="VirtualSubject theta")
        self.config = model_cfg
        self.T = float(T)
        if not (np.isfinite(self.T) and self.T > 0):
            raise ValueError(f"T must be > 0 (s), got {T!r}")
        self.sigma = self._nonneg("sigma", sigma)
        self.motor_noise = self._nonneg("motor_noise", motor_noise)
        self.stop_angle = float(stop_angle)
        self.tau = float(self.theta[_IDX["tau"]])
        self.T_w = float(self.theta[_IDX["T_w"]])
        if substeps is None:
            substeps = choose_substeps(self.T, self.tau, max_step)
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        self.substeps = int(substeps)
        self.dt = self.T / self.substeps
        r = self.tau / self.dt
        if _is_integer(r):
            r = float(round(r))
        else:
            log.info("tau / dt = %.6g is not an integer: fractional delay by Hermite "
                     "interpolation (second order in dt)", r)
        if r < 1.0:
            raise ValueError(f"the internal step dt = {self.dt:g} s must not exceed "
                             f"tau = {self.tau:g} s; increase substeps")
        self.delay_steps = r
        #: length of each history buffer (values, right and left derivatives)
        self.history = int(math.floor(r)) + 2
        self.n_state = 5 + 3 * self.history
        self._sample = self._build_sample()
        self._trials: dict[int, ca.Function] = {}
        self.build_seconds = time.perf_counter() - t0
        log.info("VirtualSubject: T=%g s, %d substeps (dt=%g s), tau=%g s = %g steps, "
                 "%d instructions per sample, built in %.3f s", self.T, self.substeps, self.dt,
                 self.tau, r, self._sample.n_instructions(), self.build_seconds)

    @classmethod
    def from_study(cls, study, theta=None, **kwargs) -> "VirtualSubject":
        """The virtual subject of a study: its model, T, sigma, motor noise and a1 stops."""
        opts = dict(sigma=study.sigma, motor_noise=study.trials.motor_noise,
                    stop_angle=study.design.output_limits["a1"])
        opts.update(kwargs)
        return cls(study.model, theta, study.T, **opts)

    @staticmethod
    def _nonneg(name, value) -> float:
        v = float(value)
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        return v

    # ------------------------------------------------------------------ CasADi
    def _build_sample(self) -> ca.Function:
        """One sample period: (state, u_k, w_k) -> (state', outputs (4,), peaks (2,))."""
        eom = derive_plant(self.config).eom
        th = self.theta
        K = [float(th[_IDX[k]]) for k in ("K1", "K2", "K3", "K4")]
        T_w, dt, m, B = self.T_w, self.dt, self.substeps, self.history
        taps = _stage_taps(self.delay_steps)

        S = ca.SX.sym("s", self.n_state)
        u = ca.SX.sym("u")
        w = ca.SX.sym("w")
        x = S[0:4]
        uh = S[4]
        # Python lists of SX scalars: the delay line is renamed, not copied, when shifted.
        V = [S[5 + i] for i in range(B)]                  # v at abs. n0-B .. n0-1
        DR = [S[5 + B + i] for i in range(B)]             # v'(t_j+), same indices
        DL = [S[5 + 2 * B + i] for i in range(B)]         # v'(t_j-), abs. n0-B+1 .. n0

        def kdot(z):
            return K[0] * z[0] + K[1] * z[1] + K[2] * z[2] + K[3] * z[3]

        def delayed(i, tap):
            """v at the stage time of step i (local), from the Hermite taps."""
            j, (h00, h10, h01, h11) = tap
            a = B + i + j                                 # list index of abs. n + j in V, DR
            terms = []
            for coef, val in ((h00, V[a]), (h01, V[a + 1]),
                              (h10 * dt, DR[a]), (h11 * dt, DL[a]),):
                if coef != 0.0:
                    terms.append(coef * val)
            # DL index: abs. n + j + 1 -> list index (n + j + 1) - (n0 - B + 1) = a
            out = terms[0]
            for t_ in terms[1:]:
                out = out + t_
            return out

        peak1 = ca.SX(0)
        peak2 = ca.SX(0)
        fx = eom(x, u, uh, th)
        for i in range(m):
            V.append(kdot(x))
            DR.append(kdot(fx))
            d0, dh, d1 = (delayed(i, tp) for tp in taps)
            k1x, k1h = fx, (-uh + d0 + w) / T_w
            x2, h2 = x + 0.5 * dt * k1x, uh + 0.5 * dt * k1h
            k2x, k2h = eom(x2, u, h2, th), (-h2 + dh + w) / T_w
            x3, h3 = x + 0.5 * dt * k2x, uh + 0.5 * dt * k2h
            k3x, k3h = eom(x3, u, h3, th), (-h3 + dh + w) / T_w
            x4, h4 = x + dt * k3x, uh + dt * k3h
            k4x, k4h = eom(x4, u, h4, th), (-h4 + d1 + w) / T_w
            x = x + dt / 6.0 * (k1x + 2 * k2x + 2 * k3x + k4x)
            uh = uh + dt / 6.0 * (k1h + 2 * k2h + 2 * k3h + k4h)
            fx = eom(x, u, uh, th)                        # k1 of the next step (same u)
            DL.append(kdot(fx))                           # v'(t_{n+1}-)
            peak1 = ca.fmax(peak1, ca.fabs(x[0]))
            peak2 = ca.fmax(peak2, ca.fabs(x[1]))
        S_next = ca.vertcat(x, uh, *V[-B:], *DR[-B:], *DL[-B:])
        y = ca.vertcat(x[0], x[1], x[1] - x[0], uh)
        return ca.Function("virtual_subject_sample", [S, u, w], [S_next, y, ca.vertcat(peak1, peak2)],
                           ["s", "u", "w"], ["s_next", "y", "peak"])

    def _trial_function(self, N: int) -> ca.Function:
        f = self._trials.get(N)
        if f is None:
            f = self._sample.mapaccum("virtual_subject_trial", N)
            self._trials[N] = f
        return f

    # ------------------------------------------------------------------ simulation
    def simulate_clean(self, u, motor=None):
        """Noise-free outputs for input u (N,) and an optional motor-noise sequence (N,).

        Returns
        -------
        clean : (N, 4)  a1, a2, delta, u_h at t = kT, k = 1..N
        peak : (2,)  max |a1|, max |a2| on the internal grid
        """
        u = np.asarray(u, dtype=float).reshape(-1)
        N = u.size
        if N < 1 or not np.all(np.isfinite(u)):
            raise ValueError("u must be a non-empty finite 1-D array (Nm)")
        w = np.zeros(N) if motor is None else np.asarray(motor, dtype=float).reshape(-1)
        if w.shape != (N,) or not np.all(np.isfinite(w)):
            raise ValueError(f"motor noise must be a finite array of N = {N} samples")
        f = self._trial_function(N)
        _, y, pk = f(np.zeros(self.n_state), u.reshape(1, N), w.reshape(1, N))
        clean = np.array(y).T
        peak = np.array(pk).max(axis=1)
        return clean, peak

    def simulate(self, u, seed=None, *, sigma: float | None = None,
                 motor_noise: float | None = None) -> Trial:
        """Simulate one trial.

        Parameters
        ----------
        u : array_like (N,)
            Input torques u_0..u_{N-1} (Nm), each held for one sample period.
        seed : int, SeedSequence or numpy Generator, optional
            Source of the noise (``numpy.random.default_rng(seed)``); a fixed
            seed reproduces the trial bit for bit.
        sigma, motor_noise : float, optional
            Override the subject's sensor and motor noise levels for this trial.

        Returns
        -------
        Trial
        """
        t0 = time.perf_counter()
        sigma = self.sigma if sigma is None else self._nonneg("sigma", sigma)
        motor_noise = self.motor_noise if motor_noise is None else self._nonneg("motor_noise",
                                                                                motor_noise)
        u = np.asarray(u, dtype=float).reshape(-1)
        N = u.size
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        e = sigma * rng.standard_normal((N, 2))
        w = motor_noise * rng.standard_normal(N) if motor_noise > 0 else np.zeros(N)
        clean, peak = self.simulate_clean(u, w)
        finite = bool(np.all(np.isfinite(clean)))
        hit = bool(not finite or peak[0] > self.stop_angle)
        if not finite:
            log.warning("virtual subject: the trajectory diverged (non-finite outputs)")
        elif hit:
            log.warning("virtual subject: |a1| reached %.3f rad, beyond the seat's stops at "
                        "%.3f rad (the simulation is not clipped; trial flagged)", peak[0],
                        self.stop_angle)
        y = clean[:, :2] + e
        return Trial(t=self.T * np.arange(1, N + 1), u=u.copy(), y=y, clean=clean,
                     sensor_noise=e, motor_noise=w, peak=peak, hit_stops=hit, finite=finite,
                     seed=seed, seconds=time.perf_counter() - t0)
