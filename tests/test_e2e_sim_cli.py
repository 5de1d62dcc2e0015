"""`mavroute sim` against a real `mavroute serve`, both subprocesses, over 127.0.0.1."""

from __future__ import annotations

import json
import socket
import subprocess
import threading
import time

import pytest

from mavroute.cli import main
from mavroute.demo import MAVROUTE, ServiceProcess, free_udp_port, service_command
from mavroute.ids import NOTIFIER_SYSID
from mavroute.link.codec import Codec
from mavroute.link.events import PositionReport
from sim.swarm import DEFAULT_ORIGIN

pytestmark = [pytest.mark.loopback, pytest.mark.slow]

TIMEOUT_S = 90


def sim(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*MAVROUTE, "sim", *args], capture_output=True, text=True,
                          timeout=TIMEOUT_S)


def test_sim_announces_its_flows_and_reports_the_attack_as_json():
    port = free_udp_port()
    service = ServiceProcess(service_command(port, [], ",".join(map(repr, DEFAULT_ORIGIN))))
    try:
        out = sim("--service", f"udpout:127.0.0.1:{port}", "--flows", "2", "--seed", "1",
                  "--attack-after", "0.5", "--measure-after", "0.5", "--timeout", "30",
                  "--json")
        assert out.returncode == 0, out.stderr + service.log_tail()
    finally:
        service.stop()
    doc = json.loads(out.stdout)
    for phase in ("waiting for routes: 2 flows", "routes up after", "attack sent:",
                  "waiting for recovery", "measuring delivery for", "done"):
        assert f"mavroute sim: {phase}" in out.stderr, out.stderr
    assert doc["nodes"] == 20 and len(doc["flows"]) == 2
    assert doc["attack"]["recovered"] and doc["attack"]["recovery_s"] > 0
    assert doc["delivery_ratio"]["before"] == 1.0
    for flow in doc["flows"]:
        assert flow["path"][0] == flow["source"] and flow["path"][-1] == flow["destination"]
        assert not set(doc["attack"]["targets"]) & set(flow["path"])


@pytest.mark.parametrize("args, message", [
    (["--service", "udpin:127.0.0.1:14550"], "udpout"),
    (["--flow", "3:3"], "--flow 3:3"),
    (["--flow", "1:99"], "--flow 1:99"),
    (["--nodes", str(NOTIFIER_SYSID)], f"attacker_sysid {NOTIFIER_SYSID}"),
    (["--origin", "95,0,0"], "latitude"),
])
def test_sim_rejects_bad_input_with_exit_2(args, message, capsys):
    assert main(["sim", *args]) == 2
    assert message in capsys.readouterr().err


def test_sim_without_a_service_fails_after_its_deadline_with_exit_1(capsys):
    assert main(["sim", "--service", f"udpout:127.0.0.1:{free_udp_port()}",
                 "--timeout", "1"]) == 1
    assert "timed out" in capsys.readouterr().err


def test_a_second_sim_on_the_first_ones_sysids_names_the_address_conflicts():
    """A first swarm holds sysids 1..20 from one socket; the service drops the sim's traffic
    from its own addresses as address_conflict, which the sim cannot see: its message names
    that cause."""
    port = free_udp_port()
    service = ServiceProcess(service_command(port, [], ",".join(map(repr, DEFAULT_ORIGIN))))
    lat, lon, alt = (round(DEFAULT_ORIGIN[0] * 1e7), round(DEFAULT_ORIGIN[1] * 1e7),
                     round(DEFAULT_ORIGIN[2] * 1e3) + 130_000)
    fixes = [Codec(s, 1).encode(PositionReport(s, 1, 0, lat + 2_000 * s, lon, alt))
             for s in range(1, 21)]
    stop = threading.Event()

    def first_swarm():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            while not stop.wait(0.2):
                for fix in fixes:
                    try:
                        sock.sendto(fix, ("127.0.0.1", port))
                    except OSError:
                        pass  # the service not up yet

    thread = threading.Thread(target=first_swarm, daemon=True)
    thread.start()
    try:
        time.sleep(1.0)
        second = sim("--service", f"udpout:127.0.0.1:{port}", "--timeout", "5", "--quiet")
        log = service.log_tail(400)
    finally:
        stop.set()
        thread.join()
        service.stop()
    assert second.returncode == 1, second.stderr
    assert "address_conflict" in second.stderr and "another swarm" in second.stderr
    assert "address_conflict" in log  # what the service saw
