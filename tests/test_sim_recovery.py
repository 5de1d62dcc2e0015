"""Timing recovery from the attack notice to the recovered next hops (sim/recovery_clock.py)."""

from mavroute.ids import SERVICE_COMPID as COMPID, SERVICE_SYSID as SYSID
from mavroute.link.events import FLAG_RECOVERED, FLAG_UNREACHABLE, RouteNextHop
from sim.recovery_clock import RecoveryClock
from sim.routes import RouteTable


def push(tables, at, destination, next_hop, version, received_s, flags=0):
    tables[at].accept(RouteNextHop(SYSID, COMPID, 0, version, 0, at, 0, destination, next_hop, 1,
                                   flags), received_s)


def before_attack():
    """Flow 1 -> 4 over 2; flow 5 -> 6 direct. Both pushed at t = 1 s, version 1."""
    t = {i: RouteTable(i) for i in range(1, 7)}
    push(t, 1, 4, 2, 1, 1.0)
    push(t, 2, 4, 4, 1, 1.0)
    push(t, 5, 6, 6, 1, 1.0)
    return t


def test_only_flows_whose_chain_crosses_an_attacked_uav_are_hit():
    clock = RecoveryClock(10.0, {2}, [(1, 4), (5, 6)], before_attack())
    assert clock.hit_flows == [(1, 4)]
    assert clock.flows[(1, 4)].original_path == [1, 2, 4]
    assert not clock.complete


def test_recovery_time_is_the_arrival_of_the_last_recovered_entry():
    t = before_attack()
    clock = RecoveryClock(10.0, {2}, [(1, 4), (5, 6)], t)
    push(t, 3, 4, 4, 2, 10.004)          # the tail arrives first
    assert clock.update(t) == []          # the source still points at 2
    push(t, 1, 4, 3, 2, 10.007, FLAG_RECOVERED)
    assert clock.update(t) == [(1, 4)]
    assert clock.complete
    assert clock.flows[(1, 4)].recovered_path == [1, 3, 4]
    assert abs(clock.latencies_s()[(1, 4)] - 0.007) < 1e-12


def test_an_old_entry_of_the_original_path_does_not_count_as_recovered():
    # Flow 1 -> 5 over 2 and 3; 3 is attacked. The new path 1-2-4-5 keeps UAV 2 of the
    # original path, so 2 must hear its recovered entry even though 2 -> 4 ... is new.
    t = {i: RouteTable(i) for i in range(1, 6)}
    push(t, 1, 5, 2, 1, 1.0)
    push(t, 2, 5, 3, 1, 1.0)
    push(t, 3, 5, 5, 1, 1.0)
    clock = RecoveryClock(10.0, {3}, [(1, 5)], t)
    push(t, 4, 5, 5, 2, 10.001, FLAG_RECOVERED)
    push(t, 1, 5, 2, 2, 10.002, FLAG_RECOVERED)
    assert clock.update(t) == []          # 2 still points at 3
    push(t, 2, 5, 4, 2, 10.006, FLAG_RECOVERED)
    assert clock.update(t) == [(1, 5)]
    assert clock.flows[(1, 5)].recovered_path == [1, 2, 4, 5]
    assert abs(clock.latencies_s()[(1, 5)] - 0.006) < 1e-12


def test_a_junction_with_another_flows_older_route_counts_as_recovered():
    # UAV 3 already routes another flow to 4 (pushed before the attack); the recovered
    # route of 1 -> 4 splices onto it and 3 is not re-sent anything.
    t = before_attack()
    push(t, 3, 4, 4, 1, 2.0)
    clock = RecoveryClock(10.0, {2}, [(1, 4)], t)
    push(t, 1, 4, 3, 2, 10.003, FLAG_RECOVERED)
    assert clock.update(t) == [(1, 4)]
    assert abs(clock.latencies_s()[(1, 4)] - 0.003) < 1e-12


def test_a_chain_still_crossing_the_attacked_uav_is_not_recovered():
    t = before_attack()
    clock = RecoveryClock(10.0, {2}, [(1, 4)], t)
    push(t, 1, 4, 2, 2, 10.001, FLAG_RECOVERED)
    push(t, 2, 4, 4, 2, 10.001, FLAG_RECOVERED)
    assert clock.update(t) == [] and not clock.complete


def test_unreachable_after_the_attack_completes_the_clock_without_a_path():
    t = before_attack()
    clock = RecoveryClock(10.0, {2}, [(1, 4)], t)
    push(t, 1, 4, 0, 2, 10.002, FLAG_RECOVERED | FLAG_UNREACHABLE)
    assert clock.update(t) == []
    assert clock.complete and clock.flows[(1, 4)].unreachable_s == 10.002
    assert clock.latencies_s() == {(1, 4): None}
