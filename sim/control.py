"""What control traffic costs in the field world: a lossy, late control channel and hellos, sans-IO.

Every routing mode's control messages (a push, an attack notice and its ACK, QUEUE_STATUS, a
hop report, a hello, a link-state flood, a Q-routing reply) cross :class:`ControlChannel`: each
transmission arrives ``latency_s`` plus a uniform ``[0, jitter_s)`` later, or is lost with
probability ``loss``. The choice made here: control messages use **a separate control channel**
(a second radio channel or the telemetry link), not the data queues, so they neither wait
behind data packets nor delay them; the same channel, with the same numbers, carries the
messages of every mode. A flood crosses it once per hop.

Position fixes are not control messages of a mode: they are the world's telemetry
(:class:`sim.world.FieldConfig`), already noisy, late and lossy, the same for every mode.

:class:`Hellos` is neighbour sensing for the distributed modes (link state, Q-routing): every
UAV broadcasts a hello every ``interval_s`` with the jitter of RFC 5148 (each interval shortened
by a uniform draw in ``[0, max_jitter_s]``, default ``interval_s / 4``, and a random first
phase), each radio neighbour hears it over the control channel, and a neighbour is dropped when
no hello was heard from it for ``hold_s`` (RFC 3626's NEIGHB_HOLD_TIME, 3 hello intervals).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

OLSR_PACKET_HEADER_BYTES = 4
OLSR_MESSAGE_HEADER_BYTES = 12
"""RFC 3626 Sec. 3.3-3.4 (IPv4): a packet header and, per message, a message header."""
ADDRESS_BYTES = 4
"""One IPv4 interface address in an OLSR message."""


def hello_bytes(neighbours: int) -> int:
    """Bytes of one OLSR HELLO listing ``neighbours`` addresses in one link-code block
    (RFC 3626 Sec. 6.1: packet and message headers, 4 B of HELLO header, 4 B of link message
    header, 4 B per address)."""
    return (OLSR_PACKET_HEADER_BYTES + OLSR_MESSAGE_HEADER_BYTES + 4 + 4
            + ADDRESS_BYTES * neighbours)


def advertisement_bytes(neighbours: int) -> int:
    """Bytes of one link-state advertisement as an OLSR TC message (RFC 3626 Sec. 9.1: headers,
    4 B of ANSN and reserved, 4 B per advertised neighbour) plus 4 B for the queue work it
    carries here."""
    return (OLSR_PACKET_HEADER_BYTES + OLSR_MESSAGE_HEADER_BYTES + 4
            + ADDRESS_BYTES * neighbours + 4)


Q_REPLY_BYTES = OLSR_PACKET_HEADER_BYTES + OLSR_MESSAGE_HEADER_BYTES + ADDRESS_BYTES + 4
"""A Q-routing reply: headers, the destination's address and the 4-byte estimate t."""


@lru_cache(maxsize=None)
def mavlink_bytes(kind: str) -> int:
    """Bytes of one unsigned MAVLink 2 frame of the service's dialect for a control message of
    ``kind`` (``fix``, ``queue``, ``push``, ``notice``, ``ack``), encoded by the project's codec
    with typical values (MAVLink 2 drops trailing zero bytes, so the size depends a little on
    the values): what a ground-station mode that does not encode its messages is billed."""
    from mavroute.link.codec import Codec
    from mavroute.link.events import AttackAck, AttackNotice, QueueReport, RouteUpdate

    from .telemetry import position_report

    event = {
        "fix": lambda: position_report(1, 1, 1000, (473977419, 85455938, 618000),
                                       (100.0, 200.0, 130.0), (1.0, 2.0, 0.0)),
        "queue": lambda: QueueReport(1, 1, 3, 51_200, 18_000),
        "push": lambda: RouteUpdate(2, 0, 3, 4, 2, 12_000, 7, 0, 1_700_000_000_000_000),
        "notice": lambda: AttackNotice(252, 1, 1_700_000_000_000_000, 7, 5, 1),
        "ack": lambda: AttackAck(252, 7, 5, 0),
    }[kind]()
    sender = (event.sysid, event.compid) if getattr(event, "sysid", 0) else (250, 190)
    return len(Codec(*sender).encode(event))


@dataclass(frozen=True, slots=True)
class ControlConfig:
    """Latency and loss of one control transmission (one air hop, or the ground link)."""

    latency_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0

    def __post_init__(self):
        if self.latency_s < 0 or self.jitter_s < 0 or not 0 <= self.loss < 1:
            raise ValueError("latency_s and jitter_s must be >= 0 and loss in [0, 1)")

    @property
    def free(self) -> bool:
        """No latency, no loss: a message is handled the instant it is sent."""
        return self.latency_s == 0 and self.jitter_s == 0 and self.loss == 0


class ControlChannel:
    """Carries control messages of one world (:attr:`sim.world.FieldWorld.control`).

    Parameters
    ----------
    world : FieldWorld
        Schedules the arrivals (``world.call_at``).
    config : ControlConfig
    rng : numpy.random.Generator
        The world's control stream: the loss and latency draws.

    Attributes
    ----------
    sent, lost : collections.Counter
        Transmissions by kind (a flood counts one per hop it crosses).
    bytes : collections.Counter
        Bytes on the air by kind: each billed transmission times its ``size_bytes``.
    """

    def __init__(self, world, config: ControlConfig, rng):
        self.world = world
        self.config = config
        self.rng = rng
        self.sent: Counter[str] = Counter()
        self.lost: Counter[str] = Counter()
        self.bytes: Counter[str] = Counter()

    def delay_s(self, hops: int = 1) -> float:
        """One draw of the time ``hops`` transmissions in a row take."""
        c = self.config
        if not c.jitter_s:
            return hops * c.latency_s
        return hops * c.latency_s + float(self.rng.random(hops).sum()) * c.jitter_s

    def send(self, kind: str, on_arrival: Callable[[float], None], hops: int = 1,
             count: int | None = None, size_bytes: int = 0) -> bool:
        """Send one message of ``kind``: ``on_arrival(t)`` runs when it arrives, unless lost.

        ``hops`` transmissions in a row (a flood's depth) each add latency and may lose it;
        ``count`` is how many transmissions to bill (default ``hops``), each of ``size_bytes``.
        With a free channel the callback runs now. Returns False when the message was lost.
        """
        c = self.config
        billed = hops if count is None else count
        self.sent[kind] += billed
        self.bytes[kind] += billed * size_bytes
        if c.free:
            on_arrival(self.world.now_s)
            return True
        if c.loss and self.rng.random() >= (1.0 - c.loss) ** hops:
            self.lost[kind] += 1
            return False
        self.world.call_at(self.world.now_s + self.delay_s(hops), on_arrival)
        return True

    @property
    def messages(self) -> int:
        return sum(self.sent.values())

    @property
    def total_bytes(self) -> int:
        return sum(self.bytes.values())


RFC3626_HOLD_INTERVALS = 3
"""NEIGHB_HOLD_TIME = 3 x HELLO_INTERVAL (RFC 3626, Sec. 18.3)."""


class Hellos:
    """Neighbour sensing by periodic hellos with RFC 5148 jitter and a hold time.

    Parameters
    ----------
    world : FieldWorld
    interval_s : float
        HELLO_INTERVAL.
    max_jitter_s : float, optional
        RFC 5148's MAXJITTER; default ``interval_s / 4``.
    hold_s : float, optional
        A neighbour silent this long is lost; default 3 intervals.
    first_s : float, optional
        When every UAV sends its first hello. Default: each UAV at its own uniform phase in
        ``[0, interval_s)``, drawn from the world's control stream.
    on_change : callable, optional
        ``on_change(uav, now_s)`` whenever ``uav``'s neighbour set changes.
    on_hello : callable, optional
        ``on_hello(uav, now_s)`` each time a live ``uav`` sends a hello.

    Examples
    --------
    >>> from sim.world import FieldWorld, FixedLinks
    >>> from sim.modes import ShortestPath
    >>> world = FieldWorld(FixedLinks(3, [(0, 1), (1, 2)]), ShortestPath())
    >>> hellos = Hellos(world, 1.0, max_jitter_s=0.0, first_s=0.0)
    >>> world.run_until(0.0); hellos.neighbours(1)
    (0, 2)
    >>> world.destroy(2); world.run_until(2.9); hellos.neighbours(1)
    (0, 2)
    >>> world.run_until(3.0); hellos.neighbours(1), hellos.sent
    ((0,), 9)
    """

    def __init__(self, world, interval_s: float, max_jitter_s: float | None = None,
                 hold_s: float | None = None, first_s: float | None = None,
                 on_change: Callable[[int, float], None] | None = None,
                 on_hello: Callable[[int, float], None] | None = None):
        if interval_s <= 0:
            raise ValueError(f"interval_s must be > 0, got {interval_s}")
        self.world = world
        self.interval_s = float(interval_s)
        self.max_jitter_s = interval_s / 4 if max_jitter_s is None else float(max_jitter_s)
        if not 0 <= self.max_jitter_s < interval_s:
            raise ValueError("max_jitter_s must be in [0, interval_s)")
        self.hold_s = RFC3626_HOLD_INTERVALS * interval_s if hold_s is None else float(hold_s)
        if self.hold_s <= 0:
            raise ValueError("hold_s must be > 0")
        self.on_change = on_change
        self.on_hello = on_hello
        n = world.n
        self.heard_s: list[dict[int, float]] = [{} for _ in range(n)]
        """heard_s[i][j]: when i last heard a hello of j (j is i's neighbour while held)."""
        self._sets: list[tuple[int, ...]] = [() for _ in range(n)]
        self.sent = 0
        rng = world.control_rng
        for uav in range(n):
            start = float(rng.random() * interval_s) if first_s is None else float(first_s)
            world.call_at(start, lambda t, u=uav: self._hello(u, t))

    def neighbours(self, uav: int) -> tuple[int, ...]:
        """The UAVs ``uav`` holds as neighbours now (sorted)."""
        return self._sets[uav]

    def _hello(self, uav: int, now_s: float) -> None:
        world = self.world
        if uav in world.links.down:
            return
        self.sent += 1
        world.control.sent["hello"] += 1            # one broadcast, heard by each neighbour
        world.control.bytes["hello"] += hello_bytes(len(self._sets[uav]))
        for j in world.neighbours(uav):
            world.control.send("hello", lambda t, i=j: self._heard(i, uav, t), count=0)
        if self.on_hello is not None:
            self.on_hello(uav, now_s)
        jitter = float(world.control_rng.random()) * self.max_jitter_s if self.max_jitter_s \
            else 0.0
        world.call_at(now_s + self.interval_s - jitter, lambda t: self._hello(uav, t))

    def _heard(self, uav: int, sender: int, now_s: float) -> None:
        if uav in self.world.links.down:
            return
        heard = self.heard_s[uav]
        new = sender not in heard
        heard[sender] = now_s
        self.world.call_at(now_s + self.hold_s, lambda t: self._expire(uav, sender, now_s, t))
        if new:
            self._changed(uav, now_s)

    def _expire(self, uav: int, sender: int, heard_at_s: float, now_s: float) -> None:
        heard = self.heard_s[uav]
        if heard.get(sender) == heard_at_s:
            del heard[sender]
            self._changed(uav, now_s)

    def _changed(self, uav: int, now_s: float) -> None:
        self._sets[uav] = tuple(sorted(self.heard_s[uav]))
        if self.on_change is not None:
            self.on_change(uav, now_s)
