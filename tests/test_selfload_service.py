"""``serve --self-load`` in a real ``mavroute serve`` over loopback.

Two sources 1 and 5 send to 4 over relay 6, each at 70 packets of 51,200 bytes a second
(about 0.44 of a relay's radio time at 350 m), and every UAV reports each hop it forwards
(ROUTE_HOP_REPORT, honest delays). Relay 6 then falls silent: both flows lose their path and
are recomputed together. Relays 2 and 3 are twins beside it, 2 a little nearer both sources.
With ``--self-load off`` (the paper's eq. (5) on the reported queues, all 0) both flows take
2, whose radio the two would fill to 0.88; by default the second flow is priced on the load
the first will put on 2 and takes 3. Dijkstra learns (``--algorithm dijkstra``), so the
herd is not down to a learner's gap.
"""

from __future__ import annotations

import threading
import time

import pytest

from fakes import wait_until as until
from fakes import HopSwarm, api_state, serve_http
from mavroute.channel import SPEED_OF_LIGHT_M_S, shannon_rate_bps
from mavroute.link.events import HopReport

pytestmark = pytest.mark.loopback

TWINS = {1: (0.0, 0.0, 100.0), 5: (0.0, 20.0, 100.0), 6: (350.0, 5.0, 100.0),
         2: (350.0, 40.0, 100.0), 3: (350.0, -90.0, 100.0), 4: (700.0, 0.0, 100.0)}
"""1-5 is under O_min (30 m) and 1-4 over O_max (500 m): no links; 6 is nearest the line."""
PACKET_BYTES = 51_200
FLOW_PPS = 70.0
FLOWS = ((1, 4), (5, 4))


def honest_delay_us(a, b) -> int:
    """An idle hop a -> b: propagation and the packet's own transmission."""
    d = sum((x - y) ** 2 for x, y in zip(TWINS[a], TWINS[b])) ** 0.5
    return int((d / SPEED_OF_LIGHT_M_S + PACKET_BYTES * 8 / shannon_rate_bps(d)) * 1e6) + 1


def forward(swarm: HopSwarm, stop: threading.Event) -> None:
    """Every hop of each flow's pushed chain reports FLOW_PPS forwarded packets a second."""
    period = 1.0 / FLOW_PPS
    while not stop.is_set():
        for flow in FLOWS:
            chain = swarm.chain(*flow)
            if chain is None or chain[-1] != flow[1]:
                continue
            for a, b in zip(chain[:-1], chain[1:]):
                if a in swarm.layout:
                    swarm.send(a, HopReport(a, 1, 0, honest_delay_us(a, b), flow[1], b, 0))
        time.sleep(period)


@pytest.mark.parametrize("self_load", ["mm1", "off"])
def test_two_flows_that_lose_their_relay_split_over_the_twins_priced_on_their_own_load(
        self_load):
    serve = serve_http("--flow", "1:4", "--flow", "5:4", "--node-timeout", "1",
                       "--status", "0", "--probation", "0.2", "--paths", "1",
                       "--algorithm", "dijkstra", "--self-load", self_load)
    swarm = HopSwarm(serve.address, layout=dict(TWINS), queues={s: 0 for s in TWINS})
    swarm.packet_bytes = {s: PACKET_BYTES for s in TWINS}
    stop = threading.Event()
    reporter = threading.Thread(target=forward, args=(swarm, stop), daemon=True)
    swarm.start()
    reporter.start()
    try:
        until(lambda: swarm.chain(1, 4) == [1, 6, 4] and swarm.chain(5, 4) == [5, 6, 4],
              "both flows over relay 6")
        time.sleep(2.0)  # a second and more of forwarded rates
        swarm.layout = {s: xyz for s, xyz in TWINS.items() if s != 6}  # 6 falls silent
        relays = until(lambda: (c1 := swarm.chain(1, 4)) and (c5 := swarm.chain(5, 4))
                       and 6 not in c1 and 6 not in c5 and (c1[1], c5[1]),
                       "both flows off relay 6")
        time.sleep(1.0)  # what the service settles on
        relays = (swarm.chain(1, 4)[1], swarm.chain(5, 4)[1])
        if self_load == "off":
            assert relays == (2, 2)  # the herd: both on the nearer twin
        else:
            assert sorted(relays) == [2, 3]
        state = api_state(serve.http)
        assert state["counters"]["hop_reports"] > 100
        assert state["self_load"] == self_load
        rates = {(r["from"], r["to"], r["destination"]): r["rate_pps"]
                 for r in state["forwarded"]}
        assert 30 < rates[(relays[0], 4, 4)] <= 2 * FLOW_PPS  # the flows' rates, as reported
        assert not any(k.startswith("rate_") for k in state["drops"])
        assert serve.proc.poll() is None
    finally:
        stop.set()
        swarm.stop.set()
        reporter.join(5)
        swarm.join(5)
        serve.stop()
