"""Picking flows that the top-K NIRM attack actually cuts (sim/flows.py)."""

import pytest

from mavroute.importance import attack_targets
from mavroute.optimum import optimal_route
from mavroute.scenario import generate
from sim.flows import hit_flows, pick_flows


def survives(truth, flow):
    return optimal_route(truth.delay_s, truth.index(flow[0]), truth.index(flow[1])).reachable


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_first_flow_is_cut_by_the_attack_and_every_flow_survives_it(seed):
    truth = generate(20, seed).topology()
    flows = pick_flows(truth, 3, 3, seed)
    assert flows
    targets = attack_targets(truth, 3, protected={n for f in flows for n in f})
    assert flows[0] in hit_flows(truth, flows, targets)
    after = truth.with_attacked(targets)
    assert all(survives(after, f) for f in flows)
    assert len({d for _, d in flows}) == len(flows)          # one destination each
    for s, d in flows:                                       # each needs a relay
        route = optimal_route(truth.delay_s, truth.index(s), truth.index(d))
        assert route.hops >= 2


def test_picking_is_seeded():
    truth = generate(20, 5).topology()
    assert pick_flows(truth, 3, 3, seed=5) == pick_flows(truth, 3, 3, seed=5)


def test_when_no_pair_is_cut_relayed_flows_that_the_attack_misses_are_returned():
    # In this swarm the top-3 NIRM UAVs have long queues and relay no least-delay path.
    truth = generate(50, 0).topology()
    flows = pick_flows(truth, 3, 3, 0)
    assert len(flows) == 3
    targets = attack_targets(truth, 3, protected={n for f in flows for n in f})
    assert hit_flows(truth, flows, targets) == []


def test_without_an_attack_any_relayed_flows_do():
    truth = generate(20, 0).topology()
    flows = pick_flows(truth, 2, 0, 0)
    assert len(flows) == 2
    assert all(optimal_route(truth.delay_s, truth.index(s), truth.index(d)).hops >= 2
               for s, d in flows)
