"""Committed results match the files they were computed from.

Every output set under results/ has a manifest that records the path and SHA-256
of its study and model files and the package version that wrote it; a single-file
result (model.json, fim_prbs.json) records them under ``sources``.  A result whose
study or model has changed since, or that an older version wrote, is stale: rerun
``make all STUDY=...`` (or the stage named in its manifest) and commit the new set.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

import oed
from oed.files.outputs import MANIFEST, OutputSet, check_sources, source_entry

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "results"
SETS = sorted(p.parent for p in RESULTS.rglob(MANIFEST))
# (the hidden .NAME.state.json beside a set is its stage state, not a result)
SINGLE = sorted(p for p in RESULTS.glob("*/*.json") if not p.name.startswith("."))


def test_there_are_committed_results():
    assert SETS and SINGLE


@pytest.mark.parametrize("directory", SETS, ids=lambda p: str(p.relative_to(RESULTS)))
def test_result_set_matches_its_study_and_model(directory):
    manifest = json.loads((directory / MANIFEST).read_text())
    assert set(manifest.get("sources", {})) >= {"study", "model"}, directory
    assert check_sources(directory, root=REPO) == []
    assert manifest["version"] == oed.__version__, \
        f"{directory}: written by oed {manifest['version']}, this is {oed.__version__}"


@pytest.mark.parametrize("path", SINGLE, ids=lambda p: str(p.relative_to(RESULTS)))
def test_single_file_result_records_its_sources(path):
    data = json.loads(path.read_text())
    sources = data.get("sources")
    assert sources, f"{path}: records no sources"
    for role, entry in sources.items():
        assert source_entry(REPO / entry["path"])["sha256"] == entry["sha256"], (path, role)


def test_a_changed_study_is_seen(tmp_path):
    study = tmp_path / "study.yaml"
    model = tmp_path / "model.yaml"
    study.write_text("N: 10\n")
    model.write_text("name: m\n")
    with OutputSet(tmp_path / "set", ["a.txt"], "oed test",
                   sources={"study": study, "model": model}) as s:
        s.path("a.txt").write_text("x")
    manifest = json.loads((tmp_path / "set" / MANIFEST).read_text())
    assert manifest["sources"]["study"]["path"] == study.as_posix()
    assert manifest["version"] == oed.__version__
    assert check_sources(tmp_path / "set", root="/") == []
    study.write_text("N: 11\n")
    assert len(check_sources(tmp_path / "set", root="/")) == 1
    shutil.move(model, tmp_path / "gone.yaml")
    assert len(check_sources(tmp_path / "set", root="/")) == 2
