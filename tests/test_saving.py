"""When the state and the Q-tables are written (serve --state-dir), without a disk or a loop."""

import math

import pytest

from mavroute.control.saving import Q_SAVE_BYTES_PER_S, SavePolicy


def test_a_state_change_is_due_at_once_and_q_tables_only_after_their_interval():
    policy = SavePolicy(q_save_interval_s=1.0)
    assert policy.state_due(3, 2, (0, 0), 0, now=0.0)  # state version 3 is not on disk
    assert not policy.state_due(3, 3, (-1, -1), 0, now=0.0)  # nothing changed anywhere
    assert policy.q_save_now((1, 0), 0, now=0.0)  # the first Q save: no interval yet
    policy.q_started(10.0)
    policy.q_saved((1, 0), written=1000, now=10.0)
    assert not policy.q_due((1, 0), 0)
    assert policy.q_due((2, 0), 0)  # a recompute changed them
    assert not policy.q_save_now((2, 0), 0, now=10.5)  # within the interval
    assert not policy.state_due(3, 3, (2, 0), 0, now=10.5)
    assert policy.next_deadline_s((2, 0), 0) == pytest.approx(11.0)
    assert policy.q_save_now((2, 0), 0, now=11.0) and policy.state_due(3, 3, (2, 0), 0, 11.0)


def test_online_updates_alone_wait_for_the_final_save():
    policy = SavePolicy(q_save_interval_s=1.0)
    policy.q_saved((4, 10), written=0, now=0.0)
    assert not policy.q_due((4, 11), 0)  # a learned report: not worth the disk every second
    assert policy.next_deadline_s((4, 11), 0) is None
    assert policy.q_due((4, 11), 0, final=True)
    assert policy.q_save_now((4, 11), 0, now=0.0, final=True)  # final: no interval either


def test_pending_tables_are_due_and_the_budget_is_the_rate_times_the_interval():
    policy = SavePolicy(q_save_interval_s=0.5)
    policy.q_saved((1, 0), written=0, now=0.0)
    assert policy.q_due((1, 0), pending=2)  # the last save's budget ran out
    assert policy.q_budget() == int(Q_SAVE_BYTES_PER_S * 0.5)
    assert policy.q_budget(final=True) is None


def test_a_save_larger_than_the_budget_waits_until_the_rate_allows_it():
    policy = SavePolicy(q_save_interval_s=1.0, bytes_per_s=1000)
    policy.q_started(5.0)
    policy.q_saved((1, 0), written=4000, now=5.0)  # one table of 4 kB, over the 1 kB budget
    assert policy.next_q_save_s == pytest.approx(9.0)
    policy.q_started(9.0)  # a save that fails: the next still waits one interval
    assert policy.next_q_save_s == pytest.approx(10.0)
    assert policy.q_saved_version == (1, 0)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="q_save_interval_s must be >= 0"):
        SavePolicy(q_save_interval_s=-1.0)
    with pytest.raises(ValueError, match="bytes_per_s"):
        SavePolicy(q_save_interval_s=1.0, bytes_per_s=0)
    assert SavePolicy(0.0).next_q_save_s == -math.inf
