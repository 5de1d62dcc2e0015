"""How the router learns and how often it acts: :class:`RouterConfig` and its defaults."""

from __future__ import annotations

from dataclasses import dataclass

from ..ids import SERVICE_COMPID, SERVICE_SYSID
from .flows import DEFAULT_MAX_FLOWS
from .prepared import DEFAULT_PREPARED_RECOVERIES
from .recompute import DIJKSTRA

DEFAULT_DEBOUNCE_S = 0.2
DEFAULT_REFRESH_S = 1.0
DEFAULT_REPEATS = 2
DEFAULT_REPEAT_INTERVAL_S = 0.15
DEFAULT_DRIFT_CHECK_S = 1.0
DEFAULT_DRIFT_RATIO = 0.2
DEFAULT_DRIFT_MIN_EXCESS_S = 100e-6
REPORT_MEMORY = 64
"""Recompute reports kept in :attr:`Router.reports`."""
LEARNING_MODES = ("model", "online")
"""``serve --learning``: routes learned on the model (priced by measured delays where fresh),
or Q-values learned online from the measured delays (:mod:`mavroute.rl.online`)."""
DEFAULT_EXPLORE_S = 1.0
"""With ``--learning online --explore F > 0``, the flows are re-pushed this often so that a
fraction F of the pushes can explore."""


@dataclass(frozen=True)
class RouterConfig:
    """How the router learns and how often it acts.

    ``algorithm`` is one of :data:`mavroute.rl.ALGORITHMS` or ``"dijkstra"``; ``params``,
    ``episodes``, ``seed`` and ``reward`` go to the learner unchanged.
    """

    sysid: int = SERVICE_SYSID
    """The service's own sysid (never a UAV)."""
    compid: int = SERVICE_COMPID
    algorithm: str = "sarsa-lambda"
    params: object | None = None
    """A :class:`mavroute.rl.config.LearnerParams`, or None for the learner's default."""
    episodes: int | None = None
    seed: int = 0
    reward: str = "objective"
    debounce_s: float = DEFAULT_DEBOUNCE_S
    """Delay between noticing a link change and recomputing every flow."""
    refresh_s: float = DEFAULT_REFRESH_S
    """Period of the re-send of the whole table (heals lost datagrams)."""
    repeats: int = DEFAULT_REPEATS
    """Re-sends of each new update, ``repeat_interval_s`` apart, while it is current."""
    repeat_interval_s: float = DEFAULT_REPEAT_INTERVAL_S
    max_flows: int = DEFAULT_MAX_FLOWS
    """Most flows routed at once; more are refused (a ROUTE_FLOW flood cannot grow work)."""
    link_check_s: float | None = None
    """How often the link set is compared with the one routed on; None: ``debounce_s / 2``."""
    signing_required: bool = False
    """Refuse unsigned attack notices and flow changes (the codec also refuses them)."""
    drift_check_s: float = DEFAULT_DRIFT_CHECK_S
    """How often (at most) the pushed paths are priced against the optimum while queues and
    positions change (0: never)."""
    drift_ratio: float = DEFAULT_DRIFT_RATIO
    drift_min_excess_s: float = DEFAULT_DRIFT_MIN_EXCESS_S
    """A pushed path has drifted when it costs more than the optimum by more than
    ``max(drift_min_excess_s, drift_ratio * optimum)`` beyond what it did when installed."""
    learning: str = "model"
    """One of :data:`LEARNING_MODES`. "online" replaces ``algorithm`` by the online learner
    and the drift check by its own trigger (a greedy next hop on a pushed path changed)."""
    explore: float = 0.0
    """Online only: the most fraction of pushes that may take a non-greedy next hop."""
    online_params: object | None = None
    """Online only: a :class:`mavroute.rl.online.OnlineParams` (None: its defaults with
    ``explore``)."""
    prepared_recoveries: int = DEFAULT_PREPARED_RECOVERIES
    """Relays whose recovery may be learned before an attack on them (0: none;
    :mod:`mavroute.control.prepared`)."""

    def __post_init__(self):
        if self.learning not in LEARNING_MODES:
            raise ValueError(f"unknown learning {self.learning!r}; choose from "
                             f"{', '.join(LEARNING_MODES)}")
        if not 0 <= self.explore <= 1:
            raise ValueError(f"explore must be in [0, 1], got {self.explore}")
        from ..rl import ALGORITHMS

        if self.algorithm not in (*ALGORITHMS, DIJKSTRA):
            raise ValueError(f"unknown algorithm {self.algorithm!r}; choose from "
                             f"{', '.join((*ALGORITHMS, DIJKSTRA))}")
        for name in ("debounce_s", "refresh_s", "repeat_interval_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("drift_check_s", "drift_ratio", "drift_min_excess_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.repeats < 0 or self.max_flows < 1:
            raise ValueError(f"repeats must be >= 0 and max_flows >= 1, got {self.repeats} "
                             f"and {self.max_flows}")
