"""Report figures (oed.report.figures): valid PNGs, atomic writes, input validation."""
from __future__ import annotations

import os
import struct
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure

from oed.errors import DataError
from oed.report import figures as report
from oed.report.figures import figure4, figure5, variance_figure

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
N = 60
T = 0.1
NAMES = ["K1", "K2", "K3", "K4", "J1", "J2", "l1", "l12", "l2", "tau", "T_w"]
THETA = np.array([-330.0, -430.0, -85.0, -125.0, 2.5, 2.0, 0.10, 0.25, 0.30, 0.08, 0.10])
LIMITS = {"a1": 0.26, "a2": 0.26, "delta": 0.5, "u_h": 60.0}


# --------------------------------------------------------------------------- data
@pytest.fixture
def fig4_args():
    rng = np.random.default_rng(0)
    t = np.arange(N) * T
    u_start = 6.0 * np.where(np.sin(np.arange(N) / 3.0) >= 0.0, 1.0, -1.0)
    u_opt = np.clip(u_start + rng.normal(0.0, 1.0, N), -8.0, 8.0)
    tr = 100.0 * (1.0 + 0.6 * (1.0 - np.exp(-np.arange(8) / 2.0)))
    history = [{"iteration": i, "J": -v, "trace_F": v, "step": 0.5} for i, v in enumerate(tr)]
    return dict(t=t, u_opt=u_opt, u_start=u_start, history=history, input_limit=8.0)


def _outputs(u):
    a1 = np.convolve(u, 0.004 * np.exp(-np.arange(20) / 5.0))[:N]
    a2 = np.convolve(u, 0.005 * np.exp(-np.arange(20) / 4.0))[:N]
    return np.column_stack([a1, a2, a2 - a1, 30.0 * a2])


@pytest.fixture
def fig5_args(fig4_args):
    u, u0 = fig4_args["u_opt"], fig4_args["u_start"]
    lags = np.arange(1, N // 2 + 1)
    rho = lambda s: np.array([s[:-j] @ s[j:] for j in lags]) / (s @ s)  # noqa: E731
    return dict(t_out=(np.arange(N) + 1) * T, y_opt=_outputs(u), limits=dict(LIMITS),
                lags=lags, rho_opt=rho(u), rho_prbs=rho(u0), beta=0.1, y_prbs=_outputs(u0),
                outputs=["a1", "a2", "delta", "u_h"], units=["rad", "rad", "rad", "Nm"],
                measured=["a1", "a2"])


@pytest.fixture
def var_args():
    rng = np.random.default_rng(1)
    sd = 0.1 * np.abs(THETA)
    rows = [{"input": inp, **dict(zip(NAMES, THETA + f * sd * rng.normal(size=THETA.size)))}
            for inp, f in (("prbs", 1.0), ("optimal", 0.5)) for _ in range(10)]
    return dict(estimates=pd.DataFrame(rows), theta_true=THETA, names=NAMES,
                crb_var={"prbs": sd**2, "optimal": (0.5 * sd) ** 2})


def _png_size(path):
    """(width, height) in pixels from the IHDR chunk; asserts the PNG signature."""
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def _assert_png(path, min_bytes=20_000, min_height=600):
    assert path.is_file()
    assert path.stat().st_size > min_bytes
    w, h = _png_size(path)
    assert 800 <= w <= 2000 and min_height <= h <= 1600
    # nothing but the target in its directory: no temporary file left behind
    assert [p.name for p in path.parent.iterdir()] == [path.name]


# --------------------------------------------------------------------------- PNGs
def test_figure4_writes_png(tmp_path, fig4_args):
    out = tmp_path / "fig4.png"
    assert figure4(out_path=out, **fig4_args) == out
    _assert_png(out)


def test_figure4_history_dataframe_and_no_limit(tmp_path, fig4_args):
    fig4_args["history"] = pd.DataFrame(fig4_args["history"])
    fig4_args["input_limit"] = None
    out = tmp_path / "sub" / "dir" / "fig4.png"    # missing parents are created
    figure4(out_path=out, **fig4_args)
    _assert_png(out)


def test_figure4_says_where_a_warm_start_began(tmp_path, fig4_args):
    """With a warm start, row 0 is the scaled linear design: the legend and the box say so."""
    from matplotlib.figure import Figure

    from oed.report.figures import _figure4_cost, _history_frame

    warm = {"used": True, "alpha": 0.9841, "J_start": 0.5998, "iterations": 60}
    texts = {}
    for key, w in (("warm", warm), ("cold", None), ("unused", {**warm, "used": False})):
        ax = Figure().subplots()
        _figure4_cost(ax, _history_frame(fig4_args["history"]), None, w)
        texts[key] = ([t.get_text() for t in ax.get_legend().get_texts()],
                      " ".join(t.get_text() for t in ax.texts))
    assert texts["warm"][0][0] == "warm start"
    assert "after 60 on the linear limits" in texts["warm"][1]
    assert "x 0.984 is the warm start; J = 0.5998 at the PRBS" in texts["warm"][1]
    for key in ("cold", "unused"):
        assert texts[key][0][0] == "start (PRBS)" and "linear limits" not in texts[key][1]
    out = tmp_path / "fig4.png"
    figure4(out_path=out, warm_start=warm, **fig4_args)
    _assert_png(out)


def test_figure4_single_history_row(tmp_path, fig4_args):
    fig4_args["history"] = fig4_args["history"][:1]
    out = tmp_path / "fig4.png"
    figure4(out_path=out, **fig4_args)
    _assert_png(out)


def test_figure5_writes_png(tmp_path, fig5_args):
    out = tmp_path / "fig5.png"
    assert figure5(out_path=out, **fig5_args) == out
    _assert_png(out)


def test_figure5_without_prbs_response_and_u_h_limit(tmp_path, fig5_args):
    fig5_args.pop("y_prbs")
    fig5_args["limits"] = {"a1": 0.26, "a2": 0.3, "delta": 0.5}
    out = tmp_path / "fig5.png"
    figure5(out_path=out, **fig5_args)
    _assert_png(out)


def test_variance_figure_writes_png(tmp_path, var_args):
    out = tmp_path / "var.png"
    units = ["Nm/rad"] * 2 + ["Nms/rad"] * 2 + ["kg m^2"] * 2 + ["m"] * 3 + ["s"] * 2
    assert variance_figure(out_path=out, units=units, **var_args) == out
    _assert_png(out)


@pytest.mark.slow
def test_variance_figure_without_crb_with_nans_and_one_input(tmp_path, var_args):
    est = var_args["estimates"].copy()
    est.loc[est["input"] == "optimal", "K1"] = np.nan     # all optimal K1 fits failed
    est.loc[0, "J2"] = np.nan
    out = tmp_path / "var.png"
    variance_figure(est, THETA, NAMES, out)
    _assert_png(out)
    out.unlink()
    variance_figure(est[est["input"] == "prbs"], THETA, NAMES, out,
                    crb_var={"prbs": np.full(THETA.size, np.nan)})
    _assert_png(out)


def test_variance_figure_few_parameters(tmp_path, var_args):
    out = tmp_path / "var.png"
    variance_figure(var_args["estimates"], THETA[:3], NAMES[:3], out)
    _assert_png(out, min_bytes=10_000, min_height=300)   # one row of panels


def test_file_mode_follows_umask(tmp_path, fig4_args):
    out = tmp_path / "fig4.png"
    old = os.umask(0o027)
    try:
        figure4(out_path=out, **fig4_args)
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o640


def test_no_pyplot_import():
    code = "import sys, oed.report.figures; assert 'matplotlib.pyplot' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


# --------------------------------------------------------------------------- failures
def _call(kind, args, out):
    fn = {"fig4": figure4, "fig5": figure5, "var": variance_figure}[kind]
    return fn(out_path=out, **args)


@pytest.fixture
def all_args(fig4_args, fig5_args, var_args):
    return {"fig4": fig4_args, "fig5": fig5_args, "var": var_args}


@pytest.mark.parametrize("kind", ["fig4", "fig5", "var"])
def test_out_path_is_directory_leaves_nothing_behind(tmp_path, all_args, kind):
    target = tmp_path / "plot.png"
    target.mkdir()
    (target / "keep.txt").write_text("x")
    with pytest.raises(DataError, match="Is a directory"):     # one line, not an OSError
        _call(kind, all_args[kind], target)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plot.png"]
    assert [p.name for p in target.iterdir()] == ["keep.txt"]


@pytest.mark.parametrize("kind", ["fig4", "fig5", "var"])
def test_failing_savefig_keeps_existing_file(tmp_path, all_args, kind, monkeypatch):
    target = tmp_path / "plot.png"
    target.write_bytes(b"old content")

    def broken_savefig(self, fname, *args, **kwargs):
        with open(fname, "wb") as fh:          # a half-written file ...
            fh.write(PNG_SIGNATURE + b"partial")
        raise RuntimeError("disk full")        # ... then the failure

    monkeypatch.setattr(Figure, "savefig", broken_savefig)
    with pytest.raises(RuntimeError, match="disk full"):
        _call(kind, all_args[kind], target)
    assert target.read_bytes() == b"old content"
    assert [p.name for p in tmp_path.iterdir()] == ["plot.png"]


def test_validation_happens_before_writing(tmp_path, fig4_args):
    out = tmp_path / "fig4.png"
    fig4_args["u_opt"] = fig4_args["u_opt"][:-1]
    with pytest.raises(ValueError):
        figure4(out_path=out, **fig4_args)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- bad inputs
def _set(d, key, value):
    d = dict(d)
    d[key] = value
    return d


BAD_FIG4 = {
    "u_opt short": lambda a: _set(a, "u_opt", a["u_opt"][:-1]),
    "u_start 2-D": lambda a: _set(a, "u_start", a["u_start"].reshape(6, 10)),
    "t short": lambda a: _set(a, "t", a["t"][:-2]),
    "t one sample": lambda a: {**a, "t": a["t"][:1], "u_opt": a["u_opt"][:1],
                               "u_start": a["u_start"][:1]},
    "t decreasing": lambda a: _set(a, "t", a["t"][::-1]),
    "u NaN": lambda a: _set(a, "u_opt", np.where(np.arange(N) == 3, np.nan, a["u_opt"])),
    "history key": lambda a: _set(a, "history", [{"iteration": 0, "J": -1.0}]),
    "history empty": lambda a: _set(a, "history", []),
    "history not dicts": lambda a: _set(a, "history", [1, 2, 3]),
    "limit negative": lambda a: _set(a, "input_limit", -8.0),
    "limit nan": lambda a: _set(a, "input_limit", float("nan")),
}


@pytest.mark.parametrize("case", list(BAD_FIG4))
def test_figure4_bad_inputs(tmp_path, fig4_args, case):
    with pytest.raises(ValueError):
        figure4(out_path=tmp_path / "f.png", **BAD_FIG4[case](fig4_args))
    assert list(tmp_path.iterdir()) == []


BAD_FIG5 = {
    "y_opt 3 columns": lambda a: _set(a, "y_opt", a["y_opt"][:, :3]),
    "y_opt transposed": lambda a: _set(a, "y_opt", a["y_opt"].T),
    "y_opt rows": lambda a: _set(a, "y_opt", a["y_opt"][:-1]),
    "y_prbs shape": lambda a: _set(a, "y_prbs", a["y_prbs"][:, :2]),
    "t_out short": lambda a: _set(a, "t_out", a["t_out"][:-1]),
    "rho_opt short": lambda a: _set(a, "rho_opt", a["rho_opt"][:-1]),
    "rho_prbs 2-D": lambda a: _set(a, "rho_prbs", a["rho_prbs"][None, :]),
    "lags unsorted": lambda a: _set(a, "lags", a["lags"][::-1]),
    "beta zero": lambda a: _set(a, "beta", 0.0),
    "limits of an unknown output": lambda a: _set(a, "limits", {**LIMITS, "a3": 0.26}),
    "outputs too few": lambda a: _set(a, "outputs", ["a1", "a2", "delta"]),
    "units too few": lambda a: _set(a, "units", ["rad"]),
    "measured not an output": lambda a: _set(a, "measured", ["a9"]),
    "limits negative": lambda a: _set(a, "limits", {**LIMITS, "delta": -0.5}),
    "limits not dict": lambda a: _set(a, "limits", [0.26, 0.26, 0.5, 60.0]),
}


@pytest.mark.parametrize("case", list(BAD_FIG5))
def test_figure5_bad_inputs(tmp_path, fig5_args, case):
    with pytest.raises(ValueError):
        figure5(out_path=tmp_path / "f.png", **BAD_FIG5[case](fig5_args))
    assert list(tmp_path.iterdir()) == []


BAD_VAR = {
    "theta short": lambda a: _set(a, "theta_true", THETA[:-1]),
    "theta 2-D": lambda a: _set(a, "theta_true", THETA[None, :]),
    "missing column": lambda a: _set(a, "estimates", a["estimates"].drop(columns="tau")),
    "missing input": lambda a: _set(a, "estimates", a["estimates"].drop(columns="input")),
    "no rows": lambda a: _set(a, "estimates", a["estimates"].iloc[:0]),
    "not a frame": lambda a: _set(a, "estimates", a["estimates"].to_dict()),
    "no names": lambda a: {**a, "names": [], "theta_true": THETA[:0]},
    "duplicate names": lambda a: {**a, "names": NAMES[:-1] + ["K1"]},
    "crb shape": lambda a: _set(a, "crb_var", {"prbs": np.ones(3)}),
    "crb negative": lambda a: _set(a, "crb_var", {"prbs": -np.ones(THETA.size)}),
    "crb unknown input": lambda a: _set(a, "crb_var", {"chirp": np.ones(THETA.size)}),
    "text estimates": lambda a: _set(a, "estimates", a["estimates"].assign(K1="abc")),
}


@pytest.mark.parametrize("case", list(BAD_VAR))
def test_variance_figure_bad_inputs(tmp_path, var_args, case):
    with pytest.raises(ValueError):
        variance_figure(out_path=tmp_path / "f.png", **BAD_VAR[case](var_args))
    assert list(tmp_path.iterdir()) == []


def test_units_length_checked(tmp_path, var_args):
    with pytest.raises(ValueError, match="units"):
        variance_figure(out_path=tmp_path / "f.png", units=["m"], **var_args)


def test_colors_are_shared():
    assert report.COLORS["prbs"] != report.COLORS["optimal"]


def test_draw_writes_every_job_and_raises_a_failing_one(tmp_path, fig4_args, fig5_args):
    """report.draw draws each job here, in job order, and an exception in a job reaches
    the caller."""
    from oed.report.figures import draw

    draw([(figure4, (), dict(fig4_args, out_path=tmp_path / "f4.png")),
          (figure5, (), dict(fig5_args, out_path=tmp_path / "f5.png"))])
    assert (tmp_path / "f4.png").stat().st_size > 0 and (tmp_path / "f5.png").stat().st_size > 0
    with pytest.raises(ValueError):
        draw([(figure5, (), dict(fig5_args, beta=0.0, out_path=tmp_path / "x.png")),
              (figure4, (), dict(fig4_args, out_path=tmp_path / "y.png"))])


# --------------------------------------------------------------------------- inputs figure
LOWER = np.array([-1000.0, -1500.0, -400.0, -500.0, 0.5, 0.5, 0.02, 0.1, 0.1, 0.02, 0.02])
UPPER = np.array([-50.0, -50.0, -5.0, -5.0, 8.0, 8.0, 0.3, 0.5, 0.6, 0.2, 0.4])
FOUR = ("prbs", "prts", "multisine", "optimal")


@pytest.fixture
def inputs_args():
    """Ten fits per input; known fits at a bound: PRBS J2 (2 fits, one unconverged) and
    T_w (1, the same fit as one J2), multisine tau (1); the rest inside the box."""
    rng = np.random.default_rng(4)
    rows = [{"input": k, "converged": True,
             **dict(zip(NAMES, THETA * (1 + 0.1 * rng.standard_normal(THETA.size))))}
            for k in FOUR for _ in range(10)]
    est = pd.DataFrame(rows)
    prbs = est.index[est["input"] == "prbs"]
    est.loc[prbs[:2], "J2"] = 0.5
    est.loc[prbs[1], "converged"] = False
    est.loc[prbs[0], "T_w"] = 0.4
    est.loc[est.index[est["input"] == "multisine"][0], "tau"] = 0.02
    sd = 0.1 * np.abs(THETA)
    return dict(estimates=est, theta_true=THETA, names=NAMES, box=(LOWER, UPPER),
                crb_var={k: sd ** 2 for k in FOUR})


def _drawn(monkeypatch):
    """Keep the figures ``_save`` writes (a list to read after the call)."""
    figs, save = [], report._save
    monkeypatch.setattr(report, "_save", lambda fig, out: figs.append(fig) or save(fig, out))
    return figs


def test_inputs_figure_panels_boxes_and_fits_at_a_bound(tmp_path, inputs_args, monkeypatch):
    figs = _drawn(monkeypatch)
    out = tmp_path / "inputs.png"
    units = ["Nm/rad"] * 2 + ["Nms/rad"] * 2 + ["kg m^2"] * 2 + ["m"] * 3 + ["s"] * 2
    assert report.inputs_figure(out_path=out, units=units, **inputs_args) == out
    _assert_png(out)
    axes = [ax for ax in figs[0].axes if ax.axison]
    assert len(axes) == len(NAMES)                       # one panel per parameter
    assert [ax.get_title(loc="left") for ax in axes] == \
        [f"{n} ({report.unit_text(u)})" for n, u in zip(NAMES, units)]
    ticks = [t.get_text() for t in axes[0].get_xticklabels()]
    assert ticks == ["PRBS", "PRTS", "multisine", r"$u^\star$"]   # u* last
    counts = {n: [t.get_text() for t in ax.texts] for n, ax in zip(NAMES, axes)}
    assert counts["J2"] == ["2×"] and counts["T_w"] == ["1×"] and counts["tau"] == ["1×"]
    assert all(not v for n, v in counts.items() if n not in ("J2", "T_w", "tau"))
    legend = [t.get_text() for ax in figs[0].axes for lg in [ax.get_legend()] if lg
              for t in lg.get_texts()]
    assert "PRBS: 10 fits, 2 at a bound" in legend
    assert "multisine: 10 fits, 1 at a bound" in legend
    assert any(t.startswith("PRTS: 10 fits, 0") for t in legend)
    assert "not converged (not in the boxes)" in legend
    assert "±1σ predicted\n(Cramér-Rao)" in legend


def test_inputs_figure_shows_only_the_inputs_present(tmp_path, inputs_args, monkeypatch):
    figs = _drawn(monkeypatch)
    est = inputs_args["estimates"]
    est = est[est["input"].isin(["optimal", "prbs"])].drop(columns="converged")
    out = tmp_path / "inputs.png"
    report.inputs_figure(est, THETA[:3], NAMES[:3], out, crb_var={"prbs": np.ones(3)})
    _assert_png(out, min_bytes=10_000, min_height=300)
    axes = [ax for ax in figs[0].axes if ax.axison]
    assert len(axes) == 3
    assert [t.get_text() for t in axes[0].get_xticklabels()] == ["PRBS", r"$u^\star$"]
    legend = [t.get_text() for t in figs[0].axes[3].get_legend().get_texts()]
    assert "PRBS: 10 fits" in legend and not any("bound" in t for t in legend)


@pytest.mark.parametrize("case", ["zero truth", "unknown crb input", "box length",
                                  "no shown input"])
def test_inputs_figure_bad_inputs(tmp_path, inputs_args, case):
    a = dict(inputs_args)
    if case == "zero truth":
        a["theta_true"] = np.where(np.arange(THETA.size) == 0, 0.0, THETA)
    elif case == "unknown crb input":
        a["crb_var"] = {"chirp": np.ones(THETA.size)}
    elif case == "box length":
        a["box"] = (LOWER[:3], UPPER)
    else:
        a["inputs"] = ("chirp",)
    with pytest.raises(ValueError):
        report.inputs_figure(out_path=tmp_path / "f.png", **a)
    assert list(tmp_path.iterdir()) == []
