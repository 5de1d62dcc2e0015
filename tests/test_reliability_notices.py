"""Notice identity and order (issue 9, items 1-3), in the router and against a real serve.

- identity: a notice is the same notice only when sender (sysid, compid), seq,
  attacked_system and state are equal; a reused seq with other content is a new notice (a
  restarted sender) and is applied;
- order: per attacked UAV the newest time_usec wins; an older notice is answered DUPLICATE
  and not applied;
- impossible notices are answered (UNKNOWN_SYSTEM or REJECTED), not dropped silently.
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess

import pytest
from fakes import GCS, LAYOUT, FakeUAV, free_udp_port, until
from fakes import SERVE_WAIT_S as WAIT_S
from handplaced import GCS_ADDR, T0, acks, make_router

from mavroute.client import RESULT_NAMES
from mavroute.demo import MAVROUTE
from mavroute.link.events import (
    ACCEPTED,
    DUPLICATE,
    MSG_ROUTE_ATTACK_NOTICE,
    REJECTED,
    UNKNOWN_SYSTEM,
    AttackNotice,
    Refused,
)

ATTACK, RESTORE = 1, 0


def notice(target, seq, state=ATTACK, time_usec=0, compid=190, sender=GCS, signed=False):
    return AttackNotice(sender, compid, time_usec, seq, target, state, signed)


def result(router, event, now=T0):
    [ack] = acks(router.receive(event, GCS_ADDR, now))
    return ack.result


# --- 1. identity ---------------------------------------------------------------------------

def test_a_restarted_sender_reusing_a_seq_with_other_content_is_applied():
    router = make_router()
    assert result(router, notice(3, seq=0, time_usec=1_000)) == ACCEPTED
    assert result(router, notice(3, seq=0, time_usec=1_000)) == DUPLICATE  # a copy
    # The sender restarts and counts from 0 again, about another UAV.
    assert result(router, notice(6, seq=0, time_usec=2_000)) == ACCEPTED
    assert router.nodes.attacked == {3, 6}
    # ... or about the same UAV with the other state.
    assert result(router, notice(3, seq=0, state=RESTORE, time_usec=3_000)) == ACCEPTED
    assert router.nodes.attacked == {6}
    assert router.counters["notices_accepted"] == 3 and router.counters["notices_duplicate"] == 1


def test_two_components_of_one_system_do_not_collide():
    router = make_router()
    assert result(router, notice(3, seq=5, compid=190)) == ACCEPTED
    assert result(router, notice(6, seq=5, compid=191)) == ACCEPTED
    assert router.nodes.attacked == {3, 6}
    assert result(router, notice(3, seq=5, compid=191)) == ACCEPTED  # not 190's notice
    assert router.notices.remembered(GCS, 190) == [5] and router.notices.remembered(GCS, 191) == [5]


def test_a_replayed_copy_matches_only_the_notice_it_copies():
    router = make_router(signing_required=True)
    assert result(router, notice(3, seq=5, signed=True)) == ACCEPTED
    copy = Refused(GCS, 190, MSG_ROUTE_ATTACK_NOTICE, "replayed", seq=5, attacked_system=3, state=1)
    assert result(router, copy) == DUPLICATE
    other_state = Refused(GCS, 190, MSG_ROUTE_ATTACK_NOTICE, "replayed", seq=5, attacked_system=3,
                          state=0)
    other_component = Refused(GCS, 191, MSG_ROUTE_ATTACK_NOTICE, "replayed", seq=5,
                              attacked_system=3, state=1)
    assert router.receive(other_state, GCS_ADDR, T0) == []
    assert router.receive(other_component, GCS_ADDR, T0) == []
    assert router.counters["notices_replayed"] == 2 and router.nodes.attacked == {3}


def test_the_saved_memory_carries_the_identity_and_an_old_format_state_still_loads():
    router = make_router()
    router.receive(notice(3, seq=7, time_usec=5_000), GCS_ADDR, T0)
    restored = make_router()
    restored.restore(router.snapshot(q=False))
    assert result(restored, notice(3, seq=7, time_usec=5_000)) == DUPLICATE
    assert result(restored, notice(6, seq=7, time_usec=6_000)) == ACCEPTED  # a restarted sender
    assert result(restored, notice(3, seq=8, state=RESTORE, time_usec=4_000)) == DUPLICATE  # older
    assert restored.nodes.attacked == {3, 6}
    # A state saved before notices had an identity: {"SYSID": [seq, ...]}. Its seqs prove
    # only a signed replayed copy to be a copy; a fresh notice under such a seq is applied.
    old = make_router(signing_required=True)
    old.restore({"notices": {str(GCS): [1, 2]}, "swarm": {"attacked": [3], "seen": [3, 6]}})
    copy = Refused(GCS, 190, MSG_ROUTE_ATTACK_NOTICE, "replayed", seq=2, attacked_system=3, state=1)
    assert result(old, copy) == DUPLICATE
    assert result(old, notice(6, seq=2, signed=True)) == ACCEPTED
    assert old.nodes.attacked == {3, 6}
    assert old.snapshot(q=False)["notices"][str(GCS)] == [1, 2]  # kept for the next restart


# --- 2. order ------------------------------------------------------------------------------

def test_an_older_notice_is_answered_duplicate_and_does_not_override_a_newer_one():
    router = make_router()
    assert result(router, notice(3, seq=1, time_usec=1_000)) == ACCEPTED
    assert result(router, notice(3, seq=2, state=RESTORE, time_usec=2_000)) == ACCEPTED
    assert result(router, notice(3, seq=1, time_usec=1_000)) == DUPLICATE  # a late retry: a copy
    assert result(router, notice(3, seq=3, time_usec=1_500)) == DUPLICATE  # a new, older notice
    assert router.nodes.attacked == set()
    assert router.counters["notices_superseded"] == 1
    assert router.notices.newest_usec(3) == 2_000
    assert result(router, notice(3, seq=4, time_usec=2_000)) == ACCEPTED  # equal: arrival order
    assert router.nodes.attacked == {3}
    restored = make_router()
    restored.restore(router.snapshot(q=False))
    assert restored.notices.newest_usec(3) == 2_000
    assert result(restored, notice(3, seq=9, state=RESTORE, time_usec=1_999)) == DUPLICATE


# --- 3. impossible notices -----------------------------------------------------------------

@pytest.mark.parametrize("target, state, expected", [
    (0, ATTACK, UNKNOWN_SYSTEM), (255, ATTACK, UNKNOWN_SYSTEM), (3, 2, REJECTED)])
def test_an_impossible_notice_is_answered_and_counted(target, state, expected):
    router = make_router()
    refused = Refused(GCS, 190, MSG_ROUTE_ATTACK_NOTICE, "impossible", seq=4,
                      attacked_system=target, state=state)
    [ack] = acks(router.receive(refused, GCS_ADDR, T0))
    assert (ack.seq, ack.attacked_system, ack.result) == (4, target, expected)
    assert router.counters["notices_impossible"] == 1 and router.nodes.attacked == set()


# --- over loopback, against a real serve ---------------------------------------------------

def test_serve_applies_the_newest_notice_and_answers_older_and_impossible_ones(start_serve):
    port = free_udp_port()

    async def body():
        uavs = {s: await FakeUAV(s).connect(("127.0.0.1", port)) for s in LAYOUT}
        gcs = await FakeUAV(GCS, compid=190).connect(("127.0.0.1", port))
        other = await FakeUAV(GCS, compid=191).connect(("127.0.0.1", port))
        serve = start_serve("--listen", f"udpin:127.0.0.1:{port}", "--origin", "47,8,100",
                      "--flow", "1:5")
        try:
            await until(lambda: serve.find("listening on"), WAIT_S, "the service")
            for uav in uavs.values():
                uav.report()
            await until(lambda: uavs[1].routes.get(5) is not None, WAIT_S, "a route")
            sent = [(gcs, notice(3, seq=2, state=RESTORE, time_usec=2_000_000)),  # newer
                    (gcs, notice(3, seq=1, state=ATTACK, time_usec=1_000_000)),   # a late retry
                    (gcs, notice(0, seq=3)), (gcs, notice(255, seq=4)),
                    (gcs, notice(3, seq=5, state=2)),
                    (other, notice(3, seq=2, time_usec=3_000_000, compid=191))]   # another component
            results = []
            for sender, n in sent:
                count = len(sender.acks())
                sender.send(n)
                await until(lambda: len(sender.acks()) == count + 1, WAIT_S, f"ACK of {n}")
                results.append(sender.acks()[-1].result)
            assert results == [ACCEPTED, DUPLICATE, UNKNOWN_SYSTEM, UNKNOWN_SYSTEM, REJECTED,
                               ACCEPTED]
            await until(lambda: serve.find("uav 3 destroyed .*compid 191"), WAIT_S, "the attack")
        finally:
            code = serve.stop(signal.SIGTERM)
            for u in [*uavs.values(), gcs, other]:
                u.close()
        assert code == 0, serve.text()
        assert not serve.find("uav 3 destroyed .*compid 190"), serve.text()
        assert serve.find(r"impossible notice|impossible value"), serve.text()

    asyncio.run(asyncio.wait_for(body(), 6 * WAIT_S))


def test_a_second_sim_run_against_one_serve_has_its_notices_applied(start_serve):
    port = free_udp_port()
    serve = start_serve("--listen", f"udpin:127.0.0.1:{port}", "--origin", "47.397742,8.545594,488.0",
                  "--algorithm", "dijkstra")
    runs = []
    try:
        for seed in ("1", "3"):
            out = subprocess.run([*MAVROUTE, "sim", "--service", f"udpout:127.0.0.1:{port}",
                                  "--seed", seed, "--attack-after", "0.5", "--measure-after",
                                  "0.5", "--json", "-q"], capture_output=True, text=True,
                                 timeout=120)
            assert out.returncode == 0, out.stderr + serve.text()
            runs.append(json.loads(out.stdout)["attack"])
    finally:
        assert serve.stop(signal.SIGTERM) == 0, serve.text()
    first, second = runs
    assert set(second["ack_results"].values()) == {RESULT_NAMES[ACCEPTED]}, second
    for target in set(second["targets"]) - set(first["targets"]):
        assert serve.find(rf"uav {target} destroyed"), serve.text()
