"""Tests of the JSON Schemas of study and model files (oed.app.schema): the committed copies
are what the field tables generate, every shipped file validates, and a misspelt field, a
wrong type and an out-of-range value are rejected both by the schema and by the reader."""
from __future__ import annotations

import copy
from pathlib import Path

import jsonschema
import pytest
import yaml

from oed.app.config import STUDY, ConfigError, load_model, load_study
from oed.app.schema import SCHEMA_KINDS, schema, schema_json
from oed.design.qp.subproblem import QP_BACKENDS
from oed.design.robust import ROBUST_MODES
from oed.experiment.information import CRITERIA
from oed.identification.estimator import ESTIMATORS
from oed.model.blocks import BLOCK_TYPES
from oed.reader import Field, Reader, Section, read_yaml

REPO = Path(__file__).resolve().parents[1]
STUDIES = sorted((REPO / "studies").glob("*.yaml"))
MODELS = sorted((REPO / "models").glob("*.yaml"))
MODEL_FILE = REPO / "models" / "seated_balance.yaml"
STUDY_FILE = REPO / "studies" / "priess2015.yaml"


def validator(kind):
    return jsonschema.Draft202012Validator(schema(kind))


# --------------------------------------------------------------------------- committed copies
@pytest.mark.parametrize("kind", sorted(SCHEMA_KINDS))
def test_committed_schema_is_the_generated_one(kind):
    committed = REPO / "schemas" / SCHEMA_KINDS[kind][1]
    assert committed.read_text(encoding="utf-8") == schema_json(kind), (
        f"{committed.name} is out of date: regenerate it with "
        f"oed.app.schema.schema_json({kind!r})")


@pytest.mark.parametrize("kind", sorted(SCHEMA_KINDS))
def test_schema_is_a_valid_draft_2020_12_schema(kind):
    s = schema(kind)
    assert s["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    jsonschema.Draft202012Validator.check_schema(s)
    assert schema_json(kind).endswith("}\n") and schema_json(kind).startswith('{\n  "')


def test_unknown_schema_kind():
    with pytest.raises(ValueError, match="unknown schema 'studies'"):
        schema("studies")


def _sections(node, path="$"):
    """Every object schema with declared properties, with its path."""
    if isinstance(node, dict):
        if "properties" in node:
            yield path, node
        for k, v in node.items():
            yield from _sections(v, f"{path}.{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _sections(v, f"{path}[{i}]")


@pytest.mark.parametrize("kind", sorted(SCHEMA_KINDS))
def test_every_section_is_closed_and_every_field_has_a_title(kind):
    found = list(_sections(schema(kind)))
    assert len(found) > 10
    for path, node in found:
        assert node["additionalProperties"] is False, path
        for name, prop in node["properties"].items():
            assert prop.get("title"), f"{path}.{name} has no title"


def test_units_and_defaults_reach_the_schema():
    s = schema("study")["properties"]
    T = s["experiment"]["properties"]["T"]
    assert "Unit: s." in T["description"]
    assert (T["exclusiveMinimum"], T["maximum"]) == (0.0, 10.0)
    assert s["design"]["properties"]["max_iterations"]["default"] == 200
    assert "Hz" in s["robot"]["properties"]["rate"]["description"]


def test_choices_come_from_the_registries():
    s = schema("study")["properties"]
    names = lambda reg: [str(getattr(n, "value", n)) for n in reg]  # noqa: E731
    assert s["information"]["properties"]["criterion"]["enum"] == names(CRITERIA)
    assert s["design"]["properties"]["solver"]["enum"] == names(QP_BACKENDS)
    assert s["design"]["properties"]["robust"]["properties"]["mode"]["enum"] == \
        names(ROBUST_MODES)
    assert s["estimator"]["enum"] == names(ESTIMATORS)
    block = schema("model")["properties"]["loop"]["items"]
    assert [v["properties"]["type"]["enum"] for v in block["anyOf"]] == \
        [[t] for t in BLOCK_TYPES]


# --------------------------------------------------------------------------- shipped files
@pytest.mark.parametrize("path", STUDIES + MODELS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_shipped_file_validates_and_names_its_schema(path):
    kind = "study" if path.parent.name == "studies" else "model"
    first = path.read_text(encoding="utf-8").splitlines()[0]
    assert first == f"# yaml-language-server: $schema=../schemas/{kind}.schema.json"
    assert (path.parent / first.split("=", 1)[1]).is_file()
    errors = [f"{list(e.absolute_path)}: {e.message}"
              for e in validator(kind).iter_errors(read_yaml(path))]
    assert not errors, errors


def test_there_are_shipped_files():
    assert len(STUDIES) >= 5 and len(MODELS) >= 3


# --------------------------------------------------------------------------- bad files
def _study():
    d = yaml.safe_load(STUDY_FILE.read_text())
    d["model"] = str(MODEL_FILE)
    return d


def _model():
    return yaml.safe_load(MODEL_FILE.read_text())


def _set(data, path, value):
    *parents, last = path
    for k in parents:
        data = data[k]
    data[last] = value


def _rename(data, path, new):
    *parents, last = path
    for k in parents:
        data = data[k]
    data[new] = data.pop(last)


STUDY_CASES = {
    "misspelt top-level": (("experiment",), "experimnt",
                           "field 'experimnt': unknown field (misspelt?)"),
    "misspelt in design": (("design", "max_iterations"), "max_iteration",
                           "field 'design.max_iteration': unknown field (misspelt?)"),
    "misspelt in a nested section": (("design", "autocorrelation", "max_lag"), "maxlag",
                                     "field 'design.autocorrelation.maxlag': unknown field"),
    "wrong type": (("experiment", "N"), "300",
                   "field 'experiment.N': expected an integer, got '300'"),
    "wrong type of a boolean": (("design", "adaptive_step"), "yes",
                                "field 'design.adaptive_step': expected true or false"),
    "out of range": (("experiment", "T"), 20.0,
                     "field 'experiment.T': value 20 is outside the allowed range (0, 10]"),
    "out of range (open end)": (("design", "step_bound"), 0.0,
                                "field 'design.step_bound': value 0 is outside the allowed "
                                "range (0, inf]"),
    "out of range integer": (("design", "multistart"), 65,
                             "field 'design.multistart': value 65 is outside the allowed "
                             "range [1, 64]"),
    "not a registered criterion": (("information", "criterion"), "Q",
                                   "field 'information.criterion': value 'Q' is not one of "
                                   "['A', 'D', 'E', 'T']"),
    "not a registered solver": (("design", "solver"), "cplex",
                                "field 'design.solver': value 'cplex' is not one of "
                                "['daqp', 'dual', 'highs', 'osqp', 'qpoases']"),
}


@pytest.mark.parametrize("case", sorted(STUDY_CASES))
def test_bad_study_is_rejected_by_schema_and_reader(tmp_path, case):
    path, change, message = STUDY_CASES[case]
    data = _study()
    if isinstance(change, str) and case.startswith("misspelt"):
        _rename(data, path, change)
    else:
        _set(data, path, change)
    assert not validator("study").is_valid(data), case
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(ConfigError) as exc:
        load_study(f)
    assert str(exc.value).startswith(f"{f}: "), exc.value
    assert message in str(exc.value), exc.value


MODEL_CASES = {
    "misspelt in input": (("input", "unit"), "unt", "field 'input.unt': unknown field"),
    "misspelt in an output": (("outputs", "delta", "unit"), "units",
                              "field 'outputs.delta.units': unknown field (misspelt?)"),
    "misspelt top-level": (("mechanics",), "mechanic", "field 'mechanic': unknown field"),
    "wrong type": (("outputs", "a1", "measured"), "yes",
                   "field 'outputs.a1.measured': expected true or false, got 'yes'"),
    "wrong type of a number": (("parameters", "g", "value"), "9.81",
                               "field 'parameters.g.value': expected a number"),
    "out of range": (("outputs", "a1", "noise"), -0.003,
                     "field 'outputs.a1.noise': value -0.003 is outside the allowed range "
                     "(0, inf]"),
    "out of range Pade order": (("loop", 2, "pade_order"), 9,
                                "field 'loop[2].pade_order': value 9 is outside the allowed "
                                "range [1, 8]"),
    "not a registered block type": (("loop", 2, "type"), "fir",
                                    "field 'loop[2].type': value 'fir' is not one of "
                                    "['delay', 'gain', 'lag', 'spring_damper', 'static']"),
}


@pytest.mark.parametrize("case", sorted(MODEL_CASES))
def test_bad_model_is_rejected_by_schema_and_reader(tmp_path, case):
    path, change, message = MODEL_CASES[case]
    data = _model()
    assert data["loop"][2]["type"] == "delay"
    if case.startswith("misspelt"):
        _rename(data, path, change)
    else:
        _set(data, path, change)
    assert not validator("model").is_valid(data), case
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(ConfigError) as exc:
        load_model(f)
    assert str(exc.value).startswith(f"{f}: "), exc.value
    assert message in str(exc.value), exc.value


def test_block_fields_depend_on_the_block_type():
    data = _model()
    ok = copy.deepcopy(data)
    assert validator("model").is_valid(ok)
    data["loop"][2]["time_constant"] = "T_w"      # a lag's field on a delay block
    assert not validator("model").is_valid(data)


def test_published_may_be_empty_but_not_half_given():
    data = _study()
    data.setdefault("trials", {})["published"] = {}
    assert validator("study").is_valid(data)
    data["trials"]["published"] = {"variances": {}}
    assert not validator("study").is_valid(data)


# --------------------------------------------------------------------------- the field table
TABLE = Section("top", "a test table", (
    Field("n", "integer", "a count", default=3, lo=1, hi=10),
    Field("x", "number", "a length", "m", lo=0.0, lo_open=True),
    Field("c", "choice", "a choice", choices=("b", "a"), default="a"),
))


def test_the_table_drives_the_reader():
    r = Reader({"x": 2.0}, "f.yaml", spec=TABLE)
    assert (r.integer("n"), r.number("x"), r.choice("c")) == (3, 2.0, "a")
    with pytest.raises(ConfigError, match=r"field 'n': value 11 is outside the allowed "
                                          r"range \[1, 10\]"):
        Reader({"n": 11}, "f.yaml", spec=TABLE).integer("n")
    with pytest.raises(ConfigError, match=r"field 'x': value 0 is outside the allowed "
                                          r"range \(0, inf\]"):
        Reader({"x": 0}, "f.yaml", spec=TABLE).number("x")
    # a bound that depends on another field narrows the declared one
    with pytest.raises(ConfigError, match=r"range \[1, 4\]"):
        Reader({"n": 5}, "f.yaml", spec=TABLE).integer("n", hi=4)
    with pytest.raises(ConfigError, match=r"value 'd' is not one of \['a', 'b'\]"):
        Reader({"c": "d"}, "f.yaml", spec=TABLE).choice("c")
    with pytest.raises(ConfigError, match=r"field 'x': is missing \(required\)"):
        Reader({}, "f.yaml", spec=TABLE).number("x")


def test_the_reader_refuses_an_undeclared_field():
    r = Reader({"y": 1}, "f.yaml", spec=TABLE)
    with pytest.raises(LookupError, match="not declared"):
        r.number("y")
    with pytest.raises(LookupError, match="declared as integer"):
        r.number("n")


def test_study_table_lists_every_top_level_section():
    assert STUDY.names() == (
        "name", "model", "estimate", "held", "experiment", "information", "noise", "baseline",
            "design",
        "trials", "lab_baselines", "robot", "recordings", "estimator", "estimation", "prior",
        "lab_prior")
