"""Recoveries prepared before the notice: the same routes and Q-values as learning after it,
and never used when anything the job reads has changed."""

import copy
import dataclasses
import re

import numpy as np
import pytest
from fakes import GCS, WAIT_S, Harness, run, until
from test_router import GCS_ADDR, QUEUES, T0, addr, feed, make_router, optimum, position

from mavroute.control.prepared import PreparedRecoveries, cost_key, job_key
from mavroute.control.view import render_metrics
from mavroute.link.events import FLAG_RECOVERED, AttackNotice, FlowRequest
from mavroute.rl import learn_route

FLOWS = ((1, 5), (7, 4))
"""1-3-4-5 and 7-2-4 on the hand-placed swarm: the relays are 2, 3 and 4 (4 also the
destination of 7->4)."""


def prepare_all(router, now=T0):
    """Run every preparation the router offers; returns their reasons."""
    reasons = []
    while (job := router.next_preparation(now)) is not None:
        reasons.append(job.reason)
        assert router.keep_prepared(job, job.run(), now)
    return reasons


def attack(router, target, seq=1, now=T0):
    router.receive(AttackNotice(GCS, 190, 0, seq, target, 1), GCS_ADDR, now)


def q_values(router, destination):
    return router.q_table(destination).values


def test_each_relay_is_prepared_once_most_carried_first():
    router = make_router(flows=FLOWS + ((6, 4),))  # 6-1-3-4: UAV 3 carries two flows
    router.recompute_now(T0)
    assert [f.path for f in router.flows.values()] == [[1, 3, 4, 5], [7, 2, 4], [6, 1, 3, 4]]
    # 1 relays 6->4 and is the source of 1->5: a notice may name it too
    assert prepare_all(router) == ["attack on 3", "attack on 1", "attack on 2", "attack on 4"]
    assert len(router.prepared) == 4 and router.counters["recoveries_prepared"] == 4
    assert prepare_all(router) == []  # nothing more on the same basis


@pytest.mark.parametrize("flows, target", [(FLOWS, 3), (FLOWS, 2), (FLOWS + ((6, 4),), 1)],
                         ids=["relay 3", "relay 2", "relay and source 1"])
def test_a_prepared_recovery_installs_what_learning_after_the_notice_does(flows, target):
    prepared, plain = make_router(flows=flows), make_router(flows=flows, prepared_recoveries=0)
    for router in (prepared, plain):
        router.recompute_now(T0)
    assert f"attack on {target}" in prepare_all(prepared)
    assert prepare_all(plain) == []
    now = T0 + 1.0
    out = {}
    for name, router in (("prepared", prepared), ("plain", plain)):
        feed(router, now)
        attack(router, target, now=now)
        out[name] = router.recompute_now(now)
    assert prepared.counters["recoveries_from_prepared"] == 1
    assert plain.counters["recoveries_from_prepared"] == 0
    assert [o.event for o in out["prepared"]] == [o.event for o in out["plain"]]
    assert any(o.event.flags & FLAG_RECOVERED for o in out["prepared"])
    for dest in {d for _, d in flows}:
        assert np.array_equal(q_values(prepared, dest), q_values(plain, dest))
    mine, theirs = prepared.reports[-1], plain.reports[-1]
    assert mine.prepared and not theirs.prepared
    assert mine.prepared_exact and "(prepared 1.00 s before the notice)," in mine.line
    assert [(f.path, f.episodes, f.optimal_delay_s) for f in mine.flows] == \
        [(f.path, f.episodes, f.optimal_delay_s) for f in theirs.flows]
    assert all(f.path is None or target not in f.path for f in mine.flows)
    assert any(f.path is not None for f in mine.flows)
    assert len(prepared.prepared) == 0  # the install made every other one stale


def move(router, now):
    router.receive(position(6, (1, 401, 100)), addr(6), now)  # 1 m: no link changes


def second_attack(router, now):
    attack(router, 2, seq=2, now=now)


def new_flow(router, now):
    router.receive(FlowRequest(GCS, 190, 6, 5, 1), GCS_ADDR, now)


@pytest.mark.parametrize("change", [move, second_attack, new_flow])
def test_a_prepared_recovery_is_not_used_once_the_structure_of_its_job_changed(change):
    router = make_router(flows=FLOWS)
    router.recompute_now(T0)
    assert len(prepare_all(router)) == 3
    now = T0 + 0.5
    change(router, now)
    if change is move:  # the swarm is not the one the last job routed on
        assert router.next_preparation(now) is None
    attack(router, 3, now=now)
    router.recompute_now(now)
    assert router.counters["recoveries_from_prepared"] == 0
    assert router.flows[(1, 5)].path == optimum(1, 5, attacked=sorted(router.nodes.attacked))[0]


@pytest.mark.parametrize("age_s, used", [(0.5, True), (2.5, False)])
def test_a_recovery_prepared_on_other_queues_is_used_only_while_it_is_young(age_s, used):
    """A queue that changed after the preparation: the prepared routes are used (the
    next drift check prices them) only within twice the drift-check period."""
    queues = dict(QUEUES)
    queues[6] += 1  # UAV 6 is on neither path: the same recovery, other costs
    router = make_router(flows=FLOWS)
    router.recompute_now(T0)
    assert len(prepare_all(router)) == 3
    now = T0 + age_s
    feed(router, now, queues=queues)
    attack(router, 3, now=now)
    router.recompute_now(now)
    assert router.counters["recoveries_from_prepared"] == int(used)
    assert router.counters["recoveries_from_prepared_on_older_costs"] == int(used)
    report = router.reports[-1]
    assert report.prepared is used
    if used:
        assert report.prepared_age_s == pytest.approx(age_s) and not report.prepared_exact
        assert "s before the notice, on the delays of then)" in report.line
    assert router.flows[(1, 5)].path == optimum(1, 5, queues=queues, attacked=[3])[0]
    router.tick(now + 1.0)  # the next drift check prices the pushed paths on today's queues
    assert router.schedule.drift_requested


def test_after_a_queue_change_the_relays_are_prepared_again_on_the_new_queues():
    router = make_router(flows=FLOWS)
    router.recompute_now(T0)
    assert len(prepare_all(router)) == 3
    queues = dict(QUEUES)
    queues[6] += 1
    feed(router, T0 + 0.2, queues=queues)
    assert prepare_all(router, T0 + 0.2) == []  # the round is younger than round_s (0.5 s)
    assert prepare_all(router, T0 + 0.6) == ["attack on 2", "attack on 3", "attack on 4"]
    attack(router, 3, now=T0 + 0.7)
    router.recompute_now(T0 + 0.7)
    assert router.reports[-1].prepared_exact


def test_a_result_prepared_before_an_install_is_dropped():
    router = make_router(flows=FLOWS)
    router.recompute_now(T0)
    job = router.next_preparation(T0)
    result = job.run()
    attack(router, 2, now=T0)
    router.recompute_now(T0)  # a new route version while the preparation ran
    assert not router.keep_prepared(job, result, T0)
    assert len(router.prepared) == 0


@pytest.mark.parametrize("config", [{"prepared_recoveries": 0}, {"learning": "online"},
                                    {"learn": learn_route}])
def test_nothing_is_prepared_when_off_or_the_learner_may_keep_state(config):
    router = make_router(flows=FLOWS, **config)
    router.recompute_now(T0)
    assert router.flows[(1, 5)].path is not None
    assert router.next_preparation(T0) is None


def test_the_keys_are_equal_for_an_equal_job_and_differ_with_any_input():
    router = make_router(flows=FLOWS)
    router.recompute_now(T0)
    first = router.next_preparation(T0)
    router.prepared.clear()
    again = router.next_preparation(T0)
    assert first is not again and first.reason == again.reason == "attack on 2"
    assert job_key(first) == job_key(again) and cost_key(first.inputs, first.measured) == cost_key(again.inputs, again.measured)
    inputs = again.inputs
    queues = dataclasses.replace(again, inputs=dataclasses.replace(
        inputs, queue_packets=inputs.queue_packets + 1))
    assert job_key(queues) == job_key(again) and cost_key(queues.inputs, queues.measured) != \
        cost_key(again.inputs, again.measured)
    changed = [
        dataclasses.replace(again, warm={d: copy.deepcopy(q) for d, q in again.warm.items()}),
        dataclasses.replace(again, inputs=dataclasses.replace(inputs, attacked_slots=(1, 2))),
        dataclasses.replace(again, inputs=dataclasses.replace(inputs, key=(-1, inputs.key[1]))),
        dataclasses.replace(again, reason="attack on 2,3"),
        dataclasses.replace(again, full=not again.full),
        dataclasses.replace(again, learn=lambda *a, **k: None),
    ]
    assert all(job_key(job) != job_key(again) for job in changed)
    assert job_key(dataclasses.replace(again, inputs=dataclasses.replace(
        inputs, geometry=None))) is None  # it would build its geometry: never prepared


def test_the_store_tries_each_relay_once_per_round_and_drops_an_old_basis():
    router = make_router(flows=FLOWS)
    router.recompute_now(T0)
    job = router.next_preparation(T0)
    store = PreparedRecoveries(limit=2, max_age_s=1.0)
    basis, other = (1, 0), (2, 0)
    costs, moved = ("q", None), ("q2", None)
    assert [store.next_target(basis, [3, 2, 9], costs, T0) for _ in range(3)] == [3, 2, None]
    assert store.keep(job, job.run(), basis, T0) and len(store) == 1
    assert store.round_s == 0.25
    assert store.next_target(basis, [3, 2], costs, T0 + 0.9) is None  # same costs: no round
    assert store.next_target(basis, [3, 2], moved, T0 + 0.2) is None  # a round is 0.25 s
    assert store.next_target(basis, [3, 2], moved, T0 + 0.25) == 3 and len(store) == 1
    assert not store.keep(job, job.run(), other, T0)  # built on another basis: dropped
    assert store.next_target(other, [3, 2], moved, T0) == 3 and len(store) == 0


def test_the_service_prepares_in_its_worker_and_recovers_from_the_prepared_result():
    async def body():
        async with Harness(flows=FLOWS) as h:
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            await h.until_chain(7, 4, [7, 2, 4])
            counters, router = h.service.counters, h.service.router
            await until(lambda: router.counters["recoveries_prepared"] == 3, WAIT_S,
                        "the three relays prepared")
            inline = counters["recomputes_inline"]
            gcs = await h.ground()
            gcs.send(AttackNotice(GCS, 190, 0, 1, 3, 1))
            await h.until_chain(1, 5, optimum(1, 5, attacked=[3])[0])
            assert h.uavs[1].routes[5].flags & FLAG_RECOVERED
            assert router.counters["recoveries_from_prepared"] == 1
            assert counters["recomputes_inline"] == inline  # no job learned after the notice
            await until(lambda: router.reports[-1].flows[0].optimal_delay_s is not None,
                        WAIT_S, "the optimality gap of the report")
            assert router.reports[-1].prepared
            assert router.reports[-1].flows[0].gap == 0.0
            assert "1 from recoveries prepared before the notice" in h.service.status_line()
            metrics = render_metrics(h.service.engine, h.service.clock())
            assert "mavroute_prepared_recoveries_used_total 1\n" in metrics
            # the new routes' relays may be prepared by now too
            assert re.search(r"^mavroute_prepared_recoveries_total ([3-9]|\d\d+)$", metrics, re.M)

    run(body())
