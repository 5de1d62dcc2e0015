"""The service's engine as a routing mode of the field world (sim.service_mode.ServiceMode)."""

from __future__ import annotations

import numpy as np
import pytest

from sim.loss import LossModel
from sim.mobility import RandomWaypoint
from sim.service_mode import ServiceMode
from sim.world import FieldConfig, FieldWorld, FixedLinks, RadioLinks

# A diamond: 0 and 3 are 800 m apart (no link), relays 1 and 2 link them both. Relay 1 is
# nearer the line, so on empty queues the model prefers it.
DIAMOND_M = [[0, 0, 100], [400, 40, 100], [400, -90, 100], [800, 0, 100]]


def diamond_world(mode, seed: int = 1, **config) -> FieldWorld:
    mobility = RandomWaypoint(DIAMOND_M, 0.0, np.random.default_rng(0))
    cfg = FieldConfig(telemetry_period_s=0.2, track_optimum=False, **config)
    return FieldWorld(RadioLinks(mobility, loss=LossModel(enabled=False)), mode, cfg, seed=seed)


def test_model_mode_routes_round_a_relay_its_queue_status_shows_congested():
    mode = ServiceMode("model", flows=[(0, 3), (1, 3)])
    world = diamond_world(mode)
    world.poisson_traffic(300, 2.0, pairs=[(0, 3)])
    world.poisson_traffic(12_000, 2.0, pairs=[(1, 3)])  # relay 1 sends near its capacity
    world.run_until(2.0)
    assert mode.route(0, 3) == [0, 2, 3]
    assert world.counters["delivered"] > 0.8 * world.counters["created"]
    kinds = mode.messages
    assert kinds["fix"] == 4 * 11          # at 0, 0.2, ..., 2.0 s, four UAVs
    assert kinds["queue"] == 4 * 4         # at 0.5, 1, 1.5 and 2 s
    assert kinds["hop_report"] == world.counters["data_hops"]
    assert kinds["push"] > 0 and kinds["flow"] == 0
    assert mode.control_messages == sum(kinds.values())


def test_a_packet_with_no_route_asks_for_a_flow_once():
    mode = ServiceMode("model")
    world = diamond_world(mode)
    world.send(0, 3, at_s=0.505)
    world.send(0, 3, at_s=0.506)
    world.send(0, 3, at_s=1.5)
    world.run_until(2.0)
    assert mode.messages["flow"] == 1
    assert world.counters["dropped_no_route"] == 2
    assert world.counters["delivered"] == 1


def test_service_mode_needs_positions_and_telemetry():
    with pytest.raises(ValueError, match="positions"):
        FieldWorld(FixedLinks(3, [(0, 1), (1, 2)]), ServiceMode())
    mobility = RandomWaypoint(DIAMOND_M, 0.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="telemetry"):
        FieldWorld(RadioLinks(mobility), ServiceMode())
    with pytest.raises(ValueError, match="learning"):
        ServiceMode("psychic")
    with pytest.raises(ValueError, match="explore"):
        ServiceMode("online", explore=1.5)
