"""What the learner experiments share: the compared learners, the presets, the attack, the
learn-attack-recover run, and how a learned path is scored against the Dijkstra optimum.

- Learners: Sarsa(lambda), Sarsa and Q-learning, the three of Fig. 2-4.
- Presets: ``"paper"`` is :data:`mavroute.rl.PAPER` (gamma 0.9, alpha 0.01, lambda 0.9,
  epsilon 0.001, Q = 0); ``"default"`` is what ``learn_route(params=None)`` uses, the
  project's tuned preset :data:`mavroute.rl.TUNED`.
- Attack: the deliberate attacker of Sec. III-A, the top-k UAVs by NIRM, static ranking on the
  intact graph, never the flow's source or destination (as ``mavroute route --attack K``):
  :func:`mavroute.importance.attack_targets`. ``--attack relays`` ranks the same way but
  destroys only relays of the flow's own Dijkstra path (the path a converged learner holds),
  so every such attack cuts the flow.
- Variants (the paper's open readings, ``RunConfig.variant``): :func:`swarm` builds the swarm
  at constant density, with queues that grow with N, or with the per-hop bound (7b);
  :func:`params_for` overrides epsilon, gamma or the kind of traces of a preset.
- Recovery: :func:`mavroute.recovery.recover_route`, as ``mavroute route`` runs it.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from .. import importance, scenario
from ..optimum import optimal_route, optimality_gap
from ..recovery import RecoveryRun, recover_route
from ..rl import PAPER, PAPER_ALGORITHMS, TUNED, LearnerParams, learn_route
from ..topology import Topology
from .common import random_flows

ALGORITHMS = PAPER_ALGORITHMS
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
ATTACKS = ("nirm", "relays")
"""``--attack``: the top NIRM UAVs of the swarm, or the top NIRM among the flow's relays."""
PAPER_AREA_M = 1000.0
"""The paper's square (Sec. IV-A)."""
PAPER_QUEUE_MAX = 5
"""eta is uniform in 1..5 packets in the paper's setup (:func:`mavroute.scenario.generate`)."""
REFERENCE_N = 20
"""The swarm size (Fig. 2's) whose density, and whose queues, the variants keep or scale."""


def swarm(n_nodes: int, seed: int, variant: dict | None = None) -> Topology:
    """``scenario.generate(n_nodes, seed)`` as the variant reads the paper.

    - ``density="constant"``: the square's side grows as sqrt(N / :data:`REFERENCE_N`), so
      the mean degree stays that of 20 UAVs in 1 km^2;
    - ``queues="grow"``: eta is uniform in 1..ceil(5 N / :data:`REFERENCE_N`), more traffic
      queued as the swarm grows;
    - ``t_max_us``: the per-hop bound (7b) T_ij <= T_max as a link filter, links slower than
      that removed.

    Without a variant it is the paper's swarm (ids 1..N, also past 254 in memory).
    """
    variant = variant or {}
    area_m = PAPER_AREA_M
    if variant.get("density") == "constant":
        area_m = PAPER_AREA_M * math.sqrt(n_nodes / REFERENCE_N)
    queue_max = PAPER_QUEUE_MAX
    if variant.get("queues") == "grow":
        queue_max = max(1, math.ceil(PAPER_QUEUE_MAX * n_nodes / REFERENCE_N))
    topo = scenario.generate(n_nodes, seed, area_m=area_m, queue_range=(1, queue_max),
                             max_id=None).topology()
    t_max_us = variant.get("t_max_us")
    if t_max_us is not None:
        topo = replace(topo, base_links=topo.base_links & (topo.delay_s <= 1e-6 * t_max_us))
    return topo


def params_for(preset: str, variant: dict | None = None) -> LearnerParams | None:
    """``preset``'s parameters with the variant's ``epsilon``, ``gamma`` and ``traces``
    applied; None is the project default unchanged.

    Examples
    --------
    >>> params_for("paper", {"epsilon": 0.1}).epsilon, params_for("default") is None
    (0.1, True)
    >>> params_for("default", {"traces": "replacing"}).traces
    'replacing'
    """
    variant = variant or {}
    changes = {name: variant[name] for name in ("epsilon", "gamma", "traces")
               if variant.get(name) is not None}
    base = PRESETS[preset]
    if not changes:
        return base
    return (TUNED if base is None else base).with_(**changes)


def path_distance_m(topo: Topology, path: list[int] | None) -> float:
    """Geometric length of ``path`` (indices) in metres: the sum of its hop distances."""
    if path is None:
        return math.nan
    p = np.asarray(path, dtype=int)
    return float(topo.distance_m[p[:-1], p[1:]].sum())


def learn(topo: Topology, source: int, destination: int, algorithm: str, preset: str,
          reward: str, seed: int, episodes: int | None = None, warm_start=None,
          variant: dict | None = None):
    """:func:`mavroute.rl.learn_route` on ``topo`` with the parameters of ``preset``."""
    return learn_route(topo.delay_s, source, destination, algorithm=algorithm,
                       params=params_for(preset, variant), episodes=episodes, seed=seed,
                       warm_start=warm_start, reward=reward)


def recover(topo: Topology, source: int, destination: int, attacked: list[int], algorithm: str,
            preset: str, reward: str, seed: int, episodes: int | None = None,
            variant: dict | None = None) -> RecoveryRun:
    """:func:`mavroute.recovery.recover_route` of one flow (indices) with ``preset``'s
    parameters: learn on ``topo``, destroy ``attacked`` (ids), recover warm-started.

    The first search uses ``seed``, the recovery ``seed + RECOVERY_SEED_OFFSET``.
    """
    return recover_route(topo, topo.ids[source], topo.ids[destination], algorithm=algorithm,
                         attacked=attacked, episodes=episodes, seed=seed,
                         recovery_seed=seed + RECOVERY_SEED_OFFSET, reward=reward,
                         params=params_for(preset, variant))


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


def flow_cut(topo: Topology, source: int, destination: int, attacked: list[int]) -> bool:
    """Whether destroying ``attacked`` (ids) cut the flow: its Dijkstra path crossed a destroyed
    UAV, or its optimal delay changed. A flow not cut has nothing to recover."""
    before = optimal_route(topo.delay_s, source, destination)
    after = optimal_route(topo.with_attacked(attacked).delay_s, source, destination)
    crossed = before.path is not None and bool(set(topo.node_ids(before.path)) & set(attacked))
    changed = not math.isclose(after.delay_s, before.delay_s, rel_tol=1e-12)
    return crossed or changed


def flow_attack(topo: Topology, source: int, destination: int, k: int,
                attack: str = "nirm") -> list[int]:
    """The ``k`` ids the attacker destroys for one flow (never its endpoints).

    ``"nirm"``: the top NIRM UAVs of the swarm. ``"relays"``: the top NIRM among the relays of
    the flow's Dijkstra path (fewer when the path has fewer relays; none for a one-hop flow).
    Both rank with :func:`mavroute.importance.attack_targets` on the whole swarm.
    """
    if attack not in ATTACKS:
        raise ValueError(f"attack must be one of {ATTACKS}, got {attack!r}")
    endpoints = {topo.ids[source], topo.ids[destination]}
    if attack == "nirm":
        return importance.attack_targets(topo, k, protected=endpoints)
    path = optimal_route(topo.delay_s, source, destination).path or []
    relays = set(topo.node_ids(path[1:-1]))
    return importance.attack_targets(topo, k, protected=set(topo.ids) - relays)


def routable_flows(topo: Topology, count: int, attack_nodes: int, rng: np.random.Generator,
                   tries: int = 20, attack: str = "nirm",
                   ) -> list[tuple[int, int, list[int]]]:
    """Up to ``count`` random flows that stay routable after their attack.

    Each item is (source, destination, attacked ids). Flows are drawn from the connected pairs
    (:func:`mavroute.experiments.common.random_flows`); a flow the attack disconnects is
    dropped, since there is nothing to recover, and another one is drawn, at most
    ``tries * count`` in all. Under ``attack="relays"`` a flow without relays is dropped too.
    """
    chosen: list[tuple[int, int, list[int]]] = []
    for s, d in random_flows(topo.links, tries * count, rng):
        if len(chosen) == count:
            break
        if any((s, d) == (c[0], c[1]) for c in chosen):
            continue
        attacked = flow_attack(topo, s, d, attack_nodes, attack)
        if not attacked:
            continue
        if optimal_route(topo.with_attacked(attacked).delay_s, s, d).reachable:
            chosen.append((s, d, attacked))
    return chosen
