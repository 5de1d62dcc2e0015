"""No input makes the service's memory grow without bound.

Tens of thousands of spoofed peers and sysids are fed through the listening endpoint's own
receive path (loopback cannot forge source addresses, so the datagrams enter where the socket
hands them over). Every table that an attacker can grow is checked against its cap, and
traced memory after a second, equal flood must not have grown with it.
"""

from __future__ import annotations

import asyncio
import gc
import random
import sys
import time
import tracemalloc

import pytest
from fakes import KEY, Harness, run

from mavroute.control.notices import NOTICE_MEMORY
from mavroute.link.codec import Codec
from mavroute.link.events import AttackNotice, FlowRequest, PositionReport, QueueReport
from mavroute.link.transport import MAX_PEERS
from mavroute.logutil import MAX_KEYS, LogLimiter

pytestmark = pytest.mark.loopback

MAX_FLOWS = 16


def spoofed_datagrams(rng: random.Random, count: int, key: bytes | None = None):
    """(datagram, address) pairs from ``count`` different addresses and random sysids.

    A quarter are cut in the middle of a frame, so that every peer leaves a fragment for the
    per-peer parser to keep; the rest are positions, queues, notices and flow requests from
    any sysid, about any sysid, with any seq.
    """
    senders = {}
    for k in range(count):
        sysid = rng.randint(1, 255)
        compid = rng.randint(0, 255) if key is not None else 1
        link = rng.randint(0, 3)
        codec = senders.get((sysid, compid, link))
        if codec is None:
            codec = senders[(sysid, compid, link)] = Codec(sysid, compid, signing_key=key,
                                                           link_id=link)
            if len(senders) > 2000:
                senders.pop(next(iter(senders)))
        kind = k % 4
        # Within about 5 km of FRAME's origin (47 N, 8 E), 100 m MSL.
        fix = (470_000_000 + rng.randint(-450_000, 450_000),
               80_000_000 + rng.randint(-650_000, 650_000), 100_000)
        if kind == 0:
            packet = codec.encode(PositionReport(sysid, compid, 0, *fix))
            packet = packet[: rng.randint(1, len(packet) - 1)]  # a fragment to keep
        elif kind == 1:
            packet = codec.encode(PositionReport(sysid, compid, 0, *fix))
            packet += codec.encode(QueueReport(sysid, compid, rng.randint(0, 65535), 512))
        elif kind == 2:
            packet = codec.encode(AttackNotice(sysid, compid, 0, rng.randint(0, 65535),
                                               rng.randint(1, 254), rng.randint(0, 1)))
        else:
            packet = codec.encode(FlowRequest(sysid, compid, rng.randint(1, 254),
                                              rng.randint(1, 254), rng.randint(0, 1)))
        host = f"127.{(k >> 16) & 255}.{(k >> 8) & 255}.{k & 255 or 1}"
        yield packet, (host, 1024 + k % 60000)


async def feed(service, datagrams) -> None:
    """Hand each datagram to the endpoint as its socket would (a round of one), letting the
    loop run."""
    deliver = service.endpoint._deliver
    for k, (data, addr) in enumerate(datagrams):
        deliver([(data, addr)])
        if k % 256 == 0:
            await asyncio.sleep(0)


async def quiet(service) -> None:
    """Wait (with a deadline) until no recompute runs or is due, then collect garbage."""
    deadline = time.monotonic() + 10
    while service.router.busy or service.router.due(service.clock()):
        assert time.monotonic() < deadline, "the service never went quiet"
        await asyncio.sleep(0.01)
    gc.collect()


def heap_bytes() -> int:
    """Traced heap, without the topology's numpy matrices (they live in the fixed 254-slot
    space and one may be mid-recompute at either measurement) and without log records, which
    pytest's capture keeps for the report (on a loaded machine UAVs time out and warn while
    the datagrams are fed; a running service keeps no record), nor the rate limiters' keys
    and messages that go with them (each limiter keeps at most MAX_KEYS keys: asserted in
    :func:`assert_bounded`)."""
    snapshot = tracemalloc.take_snapshot().filter_traces([
        tracemalloc.Filter(False, "*/topology.py"), tracemalloc.Filter(False, "*/numpy/*"),
        tracemalloc.Filter(False, "*/logging/*"), tracemalloc.Filter(False, "*/_pytest/*"),
        tracemalloc.Filter(False, "*/mavroute/logutil.py")])
    return sum(stat.size for stat in snapshot.statistics("filename"))


def assert_bounded(service) -> None:
    codec, router, swarm = service.codec, service.router, service.router.nodes
    assert len(service.endpoint.peers) <= MAX_PEERS
    assert codec.peer_count <= codec.max_peers
    assert codec.stream_count <= codec.max_streams
    assert len(swarm.addresses) <= 256 and len(swarm.address_conflicts) <= 254
    assert router.notices.senders() <= 255
    assert all(len(router.notices.remembered(s)) <= NOTICE_MEMORY for s in range(256))
    assert len(router.flows) <= MAX_FLOWS
    assert len(router.tables) <= MAX_FLOWS and len(router.q_destinations()) <= MAX_FLOWS
    assert len(router.reports) <= router.reports.maxlen
    assert len(router.rates) <= router.rates.max_entries
    assert service.held_acks == 0  # no state dir: nothing waits
    limiters = [v for owner in (service, service.engine, router, router.notices, swarm, codec,
                                service.endpoint)
                for v in vars(owner).values() if isinstance(v, LogLimiter)]
    assert len(limiters) >= 5 and all(len(limiter) <= MAX_KEYS for limiter in limiters)


@pytest.mark.slow
@pytest.mark.parametrize("keyed", [False, True], ids=["unsigned", "signed"])
def test_tens_of_thousands_of_spoofed_peers_and_sysids_leave_every_table_within_its_cap(keyed):
    async def body():
        rng = random.Random(7)
        config = dict(flows=(), algorithm="dijkstra", max_flows=MAX_FLOWS, max_speed_mps=None,
                      record_sent=False)
        if keyed:
            config["signing_key"] = KEY
        async with Harness(**config) as h:
            service = h.service
            if keyed:  # a small stream table, to see it stay at its cap
                service.codec.max_streams = 512
            first = list(spoofed_datagrams(rng, 24_000, KEY if keyed else None))
            second = list(spoofed_datagrams(rng, 8_000, KEY if keyed else None))
            await feed(service, first)
            assert_bounded(service)
            assert service.codec.peer_count == service.codec.max_peers  # the cap was reached
            assert len(service.endpoint.peers) == MAX_PEERS
            if keyed:
                assert service.codec.stream_count == 512
            tracemalloc.start()
            try:
                await feed(service, first[:2000])  # warm every cache once more
                await quiet(service)
                baseline = heap_bytes()
                await feed(service, second)
                await quiet(service)
                grown = heap_bytes()
            finally:
                tracemalloc.stop()
            leak_bytes = sum(sys.getsizeof(data) for data, _ in second)
            print(f"heap after 8 000 more spoofed datagrams: {grown - baseline:+d} bytes "
                  f"(keeping just their bytes would be {leak_bytes})")
            assert_bounded(service)
            assert service.counters["datagrams_in"] == 34_000
            assert service.codec.drops["handler_error"] == 0
            assert service.counters["handler_errors"] == 0
            assert len(service.router.nodes.seen_sysids()) <= 253
            # 8 000 more hostile datagrams, and the traced heap grew by clearly less than
            # keeping only their bytes would cost. The bounded tables refill in a sawtooth
            # (heard times up to HEARD_MAX, then pruned; dict resizes), so where a measurement
            # falls moves it: 0.43 to 0.59 of their bytes over eight runs on 2 loaded cores;
            # a leak of the datagrams is 1.0 and the one a954371 fixed was 2.8.
            assert grown - baseline < 0.8 * leak_bytes, f"grew {grown - baseline} bytes"

    run(body())
