"""The population comparison's README is a function of its summary.json: the committed
set's README is what the code writes from its summary, and it says what the subjects were
drawn from."""
import copy
import json
from pathlib import Path

import pytest

from oed.app.config import load_study
from oed.report.population import population_readme

ROOT = Path(__file__).resolve().parents[1]
SET = ROOT / "results" / "priess2015" / "population"


@pytest.fixture(scope="module")
def committed():
    if not (SET / "summary.json").exists():
        pytest.skip("no committed population set")
    summary = json.loads((SET / "summary.json").read_text())
    names = load_study(ROOT / summary["settings"]["study"]).model.names
    return summary, names


def test_committed_readme_is_the_summarys(committed):
    summary, names = committed
    text = population_readme(summary, names, summary["settings"]["command"])
    assert text == (SET / "README.md").read_text(encoding="utf-8")


def test_readme_names_what_the_subjects_were_drawn_from(committed):
    summary, names = committed
    cmd = summary["settings"]["command"]
    assert "50 virtual subjects (the model's population, seed 2015)" in \
        population_readme(summary, names, cmd)
    cv = copy.deepcopy(summary)
    cv["settings"].update(cv=[0.2], population="log-normal CV 0.2 around the nominal")
    assert "virtual subjects (CV [0.2], seed 2015)" in population_readme(cv, names, cmd)
