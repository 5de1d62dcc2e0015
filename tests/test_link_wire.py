"""The frame layout's one rule: a frame's length from its header."""

from mavroute.link import dialect
from mavroute.link.codec import Codec
from mavroute.link.events import PositionReport, RouteUpdate
from mavroute.link.wire import MAX_FRAME_LEN, frame_length, split_frames


def packets() -> list[bytes]:
    """MAVLink 2 unsigned, MAVLink 2 signed, MAVLink 1."""
    v1 = dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(dialect.MAVLink(None, 3, 1),
                                                                   force_mavlink1=True)
    return [Codec(3, 1).encode(PositionReport(3, 1, 0, 473977420, 85455940, 488000)),
            Codec(245, 191, signing_key=bytes(32)).encode(RouteUpdate(3, 0, 9, 4, 2, 1000, 1)),
            v1]


def test_frame_length_reads_v1_v2_and_signed_headers_anywhere_in_the_data():
    for packet in packets():
        assert frame_length(packet) == len(packet)
        assert frame_length(b"junk" + packet, 4) == len(packet)


def test_a_cut_header_is_0_and_no_frame_is_minus_1():
    assert frame_length(b"") == 0 and frame_length(b"\xfd") == 0 and frame_length(b"\xfd\x09") == 0
    assert frame_length(b"\xfe") == 0 and frame_length(b"\xfe\x09", 2) == 0
    assert frame_length(b"xyz") == -1
    for iflags in (0x02, 0x80, 0x03):
        assert frame_length(bytes([0xFD, 9, iflags])) == -1


def test_the_longest_frame_is_signed_with_255_payload_bytes():
    assert frame_length(bytes([0xFD, 255, 0x01])) == MAX_FRAME_LEN == 280


def test_a_datagram_splits_into_its_frames_up_to_the_first_bytes_that_are_none():
    """The service's tlog recorder splits each datagram with the same rule: signed, unsigned
    and MAVLink 1 frames back to back; the split stops at garbage, a cut frame or an unknown
    incompat flag, and says the rest was not recorded."""
    frames = packets()
    assert split_frames(b"".join(frames)) == (frames, True)
    unknown_flag = bytearray(frames[0])
    unknown_flag[2] = 0x02
    for tail in (b"\x00\x01", frames[1][:-1], bytes(unknown_flag)):
        assert split_frames(b"".join(frames) + tail) == (frames, False)
    assert split_frames(b"x" + frames[0]) == ([], False)
