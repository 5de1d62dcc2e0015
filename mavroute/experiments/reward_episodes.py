"""Fig. 2(a): episode return against episode, N = 20, before and after a 3-UAV NIRM attack.

The paper's claim: Sarsa(lambda) converges to the highest reward (the least delay), ahead of
Sarsa and Q-learning. The return of an episode is the sum of its rewards (13); under the
default ``objective`` reward it is -100 times the delay the packet accumulated, so the dashed
Dijkstra line is the best any learner can reach. See :mod:`.training_curves` for the setup;
``<name>_summary.csv`` has the late-episode return and the final greedy path's optimality gap
per preset, learner and phase.
"""

from __future__ import annotations

from pathlib import Path

from . import training_curves
from .common import RunConfig

NAME = "reward-episodes"
DESCRIPTION = "Fig. 2(a): return per episode before/after a NIRM attack, N = 20"


def run(config: RunConfig) -> list[Path]:
    curves = training_curves.measure(config)
    written = training_curves.write_tables(curves, config)
    written.append(training_curves.plot(curves, "returns", f"return ({config.reward} reward)",
                                        config.path(f"{NAME}.png"), "Fig. 2(a)"))
    return written
