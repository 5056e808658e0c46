"""The prior of a robust design read from a file: it gives the samples the study asks for,
or the study is refused naming both numbers (never fewer samples, silently)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from oed.app.config import ConfigError, load_study
from oed.population.draws import draw_subjects
from oed.population.prior import prior_samples, safety_samples

REPO = Path(__file__).resolve().parents[1]
SMALL = REPO / "tests" / "data" / "small.yaml"


def _study(tmp_path, prior, rows=4):
    """A study with a file prior of ``rows`` stable draws (and the draws themselves)."""
    st = load_study(SMALL)
    th = draw_subjects(st.model, 0.1, rows, 2)
    lines = [",".join(st.model.names)] + [",".join(repr(float(x)) for x in t) for t in th]
    (tmp_path / "e.csv").write_text("\n".join(lines) + "\n")
    d = yaml.safe_load(SMALL.read_text())
    d["model"] = str((SMALL.parent / d["model"]).resolve())
    d["prior"] = {"file": "e.csv", **prior}
    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump(d))
    return load_study(p), p, th


@pytest.mark.parametrize("samples, want", [(0, 4), (3, 3), (4, 4)])
def test_a_file_prior_gives_the_samples_asked_for(tmp_path, samples, want):
    st, _, th = _study(tmp_path, {"samples": samples})
    got, desc = prior_samples(st)
    np.testing.assert_array_equal(got, th[:want])
    assert desc.startswith(f"{want} samples of ")


def test_more_samples_than_the_file_has_is_an_error_naming_both(tmp_path):
    st, p, _ = _study(tmp_path, {"samples": 50})
    with pytest.raises(ConfigError) as exc:
        prior_samples(st)
    msg = str(exc.value)
    for f in (str(p), "field 'prior.samples'", "50 samples", "4 usable row", "e.csv",
              "0 (all) to 4"):
        assert f in msg, (f, msg)


def test_more_safety_samples_than_the_rows_left_is_an_error(tmp_path):
    st, p, th = _study(tmp_path, {"samples": 2, "safety": {"samples": 3}})
    with pytest.raises(ConfigError) as exc:
        safety_samples(st)
    msg = str(exc.value)
    for f in (str(p), "field 'prior.safety.samples'", "3 safety samples", "2 usable row"):
        assert f in msg, (f, msg)
    st, _, th = _study(tmp_path, {"samples": 2, "safety": {"samples": 2}})
    np.testing.assert_array_equal(safety_samples(st)[0], th[2:])
