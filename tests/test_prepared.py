"""Recoveries prepared before the notice: the same routes and Q-values as learning after it,
re-priced on the costs of the notice and used only within the drift band there, never when
anything that decides the route (the links, the attacked set, the flows) has changed."""

import asyncio
import copy
import dataclasses
import re
import time
import urllib.request

import numpy as np
import pytest
from fakes import GCS, WAIT_S, FakeUAV, Harness, run, serve_http, until
from handplaced import GCS_ADDR, LAYOUT, QUEUES, T0, addr, feed, make_router, optimum, position

from mavroute.control.prepared import (
    PreparedRecoveries,
    cost_key,
    job_key,
    warm_key,
    within_band,
)
from mavroute.control.view import render_metrics
from mavroute.ids import slot
from mavroute.link.events import FLAG_RECOVERED, AttackNotice, FlowRequest, GpsReport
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
    prepared, plain = make_router(flows=flows), make_router(flows=flows, prepare=0)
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


def move_out_of_range(router, now):
    router.receive(position(6, (-200, 450, 100)), addr(6), now)  # 6 loses its link to 2


def cut_the_prepared_path(router, now):
    # 2 loses its link to 4: 1-2-4-5, the recovery from an attack on 3, is cut (and 4 has
    # no other way in without 3: 1->5 is unreachable)
    router.receive(position(2, (-50, 300, 100)), addr(2), now)


def second_attack(router, now):
    attack(router, 2, seq=2, now=now)


def new_flow(router, now):
    router.receive(FlowRequest(GCS, 190, 6, 5, 1), GCS_ADDR, now)


@pytest.mark.parametrize("change", [cut_the_prepared_path, second_attack, new_flow])
def test_a_prepared_recovery_is_not_used_once_its_structure_or_its_path_changed(change):
    router = make_router(flows=FLOWS)
    router.recompute_now(T0)
    assert len(prepare_all(router)) == 3
    now = T0 + 0.5
    change(router, now)
    attack(router, 3, now=now)
    router.recompute_now(now)
    assert router.counters["recoveries_from_prepared"] == 0
    # the links are checked by re-pricing once the structure matched
    assert router.counters["recoveries_prepared_refused"] == int(change is cut_the_prepared_path)
    layout = {**LAYOUT, 2: (-50, 300, 100)} if change is cut_the_prepared_path else LAYOUT
    assert router.flows[(1, 5)].path == optimum(1, 5, layout=layout,
                                                attacked=sorted(router.nodes.attacked))[0]
    if change is cut_the_prepared_path:
        assert router.flows[(1, 5)].path is None


def test_a_link_change_off_the_prepared_path_keeps_the_prepared_recovery():
    """With GPS noise the links at the edge of the range come and go; one that no prepared
    path uses leaves the prepared recovery usable, priced on the links of now."""
    router = make_router(flows=FLOWS)
    router.recompute_now(T0)
    assert len(prepare_all(router)) == 3
    now = T0 + 0.5
    move_out_of_range(router, now)
    attack(router, 3, now=now)
    router.recompute_now(now)
    assert router.counters["recoveries_from_prepared"] == 1
    assert router.counters["recoveries_prepared_refused"] == 0
    layout = {**LAYOUT, 6: (-200, 450, 100)}
    path, best_s = optimum(1, 5, layout=layout, attacked=[3])
    assert router.flows[(1, 5)].path == path
    flow = next(f for f in router.reports[-1].flows if (f.source, f.destination) == (1, 5))
    assert flow.optimal_delay_s == pytest.approx(best_s, rel=1e-6)


def test_a_move_that_changes_no_link_keeps_the_prepared_recovery_repriced():
    """GPS noise: a fix that moved 1 m bumps the geometry but changes no link, so the
    prepared recovery is used, priced on the new positions, with the gap measured there."""
    router = make_router(flows=FLOWS)
    router.recompute_now(T0)
    assert len(prepare_all(router)) == 3
    now = T0 + 0.5
    move(router, now)
    assert router.next_preparation(now) is None  # the round's relays are prepared
    attack(router, 3, now=now)
    router.recompute_now(now)
    assert router.counters["recoveries_from_prepared"] == 1
    assert router.counters["recoveries_from_prepared_on_older_costs"] == 1
    report = router.reports[-1]
    assert report.prepared and not report.prepared_exact
    assert "s before the notice, re-priced on the delays of now)" in report.line
    path, best_s = optimum(1, 5, layout=LAYOUT_MOVED, attacked=[3])
    flow = next(f for f in report.flows if (f.source, f.destination) == (1, 5))
    assert flow.path == path and flow.optimal_delay_s == pytest.approx(best_s, rel=1e-6)
    assert flow.delay_s == pytest.approx(best_s, rel=1e-6)


LAYOUT_MOVED = {**LAYOUT, 6: (1, 401, 100)}


@pytest.mark.parametrize("age_s", [0.3, 30.0])
def test_a_recovery_prepared_on_other_queues_is_repriced_on_the_queues_of_now(age_s):
    """A queue that changed after the preparation, off the recovered path: the prepared
    routes are used at any age, priced on today's queues, and the log shows that gap."""
    queues = dict(QUEUES)
    queues[6] += 1  # UAV 6 is on neither path: the same recovery, other costs
    router = make_router(flows=FLOWS)
    router.recompute_now(T0)
    assert len(prepare_all(router)) == 3
    now = T0 + age_s
    feed(router, now, queues=queues)
    attack(router, 3, now=now)
    router.recompute_now(now)
    assert router.counters["recoveries_from_prepared"] == 1
    assert router.counters["recoveries_from_prepared_on_older_costs"] == 1
    report = router.reports[-1]
    assert report.prepared_age_s == pytest.approx(age_s) and not report.prepared_exact
    path, best_s = optimum(1, 5, queues=queues, attacked=[3])
    assert router.flows[(1, 5)].path == path
    flow = next(f for f in report.flows if (f.source, f.destination) == (1, 5))
    assert flow.optimal_delay_s == pytest.approx(best_s, rel=1e-6)
    assert f"opt {best_s * 1e6:.1f}us, gap 0.00%" in report.line


def test_the_drift_band_is_the_drift_checks():
    assert within_band(200e-6, 100e-6, 0.2, 100e-6)  # the absolute floor
    assert not within_band(201e-6, 100e-6, 0.2, 100e-6)
    assert within_band(1.2e-3, 1e-3, 0.2, 100e-6) and not within_band(1.21e-3, 1e-3, 0.2, 100e-6)
    assert within_band(float("inf"), float("inf"), 0.2, 100e-6)
    assert not within_band(float("inf"), 1e-3, 0.2, 100e-6)


GRID = {3 * r + c + 1: (300 * c, 300 * r, 100) for r in range(3) for c in range(3)}
"""UAVs 1-9 on a 300 m grid (1 at a corner, 5 in the middle, 9 at the far corner)."""
GRID_QUEUES = {**dict.fromkeys(GRID, 3), 2: 4}
"""1 -> 9 goes 1-5-9; without 5, 1-4-8-9 (2's longer queue breaks the tie with 1-2-6-9)."""


def test_a_prepared_path_that_the_queues_made_slow_is_refused_and_the_recovery_learned():
    """Relay 4's queue goes 3 -> 400 after the recovery from an attack on 5 was prepared
    (1-4-8-9): re-priced it costs 46.7 times the optimum, far outside the drift band, so
    the job learns after the notice, and the log's gap is the one measured now."""
    router = make_router(flows=((1, 9),), layout=GRID, queues=GRID_QUEUES)
    router.recompute_now(T0)
    assert router.flows[(1, 9)].path == [1, 5, 9]
    assert prepare_all(router) == ["attack on 5"]
    kept = next(iter(router.prepared._results.values())).result
    assert kept.learned[(1, 9)].path == [1, 4, 8, 9]
    queues = {**GRID_QUEUES, 4: 400}
    now = T0 + 0.2
    feed(router, now, GRID, queues)
    attack(router, 5, now=now)
    router.recompute_now(now)
    assert router.counters["recoveries_from_prepared"] == 0
    assert router.counters["recoveries_prepared_refused"] == 1
    path, best_s = optimum(1, 9, GRID, queues, attacked=[5])
    assert path == [1, 2, 6, 9] and router.flows[(1, 9)].path == path
    report = router.reports[-1]
    assert not report.prepared
    assert report.flows[0].optimal_delay_s == pytest.approx(best_s, rel=1e-5)
    assert "1->9 1-2-6-9" in report.line and f"opt {best_s * 1e6:.1f}us" in report.line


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


def test_a_result_prepared_before_another_install_is_kept_and_repriced_when_used():
    """A job installed while the preparation ran (here a new flow's to the same destination)
    replaces the Q-table: the result is kept, and used on a later notice re-priced (not exact:
    another warm start)."""
    router = make_router(flows=FLOWS)
    router.recompute_now(T0)
    job = router.next_preparation(T0)
    assert job.reason == "attack on 2"
    result = job.run()
    router.receive(FlowRequest(GCS, 190, 5, 4, 1), GCS_ADDR, T0)  # a new Q-table for 4
    router.recompute_now(T0)  # a new route version while the preparation ran
    assert router.flows[(5, 4)].path == [5, 4]
    assert router.keep_prepared(job, result, T0) and len(router.prepared) == 1
    now = T0 + 0.1
    attack(router, 2, now=now)
    router.recompute_now(now)
    report = router.reports[-1]
    assert router.counters["recoveries_from_prepared"] == 1 and not report.prepared_exact
    assert router.flows[(7, 4)].path == optimum(7, 4, attacked=[2])[0]
    assert len(router.prepared) == 0  # a recovery from an attack drops every result


@pytest.mark.parametrize("config", [{"prepare": 0}, {"learning": "online"},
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
    assert warm_key(first) == warm_key(again)
    inputs = again.inputs
    queues = dataclasses.replace(again, inputs=dataclasses.replace(
        inputs, queue_packets=inputs.queue_packets + 1))
    assert job_key(queues) == job_key(again) and cost_key(queues.inputs, queues.measured) != \
        cost_key(again.inputs, again.measured)
    # positions (and so links) are no part of the structure: re-pricing judges them
    far = inputs.positions_m.copy()
    far[0] += 5000.0  # the first live UAV out of everyone's range
    moved = dataclasses.replace(inputs, key=(-1, inputs.key[1]), geometry=None, positions_m=far)
    assert job_key(dataclasses.replace(again, inputs=moved)) == job_key(again)
    # nor the warm start: it only decides whether a match is exact
    rewarmed = dataclasses.replace(again, warm={d: copy.deepcopy(q) for d, q in again.warm.items()})
    assert job_key(rewarmed) == job_key(again) and warm_key(rewarmed) != warm_key(again)
    changed = [
        dataclasses.replace(again, inputs=dataclasses.replace(inputs, attacked_slots=(1, 2))),
        dataclasses.replace(again, reason="attack on 2,3"),
        dataclasses.replace(again, full=not again.full),
        dataclasses.replace(again, learn=lambda *a, **k: None),
    ]
    assert all(job_key(job) != job_key(again) for job in changed)


def test_the_store_tries_each_relay_once_per_round_and_keeps_results_across_bases():
    router = make_router(flows=FLOWS)
    router.recompute_now(T0)
    job = router.next_preparation(T0)
    store = PreparedRecoveries(limit=2, round_s=0.25)
    basis, other = (1,), (2,)
    costs, moved = ("q", None), ("q2", None)
    assert [store.next_target(basis, [3, 2, 9], costs, T0) for _ in range(3)] == [3, 2, None]
    assert store.keep(job, job.run(), T0) and len(store) == 1
    assert store.round_s == 0.25
    assert store.next_target(basis, [3, 2], costs, T0 + 0.9) is None  # same costs: no round
    assert store.next_target(basis, [3, 2], moved, T0 + 0.2) is None  # a round is 0.25 s
    assert store.next_target(basis, [3, 2], moved, T0 + 0.25) == 3 and len(store) == 1
    assert store.next_target(basis, [3, 2], moved, T0 + 0.25) == 2
    # a new basis starts a new round too, once the round is old enough; results stay
    assert store.next_target(other, [3, 2], moved, T0 + 0.3) is None
    assert store.next_target(other, [3, 2], moved, T0 + 0.5) == 3 and len(store) == 1
    assert store.keep(job, job.run(), T0 + 0.5) and len(store) == 1  # replaces its own
    assert not PreparedRecoveries(limit=0).keep(job, job.run(), T0)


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


def start_serve(*args):
    """A real ``mavroute serve`` on free loopback ports (UDP and ``--http``); returns (process,
    udp address, http base, the log lines so far, kept growing by a thread)."""
    serve = serve_http(*args)
    return serve.proc, serve.address, serve.http, serve.lines


def metric(http, name):
    with urllib.request.urlopen(f"{http}/metrics", timeout=5) as response:
        text = response.read().decode()
    found = re.search(rf"^{name} (\d+)$", text, re.M)
    return 0 if found is None else int(found[1])


@pytest.mark.loopback
@pytest.mark.slow
def test_a_real_service_never_installs_a_prepared_path_that_a_queue_change_made_slow():
    """Over loopback against ``mavroute serve``: 1 -> 9 runs 1-5-9 and the recovery from an
    attack on 5 (1-4-8-9) is prepared; relay 4's queue then goes 3 -> 400 and the attack on
    5 follows at once. The recovery installed is the one that is optimal on the queues the
    service has (1-2-6-9, not 1-4-8-9 at 46.7 times the cost), and the log line prices
    the path and its optimum on those queues."""
    # the paper's eq. (5), as the sans-IO optimum of these tests prices it
    proc, udp, http, lines = start_serve("--flow", "1:9", "--debounce", "0.05",
                                         "--cost-model", "paper")

    async def body():
        uavs = {i: await FakeUAV(i).connect(udp) for i in GRID}
        gcs = await FakeUAV(GCS, compid=190).connect(udp)
        queues, silent = dict(GRID_QUEUES), set()

        def report_all():
            for i, uav in uavs.items():
                if i not in silent:
                    uav.report(GRID[i], queues[i])

        async def chain():
            path, node = [1], 1
            while node != 9 and len(path) < 10:
                route = uavs[node].routes.get(9)
                if route is None or route.next_hop == 0:
                    return None
                node = route.next_hop
                path.append(node)
            return path

        try:
            deadline = time.monotonic() + 30
            while (await chain()) != [1, 5, 9] or \
                    metric(http, "mavroute_prepared_recoveries_total") < 1:
                assert time.monotonic() < deadline, "1-5-9 and a prepared recovery"
                report_all()
                await asyncio.sleep(0.1)
            queues[4] = 400
            report_all()  # the queue change, and at once the attack on 5
            silent.add(5)
            await asyncio.sleep(0.02)
            gcs.send(AttackNotice(GCS, 190, 0, 1, 5, 1))
            await until(lambda: uavs[1].routes[9].flags & FLAG_RECOVERED, WAIT_S,
                        "the recovered entry at UAV 1")
            recovered = [u for u in uavs[1].updates()
                         if u.destination == 9 and u.flags & FLAG_RECOVERED]
            assert {u.next_hop for u in recovered} == {2}, "1-4-8-9 was installed"
            for _ in range(10):  # let the log line (gap measured after the push) arrive
                if any("attack on 5" in line for line in lines):
                    break
                report_all()
                await asyncio.sleep(0.1)
        finally:
            for uav in [*uavs.values(), gcs]:
                uav.close()

    try:
        run(body())
    finally:
        proc.terminate()
        proc.wait(10)
    line = next(line for line in lines if "attack on 5" in line)
    path, best_s = optimum(1, 9, GRID, {**GRID_QUEUES, 4: 400}, attacked=[5])
    found = re.search(r"1->9 ([\d-]+) ([\d.]+)us \(opt ([\d.]+)us, gap ([\d.]+)%", line)
    assert found, line
    assert found[1] == "-".join(map(str, path)) == "1-2-6-9"
    assert float(found[2]) == pytest.approx(best_s * 1e6, abs=0.2)
    assert float(found[3]) == pytest.approx(best_s * 1e6, abs=0.2)


EDGE_LAYOUT = {1: (0.0, 0.0, 100.0), 2: (230.0, 335.56, 100.0), 3: (300.0, -200.0, 100.0),
               4: (600.0, 0.0, 100.0), 5: (900.0, 0.0, 100.0)}
"""1 -> 5 runs 1-3-4-5 (3's queue is short); an attack on 3 recovers over 1-2-4-5, whose link
2-4 is 499.5 m long, 0.5 m inside O_max: with 0.5 m of GPS noise per axis it is gone in about
a quarter of the fixes unless the link rule holds it."""


def test_a_prepared_recovery_is_served_under_gps_noise_with_the_default_hysteresis():
    """Over loopback, the service at its defaults (``--link-hysteresis auto``): the UAVs send
    fixes with 0.5 m of noise per axis and GPS_RAW_INT with h_acc 0.5 m, so 2-4 is held (h =
    2.5 m: it would go at 502.5 m, 4 sigma of the distance's noise away) and each of three
    attacks on 3 is served from the recovery prepared before it."""
    rng = np.random.default_rng(7)

    async def body():
        async with Harness(flows=((1, 5),)) as h:
            assert h.service.config.link_hysteresis_m == "auto"
            for sysid in EDGE_LAYOUT:  # (Harness.fly would first report the hand-placed fixes)
                h.uavs[sysid] = await FakeUAV(sysid).connect(h.service.local_address)
            stop, noisy, nodes = asyncio.Event(), [], h.service.router.nodes

            async def report(sigma_m):
                while not stop.is_set():
                    for sysid, xyz in EDGE_LAYOUT.items():
                        uav = h.uavs[sysid]
                        uav.report(tuple(np.add(xyz, rng.normal(0.0, sigma_m, 3))))
                        uav.send(GpsReport(sysid, 1, 0, 3, 0, 0, 0, h_acc_mm=500))
                    await asyncio.sleep(0.1)
                    noisy.append((sigma_m, bool(nodes.links(h.service.clock())[slot(2), slot(4)])))

            task = asyncio.create_task(report(0.0))  # exact first: 2-4 begins linked
            await h.until_chain(1, 5, [1, 3, 4, 5])
            stop.set()
            await task
            stop.clear()
            task = asyncio.create_task(report(0.5))
            router, gcs = h.service.router, await h.ground()
            await until(lambda: len(noisy) >= 30, WAIT_S, "3 s of noisy fixes")
            try:
                for k in range(3):
                    await until(lambda: {slot(3)} in router.prepared.attacked_sets(), WAIT_S,
                                "the recovery from an attack on 3 prepared")
                    gcs.send(AttackNotice(GCS, 190, 0, 2 * k + 1, 3, 1))
                    await h.until_chain(1, 5, [1, 2, 4, 5])
                    assert router.counters["recoveries_from_prepared"] == k + 1, \
                        "\n".join(r.line for r in router.reports)
                    gcs.send(AttackNotice(GCS, 190, 0, 2 * k + 2, 3, 0))
                    await h.until_chain(1, 5, [1, 3, 4, 5])
            finally:
                stop.set()
                await task
            assert nodes.gps_sigma_m(2) == 0.5
            held = [linked for sigma, linked in noisy if sigma > 0]
            assert len(held) >= 30 and all(held)  # 2-4 never went with the noise

    run(body())
