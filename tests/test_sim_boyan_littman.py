"""Boyan and Littman's 6x6 irregular grid (sim/boyan_littman.py) on the field world."""

import csv

import networkx as nx
import numpy as np
import pytest

from sim import boyan_littman as bl
from sim.modes import next_hop_table
from sim.world import FixedLinks


def test_grid_is_two_halves_joined_by_two_bridges():
    g = nx.Graph(bl.irregular_grid_edges())
    assert g.number_of_nodes() == 36 and g.number_of_edges() == 56 and nx.is_connected(g)
    left = {bl.node(r, c) for r in range(6) for c in range(3)}
    bridges = sorted(tuple(sorted(e)) for e in nx.edge_boundary(g, left))
    assert bridges == [(bl.node(0, 2), bl.node(0, 3)), (bl.node(2, 2), bl.node(2, 3))]


def test_hop_count_shortest_paths_overload_the_middle_bridge():
    # Transmissions per node when every ordered pair sends one packet along the hop-count
    # shortest paths: the middle bridge's ends carry the most, so static shortest paths
    # saturate once load x share = 1 packet per time unit, below 2.
    links = FixedLinks(36, bl.irregular_grid_edges())
    table = next_hop_table(np.where(links.links, 1.0, np.inf))
    sends = np.zeros(36)
    for s in range(36):
        for d in range(36):
            x = s
            while x != d:
                sends[x] += 1
                x = table[x, d]
    share = sends / (36 * 35)
    assert set(np.flatnonzero(share == share.max())) == {bl.node(2, 2), bl.node(2, 3)}
    assert 1.9 < 1.0 / share.max() < 2.0
    assert share[bl.node(0, 2)] < 0.1   # the top bridge is nearly idle


def test_shortest_path_is_near_optimal_at_low_load():
    row = bl.run_one("shortest_path", 0.5, seed=0, warmup_packets=500, packets=1500)
    assert row["delivery_ratio"] == 1.0
    assert row["backlog_at_end"] < 20
    assert row["over_optimum"] < 0.05


@pytest.mark.slow
def test_q_routing_beats_shortest_paths_past_their_saturation():
    sp = bl.run_one("shortest_path", 2.0, seed=0, warmup_packets=20_000, packets=5_000)
    q = bl.run_one("q_routing", 2.0, seed=0, warmup_packets=20_000, packets=5_000)
    assert q["mean_delay_s"] < sp["mean_delay_s"] / 2
    low_sp = bl.run_one("shortest_path", 1.0, seed=0, warmup_packets=20_000, packets=5_000)
    low_q = bl.run_one("q_routing", 1.0, seed=0, warmup_packets=20_000, packets=5_000)
    assert low_sp["mean_delay_s"] < low_q["mean_delay_s"]


@pytest.mark.slow
def test_generator_writes_csv_and_png(tmp_path, capsys):
    rc = bl.main(["--out", str(tmp_path), "--loads", "1", "--seeds", "0,1", "--modes",
                  "shortest_path,link_state", "--warmup-packets", "100", "--packets", "200"])
    assert rc == 0
    with open(tmp_path / "boyan_littman.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["mode"], r["seed"]) for r in rows] == [("shortest_path", "0"),
                                                      ("shortest_path", "1"),
                                                      ("link_state", "0"), ("link_state", "1")]
    assert (tmp_path / "boyan_littman.png").stat().st_size > 1000
    assert "| 1 |" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [["--modes", "ospf"], ["--loads", "0"], ["--seeds", "x"]])
def test_generator_rejects_bad_arguments(tmp_path, argv):
    with pytest.raises(SystemExit):
        bl.main(["--out", str(tmp_path)] + argv)
