"""A UAV on a route that lost its entry asks with ROUTE_FLOW and gets it back at once, from a
real ``mavroute serve`` over loopback.

Fake UAVs (fixes and QUEUE_STATUS from their own sockets) let the service route 1 -> 5; then
relay 3 forgets what it was pushed (a lost push, a restarted autopilot) and sends ROUTE_FLOW
add (3, 5), as a UAV does when a packet for 5 finds no entry. The service answers with 3's
entry long before any refresh (``--refresh 60``) and counts it in ``flow_resends``.
"""

from __future__ import annotations

import time

from fakes import HopSwarm as Swarm
from fakes import api_state, start_serve_http
from fakes import wait_until as until

from mavroute.link.events import ACTION_ADD, FlowRequest


def test_a_relay_that_asks_for_a_flow_gets_its_entry_again_at_once():
    proc, udp, http = start_serve_http("--flow", "1:5", "--node-timeout", "30", "--status", "0",
                                       "--probation", "0.2", "--refresh", "60")
    swarm = Swarm(udp)
    swarm.start()
    try:
        until(lambda: swarm.chain(1, 5) == [1, 3, 4, 5], "the model's route 1-3-4-5")
        time.sleep(1.0)  # the new entries' repeats are over
        with swarm.lock:
            before = swarm.routes[3].pop(5)
        swarm.send(3, FlowRequest(3, 1, 3, 5, ACTION_ADD))
        asked = time.monotonic()
        until(lambda: 5 in swarm.routes[3], "3's entry for 5 again", timeout_s=5.0)
        assert time.monotonic() - asked < 2.0
        again = swarm.routes[3][5]
        assert (again.next_hop, again.route_version) == (before.next_hop, before.route_version)
        state = api_state(http)
        assert state["counters"]["flow_resends"] == 1
        assert [f["path"] for f in state["flows"] if (f["source"], f["destination"]) == (1, 5)] \
            == [[1, 3, 4, 5]]
    finally:
        swarm.stop.set()
        swarm.join(5)
        proc.terminate()
        proc.wait(10)
