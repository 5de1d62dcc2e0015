"""The attacker's notices (sim/attacker.py): each a client.NoticeExchange, so it follows the
rules of `mavroute notice`; its targets are importance.attack_targets (tests/test_importance.py)."""

import numpy as np
import pytest

from mavroute.client import RESULT_NAMES, retry_delay_s
from mavroute.link.codec import Codec
from mavroute.link.events import ACCEPTED, DUPLICATE, STATE_ATTACKED, AttackAck
from sim.attacker import Attacker

SERVICE = Codec(245, 191)


def heard(packets):
    """The notices in ``packets`` as the service decodes them."""
    return [e for p in packets for e in SERVICE.receive(p, "attacker")]


def ack(notice, result=ACCEPTED):
    return SERVICE.encode(AttackAck(notice.sysid, notice.seq, notice.attacked_system, result))


def test_every_retry_is_the_same_notice_with_the_time_it_was_made():
    a = Attacker(Codec(250, 1))
    a.notify([7, 9], now_s=0.0, time_usec=1_234_000)
    first = heard(a.due(0.0))
    assert [(n.sysid, n.attacked_system, n.state, n.time_usec) for n in first] == \
        [(250, 7, STATE_ATTACKED, 1_234_000), (250, 9, STATE_ATTACKED, 1_234_000)]
    assert first[0].seq != first[1].seq
    again = heard(a.due(retry_delay_s(1)))
    assert again == first                                     # same seq, time_usec, content


def test_notice_is_retried_on_the_clients_schedule_until_acked():
    a = Attacker(Codec(250, 1))
    a.notify([7, 9], now_s=0.0, time_usec=0)
    first = heard(a.due(0.0))
    assert a.due(retry_delay_s(1) - 0.01) == []               # not yet due
    assert len(a.due(retry_delay_s(1))) == 2                  # both retried
    assert [e.seq for e in a.receive(ack(first[0]), "service", 0.25)] == [first[0].seq]
    t = retry_delay_s(1) + retry_delay_s(2)
    assert [n.attacked_system for n in heard(a.due(t))] == [9]  # only the unacked one
    a.receive(ack(first[1], DUPLICATE), "service", t + 0.05)
    assert a.due(4.0) == [] and a.settled(4.0) and sorted(a.acked) == [7, 9]
    assert [n.sends for n in a.notices] == [2, 3]
    assert [n.result for n in a.notices] == [RESULT_NAMES[ACCEPTED], RESULT_NAMES[DUPLICATE]]
    assert a.notices[0].acked_s == 0.25 and a.notices[0].first_sent_s == 0.0


def test_an_unanswered_notice_times_out_and_is_given_up():
    a = Attacker(Codec(250, 1), timeout_s=1.0)
    a.notify([5], now_s=0.0, time_usec=0)
    sends = sum(len(a.due(t)) for t in np.arange(0.0, 10.0, 0.05))
    assert sends == 4                                         # at 0, 0.2, 0.5 and 0.9 s
    assert a.given_up(10.0) == [5] and a.settled(10.0) and a.acked == []


def test_an_ack_for_another_notice_settles_nothing():
    a = Attacker(Codec(250, 1))
    a.notify([5], now_s=0.0, time_usec=0)
    [n] = heard(a.due(0.0))
    other_uav = AttackAck(250, n.seq, 6, ACCEPTED)
    other_seq = AttackAck(250, (n.seq + 1) % 65536, 5, ACCEPTED)
    for wrong in (other_uav, other_seq):
        assert a.receive(SERVICE.encode(wrong), "service", 0.1) == []
    assert not a.settled(0.1) and a.acked == []


def test_a_duplicate_to_a_first_send_renews_the_seq_as_the_client_does():
    a = Attacker(Codec(250, 1))
    a.notify([5], now_s=0.0, time_usec=0)
    [n] = heard(a.due(0.0))
    assert a.receive(ack(n, DUPLICATE), "service", 0.01) == []   # a collision, not an answer
    [renewed] = heard(a.due(0.01))                                # the new notice, at once
    assert renewed.seq != n.seq and renewed.attacked_system == 5
    assert a.notices[0].renewed == [n.seq]


def test_a_bad_timeout_is_refused():
    with pytest.raises(ValueError, match="timeout_s"):
        Attacker(Codec(250, 1), timeout_s=0)
