"""Output limits on the nonlinear subject: the check and the first-order row correction.

The design's output-limit rows are linear in u through the Toeplitz part of
the linearized Pade closed loop (:class:`oed.design.constraints.OutputLimit`).  The
virtual subject is the model's *nonlinear* closed loop with the exact delay
(:class:`oed.experiment.subject.VirtualSubject`), and at the amplitudes of an optimal
input the two differ by a few mrad -- enough for a design that meets its
limits on the linear model to pass the seat's mechanical stops.

:class:`NonlinearOutputs` evaluates, for an input u (N,), the noise-free
nonlinear closed loop at the design theta (one compiled ``mapaccum``, built
once per design and reused) and gives

* the exact check: for every limited output the largest |y| at the samples
  and, for outputs with mechanical stops, on the simulator's internal grid
  (``peak``), against the effective limit ``limit - margin``;
* the correction of the QP rows about the current iterate u_bar: each linear
  row is shifted by the nonlinear-minus-linear difference at u_bar,

      y_nl(u_bar + d) ~ G (u_bar + d) + [y_nl(u_bar) - G u_bar],

  for outputs with stops, the row of sample k takes the trajectory's extreme
  over the interval that ends at k (what the samples do not see);
  the correction is exact at d = 0, so the current iterate stays feasible in
  the QP, and first order in d.

The successive QP (:mod:`.scp`) accepts a step only if this check passes;
otherwise it halves the radius and tightens the offending output's rows by
the violation it saw (a back-off that absorbs the first-order error of the
shift, as gamma does for the autocorrelation band).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from oed.experiment.predictor import DEFAULT_SUBSTEPS, NonlinearPredictor, compile_default
from oed.experiment.subject import VirtualSubject

__all__ = ["NonlinearOutputs", "NonlinearState", "SCREEN_FACTOR", "ROW_GAMMA", "jacobian_engine"]

log = logging.getLogger(__name__)

#: The QP's nonlinear output rows aim at ``limit (1 - ROW_GAMMA)``, the check
#: accepts up to ``limit``: the room absorbs the first-order error of the
#: shifted rows (the nonlinear loop's Jacobian is not the linear G), so that an
#: iterate never sits exactly on a limit it cannot move along (the role gamma
#: plays for the autocorrelation band).
ROW_GAMMA = 1e-3

#: With the nonlinear check, an output limit is screened out for good only if
#: SCREEN_FACTOR times its worst linear |y| over the input box stays inside the
#: limit (the nonlinear loop may exceed the linear worst case).
SCREEN_FACTOR = 2.0


@dataclass
class NonlinearState:
    """The nonlinear outputs at one input.

    Attributes
    ----------
    y : dict name -> (N,) nonlinear output at the samples t = kT, k = 1..N (output unit)
    peak : dict name -> float, max |y| on the samples and, for outputs with
        stops, on the simulator's internal grid (output unit)
    finite : bool, the trajectory stayed finite
    """

    y: dict
    peak: dict
    finite: bool
    samples: dict | None = None


#: one predictor per (model file, N, T): its compiled row-Jacobian function serves every
#: theta (the design's, each robust sample's, each safety-cover subject's), so it is built
#: and compiled once, whichever of the closed loops built from that model file asks for it
_ENGINES: dict = {}


def jacobian_engine(model, N: int, T: float) -> NonlinearPredictor:
    """The :class:`~oed.experiment.predictor.NonlinearPredictor` that differentiates the
    limited outputs of ``model`` (a ClosedLoopModel) at N samples of T s, built once per
    model configuration (closed loops built from the same ModelConfig share it)."""
    config = model.config
    key = (id(config), int(N), float(T))
    hit = _ENGINES.get(key)
    if hit is None or hit[0] is not config:
        hit = (config, NonlinearPredictor(model, int(N), float(T), substeps=DEFAULT_SUBSTEPS,
                                          compile=compile_default()))
        _ENGINES[key] = hit
    return hit[1]


def _extreme_position(samples, extreme, idx) -> np.ndarray:
    """Where in the interval (k - 1, k] the extreme of row k lies: w = (t* - t_(k-1)) / T.

    The parabola with vertex value P = |extreme_k| through the end samples y_(k-1),
    y_k (signed along the extreme, ``e = sign(extreme) y``) has its vertex at
    ``w = sqrt(P - e_(k-1)) / (sqrt(P - e_(k-1)) + sqrt(P - e_k))`` (y_(-1) = 0, the
    subject at rest).  (K,) in [0, 1].
    """
    idx = np.asarray(idx, dtype=int)
    s = np.sign(extreme[idx])
    P = np.abs(extreme[idx])
    before = np.where(idx > 0, samples[np.maximum(idx - 1, 0)], 0.0)
    a = np.sqrt(np.maximum(P - s * before, 0.0))
    b = np.sqrt(np.maximum(P - s * samples[idx], 0.0))
    total = a + b
    return np.where(total > 0.0, a / np.where(total > 0.0, total, 1.0), 1.0)


class NonlinearOutputs:
    """The design's limited outputs on the noise-free nonlinear closed loop.

    Parameters
    ----------
    model : ModelConfig or ClosedLoopModel
        The study's model.
    theta : (p,) array
        The design theta (the model's order).
    T : float
        Sample time (s).
    limits : dict name -> float
        Effective output limits (``limit - margin``, in the output's unit).
    compile : bool
        Simulate with the virtual subject's compiled sample function (the same outputs
        to the bit, about 2.7 times faster, after about a second's compilation per
        theta; :class:`oed.experiment.subject.VirtualSubject`).

    Attributes
    ----------
    subject : VirtualSubject (sigma = 0), built once
    evaluations : int, nonlinear simulations run
    seconds : float, wall time spent in them (s)
    """

    def __init__(self, model, theta, T: float, limits: dict, compile: bool = False):
        t0 = time.perf_counter()
        self.subject = VirtualSubject(model, theta, T, sigma=0.0, compile=compile)
        outputs = list(self.subject.model.outputs)
        self.limits = {k: float(v) for k, v in limits.items()}
        self.index = {k: outputs.index(k) for k in self.limits}
        stops = list(self.subject.stop_outputs)
        self.peak_index = {k: stops.index(k) for k in self.limits if k in stops}
        self.theta = np.asarray(theta, dtype=float).reshape(-1)
        self.T = float(T)
        self.evaluations = 0
        self.seconds = 0.0
        self.jacobian_rows = 0
        self.jacobian_seconds = 0.0
        self.build_seconds = time.perf_counter() - t0

    def evaluate(self, u) -> NonlinearState:
        """Simulate u (N,) (Nm) and collect every limited output; see :class:`NonlinearState`.

        For an output with stops, ``y`` is its *interval* value: at sample k the
        signed extreme of the trajectory over the interval that ends there (the
        internal-grid peak, with the sign of the larger end sample), so that each
        QP row is shifted by what happens between the samples next to it, not by
        one trial-wide gap.
        """
        t0 = time.perf_counter()
        clean, pk = self.subject.simulate_clean(u, per_interval=True)
        self.evaluations += 1
        self.seconds += time.perf_counter() - t0
        finite = bool(np.all(np.isfinite(clean)) and np.all(np.isfinite(pk)))
        y, peak, samples = {}, {}, {}
        for name, j in self.index.items():
            yk = clean[:, j]
            samples[name] = yk
            if name in self.peak_index and finite:
                prev = np.concatenate([[0.0], yk[:-1]])
                sign = np.where(np.abs(yk) >= np.abs(prev), np.sign(yk), np.sign(prev))
                yk = sign * np.maximum(np.abs(yk), pk[self.peak_index[name]])
            top = float(np.max(np.abs(yk))) if finite else np.inf
            y[name] = yk
            peak[name] = top
        return NonlinearState(y, peak, finite, samples)

    def jacobian(self, u, state: NonlinearState, rows: dict) -> dict:
        """The input Jacobian of the limited outputs' rows at u: name -> (len(rows[name]), N).

        ``rows[name]`` are row indices k (the row of sample t = (k + 1) T, as in
        ``state.y``).  The derivatives are those of the model's nonlinear closed loop
        (reverse-mode AD of :class:`~oed.experiment.predictor.NonlinearPredictor`,
        with the Pade delay of the design model); for an output with stops, row k
        holds the interval extreme between samples k - 1 and k, and takes the
        derivative of the extreme on the engine's substep grid (:data:`JACOBIAN_SUBSTEPS`
        steps per sample: the derivative of max |y| there, by the envelope theorem
        ``sign(y) dy/du`` at the substep end where it is reached).

        Parameters
        ----------
        u : (N,) the input the state was simulated at (Nm)
        state : NonlinearState  :meth:`evaluate` at u
        rows : dict name -> (K_name,) int array
        """
        t0 = time.perf_counter()
        u = np.asarray(u, dtype=float).reshape(-1)
        engine = jacobian_engine(self.subject.model, u.size, self.T)
        plan, sizes = [], {}
        for name, idx in rows.items():
            idx = np.asarray(idx, dtype=int).reshape(-1)
            j = self.index[name]
            if name in self.peak_index:
                w = _extreme_position(state.samples[name], state.y[name], idx)
                plan.append((j, idx, w))
            else:
                plan.append((j, idx, None))
            sizes[name] = idx.size
        J = self._rows(engine, u, plan) if sum(sizes.values()) else np.zeros((0, u.size))
        out, o = {}, 0
        for name, k in sizes.items():
            out[name] = J[o:o + k]
            o += k
        self.jacobian_rows += o
        self.jacobian_seconds += time.perf_counter() - t0
        return out

    def _rows(self, engine, u, plan) -> np.ndarray:
        """The rows of ``plan`` [(output index, rows (K,), w (K,) or None)] in one AD call."""
        outs, ks = [], []
        for j, idx, w in plan:
            outs.append(np.full(idx.size, j))
            ks.append(idx)
            if w is not None:                    # the samples before, for the interpolation
                outs.append(np.full(idx.size, j))
                ks.append(np.maximum(idx - 1, 0))
        R = engine.input_jacobian_rows(self.theta, u, np.concatenate(outs), np.concatenate(ks))
        parts, o = [], 0
        for j, idx, w in plan:
            end = R[o:o + idx.size]
            o += idx.size
            if w is not None:
                before = np.where((idx > 0)[:, None], R[o:o + idx.size], 0.0)
                o += idx.size
                end = (1.0 - w)[:, None] * before + w[:, None] * end
            parts.append(end)
        return np.vstack(parts)

    def violations(self, state: NonlinearState) -> dict:
        """Per limited output: max(0, peak - effective limit) (inf if the loop diverged)."""
        return {k: (max(0.0, state.peak[k] - L) if state.finite else np.inf)
                for k, L in self.limits.items()}
