"""Route recovery after a deliberate attack: learn, attack, recover (Sec. III and IV).

This is the paper's experiment on one flow. A learner finds the least-delay route on the
intact swarm; the deliberate attacker destroys UAVs (the top-K by NIRM, eq. (8)-(10), never
the flow's source or destination, and/or a given list); the learner then recovers the route on
the attacked swarm, warm-started from the Q-values it learned before. Both routes are set
beside Dijkstra's optimum (objective (7)) of their own topology.

``mavroute route`` and the learner experiments run this job through :func:`recover_route`.
Sans-IO: no sockets, no clock other than the wall time each search took.
"""

from __future__ import annotations

import math
import time
from collections.abc import Collection
from dataclasses import dataclass, field

from . import importance
from .optimum import optimal_route
from .rl import LearnerParams, LearnResult, learn_route
from .topology import Topology

DIJKSTRA = "dijkstra"
"""The ``algorithm`` name that routes by Dijkstra's optimum instead of a learner."""


@dataclass(frozen=True)
class RouteRun:
    """One route search on one topology: what was found, how long it took, and the optimum.

    Attributes
    ----------
    path : list of int or None
        Sysids from source to destination; None when no path was found.
    delay_s : float
        End-to-end delay, eq. (6), of ``path``; ``inf`` without a path.
    episodes : int
        Training episodes used (0 for Dijkstra, or when the destination is unreachable).
    train_s : float
        Wall time of the search in seconds.
    optimal_delay_s : float
        Dijkstra's least delay on the same topology; ``inf`` when the destination is
        unreachable.
    learned : LearnResult or None
        The learner's whole result (Q-values, per-episode returns and steps, indices); None
        for Dijkstra.
    """

    path: list[int] | None
    delay_s: float
    episodes: int
    train_s: float
    optimal_delay_s: float
    learned: LearnResult | None = field(default=None, repr=False)

    @property
    def found(self) -> bool:
        """True when the search returned a path."""
        return self.path is not None

    @property
    def reachable(self) -> bool:
        """True when the destination can be reached at all on this topology."""
        return math.isfinite(self.optimal_delay_s)

    @property
    def hops(self) -> int | None:
        return None if self.path is None else len(self.path) - 1


@dataclass(frozen=True)
class RecoveryRun:
    """What :func:`recover_route` did: the original route, the attack and the recovered route.

    Attributes
    ----------
    algorithm : str
    source, destination : int
        Sysids of the flow.
    attacked : list of int
        The UAVs destroyed: the given ones first, then the attacker's choice, most important
        first. Empty when there was no attack.
    original : RouteRun
        The route on the intact topology.
    recovered : RouteRun or None
        The route on the attacked topology, warm-started from ``original``; None without an
        attack.
    attacked_topology : Topology or None
        The topology the recovery ran on; None without an attack.
    """

    algorithm: str
    source: int
    destination: int
    attacked: list[int]
    original: RouteRun
    recovered: RouteRun | None = None
    attacked_topology: Topology | None = field(default=None, repr=False)

    @property
    def final(self) -> RouteRun:
        """The route in force at the end: the recovered one, or the original one."""
        return self.original if self.recovered is None else self.recovered


def recover_route(topology: Topology, source: int, destination: int, *,
                  algorithm: str = "sarsa-lambda", attack: int = 0,
                  attacked: Collection[int] = (), sequential: bool = False,
                  episodes: int | None = None, seed: int = 0, recovery_seed: int | None = None,
                  reward: str = "objective", params: LearnerParams | None = None,
                  ) -> RecoveryRun:
    """Learn the route of one flow, destroy UAVs, and recover the route.

    Parameters
    ----------
    topology : Topology
        The swarm before the attack (UAVs it already marks attacked stay destroyed).
    source, destination : int
        Sysids of the flow.
    algorithm : str
        A learner of :data:`mavroute.rl.ALGORITHMS`, or ``"dijkstra"`` for the optimum itself.
    attack : int
        Destroy the ``attack`` most important UAVs by NIRM as well
        (:func:`mavroute.importance.attack_targets`, never the source or destination).
    attacked : collection of int
        Sysids destroyed for certain; the NIRM ranking is made without them.
    sequential : bool
        Re-rank after each removal instead of ranking once (the paper's static attack).
    episodes : int, optional
        Episode budget of each search; None lets the learner's stopping rule end it.
    seed : int
        Seed of the first search.
    recovery_seed : int, optional
        Seed of the recovery search; None uses ``seed``.
    reward : {"objective", "paper"}
        See :mod:`mavroute.rl.mdp`.
    params : LearnerParams, optional
        The learner's parameters; None is :func:`mavroute.rl.learn_route`'s default.

    Returns
    -------
    RecoveryRun
        ``recovered`` is None when nothing was attacked.

    Raises
    ------
    ValueError
        For a source or destination that is not a UAV of ``topology``, equal endpoints, or an
        ``attacked`` id that is unknown or an endpoint.

    Examples
    --------
    Four UAVs in a square, 1-2-4 and 1-3-4. The attacker spares the endpoints 1 and 4 and, the
    ranks being tied, destroys the smaller id 2; the route goes round by 3.

    >>> from mavroute.topology import build_topology
    >>> square = build_topology([1, 2, 3, 4], [[0, 0, 0], [100, 0, 0], [0, 110, 0],
    ...                         [100, 110, 0]], [1, 1, 1, 1],
    ...                         links=[(1, 2), (2, 4), (1, 3), (3, 4)])
    >>> run = recover_route(square, 1, 4, attack=1)
    >>> run.original.path, run.attacked, run.recovered.path
    ([1, 2, 4], [2], [1, 3, 4])
    >>> run.recovered.delay_s == run.recovered.optimal_delay_s
    True
    """
    _check(topology, source, destination, attacked)
    src, dst = topology.index(source), topology.index(destination)
    original = _search(topology, src, dst, algorithm, episodes, seed, reward, params, None)
    destroyed = list(attacked)
    if attack:
        destroyed += importance.attack_targets(topology.with_attacked(destroyed), attack,
                                               protected={source, destination},
                                               sequential=sequential)
    if not destroyed:
        return RecoveryRun(algorithm, source, destination, [], original)
    after = topology.with_attacked(destroyed)
    warm = None if original.learned is None else original.learned.q
    recovered = _search(after, src, dst, algorithm, episodes,
                        seed if recovery_seed is None else recovery_seed, reward, params, warm)
    return RecoveryRun(algorithm, source, destination, destroyed, original, recovered, after)


def _check(topology: Topology, source: int, destination: int,
           attacked: Collection[int]) -> None:
    for name, node in (("source", source), ("destination", destination)):
        if node not in topology.ids:
            raise ValueError(f"{name} {node} is not a UAV of the topology")
    if source == destination:
        raise ValueError("source and destination must differ")
    unknown = set(attacked) - set(topology.ids)
    if unknown:
        raise ValueError(f"attacked names unknown UAV(s) {sorted(unknown)}")
    if source in attacked or destination in attacked:
        raise ValueError("attacked must not include the source or destination")


def _search(topology: Topology, src: int, dst: int, algorithm: str, episodes: int | None,
            seed: int, reward: str, params: LearnerParams | None, warm_start) -> RouteRun:
    """One learner run (or Dijkstra) from index ``src`` to ``dst`` on ``topology``."""
    start = time.perf_counter()
    optimum = optimal_route(topology.delay_s, src, dst)
    if algorithm == DIJKSTRA:
        return RouteRun(_ids(topology, optimum.path), optimum.delay_s, 0,
                        time.perf_counter() - start, optimum.delay_s)
    result = learn_route(topology.delay_s, src, dst, algorithm=algorithm, params=params,
                         episodes=episodes, seed=seed, warm_start=warm_start, reward=reward)
    return RouteRun(_ids(topology, result.path), result.delay_s, result.episodes,
                    result.train_s, optimum.delay_s, result)


def _ids(topology: Topology, path: list[int] | None) -> list[int] | None:
    return None if path is None else topology.node_ids(path)
