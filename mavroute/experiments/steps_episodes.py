"""Fig. 2(b): steps per episode against episode, N = 20, before and after a 3-UAV NIRM attack.

The paper's claim: Sarsa(lambda) fluctuates least. Fluctuation is measured per run as the
standard deviation of the steps over the late episodes of a phase (its last 20 %), then
averaged over runs: column ``late_steps_std_mean`` of ``<name>_summary.csv``. The setup is that
of :mod:`.training_curves`, the same as ``reward-episodes``.
"""

from __future__ import annotations

from pathlib import Path

from . import training_curves
from .common import RunConfig

NAME = "steps-episodes"
DESCRIPTION = "Fig. 2(b): steps per episode before/after a NIRM attack, N = 20"


def run(config: RunConfig) -> list[Path]:
    curves = training_curves.measure(config)
    written = training_curves.write_tables(curves, config)
    written.append(training_curves.plot(curves, "steps", "steps (hops) per episode",
                                        config.path(f"{NAME}.png"), "Fig. 2(b)"))
    return written
