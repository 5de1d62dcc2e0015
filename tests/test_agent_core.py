"""The agent's sans-IO parts (mavroute/agent/core.py, probe.py, plan.py): which pushes become
kernel route changes, the rate bound on hop reports, the service falling silent, probes.
The kernel side is tests/test_agent_kernel.py (root)."""

import pytest

from mavroute.agent.core import AgentConfig, AgentCore, Install, Remove
from mavroute.agent.plan import AddressPlan
from mavroute.agent.probe import Prober, echo_reply
from mavroute.link.codec import Codec
from mavroute.link.events import (
    FLAG_UNREACHABLE,
    HopReport,
    PositionReport,
    QueueReport,
    RouteUpdate,
)

ME = 3
POSITION = (473977419, 85455938, 618000)


def agent(**kw) -> AgentCore:
    return AgentCore(AgentConfig(sysid=ME, position=POSITION, **kw))


def push(dest, hop, version, target=ME, flags=0, sysid=245):
    return Codec(sysid, 191).encode(RouteUpdate(target, 0, dest, hop, 2, 900, version, flags))


def events(datagrams, peer="agent"):
    codec = Codec(245, 191)
    return [e for d in datagrams for e in codec.receive(d, peer)]


def test_newest_version_wins_per_destination_and_next_hop_zero_removes():
    a = agent()
    assert a.receive_service(push(9, 4, 7), 1.0) == [Install(9, 4)]
    assert a.receive_service(push(8, 5, 1), 1.0) == [Install(8, 5)]   # versions per destination
    assert a.receive_service(push(9, 5, 6), 1.1) == []                 # older: dropped
    assert a.counts["older_version"] == 1
    assert a.receive_service(push(9, 4, 8), 1.2) == []                 # same hop: no change
    assert a.receive_service(push(9, 5, 9), 1.3) == [Install(9, 5)]
    assert a.receive_service(push(9, 0, 10), 1.4) == [Remove(9)]
    assert a.receive_service(push(9, 0, 11), 1.5) == []                # nothing left to remove
    assert a.receive_service(push(9, 4, 10), 1.5) == []                # older than the removal
    assert a.receive_service(push(8, 5, 2, flags=FLAG_UNREACHABLE), 1.6) == [Remove(8)]
    assert a.routes == {}


def test_pushes_for_others_from_others_or_impossible_change_nothing():
    a = agent()
    assert a.receive_service(push(9, 5, 1, target=4), 1.0) == []
    assert a.receive_service(push(9, 4, 1, sysid=7), 1.0) == []
    assert a.receive_service(push(ME, 4, 1), 1.0) == []      # a route to ourselves
    assert a.receive_service(push(9, ME, 1), 1.0) == []      # through ourselves: the codec
    assert a.receive_service(b"\xfd garbage", 1.0) == []
    assert (a.counts["not_for_us"], a.counts["foreign_sender"],
            a.counts["impossible_route"]) == (1, 1, 1)
    assert a.codec.drops["impossible_value"] == 1            # (3fe00cc) drops it first
    assert a.receive_service(push(9, 4, 1), 1.0) == [Install(9, 4)]


def split_push(dest, hops, weights, version):
    return Codec(245, 191).encode(RouteUpdate(ME, 0, dest, hops[0], 2, 900, version,
                                              alternates=tuple(hops[1:]),
                                              weights=tuple(weights)))


def test_a_split_over_next_hops_becomes_one_weighted_install_and_its_hops_are_probed():
    a = agent()
    assert a.receive_service(split_push(9, (4, 7), (200, 55), 1), 1.0) == [
        Install(9, 4, ((4, 200), (7, 55)))]
    assert a.next_hops() == {4, 7}
    assert a.receive_service(split_push(9, (4, 7), (200, 55), 2), 1.1) == []   # the same
    assert a.receive_service(split_push(9, (4, 7), (100, 155), 3), 1.2) == [
        Install(9, 4, ((4, 100), (7, 155)))]                                   # new weights
    assert a.receive_service(split_push(9, (4, 7), (0, 255), 4), 1.3) == [
        Install(9, 7)]                                           # all on one: a plain route
    assert a.receive_service(split_push(9, (7, 4), (), 5), 1.4) == []   # no weights: all on 7
    assert a.receive_service(push(9, 4, 6), 1.5) == [Install(9, 4)]
    assert a.next_hops() == {4}
    assert Install(9, 4, ((4, 200), (7, 55))).hops == {4: 200, 7: 55}
    assert Install(9, 4).hops == {4: 255}
    # the hop report for 7 names the destination its split serves
    a.receive_service(split_push(8, (5, 7), (128, 127), 7), 1.6)
    report = a.hop_report(7, 0.002, False, 2.0, time_usec=1)
    assert report is not None and Codec(245, 191).receive(report, "a")[0].destination == 8


def test_a_refused_route_is_installed_again_on_the_next_push():
    a = agent()
    assert a.receive_service(push(9, 4, 1), 1.0) == [Install(9, 4)]
    a.forget(9)                                              # the kernel said no
    assert a.receive_service(push(9, 4, 2), 2.0) == [Install(9, 4)]


def test_the_service_falling_silent_keeps_the_routes_logs_once_and_a_restart_is_heard():
    a = agent(service_timeout_s=2.0)
    a.tick(0.0)
    a.receive_service(push(9, 4, 500), 0.5)
    notes = [n for t in range(1, 20) for n in a.tick(t * 0.5).notes]
    assert len(notes) == 1 and "keeping 1 routes" in notes[0]
    assert a.service_silent and a.routes[9].next_hop == 4 and a.counts["service_silences"] == 1
    # a restarted service counts its versions again: its first push is not "older"
    assert a.receive_service(push(9, 5, 1), 11.0) == [Install(9, 5)]
    assert a.tick(11.0).notes == ["the service speaks again; holding 1 routes"]


def test_telemetry_is_paced_and_the_autopilot_wins_while_it_speaks():
    a = agent(telemetry_hz=2.0, heartbeat_hz=1.0, autopilot_timeout_s=1.0)
    sent = [e for t in range(0, 40) for e in events(a.tick(t * 0.05, queue_packets=3).datagrams)]
    kinds = [type(e).__name__ for e in sent]
    assert kinds.count("Heartbeat") == 2 and kinds.count("PositionReport") == 4
    queues = [e for e in sent if isinstance(e, QueueReport)]
    assert len(queues) == 4 and queues[0].queued_packets == 3 and queues[0].sysid == ME
    autopilot = Codec(ME, 1)
    fix = autopilot.encode(PositionReport(ME, 1, 10, 473977000, 85455000, 500000))
    relayed = events(a.receive_autopilot(fix, "ap", 2.0))
    assert [(e.compid, e.lat_e7) for e in relayed] == [(191, 473977000)]
    own = [e for t in (2.0, 2.5) for e in events(a.tick(t).datagrams)]
    assert not any(isinstance(e, PositionReport) for e in own)   # the autopilot's, not ours
    assert any(isinstance(e, PositionReport) for e in events(a.tick(3.5).datagrams))
    other = Codec(7, 1).encode(PositionReport(7, 1, 10, 473977000, 85455000, 500000))
    assert a.receive_autopilot(other, "ap", 3.6) == []
    no_fix = autopilot.encode(PositionReport(ME, 1, 10, 0, 0, 0))
    assert a.receive_autopilot(no_fix, "ap", 3.7) == []
    assert (a.counts["autopilot_foreign_sysid"], a.counts["autopilot_no_fix"]) == (1, 1)


def test_hop_reports_are_rate_bounded_and_name_a_destination_the_hop_serves():
    a = agent(report_hz=4.0)
    assert a.hop_report(4, 0.01, False, 0.0, 1) is None        # no route uses hop 4 yet
    a.receive_service(push(9, 4, 1), 0.0)
    a.receive_service(push(7, 4, 1), 0.0)
    reports = [a.hop_report(4, 0.0125, i % 2 == 1, i * 0.01, i) for i in range(100)]
    got = [e for r in reports if r is not None for e in events([r])]
    assert 4 + 3 <= len(got) <= 4 + 4            # one second's burst, then 4/s for 0.99 s
    assert a.counts["hop_unreported"] == 100 - len(got)
    first = got[0]
    assert isinstance(first, HopReport)
    assert (first.destination, first.next_hop, first.delay_us, first.lost) == (7, 4, 12500, 0)
    assert got[1].lost == 1 and got[1].delay_us == 0


def test_config_refuses_a_sysid_that_is_no_uav():
    for sysid in (0, 245, 255):
        with pytest.raises(ValueError, match="cannot be a UAV"):
            AgentConfig(sysid=sysid)
    with pytest.raises(ValueError, match="report_hz"):
        AgentConfig(sysid=1, report_hz=0)


def test_probes_time_out_as_lost_and_replies_of_others_are_ignored():
    p = Prober(sysid=1, period_s=0.5, timeout_s=1.0)
    [(hop, request)] = p.due([2], now=0.0)
    assert p.due([2], now=0.2) == []
    assert p.expire(0.9) == []
    assert [(s.next_hop, s.lost) for s in p.expire(1.0)] == [(2, True)]
    assert p.receive(echo_reply(request), 1.1) is None           # too late: already lost
    [(_, again)] = p.due([2, 3], now=1.2)[:1]
    other = Prober(sysid=9)
    [(_, theirs)] = other.due([2], now=0.0)
    assert p.receive(echo_reply(theirs), 1.3) is None and p.bad_replies == 1
    assert echo_reply(echo_reply(again)) is None                 # a reply is not a request
    assert echo_reply(b"short") is None
    assert p.receive(echo_reply(again), 1.3).delay_s == pytest.approx(0.05)


def test_address_plan_round_trip_and_bad_plans():
    plan = AddressPlan.parse("10.99.0.0/16")
    assert plan.address(254) == "10.99.0.254" and plan.sysid_of("10.99.0.254") == 254
    assert plan.sysid_of("10.99.1.0") is None and plan.sysid_of("not an address") is None
    for bad in ("10.77.0.1/24", "10.77.0.0/25", "fe80::/64", "nonsense"):
        with pytest.raises(ValueError, match="address plan"):
            AddressPlan.parse(bad)
    with pytest.raises(ValueError, match="not a UAV sysid"):
        plan.address(255)


def test_a_dump_the_kernel_interrupted_is_asked_again_then_refused_clearly():
    pytest.importorskip("pyroute2")
    from pyroute2.netlink.exceptions import NetlinkDumpInterrupted

    from mavroute.agent.kernel import DUMP_TRIES, KernelError, dump

    calls = []

    def flaky(kind, fails):
        calls.append(kind)
        if len(calls) <= fails:
            raise NetlinkDumpInterrupted(-1, "dump interrupted")
        return iter([1, 2])

    assert dump(flaky, "dump", fails=2) == [1, 2] and len(calls) == 3
    calls.clear()
    with pytest.raises(KernelError, match="interrupted"):
        dump(flaky, "dump", fails=DUMP_TRIES)
