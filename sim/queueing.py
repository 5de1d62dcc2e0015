"""What waits at a UAV: one FIFO packet queue and one transmitter per UAV, sans-IO.

A packet that reaches a UAV (or is created there) is given its next hop at once and joins the
UAV's single FIFO queue. The transmitter sends the head packet; its service time is the
transmission time of the hop it takes, ``8 l_p / R_ij`` (eq. (4), (5)), so a UAV that forwards
several flows delays every one of them: the setting of Boyan and Littman (1993). The queue
knows its unfinished work in seconds (the rest of the packet in service plus the service times
of those waiting), which is the true queueing delay a new packet would see.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field


@dataclass(slots=True, eq=False)
class Packet:
    """One data packet of the field world. Times are simulation seconds."""

    packet_id: int
    source: int
    destination: int
    created_s: float
    optimum_s: float = float("nan")
    """Dijkstra's delay on the true state at ``created_s`` (nan when not tracked)."""
    zero_load_optimum_s: float = float("nan")
    """The same with every queue empty (nan when not tracked)."""
    path: list[int] = field(default_factory=list)
    next_hop: int | None = None
    enqueued_s: float = 0.0
    """When it joined the queue of the UAV it is at."""
    started_s: float = 0.0
    """When that UAV began to send it."""
    service_s: float = 0.0
    """Transmission time of the hop it is queued for."""
    held_until_s: float | None = None
    """While the UAV it is at keeps it aside for want of a next hop: until when."""


class NodeQueue:
    """The FIFO queue and transmitter of one UAV.

    Examples
    --------
    >>> q = NodeQueue()
    >>> q.push(Packet(0, 0, 1, 0.0, service_s=2.0), now_s=0.0)
    True
    >>> head = q.start(now_s=0.0)
    >>> q.push(Packet(1, 0, 1, 0.5, service_s=2.0), now_s=0.5)
    True
    >>> q.queue_packets, q.work_s(now_s=1.5)   # 0.5 s left of the first, 2 s of the second
    (2, 2.5)
    """

    __slots__ = ("waiting", "in_service", "busy_until_s", "limit_packets", "_waiting_work_s")

    def __init__(self, limit_packets: int | None = None):
        self.waiting: deque[Packet] = deque()
        self.in_service: Packet | None = None
        self.busy_until_s = 0.0
        self.limit_packets = limit_packets
        self._waiting_work_s = 0.0

    @property
    def queue_packets(self) -> int:
        """eta: packets at this UAV, the one being sent included."""
        return len(self.waiting) + (self.in_service is not None)

    def work_s(self, now_s: float) -> float:
        """Unfinished work: seconds until everything queued here now has been sent."""
        rest = max(0.0, self.busy_until_s - now_s) if self.in_service is not None else 0.0
        return rest + max(0.0, self._waiting_work_s)

    def push(self, packet: Packet, now_s: float) -> bool:
        """Queue ``packet``; False (not queued) when the queue is full."""
        if self.limit_packets is not None and self.queue_packets >= self.limit_packets:
            return False
        packet.enqueued_s = now_s
        self.waiting.append(packet)
        self._waiting_work_s += packet.service_s
        return True

    def head(self) -> Packet | None:
        """The packet that would be sent next, when the transmitter is free; else None."""
        if self.in_service is not None or not self.waiting:
            return None
        return self.waiting[0]

    def pop_head(self) -> Packet:
        """Remove the head packet without sending it (it is dropped)."""
        packet = self.waiting.popleft()
        self._waiting_work_s = self._waiting_work_s - packet.service_s if self.waiting else 0.0
        return packet

    def start(self, now_s: float) -> Packet | None:
        """Put the head packet on the air for its ``service_s``; None when idle or sending.

        Set the head's ``service_s`` before (the link may have changed since it was queued).
        """
        if self.head() is None:
            return None
        packet = self.pop_head()
        packet.started_s = now_s
        self.in_service = packet
        self.busy_until_s = now_s + packet.service_s
        return packet

    def reprice_head(self, service_s: float) -> None:
        """Change the head packet's service time (its hop or the link's rate changed)."""
        packet = self.waiting[0]
        self._waiting_work_s += service_s - packet.service_s
        packet.service_s = service_s

    def finish(self) -> Packet:
        """Take the packet whose transmission just ended off the transmitter."""
        packet = self.in_service
        if packet is None:
            raise RuntimeError("finish() with nothing in service")
        self.in_service = None
        return packet

    def clear(self) -> list[Packet]:
        """Empty the queue (the UAV is gone); returns the packets that were in it."""
        packets = list(self.waiting) + ([self.in_service] if self.in_service else [])
        self.waiting.clear()
        self.in_service = None
        self._waiting_work_s = 0.0
        return packets
