"""Clocks (issue 9 item 6): every timer runs on a monotonic clock, the wall clock only stamps.

A wall clock stepped back an hour (NTP, an operator, a bad RTC) must not freeze routing, and
a replayed log whose timestamps jump (one flipped byte) must not freeze the rest of the log.
"""

from __future__ import annotations

import asyncio
import time

from fakes import FRAME, GCS, LAYOUT, Harness, SteppedWall, optimum, run, until

from mavroute.control.engine import ServiceConfig
from mavroute.link.codec import Codec
from mavroute.link.events import ACCEPTED, AttackNotice, Heartbeat, PositionReport, QueueReport
from mavroute.link.tlog import TlogWriter
from mavroute.replay import replay

HOUR_S = 3600.0


def test_a_wall_clock_stepped_back_an_hour_moves_no_timer_and_routing_goes_on():
    wall = SteppedWall()

    async def body():
        async with Harness(wall=wall, flows=((1, 5),), node_timeout_s=2.0) as h:
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            wall.step_s = -HOUR_S
            for uav in h.uavs.values():  # fresh fixes, same place: a 0 m jump
                uav.report()
            await until(lambda: h.service.counters["datagrams_in"] >= 4 * len(LAYOUT),
                        what="the fixes after the step")
            assert h.service.drops()["too_fast"] == 0
            version = h.service.router.route_version
            gcs = await h.ground()
            gcs.send(AttackNotice(GCS, 190, int(wall() * 1e6), 11, 3, 1))
            await until(lambda: gcs.acks(), what="the ACK")
            assert [a.result for a in gcs.acks()] == [ACCEPTED]
            recovered = optimum(1, 5, attacked=[3])
            await h.until_chain(1, 5, recovered)  # the debounce and the recompute ran
            route = h.uavs[1].routes[5]
            assert route.route_version > version
            # the stamp is the stepped wall clock's, not the monotonic one's
            assert abs(route.time_usec / 1e6 - wall()) < 30
            # a node timeout still fires: 2 goes silent, the others keep reporting
            deadline = time.monotonic() + 20
            while 2 in h.service.router.nodes.live_sysids(h.service.clock()):
                assert time.monotonic() < deadline, "UAV 2 never timed out"
                for sysid, uav in h.uavs.items():
                    if sysid != 2:
                        uav.report()
                await asyncio.sleep(0.2)

    run(body())


# --- replay: a record that jumps in time ------------------------------------------------

T0_USEC = 1_700_000_000_000_000


def write_log(path, jump_at=None, jump_usec=0, seconds=12, rate_hz=2):
    """A log of the LAYOUT swarm reporting at ``rate_hz`` for ``seconds``; with ``jump_at``,
    the record of that index is stamped ``jump_usec`` off (a flipped timestamp byte)."""
    codecs = {s: Codec(s, 1) for s in LAYOUT}
    k = 0
    with TlogWriter(path, autoflush=False) as log:
        for step in range(seconds * rate_hz):
            t = T0_USEC + step * 1_000_000 // rate_hz
            for sysid, xyz in LAYOUT.items():
                lat, lon, alt = FRAME.to_geodetic(*xyz)
                for event in (Heartbeat(sysid, 1, 2, 3),
                              PositionReport(sysid, 1, 0, lat, lon, alt),
                              QueueReport(sysid, 1, 3, 512)):
                    stamp = t + (jump_usec if k == jump_at else 0)
                    log.write(codecs[sysid].encode(event), stamp)
                    k += 1
    return k


def replay_config():
    return ServiceConfig(origin=FRAME, flows=((1, 5), (7, 4)), debounce_s=0.05,
                         node_timeout_s=5.0)


def test_replay_of_a_log_with_one_record_4295_s_in_the_future_routes_the_rest(tmp_path):
    clean, flipped = tmp_path / "clean.tlog", tmp_path / "flipped.tlog"
    n = write_log(clean)
    # bit 32 of one early stamp flipped (before the first route): 4,295 s in the future
    assert n > 100
    write_log(flipped, jump_at=10, jump_usec=1 << 32)
    good = replay(clean, replay_config(), fast=True)
    bad = replay(flipped, replay_config(), fast=True)
    assert good.links > 0
    assert bad.links == good.links
    assert [f["path"] for f in bad.flows] == [f["path"] for f in good.flows]
    assert all(f["reachable"] for f in bad.flows)
    assert any("jump" in w for w in bad.warnings), bad.warnings
    assert not any("jump" in w for w in good.warnings)


def test_replay_of_a_log_stepped_back_an_hour_routes_the_rest(tmp_path):
    log = tmp_path / "back.tlog"
    n = write_log(log, seconds=6)
    codecs = {s: Codec(s, 1) for s in LAYOUT}
    with TlogWriter(log, append=True) as out:  # the rest of the log an hour earlier
        for step in range(12):
            t = T0_USEC + 6_000_000 - int(HOUR_S * 1e6) + step * 500_000
            for sysid, xyz in LAYOUT.items():
                lat, lon, alt = FRAME.to_geodetic(*xyz)
                out.write(codecs[sysid].encode(PositionReport(sysid, 1, 0, lat, lon, alt)), t)
    summary = replay(log, replay_config(), fast=True)
    assert n > 0 and summary.links > 0
    assert all(f["reachable"] for f in summary.flows), summary.flows
    assert summary.dropped.get("too_fast", 0) == 0
    assert any("jump" in w for w in summary.warnings), summary.warnings


# --- the engine: route stamps in wall time, timers in engine time ----------------------------


def test_the_engine_stamps_routes_with_the_wall_clock_and_keeps_a_refresh_stamp_stable():
    from mavroute.control.engine import Engine
    from mavroute.link.events import RouteUpdate

    wall = [T0_USEC / 1e6]
    engine = Engine(ServiceConfig(origin=FRAME, flows=((1, 5),), debounce_s=0.05),
                    clock=lambda: wall[0])
    for sysid, xyz in LAYOUT.items():
        codec = Codec(sysid, 1)
        lat, lon, alt = FRAME.to_geodetic(*xyz)
        engine.receive(codec.encode(PositionReport(sysid, 1, 0, lat, lon, alt)), ("uav", sysid),
                       100.0)
    out = engine.recompute_now(100.0)  # engine time 100 s: a monotonic clock's reading
    assert out.messages

    def stamps(now):
        return {d.messages[0].event.time_usec for d in engine.datagrams(out.messages, now)
                if isinstance(d.messages[0].event, RouteUpdate)}

    assert stamps(100.0) == {T0_USEC}  # the wall clock's reading when the route was made
    wall[0] += 0.25  # drift smaller than WALL_STEP_S: the same stamp on a re-send
    assert stamps(100.0) == {T0_USEC}
    wall[0] -= HOUR_S  # the wall clock stepped back an hour
    assert stamps(100.0) == {T0_USEC + 250_000 - int(HOUR_S * 1e6)}
