"""Framing works in time linear in the datagram's length, counted without a clock.

The work is counted by wrapping the two things that cost per byte: the CRC (every checksum
goes through ``_framing.crc16``) and the search for the next start byte (``_Starts.next`` of
the look-ahead, and the main loop's own ``data.find``, counted on a ``bytes`` subclass; each
search must run forward only; the look-aheads for known messages and the inner loop's search
for MAVLink 2 starts use regular expressions from positions that only grow). Wall-clock speed
is measured by tools/bench (the worst-case/valid ratio), not asserted here.
"""

from __future__ import annotations

import random
from collections import Counter

import pytest

from mavroute.link import _framing, _messages
from mavroute.link.codec import Codec
from mavroute.link.events import PositionReport, QueueReport

PEER = ("127.0.0.1", 14551)
SIZE = 65_507  # the largest UDP datagram over IPv4
POS = PositionReport(3, 1, 1000, 473977420, 85455940, 488000)


def _bad_crc(packet: bytes) -> bytes:
    return packet[:-2] + bytes([packet[-2] ^ 0xFF, packet[-1]])


def _adversarial() -> dict[str, bytes]:
    sender = Codec(3, 1)
    position = sender.encode(POS)
    rng = random.Random(8)
    patterns = {
        "0xFE 0xF1 (issue 9)": bytes([0xFE, 0xF1]),
        "0xFD run": b"\xfd",
        "0xFE run": b"\xfe",
        "0xFD 0xFD 0 0": bytes([0xFD, 0xFD, 0, 0]),
        "v2 header claiming 255 bytes": bytes([0xFD, 0xFF, 0x00]),
        "v1 HEARTBEAT headers, bad CRCs": bytes([0xFE, 0x00]),
        "v1 long known headers, bad CRCs": bytes([0xFE, 0x94]),
        "v1 GLOBAL_POSITION_INT headers, bad CRCs": bytes([0xFE, 0x21]),
        "valid v2 headers, bad CRCs": _bad_crc(position),
        "packets each cut by the next": position[:-5],
        "bad CRC inside a bad CRC": _bad_crc(position)[:20] + _bad_crc(position),
    }
    inputs = {name: (pattern * (SIZE // len(pattern) + 1))[:SIZE] for name, pattern in patterns.items()}
    inputs["random bytes"] = rng.randbytes(SIZE)
    inputs["random start bytes and lengths"] = bytes(rng.choice((0xFD, 0xFE, 0x00, 0x01, 0xFF, 0x21)) for _ in range(SIZE))
    valid = b"".join(sender.encode(QueueReport(3, 1, k, 1)) for k in range(SIZE // 21 + 1))
    inputs["valid packets"] = valid[:SIZE]
    return inputs


class Work:
    """Counts CRC calls, CRC bytes, start-byte searches and the bytes those searches read."""

    def __init__(self, monkeypatch) -> None:
        self.counts: Counter[str] = Counter()
        crc16 = _framing.crc16
        next_start = _framing._Starts.next

        def counting_crc16(data: bytes, register: int) -> int:
            self.counts["crc_calls"] += 1
            self.counts["crc_bytes"] += len(data)
            return crc16(data, register)

        last_start: dict[int, tuple] = {}  # id -> (the object, kept so its id is not reused; start)

        def counting_next(starts, start: int) -> int:
            assert start >= last_start.get(id(starts), (None, 0))[1], "a start-byte search went backwards"
            last_start[id(starts)] = (starts, start)
            before = (starts.v1, starts.v2)
            hit = next_start(starts, start)
            self.counts["searches"] += 1
            for old, new in zip(before, (starts.v1, starts.v2)):
                if new != old:  # a bytes.find ran from start to new
                    self.counts["searched_bytes"] += new - start
            return hit

        monkeypatch.setattr(_framing, "crc16", counting_crc16)
        monkeypatch.setattr(_framing._Starts, "next", counting_next)


@pytest.mark.parametrize("name", list(_adversarial()))
def test_work_is_linear_in_the_datagram_length(monkeypatch, name):
    data = _adversarial()[name]
    work = Work(monkeypatch)
    codec = Codec(245, 191)
    codec.receive(data, PEER)
    codec.flush()
    n = len(data)
    counts = work.counts
    # Each candidate start is checked at most once by the main loop and once by each of the
    # two look-aheads; each search for a start byte reads forward only (per search object:
    # one for the main loop and one per look-ahead, two start bytes each).
    assert counts["crc_calls"] <= 3 * n, counts
    assert counts["searches"] <= 3 * n, counts
    assert counts["searched_bytes"] <= 3 * 2 * n, counts
    assert counts["crc_bytes"] <= 3 * 280 * n, counts  # at most one frame (280 bytes) per check
    assert codec.drops["handler_error"] == 0


class _CountingBytes(bytes):
    """bytes whose ``find`` counts its calls and the bytes each reads, and checks that the
    searches for one start byte only run forward."""

    def find(self, sub, start=0, *args):
        hit = bytes.find(self, sub, start, *args)
        last = self.last.get(sub, 0)
        assert start >= last, f"a search for {sub!r} went backwards ({start} < {last})"
        self.last[sub] = start
        self.counts["finds"] += 1
        self.counts["found_bytes"] += (hit if hit >= 0 else len(self)) - start
        return hit


@pytest.mark.parametrize("name", list(_adversarial()))
def test_the_main_loop_searches_forward_only_and_reads_each_byte_a_bounded_number_of_times(name):
    data = _CountingBytes(_adversarial()[name])
    data.last, data.counts = {}, Counter()
    frames: list = []
    table = _framing.CrcTable(_messages.CRC_EXTRAS, _messages.V1_LENGTHS)
    _framing.parse(data, table, lambda *a: None, frames)
    n = len(data)
    assert data.counts["finds"] <= 2 * n, data.counts
    assert data.counts["found_bytes"] <= 2 * n, data.counts  # one pass per start byte


def test_the_work_of_a_resync_grows_linearly_not_quadratically(monkeypatch):
    """Doubling the issue-9 datagram doubles the work (the old resync grew with the square)."""
    work = Work(monkeypatch)
    totals = []
    for size in (2_000, 4_000, 8_000):
        work.counts.clear()
        Codec(245, 191).receive(bytes([0xFE, 0xF1]) * (size // 2), PEER)
        totals.append(work.counts["searches"] + work.counts["crc_calls"] + work.counts["searched_bytes"])
    assert totals[1] <= 2.2 * totals[0] and totals[2] <= 2.2 * totals[1], totals


def test_linear_resync_counts_drops_as_before():
    """The lookups changed, not the counting: one drop per run of garbage, every packet kept."""
    sender = Codec(3, 1)
    packets = [sender.encode(QueueReport(3, 1, k, 1)) for k in range(3)]
    junk = bytes([0xFE, 0xF1]) * 700
    codec = Codec(245, 191)
    events = codec.receive(packets[0] + junk + packets[1] + junk + packets[2], PEER)
    assert events == [QueueReport(3, 1, k, 1) for k in range(3)]
    assert codec.drops == {"not_mavlink": 2}


def test_starts_finds_each_start_byte_in_order():
    data = b"\x00\xfe\x00\xfd\xfd\x00"
    starts = _framing._Starts(data)
    assert [starts.next(k) for k in range(7)] == [1, 1, 3, 3, 4, 6, 6]


# ---------------------------------------------------------------- MAVLink 1 length rule


def _v1_frame(msgid: int, payload: bytes, sysid: int = 3, compid: int = 1, seq: int = 0) -> bytes:
    """A MAVLink 1 frame with a correct CRC, whatever its length."""
    from mavroute.link._messages import CRC_EXTRAS

    body = bytes([len(payload), seq, sysid, compid, msgid]) + payload
    crc = _framing.x25crc(body + bytes([CRC_EXTRAS[msgid]]))
    return b"\xfe" + body + crc.to_bytes(2, "little")


def test_v1_lengths_are_the_base_and_full_payloads():
    from mavroute.link._messages import V1_LENGTHS

    # HEARTBEAT and GLOBAL_POSITION_INT have no extensions; AUTOPILOT_VERSION's uid2 is one,
    # GPS_RAW_INT's alt_ellipsoid to yaw are.
    assert V1_LENGTHS == {0: (9, 9), 24: (30, 52), 33: (28, 28), 148: (60, 78)}


def test_a_v1_frame_of_a_length_its_message_cannot_have_is_a_counted_bad_length_drop():
    from mavroute.link import dialect

    message = dialect.MAVLink_global_position_int_message(POS.time_boot_ms, POS.lat_e7, POS.lon_e7, POS.alt_mm,
                                                          0, 0, 0, 0, 65535)
    good = message.pack(dialect.MAVLink(None, 3, 1), force_mavlink1=True)
    short = _v1_frame(33, good[6:-2][:20])  # a correct CRC over 20 bytes: not a GLOBAL_POSITION_INT
    long = _v1_frame(33, good[6:-2] + bytes(4))
    for bad in (short, long):
        codec = Codec(245, 191)
        assert codec.receive(bad + good, PEER) == [POS]
        assert codec.drops == {"bad_length": 1}


def test_bad_length_is_decided_before_any_crc(monkeypatch):
    work = Work(monkeypatch)
    codec = Codec(245, 191)
    codec.receive(bytes([0xFE, 0x94]) * 5000, PEER)  # AUTOPILOT_VERSION claiming 148 bytes
    assert codec.drops == {"bad_length": 1} and work.counts["crc_calls"] == 0


def test_v1_autopilot_version_passes_with_and_without_its_extension():
    from mavroute.link import dialect

    message = dialect.MAVLink_autopilot_version_message(1, 2, 3, 4, 5, [1] * 8, [2] * 8, [3] * 8, 6, 7, 8, [9] * 18)
    full = message.pack(dialect.MAVLink(None, 3, 1), force_mavlink1=True)
    assert full[1] == 78
    base = _v1_frame(148, full[6:-2][:60])  # as the C library sends it: no extension
    codec = Codec(245, 191)
    codec.receive(full + base, PEER)
    assert codec.drops == {"unhandled_message": 2}  # both framed; AUTOPILOT_VERSION is not an event
