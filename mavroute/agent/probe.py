"""Light probes to the next hops: a UDP echo between agents, sans-IO.

Each agent answers probes on its plan address (:data:`PROBE_PORT`) and sends one probe every
``period_s`` to every UAV it uses as a next hop. A probe crosses the radio link itself (the
driver sends it out of the interface that reaches the neighbour), so it waits in the same
queues as the forwarded traffic. The reply comes back over the same link; half the round
trip is the one-way estimate reported as ROUTE_HOP_REPORT ``delay_us``, and a probe with no
reply within ``timeout_s`` is reported ``lost``. A destroyed neighbour, whose agent no longer
runs, answers nothing: its probes are lost, as its forwarding is.

Wire format, 18 bytes: ``b"MRP1"``, kind (0 request, 1 reply), the requester's sysid, the
probe seq (uint32) and the requester's send time (uint64 ns), all little-endian.

Examples
--------
>>> p = Prober(sysid=1, period_s=0.5, timeout_s=1.0)
>>> [(hop, len(data)) for hop, data in p.due([2], now=10.0)]
[(2, 18)]
>>> reply = echo_reply(p_sent := p.due([2], now=10.5)[0][1])
>>> p.receive(reply, now=10.54)
Sample(next_hop=2, delay_s=0.02, lost=False)
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

PROBE_PORT = 14579
"""UDP port every agent answers probes on, on its plan address."""
MAGIC = b"MRP1"
_FORMAT = struct.Struct("<4sBBIQ")
REQUEST, REPLY = 0, 1


@dataclass(frozen=True, slots=True)
class Sample:
    """One probe's outcome: half its round trip to ``next_hop``, or lost."""

    next_hop: int
    delay_s: float
    lost: bool


def echo_reply(datagram: bytes) -> bytes | None:
    """The reply to a probe request, or None when ``datagram`` is not one."""
    try:
        magic, kind, sysid, seq, sent_ns = _FORMAT.unpack(datagram)
    except struct.error:
        return None
    if magic != MAGIC or kind != REQUEST:
        return None
    return _FORMAT.pack(MAGIC, REPLY, sysid, seq, sent_ns)


class Prober:
    """The probes of one agent: what is due, what came back, what was lost.

    Parameters
    ----------
    sysid : int
        Ours; a reply to another requester is not ours.
    period_s : float
        One probe per next hop this often.
    timeout_s : float
        A probe with no reply this long after it was sent is lost.
    """

    def __init__(self, sysid: int, period_s: float = 0.5, timeout_s: float = 1.0) -> None:
        if not period_s > 0 or not timeout_s > 0:
            raise ValueError("period_s and timeout_s must be > 0")
        self.sysid = sysid
        self.period_s = period_s
        self.timeout_s = timeout_s
        self._seq = 0
        self._next_due: dict[int, float] = {}
        self._outstanding: dict[int, tuple[int, float]] = {}  # seq -> (next hop, sent at)
        self.bad_replies = 0
        """Datagrams on the probe port that were neither a request nor a reply of ours."""

    def due(self, next_hops, now: float) -> list[tuple[int, bytes]]:
        """Probe requests due now, as (next hop, datagram); forgets hops no longer used."""
        hops = set(next_hops)
        for hop in list(self._next_due):
            if hop not in hops:
                del self._next_due[hop]
        out = []
        for hop in sorted(hops):
            if now >= self._next_due.get(hop, now):
                self._next_due[hop] = now + self.period_s
                self._seq = (self._seq + 1) & 0xFFFFFFFF
                self._outstanding[self._seq] = (hop, now)
                out.append((hop, _FORMAT.pack(MAGIC, REQUEST, self.sysid, self._seq,
                                              round(now * 1e9) & 0xFFFFFFFFFFFFFFFF)))
        return out

    def receive(self, datagram: bytes, now: float) -> Sample | None:
        """The sample a reply gives, or None (not a reply of ours, or too late)."""
        try:
            magic, kind, sysid, seq, _sent_ns = _FORMAT.unpack(datagram)
        except struct.error:
            self.bad_replies += 1
            return None
        if magic != MAGIC or kind != REPLY or sysid != self.sysid:
            self.bad_replies += 1
            return None
        sent = self._outstanding.pop(seq, None)
        if sent is None:  # already counted lost, or never ours
            return None
        hop, sent_s = sent
        return Sample(hop, round((now - sent_s) / 2, 9), False)

    def expire(self, now: float) -> list[Sample]:
        """The probes whose reply is overdue: each a lost sample."""
        lost = [seq for seq, (_, sent_s) in self._outstanding.items()
                if now - sent_s >= self.timeout_s]
        return [Sample(self._outstanding.pop(seq)[0], 0.0, True) for seq in lost]
