"""The field world (sim/world.py, sim/queueing.py, sim/loss.py) against worked numbers."""

import doctest
import math

import numpy as np
import pytest

import sim.boyan_littman
import sim.hop_report
import sim.linkstate
import sim.loss
import sim.modes
import sim.qrouting
import sim.queueing
import sim.world
from mavroute.channel import SPEED_OF_LIGHT_M_S, shannon_rate_bps, snr
from mavroute.delay import hop_delay_s
from sim.loss import (LossModel, ber_bpsk_awgn, ber_bpsk_rayleigh, packet_error_rate,
                      q_function)
from sim.mobility import RandomWaypoint
from sim.modes import RoutingMode, ShortestPath
from sim.queueing import NodeQueue, Packet
from sim.world import FieldConfig, FieldWorld, FixedLinks, RadioLinks


@pytest.mark.parametrize("module", [sim.loss, sim.queueing, sim.world, sim.modes, sim.qrouting,
                                    sim.linkstate, sim.hop_report, sim.boyan_littman])
def test_docstring_examples_run(module):
    result = doctest.testmod(module)
    assert result.attempted > 0
    assert result.failed == 0


# ---------------------------------------------------------------- queueing, worked by hand

def line(n=3, **kw):
    return FixedLinks(n, [(i, i + 1) for i in range(n - 1)], **kw)


def test_two_flows_share_a_relay_as_computed_by_hand():
    # 0 -> 2 sent at t=0: on the air at 0 for 0..1, reaches 1 at t=1.
    # 1 -> 2 sent at t=0.5: 1 is idle, on the air 0.5..1.5, delivered at 1.5 (delay 1.0).
    # The first packet waits at 1 from 1.0 to 1.5, on the air 1.5..2.5: delay 2.5, not 2.0.
    world = FieldWorld(line(), ShortestPath(), FieldConfig(keep_hops=True))
    world.send(0, 2, at_s=0.0)
    world.send(1, 2, at_s=0.5)
    world.run_until(10.0)
    got = {d.source: (d.delay_s, d.optimum_s, d.hops) for d in world.deliveries}
    assert got == {0: (2.5, 2.0, 2), 1: (1.0, 1.0, 1)}
    waits = [(h.uav, h.destination, h.queue_s) for h in world.hops]
    assert sorted(waits) == [(0, 2, 0.0), (1, 2, 0.0), (1, 2, 0.5)]


def test_optimum_at_send_time_counts_the_true_queue():
    # Three packets at t=0 from 0: the third waits for two services, so its optimum is 3 + 1.
    world = FieldWorld(line(), ShortestPath())
    for _ in range(3):
        world.send(0, 2, at_s=0.0)
    world.run_until(20.0)
    assert [d.optimum_s for d in world.deliveries] == [2.0, 3.0, 4.0]
    assert [d.delay_s for d in world.deliveries] == [2.0, 3.0, 4.0]


def test_unfinished_work_of_a_queue():
    q = NodeQueue()
    q.push(Packet(0, 0, 1, 0.0, service_s=2.0), 0.0)
    q.start(0.0)
    q.push(Packet(1, 0, 1, 0.0, service_s=3.0), 0.0)
    assert q.work_s(0.5) == 4.5
    assert q.queue_packets == 2
    q.finish()
    assert q.work_s(2.0) == 3.0
    q.start(2.0)
    assert q.work_s(4.0) == 1.0


def test_queue_limit_drops_the_tail():
    world = FieldWorld(line(2), ShortestPath(), FieldConfig(queue_limit_packets=2))
    for _ in range(5):
        world.send(0, 1, at_s=0.0)
    world.run_until(10.0)
    assert world.counters["delivered"] == 2
    assert world.counters["dropped_queue_full"] == 3


@pytest.mark.parametrize("rho", [0.5, 0.8])
def test_single_hop_matches_m_d_1(rho):
    # Poisson arrivals at rate rho into a server of deterministic service D = 1:
    # Pollaczek-Khinchine, mean wait W = rho D / (2 (1 - rho)); sojourn W + D.
    world = FieldWorld(line(2), ShortestPath(), FieldConfig(track_optimum=False), seed=3)
    world.poisson_traffic(rho, until_s=60_000 / rho, pairs=[(0, 1)])
    world.run_until(math.inf)
    expected = rho / (2 * (1 - rho)) + 1.0
    got = world.summary()["mean_delay_s"]
    assert got == pytest.approx(expected, rel=0.04)


def test_radio_hop_is_eq_5():
    # Two static UAVs 500 m apart: one packet takes 8 l_p / R(500 m) + 500 m / c, which is
    # eq. (5) with the packet itself as the queue (eta = 1).
    m = RandomWaypoint([[0, 0, 130], [500, 0, 130]], 0.0, np.random.default_rng(0))
    world = FieldWorld(RadioLinks(m, loss=LossModel(enabled=False)), ShortestPath())
    world.send(0, 1, at_s=1.0)
    world.run_until(2.0)
    (d,) = world.deliveries
    expected = 512 * 8 / float(shannon_rate_bps(500.0)) + 500.0 / SPEED_OF_LIGHT_M_S
    assert d.delay_s == pytest.approx(expected, rel=1e-9)
    assert d.delay_s == pytest.approx(float(hop_delay_s(500.0, 1, 512, shannon_rate_bps(500.0))))
    assert d.optimum_s == pytest.approx(expected, rel=1e-9)


def test_a_second_flow_through_a_relay_raises_the_first_flows_delay():
    pos = [[0, 0, 130], [400, 0, 130], [800, 0, 130], [400, 300, 130]]

    def mean_delay(extra_flow):
        m = RandomWaypoint(pos, 0.0, np.random.default_rng(0))
        world = FieldWorld(RadioLinks(m, loss=LossModel(enabled=False)), ShortestPath(),
                           FieldConfig(track_optimum=False), seed=1)
        world.poisson_traffic(8000.0, until_s=2.0, pairs=[(0, 2)])
        if extra_flow:
            world.poisson_traffic(8000.0, until_s=2.0, pairs=[(3, 2)])
        world.run_until(3.0)
        return np.mean([d.delay_s for d in world.deliveries if d.source == 0])

    assert mean_delay(True) > 1.2 * mean_delay(False)


# ---------------------------------------------------------------- loss, worked numbers

def test_ber_and_per_textbook_values():
    assert float(q_function(0.0)) == 0.5
    assert float(ber_bpsk_awgn(1.0)) == pytest.approx(0.0786496, rel=1e-5)   # 0 dB
    assert float(ber_bpsk_awgn(10.0)) == pytest.approx(3.8721e-6, rel=1e-4)  # 10 dB
    assert float(ber_bpsk_rayleigh(10.0)) == pytest.approx(0.0232687, rel=1e-5)
    assert float(ber_bpsk_rayleigh(100.0)) == pytest.approx(0.0024814, rel=1e-5)  # 20 dB
    assert float(packet_error_rate(1e-5, 512)) == pytest.approx(1 - (1 - 1e-5) ** 4096)
    assert float(packet_error_rate(0.0, 512)) == 0.0
    assert float(packet_error_rate(1e-15, 512)) == pytest.approx(4096e-15, rel=1e-6)
    with pytest.raises(ValueError):
        packet_error_rate(1e-5, 0)
    with pytest.raises(ValueError):
        LossModel(curve="qam")


def test_per_grows_as_the_link_gets_longer():
    d = np.array([50.0, 200.0, 350.0, 500.0])
    per = LossModel().per(snr(d), 512)
    assert np.all(np.diff(per) > 0)
    # The paper's radio at 500 m: SNR 39504, Rayleigh BER ~ 1 / (4 SNR) = 6.33e-6,
    # PER = 1 - (1 - BER)^4096 = 0.0256.
    assert float(per[-1]) == pytest.approx(0.0256, abs=5e-4)
    assert float(LossModel(curve="awgn").per(snr(500.0), 512)) == 0.0
    assert float(LossModel(curve="awgn", snr_offset_db=37.0).per(snr(500.0), 512)) > 0.01


@pytest.mark.parametrize("enabled", [True, False])
def test_world_loses_packets_at_the_curve_rate(enabled):
    m = RandomWaypoint([[0, 0, 130], [500, 0, 130]], 0.0, np.random.default_rng(0))
    world = FieldWorld(RadioLinks(m, loss=LossModel(enabled=enabled)), ShortestPath(),
                       FieldConfig(track_optimum=False), seed=5)
    n = 20_000
    world.poisson_traffic(1000.0, until_s=n / 1000.0, pairs=[(0, 1)])
    world.run_until(math.inf)
    sent = world.counters["created"]
    lost = world.counters["dropped_lost"]
    if not enabled:
        assert lost == 0
        return
    p = float(LossModel().per(snr(500.0), 512))
    assert abs(lost / sent - p) < 4 * math.sqrt(p * (1 - p) / sent)
    assert world.counters["delivered"] + lost == sent


# ---------------------------------------------------------------- mobility and telemetry

class FixLog(ShortestPath):
    def __init__(self):
        super().__init__()
        self.fixes = []

    def on_fix(self, fix, now_s):
        self.fixes.append((fix, now_s))


def test_mobility_moves_the_links():
    start = [[100, 100, 135], [300, 100, 135], [500, 500, 135]]
    m = RandomWaypoint(start, 10.0, np.random.default_rng(2))
    world = FieldWorld(RadioLinks(m), ShortestPath(), FieldConfig(mobility_step_s=0.5))
    world.run_until(10.0)
    moved = np.linalg.norm(m.positions_m - np.array(start, dtype=float), axis=1)
    assert np.all(moved > 0) and np.all(moved <= 100.0 + 1e-9)
    assert np.allclose(world.links.distance_m[0, 1],
                       np.linalg.norm(m.positions_m[0] - m.positions_m[1]))


def test_gps_noise_loss_and_latency_of_the_fixes():
    pos = np.array([[0, 0, 130], [200, 0, 130], [0, 200, 130]], dtype=float)
    m = RandomWaypoint(pos, 0.0, np.random.default_rng(0))
    cfg = FieldConfig(telemetry_period_s=0.1, gps_sigma_m=5.0, telemetry_loss=0.3,
                      telemetry_latency_s=0.2)
    mode = FixLog()
    world = FieldWorld(RadioLinks(m), mode, cfg, seed=9)
    world.run_until(300.0)
    sent = 3 * 3000  # fixes at 0.0, 0.1, ..., 299.9 for 3 UAVs (the last two still in flight)
    assert world.counters["telemetry_lost"] + world.counters["telemetry_received"] \
        == pytest.approx(sent, abs=9)
    assert world.counters["telemetry_lost"] / sent == pytest.approx(0.3, abs=0.02)
    errors = np.array([np.subtract(f.position_m, pos[f.uav]) for f, _ in mode.fixes])
    assert errors.std() == pytest.approx(5.0, rel=0.05)
    assert abs(errors.mean()) < 0.2
    assert all(now == pytest.approx(f.sent_s + 0.2) for f, now in mode.fixes)
    assert not np.isnan(world.reported_positions_m).any()


# ---------------------------------------------------------------- the world's contract

def test_same_seed_same_world_for_every_mode():
    from sim.qrouting import QRouting

    def run(mode):
        world = FieldWorld(line(4), mode, FieldConfig(), seed=4)
        world.poisson_traffic(0.2, until_s=500.0)
        world.run_until(2000.0)
        return world

    a, b, c = run(ShortestPath()), run(ShortestPath()), run(QRouting())
    assert a.summary() == b.summary()
    assert a.counters["created"] == c.counters["created"]
    assert [d.created_s for d in a.deliveries][:5] == sorted(d.created_s for d in c.deliveries)[:5]


def test_destroyed_relay_drops_its_queue_and_loses_its_links():
    world = FieldWorld(line(3), ShortestPath())
    for _ in range(3):
        world.send(0, 2, at_s=0.0)
    world.run_until(1.5)  # the first is on the air at 1, the second waits at 0
    world.destroy(1)
    world.run_until(10.0)
    assert world.counters["delivered"] == 0
    assert world.counters["dropped_destroyed"] >= 1
    assert world.neighbours(0) == ()
    assert world.summary()["in_flight"] == 0


def test_a_mode_pointing_at_a_non_neighbour_is_a_counted_drop():
    class Wrong(RoutingMode):
        def next_hop(self, uav, destination, now_s):
            return destination

    world = FieldWorld(line(3), Wrong())
    world.send(0, 2, at_s=0.0)
    world.run_until(5.0)
    assert world.counters["dropped_not_a_neighbour"] == 1


class LateRoute(RoutingMode):
    """1 has no route to 2 before ``until_s``, then forwards to 2; 0 always sends to 1."""

    def __init__(self, until_s):
        super().__init__()
        self.until_s = until_s

    def next_hop(self, uav, destination, now_s):
        if uav == 1 and now_s < self.until_s:
            return None
        return uav + 1


def test_a_held_packet_goes_on_when_its_route_arrives_within_the_wait():
    # 0 -> 2 on the line 0-1-2, unit hops: the packet reaches 1 at t = 1, where the route
    # appears at 1.3; retried every 0.1 s, it leaves 1 at the retry at 1.3 (+- a float's step)
    # and is delivered at 2.3.
    world = FieldWorld(line(3), LateRoute(1.3),
                       FieldConfig(route_wait_s=0.5, route_retry_s=0.1))
    world.send(0, 2, at_s=0.0)
    world.run_until(1.2)
    assert world.summary()["in_flight"] == 1        # held at 1, not lost from the books
    world.run_until(10.0)
    (d,) = world.deliveries
    assert d.delivered_s == pytest.approx(2.3, abs=0.1 + 1e-9)
    assert d.delivered_s >= 2.3 - 1e-9
    assert (world.counters["held"], world.counters["held_routed"]) == (1, 1)
    assert world.counters["stranded"] == 0


@pytest.mark.parametrize("wait_s", [0.0, 0.2])
def test_a_packet_held_past_the_wait_is_dropped_and_counted_stranded(wait_s):
    world = FieldWorld(line(3), LateRoute(5.0),
                       FieldConfig(route_wait_s=wait_s, route_retry_s=0.05))
    world.send(0, 2, at_s=0.0)
    world.run_until(1.01)                           # it reached 1 at t = 1
    assert world.summary()["in_flight"] == (1 if wait_s else 0)
    world.run_until(10.0)
    assert world.counters["delivered"] == 0
    assert world.counters["dropped_no_route"] == 1
    assert world.counters["stranded"] == 1
    assert world.counters["held"] == (1 if wait_s else 0)
    assert world.summary()["in_flight"] == 0


def test_a_next_hop_out_of_range_is_held_until_it_is_a_neighbour_again():
    # 0 sends to 1, which the mode points at 3, linked only after t = 1.35 (added by hand).
    class Direct(RoutingMode):
        def next_hop(self, uav, destination, now_s):
            return 1 if uav == 0 else destination

    links = FixedLinks(4, [(0, 1), (1, 2), (2, 3)])
    world = FieldWorld(links, Direct(), FieldConfig(route_wait_s=1.0, route_retry_s=0.1))
    world.send(0, 3, at_s=0.0)

    def link(now_s):
        links.adjacency[1, 3] = links.adjacency[3, 1] = True
        links._refresh()

    world.call_at(1.35, link)
    world.run_until(5.0)
    (d,) = world.deliveries
    assert d.path == (0, 1, 3) and d.delivered_s == pytest.approx(2.4)
    assert world.counters["dropped_not_a_neighbour"] == 0


def test_a_source_drops_its_own_packet_at_once():
    world = FieldWorld(line(3), LateRoute(5.0), FieldConfig(route_wait_s=1.0))
    world.send(1, 2, at_s=0.0)                      # 1 has no route before t = 5
    world.run_until(0.01)
    assert world.counters["dropped_no_route"] == 1 and world.counters["held"] == 0
    assert world.counters["stranded"] == 0


def test_a_destroyed_uav_drops_what_it_holds():
    world = FieldWorld(line(3), LateRoute(5.0), FieldConfig(route_wait_s=2.0))
    world.send(0, 2, at_s=0.0)
    world.run_until(1.5)
    world.destroy(1)
    world.run_until(10.0)
    assert world.counters["dropped_destroyed"] == 1
    assert world.summary()["in_flight"] == 0


def test_decide_at_arrival_keeps_the_first_choice():
    class Flip(RoutingMode):
        """0's choice towards 3 changes after t = 0.5; 1 and 2 forward to 3."""

        def next_hop(self, uav, destination, now_s):
            if uav == 0:
                return 1 if now_s < 0.5 else 2
            return 3

    links = FixedLinks(4, [(0, 1), (0, 2), (1, 3), (2, 3)])
    for decide_at, relay in (("arrival", 1), ("head", 2)):
        world = FieldWorld(links, Flip(), FieldConfig(decide_at=decide_at, keep_hops=True))
        world.send(0, 3, at_s=0.0)
        world.send(0, 3, at_s=0.0)  # waits at 0 until t = 1
        world.run_until(10.0)
        assert world.hops[-1].uav == relay


def test_summary_of_a_warm_up_window():
    world = FieldWorld(line(2), ShortestPath())
    for t in (0.0, 10.0, 20.0):
        world.send(0, 1, at_s=t)
    world.run_until(30.0)
    s = world.summary(since_s=5.0)
    assert (s["created"], s["delivered"], s["delivery_ratio"]) == (2, 2, 1.0)
    assert s["over_optimum"] == 0.0


@pytest.mark.parametrize("kwargs", [dict(packet_bytes=0), dict(ttl_hops=0),
                                    dict(queue_limit_packets=0), dict(telemetry_loss=1.5),
                                    dict(gps_sigma_m=-1.0), dict(decide_at="later"),
                                    dict(route_wait_s=-1.0), dict(route_retry_s=0.0)])
def test_bad_config_is_a_clear_error(kwargs):
    with pytest.raises(ValueError):
        FieldConfig(**kwargs)


def test_bad_traffic_is_a_clear_error():
    world = FieldWorld(line(2), ShortestPath())
    with pytest.raises(ValueError):
        world.send(0, 0)
    with pytest.raises(ValueError):
        world.send(0, 7)
    with pytest.raises(ValueError):
        world.poisson_traffic(0.0, until_s=1.0)
    with pytest.raises(ValueError):
        FixedLinks(2, [(0, 2)])


@pytest.mark.parametrize("mode_name", ["q_routing", "link_state"])
@pytest.mark.parametrize("speed_mps", [0.0, 20.0])
def test_every_packet_is_accounted_for_in_a_flying_lossy_swarm(mode_name, speed_mps):
    from sim.linkstate import LinkState
    from sim.mobility import Area
    from sim.qrouting import QRouting

    rng = np.random.default_rng(0)
    m = RandomWaypoint(Area().sample_m(rng, 10), speed_mps, rng)
    mode = QRouting() if mode_name == "q_routing" else LinkState(hello_interval_s=2.0,
                                                                 first_hello_s=0.0)
    world = FieldWorld(RadioLinks(m), mode, FieldConfig(telemetry_period_s=0.1,
                                                        gps_sigma_m=3.0), seed=0)
    world.poisson_traffic(300.0, until_s=3.0)
    world.run_until(4.0)
    s = world.summary()
    assert s["created"] > 800
    assert s["created"] == s["delivered"] + sum(s["dropped"].values()) + s["in_flight"]
    assert s["dropped"]["lost"] > 0          # the Rayleigh curve loses a few percent
    assert 0.8 < s["delivery_ratio"] < 1.0
    if mode_name == "link_state" and speed_mps == 0.0:
        assert s["dropped"]["not_a_neighbour"] == 0   # a static picture is never stale


class Bounce(RoutingMode):
    """0 -> 2 over the line 0-1-2, but 1 sends the packet back to 0 once, before t = 1.5."""

    def next_hop(self, uav, destination, now_s):
        if uav == 1 and now_s < 1.5:
            return 0
        return uav + 1


def test_a_packet_sent_back_to_a_uav_it_visited_counts_a_looped_hop():
    world = FieldWorld(line(3), Bounce())
    world.send(0, 2, at_s=0.0)
    world.run_until(10.0)
    (d,) = world.deliveries
    assert d.path == (0, 1, 0, 1, 2)
    assert world.counters["looped_hops"] == 2       # back at 0, then at 1 again
