"""The paper's learners as field-world modes (sim.learner_modes): the picture they plan on,
their pushes, their control messages, attacks and silent UAVs."""

from __future__ import annotations

import numpy as np
import pytest

from mavroute.optimum import optimal_route
from sim.learner_modes import LearnerMode
from sim.loss import LossModel
from sim.mobility import RandomWaypoint
from sim.world import FieldConfig, FieldWorld, RadioLinks

LINE = [[0, 0, 130], [300, 0, 130], [600, 0, 130]]
DIAMOND = [[0, 0, 130], [300, 200, 130], [300, -250, 130], [600, 0, 130]]
"""0 reaches 3 over 1 (2 x 361 m) or over 2 (2 x 391 m); 0-3 is 600 m, out of range."""


def planned(world, mode, at_s):
    """Run ``world`` past the plan at ``at_s`` and its CPU time: its first pushes are held."""
    before = mode.plan_cpu_s
    world.run_until(at_s)
    world.run_until(at_s + (mode.plan_cpu_s - before) + 1e-9)


def world_of(positions, mode, **config):
    mobility = RandomWaypoint(positions, 0.0, np.random.default_rng(0))
    cfg = dict(telemetry_period_s=0.5)
    cfg.update(config)
    return FieldWorld(RadioLinks(mobility, loss=LossModel(enabled=False)), mode,
                      FieldConfig(**cfg))


def test_the_model_equals_the_true_hop_cost_when_the_reports_are_exact():
    mode = LearnerMode([(0, 3)])
    world = world_of(DIAMOND, mode)
    world.run_until(1.0)
    model = mode.model_delay_s(1.0)
    truth = world.links.transmission_matrix_s(512)   # queues empty: tx + propagation
    assert np.array_equal(np.isfinite(model), np.isfinite(truth))
    finite = np.isfinite(truth)
    assert np.allclose(model[finite], truth[finite], rtol=1e-12)


def test_pushes_the_learned_path_and_counts_fixes_queue_reports_and_pushes():
    mode = LearnerMode([(0, 2)], "sarsa-lambda", "tuned", interval_s=1.0)
    world = world_of(LINE, mode)
    world.run_until(1.0)
    assert mode.table == {}                        # planned at 1.0; pushed after its CPU time
    world.run_until(1.0 + mode.plan_cpu_s + 1e-9)  # the first plan's CPU time
    assert mode.table == {(0, 2): 1, (1, 2): 2}
    world.run_until(1.9)
    assert mode.pushed == mode.table
    # fixes at 0, 0.5, 1.0, 1.5 from 3 UAVs; QUEUE_STATUS at 0.5, 1.0, 1.5 from each;
    # 2 pushes, each sent 3 times (2 repeats 0.15 s apart)
    assert mode.control_messages == 12 + 9 + 2 * 3
    assert world.control.sent == {"queue": 9, "push": 6}
    world.run_until(2.9)                           # same route at 2.0: no new push
    assert mode.control_messages == 12 + 9 + 6 + (6 + 6)
    world.send(0, 2)
    world.run_until(3.0)
    assert [d.hops for d in world.deliveries] == [2]


def test_a_lost_push_leaves_the_uav_on_what_it_held():
    from sim.control import ControlConfig

    mode = LearnerMode([(0, 2)], repeats=0)
    world = world_of(LINE, mode, control=ControlConfig(latency_s=0.01, loss=0.999999))
    world.run_until(1.5)
    assert mode.pushed == {(0, 2): 1, (1, 2): 2} and mode.table == {}
    assert world.control.lost["push"] == 2


@pytest.mark.parametrize("algorithm", ["sarsa-lambda", "sarsa", "q-learning"])
@pytest.mark.parametrize("preset", ["paper", "tuned"])
def test_every_learner_and_preset_routes_the_diamond_optimally(algorithm, preset):
    mode = LearnerMode([(0, 3)], algorithm, preset, episode_budget=3000)
    world = world_of(DIAMOND, mode)
    planned(world, mode, 1.0)
    path = [0]
    while path[-1] != 3 and len(path) < 5:
        path.append(mode.next_hop(path[-1], 3, 1.0))
    best = optimal_route(mode.model_delay_s(1.0), 0, 3)
    assert path == best.path == [0, 1, 3]
    assert mode.episodes >= 1 and mode.interactions >= 2 * mode.episodes
    assert mode.name == f"{algorithm}-{preset}"


def test_an_attack_notice_replans_around_the_victim_at_once():
    mode = LearnerMode([(0, 3)])
    world = world_of(DIAMOND, mode)
    planned(world, mode, 1.0)
    relay = mode.next_hop(0, 3, 1.0)
    other = 3 - relay                              # 1 <-> 2
    before = mode.control_messages
    world.destroy(relay)
    world.run_until(1.2)
    cpu = mode.plan_cpu_s
    mode.on_attack([relay], 1.2)
    world.run_until(1.2 + (mode.plan_cpu_s - cpu) + 1e-9)   # the replan's CPU time, then pushes
    assert mode.next_hop(0, 3, 1.2) == other and mode.next_hop(other, 3, 1.2) == 3
    assert world.control.sent["push"] >= 2


def test_a_silent_uav_leaves_the_model_after_the_node_timeout():
    mode = LearnerMode([(0, 3)], node_timeout_s=2.0)
    world = world_of(DIAMOND, mode)
    planned(world, mode, 1.0)
    relay = mode.next_hop(0, 3, 1.0)
    world.destroy(relay)                           # no notice: its fixes just stop
    world.run_until(2.0)
    assert mode.next_hop(0, 3, 2.0) == relay       # last fix 1.0 s old: still trusted
    planned(world, mode, 4.0)
    assert mode.next_hop(0, 3, 4.0) == 3 - relay


def test_reported_queues_steer_the_route_to_the_idle_relay():
    mode = LearnerMode([(0, 3)])
    world = world_of(DIAMOND, mode)
    planned(world, mode, 1.0)
    relay = mode.next_hop(0, 3, 1.0)
    for _ in range(50):                            # a burst queued at the relay
        world.send(relay, 3, at_s=1.499)           # 50 x 67 us: still queued at 1.5
    world.run_until(1.5)
    assert world.queue_packets(relay) > 0          # and so says its QUEUE_STATUS of 1.5
    planned(world, mode, 2.0)
    assert mode.next_hop(0, 3, 2.0) == 3 - relay


def test_lost_queue_reports_keep_the_last_one_received():
    mode = LearnerMode([(0, 2)])
    world = world_of(LINE, mode, telemetry_loss=1.0)
    world.run_until(3.0)
    assert mode.table == {}                        # no fix ever arrived: no model, no route
    assert np.all(mode._queue_packets == 0)
    # 7 fixes each, all lost; QUEUE_STATUS at 0.5 .. 3.0 from each (the channel is free)
    assert mode.control_messages == 3 * 7 + 3 * 6


def test_bad_arguments_are_refused():
    for kwargs in ({"algorithm": "dijkstra"}, {"preset": "fast"}, {"interval_s": 0}):
        with pytest.raises(ValueError):
            LearnerMode([(0, 1)], **kwargs)
    with pytest.raises(ValueError):
        LearnerMode([])
    with pytest.raises(ValueError):
        LearnerMode([(1, 1)])
    with pytest.raises(ValueError):
        world_of(LINE, LearnerMode([(0, 7)]))
