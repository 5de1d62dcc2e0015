"""The log's clock in both replays: late per-vehicle blocks do not run the clock ahead, and a
forward jump is never slept through (``replay`` in process and ``replay --to``).

The logs are built in the shape real ArduPilot logs have: the writer flushes one vehicle's
block late, so the stamps step back by 11 to 17 s (16.65 s, then 10.99 s, in one real log),
and a block of sysid 2 restarts about 6 s earlier than the last record; and a flipped timestamp byte or two logs joined jump forward.
"""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys
import time

import pytest
from fakes import FRAME, LAYOUT, QUEUES, REAL_LOG, Serve, free_udp_port, until
from fakes import SERVE_WAIT_S as WAIT_S

from mavroute.control.engine import ServiceConfig
from mavroute.link.codec import Codec
from mavroute.link.events import PositionReport, QueueReport
from mavroute.link.tlog import LogTimeline, TlogWriter, read_tlog
from mavroute.optimum import optimal_route
from mavroute.replay import replay
from mavroute.topology import build_topology

T0_US = 1_700_000_000_000_000
RATE_HZ = 2
LATE = 2  # the vehicle whose blocks the writer flushes late


def optimum(s, d):
    ids = list(LAYOUT)
    topo = build_topology(ids, list(LAYOUT.values()), [QUEUES[i] for i in ids])
    route = optimal_route(topo.delay_s, topo.index(s), topo.index(d))
    return topo.node_ids(route.path)


def records(sysid, start_s, end_s):
    """``sysid``'s fix and queue at RATE_HZ from ``start_s`` to before ``end_s`` (log s)."""
    codec = Codec(sysid, 1)
    out = []
    for k in range(math.ceil(start_s * RATE_HZ), math.ceil(end_s * RATE_HZ)):
        t_us = T0_US + int(k * 1e6 / RATE_HZ) + sysid * 1000
        out.append((t_us, codec.encode(PositionReport(sysid, 1, k, *FRAME.to_geodetic(
            *LAYOUT[sysid])))))
        out.append((t_us, codec.encode(QueueReport(sysid, 1, QUEUES[sysid], 512))))
    return out


def late_block_log(path):
    """Windows of 17.15 s, 11.49 s and 12 s: in each, every vehicle but LATE in time order,
    then LATE's block for the whole window (steps back of 17 s, 11 s and 11.5 s); the last
    window ends with a block of LATE that restarts 5.5 s earlier. Every vehicle is heard
    within the last half second of the log."""
    windows = [(0.0, 17.15), (17.15, 28.64), (28.64, 40.64)]
    rows = []
    for start, end in windows:
        for t in sorted(r for s in LAYOUT if s != LATE for r in records(s, start, end)):
            rows.append(t)
        rows += records(LATE, start, end)
    rows += records(LATE, windows[-1][1] - 6.0, windows[-1][1])
    with TlogWriter(path, autoflush=False) as log:
        for t_us, packet in rows:
            log.write(packet, t_us)
    return path


def stamps_s(path):
    return [r.time_usec / 1e6 for r in read_tlog(path)]


def test_the_built_log_has_the_shape_of_a_real_one(tmp_path):
    stamps = stamps_s(late_block_log(tmp_path / "late.tlog"))
    backs = [round(b - a, 2) for a, b in zip(stamps, stamps[1:]) if b < a]
    assert backs == [-17.0, -11.0, -11.5, -5.5]  # the 2 Hz grid rounds the windows


def test_late_vehicle_blocks_do_not_time_out_vehicles_that_are_live(tmp_path):
    """Adding every step forward after each step back ran the replay's clock 28 s ahead of
    the vehicles heard before a late block: they timed out at 5 s, the graph lost its links
    and the flows became unreachable."""
    log = late_block_log(tmp_path / "late.tlog")
    stamps = stamps_s(log)
    summary = replay(log, ServiceConfig(origin=FRAME, flows=((1, 5), (7, 4))), fast=True)
    # An independent parse: every vehicle was heard within the timeout of the last stamp.
    last = {}
    for record in read_tlog(log):
        last[record.packet[5]] = record.time_usec / 1e6
    assert all(max(stamps) - t < 5.0 for t in last.values()) and set(last) == set(LAYOUT)
    assert summary.live == sorted(LAYOUT)
    assert not [w for w in summary.warnings if "timed out" in w or "no links" in w], \
        summary.warnings
    ids = list(LAYOUT)
    topo = build_topology(ids, list(LAYOUT.values()), [QUEUES[i] for i in ids])
    assert summary.links == int(topo.links.sum()) // 2
    flows = {(f["source"], f["destination"]): f for f in summary.flows}
    assert flows[(1, 5)]["path"] == optimum(1, 5) and flows[(7, 4)]["path"] == optimum(7, 4)
    # Late blocks are no clock jump: nothing to warn about.
    assert not [w for w in summary.warnings if "jumped" in w], summary.warnings


def test_a_vehicle_that_did_time_out_is_named_with_its_silence(tmp_path):
    """Say which UAVs were live at the end: one that stopped 20 s before the end is named,
    and the link warning does not blame distance for what the timeout did."""
    path = tmp_path / "gone.tlog"
    rows = sorted(records(1, 0, 30) + records(2, 0, 10))
    with TlogWriter(path) as log:
        for t_us, packet in rows:
            log.write(packet, t_us)
    summary = replay(path, ServiceConfig(origin=FRAME, flows=((1, 2),)), fast=True)
    assert summary.live == [1]
    [warning] = [w for w in summary.warnings if "timed out" in w]
    assert "1 UAV with a fix" in warning and "2 (20." in warning and "live at the end: [1]" \
        in warning
    assert not [w for w in summary.warnings if "no links" in w]


def test_the_real_log_replays_in_its_own_time(capsys):
    """The real ArduPilot log steps back by about 0.6 s a hundred times; its replay's clock
    must end where the log's stamps end (87.2 s), not 143.7 s on, and all five are live."""
    if not REAL_LOG.exists():
        pytest.skip(f"real ArduPilot log not found at {REAL_LOG}")
    timeline = LogTimeline()
    stamps = stamps_s(REAL_LOG)
    for s in stamps:
        timeline.advance(s)
    assert timeline.now_s == pytest.approx(max(stamps) - stamps[0], abs=1e-6)
    assert timeline.jumps == [] and timeline.late_records > 100
    summary = replay(REAL_LOG, ServiceConfig(o_min_m=1, o_max_m=100, flows=((1, 5),)),
                     fast=True)
    assert summary.live == [1, 2, 3, 4, 5]
    assert summary.links == 10  # five vehicles 7 to 26 m apart: every pair linked


# --- forward jumps: the same rule for both replays ------------------------------------------

def jump_log(path, kind):
    """Two seconds of the swarm at 5 Hz with a forward jump in the middle: one record whose
    timestamp has a flipped byte (+3137 s), or a second log from a year later appended."""
    rows = sorted(r for s in LAYOUT for r in records(s, 0, 2))
    half = len(rows) // 2
    if kind == "flipped":
        t_us, packet = rows[half]
        rows[half] = (t_us + 3137 * 1_000_000, packet)
    else:
        year_us = 365 * 24 * 3600 * 1_000_000
        rows = rows[:half] + [(t + year_us, p) for t, p in rows[half:]]
    with TlogWriter(path, autoflush=False) as log:
        for t_us, packet in rows:
            log.write(packet, t_us)
    return path, len(rows)


@pytest.mark.parametrize("kind", ["flipped", "joined"])
def test_in_process_replay_does_not_sleep_through_a_jump(tmp_path, kind):
    log, _ = jump_log(tmp_path / "jump.tlog", kind)
    clock = [0.0]

    def sleep(s):
        clock[0] += s

    summary = replay(log, ServiceConfig(origin=FRAME), speed=10, sleep=sleep,
                     monotonic=lambda: clock[0])
    assert clock[0] < 1.0  # the log spans 2 s: 0.2 s at --speed 10
    assert any("jumped" in w for w in summary.warnings)


@pytest.mark.loopback
@pytest.mark.parametrize("kind, speed", [("flipped", "10"), ("joined", "1000")])
def test_replay_to_a_real_serve_does_not_sleep_through_a_jump(tmp_path, kind, speed):
    """A flipped timestamp byte stalled ``--speed 10`` for about 314 s, two logs a year
    apart at ``--speed 1000`` would sleep about 9 h: ``--to`` now paces on the replay's
    timeline, and every packet still reaches the service."""
    log, n = jump_log(tmp_path / "jump.tlog", kind)
    port = free_udp_port()
    serve = Serve("--listen", f"udpin:127.0.0.1:{port}", "--origin", "47,8,100",
                  "--status", "0.25")

    async def body():
        await until(lambda: serve.find("listening on"), WAIT_S, "the service")
        started = time.monotonic()
        proc = await asyncio.to_thread(
            subprocess.run, [sys.executable, "-m", "mavroute.cli", "replay", str(log), "--to",
                             f"udpout:127.0.0.1:{port}", "--speed", speed, "--json"],
            capture_output=True, text=True, timeout=WAIT_S * 3)
        took_s = time.monotonic() - started
        assert proc.returncode == 0, proc.stderr
        out = json.loads(proc.stdout)
        assert out["sent"] == n and out["clock_jumps"] >= 1
        assert took_s < WAIT_S  # python start-up and the 2 s log at speed 10 at most
        await until(lambda: serve.find(rf"rx {n} datagrams"), WAIT_S, f"rx {n} datagrams")

    try:
        asyncio.run(asyncio.wait_for(body(), 6 * WAIT_S))
    finally:
        code = serve.stop()
    assert code == 0, serve.text()
