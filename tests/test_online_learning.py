"""``serve --learning online``: Sarsa(lambda) from measured hop delays (mavroute.rl.online).

The update by hand, the exploration bound, and, in the field world, convergence to the true
optimum on a small swarm whose true queues the service is never told: it hears only fixes and
ROUTE_HOP_REPORT, never QUEUE_STATUS.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from mavroute.control.engine import ServiceConfig
from mavroute.rl.mdp import REWARD_SCALE
from mavroute.rl.online import OnlineParams, OnlineQ
from sim import online_traces
from sim.loss import LossModel
from sim.mobility import RandomWaypoint
from sim.service_mode import ServiceMode
from sim.world import FieldConfig, FieldWorld, RadioLinks

INF = np.inf


def line(n_hops: int, hop_s: float = 1e-3) -> np.ndarray:
    delay = np.full((254, 254), INF)
    for i in range(n_hops):
        delay[i, i + 1] = delay[i + 1, i] = hop_s
    return delay


def primed(delay, destination, params):
    learner = OnlineQ(params)
    learner.adopt(destination, learner.route(delay, 0, destination).q)
    return learner


def test_one_report_updates_its_hop_by_19_21_and_the_trace_carries_it_upstream():
    # 0 - 1 - 2 - 3, primed at 1 ms a hop: Q(0,1) = -0.3, Q(1,2) = -0.2, Q(2,3) = -0.1
    delay = line(3)
    upstream = [(0, 1, 2), (1, 2, 1)]
    for lam, expect_01, expect_12 in ((0.0, -0.3, -0.2), (0.5, -0.3 - 0.1 * 0.25 * 0.9,
                                                          -0.2 - 0.1 * 0.5 * 0.9)):
        learner = primed(delay, 3, OnlineParams(alpha=0.1, gamma=1.0, lam=lam))
        q = learner.q[3]
        assert (q[0, 1], q[1, 2], q[2, 3]) == pytest.approx((-0.3, -0.2, -0.1))
        # hop 2 -> 3 measured at 10 ms: r = -1, target -1 + 0, delta = -1 - (-0.1) = -0.9
        delta = learner.observe(2, 3, 3, 10e-3, next_hop=None, upstream=upstream)
        assert delta == pytest.approx(-0.9)
        assert q[2, 3] == pytest.approx(-0.1 - 0.1 * 0.9)          # (21), E(2, 3) = 1
        assert q[1, 2] == pytest.approx(expect_12)                  # E = (gamma lambda)^1
        assert q[0, 1] == pytest.approx(expect_01)                  # E = (gamma lambda)^2
    # Sarsa's target bootstraps on the pushed next hop of s' (19)
    learner = primed(delay, 3, OnlineParams(alpha=1.0, lam=0.0))
    assert learner.observe(1, 2, 3, 1e-3, next_hop=3, upstream=[]) == pytest.approx(0.0)
    assert learner.observe(1, 2, 3, 5e-3, next_hop=3, upstream=[]) == pytest.approx(-0.4)
    assert learner.q[3][1, 2] == pytest.approx(-REWARD_SCALE * 5e-3 - 0.1)


def test_a_report_on_an_entry_the_model_never_primed_is_not_learned():
    learner = OnlineQ()
    assert learner.observe(0, 1, 2, 1e-3, next_hop=None) is None
    learner = primed(line(2), 2, OnlineParams())
    assert learner.observe(1, 5, 2, 1e-3, next_hop=None) is None  # 1 - 5 is no model link
    assert learner.counters["online_unprimed"] == 1


def test_exploration_stays_within_its_fraction_and_on_links_the_model_has():
    # a 4 x 4 grid at 1 ms a hop, one UAV attacked (its row and column are inf)
    n = 4
    delay = np.full((254, 254), INF)
    for r in range(n):
        for c in range(n):
            i = r * n + c
            for j in ((r + 1) * n + c if r + 1 < n else None, i + 1 if c + 1 < n else None):
                if j is not None:
                    delay[i, j] = delay[j, i] = 1e-3
    attacked = 5
    delay[attacked, :] = delay[:, attacked] = INF
    learner = OnlineQ(OnlineParams(explore=0.05), seed=3)
    explored = 0
    for k in range(1, 2001):
        out = learner.route(delay, 0, 15, warm_start=learner.table(15))
        learner.adopt(15, out.q)
        c = learner.counters
        assert c["online_pushes"] == k
        assert c["online_explored"] <= 0.05 * c["online_pushes"]
        path = out.path
        assert path[0] == 0 and path[-1] == 15 and len(set(path)) == len(path)
        assert attacked not in path
        assert all(math.isfinite(delay[a, b]) for a, b in zip(path[:-1], path[1:]))
        explored += out.explored
    assert explored == learner.counters["online_explored"] > 50  # it does explore
    quiet = OnlineQ(OnlineParams(explore=0.0))
    assert not any(quiet.route(delay, 0, 15).explored for _ in range(200))
    eager = OnlineQ(OnlineParams(explore=1.0))  # the router's recovery pushes: never explored
    assert not any(eager.route(delay, 0, 15, explore=False).explored for _ in range(200))
    assert eager.counters["online_explored"] == 0 and eager.route(delay, 0, 15).explored


# The field world (sim.online_traces.diamond_run): a diamond 0 - {1, 2} - 3, relay 1 the
# nearer (the model's choice), and a leaf 4 that only relay 1 reaches. Relay 1 sends 12,000
# packets/s to the leaf: secretly congested. The true optimum of 0 -> 3 goes over relay 2.
DIAMOND_M = online_traces.DIAMOND_M
field_run = online_traces.diamond_run


@pytest.mark.parametrize("seed", [1, pytest.param(2, marks=pytest.mark.slow),
                                  pytest.param(3, marks=pytest.mark.slow)])
def test_online_learning_converges_to_the_true_optimum_from_measured_delays_alone(seed, caplog):
    explore = 0.1  # without it seed 2 stays on the congested relay (docs/FIELD.md)
    # recomputes take no simulated time, so the run is the same on every machine and load
    # (with their measured CPU time, seed 3 sometimes stays on relay 1 on a loaded machine)
    mode = ServiceMode("online", flows=[(0, 3), (1, 4)], queue_period_s=None, explore=explore,
                       cpu_clock=lambda: 0.0)
    with caplog.at_level(logging.DEBUG, logger="mavroute.control.router"):
        world, ratio = field_run(mode, seed=seed)
    lines = [(r.levelno, r.getMessage()) for r in caplog.records
             if r.getMessage().startswith("route v")]
    # the once-a-second exploring re-pushes log at DEBUG, every other recompute at INFO
    assert sum(level == logging.DEBUG and " explore: " in m for level, m in lines) >= 1
    assert all((level == logging.DEBUG) == (" explore: " in m) for level, m in lines)
    assert mode.messages["queue"] == 0  # never told a queue: every UAV is at the default 3
    assert all(mode.engine.nodes.node(s).queue_packets == 3 for s in (1, 2, 3, 4))
    assert mode.messages["hop_report"] > 10_000
    assert mode.route(0, 3) == [0, 2, 3]
    assert ratio == pytest.approx(1.0, abs=0.10)  # within 10 % of Dijkstra on the truth
    explored = mode.engine.router.online.counters["online_explored"]
    pushes = mode.engine.router.online.counters["online_pushes"]
    assert explored <= explore * pushes


def test_model_mode_with_a_lying_queue_status_ends_costed_by_its_measured_hops():
    # relay 1 says its queue is empty; the others tell the truth. With the default
    # own_transmission the idle path costs 132 us, the congested relay's measured one 216 us:
    # the 84 us excess is past the drift band (max(10 us, 20 %) since da9bf18; its 100 us
    # floor kept the flow on relay 1, so this test ran on cost_model "paper" from ec35479)
    lie = {}
    mode = ServiceMode("model", flows=[(0, 3), (1, 4)], queue_period_s=0.2,
                       queue_report=lambda uav, now: 0 if uav == 1 else lie["world"].queue_packets(uav),
                       config=ServiceConfig(heartbeat_s=0.0, learn_in_thread=False))
    mobility = RandomWaypoint(DIAMOND_M, 0.0, np.random.default_rng(0))
    world = FieldWorld(RadioLinks(mobility, loss=LossModel(enabled=False)), mode,
                       FieldConfig(telemetry_period_s=0.2, track_optimum=False), seed=1)
    lie["world"] = world
    world.poisson_traffic(300, 3.0, pairs=[(0, 3)])
    world.poisson_traffic(12_000, 3.0, pairs=[(1, 4)])
    world.run_until(3.0)
    assert mode.engine.nodes.node(2).queue_packets == 0  # the model was told 0 throughout
    assert mode.route(0, 3) == [0, 2, 3]
    router = mode.engine.router
    # relay 1 (sysid 2) -> leaf (sysid 5): the model would price it at eta 0, it costs the
    # measured mean, a queue's worth above the model
    measured = router.measured.estimate(1, 4)  # slots
    assert measured is not None and measured.samples > 100
    assert router.path_delay_s((2, 5), 3.0) == pytest.approx(measured.delay_s)
    inputs = router.nodes.delay_inputs(3.0)
    assert measured.delay_s > 2 * inputs.intact_delay_s()[1, 4]


def test_traces_carry_a_measured_delay_back_in_fewer_packets_than_one_step_sarsa():
    from sim.online_traces import credit_packets

    for hops in (2, 4, 8):
        one_step, traced = credit_packets(0.0, hops), credit_packets(0.9, hops)
        assert traced < one_step < 100_000
    assert credit_packets(0.9, 8) * 3 < credit_packets(0.0, 8)  # the longer the path, the more


def test_a_learned_entry_no_report_refreshes_returns_to_the_prior():
    delay = line(3)
    learner = primed(delay, 3, OnlineParams(lam=0.0, forget_s=5.0))
    prior = learner.q[3].copy()
    learner.observe(2, 3, 3, 10e-3, next_hop=None, now=100.0)
    learner.observe(1, 2, 3, 10e-3, next_hop=3, now=103.0)
    assert learner.q[3][2, 3] < prior[2, 3]
    assert not learner.expire(104.9)
    assert learner.expire(105.1)  # 2 -> 3: 5.1 s without a report; 1 -> 2 is younger
    assert not learner.visited[3][2, 3] and learner.visited[3][1, 2]
    learner.adopt(3, learner.route(delay, 0, 3).q)  # the next recompute primes it again
    assert learner.q[3][2, 3] == pytest.approx(prior[2, 3])
    assert learner.forget_sender(1) and not learner.visited[3].any()
    assert learner.counters["online_forgotten"] == 2


def test_a_reporters_weight_scales_a_step_that_makes_a_hop_cheaper():
    delay = line(3)
    before = -0.1  # primed at 1 ms a hop
    for delay_s, share in ((0.2e-3, 0.5), (10e-3, 1.0)):  # a pull-in is halved, not a push
        full = primed(delay, 3, OnlineParams(alpha=0.1, lam=0.0))
        half = primed(delay, 3, OnlineParams(alpha=0.1, lam=0.0))
        full.observe(2, 3, 3, delay_s, next_hop=None)
        half.observe(2, 3, 3, delay_s, next_hop=None, weight=0.5)
        assert half.q[3][2, 3] - before == pytest.approx(share * (full.q[3][2, 3] - before))


def test_a_learned_hop_is_compared_on_its_far_ends_best_continuation_not_the_pushed_one():
    # 0 -> 4: 0-1-3-4 costs 3 ms, 0-5-4 4.5 ms, 0-1-2-4 7 ms. Reports taught 0 -> 1 on 1's
    # pushed continuation through 2 (as while a lie kept 1 off 3): Sarsa's Q[0, 1] is 7 ms,
    # worse than 5's prior, and the greedy walk would leave 1 for 0-5-4 (the sinkhole
    # bench's seed 16 kept such a flow outside the band 5 s longer); 1's best continuation
    # is 3 now, so the push compares 0 -> 1 on it
    delay = np.full((254, 254), INF)
    for a, b, ms in ((0, 1, 1), (1, 2, 1), (2, 4, 5), (1, 3, 1), (3, 4, 1), (0, 5, 1), (5, 4, 3.5)):
        delay[a, b] = delay[b, a] = ms * 1e-3
    learner = OnlineQ(OnlineParams(alpha=1.0, lam=0.0))
    learner.adopt(4, learner.route(delay, 0, 4).q)
    learner.observe(2, 4, 4, 5e-3, next_hop=None)
    learner.observe(1, 2, 4, 1e-3, next_hop=4)
    learner.observe(0, 1, 4, 1e-3, next_hop=2)
    assert float(learner.q[4][0, 1]) == pytest.approx(-REWARD_SCALE * 7e-3)
    route = learner.route(delay, 0, 4, warm_start=learner.table(4))
    assert route.path == [0, 1, 3, 4]
    assert float(route.q[0, 1]) == pytest.approx(-REWARD_SCALE * 3e-3)
    assert learner.counters["online_improved"] >= 1
    # a worse continuation is never read into it (the next reports teach that)
    learner.observe(0, 1, 4, 1e-3, next_hop=3)
    assert float(learner.route(delay, 0, 4, warm_start=learner.table(4)).q[0, 1]) == \
        pytest.approx(float(learner.q[4][0, 1]))
