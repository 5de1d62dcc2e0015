"""The sans-IO engine that serve and replay drive: datagrams and time in, an outbox out."""

from collections import Counter

import pytest
from handplaced import FRAME, GCS, GCS_ADDR, LAYOUT, QUEUES, T0, addr

from mavroute.control.engine import MAX_DATAGRAM_BYTES, Engine, ServiceConfig
from mavroute.control.outgoing import Outgoing
from mavroute.link.codec import Codec
from mavroute.link.events import (
    ACCEPTED,
    AttackAck,
    AttackNotice,
    HopReport,
    PositionReport,
    QueueReport,
    RouteUpdate,
)

def telemetry(sysid):
    """One datagram with the UAV's fix and queue, as a UAV's own codec sends them."""
    codec = Codec(sysid, 1)
    lat, lon, alt = FRAME.to_geodetic(*LAYOUT[sysid])
    return (codec.encode(PositionReport(sysid, 1, 0, lat, lon, alt))
            + codec.encode(QueueReport(sysid, 1, QUEUES[sysid], 512)))


def flown(hold_acks=False, **config):
    config.setdefault("origin", FRAME)
    config.setdefault("flows", ((1, 5),))
    config.setdefault("debounce_s", 0.2)
    engine = Engine(ServiceConfig(**config), clock=lambda: T0, hold_acks=hold_acks)
    outs = [engine.receive(telemetry(s), addr(s), T0) for s in LAYOUT]
    return engine, outs


def test_telemetry_wakes_nothing_but_sets_a_link_check_deadline():
    engine, outs = flown(flows=())
    assert all(o.messages == [] and not o.recompute_due and not o.state_changed for o in outs)
    assert all(o.events == 2 for o in outs)
    deadline = outs[-1].next_deadline_s
    assert deadline is not None and deadline <= T0
    out = engine.tick(T0)
    # no flow needs the links that came: they are taken in without a debounce or a recompute,
    # and the next deadline is the HEARTBEAT's
    assert not out.recompute_due and out.next_deadline_s == pytest.approx(T0 + 1.0)


def test_a_new_flow_wakes_the_recompute_and_its_updates_leave_as_one_datagram_per_uav():
    engine, outs = flown()
    job = engine.start_recompute(T0)
    assert job is not None and job.flows == ((1, 5),)
    out = engine.finish_recompute(job.run(), T0)
    assert out.state_changed
    updates = [m.event for m in out.messages]
    assert all(isinstance(u, RouteUpdate) for u in updates)
    assert {u.target_system for u in updates} == {1, 3, 4}
    datagrams = engine.datagrams(out.messages)
    assert sorted(d.address for d in datagrams) == [addr(1), addr(3), addr(4)]
    assert engine.start_recompute(T0) is None  # nothing due any more


def test_an_attack_notice_is_acked_in_the_outbox_and_makes_a_recompute_due():
    engine, _ = flown()
    engine.recompute_now(T0)
    gcs = Codec(GCS, 190)
    out = engine.receive(gcs.encode(AttackNotice(GCS, 190, 0, 7, 3, 1)), GCS_ADDR, T0 + 1)
    assert [m.event for m in out.messages] == [AttackAck(GCS, 7, 3, ACCEPTED)]
    assert out.messages[0].address == GCS_ADDR
    assert out.recompute_due and out.state_changed
    job = engine.start_recompute(T0 + 1)
    assert job.flows == ((1, 5),) and "attack on 3" in job.reason
    result = job.run()
    engine.finish_recompute(result, T0 + 1)
    report = engine.router.reports[-1]
    assert "opt not measured" in report.line  # the gap waits until the updates are out
    result.measure_optimum()
    assert "gap 0.00%" in engine.complete_report(result).line
    assert engine.router.reports[-1].line.count("gap 0.00%") == 1


def test_drops_merge_the_codec_and_the_node_table():
    engine, _ = flown(max_speed_mps=10.0)
    codec = Codec(1, 1)
    lat, lon, alt = FRAME.to_geodetic(5000, 0, 100)  # 5 km away at once: too fast
    engine.receive(codec.encode(PositionReport(1, 1, 0, lat, lon, alt)), addr(1), T0 + 0.1)
    engine.receive(b"\xfd\x00garbage", addr(1), T0 + 0.1)
    drops = engine.drops()
    assert drops["too_fast"] == 1 and sum(drops.values()) >= 2


def test_datagrams_split_a_burst_at_the_mtu():
    engine, _ = flown()
    engine.recompute_now(T0)
    entry = engine.router.table(5)[1]
    size = len(engine.codec.encode(entry))
    datagrams = engine.datagrams([Outgoing(entry, addr(1))] * 40)
    assert len(datagrams) == -(-40 // (MAX_DATAGRAM_BYTES // size))
    assert all(sum(map(len, d.packets)) <= MAX_DATAGRAM_BYTES for d in datagrams)


def test_receive_many_equals_receive_one_by_one():
    """A batch is the same datagrams applied in order: the same ACKs, state, drops and
    deadline; one outbox with every message and the total of events."""
    gcs = Codec(GCS, 190)
    notice = gcs.encode(AttackNotice(GCS, 190, 0, 7, 3, 1))
    items = [(telemetry(s), addr(s)) for s in LAYOUT] + [(b"\xfd\x00garbage", addr(2)),
                                                          (notice, GCS_ADDR), (notice, GCS_ADDR)]
    one = Engine(ServiceConfig(origin=FRAME, flows=((1, 5),)), clock=lambda: T0)
    outs = [one.receive(data, where, T0) for data, where in items]
    many = Engine(ServiceConfig(origin=FRAME, flows=((1, 5),)), clock=lambda: T0)
    out = many.receive_many(items, T0)
    assert [m.event for m in out.messages] == [m.event for o in outs for m in o.messages]
    assert [m.event.result for m in out.messages] == [ACCEPTED, 1]  # the copy: DUPLICATE
    assert out.events == sum(o.events for o in outs) == 2 * len(LAYOUT) + 2
    assert out.recompute_due == outs[-1].recompute_due and out.state_changed
    assert out.next_deadline_s == outs[-1].next_deadline_s
    assert many.drops() == one.drops() and many.counters == one.counters
    assert many.nodes.version == one.nodes.version and many.router.state_version == one.router.state_version


def test_receive_many_of_nothing_changes_nothing():
    engine, _ = flown()
    version = engine.state_version
    out = engine.receive_many([], T0)
    assert out.messages == [] and out.events == 0 and not out.state_changed
    assert engine.state_version == version


# A diamond: 1 and 4 are 800 m apart (no link); relays 2 and 3 link them. 2 is nearer the
# line, so on equal queues the model routes 1 -> 4 through 2.
DIAMOND = {1: (0, 0, 100), 2: (350, 40, 100), 3: (400, -90, 100), 4: (800, 0, 100)}


def test_online_a_learned_reroute_is_pushed_within_the_debounce_not_the_refresh():
    """With --learning online, hop reports that make 3 the better relay make a recompute
    due after the debounce (0.2 s); a driver that sleeps until the outbox's deadline, as
    serve does, pushes it within the debounce plus one tick, not at the next refresh (1 s)."""
    tick_s = 0.02
    engine = Engine(ServiceConfig(origin=FRAME, flows=((1, 4),), heartbeat_s=0,
                                  learning="online", debounce_s=0.2, refresh_s=1.0),
                    clock=lambda: T0)
    codecs = {s: Codec(s, 1) for s in DIAMOND}
    deadline = [None]
    pushed: list[tuple[float, RouteUpdate]] = []

    def follow(out, now):
        if out.recompute_due:
            out = engine.recompute_now(now)
            pushed.extend((now, m.event) for m in out.messages
                          if isinstance(m.event, RouteUpdate))
        deadline[0] = out.next_deadline_s

    def send(sysid, event, now):
        follow(engine.receive(codecs[sysid].encode(event), ("uav", sysid), now), now)

    def run_timers(until):
        """Tick at the outbox's deadline (at most once per tick_s) up to ``until``."""
        now = run_timers.now
        while True:
            due = deadline[0]
            if due is None:
                break
            now = max(due, now + tick_s)
            if now > until:
                break
            follow(engine.tick(now), now)
        run_timers.now = max(now if now <= until else run_timers.now, until)

    run_timers.now = T0
    for sysid, xyz in DIAMOND.items():
        send(sysid, PositionReport(sysid, 1, 0, *FRAME.to_geodetic(*xyz)), T0)
        send(sysid, QueueReport(sysid, 1, 0, 512), T0)
    run_timers(T0 + 1.5)
    assert engine.router.flows[(1, 4)].path == [1, 2, 4]
    # 2 says its hop to 4 takes 20 ms, well past the 3 route; 1.5 s after the last full
    # recompute, so only the debounce holds the learned change back
    reported_s = T0 + 1.5
    pushed.clear()
    for k in range(20):
        send(2, HopReport(2, 1, 0, 20_000, 4, 4, 0), reported_s)
    assert engine.router.online.counters["online_updates"] > 0
    run_timers(reported_s + 2.0)
    moved = [t for t, u in pushed if u.target_system == 1 and u.next_hop == 3]
    assert moved, "the learned re-route was never pushed"
    assert moved[0] <= reported_s + 0.2 + tick_s + 1e-9, moved[0] - reported_s
    assert engine.router.flows[(1, 4)].path == [1, 3, 4]


def test_the_prepare_round_is_a_deadline_of_the_engine_not_a_timer_of_the_driver():
    """A driver that asked for a preparation is told, by the deadline and then a tick's
    outbox, to ask again half a round later (drift_check_s / 4): it never polls."""
    engine, _ = flown(heartbeat_s=0, drift_check_s=1.0, prepare=4)
    engine.recompute_now(T0)
    assert not engine.tick(T0).prepare_due  # nobody asked yet: no round to repeat
    prepared = 0
    while (job := engine.next_preparation(T0)) is not None:
        assert engine.keep_prepared(job, job.run(), T0)
        prepared += 1
    assert prepared > 0
    again_s = T0 + 1.0 / 4
    while (due := engine.next_deadline_s()) < again_s - 1e-9:  # the repeats, a link check
        assert not engine.tick(due).prepare_due
    assert due == pytest.approx(again_s)  # else the next would be a repeat, at T0 + 0.30
    out = engine.tick(again_s)
    assert out.prepare_due and out.next_deadline_s > again_s  # the round's deadline is taken
    assert not engine.tick(again_s + 0.01).prepare_due  # once: the driver asks again now
    engine.next_preparation(again_s + 0.01)
    assert engine.tick(again_s + 0.01 + 0.25).prepare_due


def _notice(seq, target):
    return Codec(GCS, 190).encode(AttackNotice(GCS, 190, 0, seq, target, 1))


def test_held_acks_wait_for_the_durable_state_that_holds_their_notice():
    """With hold_acks (serve --state-dir), an ACCEPTED ACK leaves only once the state
    version that holds its notice is on disk; a REJECTED one (nothing to keep) at once."""
    engine, _ = flown(hold_acks=True)
    out = engine.receive(_notice(0, 3), GCS_ADDR, T0)
    assert out.messages == [] and out.state_changed and engine.held_acks == 1
    first = engine.state_version
    out = engine.receive(_notice(1, 2), GCS_ADDR, T0)
    assert out.messages == [] and engine.held_acks == 2
    assert engine.mark_durable(first - 1) == []  # an older state: nothing it makes true
    released = engine.mark_durable(first)
    assert [(m.event.attacked_system, m.event.result) for m in released] == [(3, ACCEPTED)]
    assert released[0].address == GCS_ADDR and engine.held_acks == 1
    assert engine.durable_version == first
    rejected = engine.receive(_notice(2, 254), GCS_ADDR, T0)  # sysid 254 never heard of
    assert [m.event.result for m in rejected.messages] != [ACCEPTED] and rejected.messages
    assert engine.drop_held_acks() == 1 and engine.count("acks_dropped") == 1
    assert engine.mark_durable(engine.state_version) == []


def test_without_hold_acks_every_ack_goes_at_once():
    engine, _ = flown()
    out = engine.receive(_notice(0, 3), GCS_ADDR, T0)
    assert [m.event.result for m in out.messages] == [ACCEPTED]
    assert engine.held_acks == 0 and engine.mark_durable(engine.state_version) == []


def test_the_held_acks_are_bounded_and_the_oldest_dropped_is_counted():
    from mavroute.control.durable import DurableAcks

    counters = Counter()
    acks = DurableAcks(counters, limit=2)
    items = [Outgoing(AttackAck(GCS, seq, 3, ACCEPTED), GCS_ADDR) for seq in range(3)]
    assert acks.hold(items, version=1) == []
    assert len(acks) == 2 and counters["acks_dropped"] == 1
    assert [m.event.seq for m in acks.mark_durable(1)] == [1, 2]


def test_the_status_line_is_a_view_of_the_engine():
    """The status line is sans-IO (control/view.py): every notice result, as /metrics has."""
    from mavroute.control.view import status_line
    from mavroute.link.events import NOTICE_RESULTS

    engine, _ = flown()
    engine.recompute_now(T0)
    engine.receive(_notice(0, 3), GCS_ADDR, T0)
    engine.receive(_notice(0, 3), GCS_ADDR, T0)  # the same notice again: a duplicate
    line = status_line(engine, T0, {"bad_crc": 2, "too_fast": 0})
    assert line.startswith("status: 7 uavs live, 1 attacked, 1 flow, route v1, 1 recompute | ")
    assert "| notices " + " ".join(f"{r} {int(r in ('accepted', 'duplicate'))}"
                                   for r in NOTICE_RESULTS) + " |" in line
    assert "| drops: bad_crc 2 |" in line and line.endswith("| errors 0")
    assert "| drops: none |" in status_line(engine, T0, {})


def test_abandon_forgets_only_the_job_in_flight_and_its_flows_stay_due():
    engine, _ = flown()
    assert engine.abandon() is False  # nothing in flight: nothing to forget, no error
    job = engine.start_recompute(T0)
    assert engine.busy and engine.abandon() is True and not engine.busy
    assert engine.abandon(job) is False  # forgotten already
    again = engine.start_recompute(T0)
    assert again is not None and again.flows == job.flows  # its flow is still due


def test_a_drift_check_that_installs_nothing_is_not_a_recompute_in_the_log():
    """The recompute log (the histogram on /metrics, the times on /api/state) counts the jobs
    that installed a route_version, as ``recomputes`` does; a version's time is its install."""
    engine, _ = flown(heartbeat_s=0, algorithm="dijkstra", drift_check_s=1.0)
    engine.finish_recompute(engine.start_recompute(T0).run(), T0)
    version = engine.router.route_version
    noise = Codec(3, 1).encode(QueueReport(3, 1, 2, 512))  # 1 -> 2 packets: no drift
    engine.receive(noise, addr(3), T0 + 0.5)
    engine.tick(T0 + 1.0)
    job = engine.start_recompute(T0 + 1.0)
    assert job is not None
    engine.finish_recompute(job.run(), T0 + 1.0)
    assert engine.router.route_version == version and engine.router.counters["drift_checks"] == 1
    log = engine.recomputes
    assert log.count == engine.router.counters["recomputes"] == 1
    assert log.cumulative()[-1][1] == 1
    assert log.time_of(version) == T0
