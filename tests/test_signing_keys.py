"""Signing against a real ``mavroute serve`` over loopback: what ``--signing-key`` covers
(docs/TRUST.md, "What signing covers").

The swarm is tests/fakes.py's: flow 1 -> 5 goes 1-3-4-5 on the model.
"""

from __future__ import annotations

import time

import pytest

from mavroute.link.codec import Codec
from mavroute.link.events import HopReport
from fakes import KEY, LAYOUT, HopSwarm, api_state, serve_http, stamp_usec

pytestmark = pytest.mark.loopback

WAIT_S = 20.0
HONEST = [1, 3, 4, 5]


def until(predicate, what, timeout_s=WAIT_S):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


def served(*args):
    return serve_http("--flow", "1:5", "--node-timeout", "30", "--status", "0", *args)


def key_file(tmp_path, key=KEY, name="swarm.key"):
    path = tmp_path / name
    path.write_bytes(key)
    return path


class Swarm(HopSwarm):
    """:class:`fakes.HopSwarm`, each UAV signing with ``keys[sysid]`` (None: unsigned),
    started and stopped as a context."""

    def __init__(self, address, keys=None):
        super().__init__(address)
        keys = keys or {}
        self.codecs = {s: Codec(s, 1, signing_key=keys.get(s)) for s in LAYOUT}

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.join(5)


def send_as(swarm, sysid, codec, event):
    """``event`` encoded by ``codec``, sent from UAV ``sysid``'s own socket."""
    with swarm.lock:
        swarm.socks[sysid].sendto(codec.encode(event), swarm.address)


def hop(sysid, next_hop, delay_us=70):
    return HopReport(sysid, 1, stamp_usec(), delay_us, 5, next_hop, 0)


# --- --signing-key alone covers hop reports ----------------------------------------------

def test_signing_key_alone_refuses_unsigned_hop_reports_and_takes_signed_ones(tmp_path):
    with served("--signing-key", str(key_file(tmp_path))) as service, \
            Swarm(service.address) as swarm:  # unsigned telemetry: accepted by default
        until(lambda: swarm.chain(1, 5) == HONEST, "the model's route")
        for _ in range(5):
            swarm.send(3, hop(3, 4))  # unsigned
        until(lambda: api_state(service.http)["drops"].get("unsigned") == 5, "5 refusals")
        assert api_state(service.http)["counters"].get("hop_reports", 0) == 0
        signed = Codec(3, 1, signing_key=KEY)
        for _ in range(5):
            send_as(swarm, 3, signed, hop(3, 4))
        until(lambda: api_state(service.http)["counters"].get("hop_reports") == 5,
              "5 signed reports taken")
        assert api_state(service.http)["drops"].get("unsigned") == 5


# --- mavroute agent signs ----------------------------------------------------------------

def test_an_agent_with_a_key_signs_its_hop_reports_and_installs_only_signed_routes():
    from mavroute.agent.core import AgentConfig, AgentCore, Install
    from mavroute.link.events import RouteUpdate

    agent = AgentCore(AgentConfig(sysid=3, position=(473977419, 85455938, 618000),
                                  signing_key=KEY))
    plain, keyed = Codec(245, 191), Codec(245, 191, signing_key=KEY)
    push = RouteUpdate(3, 0, 5, 4, 2, 900, 7)
    assert agent.receive_service(plain.encode(push), now=1.0) == []
    assert agent.counts["unsigned_route"] == 1
    assert agent.receive_service(keyed.encode(push), now=1.1) == [Install(5, 4)]
    report = agent.hop_report(4, 70e-6, False, now=1.2, time_usec=stamp_usec())
    service = Codec(245, 191, signing_key=KEY)
    (event,) = service.receive(report, "agent")
    assert isinstance(event, HopReport) and service.drops == {}
    assert Codec(245, 191, signing_key=bytes(32)).receive(report, "agent") == []


def test_agent_signing_key_errors_are_usage_errors(tmp_path):
    import subprocess
    import sys

    bad = tmp_path / "short.key"
    bad.write_bytes(b"\x00" * 7)
    for path, reason in ((tmp_path / "missing.key", "cannot read it"), (bad, "not 32 bytes")):
        proc = subprocess.run([sys.executable, "-m", "mavroute", "agent", "--sysid", "3",
                               "--service", "udpout:127.0.0.1:9", "--position", "47,8,600",
                               "--signing-key", str(path)], capture_output=True, text=True,
                              timeout=60)
        assert proc.returncode == 2 and reason in proc.stderr and str(path) in proc.stderr
        assert "Traceback" not in proc.stderr
