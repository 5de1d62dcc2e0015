"""Disk faults (issue 9 items 12, 13, 14): a full disk never stops routing, an ACK never
promises what is not on disk, and the state directory is written only where things changed.

Against a real ``mavroute serve`` over loopback where the fault was seen there, and against
an in-process service with a failing store otherwise.
"""

from __future__ import annotations

import asyncio
import os
import signal

import pytest
from fakes import GCS, LAYOUT, FakeUAV, optimum, until
from test_reliability_restart import WAIT_S, Serve, chains, free_udp_port

from mavroute.link.events import ACCEPTED, AttackNotice

pytestmark = pytest.mark.loopback


async def _swarm(port):
    uavs = {s: await FakeUAV(s).connect(("127.0.0.1", port)) for s in LAYOUT}
    gcs = await FakeUAV(GCS, compid=190).connect(("127.0.0.1", port))
    return uavs, gcs


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full here")
def test_serve_with_tlog_on_a_full_disk_routes_acks_and_exits_0():
    port = free_udp_port()
    serve = Serve("--listen", f"udpin:127.0.0.1:{port}", "--origin", "47,8,100", "--flow",
                  "1:5", "--debounce", "0.05", "--status", "0.5", "--tlog", "/dev/full")

    async def body():
        uavs, gcs = await _swarm(port)
        stop = asyncio.Event()
        attacked = set()

        async def keep_reporting():
            while not stop.is_set():
                for sysid, uav in uavs.items():
                    if sysid not in attacked:
                        uav.report()
                await asyncio.sleep(0.1)

        reporter = asyncio.create_task(keep_reporting())
        try:
            await until(lambda: serve.find("listening on"), WAIT_S, "the service")
            await until(lambda: chains(uavs, [(1, 5)])[(1, 5)] == optimum(1, 5), WAIT_S,
                        "the first route")
            # the first flush (after 1 s) meets the full disk: recording stops, not routing
            await until(lambda: serve.find(r"status: .*tlog stopped after 1 failed"), WAIT_S,
                        "a status line saying recording stopped")
            gcs.send(AttackNotice(GCS, 190, 0, 42, 3, 1))
            attacked.add(3)
            await until(lambda: gcs.acks(), WAIT_S, "the ACK")
            assert gcs.acks()[0].result == ACCEPTED
            await until(lambda: chains(uavs, [(1, 5)])[(1, 5)] == optimum(1, 5, attacked=[3]),
                        WAIT_S, "the recovered route")
        finally:
            code = serve.stop(signal.SIGTERM)
            stop.set()
            await reporter
            for u in [*uavs.values(), gcs]:
                u.close()
        return code

    code = asyncio.run(asyncio.wait_for(body(), 6 * WAIT_S))
    text = serve.text()
    assert code == 0, text
    assert "Traceback" not in text
    assert text.count("recording stopped") == 1, text  # said once, not per datagram
