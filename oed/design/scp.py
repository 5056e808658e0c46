"""The successive convex QP (the paper's Sec. 3.3, Algorithm 3.3).

At the iterate ``u_bar``:

1. ``g = dJ/du(u_bar)``; output-limit rows that cannot bind within the step
   radius are screened out (exactly, by a 1-norm bound); the autocorrelation
   band is linearized about ``u_bar`` and shrunk by gamma (Eq. 8).  A lag
   that an accepted step left closer than gamma to the band edge may only not
   move outwards, so the QP can follow the edge tangentially and leave the
   true band at second order; after a candidate left it, the band rows carry
   the observed second-order error ``rho(v) - rho(u) - J d`` (Fletcher's
   second-order correction), scaled with the square of the step radius, so
   that the radius does not collapse to nothing against the band.
2. The convex QP of :mod:`.qp.subproblem` gives a step ``d`` with
   ``|d|_inf <= radius`` (Eq. 9).
3. The candidate ``u_bar + d`` is accepted only if it satisfies every
   constraint exactly -- the true quadratic autocorrelation band included,
   and with the nonlinear check (:mod:`.nonlinear_limits`, the default of a study)
   the output limits on the noise-free nonlinear closed loop -- and lowers
   the true criterion; otherwise the radius is halved and the QP solved
   again.  With the nonlinear check the output rows are those of the
   nonlinear loop: rows near activity (nonlinear ``|y| >= NEAR_ACTIVE``
   times the limit, at most :data:`NEAR_ROWS`, nearest first) model
   ``y_nl(u_bar + d) ~ y_nl(u_bar) + J d`` with ``J`` the input Jacobian of
   the model's nonlinear closed loop at ``u_bar`` by algorithmic
   differentiation (:meth:`.nonlinear_limits.NonlinearOutputs.jacobian`;
   for an output with stops the row of sample k is the trajectory's extreme
   over the interval ending at k, differentiated where it is reached); the
   other rows, which cannot become active at first order, keep the linear
   rows shifted by the nonlinear-minus-linear outputs.  Rows aim at
   ``(1 - ROW_GAMMA)`` times their limit, the check accepts up to the limit.
   A candidate that the check rejects teaches the rows what it showed: the
   rows it violated join the near-active set (constraint generation), the
   near-active rows get Broyden's rank-one secant update along the step (so
   they reproduce the candidate exactly; the update is kept for that row
   at later iterates, as a correction of the design model's Jacobian
   against the exact-delay subject), and the QP is solved once more at the
   same radius (a second-order correction) before the radius is halved.
   Should the criterion still move by less than ``optimality_tolerance``
   (relative) over :data:`STALL_WINDOW` accepted steps after a rejection,
   the run stops as ``stalled`` -- a failure to converge, reported as such
   (:attr:`DesignResult.converged` is False).
4. Stop rule ``optimality`` (default): stop when the decrease that the QP
   predicts at the full step bound, ``-g^T d / |J|``, is below
   ``optimality_tolerance`` -- the criticality measure of the linearized
   problem (zero exactly at a KKT point of it; with the nonlinear check the
   linearization of the nonlinear-constrained problem, its active rows
   carrying the nonlinear loop's Jacobian), which does not stop while J
   still moves slowly.  Stop rule
   ``relative_change`` (the paper's): stop when ``|J_new - J_old| / |J_old|
   < E_stop``.  Either way at most ``max_iterations``; the reason is reported.
5. Step bound: fixed at ``step_bound`` (the paper's), or with
   ``adaptive_step`` doubled after a full step (the bound was active, no
   rejection) up to ``max_step_bound`` and kept at the halved value after a
   rejection, so that far from a solution the run takes large steps.
6. Warm start (``warm_start='linear'``, with the nonlinear check): the run
   first solves the problem on the linear output limits and starts from that
   design scaled into the nonlinear limits (:mod:`.warm_start`).  The two share
   ``max_iterations``: the linear run has at most half of it, the run on the
   nonlinear limits the rest.  The iterations, history and stop rule above
   are those of the run on the nonlinear limits; ``DesignResult.warm_start``
   says what the warm start did.
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from oed.parallel import single_threaded_blas
from oed.design.nonlinear_limits import ROW_GAMMA
from oed.design.problem import DesignProblem, live_outputs
from oed.design.qp.subproblem import QPFailure
from oed.design.warm_start import linear_warm_start

__all__ = ["SCPOptions", "DesignResult", "successive_qp"]

log = logging.getLogger(__name__)

#: The warm starts of :attr:`SCPOptions.warm_start`.
WARM_STARTS = ("none", "linear")

#: With the nonlinear check: stop as stalled when J moved by less than the optimality
#: tolerance (relative) over this many accepted steps after the check rejected a candidate.
STALL_WINDOW = 5

#: With the nonlinear check, a row is "near activity" when its nonlinear |y| is at least
#: this fraction of its limit: its QP row is the nonlinear loop's input Jacobian.
NEAR_ACTIVE = 0.9

#: At most this many near-active rows get the nonlinear Jacobian at an iterate (those
#: nearest their limits; rows a rejected candidate violated first).  The others keep the
#: linear rows shifted to the nonlinear outputs.
NEAR_ROWS = 48


@dataclass
class SCPOptions:
    """Options of the successive QP.

    The defaults are the fast setting (dual QP, optimality stop, adaptive
    step bound); :meth:`paper` is the paper's (fixed 0.5 Nm, E_stop = 1e-3)
    and :meth:`from_config` a study's ``design`` block.

    solver : a name in :data:`.qp.subproblem.QP_BACKENDS`
    step_bound : Eq. 9 radius (Nm); the start value when ``adaptive_step``
    stop_rule : 'optimality' (predicted relative decrease at ``step_bound``
        below ``optimality_tolerance``) | 'relative_change' (the paper's E_stop)
    stop_tolerance : E_stop on the relative change of J (rule 'relative_change')
    optimality_tolerance : bound on ``-g^T d / |J|`` (rule 'optimality')
    adaptive_step : grow the step bound after full steps, shrink after rejections
    max_step_bound : cap of the adaptive step bound (Nm)
    max_iterations : cap on accepted iterations
    prox : proximal weight relative to ||g||_inf / step_bound (keeps the QP strictly convex)
    margin : relative tightening of linear bounds in the QP, so that solver
        round-off never crosses a true limit (acceptance is checked exactly);
        None: the backend's own (see :data:`.qp.subproblem.QP_BACKENDS`)
    max_shrinks : halvings of the radius tried before giving up at an iterate
    early_stop : in a multistart, stop a start that cannot beat the starts before it
        (:func:`.multistart.run_multistart`); no effect on a single run
    warm_start : 'linear' (with the nonlinear check: start from the design on the linear
        output limits, scaled into the nonlinear ones, :mod:`.warm_start`; it takes at
        most half of ``max_iterations``, the design on the nonlinear limits the rest)
        | 'none'
    """

    solver: str = "dual"
    step_bound: float = 0.5
    stop_rule: str = "optimality"
    stop_tolerance: float = 1e-3
    optimality_tolerance: float = 1e-6
    adaptive_step: bool = True
    max_step_bound: float = 4.0
    max_iterations: int = 200
    prox: float = 1e-3
    margin: float | None = None
    max_shrinks: int = 30
    early_stop: bool = False
    warm_start: str = "linear"

    def __post_init__(self):
        if self.stop_rule not in ("optimality", "relative_change"):
            raise ValueError(f"unknown stop rule {self.stop_rule!r}; allowed: "
                             "['optimality', 'relative_change']")
        if self.warm_start not in WARM_STARTS:
            raise ValueError(f"unknown warm start {self.warm_start!r}; allowed: "
                             f"{list(WARM_STARTS)}")

    @classmethod
    def from_config(cls, design, solver: str | None = None) -> "SCPOptions":
        """The options of a study's ``design`` block (:class:`oed.app.config.DesignConfig`)."""
        return cls(solver=solver or design.solver, step_bound=design.step_bound,
                   stop_rule=design.stop_rule, stop_tolerance=design.stop_tolerance,
                   optimality_tolerance=design.optimality_tolerance,
                   adaptive_step=design.adaptive_step, max_step_bound=design.max_step_bound,
                   max_iterations=design.max_iterations,
                   early_stop=design.multistart_early_stop, warm_start=design.warm_start)

    @classmethod
    def paper(cls, **kw) -> "SCPOptions":
        """The paper's setting: fixed step bound 0.5 Nm, relative-change stop E_stop = 1e-3,
        from the start as given (no warm start)."""
        base = {"step_bound": 0.5, "stop_rule": "relative_change", "stop_tolerance": 1e-3,
                "adaptive_step": False, "warm_start": "none"}
        return cls(**{**base, **kw})


@dataclass
class DesignResult:
    """Outcome of a design run (JSON-serializable through :meth:`summary`).

    ``optimality``: the last predicted relative decrease ``-g^T d / |J|`` at
    the full step bound (stop rule 'optimality'); ``qp_stats``: counters of
    the constraint-generation backends (rounds, inner solves, fallbacks, the
    largest working set); ``settings``: the SCPOptions used; ``multistart``:
    see :func:`.multistart.run_multistart` (None for a single start);
    ``outputs``: per limited output its limit, margin, linear and nonlinear
    peak (:meth:`.problem.DesignProblem.output_summary`); ``nonlinear``: the
    nonlinear check's counters (None without it), with ``jacobian_rows`` (rows
    differentiated on the nonlinear loop) and ``jacobian_seconds``; ``warm_start``:
    the summary of :func:`.warm_start.linear_warm_start` (None without a warm start).
    ``seconds`` include the warm start's.
    """

    u: np.ndarray
    J: float
    J0: float
    trace_F: float
    trace_F0: float
    iterations: int
    seconds: float
    status: str
    solver: str
    history: list = field(default_factory=list)
    max_violation: dict = field(default_factory=dict)
    active: dict = field(default_factory=dict)
    qp_solves: int = 0
    qp_seconds: float = 0.0
    shrinks: int = 0
    optimality: float = float("nan")
    qp_stats: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    multistart: dict | None = None
    outputs: dict = field(default_factory=dict)
    nonlinear: dict | None = None
    warm_start: dict | None = None

    @property
    def ratio(self) -> float:
        return self.trace_F / self.trace_F0

    @property
    def converged(self) -> bool:
        """True only for the first-order optimality stop (status ``converged``): the
        criticality measure held to the tolerance, with the nonlinear loop's Jacobian on
        the rows near activity when the outputs are checked on it.  ``stalled``,
        ``step_too_small`` and ``max_iterations`` are failures to converge, and
        ``outpaced`` (a multistart's early stop) is a start given up."""
        return self.status == "converged"

    def summary(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k not in ("u", "history")}
        d["ratio"] = self.ratio
        d["converged"] = self.converged
        if not np.isfinite(self.optimality):        # not measured (paper's rule, Ipopt)
            d["optimality"] = None
        return d


#: A rejected candidate's nonlinear outputs correct the rows (shift and back-off) only
#: where its peak stays within SOC_TRUST times the limit; beyond, the loop has left the
#: regime its linearization describes (a near-unstable prior sample running away).
SOC_TRUST = 2.0


def successive_qp(problem: DesignProblem, options: SCPOptions | None = None,
                  progress=None, monitor=None) -> DesignResult:
    """Run the successive convex QP from ``problem.u0``.

    Parameters
    ----------
    problem : DesignProblem
    options : SCPOptions
    progress : callable(row: dict, u: ndarray) or None
        Called after every accepted iterate with its history row and input.
    monitor : callable(iteration: int, J: float, final: bool) -> str or None, or None
        Called at the start (iteration 0) and after every accepted iterate
        (``final``: the run stops there anyway); a string returned stops the
        run with that status (the multistart's early stop, :mod:`.multistart`).

    Returns
    -------
    DesignResult
    """
    opt = options or SCPOptions()
    t0 = time.perf_counter()
    with single_threaded_blas():
        warm, run_opt = None, opt
        if opt.warm_start == "linear" and problem.nonlinear is not None \
                and opt.max_iterations >= 2:
            problem.check_start()         # the start itself must be feasible, warm start or not
            # one budget for the start: at most half of it on the linear limits, the rest
            # on the nonlinear ones
            plain = replace(opt, warm_start="none", max_iterations=opt.max_iterations // 2)
            problem, warm = linear_warm_start(problem, lambda p: _Run(p, plain, None).run())
            run_opt = replace(opt, max_iterations=opt.max_iterations - warm["iterations"])
        res = _Run(problem, run_opt, progress, monitor, t0).run()
    res.warm_start = warm
    res.settings = asdict(opt)
    return res


@dataclass
class _Iterate:
    """What a run of the successive QP carries from one iteration to the next.

    Attributes
    ----------
    u : (N,) the iterate (Nm)
    J : float, J(u)
    g : the linear model of J at u that the problem returns (a gradient (N,),
        or another model its :class:`.qp.subproblem.StepQP` takes)
    F : (p, p) the information reported at u
    nonlinear : NonlinearState or None, the nonlinear outputs at u (None without the check)
    shift : dict name -> (N,) row shifts ``y_nl - G u`` of the nonlinear check
    backoff : dict name -> float, output rows tightened after a failed check (output units)
    radius0 : float, the step bound (Nm) the next iteration starts from (adaptive step)
    history : list of dict, a row per accepted iterate (iteration 0: the start)
    soc : (e (m_var,), radius (Nm)) or None, the band's last observed second-order error
    chi : float, the last predicted relative decrease at the full step bound
    rejections : int, candidates the nonlinear check rejected
    qp_time : float, seconds spent in the QPs
    shrinks : int, halvings of the step radius
    near : dict name -> (rows (K,) int, J (K, N)): the rows near activity at u and their
        input Jacobian on the nonlinear loop (the QP rows; :data:`NEAR_ACTIVE`)
    corr : dict (name, row) -> (N,), what the secant updates added to a row's Jacobian
        (the design model's error against the checked subject), kept across iterates
    """

    u: np.ndarray
    J: float
    g: object
    F: np.ndarray
    nonlinear: object
    shift: dict
    backoff: dict
    radius0: float
    history: list
    soc: tuple | None = None
    chi: float = float("nan")
    rejections: int = 0
    qp_time: float = 0.0
    shrinks: int = 0
    near: dict = field(default_factory=dict)
    corr: dict = field(default_factory=dict)


@dataclass
class _Linearization:
    """What the QPs of one iterate share, whatever their step radius.

    Attributes
    ----------
    box_lo, box_hi : (N,) the input box as bounds on the step (Nm)
    var : (A (m_var, N), lo (m_var,), hi (m_var,)) or None, the linearized band
    gn : the normalized linear model (:meth:`.qp.subproblem.StepQP.normalized`)
    """

    box_lo: np.ndarray
    box_hi: np.ndarray
    var: tuple | None
    gn: object


@dataclass
class _Candidate:
    """A step d (N,) and the candidate v = u + d (N,): J(v), its linear model, F(v),
    its nonlinear outputs (None if not simulated) and its largest violation."""

    v: np.ndarray
    J: float
    g: object
    F: np.ndarray
    d: np.ndarray
    nonlinear: object
    violation: float


class _Run:
    """One run of the successive QP: the problem's fixed parts and the :class:`_Iterate`.

    Parameters
    ----------
    problem : DesignProblem
    opt : SCPOptions
    progress : callable(row, u) or None
    monitor : callable(it, J, final) -> str or None, or None
    t0 : float or None, the ``time.perf_counter()`` the run's seconds count from (None: now)
    """

    def __init__(self, problem: DesignProblem, opt: SCPOptions, progress, monitor=None,
                 t0=None):
        problem.check_start()
        self.problem, self.opt, self.progress = problem, opt, progress
        self.monitor = monitor
        self.cons = cons = problem.constraints
        self.t0 = time.perf_counter() if t0 is None else t0
        u = problem.u0.copy()
        J, g, F = problem.objective_and_gradient(u)
        self.J0, self.trF0 = problem.reference_values()
        history = [_row(0, J, F, 0.0, cons, u, self.t0, opt.step_bound, float("nan"))]
        log.info("iteration 0: J = %.6g, trace F = %.6g", J, np.trace(F))
        # output limits that no input in the box can reach are dropped for good
        self.live = live_outputs(problem)
        self.nl = nl = problem.nonlinear
        self.nl_start = (nl.evaluations, nl.seconds, getattr(nl, "jacobian_rows", 0),
                         getattr(nl, "jacobian_seconds", 0.0)) if nl is not None \
            else (0, 0.0, 0, 0.0)
        state = problem.nonlinear_state(u)           # the nonlinear outputs at the iterate
        backoff = {c.name: 0.0 for c in self.live}
        shift = self.correction(u, state) if state is not None else {}
        A_fixed = np.vstack([c.G for c in self.live]) if self.live else np.zeros((0, problem.N))
        self.m_band = cons.autocorr.max_lag if cons.autocorr is not None else 0
        # rows near activity take the nonlinear loop's Jacobian: NEAR_ROWS parameter rows
        self.k_max = NEAR_ROWS if (state is not None and self.live
                                   and hasattr(nl, "jacobian")) else 0
        # the problem poses the QP of its linear model g (a gradient, or e.g. a robust
        # design's pieces)
        self.qp = problem.step_qp(A_fixed, self.m_band + self.k_max, opt.solver)
        self.margin = self.qp.backend.margin if opt.margin is None else opt.margin
        self.r_ref = opt.step_bound                  # the "full" step bound of the stop rule
        self.r_max = max(opt.max_step_bound, self.r_ref) if opt.adaptive_step else self.r_ref
        self.x = _Iterate(u, J, g, F, state, shift, backoff, self.r_ref, history)
        if self.k_max:
            self.x.near = self.near_rows(u, state)

    def run(self) -> DesignResult:
        """Iterate until a stop rule holds; the result at the last accepted iterate."""
        status, it = "max_iterations", 0
        if self.monitor is not None:
            self.monitor(0, self.x.J, False)
        for it in range(1, self.opt.max_iterations + 1):
            cand, radius, converged = self.iteration(it)
            if cand is None:
                # no step lowers J feasibly; if the QP's prediction was already below the
                # tolerance, that is the optimality stop, else the step became too small
                status = "converged" if converged else "step_too_small"
                it -= 1
                break
            rel = self.accept(it, cand, radius)
            stop = self.stop(rel, converged)
            if self.monitor is not None:
                final = stop is not None or it == self.opt.max_iterations
                stop = self.monitor(it, self.x.J, final) or stop
            if stop is not None:
                status = stop
                break
        return self.result(it, status)

    # ------------------------------------------------------------------ the QP step
    def correction(self, at_u, st, names=None) -> dict:
        """Row shifts y_nl - G u of the nonlinear state st at at_u (N,) (of the outputs
        ``names`` only, if given)."""
        return {c.name: st.y[c.name] - c.values(at_u) for c in self.live
                if names is None or c.name in names}

    def linearize(self) -> _Linearization:
        """What does not depend on the step radius, computed once per iterate."""
        u, cons = self.x.u, self.cons
        box_lo, box_hi = cons.box.step_bounds(u, self.margin)
        var = cons.autocorr.linearization(u) if cons.autocorr is not None else None
        # the QP is scale invariant in g: normalize it, so that the solvers'
        # tolerances act on numbers of order one
        return _Linearization(box_lo, box_hi, var, self.qp.normalized(self.x.g))

    def band_rows(self, var, radius: float):
        """The linearized band, corrected by the last observed second-order error
        ``e = rho(v) - rho(u) - J d``, scaled as the square of the step radius."""
        soc = self.x.soc
        if var is None or soc is None:
            return var
        e = soc[0] * (radius / soc[1]) ** 2
        return var[0], var[1] - e, var[2] - e

    def step(self, lin: _Linearization, radius: float, corrected: bool = True) -> np.ndarray:
        """The QP's step d (N,) with ``|d|_inf <= radius`` (Nm); raises QPFailure."""
        x = self.x
        tq = time.perf_counter()
        try:
            var = self.band_rows(lin.var, radius) if corrected else lin.var
            lbd, ubd = np.maximum(lin.box_lo, -radius), np.minimum(lin.box_hi, radius)
            if x.nonlinear is None:
                rows = [c.all_rows(x.u, radius, self.margin) for c in self.live]
            else:
                rows = [c.all_rows(x.u, radius, self.margin, shift=x.shift[c.name],
                                   tighten=x.backoff[c.name] + ROW_GAMMA * c.limit)
                        for c in self.live]
            fixed = (np.concatenate([r[1] for r in rows]),
                     np.concatenate([r[2] for r in rows])) if rows else None
            if self.k_max:
                var = self.with_near_rows(var, fixed)
            return self.qp.solve(lin.gn, self.opt.prox / radius, lbd, ubd, fixed, var)
        finally:
            x.qp_time += time.perf_counter() - tq

    # ------------------------------------------------------------------ rows near activity
    def near_rows(self, u, state, first=None, known=None) -> dict:
        """The rows near activity at u and their input Jacobian on the nonlinear loop.

        Rows with ``|y_nl| >= NEAR_ACTIVE * limit`` (and the rows ``first``, name ->
        indices, that a rejected candidate violated), at most :data:`NEAR_ROWS`, nearest
        their limits first.  ``known``: name -> (rows, J) already differentiated at u
        (with their secant updates); those rows keep their J, only the others are
        differentiated.  Returns name -> (rows (K,), J (K, N)).
        """
        picks = []
        for c in self.live:
            y = state.y[c.name]
            if not np.all(np.isfinite(y)):
                continue
            ratio = np.abs(y) / c.limit
            idx = np.flatnonzero(ratio >= NEAR_ACTIVE)
            extra = np.asarray((first or {}).get(c.name, ()), dtype=int)
            picks += [(1, ratio[k], c.name, int(k)) for k in np.setdiff1d(extra, idx)]
            picks += [(0, ratio[k], c.name, int(k)) for k in idx]
        picks.sort(key=lambda t: (-t[0], -t[1], t[2], t[3]))
        rows: dict = {}
        for _, _, name, k in picks[:self.k_max]:
            rows.setdefault(name, []).append(k)
        rows = {n: np.array(sorted(v), dtype=int) for n, v in rows.items()}
        known = known or {}
        have = {n: np.isin(ks, known[n][0]) if n in known else np.zeros(ks.size, bool)
                for n, ks in rows.items()}
        todo = {n: ks[~have[n]] for n, ks in rows.items() if not have[n].all()}
        fresh = self.nl.jacobian(u, state, todo) if todo else {}
        J = {}
        for n, ks in rows.items():
            J[n] = np.empty((ks.size, u.size))
            if n in fresh:
                J[n][~have[n]] = fresh[n]
            if have[n].any():
                pos = {int(k): i for i, k in enumerate(known[n][0])}
                J[n][have[n]] = known[n][1][[pos[int(k)] for k in ks[have[n]]]]
            for i, k in enumerate(ks):
                if not have[n][i] and (n, int(k)) in self.x.corr:
                    J[n][i] += self.x.corr[(n, int(k))]
        return {n: (rows[n], J[n]) for n in rows}

    def with_near_rows(self, var, fixed):
        """The parameter rows: the band's, then the near-active rows (padded to NEAR_ROWS).

        A near-active row models ``y_nl(u + d) ~ y_nl(u) + J d`` (J: (K, N), the nonlinear
        loop's input Jacobian); its linear row is freed (infinite bounds).
        """
        x, N = self.x, self.problem.N
        A = np.zeros((self.k_max, N))
        lo, hi = np.full(self.k_max, -np.inf), np.full(self.k_max, np.inf)
        flo, fhi = fixed[0].copy(), fixed[1].copy()
        offset = {c.name: i * N for i, c in enumerate(self.live)}
        o = 0
        for c in self.live:
            if c.name not in x.near:
                continue
            ks, J = x.near[c.name]
            y = x.nonlinear.y[c.name][ks]
            # the rows aim at (1 - ROW_GAMMA) L less the back-off, the check accepts up to L;
            # a row already beyond that target may only not move outwards (d = 0 feasible)
            L = c.limit * (1.0 - self.margin)
            L = np.maximum(L - x.backoff[c.name] - ROW_GAMMA * c.limit, np.abs(y))
            A[o:o + ks.size] = J
            lo[o:o + ks.size], hi[o:o + ks.size] = -L - y, L - y
            flo[offset[c.name] + ks], fhi[offset[c.name] + ks] = -np.inf, np.inf
            o += ks.size
        fixed[0][:], fixed[1][:] = flo, fhi
        if var is None:
            return A, lo, hi
        return np.vstack([var[0], A]), np.concatenate([var[1], lo]), np.concatenate([var[2], hi])

    def optimality(self, lin: _Linearization, d, radius: float) -> bool:
        """Update ``chi`` from the first step d (N,) of an iterate; True below the tolerance.

        The predicted decrease of the linear model at the full step bound, of the
        uncorrected linearization: the stationarity measure of the problem.
        """
        x, tol = self.x, self.opt.optimality_tolerance
        x.chi = self.qp.decrease(x.g, d) / max(abs(x.J), 1e-300) if x.soc is None else 0.0
        if x.chi < tol and (radius < self.r_ref or x.soc is not None):
            try:
                x.chi = self.qp.decrease(x.g, self.step(lin, self.r_ref, False)) / \
                    max(abs(x.J), 1e-300)
            except QPFailure:
                pass
        return x.chi < tol

    # ------------------------------------------------------------------ the candidate
    def iteration(self, it: int):
        """Solve and halve the radius until a candidate is acceptable.

        Returns
        -------
        (_Candidate or None, the radius (Nm) it was found at, converged: bool)
        """
        x, opt = self.x, self.opt
        radius = x.radius0 if opt.adaptive_step else self.r_ref
        converged, retried = False, False
        lin = self.linearize()
        for k in range(opt.max_shrinks + 1):
            try:
                d = self.step(lin, radius)
            except QPFailure as exc:
                log.warning("iteration %d: %s; shrinking the step", it, exc)
                d = None
            if d is not None and k == 0 and opt.stop_rule == "optimality":
                converged = self.optimality(lin, d, radius)
            if d is not None:
                cand = self.candidate(it, lin, d)
                if self.acceptable(cand, radius):
                    return cand, radius, converged
                if self.k_max and cand.nonlinear is not None and not retried:
                    # the nonlinear check rejected it: the rows now hold what it showed
                    # (secant update); the second-order correction retries the same radius
                    retried = True
                    log.debug("iteration %d: candidate rejected (violation %.3g); "
                              "second-order correction at radius %.3g", it, cand.violation,
                              radius)
                    continue
                log.debug("iteration %d: candidate rejected (violation %.3g, dJ %.3g); "
                          "radius %.3g -> %.3g", it, cand.violation, cand.J - x.J, radius,
                          radius / 2)
            radius /= 2
            x.shrinks += 1
            retried = False
        return None, radius, converged

    def candidate(self, it: int, lin: _Linearization, d) -> _Candidate:
        """Evaluate u + d: J, every constraint exactly (the nonlinear outputs only for a
        candidate that can pass), and the corrections a violation teaches the next QPs."""
        x, cons, nl = self.x, self.cons, self.nl
        v = x.u + d
        Jv, gv, Fv = self.problem.objective_and_gradient(v)
        sv = None
        if nl is None:
            viol = cons.max_violation(v)
        else:
            # the linear output rows are not constraints here, only the nonlinear loop
            vv = cons.violations(v)
            viol = max(vv[c.name] for c in cons.all() if c.name not in nl.limits)
            if viol <= 0.0 and Jv <= x.J:          # simulate only a candidate that can pass
                sv = nl.evaluate(v)
                viol = self.nonlinear_check(it, v, sv)
        if lin.var is not None and cons.autocorr.violation(v) > 0.0:
            # second-order correction (Fletcher): the next QPs see the band's
            # curvature along this step; it shrinks with the radius squared
            e = cons.autocorr.deviation(v) - cons.autocorr.deviation(x.u) - lin.var[0] @ d
            x.soc = (e, max(float(np.max(np.abs(d))), 1e-300))
        return _Candidate(v, Jv, gv, Fv, d, sv, viol)

    def nonlinear_check(self, it: int, v, sv) -> float:
        """The largest violation of the nonlinear outputs sv at v (N,); after a violation,
        the second-order correction of the output rows."""
        x, nl = self.x, self.nl
        nv = nl.violations(sv)
        viol = max(nv.values())
        if viol > 0.0:
            # second-order correction: the rows take the nonlinear-minus-linear
            # difference at the candidate (it holds along d), plus a back-off of half
            # the violation seen -- of the outputs the linearization still describes
            # at the candidate (peak within SOC_TRUST limits: a sample of a robust
            # design whose loop runs away there only halves the radius; its shift
            # would make even d = 0 infeasible)
            x.rejections += 1
            sane = {n for n, L in nl.limits.items() if sv.peak[n] <= SOC_TRUST * L}
            # (a finite peak: sane outputs have finite trajectories)
            x.shift.update(self.correction(v, sv, sane))
            for name, amount in nv.items():
                if amount > 0.0 and name in x.backoff and name in sane:
                    x.backoff[name] = max(x.backoff[name], 0.5 * amount)
            if self.k_max:
                self.secant_rows(v, sv)
                self.learn_rows(sv)
            log.debug("iteration %d: nonlinear outputs beyond their limits: %s",
                      it, {k: f"{a:.3g}" for k, a in nv.items() if a > 0})
        return viol

    def secant_rows(self, v, sv) -> None:
        """Broyden's rank-one update of the near-active rows along the rejected step
        d = v - u: each row then reproduces the nonlinear outputs sv at v exactly,
        ``y(u) + J d = y_nl(v)``.  The rows' Jacobian is the design model's (Pade delay;
        for outputs with stops the interval extreme interpolated between its end
        samples); the update takes up what the candidate showed, and is kept in
        ``corr`` for that row at later iterates, whose fresh Jacobian it is added to."""
        x = self.x
        d = v - x.u
        dd = float(d @ d)
        if dd <= 0.0:
            return
        for name, (ks, J) in x.near.items():
            y1 = sv.y[name][ks]
            if not np.all(np.isfinite(y1)) or sv.peak[name] > SOC_TRUST * self.nl.limits[name]:
                continue
            e = y1 - x.nonlinear.y[name][ks] - J @ d
            step = np.outer(e, d) / dd
            x.near[name] = (ks, J + step)
            for i, k in enumerate(ks):
                key = (name, int(k))
                x.corr[key] = x.corr.get(key, 0.0) + step[i]

    def learn_rows(self, sv) -> None:
        """Rows that the rejected candidate's nonlinear outputs sv violated and that are not
        yet near-active rows at u join them (constraint generation on the nonlinear rows)."""
        x, nl = self.x, self.nl
        first = {}
        for c in self.live:
            y = sv.y.get(c.name)
            if y is None or not np.all(np.isfinite(y)) or sv.peak[c.name] > SOC_TRUST * c.limit:
                continue
            bad = np.flatnonzero(np.abs(y) > nl.limits[c.name])
            have = x.near[c.name][0] if c.name in x.near else np.zeros(0, int)
            new = np.setdiff1d(bad, have)
            if new.size:
                first[c.name] = np.union1d(new, have)
        if first:
            # the rows differentiated at u keep what the secant updates learnt
            x.near = self.near_rows(x.u, x.nonlinear, first, known=x.near)

    def acceptable(self, cand: _Candidate, radius: float) -> bool:
        """Feasible (exactly), J not increased, and within the step bound."""
        return cand.violation <= 0.0 and cand.J <= self.x.J and \
            np.max(np.abs(cand.d)) <= radius * (1 + 1e-12)

    # ------------------------------------------------------------------ the accepted step
    def accept(self, it: int, cand: _Candidate, radius: float) -> float:
        """Move to the candidate, record its history row; the relative change of J."""
        x = self.x
        rel = abs(cand.J - x.J) / max(abs(x.J), 1e-300)
        x.u, x.J, x.g, x.F = cand.v, cand.J, cand.g, cand.F
        if cand.nonlinear is not None:
            x.nonlinear = cand.nonlinear
            x.shift = self.correction(x.u, x.nonlinear)
            x.backoff = {k: 0.5 * b for k, b in x.backoff.items()}
            if self.k_max:
                x.near = self.near_rows(x.u, x.nonlinear)
        step = float(np.max(np.abs(cand.d)))
        row = _row(it, x.J, x.F, step, self.cons, x.u, self.t0, radius, x.chi)
        x.history.append(row)
        # the predicted decrease is measured under the optimality rule only: not "nan"
        predicted = f", predicted {x.chi:.2e}" if self.opt.stop_rule == "optimality" else ""
        log.info("iteration %d: J = %.6g, trace F = %.6g, step %.3g (bound %.3g), rel. change "
                 "%.2e%s", it, x.J, row["trace_F"], step, radius, rel, predicted)
        if self.progress is not None:
            self.progress(row, x.u)
        if self.opt.adaptive_step:
            self.update_radius(step, radius)
        return rel

    def update_radius(self, step: float, radius: float) -> None:
        """The adaptive step bound: grow after a full step taken at the first try; keep a
        shrunk bound."""
        x = self.x
        full = step >= 0.99 * radius and radius == x.radius0
        x.radius0 = min(2.0 * radius, self.r_max) if full else radius

    def stop(self, rel: float, converged: bool) -> str | None:
        """The status to stop with after an accepted step, or None to go on."""
        x, opt = self.x, self.opt
        if self.nl is not None and x.rejections and len(x.history) > STALL_WINDOW:
            J_then = x.history[-1 - STALL_WINDOW]["J"]
            if abs(x.J - J_then) <= opt.optimality_tolerance * max(abs(x.J), 1e-300):
                # pinned on a nonlinear limit: the shifted rows no longer predict the
                # loop well enough for any step of useful size (see the module docstring)
                return "stalled"
        if opt.stop_rule == "relative_change" and rel < opt.stop_tolerance:
            return "converged"
        if converged:
            return "converged"
        return None

    def result(self, it: int, status: str) -> DesignResult:
        """The DesignResult after ``it`` accepted iterations."""
        x, opt, nl, problem = self.x, self.opt, self.nl, self.problem
        seconds = time.perf_counter() - self.t0
        trF = float(np.trace(x.F))
        nl_info = None
        if nl is not None:
            nl_info = {"evaluations": nl.evaluations - self.nl_start[0],
                       "seconds": nl.seconds - self.nl_start[1], "rejections": x.rejections,
                       "backoff": x.backoff, "live_outputs": [c.name for c in self.live],
                       "jacobian_rows": getattr(nl, "jacobian_rows", 0) - self.nl_start[2],
                       "jacobian_seconds": getattr(nl, "jacobian_seconds", 0.0)
                       - self.nl_start[3]}
            log.info("nonlinear check: %d simulations (%.2f s), %d candidates rejected by it",
                     nl_info["evaluations"], nl_info["seconds"], x.rejections)
        log.info("successive QP (%s) stopped: %s after %d iterations, %.2f s (QP %.2f s); "
                 "trace F ratio %.4g", opt.solver, status, it, seconds, x.qp_time,
                 trF / self.trF0)
        return DesignResult(u=x.u, J=x.J, J0=self.J0, trace_F=trF, trace_F0=self.trF0,
                            iterations=it, seconds=seconds, status=status, solver=opt.solver,
                            history=x.history, max_violation=problem.violations(x.u, x.nonlinear),
                            active=self.cons.active_counts(x.u), qp_solves=self.qp.n_solves,
                            qp_seconds=x.qp_time, shrinks=x.shrinks, optimality=x.chi,
                            qp_stats=self.qp.stats, settings=asdict(opt),
                            outputs=problem.output_summary(x.u), nonlinear=nl_info)


def _row(it, J, F, step, cons, u, t0, radius=float("nan"), chi=float("nan")) -> dict:
    return {"iteration": it, "J": J, "trace_F": float(np.trace(F)), "step": step,
            "max_autocorr_violation": cons.autocorr.violation(u) if cons.autocorr else 0.0,
            "seconds": time.perf_counter() - t0, "step_bound": radius, "optimality": chi}
