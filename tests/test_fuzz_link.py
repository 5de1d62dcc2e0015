"""Fuzzing the codec and the tlog reader: random bytes, truncations and bit flips.

Properties: nothing raises, nothing is an internal error, every intact packet is decoded,
and whatever is lost is counted. Hypothesis is derandomized so runs are reproducible.
"""

from __future__ import annotations

import dataclasses

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mavroute.link import dialect
from mavroute.link.codec import Codec
from mavroute.link.events import AttackNotice, FlowRequest, Heartbeat, HopReport, PositionReport, QueueReport, Refused
from mavroute.link.tlog import TlogFormatError, TlogWriter, read_tlog

FUZZ = settings(
    max_examples=300, derandomize=True, database=None, deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)  # fmt: skip
PEER = ("127.0.0.1", 14551)
KEY = bytes(range(32))
SECURED = (AttackNotice, FlowRequest)


def ints(bits: int, signed: bool = False):
    return st.integers(-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else st.integers(0, (1 << bits) - 1)


EVENTS = st.one_of(
    st.builds(
        PositionReport, st.just(3), st.just(1), ints(32),
        st.integers(-900_000_000, 900_000_000), st.integers(-1_800_000_000, 1_800_000_000),
        st.integers(-1_000_000, 50_000_000), ints(32, True), ints(16, True), ints(16, True), ints(16, True), ints(16),
    ),
    st.builds(QueueReport, st.just(3), st.just(1), ints(16), ints(16)),
    st.builds(AttackNotice, st.just(3), st.just(1), ints(64), ints(16), st.integers(1, 254), st.integers(0, 1)),
    st.builds(FlowRequest, st.just(3), st.just(1), st.integers(1, 254), st.integers(1, 254), st.integers(0, 1)),
    st.builds(Heartbeat, st.just(3), st.just(1), ints(8), ints(8), ints(8), ints(32), ints(8), ints(8)),
    st.builds(HopReport, st.just(3), st.just(1), ints(64), ints(32), st.integers(1, 254), st.integers(1, 254),
              st.just(0)),
)  # fmt: skip


def counted(codec: Codec) -> int:
    return sum(codec.drops.values()) + sum(codec.decoded.values())


# ---------------------------------------------------------------- codec


@FUZZ
@given(st.lists(st.binary(max_size=300), min_size=1, max_size=4), st.booleans())
def test_random_datagrams_never_raise_and_are_always_accounted(datagrams, keyed):
    receiver = Codec(245, 191, signing_key=KEY if keyed else None)
    for datagram in datagrams:
        receiver.receive(datagram, PEER)
    receiver.flush()
    assert receiver.drops["handler_error"] == 0
    if any(datagrams):
        assert counted(receiver) >= 1


@FUZZ
@given(st.lists(EVENTS, min_size=1, max_size=6), st.data())
def test_a_truncated_datagram_decodes_every_whole_packet_and_counts_the_cut_one(events, data):
    sender = Codec(3, 1)
    packets = [sender.encode(e) for e in events]
    stream = b"".join(packets)
    cut = data.draw(st.integers(0, len(stream)), label="cut")
    ends = [sum(len(p) for p in packets[: k + 1]) for k in range(len(packets))]
    whole = [e for e, end in zip(events, ends) if end <= cut]
    receiver = Codec(245, 191)
    assert receiver.receive(stream[:cut], PEER) == whole
    receiver.flush()
    assert sum(receiver.drops.values()) == (0 if cut in [0, *ends] else 1)
    assert receiver.drops["handler_error"] == 0


@FUZZ
@given(st.lists(EVENTS, min_size=1, max_size=6), st.data())
def test_a_bit_flip_loses_only_the_flipped_packet_and_is_counted(events, data):
    sender = Codec(3, 1)
    packets = [sender.encode(e) for e in events]
    victim = data.draw(st.integers(0, len(packets) - 1), label="packet")
    bit = data.draw(st.integers(0, 8 * len(packets[victim]) - 1), label="bit")
    flipped = bytearray(packets[victim])
    flipped[bit // 8] ^= 1 << (bit % 8)
    packets[victim] = bytes(flipped)
    receiver = Codec(245, 191)
    decoded = receiver.receive(b"".join(packets), PEER)
    receiver.flush()
    assert decoded == events[:victim] + events[victim + 1 :]
    assert sum(receiver.drops.values()) >= 1
    assert receiver.drops["handler_error"] == 0


@FUZZ
@given(st.lists(EVENTS, min_size=1, max_size=4), st.data())
def test_bit_flips_in_signed_traffic_never_raise_or_forge(events, data):
    sender = Codec(3, 1, signing_key=KEY)
    packets = [bytearray(sender.encode(e)) for e in events]
    for _ in range(data.draw(st.integers(1, 3), label="flips")):
        victim = data.draw(st.integers(0, len(packets) - 1))
        bit = data.draw(st.integers(0, 8 * len(packets[victim]) - 1))
        packets[victim][bit // 8] ^= 1 << (bit % 8)
    receiver = Codec(245, 191, signing_key=KEY)
    decoded = receiver.receive(b"".join(packets), PEER)
    receiver.flush()
    assert receiver.drops["handler_error"] == 0
    genuine = {dataclasses.replace(e, signed=True) if isinstance(e, SECURED) else e for e in events}
    for event in decoded:
        assert isinstance(event, Refused) or event in genuine


@FUZZ
@given(ints(32), ints(32, True), ints(32, True), ints(32, True), ints(32, True), ints(16, True),
       ints(16, True), ints(16, True), ints(16), st.integers(0, 255))
def test_fast_path_decodes_every_position_as_pymavlink_does(boot_ms, lat, lon, alt, rel, vx, vy, vz, hdg, sysid):
    """The one-struct fast path (unsigned MAVLink 2) against pymavlink's own parse_buffer,
    over the whole range of every field, impossible values included."""
    fields = (boot_ms, lat, lon, alt, rel, vx, vy, vz, hdg)
    message = dialect.MAVLink_global_position_int_message(*fields)
    v2 = message.pack(dialect.MAVLink(None, sysid, 1))
    v1 = message.pack(dialect.MAVLink(None, sysid, 1), force_mavlink1=True)
    (theirs,) = dialect.MAVLink(None).parse_buffer(v2)
    fast, slow = Codec(245, 191), Codec(245, 191)
    got, via_pymavlink = fast.receive(v2, PEER), slow.receive(v1, PEER)
    assert got == via_pymavlink
    assert fast.drops == slow.drops and fast.decoded == slow.decoded
    plausible = 1 <= sysid <= 254 and abs(lat) <= 900_000_000 and abs(lon) <= 1_800_000_000 \
        and -1_000_000 <= alt <= 50_000_000
    if plausible:
        assert got == [PositionReport(sysid, 1, theirs.time_boot_ms, theirs.lat, theirs.lon, theirs.alt,
                                      theirs.relative_alt, theirs.vx, theirs.vy, theirs.vz, theirs.hdg)]
    else:
        assert got == [] and fast.drops == {"impossible_value": 1}


# ---------------------------------------------------------------- tlog reader


@FUZZ
@given(st.binary(max_size=600))
def test_tlog_reader_on_random_bytes_reads_or_says_not_a_tlog(tmp_path_factory, blob):
    path = tmp_path_factory.getbasetemp() / "fuzz-random.tlog"
    path.write_bytes(blob)
    reader = read_tlog(path)
    try:
        records = list(reader)
    except TlogFormatError as exc:
        assert str(path) in str(exc)
        return
    assert reader.truncated in (0, 1)
    assert sum(8 + len(r.packet) for r in records) + reader.skipped_bytes <= len(blob)


def _tlog(path, packets) -> list[int]:
    """Write packets 1 ms apart; return each record's end offset."""
    ends, offset = [], 0
    with TlogWriter(path, autoflush=False) as log:
        for k, packet in enumerate(packets):
            log.write(packet, 1_760_000_000_000_000 + 1000 * k)
            offset += 8 + len(packet)
            ends.append(offset)
    return ends


@FUZZ
@given(st.lists(EVENTS, min_size=1, max_size=6), st.data())
def test_tlog_cut_anywhere_yields_every_whole_record(tmp_path_factory, events, data):
    sender = Codec(3, 1)
    packets = [sender.encode(e) for e in events]
    path = tmp_path_factory.getbasetemp() / "fuzz-cut.tlog"
    ends = _tlog(path, packets)
    cut = data.draw(st.integers(0, ends[-1]), label="cut")
    path.write_bytes(path.read_bytes()[:cut])
    reader = read_tlog(path)
    records = list(reader)
    assert [r.packet for r in records] == [p for p, end in zip(packets, ends) if end <= cut]
    assert reader.truncated == (0 if cut in [0, *ends] else 1)


@FUZZ
@given(st.lists(EVENTS, min_size=2, max_size=6), st.data())
def test_tlog_bit_flips_never_raise_past_the_first_record(tmp_path_factory, events, data):
    sender = Codec(3, 1)
    packets = [sender.encode(e) for e in events]
    path = tmp_path_factory.getbasetemp() / "fuzz-flip.tlog"
    ends = _tlog(path, packets)
    blob = bytearray(path.read_bytes())
    bit = data.draw(st.integers(8 * ends[0], 8 * len(blob) - 1), label="bit")  # first record intact
    blob[bit // 8] ^= 1 << (bit % 8)
    path.write_bytes(bytes(blob))
    reader = read_tlog(path)
    records = list(reader)
    assert records[0].packet == packets[0]
    # One flip corrupts one record's packet (the codec's CRC catches it) or its framing
    # (the reader resynchronises on the next record); never more than that one record.
    intact = [r.packet for r in records if r.packet in packets]
    assert len(intact) >= len(packets) - 1
    receiver = Codec(245, 191)
    for record in records:
        receiver.receive(record.packet, PEER)
    receiver.flush()
    assert receiver.drops["handler_error"] == 0
    assert sum(receiver.decoded.values()) >= len(packets) - 1


# ---------------------------------------------------------------- the MAVLink 1 length rule


V1_MESSAGES = sorted(m for m in dialect.mavlink_map if m < 256)


@FUZZ
@given(st.sampled_from(V1_MESSAGES), st.data(), st.booleans(), st.binary(max_size=40))
def test_the_v1_length_check_never_rejects_a_valid_frame(msgid, data, base_only, junk):
    """Every MAVLink 1 frame pymavlink packs (all fields), or the C library would (base fields
    only), of every v1 message of the dialect, with any field values, passes the fast length
    check and is framed, also behind junk; so does every MAVLink 2 frame."""
    from mavroute.link import _framing
    from mavroute.link._messages import CRC_EXTRAS, V1_LENGTHS

    cls = dialect.mavlink_map[msgid]
    payload = data.draw(st.binary(min_size=cls.unpacker.size, max_size=cls.unpacker.size))
    if base_only:
        payload = payload[: V1_LENGTHS[msgid][0]]
    body = bytes([len(payload), 0, 3, 1, msgid]) + payload
    frame = b"\xfe" + body + _framing.x25crc(body + bytes([CRC_EXTRAS[msgid]])).to_bytes(2, "little")
    table = _framing.CrcTable(CRC_EXTRAS, V1_LENGTHS)
    assert _framing.plausible_length(frame, 0, table)
    v2 = dialect.mavlink_map[msgid].unpacker  # a v2 frame of the same payload, trimmed
    trimmed = payload.rstrip(b"\x00") or b"\x00"
    head = bytes([len(trimmed), 0, 0, 0, 3, 1]) + msgid.to_bytes(3, "little")
    frame2 = b"\xfd" + head + trimmed + _framing.x25crc(head + trimmed + bytes([CRC_EXTRAS[msgid]])).to_bytes(2, "little")
    assert v2.size >= len(trimmed) and _framing.plausible_length(frame2, 0, table)
    frames: list = []
    _framing.parse(junk + frame + frame2, table, lambda *a: None, frames)
    assert [(f.msgid, f.payload) for f in frames[-2:]] == [(msgid, payload), (msgid, trimmed)]
