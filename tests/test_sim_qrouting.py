"""Boyan-Littman Q-routing run distributed in the simulated UAVs (sim/qrouting.py)."""

import math

import networkx as nx
import pytest

from sim.qrouting import QRouting, QRoutingConfig
from sim.world import FieldConfig, FieldWorld, FixedLinks


def grid(rows, cols):
    g = nx.grid_2d_graph(rows, cols)
    index = {v: i for i, v in enumerate(sorted(g))}
    return FixedLinks(len(index), [(index[a], index[b]) for a, b in g.edges]), \
        nx.relabel_nodes(g, index)


def test_update_rule_worked_by_hand():
    # One link, Q starts at 0, eta 0.5. Each packet 0 -> 1: q = 0, s = 1, t = 0 (1 is the
    # destination), so Q_0(1, 1) goes 0 -> 0.5 -> 0.75 -> 0.875.
    world = FieldWorld(FixedLinks(2, [(0, 1)]), QRouting())
    for k, expected in enumerate((0.5, 0.75, 0.875)):
        world.send(0, 1, at_s=10.0 * k)
        world.run_until(10.0 * k + 5.0)
        assert world.mode.q_s[0, 1, 1] == expected
    assert world.mode.control_messages == 3


def test_update_adds_the_queue_time_and_the_neighbours_estimate():
    # Two packets at once from 0 to 2 on a line: the second waits q = 1 at 0. At 1 the
    # estimate Q_1(2, 2) is 0 before it has learned; so Q_0(2, 1) takes 0.5 * (0 + 1 + 0) and
    # then 0.5 * 0.5 + 0.5 * (1 + 1 + t) with t = min_z Q_1(2, z) when the second arrives.
    world = FieldWorld(FixedLinks(3, [(0, 1), (1, 2)]), QRouting(QRoutingConfig(
        initial="zero_load")))
    # zero-load start: Q_0(2, 1) = 1 + 1 = 2, Q_1(2, 2) = 1, Q_1(2, 0) = 1 + 2 = 3
    assert world.mode.q_s[0, 2, 1] == 2.0 and world.mode.q_s[1, 2, 0] == 3.0
    world.send(0, 2, at_s=0.0)
    world.send(0, 2, at_s=0.0)
    world.run_until(1.0)   # first arrives at 1: q 0, s 1, t = Q_1(2, 2) = 1 -> 2 + .5 (2 - 2)
    assert world.mode.q_s[0, 2, 1] == 2.0
    world.run_until(2.0)   # second: q 1, s 1, t 1 -> 2 + 0.5 (3 - 2) = 2.5
    assert world.mode.q_s[0, 2, 1] == 2.5


def test_a_lost_packet_brings_no_reply():
    world = FieldWorld(FixedLinks(2, [(0, 1)], loss_probability=1.0), QRouting())
    world.send(0, 1, at_s=0.0)
    world.run_until(5.0)
    assert world.counters["dropped_lost"] == 1
    assert world.mode.q_s[0, 1, 1] == 0.0
    assert world.mode.control_messages == 0


def test_converges_to_the_shortest_delay_paths_on_a_small_grid_at_low_load():
    links, g = grid(3, 3)
    world = FieldWorld(links, QRouting(), FieldConfig(ttl_hops=64), seed=1)
    world.poisson_traffic(0.1, until_s=30_000.0)
    world.run_until(30_000.0)
    mode = world.mode
    hops = dict(nx.all_pairs_shortest_path_length(g))
    for s in range(9):
        for d in range(9):
            if s != d:
                path = mode.greedy_path(s, d)
                assert path is not None and len(path) - 1 == hops[s][d], (s, d, path)
                # at low load the estimate is the unit-time hop count (queues nearly empty)
                assert mode.estimate_s(s, d) == pytest.approx(hops[s][d], rel=0.1)
    late = world.summary(since_s=20_000.0)
    assert late["delivery_ratio"] == 1.0
    assert late["over_optimum"] < 0.05
    assert mode.control_messages == world.counters["data_hops"]


def test_zero_load_start_is_the_static_shortest_path():
    links, g = grid(3, 4)
    world = FieldWorld(links, QRouting(QRoutingConfig(initial="zero_load")))
    hops = dict(nx.all_pairs_shortest_path_length(g))
    for s in range(12):
        for d in range(12):
            if s != d:
                assert len(world.mode.greedy_path(s, d)) - 1 == hops[s][d]
                assert world.mode.estimate_s(s, d) == hops[s][d]


def test_learns_to_leave_a_congested_relay():
    # A 4-ring 0-1-2-3-0 plus heavy 1 -> 2 cross traffic: the 0 -> 2 flow learns to go via 3.
    links = FixedLinks(4, [(0, 1), (1, 2), (2, 3), (3, 0)])
    world = FieldWorld(links, QRouting(QRoutingConfig(initial="zero_load")), seed=2)
    world.poisson_traffic(0.85, until_s=4000.0, pairs=[(1, 2)])
    world.poisson_traffic(0.05, until_s=4000.0, pairs=[(0, 2)])
    world.run_until(4000.0)
    assert world.mode.greedy_path(0, 2) == [0, 3, 2]


@pytest.mark.parametrize("kwargs", [dict(learning_rate=0.0), dict(learning_rate=1.5),
                                    dict(initial_q_s=-1.0), dict(initial="random")])
def test_bad_config_is_a_clear_error(kwargs):
    with pytest.raises(ValueError):
        QRoutingConfig(**kwargs)


def test_isolated_uav_has_no_next_hop():
    world = FieldWorld(FixedLinks(3, [(0, 1)]), QRouting())
    assert world.mode.next_hop(2, 0, 0.0) is None
    assert not math.isnan(world.mode.estimate_s(2, 0))
