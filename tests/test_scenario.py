"""Scenario files: the contract of shared/DESIGN.md, and errors that name file and field."""

import json

import numpy as np
import pytest

from mavroute.scenario import ScenarioError, generate, load, save
from mavroute.topology import NetworkParams

GOOD = {"params": {"o_max_m": 400}, "nodes": [
    {"id": 1, "x": 0, "y": 0, "z": 130, "queue": 1},
    {"id": 2, "x": 300, "y": 0, "z": 135.5, "queue": 3}], "attacked": [2]}


def write(tmp_path, doc, name="s.json"):
    path = tmp_path / name
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


def test_missing_params_take_the_paper_defaults(tmp_path):
    s = load(write(tmp_path, GOOD))
    assert s.params == NetworkParams(o_max_m=400)
    assert s.params.o_min_m == 30 and s.params.packet_bytes == 512
    assert s.attacked == (2,)
    assert not s.topology().links.any()


def test_generated_scenario_round_trips_and_follows_the_paper_setup(tmp_path):
    s = generate(30, seed=7)
    save(s, tmp_path / "g.json")
    assert load(tmp_path / "g.json") == s
    pos = np.array([[n.x, n.y, n.z] for n in s.nodes])
    assert (pos[:, :2] >= 0).all() and (pos[:, :2] <= 1000).all()
    assert (pos[:, 2] >= 130).all() and (pos[:, 2] <= 140).all()
    assert {n.queue for n in s.nodes} <= {1, 2, 3, 4, 5}
    assert generate(30, seed=7) == s and generate(30, seed=8) != s


def test_explicit_links_are_loaded(tmp_path):
    doc = dict(GOOD, links=[[1, 2]], attacked=[])
    topo = load(write(tmp_path, doc)).topology()
    assert topo.links[0, 1]


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d["nodes"].append(dict(d["nodes"][0])), "nodes[2].id"),
    (lambda d: d["nodes"][0].update(x=float("nan")), "nodes[0].x"),
    (lambda d: d["nodes"][1].pop("queue"), "nodes[1].queue"),
    (lambda d: d["nodes"][0].update(id=255), "nodes[0].id"),
    (lambda d: d["nodes"][0].update(id=0), "nodes[0].id"),
    (lambda d: d.update(links=[[1, 9]]), "links[0]"),
    (lambda d: d.update(attacked=[9]), "attacked[0]"),
    (lambda d: d.pop("nodes"), "nodes"),
    (lambda d: d["params"].update(bandwidth_hz=-1), "params.bandwidth_hz"),
    (lambda d: d["params"].update(colour=1), "params.colour"),
    (lambda d: d["nodes"][0].update(queue=-2), "nodes[0].queue"),
    (lambda d: d["nodes"][0].update(y="north"), "nodes[0].y"),
    (lambda d: d["params"].update(link_hysteresis_m=-1), "params.link_hysteresis_m"),
    (lambda d: d["params"].update(link_hysteresis_m=300), "link_hysteresis_m"),
])
def test_malformed_file_error_names_the_file_and_field(tmp_path, mutate, field):
    doc = json.loads(json.dumps(GOOD))
    mutate(doc)
    path = write(tmp_path, doc, "bad.json")
    with pytest.raises(ScenarioError) as err:
        load(path)
    assert "bad.json" in str(err.value) and field in str(err.value)


def test_non_json_and_missing_files_are_clear_errors(tmp_path):
    with pytest.raises(ScenarioError, match="not JSON"):
        load(write(tmp_path, "{nodes: oops", "x.json"))
    with pytest.raises(ScenarioError, match="cannot read"):
        load(tmp_path / "absent.json")


def test_generate_refuses_more_nodes_than_sysids():
    with pytest.raises(ValueError, match="1..254"):
        generate(255, seed=0)
