"""The sans-IO flow router: optimal pushes, ACKs, recovery, debounce, refresh, snapshots."""

import logging
import math

import numpy as np
import pytest
from handplaced import (
    FRAME,
    GCS,
    GCS_ADDR,
    LAYOUT,
    QUEUES,
    T0,
    acks,
    addr,
    feed,
    make_router,
    optimum,
    position,
)

from mavroute.control.nodes import NodeTable
from mavroute.control.notices import NOTICE_MEMORY, NOTICE_PERSIST
from mavroute.control.router import DEFAULT_EXPLORE_S, Router, RouterConfig
from mavroute.control.tables import merge_paths
from mavroute.link.events import (
    ACCEPTED,
    DUPLICATE,
    FLAG_RECOVERED,
    FLAG_UNREACHABLE,
    MSG_ROUTE_ATTACK_NOTICE,
    MSG_ROUTE_FLOW,
    REJECTED,
    UNKNOWN_SYSTEM,
    AttackAck,
    AttackNotice,
    FlowRequest,
    QueueReport,
    Refused,
    RouteUpdate,
)
from mavroute.ids import slot
from mavroute.rl import learn_route


def chain(router, source, destination):
    """Follow the router's pushed next hops; raises on a loop."""
    hops = router.next_hops(destination)
    path, node = [source], source
    while node != destination:
        node = hops.get(node, 0)
        if node == 0:
            return None
        assert node not in path, f"loop {path + [node]}"
        path.append(node)
    return path


def notice(target, seq=1, state=1, sender=GCS, signed=False):
    return AttackNotice(sender, 190, 0, seq, target, state, signed)


def updates(out):
    return [o.event for o in out if isinstance(o.event, RouteUpdate)]


def test_recompute_pushes_the_dijkstra_path_to_every_uav_on_it():
    router = make_router()
    out = router.recompute_now(T0)
    path, delay_s = optimum(1, 5)
    assert path == [1, 3, 4, 5]
    sent = {o.event.target_system: o for o in out}
    assert sorted(sent) == [1, 3, 4]
    for k, node in enumerate(path[:-1]):
        u = sent[node].event
        assert (u.destination, u.next_hop, u.hops_to_go) == (5, path[k + 1], 3 - k)
        assert u.route_version == 1 and u.flags == 0
        assert sent[node].address == addr(node)
    assert sent[1].event.est_delay_us == pytest.approx(delay_s * 1e6, abs=1)
    assert router.flows[(1, 5)].path == path
    assert router.flows[(1, 5)].delay_s == pytest.approx(delay_s, rel=1e-4)


def test_est_delay_is_the_remaining_delay_to_the_destination():
    router = make_router()
    sent = {u.target_system: u for u in updates(router.recompute_now(T0))}
    _, delay_from_3 = optimum(3, 5)
    _, delay_from_4 = optimum(4, 5)
    assert sent[3].est_delay_us == pytest.approx(delay_from_3 * 1e6, abs=1)
    assert sent[4].est_delay_us == pytest.approx(delay_from_4 * 1e6, abs=1)


def test_recompute_log_line_shows_path_delay_gap_and_time():
    router = make_router()
    router.recompute_now(T0)
    line = router.reports[-1].line
    assert line.startswith("route v1 new flow: ")
    assert "1->5 1-3-4-5 " in line and "gap 0.00%" in line and " ms," in line


def test_a_result_that_brings_its_optimum_is_logged_once(caplog):
    """A result whose gap is known before the install (a prepared recovery, re-priced with
    its optimum) is logged at the install; the driver's complete_report after the send
    returns the same report and logs nothing more."""
    router = make_router()
    job = router.start_recompute(T0)
    result = job.run()
    result.measure_optimum()
    with caplog.at_level("INFO", logger="mavroute.control.router"):
        router.finish_recompute(result, T0)
        again = router.complete_report(result)
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("route v1")]
    assert len(lines) == 1 and "gap 0.00%" in lines[0]
    assert again is router.reports[-1] and again.line == lines[0]


def test_attack_notice_is_acked_and_only_the_flows_using_it_are_recomputed():
    router = make_router(flows=((1, 5), (7, 4)))
    router.recompute_now(T0)
    assert router.flows[(7, 4)].path == [7, 2, 4] == optimum(7, 4)[0]
    out = router.receive(notice(3, seq=7), GCS_ADDR, T0 + 1)
    assert acks(out) == [AttackAck(GCS, 7, 3, ACCEPTED)] and out[0].address == GCS_ADDR
    job = router.start_recompute(T0 + 1)
    assert job.flows == ((1, 5),)
    pushed = updates(router.finish_recompute(job.run(), T0 + 1))
    recovered, _ = optimum(1, 5, attacked=[3])
    assert chain(router, 1, 5) == recovered == router.flows[(1, 5)].path
    assert 3 not in recovered
    assert pushed and all(u.flags & FLAG_RECOVERED for u in pushed)
    assert all(u.target_system != 3 for u in pushed)
    assert router.flows[(7, 4)].path == [7, 2, 4]
    assert "attack on 3" in router.reports[-1].line


def test_duplicate_notice_changes_nothing():
    router = make_router()
    router.recompute_now(T0)
    router.receive(notice(3, seq=7), GCS_ADDR, T0 + 1)
    router.recompute_now(T0 + 1)
    version = router.route_version
    out = router.receive(notice(3, seq=7), GCS_ADDR, T0 + 2)
    assert acks(out) == [AttackAck(GCS, 7, 3, DUPLICATE)]
    assert router.start_recompute(T0 + 2) is None and router.route_version == version
    # Same seq from another sender is another notice.
    out = router.receive(notice(3, seq=7, sender=251), ("127.0.0.1", 1), T0 + 2)
    assert acks(out)[0].result == ACCEPTED


def test_notice_about_a_sysid_never_heard_is_unknown_and_changes_nothing():
    router = make_router()
    router.recompute_now(T0)
    out = router.receive(notice(77, seq=1), GCS_ADDR, T0 + 1)
    assert acks(out) == [AttackAck(GCS, 1, 77, UNKNOWN_SYSTEM)]
    assert router.nodes.attacked == set() and not router.due(T0 + 1)
    out = router.receive(notice(245, seq=2), GCS_ADDR, T0 + 1)  # the service itself
    assert acks(out)[0].result == UNKNOWN_SYSTEM


def test_notice_refused_by_the_codec_is_rejected_with_its_seq():
    router = make_router()
    refused = Refused(GCS, 190, MSG_ROUTE_ATTACK_NOTICE, "bad_signature", seq=9,
                      attacked_system=3)
    assert acks(router.receive(refused, GCS_ADDR, T0)) == [AttackAck(GCS, 9, 3, REJECTED)]
    assert router.nodes.attacked == set()
    flow_refused = Refused(GCS, 190, MSG_ROUTE_FLOW, "unsigned")
    assert router.receive(flow_refused, GCS_ADDR, T0) == []
    assert router.counters["flows_refused"] == 1


def test_unsigned_notice_and_flow_are_refused_when_signing_is_required():
    router = make_router(signing_required=True)
    assert acks(router.receive(notice(3), GCS_ADDR, T0))[0].result == REJECTED
    assert router.nodes.attacked == set()
    assert acks(router.receive(notice(3, seq=2, signed=True), GCS_ADDR, T0))[0].result == ACCEPTED
    router.receive(FlowRequest(GCS, 190, 6, 5, 1, signed=False), GCS_ADDR, T0)
    assert (6, 5) not in router.flows
    router.receive(FlowRequest(GCS, 190, 6, 5, 1, signed=True), GCS_ADDR, T0)
    assert (6, 5) in router.flows


def test_attack_on_the_destination_tells_the_source_it_is_unreachable():
    router = make_router()
    router.recompute_now(T0)
    router.receive(notice(5), GCS_ADDR, T0 + 1)
    out = router.recompute_now(T0 + 1)
    [u] = [u for u in updates(out) if u.target_system == 1]
    assert (u.target_system, u.destination, u.next_hop) == (1, 5, 0)
    assert u.flags == FLAG_UNREACHABLE | FLAG_RECOVERED
    assert out[0].address == addr(1)
    # The relays of the old path 1-3-4-5 are told their entries are withdrawn (issue 9 item 19).
    withdrawn = [u for u in updates(out) if u.target_system != 1]
    assert {(u.target_system, u.next_hop, u.flags) for u in withdrawn} == {
        (3, 0, FLAG_UNREACHABLE), (4, 0, FLAG_UNREACHABLE)}
    assert not router.flows[(1, 5)].reachable
    assert "1->5 unreachable" in router.reports[-1].line


def test_restore_notice_brings_the_uav_back_after_the_debounce():
    router = make_router(debounce_s=0.2)
    router.recompute_now(T0)
    router.receive(notice(3, seq=1), GCS_ADDR, T0 + 1)
    router.recompute_now(T0 + 1)
    assert 3 not in router.flows[(1, 5)].path
    out = router.receive(notice(3, seq=2, state=0), GCS_ADDR, T0 + 2)
    assert acks(out)[0].result == ACCEPTED and router.nodes.attacked == set()
    router.tick(T0 + 2)
    assert not router.due(T0 + 2.1) and router.due(T0 + 2.2)
    pushed = updates(router.recompute_now(T0 + 2.2))
    assert chain(router, 1, 5) == [1, 3, 4, 5]
    assert all(not u.flags & FLAG_RECOVERED for u in pushed)  # a restore is not an attack


def test_restore_after_an_attack_that_recomputed_only_some_flows_is_a_link_change():
    router = make_router(flows=((1, 5), (7, 4)), debounce_s=0.2)
    router.recompute_now(T0)
    router.receive(notice(3, seq=1), GCS_ADDR, T0 + 1)
    job = router.start_recompute(T0 + 1)
    assert not job.full  # only 1 -> 5 used 3
    router.finish_recompute(job.run(), T0 + 1)
    router.tick(T0 + 1.5)
    assert not router.due(T0 + 1.8)  # the attack itself is not a link change
    router.receive(notice(3, seq=2, state=0), GCS_ADDR, T0 + 2)
    router.tick(T0 + 2)
    assert router.due(T0 + 2.2)
    router.recompute_now(T0 + 2.2)
    assert chain(router, 1, 5) == [1, 3, 4, 5]


def test_attack_on_a_uav_no_route_uses_recomputes_nothing():
    router = make_router()
    router.recompute_now(T0)
    router.receive(notice(6), GCS_ADDR, T0 + 1)
    for k in range(1, 20):  # well past link checks and the debounce
        router.tick(T0 + 1 + 0.05 * k)
        assert router.start_recompute(T0 + 1 + 0.05 * k) is None
    assert router.route_version == 1


def test_link_change_recomputes_every_flow_after_the_debounce():
    # single path: with --paths 2, 3 would also have split 7 -> 4's traffic by then
    router = make_router(flows=((1, 5), (7, 4)), debounce_s=0.2, paths=1)
    router.recompute_now(T0)
    moved = {**LAYOUT, 3: (300, -900, 100)}  # 3 flies out of range of everyone
    feed(router, T0 + 1, moved)
    router.tick(T0 + 1)
    assert not router.due(T0 + 1.1)  # noticed, but the debounce has not passed
    assert router.due(T0 + 1.2)
    job = router.start_recompute(T0 + 1.2)
    assert job.full and set(job.flows) == {(1, 5), (7, 4)}
    pushed = updates(router.finish_recompute(job.run(), T0 + 1.2))
    assert all(u.flags == 0 for u in pushed if u.next_hop)  # not an attack
    assert chain(router, 1, 5) == optimum(1, 5, moved)[0] == [1, 2, 4, 5]
    # 3 is on no route any more: its entry for 5 is withdrawn (issue 9 item 19).
    assert [(u.target_system, u.destination, u.flags) for u in pushed if not u.next_hop] == [
        (3, 5, FLAG_UNREACHABLE)]
    assert "links changed" in router.reports[-1].line


def test_link_check_while_a_full_recompute_runs_does_not_schedule_another():
    router = make_router(flows=((1, 5), (7, 4)), debounce_s=0.2)
    router.recompute_now(T0)
    moved = {**LAYOUT, 3: (300, -900, 100)}
    feed(router, T0 + 1, moved)
    router.tick(T0 + 1)
    job = router.start_recompute(T0 + 1.2)
    assert job.full
    feed(router, T0 + 1.25, moved)  # same links, new reports, while the job runs
    router.tick(T0 + 1.3)
    router.finish_recompute(job.run(), T0 + 1.3)
    for k in range(10):
        router.tick(T0 + 1.3 + 0.1 * k)
        assert not router.due(T0 + 1.3 + 0.1 * k)


def test_an_abandoned_full_recompute_is_due_again():
    router = make_router(flows=((1, 5),), debounce_s=0.2)
    router.recompute_now(T0)
    feed(router, T0 + 1, {**LAYOUT, 3: (300, -900, 100)})
    router.tick(T0 + 1)
    job = router.start_recompute(T0 + 1.2)
    router.abandon(job)
    assert router.due(T0 + 1.2) and router.start_recompute(T0 + 1.2).full


def test_position_change_inside_the_same_links_does_not_recompute():
    router = make_router()
    router.recompute_now(T0)
    nudged = {k: (x + 5, y, z) for k, (x, y, z) in LAYOUT.items()}
    feed(router, T0 + 1, nudged)
    for k in range(10):
        router.tick(T0 + 1 + 0.1 * k)
    assert not router.due(T0 + 2)


def test_a_uav_a_view_of_the_links_drops_is_still_logged_and_counted_at_the_tick(caplog):
    """The geometry a recompute (or any view) asks for expires silent UAVs first; the
    router's next tick still says "uav N silent" and counts the timeout."""
    router = make_router()
    router.recompute_now(T0)
    alive = {k: v for k, v in LAYOUT.items() if k != 3}
    feed(router, T0 + 4, alive)
    router.nodes.geometry(T0 + 6)  # UAV 3 silent for 6 s: out of the graph here
    assert router.nodes.live_sysids(T0 + 6) == [1, 2, 4, 5, 6, 7]
    with caplog.at_level(logging.INFO, logger="mavroute.control.router"):
        router.tick(T0 + 6)
    assert router.counters["timeouts"] == 1
    assert "uav 3 silent for over" in caplog.text
    router.tick(T0 + 7)
    assert router.counters["timeouts"] == 1  # once


def test_silent_uav_times_out_and_routes_leave_it_without_recovered_flag():
    router = make_router()
    router.recompute_now(T0)
    alive = {k: v for k, v in LAYOUT.items() if k != 3}
    for t in (T0 + 2, T0 + 4, T0 + 6):
        feed(router, t, alive)
        router.tick(t)
    assert router.nodes.live_sysids(T0 + 6) == [1, 2, 4, 5, 6, 7]
    assert router.counters["timeouts"] == 1
    pushed = updates(router.recompute_now(T0 + 6.5))
    assert chain(router, 1, 5) == [1, 2, 4, 5]
    assert pushed and all(not u.flags & FLAG_RECOVERED for u in pushed)
    assert router.nodes.attacked == set()


def test_route_flow_add_computes_only_the_new_flow_and_remove_stops_it():
    router = make_router(flows=((1, 5),))
    router.recompute_now(T0)
    router.receive(FlowRequest(GCS, 190, 7, 4, 1), GCS_ADDR, T0 + 1)
    job = router.start_recompute(T0 + 1)
    assert job.flows == ((7, 4),)
    pushed = updates(router.finish_recompute(job.run(), T0 + 1))
    assert {u.target_system for u in pushed} == {7, 2}
    assert chain(router, 7, 4) == [7, 2, 4]
    out = router.receive(FlowRequest(GCS, 190, 7, 4, 0), GCS_ADDR, T0 + 2)
    assert (7, 4) not in router.flows and router.table(4) == {}
    # Its entries are withdrawn at once: next_hop 0 and UNREACHABLE (issue 9 item 19).
    assert {(u.target_system, u.destination, u.next_hop, u.flags) for u in updates(out)} == {
        (7, 4, 0, FLAG_UNREACHABLE), (2, 4, 0, FLAG_UNREACHABLE)}
    assert {o.address for o in out} == {addr(7), addr(2)}
    assert router.start_recompute(T0 + 2) is None
    refreshed = updates(router.refresh())
    assert {u.destination for u in refreshed if u.next_hop} == {5}
    assert {u.destination for u in refreshed if not u.next_hop} == {4}  # re-sent a few times


def test_a_uav_on_a_route_that_asks_for_a_flow_gets_its_entry_again_at_once():
    router = make_router(flows=((1, 5),))
    router.recompute_now(T0)
    path = chain(router, 1, 5)
    relay = path[1]
    entry = router.table(5)[relay]
    # the relay's pushes were lost: a packet for 5 finds no entry there, and it asks
    out = router.receive(FlowRequest(relay, 1, relay, 5, 1), addr(relay), T0 + 1)
    assert [(o.event, o.address) for o in out] == [(entry, addr(relay))]
    assert router.counters["flow_resends"] == 1
    # a UAV off every route gets nothing now; its flow is computed at the next recompute
    assert router.receive(FlowRequest(7, 1, 7, 5, 1), addr(7), T0 + 1) == []
    assert router.counters["flow_resends"] == 1


def test_removing_one_of_two_flows_to_a_destination_keeps_the_other():
    router = make_router(flows=((1, 5), (6, 5)))
    router.recompute_now(T0)
    router.remove_flow(1, 5)
    assert chain(router, 6, 5) == router.flows[(6, 5)].path
    assert set(router.table(5)) == set(router.flows[(6, 5)].path[:-1])


@pytest.mark.parametrize("flow", [(1, 1), (245, 5), (1, 245), (0, 5), (1, 255)])
def test_invalid_flows_are_refused(flow):
    router = make_router(flows=())
    with pytest.raises(ValueError, match="flow"):
        router.add_flow(*flow)
    router.receive(FlowRequest(GCS, 190, flow[0], flow[1], 1), GCS_ADDR, T0)
    assert router.flows == {} and router.counters["flows_refused"] == 1


def test_route_version_grows_by_one_on_every_recompute():
    router = make_router(flows=((1, 5), (7, 4)))
    versions = []
    router.recompute_now(T0)
    versions.append(router.route_version)
    for k, victim in enumerate((3, 2)):
        router.receive(notice(victim, seq=k), GCS_ADDR, T0 + k + 1)
        out = router.recompute_now(T0 + k + 1)
        versions.append(router.route_version)
        assert {u.route_version for u in updates(out)} == {router.route_version}
    assert versions == [1, 2, 3]


def test_refresh_resends_the_same_entries_every_period():
    router = make_router(refresh_s=1.0, repeats=0)
    first = updates(router.recompute_now(T0))
    assert router.tick(T0 + 0.5) == []
    again = updates(router.tick(T0 + 1.0))
    assert sorted(again, key=lambda u: u.target_system) == \
        sorted(first, key=lambda u: u.target_system)
    assert router.tick(T0 + 1.5) == [] and updates(router.tick(T0 + 2.0))


def test_recompute_warm_starts_the_learner_from_the_previous_q():
    calls = []

    def spy(*args, **kwargs):
        result = learn_route(*args, **kwargs)
        calls.append((kwargs.get("warm_start"), result.q))
        return result

    router = make_router(flows=((1, 5), (6, 5)), learn=spy)
    router.recompute_now(T0)
    assert calls[0][0] is None
    assert calls[1][0] is calls[0][1]  # the second flow to 5 shares the Q-table
    router.receive(notice(3), GCS_ADDR, T0 + 1)
    router.recompute_now(T0 + 1)
    assert calls[2][0] is calls[1][1]  # recovery starts from the Q learned before


def test_learner_without_a_path_falls_back_to_dijkstra_and_says_so():
    def out_of_budget(*args, **kwargs):  # the budget ran out before Q led anywhere
        result = learn_route(*args, **kwargs)
        result.path = None
        return result

    router = make_router(learn=out_of_budget)
    router.recompute_now(T0)
    assert router.flows[(1, 5)].path == optimum(1, 5)[0]
    assert router.reports[-1].flows[0].fallback
    assert "dijkstra fallback" in router.reports[-1].line
    assert router.counters["learner_fallbacks"] == 1


def test_a_job_over_its_budget_raises_and_runs_again_to_the_same_result():
    """A budget stops the job between episodes (built-in learner) and keeps nothing; run
    again without one, the job gives what an unbudgeted run gives."""
    from mavroute.control.recompute import OverBudget

    router = make_router(flows=((1, 5), (7, 4)))
    router.recompute_now(T0)
    router.receive(notice(3), GCS_ADDR, T0 + 1)
    job = router.start_recompute(T0 + 1)
    assert job.interruptible
    clock = iter(range(1000))  # one CPU "second" per reading: the first check is over
    with pytest.raises(OverBudget):
        job.run(budget_s=0.5, cpu_clock=lambda: next(clock))
    assert job.run(budget_s=60.0).learned == job.run().learned
    router.finish_recompute(job.run(), T0 + 1)
    assert chain(router, 1, 5) == optimum(1, 5, attacked=[3])[0]


def test_a_job_over_its_budget_keeps_the_intact_matrix_it_built_for_its_run_again():
    # In a flying swarm the attack job builds the intact delay matrix (the fixes moved since
    # the last job); a run again after OverBudget, in the worker thread, starts from it.
    from mavroute.control.recompute import OverBudget

    router = make_router(flows=((1, 5), (7, 4)))
    router.recompute_now(T0)
    feed(router, T0 + 1, {**LAYOUT, 6: (10, 420, 100)})   # UAV 6 moved: a new geometry
    router.receive(notice(3), GCS_ADDR, T0 + 1)
    job = router.start_recompute(T0 + 1)
    assert job.intact_delay_s is None
    clock = iter(range(1000))
    with pytest.raises(OverBudget):
        job.run(budget_s=0.5, cpu_clock=lambda: next(clock))
    built = job.intact_delay_s
    assert built is not None
    np.testing.assert_array_equal(built, job.inputs.intact_delay_s())
    result = job.run()
    assert result.intact_delay_s is built


def test_a_small_job_whose_fixes_moved_is_placed_in_the_worker_at_once():
    # The service tries a small recovery on its event loop, except when the fixes moved since
    # the last job: then it would build the geometry there (most of the budget), so the job
    # goes to the worker thread at once. No worker thread, or no budget: as before.
    from mavroute.service import INLINE, NEW_GEOMETRY, WORKER, job_placement

    def attack_job(moved):
        router = make_router(flows=((1, 5), (7, 4)))        # 1-3-4-5 and 7-2-4
        router.recompute_now(T0)
        if moved:
            feed(router, T0 + 1, {**LAYOUT, 6: (1, 401, 100)})   # 1.4 m: the same links
        router.receive(notice(3), GCS_ADDR, T0 + 1)        # cuts 1 -> 5 only
        return router.start_recompute(T0 + 1)

    still, moved = attack_job(False), attack_job(True)
    assert still.flows == moved.flows == ((1, 5),)
    assert still.inputs.geometry is not None and moved.inputs.geometry is None
    assert job_placement(still, 0.005, worker=True) == INLINE
    assert job_placement(moved, 0.005, worker=True) == NEW_GEOMETRY
    for job in (still, moved):
        assert job_placement(job, 0.005, worker=False) == WORKER   # run where it is
        assert job_placement(job, 0.0, worker=True) == WORKER      # inline runs turned off
    assert moved.run().learned[(1, 5)].path == optimum(1, 5, attacked=[3])[0]


def test_only_a_built_in_learner_is_stopped_between_episodes():
    seen = []

    def spy(*args, **kwargs):
        seen.append(sorted(kwargs))
        return learn_route(*args, **kwargs)

    router = make_router(learn=spy)
    job = router.start_recompute(T0)
    assert not job.interruptible
    job.run(budget_s=60.0)  # checked between flows only: the injected learner gets no hook
    assert "after_episode" not in seen[-1]
    built_in = make_router().start_recompute(T0)
    assert built_in.interruptible
    calls = []
    built_in.run(budget_s=60.0, cpu_clock=lambda: calls.append(1) or 0.0)
    assert len(calls) >= 3  # the start, after each episode, after the flow


def test_flow_removed_while_its_job_runs_is_skipped():
    router = make_router(flows=((1, 5),))
    job = router.start_recompute(T0)
    router.remove_flow(1, 5)
    assert router.finish_recompute(job.run(), T0) == []
    assert router.table(5) == {}


def _random_swarm(seed, n=40):
    rng = np.random.default_rng(seed)
    layout = {i: (float(x), float(y), float(z)) for i, (x, y, z) in
              enumerate(np.c_[rng.uniform(0, 1200, (n, 2)), rng.uniform(130, 140, n)], 1)}
    queues = {i: int(q) for i, q in zip(layout, rng.integers(1, 6, n))}
    return rng, layout, queues


@pytest.mark.parametrize("seed", range(8))
def test_every_pushed_chain_is_loop_free_and_avoids_attacked_uavs(seed):
    rng, layout, queues = _random_swarm(seed)
    dest = int(rng.integers(1, 41))
    sources = [int(s) for s in rng.choice([i for i in layout if i != dest], 8, replace=False)]
    router = make_router(flows=[(s, dest) for s in sources], layout=layout, queues=queues)
    router.recompute_now(T0)
    on_paths = [n for f in router.flows.values() if f.path for n in f.path[1:-1]]
    victims = [int(v) for v in dict.fromkeys(on_paths)][:3]
    for k, victim in enumerate(victims):
        router.receive(notice(victim, seq=k), GCS_ADDR, T0 + 1 + k)
        router.recompute_now(T0 + 1 + k)
        dead = router.nodes.attacked
        table = router.table(dest)
        for node in table:
            if node in dead:
                continue
            path = chain(router, node, dest)  # asserts no loop
            if path is not None:
                assert dead.isdisjoint(path), (node, path)
        for f in router.flows.values():
            best, _ = optimum(f.source, dest, layout, queues, attacked=dead)
            assert (f.path is None) == (best is None)
            if f.path is not None:
                assert chain(router, f.source, dest) == f.path


def test_merge_paths_gives_each_uav_one_next_hop_towards_the_destination():
    rng = np.random.default_rng(3)
    for _ in range(200):
        nodes = list(rng.permutation(np.arange(1, 15)))
        dest = int(nodes.pop())
        paths = []
        for _ in range(int(rng.integers(1, 6))):
            k = int(rng.integers(1, 6))
            paths.append([int(x) for x in rng.choice(nodes, k, replace=False)] + [dest])
        table, actual = merge_paths(paths, dest)
        for path in actual:
            assert path[-1] == dest and len(set(path)) == len(path)
            assert all(table[a] == b for a, b in zip(path, path[1:]))
        assert actual[0] == paths[0]


def test_snapshot_and_restore_keep_flows_attacked_q_and_version():
    router = make_router(flows=((1, 5), (7, 4)))
    router.recompute_now(T0)
    router.receive(notice(3, seq=4), GCS_ADDR, T0 + 1)
    router.recompute_now(T0 + 1)
    state = router.snapshot()
    assert state["flows"] == [[1, 5], [7, 4]] and state["swarm"]["attacked"] == [3]
    assert state["route_version"] == 2

    restored = Router(NodeTable(), RouterConfig())
    restored.restore(state)
    assert list(restored.flows) == [(1, 5), (7, 4)]
    assert restored.nodes.attacked == {3} and restored.nodes.origin == FRAME
    assert restored.route_version == 2
    np.testing.assert_array_equal(restored.q_table(5).values, router.q_table(5).values)
    # A retransmitted notice after the restart is still a duplicate.
    out = restored.receive(notice(3, seq=4), GCS_ADDR, T0 + 2)
    assert acks(out)[0].result == DUPLICATE
    feed(restored, T0 + 2)
    job = restored.start_recompute(T0 + 2)
    assert job.warm[slot(5)] is restored.q_table(5)
    restored.finish_recompute(job.run(), T0 + 2)
    assert restored.route_version == 3
    assert chain(restored, 1, 5) == router.flows[(1, 5)].path
    assert 3 not in restored.flows[(1, 5)].path


def test_an_online_router_snapshot_keeps_only_the_learned_q_entries_and_restores_them(caplog):
    router = make_router(learning="online")
    router.recompute_now(T0)
    learner = router.online
    d = slot(5)
    learner.visited[d][slot(3), slot(4)] = True   # as if a report had updated 3 -> 4
    learner.q[d][slot(3), slot(4)] = -7.5
    state = router.snapshot()
    (saved,) = state["q"].values()
    assert saved["algorithm"] == "online"
    assert np.count_nonzero(~np.isnan(saved["values"])) == 1   # unset: primed again later
    restored = Router(NodeTable(), RouterConfig(learning="online"))
    restored.restore(state)
    assert restored.q_destinations() == [5]
    assert restored.online.q[d][slot(3), slot(4)] == -7.5
    np.testing.assert_array_equal(restored.online.visited[d], ~np.isnan(saved["values"]))
    model = Router(NodeTable(), RouterConfig())
    with caplog.at_level("WARNING"):
        model.restore(state)                     # online values are no model warm start
        assert model.q_destinations() == []
        bad = {**state, "q": {5: {**saved, "values": np.full_like(saved["values"], 1.0)}}}
        online = Router(NodeTable(), RouterConfig(learning="online"))
        online.restore(bad)                      # a Q-value above 0 is not -100 x a delay
        assert online.q_destinations() == []
    assert "learned online, and this service learns from the model" in caplog.text
    assert "holds a value above 0" in caplog.text


def test_finish_recompute_refuses_a_job_it_did_not_start():
    a, b = make_router(), make_router()
    job = a.start_recompute(T0)
    with pytest.raises(ValueError, match="did not start"):
        b.finish_recompute(job.run(), T0)


def test_dijkstra_algorithm_routes_without_learning():
    router = make_router(algorithm="dijkstra")
    router.recompute_now(T0)
    assert router.flows[(1, 5)].path == optimum(1, 5)[0]
    assert not math.isinf(router.flows[(1, 5)].delay_s)


# ---------------------------------------------------------------- hostile input, loss, restarts


def test_new_updates_are_repeated_while_current_then_left_to_the_refresh():
    router = make_router(refresh_s=1.0, repeats=2, repeat_interval_s=0.1)
    first = updates(router.recompute_now(T0))
    assert router.tick(T0 + 0.05) == []
    assert sorted(updates(router.tick(T0 + 0.1)), key=lambda u: u.target_system) == \
        sorted(first, key=lambda u: u.target_system)
    assert len(updates(router.tick(T0 + 0.2))) == len(first)
    assert router.tick(T0 + 0.3) == [] and router.next_deadline_s() == T0 + 1.0
    assert router.counters["repeats"] == 2 * len(first)


def test_a_superseded_update_is_not_repeated():
    router = make_router(refresh_s=10.0, repeats=3, repeat_interval_s=0.1)
    router.recompute_now(T0)
    router.receive(notice(3), GCS_ADDR, T0 + 0.05)
    recovered = updates(router.recompute_now(T0 + 0.05))
    repeated = updates(router.tick(T0 + 0.15))
    assert repeated and all(u.route_version == router.route_version for u in repeated)
    assert {u.target_system for u in repeated} == {u.target_system for u in recovered}


def test_flow_count_is_bounded_and_a_flood_of_route_flow_is_refused():
    router = make_router(flows=(), max_flows=4)
    for k in range(1, 200):
        router.receive(FlowRequest(GCS, 190, k % 7 + 1, (k + 3) % 7 + 1, 1), GCS_ADDR, T0)
        router.receive(FlowRequest(GCS, 190, 100 + k % 50, 200 + k % 40, 1), GCS_ADDR, T0)
    assert len(router.flows) == 4
    assert router.counters["flows_refused"] >= 190


def test_notice_memory_is_bounded_per_sender_with_many_spoofed_senders():
    router = make_router()
    for sender in range(1, 256):  # a notice's sender is a sysid: at most 255 of them
        for seq in range(1500 if sender < 4 else 5):
            router.receive(notice(1 + seq % 7, seq=seq, state=seq % 2, sender=sender), ("h", sender), T0)
    assert router.notices.senders() == 255
    assert max(len(router.notices.remembered(s)) for s in range(1, 256)) == NOTICE_MEMORY
    assert router.notices.remembered(1)[0] == 1500 - NOTICE_MEMORY  # the oldest were forgotten


def test_a_replayed_signed_notice_is_duplicate_when_applied_and_unanswered_otherwise():
    router = make_router(signing_required=True)
    assert acks(router.receive(notice(3, seq=5, signed=True), GCS_ADDR, T0))[0].result == ACCEPTED
    copy = Refused(GCS, 190, MSG_ROUTE_ATTACK_NOTICE, "replayed", seq=5, attacked_system=3)
    assert acks(router.receive(copy, GCS_ADDR, T0))[0].result == DUPLICATE
    # Never applied: a replay, or reordered behind a newer packet. No ACK, so that a genuine
    # sender is not told REJECTED and retries with a fresh timestamp.
    never = Refused(GCS, 190, MSG_ROUTE_ATTACK_NOTICE, "replayed", seq=6, attacked_system=2)
    assert router.receive(never, GCS_ADDR, T0) == []
    assert router.nodes.attacked == {3} and router.counters["notices_replayed"] == 1
    retry = notice(2, seq=6, signed=True)
    assert acks(router.receive(retry, GCS_ADDR, T0))[0].result == ACCEPTED
    assert router.nodes.attacked == {2, 3}


def test_a_refused_packet_does_not_teach_its_senders_address():
    router = make_router()
    spoofed = Refused(4, 1, MSG_ROUTE_ATTACK_NOTICE, "bad_signature", seq=1, attacked_system=3)
    router.receive(spoofed, ("10.6.6.6", 666), T0)
    assert router.nodes.address(4) == addr(4)


def test_state_version_grows_on_every_change_a_restart_must_keep():
    router = make_router(flows=())
    versions = [router.state_version]

    def changed(now_version):
        versions.append(now_version)
        return versions[-1] > versions[-2]

    router.add_flow(1, 5)
    assert changed(router.state_version)
    router.recompute_now(T0)
    assert changed(router.state_version)
    router.receive(notice(3, seq=1), GCS_ADDR, T0)
    assert changed(router.state_version)
    router.receive(notice(3, seq=1), GCS_ADDR, T0)  # a duplicate changes nothing
    router.receive(notice(99, seq=2), GCS_ADDR, T0)  # nor does an unknown system
    router.receive(position(1, LAYOUT[1]), addr(1), T0)  # nor telemetry
    assert versions[-1] == router.state_version
    router.remove_flow(1, 5)
    assert changed(router.state_version)


@pytest.mark.parametrize("bad", [
    {"flows": [[1]]}, {"flows": [["a", 2]]}, {"route_version": "x"}, {"route_version": -1},
    {"notices": {"250": ["x"]}}, {"notices": {"250": [70000]}}, {"notices": [1]},
    {"notices": {"99999": [1]}},
    {"q": {"5": {"values": [[1.0]]}}}, {"swarm": {"attacked": [0]}}, {"swarm": {"origin": [99, 0, 0]}},
    {"swarm": {"seen": ["z"]}},
])
def test_a_malformed_state_raises_value_error_and_changes_nothing(bad):
    router = make_router(flows=((1, 5),))
    before = router.snapshot(q=False)
    state = {**router.snapshot(), **bad}
    with pytest.raises(ValueError):
        router.restore(state)
    assert router.snapshot(q=False) == before


def test_snapshot_keeps_only_the_newest_notices_of_each_sender():
    router = make_router()
    for seq in range(200):
        router.receive(notice(3, seq=seq), GCS_ADDR, T0)
    kept = router.snapshot(q=False)["notices"]["senders"][f"{GCS}:190"]
    assert kept == [[seq, 3, 1] for seq in range(200 - NOTICE_PERSIST, 200)]  # seq, system, state


def test_the_debounce_is_a_deadline_until_it_raises_wake_then_never_a_past_one():
    router = make_router(flows=((1, 5),), debounce_s=0.2, refresh_s=10.0, repeats=0)
    router.recompute_now(T0)
    assert not router.wake
    feed(router, T0 + 1, {**LAYOUT, 3: (300, -900, 100)})
    router.tick(T0 + 1)
    assert router.next_deadline_s() == pytest.approx(T0 + 1.2)
    router.tick(T0 + 1.2)
    assert router.wake  # a recompute is due: the caller asks for it
    assert router.next_deadline_s() > T0 + 1.2
    job = router.start_recompute(T0 + 1.2)
    assert job.full and not router.wake


def test_an_online_router_gives_no_exploring_deadline_while_no_flow_has_a_path():
    # Before: the deadline was the next re-push even with nothing pushed, which tick never
    # moves on, so a service with only an unreachable flow woke every tick_s for ever.
    router = make_router(flows=((1, 99),), learning="online", explore=0.1, repeats=0)
    router.recompute_now(T0)
    router.tick(T0 + 1)
    deadline = router.next_deadline_s()
    assert deadline is None or deadline > T0 + 1
    routed = make_router(flows=((1, 5),), learning="online", explore=0.1, repeats=0)
    routed.recompute_now(T0)
    routed.tick(T0 + 1)              # the first re-push falls due at once
    assert routed.wake
    routed.finish_recompute(routed.start_recompute(T0 + 1).run(), T0 + 1)
    assert T0 + 1 < routed.next_deadline_s() <= T0 + 1 + DEFAULT_EXPLORE_S


def test_an_attack_job_computes_new_geometry_off_the_loop_and_the_node_table_keeps_it():
    router = make_router(flows=((1, 5), (7, 4)))
    router.recompute_now(T0)
    nudged = {k: (x + 5, y, z) for k, (x, y, z) in LAYOUT.items()}  # same links
    feed(router, T0 + 1, nudged)
    router.receive(notice(3), GCS_ADDR, T0 + 1)
    job = router.start_recompute(T0 + 1)
    assert not job.full and job.inputs.geometry is None  # not computed on the loop
    router.finish_recompute(job.run(), T0 + 1)
    assert router.nodes.geometry(T0 + 1) is job.inputs.geometry
    assert chain(router, 1, 5) == optimum(1, 5, nudged, attacked=[3])[0]


def test_a_refresh_leaves_out_a_source_that_timed_out_and_withdrawals_wait_for_a_restore():
    router = make_router(flows=((1, 5), (7, 4)), refresh_s=1.0, repeats=0)
    router.recompute_now(T0)
    assert {u.target_system for u in updates(router.refresh(T0 + 0.5))} == {1, 3, 4, 2, 7}
    later = T0 + 6  # 7 fell silent: every other UAV keeps reporting
    feed(router, later, {k: v for k, v in LAYOUT.items() if k != 7})
    assert 7 not in {u.target_system for u in updates(router.refresh(later))}
    # An entry withdrawn from a destroyed UAV is sent once it is restored.
    router = make_router(flows=((1, 5),), repeats=0)
    router.recompute_now(T0)
    router.receive(notice(3), GCS_ADDR, T0 + 1)
    out = updates(router.recompute_now(T0 + 1))
    assert 3 not in {u.target_system for u in out}  # destroyed: nothing is sent to it
    assert 3 not in {u.target_system for u in updates(router.refresh(T0 + 1.5))}
    router.receive(notice(3, seq=2, state=0), GCS_ADDR, T0 + 2)
    [w] = [u for u in updates(router.refresh(T0 + 2)) if u.target_system == 3]
    assert (w.destination, w.next_hop, w.flags) == (5, 0, FLAG_UNREACHABLE)


def test_a_relay_whose_queue_grows_is_routed_around_after_a_drift_check_and_noise_is_not():
    router = make_router(flows=((1, 5),), algorithm="dijkstra", drift_check_s=1.0)
    router.recompute_now(T0)
    assert chain(router, 1, 5) == [1, 3, 4, 5]
    version = router.route_version
    router.receive(QueueReport(3, 1, 2, 512), addr(3), T0 + 0.5)  # noise: 1 -> 2 packets
    router.tick(T0 + 1.0)
    assert router.wake
    assert router.recompute_now(T0 + 1.0) == [] and router.route_version == version
    assert router.counters["drift_checks"] == 1
    router.tick(T0 + 1.5)  # nothing changed since: no check, not even after the period
    router.tick(T0 + 2.5)
    assert router.start_recompute(T0 + 2.5) is None and router.counters["drift_checks"] == 1
    router.receive(QueueReport(3, 1, 100, 512), addr(3), T0 + 2.6)  # relay 3 is congested
    assert router.next_deadline_s() <= T0 + 2.6  # a check is due: the period has passed
    router.tick(T0 + 2.6)
    out = router.recompute_now(T0 + 2.6)
    queues = {**QUEUES, 3: 100}
    assert chain(router, 1, 5) == optimum(1, 5, queues=queues)[0] == [1, 2, 4, 5]
    assert router.route_version > version and updates(out)
    assert "cost drift: 1->5" in router.reports[-1].line
    assert router.path_delay_s((1, 5), T0 + 2.6) == pytest.approx(optimum(1, 5, queues=queues)[1],
                                                                  rel=1e-3)
