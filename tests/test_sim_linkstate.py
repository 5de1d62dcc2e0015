"""The OLSR-like link-state baseline (sim/linkstate.py): hellos, hold time, floods, and the
recovery time an attack costs it wherever it falls in the hello period."""

import numpy as np
import pytest

from sim.control import ControlConfig
from sim.linkstate import LinkState
from sim.world import FieldConfig, FieldWorld, FixedLinks


def ring4():
    return FixedLinks(4, [(0, 1), (1, 2), (2, 3), (3, 0)])


def exact(interval_s, **kw):
    """Hellos on a fixed clock from t = 0, no jitter (the tests' control)."""
    return LinkState(hello_interval_s=interval_s, first_hello_s=kw.pop("first_hello_s", 0.0),
                     max_jitter_s=0.0, **kw)


def test_no_route_before_the_first_hello():
    world = FieldWorld(ring4(), exact(10.0, first_hello_s=5.0))
    world.send(0, 2, at_s=1.0)
    world.send(0, 2, at_s=6.0)
    world.run_until(20.0)
    assert world.counters["dropped_no_route"] == 1
    assert world.counters["delivered"] == 1


def test_a_dead_relay_is_held_until_its_hold_time_runs_out():
    world = FieldWorld(ring4(), exact(10.0, hold_s=15.0), FieldConfig(keep_hops=True))
    world.run_until(0.0)
    relay = world.mode.next_hop(0, 2, 0.0)
    assert relay in (1, 3)
    other = 4 - relay
    world.call_at(1.0, lambda now: world.destroy(relay))
    world.send(0, 2, at_s=2.0)    # still held (heard at 0, held 15 s): the packet is lost
    world.send(0, 2, at_s=12.0)   # the hello at 10 does not come from a dead UAV: still held
    world.send(0, 2, at_s=16.0)   # dropped at 15: round the other side
    world.run_until(30.0)
    assert world.counters["dropped_not_a_neighbour"] == 2
    (d,) = world.deliveries
    assert d.created_s == 16.0
    assert [h.uav for h in world.hops] == [0, other]


def test_delay_metric_steers_around_an_advertised_queue():
    # 0 -> 2 has two 2-hop routes, via 1 and via 3. Hop count ties (the tie goes to 3); with
    # five packets queued at 3 when the advertisements at t = 0.5 go out, delay goes via 1.
    def relay(metric):
        world = FieldWorld(ring4(), exact(0.5, metric=metric))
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
    world = FieldWorld(ring4(), exact(10.0))
    world.run_until(0.0)
    assert world.mode.control_messages == 20
    world.destroy(2)
    world.run_until(10.0)
    assert world.mode.control_messages == 20 + 12


def test_a_lossy_late_channel_delays_and_loses_hellos():
    cfg = FieldConfig(control=ControlConfig(latency_s=0.1, loss=0.5))
    world = FieldWorld(ring4(), exact(1.0), cfg, seed=3)
    world.run_until(0.05)
    assert all(world.mode.hellos.neighbours(i) == () for i in range(4))   # not yet arrived
    world.run_until(20.0)
    assert world.control.lost["hello"] > 0 and world.control.lost["lsa"] > 0
    assert world.mode.next_hop(0, 2, 20.0) in (1, 3)


def switch_time_s(attack_s, interval_s=2.0, seed=0, **kw):
    """Seconds from destroying 0's relay towards 2 until 0 routes round the other side."""
    world = FieldWorld(ring4(), LinkState(hello_interval_s=interval_s, **kw), seed=seed)
    world.run_until(attack_s)
    relay = world.mode.next_hop(0, 2, attack_s)
    world.destroy(relay)
    t = attack_s
    while world.mode.next_hop(0, 2, t) == relay:
        t += 0.01
        world.run_until(t)
    return t - attack_s


def test_recovery_does_not_depend_on_where_the_attack_falls_in_the_hello_period():
    # fixed clock, no jitter: recovery = hold - phase since the last hello, so over phases
    # spread across one interval it spreads across one interval (hold 6 s, interval 2 s)
    interval = 2.0
    phases = np.linspace(0.05, 1.95, 12)
    times = np.array([switch_time_s(10.0 + p, interval, first_hello_s=0.0, max_jitter_s=0.0)
                      for p in phases])
    assert times == pytest.approx(3 * interval - phases, abs=0.02)
    assert np.ptp(times) > 0.85 * interval
    # RFC 5148 jitter and random phases (the default): every seed's recovery lies in
    # [hold - interval, hold], spread across that interval, not pinned to one value
    jittered = np.array([switch_time_s(10.0, interval, seed=s) for s in range(12)])
    assert jittered.min() >= 3 * interval - interval - 0.02
    assert jittered.max() <= 3 * interval + 0.02
    assert np.ptp(jittered) > 0.5 * interval


@pytest.mark.parametrize("kwargs", [dict(hello_interval_s=0.0), dict(metric="etx")])
def test_bad_parameters_are_a_clear_error(kwargs):
    with pytest.raises(ValueError):
        LinkState(**kwargs)
