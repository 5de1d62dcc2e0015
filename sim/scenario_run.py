"""One scripted run, shared by ``mavroute sim`` and ``mavroute demo``.

Wait for every flow's route, measure delivery for a while, attack, wait for recovery and the
ACKs, measure again, and summarise (:mod:`sim.report`). Every wait has a deadline and fails
with a message naming what did not happen. With a ``progress`` callback the run says which
phase it is in, and while it waits, how far it got (once a second by default).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass

from mavroute.control.engine import SERVE_PROBATION_S
from mavroute.text import plural

from .report import summarize
from .swarm import SimulatedSwarm

Progress = Callable[[str], None]
"""Takes one line saying what the run is doing (no newline)."""


@dataclass(frozen=True)
class Timeline:
    """How long each step may take or lasts, in seconds."""

    route_timeout_s: float = 15.0
    """Deadline for the first routes (includes the service starting up)."""
    route_settle_s: float | None = SERVE_PROBATION_S + 1.0
    """Stop waiting for routes earlier once the service has answered every flow, some with
    no route, and sent nothing new for this long (:class:`sim.swarm.RoutesSettled`); None
    waits for the deadline. Longer than serve's probation: a service answers "no route"
    while the UAVs are on probation, and routes them once they are admitted
    (docs/TRUST.md)."""
    before_s: float = 1.5
    """Measuring before the attack."""
    recovery_timeout_s: float = 10.0
    after_s: float = 1.5
    """Measuring after the recovered routes arrived."""
    progress_interval_s: float = 1.0
    """While waiting, report how far the wait got this often."""


def _routes_seen(swarm: SimulatedSwarm) -> str:
    routed = sum(swarm.routed(f) for f in swarm.flows)
    return (f"{routed} of {plural(len(swarm.flows), 'flow')} routed, "
            f"{plural(swarm.route_messages, 'ROUTE_NEXT_HOP message')} received")


def _recovery_seen(swarm: SimulatedSwarm) -> str:
    clock = swarm.attacks[-1].clock
    done = sum(1 for v in clock.latencies_s().values() if v is not None)
    return (f"{done} of {plural(len(clock.hit_flows), 'hit flow')} recovered, "
            f"{plural(len(swarm.attacker.acked), 'ACK')}, "
            f"{plural(swarm.route_messages, 'ROUTE_NEXT_HOP message')} received")


@asynccontextmanager
async def _reporting(progress: Progress | None, interval_s: float, describe):
    """Call ``progress(describe())`` every ``interval_s`` while the body waits."""
    if progress is None:
        yield
        return
    loop = asyncio.get_running_loop()
    start = loop.time()

    async def tick() -> None:
        while True:
            await asyncio.sleep(interval_s)
            progress(f"  ... {describe()} ({loop.time() - start:.0f} s)")

    task = asyncio.create_task(tick(), name="sim-progress")
    try:
        yield
    finally:
        task.cancel()
        try:
            await task
        except asyncio.CancelledError:
            pass


async def run_scripted(swarm: SimulatedSwarm, attack_k: int, timeline: Timeline = Timeline(),
                       progress: Progress | None = None) -> dict:
    """Drive a started ``swarm`` through routes, measurement, attack and recovery.

    With ``attack_k`` 0 there is no attack: the run measures for ``before_s + after_s``.
    ``progress``, if given, is called with one line per phase and, while waiting, with how
    many routes (or recoveries) came in so far. Returns :func:`sim.report.summarize` of the
    swarm.

    Raises
    ------
    TimeoutError
        When the routes, the recovery or the ACKs do not come in time, or
        (:class:`sim.swarm.RoutesSettled`) when the service has settled without a route for
        some flow.
    """
    say = progress or (lambda line: None)
    loop = asyncio.get_running_loop()
    interval_s = timeline.progress_interval_s
    started = loop.time()
    say(f"waiting for routes: {plural(len(swarm.flows), 'flow')}, "
        f"deadline {timeline.route_timeout_s:g} s")
    async with _reporting(progress, interval_s, lambda: _routes_seen(swarm)):
        await swarm.wait_routes(timeline.route_timeout_s, settle_s=timeline.route_settle_s)
    say(f"routes up after {loop.time() - started:.1f} s ({_routes_seen(swarm)})")
    swarm.phase = "before"
    if attack_k <= 0:
        total_s = timeline.before_s + timeline.after_s
        say(f"measuring delivery for {total_s:g} s (no attack)")
        await swarm.run_for(total_s)
        return summarize(swarm)
    say(f"measuring delivery for {timeline.before_s:g} s before the attack")
    await swarm.run_for(timeline.before_s)
    record = swarm.attack(attack_k)
    if not record.targets:
        raise RuntimeError("nothing to attack: every UAV is a flow endpoint or destroyed")
    hit = len(record.clock.hit_flows)
    say(f"attack sent: {'UAV' if len(record.targets) == 1 else 'UAVs'} "
        f"{', '.join(map(str, record.targets))} destroyed and notified; "
        f"{hit} of {plural(len(swarm.flows), 'flow')} hit")
    say(f"waiting for recovery, deadline {timeline.recovery_timeout_s:g} s")
    async with _reporting(progress, interval_s, lambda: _recovery_seen(swarm)):
        await swarm.wait_recovered(timeline.recovery_timeout_s)
        say(f"recovered ({_recovery_seen(swarm)}); waiting for the ACKs")
        await swarm.wait_acked(timeline.recovery_timeout_s)
    say(f"measuring delivery for {timeline.after_s:g} s after the attack")
    await swarm.run_for(timeline.after_s)
    say("done")
    return summarize(swarm)
