"""A link-state baseline that knows the world only through hellos and floods (OLSR-like), sans-IO.

Neighbour sensing is :class:`sim.control.Hellos`: every UAV sends a hello every
``hello_interval_s`` with RFC 5148 jitter, over the world's control channel (late, lossy), and
drops a neighbour it has not heard for the hold time (3 intervals, RFC 3626). With each hello a
UAV floods a link-state advertisement with its queue (unfinished work, seconds); the flood
crosses the control channel once per hop, so it reaches the farthest UAV after that many
latencies, and it is lost as a whole with the probability that one of those hops loses it.

Every UAV routes by Dijkstra on the same picture: a link i-j exists while i holds j as a
hello neighbour, and costs the queue work i last advertised plus the transmission and
propagation of the link (eq. (5) with the advertised queue and the packet's own transmission).
The picture is recomputed when a neighbour set changes or an advertisement arrives. What this
simplifies: every UAV sees every other's neighbour set the instant it changes (one shared
picture), which flatters link state; the queues are as stale as the floods make them.

Control messages, counted: one per hello broadcast, and one retransmission of each
advertisement by every UAV of its origin's connected component (plain flooding; OLSR's
multipoint relays would need fewer, which we do not model).

A destroyed UAV is noticed only when its hold time runs out: until then its neighbours keep
sending to it (and the world drops those packets), as OLSR without link-layer feedback does.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import breadth_first_order

from .control import Hellos, advertisement_bytes
from .modes import RoutingMode, next_hop_table


class LinkState(RoutingMode):
    """Routes on the picture of hellos and advertisements; none before the first hello.

    Parameters
    ----------
    hello_interval_s : float
        HELLO_INTERVAL, also the period of the advertisements.
    metric : {"delay", "hops"}
        "delay": advertised queue work of the sender + transmission and propagation of the
        link; "hops": hop count.
    first_hello_s : float, optional
        When every UAV sends its first hello; default: each at a random phase (RFC 5148).
    max_jitter_s, hold_s : float, optional
        RFC 5148's MAXJITTER (default a quarter interval) and the neighbour hold time
        (default 3 intervals); see :class:`sim.control.Hellos`.

    Examples
    --------
    >>> from sim.world import FieldWorld, FixedLinks
    >>> mode = LinkState(hello_interval_s=5.0, first_hello_s=0.0, max_jitter_s=0.0)
    >>> world = FieldWorld(FixedLinks(3, [(0, 1), (1, 2)]), mode)
    >>> world.run_until(0.0)
    >>> world.mode.next_hop(0, 2, 0.0), world.mode.control_messages   # 3 hellos + 3 x 3 relays
    (1, 12)
    """

    name = "link_state"

    def __init__(self, hello_interval_s: float = 2.0, metric: str = "delay",
                 first_hello_s: float | None = None, max_jitter_s: float | None = None,
                 hold_s: float | None = None):
        super().__init__()
        if hello_interval_s <= 0:
            raise ValueError(f"hello_interval_s must be > 0, got {hello_interval_s}")
        if metric not in ("delay", "hops"):
            raise ValueError(f"metric must be 'delay' or 'hops', got {metric!r}")
        self.hello_interval_s = hello_interval_s
        self.metric = metric
        self.first_hello_s = first_hello_s
        self.max_jitter_s = max_jitter_s
        self.hold_s = hold_s
        self.hellos: Hellos | None = None
        self.table: np.ndarray | None = None
        self.advertised_work_s: np.ndarray | None = None
        self.picture_s: float | None = None
        """When the picture routed on last changed (None before the first hello)."""
        self._dirty = False

    @property
    def control_messages(self) -> int:
        if self.world is None:
            return 0
        sent = self.world.control.sent
        return sent["hello"] + sent["lsa"]

    @control_messages.setter
    def control_messages(self, value: int) -> None:
        pass  # counted by the control channel

    def attach(self, world) -> None:
        super().attach(world)
        self.advertised_work_s = np.zeros(world.n)
        self.hellos = Hellos(world, self.hello_interval_s, self.max_jitter_s, self.hold_s,
                             self.first_hello_s, on_change=self._changed,
                             on_hello=self._flood)

    def _changed(self, uav: int, now_s: float) -> None:
        self._dirty = True
        self.picture_s = now_s

    def _flood(self, uav: int, now_s: float) -> None:
        """``uav`` sent a hello: it floods its advertisement too."""
        world = self.world
        graph = csr_matrix(world.links.links.astype(np.int8))
        order, pred = breadth_first_order(graph, uav, directed=False, return_predecessors=True)
        depth = np.zeros(world.n, dtype=int)
        for node in order[1:]:
            depth[node] = depth[pred[node]] + 1
        work = world.work_s(uav)
        world.control.send("lsa", lambda t: self._advertised(uav, work, t),
                           hops=max(1, int(depth.max())), count=len(order),
                           size_bytes=advertisement_bytes(len(self.hellos.neighbours(uav))))

    def _advertised(self, uav: int, work_s: float, now_s: float) -> None:
        self.advertised_work_s[uav] = work_s
        self._changed(uav, now_s)

    def _recompute(self) -> None:
        world = self.world
        n = world.n
        hop_s = world.links.transmission_matrix_s(world.config.packet_bytes)
        held = np.zeros((n, n), dtype=bool)
        for i in range(n):
            nbrs = self.hellos.neighbours(i)
            if nbrs:
                held[i, list(nbrs)] = True
        # a held link the radio no longer has keeps its last cost guess: the zero-load one
        if self.metric == "hops":
            cost = np.where(held, 1.0, np.inf)
        else:
            tx = np.where(np.isfinite(hop_s), hop_s, self._last_hop_s())
            cost = np.where(held, self.advertised_work_s[:, None] + tx, np.inf)
        self._hop_s = np.where(np.isfinite(hop_s), hop_s, self._last_hop_s())
        self.table = next_hop_table(cost)
        self._dirty = False

    def _last_hop_s(self) -> np.ndarray:
        last = getattr(self, "_hop_s", None)
        if last is None:
            return np.full((self.world.n, self.world.n), np.inf)
        return last

    def next_hop(self, uav: int, destination: int, now_s: float) -> int | None:
        if self._dirty:
            self._recompute()
        if self.table is None:
            return None
        hop = int(self.table[uav, destination])
        return None if hop < 0 else hop
