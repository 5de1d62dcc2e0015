"""The routing MDP of Sec. III-B as a Gymnasium environment, seen from the UAV holding the packet.

:class:`RoutingEnv` (registered as ``mavroute/Routing-v0``) lets any Gymnasium agent route one
packet at a time through a swarm. It is the same MDP as :class:`~mavroute.rl.mdp.RoutingMDP`,
with two differences that make it an honest learning problem rather than a planning one:

- **Observations are local.** The agent sees the UAV holding the packet, the destination, and
  for each neighbour of the holder its distance, its queue and its distance to the
  destination (the paper's state features: distance and queue length). Positions and queues
  are what every UAV hears in telemetry; no delay matrix and no path is observed.
- **Rewards only for hops taken.** A step computes the delay T_ij of eq. (5) of the one hop
  it takes, from that link's distance and rate and the sender's current queue, and pays
  -100 T_ij (eq. (13), the objective reading) or -100 T_ij H_k (the paper's literal reading,
  the hop into the destination free). Nothing else of the delay matrix is read.

Spaces
------
``action_space`` is ``Discrete(max_degree)``: action k is "send to the holder's k-th neighbour",
neighbours sorted by index, padded to the largest degree of the swarm (or to ``max_degree``). Which slots are live
links right now is ``info["action_mask"]`` and :meth:`RoutingEnv.action_masks` (the
sb3-contrib convention for maskable agents): an ``int8`` array, 1 on a live slot, the dtype
``Discrete.sample(mask=...)`` takes, so ``env.action_space.sample(mask=env.action_masks())``
draws a live action (before the first ``reset()`` every slot is 0: there is no packet yet).
An action on a dead or padding slot takes no hop: the packet stays, the step costs
``invalid_action_reward`` and counts toward the step bound.

``observation_space`` is a :class:`gymnasium.spaces.Dict`, chosen over one flat Box because its
parts are of different kinds: the holder and the destination are categorical
(``Discrete(n)``), the neighbour indices are labels (``-1`` pads), and the features are metric.
A Dict names each part, keeps the labels out of a metric vector, and
:class:`gymnasium.wrappers.FlattenObservation` (after ``FilterObservation`` to drop the labels)
gives an agent that wants a flat Box one. Keys:

- ``"current"``, ``"destination"``: node indices, ``Discrete(n)``;
- ``"neighbours"``: the index of the node behind each action slot, ``-1`` for padding;
- ``"distance_m"``: d_ij from the holder to each neighbour (0 for padding);
- ``"queue_packets"``: each neighbour's queue eta (0 for padding);
- ``"to_destination_m"``: each neighbour's distance to the destination (0 for padding).

Options
-------
``reward`` ("objective" or "paper"), ``queues`` ("fixed": the swarm's; "random": redrawn per
episode; "load": a UAV's queue grows by ``load_packets`` with every packet it sends), an attack
injected mid-episode (``attack`` = "static" NIRM top-K by :func:`mavroute.importance.attack_targets`,
"sequential" NIRM, or "path": the relays of the route in use, i.e. the last delivered path),
and a step bound with truncation (``max_steps``, default n, as :func:`~mavroute.rl.learn_route`).
Attacked UAVs stay destroyed in later episodes; ``reset(seed=...)`` restarts everything (the
swarm intact, base queues, episode count 0) and seeds the environment's random draws (flows,
random queues). The environment's randomness never touches an agent's own.

:func:`train_tabular` runs the project's own update rules (Sarsa(lambda), Sarsa, Q-learning,
Q-routing) through this interface only, which is how the tests check that the environment is
the MDP that :func:`~mavroute.rl.learn_route` learns on.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from .. import scenario as scenario_mod
from ..channel import shannon_rate_bps
from ..delay import hop_delay_s
from ..importance import attack_targets
from ..topology import Topology
from . import sarsa_lambda
from .config import TUNED, LearnerParams
from .mdp import REWARD_SCALE, REWARDS
from .policy import epsilon_greedy
from .train import ALGORITHMS, UPDATES

ENV_ID = "mavroute/Routing-v0"
QUEUES = ("fixed", "random", "load")
ATTACKS = (None, "static", "sequential", "path")


class RoutingEnv(gym.Env):
    """One packet routed hop by hop through a UAV swarm (see the module docstring).

    Parameters
    ----------
    topology : Topology, optional
        The swarm. Default: ``scenario.generate(nodes, scenario_seed).topology()``.
    nodes, scenario_seed : int
        Size and seed of the default swarm (any N: ``max_id=None``).
    flow : (int, int), optional
        Fixed (source, destination) indices. None: a random connected pair per episode.
    reward : {"objective", "paper"}
        Eq. (13) charged on every hop, or literally (the hop into the destination free).
    queues : {"fixed", "random", "load"}
    queue_range : (int, int)
        Inclusive range of the "random" queues.
    load_packets : int
        Packets a UAV's queue grows by per packet it sends ("load").
    max_queue_packets : int
        Cap of every queue (the bound of the ``queue_packets`` observation).
    attack : {None, "static", "sequential", "path"}
    attack_k : int
        UAVs the attack destroys.
    attack_episode, attack_step : int
        The attack hits in episode ``attack_episode`` (0 = the first after ``reset(seed=...)``)
        after ``attack_step`` hops (0 = before the first).
    max_steps : int, optional
        Step bound per episode (truncation); default the number of nodes.
    invalid_action_reward : float
        Reward of an action on a dead or padding slot (no hop is taken).
    max_degree : int, optional
        Action slots (the size of ``action_space``), at least the swarm's largest degree;
        default that degree. Give environments over different swarms the same one (``n - 1``
        fits any swarm of n) so that one policy acts in all of them.

    Raises
    ------
    ValueError
        For an unknown option, a flow index out of range, or a swarm without links.

    Examples
    --------
    >>> env = RoutingEnv(nodes=10, flow=(0, 9))
    >>> obs, info = env.reset(seed=0)
    >>> int(obs["current"]), int(obs["destination"]), bool(info["action_mask"].any())
    (0, 9, True)
    """

    metadata = {"render_modes": []}

    def __init__(self, topology: Topology | None = None, nodes: int = 20,
                 scenario_seed: int = 0, flow: tuple[int, int] | None = None,
                 reward: str = "objective", queues: str = "fixed",
                 queue_range: tuple[int, int] = (1, 5), load_packets: int = 1,
                 max_queue_packets: int = 100, attack: str | None = None, attack_k: int = 1,
                 attack_episode: int = 0, attack_step: int = 1, max_steps: int | None = None,
                 invalid_action_reward: float = -1.0, max_degree: int | None = None):
        if topology is None:
            topology = scenario_mod.generate(nodes, scenario_seed, max_id=None).topology()
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {reward!r}")
        if queues not in QUEUES:
            raise ValueError(f"queues must be one of {QUEUES}, got {queues!r}")
        if attack not in ATTACKS:
            raise ValueError(f"attack must be one of {ATTACKS}, got {attack!r}")
        if attack_k < 0 or attack_episode < 0 or attack_step < 0:
            raise ValueError("attack_k, attack_episode and attack_step must be >= 0")
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if not 0 <= queue_range[0] <= queue_range[1] <= max_queue_packets:
            raise ValueError(f"queue_range {queue_range} must lie in 0..{max_queue_packets}")
        n = topology.n
        if flow is not None:
            for name, value in zip(("source", "destination"), flow):
                if not 0 <= value < n:
                    raise ValueError(f"flow {name} index {value} is outside 0..{n - 1}")
            if flow[0] == flow[1]:
                raise ValueError("flow source and destination must differ")
        self.topology = topology
        """The swarm before any attack of this environment (for the experimenter, not the agent)."""
        self.n = n
        self.flow = None if flow is None else (int(flow[0]), int(flow[1]))
        self.reward_kind = reward
        self.queues = queues
        self.queue_range = (int(queue_range[0]), int(queue_range[1]))
        self.load_packets = int(load_packets)
        self.max_queue_packets = int(max_queue_packets)
        self.attack = attack
        self.attack_k = int(attack_k)
        self.attack_episode = int(attack_episode)
        self.attack_step = int(attack_step)
        self.max_steps = int(n if max_steps is None else max_steps)
        self.invalid_action_reward = float(invalid_action_reward)

        base = topology.links
        self._neighbours = [np.flatnonzero(base[i]) for i in range(n)]
        degree = max((nb.size for nb in self._neighbours), default=0)
        if degree == 0:
            raise ValueError("the swarm has no links: there is no action to take")
        if max_degree is not None and max_degree < degree:
            raise ValueError(f"max_degree {max_degree} is below the swarm's largest degree "
                             f"{degree}")
        self.max_degree = int(degree if max_degree is None else max_degree)
        # The radio model of each link (eq. (4)), computed as topology.delay_matrix_s does, so
        # a hop's delay here equals its entry of the delay matrix bit for bit.
        distance = topology.distance_m
        self._rate_bps = shannon_rate_bps(np.where(base, distance, 1.0), topology.params.channel)
        self._base_queue = np.minimum(np.asarray(topology.queue_packets, dtype=float),
                                      self.max_queue_packets)

        far_m = float(distance.max()) or 1.0
        d = self.max_degree
        self.action_space = spaces.Discrete(d)
        self.observation_space = spaces.Dict({
            "current": spaces.Discrete(n),
            "destination": spaces.Discrete(n),
            "neighbours": spaces.Box(-1, n - 1, shape=(d,), dtype=np.int64),
            "distance_m": spaces.Box(0.0, far_m, shape=(d,), dtype=np.float32),
            "queue_packets": spaces.Box(0.0, float(self.max_queue_packets), shape=(d,),
                                        dtype=np.float32),
            "to_destination_m": spaces.Box(0.0, far_m, shape=(d,), dtype=np.float32),
        })
        self._episode = -1
        self._alive = np.ones(n, dtype=bool)
        self._queue = self._base_queue.copy()
        self._route_in_use: list[int] | None = None
        self._components: np.ndarray | None = None
        self.attacked_ids: tuple[int, ...] = ()
        """Ids this environment's attacks destroyed since the last ``reset(seed=...)``."""

    # -- episode ----------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode. ``seed`` also restarts the swarm (intact, base queues, episode 0).

        ``options={"flow": (source, destination)}`` routes that flow in this episode.
        """
        super().reset(seed=seed)
        if seed is not None or self._episode < 0:
            self._episode = -1
            self._alive[:] = True
            self._queue = self._base_queue.copy()
            self._route_in_use = None
            self._components = None
            self.attacked_ids = ()
        self._episode += 1
        if self.queues == "random":
            low, high = self.queue_range
            self._queue = self.np_random.integers(low, high + 1, size=self.n).astype(float)
        flow = (options or {}).get("flow", self.flow)
        if flow is None:
            flow = self._random_flow()
        self._source, self._destination = int(flow[0]), int(flow[1])
        if not (0 <= self._source < self.n and 0 <= self._destination < self.n):
            raise ValueError(f"flow {flow} is outside 0..{self.n - 1}")
        if self._source == self._destination:
            raise ValueError(f"flow {flow}: source and destination must differ")
        self._holder = self._source
        self._path = [self._source]
        self._steps = 0
        self._delay_s = 0.0
        self._attack_now_due = self.attack is not None and self._episode == self.attack_episode
        info_extra = self._maybe_attack()
        return self._observation(), self._info(**info_extra)

    def step(self, action):
        """Send the packet to neighbour slot ``action``; reward only for the hop taken.

        Raises RuntimeError before the first :meth:`reset` (there is no packet to send)."""
        if self._episode < 0:
            raise RuntimeError("call reset() before step(): there is no packet yet")
        action = int(action)
        mask = self.action_masks()
        self._steps += 1
        hop_delay = None
        if 0 <= action < self.max_degree and mask[action]:
            nxt = int(self._neighbours[self._holder][action])
            hop_delay = self._hop_delay_s(self._holder, nxt)
            h_k = 0.0 if (self.reward_kind == "paper" and nxt == self._destination) else 1.0
            reward = -REWARD_SCALE * hop_delay * h_k + 0.0
            if self.queues == "load":
                self._queue[self._holder] = min(self._queue[self._holder] + self.load_packets,
                                                self.max_queue_packets)
            self._holder = nxt
            self._path.append(nxt)
            self._delay_s += hop_delay
        else:
            reward = self.invalid_action_reward
        info_extra = self._maybe_attack()
        delivered = self._holder == self._destination
        lost = not self._alive[self._holder]
        stranded = not (delivered or lost) and not self.action_masks().any()
        terminated = delivered or lost or stranded
        truncated = not terminated and self._steps >= self.max_steps
        if delivered:
            self._route_in_use = list(self._path)
        return (self._observation(), float(reward), terminated, truncated,
                self._info(hop_delay_s=hop_delay, lost=lost, stranded=stranded, **info_extra))

    def action_masks(self) -> np.ndarray:
        """Which action slots are live links of the holder now: ``int8`` of length
        ``max_degree``, 1 on a live slot (the dtype of ``Discrete.sample(mask=...)``); all 0
        before the first :meth:`reset`."""
        mask = np.zeros(self.max_degree, dtype=np.int8)
        if self._episode < 0:
            return mask
        nb = self._neighbours[self._holder]
        mask[:nb.size] = self._alive[nb] & self._alive[self._holder]
        return mask

    # -- what the agent sees ----------------------------------------------------------------

    def _observation(self) -> dict:
        d = self.max_degree
        nb = self._neighbours[self._holder]
        k = nb.size
        neighbours = np.full(d, -1, dtype=np.int64)
        neighbours[:k] = nb
        distance = np.zeros(d, dtype=np.float32)
        distance[:k] = self.topology.distance_m[self._holder, nb]
        queue = np.zeros(d, dtype=np.float32)
        queue[:k] = self._queue[nb]
        to_destination = np.zeros(d, dtype=np.float32)
        to_destination[:k] = self.topology.distance_m[nb, self._destination]
        return {"current": np.int64(self._holder), "destination": np.int64(self._destination),
                "neighbours": neighbours, "distance_m": distance, "queue_packets": queue,
                "to_destination_m": to_destination}

    def _info(self, hop_delay_s=None, lost=False, stranded=False, attacked_now=()) -> dict:
        # No "episode" key: RecordEpisodeStatistics and Stable-Baselines3's Monitor own it.
        return {"action_mask": self.action_masks(), "source": self._source,
                "destination": self._destination,
                "delivered": self._holder == self._destination, "lost": bool(lost),
                "stranded": bool(stranded), "path": list(self._path),
                "delay_s": float(self._delay_s), "hop_delay_s": hop_delay_s,
                "attacked_now": tuple(attacked_now), "attacked_ids": self.attacked_ids,
                "episode_index": self._episode}

    # -- the world --------------------------------------------------------------------------

    def _hop_delay_s(self, i: int, j: int) -> float:
        """T_ij of eq. (5) for the one hop taken, with the sender's current queue."""
        return float(hop_delay_s(self.topology.distance_m[i, j], self._queue[i],
                                 self.topology.params.packet_bytes, self._rate_bps[i, j]))

    def _maybe_attack(self) -> dict:
        """Destroy the attack's targets once its episode has taken ``attack_step`` hops."""
        if not self._attack_now_due or self._steps < self.attack_step:
            return {}
        self._attack_now_due = False
        ids = self.topology.ids
        protected = {ids[self._source], ids[self._destination]}
        if self.attack == "path":
            route = self._route_in_use or []
            targets = [ids[i] for i in route[1:-1] if ids[i] not in protected][:self.attack_k]
        else:
            current = self.topology.with_attacked(self.attacked_ids)
            targets = attack_targets(current, self.attack_k, protected=protected,
                                     sequential=self.attack == "sequential")
        for node_id in targets:
            self._alive[self.topology.index(node_id)] = False
        self.attacked_ids = self.attacked_ids + tuple(targets)
        self._components = None
        return {"attacked_now": tuple(targets)}

    def _random_flow(self) -> tuple[int, int]:
        """A random (source, destination) pair of live UAVs that are connected (by links,
        not delays); the environment's own random stream draws it."""
        if self._components is None:
            live = self.topology.links & self._alive[:, None] & self._alive[None, :]
            _, labels = connected_components(csr_matrix(live), directed=False)
            self._components = np.where(self._alive, labels, -1)
        labels = self._components
        counts = np.bincount(labels[labels >= 0])
        choices = np.flatnonzero((labels >= 0) & (counts[np.maximum(labels, 0)] >= 2))
        if choices.size == 0:
            raise RuntimeError("no two live UAVs are connected: no flow to route")
        source = int(choices[self.np_random.integers(choices.size)])
        peers = np.flatnonzero((labels == labels[source]) & (np.arange(self.n) != source))
        return source, int(peers[self.np_random.integers(peers.size)])


def register() -> None:
    """Register :class:`RoutingEnv` as ``mavroute/Routing-v0`` (done when this module is imported,
    which ``mavroute.rl.RoutingEnv`` does on first use; idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=RoutingEnv)


register()


# -- the project's own learners through the environment's interface ----------------------------


def slot_row(q_values: np.ndarray, obs: dict, mask: np.ndarray) -> np.ndarray:
    """Q(current, .) over the action slots: the neighbour's value on a live slot (``mask``
    nonzero), else -inf."""
    live = np.asarray(mask, dtype=bool)
    row = np.full(live.size, -np.inf)
    nb = obs["neighbours"]
    row[live] = q_values[int(obs["current"]), nb[live]]
    return row


def train_tabular(env: gym.Env, algorithm: str = "sarsa-lambda",
                  params: LearnerParams = TUNED, episodes: int = 100, seed: int = 0,
                  env_seed: int | None = 0, q_values: np.ndarray | None = None,
                  on_episode: Callable[[float, int], None] | None = None) -> np.ndarray:
    """Train a tabular Q(holder, next hop) with one of :data:`~mavroute.rl.train.ALGORITHMS`
    through ``env``'s interface only (observations, masks, rewards), as Algorithm 1 does.

    It is :func:`mavroute.rl.train.run_episode` with the environment in place of the delay
    matrix: the same policy (22), the same update rules and the same order of calls, so the
    same seed gives the same Q-table as ``learn_route(..., episodes=episodes)``.

    Parameters
    ----------
    env : RoutingEnv (or a wrapper of it)
    algorithm : str
    params : LearnerParams
        gamma, alpha, lam, epsilon and ``traces`` (accumulating or replacing, as in
        :func:`~mavroute.rl.train.learn_route`: the kind of trace is the learner's, not the
        environment's); ``q_init`` is not read (pass ``q_values``), and there is no stopping
        rule: exactly ``episodes`` episodes run.
    episodes : int
    seed : int
        Seeds the exploration (the learner's own generator).
    env_seed : int or None
        Passed to the first ``env.reset``.
    q_values : ndarray, shape (n, n), optional
        The initial Q, updated in place. Default: 0 on every pair, the paper's initialisation
        (only pairs the environment shows as live actions are ever read).
    on_episode : callable, optional
        Called with each episode's return and steps.

    Returns
    -------
    ndarray, shape (n, n)
        The learned Q-values.
    """
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algorithm!r}; choose from {', '.join(ALGORITHMS)}")
    if params.mask_revisits:
        raise ValueError("train_tabular does not implement mask_revisits")
    n = env.observation_space["current"].n
    if q_values is None:
        q_values = np.zeros((n, n))
    update = UPDATES[algorithm]
    traces = sarsa_lambda.Traces()
    rng = np.random.default_rng(seed)
    for k in range(episodes):
        obs, info = env.reset(seed=env_seed if k == 0 else None)
        traces.clear()                                           # E = 0
        row = slot_row(q_values, obs, info["action_mask"])
        a = epsilon_greedy(row, params.epsilon, rng)             # (22)
        episode_return, steps = 0.0, 0
        while a >= 0:
            s, hop = int(obs["current"]), int(obs["neighbours"][a])
            obs, r, terminated, truncated, info = env.step(a)
            episode_return += r
            steps += 1
            if terminated:      # delivered (Q of the destination is 0), lost or stranded
                update(q_values, traces, s, hop, r, None, -1, params)
                break
            q_next = slot_row(q_values, obs, info["action_mask"])
            a_next = epsilon_greedy(q_next, params.epsilon, rng)  # (22)
            update(q_values, traces, s, hop, r, q_next, a_next, params)
            if truncated:                                        # the step bound
                break
            a = a_next
        if on_episode is not None:
            on_episode(episode_return, steps)
    return q_values


def greedy_geographic(obs: dict, mask: np.ndarray) -> int:
    """Greedy geographic forwarding, a rule with no parameters: the live slot whose neighbour
    is nearest the destination (the destination itself when it is a neighbour; lowest slot
    on ties), or -1 when no slot is live. It reads only what the environment shows the
    holder, so it is the baseline for an agent on the same observations.

    >>> greedy_geographic({"to_destination_m": np.array([300.0, 120.0, 0.0])},
    ...                   np.array([1, 1, 0], dtype=np.int8))
    1
    """
    live = np.asarray(mask, dtype=bool)
    if not live.any():
        return -1
    to_destination = np.where(live, obs["to_destination_m"], np.inf)
    return int(to_destination.argmin())


def greedy_rollout(env: gym.Env, q_values: np.ndarray, options: dict | None = None
                   ) -> list[int] | None:
    """The loop-free greedy path of ``q_values`` walked through ``env`` (one episode, no
    update): the best-valued live, unvisited neighbour, lowest index on ties, as
    :func:`mavroute.rl.policy.greedy_path` picks it. None when the walk gets stuck."""
    obs, info = env.reset(options=options)
    visited = {int(obs["current"])}
    while True:
        mask = info["action_mask"].astype(bool) & ~np.isin(obs["neighbours"], list(visited))
        row = slot_row(q_values, obs, mask)
        a = int(row.argmax())
        if row[a] == -np.inf:
            return None
        obs, _, terminated, truncated, info = env.step(a)
        visited.add(int(obs["current"]))
        if terminated or truncated:
            return info["path"] if info["delivered"] else None
