"""How the router learns and how often it acts: :class:`RouterConfig` and its defaults.

Each setting of :class:`RouterConfig` declares its flag, help and check here
(:mod:`mavroute.settings`); the service's config carries them under the same names.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..argtypes import Number
from ..ids import MAX_UAV_SYSID, SERVICE_COMPID, SERVICE_SYSID
from ..rl.mdp import REWARDS
from ..rl.online import EXPLORE_FRACTION
from ..rl.train import ALGORITHMS
from ..settings import check_fields, setting
from .flows import DEFAULT_MAX_FLOWS
from .multipath import DEFAULT_PATHS, MAX_PATHS
from .prepared import DEFAULT_PREPARED_RECOVERIES
from .recompute import DIJKSTRA
from .selfload import SELF_LOAD_MODES

DEFAULT_DEBOUNCE_S = 0.2
DEFAULT_REFRESH_S = 1.0
DEFAULT_REPEATS = 2
DEFAULT_REPEAT_INTERVAL_S = 0.15
DEFAULT_DRIFT_CHECK_S = 1.0
DEFAULT_DRIFT_RATIO = 0.2
DEFAULT_DRIFT_MIN_EXCESS_S = 10e-6
"""The drift band's floor: under the paper's cost model an idle route costs a few us, where 20 %
is below the noise of the fixes; it was 100 us, which held a 400 us route 1.21x the optimum
for good once the queue that made it detour had drained."""
REPORT_MEMORY = 64
"""Recompute reports kept in :attr:`Router.reports`."""
LEARNING_MODES = ("model", "online")
"""``serve --learning``: routes learned on the model (priced by measured delays where fresh),
or Q-values learned online from the measured delays (:mod:`mavroute.rl.online`)."""
MAX_FLOWS = MAX_UAV_SYSID * (MAX_UAV_SYSID - 1)
"""The most flows there can be: one per ordered pair of UAV sysids."""
MAX_EPISODES = 10_000_000
"""Bound of ``--episodes``: far above any stopping rule, below a budget that never ends."""
PRESETS_NO_FLAG = "the learners' presets are measured (docs/LEARNERS.md); experiments pass others"
"""Why the learners' parameters have no flag."""
DRIFT_NO_FLAG = "the drift trigger's margins, the same for every deployment (docs/OPERATING.md)"
"""Why the drift check's settings have no flag."""
DEFAULT_EXPLORE_S = 1.0
"""With ``--learning online --explore F > 0``, the flows are re-pushed this often so that a
fraction F of the pushes can explore."""


@dataclass(frozen=True)
class RouterConfig:
    """How the router learns and how often it acts: the router layer's settings.

    Each setting declares its flag, help and check here (:mod:`mavroute.settings`); the
    service's config carries them under the same names, and ``serve``'s flags and config
    keys are generated from them. ``params``, ``episodes``, ``seed`` and ``reward`` go to the
    learner unchanged.
    """

    sysid: int = setting(SERVICE_SYSID, flag="--sysid", check=Number(1, 255, integer=True),
                         help="the service's sysid, never a UAV")
    compid: int = setting(SERVICE_COMPID, flag="--compid", check=Number(0, 255, integer=True),
                          help="the service's component id")
    algorithm: str = setting("sarsa-lambda", flag="--algorithm",
                             choices=(*ALGORITHMS, DIJKSTRA), help="the learner of every route")
    params: object | None = setting(
        None, no_flag=PRESETS_NO_FLAG,
        help="a mavroute.rl.config.LearnerParams, or None for the learner's default")
    episodes: int | None = setting(None, flag="--episodes", metavar="N",
                                   check=Number(1, MAX_EPISODES, integer=True),
                                   help="episode budget per flow (default: the learner's "
                                        "stopping rule)")
    seed: int = setting(0, flag="--seed", check=Number(0, 2**63 - 1, integer=True),
                        help="seed of the learner")
    reward: str = setting("objective", choices=REWARDS,
                          no_flag="the paper's literal reward is for the experiments "
                                  "(mavroute experiment --reward)",
                          help="objective charges every hop; paper is eq. (13) literally")
    debounce_s: float = setting(DEFAULT_DEBOUNCE_S, flag="--debounce", metavar="S", unit="s",
                                check=Number(0, 60, low_open=True),
                                help="recompute this long after a link change")
    refresh_s: float = setting(DEFAULT_REFRESH_S, flag="--refresh", metavar="S", unit="s",
                               check=Number(0, 3600, low_open=True),
                               help="re-send the whole table this often")
    repeats: int = setting(DEFAULT_REPEATS, check=Number(0, 100, integer=True),
                           no_flag="part of the dialect's push schedule (docs/PROTOCOL.md)",
                           help="re-sends of each new update, repeat_interval_s apart, while "
                                "it is current")
    repeat_interval_s: float = setting(DEFAULT_REPEAT_INTERVAL_S, unit="s",
                                       check=Number(0, 60, low_open=True),
                                       no_flag="part of the dialect's push schedule "
                                               "(docs/PROTOCOL.md)",
                                       help="time between two re-sends of a new update")
    max_flows: int = setting(DEFAULT_MAX_FLOWS, flag="--max-flows", metavar="N",
                             check=Number(1, MAX_FLOWS, integer=True),
                             help="route at most N flows; more ROUTE_FLOW adds are refused")
    link_check_s: float | None = setting(None, unit="s", check=Number(0, 60, low_open=True),
                                         no_flag="follows --debounce",
                                         help="how often the link set is compared with the "
                                              "one routed on (None: debounce_s / 2)")
    signing_required: bool = setting(
        False, no_flag="follows --signing-key (the service sets it when it has a key)",
        help="refuse unsigned attack notices and flow changes (the codec also refuses them)")
    drift_check_s: float = setting(DEFAULT_DRIFT_CHECK_S, unit="s", check=Number(0, 3600),
                                   no_flag=DRIFT_NO_FLAG,
                                   help="0: never price the pushed paths against the "
                                        "optimum; else they are priced when the measured "
                                        "change since they last were could have moved one "
                                        "past the drift band, looked at every link check; "
                                        "the least time between two learned re-pushes with "
                                        "--learning online, and twice the prepared round")
    drift_ratio: float = setting(DEFAULT_DRIFT_RATIO, check=Number(0, 100),
                                 no_flag=DRIFT_NO_FLAG,
                                 help="see drift_min_excess_s")
    drift_min_excess_s: float = setting(DEFAULT_DRIFT_MIN_EXCESS_S, unit="s",
                                        check=Number(0, 60), no_flag=DRIFT_NO_FLAG,
                                        help="a pushed path has drifted when it costs more "
                                             "than the optimum by more than max(this, "
                                             "drift_ratio * optimum) beyond what it did when "
                                             "installed")
    learning: str = setting(
        "model", flag="--learning", choices=LEARNING_MODES,
        help="model: learn routes on the model of fixes and QUEUE_STATUS, its links priced "
             "by the hop delays UAVs measured (ROUTE_HOP_REPORT) where fresh; online: keep "
             "Q-values per (UAV, destination, next hop) learned from those measured delays, "
             "Sarsa(lambda), and push their greedy next hops in place of --algorithm's")
    explore: float = setting(0.0, flag="--explore", metavar="F", check=EXPLORE_FRACTION,
                             help="with --learning online: at most this fraction of pushes may "
                                  "send a flow over a non-greedy next hop (never a link the "
                                  "model has down, never an attacked UAV)")
    online_params: object | None = setting(
        None, no_flag=PRESETS_NO_FLAG,
        help="online only: a mavroute.rl.online.OnlineParams (None: its defaults with "
             "explore)")
    prepare: int = setting(
        DEFAULT_PREPARED_RECOVERIES, flag="--prepare", metavar="N",
        check=Number(0, MAX_UAV_SYSID, integer=True),
        help="while the swarm holds still, learn in advance the recovery from an attack on "
             "each of up to N relays of the pushed paths, so that such a notice installs it "
             "at once (the same routes as learning after it); 0 for never")

    paths: int = setting(
        DEFAULT_PATHS, flag="--paths", metavar="K", check=Number(1, MAX_PATHS, integer=True),
        help="next hops per (UAV, destination): the learner's and up to K - 1 more, each "
             "strictly closer to the destination, with split weights that move traffic off "
             "hops of larger marginal delay at each drift check (Gallager's minimum-delay "
             "routing); 1 is single-path, the paper's method")

    self_load: str = setting(
        "mm1", flag="--self-load", choices=SELF_LOAD_MODES,
        help="mm1: a recompute prices each flow on the load the flows it placed before will "
             "put on the relays (rates from ROUTE_HOP_REPORT, an M/M/1 queue's growth added "
             "to the reported queue; --learning model); off: eq. (5) on the reported queues "
             "alone, the paper's method")

    def __post_init__(self):
        check_fields(self)
        if self.explore > 0 and self.learning != "online":
            raise ValueError(f"--explore {self.explore:g} needs --learning online (the model "
                             f"mode does not explore)")
