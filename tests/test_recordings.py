"""C3D recordings: `oed fit` on a C3D file equals the fit of its CSV twin; bad files exit 2.

The C3D files are written here with ezc3d itself (not through oed), from a
trial simulated with the small study's model plus sensor noise.  C3D stores
analog samples as float32, so the CSV twin holds the same float32 values
converted with the same factor: the two files carry the same numbers.
"""
from __future__ import annotations

import filecmp
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from oed.app.cli import main
from oed.app.config import ConfigError, load_study
from oed.experiment.maps import ExperimentMaps
from oed.model.closed_loop import build_model
from oed.experiment.signals import prbs

ezc3d = pytest.importorskip("ezc3d")

REPO = Path(__file__).resolve().parents[1]
SMALL = REPO / "tests" / "data" / "small.yaml"
MODEL = REPO / "models" / "seated_balance.yaml"
NAMES = ["K1", "K2", "K3", "K4", "J1", "J2", "l1", "l12", "l2", "tau", "T_w"]
LABELS = ("SeatTorque", "SeatAngle", "TrunkAngle")


@pytest.fixture(scope="module")
def trial():
    """u (N,) in Nm and noisy angles y (N, 2) in rad at (k + 1) T."""
    study = load_study(SMALL)
    p = study.prbs
    u = prbs(study.N, p.amplitude, p.clock_period, p.register_bits, p.seed)
    maps = ExperimentMaps(build_model(study.model), study.N, study.T, sigma=study.sigma,
                          scaling=study.scaling)
    y = maps.at(study.model.nominal, derivatives=False).outputs(u)[:, :2]
    y = y + study.sigma * np.random.default_rng(3).standard_normal(y.shape)
    return study, u, y


def write_c3d(path: Path, labels, units, rate: float, data: np.ndarray) -> Path:
    """An analog-only C3D file (one dummy marker) with ezc3d; data (channels, frames)."""
    c = ezc3d.c3d()
    frames = data.shape[1]
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = ("origin",)
    pts = np.zeros((4, 1, frames))
    pts[3] = 1.0
    c["data"]["points"] = pts
    c["parameters"]["ANALOG"]["RATE"]["value"] = [rate]
    c["parameters"]["ANALOG"]["LABELS"]["value"] = tuple(labels)
    c.add_parameter("ANALOG", "UNITS", list(units))
    c["data"]["analogs"] = data[None, :, :]
    c.write(str(path))
    return path


def frames(u, y, r: int) -> np.ndarray:
    """(3, N r + 1) analog frames: u held for r frames (then 0), the angles at rest at t = 0,
    y[k] at frame (k + 1) r and linear in between."""
    N = u.size
    uu = np.append(np.repeat(u, r), 0.0)
    ang = np.vstack([np.zeros((1, 2)), y])                       # at t = 0, T, ..., N T
    t = np.arange(N * r + 1) / r
    a = np.column_stack([np.interp(t, np.arange(N + 1), ang[:, j]) for j in range(2)])
    return np.vstack([uu, a.T])


def csv_twin(path: Path, u, y, T: float) -> Path:
    N = u.size
    pd.DataFrame({"trial": 0, "t": np.arange(N) * T, "u": u, "a1": y[:, 0],
                  "a2": y[:, 1]}).to_csv(path, index=False, float_format="%.17g")
    return path


def variant(tmp_path: Path, **c3d) -> Path:
    data = yaml.safe_load(SMALL.read_text())
    data["model"] = str(MODEL)
    data["recordings"]["c3d"].update(c3d)
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def fit(capsys, study_path, data, out):
    rc = main(["fit", str(study_path), "--data", str(data), "--theta", "nominal",
               "--out", str(out), "--results", str(out.parent / "res")])
    _, err = capsys.readouterr()
    return rc, err


@pytest.mark.slow
@pytest.mark.parametrize("r, units", [(1, ("N.m", "rad", "rad")), (4, ("N.mm", "deg", "deg"))])
def test_c3d_fit_equals_csv_twin(capsys, tmp_path, trial, r, units):
    study, u, y = trial
    fac = {"N.m": 1.0, "N.mm": 1e-3, "rad": 1.0, "deg": math.pi / 180}
    scale = np.array([fac[x] for x in units])[:, None]
    raw = (frames(u, y, r) / scale).astype(np.float32).astype(float)   # what C3D stores
    c3d = write_c3d(tmp_path / "trial.c3d", LABELS, units, r / study.T, raw)
    si = raw * scale
    u_twin = si[0, :-1].reshape(-1, r).mean(axis=1)
    y_twin = si[1:, r::r].T
    np.testing.assert_allclose(u_twin, u, rtol=1e-6, atol=1e-6)        # float32 round-off only
    np.testing.assert_allclose(y_twin, y, rtol=1e-6, atol=1e-8)
    twin = csv_twin(tmp_path / "trial.csv", u_twin, y_twin, study.T)
    chan = {"a1": {"label": "SeatAngle", "unit": units[1]},
            "a2": {"label": "TrunkAngle", "unit": units[2]},
            "u": {"label": "SeatTorque", "unit": units[0]}}
    sp = variant(tmp_path, channels=chan, resample=r > 1)
    rc, err = fit(capsys, sp, c3d, tmp_path / "fit_c3d")
    assert rc == 0, err
    rc, err = fit(capsys, sp, twin, tmp_path / "fit_csv")
    assert rc == 0, err
    assert filecmp.cmp(tmp_path / "fit_c3d" / "estimates.csv", tmp_path / "fit_csv" /
                       "estimates.csv", shallow=False)
    a = json.loads((tmp_path / "fit_c3d" / "theta.json").read_text())
    b = json.loads((tmp_path / "fit_csv" / "theta.json").read_text())
    assert a["theta"] == b["theta"] and a["cost"] == b["cost"]
    est = pd.read_csv(tmp_path / "fit_c3d" / "estimates.csv")
    assert est["converged"].all()
    assert np.all(np.abs(est[NAMES].to_numpy()[0] / study.model.nominal - 1) < 1.0)


def _bad(tmp_path, trial, case):
    """(study file, c3d file, needles) for one broken case."""
    study, u, y = trial
    sp = SMALL
    labels, units, rate = list(LABELS), ["N.m", "rad", "rad"], 1 / study.T
    data = frames(u, y, 1)
    needles = []
    if case == "missing_channel":
        labels[2] = "Trunk"
        needles = ["TrunkAngle", "a2"]
    elif case == "other_rate":
        rate = 15.0
        needles = ["SeatTorque", "15 Hz"]
    elif case == "rate_multiple_without_resample":
        sp = variant(tmp_path, resample=False)
        rate, data = 4 / study.T, frames(u, y, 4)
        needles = ["SeatTorque", "40 Hz", "resample"]
    elif case == "unknown_unit":
        units[1] = "furlong"
        needles = ["SeatAngle", "furlong"]
    elif case == "unit_mismatch":
        units[1] = "deg"
        needles = ["SeatAngle", "'deg'", "'rad'"]
    elif case == "too_few_frames":
        data = data[:, :-1]
        needles = ["SeatTorque", "61"]
    elif case == "beyond_stops":
        data = data.copy()
        data[1, 7] = 0.3
        needles = ["SeatAngle", "frame 7"]
    elif case == "beyond_stops_between_samples":
        # 4 frames per sample: the fit samples frames 4, 8, ...; frame 22 is between them
        rate, data = 4 / study.T, frames(u, y, 4)
        data[1, 22] = 0.5
        needles = ["SeatAngle", "(a1)", "frame 22", "0.5 rad", "stops"]
    elif case == "nan_between_samples":
        rate, data = 4 / study.T, frames(u, y, 4)
        data[2, 13] = np.nan
        needles = ["TrunkAngle", "(a2)", "frame 13", "not a finite number"]
    elif case == "other_rate_than_the_study":
        sp = variant(tmp_path, rate=20.0)
        rate, data = 4 / study.T, frames(u, y, 4)
        needles = ["SeatTorque", "40 Hz", "20 Hz", "recordings.c3d.rate", str(sp)]
    path = write_c3d(tmp_path / f"{case}.c3d", labels, units, rate, data)
    return sp, path, needles


@pytest.mark.parametrize("case", ["missing_channel", "other_rate",
                                  "rate_multiple_without_resample", "unknown_unit",
                                  "unit_mismatch", "too_few_frames", "beyond_stops",
                                  "beyond_stops_between_samples", "nan_between_samples",
                                  "other_rate_than_the_study"])
def test_bad_c3d_exits_2_naming_file_and_channel(capsys, tmp_path, trial, case):
    sp, path, needles = _bad(tmp_path, trial, case)
    out = tmp_path / "out"
    rc, err = fit(capsys, sp, path, out)
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("oed: error:")]
    assert len(lines) == 1, err
    for n in [str(path), *needles]:
        assert n in lines[0], f"{n!r} not in {lines[0]!r}"
    assert not out.exists()


def test_incomplete_channel_map_names_the_study_field(capsys, tmp_path, trial):
    data = yaml.safe_load(SMALL.read_text())
    data["model"] = str(MODEL)
    del data["recordings"]["c3d"]["channels"]["a2"]
    sp = tmp_path / "small.yaml"
    sp.write_text(yaml.safe_dump(data))
    _, path, _ = _bad(tmp_path, trial, "unit_mismatch")
    rc, err = fit(capsys, sp, path, tmp_path / "out")
    assert rc == 2
    assert str(sp) in err and "recordings.c3d.channels.a2" in err


def test_not_a_c3d_file_exits_2(capsys, tmp_path):
    bad = tmp_path / "junk.c3d"
    bad.write_bytes(b"not a c3d file at all" * 20)
    rc, err = fit(capsys, SMALL, bad, tmp_path / "out")
    assert rc == 2 and str(bad) in err


@pytest.mark.slow
def test_several_c3d_files_are_fitted_together_like_one_csv_of_their_trials(capsys, tmp_path,
                                                                             trial):
    study, u, y = trial
    y2 = y + study.sigma * np.random.default_rng(4).standard_normal(y.shape)
    paths, parts = [], []
    for j, yy in enumerate((y, y2)):
        raw = frames(u, yy, 1).astype(np.float32).astype(float)
        paths.append(write_c3d(tmp_path / f"s{j}.c3d", LABELS, ("N.m", "rad", "rad"),
                               1 / study.T, raw))
        parts.append(pd.DataFrame({"trial": j, "t": np.arange(study.N) * study.T,
                                   "u": raw[0, :-1], "a1": raw[1, 1:], "a2": raw[2, 1:]}))
    twin = tmp_path / "both.csv"
    pd.concat(parts).to_csv(twin, index=False, float_format="%.17g")
    rc = main(["fit", str(SMALL), "--data", *map(str, paths), "--theta", "nominal",
               "--results", str(tmp_path / "res")])
    _, err = capsys.readouterr()
    assert rc == 0, err
    out = tmp_path / "res" / "small" / "fit" / "s0_and_1_more"
    rc, err = fit(capsys, SMALL, twin, tmp_path / "fit_csv")
    assert rc == 0, err
    a = pd.read_csv(out / "estimates.csv")
    b = pd.read_csv(tmp_path / "fit_csv" / "estimates.csv")
    assert list(a["file"]) == ["s0.c3d", "s1.c3d"]
    pd.testing.assert_frame_equal(a.drop(columns=["file", "trial"]), b.drop(columns=["trial"]))
    ja = json.loads((out / "theta.json").read_text())
    jb = json.loads((tmp_path / "fit_csv" / "theta.json").read_text())
    assert ja["theta"] == jb["theta"] and ja["n_trials"] == 2
    assert ja["data"] == [str(p) for p in paths]


def _channels(**change):
    chan = {"a1": {"label": "SeatAngle", "unit": "rad"}, "a2": {"label": "TrunkAngle",
            "unit": "rad"}, "u": {"label": "SeatTorque", "unit": "N.m"}}
    for k, v in change.items():
        if v is None:
            del chan[k]
        else:
            chan[k] = {**chan.get(k, {}), **v}
    return chan


@pytest.mark.parametrize("c3d, field, needles", [
    ({"channels": _channels(a2={"label": "SeatAngle"})}, "recordings.c3d.channels.a2.label",
     ["'SeatAngle'", "a1"]),
    ({"channels": _channels(a1={"label": ""})}, "recordings.c3d.channels.a1.label",
     ["empty"]),
    ({"channels": _channels(a1={"label": "  "})}, "recordings.c3d.channels.a1.label",
     ["empty"]),
    ({"channels": _channels(a1={"unit": "furlong"})}, "recordings.c3d.channels.a1.unit",
     ["'furlong'", "deg"]),
    ({"channels": _channels(u={"unit": "deg"})}, "recordings.c3d.channels.u.unit",
     ["'deg'", "N.m"]),
    ({"channels": _channels(a3={"label": "Head"})}, "recordings.c3d.channels.a3",
     ["unknown signal"]),
    ({"channels": _channels(u=None)}, "recordings.c3d.channels.u", ["is missing"]),
    ({"rate": 15.0}, "recordings.c3d.rate", ["15 Hz", "10 Hz"]),
    ({"rate": 40.0, "resample": False}, "recordings.c3d.rate", ["40 Hz", "resample"]),
])
def test_channel_map_is_checked_when_the_study_is_loaded(capsys, tmp_path, c3d, field,
                                                         needles):
    """A bad recordings.c3d section is refused by every command that loads the study (here
    `oed fim`, which reads no C3D file), naming the study file and the field."""
    sp = variant(tmp_path, **c3d)
    with pytest.raises(ConfigError) as exc:
        load_study(sp)
    msg = str(exc.value)
    assert "\n" not in msg
    for n in [str(sp), f"field '{field}'", *needles]:
        assert n in msg, f"{n!r} not in {msg!r}"
    assert main(["fim", str(sp), "--estimator", "linear"]) == 2
    assert f"field '{field}'" in capsys.readouterr().err


def test_a_rate_the_study_states_is_the_rate_the_file_must_have(tmp_path):
    study = load_study(variant(tmp_path, rate=40.0))
    assert study.recordings.rate == 40.0 and study.recordings.resample
    assert load_study(SMALL).recordings.rate is None
