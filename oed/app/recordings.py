"""Recorded trials from C3D files (motion capture / force plate data), read with ezc3d.

A C3D file holds one trial.  The study's ``recordings.c3d`` section maps each
signal the fit needs -- the model's input and its measured outputs, given to
:func:`read_c3d_trial` by the caller -- to an analog channel of the file::

    recordings:
      c3d:
        channels:
          a1: {label: SeatAngle, unit: deg}
          a2: {label: TrunkAngle, unit: deg}
          u: {label: SeatTorque, unit: N.m}
        resample: true

The unit is read from the file (``ANALOG:UNITS``); the study's ``unit``, when
given, is the unit the file must state (and stands in for a file that states
none).  Values are converted to the model's SI units (rad, Nm).

Timing.  Frame ``i`` of the analog data is sampled at ``t = i / rate``, with
``t = 0`` the start of the trial's input.  With ``r = rate * T`` analog
frames per study sample, sample ``k`` of the fit pairs the input averaged
over ``[k T, (k + 1) T)`` (frames ``k r .. (k + 1) r - 1``) with the angles
of frame ``(k + 1) r``, sampled at its end -- the pairing ``(u_k, y_(k+1))``
of the CSV format and of the maps.  A file needs at least ``N r + 1``
frames; later frames are ignored.  ``r`` must be 1 unless the study sets
``resample: true``, and then a whole number.

Every analog frame of the trial is checked at the file's full rate, not only the
frames the fit samples: a NaN or infinity (a gap) anywhere in the ``N r + 1``
frames, or an angle beyond its output's stops at any frame, is refused.

Every problem (unreadable file, missing channel, another rate, an unknown
unit, too few frames, a NaN, an angle beyond the stops) is a
:class:`oed.files.formats.DataError` naming the file and the channel.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

from oed.files.formats import DataError

__all__ = ["read_c3d_trial", "UNITS", "unit_factor", "recorded_signals"]

log = logging.getLogger(__name__)

#: Units accepted per SI target unit: the factor to the target (after
#: :func:`_normalize`: spaces dropped, '·', '*' and '-' read as '.').
UNITS = {
    "rad": {"rad": 1.0, "mrad": 1e-3, "deg": math.pi / 180.0, "degree": math.pi / 180.0,
            "degrees": math.pi / 180.0, "°": math.pi / 180.0},
    "Nm": {"N.m": 1.0, "Nm": 1.0, "N.mm": 1e-3, "Nmm": 1e-3, "kN.m": 1e3, "kNm": 1e3},
}


def _normalize(unit: str) -> str:
    u = unit.strip().replace(" ", "")
    for c in ("·", "*", "-", "⋅"):
        u = u.replace(c, ".")
    return u


def unit_factor(unit: str, target: str) -> float | None:
    """Factor from ``unit`` to the SI ``target`` ('rad' or 'Nm'); None if unknown."""
    return UNITS[target].get(_normalize(unit))


def _si_unit(unit: str) -> str | None:
    """The key of :data:`UNITS` a model unit names ('rad', 'Nm'), or None."""
    for target, factors in UNITS.items():
        if _normalize(unit) == target or factors.get(_normalize(unit)) == 1.0:
            return target
    return None


def recorded_signals(model) -> dict:
    """``{signal: SI unit}`` a C3D trial maps: the model's input, then its measured outputs,
    the unit a key of :data:`UNITS` (None: a unit C3D channels cannot be read in)."""
    return {model.input_name: _si_unit(model.input_unit),
            **{n: _si_unit(model.output(n).unit) for n in model.measured}}


def _analogs(path: Path):
    """(labels, units, rate in Hz, data (channels, frames)) of a C3D file's analog block."""
    try:
        import ezc3d
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise DataError(f"{path}: reading C3D needs the ezc3d package ({exc})") from exc
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        c = ezc3d.c3d(str(path))
    except Exception as exc:                        # ezc3d raises RuntimeError / IOError
        raise DataError(f"{path}: cannot read C3D: {exc}") from exc
    p = c["parameters"]["ANALOG"]
    labels = [str(s).strip() for s in p["LABELS"]["value"]]
    units = [str(s).strip() for s in p["UNITS"]["value"]] if "UNITS" in p else []
    units += [""] * (len(labels) - len(units))
    rate = float(np.asarray(p["RATE"]["value"]).reshape(-1)[0]) if "RATE" in p else 0.0
    data = np.asarray(c["data"]["analogs"], dtype=float)
    data = data.reshape(data.shape[-2], data.shape[-1]) if data.size else np.zeros((0, 0))
    return labels, units, rate, data


def _check_channel_map(recordings, study_file: str, names: list, path: Path) -> None:
    """The study's channel map names exactly the ``names`` signals (else a DataError)."""
    missing = [s for s in names if s not in recordings.channels]
    if missing:
        raise DataError(f"{study_file}: field 'recordings.c3d.channels.{missing[0]}': is missing "
                        f"(required to read {path}; the map needs {names})")
    unknown = sorted(set(recordings.channels) - set(names))
    if unknown:
        raise DataError(f"{study_file}: field 'recordings.c3d.channels.{unknown[0]}': unknown "
                        f"signal; allowed: {names}")


def _channel_columns(path: Path, recordings, signals: dict, labels: list,
                     units: list) -> list:
    """Per signal ``(name, channel label, analog index, factor to its SI unit)``."""
    columns = []
    for s in signals:
        spec = recordings.channels[s]
        where = f"{path}: channel '{spec.label}' ({s})"
        if spec.label not in labels:
            raise DataError(f"{where}: not in the file; its analog channels are {labels}")
        i = labels.index(spec.label)
        unit = units[i] or (spec.unit or "")
        if not unit:
            raise DataError(f"{where}: the file states no unit and the study gives none "
                            f"(recordings.c3d.channels.{s}.unit); allowed: "
                            f"{sorted(UNITS[signals[s]])}")
        factor = unit_factor(unit, signals[s])
        if factor is None:
            raise DataError(f"{where}: unknown unit {unit!r}; allowed for {signals[s]}: "
                            f"{sorted(UNITS[signals[s]])}")
        if spec.unit is not None and _normalize(spec.unit) != _normalize(unit):
            raise DataError(f"{where}: the file's unit is {unit!r}, the study expects "
                            f"{spec.unit!r} (recordings.c3d.channels.{s}.unit)")
        columns.append((s, spec.label, i, factor))
    return columns


def _frames(path: Path, first: str, rate: float, T: float, N: int, frames: int,
            resample: bool) -> tuple[int, int]:
    """``(r, need)``: analog frames per study sample (``rate * T``, a whole number, 1
    unless ``resample``) and the frames the trial needs, ``N r + 1`` (else a DataError)."""
    ratio = rate * T
    r = int(round(ratio))
    whole = r >= 1 and abs(ratio - r) <= 1e-9 * max(ratio, 1.0)
    if not whole or (r != 1 and not resample):
        hint = (" (set recordings.c3d.resample: true in the study to decimate it)"
                if whole else ", nor a whole multiple of it")
        raise DataError(f"{path}: channel '{first}': analog rate {rate:g} Hz is not the study's "
                        f"1/T = {1 / T:g} Hz{hint}")
    need = N * r + 1
    if frames < need:
        raise DataError(f"{path}: channel '{first}': {frames} frames at {rate:g} Hz, the study "
                        f"needs N r + 1 = {need} (N = {N} samples of {r} frames, and the "
                        "angles at the end of the last)")
    if frames > need:
        log.info("%s: %d frames after the %d of the trial ignored", path, frames - need, need)
    return r, need


def _check_frames(path: Path, columns: list, out: list, stops) -> None:
    """Every analog frame of the trial, at the file's full rate: finite (a NaN or an
    infinity is a gap in the recording), and no measured output beyond its stops
    (``{name: limit in rad}``), also between the frames the fit samples."""
    for k, ((s, label, _, _), x) in enumerate(zip(columns, out)):
        bad = ~np.isfinite(x)
        if bad.any():
            raise DataError(f"{path}: channel '{label}' ({s}), frame {int(np.argmax(bad))}: "
                            "not a finite number (a gap in the recording)")
        lim = (stops or {}).get(s) if k > 0 else None
        if lim is not None and np.any(np.abs(x) > lim):
            i = int(np.argmax(np.abs(x) > lim))
            raise DataError(f"{path}: channel '{label}' ({s}), frame {i}: {x[i]:g} rad is "
                            f"beyond the seat's stops +-{lim:g} rad (model output {s!r}; a "
                            "trial that hits the stops cannot be fitted by this model)")


def read_c3d_trial(path, recordings, study_file: str, signals: dict, N: int, T: float,
                   stops: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read one trial from a C3D file through the study's channel map.

    Parameters
    ----------
    path : path of the .c3d file
    recordings : oed.app.config.RecordingsConfig
        The study's channel map and resampling switch.
    study_file : str
        The study file (named in the error when its channel map is incomplete).
    signals : dict
        ``{signal name: SI unit}`` in the order the fit needs them: the input
        first (unit 'Nm'), then the measured outputs (unit 'rad').
    N, T : int, float
        Samples and sample time (s) of the study.
    stops : dict, optional
        ``{output name: limit (rad)}``: an angle beyond it is an error.

    Returns
    -------
    u : numpy.ndarray, shape (N,)
        The input of sample k (Nm), averaged over ``[k T, (k + 1) T)``.
    y : numpy.ndarray, shape (N, m)
        The measured outputs at ``(k + 1) T`` (rad), columns in ``signals`` order.
    """
    path = Path(path)
    names = list(signals)
    _check_channel_map(recordings, study_file, names, path)
    labels, units, rate, data = _analogs(path)
    columns = _channel_columns(path, recordings, signals, labels, units)
    want = getattr(recordings, "rate", None)
    if want is not None and abs(rate - want) > 1e-9 * want:
        raise DataError(f"{path}: channel '{columns[0][1]}': analog rate {rate:g} Hz, the study "
                        f"expects {want:g} Hz (recordings.c3d.rate of {study_file})")
    r, need = _frames(path, columns[0][1], rate, T, N, data.shape[1], recordings.resample)
    out = [data[i, :need] * factor for _, _, i, factor in columns]
    _check_frames(path, columns, out, stops)
    u = out[0][:N * r].reshape(N, r).mean(axis=1)
    y = np.column_stack([x[r::r][:N] for x in out[1:]])
    log.info("%s: one trial of N = %d samples from %d frames at %g Hz (%d per sample)", path, N,
             need, rate, r)
    return u, y
