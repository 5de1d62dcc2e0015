"""The core past one MAVLink network's 254 ids: swarms of 1,000 and 2,000 UAVs in memory.

Scenario files and ``mavroute scenario`` keep MAVLink sysids 1..254 (a contract); research
swarms from ``scenario.generate(n, seed, max_id=None)`` take any N, and NIRM, the learners and
the optimum run on them. The learned path must be Dijkstra's at N = 1,000 and 2,000.
"""

import subprocess
import sys
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from mavroute import importance, scenario
from mavroute.ids import MAX_UAV_SYSID
from mavroute.importance import attack_targets, edge_share, nirm
from mavroute.optimum import optimal_route
from mavroute.rl import TUNED, learn_route

REPO = Path(__file__).resolve().parents[1]
BIG_BUDGET = TUNED.with_(episode_budget=40_000)


def test_generate_takes_any_n_in_memory_with_ids_one_to_n():
    swarm = scenario.generate(1000, seed=3, max_id=None)
    assert swarm.ids == list(range(1, 1001))
    assert swarm.topology().n == 1000
    with pytest.raises(ValueError, match="1..254"):
        scenario.generate(MAX_UAV_SYSID + 1, seed=3)          # the default bound is kept
    with pytest.raises(ValueError, match="at least 1"):
        scenario.generate(0, seed=3, max_id=None)
    assert scenario.generate(30, seed=3, max_id=None) == scenario.generate(30, seed=3)


def test_a_swarm_past_254_ids_has_no_scenario_file(tmp_path):
    with pytest.raises(ValueError, match="MAVLink sysids 1..254"):
        scenario.save(scenario.generate(300, seed=0, max_id=None), tmp_path / "big.json")
    assert not (tmp_path / "big.json").exists()
    scenario.save(scenario.generate(254, seed=0), tmp_path / "ok.json")
    assert scenario.load(tmp_path / "ok.json").ids == list(range(1, 255))


def reference_nirm(graph):
    """Eq. (8) written out with edge_share, one set intersection per edge."""
    return {i: graph.degree(i) + sum(edge_share(graph, i, j) for j in graph[i] if j != i)
            for i in graph}


@pytest.mark.parametrize("seed", range(12))
def test_nirm_by_matrix_product_equals_the_per_edge_formula_exactly(seed):
    graph = nx.gnp_random_graph(30 + seed, 0.05 + 0.06 * seed, seed=seed)
    graph.add_node("isolated")
    graph.add_edge("pair-a", "pair-b")                 # k_i + k_j - 2 = 0: share 0
    assert nirm(graph) == reference_nirm(graph)


def test_nirm_on_a_paper_swarm_equals_the_per_edge_formula_exactly():
    graph = scenario.generate(250, seed=5).topology().graph()
    assert nirm(graph) == reference_nirm(graph)


def corner_flow(topo):
    """The UAVs nearest two opposite corners of the area: a multi-hop flow."""
    xy = topo.positions_m[:, :2]
    far = xy.max(axis=0)
    return int(np.argmin((xy ** 2).sum(axis=1))), int(np.argmin(((xy - far) ** 2).sum(axis=1)))


@pytest.mark.slow
@pytest.mark.parametrize("n_nodes", [1000, 2000])
def test_nirm_learner_and_optimum_run_at_thousands_of_uavs(n_nodes):
    """One seeded swarm of the paper's setup (1 km square, so every UAV has hundreds of
    links), one corner-to-corner flow: the learned path is Dijkstra's before and after a
    4 % static NIRM attack (warm start), and the attack is attack_targets' selection.

    With the default budget of 3,000 episodes the greedy path is already Dijkstra's, but the
    certificate is not yet complete on this flow: with hundreds of links per UAV the rule
    repairs thousands of underestimated pairs (docs/SCALE.md). A larger budget certifies it.
    """
    topo = scenario.generate(n_nodes, seed=2023, max_id=None).topology()
    s, d = corner_flow(topo)
    best = optimal_route(topo.delay_s, s, d)
    assert best.hops >= 2
    assert learn_route(topo.delay_s, s, d).path == best.path
    learned = learn_route(topo.delay_s, s, d, params=BIG_BUDGET)
    assert learned.converged and learned.path == best.path

    k = round(0.04 * n_nodes)
    victims = attack_targets(topo, k, protected={topo.ids[s], topo.ids[d]})
    scores = importance.scores(topo.graph())
    assert len(victims) == k and victims == importance.ranking(
        {v: x for v, x in scores.items() if v not in {topo.ids[s], topo.ids[d]}})[:k]
    after = topo.with_attacked(victims)
    best_after = optimal_route(after.delay_s, s, d)
    recovered = learn_route(after.delay_s, s, d, warm_start=learned.q_table, params=BIG_BUDGET)
    assert recovered.converged and recovered.path == best_after.path


@pytest.mark.slow
def test_scale_bench_quick_row_writes_its_csv_and_png(tmp_path):
    run = subprocess.run([sys.executable, "-m", "tools.bench", "--quick", "--only", "scale",
                          "--output-dir", str(tmp_path)], cwd=REPO, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    rows = [line for line in run.stdout.splitlines() if line.startswith("| scale N=")]
    assert [r.split(" | ")[0][2:] for r in rows] == [
        "scale N=20 (paper)", "scale N=50 (paper)", "scale N=20 (density)",
        "scale N=50 (density)"]
    assert all("x Dijkstra's search" in r for r in rows)
    header = (tmp_path / "scale.csv").read_text().splitlines()
    assert header[0].startswith("area,N,") and len(header) == 5
    assert (tmp_path / "scale.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_the_gymnasium_env_runs_on_a_thousand_uav_swarm():
    gym = pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    import mavroute.rl.env  # noqa: F401  (registers mavroute/Routing-v0)

    topo = scenario.generate(1000, seed=2023, max_id=None).topology()
    env = gym.make("mavroute/Routing-v0", topology=topo, attack="static", attack_k=40).unwrapped
    check_env(env)
    assert isinstance(env.observation_space["current"], gym.spaces.Discrete)
    assert env.observation_space["current"].n == 1000
    assert env.action_space.n == int(topo.links.sum(axis=1).max())
