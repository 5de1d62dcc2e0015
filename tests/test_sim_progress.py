"""``run_scripted`` says which phase it is in and, while it waits, how far it got
(sim/scenario_run.py; ``mavroute sim`` and ``mavroute demo`` print it on stderr)."""

from __future__ import annotations

import asyncio
from types import SimpleNamespace

import pytest

import sim.scenario_run as scenario_run
from sim.scenario_run import Timeline, run_scripted

FLOWS = [(1, 5), (2, 6)]


class FakeSwarm:
    """Just what run_scripted drives: routes arrive once a progress tick was reported."""

    def __init__(self, lines):
        self.lines = lines
        self.flows = list(FLOWS)
        self.route_messages = 0
        self.phase = None
        self.attacks = []
        self.attacker = SimpleNamespace(acked=[])
        self.measured = []

    def routed(self, flow):
        return self.route_messages >= 3

    async def _until_a_tick_was_reported(self):
        seen = len([line for line in self.lines if "..." in line])
        while len([line for line in self.lines if "..." in line]) == seen:
            await asyncio.sleep(0.001)

    async def wait_routes(self, timeout_s, settle_s=None):
        if self.route_messages >= 3:
            return
        await self._until_a_tick_was_reported()
        self.route_messages = 3

    async def run_for(self, duration_s):
        self.measured.append((self.phase, duration_s))

    def attack(self, k):
        clock = SimpleNamespace(hit_flows=[FLOWS[0]], latencies_s=lambda: {FLOWS[0]: None})
        record = SimpleNamespace(targets=[7, 8, 9][:k], clock=clock)
        self.attacks.append(record)
        self.phase = "after"
        return record

    async def wait_recovered(self, timeout_s):
        await self._until_a_tick_was_reported()
        self.attacks[-1].clock.latencies_s = lambda: {FLOWS[0]: 0.02}
        self.route_messages += 2

    async def wait_acked(self, timeout_s):
        self.attacker.acked = [7, 8, 9]


@pytest.fixture
def no_summary(monkeypatch):
    monkeypatch.setattr(scenario_run, "summarize", lambda swarm: {"summary": True})


def run(attack_k, lines):
    swarm = FakeSwarm(lines)
    timeline = Timeline(before_s=1.5, after_s=2.0, progress_interval_s=0.001)
    doc = asyncio.run(run_scripted(swarm, attack_k, timeline, progress=lines.append))
    return swarm, doc


def test_every_phase_is_reported_in_order(no_summary):
    lines = []
    swarm, doc = run(3, lines)
    assert doc == {"summary": True}
    phases = [line for line in lines if not line.startswith("  ...")]
    assert phases[0] == "waiting for routes: 2 flows, deadline 15 s"
    assert phases[1].startswith("routes up after ") and phases[1].endswith(
        "(2 of 2 flows routed, 3 ROUTE_NEXT_HOP messages received)")
    assert phases[2:] == [
        "measuring delivery for 1.5 s before the attack",
        "attack sent: UAVs 7, 8, 9 destroyed and notified; 1 of 2 flows hit",
        "waiting for recovery, deadline 10 s",
        "recovered (1 of 1 hit flow recovered, 0 ACKs, 5 ROUTE_NEXT_HOP messages received); "
        "waiting for the ACKs",
        "measuring delivery for 2 s after the attack",
        "done"]


def test_waiting_reports_how_many_routes_came_in_so_far(no_summary):
    lines = []
    run(1, lines)
    ticks = [line for line in lines if line.startswith("  ...")]
    assert ticks[0].startswith("  ... 0 of 2 flows routed, 0 ROUTE_NEXT_HOP messages received (")
    assert any(t.startswith("  ... 0 of 1 hit flow recovered, 0 ACKs") for t in ticks)
    assert "attack sent: UAV 7 destroyed and notified; 1 of 2 flows hit" in lines


def test_no_attack_measures_once_and_says_so(no_summary):
    lines = []
    swarm, _ = run(0, lines)
    assert lines[-1] == "measuring delivery for 3.5 s (no attack)"
    assert swarm.measured == [("before", 3.5)]


def test_without_a_callback_the_run_is_silent(no_summary, capsys):
    swarm = FakeSwarm([])
    swarm.route_messages = 3  # routes already there: nothing to wait for
    asyncio.run(run_scripted(swarm, 0, Timeline()))
    assert capsys.readouterr() == ("", "")
