"""MAVLink 2 signing: the key file, the table of signing streams, verify and our timestamp.

Private to :mod:`mavroute.link`; :class:`~mavroute.link.codec.Codec` is the public face and
:func:`load_signing_key` is exported by it.

Signing (https://mavlink.io/en/guide/message_signing.html): a signed frame ends with a link
id, a 48-bit timestamp in 10 us units since 2015-01-01 and the first 48 bits of
SHA-256(key + frame up to the signature). Outgoing packets are signed by pymavlink's
``MAVLinkSigning`` (its ``timestamp`` is our clock). Incoming signatures are verified here,
before the stream timestamp is recorded, so a forged packet cannot move a stream's clock
(pymavlink records the timestamp first). The table of last timestamps per
``(sysid, compid, link_id)`` stream holds at most ``max_streams`` streams (the least recently
updated is forgotten; a forgotten stream is new again, so the age limit still refuses its
old packets).
"""

from __future__ import annotations

import hashlib
import hmac
from collections import OrderedDict
from os import PathLike
from pathlib import Path
from typing import Callable, Optional, Union

#: MAVLink signing timestamps count 10 us units from 2015-01-01T00:00:00Z.
SIGNING_EPOCH_UNIX_S = 1420070400
SIGNING_TICKS_PER_S = 100_000
#: Signing streams remembered by default (pymavlink's table has no bound).
MAX_STREAMS = 4096


def load_signing_key(path: Union[str, PathLike]) -> bytes:
    """Read a MAVLink 2 signing key from a file.

    A file of exactly 32 bytes is the raw key. Any other content is a passphrase: one
    trailing newline is stripped and the rest is hashed with SHA-256, as MAVProxy's
    ``signing setup PASSPHRASE`` does.

    Parameters
    ----------
    path : str or path-like
        The key file.

    Returns
    -------
    bytes
        The 32-byte secret key.

    Raises
    ------
    ValueError
        If the file cannot be read or holds no passphrase; the message names the file.

    Examples
    --------
    >>> import tempfile, os
    >>> with tempfile.NamedTemporaryFile("w", delete=False) as f:
    ...     _ = f.write("swarm secret\\n")
    >>> load_signing_key(f.name) == hashlib.sha256(b"swarm secret").digest()
    True
    >>> os.unlink(f.name)
    """
    key_path = Path(path)
    try:
        data = key_path.read_bytes()
    except OSError as exc:
        raise ValueError(f"signing key file {key_path}: cannot read it ({exc.strerror or exc})") from exc
    if len(data) == 32:
        return data
    if data.endswith(b"\n"):
        data = data[:-1]
    if not data:
        raise ValueError(f"signing key file {key_path} is empty: give a 32-byte key or a passphrase")
    return hashlib.sha256(data).digest()


class Signing:
    """The signing state of one codec: key, stream table, and our own timestamp.

    Parameters
    ----------
    key : bytes or None
        The 32-byte key; None for a codec that neither signs nor verifies (the stream table
        is still kept, so a saved state survives a run without a key).
    outgoing : pymavlink ``MAVLinkSigning``
        The packer's signing object: its ``timestamp`` is our clock, and with a key it signs.
    link_id : int
        Our signing link id (0..255).
    clock : callable
        UNIX time in seconds.
    max_stream_age_s : float or None
        A new stream's first timestamp older than this is refused as ``replayed``.
    max_streams : int
        Most streams whose last timestamp is kept.
    """

    def __init__(self, key: Optional[bytes], outgoing, link_id: int, clock: Callable[[], float],
                 max_stream_age_s: Optional[float], max_streams: int) -> None:
        self.key = key
        self.max_streams = max_streams
        self._outgoing = outgoing
        self._clock = clock
        self._max_age_ticks = None if max_stream_age_s is None else int(max_stream_age_s * SIGNING_TICKS_PER_S)
        self._streams: OrderedDict[tuple[int, int, int], int] = OrderedDict()
        if key is not None:
            outgoing.secret_key = key
            outgoing.link_id = link_id
            outgoing.sign_outgoing = True
            outgoing.timestamp = self.now_ticks()

    @property
    def stream_count(self) -> int:
        """Number of streams whose last timestamp is kept."""
        return len(self._streams)

    def now_ticks(self) -> int:
        """The clock as a MAVLink signing timestamp (10 us units since 2015-01-01)."""
        return int((self._clock() - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S)

    def verify(self, frame: bytes, sysid: int, compid: int) -> Optional[str]:
        """Check a signed frame; return None when accepted, else the drop reason.

        The signature is checked first and the stream timestamp is recorded only for a
        good signature, so forged packets cannot lock a stream out.

        Returns
        -------
        None or str
            None, ``"bad_signature"`` or ``"replayed"`` (not newer than the stream's last
            timestamp, or a new stream older than the age limit).
        """
        link_id = frame[-13]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        expected = hashlib.sha256(self.key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            return "bad_signature"
        stream = (sysid, compid, link_id)
        streams = self._streams
        last = streams.get(stream)
        if last is None:
            max_age = self._max_age_ticks
            if max_age is not None and timestamp + max_age < self.now_ticks():
                return "replayed"
        elif timestamp <= last:
            return "replayed"
        streams[stream] = timestamp
        streams.move_to_end(stream)
        if len(streams) > self.max_streams:
            streams.popitem(last=False)
        if timestamp > self._outgoing.timestamp:  # the spec: our clock never lags a good peer's
            self._outgoing.timestamp = timestamp
        return None

    def stamp_outgoing(self) -> None:
        """Before packing a signed packet: our timestamp is at least the clock's."""
        outgoing = self._outgoing
        outgoing.timestamp = max(outgoing.timestamp, self.now_ticks())

    def state(self) -> dict:
        """Our timestamp and every stream's last one, as plain JSON-able data.

        Returns ``{"timestamp": int, "streams": [[sysid, compid, link_id, timestamp], ...]}``
        (least recently updated stream first); timestamp 0 without a key.
        """
        streams = [[*stream, ts] for stream, ts in self._streams.items()]
        return {"timestamp": self._outgoing.timestamp if self.key else 0, "streams": streams}

    def restore(self, state: dict) -> None:
        """Load :meth:`state` output saved before a restart.

        A stream keeps the newer of its saved and current timestamps; our own timestamp never
        goes back.

        Raises
        ------
        ValueError
            For a malformed entry, before anything is loaded.
        """
        entries = [tuple(int(v) for v in entry) for entry in state.get("streams", ())]
        if any(len(entry) != 4 for entry in entries):
            raise ValueError("signing state: a stream is not [sysid, compid, link_id, timestamp]")
        timestamp_now = int(state.get("timestamp", 0))
        streams = self._streams
        for sysid, compid, link_id, timestamp in entries:
            stream = (sysid, compid, link_id)
            streams[stream] = max(timestamp, streams.get(stream, 0))
            streams.move_to_end(stream)
        while len(streams) > self.max_streams:
            streams.popitem(last=False)
        if self.key is not None:
            self._outgoing.timestamp = max(self._outgoing.timestamp, timestamp_now)
