"""The noise sweep's figure: the inputs' summed relative error and u*'s rank per parameter
at each motor-noise level (:mod:`oed.studies.noise_sweep`)."""
from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter

from oed.report.style import COLORS, DPI, INPUT_LABELS, RC_STYLE

__all__ = ["noise_sweep_figure"]


def noise_sweep_figure(levels, out_path) -> Path:
    """Two panels over the motor-noise levels.

    Left: the summed relative mean squared error ``sum_i MSE_i / theta_i^2`` of every
    input against the remnant fraction (log-log).  Right: u*'s rank among the inputs per
    parameter and level (1 = the lowest Monte-Carlo variance), as an annotated grid.

    Parameters
    ----------
    levels : list of dict with keys ``label`` (str), ``remnant`` (fraction), ``rmse``
        ({input: summed relative MSE}) and ``ranks`` (DataFrame: parameters x inputs)
    out_path : target PNG

    Returns
    -------
    pathlib.Path
    """
    if not levels:
        raise ValueError("no levels to draw")
    levels = sorted(levels, key=lambda d: d["remnant"])
    inputs = [k for k in ("prbs", "prts", "multisine", "optimal") if k in levels[0]["rmse"]]
    params = list(levels[0]["ranks"].index)
    with matplotlib.rc_context(RC_STYLE):
        fig = Figure(figsize=(11, 4.2), layout="constrained")
        ax, ax2 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.35]})
        r = np.array([100 * d["remnant"] for d in levels])
        for k in inputs:
            ax.plot(r, [d["rmse"][k] for d in levels], "o-", color=COLORS.get(k, "0.3"),
                    lw=2.2 if k == "optimal" else 1.4, label=INPUT_LABELS.get(k, k))
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(r, [f"{v:.2g}" for v in r])          # the levels, not decades
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("remnant under the PRBS (% of the output variance)")
        ax.set_ylabel(r"summed relative MSE  $\sum_i \mathrm{MSE}_i / \theta_i^2$")
        ax.set_title("error of the estimates per input")
        ax.legend()
        R = np.array([d["ranks"]["optimal"].to_numpy() for d in levels])
        im = ax2.imshow(R, cmap="RdYlGn_r", vmin=1, vmax=len(inputs), aspect="auto")
        for (i, j), v in np.ndenumerate(R):
            ax2.text(j, i, str(v), ha="center", va="center", fontsize=9)
        ax2.set_xticks(range(len(params)), params, rotation=45, ha="right")
        ax2.set_yticks(range(len(levels)), [f"{d['label']}\n({100 * d['remnant']:.2g} %)"
                                            for d in levels])
        ax2.set_title(rf"rank of $u^\star$'s variance among {len(inputs)} inputs (1 = lowest)")
        ax2.grid(False)
        fig.colorbar(im, ax=ax2, ticks=range(1, len(inputs) + 1), shrink=0.8)
        out_path = Path(out_path)
        fig.savefig(out_path, dpi=DPI)
    return out_path
