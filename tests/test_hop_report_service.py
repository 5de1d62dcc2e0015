"""ROUTE_HOP_REPORT (61505) into a real ``mavroute serve`` over loopback.

A real service runs as a subprocess (``--http``); fake UAVs on their own sockets send their
fixes and QUEUE_STATUS, then UAV 3, the model's relay of flow 1 -> 5 (1-3-4-5), reports that
its hops to 4 take 2 ms. The model never hears it from QUEUE_STATUS (3 keeps saying 1 packet;
2 ms is about 32 packets ahead, within the slack a queue may move between two QUEUE_STATUS,
docs/TRUST.md): only the measured delays move the route, in both learning modes. /api/state
shows the measured link, the counted reports and the counted drops of bad reports.
"""

from __future__ import annotations

import json
import socket
import time

import pytest

from mavroute.link.codec import Codec
from mavroute.link.events import HopReport
from fakes import wait_until as until
from fakes import HopSwarm as Swarm
from fakes import api_state, stamp_usec, start_serve_http

WAIT_S = 20.0


def start_serve(*args):
    """Serve with a probation of two of the swarm's fixes (its own 2 s is tested in
    test_trust_reports.py)."""
    return start_serve_http("--flow", "1:5", "--node-timeout", "30", "--status", "0",
                            "--probation", "0.2", *args)


@pytest.mark.parametrize("learning", ["model", "online"])
def test_measured_hop_delays_move_a_real_services_route(learning):
    proc, udp, http = start_serve("--learning", learning)
    swarm = Swarm(udp)
    swarm.start()
    try:
        until(lambda: swarm.chain(1, 5) == [1, 3, 4, 5], "the model's route 1-3-4-5")
        state = api_state(http)
        assert state["learning"] == learning and state["measured"] == []
        for _ in range(40):  # UAV 3: each packet for 5 took 2 ms to reach 4
            swarm.send(3, HopReport(3, 1, stamp_usec(), 2_000, 5, 4, 0))
            time.sleep(0.01)
        until(lambda: swarm.chain(1, 5) == [1, 2, 4, 5], "the route round the slow hop")
        state = api_state(http)
        (link,) = [m for m in state["measured"] if (m["from"], m["to"]) == (3, 4)]
        assert link["samples"] == 40 and link["fresh"] and link["lost"] == 0
        assert link["delay_s"] == pytest.approx(0.002)
        assert state["counters"]["hop_reports"] == 40
        assert next(n for n in state["nodes"] if n["id"] == 3)["queue_packets"] == 1
        (flow,) = state["flows"]
        assert flow["path"] == [1, 2, 4, 5]
    finally:
        swarm.stop.set()
        swarm.join(5)
        proc.terminate()
        proc.wait(10)


def test_bad_hop_reports_are_counted_drops_of_a_real_service():
    proc, udp, http = start_serve()
    swarm = Swarm(udp)
    swarm.start()
    try:
        until(lambda: swarm.chain(1, 5) == [1, 3, 4, 5], "the model's route")
        intruder = Codec(99, 1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(intruder.encode(HopReport(99, 1, stamp_usec(), 100, 5, 4, 0)), udp)
        bad = [
            HopReport(3, 1, stamp_usec(), 100, 5, 6, 0),           # 6 is out of 3's range
            HopReport(3, 1, stamp_usec(), 100, 5, 245, 0),         # the service is no UAV
            HopReport(3, 1, stamp_usec(), 100, 3, 4, 0),           # a packet for itself
            HopReport(3, 1, stamp_usec(), 4_000_000_000, 5, 4, 0),  # 67 minutes on one hop
            HopReport(3, 1, stamp_usec(), 0, 5, 4, 7),             # lost is 0 or 1: the codec's
            HopReport(3, 1, stamp_usec() - 3_600_000_000, 100, 5, 4, 0),  # an hour old
            HopReport(3, 1, stamp_usec(), 100, 5, 4, 0),           # good
        ]
        for report in bad:
            swarm.send(3, report)
        expected = {"hop_unknown_uav": 1, "hop_not_neighbour": 2, "hop_bad_destination": 1,
                    "hop_absurd_delay": 1, "impossible_value": 1, "hop_time_off": 1}
        try:
            until(lambda: all(api_state(http)["drops"].get(k) == v for k, v in expected.items())
                  and api_state(http)["counters"].get("hop_reports") == 1, "the counted drops")
        except AssertionError:
            state = api_state(http)
            raise AssertionError(f"drops {state['drops']}, {state['counters']}") from None
        assert proc.poll() is None  # still serving
        assert swarm.chain(1, 5) == [1, 3, 4, 5]  # one 100 us sample moves nothing
    finally:
        swarm.stop.set()
        swarm.join(5)
        proc.terminate()
        proc.wait(10)


@pytest.mark.parametrize("argv, reason", [
    (["--explore", "0.1"], "--explore 0.1 needs --learning online"),
    (["--learning", "online", "--explore", "1.5"],
     "--explore: expected a number in [0, 1], got 1.5"),
    (["--learning", "psychic"], "invalid choice: 'psychic'"),
])
def test_serve_refuses_learning_flags_that_make_no_sense(capsys, argv, reason):
    from mavroute import cli

    try:
        code = cli.main(["serve", "--listen", "udpin:127.0.0.1:0", *argv])
    except SystemExit as exc:  # argparse's own refusals
        code = exc.code
    assert code == 2
    assert reason in capsys.readouterr().err


def test_an_online_service_restarted_on_its_state_dir_keeps_what_it_learned(tmp_path):
    state_dir = str(tmp_path / "state")
    proc, udp, http = start_serve("--learning", "online", "--state-dir", state_dir)
    swarm = Swarm(udp)
    swarm.start()
    try:
        until(lambda: swarm.chain(1, 5) == [1, 3, 4, 5], "the model's route 1-3-4-5")
        for _ in range(40):  # as above: UAV 3's hops to 4 take 2 ms
            swarm.send(3, HopReport(3, 1, stamp_usec(), 2_000, 5, 4, 0))
            time.sleep(0.01)
        until(lambda: swarm.chain(1, 5) == [1, 2, 4, 5], "the route round the slow hop")
    finally:
        swarm.stop.set()
        swarm.join(5)
        proc.terminate()  # SIGTERM: the last save writes the Q-tables
        assert proc.wait(10) == 0
    q_index = json.loads((tmp_path / "state" / "q.json").read_text())
    assert [t["algorithm"] for t in q_index["tables"].values()] == ["online"]
    # a new service on the same directory, and not one report more: the learned values
    # alone keep flow 1 -> 5 off UAV 3 (the model alone would route it over 3 again)
    proc, udp, http = start_serve("--learning", "online", "--state-dir", state_dir)
    swarm = Swarm(udp)
    swarm.start()
    try:
        until(lambda: swarm.chain(1, 5) is not None, "a route after the restart")
        assert swarm.chain(1, 5) == [1, 2, 4, 5]
        state = api_state(http)
        assert state["measured"] == [] and state["counters"].get("hop_reports", 0) == 0
    finally:
        swarm.stop.set()
        swarm.join(5)
        proc.terminate()
        proc.wait(10)
    # the model mode refuses the online tables (and says so), and routes from the model
    proc, udp, http = start_serve("--state-dir", state_dir)
    swarm = Swarm(udp)
    swarm.start()
    try:
        until(lambda: swarm.chain(1, 5) == [1, 3, 4, 5], "the model's route again")
    finally:
        swarm.stop.set()
        swarm.join(5)
        proc.terminate()
        proc.wait(10)
