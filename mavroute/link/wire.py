"""MAVLink's frame layout: start bytes, header lengths, and a frame's length from its header.

The one place that says how long a frame is. The framing (:mod:`mavroute.link._framing`),
the tlog reader and writer (:mod:`mavroute.link.tlog`) and the service's tlog recorder all
ask :func:`frame_length`, so they agree on every header, a signed one or one with unknown
incompat flags included.

A frame starts with ``0xFE`` (MAVLink 1) or ``0xFD`` (MAVLink 2)::

    MAVLink 1: FE len seq sysid compid msgid               payload crc(2)
    MAVLink 2: FD len iflags cflags seq sysid compid msgid(3) payload crc(2) [signature(13)]

A MAVLink 2 frame with the incompat flag "signed" (``0x01``) carries a 13-byte signature;
a receiver must drop a frame with any other incompat flag, since it cannot know its layout.
"""

from __future__ import annotations

STX_V1 = 0xFE
STX_V2 = 0xFD
IFLAG_SIGNED = 0x01
"""The only MAVLink 2 incompat flag: a 13-byte signature follows the CRC."""
SIGNATURE_LEN = 13
HEADER_LEN_V1 = 6
HEADER_LEN_V2 = 10
CRC_LEN = 2
MAX_FRAME_LEN = HEADER_LEN_V2 + 255 + CRC_LEN + SIGNATURE_LEN
"""The longest frame (MAVLink 2, 255 payload bytes, signed): 280 bytes."""


def frame_length(data: bytes, i: int = 0) -> int:
    """Length of the frame that starts at ``data[i]``, from its header.

    Parameters
    ----------
    data : bytes
        Holds the frame's start byte at ``i`` (the rest of the header may be cut off).
    i : int
        Where the start byte is.

    Returns
    -------
    int
        The whole frame's length (header, payload, CRC and any signature); 0 when the bytes
        up to the length byte (MAVLink 1) or the incompat flags (MAVLink 2) are not all in
        ``data`` yet (``i`` at or past its end included); -1 when ``data[i]`` starts no frame: it is not a start byte, or it is
        a MAVLink 2 header with an incompat flag other than "signed".

    Examples
    --------
    >>> heartbeat = bytes.fromhex("fd090000000301000000040000000203000303877b")
    >>> frame_length(heartbeat), len(heartbeat)
    (21, 21)
    >>> frame_length(b"\\xfd\\x09"), frame_length(b"\\xfd\\x09\\x02"), frame_length(b"x")
    (0, -1, -1)
    >>> frame_length(b"\\xfe\\x09")  # MAVLink 1: 6-byte header, 9 bytes, CRC
    17
    """
    if i >= len(data):
        return 0
    stx = data[i]
    if stx == STX_V2:
        if len(data) - i < 3:
            return 0
        iflags = data[i + 2]
        if iflags & ~IFLAG_SIGNED:
            return -1
        return HEADER_LEN_V2 + CRC_LEN + data[i + 1] + (SIGNATURE_LEN if iflags else 0)
    if stx == STX_V1:
        return HEADER_LEN_V1 + CRC_LEN + data[i + 1] if len(data) - i >= 2 else 0
    return -1


def split_frames(data: bytes) -> tuple[list[bytes], bool]:
    """The whole frames ``data`` holds back to back from its start (a datagram of packets, as
    a tlog records them), and whether they are all of it.

    The split stops at the first bytes that start no frame or a frame cut short: a tlog
    record holds one packet, so those bytes cannot be recorded (False).

    Examples
    --------
    >>> heartbeat = bytes.fromhex("fd090000000301000000040000000203000303877b")
    >>> split_frames(heartbeat * 2) == ([heartbeat, heartbeat], True)
    True
    >>> split_frames(heartbeat + b"junk") == ([heartbeat], False)
    True
    >>> split_frames(heartbeat[:-1]), split_frames(b"")
    (([], False), ([], True))
    """
    frames = []
    i, n = 0, len(data)
    while i < n:
        length = frame_length(data, i)
        if length <= 0 or i + length > n:
            return frames, False
        frames.append(data[i:i + length])
        i += length
    return frames, True
