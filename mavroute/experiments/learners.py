"""What the learner experiments share: the compared learners, the presets, the attack, the
learn-attack-recover run, and how a learned path is scored against the Dijkstra optimum.

- Learners: Sarsa(lambda), Sarsa and Q-learning, the three of Fig. 2-4.
- Presets: ``"paper"`` is :data:`mavroute.rl.PAPER` (gamma 0.9, alpha 0.01, lambda 0.9,
  epsilon 0.001, Q = 0); ``"default"`` is what ``learn_route(params=None)`` uses, the
  project's tuned preset :data:`mavroute.rl.TUNED`.
- Attack: the deliberate attacker of Sec. III-A, the top-k UAVs by NIRM, static ranking on the
  intact graph, never the flow's source or destination (as ``mavroute route --attack K``):
  :func:`mavroute.importance.attack_targets`.
- Recovery: :func:`mavroute.recovery.recover_route`, as ``mavroute route`` runs it.
"""

from __future__ import annotations

import math

import numpy as np

from .. import importance
from ..optimum import optimal_route, optimality_gap
from ..recovery import RecoveryRun, recover_route
from ..rl import PAPER, LearnerParams, learn_route
from ..topology import Topology
from .common import random_flows

ALGORITHMS = ("sarsa-lambda", "sarsa", "q-learning")
"""The learners the paper compares."""
LABELS = {"sarsa-lambda": "Sarsa(λ)", "sarsa": "Sarsa", "q-learning": "Q-learning",
          "dijkstra": "Dijkstra (optimum)"}
STYLES = {"sarsa-lambda": dict(color="tab:red", marker="o"),
          "sarsa": dict(color="tab:blue", marker="s"),
          "q-learning": dict(color="tab:green", marker="^"),
          "dijkstra": dict(color="black", marker="", linestyle="--")}
PRESETS: dict[str, LearnerParams | None] = {"paper": PAPER, "default": None}
"""Preset name -> ``params`` of :func:`mavroute.rl.learn_route` (None: the project default)."""
RECOVERY_SEED_OFFSET = 500
"""The recovery's learner seed is the first search's plus this, so it explores afresh."""


def path_distance_m(topo: Topology, path: list[int] | None) -> float:
    """Geometric length of ``path`` (indices) in metres: the sum of its hop distances."""
    if path is None:
        return math.nan
    p = np.asarray(path, dtype=int)
    return float(topo.distance_m[p[:-1], p[1:]].sum())


def learn(topo: Topology, source: int, destination: int, algorithm: str, preset: str,
          reward: str, seed: int, episodes: int | None = None, warm_start=None):
    """:func:`mavroute.rl.learn_route` on ``topo`` with the parameters of ``preset``."""
    return learn_route(topo.delay_s, source, destination, algorithm=algorithm,
                       params=PRESETS[preset], episodes=episodes, seed=seed,
                       warm_start=warm_start, reward=reward)


def recover(topo: Topology, source: int, destination: int, attacked: list[int], algorithm: str,
            preset: str, reward: str, seed: int, episodes: int | None = None) -> RecoveryRun:
    """:func:`mavroute.recovery.recover_route` of one flow (indices) with ``preset``'s
    parameters: learn on ``topo``, destroy ``attacked`` (ids), recover warm-started.

    The first search uses ``seed``, the recovery ``seed + RECOVERY_SEED_OFFSET``.
    """
    return recover_route(topo, topo.ids[source], topo.ids[destination], algorithm=algorithm,
                         attacked=attacked, episodes=episodes, seed=seed,
                         recovery_seed=seed + RECOVERY_SEED_OFFSET, reward=reward,
                         params=PRESETS[preset])


def score(topo: Topology, source: int, destination: int, path: list[int] | None,
          delay_s: float) -> dict:
    """How a learned path compares with the Dijkstra optimum of objective (7).

    Returns
    -------
    dict
        ``found`` (1 when the learner returned a path), ``delay_s`` (NaN without a path),
        ``optimal_delay_s``, ``gap`` (:func:`mavroute.optimum.optimality_gap`, NaN without a
        path), ``optimal`` (1 when the gap is below 1e-9; 0 when not, or without a path),
        ``hops``, ``optimal_hops``, ``distance_m`` and ``optimal_distance_m``.
    """
    best = optimal_route(topo.delay_s, source, destination)
    found = path is not None
    gap = optimality_gap(delay_s, best.delay_s) if found else math.nan
    return {"found": int(found), "delay_s": delay_s if found else math.nan,
            "optimal_delay_s": best.delay_s, "gap": gap,
            "optimal": int(found and gap <= 1e-9),
            "hops": len(path) - 1 if found else math.nan, "optimal_hops": best.hops,
            "distance_m": path_distance_m(topo, path),
            "optimal_distance_m": path_distance_m(topo, best.path)}


def routable_flows(topo: Topology, count: int, attack_nodes: int, rng: np.random.Generator,
                   tries: int = 20) -> list[tuple[int, int, list[int]]]:
    """Up to ``count`` random flows that stay routable after their NIRM attack.

    Each item is (source, destination, attacked ids). Flows are drawn from the connected pairs
    (:func:`mavroute.experiments.common.random_flows`); a flow the attack disconnects is
    dropped, since there is nothing to recover, and another one is drawn, at most
    ``tries * count`` in all.
    """
    chosen: list[tuple[int, int, list[int]]] = []
    for s, d in random_flows(topo.links, tries * count, rng):
        if len(chosen) == count:
            break
        if any((s, d) == (c[0], c[1]) for c in chosen):
            continue
        attacked = importance.attack_targets(topo, attack_nodes,
                                             protected={topo.ids[s], topo.ids[d]})
        if optimal_route(topo.with_attacked(attacked).delay_s, s, d).reachable:
            chosen.append((s, d, attacked))
    return chosen
