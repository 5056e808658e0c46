"""The population comparison: which input serves a subject the lab has not met yet?

On ``n`` virtual subjects drawn from the study's prior population
(the model's population, or :func:`oed.population.draws.draw_subjects` with the prior's
CV, with a seed of their own, distinct from the prior samples' seed), eight inputs are
compared:

* ``prbs``              -- the study's baseline PRBS;
* ``prts``, ``multisine`` -- the lab baselines of the study (``lab_baselines``,
  :func:`oed.design.baselines.lab_signals`), each at its largest feasible amplitude at the
  nominal (as the design stage scores them);
* ``local_nominal``     -- the local design at the model's nominal (one u* for everyone);
* ``local_theta_hat``   -- the local design at each subject's own theta_hat, from a short
  per-subject preliminary session: ``prelim_trials`` PRBS trials fitted jointly with the
  study's estimator, started at the nominal;
* ``robust_expected``, ``robust_worst_case`` -- the robust designs over the prior's K
  samples (and the nominal, ``design.robust.include_design_theta``), :mod:`oed.design.robust`,
  kept inside the limits for the prior's safety cover (``prior.safety``);
* ``prelim_robust``     -- the lab's route "a short PRBS session, then ``oed next --robust``":
  per subject, the prelim session's joint fit gives theta_hat and its posterior
  N(ln|theta_hat|, F_post^-1) (F_post: the prelim trials' information at theta_hat plus the
  lab prior's), and the next input is the expected-mode design over K = ``prior.samples``
  posterior samples and theta_hat, kept inside the limits for ``route_cover`` further
  posterior draws (:func:`oed.design.sequential.posterior_next`), each sample's criterion on
  its own total information.

The per-subject designs (``local_theta_hat``, ``prelim_robust``) start from the shared
design of their kind (``local_nominal``, ``robust_expected``), scaled into the subject's
limits, with the study's design settings otherwise.

Per subject and input:

* the study's criterion and trace F of the linear maps at the subject's TRUE theta
  (:meth:`oed.experiment.maps.MapsAt.fim`; cheap, noise-free);
* the noise-free nonlinear simulation of the subject (:meth:`oed.experiment.subject.VirtualSubject.
  simulate_clean`): its peaks on the outputs with stops and whether it passes them;
* ``trials`` noisy trials (sensor and the study's motor noise), each fitted alone with the
  study's estimator, started at the subject's theta_hat (what the lab holds after the
  prelim session); the relative error ``est / truth - 1`` per parameter and the trials'
  ``hit_stops``.  The trial ``j`` of subject ``i`` has the same noise under every input
  (common random numbers), so the inputs differ only by the input.

Seeds: subject ``i``'s prelim trial ``k`` uses ``SeedSequence([seed, i, 0, k])``, its
trial ``j`` ``SeedSequence([seed, i, 1, j])`` and its posterior samples and cover the two
words of ``SeedSequence([seed, i, 2])``; every fit and design has a fixed start set.  Each
subject is one task, so the results are the same bit for bit for any number of worker
processes.

A computation that returns data; the ``oed population`` stage writes the files.
"""
from __future__ import annotations

import logging
import time
from dataclasses import replace

import numpy as np
import pandas as pd

from oed.identification.estimator import estimator_for
from oed.design import SCPOptions, build_problem, prbs_starts, run_multistart, successive_qp
from oed.design.baselines import lab_signals
from oed.design.problem import InfeasibleStartError
from oed.design.robust import feasible_start
from oed.design.scaled import scaled_baseline
from oed.design.sequential import lab_information, posterior_next
from oed.errors import ConfigError
from oed.experiment.information import criterion as make_criterion
from oed.population.draws import draw, draw_population
from oed.experiment.setup import Experiment
from oed.experiment.subject import VirtualSubject
from oed.parallel import default_workers, digest, parse_workers, run_tasks
from oed.population.draws import PopulationError
from oed.population.prior import population_name, prior_samples
from oed.design.robust import build_robust_problem
from oed.design.safety import covered_design, prior_safety_cover, robust_design

__all__ = ["DESIGNS", "PER_SUBJECT", "designs_of", "MAX_SUBJECTS", "MAX_TRIALS", "MAX_PRELIM",
           "check_population_args", "robust_mode_design", "population_subjects",
           "population_quantities", "slowest_pole", "coverage", "local_design", "shared_designs",
           "evaluate_subject", "run_population", "summarize", "population_tables",
           "population_summary"]

log = logging.getLogger(__name__)

#: The compared inputs, in the order of the tables and figures (``prts`` and ``multisine``
#: only when the study has them in ``lab_baselines``)
DESIGNS = ("prbs", "prts", "multisine", "local_nominal", "local_theta_hat", "robust_expected",
           "robust_worst_case", "prelim_robust")
#: The inputs designed per subject (the others are shared by every subject)
PER_SUBJECT = ("local_theta_hat", "prelim_robust")
MAX_SUBJECTS, MAX_TRIALS, MAX_PRELIM = 1000, 100, 20


# ------------------------------------------------------------------ arguments
def _int_in(name: str, value, lo: int, hi: int) -> int:
    ok = not isinstance(value, bool) and isinstance(value, (int, np.integer))
    if not ok or not lo <= int(value) <= hi:
        raise ConfigError(f"{name}: value {value!r} is outside the allowed range [{lo}, {hi}] "
                          "(an integer)")
    return int(value)


def check_population_args(study, subjects: int, trials: int, prelim_trials: int,
                          seed) -> int:
    """Validate the population's size and seed against the study; the seed to use.

    Parameters
    ----------
    study : StudyConfig
    subjects : 1..MAX_SUBJECTS; trials : 1..MAX_TRIALS; prelim_trials : 1..MAX_PRELIM
    seed : int >= 0 or None (default: ``trials.seed``)

    Raises
    ------
    ConfigError
        A value out of range; no drawn prior (the population's CV); the population seed
        equal to the prior's (the subjects would be the prior's samples).
    """
    _int_in("--subjects", subjects, 1, MAX_SUBJECTS)
    _int_in("--trials", trials, 1, MAX_TRIALS)
    _int_in("--prelim-trials", prelim_trials, 1, MAX_PRELIM)
    prior = study.prior
    if prior is None:
        raise ConfigError(f"{study.source}: field 'prior': is missing (the population is drawn "
                          "from it and the robust designs use its samples)")
    if prior.kind != "draw":
        raise ConfigError(f"{study.source}: field 'prior': the population comparison needs a "
                          "drawn prior {cv, seed, samples} (its cv draws the population); a "
                          "file prior has no cv")
    seed = study.trials.seed if seed is None else seed
    _int_in("--seed", seed, 0, 2 ** 32 - 1)
    if int(seed) == int(prior.seed):
        raise ConfigError(f"--seed: value {seed} equals the prior's seed (field 'prior.seed'); "
                          "the population must be drawn apart from the design's samples")
    if prior.safety is not None and int(seed) == int(prior.safety.seed):
        raise ConfigError(f"--seed: value {seed} equals the safety cover's seed (field "
                          "'prior.safety.seed'); the population must be drawn apart from the "
                          "samples the robust designs are kept safe for")
    return int(seed)


def designs_of(names) -> list:
    """The designs among ``names``, in the order of :data:`DESIGNS`."""
    names = set(names)
    return [d for d in DESIGNS if d in names]


def population_subjects(study, n: int, seed: int) -> np.ndarray:
    """The ``n`` virtual subjects (n, p): draws of the prior's population with ``seed``."""
    return draw(study.model, n, seed, study.prior.cv or None)


def population_quantities(study, n: int, seed: int) -> list:
    """The drawn quantities ({name: value}, e.g. stature) of the ``n`` subjects of
    :func:`population_subjects`; Nones for a population around the nominal (no quantity)."""
    if study.prior.cv or study.model.population is None:
        return [None] * n
    d = draw_population(study.model, n, seed)
    names = study.model.population.quantity_names
    return [dict(zip(names, map(float, np.exp(lq)))) for lq in d.log_quantities]


def _subject_context(c: dict, quantities) -> dict:
    """The worker's context for one subject: with the study's ``lab_prior``, the prior of
    the subject's own measured quantities (a lab measures every subject it meets)."""
    spec = c["study"].lab_prior_spec
    if spec is None or quantities is None:
        return c
    prior = spec.prior(c["study"].model, quantities, own=True)
    study = replace(c["study"], lab_prior=prior)
    exp = replace(c["exp"], study=study)             # the same maps and predictor
    return {**c, "study": study, "exp": exp, "est": estimator_for(exp)}


def slowest_pole(model, theta) -> float:
    """The largest real part of the linearized closed loop's poles at theta (1/s; < 0)."""
    return float(np.max(np.real(model.poles(theta))))


def coverage(exp, subjects: np.ndarray, past: dict | None = None) -> dict:
    """How well the prior's samples cover the population, by the slowest closed-loop pole.

    A subject whose slowest pole is slower (closer to 0) than every sample's is more
    compliant than any subject the robust designs were made safe for.

    Parameters
    ----------
    exp : oed.experiment.setup.Experiment (its study has a prior)
    subjects : (n, p) the population
    past : {design: (n,) bool} subjects past the stops (noise-free), optional

    Returns
    -------
    dict: the samples' and the subjects' slowest poles, the number of subjects outside
    the samples' range and, per design in ``past``, how many of its subjects past the
    stops are outside it
    """
    thetas, desc = prior_samples(exp.study, exp.study.model.nominal)
    ps = np.array([slowest_pole(exp.model, th) for th in thetas])
    pp = np.array([slowest_pole(exp.model, th) for th in subjects])
    outside = pp > ps.max()
    out = {"prior": desc, "prior_slowest_poles": ps.tolist(),
           "prior_slowest_pole_max": float(ps.max()),
           "subjects_slowest_pole_max": float(pp.max()),
           "subjects_slower_than_every_sample": int(outside.sum())}
    for d, flags in (past or {}).items():
        flags = np.asarray(flags, bool)
        out[f"{d}_past_stops_outside_prior_range"] = int((flags & outside).sum())
        out[f"{d}_past_stops_inside_prior_range"] = int((flags & ~outside).sum())
    return out


# ------------------------------------------------------------------ designs
def _design_info(res) -> dict:
    return {"status": res.status, "iterations": int(res.iterations),
            "seconds": float(res.seconds), "ratio": float(res.ratio)}


def local_design(exp, theta, solver=None, workers: int = 1, start=None,
                 max_iterations: int | None = None):
    """The local design of the study at ``theta`` (the study's design settings and starts).

    Parameters
    ----------
    exp : oed.experiment.setup.Experiment
    theta : (p,) the design theta (stable)
    solver : override of design.solver
    workers : processes of the multistart (1: in this process)
    start : (N,) or None: one start (scaled into the limits at ``theta`` if it passes one)
        instead of the study's PRBS multistart
    max_iterations : override of ``design.max_iterations``

    Returns
    -------
    (u (N,) in the model's input unit, info dict: status, iterations, seconds, ratio)

    When the PRBS itself passes an output limit at ``theta``, the design starts from
    its largest feasible scaling (:func:`oed.design.robust.feasible_start`).
    """
    study = exp.study
    prob = build_problem(exp.maps.at(theta), study.design, exp.baseline(),
                         source=str(study.source))
    prob = feasible_start(prob if start is None else prob.with_start(start))
    starts = prbs_starts(prob, study.prbs, study.design.multistart) if start is None else \
        [("shared design" if np.array_equal(prob.u0, start) else "shared design, scaled",
          prob.u0.copy())]
    options = SCPOptions.from_config(study.design, solver)
    if max_iterations is not None:
        options = replace(options, max_iterations=int(max_iterations))
    res = run_multistart(prob, successive_qp, options, starts, workers=workers)
    return res.u, _design_info(res)


def robust_mode_design(study, mode: str, solver=None, exp=None, cover=None,
                       restart_iterations=None) -> tuple:
    """The shared robust design of one mode over the prior's samples, kept inside the limits
    for the prior's safety cover; (u (N,), info dict).

    ``exp``: the study's Experiment (None: this process's, :func:`_context`); ``cover``:
    the prior's ``(SafetyCover or None, description)`` (None: built here);
    ``restart_iterations``: cap on the cover's later rounds, which restart from the
    previous design (None: ``design.max_iterations``).
    """
    exp = _context(study)["exp"] if exp is None else exp
    nominal = study.model.nominal
    u_prbs = exp.baseline()
    thetas, desc = prior_samples(study, nominal)
    local = build_problem(exp.maps.at(nominal), study.design, u_prbs, source=str(study.source))
    cover, cover_desc = prior_safety_cover(study, local) if cover is None else cover
    options = SCPOptions.from_config(study.design, solver)
    later = options if restart_iterations is None else \
        replace(options, max_iterations=int(restart_iterations))

    def build(indices, start):
        base = local if start is None else local.with_start(start)
        extra = [(cover.thetas[i], cover.outputs[i]) for i in indices]
        return build_robust_problem(base, exp.maps, thetas, mode, constraint_samples=extra)

    def run(problem, first):
        st = prbs_starts(problem, study.prbs, study.design.multistart) if first else \
            [("previous design, scaled", problem.u0.copy())]
        return run_multistart(problem, successive_qp, options if first else later, st,
                              workers=1)

    cres = covered_design(build, run, cover) if cover is not None else robust_design(
        local, exp.maps, thetas, mode, options,
        lambda p: prbs_starts(p, study.prbs, study.design.multistart), None, workers=1)
    res, prob = cres.result, cres.problem
    rs = prob.summary(res.u)
    alpha = float(np.max(np.abs(cres.first_start)) / max(np.max(np.abs(u_prbs)), 1e-300))
    info = {**_design_info(res), "prior": desc, "K": int(len(thetas)),
            "start_scale_of_prbs": alpha,
            "J_mean": rs["J_mean"], "J_worst": rs["J_worst"],
            "J_prbs_mean": rs["J_prbs_mean"], "J_prbs_worst": rs["J_prbs_worst"],
            "design_seconds": float(cres.seconds),
            "safety_cover": None if cover is None else {**cres.summary(), "cover": cover_desc}}
    log.info("robust %s design over %d samples: %s, %d iterations", mode, len(thetas),
             res.status, res.iterations)
    return res.u, info


def shared_designs(exp, solver=None, workers: int | None = None,
                   restart_iterations=None) -> tuple[dict, dict]:
    """The inputs every subject gets: PRBS, the lab baselines (PRTS, multisine), local at
    the nominal, robust expected and worst case.

    ``restart_iterations``: cap on the safety cover's later rounds (None: the study's).

    Returns
    -------
    (inputs {name: (N,)}, info {name: dict}); the robust designs' info holds the prior's
    description, K and each mode's criterion over its samples.
    """
    study = exp.study
    nominal = study.model.nominal
    u_prbs = exp.baseline()
    inputs, info = {"prbs": u_prbs}, {"prbs": {"status": "baseline"}}
    inputs["local_nominal"], info["local_nominal"] = local_design(exp, nominal, solver, workers)
    local = build_problem(exp.maps.at(nominal), study.design, u_prbs, source=str(study.source))
    for name, sig in lab_signals(study).items():
        sc = scaled_baseline(local, sig)
        inputs[name] = sc["u"]
        info[name] = {"status": "lab baseline at its largest feasible amplitude at the nominal",
                      "alpha": float(sc["alpha"]), "binding": sc["binding"],
                      "amplitude": float(np.max(np.abs(sc["u"])))}
    modes = ("expected", "worst_case")
    if workers is not None and workers > 1:
        # the two modes side by side (each builds its own cover): a robust design's
        # multistart often has a single feasible start and would leave a core idle
        got = run_tasks(robust_mode_design, [(study, m, solver, None, None,
                                              restart_iterations) for m in modes],
                        min(int(workers), len(modes)), _init_worker, (study,),
                        desc="robust designs", unit="design", progress=False)
    else:
        cover = prior_safety_cover(study, local)        # built once for both modes
        got = [robust_mode_design(study, m, solver, exp, cover, restart_iterations)
               for m in modes]
    for mode, (u, minfo) in zip(modes, got):
        inputs[f"robust_{mode}"], info[f"robust_{mode}"] = u, minfo
    return inputs, info


# ------------------------------------------------------------------ one subject
_CTX: dict = {}


def _context(study) -> dict:
    """The per-process model, maps, estimator and criterion (built once per process)."""
    key = digest(study)
    if _CTX.get("key") != key:
        exp = Experiment.from_study(study)
        _CTX.clear()
        _CTX.update(key=key, study=study, exp=exp, est=estimator_for(exp),
                    crit=make_criterion(study.design.criterion))
    return _CTX


def _init_worker(study) -> None:
    logging.getLogger("oed").setLevel(logging.ERROR)     # the parent summarizes
    _context(study)


def _evaluate_design(c: dict, subject, at_true, index: int, d: str, u, theta_true,
                     theta_hat, seed: int, trials: int) -> tuple[dict, list]:
    """One design on one subject: its per_subject.csv row and its trials.csv rows.

    ``c``: the worker's context (:func:`_context`); ``at_true``: the maps at the subject's
    ``theta_true``; ``u`` (N,): the design's input; the
    noisy trials' seeds are ``(seed, index, 1, j)``, the fits start at ``theta_hat``.
    """
    study, est, crit = c["study"], c["est"], c["crit"]
    names = study.model.names
    stops = dict(zip(subject.stop_outputs, subject.stops))
    noisy = [np.random.SeedSequence([seed, index, 1, j]) for j in range(trials)]
    fits = []
    F = at_true.fim(u)
    F_lab = lab_information(study, theta_true)          # the lab's prior, if any
    if F_lab is not None:
        F = F + F_lab
    clean, peak = subject.simulate_clean(u)
    past = bool(not np.all(np.isfinite(clean)) or np.any(peak > subject.stops))
    errs, hits, conv, fell = [], 0, 0, 0
    for j, ss in enumerate(noisy):
        tr = subject.simulate(u, seed=ss)
        if tr.finite:
            f = est.fit(u, tr.y, theta0=theta_hat, multistarts=study.trials.multistarts,
                        seed=j)
            est_theta, converged, cost = f.theta, bool(f.converged), float(f.cost)
            rel = est_theta / theta_true - 1.0
            errs.append(rel)
        else:            # the loop diverged (the subject fell): no data to fit
            est_theta, converged, cost = np.full(len(names), np.nan), False, np.nan
            rel = est_theta
            fell += 1
        hits += bool(tr.hit_stops)
        conv += converged
        fits.append({"subject": index, "design": d, "trial": j,
                     **dict(zip(names, map(float, est_theta))),
                     **{f"relerr_{n}": float(v) for n, v in zip(names, rel)},
                     "converged": converged, "cost": cost, "diverged": not tr.finite,
                     "hit_stops": bool(tr.hit_stops),
                     **{f"peak_{n}": float(v) for n, v in zip(subject.stop_outputs,
                                                               tr.peak)}})
    errs = np.array(errs).reshape(-1, len(names))      # the fitted trials only
    relmse = np.mean(errs ** 2, axis=0) if len(errs) else np.full(len(names), np.nan)
    row = {"subject": index, "design": d,
           "criterion_at_truth": float(crit.value(F)),
           "trace_F_at_truth": float(np.trace(F)),
           **{f"clean_peak_{n}": float(v) for n, v in zip(stops, peak)},
           "clean_past_stops": past, "trials": trials,
           "trials_hit_stops": int(hits), "trials_converged": int(conv),
           "trials_diverged": int(fell),
           **{f"relmse_{n}": float(v) for n, v in zip(names, relmse)},
           "rms_relmse": float(np.sqrt(np.mean(relmse)))}
    return row, fits


def _prelim(c: dict, subject, u_prbs, index: int, seed: int, prelim_trials: int) -> tuple:
    """The prelim session: PRBS trials, one joint fit from the nominal.

    Returns (theta_hat (the nominal if the fit is unusable), fitted trials, the fit or None,
    whether theta_hat is the fit's)."""
    study, exp, est = c["study"], c["exp"], c["est"]
    ys = [subject.simulate(u_prbs, seed=np.random.SeedSequence([seed, index, 0, k])).y
          for k in range(prelim_trials)]
    ys = [y for y in ys if np.all(np.isfinite(y))]      # a subject who fell gives no data
    pre = est.fit(np.array([u_prbs] * len(ys)), np.array(ys), theta0=study.model.nominal,
                  multistarts=study.trials.multistarts, seed=0) if ys else None
    theta_hat = pre.theta if pre is not None else np.full(len(study.model.names), np.nan)
    hat_ok = bool(np.all(np.isfinite(theta_hat)) and exp.model.is_stable(theta_hat))
    if not hat_ok:
        theta_hat = study.model.nominal.copy()
    return theta_hat, ys, pre, hat_ok


def _route_design(c: dict, theta_hat, n_fitted: int, inputs: dict, index: int, seed: int,
                  route_cover, solver, iterations) -> tuple:
    """``prelim_robust``: the design robust over the prelim fit's posterior (started from
    the shared robust expected design); (u, info).  Falls back to the shared robust
    expected design (status says why) without a fitted prelim trial or when the posterior
    or its design cannot be had."""
    study, exp = c["study"], c["exp"]
    u_shared = inputs["robust_expected"]
    if not n_fitted:
        return u_shared, {"status": "no prelim trial fitted; the shared robust expected "
                                    "design is used", "iterations": 0, "K": 0}
    s_samples, s_cover = (int(v) for v in
                          np.random.SeedSequence([seed, index, 2]).generate_state(2))
    prior = study.prior
    K = prior.samples or 10
    sc = prior.safety
    M = (sc.samples if sc is not None else 0) if route_cover is None else int(route_cover)
    safety = (M, s_cover, sc.level if sc is not None else 1.0) if M else None
    rb = study.design.robust
    try:
        u, cres, info = posterior_next(exp, theta_hat, [inputs["prbs"]] * n_fitted, "expected",
                                       K, s_samples, safety, solver=solver, start=u_shared,
                                       include_design_theta=rb is None or
                                       rb.include_design_theta, max_iterations=iterations)
    except (PopulationError, InfeasibleStartError) as exc:
        return u_shared, {"status": f"{exc}; the shared robust expected design is used",
                          "iterations": 0, "K": 0}
    res = cres.result
    cov = info.get("safety", {})
    return u, {"status": res.status, "iterations": int(res.iterations), "K": info["K"],
               "cover": M, "cover_rounds": int(cov.get("rounds", 0)),
               "cover_violated_kept": int(cov.get("violated_kept", 0)),
               "posterior_log_std_max": float(max(info["log_std"].values()))}


def evaluate_subject(study, index: int, theta_true, inputs: dict, seed: int,
                     trials: int, prelim_trials: int, solver=None, route_cover=None,
                     restart_iterations=None, quantities=None) -> dict:
    """Everything the comparison measures on one virtual subject.

    Parameters
    ----------
    study : the loaded study (:class:`oed.app.config.StudyConfig`)
    index : the subject's index i (its seeds are ``(seed, i, ...)``)
    theta_true : (p,) the subject
    inputs : {design name: (N,)} the shared inputs (every design but :data:`PER_SUBJECT`,
        which are designed here)
    seed : the population seed
    trials : noisy trials per input; prelim_trials : PRBS trials of the prelim session
    route_cover : safety samples of ``prelim_robust``'s posterior cover (None: the
        study's ``prior.safety.samples``; 0: none)
    restart_iterations : cap on the per-subject designs' iterations (None: the study's
        ``design.max_iterations``); they start from a shared design, near their optimum
    quantities : {name: value} of the subject's drawn quantities (e.g. stature), or None;
        with the study's ``lab_prior`` the subject's fits, designs and criterion use the
        prior of its own measured quantities

    Returns
    -------
    dict with ``subject`` (one subjects.csv row), ``rows`` (one per_subject.csv row per
    design, without the summary columns), ``trials`` (one trials.csv row per fit) and
    ``u_theta_hat``, ``u_prelim_robust`` (N,)
    """
    c = _subject_context(_context(study), quantities)
    study, exp = c["study"], c["exp"]
    names = study.model.names
    theta_true = np.asarray(theta_true, dtype=float)
    t0 = time.perf_counter()
    subject = VirtualSubject.from_study(study, theta_true)
    u_prbs = inputs["prbs"]
    theta_hat, ys, pre, hat_ok = _prelim(c, subject, u_prbs, index, seed, prelim_trials)
    t1 = time.perf_counter()
    try:
        u_hat, dinfo = local_design(exp, theta_hat, solver, workers=1,
                                    start=inputs["local_nominal"],
                                    max_iterations=restart_iterations)
    except InfeasibleStartError as exc:      # no feasible scaling of the start at theta_hat
        u_hat, dinfo = u_prbs, {"status": f"infeasible start ({exc}); the PRBS is used",
                                "iterations": 0, "seconds": 0.0, "ratio": 1.0}
    t2 = time.perf_counter()
    u_route, rinfo = _route_design(c, theta_hat, len(ys) if hat_ok else 0, inputs, index,
                                   seed, route_cover, solver, restart_iterations)
    t3 = time.perf_counter()
    all_inputs = {**inputs, "local_theta_hat": u_hat, "prelim_robust": u_route}
    at_true = exp.maps.at(theta_true)
    rows, fits = [], []
    for d in designs_of(all_inputs):
        row, design_fits = _evaluate_design(c, subject, at_true, index, d, all_inputs[d],
                                            theta_true, theta_hat, seed, trials)
        rows.append(row)
        fits += design_fits
    sub = {"subject": index, **{n: float(v) for n, v in zip(names, theta_true)},
           **{f"quantity_{k}": float(v) for k, v in (quantities or {}).items()},
           **{f"theta_hat_{n}": float(v) for n, v in zip(names, theta_hat)},
           "prelim_trials": prelim_trials, "prelim_fitted": len(ys),
           "prelim_converged": bool(pre is not None and pre.converged),
           "theta_hat_used": bool(hat_ok),
           "local_design_status": dinfo["status"], "local_design_ratio": dinfo["ratio"],
           "local_design_iterations": int(dinfo["iterations"]),
           **{f"prelim_robust_{k}": v for k, v in rinfo.items()}}
    log.info("subject %d evaluated in %.1f s (prelim %.1f, local design %.1f, robust route "
             "%.1f, %d designs' trials %.1f)", index, time.perf_counter() - t0, t1 - t0,
             t2 - t1, t3 - t2, len(rows), time.perf_counter() - t3)
    return {"subject": sub, "rows": rows, "trials": fits, "u_theta_hat": np.asarray(u_hat),
            "u_prelim_robust": np.asarray(u_route)}


def run_population(study, subjects: np.ndarray, inputs: dict, seed: int, trials: int,
                   prelim_trials: int, workers: int | None = None, progress: bool = True,
                   solver=None, route_cover=None, restart_iterations=None,
                   quantities=None) -> list:
    """:func:`evaluate_subject` of every subject, in subject order, on a process pool.

    ``quantities``: per subject its drawn quantities (:func:`population_quantities`) or
    None.

    ``workers`` = 1 runs here; otherwise a spawn pool with one BLAS thread per process.
    Each subject is one task with its own seeds, so the results do not depend on
    ``workers``.
    """
    workers = default_workers() if workers is None else parse_workers(workers)
    workers = max(1, min(workers, len(subjects)))
    shared = {k: np.asarray(v, dtype=float) for k, v in inputs.items()}
    quantities = [None] * len(subjects) if quantities is None else list(quantities)
    args = [(study, i, np.asarray(th, float), shared, seed, trials, prelim_trials, solver,
             route_cover, restart_iterations, q) for i, (th, q) in
            enumerate(zip(subjects, quantities))]
    return run_tasks(evaluate_subject, args, workers, _init_worker, (study,),
                     desc="population", unit="subject", progress=progress)


# ------------------------------------------------------------------ summary
def _design_summary(g: pd.DataFrame, names) -> dict:
    """One design's block of :func:`summarize` (``g``: its per_subject rows)."""
    tr, J = g["trace_F_at_truth"].to_numpy(), g["criterion_at_truth"].to_numpy()
    inside = ~g["clean_past_stops"].astype(bool).to_numpy()
    return {
        "subjects": int(len(g)),
        "trace_F": {"median": float(np.median(tr)), "min": float(np.min(tr)),
                    "q25": float(np.quantile(tr, 0.25)), "q75": float(np.quantile(tr, 0.75)),
                    "max": float(np.max(tr))},
        "criterion": {"median": float(np.median(J)), "worst": float(np.max(J)),
                      "best": float(np.min(J))},
        # the subjects the design keeps inside the stops (noise-free): their worst
        "worst_usable_subject": {
            "subjects_usable": int(inside.sum()),
            "criterion": float(np.max(J[inside])) if inside.any() else None,
            "trace_F": float(np.min(tr[inside])) if inside.any() else None},
        "relmse_mean": {n: float(g[f"relmse_{n}"].mean()) for n in names},
        "relmse_median": {n: float(g[f"relmse_{n}"].median()) for n in names},
        "rms_relmse_median": float(g["rms_relmse"].median()),   # NaN skipped
        "subjects_past_stops_clean": int(g["clean_past_stops"].sum()),
        "subjects_with_trial_past_stops": int((g["trials_hit_stops"] > 0).sum()),
        "trials_past_stops": int(g["trials_hit_stops"].sum()),
        "trials": int(g["trials"].sum()),
        "fits_converged": int(g["trials_converged"].sum()),
        "trials_diverged": int(g["trials_diverged"].sum()),
        "subjects_without_fitted_trial": int(g["rms_relmse"].isna().sum()),
    }


def summarize(per_subject: pd.DataFrame, names, criterion: str) -> dict:
    """Per design: the criterion's distribution over the subjects (and over the subjects it
    keeps inside the stops), the relative MSE per parameter (mean and median over the
    subjects) and the stop counts; and the checks of the robust designs (worst criterion,
    subjects kept inside the stops).

    Parameters
    ----------
    per_subject : the per_subject.csv frame (one row per subject and design)
    names : the estimated parameters
    criterion : the study's criterion name (T: J = -trace F)
    """
    designs = designs_of(per_subject["design"].unique())
    out = {d: _design_summary(per_subject[per_subject["design"] == d], names)
           for d in designs}
    worst = {d: out[d]["criterion"]["worst"] for d in designs}
    local_worst = min(worst["local_nominal"], worst["local_theta_hat"])
    # the lab's accounting: a trial that takes the seat past its stops is aborted and
    # carries no usable information (worst_usable None: some subject gets none)
    usable = {}
    for d in designs:
        g = per_subject[per_subject["design"] == d]
        inside = ~g["clean_past_stops"].astype(bool).to_numpy()
        out[d]["subjects_without_usable_trial"] = int((~inside).sum())
        usable[d] = float(np.max(g["criterion_at_truth"].to_numpy()[inside])) \
            if inside.all() else None
        out[d]["criterion"]["worst_usable"] = usable[d]
    locals_usable = [usable[d] for d in ("local_nominal", "local_theta_hat")]
    robust = [d for d in ("robust_expected", "robust_worst_case", "prelim_robust") if d in out]
    checks = {
        "worst_case_worst_criterion_at_least_local": {
            "holds": bool(worst["robust_worst_case"] <= local_worst),
            "robust_worst_case": worst["robust_worst_case"],
            "local_nominal": worst["local_nominal"], "local_theta_hat": worst["local_theta_hat"],
            "note": f"criterion {criterion} to be minimized (T: -trace F); 'at least' = the "
                    "robust worst-case design's worst subject is no worse than the better of "
                    "the two local designs' worst subjects"},
        "worst_case_worst_usable_criterion_at_least_local": {
            "holds": bool(usable["robust_worst_case"] is not None and all(
                u is None or usable["robust_worst_case"] <= u for u in locals_usable)),
            "robust_worst_case": usable["robust_worst_case"],
            "local_nominal": usable["local_nominal"],
            "local_theta_hat": usable["local_theta_hat"],
            "note": "the same comparison when a subject taken past the stops (noise-free) "
                    "gets no usable trial: null = some subject of the design gets none"},
        "robust_designs_keep_population_inside_stops": {
            "holds": bool(all(out[d]["subjects_past_stops_clean"] == 0
                              and out[d]["subjects_with_trial_past_stops"] == 0
                              for d in robust)),
            **{d: {"clean": out[d]["subjects_past_stops_clean"],
                   "noisy_trials": out[d]["subjects_with_trial_past_stops"]}
               for d in robust}},
    }
    return {"designs": out, "checks": checks}


def population_tables(study, exp, thetas: np.ndarray, inputs: dict, results: list) -> tuple:
    """The files of the comparison and its summary, from :func:`run_population`'s results.

    Returns
    -------
    tables : dict
        ``{"subjects", "inputs", "inputs_theta_hat", "inputs_prelim_robust", "per_subject",
        "trials"}``: the DataFrames of subjects.csv, inputs.csv (t in s and each shared
        design), inputs_theta_hat.csv (each subject's local design at its theta_hat),
        inputs_prelim_robust.csv (each subject's design robust over its prelim posterior),
        per_subject.csv and trials.csv.
    summary : dict
        :func:`summarize` of per_subject, with the prior's ``coverage``.
    """
    sub = pd.DataFrame([r["subject"] for r in results])
    per = pd.DataFrame([row for r in results for row in r["rows"]])
    fits = pd.DataFrame([row for r in results for row in r["trials"]])
    times = np.arange(study.N) * study.T
    inp = pd.DataFrame({"t": times, **{d: inputs[d] for d in DESIGNS if d in inputs}})
    inp_hat = pd.DataFrame({"t": times, **{f"subject_{r['subject']['subject']}":
                                           r["u_theta_hat"] for r in results}})
    inp_route = pd.DataFrame({"t": times, **{f"subject_{r['subject']['subject']}":
                                             r["u_prelim_robust"] for r in results}})
    summ = summarize(per, study.model.names, study.design.criterion)
    sub["slowest_pole"] = [slowest_pole(exp.model, th) for th in thetas]
    robust = [d for d in ("robust_expected", "robust_worst_case", "prelim_robust")
              if d in summ["designs"]]
    summ["coverage"] = coverage(exp, thetas, {
        d: per.loc[per["design"] == d].sort_values("subject")["clean_past_stops"].to_numpy()
        for d in robust})
    return {"subjects": sub, "inputs": inp, "inputs_theta_hat": inp_hat,
            "inputs_prelim_robust": inp_route, "per_subject": per, "trials": fits}, summ


def population_summary(study, study_path, settings: dict, info: dict, summ: dict,
                       subjects: pd.DataFrame) -> dict:
    """summary.json of the comparison.

    ``settings``: the run's settings (subjects, trials, prelim_trials, seed, workers,
    wall_seconds, shared_design_seconds, command); ``info``: the shared designs' info
    (:func:`shared_designs`); ``summ``: :func:`population_tables`' summary;
    ``subjects``: subjects.csv.
    """
    st = settings
    return {
        "study": str(study_path),
        "settings": {"study": str(study_path), "subjects": st["subjects"],
                     "trials": st["trials"], "prelim_trials": st["prelim_trials"],
                     "seed": st["seed"], "cv": sorted(set(map(float, study.prior.cv))),
                     "population": population_name(study.prior),
                     "prior_seed": study.prior.seed, "prior_samples": study.prior.samples,
                     "criterion": study.design.criterion, "estimator": study.estimator,
                     "motor_noise": None if study.motor is None else
                     {"psd": study.motor.psd, "time_constant": study.motor.time_constant,
                      "per_sample_std": study.motor.std(study.T)}, "workers": st["workers"],
                     "fit_start": "the subject's theta_hat (its prelim joint fit)",
                     "route_cover": st.get("route_cover") if st.get("route_cover") is not None
                     else (study.prior.safety.samples if study.prior.safety else 0),
                     "design_iterations": st.get("design_iterations",
                                                 study.design.max_iterations),
                     "restart_iterations": st.get("restart_iterations"),
                     "wall_seconds": st["wall_seconds"],
                     "shared_design_seconds": st["shared_design_seconds"],
                     "command": st["command"]},
        "designs_info": info,
        **summ,
        "theta_hat_unusable": int((~subjects["theta_hat_used"]).sum()),
        "note": "criterion and trace F: the linear maps' Fisher information at each subject's "
                "true theta (noise-free); relmse: mean over the subject's trials of "
                "(estimate / truth - 1)^2; past stops: the noise-free nonlinear simulation "
                "of the subject (clean) and the noisy trials (hit_stops)",
    }

