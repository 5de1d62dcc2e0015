"""The service behind MAVProxy, as a swarm on one telemetry radio reaches it.

The UAVs share one link to MAVProxy's master (a radio network: what one receives, all
receive); the service is on MAVProxy's --out. MAVProxy does not know the mavroute dialect, so
it cannot route ROUTE_NEXT_HOP by target_system: it writes every one to its master, and every
UAV hears the updates of all the others. Each keeps only those with its own target_system
(docs/PROTOCOL.md); the fake UAVs filter so (tests/fakes.py). Routes, the attack notice and
its ACK must all work through the relay.

MAVProxy is not in the test extra: on Linux x86_64 it pulls vtk, opencv-python and shapely
(hundreds of MB) for modules this relay never loads. ``pip install -e '.[interop]'`` adds it;
without it the test is skipped with that reason.
"""

import importlib.util
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from fakes import GCS, LAYOUT, FakeUAV, Harness, optimum, run, until
from mavroute.link.events import ACCEPTED, AttackNotice, RouteNextHop
from mavroute.link.transport import open_udp

MAVPROXY = Path(sys.executable).parent / "mavproxy.py"  # run with this interpreter

pytestmark = [
    pytest.mark.loopback,
    pytest.mark.skipif(importlib.util.find_spec("MAVProxy") is None or not MAVPROXY.exists(),
                       reason="MAVProxy is not installed (pip install -e '.[interop]'; left "
                              "out of the test extra since it pulls vtk and opencv)"),
]


async def radio(h, port):
    """Every fake UAV on one socket to MAVProxy's master: each hears every datagram."""
    uavs = [FakeUAV(sysid) for sysid in LAYOUT]

    def deliver(data, addr):
        for uav in uavs:
            uav._on_datagram(data, addr)

    link = await open_udp(f"udpout:127.0.0.1:{port}", deliver)
    for uav in uavs:
        uav.endpoint = link
        h.uavs[uav.sysid] = uav


def free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_routes_and_attack_notices_through_a_mavproxy_relay(tmp_path):
    async def body():
        async with Harness(flows=((1, 5),)) as h:
            host, port = h.service.local_address[:2]
            master = free_udp_port()
            cmd = [sys.executable, str(MAVPROXY), "--daemon", "--non-interactive", "--nowait",
                   "--default-modules=", f"--state-basedir={tmp_path}",
                   f"--out=udpout:{host}:{port}"]
            cmd.append(f"--master=udpin:127.0.0.1:{master}")
            relay = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, cwd=tmp_path)
            try:
                await radio(h, master)
                # MAVProxy may take a while to bind its master: report until all are heard.
                def heard_all():
                    for uav in h.uavs.values():
                        uav.report()
                    return len(h.service.router.nodes.fixed_sysids()) == len(LAYOUT)

                await until(heard_all, timeout_s=60, what="every fix through MAVProxy")
                addresses = {h.service.router.nodes.address(s) for s in LAYOUT}
                assert len(addresses) == 1  # every UAV behind the one relay address
                await h.until_chain(1, 5, [1, 3, 4, 5])
                # The relay hands each UAV the others' updates: target_system tells them apart.
                await until(lambda: any(isinstance(e, RouteNextHop) and e.target_system != 2
                                        for e in h.uavs[2].heard),
                            what="uav 2 hearing another uav's ROUTE_NEXT_HOP")

                gcs = await h.ground()
                gcs.send(AttackNotice(GCS, 190, 0, 5, 3, 1))
                await until(lambda: gcs.acks(), what="the ACK")
                assert [(a.seq, a.result) for a in gcs.acks()] == [(5, ACCEPTED)]
                await h.until_chain(1, 5, optimum(1, 5, attacked=[3]))
            finally:
                relay.terminate()
                try:
                    relay.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    relay.kill()

    run(body())
