"""The routing service over real loopback sockets, with minimal fake UAVs built on the Codec.

Every wait is a condition with a deadline; no fixed sleep is an assertion.
"""

import asyncio
import signal
import subprocess
import sys
import threading
import time

import pytest
from fakes import (GCS, KEY, LAYOUT, LISTEN_ANY, WAIT_S, FakeUAV, Harness, keep_reporting, optimum,
                   run, until)

from mavroute.link.codec import Codec
from mavroute.link.events import (
    ACCEPTED,
    DUPLICATE,
    FLAG_RECOVERED,
    REJECTED,
    UNKNOWN_SYSTEM,
    AttackNotice,
    FlowRequest,
    PositionReport,
    RouteNextHop,
    RouteUpdate,
)
from mavroute.link.tlog import read_tlog
from mavroute.link.transport import open_udp
from mavroute.rl import learn_route
from mavroute.service import wait_event

pytestmark = pytest.mark.loopback


def test_service_pushes_the_dijkstra_optimal_route_to_every_uav_on_it():
    async def body():
        async with Harness(flows=((1, 5),)) as h:
            await h.fly()
            expected = optimum(1, 5)
            assert expected == [1, 3, 4, 5]
            await h.until_chain(1, 5, expected)
            route = h.uavs[1].routes[5]
            assert route.sysid == 245 and route.compid == 191 and route.hops_to_go == 3
            assert h.service.router.flows[(1, 5)].path == expected
            assert all(not h.uavs[n].routes for n in (2, 6, 7))  # off the path: nothing

    run(body())


def test_attack_notice_is_acked_and_the_route_recovers_around_it():
    async def body():
        async with Harness(flows=((1, 5), (7, 4))) as h:
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            await h.until_chain(7, 4, [7, 2, 4])
            before = h.service.router.counters["recomputes"]
            gcs = await h.ground()
            gcs.send(AttackNotice(GCS, 190, 0, 11, 3, 1))
            await until(lambda: gcs.acks(), what="the ACK")
            assert [(a.seq, a.attacked_system, a.result) for a in gcs.acks()] == \
                [(11, 3, ACCEPTED)]
            recovered = optimum(1, 5, attacked=[3])
            await h.until_chain(1, 5, recovered)
            assert 3 not in recovered
            assert h.uavs[1].routes[5].flags & FLAG_RECOVERED
            report = h.service.router.reports[-1]
            assert h.service.router.counters["recomputes"] == before + 1
            assert [(f.source, f.destination) for f in report.flows] == [(1, 5)]
            assert h.chain(7, 4) == [7, 2, 4]  # untouched flow
            assert not any(isinstance(o.event, RouteUpdate) and o.event.target_system == 3
                           and o.event.route_version == report.route_version
                           for o in h.service.sent)  # nothing is sent to the destroyed UAV

    run(body())


def test_duplicate_and_unknown_notices_change_nothing():
    async def body():
        async with Harness(flows=((1, 5),)) as h:
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            gcs = await h.ground()
            gcs.send(AttackNotice(GCS, 190, 0, 5, 3, 1))
            await h.until_chain(1, 5, optimum(1, 5, attacked=[3]))
            version = h.service.router.route_version
            gcs.send(AttackNotice(GCS, 190, 0, 5, 3, 1))
            gcs.send(AttackNotice(GCS, 190, 0, 6, 99, 1))
            await until(lambda: len(gcs.acks()) == 3, what="three ACKs")
            assert [a.result for a in gcs.acks()] == [ACCEPTED, DUPLICATE, UNKNOWN_SYSTEM]
            assert h.service.router.nodes.attacked == {3}
            assert h.service.router.route_version == version

    run(body())


def test_with_a_signing_key_unsigned_notices_are_rejected_and_signed_ones_accepted():
    async def body():
        async with Harness(flows=((1, 5),), signing_key=KEY) as h:
            await h.fly()  # unsigned telemetry is accepted
            await h.until_chain(1, 5, [1, 3, 4, 5])
            intruder = await h.ground()  # no key
            intruder.send(AttackNotice(GCS, 190, 0, 1, 3, 1))
            await until(lambda: intruder.acks(), what="the REJECTED ack")
            assert intruder.acks()[0].result == REJECTED
            assert h.service.router.nodes.attacked == set()
            intruder.send(FlowRequest(GCS, 190, 7, 4, 1))
            await until(lambda: h.service.codec.drops["unsigned"] >= 2, what="the drop")
            assert (7, 4) not in h.service.router.flows
            intruder.close()
            h.gcs = signed = await FakeUAV(GCS, KEY, compid=190).connect(
                h.service.local_address)
            signed.send(AttackNotice(GCS, 190, 0, 2, 3, 1))
            await until(lambda: signed.acks(), what="the ACCEPTED ack")
            assert signed.acks()[0].result == ACCEPTED
            await h.until_chain(1, 5, optimum(1, 5, attacked=[3]))

    run(body())


def test_silent_uav_times_out_and_the_route_moves_off_it():
    async def body():
        async with Harness(flows=((1, 5),), node_timeout_s=0.6) as h:
            await h.fly()
            stop, silent = asyncio.Event(), set()
            # everyone keeps talking (however slowly a loaded machine routes), then 3 stops
            task = asyncio.create_task(keep_reporting(h.uavs, silent, stop))
            try:
                await h.until_chain(1, 5, [1, 3, 4, 5])
                silent.add(3)
                await h.until_chain(1, 5, [1, 2, 4, 5], what="the route off silent UAV 3")
            finally:
                stop.set()
                await task
            assert h.service.router.nodes.attacked == set()
            assert h.service.router.counters["timeouts"] == 1
            assert not h.uavs[1].routes[5].flags & FLAG_RECOVERED  # a fault, not an attack

    run(body())


def test_route_flow_add_and_remove():
    async def body():
        async with Harness(flows=()) as h:
            await h.fly()
            gcs = await h.ground()
            gcs.send(FlowRequest(GCS, 190, 7, 4, 1))
            await h.until_chain(7, 4, [7, 2, 4])
            assert list(h.service.router.flows) == [(7, 4)]
            gcs.send(FlowRequest(GCS, 190, 7, 4, 0))
            await until(lambda: not h.service.router.flows, what="the flow removed")
            assert h.service.router.table(4) == {}

    run(body())


def test_route_version_grows_on_every_recompute():
    from mavroute.control.tables import version_floor

    started_s = time.time()

    async def body():
        async with Harness(flows=((1, 5),)) as h:
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            gcs = await h.ground()
            seen = [h.uavs[1].routes[5].route_version]
            for seq, victim in enumerate((3, 2), 1):
                gcs.send(AttackNotice(GCS, 190, 0, seq, victim, 1))
                await until(lambda: h.uavs[1].routes[5].route_version > seen[-1],
                            what="a newer route_version")
                seen.append(h.uavs[1].routes[5].route_version)
            versions = [r.route_version for r in h.service.router.reports]
            # Strictly growing, from a floor on the wall clock (not from 1: issue 9 item 15).
            assert versions == sorted(set(versions)) and versions[0] >= version_floor(started_s)
            assert seen == sorted(set(seen))
            assert h.uavs[1].routes[5].next_hop == 0  # 2 and 3 gone: 5 is cut off

    run(body())


def test_refresh_resends_the_table_so_a_lost_datagram_heals():
    async def body():
        async with Harness(flows=((1, 5),), refresh_s=0.2, repeats=0,
                           node_timeout_s=600) as h:  # UAVs that report once outlive it
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            await h.settle()  # the version pushed is the one the refresh re-sends
            version = h.service.router.route_version
            lost = h.uavs[4].routes.pop(5)  # as if UAV 4's datagram had been lost
            await until(lambda: 5 in h.uavs[4].routes, what="the refresh")
            assert h.uavs[4].routes[5] == lost and lost.route_version == version
            assert h.service.router.counters["refreshes"] >= 1

    run(body())


def test_the_tlog_records_the_whole_packets_of_a_datagram_and_counts_the_rest(tmp_path):
    async def body():
        tlog = tmp_path / "service.tlog"
        async with Harness(tlog=tlog) as h:
            uav = await h.peer(3)
            good = uav.codec.encode(PositionReport(3, 1, 0, 473977420, 85455940, 488000))
            unknown_flags = bytearray(good)
            unknown_flags[2] |= 0x02  # an incompat flag no reader knows: no frame
            uav.endpoint.send(good + bytes(unknown_flags))
            await until(lambda: h.service.counters["tlog_unrecorded"] == 1, what="the count")
        assert [r.packet for r in read_tlog(tlog)] == [good]

    run(body())


def test_stop_closes_the_socket_and_flushes_the_tlog(tmp_path):
    async def body():
        tlog = tmp_path / "service.tlog"
        h = Harness(flows=((1, 5),), tlog=tlog)
        async with h:
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            address = h.service.local_address
        assert h.service.endpoint.closed
        records = list(read_tlog(tlog))
        assert len(records) >= 2 * len(LAYOUT) + 3  # fixes and queues in, three updates out
        decoder = Codec(200, 1)
        events = [e for r in records for e in decoder.receive(r.packet, "log")]
        assert sum(isinstance(e, PositionReport) for e in events) == len(LAYOUT)
        assert any(isinstance(e, RouteNextHop) for e in events)
        # The port is free again.
        again = await open_udp(f"udpin:{address[0]}:{address[1]}", lambda d, a: None)
        again.close()

    run(body())


def test_serve_stops_cleanly_on_sigterm(start_serve, tmp_path):
    tlog = tmp_path / "serve.tlog"
    serve = start_serve(*LISTEN_ANY, "--flow", "1:5", "--tlog", str(tlog), "--status", "0.2")
    serve.wait_listening()
    assert serve.stop(signal.SIGTERM) == 0, serve.text()
    assert serve.find("stopped"), serve.text()
    assert tlog.exists()


def test_serve_rejects_a_bad_listen_string_with_exit_2():
    proc = subprocess.run([sys.executable, "-m", "mavroute.cli", "serve", "--listen",
                           "tcp:127.0.0.1:1"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "udpin" in proc.stderr


def test_ingestion_keeps_draining_while_a_recompute_runs():
    """A burst sent during a slow recompute is handled while the learner works, all of it.

    The injected learner sleeps during the recompute after the attack; datagrams handled
    between its start and its end prove the event loop was free. With the recompute on the
    event loop (``learn_in_thread=False``) none can be, and this test fails.
    """
    slow = threading.Event()
    learning = []  # (start, end) of the slow learner call

    def slow_learner(*args, **kwargs):
        if slow.is_set():
            slow.clear()
            start = time.monotonic()
            learning.append([start, None])
            time.sleep(0.5)
            learning[-1][1] = time.monotonic()
        return learn_route(*args, **kwargs)

    async def body():
        async with Harness(flows=((1, 5), (7, 4), (6, 5)), learn=slow_learner,
                           node_timeout_s=600) as h:  # UAVs that report once outlive it
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            await h.settle()  # the slow recompute is the attack's
            handled = []
            engine = h.service.engine
            receive_many = engine.receive_many  # the service hands on a round at a time

            def timed_receive(items, now):
                handled.extend([time.monotonic()] * len(items))
                return receive_many(items, now)

            engine.receive_many = timed_receive
            before = h.service.codec.decoded["GLOBAL_POSITION_INT"]
            gcs = await h.ground()
            slow.set()
            gcs.send(AttackNotice(GCS, 190, 0, 1, 3, 1))
            await until(lambda: learning, what="the slow recompute to start")
            for k in range(2000):
                h.uavs[6].report()
                if k % 100 == 0:
                    await asyncio.sleep(0)
            await until(lambda: h.service.codec.decoded["GLOBAL_POSITION_INT"] - before
                        == 2000, what="every burst report decoded")
            await h.until_chain(1, 5, optimum(1, 5, attacked=[3]))
            (start, end), = learning
            assert end is not None
            during = [t for t in handled if start < t < end]
            assert during, "no datagram was handled while the learner ran: the loop was blocked"

    run(body())


@pytest.mark.parametrize("budget_s, counter", [(None, "recomputes_inline"),
                                                (1e-9, "recomputes_over_budget")])
def test_a_small_recompute_runs_on_the_loop_within_its_budget_else_in_the_worker(budget_s,
                                                                                 counter):
    """The attack recompute with the built-in learner runs on the event loop when it fits the
    budget; over it, it is abandoned there and run in the worker thread, with the same route.
    (Nothing is prepared: a prepared recovery would need no job at all, test_prepared.py.)"""
    async def body():
        # UAVs that report once outlive the test, and no refresh comes: the attack's is the
        # only recompute, however slowly a loaded machine runs it
        async with Harness(flows=((1, 5),), prepare=0, node_timeout_s=600,
                           refresh_s=3600) as h:
            if budget_s is not None:
                h.service.inline_budget_s = budget_s
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            await h.settle()
            counters = h.service.counters
            before = counters[counter]
            gcs = await h.ground()
            gcs.send(AttackNotice(GCS, 190, 0, 1, 3, 1))
            await h.until_chain(1, 5, optimum(1, 5, attacked=[3]))
            assert h.uavs[1].routes[5].flags & FLAG_RECOVERED
            assert counters[counter] == before + 1
            other = ({"recomputes_inline", "recomputes_over_budget"} - {counter}).pop()
            assert counters[other] == 0

    run(body())


# --- supervision: a task that dies is logged at once and restarted, or stops the service ---


def test_a_task_waiting_on_its_wake_stops_when_cancelled_as_the_wake_is_set():
    """The service's loops wait on an event with a timeout; a stop that cancels them in the
    loop step that sets the event must still end them (asyncio.wait_for on 3.11 does not)."""
    async def body():
        wake = asyncio.Event()
        waits = 0

        async def loop():
            nonlocal waits
            while True:
                await wait_event(wake, 10.0)
                wake.clear()
                waits += 1

        task = asyncio.create_task(loop())
        await asyncio.sleep(0)
        wake.set()
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await asyncio.wait_for(task, 2.0)
        assert waits == 0
        assert await wait_event(asyncio.Event(), 0.01) is False

    run(body())


def test_a_task_that_dies_is_logged_at_once_and_restarted(caplog):
    h = Harness(flows=((1, 5),))
    engine = h.service.engine
    real = engine.start_recompute
    calls = []

    def dies_once(now):
        calls.append(now)
        if len(calls) == 1:
            raise RuntimeError("injected failure")
        return real(now)

    engine.start_recompute = dies_once

    async def body():
        with caplog.at_level("ERROR", logger="mavroute.service"):
            async with h:
                await until(lambda: "task mavroute-recompute died" in caplog.text,
                            what="the log line, while the service runs")
                assert "injected failure" in caplog.text and "Traceback" in caplog.text
                await h.fly()
                await h.until_chain(1, 5, [1, 3, 4, 5])  # the restarted task routes
                assert h.service.counters["task_failures"] == 1
                assert h.service.failure is None

    run(body())


def test_serve_stops_with_exit_status_1_when_a_task_keeps_dying():
    code = ("import sys\n"
            "from mavroute.control import engine\n"
            "def boom(self, now):\n"
            "    raise RuntimeError('injected failure')\n"
            "engine.Engine.start_recompute = boom\n"
            "from mavroute.cli import main\n"
            "sys.exit(main(['serve', '--listen', 'udpin:127.0.0.1:0', '--flow', '1:5',"
            " '--status', '0']))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=WAIT_S * 6)
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.count("task mavroute-recompute died: RuntimeError") == 6
    assert "stopping the service: task mavroute-recompute died 6 times" in proc.stderr
    assert "mavroute serve failed" in proc.stderr


def test_serve_keeps_freed_matrices_in_the_heap_on_glibc():
    import platform

    from mavroute.service import keep_freed_heap

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("mallopt is glibc's")
    assert keep_freed_heap()
