"""``serve --http`` against clients that misbehave: event streams that never read, slowloris
heads, and requests for a ``Host`` that is not the service (DNS rebinding).

Each is reproduced against a real ``mavroute serve`` over loopback where the failure was seen
there, with the legitimate requests a user (or ``mavroute status``) makes beside them.
"""

from __future__ import annotations

import asyncio
import socket
import time

import pytest
from fakes import SERVE_WAIT_S as WAIT_S
from fakes import Serve, free_tcp_port, free_udp_port

from mavroute.control.engine import Engine, ServiceConfig
from mavroute.http import HttpServer

pytestmark = pytest.mark.loopback


def serve_http(*extra: str) -> tuple[Serve, int]:
    port = free_tcp_port()
    serve = Serve("--listen", f"udpin:127.0.0.1:{free_udp_port()}", "--origin", "47,8,100",
                  "--flow", "1:5", "--status", "0", "--http", f"127.0.0.1:{port}", *extra)
    deadline = time.monotonic() + WAIT_S
    while not serve.find("live view on"):
        if time.monotonic() > deadline or serve.proc.poll() is not None:
            serve.stop()
            pytest.fail(f"serve did not start its live view:\n{serve.text()}")
        time.sleep(0.05)
    return serve, port


def request(port: int, path: str = "/api/state", host: str | None = "127.0.0.1",
            timeout: float = 10.0) -> int:
    """One GET over a fresh connection; the response's status code (0: no response)."""
    head = f"GET {path} HTTP/1.1\r\n" + (f"Host: {host}\r\n" if host is not None else "")
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall((head + "Connection: close\r\n\r\n").encode())
        data = b""
        while b"\r\n" not in data:
            chunk = s.recv(4096)
            if not chunk:
                return 0
            data += chunk
    return int(data.split()[1])


def stuck_stream(port: int) -> socket.socket:
    """A client that asks for /events and never reads a byte (a small receive window)."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    s.sendall(b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    return s


def test_event_streams_that_never_read_leave_room_for_requests():
    """32 ``GET /events`` clients that never read took every connection: each other request
    got 503 for as long as they stayed."""
    serve, port = serve_http()
    clients = []
    try:
        clients = [stuck_stream(port) for _ in range(32)]
        time.sleep(1.0)  # every stream is open and has had its first events
        codes = []
        for _ in range(24):
            codes.append(request(port))
            time.sleep(0.05)
        assert codes == [200] * 24, codes
        assert request(port, "/metrics") == 200
    finally:
        for s in clients:
            s.close()
        code = serve.stop()
    assert code == 0, serve.text()


def test_slowloris_heads_do_not_lock_out_fresh_requests():
    """34 connections that send their head a byte at a time made 21 of 24 GETs fail with 503
    over 12 s: a fresh request now closes the one that waited longest for its head."""
    serve, port = serve_http()
    slow = []
    try:
        for _ in range(34):
            s = socket.create_connection(("127.0.0.1", port), timeout=5)
            s.sendall(b"GET / HTTP/1.1\r\n")
            slow.append(s)
        codes = []
        started = time.monotonic()
        while len(codes) < 24:
            for s in slow:  # keep every head alive, as slowloris does
                try:
                    s.sendall(b"X")
                except OSError:
                    pass
            codes.append(request(port))
            time.sleep(0.1)
        assert codes == [200] * 24, codes
        assert time.monotonic() - started < 12
    finally:
        for s in slow:
            s.close()
        code = serve.stop()
    assert code == 0, serve.text()


def test_a_stream_whose_client_stops_reading_is_dropped():
    """``writer.drain()`` had no timeout: a stream whose client stopped reading held its task
    and connection for good. It is now dropped once a write waits past the write timeout."""
    ticks = iter(range(10**9))

    async def body():
        server = HttpServer(lambda: engine, clock=lambda: float(next(ticks)), port=0,
                            sse_interval_s=0.001, write_timeout_s=0.5)
        await server.start()
        try:
            port = server.address[1]
            s = await asyncio.to_thread(stuck_stream, port)
            try:
                deadline = time.monotonic() + WAIT_S
                while server.counters["slow_clients"] == 0:
                    assert time.monotonic() < deadline, server.counters
                    await asyncio.sleep(0.05)
                assert not server._connections  # the stream's task ended
            finally:
                s.close()
        finally:
            await server.stop()

    engine = Engine(ServiceConfig(flows=tuple((1, d) for d in range(2, 60))))
    asyncio.run(asyncio.wait_for(body(), 3 * WAIT_S))


def test_only_the_bound_address_and_allowed_names_are_served():
    """Any ``Host`` was accepted, so a web page could read /api/state by DNS rebinding."""
    serve, port = serve_http("--http-allow-host", "Ground.Station.lan")
    try:
        assert request(port, host=f"attacker.example:{port}") == 421
        assert request(port, "/events", host="attacker.example") == 421
        assert request(port, host=f"127.0.0.2:{port}") == 421
        assert request(port, host=f"127.0.0.1:{port + 1}") == 421  # not this server's port
        assert request(port, host=None) == 400  # HTTP/1.1 needs one Host
        assert request(port, host=f"127.0.0.1:{port}") == 200
        assert request(port, host=f"localhost:{port}") == 200  # bound to loopback
        assert request(port, host=f"ground.station.lan:{port}") == 200
    finally:
        code = serve.stop()
    assert code == 0, serve.text()
