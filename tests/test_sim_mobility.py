"""Random-waypoint mobility of the simulated swarm (sim/mobility.py)."""

import numpy as np
import pytest

from sim.mobility import Area, RandomWaypoint


def _swarm(speed_mps, n=50, seed=3):
    area = Area()
    rng = np.random.default_rng(seed)
    return RandomWaypoint(area.sample_m(rng, n), speed_mps, rng, area)


def test_static_swarm_never_moves():
    m = _swarm(0.0)
    start = m.positions_m.copy()
    for _ in range(100):
        m.step(0.1)
    assert np.array_equal(m.positions_m, start)
    assert not m.velocity_mps.any()


def test_each_step_moves_at_most_speed_times_dt():
    m = _swarm(15.0)
    for _ in range(200):
        before = m.positions_m.copy()
        m.step(0.1)
        moved_m = np.linalg.norm(m.positions_m - before, axis=1)
        assert (moved_m <= 1.5 + 1e-9).all()
    # Far from their waypoints, UAVs move exactly speed * dt.
    assert np.isclose(moved_m, 1.5).sum() > len(moved_m) // 2


def test_uavs_stay_in_the_papers_box():
    m = _swarm(50.0)
    for _ in range(2000):
        m.step(0.5)
        p = m.positions_m
        assert (p[:, :2] >= 0).all() and (p[:, :2] <= 1000).all()
        assert (p[:, 2] >= 130).all() and (p[:, 2] <= 140).all()


def test_a_uav_reaching_its_waypoint_draws_a_new_one():
    rng = np.random.default_rng(0)
    m = RandomWaypoint([[500.0, 500.0, 135.0]], 10.0, rng)
    first = m.waypoints_m.copy()
    m.positions_m[:] = first - [[1.0, 0.0, 0.0]]   # one metre short
    m.step(1.0)
    assert np.allclose(m.positions_m, first)
    assert not np.allclose(m.waypoints_m, first)


def test_velocity_is_the_last_steps_displacement_rate():
    m = _swarm(20.0, n=5)
    before = m.positions_m.copy()
    m.step(0.25)
    assert np.allclose(m.velocity_mps, (m.positions_m - before) / 0.25)


def test_negative_speed_is_rejected():
    with pytest.raises(ValueError, match="speed"):
        _swarm(-1.0)
