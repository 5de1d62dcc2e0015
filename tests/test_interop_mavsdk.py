"""MAVSDK talks to the service: a ground station and a vehicle, through MavlinkDirect.

MAVSDK only lets MavlinkDirect talk to a system it has discovered, which needs the service's
HEARTBEAT. The mavroute messages are loaded into MAVSDK from mavroute/link/mavroute.xml.
The ``mavsdk`` wheel (MAVSDK 4, a C library behind ctypes, no server process) is in the test
extra; without it these tests are skipped.
"""

import asyncio
import json
import time
from pathlib import Path

import pytest

from fakes import FRAME, GCS, LAYOUT, QUEUES, Harness, optimum, run, until

mavsdk = pytest.importorskip("mavsdk", reason="the mavsdk wheel is not installed "
                                              "(pip install -e '.[test]')")
from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkMessage  # noqa: E402

pytestmark = pytest.mark.loopback

XML = (Path(__file__).resolve().parent.parent / "mavroute" / "link" / "mavroute.xml").read_text()
DISCOVER_S = 15.0


async def discover(instance, sysid=245, timeout_s=DISCOVER_S):
    """The system ``sysid`` once MAVSDK has discovered it (it heard its HEARTBEAT)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = [s for s in instance.get_systems() if s.get_system_id() == sysid]
        if found:
            return found[0]
        await asyncio.sleep(0.1)
    raise AssertionError(f"MAVSDK discovered no system with sysid {sysid} in {timeout_s} s")


def connect(sysid, compid, address):
    instance = mavsdk.Mavsdk(mavsdk.Configuration.create_manual(sysid, compid, True))
    result = instance.add_any_connection(f"udpout://{address[0]}:{address[1]}")
    assert result == mavsdk.ConnectionResult.SUCCESS, result
    return instance


def direct(system):
    plugin = MavlinkDirect(system)
    plugin.load_custom_xml(XML)  # the mavroute messages, by name
    return plugin


def message(name, sysid, compid, **fields):
    return MavlinkMessage(name, sysid, compid, 245, 191, json.dumps(fields))


def test_mavsdk_ground_station_discovers_the_service_and_gets_the_ack():
    async def body():
        async with Harness(flows=((1, 5),)) as h:
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            gcs = connect(GCS, 190, h.service.local_address)
            try:
                service = await discover(gcs)
                assert 191 in service.component_ids()
                plugin = direct(service)
                acks = []
                plugin.subscribe_message("ROUTE_ATTACK_ACK", lambda m, _: acks.append(m))
                plugin.send_message(message("ROUTE_ATTACK_NOTICE", GCS, 190, time_usec=1,
                                            seq=7, attacked_system=3, state=1))
                await until(lambda: acks, what="the ROUTE_ATTACK_ACK through MAVSDK")
                ack = json.loads(acks[0].fields_json)
                assert (acks[0].system_id, acks[0].component_id) == (245, 191)
                assert (ack["seq"], ack["attacked_system"], ack["result"]) == (7, 3, 0)
                assert h.service.router.nodes.attacked == {3}
                await h.until_chain(1, 5, optimum(1, 5, attacked=[3]))
            finally:
                gcs.destroy()

    run(body())


def test_mavsdk_vehicle_reports_its_fix_and_receives_its_next_hop():
    async def body():
        async with Harness(flows=((1, 5),)) as h:
            vehicle = connect(1, 1, h.service.local_address)
            try:
                plugin = direct(await discover(vehicle))
                hops = []
                plugin.subscribe_message("ROUTE_NEXT_HOP", lambda m, _: hops.append(m))
                lat, lon, alt = FRAME.to_geodetic(*LAYOUT[1])
                plugin.send_message(message("GLOBAL_POSITION_INT", 1, 1, time_boot_ms=0,
                                            lat=lat, lon=lon, alt=alt, relative_alt=0, vx=0,
                                            vy=0, vz=0, hdg=65535))
                plugin.send_message(message("QUEUE_STATUS", 1, 1, queued_packets=QUEUES[1],
                                            packet_bytes=512))
                await h.fly([s for s in LAYOUT if s != 1])
                mine = lambda: [json.loads(m.fields_json) for m in hops
                                if json.loads(m.fields_json)["target_system"] == 1]
                # the first may say "no route" (pushed before the others flew in)
                await until(lambda: mine() and mine()[-1]["next_hop"] != 0,
                            what="a routed ROUTE_NEXT_HOP for the MAVSDK vehicle")
                hop = mine()[-1]
                assert (hop["destination"], hop["next_hop"], hop["hops_to_go"]) == (5, 3, 3)
                assert h.service.router.nodes.node(1).live
            finally:
                vehicle.destroy()

    run(body())
