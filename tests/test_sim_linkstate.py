"""The OLSR-like link-state baseline (sim/linkstate.py): right after a hello, stale before."""

import pytest

from sim.linkstate import LinkState
from sim.world import FieldConfig, FieldWorld, FixedLinks


def ring4():
    return FixedLinks(4, [(0, 1), (1, 2), (2, 3), (3, 0)])


def test_no_route_before_the_first_hello():
    world = FieldWorld(ring4(), LinkState(hello_interval_s=10.0, first_hello_s=5.0))
    world.send(0, 2, at_s=1.0)
    world.send(0, 2, at_s=6.0)
    world.run_until(20.0)
    assert world.counters["dropped_no_route"] == 1
    assert world.counters["delivered"] == 1


def test_routes_correctly_after_its_hello_and_is_stale_before():
    world = FieldWorld(ring4(), LinkState(hello_interval_s=10.0), FieldConfig(keep_hops=True))
    world.run_until(0.0)
    relay = world.mode.next_hop(0, 2, 0.0)
    assert relay in (1, 3)
    other = 4 - relay
    world.call_at(1.0, lambda now: world.destroy(relay))
    world.send(0, 2, at_s=2.0)    # the picture still has the dead relay: the packet is lost
    world.send(0, 2, at_s=12.0)   # after the hello at t = 10 it goes round the other side
    world.run_until(30.0)
    assert world.counters["dropped_not_a_neighbour"] == 1
    (d,) = world.deliveries
    assert d.created_s == 12.0
    assert [h.uav for h in world.hops] == [0, other]


def test_delay_metric_steers_around_an_advertised_queue():
    # 0 -> 2 has two 2-hop routes, via 1 and via 3. Hop count ties (the tie goes to 3); with
    # five packets queued at 3 when the hello at t = 0.5 is taken, the delay metric goes via 1.
    def relay(metric):
        world = FieldWorld(ring4(), LinkState(hello_interval_s=0.5, metric=metric))
        for _ in range(5):
            world.send(3, 2, at_s=0.1)
        world.run_until(0.5)
        assert world.queue_packets(3) == 5
        return world.mode.next_hop(0, 2, 0.5)

    assert relay("hops") == 3
    assert relay("delay") == 1


def test_control_messages_per_hello():
    # 4 UAVs in one component: 4 hellos + 4 advertisements each relayed by 4 UAVs = 20;
    # after one UAV dies: 3 hellos + 3 x 3 = 12.
    world = FieldWorld(ring4(), LinkState(hello_interval_s=10.0))
    world.run_until(0.0)
    assert world.mode.control_messages == 20
    world.destroy(2)
    world.run_until(10.0)
    assert world.mode.control_messages == 20 + 12


@pytest.mark.parametrize("kwargs", [dict(hello_interval_s=0.0), dict(metric="etx")])
def test_bad_parameters_are_a_clear_error(kwargs):
    with pytest.raises(ValueError):
        LinkState(**kwargs)
