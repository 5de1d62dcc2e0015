"""One scripted run, shared by ``mavroute sim`` and ``mavroute demo``.

Wait for every flow's route, measure delivery for a while, attack, wait for recovery and the
ACKs, measure again, and summarise (:mod:`sim.report`). Every wait has a deadline and fails
with a message naming what did not happen.
"""

from __future__ import annotations

from dataclasses import dataclass

from .report import summarize
from .swarm import SimulatedSwarm


@dataclass(frozen=True)
class Timeline:
    """How long each step may take or lasts, in seconds."""

    route_timeout_s: float = 15.0
    """Deadline for the first routes (includes the service starting up)."""
    before_s: float = 1.5
    """Measuring before the attack."""
    recovery_timeout_s: float = 10.0
    after_s: float = 1.5
    """Measuring after the recovered routes arrived."""


async def run_scripted(swarm: SimulatedSwarm, attack_k: int, timeline: Timeline = Timeline()
                       ) -> dict:
    """Drive a started ``swarm`` through routes, measurement, attack and recovery.

    With ``attack_k`` 0 there is no attack: the run measures for ``before_s + after_s``.
    Returns :func:`sim.report.summarize` of the swarm.

    Raises
    ------
    TimeoutError
        When the routes, the recovery or the ACKs do not come in time.
    """
    await swarm.wait_routes(timeline.route_timeout_s)
    swarm.phase = "before"
    if attack_k <= 0:
        await swarm.run_for(timeline.before_s + timeline.after_s)
        return summarize(swarm)
    await swarm.run_for(timeline.before_s)
    record = swarm.attack(attack_k)
    if not record.targets:
        raise RuntimeError("nothing to attack: every UAV is a flow endpoint or destroyed")
    await swarm.wait_recovered(timeline.recovery_timeout_s)
    await swarm.wait_acked(timeline.recovery_timeout_s)
    await swarm.run_for(timeline.after_s)
    return summarize(swarm)
