"""UDP transport over real 127.0.0.1 sockets: parsing, udpin/udpout, peers, errors."""

from __future__ import annotations

import asyncio
import socket

import pytest

from mavroute.link.codec import Codec
from mavroute.link.events import PositionReport, RouteUpdate
from mavroute.link import transport
from mavroute.link.transport import MAX_DATAGRAMS_PER_WAKEUP, Endpoint, open_udp, parse_endpoint

pytestmark = pytest.mark.loopback


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, timeout=10))


async def wait_for(predicate, timeout_s: float = 2.0) -> None:
    """Poll until predicate() is true; fail the test after timeout_s."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not predicate():
        if loop.time() > deadline:
            raise AssertionError("timed out waiting on loopback")
        await asyncio.sleep(0.005)


# ---------------------------------------------------------------- parse_endpoint


@pytest.mark.parametrize(
    "spec, expected",
    [
        ("udpin:127.0.0.1:14550", Endpoint("udpin", "127.0.0.1", 14550)),
        ("udpout:127.0.0.1:14550", Endpoint("udpout", "127.0.0.1", 14550)),
        ("udpin:0.0.0.0:0", Endpoint("udpin", "0.0.0.0", 0)),
        ("udpout:localhost:1", Endpoint("udpout", "localhost", 1)),
        ("udpin:[::1]:14550", Endpoint("udpin", "::1", 14550)),
        ("udpout:[::1]:14550", Endpoint("udpout", "::1", 14550)),
    ],
)
def test_parse_endpoint_accepts_mavutil_strings(spec, expected):
    mode, host, port = parse_endpoint(spec)
    assert (mode, host, port) == expected
    assert str(parse_endpoint(spec)) == spec


def test_udp_is_mavutils_alias_of_udpin():
    assert parse_endpoint("udp:0.0.0.0:14550") == Endpoint("udpin", "0.0.0.0", 14550)
    assert parse_endpoint("udp:[::1]:14550") == Endpoint("udpin", "::1", 14550)


@pytest.mark.parametrize(
    "spec, reason",
    [
        ("127.0.0.1:14550", "unknown scheme"),
        ("tcp:127.0.0.1:5760", "unknown scheme"),
        ("udpin:127.0.0.1", "no port"),
        ("udpin:14550", "no port"),
        ("udpin::14550", "no host"),
        ("udpin:127.0.0.1:port", "not a number"),
        ("udpin:127.0.0.1:65536", "outside 0..65535"),
        ("udpout:127.0.0.1:0", "outside 1..65535"),
        ("udpin:127.0.0.1:-1", "not a number"),
        ("udpin:[::1:14550", "unclosed IPv6 bracket"),
        ("udpin:::1:14550", "IPv6 host in brackets"),
        ("", "expected udpin:HOST:PORT"),
        ("udp:127.0.0.1", "no port"),
        ("udpout:[::1]14550", "unclosed IPv6 bracket"),
        ("udpin:[]:14550", "no host"),
    ],
)
def test_parse_endpoint_rejects_bad_strings_clearly(spec, reason):
    with pytest.raises(ValueError, match="expected udpin:HOST:PORT or udpout:HOST:PORT") as info:
        parse_endpoint(spec)
    assert reason in str(info.value) and repr(spec) in str(info.value)


# ---------------------------------------------------------------- loopback traffic


def test_udpout_reaches_udpin_which_learns_the_peer_and_replies():
    async def scenario():
        to_server, to_client = [], []
        server = await open_udp("udpin:127.0.0.1:0", lambda data, addr: to_server.append((data, addr)))
        host, port = server.local_address
        assert host == "127.0.0.1" and port > 0
        client = await open_udp(f"udpout:127.0.0.1:{port}", lambda data, addr: to_client.append((data, addr)))
        try:
            assert client.send(b"hello")
            await wait_for(lambda: to_server)
            data, addr = to_server[0]
            assert data == b"hello" and addr == client.local_address
            assert server.last_peer == addr and addr in server.peers
            assert server.send(b"reply")  # addr=None: the most recently heard peer
            assert server.send(b"again", addr)
            await wait_for(lambda: len(to_client) == 2)
            assert [d for d, _ in to_client] == [b"reply", b"again"]
            assert to_client[0][1] == ("127.0.0.1", port)
            assert (client.datagrams_out, server.datagrams_in, server.datagrams_out, client.datagrams_in) == (1, 1, 2, 2)
            assert server.bytes_in == 5 and not server.send_errors and not client.send_errors
        finally:
            client.close()
            server.close()

    run(scenario())


def test_codec_over_loopback_service_receives_positions_and_answers_the_uav():
    async def scenario():
        service_codec, uav_codec = Codec(245, 191), Codec(3, 1)
        at_service, at_uav = [], []
        server = await open_udp(
            "udpin:127.0.0.1:0", lambda data, addr: at_service.extend((e, addr) for e in service_codec.receive(data, addr))
        )
        client = await open_udp(
            f"udpout:127.0.0.1:{server.local_address[1]}", lambda data, addr: at_uav.extend(uav_codec.receive(data, addr))
        )
        try:
            fixes = [PositionReport(3, 1, t, 473977420 + t, 85455940, 488000) for t in range(50)]
            for fix in fixes:
                client.send(uav_codec.encode(fix))
            await wait_for(lambda: len(at_service) == len(fixes))
            assert [e for e, _ in at_service] == fixes
            uav_address = at_service[0][1]
            server.send(service_codec.encode(RouteUpdate(3, 0, 9, 4, 2, 1000, 1)), uav_address)
            await wait_for(lambda: at_uav)
            assert (at_uav[0].next_hop, at_uav[0].sysid) == (4, 245)
        finally:
            client.close()
            server.close()

    run(scenario())


def test_localhost_binds_ipv4_so_ipv4_peers_reach_it():
    async def scenario():
        got = []
        server = await open_udp("udpin:localhost:0", lambda data, addr: got.append(addr))
        client = await open_udp(f"udpout:127.0.0.1:{server.local_address[1]}", lambda data, addr: None)
        try:
            assert server.local_address[0] == "127.0.0.1"
            client.send(b"x")
            await wait_for(lambda: got)
        finally:
            client.close()
            server.close()

    run(scenario())


def test_udpin_send_without_any_peer_is_counted_not_raised():
    async def scenario():
        server = await open_udp("udpin:127.0.0.1:0", lambda data, addr: None)
        try:
            assert server.send(b"x") is False
            assert server.send_errors == {"no_peer": 1}
        finally:
            server.close()

    run(scenario())


def test_socket_send_errors_are_counted_and_never_crash():
    async def scenario():
        server = await open_udp("udpin:127.0.0.1:0", lambda data, addr: None)
        try:
            assert server.send(b"x", ("127.0.0.1", 0)) is False  # the kernel refuses port 0
            assert server.send(b"x", ("not an address",)) is False
            assert server.send(b"x", ("127.0.0.1", "14550")) is False
            assert server.send_errors["bad_address"] == 2 and sum(server.send_errors.values()) == 3
            assert server.datagrams_out == 0
            assert not server.closed  # a bad address must not kill the socket
            client = await open_udp(f"udpout:127.0.0.1:{server.local_address[1]}", lambda data, addr: None)
            client.send(b"ping")
            await wait_for(lambda: server.last_peer is not None)
            assert server.send(b"pong") is True
            client.close()
        finally:
            server.close()

    run(scenario())


def test_unreachable_udpout_peer_is_reported_as_connection_refused():
    async def scenario():
        probe = await open_udp("udpin:127.0.0.1:0", lambda data, addr: None)
        port = probe.local_address[1]
        probe.close()  # nothing listens on this port now
        client = await open_udp(f"udpout:127.0.0.1:{port}", lambda data, addr: None)
        try:
            client.send(b"x")
            await wait_for(lambda: client.send_errors)
            assert client.send_errors == {"ConnectionRefusedError": 1}
        finally:
            client.close()

    run(scenario())


def test_udpout_refuses_another_destination():
    async def scenario():
        client = await open_udp("udpout:127.0.0.1:9", lambda data, addr: None)
        try:
            with pytest.raises(ValueError, match="sends only to"):
                client.send(b"x", ("127.0.0.1", 10))
        finally:
            client.close()

    run(scenario())


def test_a_failing_handler_is_counted_and_the_endpoint_keeps_receiving():
    async def scenario():
        seen = []

        def handler(data, addr):
            seen.append(data)
            if data == b"boom":
                raise RuntimeError("handler bug")

        server = await open_udp("udpin:127.0.0.1:0", handler)
        client = await open_udp(f"udpout:127.0.0.1:{server.local_address[1]}", lambda data, addr: None)
        try:
            client.send(b"boom")
            client.send(b"fine")
            await wait_for(lambda: len(seen) == 2)
            assert server.callback_errors == 1 and seen == [b"boom", b"fine"]
        finally:
            client.close()
            server.close()

    run(scenario())


def test_close_is_idempotent_and_send_after_close_is_counted():
    async def scenario():
        server = await open_udp("udpin:127.0.0.1:0", lambda data, addr: None)
        server.close()
        server.close()
        assert server.closed
        assert server.send(b"x", ("127.0.0.1", 9)) is False
        assert server.send_errors == {"closed": 1}
        with pytest.raises(RuntimeError, match="closed"):
            server.local_address

    run(scenario())


def test_binding_a_port_in_use_names_the_endpoint():
    async def scenario():
        first = await open_udp("udpin:127.0.0.1:0", lambda data, addr: None)
        port = first.local_address[1]
        try:
            with pytest.raises(OSError, match=f"cannot open udpin:127.0.0.1:{port}"):
                await open_udp(f"udpin:127.0.0.1:{port}", lambda data, addr: None)
        finally:
            first.close()

    run(scenario())


def _has_ipv6_loopback() -> bool:
    if not socket.has_ipv6:
        return False
    try:
        with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as probe:
            probe.bind(("::1", 0))
    except OSError:
        return False
    return True


@pytest.mark.skipif(not _has_ipv6_loopback(), reason="this machine has no IPv6 loopback (::1)")
def test_ipv6_udpin_and_udpout_over_the_loopback():
    async def scenario():
        to_server, to_client = [], []
        server = await open_udp("udpin:[::1]:0", lambda data, addr: to_server.append((data, addr)))
        port = server.local_address[1]
        client = await open_udp(f"udpout:[::1]:{port}", lambda data, addr: to_client.append(data))
        try:
            assert client.send(b"hello")
            await wait_for(lambda: to_server)
            data, addr = to_server[0]
            assert data == b"hello" and addr[0] == "::1" and addr[:2] == client.local_address[:2]
            assert server.send(b"reply")
            await wait_for(lambda: to_client)
            assert to_client == [b"reply"] and not server.send_errors and not client.send_errors
        finally:
            client.close()
            server.close()

    run(scenario())


def test_udp_alias_opens_a_listening_endpoint():
    async def scenario():
        got = []
        server = await open_udp("udp:127.0.0.1:0", lambda data, addr: got.append(data))
        client = await open_udp(f"udpout:127.0.0.1:{server.local_address[1]}", lambda data, addr: None)
        try:
            assert server.endpoint.mode == "udpin"
            client.send(b"x")
            await wait_for(lambda: got)
        finally:
            client.close()
            server.close()

    run(scenario())


def test_one_wakeup_reads_every_waiting_datagram_up_to_the_bound():
    """A burst is read in few wakeups of the loop, not one per datagram, and in order."""
    async def scenario():
        got = []
        server = await open_udp("udpin:127.0.0.1:0", lambda data, addr: got.append(data))
        client = await open_udp(f"udpout:127.0.0.1:{server.local_address[1]}", lambda data, addr: None)
        try:
            burst = [b"%d" % k for k in range(MAX_DATAGRAMS_PER_WAKEUP + 36)]
            for datagram in burst:  # no await: they all wait in the socket
                client.send(datagram)
            seen = []
            while len(got) < len(burst):
                await asyncio.sleep(0)  # one turn of the loop: at most one wakeup of the reader
                if got and (not seen or seen[-1] != len(got)):
                    seen.append(len(got))
            assert seen == [MAX_DATAGRAMS_PER_WAKEUP, len(burst)]
            assert got == burst and server.datagrams_in == len(burst)
        finally:
            client.close()
            server.close()

    run(scenario())


class _FullSocket:
    """A socket whose send buffer is full for the first ``full`` sends."""

    def __init__(self, full: int) -> None:
        self.full, self.sent = full, []

    def sendto(self, data, addr):
        if self.full:
            self.full -= 1
            raise BlockingIOError
        self.sent.append(data)

    def fileno(self) -> int:
        return 99


class _Loop:
    def __init__(self) -> None:
        self.writers = {}

    def add_writer(self, fd, callback):
        self.writers[fd] = callback

    def remove_writer(self, fd):
        self.writers.pop(fd, None)


def test_a_send_the_socket_cannot_take_now_is_queued_in_order_and_bounded(monkeypatch):
    udp = transport.UdpEndpoint(Endpoint("udpin", "127.0.0.1", 0), lambda data, addr: None)
    udp._sock, udp._loop = _FullSocket(full=2), _Loop()
    peer = ("127.0.0.1", 9)
    assert udp.send(b"a", peer) and udp.send(b"b", peer) and udp.send(b"c", peer)
    assert udp._sock.sent == [] and 99 in udp._loop.writers  # "a" hit the full buffer: all wait
    udp._loop.writers[99]()  # writable: "a" still refused once, nothing lost
    udp._loop.writers[99]()
    assert udp._sock.sent == [b"a", b"b", b"c"] and not udp._loop.writers
    assert udp.datagrams_out == 3 and not udp.send_errors
    monkeypatch.setattr(transport, "MAX_WRITE_BUFFER_BYTES", 2)
    udp._sock.full = 1
    assert udp.send(b"xy", peer) is True and udp.send(b"z", peer) is False
    assert udp.send_errors == {"buffer_full": 1}


# ---------------------------------------------------------------- fairness under a flood


async def _burst_then_one(flood: list, last: bytes, *, priority=transport.SECURED_FIRST):
    """``flood`` from one socket, then ``last`` from another, all waiting in the socket before
    the server reads; returns the order (source, data) in which the server handed them on."""
    handled = []
    server = await open_udp("udpin:127.0.0.1:0", lambda data, addr: handled.append((addr, data)),
                            receive_buffer_bytes=4 << 20, priority=priority)
    port = server.local_address[1]
    flooder = await open_udp(f"udpout:127.0.0.1:{port}", lambda data, addr: None)
    other = await open_udp(f"udpout:127.0.0.1:{port}", lambda data, addr: None)
    try:
        for datagram in flood:  # no await: they all wait in the socket
            assert flooder.send(datagram)
        assert other.send(last)
        await asyncio.sleep(0)
        for _ in range(2000):
            if len(handled) == len(flood) + 1:
                break
            await asyncio.sleep(0.005)
        assert len(handled) == len(flood) + 1, "every datagram handed on"
        mine = other.local_address
        return [data for addr, data in handled if addr[:2] == mine[:2] and addr[1] == mine[1]], \
            [k for k, (addr, _) in enumerate(handled) if addr[1] == mine[1]][0], handled
    finally:
        flooder.close()
        other.close()
        server.close()


def test_a_source_flooding_the_socket_gets_one_share_per_round_not_the_whole_wakeup():
    junk = [bytes([k % 250]) * 40 for k in range(200)]
    telemetry = Codec(3, 1).encode(PositionReport(3, 1, 0, 473977420, 85455940, 488000))
    mine, position, handled = run(_burst_then_one(junk, telemetry))
    assert mine == [telemetry]
    assert position == MAX_DATAGRAMS_PER_WAKEUP  # after the flooder's first share, not after all 200
    flooded = [data for addr, data in handled if data != telemetry]
    assert flooded == junk  # one source's order is kept


def test_a_notice_goes_ahead_of_its_round():
    from mavroute.link.events import AttackNotice

    junk = [b"\xfd" + bytes(39)] * 200
    notice = Codec(250, 190).encode(AttackNotice(250, 190, 0, 1, 3, 1))
    _, position, _ = run(_burst_then_one(junk, notice))
    assert position == 0
    _, position, _ = run(_burst_then_one(junk, notice, priority=None))  # arrival order in its round
    assert position == MAX_DATAGRAMS_PER_WAKEUP


def test_a_notice_goes_ahead_with_what_its_source_sent_before_it_in_order():
    from mavroute.link.events import AttackNotice

    gcs = Codec(250, 190, signing_key=bytes(range(32)))
    first, second = (gcs.encode(PositionReport(250, 190, k, 473977420, 85455940, 488000))
                     for k in (1, 2))
    notice = gcs.encode(AttackNotice(250, 190, 0, 1, 3, 1))
    other = Codec(3, 1).encode(PositionReport(3, 1, 0, 473977420, 85455940, 488000))
    _, position, handled = run(_burst_then_one([first, notice, second], other))
    # before: the notice alone went first, and the service refused first as replayed
    assert [data for _, data in handled if data != other] == [first, notice, second]
    assert position == 3


def test_64_kb_datagrams_cost_their_source_one_datagram_per_round():
    big = [bytes([0xFE, 0xF1]) * 30_000 for _ in range(3)]  # the worst case of issue 9, 60 KB each
    telemetry = Codec(3, 1).encode(PositionReport(3, 1, 0, 473977420, 85455940, 488000))
    _, position, _ = run(_burst_then_one(big, telemetry))
    assert position == 1  # after one big datagram, not after all three


class _FloodSocket:
    """A socket with ``count`` datagrams waiting from one address, then nothing."""

    def __init__(self, count: int, size: int = 40) -> None:
        self.count, self.size = count, size

    def recvfrom_into(self, buffer):
        if not self.count:
            raise BlockingIOError
        self.count -= 1
        buffer[: self.size] = bytes(self.size)
        return self.size, ("127.0.0.1", 9)

    def fileno(self) -> int:
        return 98


class _RoundLoop:
    def __init__(self) -> None:
        self.soon = []

    def call_soon(self, callback):
        self.soon.append(callback)


def test_a_source_with_too_much_waiting_has_the_rest_dropped_and_counted():
    handled = []
    udp = transport.UdpEndpoint(parse_endpoint("udpin:127.0.0.1:0"), lambda d, a: handled.append(d))
    udp._sock, udp._loop = _FloodSocket(100_000), _RoundLoop()
    shares = []
    while udp._sock.count:  # the socket is read faster than the handler keeps up
        before = len(handled)
        udp._read_ready()
        shares.append(len(handled) - before)
    # Each wakeup reads more than a backlog: the source floods, so it gets a small share
    # (a source without a backlog gets MAX_DATAGRAMS_PER_WAKEUP, tested above).
    assert transport.MAX_READ_PER_WAKEUP > transport.BACKLOG_DATAGRAMS
    assert set(shares) == {transport.FLOODING_SOURCE_DATAGRAMS}
    assert udp.queued_datagrams == transport.MAX_QUEUED_PER_SOURCE - transport.FLOODING_SOURCE_DATAGRAMS
    assert udp.flood_drops == 100_000 - len(handled) - udp.queued_datagrams > 80_000
    while udp._loop.soon:  # the rounds run: what was queued is handed on
        udp._loop.soon.pop(0)()
    assert udp.queued_datagrams == 0 and len(handled) + udp.flood_drops == 100_000
    udp._sock = None


# ---------------------------------------------------------------- rounds handed on whole


def test_a_batch_handler_gets_each_round_whole_with_the_prioritised_datagrams_first():
    from mavroute.link.events import AttackNotice

    async def go():
        calls = []
        server = await open_udp("udpin:127.0.0.1:0", None, on_batch=calls.append,
                                receive_buffer_bytes=4 << 20)
        port = server.local_address[1]
        flooder = await open_udp(f"udpout:127.0.0.1:{port}", lambda data, addr: None)
        gcs = await open_udp(f"udpout:127.0.0.1:{port}", lambda data, addr: None)
        junk = [bytes([k]) * 40 for k in range(100)]
        notice = Codec(250, 190).encode(AttackNotice(250, 190, 0, 1, 3, 1))
        try:
            for datagram in junk:
                assert flooder.send(datagram)
            assert gcs.send(notice)
            for _ in range(2000):
                if sum(len(c) for c in calls) == len(junk) + 1:
                    break
                await asyncio.sleep(0.005)
            return calls, junk, notice, server.datagrams_in, server.bytes_in, \
                set(server.peers), {flooder.local_address[1], gcs.local_address[1]}
        finally:
            flooder.close()
            gcs.close()
            server.close()

    calls, junk, notice, count, size, peers, ports = run(go())
    assert calls[0] == [(notice, calls[0][0][1])]  # the notice, in a call of its own
    assert [len(c) for c in calls[1:]] == [MAX_DATAGRAMS_PER_WAKEUP, len(junk) - MAX_DATAGRAMS_PER_WAKEUP]
    assert [data for c in calls[1:] for data, _ in c] == junk  # one source's order is kept
    assert count == len(junk) + 1 and size == 40 * len(junk) + len(notice)
    assert {p[1] for p in peers} == ports


def test_an_endpoint_takes_exactly_one_handler():
    where = Endpoint("udpin", "127.0.0.1", 0)
    with pytest.raises(ValueError, match="exactly one"):
        transport.UdpEndpoint(where, None)
    with pytest.raises(ValueError, match="exactly one"):
        transport.UdpEndpoint(where, lambda d, a: None, on_batch=lambda items: None)


def test_a_failing_batch_handler_is_counted_and_the_endpoint_keeps_reading():
    def boom(items):
        raise RuntimeError("handler bug")

    udp = transport.UdpEndpoint(parse_endpoint("udpin:127.0.0.1:0"), None, on_batch=boom)
    udp._sock, udp._loop = _FloodSocket(3), _RoundLoop()
    udp._read_ready()
    assert udp.callback_errors == 1 and udp.datagrams_in == 3 and not udp._sock.count
