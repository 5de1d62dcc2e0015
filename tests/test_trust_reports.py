"""Lying hop reports and invented UAVs against a real ``mavroute serve`` (docs/TRUST.md).

Every attack runs over loopback against a subprocess service (``--http``) and the swarm of
tests/fakes.py: flow 1 -> 5 goes 1-3-4-5 on the model, 1-2-4-5 is the way round UAV 3.
What the service must do is docs/TRUST.md's: a report is evidence, refused when physics says
it cannot be true, bounded by the reporter's own queue, trimmed away when it is one outlier;
a sysid that never was a configured UAV with a probation of fixes and telemetry relays
nothing; what reports taught the online learner goes back to the model's prior once they
stop.
"""

from __future__ import annotations

import math
import socket
import time

import pytest

from mavroute.channel import SPEED_OF_LIGHT_M_S
from mavroute.control.engine import ServiceConfig
from mavroute.control.measured import physics_floor_s
from mavroute.link.codec import Codec
from mavroute.link.events import HopReport, PositionReport
from fakes import wait_until as until
from fakes import FRAME, HopSwarm, api_state, stamp_usec, start_serve_http
from handplaced import LAYOUT

WAIT_S = 20.0

HONEST, AROUND = [1, 3, 4, 5], [1, 2, 4, 5]


PROBATION_S = "0.2"
"""The members' probation: two of the swarm's fixes (serve's own 2 s is the invented UAV's)."""


class Served:
    """A started service and its swarm, stopped on exit; ``probation`` None is serve's
    default."""

    def __init__(self, *args, probation=PROBATION_S):
        if probation is not None:
            args = ("--probation", probation, *args)
        self.proc, self.udp, self.http = start_serve(*args)
        self.swarm = HopSwarm(self.udp)
        self.swarm.start()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.swarm.stop.set()
        self.swarm.join(5)
        self.proc.terminate()
        self.proc.wait(10)

    def route(self):
        return self.swarm.chain(1, 5)

    def state(self):
        return api_state(self.http)

    def lie(self, sysid, next_hop, delay_us, count, lost=0, gap_s=0.01):
        """``sysid`` reports ``count`` hops towards 5 over ``next_hop``."""
        for _ in range(count):
            self.swarm.send(sysid, HopReport(sysid, 1, stamp_usec(), delay_us, 5, next_hop, lost))
            time.sleep(gap_s)


def hop_us(sender, next_hop, ahead):
    """The delay of a hop of the hand-placed swarm whose packet finds ``ahead`` packets
    queued: the truth of an honest report (``ahead`` -1: below the floor's own packet)."""
    d = math.dist(LAYOUT[sender], LAYOUT[next_hop])
    floor_s = physics_floor_s(d, ServiceConfig().network_params())
    return round((floor_s + ahead * (floor_s - d / SPEED_OF_LIGHT_M_S)) * 1e6)


def start_serve(*args):
    return start_serve_http("--flow", "1:5", "--node-timeout", "30", "--status", "0", *args)


def holds(predicate, for_s):
    """True when ``predicate`` holds at every look for ``for_s`` seconds."""
    deadline = time.monotonic() + for_s
    while time.monotonic() < deadline:
        if not predicate():
            return False
        time.sleep(0.05)
    return True


def intrude(udp, sysid, xyz, reports):
    """A socket that was never in the swarm: one fix as ``sysid`` at ``xyz``, then
    ``reports`` (HopReport) as it."""
    codec = Codec(sysid, 1)
    lat, lon, alt = FRAME.to_geodetic(*xyz)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.sendto(codec.encode(PositionReport(sysid, 1, 0, lat, lon, alt)), udp)
        time.sleep(0.1)
        for report in reports:
            sock.sendto(codec.encode(report), udp)
            time.sleep(0.05)


# --- an invented UAV -------------------------------------------------------------------

def test_an_invented_uav_with_one_fix_and_zero_delay_reports_never_relays():
    # sysid 200 at (450, 0): in range of 1 and of 5, so 1-200-5 would be a 2-hop route
    with Served(probation=None) as s:
        until(lambda: s.route() == HONEST, "the model's route")
        intrude(s.udp, 200, (450, 0, 100),
                [HopReport(200, 1, stamp_usec(), 0, 5, 5, 0) for _ in range(3)])
        # well past serve's probation (2 s): one fix and no telemetry never admit it
        assert holds(lambda: s.route() == HONEST, 4.0), f"route {s.route()}"
        state = s.state()
        (node,) = [n for n in state["nodes"] if n["id"] == 200]
        assert node["live"] and not node["admitted"]
        assert state["drops"].get("hop_not_admitted") == 3
        assert all(200 not in link for link in state["links"])


def test_a_sysid_outside_uavs_is_dropped_and_never_joins():
    with Served("--uavs", "1-7") as s:
        until(lambda: s.route() == HONEST, "the model's route")
        intrude(s.udp, 200, (450, 0, 100),
                [HopReport(200, 1, stamp_usec(), 0, 5, 5, 0) for _ in range(3)])
        until(lambda: s.state()["drops"].get("not_configured") == 1, "the counted fix")
        state = s.state()
        assert all(n["id"] != 200 for n in state["nodes"])
        assert state["drops"].get("hop_unknown_uav") == 3
        assert s.route() == HONEST


# --- a member that lies ----------------------------------------------------------------

@pytest.mark.parametrize("learning", ["model", "online"])
def test_zero_delay_reports_are_refused_and_cost_the_liar_its_weight(learning):
    # UAV 2 (off the route) says its hop to 4 takes 0 us: it would pull 1 -> 5 through it
    with Served("--learning", learning) as s:
        until(lambda: s.route() == HONEST, "the model's route")
        s.lie(2, 4, 0, 12)
        until(lambda: s.state()["drops"].get("hop_below_physics") == 12, "12 refusals")
        assert holds(lambda: s.route() == HONEST, 1.5), f"route {s.route()}"
        (liar,) = s.state()["trust"]
        assert liar["uav"] == 2 and liar["weight"] < 1
        assert liar["implausible"] == {"hop_below_physics": 12}
        assert "below propagation" in liar["reason"]


@pytest.mark.parametrize("learning", ["model", "online"])
def test_a_relay_reporting_9_9_s_is_bounded_by_its_queue_and_steers_only_while_it_lies(
        learning):
    # 3 says 1 packet in QUEUE_STATUS: its hop to 4 is priced at most 4 x 3 (the default
    # queue counts) + 32 packets ahead, 2.8 ms, not 9.9 s; the lie ends with its reports
    with Served("--learning", learning) as s:
        until(lambda: s.route() == HONEST, "the model's route")
        s.lie(3, 4, 9_900_000, 7)
        until(lambda: s.state()["counters"].get("hop_above_queue") == 7, "7 bounded reports")
        state = s.state()
        (link,) = [m for m in state["measured"] if (m["from"], m["to"]) == (3, 4)]
        assert link["delay_s"] < 3e-3
        (liar,) = state["trust"]
        assert liar["uav"] == 3 and liar["implausible"] == {"hop_above_queue": 7}
        # a push is bounded, not a cost: a congested UAV's queue bursting between two
        # QUEUE_STATUS looks the same (test_an_honest_relay_whose_queue_bursts_keeps_its_weight)
        assert liar["weight"] == 1
        stopped = time.monotonic()
        until(lambda: s.route() == HONEST, "the honest route after the lie", timeout_s=15)
        assert time.monotonic() - stopped < 12


def test_one_outlying_report_among_honest_ones_moves_nothing():
    # the estimate is a median: one plausible but slow report among honest ones is outvoted
    with Served() as s:
        until(lambda: s.route() == HONEST, "the model's route")
        s.lie(3, 4, 70, 4)
        s.lie(3, 4, 2_000, 1)
        s.lie(3, 4, 70, 4)
        until(lambda: s.state()["counters"].get("hop_reports") == 9, "9 reports")
        assert holds(lambda: s.route() == HONEST, 1.5), f"route {s.route()}"
        (link,) = [m for m in s.state()["measured"] if (m["from"], m["to"]) == (3, 4)]
        assert link["delay_s"] == pytest.approx(70e-6)


# --- the cross-check: a plausible lie against the liar's own QUEUE_STATUS and the rest ----

@pytest.mark.parametrize("learning", ["model", "online"])
def test_a_plausible_pull_in_lie_out_of_line_with_its_queue_status_steers_nothing(learning):
    # 3 says queue 4, 2 queue 5: 1 -> 5 goes 1-3-4-5. 2 reports its hop to 4 at the physics
    # floor (plausible: 62 us at 300 m) while its QUEUE_STATUS says 5 packets: 1-2-4-5 would
    # then cost 4 packets' transmission less. 1, 3 and 4 report their hops as they are.
    with Served("--learning", learning) as s:
        s.swarm.queues[3] = 4
        until(lambda: s.route() == HONEST, "the model's route")
        queue = s.swarm.queues
        honest = [(1, 3), (3, 4), (4, 5)]

        def round_of_reports():
            for a, b in honest:
                s.swarm.send(a, HopReport(a, 1, stamp_usec(), hop_us(a, b, queue[a]), 5, b, 0))
            s.swarm.send(2, HopReport(2, 1, stamp_usec(), hop_us(2, 4, 0), 5, 4, 0))

        def lying():
            round_of_reports()
            time.sleep(0.02)
            return s.route() == HONEST

        assert holds(lying, 4.0), f"route {s.route()}"
        state = s.state()
        (liar,) = state["trust"]
        assert liar["uav"] == 2 and liar["weight"] == 0
        assert liar["crosscheck"]["link"] == 4
        assert liar["crosscheck"]["excess_packets"] == pytest.approx(-5, abs=0.1)
        assert "out of line with the rest" in liar["reason"]
        assert state["drops"].get("hop_below_physics", 0) == 0


def test_an_honest_relay_whose_queue_bursts_keeps_its_weight():
    # 3 (queue 1 in its QUEUE_STATUS) forwards on 1-3-4-5; between two of its QUEUE_STATUS
    # its queue bursts to 60 packets, past its ceiling (4 x 3 + 32): the burst is bounded
    # and moves the flow away while it lasts, but 3 is not a liar and keeps its weight
    with Served() as s:
        until(lambda: s.route() == HONEST, "the model's route")
        for ahead in [1] * 10 + [60] * 6 + [1] * 10:
            s.swarm.send(3, HopReport(3, 1, stamp_usec(), hop_us(3, 4, ahead), 5, 4, 0))
            time.sleep(0.02)
        until(lambda: s.state()["counters"].get("hop_reports") == 26, "26 reports")
        state = s.state()
        (row,) = state["trust"]
        assert row["uav"] == 3 and row["implausible"] == {"hop_above_queue": 6}
        assert row["weight"] == 1 and row["crosscheck"] is None


# --- online mode kept a lie -----------------------------------------------------------

def test_online_mode_returns_to_the_honest_route_after_a_plausible_lie_stops():
    # 2 ms is within what a queue may do between two QUEUE_STATUS: accepted, it moves the
    # route; once it stops, what it taught decays to the prior and 1-3-4-5 is tried again
    with Served("--learning", "online") as s:
        until(lambda: s.route() == HONEST, "the model's route")
        s.lie(3, 4, 2_000, 30)
        until(lambda: s.route() == AROUND, "the route round the lie")
        stopped = time.monotonic()
        until(lambda: s.route() == HONEST, "the honest route again", timeout_s=15)
        assert time.monotonic() - stopped < 12
        assert s.state()["counters"].get("online_forgotten", 0) > 0


# --- QUEUE_STATUS in online mode -------------------------------------------------------

def test_online_mode_reroutes_when_a_relays_queue_goes_from_1_to_400():
    with Served("--learning", "online") as s:
        until(lambda: s.route() == HONEST, "the model's route")
        s.swarm.queues[3] = 400
        until(lambda: s.route() == AROUND, "the route round the full queue", timeout_s=10)


# --- loss enters the cost --------------------------------------------------------------

@pytest.mark.parametrize("learning", ["model", "online"])
def test_reports_of_every_packet_lost_move_the_route(learning):
    with Served("--learning", learning) as s:
        until(lambda: s.route() == HONEST, "the model's route")
        s.lie(3, 4, 0, 40, lost=1)
        until(lambda: s.route() == AROUND, "the route round the lossy hop")
        (link,) = [m for m in s.state()["measured"] if (m["from"], m["to"]) == (3, 4)]
        assert link["lost"] == 40 and link["loss"] == pytest.approx(1.0)
