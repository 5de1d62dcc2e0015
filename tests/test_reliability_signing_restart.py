"""The replay window after kill -9 (issue 9 item 9), against a real ``mavroute serve``.

Signing streams reach the disk only when the state changes, so a signed packet captured
after the last save used to be accepted after a restart, and with
``--require-signed-telemetry`` its sender took over the UAV's address. After a restore the
restart time is a floor for every stream: the capture is refused as ``replayed``, while the
genuine UAV, signing with its current clock, is heard again at once.
"""

from __future__ import annotations

import asyncio
import json
import signal
import time

import pytest
from fakes import FRAME, GCS, KEY, LAYOUT, FakeUAV, free_udp_port, keep_reporting, until
from fakes import SERVE_WAIT_S as WAIT_S

from mavroute.link.events import (ACCEPTED, ACTION_ADD, DUPLICATE, AttackNotice, FlowRequest,
                                  PositionReport)
from mavroute.state import STATE_FILE

pytestmark = pytest.mark.loopback

def saved_streams(state_dir) -> list:
    try:
        return json.loads((state_dir / STATE_FILE).read_text())["signing"]["streams"]
    except (OSError, ValueError, KeyError):
        return []


def test_a_packet_captured_after_the_last_save_is_refused_after_kill_9(start_serve, tmp_path):
    port = free_udp_port()
    key_file = tmp_path / "swarm.key"
    key_file.write_bytes(KEY)
    state_dir = tmp_path / "state"
    command = ("--listen", f"udpin:127.0.0.1:{port}", "--origin", "47,8,100",
               "--signing-key", str(key_file), "--require-signed-telemetry",
               "--state-dir", str(state_dir), "--status", "0.2")
    lat, lon, alt = FRAME.to_geodetic(300, 0, 100)

    def fix(uav):
        return PositionReport(8, 1, 0, lat, lon, alt)

    async def body():
        uav8 = await FakeUAV(8, KEY).connect(("127.0.0.1", port))
        gcs = await FakeUAV(GCS, KEY, compid=190).connect(("127.0.0.1", port))
        first = start_serve(*command)
        try:
            await until(lambda: first.last("listening on"), WAIT_S, "the first service")
            uav8.send(fix(uav8))
            await until(lambda: first.last(r"status: 1 uav live"), WAIT_S, "uav 8 heard")
            gcs.send(FlowRequest(GCS, 190, 1, 8, 1))  # a state change: the last save
            await until(lambda: any(s[0] == 8 for s in saved_streams(state_dir)), WAIT_S,
                        "uav 8's stream on disk")
            saved = {tuple(s[:3]): s[3] for s in saved_streams(state_dir)}[(8, 1, 0)]
            await asyncio.sleep(0.05)
            captured = uav8.codec.encode(fix(uav8))  # on the air after the save
            assert int.from_bytes(captured[-12:-6], "little") > saved
            uav8.endpoint.send(captured)
            await asyncio.sleep(0.2)
        finally:
            assert first.stop(signal.SIGKILL) == -signal.SIGKILL

        second = start_serve(*command)
        attacker = await FakeUAV(66).connect(("127.0.0.1", port))
        try:
            await until(lambda: second.last("state restored from"), WAIT_S, "the restore")
            await until(lambda: second.last("listening on"), WAIT_S, "the second service")
            attacker.endpoint.send(captured)
            await until(lambda: second.last(r"status: .*rx [1-9]"), WAIT_S, "the capture heard")
            await until(lambda: second.last(r"drops: .*replayed 1"), WAIT_S,
                        "the capture refused as replayed")
            assert second.last(r"status: 0 uavs live"), second.text()
            uav8.send(fix(uav8))  # the genuine UAV signs with its current clock
            await until(lambda: second.last(r"status: 1 uav live"), WAIT_S, "uav 8 heard again")
            assert second.last(r"drops: .*replayed 1"), second.text()
        finally:
            code = second.stop(signal.SIGTERM)
            for u in (uav8, gcs, attacker):
                u.close()
        assert code == 0, second.text()
        return first.text() + second.text()

    log = asyncio.run(asyncio.wait_for(body(), 6 * WAIT_S))
    assert "Traceback" not in log


@pytest.mark.parametrize("ahead_s", [10.0, 30.0])
def test_a_sender_whose_clock_runs_ahead_is_not_replayed_after_kill_9(start_serve, tmp_path,
                                                                       ahead_s):
    """A signed ground station 10 s or 30 s ahead: its attack, restore and flow removal,
    captured before a kill -9, were all accepted after the restart (the restart time was the
    only floor, and a sender may stamp up to 60 s ahead). Its lead is now saved before its
    packets are taken, so every capture is refused as replayed, and the attacked set and the
    flows stay as the last accepted notice left them."""
    port = free_udp_port()
    key_file = tmp_path / "swarm.key"
    key_file.write_bytes(KEY)
    state_dir = tmp_path / "state"
    command = ("--listen", f"udpin:127.0.0.1:{port}", "--origin", "47,8,100", "--flow", "1:5",
               "--signing-key", str(key_file), "--state-dir", str(state_dir), "--status", "0.2")

    def saved_router() -> dict:
        return json.loads((state_dir / STATE_FILE).read_text())["router"]

    async def body():
        uavs = {s: await FakeUAV(s).connect(("127.0.0.1", port)) for s in LAYOUT}
        gcs = await FakeUAV(GCS, KEY, compid=190,
                            clock=lambda: time.time() + ahead_s).connect(("127.0.0.1", port))
        stop = asyncio.Event()
        reporter = asyncio.create_task(keep_reporting(uavs, set(), stop))
        captured: list[bytes] = []

        async def until_acked(event, what):
            """Send ``event`` (the same bytes on each retry, as a notifier does) until ACKed."""
            packet = gcs.codec.encode(event)
            captured.append(packet)
            acks = len(gcs.acks())
            for _ in range(int(WAIT_S / 0.2)):
                gcs.endpoint.send(packet)
                await asyncio.sleep(0.2)
                if len(gcs.acks()) > acks:
                    return gcs.acks()[-1]
            raise AssertionError(f"no ACK for {what}")

        async def until_saved(predicate, what):
            await until(lambda: (state_dir / STATE_FILE).exists() and predicate(saved_router()),
                        WAIT_S, what)

        first = start_serve(*command)
        try:
            await until(lambda: first.last(r"status: 7 uavs live"), WAIT_S, "the swarm")
            ack = await until_acked(AttackNotice(GCS, 190, 0, 40, 3, 1), "attack on 3")
            assert ack.result == ACCEPTED
            packet = gcs.codec.encode(FlowRequest(GCS, 190, 7, 4, ACTION_ADD))
            captured.append(packet)
            for _ in range(3):
                gcs.endpoint.send(packet)
            await until_saved(lambda r: [7, 4] in r["flows"], "flow 7:4 added")
            assert (await until_acked(AttackNotice(GCS, 190, 0, 41, 3, 0), "restore 3")).result \
                == ACCEPTED
            assert (await until_acked(AttackNotice(GCS, 190, 0, 42, 5, 1), "attack on 5")).result \
                == ACCEPTED
            packet = gcs.codec.encode(FlowRequest(GCS, 190, 7, 4, 0))
            captured.append(packet)
            gcs.endpoint.send(packet)
            await until_saved(lambda r: [7, 4] not in r["flows"], "flow 7:4 removed")
            assert saved_router()["swarm"]["attacked"] == [5]
            # Retries, signed afresh as a notifier's are: accepted (DUPLICATE), nothing to
            # save, so their stamps are past the last save.
            for seq, target, state in ((40, 3, 1), (41, 3, 0), (42, 5, 1)):
                ack = await until_acked(AttackNotice(GCS, 190, 0, seq, target, state), "retry")
                assert ack.result == DUPLICATE
            packet = gcs.codec.encode(FlowRequest(GCS, 190, 7, 4, 0))
            captured.append(packet)
            gcs.endpoint.send(packet)
            await asyncio.sleep(0.2)
        finally:
            assert first.stop(signal.SIGKILL) == -signal.SIGKILL

        second = start_serve(*command)
        attacker = await FakeUAV(66).connect(("127.0.0.1", port))
        try:
            await until(lambda: second.last("listening on"), WAIT_S, "the second service")
            for packet in captured:  # every capture, in its order, from the attacker's socket
                attacker.endpoint.send(packet)
                await asyncio.sleep(0.05)
            await until(lambda: second.last(rf"drops: .*replayed {len(captured)}\b"), WAIT_S,
                        f"{len(captured)} captures refused as replayed")
            await asyncio.sleep(0.5)  # anything a capture changed would be routed by now
        finally:
            code = second.stop(signal.SIGTERM)  # the final save writes what it believes
            stop.set()
            await reporter
            for u in [*uavs.values(), gcs, attacker]:
                u.close()
        assert code == 0, second.text()
        router = saved_router()
        assert router["swarm"]["attacked"] == [5], second.text()
        assert [7, 4] not in router["flows"]
        assert "destroyed" not in second.text() and "restored (" not in second.text()
        return first.text() + second.text()

    log = asyncio.run(asyncio.wait_for(body(), 8 * WAIT_S))
    assert "Traceback" not in log
