"""Robust designs over a prior: the expected and the worst-case criterion over K samples.

A local design is optimal at one theta (theta_hat), unknown before the
experiment.  A robust design takes K parameter samples theta_1..theta_K of
a prior (:mod:`oed.population.prior`) and, with the study's criterion J_k(u) =
criterion(F_k(u)) at sample k (to be minimized, as in :mod:`oed.experiment.information`),

* ``expected``:   J(u) = (1/K) sum_k J_k(u)  -- the mean of -trace F, of
  -log det F or of trace F^-1 over the samples; its gradient is the mean
  of the samples' gradients, so the successive QP is unchanged;
* ``worst_case``: J(u) = max_k J_k(u)  -- the max over u of the min over the
  samples of the information, non-smooth where two samples tie.  Each
  iteration of the successive QP solves it in epigraph form: with the pieces
  linearized at u_bar,

      minimize  s + (rho/2) |d|^2   s.t.  J_k(u_bar) + g_k^T d <= J(u_bar) + s,  k = 1..K,

  plus the usual box, step bound and output rows (:class:`EpigraphQP`); for
  the T criterion every J_k is concave, so each linearized piece majorizes
  its J_k and an accepted step lowers the worst case (the monotonicity of
  the local design, by construction).

Robust safety: the output limits hold for every sample.  Every sample
brings its own linear output rows (its Toeplitz G_k) and, with the
nonlinear check, its own noise-free nonlinear closed loop
(:class:`oed.design.nonlinear_limits.NonlinearOutputs`, one per sample, built once):
:class:`SampleOutputs` presents them to the successive QP as one set of
outputs named ``a1[k]``, so the existing row shift and back-off act per sample.

A new mode is one class registered in :data:`ROBUST_MODES`: its ``combine`` and,
when its linear model is not a gradient, the QP that takes it (``step_qp``; the
successive QP asks the problem for it and knows no mode).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from oed.design.constraints import ConstraintSet, InputBox, OutputLimit
from oed.design.nonlinear_limits import NonlinearOutputs, NonlinearState
from oed.design.problem import DesignProblem
from oed.design.qp.subproblem import StepQP, SubproblemSolver
from oed.registry import Registry

__all__ = ["Pieces", "RobustMode", "ExpectedMode", "WorstCaseMode", "ROBUST_MODES",
           "robust_mode", "SampleOutputs", "RobustProblem", "build_robust_problem",
           "EpigraphQP", "sample_name"]

log = logging.getLogger(__name__)


def sample_name(output: str, k: int) -> str:
    """The name of output ``output`` of sample ``k`` among the robust constraints: ``a1[3]``."""
    return f"{output}[{k}]"


def _base_name(name: str) -> str:
    return name.split("[", 1)[0]


# ------------------------------------------------------------------ the modes
@dataclass
class Pieces:
    """The worst case's linear model at u_bar: J(u_bar + d) ~ max_k (values_k + grads_k d).

    Attributes
    ----------
    values : (K,) J_k(u_bar)
    grads : (K, N) dJ_k/du at u_bar
    """

    values: np.ndarray
    grads: np.ndarray

    @property
    def J(self) -> float:
        return float(np.max(self.values))

    def scale(self) -> float:
        """max |grads| (the normalization of the QP's linear terms)."""
        return max(float(np.max(np.abs(self.grads))), 1e-300)

    def normalized(self) -> "Pieces":
        c = self.scale()
        return Pieces(self.values / c, self.grads / c)

    def decrease(self, d) -> float:
        """The decrease of the worst case that the linear model predicts for the step d (N,)."""
        return self.J - float(np.max(self.values + self.grads @ d))


#: The robust modes, by name: their :class:`RobustMode` classes (a new mode is one
#: registered class)
ROBUST_MODES = Registry("robust mode")


def _mode(summary: str):
    """Register the decorated :class:`RobustMode` class under its ``name``."""
    def add(cls):
        return ROBUST_MODES.register(cls.name, summary, cls)
    return add


class RobustMode:
    """Combines the samples' values, gradients and F into the design's (J, dJ/du, F)."""

    name: str = ""

    def combine(self, values, grads, Fs):
        """values (K,), grads (K, N), Fs (K, p, p) -> (J, g, F).

        ``g`` is an (N,) gradient or :class:`Pieces`; ``F`` is the information the
        design reports as its trace F.
        """
        raise NotImplementedError

    def step_qp(self, problem, A_fixed, m_var: int, solver: str) -> StepQP:
        """The iteration QP of the linear model :meth:`combine` gives (a gradient (N,));
        see :meth:`.problem.DesignProblem.step_qp` for the arguments."""
        return SubproblemSolver(problem.N, A_fixed, m_var, solver)


@_mode("the mean of the samples' criteria (the expected information)")
class ExpectedMode(RobustMode):
    """J = mean_k J_k; g = mean_k g_k; F = mean_k F_k (the expected information)."""

    name = "expected"

    def combine(self, values, grads, Fs):
        return float(np.mean(values)), np.mean(grads, axis=0), np.mean(Fs, axis=0)


@_mode("the worst sample's criterion, by an epigraph QP at every iteration")
class WorstCaseMode(RobustMode):
    """J = max_k J_k (the epigraph QP of :class:`EpigraphQP`); F = the worst sample's F."""

    name = "worst_case"

    def combine(self, values, grads, Fs):
        k = int(np.argmax(values))
        return float(values[k]), Pieces(np.asarray(values, float), np.asarray(grads, float)), \
            Fs[k]

    def step_qp(self, problem, A_fixed, m_var: int, solver: str) -> StepQP:
        """The epigraph QP of the K pieces (:class:`EpigraphQP`)."""
        return EpigraphQP(problem.N, A_fixed, m_var, problem.K, solver)


def robust_mode(name: str) -> RobustMode:
    """A new instance of the mode registered as ``name`` in :data:`ROBUST_MODES`.

    Raises
    ------
    ValueError
        ``name`` is not registered.
    """
    if str(name) not in ROBUST_MODES:
        raise ValueError(f"unknown robust mode {name!r}; allowed: {sorted(ROBUST_MODES)}")
    return ROBUST_MODES[str(name)]()


# ------------------------------------------------------------------ the epigraph QP
class EpigraphQP:
    """The worst case's iteration QP in the variables (d, sigma), by the existing backends.

    In x = (d (N,), sigma):

        minimize   L sigma + (rho/2) (|d|^2 + sigma^2)
        subject to (g_k / c)^T d - L sigma <= (J - J_k) / c,   k = 1..K
                   lbd <= d <= ubd,  -sigma_max <= sigma <= 0,
                   the output rows (a zero column for sigma), the autocorrelation rows

    with c = max |g| (the normalization of the local QP) and L = sqrt(N), so
    that the epigraph variable s = L sigma is of the order of g^T d while the
    proximal term on sigma stays negligible (its weight rho is relative to a
    unit linear term).  It is the QP of :class:`.qp.subproblem.SubproblemSolver`
    in N + 1 variables (identity Hessian, box, rows), so every backend solves
    it: the dual QP, HiGHS and DAQP by constraint generation, qpOASES with its
    hot start, OSQP.  d = 0, sigma = 0 is feasible.

    Parameters
    ----------
    N : int, input samples
    A_fixed : (m_f, N) constant rows (the screened output limits)
    m_var : int, autocorrelation rows
    K : int, pieces
    solver : a name in :data:`.qp.subproblem.QP_BACKENDS`
    """

    def __init__(self, N: int, A_fixed, m_var: int, K: int, solver: str):
        self.N, self.K = int(N), int(K)
        A = np.asarray(A_fixed, float).reshape(-1, self.N)
        self.qp = SubproblemSolver(self.N + 1, np.hstack([A, np.zeros((A.shape[0], 1))]),
                                   int(m_var) + self.K, solver)
        self.L = float(np.sqrt(self.N))

    @property
    def backend(self):
        return self.qp.backend

    @property
    def n_solves(self) -> int:
        return self.qp.n_solves

    @property
    def stats(self) -> dict:
        return self.qp.stats

    @staticmethod
    def normalized(pieces: Pieces) -> Pieces:
        """The pieces divided by their largest gradient entry (:meth:`Pieces.normalized`)."""
        return pieces.normalized()

    @staticmethod
    def decrease(pieces: Pieces, d) -> float:
        """The decrease of the worst case that the pieces predict for d (N,)."""
        return pieces.decrease(d)

    def solve(self, pieces: Pieces, rho, lbd, ubd, fixed_bounds=None, var_rows=None):
        """The step d (N,) for the (normalized) :class:`Pieces`; see SubproblemSolver.solve."""
        p = pieces
        top = (p.J - p.values)                       # >= 0: d = 0, sigma = 0 is feasible
        A_e = np.hstack([p.grads, -self.L * np.ones((self.K, 1))])
        rows = [A_e]
        lo, hi = [np.full(self.K, -np.inf)], [top]
        if var_rows is not None and np.asarray(var_rows[0]).size:
            Av = np.asarray(var_rows[0], float)
            rows.insert(0, np.hstack([Av, np.zeros((Av.shape[0], 1))]))
            lo.insert(0, np.asarray(var_rows[1], float))
            hi.insert(0, np.asarray(var_rows[2], float))
        reach = float(np.sum(np.maximum(np.abs(lbd), np.abs(ubd)))) * \
            float(np.max(np.abs(p.grads)))
        sigma_max = (reach + float(np.max(top))) / self.L + 1.0
        g = np.zeros(self.N + 1)
        g[-1] = self.L
        x = self.qp.solve(g, rho, np.append(lbd, -sigma_max), np.append(ubd, 0.0),
                          fixed_bounds, (np.vstack(rows), np.concatenate(lo), np.concatenate(hi)))
        return x[: self.N]


# ------------------------------------------------------------------ outputs of every sample
class SampleOutputs:
    """The limited outputs of every sample's nonlinear closed loop, as one output set.

    Presents K :class:`.nonlinear.NonlinearOutputs` (one per sample, built once)
    with the interface the successive QP uses: ``limits``, ``evaluate``,
    ``violations``, the counters; the outputs are named ``a1[k]``.
    """

    def __init__(self, per_sample: list):
        self.per_sample = list(per_sample)
        self.limits = {sample_name(n, k): L for k, nl in enumerate(self.per_sample)
                       for n, L in nl.limits.items()}
        self.build_seconds = sum(nl.build_seconds for nl in self.per_sample)

    @property
    def evaluations(self) -> int:
        return sum(nl.evaluations for nl in self.per_sample)

    @property
    def seconds(self) -> float:
        return sum(nl.seconds for nl in self.per_sample)

    @property
    def jacobian_rows(self) -> int:
        return sum(nl.jacobian_rows for nl in self.per_sample)

    @property
    def jacobian_seconds(self) -> float:
        return sum(nl.jacobian_seconds for nl in self.per_sample)

    def evaluate(self, u) -> NonlinearState:
        """Simulate u (N,) on every sample; one :class:`NonlinearState` over all their outputs."""
        y, peak, samples, finite = {}, {}, {}, True
        for k, nl in enumerate(self.per_sample):
            st = nl.evaluate(u)
            finite = finite and st.finite
            for n in nl.limits:
                key = sample_name(n, k)
                y[key], peak[key] = st.y[n], st.peak[n]
                samples[key] = st.samples[n] if st.samples is not None else st.y[n]
        return NonlinearState(y, peak, finite, samples)

    def jacobian(self, u, state: NonlinearState, rows: dict) -> dict:
        """The input Jacobian of the rows ``rows`` (name ``a1[k]`` -> row indices) on each
        sample's nonlinear loop (:meth:`.nonlinear_limits.NonlinearOutputs.jacobian`)."""
        out = {}
        for k, nl in enumerate(self.per_sample):
            mine = {n: rows[sample_name(n, k)] for n in nl.limits if sample_name(n, k) in rows}
            if not mine:
                continue
            sub = NonlinearState({n: state.y[sample_name(n, k)] for n in nl.limits},
                                 {n: state.peak[sample_name(n, k)] for n in nl.limits},
                                 state.finite,
                                 {n: state.samples[sample_name(n, k)] for n in nl.limits})
            out.update({sample_name(n, k): J for n, J in nl.jacobian(u, sub, mine).items()})
        return out

    def violations(self, state: NonlinearState) -> dict:
        """Per output of every sample: max(0, peak - limit); inf only for the outputs of
        a sample whose loop diverged (``state.finite`` is False if any sample did)."""
        return {k: max(0.0, state.peak[k] - L) for k, L in self.limits.items()}


# ------------------------------------------------------------------ the problem
@dataclass
class RobustProblem(DesignProblem):
    """A :class:`.problem.DesignProblem` over K samples (the constraints of every sample).

    Attributes (beyond DesignProblem's; ``maps_at`` is the design theta's maps)
    ----------
    samples_at : list of K MapsAt, built once (derivatives on)
    thetas : (K, p) the samples
    mode : RobustMode
    F_priors : (K, p, p) or None
        Information held before the trial at every sample (a lab's prior, in the maps'
        scaling at theta_k): the samples' criteria act on ``F_priors[k] + F_k(u)``.
    """

    samples_at: list = field(default_factory=list)
    thetas: np.ndarray | None = None
    mode: RobustMode = field(default_factory=ExpectedMode)
    #: samples that bring only output limits (a safety cover), (M_c, p)
    constraint_thetas: np.ndarray | None = None
    #: the prior information at every sample, (K, p, p), or None
    F_priors: np.ndarray | None = None

    @property
    def limit_thetas(self) -> np.ndarray:
        """Every sample with output limits: the K criterion samples, then the others."""
        if self.constraint_thetas is None or not len(self.constraint_thetas):
            return np.asarray(self.thetas)
        return np.vstack([self.thetas, self.constraint_thetas])

    @property
    def K(self) -> int:
        return len(self.samples_at)

    def sample_fims(self, u) -> np.ndarray:
        """F_k(u) of every sample (plus its prior information), (K, p, p)."""
        Fs = np.array([at.fim(u) for at in self.samples_at])
        return Fs if self.F_priors is None else Fs + self.F_priors

    def sample_values(self, u) -> np.ndarray:
        """J_k(u) of every sample, (K,) (the study's criterion, to be minimized)."""
        return np.array([self.criterion.value(F) for F in self.sample_fims(u)])

    def fim(self, u):
        """The F the design reports: the mean F (expected) or the worst sample's F."""
        Fs = self.sample_fims(u)
        values = np.array([self.criterion.value(F) for F in Fs])
        if self.mode.name == "worst_case":
            return Fs[int(np.argmax(values))]
        return np.mean(Fs, axis=0)

    def objective(self, u) -> float:
        values = self.sample_values(u)
        return float(np.max(values)) if self.mode.name == "worst_case" else float(np.mean(values))

    def objective_and_gradient(self, u):
        """(J(u), dJ/du (N,) or :class:`Pieces`, F(u)) of the robust mode."""
        Fs = self.sample_fims(u)
        values = np.array([self.criterion.value(F) for F in Fs])
        grads = np.array([at.fim_gradient(u, self.criterion.gradient(F))
                          for at, F in zip(self.samples_at, Fs)])
        return self.mode.combine(values, grads, Fs)

    def reference_values(self):
        return self.objective(self.u_ref), float(np.trace(self.fim(self.u_ref)))

    def step_qp(self, A_fixed, m_var: int, solver: str) -> StepQP:
        """The mode's iteration QP (:meth:`RobustMode.step_qp`)."""
        return self.mode.step_qp(self, A_fixed, m_var, solver)

    def output_summary(self, u) -> dict:
        """Per limited output: limit, margin, and the worst linear and nonlinear peak over
        the samples (and which sample); ``per_sample`` peaks in the samples' order."""
        nl = self.nonlinear or self.__dict__.get("_report_nl")
        if nl is None:
            base = {}
            for c in self.constraints.outputs:
                base.setdefault(_base_name(c.name), c.limit)
            nl = SampleOutputs([NonlinearOutputs(self.maps.model, th, self.maps.T, base)
                                for th in self.limit_thetas])
            self.__dict__["_report_nl"] = nl
        state = nl.evaluate(u)
        out = {}
        for c in self.constraints.outputs:
            name = _base_name(c.name)
            e = out.setdefault(name, {
                "limit": (self.limits or {}).get(name, c.limit),
                "margin": (self.margins or {}).get(name, 0.0), "effective_limit": c.limit,
                "linear_peak_per_sample": [], "nonlinear_peak_per_sample": [],
                "checked_on": "nonlinear" if self.nonlinear is not None else "linear"})
            e["linear_peak_per_sample"].append(float(np.max(np.abs(c.values(u)))))
            e["nonlinear_peak_per_sample"].append(state.peak[c.name])
        for e in out.values():
            e["linear_peak"] = max(e["linear_peak_per_sample"])
            e["nonlinear_peak"] = max(e["nonlinear_peak_per_sample"])
            e["worst_sample"] = int(np.argmax(e["nonlinear_peak_per_sample"]))
        return out

    @property
    def maps(self):
        return self.maps_at.maps

    def summary(self, u, u_ref=None) -> dict:
        """The robust block of a design summary: the samples' criteria at u and the reference."""
        u_ref = self.u_ref if u_ref is None else u_ref
        v, v0 = self.sample_values(u), self.sample_values(u_ref)
        tr = [float(np.trace(F)) for F in self.sample_fims(u)]
        tr0 = [float(np.trace(F)) for F in self.sample_fims(u_ref)]
        return {"mode": self.mode.name, "samples": self.K, "criterion": self.criterion.name,
                "J_per_sample": v.tolist(), "J_prbs_per_sample": v0.tolist(),
                "trace_F_per_sample": tr, "trace_F_prbs_per_sample": tr0,
                "J_mean": float(np.mean(v)), "J_worst": float(np.max(v)),
                "J_prbs_mean": float(np.mean(v0)), "J_prbs_worst": float(np.max(v0)),
                "thetas": np.asarray(self.thetas).tolist()}


def build_robust_problem(local: DesignProblem, maps, thetas, mode: str = "expected",
                         nonlinear: bool | None = None, constraint_samples=(),
                         prior=None) -> RobustProblem:
    """The robust problem over ``thetas`` with the constraints of ``local`` for every sample.

    Parameters
    ----------
    local : DesignProblem
        The local problem (:func:`.problem.build_problem`): its criterion, input box,
        autocorrelation band, step bound, effective output limits and start.
    maps : oed.experiment.maps.ExperimentMaps
        The study's maps; ``maps.at(theta_k)`` is built once per sample.
    thetas : (K, p) array
        The samples, each stable (the maps of an unstable sample grow without bound).
    mode : 'expected' | 'worst_case'
    nonlinear : check every sample's output limits on its nonlinear closed loop
        (default: as ``local`` does)
    constraint_samples : sequence of (theta (p,), NonlinearOutputs or None)
        Further samples that bring only their output limits (a safety cover,
        :mod:`.safety`), not their criterion; their outputs are named after the
        K criterion samples' (``a1[K]``, ...).  The NonlinearOutputs, if given, is
        reused (it must hold the local problem's effective limits).
    prior : GaussianPrior or None
        A lab's prior (:class:`oed.population.gaussian.GaussianPrior`): every sample's
        criterion acts on ``F_prior(theta_k) + F_k(u)``, ``F_prior`` in the maps' scaling
        (:meth:`~oed.population.gaussian.GaussianPrior.information`).

    Returns
    -------
    RobustProblem
    """
    t0 = time.perf_counter()
    thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
    samples_at = [maps.at(th) for th in thetas]
    extra = [(np.asarray(th, float), nlo) for th, nlo in constraint_samples]
    # the constraint-only samples need no derivatives (their Toeplitz maps only)
    limit_at = samples_at + [maps.at(th, derivatives=False) for th, _ in extra]
    cons = local.constraints
    outputs = [OutputLimit(sample_name(c.name, k), at.toeplitz(c.name), c.limit)
               for k, at in enumerate(limit_at) for c in cons.outputs]
    robust_cons = ConstraintSet(InputBox(cons.box.limit), outputs, cons.autocorr, cons.step)
    nonlinear = (local.nonlinear is not None) if nonlinear is None else nonlinear
    nl = None
    if nonlinear and cons.outputs:
        limits = {c.name: c.limit for c in cons.outputs}
        per = [NonlinearOutputs(maps.model, th, maps.T, limits) for th in thetas]
        for th, nlo in extra:
            if nlo is not None and nlo.limits != limits:
                raise ValueError(f"a constraint sample's limits {nlo.limits} are not the "
                                 f"problem's {limits}")
            per.append(nlo if nlo is not None else
                       NonlinearOutputs(maps.model, th, maps.T, limits))
        nl = SampleOutputs(per)
    prob = RobustProblem(local.maps_at, local.criterion, robust_cons, local.u0, local.source,
                         local.reference, nl, local.limits, local.margins,
                         samples_at=samples_at, thetas=thetas, mode=robust_mode(mode),
                         constraint_thetas=(np.array([th for th, _ in extra]) if extra
                                            else None),
                         F_priors=None if prior is None else
                         np.array([prior.information(th, maps.scaling) for th in thetas]))
    log.info("robust (%s) problem over %d samples (and %d constraint-only) built in %.2f s",
             mode, len(thetas), len(extra), time.perf_counter() - t0)
    return feasible_start(prob)


def feasible_start(problem: DesignProblem, shrink: float = 0.97, tries: int = 60):
    """The problem from the largest feasible scaling of its start, if the start is infeasible.

    A prior's samples include subjects for whom the baseline PRBS itself passes an
    output limit; the robust design then starts from alpha u0 (the autocorrelation
    is scale invariant), alpha from the linear peaks of every sample and shrunk by
    ``shrink`` until every check passes (the nonlinear ones too).  The PRBS stays
    the reference of the reported ratios.

    Raises
    ------
    InfeasibleStartError
        No scaling within ``tries`` shrinks is feasible.
    """
    u = problem.u0
    viol = problem.violations(u)
    if max(viol.values()) <= 0.0:
        return problem
    cons = problem.constraints
    alpha = cons.box.limit / float(np.max(np.abs(u)))
    for c in cons.outputs:
        peak = float(np.max(np.abs(c.values(u))))
        if peak > 0:
            alpha = min(alpha, c.limit / peak)
    alpha = min(alpha, 1.0)
    for _ in range(tries):
        if problem.max_violation(alpha * u) <= 0.0:
            worst = max(viol, key=viol.get)
            log.warning("the start input passes %s by %.3g at a theta of the design: the "
                        "design starts from it scaled by %.4g", worst, viol[worst], alpha)
            return problem.with_start(alpha * u)
        alpha *= shrink
    problem.check_start()            # raises, naming the constraint
    return problem                   # pragma: no cover
