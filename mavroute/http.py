"""The live view's HTTP server: a small asyncio HTTP/1.1 server, standard library only.

``mavroute serve --http HOST:PORT`` starts one :class:`HttpServer` beside the UDP endpoint. It
answers ``GET`` (and ``HEAD``) on:

- ``/``: the live page (``mavroute/web/index.html``, shipped with the package: no build step,
  nothing fetched from elsewhere);
- ``/api/state``: the state view as JSON (:func:`mavroute.control.view.state_view`);
- ``/metrics``: Prometheus' text format (:func:`mavroute.control.view.render_metrics`);
- ``/events``: Server-Sent Events, one ``state`` event with the same JSON whenever the state
  view changed, at most every ``sse_interval_s`` (and a comment line to keep the connection
  open while nothing changes).

Views are computed on the event loop, from the engine, when asked (cheap and bounded, see
:mod:`mavroute.control.view`); one view serves every request and stream of the same moment.
Every connection is closed after its response (but the event streams). Clients are held to
time: a request head must arrive within ``request_timeout_s`` and fit in
:data:`MAX_HEAD_BYTES`, and every write must be taken by the client within
``write_timeout_s``, or the connection is dropped (an event stream whose client stops reading
too). Of the ``max_connections`` at once, event streams may hold all but
:func:`reserved_for_requests`; when all are taken, a new connection closes the one that has
waited longest for its request head (a slow client, e.g. slowloris), and only when none is
waiting is it answered 503. A request whose ``Host`` is not the bound address, ``localhost``
on a loopback address, or a name the operator allowed (``--http-allow-host``) is refused
(421): a web page cannot read the service through DNS rebinding. Anything else gets a plain
error status, never a crash.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import logging
import socket
import time
from collections.abc import Callable
from importlib import resources

from .control.view import render_metrics, state_view

logger = logging.getLogger("mavroute.http")

MAX_HEAD_BYTES = 8192
"""Largest request line plus headers accepted."""
DEFAULT_MAX_CONNECTIONS = 32
DEFAULT_SSE_INTERVAL_S = 0.5
VIEW_REUSE_S = 0.25
"""A state view is reused for requests within this of it while the engine's versions stay the
same: a burst of requests, or many event streams, cost one view per period."""
KEEPALIVE_S = 15.0
"""Longest silence on an event stream before a comment line is sent."""
DEFAULT_WRITE_TIMEOUT_S = 5.0
STREAM_SEND_BUFFER_BYTES = 32 * 1024
"""The kernel send buffer of an event stream: small, so that a client that stops reading
fills it (and is dropped) within a few events, not after megabytes."""

_REASONS = {200: "OK", 400: "Bad Request", 404: "Not Found", 405: "Method Not Allowed",
            408: "Request Timeout", 421: "Misdirected Request",
            431: "Request Header Fields Too Large", 503: "Service Unavailable"}


class _SlowClient(ConnectionError):
    """The client did not take a write within the write timeout."""


def reserved_for_requests(max_connections: int) -> int:
    """Connections that event streams may not take: a quarter, at least one.

    >>> reserved_for_requests(32), reserved_for_requests(2)
    (8, 1)
    """
    return max(1, max_connections // 4)


def split_host(value: str) -> tuple[str, int | None]:
    """A ``Host`` header's name (lower case, IPv6 without brackets) and port (None if none).

    >>> split_host("LocalHost:8080"), split_host("[::1]:80"), split_host("10.0.0.1")
    (('localhost', 8080), ('::1', 80), ('10.0.0.1', None))
    >>> split_host("a:b")
    Traceback (most recent call last):
    ValueError: bad port in Host 'a:b'
    """
    value = value.strip().lower()
    if value.startswith("["):
        name, sep, rest = value[1:].partition("]")
        if not sep or (rest and not rest.startswith(":")):
            raise ValueError(f"bad Host {value!r}")
        port = rest[1:]
    else:
        name, _, port = value.partition(":")
    if port and not port.isdigit():
        raise ValueError(f"bad port in Host {value!r}")
    return name, int(port) if port else None


def _ip(name: str):
    try:
        return ipaddress.ip_address(name)
    except ValueError:
        return None


def page() -> bytes:
    """The live page, from the package data."""
    return resources.files("mavroute").joinpath("web/index.html").read_bytes()


class HttpServer:
    """Serve the live view and the API of one running service.

    Parameters
    ----------
    engine : callable
        Returns the service's current :class:`~mavroute.control.engine.Engine` (the service
        may replace its engine when it restores a state, so it is looked up on each request).
    clock : callable
        The service's clock (the ``now`` of the views).
    host, port : str, int
        Where to listen; port 0 lets the OS choose (see :attr:`address`).
    max_connections : int
        Connections served at once; more are answered 503 and closed.
    sse_interval_s : float
        Least time between two events of one stream.
    request_timeout_s : float
        Time a client has to send its request head.
    write_timeout_s : float
        Time a client has to take each write (a response, an event) before it is dropped.
    allow_hosts : iterable of str
        Names accepted in ``Host`` besides the bound address (and ``localhost`` when bound to
        loopback; any IP address and this machine's name when bound to every address).
    """

    def __init__(self, engine: Callable, clock: Callable[[], float] = time.time,
                 host: str = "127.0.0.1", port: int = 8080,
                 max_connections: int = DEFAULT_MAX_CONNECTIONS,
                 sse_interval_s: float = DEFAULT_SSE_INTERVAL_S,
                 request_timeout_s: float = 5.0,
                 write_timeout_s: float = DEFAULT_WRITE_TIMEOUT_S, allow_hosts=()):
        self._engine = engine
        self.clock = clock
        self.host, self.port = host, port
        self.max_connections = max_connections
        self.sse_interval_s = sse_interval_s
        self.request_timeout_s = request_timeout_s
        self.write_timeout_s = write_timeout_s
        self.allow_hosts = {split_host(h)[0] for h in allow_hosts}
        self.counters: dict[str, int] = {"requests": 0, "refused": 0, "bad_requests": 0,
                                         "evicted": 0, "slow_clients": 0, "bad_host": 0}
        """``refused``: answered 503; ``evicted``: closed while still sending a request head,
        to make room; ``slow_clients``: dropped for not taking a write in time;
        ``bad_host``: refused for their ``Host`` (421)."""
        self._server: asyncio.base_events.Server | None = None
        self._connections: set[asyncio.Task] = set()
        self._reading: dict[asyncio.Task, None] = {}  # still sending their head, oldest first
        self._streams: set[asyncio.Task] = set()
        self._evicted: set[asyncio.Task] = set()
        self._view: tuple[float, tuple, bytes] | None = None  # (monotonic time, key, JSON)
        self._page: bytes | None = None

    async def start(self) -> None:
        """Listen. Raises OSError naming the address when it cannot be bound."""
        self._page = page()
        try:
            self._server = await asyncio.start_server(self._serve, self.host, self.port,
                                                      limit=MAX_HEAD_BYTES)
        except OSError as exc:
            raise OSError(exc.errno, f"cannot serve HTTP on {self.host}:{self.port}: "
                                     f"{exc.strerror}") from exc
        host, port = self.address[:2]
        logger.info("live view on http://%s:%d/ (API /api/state, metrics /metrics)",
                    f"[{host}]" if ":" in host else host, port)

    async def stop(self) -> None:
        """Stop listening and close every connection (event streams included)."""
        if self._server is not None:
            self._server.close()
        for task in list(self._connections):
            task.cancel()
        for task in list(self._connections):
            try:
                await task
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - closing regardless
                pass
        if self._server is not None:
            await self._server.wait_closed()
            self._server = None

    @property
    def address(self) -> tuple:
        """The bound (host, port, ...); with port 0, the port the OS chose."""
        if self._server is None or not self._server.sockets:
            raise RuntimeError("the HTTP server is not started")
        return self._server.sockets[0].getsockname()

    # --- views -----------------------------------------------------------------------------

    def state_json(self) -> bytes:
        """The state view as JSON bytes.

        A view is reused within :data:`VIEW_REUSE_S` while the engine's versions (routes,
        nodes, state) stay the same, so a burst of requests costs one view and a change is
        seen at once.
        """
        engine = self._engine()
        now = time.monotonic()
        key = (id(engine), engine.route_version, engine.nodes.version,
               engine.state_version)
        cached = self._view
        if cached is not None and cached[1] == key and now - cached[0] < VIEW_REUSE_S:
            return cached[2]
        body = json.dumps(state_view(engine, self.clock()), separators=(",", ":"),
                          allow_nan=False).encode()
        self._view = (now, key, body)
        return body

    # --- connections -----------------------------------------------------------------------

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if len(self._connections) >= self.max_connections and not self._evict_slowest():
            self.counters["refused"] += 1
            try:
                await self._close(writer, self._response(503, b"too many connections\n"))
            except ConnectionError:
                pass
            finally:
                writer.close()
            return
        self._connections.add(task)
        self._reading[task] = None
        try:
            await self._handle(reader, writer)
        except _SlowClient:
            self.counters["slow_clients"] += 1
        except (ConnectionError, asyncio.IncompleteReadError):
            pass  # the client went away
        except asyncio.CancelledError:  # evicted, or closed by stop(): end normally (asyncio
            if task in self._evicted:  # 3.11 logs a connection task that ends cancelled)
                self.counters["evicted"] += 1
        except Exception:  # noqa: BLE001 - one request must not stop the server
            logger.exception("HTTP request failed")
        finally:
            self._connections.discard(task)
            self._reading.pop(task, None)
            self._streams.discard(task)
            self._evicted.discard(task)
            writer.close()

    def _evict_slowest(self) -> bool:
        """Make room by closing the connection that has waited longest for its request head;
        False when every connection is past its head (then the new one is refused)."""
        if not self._reading:
            return False
        task = next(iter(self._reading))
        del self._reading[task]
        self._connections.discard(task)
        self._evicted.add(task)
        task.cancel()
        return True

    def host_allowed(self, host: str | None) -> bool:
        """Whether a request's ``Host`` names this server (see the module's rule).

        A request without ``Host`` (HTTP/1.0; browsers always send one) is allowed.
        """
        if host is None:
            return True
        try:
            name, port = split_host(host)
        except ValueError:
            return False
        bound_host, bound_port = self.address[:2]
        if port is not None and port != bound_port:
            return False
        if name in self.allow_hosts:
            return True
        bound, ip = _ip(bound_host), _ip(name)
        if bound is not None and bound.is_unspecified:
            return ip is not None or name in ("localhost", socket.gethostname().lower())
        if ip is not None:
            return ip == bound
        return name == "localhost" and bound is not None and bound.is_loopback

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), self.request_timeout_s)
        except TimeoutError:
            self._reading.pop(task, None)
            await self._close(writer, self._response(408, b"request timeout\n"))
            return
        except asyncio.LimitOverrunError:
            self._reading.pop(task, None)
            self.counters["bad_requests"] += 1
            await self._close(writer, self._response(431, b"request head too large\n"))
            return
        except asyncio.IncompleteReadError:
            return  # closed before a whole head
        self._reading.pop(task, None)
        self.counters["requests"] += 1
        lines = head.decode("latin-1").split("\r\n")
        parts = lines[0].split()
        if len(parts) != 3 or not parts[2].startswith("HTTP/1."):
            self.counters["bad_requests"] += 1
            await self._close(writer, self._response(400, b"bad request line\n"))
            return
        method, target = parts[0], parts[1]
        path = target.split("?", 1)[0]
        hosts = [v for k, _, v in (line.partition(":") for line in lines[1:])
                 if k.strip().lower() == "host"]
        if len(hosts) > 1 or (not hosts and parts[2] != "HTTP/1.0"):
            self.counters["bad_requests"] += 1  # RFC 9112 3.2: exactly one Host in HTTP/1.1
            await self._close(writer, self._response(400, b"a request needs one Host header\n"))
            return
        if not self.host_allowed(hosts[0] if hosts else None):
            self.counters["bad_host"] += 1
            await self._close(writer, self._response(
                421, b"this Host is not served here; serve --http-allow-host NAME allows a "
                     b"name\n"))
            return
        if method not in ("GET", "HEAD"):
            await self._close(writer, self._response(405, b"only GET and HEAD\n",
                                                     extra=[("Allow", "GET, HEAD")]))
            return
        if path == "/events" and method == "GET":
            if len(self._streams) >= self.max_connections - reserved_for_requests(
                    self.max_connections):
                self.counters["refused"] += 1
                await self._close(writer, self._response(503, b"too many event streams\n"))
                return
            self._streams.add(task)
            await self._events(writer)
            return
        status, body, kind = self._route(path)
        response = self._response(status, body, kind)
        if method == "HEAD":
            response = response[:response.index(b"\r\n\r\n") + 4]
        await self._close(writer, response)

    def _route(self, path: str) -> tuple[int, bytes, str]:
        if path in ("/", "/index.html"):
            return 200, self._page or page(), "text/html; charset=utf-8"
        if path == "/api/state":
            return 200, self.state_json(), "application/json"
        if path == "/metrics":
            text = render_metrics(self._engine(), self.clock())
            return 200, text.encode(), "text/plain; version=0.0.4; charset=utf-8"
        return 404, b"not found: try /, /api/state, /metrics or /events\n", \
            "text/plain; charset=utf-8"

    @staticmethod
    def _response(status: int, body: bytes, kind: str = "text/plain; charset=utf-8",
                  extra: list[tuple[str, str]] = ()) -> bytes:
        headers = [f"HTTP/1.1 {status} {_REASONS.get(status, '')}", f"Content-Type: {kind}",
                   f"Content-Length: {len(body)}", "Cache-Control: no-store",
                   "Connection: close", *(f"{k}: {v}" for k, v in extra)]
        return ("\r\n".join(headers) + "\r\n\r\n").encode("latin-1") + body

    async def _write(self, writer: asyncio.StreamWriter, data: bytes) -> None:
        """Write ``data``; raise :class:`_SlowClient` (and abort the connection) when the
        client has not taken it within the write timeout."""
        writer.write(data)
        try:
            await asyncio.wait_for(writer.drain(), self.write_timeout_s)
        except TimeoutError:
            writer.transport.abort()
            raise _SlowClient(f"no progress in {self.write_timeout_s:g} s") from None

    async def _close(self, writer: asyncio.StreamWriter, data: bytes) -> None:
        """Send a whole response (the connection is closed after it)."""
        await self._write(writer, data)

    async def _events(self, writer: asyncio.StreamWriter) -> None:
        """One Server-Sent Events stream: a ``state`` event per change of the view.

        Every event must be taken whole (the transport buffers nothing: its high-water mark
        is 0) within the write timeout, or the stream is dropped."""
        sock = writer.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, STREAM_SEND_BUFFER_BYTES)
        writer.transport.set_write_buffer_limits(high=0)
        await self._write(writer, b"HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\n"
                                  b"Cache-Control: no-store\r\nConnection: keep-alive\r\n\r\n"
                                  b"retry: 1000\n\n")
        last: bytes | None = None
        quiet_s = 0.0
        while True:
            body = self.state_json()
            if body != last:
                await self._write(writer, b"event: state\ndata: " + body + b"\n\n")
                last, quiet_s = body, 0.0
            elif quiet_s >= KEEPALIVE_S:
                await self._write(writer, b": keepalive\n\n")
                quiet_s = 0.0
            await asyncio.sleep(self.sse_interval_s)
            quiet_s += self.sse_interval_s
