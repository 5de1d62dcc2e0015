"""Fuzzing the scenario reader: whatever the document or the bytes, only ScenarioError escapes.

Three kinds of input: arbitrary JSON-ish documents, near-valid documents with one field
replaced by an arbitrary value (these reach the deep checks), and arbitrary bytes on disk for
:func:`mavroute.scenario.load`. Hypothesis is derandomized so runs are reproducible.
"""

from __future__ import annotations

import json
import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mavroute.ids import MAX_UAV_SYSID
from mavroute.scenario import Scenario, ScenarioError, load, parse

FUZZ = settings(max_examples=400, derandomize=True, database=None, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

SCALARS = st.one_of(
    st.none(), st.booleans(), st.text(max_size=8),
    st.integers(), st.integers(-(1 << 1100), 1 << 1100),  # ints too large for a float
    st.floats(allow_nan=True, allow_infinity=True),
)
JSONISH = st.recursive(
    SCALARS,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=20,
)
VALID = {
    "params": {"o_min_m": 30, "o_max_m": 500, "frequency_hz": 2.4e9, "power_w": 40,
               "bandwidth_hz": 4e6, "noise_w": 4e-13, "packet_bytes": 512},
    "nodes": [{"id": 1, "x": 0.0, "y": 0.0, "z": 100.0, "queue": 3},
              {"id": 2, "x": 100.0, "y": 0.0, "z": 100.0, "queue": 1}],
    "links": [[1, 2]],
    "attacked": [2],
}
# Every place a value sits in VALID, as a path of keys and indices.
PATHS = [("params",), ("nodes",), ("links",), ("attacked",)]
PATHS += [("params", k) for k in VALID["params"]]
PATHS += [("nodes", 0, k) for k in VALID["nodes"][0]] + [("nodes", 1), ("links", 0), ("links", 0, 1),
                                                          ("attacked", 0)]


def replaced(path, value):
    """A deep copy of VALID with the value at ``path`` replaced."""
    doc = json.loads(json.dumps(VALID))
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return doc


def check_parse(doc) -> None:
    """parse() returns a Scenario whose numbers are finite, or raises ScenarioError."""
    try:
        result = parse(doc, source="fuzz.json")
    except ScenarioError as exc:
        assert "fuzz.json" in str(exc)
        return
    assert isinstance(result, Scenario)
    ids = result.ids
    assert len(ids) == len(set(ids)) and all(1 <= i <= MAX_UAV_SYSID for i in ids)
    for node in result.nodes:
        assert all(math.isfinite(v) for v in (node.x, node.y, node.z))


def test_the_valid_document_parses():
    assert parse(VALID).ids == [1, 2]


@FUZZ
@given(JSONISH)
def test_any_document_parses_or_raises_scenario_error(doc):
    check_parse(doc)


@FUZZ
@given(st.sampled_from(PATHS), JSONISH)
def test_a_valid_document_with_one_field_replaced_parses_or_raises_scenario_error(path, value):
    check_parse(replaced(path, value))


@FUZZ
@given(st.sampled_from(PATHS), JSONISH, st.sampled_from(PATHS), JSONISH)
def test_two_fields_replaced_parses_or_raises_scenario_error(path_a, value_a, path_b, value_b):
    doc = replaced(path_a, value_a)
    try:
        node = doc
        for key in path_b[:-1]:
            node = node[key]
        node[path_b[-1]] = value_b
    except (KeyError, IndexError, TypeError):  # the first replacement removed that place
        pass
    check_parse(doc)


@FUZZ
@given(st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=4)
                    | st.dictionaries(st.one_of(st.text(max_size=4), st.integers(), st.none()), inner,
                                      max_size=4), max_leaves=20),
       st.sampled_from(PATHS))
def test_python_documents_with_non_string_keys_raise_only_scenario_error(value, path):
    """parse() also takes documents built in Python, whose keys need not be strings."""
    check_parse(value)
    check_parse(replaced(path, value))
    check_parse({**VALID, 7: 1, None: 2})


@FUZZ
@given(st.binary(max_size=400))
def test_load_on_arbitrary_bytes_raises_only_scenario_error_naming_the_file(tmp_path_factory, blob):
    path = tmp_path_factory.getbasetemp() / "fuzz-bytes.json"
    path.write_bytes(blob)
    try:
        load(path)
    except ScenarioError as exc:
        assert str(path) in str(exc)


@FUZZ
@given(JSONISH)
def test_load_on_any_json_text_raises_only_scenario_error(tmp_path_factory, doc):
    path = tmp_path_factory.getbasetemp() / "fuzz-doc.json"
    path.write_text(json.dumps(doc))
    try:
        load(path)
    except ScenarioError as exc:
        assert str(path) in str(exc)


def test_deeply_nested_json_is_a_scenario_error_not_a_recursion_error(tmp_path):
    path = tmp_path / "deep.json"
    path.write_text("[" * 200_000 + "]" * 200_000)
    try:
        load(path)
    except ScenarioError as exc:
        assert str(path) in str(exc)
    else:
        raise AssertionError("a list is not a scenario")


def test_huge_integers_are_a_scenario_error_naming_the_field():
    doc = replaced(("nodes", 0, "x"), 10 ** 400)
    try:
        parse(doc, source="big.json")
    except ScenarioError as exc:
        assert "nodes[0].x" in str(exc)
    else:
        raise AssertionError("10**400 m is not a finite float position")


def test_load_of_a_directory_is_a_scenario_error(tmp_path):
    try:
        load(tmp_path)
    except ScenarioError as exc:
        assert str(tmp_path) in str(exc)
    else:
        raise AssertionError("a directory is not a scenario")
