"""asyncio UDP endpoints from mavutil-style connection strings.

This module only moves bytes; the :class:`~mavroute.link.codec.Codec` gives them meaning.
It is the only module of :mod:`mavroute.link` that knows asyncio.

Strings, as mavutil and MAVProxy users know them:

* ``udpin:HOST:PORT`` binds HOST:PORT and learns its peers from what arrives (a server, as
  the service runs). Port 0 asks the OS for a free port.
* ``udpout:HOST:PORT`` sends to HOST:PORT from an ephemeral port and receives the replies
  on it (a client, as a UAV or a replay runs). The socket is connected, so it only accepts
  datagrams from HOST:PORT and hears ICMP errors such as "port unreachable".

An IPv6 host is written in brackets: ``udpin:[::1]:14550``.

Send errors are never raised into the caller and never swallowed silently: each is
counted in :attr:`UdpEndpoint.send_errors` by kind and logged (the first of each kind at
WARNING, the rest at DEBUG).
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time
from collections import Counter, OrderedDict
from typing import Callable, NamedTuple, Optional

from ..logutil import LogLimiter

__all__ = ["Endpoint", "UdpEndpoint", "open_udp", "parse_endpoint"]

logger = logging.getLogger(__name__)

MODES = ("udpin", "udpout")
#: Most peers an ``udpin`` endpoint remembers (least recently heard forgotten first).
MAX_PEERS = 1024
#: Bytes asyncio may hold for a slow socket before send() refuses more (counted).
MAX_WRITE_BUFFER_BYTES = 1 << 20

Address = tuple  # (host, port) for IPv4, (host, port, flowinfo, scope_id) for IPv6
DatagramHandler = Callable[[bytes, Address], None]


class Endpoint(NamedTuple):
    """A parsed connection string: ``mode, host, port = parse_endpoint(spec)``."""

    mode: str
    host: str
    port: int

    def __str__(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.mode}:{host}:{self.port}"


def parse_endpoint(spec: str) -> Endpoint:
    """Parse ``udpin:HOST:PORT`` or ``udpout:HOST:PORT``.

    Parameters
    ----------
    spec : str
        The connection string.

    Returns
    -------
    Endpoint
        ``(mode, host, port)``.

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
    """
    usage = f"bad endpoint {spec!r}: expected udpin:HOST:PORT or udpout:HOST:PORT"
    if not isinstance(spec, str) or ":" not in spec:
        raise ValueError(usage)
    mode, _, rest = spec.partition(":")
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


class _Protocol(asyncio.DatagramProtocol):
    """Forwards datagrams and errors to its :class:`UdpEndpoint`."""

    def __init__(self, endpoint: "UdpEndpoint") -> None:
        self._endpoint = endpoint

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self._endpoint._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # Inside sendto() the target is known; a late ICMP error names no address.
        self._endpoint._count_send_error(exc, self._endpoint._sending_to)

    def connection_lost(self, exc: Optional[Exception]) -> None:
        self._endpoint._on_connection_lost(exc)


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
    """

    def __init__(self, endpoint: Endpoint, on_datagram: DatagramHandler) -> None:
        self.endpoint = endpoint
        self.peers: OrderedDict[Address, float] = OrderedDict()
        self.datagrams_in = 0
        self.datagrams_out = 0
        self.bytes_in = 0
        self.bytes_out = 0
        self.send_errors: Counter[str] = Counter()
        self.callback_errors = 0
        self._send_error_total = 0
        self._on_datagram_cb = on_datagram
        self._errors = LogLimiter(logger)
        self._transport: Optional[asyncio.DatagramTransport] = None
        self._remote: Optional[Address] = None
        self._sending_to: Optional[Address] = None

    @property
    def local_address(self) -> Address:
        """The bound ``(host, port)``; for port 0 this is the port the OS chose."""
        if self._transport is None:
            raise RuntimeError(f"{self.endpoint} is closed")
        return self._transport.get_extra_info("sockname")

    @property
    def last_peer(self) -> Optional[Address]:
        """The most recently heard peer (udpin), or the remote (udpout)."""
        if self.endpoint.mode == "udpout":
            return self._remote
        return next(reversed(self.peers)) if self.peers else None

    @property
    def closed(self) -> bool:
        return self._transport is None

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
        if self._transport is None:
            raise RuntimeError(f"{self.endpoint} is closed")
        return self._transport.get_extra_info("socket")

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
            True when handed to the OS (UDP cannot tell more), False when counted as a
            send error.

        Raises
        ------
        ValueError
            udpout only: ``addr`` is not the remote it was opened for (a caller bug).
        """
        transport = self._transport
        if transport is None:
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
            if not _is_address(target):  # asyncio would close the socket on a TypeError
                self._count_send_error("bad_address", target)
                return False
        if transport.get_write_buffer_size() > MAX_WRITE_BUFFER_BYTES:
            self._count_send_error("buffer_full", target)
            return False
        errors_before = self._send_error_total
        self._sending_to = target if target is not None else self._remote
        try:
            transport.sendto(data, target)
        except (OSError, ValueError, TypeError) as exc:  # bad address, unreachable, ...
            self._count_send_error(exc, target)
            return False
        finally:
            self._sending_to = self._remote
        if self._send_error_total != errors_before:  # asyncio reports via error_received
            return False
        self.datagrams_out += 1
        self.bytes_out += len(data)
        return True

    def _on_connection_lost(self, exc: Optional[Exception]) -> None:
        """The socket is gone (closed by us or by a fatal error): later sends count ``closed``."""
        self._transport = None
        if exc is not None:
            self._count_send_error(exc, None)

    def close(self) -> None:
        """Close the socket; closing twice is harmless."""
        transport, self._transport = self._transport, None
        if transport is not None:
            transport.close()

    def _on_datagram(self, data: bytes, addr: Address) -> None:
        """Count, learn the peer (udpin) and hand the datagram to the handler."""
        self.datagrams_in += 1
        self.bytes_in += len(data)
        if self.endpoint.mode == "udpin":
            peers = self.peers
            peers[addr] = time.monotonic()
            peers.move_to_end(addr)
            if len(peers) > MAX_PEERS:
                peers.popitem(last=False)
        try:
            self._on_datagram_cb(data, addr)
        except Exception:  # noqa: BLE001 - a handler bug must not stop the endpoint
            self.callback_errors += 1
            self._errors.log(logging.ERROR, "callback", time.monotonic(),
                             "%s: datagram handler failed on %d bytes from %s", self.endpoint,
                             len(data), addr, exc_info=True)

    def _count_send_error(self, error, addr: Optional[Address]) -> None:
        """Count a failed send by kind; log the first of each kind loudly."""
        kind = error if isinstance(error, str) else type(error).__name__
        self.send_errors[kind] += 1
        self._send_error_total += 1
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


async def open_udp(spec: str, on_datagram: DatagramHandler, *,
                   receive_buffer_bytes: Optional[int] = None) -> UdpEndpoint:
    """Open a UDP endpoint from a connection string.

    Parameters
    ----------
    spec : str
        ``udpin:HOST:PORT`` or ``udpout:HOST:PORT`` (see :func:`parse_endpoint`).
    on_datagram : callable
        Called as ``on_datagram(data, addr)`` for each datagram received, in the event
        loop. Exceptions it raises are counted in ``callback_errors`` and logged.
    receive_buffer_bytes : int, optional
        Ask the OS for this receive buffer (see :meth:`UdpEndpoint.set_receive_buffer`).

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
    udp = UdpEndpoint(endpoint, on_datagram)
    try:
        # IPv4 unless the host is an IPv6 literal, as mavutil does: "localhost" must not
        # bind ::1 when every MAVLink peer speaks IPv4.
        wanted = socket.AF_INET6 if ":" in endpoint.host else socket.AF_INET
        try:
            infos = await loop.getaddrinfo(endpoint.host, endpoint.port, family=wanted, type=socket.SOCK_DGRAM)
        except socket.gaierror:
            infos = await loop.getaddrinfo(endpoint.host, endpoint.port, type=socket.SOCK_DGRAM)
        family, _, _, _, address = infos[0]
        if endpoint.mode == "udpin":
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _Protocol(udp), local_addr=address, family=family
            )
        else:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _Protocol(udp), remote_addr=address, family=family
            )
            udp._remote = udp._sending_to = address
    except OSError as exc:
        raise OSError(exc.errno, f"cannot open {endpoint}: {exc.strerror or exc}") from exc
    udp._transport = transport
    if receive_buffer_bytes is not None:
        udp.set_receive_buffer(receive_buffer_bytes)
    return udp
