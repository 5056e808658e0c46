"""The virtual subject ("truth"): a model's nonlinear closed loop with an exact sensory delay.

The design and the estimator use the linearized closed loop with a Pade
approximant of each delay (:mod:`oed.model.closed_loop`, :mod:`oed.experiment.maps`).  Simulated
trials must not come from that model, so :class:`VirtualSubject` integrates
the model file's closed loop with every delay block cut open
(:attr:`oed.model.closed_loop.ClosedLoopModel.cut`):

* the full nonlinear equations of motion of the mechanics and every other
  block, ``x' = f(x, u, w, d)``;
* each delay block's output ``d(t) = v(t - tau)``, with its input ``v(x, u)``
  delayed **exactly** (not a Pade approximant);
* ``w``, the optional human motor noise, added to the model's
  ``motor_noise.signal`` (for seated balance: after the sensory delay, at the
  muscle input);

from rest (``x(0) = 0``) with zero history (``v(t) = 0`` for ``t < 0``).
The input ``u_k`` is held on ``[kT, (k+1)T)``; the outputs are sampled at
``t = kT``, ``k = 1..N`` (``y_k``, the indexing of
:class:`oed.experiment.maps.ExperimentMaps`), and the measured outputs get i.i.d.
sensor noise ``e_k ~ N(0, diag(sigma^2))``.

Numerical method
----------------
Classical RK4 with a fixed step ``dt = T / substeps`` on the state
``x``.  ``substeps`` is chosen (unless given) as the smallest integer
with ``dt <= max_step`` (default 1 ms) for which every ``tau / dt`` is an
integer (searched up to four times that count); then the delayed signal is needed
only at history grid points and step midpoints.  The history of ``v`` is
stored on the grid ``t_j = j dt`` as one-sided values and derivatives
``v(t_j+), v'(t_j+)`` and ``v(t_j-), v'(t_j-)`` (``v' = dv/dx f``, by AD;
one-sided because ``x''`` jumps where ``u`` jumps, which is always at a grid
point, and ``v`` itself jumps there when the delay input has feedthrough of
``u``, as the standing model's sensed tilt does).
The delayed value at any RK4 stage time is the cubic Hermite interpolant of
that history on the grid interval containing it (from the right limit at its
left end to the left limit at its right end), exact at grid points and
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
trials. With ``compile=True`` the sample function is generated as C and compiled
once (``-O0``: about a second for the seated model, cached like the nonlinear
predictor's libraries under ``$OED_CACHE``); a trial then takes about 8 ms instead of
21 ms at N = 300. The C code performs the virtual machine's operations in its order
(no contraction into fused multiply-adds), so the trials are the same to the bit; it
pays for a subject simulated a hundred times or more (the trials stage, a design's
checks), not for one simulated a few times.

Motor noise, when on, is ``w(t) = w_k`` on ``[kT, (k+1)T)`` (in the unit of the
model's motor-noise signal), added to that signal: ``w_k ~ N(0, motor_noise^2)``
i.i.d. for a number, or the white or low-passed sequence of a
:class:`oed.experiment.noise.MotorNoise` (its spectral density fixes the
per-sample level at any T).  It is off by default.

Random numbers: ``numpy.random.default_rng(seed)``; the sensor noise (N, m)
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

from oed.experiment.noise import MotorNoise
from oed.experiment.predictor import compile_default, compiled
from oed.model.closed_loop import ClosedLoopModel, build_model

__all__ = ["VirtualSubject", "Trial", "choose_substeps"]

log = logging.getLogger(__name__)

#: Compiler flags of the sample function: no optimization (the unrolled function has tens
#: of thousands of operations; -O0 compiles it in about a second, -O1 in about five for
#: twice the speed) and no floating-point contraction, so the C code rounds exactly as the
#: virtual machine does.
SUBJECT_CFLAGS = ["-O0", "-fPIC", "-shared", "-ffp-contract=off"]

_INT_TOL = 1e-9


def _is_integer(r: float) -> bool:
    return abs(r - round(r)) <= _INT_TOL * max(1.0, abs(r))


def choose_substeps(T: float, tau, max_step: float = 1e-3, search: int = 4) -> int:
    """Number of RK4 steps per sample period.

    Parameters
    ----------
    T : float
        Sample time (s).
    tau : float or sequence of float
        Transport delay(s) (s).
    max_step : float
        Largest internal step ``dt = T / substeps`` (s).
    search : int
        Counts from ``m0 = ceil(T / max_step)`` to ``search * m0`` are tried.

    Returns
    -------
    int
        The smallest ``m >= m0`` with every ``tau m / T`` an integer (each delay
        a whole number of steps), or ``m0`` if there is none in the search range.
    """
    taus = np.atleast_1d(np.asarray(tau, dtype=float))
    if not (T > 0 and max_step > 0 and np.all(taus > 0)):
        raise ValueError(f"T, tau and max_step must be > 0, got {T!r}, {tau!r}, {max_step!r}")
    m0 = max(1, math.ceil(T / max_step - 1e-9))
    for m in range(m0, search * m0 + 1):
        if all(_is_integer(t * m / T) for t in taus):
            return m
    log.info("no substep count in [%d, %d] makes tau = %s s a whole number of steps of "
             "T / m; using %d with interpolated fractional delay (second-order in dt)",
             m0, search * m0, taus.tolist(), m0)
    return m0


def _hermite(s: float):
    """Cubic Hermite basis (h00, h10, h01, h11) at s in [0, 1]."""
    s2, s3 = s * s, s * s * s
    return (2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2)


def _stage_taps(r: float):
    """Interpolation recipes for the delayed signal at stage offsets c = 0, 1/2, 1.

    The delay is ``r`` steps. For each c the query point is ``n + c - r``; it
    lies on the grid interval ``[n + j, n + j + 1]`` with local coordinate
    ``s = c - r - j``.  The delayed signal may jump at grid points (a delay
    input with feedthrough of the held input), and a step's stages see it on
    the open interval, so the first stage takes the right limit
    (``j = floor(c - r)``, ``s`` in ``[0, 1)``) and the others the left limit
    (``j = ceil(c - r) - 1``, ``s`` in ``(0, 1]``); for a continuous signal the
    two agree.  Returns ``[(j, (h00, h10, h01, h11)), ...]`` for c = 0, 1/2, 1.
    """
    taps = []
    for c in (0.0, 0.5, 1.0):
        q = c - r
        qi = round(q)
        if abs(q - qi) <= _INT_TOL * max(1.0, abs(q)):
            q = float(qi)
        j = math.floor(q) if c == 0.0 else math.ceil(q) - 1
        s = q - j
        taps.append((j, _hermite(s)))
    return taps


@dataclass
class Trial:
    """One simulated trial (m measured outputs, ny outputs, s outputs with stops).

    Attributes
    ----------
    t : (N,) sample times kT, k = 1..N (s)
    u : (N,) input u_0..u_{N-1} (the model's input unit), u_k held on [kT, (k+1)T)
    y : (N, m) measured outputs at t, with sensor noise
    clean : (N, ny) noise-free outputs at t (every model output, in model order)
    sensor_noise : (N, m) the e_k added to the measured outputs
    motor_noise : (N,) the w_k added to the motor-noise signal; zeros if off
    peak : (s,) max |y| over the internal grid of the whole trial, for each output
        with mechanical stops (``VirtualSubject.stop_outputs``)
    hit_stops : bool, an output passed its stops (the run is not clipped)
    finite : bool, the trajectory stayed finite
    seed : the seed or generator the noise came from
    seconds : wall time of the simulation (s)
    measured_index : indices of the measured outputs in ``clean``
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
    measured_index: tuple = (0, 1)

    @property
    def y_clean(self) -> np.ndarray:
        """Noise-free measured outputs (N, m)."""
        return self.clean[:, list(self.measured_index)]


class VirtualSubject:
    """Nonlinear, exact-delay simulator of a subject (any model file).

    Parameters
    ----------
    model_cfg : ModelConfig
        The model (the box theta is checked against), or an already built
        :class:`~oed.model.closed_loop.ClosedLoopModel` of it.
    theta : array_like (p,), optional
        True parameters, in the model's order; default nominal.
    T : float
        Sample time (s).
    sigma : float or array_like (m,)
        Sensor-noise standard deviation of each measured output; 0 gives clean y.
    motor_noise : float or MotorNoise
        Standard deviation of white held motor noise w_k, or its spectral model;
        0 (off) by default.
    substeps : int, optional
        RK4 steps per sample; default :func:`choose_substeps` (T, taus, max_step).
    max_step : float
        Largest internal step when ``substeps`` is not given (s).
    compile : bool
        Run the sample function as compiled C (module docstring; unless
        ``OED_COMPILE=0`` or no C compiler is found): the same trials, faster, after a
        compilation of about a second per theta.

    Attributes
    ----------
    dt : float, internal step (s)
    delay_steps : (n_delays,) tau / dt
    stop_outputs : names of the outputs with mechanical stops; ``stops`` their limits
    build_seconds : float, time spent building the CasADi sample function (s)

    Notes
    -----
    The method is described in the module docstring (:mod:`oed.experiment.subject`).
    """

    def __init__(self, model_cfg, theta=None, T: float = 0.1, *, sigma=0.0,
                 motor_noise: float = 0.0, substeps: int | None = None, max_step: float = 1e-3,
                 compile: bool = False):
        t0 = time.perf_counter()
        model = model_cfg if isinstance(model_cfg, ClosedLoopModel) else build_model(model_cfg)
        self.model = model
        self.config = model.config
        theta = self.config.nominal if theta is None else theta
        self.theta = self.config.check_theta(theta, where="VirtualSubject theta")
        self.T = float(T)
        if not (np.isfinite(self.T) and self.T > 0):
            raise ValueError(f"T must be > 0 (s), got {T!r}")
        self.measured_index = model.measured_index
        self.sigma = self._sigma(sigma)
        self.motor = self._motor(motor_noise)
        #: the per-sample standard deviation of the held motor noise (0: off)
        self.motor_noise = 0.0 if self.motor is None else self.motor.std(self.T)
        if self.motor is not None and self.config.motor_noise_signal is None:
            raise ValueError(f"model {self.config.name!r} names no motor_noise signal")
        self.stop_outputs = tuple(self.config.stops)
        self.stops = np.array(list(self.config.stops.values()))
        self._stop_index = [model.outputs.index(n) for n in self.stop_outputs]
        self.taus = np.array(model.cut.tau(self.theta)).reshape(-1)
        if substeps is None:
            substeps = choose_substeps(self.T, self.taus, max_step)   # no delay: T / max_step
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        self.substeps = int(substeps)
        self.dt = self.T / self.substeps
        r = self.taus / self.dt
        for i, ri in enumerate(r):
            if _is_integer(ri):
                r[i] = float(round(ri))
            else:
                log.info("tau / dt = %.6g is not an integer: fractional delay by Hermite "
                         "interpolation (second order in dt)", ri)
        if np.any(r < 1.0):
            raise ValueError(f"the internal step dt = {self.dt:g} s must not exceed "
                             f"tau = {self.taus.min():g} s; increase substeps")
        self.delay_steps = r
        #: length of each delay's history buffers (one-sided values and derivatives)
        self.history = [int(math.floor(ri)) + 2 for ri in r]
        self.nx = len(model.cut.states)
        self.n_state = self.nx + 4 * sum(self.history)
        self._sample = self._build_sample()
        self.compile = bool(compile)
        self._fast = None                   # the compiled sample function, on first use
        self._trials: dict[int, ca.Function] = {}
        self.build_seconds = time.perf_counter() - t0
        log.info("VirtualSubject: T=%g s, %d substeps (dt=%g s), tau=%s s = %s steps, "
                 "%d instructions per sample, built in %.3f s", self.T, self.substeps, self.dt,
                 self.taus.tolist(), r.tolist(), self._sample.n_instructions(),
                 self.build_seconds)

    @classmethod
    def from_study(cls, study, theta=None, **kwargs) -> "VirtualSubject":
        """The virtual subject of a study: its model, T, sigma and motor noise."""
        opts = dict(sigma=study.sigma, motor_noise=study.motor or 0.0)
        opts.update(kwargs)
        return cls(study.model, theta, study.T, **opts)

    def _motor(self, value) -> "MotorNoise | None":
        """A MotorNoise (or None: off) from a MotorNoise, None or a per-sample std."""
        if value is None:
            return None
        m = value if isinstance(value, MotorNoise) else \
            MotorNoise.from_std(self._nonneg("motor_noise", value), self.T)
        return m if m.psd > 0 else None

    @staticmethod
    def _nonneg(name, value) -> float:
        v = float(value)
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        return v

    def _sigma(self, sigma) -> np.ndarray:
        m = len(self.measured_index)
        s = np.broadcast_to(np.asarray(sigma, dtype=float), (m,)).copy() \
            if np.ndim(sigma) == 0 or np.size(sigma) == m else None
        if s is None or not np.all(np.isfinite(s) & (s >= 0)):
            raise ValueError(f"sigma must be {m} finite number(s) >= 0, got {sigma!r}")
        return s

    # ------------------------------------------------------------------ CasADi
    def _history_lines(self, S) -> tuple[list, list, list, list]:
        """The delay lines in the sample's state ``S`` (SX, (n_state,)).

        Per delay, Python lists of SX scalars (the delay line is renamed, not copied):
        ``V``, ``DR`` the right limits v(t_j+), v'(t_j+) at abs. n0-B .. n0-1, ``VL``,
        ``DL`` the left limits v(t_j-), v'(t_j-) at abs. n0-B+1 .. n0.
        """
        V, DR, VL, DL = [], [], [], []
        off = self.nx
        for B in self.history:
            V.append([S[off + i] for i in range(B)])              # v(t_j+)
            DR.append([S[off + B + i] for i in range(B)])         # v'(t_j+)
            VL.append([S[off + 2 * B + i] for i in range(B)])     # v(t_j-)
            DL.append([S[off + 3 * B + i] for i in range(B)])     # v'(t_j-)
            off += 4 * B
        return V, DR, VL, DL

    def _next_state(self, x, V, DR, VL, DL):
        """The state after the sample: x (nx,) and the last B entries of each delay line."""
        hist = []
        for k, B in enumerate(self.history):
            hist += [*V[k][-B:], *DR[k][-B:], *VL[k][-B:], *DL[k][-B:]]
        return ca.vertcat(x, *hist)

    def _build_sample(self) -> ca.Function:
        """One sample period: (state, u_k, w_k) -> (state', outputs (ny,), peaks (s,))."""
        cut = self.model.cut
        th = ca.DM(self.theta)
        dt, m, nx = self.dt, self.substeps, self.nx
        nd = len(self.history)
        taps = [_stage_taps(float(r)) for r in self.delay_steps]

        S = ca.SX.sym("s", self.n_state)
        u = ca.SX.sym("u")
        w = ca.SX.sym("w")
        x = S[0:nx]
        V, DR, VL, DL = self._history_lines(S)

        xs = ca.SX.sym("xs", nx)
        xd = ca.SX.sym("xd", nx)
        zd = ca.DM.zeros(nd)
        v_expr = cut.v(xs, u, w, zd, th)
        vfun = ca.Function("v", [xs, u, w], [v_expr])
        vdot = ca.Function("vdot", [xs, u, w, xd], [ca.jtimes(v_expr, xs, xd)])

        def dvec(dd):
            return ca.vertcat(*dd) if nd else zd

        def f(xx, dd):
            return cut.f(xx, u, w, dvec(dd), th)

        def delayed(k, i, tap):
            """Delayed input of delay k at the stage time of step i, by Hermite taps."""
            j, (h00, h10, h01, h11) = tap
            B = self.history[k]
            a = B + i + j                                 # list index of abs. n + j
            out = None
            # V, DR at list index a: abs. n + j (right limits); VL, DL at list index a:
            # abs. n + j + 1 (left limits)
            for coef, val in ((h00, V[k][a]), (h01, VL[k][a]),
                              (h10 * dt, DR[k][a]), (h11 * dt, DL[k][a])):
                if coef != 0.0:
                    out = coef * val if out is None else out + coef * val
            return out

        # a delay input with feedthrough of u or w jumps at grid points: then the first
        # stage of every step needs the delayed signal's right limit, not the last stage's
        # left limit of the step before
        jumps = nd > 0 and bool(ca.depends_on(v_expr, ca.vertcat(u, w)))
        peaks = [ca.SX(0) for _ in self._stop_index]
        d1 = []
        fx = None
        for i in range(m):
            if fx is None or jumps:
                fx = f(x, [delayed(k, i, taps[k][0]) for k in range(nd)])
            vi = vfun(x, u, w)
            dvi = vdot(x, u, w, fx)
            for k in range(nd):
                V[k].append(vi[k])
                DR[k].append(dvi[k])
            dh = [delayed(k, i, taps[k][1]) for k in range(nd)]
            d1 = [delayed(k, i, taps[k][2]) for k in range(nd)]
            k1 = fx
            k2 = f(x + 0.5 * dt * k1, dh)
            k3 = f(x + 0.5 * dt * k2, dh)
            k4 = f(x + dt * k3, d1)
            x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            fx = f(x, d1)            # v'(t_{n+1}-); and k1 of the next step if v is continuous
            vl = vfun(x, u, w)                            # v(t_{n+1}-)
            dvl = vdot(x, u, w, fx)                       # v'(t_{n+1}-)
            for k in range(nd):
                VL[k].append(vl[k])
                DL[k].append(dvl[k])
            if peaks:
                yi = cut.y(x, u, w, dvec(d1), th)
                peaks = [ca.fmax(p, ca.fabs(yi[j])) for p, j in zip(peaks, self._stop_index)]
        S_next = self._next_state(x, V, DR, VL, DL)
        y = cut.y(x, u, w, dvec(d1), th)
        pk = ca.vertcat(*peaks) if peaks else ca.SX(0, 1)
        return ca.Function("virtual_subject_sample", [S, u, w], [S_next, y, pk],
                           ["s", "u", "w"], ["s_next", "y", "peak"])

    def _trial_function(self, N: int) -> ca.Function:
        f = self._trials.get(N)
        if f is None:
            sample = self._sample
            if self.compile:
                if self._fast is None:
                    self._fast = compiled(self._sample, compile_default(), SUBJECT_CFLAGS)
                sample = self._fast
            f = sample.mapaccum("virtual_subject_trial", N)
            self._trials[N] = f
        return f

    # ------------------------------------------------------------------ simulation
    def simulate_clean(self, u, motor=None, per_interval: bool = False):
        """Noise-free outputs for input u (N,) and an optional motor-noise sequence (N,).

        Returns
        -------
        clean : (N, ny)  every model output at t = kT, k = 1..N
        peak : (s,)  max |y| on the internal grid of each output with stops; with
            ``per_interval``, (s, N): column k is the max over ((k)T, (k+1)T], the
            interval that ends at sample k + 1 (row k of ``clean``)
        """
        u = np.asarray(u, dtype=float).reshape(-1)
        N = u.size
        if N < 1 or not np.all(np.isfinite(u)):
            raise ValueError("u must be a non-empty finite 1-D array")
        w = np.zeros(N) if motor is None else np.asarray(motor, dtype=float).reshape(-1)
        if w.shape != (N,) or not np.all(np.isfinite(w)):
            raise ValueError(f"motor noise must be a finite array of N = {N} samples")
        f = self._trial_function(N)
        _, y, pk = f(np.zeros(self.n_state), u.reshape(1, N), w.reshape(1, N))
        clean = np.array(y).T
        pk = np.array(pk)
        if per_interval:
            return clean, pk.reshape(len(self._stop_index), N)
        peak = pk.max(axis=1) if pk.size else np.zeros(0)
        return clean, peak

    def simulate(self, u, seed=None, *, sigma=None, motor_noise: float | None = None) -> Trial:
        """Simulate one trial.

        Parameters
        ----------
        u : array_like (N,)
            Inputs u_0..u_{N-1}, each held for one sample period.
        seed : int, SeedSequence or numpy Generator, optional
            Source of the noise (``numpy.random.default_rng(seed)``); a fixed
            seed reproduces the trial bit for bit.
        sigma, motor_noise : optional
            Override the subject's sensor and motor noise for this trial (a per-sample
            std or a :class:`oed.experiment.noise.MotorNoise`).

        Returns
        -------
        Trial
        """
        t0 = time.perf_counter()
        sigma = self.sigma if sigma is None else self._sigma(sigma)
        motor = self.motor if motor_noise is None else self._motor(motor_noise)
        u = np.asarray(u, dtype=float).reshape(-1)
        N = u.size
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        e = sigma * rng.standard_normal((N, sigma.size))
        w = motor.sequence(rng.standard_normal(N), self.T) if motor is not None else np.zeros(N)
        clean, peak = self.simulate_clean(u, w)
        finite = bool(np.all(np.isfinite(clean)))
        over = peak > self.stops
        hit = bool(not finite or over.any())
        if not finite:
            log.warning("virtual subject: the trajectory diverged (non-finite outputs)")
        elif hit:
            i = int(np.argmax(over))
            log.warning("virtual subject: |%s| reached %.4g, beyond its stops at %.4g (the "
                        "simulation is not clipped; trial flagged)", self.stop_outputs[i],
                        peak[i], self.stops[i])
        y = clean[:, list(self.measured_index)] + e
        return Trial(t=self.T * np.arange(1, N + 1), u=u.copy(), y=y, clean=clean,
                     sensor_noise=e, motor_noise=w, peak=peak, hit_stops=hit, finite=finite,
                     seed=seed, seconds=time.perf_counter() - t0,
                     measured_index=self.measured_index)
