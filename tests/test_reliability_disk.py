"""Disk faults (issue 9 items 12, 13, 14): a full disk never stops routing, an ACK never
promises what is not on disk, and the state directory is written only where things changed.

Against a real ``mavroute serve`` over loopback where the fault was seen there, and against
an in-process service with a failing store otherwise.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import stat
import subprocess
import time

import numpy as np
import pytest
from fakes import (
    GCS,
    LAYOUT,
    FakeUAV,
    Harness,
    Serve,
    chains,
    free_udp_port,
    keep_reporting,
    optimum,
    until,
)
from fakes import SERVE_WAIT_S as WAIT_S

from mavroute.link.events import ACCEPTED, AttackNotice
from mavroute import state as state_module
from mavroute.service import Q_SAVE_BYTES_PER_S
from mavroute.state import STATE_FILE, StateStore

pytestmark = pytest.mark.loopback


async def _swarm(port):
    uavs = {s: await FakeUAV(s).connect(("127.0.0.1", port)) for s in LAYOUT}
    gcs = await FakeUAV(GCS, compid=190).connect(("127.0.0.1", port))
    return uavs, gcs


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full here")
def test_serve_with_tlog_on_a_full_disk_routes_acks_and_exits_0(start_serve):
    port = free_udp_port()
    serve = start_serve("--listen", f"udpin:127.0.0.1:{port}", "--origin", "47,8,100", "--flow",
                  "1:5", "--debounce", "0.05", "--status", "0.5", "--tlog", "/dev/full",
                  "--probation", "0.2")  # two of the swarm's fixes

    async def body():
        uavs, gcs = await _swarm(port)
        stop = asyncio.Event()
        attacked = set()

        reporter = asyncio.create_task(keep_reporting(uavs, attacked, stop))  # the attacked fall silent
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


def _mount_small_tmpfs(where, size="64k"):
    """Mount a tmpfs of ``size`` at ``where``; the reason when that cannot be done here."""
    if os.geteuid() != 0:
        return "needs root to mount a small tmpfs"
    where.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        return f"cannot mount a tmpfs here: {proc.stderr.strip()}"
    return None


def test_serve_on_a_state_dir_too_small_for_the_q_tables_keeps_the_attack_across_kill_9(
        tmp_path):
    """A 64 KB tmpfs holds state.json but no Q-table (254 x 254 doubles): the ACK still
    promises the attack is on disk, and a restart after kill -9 routes around it."""
    state_dir = tmp_path / "small"
    why = _mount_small_tmpfs(state_dir)
    if why:
        pytest.skip(why)
    try:
        _kill_9_on_a_small_disk(state_dir)
    finally:
        subprocess.run(["umount", str(state_dir)], check=False)


def _kill_9_on_a_small_disk(state_dir):
    port = free_udp_port()
    command = ("--listen", f"udpin:127.0.0.1:{port}", "--origin", "47,8,100", "--flow", "1:5",
               "--state-dir", str(state_dir), "--debounce", "0.05", "--status", "0.5",
               "--probation", "0.2")  # two of the swarm's fixes
    recovered = optimum(1, 5, attacked=[3])

    async def body():
        uavs, gcs = await _swarm(port)
        stop = asyncio.Event()
        attacked = set()

        reporter = asyncio.create_task(keep_reporting(uavs, attacked, stop))  # the attacked fall silent
        first = Serve(*command)
        try:
            await until(lambda: first.find("listening on"), WAIT_S, "the first service")
            await until(lambda: chains(uavs, [(1, 5)])[(1, 5)] == optimum(1, 5), WAIT_S,
                        "the first route")
            # the first Q-table meets the full disk (within q_save_interval_s of the route)
            await until(lambda: first.find(r"cannot save the (Q-tables|state)"), WAIT_S,
                        "the Q write refused by the full disk")
            gcs.send(AttackNotice(GCS, 190, 0, 42, 3, 1))
            attacked.add(3)
            await until(lambda: gcs.acks(), WAIT_S, "the ACK")
            assert gcs.acks()[0].result == ACCEPTED
            assert json.loads((state_dir / STATE_FILE).read_text())["router"]["swarm"][
                "attacked"] == [3]
            await until(lambda: chains(uavs, [(1, 5)])[(1, 5)] == recovered, WAIT_S,
                        "the recovered route")
        finally:
            killed = first.stop(signal.SIGKILL)
        assert killed == -signal.SIGKILL
        assert not [p.name for p in state_dir.iterdir() if p.name.endswith(".tmp")]
        for uav in uavs.values():
            uav.routes.clear()
        second = Serve(*command)
        try:
            await until(lambda: second.find("state restored from"), WAIT_S, "the restore")
            assert second.find(r"attacked \[3\]"), second.text()
            await until(lambda: chains(uavs, [(1, 5)])[(1, 5)] == recovered, WAIT_S,
                        "the route around 3 after the restart")
        finally:
            code = second.stop(signal.SIGTERM)
            stop.set()
            await reporter
            for u in [*uavs.values(), gcs]:
                u.close()
        return first.text(), second.text(), code

    first_log, second_log, code = asyncio.run(asyncio.wait_for(body(), 8 * WAIT_S))
    assert code == 0, second_log
    assert "Traceback" not in first_log + second_log


# --- item 14: write only what changed, at a bounded rate -------------------------------------

FLAP_FLOWS = ((1, 5), (7, 4), (6, 3), (5, 2), (2, 7), (4, 1))


def test_a_flapping_link_writes_the_q_tables_at_a_bounded_rate(tmp_path, monkeypatch):
    """Six destinations, UAV 6 flying out of range and back every 0.25 s: every flap is a
    recompute that changes every Q-table, yet the bytes fsynced stay within the Q write rate
    (one 254 x 254 table is 516 KB; rewriting them all each Q interval is 15 MB/s here)."""
    synced = [0]
    real_fsync = os.fsync

    def counting_fsync(fd):
        st = os.fstat(fd)
        if stat.S_ISREG(st.st_mode):
            synced[0] += st.st_size
        return real_fsync(fd)

    monkeypatch.setattr(state_module.os, "fsync", counting_fsync)
    table_bytes = 254 * 254 * 8

    async def body():
        async with Harness(flows=FLAP_FLOWS, state_dir=tmp_path, q_save_interval_s=0.2,
                           max_speed_mps=None) as h:
            await h.fly()
            await until(lambda: all(f.computed for f in h.service.router.flows.values()),
                        what="the first routes")
            start_bytes, started = synced[0], time.monotonic()
            version = h.service.router.route_version
            far = False
            while time.monotonic() - started < 3.0:
                far = not far
                h.uavs[6].report(xyz=(0, 3000, 100) if far else None)
                for sysid, uav in h.uavs.items():
                    if sysid != 6:
                        uav.report()
                await asyncio.sleep(0.25)
            elapsed = time.monotonic() - started
            flapped = h.service.router.route_version - version
            written = synced[0] - start_bytes
            router = h.service.router
            return flapped, written, elapsed, router

    flapped, written, elapsed, router = asyncio.run(asyncio.wait_for(body(), 60))
    assert flapped >= 4, "the link did not flap"
    bound = Q_SAVE_BYTES_PER_S * (elapsed + 0.2) + 2 * table_bytes + (256 << 10)
    print(f"{flapped} recomputes in {elapsed:.1f} s: {written / 1e6:.1f} MB fsynced "
          f"(bound {bound / 1e6:.1f} MB)")
    assert written <= bound
    # stop wrote every table that was still waiting: the disk has the final Q-tables
    store = StateStore(tmp_path)
    q = store.load()["q"]
    store.close()
    assert sorted(q) == router.q_destinations()
    for dest in q:
        np.testing.assert_array_equal(q[dest]["values"], router.q_table(dest).values)
