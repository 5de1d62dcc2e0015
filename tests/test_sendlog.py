"""``mavroute replay --to`` (issue 9 item 20): bursts are paced so a service on the same machine
keeps up, what was sent is reported against what the log held, a closed port is an error, and
routing flags (which the service at --to would need) are refused.

Also the two warnings of a local replay: an empty log, and a flow to a sysid the log never has.
"""

from __future__ import annotations

import asyncio
import json
import re
import subprocess
import sys

import pytest
from fakes import FRAME, LAYOUT, free_udp_port, until
from fakes import SERVE_WAIT_S as WAIT_S

from mavroute.link.codec import Codec
from mavroute.link.events import Heartbeat, PositionReport
from mavroute.link.tlog import TlogWriter

T0_USEC = 1_700_000_000_000_000


def bursty_log(path, bursts=2, per_burst=16000, gap_s=1.0):
    """``bursts`` bursts of ``per_burst`` records stamped within 10 ms, ``gap_s`` apart (a
    real log's shape: a thousand records in 10 ms, then quiet)."""
    codecs = {s: Codec(s, 1) for s in LAYOUT}
    n = 0
    with TlogWriter(path, autoflush=False) as log:
        for b in range(bursts):
            start = T0_USEC + int(b * gap_s * 1e6)
            for k in range(per_burst):
                sysid = 1 + k % len(LAYOUT)
                event = (Heartbeat(sysid, 1, 2, 3) if k % 2 else
                         PositionReport(sysid, 1, 0, *FRAME.to_geodetic(*LAYOUT[sysid])))
                log.write(codecs[sysid].encode(event), start + k * 10_000 // per_burst)
                n += 1
    return n


def replay_to(*args, timeout=WAIT_S * 6):
    return subprocess.run([sys.executable, "-m", "mavroute.cli", "replay", *args],
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
@pytest.mark.loopback
def test_replay_to_a_real_serve_delivers_every_datagram_of_a_bursty_log(start_serve, tmp_path):
    log = tmp_path / "bursty.tlog"
    n = bursty_log(log)
    port = free_udp_port()
    serve = start_serve("--listen", f"udpin:127.0.0.1:{port}", "--origin", "47,8,100",
                  "--flow", "1:5", "--flow", "7:4", "--status", "0.25")

    async def received():
        await until(lambda: serve.find("listening on"), WAIT_S, "the service")
        proc = await asyncio.to_thread(replay_to, str(log), "--to",
                                       f"udpout:127.0.0.1:{port}", "--json")
        assert proc.returncode == 0, proc.stderr
        out = json.loads(proc.stdout)
        assert out == {"messages": n, "sent": n, "send_errors": 0, "clock_jumps": 0}
        pattern = rf"status: .*rx {n} datagrams"
        try:
            await until(lambda: serve.find(pattern), WAIT_S, f"rx {n} datagrams")
        finally:
            counts = [int(m) for m in re.findall(r"rx (\d+) datagrams", serve.text())]
            print(f"sent {n}, the service received {max(counts, default=0)}")

    try:
        asyncio.run(asyncio.wait_for(received(), 8 * WAIT_S))
    finally:
        code = serve.stop()
    assert code == 0, serve.text()


def test_replay_to_a_closed_port_exits_non_zero_and_says_why(tmp_path):
    log = tmp_path / "small.tlog"
    bursty_log(log, bursts=2, per_burst=50)
    proc = replay_to(str(log), "--to", f"udpout:127.0.0.1:{free_udp_port()}", "--fast")
    assert proc.returncode != 0, proc.stdout
    assert "connection refused" in proc.stderr and "listening" in proc.stderr, proc.stderr


@pytest.mark.parametrize("flag", [["--flow", "1:5"], ["--o-max", "900"], ["--origin", "47,8,100"],
                                  ["--algorithm", "dijkstra"], ["--node-timeout", "9"]])
def test_replay_to_refuses_routing_flags_naming_the_flag(tmp_path, flag):
    log = tmp_path / "small.tlog"
    bursty_log(log, bursts=1, per_burst=10)
    proc = replay_to(str(log), "--to", "udpout:127.0.0.1:9", *flag)
    assert proc.returncode == 2
    assert f"{flag[0]} is a routing flag" in proc.stderr, proc.stderr


@pytest.mark.parametrize("empty", ["file", "/dev/null"])
def test_replaying_an_empty_log_warns(tmp_path, empty):
    path = tmp_path / "empty.tlog"
    path.write_bytes(b"")
    proc = replay_to(str(path) if empty == "file" else empty, "--fast", "--json")
    assert proc.returncode == 0, proc.stderr
    assert "warning:" in proc.stderr and "holds no records" in proc.stderr, proc.stderr


def test_a_flow_to_a_sysid_the_log_never_has_is_named_in_a_warning(tmp_path):
    log = tmp_path / "small.tlog"
    bursty_log(log, bursts=2, per_burst=70)
    proc = replay_to(str(log), "--fast", "--json", "--flow", "1:99", "--flow", "1:5")
    assert proc.returncode == 0, proc.stderr
    assert "flow 1:99: sysid 99 never appears in the log" in proc.stderr, proc.stderr
    assert "flow 1:5:" not in proc.stderr
