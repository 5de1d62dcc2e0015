"""The service is a MAVLink component: HEARTBEAT at 1 Hz to every address heard lately."""

import asyncio
import time

import pytest

from fakes import GCS, Harness, run, until
from mavroute.control.engine import (
    HEARD_MAX,
    MAV_AUTOPILOT_INVALID,
    MAV_TYPE_ONBOARD_CONTROLLER,
    Engine,
    ServiceConfig,
)
from mavroute.link.codec import Codec
from mavroute.link.events import Heartbeat, PositionReport

FIX = (473977420, 85455940, 500_000)


def heard_from(engine, sysid, address, now):
    codec = Codec(sysid, 1)
    return engine.receive(codec.encode(PositionReport(sysid, 1, 0, *FIX)), address, now)


def test_engine_sends_one_heartbeat_per_address_each_period():
    engine = Engine(ServiceConfig(sysid=245, compid=191))
    assert engine.tick(0.0).messages == []  # nobody heard yet: nobody to tell
    out = heard_from(engine, 1, ("127.0.0.1", 1001), 0.1)
    assert out.next_deadline_s is not None and out.next_deadline_s <= 1.0
    heard_from(engine, 2, ("127.0.0.1", 1002), 0.2)
    heard_from(engine, 3, ("127.0.0.1", 1002), 0.2)  # two UAVs behind one relay: one copy
    assert [m for m in engine.tick(0.5).messages if isinstance(m.event, Heartbeat)] == []
    beats = [m for m in engine.tick(1.0).messages if isinstance(m.event, Heartbeat)]
    assert sorted(m.address for m in beats) == [("127.0.0.1", 1001), ("127.0.0.1", 1002)]
    beat = beats[0].event
    assert (beat.sysid, beat.compid, beat.type, beat.autopilot) == \
        (245, 191, MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID)
    assert engine.next_deadline_s() <= 2.0
    assert not [m for m in engine.tick(1.5).messages if isinstance(m.event, Heartbeat)]
    assert len([m for m in engine.tick(2.0).messages if isinstance(m.event, Heartbeat)]) == 2
    assert engine.counters["heartbeats"] == 4
    # The codec encodes it as ours, and a peer decodes the same HEARTBEAT.
    (decoded,) = Codec(9, 1).receive(engine.codec.encode(beat), "svc")
    assert decoded == beat


def test_heartbeat_off_with_zero_period():
    engine = Engine(ServiceConfig(heartbeat_s=0))
    heard_from(engine, 1, "a", 0.0)
    assert not [m for m in engine.tick(5.0).messages if isinstance(m.event, Heartbeat)]


def test_fake_gcs_hears_the_service_heartbeat_about_once_a_second():
    async def body():
        async with Harness(flows=((1, 5),)) as h:
            await h.fly([1, 5])
            gcs = await h.ground()
            gcs.send(Heartbeat(GCS, 190, 6, 8))
            beats = lambda: [e for e in gcs.heard if isinstance(e, Heartbeat)]
            start = time.monotonic()
            await until(lambda: len(beats()) >= 2, timeout_s=15, what="two heartbeats")
            assert time.monotonic() - start >= 0.5  # one period apart, not a burst
            assert all((b.sysid, b.compid, b.type, b.autopilot) == (245, 191, 18, 8)
                       for b in beats())
            assert any(isinstance(e, Heartbeat) for e in h.uavs[1].heard)

    run(body())


@pytest.mark.loopback
def test_pymavlink_udpin_peer_hears_the_service_heartbeat(monkeypatch):
    from pymavlink import mavutil

    monkeypatch.setenv("MAVLINK20", "1")
    monkeypatch.setattr(mavutil, "mavlink", mavutil.mavlink)  # restored after the test
    monkeypatch.setattr(mavutil, "current_dialect", mavutil.current_dialect)
    peer = mavutil.mavlink_connection("udpin:127.0.0.1:0", dialect="common",
                                      source_system=GCS, source_component=190)

    async def body():
        async with Harness() as h:
            host, port = h.service.local_address[:2]
            # The service learns addresses from traffic: the peer speaks first, from its socket.
            hello = peer.mav.heartbeat_encode(6, 8, 0, 0, 4).pack(peer.mav)
            peer.port.sendto(hello, (host, port))
            return await asyncio.to_thread(
                peer.recv_match, type="HEARTBEAT", blocking=True, timeout=10)

    try:
        message = run(body())
    finally:
        peer.close()
    assert message is not None, "pymavlink heard no HEARTBEAT"
    assert (message.get_srcSystem(), message.get_srcComponent()) == (245, 191)
    assert (message.type, message.autopilot) == (18, 8)


def test_an_address_silent_past_the_node_timeout_gets_no_more_heartbeats():
    """The service sent a HEARTBEAT every second to every address it had ever heard, for
    good (21 a second for minutes with no UAV live): one silent past the node timeout now
    gets none until it is heard again."""
    engine = Engine(ServiceConfig(node_timeout_s=5.0))
    heard_from(engine, 1, ("127.0.0.1", 1001), 0.0)
    heard_from(engine, 2, ("127.0.0.1", 1002), 0.0)

    def beats(now):
        return sorted(m.address[1] for m in engine.tick(now).messages
                      if isinstance(m.event, Heartbeat))

    assert beats(1.0) == [1001, 1002]
    heard_from(engine, 2, ("127.0.0.1", 1002), 4.0)
    assert beats(5.0) == [1001, 1002]
    assert beats(6.0) == [1002]  # 1 silent for 6 s
    assert beats(10.0) == []  # both silent past the timeout
    assert beats(60.0) == []
    heard_from(engine, 1, ("127.0.0.1", 1001), 61.0)
    assert beats(62.0) == [1001]


def test_a_flood_from_spoofed_sources_keeps_the_heard_times_bounded_and_the_uavs_beaten():
    """Each decoded datagram's source had its time kept until the next heartbeat: a flood
    from thousands of spoofed addresses grew that memory without bound for a second."""
    engine = Engine(ServiceConfig(node_timeout_s=5.0))
    heard_from(engine, 1, ("127.0.0.1", 1001), 0.0)
    codec = Codec(2, 1)
    frame = codec.encode(Heartbeat(2, 1, 2, 3))
    engine.receive_many([(frame, ("127.0.9.9", port)) for port in range(3000)], 0.5)
    assert len(engine._heard_s) <= HEARD_MAX
    beats = [m.address for m in engine.tick(1.0).messages if isinstance(m.event, Heartbeat)]
    assert ("127.0.0.1", 1001) in beats and len(beats) <= 2  # sysid 2 keeps one address
