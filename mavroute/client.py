"""A command-line client of a running service: send an attack notice or a flow change.

``mavroute notice`` and ``mavroute flow`` talk to ``mavroute serve`` over UDP as any MAVLink
component would. The exchange itself is sans-IO: :class:`NoticeExchange` decides what to send
and when, and reads the answers; :func:`send_notice` and :func:`send_flow` only drive it over
an ``udpout:`` endpoint of :mod:`mavroute.link.transport`.

A notice (ROUTE_ATTACK_NOTICE, 61501)
-------------------------------------
* Its ``seq`` is drawn at random (16 bits) for each notice, so that a client started again
  does not reuse the seq it sent a moment ago (a service may answer a reused seq DUPLICATE
  and apply nothing). Should that happen anyway, a DUPLICATE that answers the very first
  send (before any retry could have been applied) is a collision with an older notice: the
  notice is made again with a fresh seq, at most :data:`MAX_RENEWALS` times. A seq given by
  the caller is never changed.
* Its ``time_usec`` is the UNIX time at which the notice was made, in microseconds, fixed
  once: every retry is the same notice, same seq, same time_usec, same content. Only the
  MAVLink packet around it is new each time (packet sequence number and, with a key, a newer
  signing timestamp, without which the service would refuse the copy as replayed). The
  dialect lets the notice with the newest time_usec win per attacked UAV: with time_usec
  fixed, a retry is never a newer notice than its first copy, and a later command (a new
  notice) is newer than every earlier one.
* It is sent again until a ROUTE_ATTACK_ACK (61502) with the same seq and attacked_system
  arrives, after :data:`RETRY_DELAYS_S` and then every :data:`MAX_RETRY_DELAY_S`, until the
  timeout.

A flow change (ROUTE_FLOW, 61503)
---------------------------------
The dialect has no acknowledgement for it. :func:`send_flow` sends :data:`FLOW_COPIES` copies
:data:`FLOW_GAP_S` apart; adding or removing a flow twice changes nothing in the service.

With a signing key (:func:`mavroute.link.codec.load_signing_key`) every packet is signed, and
only ACKs correctly signed with that key count (an unsigned ACK is dropped and counted in
``dropped``).
"""

from __future__ import annotations

import asyncio
import secrets
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Optional

from .ids import NOTIFIER_SYSID
from .link.codec import Codec
from .link.events import (
    ACCEPTED,
    ACTION_ADD,
    DUPLICATE,
    REJECTED,
    STATE_ATTACKED,
    UNKNOWN_SYSTEM,
    AttackAck,
    AttackNotice,
    FlowRequest,
)

#: Default component id of the client: MAV_COMP_ID_MISSIONPLANNER, as a ground station uses.
NOTIFIER_COMPID = 190
#: Default time to wait for the ACK, in seconds.
DEFAULT_TIMEOUT_S = 5.0
#: Waits after the first sends of a notice; then every MAX_RETRY_DELAY_S.
RETRY_DELAYS_S = (0.2, 0.3, 0.4)
MAX_RETRY_DELAY_S = 0.5
#: Fresh seqs tried after DUPLICATE answers a first send (a seq collision).
MAX_RENEWALS = 3
#: ROUTE_FLOW has no ACK: this many copies, this far apart.
FLOW_COPIES = 3
FLOW_GAP_S = 0.1

#: ROUTE_ATTACK_ACK.result by name (enum MAVROUTE_ACK_RESULT).
RESULT_NAMES = {ACCEPTED: "ACCEPTED", DUPLICATE: "DUPLICATE", REJECTED: "REJECTED",
                UNKNOWN_SYSTEM: "UNKNOWN_SYSTEM"}
#: Results after which the notice holds in the service (exit 0).
SUCCESS_RESULTS = frozenset({"ACCEPTED", "DUPLICATE"})
TIMEOUT = "timeout"


def new_seq() -> int:
    """A random notice seq in 0..65535 (a restarted client does not repeat the last one)."""
    return secrets.randbelow(1 << 16)


def retry_delay_s(sends: int) -> float:
    """Seconds to wait for the ACK after the ``sends``-th send of a notice (1-based).

    Examples
    --------
    >>> [retry_delay_s(n) for n in range(1, 6)]
    [0.2, 0.3, 0.4, 0.5, 0.5]
    """
    if sends <= len(RETRY_DELAYS_S):
        return RETRY_DELAYS_S[sends - 1]
    return MAX_RETRY_DELAY_S


def state_name(state: int) -> str:
    """``"attacked"`` for state 1, ``"restored"`` for state 0 (ROUTE_ATTACK_NOTICE.state)."""
    return "attacked" if state == STATE_ATTACKED else "restored"


@dataclass(frozen=True)
class NoticeResult:
    """What became of one notice.

    ``result`` is the ACK's result name, or ``"timeout"``. ``rtt_s`` is the time from the
    latest send to the ACK (None on timeout); the ACK does not say which copy it answers, so
    after several sends it may answer an earlier one. ``dropped`` counts the replies the codec
    refused by reason (``unsigned``, ``bad_signature``, ...), ``send_errors`` the sends the
    OS refused by kind (``ConnectionRefusedError`` when nothing listens). ``renewed_seqs``
    are the seqs given up after a DUPLICATE to their first send (``seq`` is the last one).
    """

    to: str
    attacked_system: int
    state: str
    seq: int
    time_usec: int
    result: str
    sends: int
    rtt_s: Optional[float]
    elapsed_s: float
    dropped: dict = field(default_factory=dict)
    send_errors: dict = field(default_factory=dict)
    renewed_seqs: tuple = ()

    @property
    def ok(self) -> bool:
        """True when the service applied the notice (ACCEPTED) or had already (DUPLICATE)."""
        return self.result in SUCCESS_RESULTS

    def to_json(self) -> dict:
        return {"attacked_system": self.attacked_system, "state": self.state,
                "result": self.result, "sends": self.sends, "seq": self.seq,
                "time_usec": self.time_usec, "rtt_s": self.rtt_s,
                "elapsed_s": self.elapsed_s, "to": self.to, "dropped": dict(self.dropped),
                "send_errors": dict(self.send_errors), "renewed_seqs": list(self.renewed_seqs)}


class NoticeExchange:
    """One notice sent until acknowledged, without I/O: the caller owns the socket and clock.

    Parameters
    ----------
    codec : Codec
        Our codec (its sysid and compid are the sender's; with a key it signs and verifies).
    attacked_system : int
        The UAV sysid the notice is about (1..254).
    state : int
        1 attacked, 0 restored.
    seq : int
        The notice's seq (0..65535); the same for every retry.
    time_usec : int
        The notice's time (UNIX microseconds); the same for every retry.
    timeout_s : float
        Give up this long after the first send.
    renew_seq : callable or None
        Returns a fresh seq. When given, a DUPLICATE answering the first send of a seq (a
        collision with an older notice) makes the notice again with a fresh seq, at most
        :data:`MAX_RENEWALS` times; ``renewed`` lists the seqs given up.

    Examples
    --------
    >>> client, service = Codec(250, 190), Codec(245, 191)
    >>> exchange = NoticeExchange(client, 3, 1, seq=7, time_usec=0, timeout_s=1.0)
    >>> packet = exchange.send(now=0.0)
    >>> [(e.seq, e.attacked_system, e.state) for e in service.receive(packet, "client")]
    [(7, 3, 1)]
    >>> exchange.receive(service.encode(AttackAck(250, 7, 3, ACCEPTED)), "service", now=0.01)
    True
    >>> exchange.result, exchange.sends, round(exchange.rtt_s, 3)
    ('ACCEPTED', 1, 0.01)
    """

    def __init__(self, codec: Codec, attacked_system: int, state: int, *, seq: int,
                 time_usec: int, timeout_s: float = DEFAULT_TIMEOUT_S,
                 renew_seq: Optional[Callable[[], int]] = None) -> None:
        self.codec = codec
        self.notice = AttackNotice(codec.sysid, codec.compid, time_usec, seq, attacked_system,
                                   state)
        self.timeout_s = timeout_s
        self.renew_seq = renew_seq
        self.renewed: list[int] = []
        self.sends = 0
        self._sends_of_seq = 0
        self.result: Optional[str] = None
        self.rtt_s: Optional[float] = None
        self.acked_s: Optional[float] = None
        """When the ACK arrived (the caller's clock); None until then."""
        self._first_send: Optional[float] = None
        self._last_send: Optional[float] = None

    @property
    def done(self) -> bool:
        """True once the matching ACK arrived or the timeout passed."""
        return self.result is not None

    def next_send_at(self) -> float:
        """When the next copy is due (monotonic seconds); 0 before the first send."""
        if self._last_send is None:
            return 0.0
        if self._sends_of_seq == 0:  # renewed: the new notice is due at once
            return self._last_send
        return self._last_send + retry_delay_s(self._sends_of_seq)

    @property
    def first_sent_s(self) -> Optional[float]:
        """When the first copy went out; None before it."""
        return self._first_send

    def deadline(self) -> float:
        """When the exchange times out; ``inf`` before the first send."""
        if self._first_send is None:
            return float("inf")
        return self._first_send + self.timeout_s

    def send(self, now: float) -> bytes:
        """Encode the next copy of the notice (a fresh packet around the same notice)."""
        if self._first_send is None:
            self._first_send = now
        self._last_send = now
        self.sends += 1
        self._sends_of_seq += 1
        return self.codec.encode(self.notice)

    def receive(self, datagram: bytes, peer: object, now: float) -> bool:
        """Read one datagram; True when it held the ACK of our notice (the exchange is done)."""
        for event in self.codec.receive(datagram, peer):
            self.on_event(event, now)
        return self.done

    def on_event(self, event, now: float) -> bool:
        """Read one decoded event (for a caller whose codec serves several exchanges); True
        when it was the ACK that ends this exchange."""
        if self.done or not self._answers(event):
            return False
        if self._collided(event):
            self.renewed.append(self.notice.seq)
            self.notice = replace(self.notice, seq=self.renew_seq())
            self._sends_of_seq = 0
            return False
        self.result = RESULT_NAMES.get(event.result, f"RESULT_{event.result}")
        self.acked_s = now
        self.rtt_s = now - self._last_send if self._last_send is not None else None
        return True

    def expire(self, now: float) -> bool:
        """Mark the exchange timed out when its deadline passed; True when it is done."""
        if not self.done and now >= self.deadline():
            self.result = TIMEOUT
        return self.done

    def _collided(self, ack: AttackAck) -> bool:
        """DUPLICATE for a seq sent once: no copy of ours was applied before, an older one was."""
        return (ack.result == DUPLICATE and self._sends_of_seq == 1
                and self.renew_seq is not None and len(self.renewed) < MAX_RENEWALS)

    def _answers(self, event) -> bool:
        return (isinstance(event, AttackAck) and event.seq == self.notice.seq
                and event.attacked_system == self.notice.attacked_system)


async def send_notice(to: str, attacked_system: int, state: int, *,
                      sysid: int = NOTIFIER_SYSID, compid: int = NOTIFIER_COMPID,
                      signing_key: Optional[bytes] = None,
                      timeout_s: float = DEFAULT_TIMEOUT_S,
                      seq: Optional[int] = None) -> NoticeResult:
    """Send one ROUTE_ATTACK_NOTICE to a running service and wait for its ACK.

    Parameters
    ----------
    to : str
        The service, ``udpout:HOST:PORT``.
    attacked_system : int
        The UAV sysid (1..254) attacked (``state`` 1) or restored (``state`` 0).
    state : int
        1 attacked, 0 restored.
    sysid, compid : int
        Who we are on the MAVLink network.
    signing_key : bytes or None
        32-byte MAVLink 2 key: sign the notice, and count only ACKs signed with it.
    timeout_s : float
        Give up after this long without the ACK.
    seq : int or None
        The notice's seq; None draws a random one (:func:`new_seq`), and a fresh one should
        the service answer DUPLICATE to its first send (see :class:`NoticeExchange`).

    Returns
    -------
    NoticeResult
        ``result`` is the ACK's result name, or ``"timeout"``.

    Raises
    ------
    ValueError
        For a bad endpoint string or an id out of range.
    OSError
        When the socket cannot be opened.
    """
    codec = Codec(sysid, compid, signing_key=signing_key,
                  accept_unsigned_telemetry=signing_key is None)
    exchange = NoticeExchange(codec, attacked_system, state,
                              seq=new_seq() if seq is None else seq,
                              time_usec=int(time.time() * 1e6), timeout_s=timeout_s,
                              renew_seq=new_seq if seq is None else None)
    heard = asyncio.Event()  # a datagram arrived: the exchange may be done or renewed

    def on_datagram(data: bytes, addr) -> None:
        exchange.receive(data, addr, time.monotonic())
        heard.set()

    endpoint = await _open(to, on_datagram)
    started = time.monotonic()
    try:
        await drive(exchange, endpoint, heard)
    finally:
        endpoint.close()
    notice = exchange.notice
    return NoticeResult(to=to, attacked_system=attacked_system, state=state_name(state),
                        seq=notice.seq, time_usec=notice.time_usec, result=exchange.result,
                        sends=exchange.sends, rtt_s=exchange.rtt_s,
                        elapsed_s=time.monotonic() - started, dropped=dict(codec.drops),
                        send_errors=dict(endpoint.send_errors),
                        renewed_seqs=tuple(exchange.renewed))


async def drive(exchange: NoticeExchange, endpoint, heard: asyncio.Event) -> None:
    """Send each copy of ``exchange``'s notice over ``endpoint`` when it is due, until the
    exchange is done (on the monotonic clock). The caller feeds the datagrams it receives to
    ``exchange.receive`` and sets ``heard`` after each, which wakes the wait at once."""
    while not exchange.expire(time.monotonic()):
        if time.monotonic() >= exchange.next_send_at():
            endpoint.send(exchange.send(time.monotonic()))
        wait_s = min(exchange.next_send_at(), exchange.deadline()) - time.monotonic()
        heard.clear()
        try:
            await asyncio.wait_for(heard.wait(), max(wait_s, 0.0))
        except asyncio.TimeoutError:
            pass


async def send_flow(to: str, source: int, destination: int, action: int, *,
                    sysid: int = NOTIFIER_SYSID, compid: int = NOTIFIER_COMPID,
                    signing_key: Optional[bytes] = None, copies: int = FLOW_COPIES,
                    gap_s: float = FLOW_GAP_S) -> dict:
    """Send ROUTE_FLOW ``copies`` times, ``gap_s`` apart (the dialect has no ACK for it).

    Parameters
    ----------
    to : str
        The service, ``udpout:HOST:PORT``.
    source, destination : int
        The flow's UAV sysids.
    action : int
        1 add, 0 remove.
    sysid, compid : int
        Who we are on the MAVLink network.
    signing_key : bytes or None
        32-byte MAVLink 2 key to sign with (a service with a key refuses unsigned flows).
    copies : int
        How many times to send it.
    gap_s : float
        Seconds between copies; the same wait follows the last one, so that an ICMP "port
        unreachable" is heard and counted in ``send_errors``.

    Returns
    -------
    dict
        ``source``, ``destination``, ``action`` ("add" or "remove"), ``sends``,
        ``acknowledged`` (always False: ROUTE_FLOW has no ACK), ``to``, ``send_errors``.

    Raises
    ------
    ValueError
        For a bad endpoint string or an id out of range.
    OSError
        When the socket cannot be opened.
    """
    codec = Codec(sysid, compid, signing_key=signing_key)
    request = FlowRequest(sysid, compid, source, destination, action)
    endpoint = await _open(to, lambda data, addr: None)
    try:
        for _ in range(copies):
            endpoint.send(codec.encode(request))
            await asyncio.sleep(gap_s)
    finally:
        endpoint.close()
    return {"source": source, "destination": destination,
            "action": "add" if action == ACTION_ADD else "remove", "sends": copies,
            "acknowledged": False, "to": to, "send_errors": dict(endpoint.send_errors)}


async def _open(to: str, on_datagram):
    from .link.transport import open_udp, parse_endpoint

    if parse_endpoint(to).mode != "udpout":
        raise ValueError(f"{to}: give the service's address as udpout:HOST:PORT")
    return await open_udp(to, on_datagram)
