"""asyncio UDP endpoints from mavutil-style connection strings.

This module only moves bytes; the :class:`~mavroute.link.codec.Codec` gives them meaning.
It is the only module of :mod:`mavroute.link` that knows asyncio.

Strings, as mavutil and MAVProxy users know them:

* ``udpin:HOST:PORT`` binds HOST:PORT and learns its peers from what arrives (a server, as
  the service runs). Port 0 asks the OS for a free port.
* ``udpout:HOST:PORT`` sends to HOST:PORT from an ephemeral port and receives the replies
  on it (a client, as a UAV or a replay runs). The socket is connected, so it only accepts
  datagrams from HOST:PORT and hears ICMP errors such as "port unreachable".
* ``udp:HOST:PORT`` is ``udpin:HOST:PORT``, as in mavutil.

An IPv6 host is written in brackets: ``udpin:[::1]:14550``, ``udpout:[::1]:14550``.

The endpoint owns a non-blocking socket watched by the event loop (``loop.add_reader``). It
hands datagrams to the callback in rounds, one per turn of the loop while any wait: each
round first reads every datagram waiting, up to :data:`MAX_READ_PER_WAKEUP`, into one queue
per source address, then hands on each source's share. One wakeup per burst instead of one
per datagram. A send the socket cannot take at once is queued (up to
:data:`MAX_WRITE_BUFFER_BYTES`) and written when the socket is writable again.

Fairness under a flood: reading is cheap and handling is not, so one source must
not buy all the handling. A round hands on at most :data:`MAX_DATAGRAMS_PER_WAKEUP`
datagrams and :data:`MAX_SOURCE_BYTES_PER_ROUND` bytes (at least one datagram) of each source,
round-robin, and the next round (which reads again first) runs on the next turn of the
loop, after its other work. A source whose queue holds :data:`MAX_QUEUED_PER_SOURCE` datagrams or
:data:`MAX_QUEUED_BYTES_PER_SOURCE` bytes has what it sends next dropped unread, counted in
:attr:`UdpEndpoint.flood_drops`; so does any source that is not quiet once every queue
together holds :data:`MAX_QUEUED_BYTES`. A source with a backlog
(:data:`BACKLOG_DATAGRAMS` waiting) gets only :data:`FLOODING_SOURCE_DATAGRAMS` per round, so
that reading (cheap) outpaces its handling and the socket's buffer keeps room for the
others; a burst is handed on in full, only more slowly. Within a round, datagrams the ``priority``
function picks (by default: MAVLink 2 frames of a message that must be signed, from the
header alone) go first, each with what its source sent before it in the round, so that
no source's datagrams are reordered (a MAVLink signing stream refuses a packet older than
one it took). A source is an address (host and port): a flooder that spreads over
many ports gets a share per port.

The handler takes datagrams one at a time (``on_datagram(data, addr)``) or a round at a time
(``on_batch(items)``, the prioritised datagrams first in a call of their own): the service
takes rounds, so that its per-call work (the clock, the outbox, the deadline) is paid once
per round rather than once per datagram.

Send errors are never raised into the caller and never swallowed silently: each is
counted in :attr:`UdpEndpoint.send_errors` by kind and logged (the first of each kind at
WARNING, the rest at DEBUG).
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time
from collections import Counter, OrderedDict, deque
from typing import Callable, NamedTuple, Optional

from ..logutil import LogLimiter

__all__ = ["Endpoint", "UdpEndpoint", "open_udp", "parse_endpoint"]

logger = logging.getLogger(__name__)

MODES = ("udpin", "udpout")
#: mavutil's other spellings -> our mode.
ALIASES = {"udp": "udpin"}
#: Most datagrams of one source handed on per round (the rest wait for the next round, on
#: the next turn of the loop, so a flood cannot keep the loop from its other work).
MAX_DATAGRAMS_PER_WAKEUP = 64
#: Most bytes of one source handed on per round (but always one datagram).
MAX_SOURCE_BYTES_PER_ROUND = 65_536
#: A source with :data:`BACKLOG_DATAGRAMS` or more waiting (it sends faster than it is
#: handled) gets this share instead, so that the socket is read faster than that source is
#: handled: the kernel's buffer keeps room for the others' traffic.
FLOODING_SOURCE_DATAGRAMS = 8
BACKLOG_DATAGRAMS = 256
#: Most datagrams read from the socket per wakeup (reading costs little; handling is budgeted).
MAX_READ_PER_WAKEUP = 1024
#: What one source may have waiting before more from it is dropped unread (``flood_drops``).
MAX_QUEUED_PER_SOURCE = 8192
MAX_QUEUED_BYTES_PER_SOURCE = 4 << 20
#: What every source together may have waiting; beyond it only a quiet source is admitted.
MAX_QUEUED_BYTES = 16 << 20
#: Largest datagram read (the UDP maximum).
MAX_DATAGRAM_BYTES = 65_535
#: Most peers an ``udpin`` endpoint remembers (least recently heard forgotten first).
MAX_PEERS = 1024
#: Bytes queued for a socket that cannot take them now before send() refuses more (counted).
MAX_WRITE_BUFFER_BYTES = 1 << 20

#: open_udp's default priority: secured messages first (resolved when an endpoint opens).
SECURED_FIRST = object()

Address = tuple  # (host, port) for IPv4, (host, port, flowinfo, scope_id) for IPv6
DatagramHandler = Callable[[bytes, Address], None]
#: ``on_batch(items)``: every datagram of one round as a list of (data, addr), in order.
BatchHandler = Callable[[list], None]
Priority = Callable[[bytes], bool]


class Endpoint(NamedTuple):
    """A parsed connection string: ``mode, host, port = parse_endpoint(spec)``."""

    mode: str
    host: str
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.mode}:{host}:{self.port}"


def parse_endpoint(spec: str) -> Endpoint:
    """Parse ``udpin:HOST:PORT``, ``udpout:HOST:PORT`` or ``udp:HOST:PORT`` (= udpin).

    Parameters
    ----------
    spec : str
        The connection string.

    Returns
    -------
    Endpoint
        ``(mode, host, port)``; mode is ``udpin`` or ``udpout``.

    Raises
    ------
    ValueError
        For another scheme, a missing host, or a port that is not an integer in 0..65535
        (1..65535 for udpout); the message quotes the string and the expected form.

    Examples
    --------
    >>> parse_endpoint("udpin:127.0.0.1:14550")
    Endpoint(mode='udpin', host='127.0.0.1', port=14550)
    >>> parse_endpoint("udpout:[::1]:14550").host
    '::1'
    >>> str(parse_endpoint("udp:0.0.0.0:14550"))
    'udpin:0.0.0.0:14550'
    """
    usage = f"bad endpoint {spec!r}: expected udpin:HOST:PORT or udpout:HOST:PORT (udp: means udpin:)"
    if not isinstance(spec, str) or ":" not in spec:
        raise ValueError(usage)
    mode, _, rest = spec.partition(":")
    mode = ALIASES.get(mode, mode)
    if mode not in MODES:
        raise ValueError(f"{usage} (unknown scheme {mode!r})")
    if rest.startswith("["):
        host, bracket, port_text = rest[1:].partition("]")
        if not bracket or not port_text.startswith(":"):
            raise ValueError(f"{usage} (unclosed IPv6 bracket)")
        port_text = port_text[1:]
    else:
        host, colon, port_text = rest.rpartition(":")
        if not colon:
            raise ValueError(f"{usage} (no port)")
        if ":" in host:
            raise ValueError(f"{usage} (write an IPv6 host in brackets)")
    if not host:
        raise ValueError(f"{usage} (no host)")
    if not port_text.isdigit():
        raise ValueError(f"{usage} (port {port_text!r} is not a number)")
    port = int(port_text)
    low = 1 if mode == "udpout" else 0
    if not low <= port <= 65535:
        raise ValueError(f"{usage} (port {port} is outside {low}..65535)")
    return Endpoint(mode, host, port)


class UdpEndpoint:
    """An open UDP endpoint. Make one with :func:`open_udp`.

    Attributes
    ----------
    endpoint : Endpoint
        What it was opened from.
    peers : OrderedDict
        ``udpin``: peer address -> monotonic time last heard, least recent first.
    datagrams_in, datagrams_out, bytes_in, bytes_out : int
        Traffic counters.
    send_errors : collections.Counter
        Failed sends by kind: an exception class name (``ConnectionRefusedError``, ...),
        ``no_peer`` (udpin send with no address and nobody heard yet), ``bad_address``,
        ``buffer_full`` or ``closed``.
    callback_errors : int
        Exceptions raised by the datagram handler (logged; the endpoint keeps running).
    flood_drops : int
        Datagrams dropped unread because their source had too much waiting (see the module
        docstring); ``datagrams_in`` counts only those handed on.
    """

    def __init__(self, endpoint: Endpoint, on_datagram: Optional[DatagramHandler],
                 priority: Optional[Priority] = None,
                 on_batch: Optional[BatchHandler] = None) -> None:
        if (on_datagram is None) == (on_batch is None):
            raise ValueError("give exactly one of on_datagram and on_batch")
        self.endpoint = endpoint
        self.peers: OrderedDict[Address, float] = OrderedDict()
        self.datagrams_in = 0
        self.datagrams_out = 0
        self.bytes_in = 0
        self.bytes_out = 0
        self.send_errors: Counter[str] = Counter()
        self.callback_errors = 0
        self.flood_drops = 0
        self._on_datagram_cb = on_datagram
        self._on_batch_cb = on_batch
        self._priority = priority
        # source -> [deque of datagrams, bytes queued]; only sources with something waiting.
        self._inbox: OrderedDict[Address, list] = OrderedDict()
        self._inbox_bytes = 0
        self._round_scheduled = False
        self._errors = LogLimiter(logger)
        self._sock: Optional[socket.socket] = None
        self._loop: Optional[asyncio.AbstractEventLoop] = None
        self._remote: Optional[Address] = None
        self._buffer = bytearray(MAX_DATAGRAM_BYTES)
        self._pending: deque[tuple[bytes, Optional[Address]]] = deque()  # sends waiting for room
        self._pending_bytes = 0

    @property
    def local_address(self) -> Address:
        """The bound ``(host, port)``; for port 0 this is the port the OS chose."""
        return self._socket().getsockname()

    @property
    def last_peer(self) -> Optional[Address]:
        """The most recently heard peer (udpin), or the remote (udpout)."""
        if self.endpoint.mode == "udpout":
            return self._remote
        return next(reversed(self.peers)) if self.peers else None

    @property
    def closed(self) -> bool:
        return self._sock is None

    @property
    def receive_buffer_bytes(self) -> int:
        """The socket's receive buffer as the OS reports it (Linux reports twice the size
        it granted, for its bookkeeping)."""
        return self._socket().getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)

    def set_receive_buffer(self, size_bytes: int) -> int:
        """Ask the OS for a receive buffer of ``size_bytes``, so a burst survives a busy
        moment; returns :attr:`receive_buffer_bytes`. The OS may grant less (on Linux,
        ``net.core.rmem_max``): that is logged at DEBUG, not an error."""
        sock = self._socket()
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size_bytes)
        except OSError as exc:
            logger.debug("%s: SO_RCVBUF %d refused: %s", self.endpoint, size_bytes, exc)
        granted = self.receive_buffer_bytes
        if granted < size_bytes:
            logger.debug("%s: asked for a %d-byte receive buffer, the OS reports %d",
                         self.endpoint, size_bytes, granted)
        return granted

    def _socket(self) -> socket.socket:
        if self._sock is None:
            raise RuntimeError(f"{self.endpoint} is closed")
        return self._sock

    def send(self, data: bytes, addr: Optional[Address] = None) -> bool:
        """Send one datagram; never raises for a network error.

        Parameters
        ----------
        data : bytes
            The datagram (one or more MAVLink packets).
        addr : (host, port) or None
            udpin: the destination, or None for the most recently heard peer.
            udpout: None or the configured remote (the socket is connected to it).

        Returns
        -------
        bool
            True when handed to the OS or queued for it (UDP cannot tell more), False when
            counted as a send error.

        Raises
        ------
        ValueError
            udpout only: ``addr`` is not the remote it was opened for (a caller bug).
        """
        sock = self._sock
        if sock is None:
            self._count_send_error("closed", addr)
            return False
        if self.endpoint.mode == "udpout":
            if addr is not None and tuple(addr[:2]) != tuple(self._remote[:2]):
                raise ValueError(f"{self.endpoint} sends only to {self._remote[:2]}, not {addr}")
            target = None
        else:
            target = addr if addr is not None else self.last_peer
            if target is None:
                self._count_send_error("no_peer", None)
                return False
            if not _is_address(target):
                self._count_send_error("bad_address", target)
                return False
        if self._pending:  # keep the order: behind what is already waiting
            return self._queue(data, target)
        sent = self._write(sock, data, target)
        return self._queue(data, target) if sent is None else sent

    def _write(self, sock, data: bytes, target: Optional[Address]) -> Optional[bool]:
        """Write one datagram now: True when sent, False when counted as a send error, None
        when the socket has no room (the caller queues it)."""
        try:
            if target is None:
                sock.send(data)
            else:
                sock.sendto(data, target)
        except (BlockingIOError, InterruptedError):
            return None
        except (OSError, ValueError, TypeError) as exc:  # bad address, unreachable, ...
            self._count_send_error(exc, target if target is not None else self._remote)
            return False
        self.datagrams_out += 1
        self.bytes_out += len(data)
        return True

    def _queue(self, data: bytes, target: Optional[Address]) -> bool:
        """Keep a datagram the socket could not take now; write it when the socket is writable."""
        if self._pending_bytes + len(data) > MAX_WRITE_BUFFER_BYTES:
            self._count_send_error("buffer_full", target)
            return False
        if not self._pending:
            self._loop.add_writer(self._sock.fileno(), self._write_ready)
        self._pending.append((data, target))
        self._pending_bytes += len(data)
        return True

    def _write_ready(self) -> None:
        """The socket has room again: write what waits, in order, until it is full again."""
        sock, pending = self._sock, self._pending
        while pending and sock is not None:
            data, target = pending[0]
            if self._write(sock, data, target) is None:
                return
            pending.popleft()
            self._pending_bytes -= len(data)
        if sock is not None:
            self._loop.remove_writer(sock.fileno())

    def close(self) -> None:
        """Close the socket (after one last try to write what is queued); closing twice is
        harmless."""
        sock = self._sock
        if sock is None:
            return
        if self._pending:
            self._write_ready()
        self._sock = None
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.remove_reader(sock.fileno())
            loop.remove_writer(sock.fileno())
        sock.close()
        self._pending.clear()
        self._pending_bytes = 0
        self._inbox.clear()
        self._inbox_bytes = 0

    @property
    def queued_datagrams(self) -> int:
        """Datagrams read from the socket and not handed on yet."""
        return sum(len(entry[0]) for entry in self._inbox.values())

    def _read_ready(self) -> None:
        """The socket has datagrams: read them into their sources' queues, run a round."""
        self._round()

    def _read_socket(self) -> None:
        """Read up to :data:`MAX_READ_PER_WAKEUP` waiting datagrams into their sources' queues
        (or drop them, counted, when their source has too much waiting)."""
        sock = self._sock
        if sock is None:  # closed
            return
        recvfrom_into = sock.recvfrom_into
        buffer = self._buffer
        view = memoryview(buffer)
        inbox = self._inbox
        queued_bytes = self._inbox_bytes
        try:
            for _ in range(MAX_READ_PER_WAKEUP):
                try:
                    size, addr = recvfrom_into(buffer)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as exc:  # an ICMP error for an earlier send (udpout: port unreachable)
                    self._count_send_error(exc, self._remote)
                    continue
                entry = inbox.get(addr)
                if entry is None:  # a quiet source is always admitted, even over MAX_QUEUED_BYTES
                    inbox[addr] = [deque((bytes(view[:size]),)), size]
                elif (len(entry[0]) >= MAX_QUEUED_PER_SOURCE or entry[1] >= MAX_QUEUED_BYTES_PER_SOURCE
                      or queued_bytes >= MAX_QUEUED_BYTES):
                    self.flood_drops += 1
                    continue
                else:
                    entry[0].append(bytes(view[:size]))
                    entry[1] += size
                queued_bytes += size
        finally:
            self._inbox_bytes = queued_bytes

    def _round(self) -> None:
        """Read what waits in the socket, then hand on one round: each waiting source's
        share, prioritised datagrams first. Every round reads first, so that under a flood
        the socket is read faster than the flooder is handled."""
        self._round_scheduled = False
        if self._sock is None:
            return
        self._read_socket()
        inbox = self._inbox
        if not inbox or self._sock is None:
            return
        urgent: list[tuple[bytes, Address]] = []
        normal: list[tuple[bytes, Address]] = []
        priority = self._priority
        handed_bytes = 0
        for addr, entry in list(inbox.items()):
            queue = entry[0]
            if len(queue) == 1:  # the common case: one datagram waiting, within any share
                data = queue[0]
                del inbox[addr]
                handed_bytes += entry[1]
                (urgent if priority is not None and priority(data) else normal).append((data, addr))
                continue
            share = FLOODING_SOURCE_DATAGRAMS if len(queue) >= BACKLOG_DATAGRAMS else MAX_DATAGRAMS_PER_WAKEUP
            taken: list[tuple[bytes, Address]] = []
            budget = cut = 0
            while queue and len(taken) < share and (not taken or budget + len(queue[0])
                                                    <= MAX_SOURCE_BYTES_PER_ROUND):
                data = queue.popleft()
                taken.append((data, addr))
                budget += len(data)
                if priority is not None and priority(data):
                    cut = len(taken)
            # One source's order is kept: what it sent before its last prioritised datagram
            # goes ahead with it (a signed stream refuses a packet older than one it took).
            urgent += taken[:cut]
            normal += taken[cut:]
            entry[1] -= budget
            handed_bytes += budget
            if not queue:
                del inbox[addr]
        self._inbox_bytes -= handed_bytes
        # The prioritised datagrams as a round of their own: their replies do not wait for
        # the telemetry of the round.
        if urgent:
            self._deliver(urgent)
        if normal and self._sock is not None:
            self._deliver(normal)
        if inbox and not self._round_scheduled and self._loop is not None:
            self._round_scheduled = True
            self._loop.call_soon(self._round)

    def _deliver(self, batch: list) -> None:
        """Count the datagrams, learn their sources (udpin) and hand them on: the whole round
        to a batch handler, else one at a time, each counted and its source learnt just
        before it is handled (a reply to :attr:`last_peer` goes to it), none after a close."""
        if self._on_batch_cb is None:
            for data, addr in batch:
                if self._sock is None:  # closed by the handler
                    return
                self.datagrams_in += 1
                self.bytes_in += len(data)
                self._learn_peer(addr, time.monotonic())
                self._call(self._on_datagram_cb, (data, addr), f"{len(data)} bytes from {addr}")
            return
        self.datagrams_in += len(batch)
        self.bytes_in += sum(len(data) for data, _ in batch)
        now = time.monotonic()
        last = None
        for _, addr in batch:
            if addr != last:  # a run from one source: learn it once
                self._learn_peer(addr, now)
                last = addr
        self._call(self._on_batch_cb, (batch,), f"a round of {len(batch)} datagrams")

    def _learn_peer(self, addr: Address, now: float) -> None:
        """On a udpin endpoint, make ``addr`` the latest peer (oldest ones beyond
        :data:`MAX_PEERS` forgotten)."""
        if self.endpoint.mode != "udpin":
            return
        peers = self.peers
        peers[addr] = now
        peers.move_to_end(addr)
        while len(peers) > MAX_PEERS:
            peers.popitem(last=False)

    def _call(self, handler, args: tuple, what: str) -> None:
        """``handler(*args)``; a handler bug is counted and logged, and the endpoint goes on."""
        try:
            handler(*args)
        except Exception:  # noqa: BLE001 - a handler bug must not stop the endpoint
            self.callback_errors += 1
            self._errors.log(logging.ERROR, "callback", time.monotonic(),
                             "%s: datagram handler failed on %s", self.endpoint, what,
                             exc_info=True)

    def _count_send_error(self, error, addr: Optional[Address]) -> None:
        """Count a failed send by kind; log the first of each kind loudly."""
        kind = error if isinstance(error, str) else type(error).__name__
        self.send_errors[kind] += 1
        level = logging.WARNING if self.send_errors[kind] == 1 else logging.DEBUG
        logger.log(level, "%s: send to %s failed: %s (%d so far)", self.endpoint, addr, error, self.send_errors[kind])


def _is_address(addr: object) -> bool:
    """True for an (host: str, port: int, ...) tuple that a socket can send to."""
    return (
        isinstance(addr, tuple)
        and len(addr) in (2, 4)
        and isinstance(addr[0], str)
        and isinstance(addr[1], int)
        and not isinstance(addr[1], bool)
        and 0 <= addr[1] <= 65535
    )


async def open_udp(spec: str, on_datagram: Optional[DatagramHandler], *,
                   receive_buffer_bytes: Optional[int] = None,
                   priority: Optional[Priority] = SECURED_FIRST,
                   on_batch: Optional[BatchHandler] = None) -> UdpEndpoint:
    """Open a UDP endpoint from a connection string.

    Parameters
    ----------
    spec : str
        ``udpin:HOST:PORT``, ``udpout:HOST:PORT`` or ``udp:HOST:PORT`` (see
        :func:`parse_endpoint`); IPv6 hosts in brackets.
    on_datagram : callable or None
        Called as ``on_datagram(data, addr)`` for each datagram received, in the event
        loop (several per wakeup, each with its own call). Exceptions it raises are counted in ``callback_errors`` and logged.
        None when ``on_batch`` is given.
    on_batch : callable, optional
        Instead of ``on_datagram``: called once per round as ``on_batch(items)`` with every
        datagram of the round, a list of ``(data, addr)`` in the order ``on_datagram`` would
        have seen them, so that a handler pays its per-call work once per round (the
        prioritised datagrams come first, in a call of their own). It must
        handle each datagram on its own (an exception is counted once in
        ``callback_errors`` and logged, and the rest of that round is lost).
    receive_buffer_bytes : int, optional
        Ask the OS for this receive buffer (see :meth:`UdpEndpoint.set_receive_buffer`).
    priority : callable or None
        ``priority(data)`` True for a datagram to hand on ahead of the others of its round.
        By default, :func:`mavroute.link.codec.is_secured_datagram` (notices and flows
        first); None keeps arrival order.

    Returns
    -------
    UdpEndpoint

    Raises
    ------
    ValueError
        For a bad connection string.
    OSError
        If the socket cannot be opened (address in use, unknown host, ...); the message
        names the endpoint.

    Examples
    --------
    >>> async def demo():
    ...     received = []
    ...     server = await open_udp("udpin:127.0.0.1:0", lambda data, addr: received.append(data))
    ...     host, port = server.local_address
    ...     client = await open_udp(f"udpout:{host}:{port}", lambda data, addr: None)
    ...     client.send(b"ping")
    ...     await asyncio.sleep(0.05)
    ...     client.close(); server.close()
    ...     return received
    >>> asyncio.run(demo())
    [b'ping']
    """
    endpoint = parse_endpoint(spec)
    loop = asyncio.get_running_loop()
    if priority is SECURED_FIRST:
        from .codec import is_secured_datagram  # the message table, loaded when first needed

        priority = is_secured_datagram
    udp = UdpEndpoint(endpoint, on_datagram, priority, on_batch)
    sock = None
    try:
        # IPv4 unless the host is an IPv6 literal, as mavutil does: "localhost" must not
        # bind ::1 when every MAVLink peer speaks IPv4.
        wanted = socket.AF_INET6 if ":" in endpoint.host else socket.AF_INET
        try:
            infos = await loop.getaddrinfo(endpoint.host, endpoint.port, family=wanted, type=socket.SOCK_DGRAM)
        except socket.gaierror:
            infos = await loop.getaddrinfo(endpoint.host, endpoint.port, type=socket.SOCK_DGRAM)
        family, kind, proto, _, address = infos[0]
        sock = socket.socket(family, kind, proto)
        sock.setblocking(False)
        if endpoint.mode == "udpin":
            sock.bind(address)
        else:
            sock.connect(address)  # UDP: no handshake, it only fixes the peer
            udp._remote = address
    except OSError as exc:
        if sock is not None:
            sock.close()
        raise OSError(exc.errno, f"cannot open {endpoint}: {exc.strerror or exc}") from exc
    udp._sock, udp._loop = sock, loop
    loop.add_reader(sock.fileno(), udp._read_ready)
    if receive_buffer_bytes is not None:
        udp.set_receive_buffer(receive_buffer_bytes)
    return udp
