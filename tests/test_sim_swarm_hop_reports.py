"""The simulated swarm reports the hops it forwards (ROUTE_HOP_REPORT) to a real service.

An in-process service and a :class:`sim.swarm.SimulatedSwarm` over 127.0.0.1, as in
tests/test_e2e_service_sim.py. The swarm's hop delays are its ground truth's T_ij, so the
service's measured means must equal them, and routes learned with them stay the optimum.
"""

from __future__ import annotations

import asyncio

import pytest

from mavroute.geo import LocalFrame
from mavroute.ids import slot
from mavroute.scenario import generate
from mavroute.service import RoutingService, ServiceConfig
from sim.flows import pick_flows
from sim.swarm import DEFAULT_ORIGIN, SimulatedSwarm, SwarmConfig

pytestmark = pytest.mark.loopback

DEADLINE_S = 20.0
NODES, SEED = 20, 0


async def started(flows, swarm_kw=None, **service_kw):
    config = ServiceConfig(listen="udpin:127.0.0.1:0", origin=LocalFrame(*DEFAULT_ORIGIN),
                           flows=tuple(flows), status_s=0, **service_kw)
    service = RoutingService(config)
    await service.start()
    host, port = service.local_address[:2]
    swarm = SimulatedSwarm(SwarmConfig(nodes=NODES, seed=SEED, service=f"udpout:{host}:{port}",
                                       **(swarm_kw or {})), flows)
    await swarm.start()
    return service, swarm


@pytest.mark.parametrize("learning", ["model", "online"])
def test_the_swarms_hop_reports_are_its_true_delays_and_keep_the_optimum(learning):
    flows = pick_flows(generate(NODES, SEED).topology(), 2, 3, SEED)

    async def scenario():
        service, swarm = await started(flows, learning=learning)
        try:
            await swarm.wait_routes(DEADLINE_S)
            swarm.phase = "before"
            loop = asyncio.get_running_loop()
            start = loop.time()
            router = service.router
            await swarm.until(lambda: router.counters["hop_reports"] >= 40, DEADLINE_S,
                              "40 hop reports")
            elapsed = loop.time() - start
            truth = swarm.truth()
            links = router.measured.links
            assert links
            for (i, j), est in links.items():
                true_s = truth.delay_s[truth.index(i + 1), truth.index(j + 1)]
                assert est.delay_s == pytest.approx(true_s, abs=1e-6)  # whole microseconds
                assert est.lost == 0
            # at most hop_report_hz (10) a second per UAV, and the rest skipped
            assert swarm.hop_reports <= 10 * (elapsed + 1) * NODES
            assert swarm.hop_reports_skipped > 0  # 20 packets/s per flow, 10 reports/s
            assert not service.engine.drops().get("hop_not_neighbour")
            for flow in flows:
                assert swarm.chain(flow).path == swarm.optimal_path(flow)
        finally:
            await swarm.close()
            await service.stop()

    asyncio.run(asyncio.wait_for(scenario(), 3 * DEADLINE_S))


def test_a_dead_relay_is_reported_lost_by_the_uav_before_it():
    flows = pick_flows(generate(NODES, SEED).topology(), 1, 3, SEED)
    flow = flows[0]

    async def scenario():
        service, swarm = await started(flows, swarm_kw={"hop_report_hz": 100.0})
        try:
            await swarm.wait_routes(DEADLINE_S)
            swarm.phase = "before"
            path = swarm.chain(flow).path
            swarm.silence(path[1])  # no notice: the UAV before it reports its packets lost
            est = lambda: service.router.measured.estimate(slot(path[0]), slot(path[1]))  # noqa: E731
            await swarm.until(lambda: est() is not None and est().lost >= 3, DEADLINE_S,
                              "3 lost reports")
            assert est().loss > 0.4
        finally:
            await swarm.close()
            await service.stop()

    asyncio.run(asyncio.wait_for(scenario(), 3 * DEADLINE_S))


def test_hop_reports_can_be_turned_off_and_the_rate_must_be_a_number():
    assert SwarmConfig(hop_report_hz=0).hop_report_hz == 0
    with pytest.raises(ValueError, match="hop_report_hz"):
        SwarmConfig(hop_report_hz=-1)
