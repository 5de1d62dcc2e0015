"""The learn-attack-recover job (mavroute.recovery) against Dijkstra on small swarms."""

import math

import pytest

from mavroute.importance import attack_targets
from mavroute.optimum import optimal_route
from mavroute.recovery import recover_route
from mavroute.scenario import generate
from mavroute.topology import build_topology


@pytest.fixture(scope="module")
def swarm():
    return generate(20, seed=3).topology()


def dijkstra_ids(topo, source, destination):
    best = optimal_route(topo.delay_s, topo.index(source), topo.index(destination))
    return None if best.path is None else topo.node_ids(best.path), best.delay_s


@pytest.mark.parametrize("flow", [(2, 11), (11, 13), (8, 11), (1, 9)])
def test_recovered_path_is_dijkstras_on_the_attacked_swarm(swarm, flow):
    run = recover_route(swarm, *flow, attack=3)
    after = swarm.with_attacked(run.attacked)
    path, delay_s = dijkstra_ids(after, *flow)
    assert run.recovered.path == path
    assert run.recovered.delay_s == pytest.approx(delay_s)
    assert run.recovered.optimal_delay_s == pytest.approx(delay_s)
    assert run.original.path == dijkstra_ids(swarm, *flow)[0]
    assert not set(run.recovered.path) & set(run.attacked)
    assert run.attacked_topology.attacked == after.attacked


def test_the_attack_is_the_nirm_selection_sparing_the_endpoints(swarm):
    run = recover_route(swarm, 2, 11, attack=3, algorithm="dijkstra")
    assert run.attacked == attack_targets(swarm, 3, protected={2, 11})
    assert run.original.path == [2, 7, 15, 11] and 7 in run.attacked


def test_endpoints_are_never_attacked_even_when_almost_all_uavs_are(swarm):
    run = recover_route(swarm, 4, 17, attack=len(swarm.ids), algorithm="dijkstra")
    assert sorted(run.attacked) == sorted(set(swarm.ids) - {4, 17})
    assert 4 not in run.attacked and 17 not in run.attacked


def test_given_attacked_come_first_and_the_ranking_is_made_without_them(swarm):
    run = recover_route(swarm, 2, 11, attacked=[7], attack=2, algorithm="dijkstra")
    assert run.attacked[0] == 7
    assert run.attacked[1:] == attack_targets(swarm.with_attacked([7]), 2, protected={2, 11})


def test_a_cut_flow_reports_reachable_false():
    line = build_topology([1, 2, 3], [[0, 0, 0], [100, 0, 0], [200, 0, 0]], [1, 1, 1],
                          links=[(1, 2), (2, 3)])
    for algorithm in ("sarsa-lambda", "dijkstra"):
        run = recover_route(line, 1, 3, attack=1, algorithm=algorithm)
        assert run.original.path == [1, 2, 3] and run.original.reachable
        assert run.attacked == [2]
        assert run.recovered.path is None and not run.recovered.found
        assert run.recovered.reachable is False and run.recovered.hops is None
        assert math.isinf(run.recovered.delay_s) and math.isinf(run.recovered.optimal_delay_s)


def test_without_an_attack_there_is_no_recovery(swarm):
    run = recover_route(swarm, 2, 11)
    assert run.attacked == [] and run.recovered is None and run.final is run.original
    assert run.original.learned is not None and run.original.episodes == run.original.learned.episodes


def test_dijkstra_runs_no_episode_and_keeps_no_q(swarm):
    run = recover_route(swarm, 11, 13, attack=3, algorithm="dijkstra")
    assert run.original.learned is None and run.recovered.learned is None
    assert run.original.episodes == run.recovered.episodes == 0
    assert run.final is run.recovered


def test_a_run_is_deterministic_for_its_seeds(swarm):
    kwargs = dict(attack=3, algorithm="sarsa", episodes=30, seed=4, recovery_seed=9)
    a, b = recover_route(swarm, 2, 11, **kwargs), recover_route(swarm, 2, 11, **kwargs)
    assert a.recovered.learned.rewards == b.recovered.learned.rewards
    assert a.original.learned.rewards == b.original.learned.rewards
    assert a.recovered.episodes == a.original.episodes == 30


@pytest.mark.parametrize("args, kwargs, message", [
    ((99, 9), {}, "source 99"),
    ((1, 1), {}, "must differ"),
    ((1, 9), {"attacked": [9]}, "source or destination"),
    ((1, 9), {"attacked": [77]}, "unknown"),
])
def test_bad_input_raises_value_error_naming_it(swarm, args, kwargs, message):
    with pytest.raises(ValueError, match=message):
        recover_route(swarm, *args, **kwargs)
