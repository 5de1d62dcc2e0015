"""Which UAVs are linked, and what each link costs (Sec. II-A with eq. (1)-(6), (12)).

Positions plus the O_min/O_max rule give the links; an explicit link list may replace the rule.
An attacked UAV keeps its index but loses every link (row and column zeroed). The output is the
delay matrix, indexed by position in ``ids``, with ``inf`` where there is no link.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace

import networkx as nx
import numpy as np

from .channel import ChannelParams, shannon_rate_bps
from .delay import hop_delay_s


COST_MODELS = ("paper", "own_transmission")
"""How a hop prices the sender's queue (:func:`delay_matrix_s`): "paper", eq. (5) as written,
``d / c + eta l_p / R`` (an idle sender's hop costs its propagation only); "own_transmission",
``d / c + (eta + 1) l_p / R``, the queue ahead plus the packet's own transmission. l_p is the
sender's packet length (:func:`sender_packet_bytes`) and eta counts its packets."""


HYSTERESIS_AUTO = "auto"
"""``NetworkParams.link_hysteresis_m`` (``serve --link-hysteresis auto``): each link's h
follows its two ends' reported accuracy (:func:`accuracy_hysteresis_m`)."""
HYSTERESIS_PER_SIGMA = 5.0
"""With :data:`HYSTERESIS_AUTO`, a link's h is this many times the larger 1-sigma error of its
two ends' receivers (GPS_RAW_INT): a distance between two fixes with that noise wanders past
a range limit and back by more than 5 sigma about once in 10^6 looks."""


@dataclass(frozen=True, slots=True)
class NetworkParams:
    """Link rule, radio and packet parameters. The defaults are the paper's (Sec. IV-A)."""

    o_min_m: float = 30.0
    """O_min, the collision distance: closer UAVs are not linked."""
    o_max_m: float = 500.0
    """O_max, the radio range."""
    frequency_hz: float = 2.4e9
    power_w: float = 40.0
    bandwidth_hz: float = 4e6
    noise_w: float = 4e-13
    packet_bytes: int = 512
    """l_p of eq. (12) for a UAV that states none (:func:`sender_packet_bytes`); a UAV whose
    QUEUE_STATUS gives its packet length is priced with its own."""
    cost_model: str = "paper"
    """One of :data:`COST_MODELS`. The service's default is "own_transmission"
    (``ServiceConfig.cost_model``)."""
    link_hysteresis_m: float | str = 0.0
    """h of :func:`hysteretic_links`: a link that has a history appears within
    [O_min + h, O_max - h] and goes outside [O_min - h, O_max + h]. Only a link rule that
    remembers the last links uses it (the service's node table); a snapshot
    (:func:`build_topology`) has no history and follows the rule as written.
    :data:`HYSTERESIS_AUTO`: each link's own h from its ends' accuracy
    (:func:`accuracy_hysteresis_m`)."""

    def __post_init__(self):
        h = self.link_hysteresis_m
        if h == HYSTERESIS_AUTO:
            pass
        elif isinstance(h, str) or not h >= 0 or \
                (h > 0 and 2 * h >= self.o_max_m - self.o_min_m):
            raise ValueError(f"link_hysteresis_m must be {HYSTERESIS_AUTO!r}, or >= 0 and under "
                             f"half of O_max - O_min, got {self.link_hysteresis_m!r}")
        if self.cost_model not in COST_MODELS:
            raise ValueError(f"cost_model must be one of {', '.join(COST_MODELS)}, "
                             f"got {self.cost_model!r}")

    @property
    def channel(self) -> ChannelParams:
        """The radio part, for :mod:`mavroute.channel`."""
        return ChannelParams(self.frequency_hz, self.power_w, self.bandwidth_hz, self.noise_w)


def distance_matrix_m(positions_m: np.ndarray) -> np.ndarray:
    """Pairwise 3D Euclidean distances d_ij of an (n, 3) array of ENU positions."""
    p = np.asarray(positions_m, dtype=float)
    diff = p[:, None, :] - p[None, :, :]
    return np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))


def _within(distance_m, o_min_m: float, o_max_m: float):
    """O_min <= d <= O_max, for a distance or an array of them (elementwise)."""
    return (distance_m >= o_min_m) & (distance_m <= o_max_m)


def geometric_links(distance_m: np.ndarray, o_min_m: float, o_max_m: float) -> np.ndarray:
    """The link rule of Sec. II-A: e_ij = 1 when O_min <= d_ij <= O_max. No self-links."""
    links = _within(distance_m, o_min_m, o_max_m)
    np.fill_diagonal(links, False)
    return links


def max_auto_hysteresis_m(params: NetworkParams) -> float:
    """The largest h :func:`accuracy_hysteresis_m` gives: a quarter of O_max - O_min (a
    receiver that coarse gets no more, so the band stays open)."""
    return (params.o_max_m - params.o_min_m) / 4


def accuracy_hysteresis_m(params: NetworkParams, sigma_m) -> float | np.ndarray:
    """h of each pair of UAVs whose receivers report the 1-sigma errors ``sigma_m`` (metres,
    0 where a UAV reports none): ``params.link_hysteresis_m`` when it is a number, else
    (:data:`HYSTERESIS_AUTO`) :data:`HYSTERESIS_PER_SIGMA` times the larger sigma of the
    pair, at most :func:`max_auto_hysteresis_m` (0 when neither end reports one). An (n, n)
    array for an (n,) ``sigma_m``, a float for a pair ``(a, b)`` given as a 2-tuple.

    Examples
    --------
    >>> auto = NetworkParams(link_hysteresis_m="auto")
    >>> accuracy_hysteresis_m(auto, np.array([0.0, 1.0, 0.05])).tolist()
    [[0.0, 5.0, 0.25], [5.0, 5.0, 5.0], [0.25, 5.0, 0.25]]
    >>> accuracy_hysteresis_m(auto, (0.0, 0.0)), accuracy_hysteresis_m(auto, (100.0, 0.0))
    (0.0, 117.5)
    >>> accuracy_hysteresis_m(NetworkParams(link_hysteresis_m=3.0), (1.0, 2.0))
    3.0
    """
    h = params.link_hysteresis_m
    if h != HYSTERESIS_AUTO:
        return float(h)
    cap = max_auto_hysteresis_m(params)
    if isinstance(sigma_m, tuple):
        return min(HYSTERESIS_PER_SIGMA * max(sigma_m), cap)
    s = np.asarray(sigma_m, dtype=float)
    return np.minimum(HYSTERESIS_PER_SIGMA * np.maximum.outer(s, s), cap)


def hysteretic_links(distance_m: np.ndarray, held: np.ndarray, known: np.ndarray,
                     o_min_m: float, o_max_m: float, h_m) -> np.ndarray:
    """The link rule of Sec. II-A with hysteresis ``h_m`` at both range limits (one h for
    every pair, or an (n, n) array of each pair's).

    A pair linked before (``held``) stays linked while O_min - h <= d <= O_max + h; a pair not
    linked before is linked once O_min + h <= d <= O_max - h; a pair with no history
    (``known`` False: a UAV that was not in the last link set) follows the rule as written.
    So a distance that wanders within +-h of a limit (GPS noise) does not make the link come
    and go. ``held`` and ``known`` are (n, n) bool over the same nodes as ``distance_m``.

    Examples
    --------
    >>> d = np.array([[0.0, 503.0], [503.0, 0.0]])
    >>> yes, no = np.ones((2, 2), bool), np.zeros((2, 2), bool)
    >>> [bool(hysteretic_links(d, held, yes, 30.0, 500.0, 5.0)[0, 1]) for held in (yes, no)]
    [True, False]
    >>> bool(hysteretic_links(d, yes, no, 30.0, 500.0, 5.0)[0, 1])  # no history: the rule
    False
    """
    plain = geometric_links(distance_m, o_min_m, o_max_m)
    if not np.any(np.asarray(h_m) > 0) or not known.any():
        return plain
    keep = _within(distance_m, o_min_m - h_m, o_max_m + h_m)
    appear = _within(distance_m, o_min_m + h_m, o_max_m - h_m)
    links = np.where(known, np.where(held, keep, appear), plain)
    np.fill_diagonal(links, False)
    return links


def linked(distance_m: float, params: NetworkParams, sigma_m: tuple[float, float] = (0.0, 0.0)
           ) -> bool:
    """The link rule of Sec. II-A for one pair of distinct UAVs ``distance_m`` apart: the
    scalar form of :func:`geometric_links`, for a check that must not build a matrix. With a
    hysteresis h (:func:`accuracy_hysteresis_m` of the two ends' 1-sigma ``sigma_m``), a pair
    may be linked from O_min - h to O_max + h (a held link of :func:`hysteretic_links`).

    Examples
    --------
    >>> [linked(d, NetworkParams()) for d in (29.9, 30.0, 500.0, 500.1)]
    [False, True, True, False]
    >>> linked(503.0, NetworkParams(link_hysteresis_m=5.0))
    True
    >>> [linked(503.0, NetworkParams(link_hysteresis_m="auto"), s) for s in ((0, 0), (1, 0))]
    [False, True]
    """
    h = accuracy_hysteresis_m(params, tuple(sigma_m))
    return bool(_within(distance_m, params.o_min_m - h, params.o_max_m + h))


def clear_attacked(matrix: np.ndarray, indices, value=False) -> np.ndarray:
    """Cut every link of the nodes at ``indices``: set their rows and columns to ``value``.

    The one attacked mask (Sec. II-A: a destroyed UAV keeps its index, loses every link).
    Use ``value=False`` on a link matrix and ``value=np.inf`` on a delay matrix. Works in
    place and returns ``matrix``.

    Examples
    --------
    >>> m = np.ones((3, 3), dtype=bool)
    >>> clear_attacked(m, [1]).astype(int).tolist()
    [[1, 0, 1], [0, 0, 0], [1, 0, 1]]
    """
    idx = list(indices)
    if idx:
        matrix[idx, :] = value
        matrix[:, idx] = value
    return matrix


def sender_packet_bytes(reported: int, params: NetworkParams) -> int:
    """l_p of a sender whose QUEUE_STATUS gives ``reported`` bytes: that, or the model's
    ``params.packet_bytes`` when it gives 0 ("not given"). Its eta counts packets of this
    size, and its own packet's transmission is one of them.

    >>> sender_packet_bytes(51_200, NetworkParams()), sender_packet_bytes(0, NetworkParams())
    (51200, 512)
    """
    return int(reported) if reported else params.packet_bytes


def queue_work_s(queued_packets: int, queued_work_us: int) -> float:
    """A QUEUE_STATUS's queue as airtime in seconds: ``queued_work_us``, or nan ("not
    given") when it is 0 while packets are queued; an empty queue is 0 s.

    >>> queue_work_s(4, 24_000), queue_work_s(0, 0), queue_work_s(4, 0)
    (0.024, 0.0, nan)
    """
    if queued_work_us > 0 or queued_packets == 0:
        return queued_work_us / 1e6
    return math.nan


def delay_matrix_s(distance_m, links, queue_packets, params: NetworkParams,
                   packet_bytes=None, queue_work_s=None) -> np.ndarray:
    """Per-hop delay T_ij of eq. (5) for every linked pair; ``inf`` elsewhere.

    Row i is the sender, so its queue ``queue_packets[i]`` of its own packets of
    ``packet_bytes[i]`` bytes (eq. (12); None: ``params.packet_bytes`` for every sender) sets
    the row's queue term; with ``params.cost_model == "own_transmission"`` the packet itself
    counts as one more of them. Under that model a sender that gave its queue as airtime
    (``queue_work_s[i]`` finite; None or nan: not given) has that as the row's queue term
    instead: the packets ahead leave at the rates of their own hops, not at this link's,
    so the wait is the same whichever hop the packet takes (what link state advertises).

    >>> d, on = np.array([[0.0, 300.0], [300.0, 0.0]]), ~np.eye(2, dtype=bool)
    >>> t = delay_matrix_s(d, on, [0, 0], NetworkParams(cost_model="own_transmission"),
    ...                    packet_bytes=[51_200, 512])
    >>> round(float(t[0, 1] / t[1, 0]))   # an idle sender of 100x larger packets
    98
    """
    d = np.where(links, distance_m, 1.0)  # any positive stand-in; masked below
    rate_bps = shannon_rate_bps(d, params.channel)
    eta = np.asarray(queue_packets, dtype=float)[:, None]
    if params.cost_model == "own_transmission":
        eta = eta + 1.0
    lp = params.packet_bytes if packet_bytes is None else \
        np.asarray(packet_bytes, dtype=float)[:, None]
    delay = hop_delay_s(d, eta, lp, rate_bps)
    if queue_work_s is not None and params.cost_model == "own_transmission":
        work = np.asarray(queue_work_s, dtype=float)[:, None]
        given = np.isfinite(work)
        if given.any():
            own = hop_delay_s(d, 1.0, lp, rate_bps)
            delay = np.where(given, own + np.where(given, work, 0.0), delay)
    return np.where(links, delay, np.inf)


@dataclass(frozen=True, eq=False)
class Topology:
    """A swarm snapshot: node ids, positions, queues, links and the attacked set.

    Build one with :func:`build_topology`. Index ``i`` of every array is node ``ids[i]``.
    ``links`` and ``delay_s`` are derived from the other fields; ``distance_m`` too, unless
    the caller already has it (it must then be the distance matrix of ``positions_m``).
    """

    ids: tuple[int, ...]
    positions_m: np.ndarray
    queue_packets: np.ndarray
    params: NetworkParams
    base_links: np.ndarray
    """(n, n) bool, symmetric: the links before any attack."""
    attacked: frozenset[int] = frozenset()
    distance_m: np.ndarray | None = field(default=None, repr=False)
    """(n, n) float: d_ij in metres."""
    packet_bytes: np.ndarray | None = field(default=None, repr=False)
    """(n,) l_p of each node, the packets its ``queue_packets`` counts (None: every node's is
    ``params.packet_bytes``)."""
    links: np.ndarray = field(init=False, repr=False)
    """(n, n) bool: ``base_links`` with the rows and columns of attacked nodes cleared."""
    delay_s: np.ndarray = field(init=False, repr=False)
    """(n, n) float: T_ij in seconds, ``inf`` where there is no link."""
    _index: dict[int, int] = field(init=False, repr=False)

    def __post_init__(self):
        index = {node: i for i, node in enumerate(self.ids)}
        unknown = self.attacked - index.keys()
        if unknown:
            raise KeyError(f"unknown node id(s) {sorted(unknown)}")
        distance = self.distance_m
        if distance is None:
            distance = distance_matrix_m(self.positions_m)
        links = clear_attacked(self.base_links.copy(), (index[a] for a in self.attacked))
        for name, value in (("_index", index), ("distance_m", distance), ("links", links),
                            ("delay_s", delay_matrix_s(distance, links, self.queue_packets,
                                                       self.params, self.packet_bytes))):
            object.__setattr__(self, name, value)

    @property
    def n(self) -> int:
        return len(self.ids)

    def index(self, node_id: int) -> int:
        """Index of ``node_id``. Raises KeyError naming the id when it is unknown."""
        try:
            return self._index[node_id]
        except KeyError:
            raise KeyError(f"unknown node id {node_id}") from None

    def indices(self, node_ids: Iterable[int]) -> list[int]:
        return [self.index(i) for i in node_ids]

    def node_ids(self, indices: Iterable[int]) -> list[int]:
        return [self.ids[int(i)] for i in indices]

    def with_attacked(self, attacked: Iterable[int]) -> "Topology":
        """The same swarm with ``attacked`` (ids) destroyed on top of those already attacked."""
        return replace(self, attacked=self.attacked | frozenset(attacked))

    def graph(self) -> nx.Graph:
        """An undirected networkx view. Nodes are ids; edges carry ``distance_m``.

        Attacked nodes are present but isolated, as in Sec. II-A.
        """
        g = nx.Graph()
        g.add_nodes_from(self.ids)
        rows, cols = np.nonzero(np.triu(self.links, 1))
        g.add_edges_from(
            (self.ids[i], self.ids[j], {"distance_m": float(self.distance_m[i, j])})
            for i, j in zip(rows.tolist(), cols.tolist())
        )
        return g


def build_topology(
    ids: Sequence[int],
    positions_m,
    queue_packets,
    params: NetworkParams = NetworkParams(),
    links: Iterable[tuple[int, int]] | None = None,
    attacked: Iterable[int] = (),
) -> Topology:
    """Assemble a :class:`Topology` and its delay matrix.

    Parameters
    ----------
    ids : sequence of int
        Unique node ids (MAVLink sysids).
    positions_m : array-like, shape (n, 3)
        Local ENU positions in metres.
    queue_packets : array-like, shape (n,)
        eta of each node.
    params : NetworkParams
    links : iterable of (id, id), optional
        Explicit undirected links that replace the O_min/O_max rule.
    attacked : iterable of int
        Ids destroyed from the start.

    Raises
    ------
    ValueError
        On duplicate ids, shape mismatches, or a link or attacked id that names no node.

    Examples
    --------
    >>> topo = build_topology([1, 2, 3], [[0, 0, 0], [100, 0, 0], [700, 0, 0]], [1, 1, 1])
    >>> int(topo.links.sum()) // 2   # only 1-2 lies within [30, 500] m
    1
    >>> topo.with_attacked([2]).links.any()
    np.False_
    """
    ids = tuple(int(i) for i in ids)
    index = {node: i for i, node in enumerate(ids)}
    if len(index) != len(ids):
        raise ValueError("duplicate node id")
    pos = np.asarray(positions_m, dtype=float).reshape(len(ids), 3)
    queue = np.asarray(queue_packets, dtype=float).reshape(len(ids))
    distance = distance_matrix_m(pos)
    if links is None:
        base = geometric_links(distance, params.o_min_m, params.o_max_m)
    else:
        base = np.zeros((len(ids), len(ids)), dtype=bool)
        for a, b in links:
            if a not in index or b not in index:
                raise ValueError(f"link [{a}, {b}] names an unknown node")
            if a != b:
                base[index[a], index[b]] = base[index[b], index[a]] = True
    attacked = frozenset(int(a) for a in attacked)
    unknown = attacked - index.keys()
    if unknown:
        raise ValueError(f"attacked id(s) {sorted(unknown)} name no node")
    return Topology(ids, pos, queue, params, base, attacked, distance)
