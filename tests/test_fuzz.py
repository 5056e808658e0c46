"""Property-based fuzzing of every reader (hypothesis): study, model, theta JSON, input CSV,
trial CSV, and the intermediate files later stages read (trials/estimates.csv, manifest.json).

Arbitrary bytes, or arbitrary mutations of a valid file, give either a valid
result or the library's error (:class:`~oed.reader.ConfigError` /
:class:`~oed.files.formats.DataError`) whose message starts with the file it names --
never any other exception.  Example counts are kept small (the whole module
takes well under a minute); ``HYPOTHESIS_PROFILE=long`` runs ten times more.
"""
from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from oed.app.config import load_model, load_study, load_theta  # noqa: E402
from oed.files.formats import DataError, read_input_csv, write_input_csv  # noqa: E402
from oed.reader import ConfigError  # noqa: E402
from oed.experiment.signals import prbs  # noqa: E402
from oed.app.stages import read_trials_csv, trial_columns, trials_frame  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "models" / "seated_balance.yaml"
SMALL = REPO / "tests" / "data" / "small.yaml"

# no example database: nothing is written into the repository
settings.register_profile("default", max_examples=60, deadline=None, derandomize=True,
                          database=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("long", max_examples=400, deadline=None, database=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

TMP = Path(tempfile.mkdtemp(prefix="oed-fuzz-"))
atexit.register(shutil.rmtree, TMP, ignore_errors=True)
MODEL_CFG = load_model(MODEL)
STUDY = load_study(SMALL)
SMALL_TEXT = SMALL.read_text().replace("../../models", str(REPO / "models"))


def _valid_input_csv() -> bytes:
    p = TMP / "valid_input.csv"
    write_input_csv(p, prbs(STUDY.N, 6.0, 3, 5, 7), STUDY.T)
    return p.read_bytes()


def _valid_trials_csv() -> bytes:
    u = prbs(STUDY.N, 6.0, 3, 5, 7)
    y = 0.01 * np.sin(np.arange(STUDY.N))[:, None] * np.ones((1, 2))
    p = TMP / "valid_trials.csv"
    trials_frame([u, u], [y, -y], STUDY.T, STUDY.model).to_csv(p, index=False)
    return p.read_bytes()


def _valid_estimates_csv() -> bytes:
    names = STUDY.model.names
    rows = ["input,set,trial," + ",".join(names) + ",cost,converged,seed,hit_stops,peak_a1"]
    for k, (inp, st_) in enumerate([("prbs", "paper"), ("optimal", "paper"),
                                    ("prbs", "montecarlo"), ("optimal", "montecarlo")]):
        vals = ",".join(repr(float(v)) for v in STUDY.model.nominal)
        rows.append(f"{inp},{st_},{k},{vals},12.5,{'True' if k % 2 else 'False'},7,False,0.1")
    return ("\n".join(rows) + "\n").encode()


VALID = {
    "study": SMALL_TEXT.encode(),
    "model": MODEL.read_bytes(),
    "theta": ('{"theta": {' + ", ".join(f'"{n}": {v!r}' for n, v in
                                       zip(MODEL_CFG.names, MODEL_CFG.nominal.tolist()))
              + "}}").encode(),
    "input": _valid_input_csv(),
    "trials": _valid_trials_csv(),
    "estimates": _valid_estimates_csv(),
    "manifest": b'{"stage": "oed design", "files": {"input.csv": "' + b"0" * 64 + b'"}}\n',
}
#: text that readers must survive when spliced in
TOKENS = ["", "\n", ": ", "- ", "{", "}", "[", "]", ",", "'", '"', "#", "&a", "*a", "!!python/none",
          "1e308", "-1e308", "1e999", "nan", ".nan", "inf", "-0", "0", "1", "99999999999999999999",
          "true", "null", "~", "N: 6000", "\t", "\x00", "\xff", "é", "NaN", "Infinity", "0x10",
          "1_0", "<<: *a", "?", "|", ">", "%YAML 1.1\n", "---\n", "...\n", "u", "t", "trial", "a1",
          "1" + "0" * 400, "-1" + "0" * 400, "a" * 300, "[" * 200, "{a: 1}", "[1, 2]",
          "2001-13-45", "!!binary xx", "!!python/object:os.system", "1.0e-300", "1e300",
          "-330", "0.26", "K1", "-5e-324"]


@st.composite
def mutated(draw, kind: str) -> bytes:
    """A valid file of ``kind`` with 1-4 random edits (delete, insert, replace, duplicate)."""
    data = VALID[kind]
    for _ in range(draw(st.integers(1, 4))):
        n = len(data)
        i = draw(st.integers(0, n))
        j = draw(st.integers(i, min(n, i + 40)))
        op = draw(st.sampled_from(["delete", "insert", "replace", "duplicate", "bytes",
                                   "value", "value"]))
        seps = [k for k in range(n) if data[k:k + 1] in (b":", b",")]
        if op == "value" and seps:
            # replace what follows a ':' or ',' (a field's value, a CSV cell) by a token
            k = draw(st.sampled_from(seps)) + 1
            end = k
            while end < n and data[end:end + 1] not in (b",", b"}", b"\n", b"]"):
                end += 1
            tok = draw(st.sampled_from(TOKENS)).encode("utf-8")
            data = data[:k] + (b" " if data[k - 1:k] == b":" else b"") + tok + data[end:]
            continue
        if op == "delete":
            data = data[:i] + data[j:]
        elif op == "duplicate":
            data = data[:j] + data[i:j] + data[j:]
        elif op == "bytes":
            data = data[:i] + draw(st.binary(max_size=8)) + data[j:]
        else:
            tok = draw(st.sampled_from(TOKENS) | st.text(max_size=6)).encode("utf-8",
                                                                              "surrogatepass")
            data = data[:i] + tok + (data[i:] if op == "insert" else data[j:])
    return data


def files_of(kind):
    return st.one_of(mutated(kind), st.binary(max_size=200))


def check(path: Path, fn, also=()):
    """fn(path) returns, or raises ConfigError/DataError naming ``path`` (or ``also``)."""
    try:
        fn(path)
    except (ConfigError, DataError) as exc:
        msg = str(exc)
        assert msg and any(msg.startswith(str(p)) for p in (path, *also)), msg
    # any other exception propagates and fails the test


def write(name: str, data: bytes) -> Path:
    p = TMP / name
    p.write_bytes(data)
    return p


@given(files_of("study"))
def test_fuzz_study_reader(data):
    check(write("study.yaml", data), load_study, also=(MODEL,))


@given(files_of("model"))
@settings(max_examples=25)
def test_fuzz_model_reader(data):
    check(write("model.yaml", data), load_model)


@given(files_of("theta"))
def test_fuzz_theta_json_reader(data):
    check(write("theta.json", data), lambda p: load_theta(str(p), MODEL_CFG))


@given(files_of("input"))
def test_fuzz_input_csv_reader(data):
    check(write("input.csv", data),
          lambda p: read_input_csv(p, STUDY.N, STUDY.T, STUDY.model.input_name))


@given(files_of("trials"))
def test_fuzz_trial_csv_reader(data):
    check(write("trials.csv", data), lambda p: read_trials_csv(p, STUDY.N, STUDY.T, STUDY.model))


@given(files_of("estimates"))
def test_fuzz_estimates_csv_reader(data):
    """trials/estimates.csv as the table stage reads it."""
    from oed.app.stages import read_estimates_csv

    check(write("estimates.csv", data), lambda p: read_estimates_csv(p, STUDY.model.names))


@given(files_of("manifest"))
def test_fuzz_manifest_reader(data):
    """An output set's manifest.json: a mismatch or a bad manifest is a DataError."""
    from oed.files.outputs import MANIFEST, verify_set

    d = TMP / "set"
    d.mkdir(exist_ok=True)
    (d / "input.csv").write_bytes(VALID["input"])
    (d / MANIFEST).write_bytes(data)
    check(d / MANIFEST, lambda p: verify_set(d, ("input.csv",), "oed design"),
          also=(d, d / "input.csv"))


def test_valid_files_are_read():
    """The unmutated files are valid, so the fuzzing starts from files that pass."""
    load_study(write("study.yaml", VALID["study"]))
    load_theta(str(write("theta.json", VALID["theta"])), MODEL_CFG)
    read_input_csv(write("input.csv", VALID["input"]), STUDY.N, STUDY.T)
    ids, U, Y = read_trials_csv(write("trials.csv", VALID["trials"]), STUDY.N, STUDY.T,
                                STUDY.model)
    assert len(ids) == 2 and U.shape == (2, STUDY.N) and Y.shape == (2, STUDY.N, 2)
    assert trial_columns(STUDY.model) == ("trial", "t", "u", "a1", "a2")
    from oed.app.stages import read_estimates_csv

    est = read_estimates_csv(write("estimates.csv", VALID["estimates"]), STUDY.model.names)
    assert est["converged"].tolist() == [False, True, False, True]
