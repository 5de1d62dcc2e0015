"""A flood of hostile datagrams at a running service over loopback.

30 000 datagrams in six kinds, each kind from its own socket: random bytes with no MAVLink
start byte, arbitrary random bytes, valid packets cut short, valid packets with bit flips,
valid fixes that spoof the swarm's own sysids from another address, and valid fixes with an
impossible latitude. Meanwhile the real UAVs keep reporting and an attack notice arrives.

Afterwards: the service is alive, its routes are the optimum around the attacked UAV, every
datagram was received, and the drop counters match, reason by reason, what an offline codec
counts for the same bytes (so nothing was lost, crashed or counted twice). The kinds whose
outcome is certain are checked against exact numbers too.
"""

from __future__ import annotations

import asyncio
import random
from collections import Counter

import pytest
from fakes import FRAME, GCS, LAYOUT, Harness, optimum, run, until

from mavroute.link.codec import Codec
from mavroute.link.events import ACCEPTED, AttackNotice, Heartbeat, PositionReport, QueueReport
from mavroute.link.transport import open_udp

pytestmark = pytest.mark.loopback

PER_KIND = 5000
BATCH = 200  # datagrams in flight at once: well inside any socket buffer, so none is lost


def no_stx_bytes(rng: random.Random) -> bytes:
    return bytes(rng.choice(range(0xFD)) for _ in range(rng.randint(1, 300)))


def random_bytes(rng: random.Random) -> bytes:
    return rng.randbytes(rng.randint(1, 300))


def valid_packet(rng: random.Random, codec: Codec) -> bytes:
    lat, lon, alt = FRAME.to_geodetic(rng.uniform(0, 900), rng.uniform(-200, 600), 100.0)
    kind = rng.randrange(3)
    if kind == 0:
        return codec.encode(PositionReport(codec.sysid, 1, rng.randrange(1 << 32), lat, lon, alt))
    if kind == 1:
        return codec.encode(QueueReport(codec.sysid, 1, rng.randrange(65536), 512))
    return codec.encode(Heartbeat(codec.sysid, 1, 2, 3))


def truncated(rng: random.Random, codec: Codec) -> bytes:
    packet = valid_packet(rng, codec)
    return packet[: rng.randint(1, len(packet) - 1)]


def bit_flipped(rng: random.Random, codec: Codec) -> bytes:
    packet = bytearray(valid_packet(rng, codec))
    for bit in rng.sample(range(8 * len(packet)), rng.randint(1, 3)):  # distinct: none cancel
        packet[bit // 8] ^= 1 << (bit % 8)
    return bytes(packet)


def spoofed_fix(rng: random.Random, codecs: dict) -> bytes:
    """A valid fix for one of the swarm's own UAVs, far from where it is."""
    codec = codecs[rng.choice(list(LAYOUT))]
    lat, lon, alt = FRAME.to_geodetic(rng.uniform(-3000, 3000), rng.uniform(-3000, 3000), 100.0)
    return codec.encode(PositionReport(codec.sysid, 1, 0, lat, lon, alt))


def impossible_fix(rng: random.Random, codec: Codec) -> bytes:
    return codec.encode(PositionReport(codec.sysid, 1, 0, rng.choice((-1, 1)) * 950_000_000,
                                       80_000_000, 100_000))


def flood(rng: random.Random) -> dict[str, list[bytes]]:
    """The datagrams of each kind, in sending order."""
    strangers = Codec(100, 1)
    spoof_codecs = {s: Codec(s, 1) for s in LAYOUT}
    return {
        "no_stx": [no_stx_bytes(rng) for _ in range(PER_KIND)],
        "random": [random_bytes(rng) for _ in range(PER_KIND)],
        "truncated": [truncated(rng, strangers) for _ in range(PER_KIND)],
        "bit_flipped": [bit_flipped(rng, strangers) for _ in range(PER_KIND)],
        "spoofed": [spoofed_fix(rng, spoof_codecs) for _ in range(PER_KIND)],
        "impossible": [impossible_fix(rng, Codec(rng.randint(1, 254), 1)) for _ in range(PER_KIND)],
    }


def offline_counts(datagrams: list[bytes]) -> Codec:
    """What a fresh codec with the service's configuration counts for the same bytes."""
    replica = Codec(245, 191)
    for data in datagrams:
        replica.receive(data, "peer")
    replica.flush()
    return replica


@pytest.mark.slow
def test_a_flood_of_hostile_datagrams_is_counted_to_the_last_one_and_routes_stay_optimal():
    kinds = flood(random.Random(2024))

    async def body():
        async with Harness(flows=((1, 5), (7, 4)), record_sent=False) as h:
            service = h.service

            def legit():
                """Datagrams the real swarm and the ground station sent so far."""
                return sum(u.endpoint.datagrams_out for u in [*h.uavs.values(), h.gcs] if u)

            await h.fly()
            await h.until_chain(1, 5, optimum(1, 5))
            await h.until_chain(7, 4, optimum(7, 4))
            stop = asyncio.Event()

            async def keep_reporting():  # the real swarm goes on meanwhile
                while not stop.is_set():
                    for sysid, uav in h.uavs.items():
                        if sysid != 3 or not service.router.nodes.attacked:
                            uav.report()
                    await asyncio.sleep(0.2)

            host, port = service.local_address[:2]
            sockets = {k: await open_udp(f"udpout:{host}:{port}", lambda d, a: None) for k in kinds}
            reporter = asyncio.create_task(keep_reporting())
            gcs = await h.ground()
            sent = 0
            try:
                turns = [k for k, datagrams in kinds.items() for _ in datagrams]
                random.Random(1).shuffle(turns)  # the kinds interleave; each keeps its order
                queues = {k: iter(datagrams) for k, datagrams in kinds.items()}
                order = [(k, next(queues[k])) for k in turns]
                for start in range(0, len(order), BATCH):
                    for kind, data in order[start:start + BATCH]:
                        assert sockets[kind].send(data)
                    sent += len(order[start:start + BATCH])
                    if start == len(order) // 2 // BATCH * BATCH:
                        gcs.send(AttackNotice(GCS, 190, 0, 1, 3, 1))  # an attack mid-flood
                    await until(lambda: service.counters["datagrams_in"] >= sent + legit(),
                                what=f"{sent} flood datagrams received")
                await until(lambda: gcs.acks(), what="the ACK")
                assert gcs.acks()[0].result == ACCEPTED
                await h.until_chain(1, 5, optimum(1, 5, attacked=[3]))
                await h.until_chain(7, 4, optimum(7, 4, attacked=[3]))
            finally:
                stop.set()
                await reporter
                for sock in sockets.values():
                    sock.close()
            await until(lambda: service.counters["datagrams_in"] == sent + legit(),
                        what="the last legitimate datagrams")
            return service, sent, legit()

    service, sent, legit_sent = run(body())
    service.codec.flush()
    replicas = {kind: offline_counts(datagrams) for kind, datagrams in kinds.items()}
    expected_drops = sum((r.drops for r in replicas.values()), Counter())
    expected_decoded = sum((r.decoded for r in replicas.values()), Counter())
    for kind, replica in replicas.items():
        print(f"{kind:12s} {PER_KIND} sent: decoded {dict(replica.decoded)}, dropped {dict(replica.drops)}")
    print(f"service: {service.counters['datagrams_in']} datagrams in, drops {dict(service.drops())}")

    assert sent == 6 * PER_KIND and service.counters["datagrams_in"] == sent + legit_sent
    assert service.codec.drops["handler_error"] == 0 and service.counters["handler_errors"] == 0
    # Every flood datagram is counted as the offline codec counts it; the swarm's own
    # traffic dropped nothing and decoded one message per datagram.
    assert service.codec.drops == expected_drops
    assert sum(service.codec.decoded.values()) == sum(expected_decoded.values()) + legit_sent
    # The kinds whose outcome is certain, exactly:
    assert replicas["no_stx"].drops == {"not_mavlink": PER_KIND}
    assert replicas["spoofed"].decoded == {"GLOBAL_POSITION_INT": PER_KIND}
    assert service.router.nodes.drops["address_conflict"] == PER_KIND
    assert replicas["impossible"].drops == {"impossible_value": PER_KIND}
    assert not replicas["truncated"].decoded and not replicas["bit_flipped"].decoded
    for kind in ("random", "truncated", "bit_flipped"):
        assert 0 < sum(replicas[kind].drops.values()) <= PER_KIND


def test_under_a_burst_from_one_socket_the_notice_is_handled_first(tmp_path):
    """Issue 9 item 5: 200 datagrams of telemetry from one socket wait in the service's
    socket ahead of a notice from another. The service hands on the notice first (the
    ground station's share of the round, secured messages ahead), not after the burst: the
    tlog, written in handling order, shows it."""
    from mavroute.link.tlog import read_tlog

    tlog = tmp_path / "order.tlog"

    async def body():
        async with Harness(flows=((1, 5),), record_sent=False, tlog=tlog) as h:
            await h.fly()
            await h.until_chain(1, 5, optimum(1, 5))
            host, port = h.service.local_address[:2]
            flooder = await open_udp(f"udpout:{host}:{port}", lambda d, a: None)
            stranger = Codec(100, 1)
            gcs = await h.ground()
            try:
                burst = [stranger.encode(QueueReport(100, 1, k, 512)) for k in range(200)]
                for datagram in burst:  # no await: all wait in the socket, then the notice
                    assert flooder.send(datagram)
                gcs.send(AttackNotice(GCS, 190, 0, 1, 3, 1))
                await until(lambda: gcs.acks(), what="the ACK")
                assert gcs.acks()[0].result == ACCEPTED
                await until(lambda: h.service.counters["datagrams_in"] >= 200, what="the burst")
            finally:
                flooder.close()
        return [record.packet for record in read_tlog(tlog)]

    packets = run(body())
    received = [p for p in packets if p[5 if p[0] == 0xFD else 3] in (100, GCS)]  # sysid byte
    order = ["notice" if p[5] == GCS else "burst" for p in received if p[0] == 0xFD]
    assert order.count("burst") == 200 and order.count("notice") == 1
    assert order.index("notice") == 0, order[:70]
