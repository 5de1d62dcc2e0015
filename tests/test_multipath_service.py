"""Load-aware multipath (``serve --paths``) in a real ``mavroute serve`` over loopback.

A diamond 1-{2,3}-4, flow 1 -> 4, every hop about 397 m (so every link has the same rate t).
Relay 2 keeps 4 packets queued, relay 3 5, the source none: the learner's route is 1-2-4 (6t
against 7t). Then relay 2's QUEUE_STATUS grows to 6 packets: 1-2-4 costs 8t, more than 1-3-4
(7t) but by less than the drift band (20 %), so the route stays; its marginal delay (M/M/1:
1 + 7^2 against 1 + 6^2, in t) is a third more, so each weight step moves traffic to 3. When
2's queue drains back to 4, the weights return to 2.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time

import pytest

from fakes import wait_until as until
from fakes import HopSwarm, api_state, serve_http

pytestmark = pytest.mark.loopback

DIAMOND = {1: (0.0, 0.0, 100.0), 2: (300.0, 260.0, 100.0), 3: (300.0, -260.0, 100.0),
           4: (600.0, 0.0, 100.0)}  # 1-4 and 2-3 are over 500 m apart: no link
IDLE = {1: 0, 2: 4, 3: 5, 4: 0}
LOADED, DRAINED = 6, 4
"""Relay 2's queue when loaded and when drained."""
WAIT_S = 20.0


def split_of(swarm, uav, destination=4):
    """(next hops, weights) of ``uav``'s entry as the UAV decoded it, or None."""
    entry = swarm.routes[uav].get(destination)
    return None if entry is None else (entry.hops, entry.split)


@pytest.mark.parametrize("paths", ["2", "1"])
def test_a_growing_relay_queue_moves_traffic_to_the_other_relay_and_back(paths):
    serve = serve_http("--flow", "1:4", "--node-timeout", "30", "--status", "0",
                       "--paths", paths)
    swarm = HopSwarm(serve.address, layout=DIAMOND, queues=IDLE)
    swarm.start()
    try:
        until(lambda: swarm.chain(1, 4) == [1, 2, 4], "the learner's route 1-2-4")
        assert split_of(swarm, 1) == ((2,), (255,))
        first = swarm.routes[1][4].route_version
        swarm.queues[2] = LOADED
        if paths == "1":  # single path: nothing but the refresh comes, the route stays
            time.sleep(4.0)
            assert swarm.chain(1, 4) == [1, 2, 4] and split_of(swarm, 1) == ((2,), (255,))
            assert swarm.routes[1][4].route_version == first
            assert 4 not in swarm.routes[3]
            state = api_state(serve.http)
            assert state["paths"] == 1 and state["splits"]["4"]["1"] == [[2, 255]]
            return
        hops, weights = until(lambda: (s := split_of(swarm, 1)) and len(s[0]) == 2
                              and s[1][1] >= 32 and s, "two steps of traffic moved to 3")
        assert hops == (2, 3) and weights[0] + weights[1] == 255
        assert swarm.routes[1][4].next_hop == 2  # the learner's choice stays the primary
        assert swarm.chain(1, 4) == [1, 2, 4]
        assert split_of(swarm, 3) == ((4,), (255,))  # 3 got an entry before traffic came
        state = api_state(serve.http)
        assert state["paths"] == 2
        assert [h for h, _ in state["splits"]["4"]["1"]] == [2, 3]
        assert state["counters"]["rebalances"] >= 2
        status = subprocess.run(
            [sys.executable, "-m", "mavroute.cli", "status", "--http",
             serve.http.removeprefix("http://")], capture_output=True, text=True, timeout=30)
        assert status.returncode == 0 and re.search(r"1->2:\d+%\|3:\d+%", status.stdout)
        swarm.queues[2] = DRAINED
        until(lambda: split_of(swarm, 1) == ((2,), (255,)), "all traffic back on 2")
        assert swarm.routes[1][4].route_version != first
        state = api_state(serve.http)
        assert state["splits"]["4"]["1"] == [[2, 255]]
        assert serve.proc.poll() is None
    finally:
        swarm.stop.set()
        swarm.join(5)
        serve.stop()


def test_after_a_restart_the_learner_routes_on_the_costs_of_now_and_the_split_follows(tmp_path):
    from mavroute.link.events import route_version_older

    args = ("--flow", "1:4", "--node-timeout", "30", "--status", "0", "--state-dir",
            str(tmp_path))
    serve = serve_http(*args)
    swarm = HopSwarm(serve.address, layout=DIAMOND, queues=IDLE)
    swarm.start()
    try:
        until(lambda: swarm.chain(1, 4) == [1, 2, 4], "the learner's route 1-2-4")
        swarm.queues[2] = LOADED
        until(lambda: (s := split_of(swarm, 1)) and len(s[0]) == 2, "a split to 3")
        before = swarm.routes[1][4].route_version
        assert serve.stop() == 0
        serve = serve_http(*args)
        swarm.address = serve.address
        # weights are not saved: the restarted service routes on the costs of now, where
        # 1-3-4 (7t) is the least against 8t, at a version newer than any before
        entry = until(lambda: (e := swarm.routes[1].get(4)) and e.next_hop == 3 and e,
                      "the learner's route on the loaded costs")
        assert route_version_older(before, entry.route_version)
        assert split_of(swarm, 1) == ((3,), (255,))  # nothing to split: 3 is the least too
        swarm.queues[2] = DRAINED  # 1-2-4 is 6t again, 1-3-4 within the band: weights move
        until(lambda: split_of(swarm, 1)[0] == (3, 2), "traffic moving back to 2")
    finally:
        swarm.stop.set()
        swarm.join(5)
        serve.stop()
