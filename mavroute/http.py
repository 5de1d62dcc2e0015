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
Every connection is closed after its response (but the event streams); there are at most
``max_connections`` at once, a request must arrive within ``request_timeout_s`` and its head
must fit in :data:`MAX_HEAD_BYTES`. Anything else gets a plain error status, never a crash.
"""

from __future__ import annotations

import asyncio
import json
import logging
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

_REASONS = {200: "OK", 400: "Bad Request", 404: "Not Found", 405: "Method Not Allowed",
            408: "Request Timeout", 431: "Request Header Fields Too Large",
            503: "Service Unavailable"}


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
    """

    def __init__(self, engine: Callable, clock: Callable[[], float] = time.time,
                 host: str = "127.0.0.1", port: int = 8080,
                 max_connections: int = DEFAULT_MAX_CONNECTIONS,
                 sse_interval_s: float = DEFAULT_SSE_INTERVAL_S,
                 request_timeout_s: float = 5.0):
        self._engine = engine
        self.clock = clock
        self.host, self.port = host, port
        self.max_connections = max_connections
        self.sse_interval_s = sse_interval_s
        self.request_timeout_s = request_timeout_s
        self.counters: dict[str, int] = {"requests": 0, "refused": 0, "bad_requests": 0}
        self._server: asyncio.base_events.Server | None = None
        self._connections: set[asyncio.Task] = set()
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
        key = (id(engine), engine.router.route_version, engine.nodes.version,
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
        if len(self._connections) >= self.max_connections:
            self.counters["refused"] += 1
            try:
                await self._close(writer, self._response(503, b"too many connections\n"))
            finally:
                writer.close()
            return
        self._connections.add(task)
        try:
            await self._handle(reader, writer)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass  # the client went away
        except Exception:  # noqa: BLE001 - one request must not stop the server
            logger.exception("HTTP request failed")
        finally:
            self._connections.discard(task)
            writer.close()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), self.request_timeout_s)
        except TimeoutError:
            await self._close(writer, self._response(408, b"request timeout\n"))
            return
        except asyncio.LimitOverrunError:
            self.counters["bad_requests"] += 1
            await self._close(writer, self._response(431, b"request head too large\n"))
            return
        except asyncio.IncompleteReadError:
            return  # closed before a whole head
        self.counters["requests"] += 1
        request_line = head.split(b"\r\n", 1)[0].decode("latin-1")
        parts = request_line.split()
        if len(parts) != 3 or not parts[2].startswith("HTTP/1."):
            self.counters["bad_requests"] += 1
            await self._close(writer, self._response(400, b"bad request line\n"))
            return
        method, target = parts[0], parts[1]
        path = target.split("?", 1)[0]
        if method not in ("GET", "HEAD"):
            await self._close(writer, self._response(405, b"only GET and HEAD\n",
                                                     extra=[("Allow", "GET, HEAD")]))
            return
        if path == "/events" and method == "GET":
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

    @staticmethod
    async def _close(writer: asyncio.StreamWriter, data: bytes) -> None:
        writer.write(data)
        try:
            await writer.drain()
        except ConnectionError:
            pass

    async def _events(self, writer: asyncio.StreamWriter) -> None:
        """One Server-Sent Events stream: a ``state`` event per change of the view."""
        writer.write(b"HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\n"
                     b"Cache-Control: no-store\r\nConnection: keep-alive\r\n\r\n"
                     b"retry: 1000\n\n")
        await writer.drain()
        last: bytes | None = None
        quiet_s = 0.0
        while True:
            body = self.state_json()
            if body != last:
                writer.write(b"event: state\ndata: " + body + b"\n\n")
                last, quiet_s = body, 0.0
            elif quiet_s >= KEEPALIVE_S:
                writer.write(b": keepalive\n\n")
                quiet_s = 0.0
            await writer.drain()  # a client that stops reading is dropped when its buffer fills
            await asyncio.sleep(self.sse_interval_s)
            quiet_s += self.sse_interval_s
