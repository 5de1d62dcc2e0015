"""The routing service and the simulated swarm together, over real 127.0.0.1 sockets.

Each test runs an in-process :class:`mavroute.service.RoutingService` on a free port and a
:class:`sim.swarm.SimulatedSwarm` (one UDP socket per UAV) in the same event loop. Every wait
is a condition with a deadline; the deadlines are generous because a loaded 2-core machine
may be slow, never because something takes that long. Routing-correctness tests fly a static
swarm.
"""

from __future__ import annotations

import asyncio
import math
from contextlib import asynccontextmanager

import pytest

from mavroute.client import MAX_RETRY_DELAY_S, RESULT_NAMES
from mavroute.geo import LocalFrame
from mavroute.link.events import ACCEPTED, DUPLICATE, MSG_ROUTE_ATTACK_ACK, REJECTED
from mavroute.link.transport import open_udp
from mavroute.scenario import generate
from mavroute.service import RoutingService, ServiceConfig
from mavroute.topology import NetworkParams
from sim.flows import pick_flows
from sim.routes import follow_tables
from sim.swarm import DEFAULT_ORIGIN, SimulatedSwarm, SwarmConfig
from sim.traffic import Outcome

pytestmark = pytest.mark.loopback

DEADLINE_S = 20.0
NODES, SEED = 20, 0


def picked_flows(n_flows=3, k=3, nodes=NODES, seed=SEED):
    return pick_flows(generate(nodes, seed).topology(), n_flows, k, seed)


@asynccontextmanager
async def service_and_swarm(flows, service_flows=None, announce=False, swarm_service=None,
                            swarm_kw=None, **service_kw):
    """A started service (given ``service_flows``, default ``flows``) and a swarm on it.

    ``swarm_service`` rewrites the address the swarm sends to (for a proxy in between).
    """
    config = ServiceConfig(listen="udpin:127.0.0.1:0", origin=LocalFrame(*DEFAULT_ORIGIN),
                           flows=tuple(flows if service_flows is None else service_flows),
                           status_s=0, **service_kw)
    service = RoutingService(config)
    await service.start()
    try:
        host, port = service.local_address[:2]
        target = f"udpout:{host}:{port}" if swarm_service is None else await swarm_service(port)
        # the swarm's ground truth prices a hop with the service's cost model
        swarm_kw = {"params": NetworkParams(cost_model=config.cost_model), **(swarm_kw or {})}
        swarm_config = SwarmConfig(nodes=NODES, seed=SEED, service=target, **swarm_kw)
        async with SimulatedSwarm(swarm_config, flows, announce=announce) as swarm:
            yield service, swarm
    finally:
        await service.stop()


def run(coro):
    asyncio.run(asyncio.wait_for(coro, 3 * DEADLINE_S))


def assert_no_pushed_chain_loops(swarm, destinations):
    """Following the pushed next hops from any live UAV never circles."""
    for d in destinations:
        for uav in swarm.uavs.values():
            if not uav.silent and uav.table.entry(d) is not None:
                assert not follow_tables(swarm.tables, uav.sysid, d).loop, (uav.sysid, d)


def test_pushed_routes_are_dijkstra_on_the_simulators_ground_truth():
    flows = picked_flows()

    async def scenario():
        async with service_and_swarm(flows, algorithm="dijkstra") as (service, swarm):
            await swarm.wait_routes(DEADLINE_S)
            for flow in flows:
                chain = swarm.chain(flow)
                assert chain.path == swarm.optimal_path(flow)
                # est_delay_us at the source is eq. (6) of the service's own view.
                entry = swarm.tables[flow[0]].entry(flow[1])
                assert entry.est_delay_us == pytest.approx(
                    swarm.optimal_delay_s(flow) * 1e6, abs=1.0)
                assert entry.hops_to_go == len(chain.path) - 1
            # The service learned each UAV's own socket from its traffic and sent each UAV
            # only its own routes.
            for sysid, address in swarm.addresses.items():
                assert tuple(service.router.nodes.address(sysid)[:2]) == address
            assert all(u.misaddressed == 0 for u in swarm.uavs.values())

    run(scenario())


def test_learned_routes_are_valid_and_near_the_optimum():
    flows = picked_flows()

    async def scenario():
        async with service_and_swarm(flows) as (service, swarm):   # Sarsa(lambda)
            await swarm.wait_routes(DEADLINE_S)
            for flow in flows:
                chain = swarm.chain(flow)
                assert chain.complete and not chain.loop
                delay_s = swarm.truth().delay_s
                path_s = sum(delay_s[swarm.truth().index(a), swarm.truth().index(b)]
                             for a, b in zip(chain.path, chain.path[1:]))
                assert path_s <= 1.10 * swarm.optimal_delay_s(flow)

    run(scenario())


def test_attack_notice_recovers_every_hit_flow_around_the_attacked_uavs():
    flows = picked_flows()

    async def scenario():
        async with service_and_swarm(flows, algorithm="dijkstra") as (service, swarm):
            await swarm.wait_routes(DEADLINE_S)
            record = swarm.attack(3)
            assert record.clock.hit_flows, "the picked flows must cross a target"
            await swarm.wait_recovered(DEADLINE_S)
            attacked = set(record.targets)
            assert attacked == service.router.nodes.attacked
            for flow in record.clock.hit_flows:
                rec = record.clock.flows[flow]
                chain = swarm.chain(flow)
                assert chain.complete and not chain.loop
                assert not attacked & set(chain.path)
                assert rec.recovered_path == chain.path
                assert chain.path == swarm.optimal_path(flow)   # optimal after the attack
                assert 0 < rec.latency_s(record.notice_sent_s) < DEADLINE_S
                # The source's new entry is marked as a recovery.
                assert swarm.tables[flow[0]].entry(flow[1]).recovered
            assert_no_pushed_chain_loops(swarm, {d for _, d in flows})

    run(scenario())


def test_service_acks_each_notice_and_the_attacker_stops_retrying():
    flows = picked_flows()

    async def scenario():
        async with service_and_swarm(flows) as (service, swarm):
            await swarm.wait_routes(DEADLINE_S)
            record = swarm.attack(3)
            await swarm.wait_acked(DEADLINE_S)
            notices = swarm.attacker.notices
            assert sorted(n.notice.attacked_system for n in notices) == sorted(record.targets)
            assert all(n.result == RESULT_NAMES[ACCEPTED] for n in notices)
            sends = [n.sends for n in notices]
            # Three of the longest retry waits later (the ticks poll for retries), nothing
            # was re-sent.
            later_s = swarm.last_tick_s + 3 * MAX_RETRY_DELAY_S
            await swarm.until(lambda: swarm.last_tick_s >= later_s, DEADLINE_S,
                              "three retry intervals")
            assert [n.sends for n in notices] == sends
            assert service.router.counters["notices_accepted"] == len(notices)

    run(scenario())


class AckDropper(asyncio.DatagramProtocol):
    """A UDP relay between the swarm and the service that loses the first ROUTE_ATTACK_ACK.

    Every client address gets its own upstream socket, so the service still learns one
    address per sysid.
    """

    def __init__(self, service_port: int):
        self.service = f"udpout:127.0.0.1:{service_port}"
        self.upstream = {}
        self.dropped_acks = 0
        self.transport = None

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data, addr):
        asyncio.ensure_future(self._forward_up(data, addr))

    async def _forward_up(self, data, addr):
        if addr not in self.upstream:
            self.upstream[addr] = await open_udp(self.service,
                                                 lambda d, _a, a=addr: self._down(d, a))
        self.upstream[addr].send(data)

    def _down(self, data, addr):
        msgid = int.from_bytes(data[7:10], "little") if data[:1] == b"\xfd" else None
        if msgid == MSG_ROUTE_ATTACK_ACK and self.dropped_acks == 0:
            self.dropped_acks += 1
            return
        self.transport.sendto(data, addr)

    def close(self):
        for up in self.upstream.values():
            up.close()
        self.transport.close()


def test_a_lost_ack_makes_the_attacker_retry_until_acknowledged():
    flows = picked_flows()
    relay = {}

    async def through_relay(service_port):
        loop = asyncio.get_running_loop()
        transport, proto = await loop.create_datagram_endpoint(
            lambda: AckDropper(service_port), local_addr=("127.0.0.1", 0))
        relay["proto"] = proto
        return "udpout:127.0.0.1:%d" % transport.get_extra_info("sockname")[1]

    async def scenario():
        try:
            async with service_and_swarm(flows, swarm_service=through_relay) as (service, swarm):
                await swarm.wait_routes(DEADLINE_S)
                record = swarm.attack(targets=swarm.choose_targets(1))
                await swarm.wait_acked(DEADLINE_S)
                [notice] = swarm.attacker.notices
                assert relay["proto"].dropped_acks == 1
                assert notice.sends == 2                  # the first ACK was lost
                assert notice.result == RESULT_NAMES[DUPLICATE]  # the service had applied it
                assert service.router.nodes.attacked == set(record.targets)
        finally:
            relay["proto"].close()

    run(scenario())


def test_a_silent_uav_times_out_and_routes_go_around_it():
    flows = picked_flows(n_flows=1)

    async def scenario():
        async with service_and_swarm(flows, algorithm="dijkstra",
                                     node_timeout_s=1.0) as (service, swarm):
            flow = flows[0]
            await swarm.wait_routes(DEADLINE_S)
            relay = swarm.chain(flow).path[1]
            swarm.silence(relay)                  # a fault: no attack notice
            await swarm.until(lambda: swarm.routed(flow) and relay not in swarm.chain(flow).path,
                              DEADLINE_S, f"a route around silent UAV {relay}")
            now = service.clock()
            assert relay not in service.router.nodes.live_sysids(now)
            assert relay not in service.router.nodes.attacked    # a fault, not an attack
            assert service.router.counters["timeouts"] >= 1
            assert swarm.chain(flow).path == swarm.optimal_path(flow)

    run(scenario())


def test_route_flow_add_routes_a_flow_and_remove_stops_its_refreshes():
    flows = picked_flows(n_flows=2)
    kept, removed = flows

    async def scenario():
        async with service_and_swarm(flows, service_flows=(), announce=True,
                                     refresh_s=0.3) as (service, swarm):
            await swarm.wait_routes(DEADLINE_S)
            assert set(service.router.flows) == set(flows)
            swarm.remove_flow(removed)
            assert await service.wait_for(lambda: removed not in service.router.flows,
                                          DEADLINE_S)
            assert kept in service.router.flows
            source = swarm.tables[removed[0]]
            kept_source = swarm.tables[kept[0]]

            async def kept_refreshes(n):
                start = kept_source.arrivals[kept[1]]
                await swarm.until(lambda: kept_source.arrivals[kept[1]] >= start + n,
                                  DEADLINE_S, f"{n} refreshes of flow {kept}")

            # The removed flow's entries are withdrawn (next_hop 0, UNREACHABLE), and the
            # withdrawal is re-sent by a few refreshes only (issue 9 item 19).
            from mavroute.control.tables import WITHDRAW_REFRESHES

            await kept_refreshes(WITHDRAW_REFRESHES + 1)  # every withdrawal has been sent
            assert source.next_hop(removed[1]) is None
            heard = source.arrivals[removed[1]]
            await kept_refreshes(2)
            assert source.arrivals[removed[1]] == heard

    run(scenario())


def test_delivery_ratio_is_measured_and_a_dead_relay_loses_packets():
    flows = picked_flows(n_flows=1)
    flow = flows[0]

    async def scenario():
        # one path: with --paths 2 the source may split to a second relay that stays alive
        async with service_and_swarm(flows, paths=1) as (service, swarm):
            await swarm.wait_routes(DEADLINE_S)
            swarm.phase = "before"
            before = swarm.meter.phase(flow, "before")
            await swarm.until(lambda: before.sent >= 10, DEADLINE_S, "10 packets")
            assert before.delivery_ratio == 1.0
            assert before.delays_s == pytest.approx(before.optimal_delays_s, rel=0.10)
            # The relay dies without a notice; until the service times it out (5 s),
            # the packets routed through it are lost at the hop to it.
            swarm.phase = "dead relay"
            swarm.silence(swarm.chain(flow).path[1])
            dead = swarm.meter.phase(flow, "dead relay")
            await swarm.until(lambda: dead.sent >= 5, DEADLINE_S, "5 packets")
            assert dead.outcomes[Outcome.LINK_DOWN] == dead.sent
            assert dead.delivery_ratio == 0.0
            assert math.isclose(swarm.meter.total("before").delivery_ratio, 1.0)

    run(scenario())


def test_a_moving_swarm_keeps_its_flows_routed_and_loop_free():
    flows = picked_flows(n_flows=2)

    async def scenario():
        async with service_and_swarm(flows, swarm_kw={"speed_mps": 20.0}) as (service, swarm):
            await swarm.wait_routes(DEADLINE_S)
            start = swarm.mobility.positions_m.copy()
            await swarm.until(lambda: abs(swarm.mobility.positions_m - start).max() > 10,
                              DEADLINE_S, "the swarm to fly 10 m")
            await swarm.wait_routes(DEADLINE_S)
            assert_no_pushed_chain_loops(swarm, {d for _, d in flows})

    run(scenario())


def test_with_signing_the_signed_swarm_is_obeyed_and_an_unsigned_attacker_rejected():
    flows = picked_flows(n_flows=1)
    key = bytes(range(32))

    async def scenario(swarm_key):
        async with service_and_swarm(flows, signing_key=key,
                                     swarm_kw={"signing_key": swarm_key}) as (service, swarm):
            await swarm.wait_routes(DEADLINE_S)
            swarm.attack(targets=swarm.choose_targets(1))
            await swarm.wait_acked(DEADLINE_S)
            [notice] = swarm.attacker.notices
            return notice.result, set(service.router.nodes.attacked)

    result, attacked = asyncio.run(scenario(key))
    assert result == RESULT_NAMES[ACCEPTED] and len(attacked) == 1
    result, attacked = asyncio.run(scenario(None))
    assert result == RESULT_NAMES[REJECTED] and attacked == set()


def test_a_route_wait_with_settle_stops_once_the_service_answered_every_flow():
    # Before: `mavroute sim` waited its whole --timeout for a flow the service had already
    # declared unreachable (or whose source it holds as attacked). With settle_s the wait
    # ends once every flow is routed or settled without a route and nothing changed.
    from sim.swarm import RoutesSettled

    flows = picked_flows(n_flows=2)
    ends = {x for f in flows for x in f}
    spare = [n for n in range(1, NODES + 1) if n not in ends]
    cut_source = (spare[0], flows[0][1])           # its source is attacked: no entry at all
    cut_dest = (flows[1][0], spare[1])             # its destination is: UNREACHABLE at 1

    async def scenario():
        async with service_and_swarm([*flows, cut_source, cut_dest]) as (service, swarm):
            swarm.attack(targets=[spare[0], spare[1]])
            await swarm.wait_acked(DEADLINE_S)
            await swarm.wait_routes(DEADLINE_S, flows, settle_s=0.5)   # routed: returns
            loop = asyncio.get_running_loop()
            started = loop.time()
            with pytest.raises(RoutesSettled) as info:
                await swarm.wait_routes(DEADLINE_S, settle_s=0.5)
            return info.value, loop.time() - started, swarm

    exc, waited_s, swarm = asyncio.run(asyncio.wait_for(scenario(), 3 * DEADLINE_S))
    assert sorted(exc.missing) == sorted([cut_source, cut_dest]) and exc.heard > 0
    assert waited_s < DEADLINE_S / 4
    assert swarm.tables[cut_source[0]].entry(cut_source[1]) is None
    assert not swarm.tables[cut_dest[0]].entry(cut_dest[1]).usable
    assert "no route for 2 of 4 flows" in str(exc) and "for 0.5 s" in str(exc)


def test_a_route_wait_names_the_flows_left_without_a_route_and_that_the_service_answered():
    from sim.cli import timeout_hint
    from sim.swarm import RoutesTimeout

    flows = picked_flows(n_flows=2)
    lost = (next(n for n in range(1, NODES + 1) if n not in {x for f in flows for x in f}),
            flows[0][1])

    async def scenario():
        async with service_and_swarm([*flows, lost]) as (service, swarm):
            swarm.attack(targets=[lost[0]])        # the service holds the source as attacked
            await swarm.wait_acked(DEADLINE_S)
            await swarm.wait_routes(DEADLINE_S, flows)
            with pytest.raises(RoutesTimeout) as info:
                await swarm.wait_routes(1.0)
            return info.value

    exc = asyncio.run(asyncio.wait_for(scenario(), 3 * DEADLINE_S))
    assert exc.missing == [lost] and exc.heard > 0
    assert f"1 of 3 flows without one ({lost[0]}->{lost[1]})" in str(exc)
    assert "answered with" in timeout_hint(exc, "udpout:127.0.0.1:14550")
    silent = RoutesTimeout("timed out", [lost], heard=0)
    hint = timeout_hint(silent, "udpout:127.0.0.1:14550")
    assert hint.startswith("is mavroute serve listening on 127.0.0.1:14550?") \
        and "address_conflict" in hint
    up = RoutesTimeout("timed out", [lost], heard=0, heartbeats=3)
    assert "is up (3 HEARTBEATs came in)" in timeout_hint(up, "udpout:127.0.0.1:14550")


def test_a_route_wait_on_a_service_that_refused_the_unsigned_flows_heard_its_heartbeat():
    # Before: with no ROUTE_NEXT_HOP the sim asked whether the service was listening, though
    # its HEARTBEATs were coming in and it had refused the unsigned ROUTE_FLOW announcements.
    from sim.cli import timeout_hint
    from sim.swarm import RoutesTimeout

    flows = picked_flows(n_flows=1)

    async def scenario():
        async with service_and_swarm(flows, service_flows=(), announce=True,
                                     signing_key=bytes(range(32))) as (service, swarm):
            with pytest.raises(RoutesTimeout) as info:
                await swarm.wait_routes(2.5)
            return info.value, service.router.counters["flows_refused"]

    exc, refused = asyncio.run(asyncio.wait_for(scenario(), DEADLINE_S))
    assert exc.heard == 0 and exc.heartbeats > 0 and refused > 0
    assert "--signing-key" in timeout_hint(exc, "udpout:127.0.0.1:14550")
