"""The attacker's notice retries and ACKs (sim/attacker.py); its targets are
importance.attack_targets (tests/test_importance.py)."""

import numpy as np

from mavroute.link.events import ACCEPTED, DUPLICATE, AttackAck
from sim.attacker import Attacker


def test_notice_is_retried_until_acked():
    a = Attacker(sysid=250, retry_interval_s=0.2, max_retries=5)
    a.notify([7, 9], now_s=0.0)
    first = a.due(0.0)
    assert [(n.sysid, n.attacked_system, n.state) for n in first] == [(250, 7, 1), (250, 9, 1)]
    assert first[0].seq != first[1].seq
    assert a.due(0.1) == []                                   # interval not yet passed
    assert len(a.due(0.2)) == 2                               # both retried
    assert a.on_ack(AttackAck(0, first[0].seq, 7, ACCEPTED, sysid=245), 0.25)
    assert [n.attacked_system for n in a.due(0.4)] == [9]    # only the unacked one
    assert a.on_ack(AttackAck(0, first[1].seq, 9, DUPLICATE, sysid=245), 0.45)
    assert a.due(5.0) == [] and a.settled(5.0)
    assert a.notices[first[0].seq].retries == 1 and a.notices[first[1].seq].retries == 2


def test_retries_are_bounded_and_then_given_up():
    a = Attacker(retry_interval_s=0.1, max_retries=3)
    a.notify([5], now_s=0.0)
    sends = sum(len(a.due(t)) for t in np.arange(0.0, 10.0, 0.05))
    assert sends == 4                                         # first send + 3 retries
    assert a.given_up(10.0) == [5] and a.settled(10.0) and a.acked == []


def test_an_ack_for_another_notice_settles_nothing():
    a = Attacker()
    a.notify([5], now_s=0.0)
    [n] = a.due(0.0)
    assert not a.on_ack(AttackAck(0, n.seq, 6, ACCEPTED), 0.1)       # wrong system
    assert not a.on_ack(AttackAck(0, n.seq + 1, 5, ACCEPTED), 0.1)   # wrong seq
    assert not a.settled(0.1) and a.acked == []
