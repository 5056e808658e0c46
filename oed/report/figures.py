"""Report figures: the paper's Figs. 4 and 5 and the parameter-variance figure.

* :func:`figure4` -- the optimal input ``u*`` over time and the cost ``J``
  against the design iteration (Priess et al. 2015, Fig. 4).
* :func:`figure5` -- the simulated response to ``u*`` (every model output,
  the measured ones together) with their bounds and the normalized autocorrelation
  of ``u*`` inside its band around the PRBS autocorrelation (Fig. 5).
* :func:`variance_figure` -- the spread of the parameter estimates under the
  PRBS and the optimal input, one panel per parameter (the data behind the
  paper's Table 1), with the Cramer-Rao interval when it is known.
* :func:`inputs_figure` -- the relative errors of the estimates under the PRBS,
  the labs' baselines and u* side by side, with the predicted +-1 sigma and the
  fits that end at a bound of the box.

The functions take plain numpy / pandas inputs and write one PNG each.  They
build a :class:`matplotlib.figure.Figure` directly (no ``pyplot``, no global
backend switch, no display needed) and write it atomically through
:func:`oed.files.formats.atomic_path`: a failing write leaves neither a temporary file
nor a clobbered target behind.

Units: time in s, torques in Nm, angles in rad; ``J``, ``trace F`` and the
autocorrelation ``rho`` as delivered by the design (dimensionless for the
relative scaling).
"""
from __future__ import annotations

import logging
import math
from pathlib import Path

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

from oed.files.atomic import atomic_path
from oed.report.style import (COLORS, DPI, ESTIMATOR_STYLE, INPUT_LABELS,
                              INPUT_ORDER, LEGEND_OUTSIDE, RC_STYLE, SERIES, SHORT_LABELS,
                              input_color, math_label, unit_text)
from oed.experiment.signals import autocorr
from oed.studies.variance import at_bound

__all__ = ["figure4", "figure5", "variance_figure", "baselines_figure", "estimator_figure",
           "inputs_figure", "draw", "design_jobs", "COLORS"]

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------- several at once
def draw(jobs) -> list:
    """Draw several figures: ``jobs`` = [(function, args, kwargs), ...] of this module.

    The figures are drawn here, one after the other: they take a few seconds of a
    design run (about 4.5 s of CPU for the three of the small study), and drawing
    them in forked processes saved at most half of that on idle cores and nothing
    on busy ones, for worker processes a kill could leave behind.  Returns the
    functions' results in job order; an exception in a job is raised here.
    """
    return [fn(*args, **kwargs) for fn, args, kwargs in jobs]


# --------------------------------------------------------------------------- validation
def _vector(name: str, x, n: int | None = None, min_len: int = 1) -> np.ndarray:
    """``x`` as a finite float vector (of length ``n`` if given), else ValueError."""
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array: {exc}") from None
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {a.shape}")
    if n is not None and a.size != n:
        raise ValueError(f"{name} must have length {n}, got {a.size}")
    if a.size < min_len:
        raise ValueError(f"{name} needs at least {min_len} values, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return a


def _matrix(name: str, x, shape: tuple[int, int]) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array: {exc}") from None
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return a


def _positive(name: str, x) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {x!r}") from None
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be a finite number > 0, got {x!r}")
    return v


def _times(name: str, t, n: int | None = None) -> np.ndarray:
    t = _vector(name, t, n, min_len=2)
    if np.any(np.diff(t) <= 0.0):
        raise ValueError(f"{name} must be strictly increasing")
    return t


def _history_frame(history) -> pd.DataFrame:
    """The design history as a DataFrame with finite columns iteration, J, trace_F."""
    if isinstance(history, pd.DataFrame):
        h = history
    else:
        try:
            rows = list(history)
        except TypeError:
            raise ValueError("history must be a list of dicts or a DataFrame") from None
        if not all(isinstance(r, dict) for r in rows):
            raise ValueError("history must be a list of dicts or a DataFrame")
        h = pd.DataFrame(rows)
    missing = [k for k in ("iteration", "J", "trace_F") if k not in h.columns]
    if missing:
        raise ValueError(f"history lacks the column(s) {missing}")
    if len(h) == 0:
        raise ValueError("history is empty")
    out = pd.DataFrame({k: _vector(f"history[{k!r}]", h[k].to_numpy())
                        for k in ("iteration", "J", "trace_F")})
    return out


# --------------------------------------------------------------------------- helpers
def _save(fig: Figure, out_path) -> Path:
    """Write ``fig`` as PNG atomically; return the target path."""
    out = Path(out_path)
    with atomic_path(out, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    log.debug("wrote %s", out)
    return out


def _step_xy(t: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Extend a zero-order-hold signal by one sample so its last step is drawn."""
    return np.append(t, t[-1] + (t[-1] - t[-2])), np.append(u, u[-1])


def _bounds(ax, limit: float, color: str = COLORS["bound"], label: str | None = "bounds",
            lw: float = 1.1) -> None:
    ax.axhline(limit, color=color, ls="--", lw=lw, label=label)
    ax.axhline(-limit, color=color, ls="--", lw=lw)


def _symmetric_ylim(ax, data_max: float, limit: float | None) -> None:
    """Symmetric y range covering the data and the bound with a little head room.

    A bound more than 100 times beyond the data (e.g. an input limit of 1e308) is left
    off the chart: the data would be a flat line, and 1.12 x 1e308 overflows.
    """
    if limit and data_max > 0.0 and not limit <= 100.0 * data_max:
        limit = None
    top = max(data_max, limit or 0.0)
    if top > 0.0:
        ax.set_ylim(-1.12 * top, 1.12 * top)


# --------------------------------------------------------------------------- Fig. 4
def _figure4_inputs(ax_u, t, u_opt, u_start, limit, input_name: str,
                    input_unit: str) -> None:
    """Fig. 4, top: the start input and u* (steps) against time, with the input limits."""
    ts, us = _step_xy(t, u_start)
    ax_u.plot(ts, us, drawstyle="steps-post", color=COLORS["prbs"], lw=1.0, alpha=0.65,
              label="start (PRBS)")
    ts, uo = _step_xy(t, u_opt)
    ax_u.plot(ts, uo, drawstyle="steps-post", color=COLORS["optimal"], lw=1.3,
              label=r"optimal $u^\star$")
    if limit is not None:
        _bounds(ax_u, limit, label=f"limits ±{limit:g} {input_unit}".rstrip())
    _symmetric_ylim(ax_u, float(max(np.abs(u_opt).max(), np.abs(u_start).max())), limit)
    ax_u.set_xlim(ts[0], ts[-1])
    ax_u.set_xlabel("time $t$ (s)")
    ax_u.set_ylabel(f"input {math_label(input_name)}" + (f" ({input_unit})" if input_unit else ""))
    ax_u.set_title(r"Optimal input sequence $u^\star$")
    ax_u.legend(**LEGEND_OUTSIDE)


def _figure4_cost(ax_j, h: pd.DataFrame, multistart, warm_start=None) -> None:
    """Fig. 4, bottom: the cost J per iteration, with the trace F ratio (and the starts,
    and the warm start the iterations began from)."""
    it, J, trF = h["iteration"].to_numpy(), h["J"].to_numpy(), h["trace_F"].to_numpy()
    ax_j.plot(it, J, "o-", color=COLORS["optimal"], ms=4, lw=1.0, mfc="white", mew=1.2)
    best = multistart["best_label"] if multistart and multistart.get("best") else None
    origin = "the PRBS" if best is None else best          # the start the run began from
    warm = warm_start if warm_start and warm_start.get("used") else None
    start_label = "warm start" if warm is not None else \
        "start (PRBS)" if best is None else f"start ({best})"
    ax_j.plot(it[:1], J[:1], "o", color=COLORS["prbs"], ms=6, label=start_label)
    ax_j.plot(it[-1:], J[-1:], "o", color=COLORS["optimal"], ms=6, label=r"final $u^\star$")
    t_opt = bool(np.allclose(J, -trF, rtol=1e-9, atol=0.0))
    ax_j.set_ylabel(r"cost $J = -\mathrm{tr}\,F$" if t_opt else "cost $J$")
    ax_j.set_xlabel("iteration $i$")
    ax_j.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax_j.set_title("Objective against iteration")
    if it.size > 1:
        ax_j.set_xlim(it[0] - 0.03 * (it[-1] - it[0]) - 0.5,
                      it[-1] + 0.03 * (it[-1] - it[0]) + 0.5)
    ms = multistart if multistart and multistart.get("starts", 1) > 1 else None
    if trF[0] != 0.0:
        ratio = trF[-1] / trF[0] if ms is None else ms["ratios"][ms["best"]]
        extra = "" if ms is None else (
            f"\nbest of {ms['starts']} starts ({ms['best_label']}); all: "
            + ", ".join(f"{r:.3g}" for r in ms["ratios"]))
        ax_j.text(0.98, 0.93,
                  r"$\mathrm{tr}\,F(u^\star)\,/\,\mathrm{tr}\,F(\mathrm{PRBS})$"
                  f" = {ratio:.3g}\n"
                  f"{int(it[-1]) if float(it[-1]).is_integer() else it[-1]:g} iterations"
                  + ("" if warm is None else
                     f", after {warm['iterations']} on the linear limits\n(that design "
                     f"x {warm['alpha']:.3f} is the warm start; J = {warm['J_start']:.4g} at "
                     f"{origin})")
                  + extra,
                  transform=ax_j.transAxes, ha="right", va="top",
                  bbox={"boxstyle": "round,pad=0.35", "fc": "white", "ec": "0.7"})
    ax_j.legend(**LEGEND_OUTSIDE)


def figure4(t, u_opt, u_start, history, out_path, input_limit=None, multistart=None, *,
            input_name: str = "u", input_unit: str = "Nm", warm_start=None) -> Path:
    """Fig. 4 of the paper: the optimal input and the cost against the iteration.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times ``t_k = k T`` (s), strictly increasing, N >= 2.
    u_opt : array_like, shape (N,)
        The optimal input ``u*`` (Nm), held constant over each sample period.
    u_start : array_like, shape (N,)
        The start input of the design (the baseline PRBS, Nm), drawn faintly
        behind ``u*``.
    history : list of dict or pandas.DataFrame
        One row per accepted iterate with at least the keys/columns
        ``iteration``, ``J`` (the cost, ``-trace F`` for T-optimal) and
        ``trace_F``; row 0 is the start input.
    out_path : str or os.PathLike
        Target PNG file; its parent directory is created if needed.
    input_limit : float, optional
        Input bound ``|u_k| <= input_limit`` (Nm), drawn as dashed lines.
    multistart : dict, optional
        ``DesignResult.multistart`` (keys ``starts``, ``ratios``, ``best``,
        ``best_label``): with more than one start the ratio shown is the best
        start's (against the PRBS) and the spread of all starts is listed;
        ``history`` is then the best start's.
    input_name, input_unit : str
        The model's input and its unit (the axis label; the seated-balance torque
        ``u`` in Nm by default).
    warm_start : dict, optional
        ``DesignResult.warm_start`` (keys ``used``, ``alpha``, ``J_start``,
        ``iterations``): when used, row 0 of ``history`` is the scaled design on the
        linear limits, and the legend and the box say so.

    Returns
    -------
    pathlib.Path
        ``out_path``.

    Raises
    ------
    ValueError
        On arrays of the wrong shape or with non-finite values, times that
        are not increasing, a history without the required columns, or a
        non-positive ``input_limit``.
    """
    t = _times("t", t)
    n = t.size
    u_opt = _vector("u_opt", u_opt, n)
    u_start = _vector("u_start", u_start, n)
    h = _history_frame(history)
    limit = None if input_limit is None else _positive("input_limit", input_limit)

    with matplotlib.rc_context(RC_STYLE):
        fig = Figure(figsize=(9, 6.5), layout="constrained")
        ax_u, ax_j = fig.subplots(2, 1, gridspec_kw={"height_ratios": [3, 2]})

        _figure4_inputs(ax_u, t, u_opt, u_start, limit, input_name, input_unit)
        _figure4_cost(ax_j, h, multistart, warm_start)
        fig.suptitle("Time-domain optimal input design (cf. Priess et al. 2015, Fig. 4)",
                     fontsize=12)
        return _save(fig, out_path)


# --------------------------------------------------------------------------- Fig. 5


def _figure5_names(outputs, units, measured) -> tuple[list, list, list]:
    """Fig. 5's output names, their units and the measured ones (the top panel), checked."""
    outputs = list(outputs)
    ny = len(outputs)
    if ny < 1 or len(set(outputs)) != ny:
        raise ValueError(f"outputs must be distinct names, got {outputs!r}")
    units = [""] * ny if units is None else list(units)
    if len(units) != ny:
        raise ValueError(f"units must have {ny} entries, got {len(units)}")
    top = list(measured) if measured else outputs[:1]
    if not set(top) <= set(outputs):
        raise ValueError(f"measured {top!r} are not all among the outputs {outputs!r}")
    return outputs, units, top


def _figure5_limits(limits, outputs: list) -> dict:
    """``{output: bound > 0}`` of Fig. 5's limits (None: no bound), checked."""
    if not isinstance(limits, dict):
        raise ValueError("limits must be a dict {output name: bound}")
    unknown = [k for k in limits if k not in outputs]
    if unknown:
        raise ValueError(f"limits has the key(s) {unknown}, not among the outputs {outputs}")
    return {k: _positive(f"limits[{k!r}]", v) for k, v in limits.items() if v is not None}


def _figure5_rho(lags, rho_opt, rho_prbs, beta, rho_others) -> tuple:
    """Fig. 5's lags (M,), autocorrelations (M,) each, band half width and further
    inputs' autocorrelations ``{name: (M,)}``, checked."""
    lags = _times("lags", lags) if np.size(lags) > 1 else _vector("lags", lags)
    m = lags.size
    rho_opt = _vector("rho_opt", rho_opt, m)
    rho_prbs = _vector("rho_prbs", rho_prbs, m)
    beta = _positive("beta", beta)
    rho_others = {k: _vector(f"rho_others[{k!r}]", v, m) for k, v in (rho_others or {}).items()}
    return lags, rho_opt, rho_prbs, beta, rho_others


def _figure5_outputs(ax, names, t_out, y_opt, y_prbs, outputs, units, lim: dict,
                     first: bool) -> None:
    """One output panel of Fig. 5: ``names`` under u* (and faintly the PRBS), their bounds."""
    cols = [outputs.index(o) for o in names]
    peak = 0.0
    for k, (o, c) in enumerate(zip(names, cols)):
        color = SERIES[k % len(SERIES)]
        if y_prbs is not None:
            ax.plot(t_out, y_prbs[:, c], color=COLORS["prbs"], lw=0.9, alpha=0.55,
                    ls="-" if k == 0 else ":", label=f"{math_label(o)} (PRBS)")
            peak = max(peak, float(np.abs(y_prbs[:, c]).max()))
        ax.plot(t_out, y_opt[:, c], color=color, lw=1.4,
                label=rf"{math_label(o)} ($u^\star$)")
        peak = max(peak, float(np.abs(y_opt[:, c]).max()))
    bounds = {o: lim[o] for o in names if o in lim}
    if bounds and len(set(bounds.values())) == 1:
        b = next(iter(bounds.values()))
        _bounds(ax, b, label=f"bounds ±{b:g} {units[cols[0]]}".rstrip())
    else:
        for k, o in enumerate(names):
            if o in bounds:
                _bounds(ax, bounds[o], color=SERIES[k % len(SERIES)],
                        label=f"{math_label(o)} bounds ±{bounds[o]:g} "
                              f"{units[outputs.index(o)]}".rstrip())
    _symmetric_ylim(ax, peak, max(bounds.values()) if bounds else None)
    unit = units[cols[0]]
    ax.set_ylabel(", ".join(math_label(o) for o in names) + (f" ({unit})" if unit else ""))
    title = ("Simulated " if first else "") + ", ".join(math_label(o) for o in names)
    if len(names) == 1 and names[0] in lim:
        pk = float(np.abs(y_opt[:, cols[0]]).max())
        title += f" (peak {pk:.3g} {unit}, {100.0 * pk / lim[names[0]]:.0f} % of bound)"
    ax.set_title(title, fontsize=10)
    ax.legend(**LEGEND_OUTSIDE)


def _figure5_autocorr(ax_r, lags, rho_opt, rho_prbs, beta: float, rho_others: dict) -> None:
    """Fig. 5, bottom: the autocorrelation of u* in the band around the PRBS's (Eq. (7))."""
    m = lags.size
    lo, hi = rho_prbs - beta, rho_prbs + beta
    ax_r.fill_between(lags, lo, hi, color=COLORS["band"], alpha=0.22, lw=0,
                      label=rf"$\rho(\mathrm{{PRBS}}) \pm \beta$, $\beta$ = {beta:g}")
    ax_r.plot(lags, lo, color=COLORS["bound"], ls="--", lw=0.9)
    ax_r.plot(lags, hi, color=COLORS["bound"], ls="--", lw=0.9)
    ax_r.plot(lags, rho_prbs, color=COLORS["prbs"], lw=1.3, label=r"$\rho(\mathrm{PRBS})$")
    for k, r in rho_others.items():
        ax_r.plot(lags, r, color=input_color(k, list(rho_others)), lw=0.9, alpha=0.8,
                  label=rf"$\rho$({INPUT_LABELS.get(k, k)}), band not applied")
    ax_r.plot(lags, rho_opt, "o-", color=COLORS["optimal"], lw=0.8, ms=2.8 if m > 60 else 4,
              label=r"$\rho(u^\star)$")
    ax_r.axhline(0.0, color="0.3", lw=0.6)
    pad = 0.01 * (lags[-1] - lags[0]) if m > 1 else 0.5
    ax_r.set_xlim(lags[0] - pad, lags[-1] + pad)
    ax_r.set_xlabel("lag $j$ (samples)")
    ax_r.set_ylabel(r"$\rho_j = R_{uu}(j)\,/\,R_{uu}(0)$")
    ax_r.set_title("Normalized autocorrelation of the input")
    ax_r.legend(**LEGEND_OUTSIDE)


def figure5(t_out, y_opt, limits, lags, rho_opt, rho_prbs, beta, out_path,
            y_prbs=None, rho_others=None, *, outputs, units=None, measured=None) -> Path:
    """Fig. 5 of the paper: the simulated response to ``u*`` and its autocorrelation.

    Panels, top to bottom: the measured outputs together (for seated
    balance the angles ``a1``, ``a2``) with their bounds; one panel for each
    other output with its bound (``delta``, ``u_h``); the normalized
    autocorrelation ``rho_j`` of ``u*`` against the lag ``j`` inside the band
    ``rho_prbs -+ beta`` of Eq. (7).

    Parameters
    ----------
    t_out : array_like, shape (N,)
        Output times (s), strictly increasing, N >= 2.
    y_opt : array_like, shape (N, ny)
        Model outputs under ``u*``, one column per name in ``outputs``.
    limits : dict
        Output bounds ``|y| <= limits[name]`` (> 0) for some of the outputs;
        an output without a limit is drawn without bounds.
    lags : array_like, shape (M,)
        Lags ``j`` (samples) of the autocorrelation, strictly increasing.
    rho_opt, rho_prbs : array_like, shape (M,)
        Normalized autocorrelation ``rho_j`` of ``u*`` and of the PRBS.
    beta : float
        Half width of the autocorrelation band (> 0).
    out_path : str or os.PathLike
        Target PNG file; its parent directory is created if needed.
    y_prbs : array_like, shape (N, ny), optional
        The same outputs under the PRBS, drawn faintly for comparison.
    rho_others : dict, optional
        ``{name: (M,) rho}`` of further inputs (the labs' baselines), drawn
        thinly in the autocorrelation panel; the band does not apply to them.
    outputs : sequence of str (ny,)
        The output names (the model's).
    units : sequence of str (ny,), optional
        Their units.
    measured : sequence of str, optional
        The outputs drawn together in the top panel (default: the first).

    Returns
    -------
    pathlib.Path
        ``out_path``.

    Raises
    ------
    ValueError
        On arrays of the wrong shape or with non-finite values, a limit for an
        unknown output or a non-positive limit, or a non-positive ``beta``.
    """
    outputs, units, top = _figure5_names(outputs, units, measured)
    ny = len(outputs)
    t_out = _times("t_out", t_out)
    n = t_out.size
    y_opt = _matrix("y_opt", y_opt, (n, ny))
    y_prbs = None if y_prbs is None else _matrix("y_prbs", y_prbs, (n, ny))
    lim = _figure5_limits(limits, outputs)
    lags, rho_opt, rho_prbs, beta, rho_others = _figure5_rho(lags, rho_opt, rho_prbs, beta,
                                                             rho_others)

    panels = [top] + [[o] for o in outputs if o not in top]
    with matplotlib.rc_context(RC_STYLE):
        fig = Figure(figsize=(10, 3.2 + 1.9 * len(panels)), layout="constrained")
        axes = fig.subplots(len(panels) + 1, 1, gridspec_kw={
            "height_ratios": [3] + [2] * (len(panels) - 1) + [2.6]})
        for ax in axes[1:-1]:
            ax.sharex(axes[0])
        for ax, names in zip(axes[:-1], panels):
            _figure5_outputs(ax, names, t_out, y_opt, y_prbs, outputs, units, lim,
                             first=ax is axes[0])
        axes[-2].set_xlabel("time $t$ (s)")
        axes[0].set_xlim(t_out[0], t_out[-1])
        for ax in axes[:-2]:
            ax.tick_params(labelbottom=False)
        _figure5_autocorr(axes[-1], lags, rho_opt, rho_prbs, beta, rho_others)
        fig.suptitle("Simulated response to the optimal input (cf. Priess et al. 2015, Fig. 5)",
                     fontsize=12)
        return _save(fig, out_path)


# --------------------------------------------------------------------------- variances
def _estimates_checked(estimates, theta_true, names, units) -> tuple:
    """The variance figure's inputs checked: (names, theta_true (p,), units or None,
    values (trials, p), input labels (trials,))."""
    if not isinstance(estimates, pd.DataFrame):
        raise ValueError("estimates must be a pandas DataFrame")
    names = [str(s) for s in names]
    p = len(names)
    if p == 0:
        raise ValueError("names is empty")
    if len(set(names)) != p:
        raise ValueError("names contains duplicates")
    missing = [c for c in ["input", *names] if c not in estimates.columns]
    if missing:
        raise ValueError(f"estimates lacks the column(s) {missing}")
    if len(estimates) == 0:
        raise ValueError("estimates has no rows")
    theta_true = _vector("theta_true", theta_true, p)
    if units is not None:
        units = [str(s) for s in units]
        if len(units) != p:
            raise ValueError(f"units must have length {p}, got {len(units)}")
    try:
        values = estimates[names].to_numpy(dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"estimates must hold numbers: {exc}") from None
    labels = estimates["input"].astype(str).to_numpy()
    return names, theta_true, units, values, labels


def _crb_sd(crb_var, inputs: list, p: int) -> dict:
    """``{input: (p,) Cramer-Rao standard deviations}`` of ``crb_var`` (variances), checked."""
    crb_sd = {}
    if crb_var is not None:
        if not isinstance(crb_var, dict):
            raise ValueError("crb_var must be a dict input -> array of variances")
        for key, var in crb_var.items():
            if key not in inputs:
                raise ValueError(f"crb_var names the input {key!r}, which is not in "
                                 f"estimates['input'] ({inputs})")
            v = np.asarray(var, dtype=float)
            if v.shape != (p,):
                raise ValueError(f"crb_var[{key!r}] must have shape ({p},), got {v.shape}")
            if np.any(v[~np.isnan(v)] < 0.0) or np.any(np.isinf(v)):
                raise ValueError(f"crb_var[{key!r}] must be finite and >= 0 (NaN: unknown)")
            crb_sd[key] = np.sqrt(v)
    return crb_sd


def _variance_panel(ax, data: list, inputs: list, colors: dict, truth: float, sd: dict,
                    title: str, rng) -> None:
    """One parameter of the variance figure: a box per input with its estimates, the
    truth, the Cramer-Rao interval (``sd``: {input: standard deviation}) and the ratio."""
    pos = np.arange(len(inputs), dtype=float)
    data = [d[np.isfinite(d)] for d in data]
    for x, k in zip(pos, inputs):
        s = sd.get(k)
        if s is not None and np.isfinite(s):
            ax.fill_between([x - 0.42, x + 0.42], truth - s, truth + s, color=colors[k],
                            alpha=0.13, lw=0.8, ec=colors[k], ls="--", zorder=0)
    ok = [j for j, d in enumerate(data) if d.size > 0]
    if ok:
        bp = ax.boxplot([data[j] for j in ok], positions=pos[ok], widths=0.5,
                        patch_artist=True, showfliers=False, manage_ticks=False,
                        medianprops={"color": "black", "lw": 1.2},
                        whiskerprops={"lw": 0.9}, capprops={"lw": 0.9})
        for patch, j in zip(bp["boxes"], ok):
            patch.set_facecolor(colors[inputs[j]])
            patch.set_alpha(0.35)
            patch.set_edgecolor(colors[inputs[j]])
        for j in ok:
            xj = pos[j] + rng.uniform(-0.12, 0.12, data[j].size)
            ax.plot(xj, data[j], "o", ms=2.6, color=colors[inputs[j]], alpha=0.8,
                    mew=0, zorder=3)
    ax.axhline(truth, color=COLORS["true"], lw=1.1, ls="-", zorder=2)
    ax.set_xticks(pos, [SHORT_LABELS.get(k, k) for k in inputs],
                  **({"rotation": 30, "ha": "right", "rotation_mode": "anchor",
                      "fontsize": 8.5} if len(inputs) > 2 else {}))
    ax.set_xlim(-0.6, pos[-1] + 0.6)
    ax.grid(axis="x", visible=False)
    ax.set_title(title, fontsize=10.5, loc="left")
    ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 4), useOffset=False)
    if "prbs" in inputs and "optimal" in inputs:
        vp = data[inputs.index("prbs")]
        vo = data[inputs.index("optimal")]
        if vp.size > 1 and vo.size > 1 and np.var(vp, ddof=1) > 0.0:
            r = np.var(vo, ddof=1) / np.var(vp, ddof=1)
            ax.set_title(f"ratio {r:.2g}", fontsize=8.5, loc="right", color="0.25")


def _variance_legend(ax, inputs: list, colors: dict, crb_sd: dict, labels) -> None:
    """The variance figure's legend, in its spare panel ``ax``."""
    handles = [Patch(fc=colors[k], ec=colors[k], alpha=0.5,
                     label=f"{INPUT_LABELS.get(k, k)} estimates") for k in inputs]
    handles.append(Line2D([], [], color=COLORS["true"], lw=1.1, label="true value"))
    for k in inputs:
        if k in crb_sd and np.any(np.isfinite(crb_sd[k])):
            handles.append(Patch(fc=colors[k], ec=colors[k], alpha=0.13, ls="--",
                                 label=f"±1σ Cramér-Rao ({INPUT_LABELS.get(k, k)})"))
    counts = ", ".join(f"{INPUT_LABELS.get(k, k)}: {int(np.sum(labels == k))}"
                       for k in inputs)
    if "prbs" in inputs and "optimal" in inputs:
        handles.append(Line2D([], [], ls="none",
                              label="ratio: sample variance\noptimal / PRBS"))
    ax.legend(handles=handles, loc="center", frameon=False, fontsize=9,
              title=f"trials ({counts})", title_fontsize=8.5)


def variance_figure(estimates, theta_true, names, out_path, crb_var=None, units=None) -> Path:
    """Spread of the parameter estimates under the PRBS and the optimal input.

    One panel per parameter (four columns; a spare panel holds the legend):
    a box plot per input with the individual estimates overlaid, the true
    value as a horizontal line and, if ``crb_var`` is given, the ``-+1``
    sigma Cramer-Rao interval around the true value per input.  Each panel
    also states the ratio of the sample variances (optimal / PRBS), the
    quantity of the paper's Table 1.

    Parameters
    ----------
    estimates : pandas.DataFrame
        One row per fitted trial: a column ``input`` (``"prbs"`` or
        ``"optimal"``; further labels get their own colour) and one column
        per entry of ``names``.  NaN estimates (failed fits) are ignored.
    theta_true : array_like, shape (p,)
        True parameter values, in the order of ``names``.
    names : sequence of str, length p
        Parameter names (columns of ``estimates``).
    out_path : str or os.PathLike
        Target PNG file; its parent directory is created if needed.
    crb_var : dict, optional
        ``input -> array (p,)`` of Cramer-Rao variances per parameter;
        non-negative, NaN for unknown.  Keys must be labels in
        ``estimates["input"]``.
    units : sequence of str, length p, optional
        Units shown in the panel titles.

    Returns
    -------
    pathlib.Path
        ``out_path``.

    Raises
    ------
    ValueError
        Missing columns, no rows, ``theta_true``/``units``/``crb_var``
        entries of the wrong length, negative variances or unknown inputs.
    """
    names, theta_true, units, values, labels = _estimates_checked(estimates, theta_true,
                                                                    names, units)
    p = len(names)
    present = list(dict.fromkeys(labels))
    others = [k for k in present if k not in INPUT_ORDER]
    # the PRBS first, u* last, further inputs (the labs' baselines) between them
    inputs = [k for k in ("prbs",) if k in present] + others + \
        [k for k in ("optimal",) if k in present]
    crb_sd = _crb_sd(crb_var, inputs, p)

    ncols = 4
    nrows = math.ceil((p + 1) / ncols)
    colors = {k: input_color(k, others) for k in inputs}
    rng = np.random.default_rng(0)       # jitter of the overlaid points (cosmetic only)
    with matplotlib.rc_context(RC_STYLE):
        fig = Figure(figsize=(10, 2.45 * nrows + 0.6), layout="constrained")
        axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
        for i, name in enumerate(names):
            title = name if units is None or not units[i] else f"{name} ({unit_text(units[i])})"
            _variance_panel(axes[i], [values[labels == k, i] for k in inputs], inputs, colors,
                            theta_true[i], {k: sd[i] for k, sd in crb_sd.items()}, title, rng)
        for ax in axes[p:]:
            ax.set_axis_off()
        _variance_legend(axes[p], inputs, colors, crb_sd, labels)
        fig.suptitle("Parameter estimates: PRBS vs optimal input" if len(inputs) <= 2 else
                     "Parameter estimates under each input", fontsize=12)
        return _save(fig, out_path)


# --------------------------------------------------------------------------- baselines
def _baselines_row(row_axes, t, u, y, color: str, title: str, lim_u: float, lim_y,
                   input_name: str, input_unit: str, output_name: str,
                   output_unit: str) -> None:
    """One input of the baselines figure: its time course, the seat response and its
    amplitude spectrum."""
    n = t.size
    T = float(t[1] - t[0])
    freq = np.fft.rfftfreq(n, T)
    ax_u, ax_y, ax_f = row_axes
    ts, us = _step_xy(t, u)
    ax_u.plot(ts, us, drawstyle="steps-post", color=color, lw=1.1)
    _bounds(ax_u, lim_u, label=None, lw=0.9)
    _symmetric_ylim(ax_u, float(np.abs(u).max()), lim_u)
    ax_u.set_xlim(ts[0], ts[-1])
    ax_u.set_ylabel(f"{input_name} ({input_unit})")
    ax_u.set_title(title, loc="left", fontsize=10)
    ax_y.plot(t + T, y, color=color, lw=1.1)
    if lim_y is not None:
        _bounds(ax_y, lim_y, label=None, lw=0.9)
    _symmetric_ylim(ax_y, float(np.abs(y).max()), lim_y)
    ax_y.set_xlim(t[0], t[-1] + T)
    ax_y.set_ylabel(f"{output_name} ({output_unit})")
    ax_y.set_title(f"model response {output_name}" + (
        f" (limit ±{lim_y:g} {output_unit})" if lim_y is not None else ""), loc="left",
        fontsize=10)
    amp = np.abs(np.fft.rfft(u)) / n
    ax_f.vlines(freq[1:], 0.0, amp[1:], color=color, lw=1.0)
    ax_f.set_xlim(0.0, freq[-1])
    ax_f.set_ylim(bottom=0.0)
    ax_f.set_ylabel(f"|U(f)| / N ({input_unit})")
    ax_f.set_title("amplitude spectrum", loc="left", fontsize=10)


def baselines_figure(t, inputs: dict, seat: dict, ratios: dict, input_limit, seat_limit,
                     out_path, output_name: str = "a1", labels: dict | None = None, *,
                     input_name: str = "u", input_unit: str = "Nm",
                     output_unit: str = "rad") -> Path:
    """The compared inputs side by side: time course, seat response and spectrum.

    One row per input (the PRBS, the labs' baselines at their largest feasible
    amplitude, u*): the input against time with the input limits, the
    model's response of the seat angle with its stops, and the amplitude
    spectrum ``|DFT(u)| / N`` against frequency, with the trace F ratio of
    the input against the PRBS in the row's title.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times ``k T`` (s), strictly increasing.
    inputs : dict
        ``{name: (N,) input in Nm}``, drawn in this order.
    seat : dict
        ``{name: (N,) seat angle in rad}`` at ``t + T``, same keys as ``inputs``.
    ratios : dict
        ``{name: trace F(input) / trace F(PRBS)}``, same keys.
    input_limit, seat_limit : float
        Input bound (Nm) and seat stops (rad), > 0.
    out_path : str or os.PathLike
        Target PNG file.
    output_name : str
        Name of the seat-angle output (for the axis label).
    input_name, input_unit, output_unit : str
        The model's input, its unit and the output's unit (labels); seat_limit may
        be None (the output has no limit).
    labels : dict, optional
        Display names of the inputs.

    Returns
    -------
    pathlib.Path
        ``out_path``.
    """
    t = _times("t", t)
    n = t.size
    if not inputs or set(inputs) != set(seat) or set(inputs) != set(ratios):
        raise ValueError("inputs, seat and ratios must be non-empty dicts with the same keys")
    u = {k: _vector(f"inputs[{k!r}]", v, n) for k, v in inputs.items()}
    y = {k: _vector(f"seat[{k!r}]", seat[k], n) for k in inputs}
    lim_u = _positive("input_limit", input_limit)
    lim_y = None if seat_limit is None else _positive("seat_limit", seat_limit)
    labels = {**INPUT_LABELS, **(labels or {})}
    others = [k for k in u if k not in INPUT_ORDER]
    with matplotlib.rc_context(RC_STYLE):
        fig = Figure(figsize=(12, 1.9 * len(u) + 0.9), layout="constrained")
        axes = fig.subplots(len(u), 3, squeeze=False,
                            gridspec_kw={"width_ratios": [2.2, 2.2, 1.6]})
        for row, k in enumerate(u):
            _baselines_row(axes[row], t, u[k], y[k], input_color(k, others),
                           f"{labels.get(k, k)}: peak {np.abs(u[k]).max():.3g} {input_unit}, "
                           f"tr F / tr F(PRBS) = {ratios[k]:.3g}", lim_u, lim_y, input_name,
                           input_unit, output_name, output_unit)
            if row < len(u) - 1:
                for ax in axes[row]:
                    ax.tick_params(labelbottom=False)
        axes[-1, 0].set_xlabel("time $t$ (s)")
        axes[-1, 1].set_xlabel("time $t$ (s)")
        axes[-1, 2].set_xlabel("frequency (Hz)")
        fig.suptitle("The compared inputs: the PRBS at its study amplitude, the labs' "
                     "baselines at their largest feasible amplitude, u*\n"
                     f"(input limit ±{lim_u:g} {input_unit} and output limit dashed)", fontsize=12)
        return _save(fig, out_path)


# --------------------------------------------------------------------------- estimators
def _estimator_box(ax, x, pos: float, width: float, c: str, st: dict, rng) -> None:
    """One (input, estimator) box of the estimator figure: the relative errors ``x`` (%)
    at ``pos`` with the trials overlaid and the RMS error above."""
    bp = ax.boxplot([x], positions=[pos], widths=0.8 * width, patch_artist=True,
                    showfliers=False, manage_ticks=False,
                    medianprops={"color": "black", "lw": 1.1},
                    whiskerprops={"lw": 0.8}, capprops={"lw": 0.8})
    for patch in bp["boxes"]:
        patch.set_facecolor(c)
        patch.set_alpha(st["alpha"])
        patch.set_edgecolor(c)
        patch.set_hatch(st["hatch"])
    xj = pos + rng.uniform(-0.18, 0.18, x.size) * width
    ax.plot(xj, x, "o", ms=1.8, color=c, alpha=0.6, mew=0, zorder=3)
    rmse = math.sqrt(float(np.mean(x ** 2)))
    ax.annotate(f"{rmse:.2g}", (pos, 1.0), xycoords=("data", "axes fraction"),
                ha="center", va="top", fontsize=7, color="0.25")


def estimator_figure(estimates, theta_true, names, out_path, units=None,
                     inputs=("prbs", "optimal")) -> Path:
    """The estimate distributions of each estimator against the truth, per input.

    One panel per parameter: the relative error ``estimate / true - 1`` in
    percent, a box per (input, estimator) with the trials overlaid, grouped by
    input (PRBS left, u* right), the linear estimator hatched; zero (the truth)
    is the black line, and each box is labelled with its mean squared error
    relative to the truth's square (``rMSE``, %^2 as ``rmse`` in %).

    Parameters
    ----------
    estimates : DataFrame with columns ``input``, ``estimator`` and one per name
    theta_true : (p,) the virtual subject's parameters
    names : sequence of p parameter names; units : optional p units
    out_path : target PNG
    inputs : the inputs to show, in order (those present)

    Returns
    -------
    pathlib.Path
    """
    names = [str(n) for n in names]
    p = len(names)
    for c in ("input", "estimator", *names):
        if c not in estimates.columns:
            raise ValueError(f"estimates lacks the column {c!r}")
    theta_true = _vector("theta_true", theta_true, p)
    kinds = [k for k in ("linear", "nonlinear", "pem") if (estimates["estimator"] == k).any()]
    shown = [k for k in inputs if (estimates["input"] == k).any()]
    if not kinds or not shown:
        raise ValueError("estimates has no rows of the shown inputs and estimators")
    ncols = 4
    nrows = math.ceil((p + 1) / ncols)
    rng = np.random.default_rng(0)       # jitter of the overlaid points (cosmetic only)
    width = 0.8 / len(kinds)
    with matplotlib.rc_context(RC_STYLE):
        fig = Figure(figsize=(10, 2.45 * nrows + 0.6), layout="constrained")
        axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
        for i, name in enumerate(names):
            ax = axes[i]
            for gi, inp in enumerate(shown):
                for ki, kind in enumerate(kinds):
                    sel = (estimates["input"] == inp) & (estimates["estimator"] == kind)
                    x = estimates.loc[sel, name].to_numpy(dtype=float)
                    x = 100.0 * (x[np.isfinite(x)] / theta_true[i] - 1.0)
                    if x.size == 0:
                        continue
                    pos = gi + (ki - (len(kinds) - 1) / 2) * width
                    _estimator_box(ax, x, pos, width, COLORS.get(inp, COLORS["optimal"]),
                                   ESTIMATOR_STYLE[kind], rng)
            ax.axhline(0.0, color=COLORS["true"], lw=1.1, zorder=2)
            ax.set_xticks(range(len(shown)), [SHORT_LABELS.get(k, k) for k in shown])
            ax.set_xlim(-0.6, len(shown) - 0.4)
            ax.grid(axis="x", visible=False)
            title = name if units is None or not units[i] else f"{name} ({unit_text(units[i])})"
            ax.set_title(title, fontsize=10.5, loc="left")
            ax.set_ylabel("error (%)" if i % ncols == 0 else "")
        for ax in axes[p:]:
            ax.set_axis_off()
        handles = [Patch(fc="0.6", ec="0.3", alpha=ESTIMATOR_STYLE[k]["alpha"] + 0.1,
                         hatch=ESTIMATOR_STYLE[k]["hatch"], label=ESTIMATOR_STYLE[k]["label"])
                   for k in kinds]
        handles += [Patch(fc=COLORS.get(k, COLORS["optimal"]), alpha=0.5,
                          label=INPUT_LABELS.get(k, k)) for k in shown]
        handles.append(Line2D([], [], color=COLORS["true"], lw=1.1, label="true value"))
        handles.append(Line2D([], [], ls="none", label="numbers: RMS error (%)"))
        axes[p].legend(handles=handles, loc="center", frameon=False, fontsize=9)
        fig.suptitle("Estimates of each estimator against the virtual subject "
                     "(relative error, %)", fontsize=12)
        return _save(fig, out_path)


# --------------------------------------------------------------------------- the inputs
#: the order of the inputs figure: the PRBS, the labs' baselines, u*
INPUTS_FIGURE_ORDER = ("prbs", "prts", "multisine", "optimal")
#: the inputs figure's tick labels
_TICKS = {**SHORT_LABELS, "optimal": r"$u^\star$"}


def _inputs_panel(ax, err: dict, conv: dict, hit: dict, sd: dict, shown: list,
                  title: str, rng) -> None:
    """One parameter of the inputs figure: per input the relative errors ``err`` (%) as a
    box of the converged fits (``conv`` masks) with every fit overlaid (hollow: not
    converged; a cross: at a bound, ``hit`` masks), the predicted +-1 sigma band ``sd`` (%)."""
    for x, k in enumerate(shown):
        c = COLORS.get(k, COLORS["optimal"])
        s = sd.get(k)
        if s is not None and np.isfinite(s):
            ax.fill_between([x - 0.4, x + 0.4], -s, s, color=c, alpha=0.13, lw=0.8, ec=c,
                            ls="--", zorder=0)
        e, ok, at = err[k], conv[k] & np.isfinite(err[k]), hit[k]
        if ok.any():
            bp = ax.boxplot([e[ok]], positions=[x], widths=0.5, patch_artist=True,
                            showfliers=False, manage_ticks=False,
                            medianprops={"color": "black", "lw": 1.2},
                            whiskerprops={"lw": 0.9}, capprops={"lw": 0.9})
            for patch in bp["boxes"]:
                patch.set(facecolor=c, alpha=0.35, edgecolor=c)
        xj = x + rng.uniform(-0.14, 0.14, e.size)
        plain = ~at
        ax.plot(xj[plain & ok], e[plain & ok], "o", ms=2.4, color=c, alpha=0.75, mew=0,
                zorder=3)
        ax.plot(xj[plain & ~ok], e[plain & ~ok], "o", ms=3.0, mfc="none", mec=c, mew=0.8,
                zorder=3)
        ax.plot(xj[at], e[at], "x", ms=4.0, color=COLORS["bound"], mew=1.0, zorder=4)
        if at.any():
            ax.annotate(f"{int(at.sum())}×", (x, 1.0), xycoords=("data", "axes fraction"),
                        ha="center", va="top", fontsize=7.5, color=COLORS["bound"])
    ax.axhline(0.0, color=COLORS["true"], lw=1.1, zorder=2)
    if any(hit[k].any() for k in shown):             # head room for the counts
        lo, hi = ax.get_ylim()
        ax.set_ylim(lo, hi + 0.1 * (hi - lo))
    ax.set_xticks(range(len(shown)), [_TICKS.get(k, k) for k in shown],
                  **({"rotation": 30, "ha": "right", "rotation_mode": "anchor"}
                     if len(shown) > 3 else {}))
    ax.set_xlim(-0.6, len(shown) - 0.4)
    ax.grid(axis="x", visible=False)
    ax.set_title(title, fontsize=10.5, loc="left")


def _inputs_legend(ax, shown: list, fits: dict, any_hit: dict, has: dict) -> None:
    """The inputs figure's shared legend, in its spare panel ``ax``."""
    handles = [Patch(fc=COLORS.get(k, COLORS["optimal"]), ec=COLORS.get(k, COLORS["optimal"]),
                     alpha=0.5, label=f"{INPUT_LABELS.get(k, k)}: {fits[k]} fits"
                     + (f", {any_hit[k]} at a bound" if has["box"] else ""))
               for k in shown]
    handles.append(Line2D([], [], color=COLORS["true"], lw=1.1, label="true value"))
    if has["sd"]:
        handles.append(Patch(fc="0.6", ec="0.3", alpha=0.2, ls="--",
                             label=f"±1σ predicted\n({has['band']})"))
    if has["box"]:
        handles.append(Line2D([], [], ls="none", marker="x", color=COLORS["bound"], mew=1.0,
                              label="fit with this parameter at a\nbound of the box "
                                    "(n×: how many)"))
    if has["unconverged"]:
        handles.append(Line2D([], [], ls="none", marker="o", mfc="none", mec="0.3",
                              label="not converged (not in the boxes)"))
    ax.legend(handles=handles, loc="center", frameon=False, fontsize=8.5,
              title="relative error = estimate / true - 1", title_fontsize=8.5)


def _inputs_checked(values, labels, theta_true, inputs, crb_var, box) -> tuple:
    """The inputs figure's shown inputs, its Cramer-Rao standard deviations
    ``{input: (p,)}`` and which estimates (trials, p) lie at a bound of ``box``, checked."""
    p = theta_true.size
    if np.any(theta_true == 0.0):
        raise ValueError("theta_true has a zero entry: the relative error is undefined")
    present = list(dict.fromkeys(labels))
    shown = [k for k in inputs if k in present]
    if not shown:
        raise ValueError(f"estimates has no rows of the inputs {list(inputs)}")
    crb_sd = _crb_sd({k: v for k, v in (crb_var or {}).items()
                      if k in shown or k not in present}, shown, p)
    if box is None:
        return shown, crb_sd, np.zeros(values.shape, dtype=bool)
    lower, upper = (_vector(f"box[{j}]", b, p) for j, b in enumerate(box))
    return shown, crb_sd, at_bound(values, lower, upper)


def inputs_figure(estimates, theta_true, names, out_path, units=None, crb_var=None,
                  inputs=INPUTS_FIGURE_ORDER, box=None, band_label="Cramér-Rao") -> Path:
    """The estimates under each input side by side: the PRBS, the labs' baselines and u*.

    One panel per parameter (four columns; a spare panel holds the shared legend): the
    relative error ``estimate / true - 1`` in percent, a box per input of its converged
    fits with every fit overlaid as a jittered dot (hollow: not converged), the
    predicted ``+-1`` sigma band around zero per input (``crb_var``) and, with a ``box``,
    the fits whose parameter ends at a bound of the box as red crosses, their number
    under the input's name and, in the legend, the fits with any parameter at a bound.

    Parameters
    ----------
    estimates : pandas.DataFrame
        One row per fit: ``input``, one column per name and optionally ``converged``
        (without it every fit counts as converged). NaN estimates are left out.
    theta_true : array_like, shape (p,)
        The virtual subject's parameters, in the order of ``names`` (none zero).
    names : sequence of str, length p
    out_path : str or os.PathLike
        Target PNG file.
    units : sequence of str, length p, optional
        Units in the panel titles.
    crb_var : dict, optional
        ``{input: (p,) predicted variances of one trial}``; keys must be inputs of
        ``estimates`` (those not shown are ignored); NaN: unknown.
    inputs : sequence of str
        The inputs to show, in order (those present in ``estimates``).
    box : (lower (p,), upper (p,)), optional
        The estimator's box (:func:`oed.studies.variance.at_bound`).
    band_label : str
        What the predicted variances are (the legend's words for the band).

    Returns
    -------
    pathlib.Path
        ``out_path``.

    Raises
    ------
    ValueError
        Missing columns, no rows of the shown inputs, a zero true value, arrays of the
        wrong length, negative variances or ``crb_var`` naming an unknown input.
    """
    names, theta_true, units, values, labels = _estimates_checked(estimates, theta_true,
                                                                    names, units)
    p = len(names)
    shown, crb_sd, hits = _inputs_checked(values, labels, theta_true, inputs, crb_var, box)
    conv_all = (estimates["converged"].astype(bool).to_numpy() if "converged" in estimates
                else np.ones(len(estimates), dtype=bool))
    err = 100.0 * (values / theta_true - 1.0)
    sel = {k: labels == k for k in shown}
    ncols = 4
    nrows = math.ceil((p + 1) / ncols)
    rng = np.random.default_rng(0)       # jitter of the overlaid points (cosmetic only)
    with matplotlib.rc_context(RC_STYLE):
        fig = Figure(figsize=(10.5, 2.6 * nrows + 0.6), layout="constrained")
        axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
        for i, name in enumerate(names):
            title = name if units is None or not units[i] else f"{name} ({unit_text(units[i])})"
            _inputs_panel(axes[i], {k: err[m, i] for k, m in sel.items()},
                          {k: conv_all[m] for k, m in sel.items()},
                          {k: hits[m, i] for k, m in sel.items()},
                          {k: 100.0 * v[i] / abs(theta_true[i]) for k, v in crb_sd.items()},
                          shown, title, rng)
            axes[i].set_ylabel("error (%)" if i % ncols == 0 else "")
        for ax in axes[p:]:
            ax.set_axis_off()
        _inputs_legend(axes[p], shown, {k: int(m.sum()) for k, m in sel.items()},
                       {k: int(hits[m].any(axis=1).sum()) for k, m in sel.items()},
                       {"box": box is not None, "sd": bool(crb_sd), "band": band_label,
                        "unconverged": bool((~conv_all[np.isin(labels, shown)]).any())})
        fig.suptitle("Estimates under each input: "
                     + ", ".join(INPUT_LABELS.get(k, k) for k in shown)
                     + " (relative error against the virtual subject, %)", fontsize=12)
        return _save(fig, out_path)


# --------------------------------------------------------------------------- a design run
def design_jobs(run, study, path) -> list:
    """The figures of a design run as :func:`draw` jobs: Fig. 4, Fig. 5 and, with lab
    baselines, the compared inputs (baselines.png).

    Parameters
    ----------
    run : oed.studies.design.DesignRun
    study : oed.app.config.StudyConfig
        The study designed (its model's names and units, the design's limits).
    path : callable
        ``path(file name) -> target path`` (e.g. ``OutputSet.path``).

    Returns
    -------
    list of (function, args, kwargs)
    """
    exp, at, res, u_prbs, d = run.exp, run.at, run.result, run.u_prbs, study.design
    model, t = study.model, exp.times
    lags = np.arange(1, d.max_lag + 1)
    jobs = [
        (figure4, (t, res.u, u_prbs, run.history, path("figure4.png")),
         dict(input_limit=d.input_limit, multistart=res.multistart,
              input_name=model.input_name, input_unit=model.input_unit,
              warm_start=res.warm_start)),
        (figure5, (t + study.T, at.outputs(res.u), d.output_limits, lags,
                   autocorr(res.u, d.max_lag), autocorr(u_prbs, d.max_lag), d.beta,
                   path("figure5.png")),
         dict(y_prbs=at.outputs(u_prbs),
              rho_others={k: autocorr(v, d.max_lag) for k, v in run.lab_inputs.items()},
              outputs=exp.model.outputs, units=exp.model.output_units,
              measured=exp.model.measured))]
    if run.lab_inputs:
        compare = {"prbs": u_prbs, **run.lab_inputs, "optimal": res.u}
        seat = exp.model.measured[0]             # the first measured output (the seat angle)
        jobs.append((baselines_figure, (
            t, compare, {k: at.outputs(v)[:, exp.model.outputs.index(seat)]
                         for k, v in compare.items()},
            {"prbs": 1.0, **{k: v["ratio"] for k, v in run.lab_summary.items()},
             "optimal": run.summary["ratio"]},
            d.input_limit, d.output_limits.get(seat), path("baselines.png")),
            dict(output_name=seat, input_name=model.input_name, input_unit=model.input_unit,
                 output_unit=model.output(seat).unit)))
    return jobs
