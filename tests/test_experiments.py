"""Smoke tests of ``mavroute experiment NAME --quick``: the CSV columns and rows, the PNGs, and
the framework pieces the experiments rely on."""

import csv
from pathlib import Path

import numpy as np
import pytest

from mavroute import importance
from mavroute.experiments import EXPERIMENTS, load
from mavroute.experiments import robustness
from mavroute.experiments.common import RunConfig, random_flows, summarise


def read_csv(path: Path) -> tuple[list[str], list[dict]]:
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames), list(reader)


def assert_png(path: Path) -> None:
    assert path.exists(), path
    assert path.stat().st_size > 1000, f"{path} is suspiciously small"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def run_quick(name: str, out: Path, seeds: int = 2, presets=("paper", "default")) -> list[Path]:
    return load(name).run(RunConfig(name, out, seeds, presets, quick=True))


# --- framework ---------------------------------------------------------------------------

def test_random_flows_only_pair_connected_nodes():
    links = np.zeros((5, 5), dtype=bool)
    links[0, 1] = links[1, 0] = True            # component {0, 1}
    links[2, 3] = links[3, 2] = True            # component {2, 3}; node 4 alone
    flows = random_flows(links, 50, np.random.default_rng(0))
    assert len(flows) == 50
    assert set(flows) <= {(0, 1), (1, 0), (2, 3), (3, 2)}


def test_summarise_ignores_nan_and_counts_the_rest():
    rows = [{"g": "a", "v": 1.0}, {"g": "a", "v": 3.0}, {"g": "a", "v": float("nan")},
            {"g": "b", "v": 5.0}]
    a, b = summarise(rows, ["g"], ["v"])
    assert (a["g"], a["v_mean"], a["v_std"], a["v_n"]) == ("a", 2.0, 1.0, 2)
    assert (b["v_mean"], b["v_n"]) == (5.0, 1)


def test_unknown_experiment_name_is_a_key_error_naming_the_choices():
    with pytest.raises(KeyError, match="robustness"):
        load("fig-9")


# --- robustness --------------------------------------------------------------------------

def test_attack_metrics_on_a_path_graph_cut_in_the_middle():
    # 0 - 1 - 2 - 3 - 4; destroying 2 leaves {0, 1} and {3, 4}.
    links = np.zeros((5, 5), dtype=bool)
    for i in range(4):
        links[i, i + 1] = links[i + 1, i] = True
    flows = [(0, 1), (0, 4), (2, 3), (3, 4)]
    m = robustness.attack_metrics(links, [2], flows)
    assert m["lcc_fraction"] == pytest.approx(2 / 5)
    assert m["flows_routable_fraction"] == pytest.approx(2 / 4)      # 0-1 and 3-4
    assert m["alive_flows_routable_fraction"] == pytest.approx(2 / 3)  # 2-3 lost its endpoint


def test_robustness_quick_writes_every_ranking_mode_and_fraction(tmp_path):
    written = run_quick("robustness", tmp_path, seeds=2)
    columns, rows = read_csv(tmp_path / "robustness.csv")
    assert columns == robustness.COLUMNS
    per_seed = len(importance.METHODS) * len(robustness.MODES) * len(robustness.ATTACKED_FRACTIONS)
    assert len(rows) == 2 * per_seed * len(robustness.NODES_QUICK)
    assert {r["method"] for r in rows} == set(importance.METHODS)
    assert {r["mode"] for r in rows} == {"static", "sequential"}
    for r in rows:
        assert 0.0 <= float(r["lcc_fraction"]) <= 1.0
        if float(r["attacked_fraction"]) == 0.0:
            assert float(r["flows_routable_fraction"]) == 1.0   # flows are connected pairs
    _, summary = read_csv(tmp_path / "robustness_summary.csv")
    assert len(summary) == per_seed * len(robustness.NODES_QUICK)
    pngs = [p for p in written if p.suffix == ".png"]
    assert len(pngs) == len(robustness.NODES_QUICK)
    for png in pngs:
        assert_png(png)


def test_every_registered_experiment_module_has_the_contract():
    for name in EXPERIMENTS:
        module = load(name)
        assert module.NAME == name
        assert module.DESCRIPTION and callable(module.run)
