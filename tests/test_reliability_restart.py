"""Restart without loss: a real ``mavroute serve`` killed with SIGKILL resumes from --state-dir.

Fake UAVs on loopback fly the hand-placed swarm of tests/fakes.py. The service learns a flow
from ROUTE_FLOW and an attack from a notice, pushes the recovered routes, and is killed -9.
Restarted with the same command line and state directory, it must come back with the same
attacked set and flows, push the same routes, and still know the old notice.
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time

import pytest
from fakes import (
    GCS,
    KEY,
    LAYOUT,
    FakeUAV,
    chains,
    free_udp_port,
    keep_reporting,
    optimum,
    until,
)
from fakes import SERVE_WAIT_S as WAIT_S

from mavroute.link.events import ACCEPTED, DUPLICATE, AttackNotice, FlowRequest
from mavroute.state import Q_INDEX_FILE, STATE_FILE

pytestmark = pytest.mark.loopback


def test_after_kill_9_a_restart_resumes_the_attacked_set_flows_q_and_routes(start_serve, tmp_path):
    port = free_udp_port()
    state_dir = tmp_path / "state"
    command = ("--listen", f"udpin:127.0.0.1:{port}", "--origin", "47,8,100", "--flow", "1:5",
               "--state-dir", str(state_dir), "--debounce", "0.05", "--status", "0.5",
                  "--probation", "0")  # each fake UAV reports once: admit at the first fix
    flows = [(1, 5), (7, 4)]
    expected = {f: optimum(*f, attacked=[3]) for f in flows}

    async def body():
        uavs = {s: await FakeUAV(s).connect(("127.0.0.1", port)) for s in LAYOUT}
        gcs = await FakeUAV(GCS, compid=190).connect(("127.0.0.1", port))
        stop = asyncio.Event()
        attacked = set()

        reporter = asyncio.create_task(keep_reporting(uavs, attacked, stop))  # the attacked fall silent
        first = start_serve(*command)
        try:
            await until(lambda: first.find("listening on"), WAIT_S, "the first service")
            gcs.send(FlowRequest(GCS, 190, 7, 4, 1))
            await until(lambda: chains(uavs, flows)[(7, 4)] is not None, WAIT_S, "flow 7:4")
            gcs.send(AttackNotice(GCS, 190, 0, 42, 3, 1))
            attacked.add(3)
            await until(lambda: gcs.acks(), WAIT_S, "the ACK")
            assert gcs.acks()[0].result == ACCEPTED
            # The ACK promises the attack is on disk.
            assert json.loads((state_dir / STATE_FILE).read_text())["router"]["swarm"][
                "attacked"] == [3]
            await until(lambda: chains(uavs, flows) == expected, WAIT_S, "recovered routes")
            await until(lambda: (state_dir / Q_INDEX_FILE).exists() and sorted(json.loads(
                (state_dir / Q_INDEX_FILE).read_text())["tables"]) == ["4", "5"], WAIT_S,
                "both Q-tables on disk")
            before = chains(uavs, flows)
            version_before = max(u.route_version for uav in uavs.values()
                                 for u in uav.routes.values())
        finally:
            killed = first.stop(signal.SIGKILL)
        assert killed == -signal.SIGKILL

        for uav in uavs.values():  # forget every pushed route: only new pushes count now
            uav.routes.clear()
        restarted_at = time.monotonic()
        second = start_serve(*command)
        try:
            await until(lambda: second.find("state restored from"), WAIT_S, "the restore")
            restored = second.find(r"state restored from \S+: (\d+) flows?, attacked "
                                   r"\[([\d, ]*)\], Q-tables for (\d+) destinations?")
            assert restored is not None, second.text()
            assert restored.groups() == ("2", "3", "2")
            await until(lambda: chains(uavs, flows) == before, WAIT_S, "the same routes again")
            print(f"restart: {restored.group(0)}; the same routes {before} pushed again "
                  f"{time.monotonic() - restarted_at:.2f} s after the new process started")
            assert chains(uavs, flows) == before == expected
            assert all(u.route_version > version_before for uav in uavs.values()
                       for u in uav.routes.values())
            gcs.send(AttackNotice(GCS, 190, 0, 42, 3, 1))  # a late retry of the old notice
            await until(lambda: len(gcs.acks()) == 2, WAIT_S, "the second ACK")
            assert gcs.acks()[1].result == DUPLICATE
            # A second service cannot take the same state directory.
            other = subprocess.run(
                [sys.executable, "-m", "mavroute.cli", "serve", "--listen", "udpin:127.0.0.1:0",
                 "--state-dir", str(state_dir)], capture_output=True, text=True, timeout=60)
            assert other.returncode == 2 and "in use by another process" in other.stderr
            await until(lambda: second.find(r"status: .*state saves [1-9]"), WAIT_S,
                        "a status line with saves")
        finally:
            code = second.stop(signal.SIGTERM)
            stop.set()
            await reporter
            for u in [*uavs.values(), gcs]:
                u.close()
        assert code == 0, second.text()
        return first.text(), second.text()

    first_log, second_log = asyncio.run(asyncio.wait_for(body(), 6 * WAIT_S))
    assert "Traceback" not in first_log + second_log
    assert "set aside as" not in second_log and "set aside 0" in second_log


def test_serve_sets_a_corrupt_state_file_aside_and_starts_clean(start_serve, tmp_path):
    state_dir = tmp_path / "state"
    state_dir.mkdir()
    (state_dir / STATE_FILE).write_bytes(b'{"format": "mavroute-state", "version": 1, "rout')
    serve = start_serve("--listen", "udpin:127.0.0.1:0", "--flow", "1:5", "--state-dir", str(state_dir),
                  "--status", "0.2")
    try:
        deadline = time.monotonic() + WAIT_S
        while not serve.find(r"status: .* 1 flow,") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert serve.find(r"status: .*0 attacked, 1 flow,.*set aside 1"), serve.text()
    finally:
        code = serve.stop()
    assert code == 0
    assert serve.find(r"cannot read it.*set aside as state\.json\.corrupt-"), serve.text()
    (aside,) = [p.name for p in state_dir.iterdir() if ".corrupt-" in p.name]
    assert (state_dir / aside).read_bytes().startswith(b'{"format"')
    assert json.loads((state_dir / STATE_FILE).read_text())["router"]["flows"] == [[1, 5]]


@pytest.mark.parametrize("signing", [
    {"timestamp": 2 ** 64, "streams": []},
    {"timestamp": 5, "streams": [[250, 190, 0, 2 ** 48]]},
    {"timestamp": 5, "streams": [[256, 190, 0, 7]]},
], ids=["own-timestamp-2^64", "stream-timestamp-2^48", "sysid-256"])
def test_serve_sets_aside_a_state_with_signing_values_out_of_range_and_routes(start_serve, tmp_path, signing):
    """A signing timestamp of 2**64 used to restore "fine": then every encode raised
    struct.error, the recompute task died silently and no message was ever sent."""
    state_dir = tmp_path / "state"
    state_dir.mkdir()
    (state_dir / STATE_FILE).write_text(json.dumps(
        {"format": "mavroute-state", "version": 1, "signing": signing, "q": {},
         "router": {"route_version": 3, "flows": [[1, 5]], "swarm": {"attacked": []}}}))
    key_file = tmp_path / "key"
    key_file.write_bytes(KEY)
    port = free_udp_port()
    serve = start_serve("--listen", f"udpin:127.0.0.1:{port}", "--origin", "47,8,100", "--flow",
                  "1:5", "--state-dir", str(state_dir), "--signing-key", str(key_file),
                  "--debounce", "0.05", "--status", "0.5",
                  "--probation", "0")  # each fake UAV reports once: admit at the first fix

    async def body():
        uavs = {s: await FakeUAV(s).connect(("127.0.0.1", port)) for s in LAYOUT}
        try:
            await until(lambda: serve.find("listening on"), WAIT_S, "the service")
            for uav in uavs.values():
                uav.report()
            await until(lambda: chains(uavs, [(1, 5)])[(1, 5)] == optimum(1, 5), WAIT_S,
                        "the route, signed and sent")
        finally:
            for uav in uavs.values():
                uav.close()

    try:
        asyncio.run(asyncio.wait_for(body(), 4 * WAIT_S))
    finally:
        code = serve.stop()
    assert code == 0, serve.text()
    assert serve.find(r"signing .* is not an integer in 0\.\.\d+.*set aside as "
                      r"state\.json\.corrupt-"), serve.text()
    assert "Traceback" not in serve.text()


def test_serve_rejects_flag_combinations_that_cannot_work_with_exit_2():
    proc = subprocess.run([sys.executable, "-m", "mavroute.cli", "serve",
                           "--require-signed-telemetry"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "--require-signed-telemetry needs --signing-key" in proc.stderr
