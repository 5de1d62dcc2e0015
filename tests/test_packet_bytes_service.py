"""A UAV's packet length (QUEUE_STATUS packet_bytes) into a real ``mavroute serve`` over
loopback.

Fake UAVs on their own sockets send fixes and QUEUE_STATUS; flow 1 -> 5 runs 1-3-4-5 while
relay 3 is idle and its packets are 512 B. When 3 says its packets are 51,200 B (still idle),
its own transmission costs 100 times more (``--cost-model own_transmission``, the default)
and the route goes round it, 1-2-4-5, though relay 2 has 5 packets of 512 B queued; when 3
stops giving a length (0, "not given"), the service's l_p prices it again and the route
comes back. /api/state shows each UAV's packet length beside its queue.
"""

from __future__ import annotations

from fakes import HopSwarm as Swarm
from fakes import api_state, start_serve_http
from fakes import wait_until as until


def node(state, sysid):
    return next(n for n in state["nodes"] if n["id"] == sysid)


def test_a_relays_own_packet_is_priced_at_the_length_it_reports():
    proc, udp, http = start_serve_http("--flow", "1:5", "--node-timeout", "30", "--status",
                                       "0", "--probation", "0.2", "--algorithm", "dijkstra")
    swarm = Swarm(udp, queues={1: 3, 2: 5, 3: 0, 4: 3, 5: 3, 6: 3, 7: 3})
    try:
        with swarm:
            until(lambda: swarm.chain(1, 5) == [1, 3, 4, 5], "the route over idle relay 3")
            swarm.packet_bytes[3] = 51_200
            until(lambda: swarm.chain(1, 5) == [1, 2, 4, 5], "the route round 3's long packet")
            state = api_state(http)
            assert (node(state, 3)["queue_packets"], node(state, 3)["packet_bytes"]) == \
                (0, 51_200)
            assert (node(state, 2)["queue_packets"], node(state, 2)["packet_bytes"]) == (5, 512)
            swarm.packet_bytes[3] = 0  # not given: the service's l_p, 512 B
            until(lambda: swarm.chain(1, 5) == [1, 3, 4, 5], "the route back over 3")
            assert node(api_state(http), 3)["packet_bytes"] == 512
    finally:
        proc.terminate()
        proc.wait(10)
