"""Hand-checkable behaviour of the learners: trace order, rewards, unreachable, step bound, warm start."""

import numpy as np
import pytest

from mavroute.optimum import delays_to, optimal_route
from mavroute.rl import PAPER, TUNED, LearnerParams, QTable, RoutingMDP, learn_route
from mavroute.rl.certified import StoppingRule
from mavroute.rl.mdp import initial_q, warm_start_q
from mavroute.rl.policy import NO_ACTION, epsilon_greedy, greedy_path, path_td_errors
from mavroute.rl.evaluate import episodes_to_optimal
from mavroute.rl.train import ALGORITHMS
from mavroute.scenario import generate

INF = np.inf


def one_way_line(*hop_delays_s):
    """Directed line 0 -> 1 -> ... -> k: exactly one action per node, so no exploration."""
    n = len(hop_delays_s) + 1
    d = np.full((n, n), INF)
    for i, t in enumerate(hop_delays_s):
        d[i, i + 1] = t
    return d


def line(*hop_delays_s):
    """Undirected line 0 - 1 - ... - k with the given hop delays (both directions)."""
    d = one_way_line(*hop_delays_s)
    return np.where(np.isfinite(d), d, d.T)


# Sarsa(lambda), eq. (19)-(21): accumulate, update every pair, and only then decay.
# One-way line 0 -> 1 -> 2, r = -1 then -2 (T = 0.01 s and 0.02 s), Q = 0, alpha = gamma = lambda = 0.5.
#   step 1: delta = -1 + 0.5 * 0 - 0 = -1;  E(0,1) = 1;  Q(0,1) = -0.5;  E(0,1) -> 0.25
#   step 2: delta = -2 - 0 = -2;            E(1,2) = 1;  Q(0,1) = -0.5 + 0.5 * -2 * 0.25 = -0.75
#                                                        Q(1,2) = 0.5 * -2 = -1
# Decaying before (21) would give Q(0,1) = -0.125 - 0.0625 = -0.1875 and Q(1,2) = -0.5.
HAND = PAPER.with_(alpha=0.5, gamma=0.5, lam=0.5, epsilon=0.0)


def test_sarsa_lambda_updates_every_pair_before_decaying_the_traces():
    res = learn_route(one_way_line(0.01, 0.02), 0, 2, params=HAND, episodes=1)
    q_values = res.q_table.values
    assert q_values[0, 1] == pytest.approx(-0.75)
    assert q_values[1, 2] == pytest.approx(-1.0)
    assert q_values[0, 1] != pytest.approx(-0.1875)   # the decay-before-update bug


def test_traces_start_at_zero_in_each_episode():
    # Episode 2 from Q(0,1) = -0.75, Q(1,2) = -1:
    #   step 1: delta = -1 + 0.5 * -1 + 0.75 = -0.75; Q(0,1) = -1.125; E(0,1) -> 0.25
    #   step 2: delta = -2 + 1 = -1; Q(0,1) = -1.125 - 0.125 = -1.25; Q(1,2) = -1.5
    # A trace left over from episode 1 (E(1,2) = 0.25) would also move Q(1,2) in step 1.
    q_values = learn_route(one_way_line(0.01, 0.02), 0, 2, params=HAND, episodes=2).q_table.values
    assert q_values[0, 1] == pytest.approx(-1.25)
    assert q_values[1, 2] == pytest.approx(-1.5)


# Replacing against accumulating traces: one episode 0 -> 1 -> 0 -> 1 -> 2 on the line
# 0 - 1 - 2 takes (0, 1) twice. r = -1 a hop, Q = 0, alpha = 0.5, gamma = 1, lambda = 0.5.
#   step 1 (0,1): delta = -1;               E(0,1) = 1;   Q(0,1) = -0.5;   E(0,1) -> 0.5
#   step 2 (1,0): delta = -1 - 0.5 = -1.5;  E(1,0) = 1;   Q(0,1) = -0.5 - 0.375 = -0.875
#                                                         Q(1,0) = -0.75;  E -> 0.25, 0.5
#   step 3 (0,1) again, delta = -1 + 0 + 0.875 = -0.125:
#     accumulating E(0,1) = 0.25 + 1 = 1.25: Q(0,1) = -0.875 - 0.078125 = -0.953125
#     replacing    E(0,1) = 1:               Q(0,1) = -0.875 - 0.0625   = -0.9375
#     both: Q(1,0) = -0.75 - 0.5 * 0.125 * 0.5 = -0.78125; E(0,1) -> 0.625 or 0.5
#   step 4 (1,2) into the destination, delta = -1, E(1,2) = 1:
#     accumulating Q(0,1) = -0.953125 - 0.5 * 0.625 = -1.265625
#     replacing    Q(0,1) = -0.9375   - 0.5 * 0.5   = -1.1875
#     both: Q(1,2) = -0.5, Q(1,0) = -0.78125 - 0.5 * 0.25 = -0.90625
REVISIT = [(0, 1, 0), (1, 0, 1), (0, 1, 2), (1, 2, None)]   # (s, a, a'); None: terminal


def revisiting_episode(traces_kind: str) -> tuple[np.ndarray, list[float]]:
    """Runs REVISIT through sarsa_lambda.update; returns Q and E(0, 1) after step 3's (20)."""
    from mavroute.rl import sarsa_lambda
    params = PAPER.with_(alpha=0.5, gamma=1.0, lam=0.5, epsilon=0.0, traces=traces_kind)
    q_values = np.where(np.isfinite(line(1.0, 1.0)), 0.0, -INF)
    e = sarsa_lambda.Traces()
    seen = []
    for s, a, a_next in REVISIT:
        q_next = None if a_next is None else q_values[a]
        sarsa_lambda.update(q_values, e, s, a, -1.0, q_next, -1 if a_next is None else a_next,
                            params)
        seen.append(e.get(0, 1))
    return q_values, seen


def test_replacing_traces_differ_from_accumulating_only_on_a_revisit():
    acc, acc_e = revisiting_episode("accumulating")
    rep, rep_e = revisiting_episode("replacing")
    # E(0, 1) after each step's decay: equal until (0, 1) is taken again in step 3.
    assert acc_e == [0.5, 0.25, 0.625, 0.3125]
    assert rep_e == [0.5, 0.25, 0.5, 0.25]
    assert acc[0, 1] == -1.265625 and rep[0, 1] == -1.1875
    for q_values in (acc, rep):
        assert q_values[1, 0] == -0.90625 and q_values[1, 2] == -0.5


def test_traces_kind_is_the_papers_accumulating_unless_asked():
    from mavroute.rl.config import TRACES
    assert PAPER.traces == TUNED.traces == "accumulating" and "replacing" in TRACES
    with pytest.raises(ValueError, match="traces"):
        LearnerParams(traces="dutch")


def test_replacing_traces_equal_accumulating_on_a_path_without_revisits():
    # One-way line: no pair can be taken twice, so the kind of trace cannot matter.
    d = one_way_line(0.01, 0.02, 0.01)
    a = learn_route(d, 0, 3, params=HAND, episodes=5).q_table.values
    b = learn_route(d, 0, 3, params=HAND.with_(traces="replacing"), episodes=5).q_table.values
    assert np.array_equal(a, b)


def test_sarsa_moves_only_the_pair_just_taken():
    # Sarsa (18)-(19), same line and params: step 1 Q(0,1) = 0.5 * -1 = -0.5; step 2 Q(1,2) = -1.
    res = learn_route(one_way_line(0.01, 0.02), 0, 2, "sarsa", params=HAND, episodes=1)
    q_values = res.q_table.values
    assert (q_values[0, 1], q_values[1, 2]) == pytest.approx((-0.5, -1.0))


def test_q_learning_bootstraps_on_the_best_next_action_not_the_taken_one():
    # 0 -> 1, then from 1 either 1 -> 2 (T 0.03) or 1 -> 3 -> 2; Q(1,3) starts better (0 vs -1).
    d = np.full((4, 4), INF)
    d[0, 1], d[1, 2], d[1, 3], d[3, 2] = 0.01, 0.03, 0.01, 0.01
    p = PAPER.with_(alpha=1.0, gamma=1.0, epsilon=0.0)
    mdp = RoutingMDP(d, 2)
    q_values = initial_q(mdp, "zero")
    q_values[1, 2] = -1.0
    from mavroute.rl import q_learning
    # a' = 2 taken, but the max over Q(1, .) is Q(1,3) = 0
    delta = q_learning.update(q_values, None, 0, 1, -1.0, q_values[1], 2, p)
    assert delta == pytest.approx(-1.0)
    assert q_values[0, 1] == pytest.approx(-1.0)


# Reward (13): "paper" charges every hop but the one into the destination.
def test_objective_reward_charges_every_hop_and_paper_reward_frees_the_last_one():
    d = line(0.01, 0.02)   # 0 - 1 - 2, destination 2
    objective = learn_route(d, 0, 2, params=TUNED).q_table.values
    paper = learn_route(d, 0, 2, params=TUNED, reward="paper").q_table.values
    assert (objective[0, 1], objective[1, 2]) == pytest.approx((-3.0, -2.0), rel=1e-5)
    assert (paper[0, 1], paper[1, 2]) == pytest.approx((-1.0, 0.0), abs=1e-5)
    mdp = RoutingMDP(d, 2, reward="paper")
    assert mdp.rewards([0, 1, 2]).tolist() == [-1.0, 0.0]


@pytest.mark.parametrize("reward", ["objective", "paper"])
def test_single_rewards_are_the_floats_of_the_reward_matrix(reward):
    topo = generate(20, seed=4).topology()
    mdp = RoutingMDP(topo.delay_s, 7, reward=reward)
    s, a = np.nonzero(np.isfinite(mdp.delay_s))
    np.testing.assert_array_equal(mdp.rewards_of(s, a), mdp.reward_matrix[s, a])
    some = slice(0, 50)
    assert [mdp.reward(i, j) for i, j in zip(s[some], a[some])] == \
        mdp.reward_matrix[s[some], a[some]].tolist()
    assert np.all(mdp.reward_matrix[~np.isfinite(mdp.delay_s)] == -INF)


def test_mdp_shares_a_read_only_matrix_with_no_self_links_and_copies_any_other():
    d = line(0.01, 0.02)
    np.fill_diagonal(d, INF)
    d.flags.writeable = False
    assert RoutingMDP(d, 2).delay_s is d                 # nobody can change it under the MDP
    writable = line(0.01, 0.02)
    writable[1, 1] = 0.0                                 # a self-link: cleared in the copy
    mdp = RoutingMDP(writable, 2)
    assert mdp.delay_s is not writable and mdp.delay_s[1, 1] == INF and writable[1, 1] == 0.0
    self_link = d.copy()
    self_link[0, 0] = 1.0
    self_link.flags.writeable = False
    assert RoutingMDP(self_link, 2).delay_s[0, 0] == INF


@pytest.mark.parametrize("bad", [np.nan, -1e-3])
def test_a_nan_or_negative_delay_is_a_clear_error_for_the_learner_and_for_dijkstra(bad):
    d = line(0.01, 0.02, 0.01)
    d[3, 1] = bad                                    # off every path from 0 to 3
    for call in (lambda: learn_route(d, 0, 3), lambda: optimal_route(d, 0, 3),
                 lambda: delays_to(d, 3)):
        with pytest.raises(ValueError, match=r"delays >= 0 or inf .* \(3, 1\) is"):
            call()
    d[3, 1] = 0.0                                    # zero is a delay: accepted
    assert learn_route(d, 0, 3).path == optimal_route(d, 0, 3).path == [0, 1, 2, 3]


def test_paper_reward_prefers_a_slow_last_hop_that_objective_7_rejects():
    # Triangle: 0 -> 2 direct costs 3 ms; 0 -> 1 -> 2 costs 1 + 1 = 2 ms.
    d = np.array([[INF, 1e-3, 3e-3], [1e-3, INF, 1e-3], [3e-3, 1e-3, INF]])
    objective = learn_route(d, 0, 2)
    paper = learn_route(d, 0, 2, reward="paper")
    assert objective.path == [0, 1, 2] and objective.delay_s == pytest.approx(2e-3)
    assert paper.path == [0, 2] and paper.delay_s == pytest.approx(3e-3)


def test_gamma_below_one_can_prefer_a_longer_delay():
    # 0 -> 2 direct: 1.0 s. 0 -> 1 -> 2: 0.1 s + 0.95 s = 1.05 s, but discounted by 0.9 the
    # costly hop counts 0.855 s, so the discounted optimum is the slower path.
    d = np.full((3, 3), INF)
    d[0, 2], d[0, 1], d[1, 2] = 1.0, 0.1, 0.95
    discounted = learn_route(d, 0, 2, params=TUNED.with_(gamma=0.9))
    undiscounted = learn_route(d, 0, 2, params=TUNED)
    assert discounted.path == [0, 1, 2]
    assert undiscounted.path == [0, 2]


# Unreachable destinations are reported, never looped on.
@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_unreachable_destination_is_reported_without_training(algorithm):
    d = np.full((4, 4), INF)
    d[0, 1] = d[1, 0] = d[2, 3] = d[3, 2] = 1e-4    # two islands {0, 1} and {2, 3}
    res = learn_route(d, 0, 3, algorithm, params=PAPER if algorithm != "q-routing" else None)
    assert (res.reachable, res.path, res.delay_s, res.episodes) == (False, None, INF, 0)
    assert res.rewards == [] and res.steps == []


def test_attack_that_isolates_the_destination_makes_it_unreachable():
    d = line(1e-4, 1e-4, 1e-4)
    before = learn_route(d, 0, 3)
    cut = d.copy()
    cut[2, :] = cut[:, 2] = INF                      # node 2 destroyed
    after = learn_route(cut, 0, 3, warm_start=before.q_table)
    assert before.path == [0, 1, 2, 3]
    assert not after.reachable and after.path is None and after.episodes == 0


def test_one_way_link_out_of_reach_is_not_an_action():
    d = np.full((3, 3), INF)
    d[0, 1] = d[0, 2] = d[2, 0] = 1e-4               # 1 is a dead end: no link out of it
    mdp = RoutingMDP(d, 2)
    assert not mdp.actions[0, 1] and mdp.actions[0, 2]


def test_source_equal_to_destination_is_a_zero_hop_route():
    res = learn_route(line(1e-4), 1, 1)
    assert (res.path, res.delay_s, res.reachable, res.episodes) == ([1], 0.0, True, 0)


# The step bound (the paper gives none).
def test_every_episode_respects_the_step_bound():
    d = line(*[1e-4] * 9)                            # 10 nodes, destination 9 hops away
    res = learn_route(d, 0, 9, params=PAPER.with_(max_steps=4), episodes=20)
    assert len(res.steps) == 20
    assert max(res.steps) == 4                       # no episode can arrive in 4 hops


def test_default_step_bound_is_the_number_of_nodes():
    d = line(*[1e-4] * 9)
    res = learn_route(d, 0, 9, params=PAPER.with_(epsilon=1.0), episodes=30)
    assert max(res.steps) <= 10 and 10 in res.steps  # a random walk hits the bound


# Warm start after an attack.
def test_warm_start_removes_dead_actions_and_keeps_the_rest():
    topo = generate(20, seed=4).topology()
    before = learn_route(topo.delay_s, 0, 19)
    dead = before.path[1]
    attacked = topo.with_attacked([topo.ids[dead]]).delay_s
    mdp = RoutingMDP(attacked, 19)
    warm = warm_start_q(before.q_table, mdp, initial_q(mdp, TUNED.q_init))
    assert np.all(warm[dead, :] == -INF) and np.all(warm[:, dead] == -INF)
    alive = np.isfinite(attacked)
    alive[19, :] = False                             # the destination takes no action
    assert np.array_equal(warm[alive], before.q_table.values[alive])
    after = learn_route(attacked, 0, 19, warm_start=before.q_table)
    assert dead not in after.path


@pytest.mark.parametrize("tighten", [True, False])
def test_warm_start_is_fresh_where_either_table_has_no_action_else_the_kept_value(tighten):
    rng = np.random.default_rng(3)
    learned = -rng.random((30, 30))
    fresh = -rng.random((30, 30))
    learned[rng.random((30, 30)) < 0.4] = -INF       # gone actions, and new ones
    fresh[rng.random((30, 30)) < 0.4] = -INF
    learned[0, :3] = np.nan                          # a corrupt value: fresh where fresh is -inf
    fresh[0, 0] = -INF
    mdp = RoutingMDP(np.where(np.isfinite(fresh), 1e-3, INF), 29)
    kept = np.minimum(learned, fresh) if tighten else learned
    either = np.isneginf(learned) | np.isneginf(fresh)
    expected = np.where(either, fresh, kept)
    got = warm_start_q(QTable(learned, 29, "objective", "sarsa-lambda"), mdp, fresh, tighten)
    np.testing.assert_array_equal(got, expected)
    assert got is not learned and got is not fresh


def test_learn_route_calls_after_episode_and_stops_or_abandons_on_its_word():
    d = generate(20, seed=2).topology().delay_s
    seen = []
    res = learn_route(d, 0, 19, params=PAPER, episodes=5,
                      after_episode=lambda q: seen.append(q.shape) or False)
    assert len(seen) == res.episodes == 5
    stopped = learn_route(d, 0, 19, params=PAPER, episodes=5, after_episode=lambda q: True)
    assert stopped.episodes == 1 and not stopped.converged

    class Abandon(Exception):
        pass

    def abandon(q):
        raise Abandon

    with pytest.raises(Abandon):
        learn_route(d, 0, 19, after_episode=abandon)


@pytest.mark.parametrize("seed", range(4))
def test_the_rule_checks_exactly_the_pairs_the_whole_bound_matrix_names(seed):
    """The stopping rule builds the bound of best_through row by row; the pairs it finds
    below their backup are those the whole matrix finds, in the same order."""
    from mavroute.rl.certified import best_through, underestimated_pairs

    topo = generate(40, seed=seed).topology()
    rng = np.random.default_rng(seed)
    found = 0
    for _ in range(5):
        s, d = (int(i) for i in rng.choice(40, 2, replace=False))
        mdp = RoutingMDP(topo.delay_s, d)
        # Q*: exact, so the greedy path is optimal and stable; then lower some pairs.
        q_values = mdp.reward_matrix - 100.0 * delays_to(mdp.delay_s, d)[None, :]
        q_values[~mdp.actions] = -INF
        path = greedy_path(q_values, s, d)
        lowered = np.isfinite(q_values) & (rng.random(q_values.shape) < 0.3)
        lowered[path[:-1], path[1:]] = False
        q_values[lowered] -= 1.0
        verdict = StoppingRule(mdp, s, TUNED).check(q_values)
        assert greedy_path(q_values, s, d) == path and verdict.tol > 0
        threshold = float(mdp.rewards(path).sum()) - verdict.tol
        whole = underestimated_pairs(q_values, mdp, 1.0, verdict.tol,
                                     best_through(mdp, s) >= threshold)
        assert verdict.repairs == whole and verdict.stop == (not whole)
        found += len(whole)
    assert found  # the check had pairs to find


def test_warm_start_for_another_destination_is_rejected():
    d = line(1e-4, 1e-4)
    q_table = learn_route(d, 0, 2).q_table
    with pytest.raises(ValueError, match="destination"):
        learn_route(d, 2, 0, warm_start=q_table)
    with pytest.raises(ValueError, match="reward"):
        learn_route(d, 0, 2, warm_start=q_table, reward="paper")


# Policy (22) and greedy extraction.
def test_epsilon_one_explores_only_existing_actions():
    rng = np.random.default_rng(0)
    row = np.array([-INF, -5.0, -INF, -1.0, -3.0])
    picks = {epsilon_greedy(row, 1.0, rng) for _ in range(200)}
    assert picks == {1, 3, 4}
    assert epsilon_greedy(np.full(3, -INF), 0.5, rng) == NO_ACTION


def test_greedy_ties_are_broken_at_random():
    rng = np.random.default_rng(0)
    picks = {epsilon_greedy(np.array([0.0, -INF, 0.0, 0.0]), 0.0, rng) for _ in range(100)}
    assert picks == {0, 2, 3}


def test_greedy_path_is_loop_free_and_fails_honestly():
    # Q points 0 -> 1 -> 0 -> ...; the loop-free walk takes 1 -> 2 instead of returning.
    q_values = np.array([[-INF, -1.0, -INF], [-1.0, -INF, -9.0], [-INF, -INF, -INF]])
    assert greedy_path(q_values, 0, 2) == [0, 1, 2]
    stuck = np.array([[-INF, -1.0, -INF], [-1.0, -INF, -INF], [-INF, -INF, -INF]])
    assert greedy_path(stuck, 0, 2) is None


def test_td_errors_along_a_consistent_path_are_zero():
    q_values = np.array([[-INF, -3.0, -INF], [-INF, -INF, -2.0], [-INF, -INF, -INF]])
    td = path_td_errors(q_values, [0, 1, 2], np.array([-1.0, -2.0]), gamma=1.0)
    assert td.tolist() == [0.0, 0.0]


# The hop-bound initial Q is optimistic (admissible) and consistent.
@pytest.mark.parametrize("seed", range(5))
def test_hop_bound_initial_q_never_underestimates_the_true_q(seed):
    delay = generate(40, seed=seed).topology().delay_s
    for destination in (0, 17, 39):
        mdp = RoutingMDP(delay, destination)
        q0 = initial_q(mdp, "hop-bound", gamma=1.0)
        remaining_s = delays_to(delay, destination)
        true_q = -100.0 * (delay + remaining_s[None, :])
        act = mdp.actions
        assert np.all(q0[act] >= true_q[act] - 1e-12)
        # consistency: Q0(x, y) >= r(x, y) + max_z Q0(y, z) for y != destination
        best_next = np.where(np.arange(40) == destination, 0.0, q0.max(axis=1))
        assert np.all(q0[act] >= (mdp.reward_matrix + best_next[None, :])[act] - 1e-12)


def test_discounted_hop_bound_stays_optimistic_for_the_discounted_return():
    delay = generate(40, seed=1).topology().delay_s
    gamma, destination = 0.9, 5
    mdp = RoutingMDP(delay, destination)
    q0 = initial_q(mdp, "hop-bound", gamma)
    best = np.zeros(40)                  # discounted optimum by value iteration
    for _ in range(200):
        q_star = mdp.reward_matrix + gamma * best[None, :]
        best = np.where(np.arange(40) == destination, 0.0,
                        np.where(mdp.actions, q_star, -INF).max(axis=1))
    act = mdp.actions
    assert np.all(q0[act] >= q_star[act] - 1e-12)


# Determinism, API and parameter checks.
@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_learn_route_is_deterministic_for_a_seed(algorithm):
    delay = generate(20, seed=7).topology().delay_s
    a = learn_route(delay, 2, 15, algorithm, seed=3)
    b = learn_route(delay, 2, 15, algorithm, seed=3)
    assert a.path == b.path and a.rewards == b.rewards and a.steps == b.steps
    assert np.array_equal(a.q_table.values, b.q_table.values)


def test_explicit_episode_count_is_trained_exactly():
    delay = generate(20, seed=7).topology().delay_s
    res = learn_route(delay, 2, 15, params=PAPER, episodes=37)
    assert res.episodes == len(res.rewards) == len(res.steps) == 37 and not res.converged


def test_bad_arguments_are_rejected_with_the_reason():
    d = line(1e-4, 1e-4)
    with pytest.raises(ValueError, match="algorithm"):
        learn_route(d, 0, 2, algorithm="dqn")
    with pytest.raises(ValueError, match="source"):
        learn_route(d, 5, 2)
    with pytest.raises(ValueError, match="reward"):
        learn_route(d, 0, 2, reward="shaped")
    with pytest.raises(ValueError, match="q-routing"):
        learn_route(d, 0, 2, algorithm="q-routing", reward="paper")
    with pytest.raises(ValueError, match="gamma"):
        LearnerParams(gamma=0.0)


def test_presets_carry_the_papers_values():
    assert (PAPER.gamma, PAPER.alpha, PAPER.lam, PAPER.epsilon, PAPER.q_init) == \
        (0.9, 0.01, 0.9, 0.001, "zero")
    assert LearnerParams() == PAPER


def test_episodes_to_optimal_counts_the_episodes_needed():
    # 0 -> 1 -> 3 costs 2 ms, 0 -> 2 -> 3 costs 0.2 ms. With Q = 0 the greedy path takes the
    # first of the tied actions, 0 -> 1, so Q-routing needs episodes; the hop bound sees the
    # cheaper first hop at once.
    d = np.full((4, 4), INF)
    d[0, 1] = d[1, 0] = d[1, 3] = d[3, 1] = 1e-3
    d[0, 2] = d[2, 0] = d[2, 3] = d[3, 2] = 1e-4
    assert greedy_path(initial_q(RoutingMDP(d, 3), "zero"), 0, 3) == [0, 1, 3]
    found = episodes_to_optimal(d, 0, 3, "q-routing")
    assert found is not None and found >= 1
    assert episodes_to_optimal(d, 0, 3, params=TUNED) == 0
    assert episodes_to_optimal(np.full((2, 2), INF), 0, 1) is None


# The certified stopping rule.
def test_underestimated_pairs_finds_a_value_below_its_one_step_backup():
    # 0 -> 1 -> 2 (destination). r(0,1) = -1, r(1,2) = -1. Q(1,2) = -1 is exact, so the backup
    # of (0,1) is -1 + Q(1,2) = -2; Q(0,1) = -5 is below it, Q(0,1) = -2 is not.
    d = one_way_line(0.01, 0.01)
    mdp = RoutingMDP(d, 2)
    from mavroute.rl.certified import underestimated_pairs
    q_values = np.full((3, 3), -INF)
    q_values[0, 1], q_values[1, 2] = -5.0, -1.0
    assert underestimated_pairs(q_values, mdp, 1.0, 1e-9) == [(0, 1)]
    q_values[0, 1] = -2.0
    assert underestimated_pairs(q_values, mdp, 1.0, 1e-9) == []


@pytest.mark.parametrize("reward", ["objective", "paper"])
def test_the_pair_by_pair_certificate_check_matches_the_array_one(reward):
    # _underestimated_few is the loop the certificate takes for a recovery's dozen pairs;
    # it must name the same pairs in the same order as the array version, on random Q with
    # ties (equal hop counts), a NaN and the destination among the next states.
    from mavroute.rl.certified import _underestimated_few, _underestimated_many
    rng = np.random.default_rng(5)
    for case in range(40):
        n = int(rng.integers(5, 40))
        d = np.where(rng.random((n, n)) < 0.4, rng.choice([1e-3, 2e-3], (n, n)), INF)
        mdp = RoutingMDP(d, int(rng.integers(n)), reward)
        q_values = initial_q(mdp, "hop-bound") - rng.choice([0.0, 0.1, 0.3], (n, n))
        if case % 4 == 0:
            q_values[np.unravel_index(int(rng.integers(n * n)), (n, n))] = np.nan
        states, cols = np.nonzero(mdp.actions)
        for tol in (1e-9, 0.05):
            assert _underestimated_few(q_values, mdp, 1.0, tol, states, cols) == \
                _underestimated_many(q_values, mdp, 1.0, tol, states, cols)


def test_stopping_rule_stops_on_a_stable_path_only_once_it_is_certified():
    # 0 -> 1 -> 3 (2 ms a hop) and 0 -> 2 -> 3 (1 ms a hop), one-way. Q is exact along the slow
    # route and Q(0, 2) is below its backup: stable, so the plain rule stops; the certificate
    # names (0, 2), and once Q(0, 2) is repaired the greedy path moves to the fast route.
    d = np.full((4, 4), INF)
    d[0, 1] = d[1, 3] = 2e-3
    d[0, 2] = d[2, 3] = 1e-3
    mdp = RoutingMDP(d, 3)
    q_values = initial_q(mdp, "hop-bound")
    q_values[0, 1], q_values[1, 3], q_values[0, 2] = -0.4, -0.2, -1.0
    assert StoppingRule(mdp, 0, TUNED.with_(certify=False)).check(q_values).stop
    rule = StoppingRule(mdp, 0, TUNED)
    verdict = rule.check(q_values)
    assert not verdict.stop and verdict.repairs == [(0, 2)]
    assert rule.still_low(q_values, (0, 2), verdict.tol)
    q_values[0, 2] = -0.2                            # what the repair episode learns
    assert not rule.still_low(q_values, (0, 2), verdict.tol)
    assert greedy_path(q_values, 0, 3) == [0, 2, 3] and rule.check(q_values).stop


def test_stopping_rule_waits_while_the_greedy_path_has_td_errors():
    d = one_way_line(0.01, 0.01)
    mdp = RoutingMDP(d, 2)
    q_values = initial_q(mdp, "zero")                # Q(0,1) = 0 but r(0,1) + Q(1,2) = -1
    verdict = StoppingRule(mdp, 0, TUNED).check(q_values)
    assert not verdict.stop and verdict.repairs == []


def test_result_keeps_its_q_table_under_the_former_name_q():
    res = learn_route(line(1e-4, 1e-4), 0, 2)
    assert res.q is res.q_table and res.q_table.destination == 2


def test_certification_repairs_what_the_traces_left_underestimated():
    # A seeded N=20 flow where Sarsa(lambda) without the certificate stops 3 % above the optimum:
    # the traces pushed Q(17, 18), the optimal first hop, below its true value, and 17 never
    # tried 18 again. The certificate finds Q(17, 18) below its backup and repairs it.
    delay = generate(20, seed=474161).topology().delay_s
    best = optimal_route(delay, 17, 5)
    plain = learn_route(delay, 17, 5, params=TUNED.with_(certify=False))
    certified = learn_route(delay, 17, 5)
    assert plain.delay_s > best.delay_s * 1.01
    assert certified.path == best.path and certified.repairs >= 1


def test_q_routing_estimates_converge_to_delivery_times():
    # Boyan & Littman: Q_x(d, y) -> T_xy + min_z Q_y(d, z). On the one-way line 0 -> 1 -> 2 with
    # 10 ms and 20 ms hops: Q_1(2, 2) = 20 ms, Q_0(2, 1) = 30 ms (stored as -100 x seconds).
    res = learn_route(one_way_line(0.01, 0.02), 0, 2, "q-routing", episodes=40)
    q_values = res.q_table.values
    assert -q_values[1, 2] / 100 == pytest.approx(0.02)
    assert -q_values[0, 1] / 100 == pytest.approx(0.03, rel=1e-6)
    # lr 0.5: after one packet, Q_0(2, 1) = 0.5 (10 ms + 0) = 5 ms, Q_1(2, 2) = 10 ms.
    one = learn_route(one_way_line(0.01, 0.02), 0, 2, "q-routing", episodes=1).q_table.values
    assert (-one[0, 1] / 100, -one[1, 2] / 100) == pytest.approx((0.005, 0.01))
