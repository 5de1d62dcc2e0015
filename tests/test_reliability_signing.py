"""Hostile input at a running service over loopback: signing, replays, impossible positions,
spoofed addresses, unknown systems and handlers that crash.

Every wait is a condition with a deadline.
"""

from __future__ import annotations

import hashlib
import logging

import pytest
from fakes import GCS, KEY, LAYOUT, Harness, optimum, run, until

from mavroute.control.engine import MAX_DATAGRAM_BYTES
from mavroute.control.outgoing import Outgoing
from mavroute.control.nodes import NodeTable
from mavroute.geo import LocalFrame
from mavroute.link import dialect
from mavroute.link.codec import Codec
from mavroute.link.events import (
    ACCEPTED,
    DUPLICATE,
    MSG_HEARTBEAT,
    REJECTED,
    UNKNOWN_SYSTEM,
    AttackAck,
    AttackNotice,
    FlowRequest,
    Heartbeat,
    PositionReport,
)

pytestmark = pytest.mark.loopback

OTHER_KEY = hashlib.sha256(b"not the swarm's key").digest()


def acks_sent(service, address):
    """The ACKs the service sent to ``address`` (its own record)."""
    return [o.event for o in service.sent
            if isinstance(o.event, AttackAck) and tuple(o.address[:2]) == tuple(address[:2])]


def test_only_correctly_signed_notices_are_accepted_and_each_refusal_is_counted():
    async def body():
        async with Harness(flows=((1, 5),), signing_key=KEY) as h:
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            service = h.service
            plain = await h.peer(GCS, compid=190)
            forger = await h.peer(GCS, OTHER_KEY, compid=190)
            gcs = await h.ground(KEY)
            plain.send(AttackNotice(GCS, 190, 0, 1, 3, 1))
            forger.send(AttackNotice(GCS, 190, 0, 2, 3, 1))
            await until(lambda: plain.acks() and acks_sent(service, forger.endpoint.local_address),
                        what="two REJECTED acks")
            assert plain.acks()[0].result == REJECTED
            assert acks_sent(service, forger.endpoint.local_address)[0].result == REJECTED
            assert forger.acks() == []  # the forger cannot verify what the service signs
            assert forger.codec.drops["bad_signature"] >= 1
            assert service.router.nodes.attacked == set()

            older = gcs.codec.encode(AttackNotice(GCS, 190, 0, 10, 6, 1))
            notice = gcs.codec.encode(AttackNotice(GCS, 190, 0, 11, 3, 1))
            gcs.endpoint.send(notice)
            await until(lambda: len(gcs.acks()) == 1, what="ACCEPTED")
            gcs.endpoint.send(notice)  # the network duplicated the datagram
            await until(lambda: len(gcs.acks()) == 2, what="DUPLICATE")
            gcs.endpoint.send(older)  # an older timestamp on the stream: replayed or reordered
            await until(lambda: service.router.counters["notices_replayed"] == 1,
                        what="the replay dropped")
            assert [(a.seq, a.result, a.signed) for a in gcs.acks()] == \
                [(11, ACCEPTED, True), (11, DUPLICATE, True)]
            assert service.router.nodes.attacked == {3}
            gcs.send(AttackNotice(GCS, 190, 0, 10, 6, 1))  # the sender's retry: a fresh timestamp
            await until(lambda: len(gcs.acks()) == 3, what="the retry's ACK")
            assert (gcs.acks()[2].seq, gcs.acks()[2].result) == (10, ACCEPTED)
            assert service.router.nodes.attacked == {3, 6}
            await h.until_chain(1, 5, optimum(1, 5, attacked=[3, 6]))
            drops = service.codec.drops
            assert (drops["unsigned"], drops["bad_signature"], drops["replayed"]) == (1, 1, 2)
            c = service.router.counters
            assert (c["notices_accepted"], c["notices_duplicate"], c["notices_rejected"],
                    c["notices_replayed"]) == (2, 1, 2, 1)
            line = service.status_line()
            assert "rejected 2" in line and "replayed 1" in line and "bad_signature 1" in line \
                and "replayed 2" in line and "unsigned 1" in line

    run(body())


def test_only_correctly_signed_flow_changes_are_applied():
    async def body():
        async with Harness(flows=(), signing_key=KEY) as h:
            await h.fly()
            (await h.peer(GCS, compid=190)).send(FlowRequest(GCS, 190, 7, 4, 1))
            (await h.peer(GCS, OTHER_KEY, compid=190)).send(FlowRequest(GCS, 190, 1, 5, 1))
            await until(lambda: h.service.router.counters["flows_refused"] == 2,
                        what="two refused flows")
            assert h.service.router.flows == {}
            gcs = await h.ground(KEY)
            gcs.send(FlowRequest(GCS, 190, 7, 4, 1))
            await h.until_chain(7, 4, [7, 2, 4])
            assert "flows refused 2" in h.service.status_line()

    run(body())


def test_everything_the_service_sends_is_signed_and_verified_by_keyed_uavs_and_pymavlink():
    async def body():
        async with Harness(flows=((1, 5),), signing_key=KEY) as h:
            verifier = dialect.MAVLink(None)  # pymavlink's own check, independent of our codec
            verifier.signing.secret_key = KEY
            verified = []
            # UAVs that drop anything unsigned or signed with another key.
            await h.fly(key=KEY, accept_unsigned_telemetry=False)
            for uav in h.uavs.values():
                real = uav._on_datagram

                def both(data, addr, real=real):
                    verified.extend(verifier.parse_buffer(data) or ())
                    real(data, addr)

                uav.endpoint._on_datagram_cb = both
            await h.until_chain(1, 5, [1, 3, 4, 5])
            gcs = await h.ground(KEY, accept_unsigned_telemetry=False)
            gcs.send(AttackNotice(GCS, 190, 0, 1, 3, 1))
            await until(lambda: gcs.acks(), what="the signed ACK")
            assert gcs.acks()[0].signed and gcs.acks()[0].result == ACCEPTED
            routes = [u for uav in h.uavs.values() for u in uav.updates()]
            assert routes and all(u.signed for u in routes)
            assert all(sum(uav.codec.drops.values()) == 0 for uav in h.uavs.values())
            assert any(m.get_type() == "ROUTE_NEXT_HOP" for m in verified)
            assert all(m.get_type() != "BAD_DATA" and m.get_signed() for m in verified)
            # A UAV with another key trusts none of it; without signing it is not accepted.
            entry = h.service.router.table(5)[1]
            stranger = Codec(1, 1, signing_key=OTHER_KEY, accept_unsigned_telemetry=False)
            assert stranger.receive(h.service.codec.encode(entry), "x") == []
            assert stranger.receive(Codec(245, 191).encode(entry), "x") == []
            assert stranger.drops == {"bad_signature": 1, "unsigned": 1}

    run(body())


@pytest.mark.parametrize("required", [False, True], ids=["accept-unsigned", "require-signed"])
def test_unsigned_telemetry_is_accepted_by_default_and_dropped_when_signed_is_required(required):
    async def body():
        async with Harness(flows=((1, 5),), signing_key=KEY,
                           accept_unsigned_telemetry=not required) as h:
            await h.fly((1, 2, 3, 4, 5, 7), key=KEY)  # signed telemetry is always verified
            plain = await h.peer(6)
            plain.report(LAYOUT[6])
            await until(lambda: h.service.codec.drops["unsigned"] >= 2 or
                        6 in h.service.router.nodes.fixed_sysids(), what="UAV 6 handled")
            assert (6 in h.service.router.nodes.fixed_sysids()) is not required
            assert h.service.codec.drops["unsigned"] == (2 if required else 0)
            await h.until_chain(1, 5, [1, 3, 4, 5])

    run(body())


def test_impossible_positions_spoofed_addresses_and_unknown_systems_change_nothing(caplog):
    frame = LocalFrame(47.0, 8.0, 100.0)

    async def body():
        async with Harness(flows=((1, 5),), max_speed_mps=50.0) as h:
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            version = h.service.router.route_version
            uav3 = h.uavs[3]
            lat, lon, alt = frame.to_geodetic(*LAYOUT[3])
            uav3.send(PositionReport(3, 1, 0, 910_000_000, lon, alt))  # latitude beyond 90 deg
            uav3.send(PositionReport(3, 1, 0, lat, lon, 60_000_000))  # 60 km up
            far = frame.to_geodetic(300, -2000, 100)
            uav3.send(PositionReport(3, 1, 0, *far))  # 1.8 km in no time from its own socket
            await until(lambda: h.service.drops()["too_fast"] == 1, what="the jump dropped")
            spoofer = await h.peer(3)
            with caplog.at_level(logging.WARNING):
                spoofer.report((300, 5000, 100), queue=60)  # sysid 3 from a second address
                await until(lambda: h.service.drops()["address_conflict"] == 2,
                            what="the conflict")
            drops = h.service.drops()
            assert (drops["impossible_value"], drops["too_fast"], drops["address_conflict"]) == \
                (2, 1, 2)
            assert h.service.router.nodes.address(3)[:2] == uav3.endpoint.local_address[:2]
            node = h.service.router.nodes.node(3)
            assert node.position_m == pytest.approx(LAYOUT[3], abs=0.05) and node.queue_packets == 1
            assert "sysid 3 heard from" in caplog.text
            gcs = await h.ground()
            gcs.send(AttackNotice(GCS, 190, 0, 1, 99, 1))  # never heard of 99
            await until(lambda: gcs.acks(), what="the ACK")
            assert gcs.acks()[0].result == UNKNOWN_SYSTEM
            assert h.service.router.nodes.attacked == set()
            assert h.service.router.route_version == version and h.chain(1, 5) == [1, 3, 4, 5]
            line = h.service.status_line()
            assert "duplicate addresses: 3 from" in line and "too_fast 1" in line \
                and "impossible_value 2" in line and "unknown 1" in line

    run(body())


def test_a_handler_that_crashes_loses_only_its_event_and_is_logged_and_counted(
        caplog, monkeypatch):
    real_queue = NodeTable.observe_queue

    def queue_bug(self, event, address, now):
        if event.sysid == 2:
            raise RuntimeError("injected bug")
        return real_queue(self, event, address, now)

    # patched on the class before the service exists: the router binds its handlers once
    monkeypatch.setattr(NodeTable, "observe_queue", queue_bug)

    async def body():
        async with Harness(flows=((1, 5),), refresh_s=0.2) as h:
            router = h.service.router

            def heartbeat_bug(*args):
                raise RuntimeError("injected codec bug")

            h.service.codec._converters[MSG_HEARTBEAT] = heartbeat_bug
            with caplog.at_level(logging.ERROR):
                await h.fly()
                h.uavs[4].send(Heartbeat(4, 1, 2, 3))
                await h.until_chain(1, 5, [1, 3, 4, 5])
                await until(lambda: h.service.codec.drops["handler_error"] == 1
                            and h.service.counters["handler_errors"] == 1, what="both errors")
            assert "QueueReport (msgid 61504) from sysid 2" in caplog.text
            assert "internal error handling msgid 0 from sysid 4" in caplog.text
            assert "errors 1" in h.service.status_line()
            # A timer step that fails once does not stop the timer: refreshes go on.
            real_tick = router.tick
            calls = []

            def tick_bug(now):
                calls.append(now)
                if len(calls) == 1:
                    raise RuntimeError("injected timer bug")
                return real_tick(now)

            router.tick = tick_bug
            await until(lambda: len(calls) >= 5, what="the timer to keep ticking")
            assert h.service.counters["timer_errors"] == 1
            assert h.service.endpoint is not None and not h.service.endpoint.closed

    run(body())


def test_updates_for_one_uav_travel_in_one_datagram_so_reordering_cannot_refuse_them():
    async def body():
        async with Harness(flows=((1, 5), (1, 4)), signing_key=KEY, refresh_s=0.2,
                           repeats=0) as h:
            await h.fly(key=KEY, accept_unsigned_telemetry=False)
            await h.until_chain(1, 5, [1, 3, 4, 5])
            await h.until_chain(1, 4, [1, 3, 4])
            uav = h.uavs[1]
            datagrams, updates = uav.endpoint.datagrams_in, len(uav.updates())
            await until(lambda: len(uav.updates()) >= updates + 4, what="two refreshes")
            assert len(uav.updates()) - updates == 2 * (uav.endpoint.datagrams_in - datagrams)
            assert uav.codec.drops == {}  # nothing refused as replayed
            # A long burst is split at MAX_DATAGRAM_BYTES, never more.
            entry = h.service.router.table(5)[1]
            packet_bytes = len(h.service.codec.encode(entry))
            burst = [Outgoing(entry, h.service.router.nodes.address(1))] * 30
            datagrams = h.service.engine.datagrams(burst)
            per_datagram = MAX_DATAGRAM_BYTES // packet_bytes
            assert len(datagrams) == -(-30 // per_datagram)
            assert all(sum(map(len, d.packets)) <= MAX_DATAGRAM_BYTES for d in datagrams)
            assert sum(len(d.packets) for d in datagrams) == 30

    run(body())


def test_a_key_holder_5_years_ahead_is_refused_and_locks_out_nobody():
    """Issue 9 item 8: the fast clock's notice is answered REJECTED (signature_future), the
    correct-clock notice on the same stream is then ACCEPTED, and the service's own signing
    clock does not jump."""
    import time

    from mavroute.link.codec import SIGNING_EPOCH_UNIX_S

    ahead_s = 5 * 365 * 86400.0

    async def body():
        async with Harness(flows=((1, 5),), signing_key=KEY) as h:
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            service = h.service
            fast = await h.peer(GCS, KEY, compid=190, clock=lambda: time.time() + ahead_s)
            fast.send(AttackNotice(GCS, 190, 0, 1, 6, 1))
            await until(lambda: acks_sent(service, fast.endpoint.local_address),
                        what="the refusal's ACK")
            assert service.codec.drops["signature_future"] == 1
            assert service.router.nodes.attacked == set()
            gcs = await h.ground(KEY)  # the same stream (250, 190, link 0), a correct clock
            gcs.send(AttackNotice(GCS, 190, 0, 2, 3, 1))
            await until(lambda: gcs.acks(), what="the correct-clock ACK")
            ack = gcs.acks()[-1]
            assert (ack.seq, ack.result) == (2, ACCEPTED)
            assert service.router.nodes.attacked == {3}
            # The service's own signing clock stayed near the real one.
            stamp = int.from_bytes(service.engine.codec.encode(
                AttackAck(GCS, 2, 3, ACCEPTED))[-12:-6], "little")
            assert stamp < (time.time() + 120 - SIGNING_EPOCH_UNIX_S) * 100_000
            acks = acks_sent(service, fast.endpoint.local_address)
            assert [(a.seq, a.result) for a in acks] == [(1, REJECTED)]

    run(body())
