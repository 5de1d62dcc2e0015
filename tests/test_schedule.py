"""The router's Schedule through its verbs: requests, the job in flight, repeats, deadlines."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from mavroute.control.schedule import ATTACK, DRIFT, REQUESTS, Schedule


def _schedule(**kw) -> Schedule:
    return Schedule(debounce_s=0.2, refresh_s=1.0, repeat_interval_s=0.15, link_check_s=0.1,
                    **kw)


def test_a_request_wakes_and_an_unknown_one_is_refused():
    s = _schedule()
    assert not s.wake
    s.request(ATTACK)
    assert s.wake and not s.drift_requested
    s.request(DRIFT)
    assert s.drift_requested
    with pytest.raises(ValueError, match="unknown request 'bogus'"):
        s.request("bogus")
    assert set(REQUESTS) == {"attack", "flow", "drift", "learned", "retry"}


def test_one_job_in_flight_and_poll_waits_for_it():
    s = _schedule()
    job = SimpleNamespace(full=False)
    s.request(ATTACK)
    assert s.poll() and not s.wake  # asked for: the wake is taken
    s.job_started(job)
    assert s.busy
    with pytest.raises(ValueError, match="in flight already"):
        s.job_started(SimpleNamespace(full=False))
    s.request(ATTACK)
    assert not s.poll() and s.wake  # the wake waits until the job is finished
    with pytest.raises(ValueError, match="did not start"):
        s.job_finished(SimpleNamespace(full=False))
    s.job_finished(job)
    assert not s.busy and s.poll()


def test_an_abandoned_full_job_leaves_its_link_change_due():
    s = _schedule()
    job = SimpleNamespace(full=True)
    assert not s.job_abandoned(job)  # not in flight: nothing changes
    assert s.links_due_s is None and not s.wake
    s.job_started(job)
    assert s.job_abandoned(job)
    assert not s.busy and s.wake and s.debounce_passed(0.0)
    assert s.links_due_s == -math.inf


def test_install_starts_refresh_and_repeats_and_the_deadline_follows():
    s = _schedule()
    assert s.link_check_due(0.0, 7)  # the link set was compared on node-table version 7
    assert not s.link_check_due(5.0, 7)  # the same version: nothing to compare
    assert s.next_deadline_s(7, math.inf) is None
    s.installed(10.0, repeats=True)
    assert s.next_deadline_s(7, math.inf) == pytest.approx(10.15)
    assert not s.repeat_due(10.1) and s.repeat_due(10.15)
    s.repeated(10.15, more=True)
    assert s.next_deadline_s(7, math.inf) == pytest.approx(10.30)
    s.repeated(10.30, more=False)
    assert s.next_deadline_s(7, math.inf) == pytest.approx(11.0)  # the refresh
    assert s.next_deadline_s(7, 10.5) == 10.5  # a UAV's timeout comes first
    assert s.refresh_due(11.0) and s.next_refresh_s == pytest.approx(12.0)
