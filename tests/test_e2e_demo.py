"""`mavroute demo` end to end, as `make demo` runs it: a subprocess, real sockets, exit 0."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from mavroute.demo import MAVROUTE

pytestmark = [pytest.mark.loopback, pytest.mark.slow]

DEMO_TIMEOUT_S = 90  # the demo itself takes a few seconds; a loaded machine may be slower


def demo(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*MAVROUTE, "demo", *args],
                          capture_output=True, text=True, timeout=DEMO_TIMEOUT_S)


PHASES = ("waiting for routes", "routes up after", "measuring delivery for",
          "attack sent: UAVs", "waiting for recovery", "recovered (", "done")
"""What ``mavroute demo`` says on stderr while it runs, in this order."""


def test_demo_recovers_from_the_attack_and_reports_it():
    out = demo("--json", "--quiet")
    assert out.returncode == 0, out.stderr
    assert not any(phase in out.stderr for phase in PHASES), out.stderr
    doc = json.loads(out.stdout)
    assert doc["service"].startswith("mavroute serve subprocess")
    attack = doc["attack"]
    assert len(attack["targets"]) == 3 and attack["hit_flows"]
    assert attack["recovered"] and attack["given_up"] == []
    assert sorted(attack["acked"]) == sorted(attack["targets"])
    assert 0 < attack["recovery_s"] < 10
    assert doc["delivery_ratio"]["before"] == 1.0
    assert doc["delivery_ratio"]["after"] is not None
    for flow in doc["flows"]:
        targets = set(attack["targets"])
        assert {flow["source"], flow["destination"]}.isdisjoint(targets)
        assert not targets & set(flow["path"])
        assert flow["delay_s"] >= flow["optimal_delay_s"] * (1 - 1e-9)
        if [flow["source"], flow["destination"]] in attack["hit_flows"]:
            assert targets & set(flow["original_path"])


def test_demo_prints_a_readable_summary_and_exits_0():
    out = demo("--seed", "1", "--flows", "2")
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert re.search(r"^attack +UAVs \d+, \d+, \d+ destroyed \(top-3 NIRM\)", text, re.M)
    assert re.search(r"^recovery +\d+\.\d ms from the attack notice", text, re.M)
    assert re.search(r"^delivery +100\.0% before the attack", text, re.M)
    assert re.search(r"^flow +original path .* recovered path", text, re.M)
    assert len(re.findall(r"^\d+->\d+ ", text, re.M)) == 2
    assert "Traceback" not in out.stderr
    assert re.search(r"^mavroute demo: started mavroute serve subprocess", out.stderr, re.M)
    positions = [out.stderr.find(f"mavroute demo: {phase}") for phase in PHASES]
    assert -1 not in positions and positions == sorted(positions), out.stderr
    assert re.search(r"routes up after \d+\.\d s \(2 of 2 flows routed, \d+ ROUTE_NEXT_HOP "
                     r"messages received\)", out.stderr)
    assert not any(phase in text for phase in PHASES)  # progress is on stderr only


def test_demo_rejects_bad_input_with_exit_2():
    out = demo("--nodes", "255")
    assert out.returncode == 2
    assert "nodes" in out.stderr


def _gone(pid: int) -> bool:
    """True when ``pid`` has ended (a zombie nobody reaped yet counts as ended)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_the_serve_child_ends_when_the_demo_is_killed_with_sigkill():
    demo = subprocess.Popen([*MAVROUTE, "demo", "--timeout", "60"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    child = None
    try:
        for line in demo.stderr:  # the demo names its child's pid as it starts it
            found = re.search(r"mavroute serve subprocess \(pid (\d+)\)", line)
            if found:
                child = int(found[1])
                break
        assert child is not None, "the demo never said it started mavroute serve"
        assert not _gone(child)
        demo.send_signal(signal.SIGKILL)
        demo.wait(10)
        deadline = time.monotonic() + 5.0
        while not _gone(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _gone(child), f"mavroute serve (pid {child}) outlived the demo's SIGKILL"
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
        if child is not None and not _gone(child):
            os.kill(child, signal.SIGKILL)
