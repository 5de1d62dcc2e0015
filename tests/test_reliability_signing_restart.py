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

import pytest
from fakes import FRAME, GCS, KEY, FakeUAV, free_udp_port, until
from fakes import SERVE_WAIT_S as WAIT_S

from mavroute.link.events import FlowRequest, PositionReport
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
