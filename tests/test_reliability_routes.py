"""Routes that follow the world against a real ``mavroute serve`` (issue 9, items 15-19).

Fake UAVs on loopback (tests/fakes.py's hand-placed swarm: 1 -> 5 goes 1-3-4-5) and the
`mavroute notice` client; the service is a subprocess.
"""

from __future__ import annotations

import asyncio
import signal
import subprocess
import time

from fakes import GCS, LAYOUT, FakeUAV, chains, free_udp_port, keep_reporting, until
from fakes import SERVE_WAIT_S as WAIT_S

from mavroute.demo import MAVROUTE
from mavroute.link.events import (
    ACCEPTED,
    FLAG_UNREACHABLE,
    AttackNotice,
    FlowRequest,
    Heartbeat,
    RouteNextHop,
)

ORIGIN = "47,8,100"  # tests/fakes.py's FRAME
PROBATION = ("--probation", "0.2")
"""For swarms that report every 0.1 s: two fixes (serve's own 2 s is test_trust_reports.py's)."""


def test_a_spoofed_heartbeat_does_not_bring_back_a_uav_that_left_the_graph(start_serve):
    port = free_udp_port()

    async def body():
        uavs = {s: await FakeUAV(s).connect(("127.0.0.1", port)) for s in LAYOUT}
        spoofer = await FakeUAV(3).connect(("127.0.0.1", port))
        stop, silent = asyncio.Event(), set()
        reporter = asyncio.create_task(keep_reporting(uavs, silent, stop))
        serve = start_serve("--listen", f"udpin:127.0.0.1:{port}", "--origin", ORIGIN, "--flow", "1:5",
                      "--node-timeout", "1.0", "--debounce", "0.05", "--refresh", "0.3",
                      *PROBATION)
        try:
            await until(lambda: chains(uavs, [(1, 5)])[(1, 5)] == [1, 3, 4, 5], WAIT_S, "1-3-4-5")
            silent.add(3)  # relay 3 crashes
            await until(lambda: serve.find("uav 3 silent"), WAIT_S, "3 timed out")
            await until(lambda: 3 not in (chains(uavs, [(1, 5)])[(1, 5)] or [3]), WAIT_S,
                        "a route around 3")
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:  # only HEARTBEATs as sysid 3, from another socket
                spoofer.send(Heartbeat(3, 1, 2, 3, 0, 0, 4, 3))
                await asyncio.sleep(0.05)
            assert 3 not in chains(uavs, [(1, 5)])[(1, 5)]
            assert not [e for e in spoofer.heard if isinstance(e, RouteNextHop)]
            assert serve.find("sysid 3 heard from .* without a position fix"), serve.text()
            silent.discard(3)  # the real UAV 3 comes back with its fixes
            await until(lambda: chains(uavs, [(1, 5)])[(1, 5)] == [1, 3, 4, 5], WAIT_S,
                        "1-3-4-5 again")
        finally:
            stop.set()
            await reporter
            code = serve.stop(signal.SIGTERM)
            for u in [*uavs.values(), spoofer]:
                u.close()
        assert code == 0, serve.text()
        assert "Traceback" not in serve.text(), serve.text()

    asyncio.run(asyncio.wait_for(body(), 6 * WAIT_S))


def test_a_second_swarm_on_new_ports_is_told_why_it_is_dropped_and_notices_do_not_conflict(start_serve):
    port = free_udp_port()

    async def body():
        uavs = {s: await FakeUAV(s).connect(("127.0.0.1", port)) for s in LAYOUT}
        serve = start_serve("--listen", f"udpin:127.0.0.1:{port}", "--origin", ORIGIN, "--flow", "1:5",
                      "--node-timeout", "3.0", "--probation", "0")  # one report per UAV
        try:
            await until(lambda: serve.find("listening on"), WAIT_S, "the service")
            for uav in uavs.values():
                uav.report()
            await until(lambda: chains(uavs, [(1, 5)])[(1, 5)] is not None, WAIT_S, "a route")
            second = {s: await FakeUAV(s).connect(("127.0.0.1", port)) for s in (1, 2)}
            for _ in range(20):  # a second swarm, every sysid from a new port
                for uav in second.values():
                    uav.report()
                await asyncio.sleep(0.01)
            await until(lambda: serve.find(r"sysid 2 heard from .* dropped \(address_conflict"),
                        WAIT_S, "the conflict's log line")
            for uav in second.values():
                uav.close()
            # `mavroute notice` twice: each run from a new source port, as sysid 250
            for target in ("3", "6"):
                out = await asyncio.to_thread(
                    subprocess.run, [*MAVROUTE, "notice", "--to", f"udpout:127.0.0.1:{port}",
                                     "--attack", target, "--timeout", "30"],
                    capture_output=True, text=True, timeout=60)
                assert out.returncode == 0, out.stderr + serve.text()
        finally:
            code = serve.stop(signal.SIGTERM)
            for u in uavs.values():
                u.close()
        assert code == 0, serve.text()
        lines = [line for line in serve.lines if "address_conflict" in line and "heard from" in line]
        assert len(lines) == 2, lines  # once per sysid, not once per packet
        for line in lines:
            assert "the old address expires in" in line and "--node-timeout 3 s" in line
        assert not serve.find(f"sysid {GCS} heard from"), serve.text()

    asyncio.run(asyncio.wait_for(body(), 6 * WAIT_S))


def route_tables(uavs):
    """What UAVs that keep the newest route_version hold (sim/routes.py's RouteTable), from
    every ROUTE_NEXT_HOP each fake UAV heard, in order."""
    from sim.routes import RouteTable

    tables = {}
    for sysid, uav in uavs.items():
        tables[sysid] = table = RouteTable(sysid)
        for k, event in enumerate(uav.heard):
            if isinstance(event, RouteNextHop) and event.target_system == sysid:
                table.accept(event, float(k))
    return tables


def test_a_service_restarted_without_state_pushes_versions_above_its_previous_run(start_serve):
    from sim.routes import follow_tables

    port = free_udp_port()
    command = ("--listen", f"udpin:127.0.0.1:{port}", "--origin", ORIGIN, "--flow", "1:5",
               "--debounce", "0.05", "--algorithm", "dijkstra", *PROBATION)

    def path():
        chain = follow_tables(route_tables(uavs), 1, 5)
        return chain.path if chain.complete else None

    async def body():
        stop = asyncio.Event()
        reporter = asyncio.create_task(keep_reporting(uavs, set(), stop))
        gcs = await FakeUAV(GCS, compid=190).connect(("127.0.0.1", port))
        first = start_serve(*command)
        try:
            await until(lambda: path() == [1, 3, 4, 5], WAIT_S, "1-3-4-5")
            gcs.send(AttackNotice(GCS, 190, 0, 1, 3, 1))  # a recompute round 3 ...
            await until(lambda: path() == [1, 2, 4, 5], WAIT_S, "round 3")
            gcs.send(AttackNotice(GCS, 190, 0, 2, 3, 0))  # ... and back: a few versions
            await until(lambda: path() == [1, 3, 4, 5], WAIT_S, "through 3 again")
        finally:
            assert first.stop(signal.SIGKILL) == -signal.SIGKILL
        last_first = max(u.route_version for uav in uavs.values() for u in uav.updates())
        seen_first = {sysid: len(uav.updates()) for sysid, uav in uavs.items()}
        second = start_serve(*command)  # no --state-dir: it knows nothing of the first run
        try:
            await until(lambda: second.find("listening on"), WAIT_S, "the second service")
            await until(lambda: second.find(r"route v\d+ links changed.* 1-3-4-5"), WAIT_S,
                        "the second run's routes")
            gcs.send(AttackNotice(GCS, 190, 1_000, 3, 3, 1))  # 3 destroyed, told the new run
            await until(lambda: len(gcs.acks()) == 3, WAIT_S, "the ACK")
            await until(lambda: path() == [1, 2, 4, 5], WAIT_S, "the new run's route round 3")
        finally:
            stop.set()
            await reporter
            code = second.stop(signal.SIGTERM)
            for u in [*uavs.values(), gcs]:
                u.close()
        assert code == 0, second.text()
        assert gcs.acks()[-1].result == ACCEPTED
        assert all(t.dropped_old == 0 for t in route_tables(uavs).values())
        assert all(u.route_version > last_first for sysid, uav in uavs.items()
                   for u in uav.updates()[seen_first[sysid]:])

    async def main():
        nonlocal uavs
        uavs = {s: await FakeUAV(s).connect(("127.0.0.1", port)) for s in LAYOUT}
        await body()

    uavs = {}
    asyncio.run(asyncio.wait_for(main(), 8 * WAIT_S))


def test_entries_on_no_route_are_withdrawn_after_a_restore_and_a_removed_flow(start_serve):
    port = free_udp_port()

    async def body():
        uavs = {s: await FakeUAV(s).connect(("127.0.0.1", port)) for s in LAYOUT}
        gcs = await FakeUAV(GCS, compid=190).connect(("127.0.0.1", port))
        stop = asyncio.Event()
        reporter = asyncio.create_task(keep_reporting(uavs, set(), stop))
        serve = start_serve("--listen", f"udpin:127.0.0.1:{port}", "--origin", ORIGIN, "--flow", "1:5",
                      "--debounce", "0.05", "--refresh", "0.5", "--algorithm", "dijkstra",
                      *PROBATION)

        def hop(sysid, destination):  # what a UAV keeping the newest version forwards to
            return route_tables(uavs)[sysid].next_hop(destination)

        try:
            await until(lambda: chains(uavs, [(1, 5)])[(1, 5)] == [1, 3, 4, 5], WAIT_S, "1-3-4-5")
            gcs.send(AttackNotice(GCS, 190, 1_000, 1, 3, 1))
            await until(lambda: chains(uavs, [(1, 5)])[(1, 5)] == [1, 2, 4, 5], WAIT_S, "round 3")
            gcs.send(AttackNotice(GCS, 190, 2_000, 2, 3, 0))  # 3 restored: back through 3
            await until(lambda: chains(uavs, [(1, 5)])[(1, 5)] == [1, 3, 4, 5], WAIT_S, "back")
            # 2 relayed 1 -> 5 while 3 was down; it is on no route now and must not keep it.
            await until(lambda: hop(2, 5) is None, WAIT_S, "2's entry for 5 withdrawn")
            gcs.send(FlowRequest(GCS, 190, 7, 4, 1))
            await until(lambda: chains(uavs, [(7, 4)])[(7, 4)] == [7, 2, 4], WAIT_S, "7-2-4")
            gcs.send(FlowRequest(GCS, 190, 7, 4, 0))  # the flow is removed
            await until(lambda: hop(7, 4) is None and hop(2, 4) is None, WAIT_S,
                        "7's and 2's entries for 4 withdrawn")
            assert chains(uavs, [(1, 5)])[(1, 5)] == [1, 3, 4, 5]  # the other flow untouched
            withdrawal = [u for u in uavs[7].updates() if u.destination == 4][-1]
            assert (withdrawal.next_hop, withdrawal.flags) == (0, FLAG_UNREACHABLE)
        finally:
            stop.set()
            await reporter
            code = serve.stop(signal.SIGTERM)
            for u in [*uavs.values(), gcs]:
                u.close()
        assert code == 0, serve.text()
        assert "Traceback" not in serve.text(), serve.text()

    asyncio.run(asyncio.wait_for(body(), 6 * WAIT_S))


def test_a_congested_relay_is_routed_around_without_any_link_change(start_serve):
    port = free_udp_port()

    async def body():
        uavs = {s: await FakeUAV(s).connect(("127.0.0.1", port)) for s in LAYOUT}
        queues = {}

        async def reporting():
            while not stop.is_set():
                for sysid, uav in uavs.items():
                    uav.report(queue=queues.get(sysid))
                await asyncio.sleep(0.1)

        stop = asyncio.Event()
        reporter = asyncio.create_task(reporting())
        serve = start_serve("--listen", f"udpin:127.0.0.1:{port}", "--origin", ORIGIN, "--flow", "1:5",
                      "--algorithm", "dijkstra", *PROBATION)
        try:
            await until(lambda: chains(uavs, [(1, 5)])[(1, 5)] == [1, 3, 4, 5], WAIT_S, "1-3-4-5")
            queues[3] = 100  # relay 3 reports QUEUE_STATUS of 100 packets; no link changes
            await until(lambda: chains(uavs, [(1, 5)])[(1, 5)] == [1, 2, 4, 5], WAIT_S,
                        "the route around the congested relay")
            # The log line follows the send (the gap is measured after the updates are out).
            await until(lambda: serve.find(r"route v\d+ cost drift: 1->5"), WAIT_S,
                        "the drift recompute's log line")
            checks_before = len(serve.lines)
            await asyncio.sleep(2.5)  # drift checks that find no drift log nothing
            assert not [line for line in serve.lines[checks_before:] if "route v" in line]
        finally:
            stop.set()
            await reporter
            code = serve.stop(signal.SIGTERM)
            for u in uavs.values():
                u.close()
        assert code == 0, serve.text()
        assert "Traceback" not in serve.text(), serve.text()

    asyncio.run(asyncio.wait_for(body(), 6 * WAIT_S))
