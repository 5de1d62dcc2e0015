"""The swarm node table: fixes to ENU, queues, addresses, timeouts, attacks, snapshots."""

import math

import numpy as np
import pytest

from mavroute.channel import SPEED_OF_LIGHT_M_S, shannon_rate_bps
from mavroute.control.engine import Engine, ServiceConfig
from mavroute.control.nodes import NodeTable
from mavroute.geo import LocalFrame
from mavroute.ids import SLOT_IDS, slot
from mavroute.link.events import PositionReport, QueueReport
from mavroute.topology import NetworkParams, build_topology

FRAME = LocalFrame(47.0, 8.0, 100.0)


def at(sysid, xyz):
    """GLOBAL_POSITION_INT of ``sysid`` at ENU ``xyz`` metres of FRAME."""
    x, y, z = xyz
    lat, lon, alt = FRAME.to_geodetic(x, y, z)
    return PositionReport(sysid, 1, 0, lat, lon, alt)


def test_fix_is_placed_in_enu_metres_around_the_given_origin():
    s = NodeTable(origin=FRAME)
    s.observe_position(at(4, (120.0, -80.0, 35.0)), ("127.0.0.1", 1), now=0.0)
    assert s.node(4).position_m == pytest.approx((120.0, -80.0, 35.0), abs=0.02)


def test_first_fix_is_the_origin_when_none_is_given():
    s = NodeTable()
    s.observe_position(at(1, (500.0, 500.0, 10.0)), "a", now=0.0)
    s.observe_position(at(2, (600.0, 500.0, 10.0)), "b", now=0.0)
    assert s.node(1).position_m == pytest.approx((0, 0, 0), abs=1e-6)
    assert s.node(2).position_m == pytest.approx((100.0, 0, 0), abs=0.02)


def test_z_comes_from_alt_msl_not_relative_alt():
    s = NodeTable(origin=FRAME)
    report = at(3, (0.0, 0.0, 42.0))
    report = PositionReport(3, 1, 0, report.lat_e7, report.lon_e7, report.alt_mm,
                            relative_alt_mm=-999_000)
    s.observe_position(report, "a", now=0.0)
    assert s.node(3).position_m[2] == pytest.approx(42.0, abs=0.01)


def test_lat_lon_zero_is_no_fix_but_still_a_sign_of_life():
    s = NodeTable(origin=FRAME)
    s.observe_position(PositionReport(5, 1, 0, 0, 0, 0), "a", now=0.0)
    assert s.known(5)
    assert s.node(5).position_m is None
    assert s.fixed_sysids() == [] and s.live_sysids(0.0) == []
    assert s.origin is FRAME


def test_no_fix_does_not_set_the_origin():
    s = NodeTable()
    s.observe_position(PositionReport(5, 1, 0, 0, 0, 0), "a", now=0.0)
    assert s.origin is None


def test_own_sysid_is_never_a_uav():
    s = NodeTable(origin=FRAME, own_sysid=245)
    s.observe_position(at(245, (0, 0, 0)), "self", now=0.0)
    assert not s.known(245)
    assert s.fixed_sysids() == []
    assert not s.topology(0.0).links.any()


def test_queue_defaults_then_follows_queue_status():
    s = NodeTable(origin=FRAME, default_queue_packets=3)
    s.observe_position(at(1, (0, 0, 0)), "a", now=0.0)
    assert s.node(1).queue_packets == 3
    s.observe_queue(QueueReport(1, 1, queued_packets=5, packet_bytes=512), "a", now=0.1)
    assert s.node(1).queue_packets == 5
    assert s.topology(0.1).queue_packets[slot(1)] == 5


def test_queue_of_other_packet_size_gives_the_same_queue_bits():
    """eq. (12): L = eta * l_p; 4 packets of 1024 B are the bits of 8 of the 512 B default.
    The queue stays the UAV's word, 4 of its packets."""
    s = NodeTable(NetworkParams(o_min_m=1, o_max_m=1000, cost_model="paper"), origin=FRAME)
    for sysid, x in ((1, 0.0), (2, 300.0)):
        s.observe_position(at(sysid, (x, 0, 0)), sysid, now=0.0)
    s.observe_queue(QueueReport(1, 1, queued_packets=4, packet_bytes=1024), 1, now=0.0)
    s.observe_queue(QueueReport(2, 1, queued_packets=8, packet_bytes=512), 2, now=0.0)
    assert (s.node(1).queue_packets, s.node(1).packet_bytes) == (4, 1024)
    delay = s.delay_inputs(0.0).intact_delay_s()
    assert delay[slot(1), slot(2)] == pytest.approx(delay[slot(2), slot(1)], rel=1e-9)


def link_pair(params, reports, distance_m=300.0):
    """A node table with UAVs 1 and 2 ``distance_m`` apart, each with its QUEUE_STATUS
    (queued_packets, packet_bytes) from ``reports``."""
    s = NodeTable(params, origin=FRAME)
    for sysid, x in ((1, 0.0), (2, distance_m)):
        s.observe_position(at(sysid, (x, 0, 0)), sysid, now=0.0)
    for sysid, (queued, lp) in reports.items():
        s.observe_queue(QueueReport(sysid, 1, queued, lp), sysid, now=0.0)
    return s


def test_own_transmission_is_one_packet_of_the_size_the_sender_reports():
    """--cost-model own_transmission: an idle UAV that reports 51,200-B packets costs
    d/c + 51,200 * 8 / R for its hop, not d/c + 512 * 8 / R (the model's l_p); a queue of 2
    of them, three such transmissions. packet_bytes 0 is "not given": the model's l_p."""
    params = NetworkParams(o_min_m=1, o_max_m=1000, cost_model="own_transmission")
    s = link_pair(params, {1: (0, 51_200), 2: (2, 51_200)})
    d = math.dist(s.node(1).position_m, s.node(2).position_m)
    rate = shannon_rate_bps(d, params.channel)
    delay = s.delay_inputs(0.0).intact_delay_s()
    assert delay[slot(1), slot(2)] == pytest.approx(d / SPEED_OF_LIGHT_M_S + 51_200 * 8 / rate)
    assert delay[slot(2), slot(1)] == pytest.approx(d / SPEED_OF_LIGHT_M_S
                                                    + 3 * 51_200 * 8 / rate)
    assert s.topology(0.0).delay_s[slot(1), slot(2)] == delay[slot(1), slot(2)]
    s.observe_queue(QueueReport(1, 1, 0, 0), 1, now=1.0)  # no packet length given
    assert s.packet_bytes(1) == 512
    delay = s.delay_inputs(1.0).intact_delay_s()
    assert delay[slot(1), slot(2)] == pytest.approx(d / SPEED_OF_LIGHT_M_S + 512 * 8 / rate)


def test_packet_bytes_is_the_l_p_of_a_uav_that_states_none():
    """serve --packet-bytes: a UAV with no QUEUE_STATUS (the default queue, 3) or one that
    gives packet_bytes 0 is priced in packets of that size."""
    engine = Engine(ServiceConfig(packet_bytes=1024, o_min_m=1, o_max_m=1000, heartbeat_s=0))
    s = engine.nodes
    for sysid, x in ((1, 0.0), (2, 300.0)):
        s.observe_position(at(sysid, (x, 0, 0)), sysid, now=0.0)
    s.observe_queue(QueueReport(2, 1, 3, 0), 2, now=0.0)
    assert (s.packet_bytes(1), s.packet_bytes(2)) == (1024, 1024)
    d = math.dist(s.node(1).position_m, s.node(2).position_m)
    expected = d / SPEED_OF_LIGHT_M_S + 4 * 1024 * 8 / shannon_rate_bps(d, s.params.channel)
    delay = s.delay_inputs(0.0).intact_delay_s()
    assert delay[slot(1), slot(2)] == pytest.approx(expected)
    assert delay[slot(2), slot(1)] == pytest.approx(expected)


def test_a_new_packet_length_alone_is_a_cost_change():
    s = link_pair(NetworkParams(o_min_m=1, o_max_m=1000), {1: (0, 512)})
    version = s.cost_version
    assert s.observe_queue(QueueReport(1, 1, 0, 512), 1, now=0.5) is None  # nothing new
    assert s.observe_queue(QueueReport(1, 1, 0, 51_200), 1, now=1.0) == 0
    assert s.cost_version == version + 1 and s.packet_bytes(1) == 51_200
    assert s.queue_trough(1, now=1.0) == 0 and s.queue_peak(1, now=1.0) == 0


def test_a_queue_given_as_airtime_is_the_same_wait_on_every_hop_of_its_sender():
    """QUEUE_STATUS queued_work_us: under own_transmission the sender's queue term is that
    airtime, whatever the hop's rate (the packets ahead leave at their own hops' rates), plus
    the packet's own transmission. 0 with packets queued is "not given": eta at the link's
    rate, as before. A new airtime alone is a cost change; the paper's model ignores it."""
    params = NetworkParams(o_min_m=1, o_max_m=1000, cost_model="own_transmission")
    s = NodeTable(params, origin=FRAME)
    for sysid, x in ((1, 0.0), (2, 100.0), (3, -400.0)):
        s.observe_position(at(sysid, (x, 0, 0)), sysid, now=0.0)
    s.observe_queue(QueueReport(1, 1, 10, 51_200, 60_000), 1, now=0.0)
    assert s.queue_work_s(1) == pytest.approx(0.06)
    delay = s.delay_inputs(0.0).intact_delay_s()
    for j in (2, 3):
        d = math.dist(s.node(1).position_m, s.node(j).position_m)
        own = d / SPEED_OF_LIGHT_M_S + 51_200 * 8 / shannon_rate_bps(d, params.channel)
        assert delay[slot(1), slot(j)] == pytest.approx(0.06 + own)
    version = s.cost_version
    s.observe_queue(QueueReport(1, 1, 10, 51_200, 30_000), 1, now=0.5)
    assert s.cost_version > version
    s.observe_queue(QueueReport(1, 1, 10, 51_200, 0), 1, now=1.0)
    assert math.isnan(s.queue_work_s(1))
    d = math.dist(s.node(1).position_m, s.node(3).position_m)
    eta_priced = d / SPEED_OF_LIGHT_M_S + 11 * 51_200 * 8 / shannon_rate_bps(d, params.channel)
    assert s.delay_inputs(1.0).intact_delay_s()[slot(1), slot(3)] == pytest.approx(eta_priced)
    paper = NodeTable(NetworkParams(o_min_m=1, o_max_m=1000), origin=FRAME)
    for sysid, x in ((1, 0.0), (3, -400.0)):
        paper.observe_position(at(sysid, (x, 0, 0)), sysid, now=0.0)
    paper.observe_queue(QueueReport(1, 1, 10, 51_200, 60_000), 1, now=0.0)
    eq5 = d / SPEED_OF_LIGHT_M_S + 10 * 51_200 * 8 / shannon_rate_bps(d, params.channel)
    assert paper.delay_inputs(0.0).intact_delay_s()[slot(1), slot(3)] == pytest.approx(eq5)


def test_address_is_learned_from_the_sysids_own_traffic_and_follows_it_after_a_timeout():
    s = NodeTable(origin=FRAME, node_timeout_s=5.0)
    s.observe_position(at(7, (0, 0, 0)), ("127.0.0.1", 5000), now=0.0)
    assert s.address(7) == ("127.0.0.1", 5000)
    # 5000 timed out: the UAV left the graph, and only a fresh fix brings it (and a new
    # address) back; other traffic is dropped (issue 9 item 16).
    s.observe_queue(QueueReport(7, 1, 1, 512), ("127.0.0.1", 5001), now=5.1)
    assert s.address(7) == ("127.0.0.1", 5000) and s.drops == {"left_graph": 1}
    s.observe_position(at(7, (0, 0, 0)), ("127.0.0.1", 5001), now=5.2)
    assert s.address(7) == ("127.0.0.1", 5001) and s.live_sysids(5.2) == [7]
    assert s.address(8) is None
    assert not s.address_conflicts


def test_a_heartbeat_alone_does_not_bring_back_a_uav_that_left_the_graph():
    s = NodeTable(NetworkParams(o_min_m=1, o_max_m=1000), origin=FRAME, node_timeout_s=5.0)
    s.observe_position(at(1, (0, 0, 0)), "a", now=0.0)
    s.observe_position(at(8, (100, 0, 0)), "uav8", now=0.0)
    s.observe_position(at(1, (0, 0, 0)), "a", now=6.0)
    assert s.expire(now=6.5) == [8]
    for k in range(10):  # a spoofer sends only HEARTBEATs as sysid 8, from another socket
        assert not s.observe(8, "spoofer", now=6.6 + 0.1 * k)
    assert s.live_sysids(7.5) == [1] and s.address(8) == "uav8"
    assert s.drops == {"left_graph": 10}
    assert not s.observe(8, "uav8", now=7.6)  # the same address, still no fix: not back
    s.observe_position(at(8, (100, 0, 0)), "uav8", now=7.7)  # a fresh fix
    assert s.live_sysids(7.7) == [1, 8]
    assert s.observe(8, "uav8", now=7.8)  # now its heartbeats count again


def test_a_sysid_that_never_sent_a_fix_follows_its_last_address_without_a_conflict():
    s = NodeTable(origin=FRAME)
    for port in range(5):  # `mavroute notice` runs, each from a new source port
        assert s.observe(250, ("127.0.0.1", 40000 + port), now=0.1 * port)
    assert s.address(250) == ("127.0.0.1", 40004) and not s.drops


def test_an_address_conflict_is_logged_once_per_sysid_with_the_time_its_address_expires(caplog):
    s = NodeTable(origin=FRAME, node_timeout_s=5.0)
    for sysid in (1, 2):
        s.observe_position(at(sysid, (sysid, 0, 100)), ("first", sysid), now=0.0)
    with caplog.at_level("WARNING", logger="mavroute.control.nodes"):
        for k in range(50):  # a second `mavroute sim`: every sysid from a new port
            for sysid in (1, 2):
                s.observe_position(at(sysid, (sysid, 0, 100)), ("second", sysid), now=1.0 + 0.01 * k)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2 and s.drops["address_conflict"] == 100
    for sysid, line in zip((1, 2), lines):
        assert f"sysid {sysid} heard from ('second', {sysid})" in line
        assert "dropped (address_conflict" in line and "expires in 4.0 s" in line


def test_silent_uav_leaves_the_graph_and_rejoins_when_heard():
    s = NodeTable(NetworkParams(o_min_m=1, o_max_m=1000), origin=FRAME, node_timeout_s=2.0)
    s.observe_position(at(1, (0, 0, 0)), "a", now=0.0)
    s.observe_position(at(2, (100, 0, 0)), "b", now=0.0)
    s.observe_position(at(1, (0, 0, 0)), "a", now=1.5)
    assert s.expire(now=2.5) == [2]
    assert s.live_sysids(2.5) == [1]
    assert not s.topology(2.5).links.any()
    assert s.attacked == set()  # a fault, not an attack
    s.observe_position(at(2, (100, 0, 0)), "b", now=3.0)
    assert s.topology(3.0).links[slot(1), slot(2)]


def test_topology_matches_build_topology_for_the_same_swarm():
    xyz = {1: (0, 0, 130), 2: (300, 0, 135), 3: (300, 300, 131), 9: (900, 0, 140)}
    queues = {1: 1, 2: 5, 3: 2, 9: 4}
    s = NodeTable(origin=FRAME)
    for sysid, p in xyz.items():
        s.observe_position(at(sysid, p), ("h", sysid), now=0.0)
        s.observe_queue(QueueReport(sysid, 1, queues[sysid], 512), ("h", sysid), now=0.0)
    topo = s.topology(0.0)
    ref = build_topology(list(xyz), list(xyz.values()), list(queues.values()))
    idx = [slot(i) for i in xyz]
    assert topo.ids == SLOT_IDS
    np.testing.assert_array_equal(topo.links[np.ix_(idx, idx)], ref.links)
    np.testing.assert_allclose(topo.delay_s[np.ix_(idx, idx)], ref.delay_s, rtol=1e-4)  # degE7 rounding
    others = [i for i in range(len(SLOT_IDS)) if i not in idx]
    assert not topo.links[others].any()


def test_attacked_uav_keeps_its_slot_but_loses_every_link():
    s = NodeTable(NetworkParams(o_min_m=1, o_max_m=1000), origin=FRAME)
    for sysid in (1, 2, 3):
        s.observe_position(at(sysid, (100.0 * sysid, 0, 0)), "x", now=0.0)
    assert s.mark_attacked(2) and not s.mark_attacked(2)
    topo = s.topology(0.0)
    assert topo.attacked == {2}
    assert not topo.links[slot(2)].any() and not topo.links[:, slot(2)].any()
    assert topo.links[slot(1), slot(3)]
    assert s.mark_restored(2) and s.topology(0.0).links[slot(1), slot(2)]


def test_topology_is_cached_until_something_changes():
    s = NodeTable(origin=FRAME)
    s.observe_position(at(1, (0, 0, 0)), "a", now=0.0)
    first = s.topology(0.0)
    assert s.topology(0.1) is first
    s.observe_position(at(1, (1, 0, 0)), "a", now=0.2)
    assert s.topology(0.2) is not first


def test_snapshot_restores_origin_attacked_set_and_known_sysids():
    s = NodeTable(origin=None)
    s.observe_position(at(3, (10, 0, 0)), "a", now=0.0)
    s.observe_position(at(4, (50, 0, 0)), "b", now=0.0)
    s.mark_attacked(4)
    state = s.snapshot()
    fresh = NodeTable()
    fresh.restore(state)
    assert fresh.origin == s.origin
    assert fresh.attacked == {4}
    assert fresh.known(3) and fresh.known(4) and not fresh.known(5)
    fresh.observe_position(at(3, (10, 0, 0)), "a", now=1.0)
    assert fresh.node(3).position_m == pytest.approx(s.node(3).position_m, abs=1e-6)


def test_link_view_equals_the_topology_links_attacks_and_timeouts_included():
    rng = np.random.default_rng(5)
    s = NodeTable(origin=FRAME, node_timeout_s=1.0)
    for sysid in range(1, 120):
        s.observe_position(at(sysid, tuple(rng.uniform(0, 1000, 3))), "x",
                           now=0.0 if sysid % 7 else -5.0)  # every 7th is already silent
    for sysid in (3, 50, 99):
        s.mark_attacked(sysid)
    links = s.links(now=0.5).copy()
    topo = s.topology(now=0.5)
    np.testing.assert_array_equal(links, topo.links)
    assert links.any() and not links[slot(7)].any() and not links[slot(50)].any()


# ---------------------------------------------------------------- hostile input


def test_a_fix_faster_than_the_speed_bound_is_dropped_and_counted():
    s = NodeTable(origin=FRAME, max_speed_mps=50.0)
    s.observe_position(at(1, (0, 0, 100)), "a", now=0.0)
    s.observe_position(at(1, (500, 0, 100)), "a", now=1.0)  # 500 m/s
    assert s.node(1).position_m == pytest.approx((0, 0, 100), abs=0.01)
    assert s.drops == {"too_fast": 1}
    s.observe_position(at(1, (40, 0, 100)), "a", now=1.0)  # 40 m/s: believed
    assert s.node(1).position_m[0] == pytest.approx(40, abs=0.01)
    assert s.drops == {"too_fast": 1}


def test_the_speed_bound_allows_jitter_and_gnss_noise():
    s = NodeTable(origin=FRAME, max_speed_mps=20.0)
    s.observe_position(at(1, (0, 0, 100)), "a", now=0.0)
    # Two fixes sent 0.1 s apart but delivered together: 2 m in no time is believable.
    s.observe_position(at(1, (2, 0, 100)), "a", now=0.0)
    # 20 m/s * (0 s + 0.5 s jitter) + 10 m noise = 20 m is the most allowed at once.
    s.observe_position(at(1, (2, 21, 100)), "a", now=0.0)
    assert s.drops == {"too_fast": 1}
    assert s.node(1).position_m[:2] == pytest.approx((2, 0), abs=0.01)


def test_altitude_jumps_count_towards_the_speed_bound():
    s = NodeTable(origin=FRAME, max_speed_mps=20.0)
    s.observe_position(at(1, (0, 0, 100)), "a", now=0.0)
    s.observe_position(at(1, (0, 0, 5000)), "a", now=1.0)
    assert s.drops == {"too_fast": 1}


def test_a_uav_that_really_moved_is_believed_once_enough_time_has_passed():
    s = NodeTable(origin=FRAME, max_speed_mps=100.0)
    s.observe_position(at(1, (0, 0, 100)), "a", now=0.0)
    s.observe_position(at(1, (1000, 0, 100)), "a", now=1.0)  # a glitch, or a real jump
    s.observe_position(at(1, (1000, 0, 100)), "a", now=5.0)  # still 1000 m in 5 s: too fast
    s.observe_position(at(1, (1000, 0, 100)), "a", now=10.0)  # 1000 m in 10 s: believed
    assert s.drops == {"too_fast": 2}
    assert s.node(1).position_m[0] == pytest.approx(1000, abs=0.01)


def test_without_a_speed_bound_any_jump_is_accepted():
    s = NodeTable(origin=FRAME, max_speed_mps=None)
    s.observe_position(at(1, (0, 0, 100)), "a", now=0.0)
    s.observe_position(at(1, (9000, 0, 100)), "a", now=0.0)
    assert not s.drops and s.node(1).position_m[0] == pytest.approx(9000, abs=0.01)


def test_a_sysid_heard_from_a_second_address_keeps_the_first_until_it_times_out():
    s = NodeTable(origin=FRAME, node_timeout_s=2.0)
    s.observe_position(at(4, (0, 0, 100)), ("10.0.0.1", 14550), now=0.0)
    spoof = ("10.6.6.6", 666)
    s.observe_position(at(4, (300, 0, 100)), spoof, now=1.0)  # a spoofed fix: ignored
    s.observe_queue(QueueReport(4, 1, 50, 512), spoof, now=1.0)
    s.observe_position(at(4, (1, 0, 100)), ("10.0.0.1", 14550), now=1.5)  # the real one
    assert s.address(4) == ("10.0.0.1", 14550)
    assert s.node(4).position_m[0] == pytest.approx(1, abs=0.01)
    assert s.node(4).queue_packets == 3 and s.node(4).last_seen_s == 1.5
    assert s.drops == {"address_conflict": 2} and s.address_conflicts == {4: spoof}
    s.observe_position(at(4, (20, 0, 100)), spoof, now=3.6)  # the first silent for 2.1 s
    assert s.address(4) == spoof and s.node(4).position_m[0] == pytest.approx(20, abs=0.01)
    assert s.drops == {"address_conflict": 2}


def test_address_conflicts_are_logged_rate_limited(caplog):
    s = NodeTable(origin=FRAME)
    s.observe_position(at(4, (0, 0, 100)), "first", now=0.0)
    with caplog.at_level("WARNING", logger="mavroute.control.nodes"):
        for k in range(100):
            s.observe_position(at(4, (0, 0, 100)), f"spoof-{k}", now=0.001 * k)
    assert s.drops["address_conflict"] == 100
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "sysid 4" in lines[0] and "first" in lines[0]


def test_the_node_table_is_bounded_by_the_sysid_space_whatever_is_spoofed():
    s = NodeTable(origin=FRAME)
    reports = [at(sysid, (sysid, 0, 100)) for sysid in range(256)]
    for k in range(20_000):  # every sysid, from thousands of addresses
        s.observe_position(reports[k % 256], ("10.0.0.1", k), now=0.0)
    assert len(s.addresses) <= 256 and len(s.address_conflicts) <= 254
    assert len(s.seen_sysids()) == 253  # 1..254 but the service's own 245


def test_geometry_is_computed_once_per_change_on_the_live_uavs_only():
    s = NodeTable(NetworkParams(o_min_m=1, o_max_m=1000), origin=FRAME)
    for sysid in (1, 2, 3):
        s.observe_position(at(sysid, (100.0 * sysid, 0, 0)), "x", now=0.0)
    g = s.geometry(0.0)
    assert g.slots.tolist() == [slot(1), slot(2), slot(3)] and g.distance_m.shape == (3, 3)
    s.observe_position(at(2, (200.0, 0, 0)), "x", now=0.1)  # the same fix again
    assert s.links(0.1)[slot(1), slot(2)]
    assert s.geometry(0.1) is g and s.delay_inputs(0.1).link_geometry() is g
    s.mark_attacked(2)  # an attack is a mask, not a new geometry
    assert s.geometry(0.1) is g and not s.links(0.1)[slot(2)].any()
    assert s.delay_inputs(0.1).attacked_slots == (slot(2),)
    s.observe_position(at(2, (250.0, 0, 0)), "x", now=0.2)
    assert s.geometry(0.2) is not g


def test_a_uav_relays_only_after_a_probation_of_fixes_and_telemetry():
    s = NodeTable(probation_s=2.0, node_timeout_s=5.0)
    for sysid, x in ((1, 0.0), (2, 300.0)):
        s.observe_position(at(sysid, (x, 0.0, 10.0)), sysid, now=0.0)
    s.observe_position(at(9, (150.0, 0.0, 10.0)), 9, now=0.0)  # one fix, nothing else
    assert s.next_expiry_s() == 2.0
    s.observe_telemetry(1, 1, now=0.5)
    s.observe_queue(QueueReport(2, 1, 3, 512), 2, now=0.5)
    for sysid, x in ((1, 0.0), (2, 300.0)):
        s.observe_position(at(sysid, (x, 0.0, 10.0)), sysid, now=1.0)
    s.expire(1.9)
    assert not s.admitted(1) and not s.links(1.9).any()  # on probation: no link at all
    s.expire(2.0)
    assert s.admitted(1) and s.admitted(2) and not s.admitted(9)
    links = s.links(2.0)
    assert links[slot(1), slot(2)] and not links[slot(9)].any() and not links[:, slot(9)].any()
    assert s.node(9).live and not s.node(9).admitted
    # silent past the timeout, then back: a new stay, a new probation
    for t in (3.0, 4.0, 5.0, 6.0):
        s.observe_position(at(2, (300.0, 0.0, 10.0)), 2, now=t)
        s.observe_telemetry(2, 2, now=t)
    s.expire(6.5)
    assert not s.node(1).live and not s.admitted(1)
    s.observe_position(at(1, (0.0, 0.0, 10.0)), 1, now=7.0)
    s.observe_telemetry(1, 1, now=7.0)
    s.observe_position(at(1, (0.0, 0.0, 10.0)), 1, now=8.0)
    s.expire(8.9)
    assert not s.admitted(1)
    s.expire(9.0)
    assert s.admitted(1)


def test_a_sysid_outside_the_configured_swarm_never_joins():
    s = NodeTable(uavs={1, 2})
    s.observe_position(at(1, (0.0, 0.0, 10.0)), 1, now=0.0)
    s.observe_position(at(200, (100.0, 0.0, 10.0)), 200, now=0.0)
    assert s.drops["not_configured"] == 1 and not s.known(200)
    assert s.live_sysids(0.0) == [1] and s.configured(2) and not s.configured(200)
    with pytest.raises(ValueError, match="not a UAV sysid"):
        NodeTable(uavs={0, 1})
