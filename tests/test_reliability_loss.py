"""Routes converge within 3 s of an attack through a relay that loses 20 % of the datagrams,
duplicates and reorders them, in both directions.

The relay sits between the simulated swarm (tests run it on 127.0.0.1, 20 UAVs and the
attacker, each with its own socket) and the service. It gives each client its own upstream
socket, so the service still learns one address per sysid. Its randomness is seeded and the
datagrams it holds back are bounded. The service runs its defaults (repeats of new routes,
1 s refresh); the attacker retries its notices every 0.2 s until acknowledged.
"""

from __future__ import annotations

import asyncio
import math
import random
from collections import Counter

import pytest

from mavroute.client import SUCCESS_RESULTS
from mavroute.geo import LocalFrame
from mavroute.link.transport import open_udp
from mavroute.scenario import generate
from mavroute.service import RoutingService, ServiceConfig
from sim.flows import pick_flows
from sim.swarm import DEFAULT_ORIGIN, SimulatedSwarm, SwarmConfig

pytestmark = pytest.mark.loopback

LOSS, DUPLICATE, MAX_DELAY_S = 0.20, 0.10, 0.03
"""Each datagram is lost with LOSS, else sent twice with DUPLICATE, and every copy is held
back a uniform 0..MAX_DELAY_S, which reorders datagrams sent closer together than that."""
CONVERGE_S = 3.0
DEADLINE_S = 20.0
NODES, SEED = 20, 0


class LossyRelay(asyncio.DatagramProtocol):
    """A UDP relay that loses, duplicates and reorders datagrams both ways (seeded)."""

    MAX_HELD = 10_000  # datagrams waiting in call_later at once; more are dropped (counted)

    def __init__(self, service_port: int, seed: int):
        self.service = f"udpout:127.0.0.1:{service_port}"
        self.rng = random.Random(seed)
        self.upstream = {}
        self.counts = Counter()
        self.held = 0
        self.transport = None

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data, addr):
        upstream = self.upstream.get(addr)
        if upstream is None:  # first datagram of a client: open its upstream, then forward
            self.upstream[addr] = asyncio.ensure_future(self._open(addr))
            self.upstream[addr].add_done_callback(
                lambda f, d=data: self._impair("up", d, f.result().send))
            return
        if isinstance(upstream, asyncio.Future):
            upstream.add_done_callback(lambda f, d=data: self._impair("up", d, f.result().send))
            return
        self._impair("up", data, upstream.send)

    async def _open(self, addr):
        endpoint = await open_udp(self.service, lambda d, _a, a=addr: self._impair(
            "down", d, lambda data, a=a: self.transport.sendto(data, a)))
        self.upstream[addr] = endpoint
        return endpoint

    def _impair(self, way: str, data: bytes, deliver) -> None:
        self.counts[f"{way}_in"] += 1
        if self.rng.random() < LOSS:
            self.counts[f"{way}_lost"] += 1
            return
        copies = 2 if self.rng.random() < DUPLICATE else 1
        self.counts[f"{way}_duplicated"] += copies - 1
        loop = asyncio.get_running_loop()
        for _ in range(copies):
            if self.held >= self.MAX_HELD:
                self.counts[f"{way}_overflow"] += 1
                continue
            self.held += 1
            loop.call_later(self.rng.uniform(0, MAX_DELAY_S), self._release, way, data, deliver)

    def _release(self, way, data, deliver):
        self.held -= 1
        if self.transport is not None:
            self.counts[f"{way}_out"] += 1
            deliver(data)

    def close(self):
        for up in self.upstream.values():
            if not isinstance(up, asyncio.Future):
                up.close()
        if self.transport is not None:
            self.transport.close()
            self.transport = None


def swarm_flows():
    return pick_flows(generate(NODES, SEED).topology(), 3, 3, SEED)


async def converge_after_attack(flows, **service_kw):
    """Attack the top-3 NIRM UAVs through the lossy relay; return figures of the recovery."""
    config = ServiceConfig(listen="udpin:127.0.0.1:0", origin=LocalFrame(*DEFAULT_ORIGIN),
                           flows=tuple(flows), status_s=0, algorithm="dijkstra", **service_kw)
    service = RoutingService(config)
    await service.start()
    loop = asyncio.get_running_loop()
    transport, relay = await loop.create_datagram_endpoint(
        lambda: LossyRelay(service.local_address[1], seed=11), local_addr=("127.0.0.1", 0))
    try:
        target = f"udpout:127.0.0.1:{transport.get_extra_info('sockname')[1]}"
        swarm_config = SwarmConfig(nodes=NODES, seed=SEED, service=target,
                                   signing_key=service_kw.get("signing_key"))
        async with SimulatedSwarm(swarm_config, flows) as swarm:
            await swarm.until(lambda: all(swarm.chain(f).path == swarm.optimal_path(f)
                                          for f in flows), DEADLINE_S, "optimal routes")
            record = swarm.attack(3)
            hit = record.clock.hit_flows
            assert hit, "the picked flows must cross a target"
            await swarm.until(lambda: all(swarm.chain(f).path == swarm.optimal_path(f)
                                          for f in flows), DEADLINE_S, "optimal recovered routes")
            converged_s = loop.time() - record.notice_sent_s
            # It stays there: two more refreshes reach every hit flow's source.
            sources = {f: swarm.tables[f[0]].arrivals[f[1]] for f in hit}
            await swarm.until(lambda: all(swarm.tables[f[0]].arrivals[f[1]] >= n + 2
                                          for f, n in sources.items()), DEADLINE_S,
                              "two more refreshes")
            still = all(swarm.chain(f).path == swarm.optimal_path(f) for f in flows)
            avoided = all(not set(record.targets) & set(swarm.chain(f).path) for f in flows)
            await swarm.wait_acked(DEADLINE_S)
            results = [n.result for n in swarm.attacker.notices]
            sends = [n.sends for n in swarm.attacker.notices]
            return dict(converged_s=converged_s, hit=hit, still=still, avoided=avoided,
                        results=results, sends=sends, counts=relay.counts,
                        attacked=set(service.router.nodes.attacked), targets=set(record.targets),
                        drops=dict(service.drops()), notices=dict(service.router.counters))
    finally:
        relay.close()
        await service.stop()


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_every_flow_converges_to_the_optimal_recovered_path_within_3_s_under_loss(signed):
    flows = swarm_flows()
    kw = {"signing_key": bytes(range(32))} if signed else {}
    out = asyncio.run(asyncio.wait_for(converge_after_attack(flows, **kw), 3 * DEADLINE_S))
    counts = out["counts"]
    print(f"converged {out['converged_s']:.2f} s after the notice; hit flows {out['hit']}; "
          f"notice sends {out['sends']} results {out['results']}; relay {dict(counts)}; "
          f"service drops {out['drops']}")
    assert out["converged_s"] <= CONVERGE_S
    assert out["still"] and out["avoided"]
    assert out["attacked"] == out["targets"]
    assert all(r in SUCCESS_RESULTS for r in out["results"])  # ACCEPTED, or DUPLICATE for a retry
    for way in ("up", "down"):  # the impairment really happened, both ways
        n = counts[f"{way}_in"]
        four_sigma = 4 * math.sqrt(LOSS * (1 - LOSS) / n)  # a binomial count of n datagrams
        assert counts[f"{way}_lost"] / n == pytest.approx(LOSS, abs=four_sigma)
        # duplicates are a binomial count too, of the datagrams kept: 30-odd downstream ones
        # have none 4 % of the time, so their count is checked like the losses
        kept = n - counts[f"{way}_lost"]
        four_sigma = 4 * math.sqrt(DUPLICATE * (1 - DUPLICATE) / kept)
        assert counts[f"{way}_duplicated"] / kept == pytest.approx(DUPLICATE, abs=four_sigma)
        assert counts[f"{way}_overflow"] == 0
    assert counts["up_duplicated"] > 0  # 100-odd datagrams: none duplicated is p < 1e-4
