"""Codec: decoding every event, robust framing, drop counters, encoding, interop.

Speed is measured by the benchmarks (tools/bench), not asserted here."""

from __future__ import annotations

import asyncio
import dataclasses
import importlib.util
import time
from pathlib import Path

import pytest

from mavroute.link import _framing, _messages, dialect
from mavroute.link.codec import DROP_REASONS, SIGNING_EPOCH_UNIX_S, Codec, x25crc
from mavroute.link.events import (
    FLAG_RECOVERED,
    FLAG_UNREACHABLE,
    MSG_ROUTE_ATTACK_NOTICE,
    REJECTED,
    AttackAck,
    AttackNotice,
    FlowRequest,
    Heartbeat,
    HopReport,
    PositionReport,
    QueueReport,
    Refused,
    RouteNextHop,
    RouteUpdate,
)
from mavroute.link.transport import open_udp

REPO = Path(__file__).resolve().parent.parent
PEER = ("127.0.0.1", 14551)
POS = PositionReport(3, 1, 1000, 473977420, 85455940, 488000, 12000, 10, -20, 5, 9000)
ROUTE = RouteUpdate(3, 0, 9, 4, 2, 12_345, 7, FLAG_RECOVERED, 1_700_000_000_000_000)
HOP = HopReport(3, 1, time_usec=1_700_000_000_000_000, delay_us=265, destination=9, next_hop=5, lost=0)


def uav(sysid: int = 3, **kw) -> Codec:
    return Codec(sysid, 1, **kw)


def service(**kw) -> Codec:
    return Codec(245, 191, **kw)


def pymavlink_packet(message, sysid: int = 3, compid: int = 1, mavlink1: bool = False) -> bytes:
    """A packet packed by pymavlink itself (for v1 framing and messages we do not encode)."""
    return message.pack(dialect.MAVLink(None, sysid, compid), force_mavlink1=mavlink1)


def total_drops(codec: Codec) -> int:
    return sum(codec.drops.values())


# ---------------------------------------------------------------- decoding events


def test_every_report_kind_round_trips_through_encode_and_receive():
    sent = [
        Heartbeat(3, 1, type=2, autopilot=3, base_mode=81, custom_mode=4, system_status=4),
        POS,
        QueueReport(3, 1, queued_packets=6, packet_bytes=512),
        AttackNotice(3, 1, time_usec=1_700_000_000_000_000, seq=42, attacked_system=7, state=1),
        FlowRequest(3, 1, source=1, destination=9, action=1),
    ]
    sender, receiver = uav(), service()
    for event in sent:
        assert receiver.receive(sender.encode(event), PEER) == [event]
    assert total_drops(receiver) == 0
    assert receiver.decoded == {
        "HEARTBEAT": 1, "GLOBAL_POSITION_INT": 1, "QUEUE_STATUS": 1, "ROUTE_ATTACK_NOTICE": 1, "ROUTE_FLOW": 1,
    }  # fmt: skip


def test_uav_side_decodes_route_next_hop_and_attack_ack_from_the_service():
    svc, drone = service(), uav()
    (hop,) = drone.receive(svc.encode(ROUTE), ("127.0.0.1", 14550))
    assert hop == RouteNextHop(
        245, 191, ROUTE.time_usec, ROUTE.route_version, ROUTE.est_delay_us, 3, 0, 9, 4, 2, FLAG_RECOVERED, False
    )
    (ack,) = drone.receive(svc.encode(AttackAck(target_system=3, seq=42, attacked_system=7, result=REJECTED)), PEER)
    assert ack == AttackAck(0, 42, 7, REJECTED, sysid=245, compid=191)


def test_unreachable_route_update_with_no_next_hop_decodes():
    update = RouteUpdate(3, 0, 9, next_hop=0, hops_to_go=0, est_delay_us=0, route_version=8, flags=FLAG_UNREACHABLE)
    (hop,) = uav().receive(service().encode(update), PEER)
    assert (hop.next_hop, hop.flags) == (0, FLAG_UNREACHABLE)


def test_hop_report_round_trips_and_a_lost_packet_has_no_delay():
    lost = dataclasses.replace(HOP, delay_us=0, lost=1)
    receiver = service()
    assert receiver.receive(uav().encode(HOP) + uav().encode(lost), PEER) == [HOP, lost]
    assert receiver.decoded == {"ROUTE_HOP_REPORT": 2} and total_drops(receiver) == 0
    packet = uav().encode(HOP)
    assert int.from_bytes(packet[7:10], "little") == 61505 == HopReport.msgid


@pytest.mark.parametrize(
    "event",
    [
        dataclasses.replace(HOP, destination=0),
        dataclasses.replace(HOP, destination=255),
        dataclasses.replace(HOP, next_hop=0),
        dataclasses.replace(HOP, next_hop=255),
        dataclasses.replace(HOP, lost=2),
        dataclasses.replace(HOP, lost=1, delay_us=5),
    ],
    ids=["destination 0", "destination 255", "next_hop 0", "next_hop 255", "lost 2", "lost with a delay"],
)
def test_impossible_hop_reports_are_dropped_and_counted(event):
    receiver = service()
    assert receiver.receive(uav().encode(event), PEER) == []
    assert receiver.drops == {"impossible_value": 1}


def test_hop_report_from_a_sysid_that_cannot_be_a_uav_is_impossible():
    receiver = service()
    assert receiver.receive(Codec(255, 1).encode(dataclasses.replace(HOP, sysid=255)), PEER) == []
    assert receiver.drops == {"impossible_value": 1}


def test_every_event_class_carries_the_msgid_it_is_sent_as():
    ours = {"sysid": 245, "compid": 191}
    sent = [
        ROUTE, AttackAck(3, 1, 7, REJECTED), Heartbeat(245, 191, 18, 8), dataclasses.replace(POS, **ours),
        QueueReport(245, 191, 1, 1), dataclasses.replace(HOP, **ours), AttackNotice(245, 191, 0, 1, 7, 1),
        FlowRequest(245, 191, 1, 2, 1),
    ]  # fmt: skip
    for event in sent:
        assert int.from_bytes(service().encode(event)[7:10], "little") == type(event).msgid == event.msgid
    received = uav().receive(service().encode(ROUTE), PEER) + uav().receive(service().encode(sent[1]), PEER)
    assert [type(e).msgid for e in received] == [RouteNextHop.msgid, AttackAck.msgid] == [61500, 61502]


def test_fast_path_position_equals_pymavlink_decode_path():
    # The fast path serves unsigned MAVLink 2; MAVLink 1 framing goes through pymavlink.
    message = dialect.MAVLink_global_position_int_message(1000, 473977420, 85455940, 488000, 12000, 10, -20, 5, 9000)
    v2, v1 = pymavlink_packet(message), pymavlink_packet(message, mavlink1=True)
    assert v1[0] == 0xFE and v2[0] == 0xFD
    assert service().receive(v2, PEER) == service().receive(v1, PEER) == [POS]


def test_fast_path_event_is_a_complete_position_report():
    (event,) = service().receive(uav().encode(POS), PEER)
    assert type(event) is PositionReport
    assert dataclasses.astuple(event) == dataclasses.astuple(POS)
    assert event == POS and hash(event) == hash(POS)
    with pytest.raises(dataclasses.FrozenInstanceError):
        event.lat_e7 = 0


def test_position_with_trailing_zero_fields_is_decoded_from_a_shortened_payload():
    still = PositionReport(3, 1, 5, 473977420, 85455940, 488000, 0, 0, 0, 0, 0)
    packet = uav().encode(still)
    assert packet[1] < 28  # MAVLink 2 strips trailing zero bytes
    assert service().receive(packet, PEER) == [still]


def test_no_fix_placeholder_is_delivered_and_flagged():
    (event,) = service().receive(uav().encode(dataclasses.replace(POS, lat_e7=0, lon_e7=0)), PEER)
    assert not event.has_fix and POS.has_fix


def test_concatenated_packets_in_one_datagram_all_decode_in_order():
    sender = uav()
    batch = [POS, QueueReport(3, 1, 2, 256), dataclasses.replace(POS, time_boot_ms=2000), FlowRequest(3, 1, 1, 2, 0)]
    datagram = b"".join(sender.encode(e) for e in batch)
    assert service().receive(datagram, PEER) == batch


def test_sequence_number_increments_and_wraps():
    sender = uav()
    seqs = [sender.encode(POS)[4] for _ in range(258)]
    assert seqs[:3] == [0, 1, 2] and seqs[255:] == [255, 0, 1]


def test_header_carries_our_sysid_and_compid():
    packet = Codec(245, 191).encode(ROUTE)
    assert (packet[0], packet[5], packet[6]) == (0xFD, 245, 191)
    assert int.from_bytes(packet[7:10], "little") == 61500


# ---------------------------------------------------------------- robustness and drop counters


def test_corrupt_packet_in_the_middle_loses_only_itself():
    sender = uav()
    good = [dataclasses.replace(POS, time_boot_ms=t) for t in range(5)]
    packets = [sender.encode(e) for e in good]
    bad = bytearray(packets[2])
    bad[15] ^= 0x10
    receiver = service()
    events = receiver.receive(b"".join(packets[:2] + [bytes(bad)] + packets[3:]), PEER)
    assert events == good[:2] + good[3:]
    assert receiver.drops == {"bad_crc": 1}


def test_corrupt_length_byte_does_not_swallow_the_next_packet():
    sender = uav()
    first, second = sender.encode(QueueReport(3, 1, 1, 1)), sender.encode(POS)
    bad = bytearray(first)
    bad[1] = 200  # claims a payload that runs past the datagram
    receiver = service()
    assert receiver.receive(bytes(bad) + second, PEER) == [POS]
    assert total_drops(receiver) == 1


def test_garbage_around_packets_is_counted_not_mavlink():
    receiver = service()
    packet = uav().encode(POS)
    assert receiver.receive(b"hello" + packet + b"\x00\x01\x02" + packet, PEER) == [POS, POS]
    assert receiver.drops == {"not_mavlink": 2}


def test_invalid_incompat_flags_are_not_mavlink():
    bad = bytearray(uav().encode(POS))
    bad[2] = 0x02
    receiver = service()
    assert receiver.receive(bytes(bad), PEER) == []
    assert receiver.drops == {"not_mavlink": 1}


def test_packet_split_across_two_datagrams_from_one_peer_is_joined():
    packet = uav().encode(POS)
    receiver = service()
    assert receiver.receive(packet[:17], PEER) == []
    assert receiver.receive(packet[17:], PEER) == [POS]
    assert total_drops(receiver) == 0


def test_fragments_are_kept_per_peer():
    a, b = uav(3).encode(POS), uav(4).encode(dataclasses.replace(POS, sysid=4))
    receiver = service()
    assert receiver.receive(a[:10], ("127.0.0.1", 1)) == []
    assert receiver.receive(b, ("127.0.0.1", 2)) == [dataclasses.replace(POS, sysid=4)]
    assert receiver.receive(a[10:], ("127.0.0.1", 1)) == [POS]


def test_fragment_followed_by_a_fresh_packet_counts_truncated_and_keeps_the_packet():
    packet = uav().encode(POS)
    receiver = service()
    receiver.receive(packet[:20], PEER)
    assert receiver.receive(packet, PEER) == [POS]
    assert receiver.drops == {"truncated": 1}


def test_flush_counts_waiting_fragments_as_truncated():
    receiver = service()
    receiver.receive(uav().encode(POS)[:30], PEER)
    receiver.receive(uav().encode(POS)[:2], ("127.0.0.1", 2))
    receiver.flush(PEER)
    assert receiver.drops == {"truncated": 1}
    receiver.flush()
    assert receiver.drops == {"truncated": 2}
    receiver.flush()
    assert receiver.drops == {"truncated": 2}


def test_peer_table_is_capped_and_evicts_the_least_recently_heard():
    receiver = service(max_peers=2)
    fragment = uav().encode(POS)[:20]
    receiver.receive(fragment, ("127.0.0.1", 1))
    receiver.receive(fragment, ("127.0.0.1", 2))
    receiver.receive(b"", ("127.0.0.1", 1))  # peer 1 heard again: peer 2 is now the oldest
    receiver.receive(uav().encode(POS), ("127.0.0.1", 3))
    assert receiver.peer_count == 2
    assert receiver.drops == {"truncated": 1}  # peer 2's fragment
    assert receiver.receive(uav().encode(POS)[20:], ("127.0.0.1", 1)) == [POS]


def test_unknown_message_id_is_counted():
    from pymavlink.dialects.v20 import common

    attitude = common.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
    packet = attitude.pack(common.MAVLink(None, 3, 1))
    receiver = service()
    assert receiver.receive(packet + uav().encode(POS), PEER) == [POS]
    assert receiver.drops == {"unknown_message": 1}


def test_fake_unknown_header_inside_a_corrupt_packet_does_not_swallow_the_next_packets():
    sender = uav()
    flow = sender.encode(FlowRequest(3, 1, source=253, destination=10, action=1))  # payload holds 0xFD
    after = [QueueReport(3, 1, 0, 1), QueueReport(3, 1, 0, 2)]
    corrupt = bytes([flow[0] ^ 1]) + flow[1:]  # its start byte is hit
    receiver = service()
    events = receiver.receive(corrupt + b"".join(sender.encode(e) for e in after), PEER)
    assert events == after
    assert receiver.drops == {"not_mavlink": 1}


def test_defined_but_unused_message_is_counted_unhandled():
    version = dialect.MAVLink_autopilot_version_message(0, 1, 2, 3, 4, [0] * 8, [0] * 8, [0] * 8, 5, 6, 7)
    receiver = service()
    assert receiver.receive(pymavlink_packet(version), PEER) == []
    assert receiver.drops == {"unhandled_message": 1}


@pytest.mark.parametrize(
    "event",
    [
        dataclasses.replace(POS, lat_e7=900_000_001),
        dataclasses.replace(POS, lat_e7=-900_000_001),
        dataclasses.replace(POS, lon_e7=1_800_000_001),
        dataclasses.replace(POS, alt_mm=-1_000_001),
        dataclasses.replace(POS, alt_mm=50_000_001),
        FlowRequest(3, 1, source=0, destination=9, action=1),
        FlowRequest(3, 1, source=1, destination=255, action=1),
        FlowRequest(3, 1, source=1, destination=9, action=3),
    ],
    ids=lambda e: type(e).__name__,
)
def test_impossible_values_are_dropped_and_counted(event):
    receiver = service()
    assert receiver.receive(uav().encode(event), PEER) == []
    assert receiver.drops == {"impossible_value": 1}


@pytest.mark.parametrize("target, state", [(0, 1), (255, 1), (7, 2)])
def test_an_impossible_notice_is_counted_and_delivered_refused_so_it_can_be_answered(target, state):
    receiver = service()
    notice = AttackNotice(3, 1, 0, 9, attacked_system=target, state=state)
    assert receiver.receive(uav().encode(notice), PEER) == [
        Refused(3, 1, MSG_ROUTE_ATTACK_NOTICE, "impossible", seq=9, attacked_system=target,
                state=state)]
    assert receiver.drops == {"impossible_value": 1}


@pytest.mark.parametrize("sysid", [255])
def test_position_from_a_sysid_that_cannot_be_a_uav_is_impossible(sysid):
    receiver = service()
    assert receiver.receive(Codec(sysid, 1).encode(dataclasses.replace(POS, sysid=sysid)), PEER) == []
    assert receiver.drops == {"impossible_value": 1}


def test_boundary_values_are_accepted():
    edge = dataclasses.replace(POS, lat_e7=-900_000_000, lon_e7=1_800_000_000, alt_mm=50_000_000)
    low = dataclasses.replace(POS, lat_e7=900_000_000, lon_e7=-1_800_000_000, alt_mm=-1_000_000)
    assert service().receive(uav().encode(edge) + uav().encode(low), PEER) == [edge, low]


def test_internal_error_is_counted_and_later_packets_still_decode(monkeypatch):
    def broken(row):
        def decode(*args):
            raise RuntimeError("bug")

        return decode

    row = _messages.BY_MSGID[61504]
    monkeypatch.setitem(_messages.BY_MSGID, 61504, dataclasses.replace(row, fast_decode=broken))
    receiver = service()  # built with the broken row
    datagram = uav().encode(QueueReport(3, 1, 1, 1)) + uav().encode(FlowRequest(3, 1, 1, 2, 1))
    assert receiver.receive(datagram, PEER) == [FlowRequest(3, 1, 1, 2, 1)]
    assert receiver.drops == {"handler_error": 1}


def test_receive_never_raises_even_for_an_unhashable_peer():
    receiver = service()
    assert receiver.receive(uav().encode(POS), ["not", "hashable"]) == []
    assert receiver.drops == {"handler_error": 1}


def test_drop_reasons_are_documented():
    assert set(DROP_REASONS) == {
        "bad_crc", "bad_length", "truncated", "unknown_message", "unhandled_message", "bad_signature",
        "unsigned", "replayed", "signature_future", "signature_ahead", "uav_key", "impossible_value",
        "not_mavlink", "handler_error",
    }  # fmt: skip


def test_stdlib_crc_matches_pymavlink_x25crc():
    for data in (b"", b"\x00", bytes(range(256)), b"123456789"):
        assert _framing._x25crc_stdlib(data) == x25crc(data) == dialect.x25crc(data).crc
    assert x25crc(b"123456789") == 0x6F91  # CRC-16/MCRF4XX check value


# ---------------------------------------------------------------- encoding errors


def test_encode_rejects_a_field_that_does_not_fit_naming_message_and_field():
    with pytest.raises(ValueError, match=r"ROUTE_NEXT_HOP \(msgid 61500\) for target_system 3: next_hop=300"):
        service().encode(dataclasses.replace(ROUTE, next_hop=300))
    with pytest.raises(ValueError, match=r"GLOBAL_POSITION_INT \(msgid 33\) from sysid 3: hdg=-1"):
        uav().encode(dataclasses.replace(POS, hdg_cdeg=-1))


def test_encode_rejects_a_report_from_another_system():
    with pytest.raises(ValueError, match="from sysid 4 compid 1: this codec is sysid 3 compid 1"):
        uav().encode(dataclasses.replace(POS, sysid=4))


def test_encode_rejects_non_events():
    with pytest.raises(TypeError, match="cannot encode str"):
        service().encode("ROUTE_NEXT_HOP")


def test_constructor_validates_ids_and_key():
    for kwargs in ({"sysid": 0, "compid": 1}, {"sysid": 256, "compid": 1}, {"sysid": 1, "compid": 256}):
        with pytest.raises(ValueError):
            Codec(**kwargs)
    with pytest.raises(ValueError, match="32 bytes"):
        Codec(1, 1, signing_key=b"short")
    with pytest.raises(ValueError, match="max_peers"):
        Codec(1, 1, max_peers=0)


# ---------------------------------------------------------------- interop with an independent mavgen module


@pytest.fixture(scope="module")
def independent(tmp_path_factory):
    """A pymavlink module generated by mavgen from our XML in a tmp dir, not the committed one."""
    spec = importlib.util.spec_from_file_location("mavroute_gen_dialect", REPO / "tools" / "gen_dialect.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    path = tmp_path_factory.mktemp("interop") / "mavroute_interop.py"
    gen.generate(REPO / "mavroute" / "link" / "mavroute.xml", path)
    module = gen.load_module(path, "mavroute_interop")
    assert module is not dialect and Path(module.__file__) != Path(dialect.__file__)
    return module


KEY = bytes(range(32))
OUR_MESSAGES = [
    (ROUTE, "ROUTE_NEXT_HOP", {"next_hop": 4, "destination": 9, "est_delay_us": 12_345, "flags": FLAG_RECOVERED}),
    (AttackNotice(245, 191, 5, 42, 7, 1), "ROUTE_ATTACK_NOTICE", {"seq": 42, "attacked_system": 7, "state": 1}),
    (AttackAck(3, 42, 7, REJECTED), "ROUTE_ATTACK_ACK", {"seq": 42, "attacked_system": 7, "result": REJECTED}),
    (FlowRequest(245, 191, 1, 9, 1), "ROUTE_FLOW", {"source": 1, "destination": 9, "action": 1}),
    (QueueReport(245, 191, 6, 512), "QUEUE_STATUS", {"queued_packets": 6, "packet_bytes": 512}),
    (dataclasses.replace(HOP, sysid=245, compid=191), "ROUTE_HOP_REPORT",
     {"time_usec": HOP.time_usec, "delay_us": 265, "destination": 9, "next_hop": 5, "lost": 0}),
]


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_independent_pymavlink_module_decodes_what_our_codec_encodes(independent, signed):
    ours = Codec(245, 191, signing_key=KEY if signed else None)
    theirs = independent.MAVLink(None)
    if signed:
        theirs.signing.secret_key = KEY
        theirs.signing.timestamp = int((time.time() - SIGNING_EPOCH_UNIX_S) * 1e5) - 100
    for event, name, fields in OUR_MESSAGES:
        (message,) = theirs.parse_buffer(ours.encode(event))
        assert message.get_type() == name
        assert {k: getattr(message, k) for k in fields} == fields
        assert (message.get_srcSystem(), message.get_srcComponent()) == (245, 191)
        assert message.get_signed() is signed


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_our_codec_decodes_what_the_independent_module_encodes(independent, signed):
    theirs = independent.MAVLink(None, 3, 1)
    if signed:
        theirs.signing.secret_key = KEY
        theirs.signing.sign_outgoing = True
        theirs.signing.link_id = 2
        theirs.signing.timestamp = int((time.time() - SIGNING_EPOCH_UNIX_S) * 1e5)
    ours = Codec(3, 1) if not signed else Codec(3, 1, signing_key=KEY)
    messages = [
        theirs.route_next_hop_encode(5, 7, 12_345, 3, 0, 9, 4, 2, 1),
        theirs.route_attack_notice_encode(5, 42, 7, 1),
        theirs.route_attack_ack_encode(42, 7, 2),
        theirs.route_flow_encode(1, 9, 1),
        theirs.queue_status_encode(6, 512),
        theirs.route_hop_report_encode(HOP.time_usec, 265, 9, 5, 0),
    ]
    datagram = b""
    for message in messages:
        datagram += message.pack(theirs)
        theirs.seq += 1
    events = ours.receive(datagram, PEER)
    assert events == [
        RouteNextHop(3, 1, 5, 7, 12_345, 3, 0, 9, 4, 2, 1, signed),
        AttackNotice(3, 1, 5, 42, 7, 1, signed),
        AttackAck(0, 42, 7, 2, sysid=3, compid=1, signed=signed),
        FlowRequest(3, 1, 1, 9, 1, signed),
        QueueReport(3, 1, 6, 512),
        HOP,
    ]
    assert total_drops(ours) == 0


@pytest.mark.loopback
def test_mavutil_udpin_receives_our_route_next_hop_over_loopback(independent, monkeypatch):
    import pymavlink.dialects.v20 as v20
    from pymavlink import mavutil

    monkeypatch.setenv("MAVLINK20", "1")
    monkeypatch.setattr(v20, "__path__", [*v20.__path__, str(Path(independent.__file__).parent)])
    monkeypatch.setattr(mavutil, "mavlink", mavutil.mavlink)  # restored after the test
    monkeypatch.setattr(mavutil, "current_dialect", mavutil.current_dialect)
    monkeypatch.delitem(__import__("sys").modules, "pymavlink.dialects.v20.mavroute_interop", raising=False)
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", dialect="mavroute_interop")
    try:
        port = gcs.port.getsockname()[1]

        async def send() -> None:
            link = await open_udp(f"udpout:127.0.0.1:{port}", lambda data, addr: None)
            try:
                assert link.send(service().encode(ROUTE))
            finally:
                link.close()

        asyncio.run(send())
        message = gcs.recv_match(type="ROUTE_NEXT_HOP", blocking=True, timeout=2)
    finally:
        gcs.close()
        __import__("sys").modules.pop("pymavlink.dialects.v20.mavroute_interop", None)
    assert message is not None, "mavutil received nothing"
    assert (message.target_system, message.destination, message.next_hop, message.route_version) == (3, 9, 4, 7)
    assert message.get_srcSystem() == 245

