"""The simulated swarm's telemetry as a real swarm sends it: GPS noise on each fix, UAVs on
clocks of their own, queues that change (sim.swarm.SwarmConfig). No sockets: the parts that
decide are called directly on a swarm that was never started."""

import numpy as np
import pytest

from sim.swarm import CHANGED_QUEUE_RANGE, SimulatedSwarm, SwarmConfig


def swarm(**kw):
    return SimulatedSwarm(SwarmConfig(nodes=20, seed=3, service="udpout:127.0.0.1:9", **kw))


def errors_m(s, draws=50):
    """ENU error of each reported fix against the true position, over ``draws`` reports."""
    members = np.arange(len(s.ids))
    out = []
    for _ in range(draws):
        fixes = s._fixes(members)
        back = np.array([s.frame.to_enu(*map(int, f)) for f in fixes])
        out.append(back - s.mobility.positions_m)
    return np.concatenate(out)


def test_each_fix_carries_its_own_gps_error_of_the_configured_spread():
    exact = errors_m(swarm(), draws=1)
    assert np.abs(exact).max() < 0.02  # 1e-7 degrees and 1 mm of rounding only
    noisy = errors_m(swarm(gps_noise_m=1.0))
    assert noisy.std(axis=0) == pytest.approx([1.0, 1.0, 1.0], rel=0.1)
    assert abs(noisy.mean()) < 0.1
    again = errors_m(swarm(gps_noise_m=1.0))
    assert np.array_equal(noisy, again)  # seeded: the same swarm reports the same errors


def test_asynchronous_telemetry_keeps_each_uav_near_its_rate_on_a_clock_of_its_own():
    s = swarm(telemetry_jitter=0.2)
    rng = np.random.default_rng(0)
    s._next_telemetry_s = rng.uniform(0.0, 0.1, len(s.ids))
    sent = {k: [] for k in range(len(s.ids))}
    groups = []
    for tick in range(1, 1001):  # 10 s in ticks of 10 ms
        now = tick * 0.01
        members = s._due_members(now).tolist()
        groups.append(tuple(members))
        for k in members:
            sent[k].append(now)
    periods = np.concatenate([np.diff(t) for t in sent.values()])
    assert all(90 <= len(t) <= 110 for t in sent.values())  # 10 Hz each
    assert periods.min() >= 0.07 and periods.max() <= 0.13  # +-20 %, to the tick
    assert periods.std() > 0.01  # not one fixed period
    slotted = swarm()
    slots = [tuple(slotted._due_members(t * 0.01).tolist()) for t in range(1, 1001)]
    assert len(set(slots)) == slotted._slots  # the slots repeat; the clocks drift apart
    assert len(set(groups)) > 5 * slotted._slots


def test_queues_change_at_the_configured_rate_within_the_scenarios_range():
    s = swarm(queue_change_hz=0.5)
    before = s.queue_packets.copy()
    for _ in range(1000):  # 10 s
        s._change_queues(0.01)
    expected = 0.5 * 10 * len(s.ids)
    assert abs(s.queue_changes - expected) < 4 * np.sqrt(expected)
    low, high = CHANGED_QUEUE_RANGE
    assert ((low <= s.queue_packets) & (s.queue_packets <= high)).all()
    assert not np.array_equal(before, s.queue_packets)
    still = swarm()
    still._change_queues(10.0)
    assert still.queue_changes == 0


@pytest.mark.parametrize("bad", [{"telemetry_jitter": 1.0}, {"gps_noise_m": -1.0},
                                 {"queue_change_hz": float("inf")}])
def test_bad_disturbances_are_refused(bad):
    with pytest.raises(ValueError):
        swarm(**bad)


def test_the_queues_at_a_swarm_time_do_not_depend_on_the_ticks():
    """Two runs of one seed tick at other times; their queues agree at the same swarm time
    (the paired runs of the noise benchmark rely on it)."""
    fine, coarse = swarm(queue_change_hz=0.5), swarm(queue_change_hz=0.5)
    for _ in range(1000):
        fine._change_queues(0.01)
    for dt in (0.5, 2.37, 3.13, 4.0):  # 10 s in uneven steps
        coarse._change_queues(dt)
    assert fine.queue_changes == coarse.queue_changes > 0
    assert np.array_equal(fine.queue_packets, coarse.queue_packets)
