"""A link-state baseline that knows the world only through periodic hellos (OLSR-like), sans-IO.

Every ``hello_interval_s`` each UAV broadcasts a hello (neighbour sensing) and floods a
link-state advertisement with its neighbour set, the rate of each of its links and its queue
(unfinished work, seconds). Every UAV then holds the same picture of the swarm and routes by
Dijkstra on it until the next hello: between hellos the picture is stale, by up to one
interval, in its links and in its queues.

Control messages per interval, counted: one hello per live UAV, plus one retransmission of
each advertisement by every UAV of its origin's connected component (classic flooding; OLSR's
multipoint relays would need fewer, which we do not model). The flood is taken as
instantaneous: the picture is stale by the interval, not by the flood's own delay.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from .modes import RoutingMode, next_hop_table


class LinkState(RoutingMode):
    """Routes on the picture of the last hello; none before the first.

    Parameters
    ----------
    hello_interval_s : float
        Period of the hellos and advertisements.
    metric : {"delay", "hops"}
        "delay": advertised queue work of the sender + transmission and propagation of the
        link (eq. (5) with the advertised state); "hops": hop count.
    first_hello_s : float
        When the first hello goes out (0: at the start).

    Examples
    --------
    >>> from sim.world import FieldWorld, FixedLinks
    >>> world = FieldWorld(FixedLinks(3, [(0, 1), (1, 2)]), LinkState(hello_interval_s=5.0))
    >>> world.run_until(0.0)
    >>> world.mode.next_hop(0, 2, 0.0), world.mode.control_messages   # 3 hellos + 3 x 3 relays
    (1, 12)
    """

    name = "link_state"

    def __init__(self, hello_interval_s: float = 2.0, metric: str = "delay",
                 first_hello_s: float = 0.0):
        super().__init__()
        if hello_interval_s <= 0:
            raise ValueError(f"hello_interval_s must be > 0, got {hello_interval_s}")
        if metric not in ("delay", "hops"):
            raise ValueError(f"metric must be 'delay' or 'hops', got {metric!r}")
        self.hello_interval_s = hello_interval_s
        self.metric = metric
        self.first_hello_s = first_hello_s
        self.table: np.ndarray | None = None
        self.picture_s: float | None = None
        """When the picture routed on was taken (None before the first hello)."""

    def attach(self, world) -> None:
        super().attach(world)
        world.every(self.hello_interval_s, self._hello, start_s=self.first_hello_s)

    def _hello(self, now_s: float) -> None:
        world = self.world
        links = world.links
        hop_s = links.transmission_matrix_s(world.config.packet_bytes)
        if self.metric == "hops":
            cost = np.where(np.isfinite(hop_s), 1.0, np.inf)
        else:
            work = np.array([world.work_s(i) for i in range(world.n)])
            cost = work[:, None] + hop_s
        self.table = next_hop_table(cost)
        self.picture_s = now_s
        alive = [i for i in range(world.n) if i not in links.down]
        _, label = connected_components(csr_matrix(links.links.astype(np.int8)), directed=False)
        sizes = np.bincount(label)
        self.control_messages += len(alive) + int(sum(sizes[label[i]] for i in alive))

    def next_hop(self, uav: int, destination: int, now_s: float) -> int | None:
        if self.table is None:
            return None
        hop = int(self.table[uav, destination])
        return None if hop < 0 else hop
