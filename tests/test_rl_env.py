"""The Gymnasium environment: API conformance, locality, rewards, options, and our learners through it.

The environment must be the MDP that ``learn_route`` learns on, seen from the packet's holder:
the same hop delays and rewards, computed per hop taken, and the same learned paths.
"""

import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")  # in the `test` extra; the core does not need it

from gymnasium.utils.env_checker import check_env  # noqa: E402

import mavroute.rl.env  # noqa: E402,F401  (registers mavroute/Routing-v0)
from mavroute import scenario  # noqa: E402
from mavroute.delay import path_delay_s  # noqa: E402
from mavroute.importance import attack_targets  # noqa: E402
from mavroute.optimum import optimal_route  # noqa: E402
from mavroute.rl import PAPER, TUNED, RoutingEnv, learn_route  # noqa: E402
from mavroute.rl.env import ENV_ID, greedy_geographic, greedy_rollout, train_tabular  # noqa: E402
from mavroute.rl.mdp import RoutingMDP, initial_q  # noqa: E402


def swarm(n=20, seed=0, area_m=1000.0):
    return scenario.generate(n, seed, area_m=area_m).topology()


def multi_hop_flows(count, sizes=(10, 15, 20), area_m=1500.0):
    """Seeded small swarms with a flow whose Dijkstra path has at least two hops."""
    found, k = [], 0
    while len(found) < count:
        n = sizes[k % len(sizes)]
        topo = swarm(n, seed=500 + k, area_m=area_m)
        k += 1
        best = optimal_route(topo.delay_s, 0, n - 1)
        if best.path is not None and best.hops >= 2:
            found.append((topo, best))
    return found


def slot_of(obs, node):
    """The action slot that sends to ``node`` (an index)."""
    return int(np.flatnonzero(obs["neighbours"] == node)[0])


def walk(env, obs, path):
    """Step ``env`` from observation ``obs`` along ``path``; returns the rewards and last info."""
    info = None
    rewards = []
    for nxt in path[1:]:
        obs, r, terminated, truncated, info = env.step(slot_of(obs, nxt))
        rewards.append(r)
    return rewards, info


# -- API -----------------------------------------------------------------------------------------


def test_registered_env_passes_gymnasium_check_env_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make(ENV_ID)
        check_env(env.unwrapped)


@pytest.mark.parametrize("options", [
    {"queues": "random"}, {"queues": "load"}, {"reward": "paper", "flow": (0, 5)},
    {"attack": "static", "attack_k": 2}, {"attack": "sequential", "attack_k": 2},
    {"attack": "path", "attack_episode": 1, "attack_k": 1}, {"max_steps": 3},
    {"nodes": 40, "scenario_seed": 3},
])
def test_every_option_passes_check_env(options):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make(ENV_ID, **options).unwrapped)


def test_make_after_import_builds_a_routing_env_with_the_given_options():
    env = gym.make(ENV_ID, nodes=12, flow=(0, 11), reward="paper")
    assert isinstance(env.unwrapped, RoutingEnv)
    obs, _ = env.reset(seed=1)
    assert (int(obs["current"]), int(obs["destination"])) == (0, 11)
    assert env.unwrapped.n == 12 and env.unwrapped.reward_kind == "paper"


def test_bad_options_are_clear_errors():
    for kwargs, match in (({"reward": "x"}, "reward"), ({"queues": "x"}, "queues"),
                          ({"attack": "x"}, "attack"), ({"flow": (0, 99)}, "outside"),
                          ({"flow": (3, 3)}, "differ"), ({"attack_k": -1}, ">= 0"),
                          ({"max_steps": 0}, "max_steps")):
        with pytest.raises(ValueError, match=match):
            RoutingEnv(nodes=10, **kwargs)
    env = RoutingEnv(nodes=10)
    for flow, match in (((0, 10), "outside"), ((4, 4), "differ")):
        with pytest.raises(ValueError, match=match):
            env.reset(seed=0, options={"flow": flow})
    lonely = scenario.generate(2, 0, area_m=1.0).topology()     # 2 UAVs closer than O_min
    with pytest.raises(ValueError, match="no links"):
        RoutingEnv(lonely)


# -- what the agent sees ---------------------------------------------------------------------------


def test_observation_is_the_holders_neighbourhood_padded_to_the_largest_degree():
    topo = swarm(25, seed=4)
    env = RoutingEnv(topo, flow=(3, 17))
    obs, info = env.reset(seed=0)
    nb = np.flatnonzero(topo.links[3])
    k = nb.size
    assert env.action_space.n == env.max_degree == int(topo.links.sum(axis=1).max())
    assert obs["neighbours"][:k].tolist() == nb.tolist()
    assert (obs["neighbours"][k:] == -1).all()
    np.testing.assert_allclose(obs["distance_m"][:k], topo.distance_m[3, nb], rtol=1e-6)
    np.testing.assert_allclose(obs["queue_packets"][:k], topo.queue_packets[nb])
    np.testing.assert_allclose(obs["to_destination_m"][:k], topo.distance_m[nb, 17], rtol=1e-6)
    assert not obs["distance_m"][k:].any() and not obs["queue_packets"][k:].any()
    assert info["action_mask"].tolist() == [1] * k + [0] * (env.max_degree - k)
    assert np.array_equal(env.action_masks(), info["action_mask"])


def test_the_mask_is_int8_so_that_discrete_sample_takes_it_and_draws_only_live_slots():
    env = RoutingEnv(swarm(20, seed=4), flow=(0, 19))
    _, info = env.reset(seed=0)
    mask = env.action_masks()
    assert mask.dtype == np.int8 and info["action_mask"].dtype == np.int8
    env.action_space.seed(0)
    draws = {int(env.action_space.sample(mask=mask)) for _ in range(200)}
    assert draws == set(np.flatnonzero(mask).tolist())


def test_max_degree_pads_the_action_slots_so_that_one_policy_fits_other_swarms():
    small, other = swarm(10, seed=0), swarm(10, seed=3)
    envs = [RoutingEnv(t, max_degree=9) for t in (small, other)]
    assert all(e.action_space.n == 9 and e.observation_space["neighbours"].shape == (9,)
               for e in envs)
    obs, info = envs[1].reset(seed=0)
    k = int(other.links[int(obs["current"])].sum())
    assert info["action_mask"].tolist() == [1] * k + [0] * (9 - k)
    with pytest.raises(ValueError, match="largest degree"):
        RoutingEnv(small, max_degree=1)


def test_action_masks_before_reset_is_all_zero_and_step_before_reset_is_a_clear_error():
    env = RoutingEnv(swarm(20, seed=4), flow=(0, 19))
    mask = env.action_masks()
    assert mask.dtype == np.int8 and mask.shape == (env.max_degree,) and not mask.any()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    _, info = env.reset(seed=0)
    assert info["action_mask"].any()


def test_greedy_geographic_sends_to_the_live_neighbour_nearest_the_destination():
    topo = swarm(30, seed=1)
    env = RoutingEnv(topo, flow=(0, 17))
    obs, info = env.reset(seed=0)
    a = greedy_geographic(obs, info["action_mask"])
    live = np.flatnonzero(info["action_mask"])
    nearest = min(live, key=lambda k: (topo.distance_m[obs["neighbours"][k], 17], k))
    assert a == nearest
    assert greedy_geographic(obs, np.zeros_like(info["action_mask"])) == -1


class NoDelayMatrix:
    """A Topology stand-in that refuses to show its delay matrix."""

    def __init__(self, topology):
        self._topology = topology

    def __getattr__(self, name):
        if name == "delay_s":
            raise AssertionError("the environment read the delay matrix")
        return getattr(self._topology, name)


@pytest.mark.parametrize("options", [{}, {"queues": "load"}, {"queues": "random"},
                                     {"attack": "static", "attack_k": 2, "attack_step": 1},
                                     {"attack": "sequential", "attack_k": 2},
                                     {"attack": "path", "attack_episode": 1}])
def test_the_environment_never_reads_the_delay_matrix(options):
    """Rewards come from the hop taken (its distance, rate and the sender's queue) only."""
    env = RoutingEnv(swarm(20, seed=2), **options)
    env.topology = NoDelayMatrix(env.topology)
    env.action_space.seed(0)
    env.reset(seed=0)
    for _ in range(200):
        mask = env.action_masks()
        action = int(env.action_space.sample(mask=mask.astype(np.int8))) if mask.any() else 0
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()


# -- rewards -------------------------------------------------------------------------------------


def test_each_hop_pays_minus_100_times_its_delay_and_the_return_is_the_path_delay():
    topo, best = multi_hop_flows(1)[0]
    env = RoutingEnv(topo, flow=(best.path[0], best.path[-1]))
    obs, _ = env.reset(seed=0)
    rewards, info = walk(env, obs, best.path)
    hops = list(zip(best.path[:-1], best.path[1:]))
    assert rewards == [-100.0 * topo.delay_s[i, j] for i, j in hops]     # bit for bit
    assert info["delivered"] and info["path"] == best.path
    assert info["delay_s"] == pytest.approx(path_delay_s(topo.delay_s, best.path))
    assert sum(rewards) == pytest.approx(-100.0 * best.delay_s)


def test_the_paper_reward_makes_the_hop_into_the_destination_free():
    topo, best = multi_hop_flows(1)[0]
    env = RoutingEnv(topo, flow=(best.path[0], best.path[-1]), reward="paper")
    obs, _ = env.reset(seed=0)
    rewards, _ = walk(env, obs, best.path)
    mdp = RoutingMDP(topo.delay_s, best.path[-1], reward="paper")
    assert rewards == mdp.rewards(best.path).tolist()
    assert rewards[-1] == 0.0 and all(r < 0 for r in rewards[:-1])


def test_an_invalid_action_takes_no_hop_and_costs_the_invalid_action_reward():
    env = RoutingEnv(swarm(20, seed=4), flow=(0, 19), invalid_action_reward=-5.0)
    obs, info = env.reset(seed=0)
    dead = int(np.flatnonzero(info["action_mask"] == 0)[0])
    obs2, r, terminated, truncated, info2 = env.step(dead)
    assert r == -5.0 and int(obs2["current"]) == 0 and info2["path"] == [0]
    assert not terminated and not truncated


def test_an_episode_is_truncated_at_the_step_bound():
    env = RoutingEnv(swarm(20, seed=4), flow=(0, 19), max_steps=3, invalid_action_reward=-1.0)
    _, info = env.reset(seed=0)
    dead = int(np.flatnonzero(info["action_mask"] == 0)[0])
    flags = [env.step(dead)[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


# -- options -------------------------------------------------------------------------------------


def test_reset_with_a_seed_repeats_random_flows_and_queues_and_other_seeds_differ():
    env = RoutingEnv(swarm(30, seed=1), queues="random", queue_range=(1, 9))

    def episodes(seed):
        out = [env.reset(seed=seed)[0]]
        out += [env.reset()[0] for _ in range(4)]
        return [(int(o["current"]), int(o["destination"]), o["queue_packets"].tolist())
                for o in out]

    assert episodes(5) == episodes(5)
    assert episodes(5) != episodes(6)
    queues = [q for e in episodes(5) for q in e[2]]
    assert min(queues) >= 0 and max(queues) <= 9
    assert len({tuple(e[2]) for e in episodes(5)}) > 1          # redrawn per episode


def test_random_flows_join_two_connected_uavs():
    topo = swarm(30, seed=0, area_m=3000.0)       # sparse: several components
    env = RoutingEnv(topo)
    env.reset(seed=0)
    for _ in range(30):
        obs, _ = env.reset()
        s, d = int(obs["current"]), int(obs["destination"])
        assert s != d and optimal_route(topo.delay_s, s, d).path is not None


def test_load_dependent_queues_grow_with_the_packets_a_uav_sends():
    topo, best = multi_hop_flows(1)[0]
    s, d = best.path[0], best.path[-1]
    env = RoutingEnv(topo, flow=(s, d), queues="load", load_packets=2)
    first, _ = walk(env, env.reset(seed=0)[0], best.path)
    second, _ = walk(env, env.reset()[0], best.path)
    obs, *_ = env.step(slot_of(env.reset()[0], best.path[1]))
    assert obs["queue_packets"][slot_of(obs, s)] == topo.queue_packets[s] + 3 * 2  # 3 sent
    assert all(b < a for a, b in zip(first, second))     # every hop slower the second time
    assert walk(env, env.reset(seed=0)[0], best.path)[0] == first   # reset(seed): base queues


def test_a_static_nirm_attack_hits_mid_episode_and_stays_until_a_seeded_reset():
    topo = swarm(30, seed=3)
    env = RoutingEnv(topo, flow=(0, 29), attack="static", attack_k=3, attack_step=2)
    expected = attack_targets(topo, 3, protected={topo.ids[0], topo.ids[29]})
    _, info = env.reset(seed=0)
    assert info["attacked_ids"] == ()
    env.action_space.seed(0)
    _, _, terminated, truncated, info = env.step(int(np.flatnonzero(info["action_mask"])[0]))
    assert info["attacked_now"] == () and not terminated
    *_, info = env.step(int(np.flatnonzero(info["action_mask"])[0]))
    assert list(info["attacked_now"]) == expected and list(info["attacked_ids"]) == expected
    obs, info = env.reset()
    assert list(info["attacked_ids"]) == expected
    dead = set(topo.indices(expected))
    live = {int(j) for j, m in zip(obs["neighbours"], info["action_mask"]) if m}
    assert not live & dead and live == set(np.flatnonzero(topo.links[0])) - dead
    _, info = env.reset(seed=0)
    assert info["attacked_ids"] == () and info["action_mask"].sum() == topo.links[0].sum()


def test_a_sequential_attack_is_attack_targets_sequential():
    topo = swarm(30, seed=3)
    env = RoutingEnv(topo, flow=(0, 29), attack="sequential", attack_k=3, attack_step=0)
    _, info = env.reset(seed=0)
    assert list(info["attacked_now"]) == attack_targets(
        topo, 3, protected={topo.ids[0], topo.ids[29]}, sequential=True)


def test_a_path_attack_destroys_the_relays_of_the_route_in_use():
    topo, best = multi_hop_flows(1)[0]
    s, d = best.path[0], best.path[-1]
    env = RoutingEnv(topo, flow=(s, d), attack="path", attack_k=5, attack_episode=1,
                     attack_step=0)
    walk(env, env.reset(seed=0)[0], best.path)
    obs, info = env.reset()
    assert list(info["attacked_now"]) == topo.node_ids(best.path[1:-1])
    assert not info["action_mask"][slot_of(obs, best.path[1])]


def test_a_packet_on_an_attacked_uav_is_lost():
    topo, best = multi_hop_flows(1)[0]
    s, d = best.path[0], best.path[-1]
    env = RoutingEnv(topo, flow=(s, d), attack="path", attack_k=1, attack_episode=1,
                     attack_step=1)
    walk(env, env.reset(seed=0)[0], best.path)
    obs, _ = env.reset()
    _, _, terminated, truncated, info = env.step(slot_of(obs, best.path[1]))  # then it is hit
    assert terminated and info["lost"] and not info["delivered"] and not truncated


# -- our learners through the environment ----------------------------------------------------------

CONFIGS = [
    ("sarsa-lambda", TUNED, "hop-bound"),
    ("sarsa-lambda", TUNED.with_(q_init="zero"), "zero"),
    ("q-learning", TUNED.with_(q_init="zero"), "zero"),
    # the paper's parameters need many more episodes: the whole-run checks are slow
    pytest.param("sarsa-lambda", PAPER, "zero", marks=pytest.mark.slow),
    pytest.param("sarsa-lambda", PAPER.with_(traces="replacing"), "zero", marks=pytest.mark.slow),
]


@pytest.mark.parametrize("algorithm,params,q_init", CONFIGS,
                         ids=["tuned-hop-bound", "tuned-zero", "q-learning-zero", "paper",
                              "paper-replacing"])
def test_our_learners_through_the_env_learn_what_learn_route_learns(algorithm, params, q_init):
    """A tabular driver that sees only the environment's interface (train_tabular) runs our
    update rules and policy for the same number of episodes with the same seed as
    ``learn_route(..., episodes=K)``: the Q-tables agree bit for bit on every action, and the
    greedy paths agree with each other and with Dijkstra.

    Why a fixed episode count and a handed-in initial Q, not ``learn_route``'s defaults: its
    default (TUNED, ``episodes=None``) adds two things an agent that sees only local
    observations cannot do. The hop-bound initial Q needs every node's hop count to the
    destination and the network's cheapest link (a global read), so for "tuned-hop-bound" it
    is computed outside the environment and handed to the driver, as a warm start would be.
    The certified stopping rule sweeps the whole reward matrix (a Bellman-residual check on the
    known model), so both sides run a fixed K episodes instead, which is the paper's way
    (with ``episodes`` given, learn_route skips the stopping rule). The "zero" and "paper"
    configurations start from Q = 0, the paper's initialisation, which needs nothing global.
    """
    episodes = 3000 if params.alpha == PAPER.alpha else 200
    for topo, best in multi_hop_flows(5):
        s, d = best.path[0], best.path[-1]
        ref = learn_route(topo.delay_s, s, d, algorithm=algorithm, params=params,
                          episodes=episodes, seed=11)
        start = None
        if q_init == "hop-bound":
            start = initial_q(RoutingMDP(topo.delay_s, d), "hop-bound", params.gamma)
        env = gym.make(ENV_ID, topology=topo, flow=(s, d))
        returns = []
        q_values = train_tabular(env, algorithm, params, episodes=episodes, seed=11,
                                 q_values=start, on_episode=lambda r, k: returns.append(r))
        actions = np.isfinite(ref.q_table.values)
        assert np.array_equal(q_values[actions], ref.q_table.values[actions])
        assert returns == ref.rewards
        path = greedy_rollout(env, q_values)
        assert path == ref.path == best.path


def test_the_default_certified_learner_and_the_env_driver_reach_the_same_dijkstra_path():
    for topo, best in multi_hop_flows(5):
        s, d = best.path[0], best.path[-1]
        env = RoutingEnv(topo, flow=(s, d))
        q_values = train_tabular(env, "sarsa-lambda", TUNED, episodes=200, seed=0)
        assert greedy_rollout(env, q_values) == learn_route(topo.delay_s, s, d).path == best.path


@pytest.mark.parametrize("attack", ["static", "path"])
def test_our_learners_recover_through_the_env_from_an_attack_mid_episode(attack):
    """100 episodes on the intact swarm, then two UAVs destroyed one hop into episode 100
    (the NIRM top 2, or the relays of the route in use), then 300 more: Sarsa and Q-learning
    end on the attacked swarm's Dijkstra path (or find none where the attack cut the flow). Sarsa(lambda) without the certified stopping
    rule (which needs the whole reward matrix, so no env-only agent has it) ends within 1 %:
    its traces can leave a better hop underestimated and never retried (docs/LEARNERS.md)."""
    cut = 0
    for topo, best in multi_hop_flows(8, sizes=(20, 30), area_m=1200.0):
        s, d = best.path[0], best.path[-1]
        for algorithm in ("sarsa", "q-learning", "sarsa-lambda"):
            env = RoutingEnv(topo, flow=(s, d), attack=attack, attack_k=2, attack_episode=100,
                             attack_step=1)
            q_values = train_tabular(env, algorithm, TUNED, episodes=400, seed=0)
            after = topo.with_attacked(env.attacked_ids).delay_s
            best_after = optimal_route(after, s, d)
            path = greedy_rollout(env, q_values)
            if best_after.path is None:           # the attack cut the flow off
                assert path is None
            elif algorithm == "sarsa-lambda":
                assert path_delay_s(after, path) <= best_after.delay_s * 1.01
            else:
                assert path == best_after.path
        cut += best_after.path != best.path
    assert cut >= (6 if attack == "path" else 1)      # the attack changed most routes


def test_train_tabular_refuses_what_it_does_not_implement():
    env = RoutingEnv(nodes=10)
    with pytest.raises(ValueError, match="unknown algorithm"):
        train_tabular(env, "dqn")
    with pytest.raises(ValueError, match="mask_revisits"):
        train_tabular(env, params=TUNED.with_(mask_revisits=True))


# -- an agent from a well-kept library ----------------------------------------------------------


@pytest.mark.slow
def test_the_maskable_ppo_example_learns_to_route_on_a_small_swarm():
    """docs/examples/maskable_ppo.py with its defaults (10 UAVs, 20,000 steps, seed 0): on
    the training swarm the greedy masked policy delivers nearly every flow close to
    Dijkstra's delay, and the table holds it and greedy geographic forwarding on 5 unseen
    swarms. Runs only with the `examples` extra (stable-baselines3, sb3-contrib, torch), never
    a core or test dependency."""
    pytest.importorskip("sb3_contrib", reason="the `examples` extra is not installed")
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "docs" / "examples" / "maskable_ppo.py"
    spec = importlib.util.spec_from_file_location("maskable_ppo_example", path)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    result = example.main([])
    assert set(result) == {(policy, where) for policy in ("MaskablePPO", "greedy geographic")
                           for where in ("training swarm", "5 unseen swarms")}
    trained = result[("MaskablePPO", "training swarm")]
    assert trained["flows"] == 100 and trained["delivered"] >= 90
    assert 1.0 <= trained["median delay / Dijkstra"] <= 1.2
    assert result[("greedy geographic", "5 unseen swarms")]["flows"] == 500
