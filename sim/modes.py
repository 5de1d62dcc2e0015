"""Who picks the next hop in the field world: the :class:`RoutingMode` interface, sans-IO.

A mode is attached to one :class:`sim.world.FieldWorld` and asked, each time a packet reaches a
UAV, for that UAV's next hop. It hears what the UAVs could measure: every hop (queue time,
transmission and propagation, or its loss), every delivery, every position fix the ground
station receives. It counts the control messages it would need on the air
(:attr:`RoutingMode.control_messages`), so modes can be compared on their information cost.

Modes here and beside this module:

- :class:`ShortestPath`: static shortest paths on the links at attach time (hop count, or the
  zero-load delay), never updated; Boyan and Littman's baseline;
- :class:`sim.qrouting.QRouting`: Boyan-Littman Q-routing, distributed in the UAVs;
- :class:`sim.linkstate.LinkState`: OLSR-like, routes on the picture its periodic hellos give.

A mode that asks an external service for next hops (the service's model-based or online mode)
implements the same four methods: :meth:`~RoutingMode.next_hop` reads the tables the service
pushed (e.g. :class:`sim.routes.RouteTable` per UAV), :meth:`~RoutingMode.on_hop` turns each
:class:`~sim.world.HopRecord` into a ROUTE_HOP_REPORT (:mod:`sim.hop_report`) and
:meth:`~RoutingMode.on_fix` into a GLOBAL_POSITION_INT for the service.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra


class RoutingMode:
    """The interface of a routing mode; the hooks do nothing by default."""

    name = "mode"

    def __init__(self) -> None:
        self.control_messages = 0
        """Control messages this mode put on the air so far (not data packets)."""
        self.world = None

    @property
    def control_bytes(self) -> int:
        """Bytes of :attr:`control_messages` on the air so far; by default what the world's
        control channel billed (:attr:`sim.control.ControlChannel.bytes`)."""
        return 0 if self.world is None else self.world.control.total_bytes

    def attach(self, world) -> None:
        """Called once by the world it runs in (schedule periodic work with ``world.every``)."""
        self.world = world

    def next_hop(self, uav: int, destination: int, now_s: float) -> int | None:
        """The neighbour ``uav`` sends a packet for ``destination`` to; None: no route."""
        raise NotImplementedError

    def provisional_hop(self, uav: int, destination: int, now_s: float) -> int | None:
        """The hop a packet joining ``uav``'s queue is priced at when the hop is chosen at the
        head (``decide_at="head"``); a mode that splits traffic answers without counting it
        as a pick. Default: :meth:`next_hop`."""
        return self.next_hop(uav, destination, now_s)

    def on_hop(self, hop, now_s: float) -> None:
        """A hop ended (received by ``hop.next_hop``, or lost): what ``hop.uav`` measured."""

    def on_delivered(self, packet, now_s: float) -> None:
        """``packet`` reached its destination."""

    def on_fix(self, fix, now_s: float) -> None:
        """The ground station received a position fix (noisy, late)."""


def next_hop_table(cost: np.ndarray) -> np.ndarray:
    """table[i, d]: the first hop of a least-cost path from i to d (-1 if none or i == d).

    ``cost`` is (n, n) with ``inf`` where there is no link. One Dijkstra per destination on the
    reversed graph: the predecessor of i towards d is i's next hop.

    Examples
    --------
    >>> inf = np.inf
    >>> next_hop_table(np.array([[inf, 1, 5], [1, inf, 1], [5, 1, inf]])).tolist()
    [[-1, 1, 1], [0, -1, 2], [1, 1, -1]]
    """
    finite = np.isfinite(cost)
    rows, cols = np.nonzero(finite)
    graph_t = csr_matrix((cost[rows, cols], (cols, rows)), shape=cost.shape)
    _, pred = dijkstra(graph_t, directed=True, return_predecessors=True)
    table = pred.T.astype(int)  # pred[d, i] = the node after i on i's way to d
    table[table < 0] = -1
    return table


class ShortestPath(RoutingMode):
    """Static shortest-path routing on the links the world has when it attaches this mode.

    Parameters
    ----------
    metric : {"hops", "delay"}
        "hops": hop count (Boyan and Littman's shortest path); "delay": the zero-load delay
        (transmission + propagation of each hop, queues empty).

    It sends no control messages: the tables are given, as in a static configuration.
    """

    name = "shortest_path"

    def __init__(self, metric: str = "hops"):
        super().__init__()
        if metric not in ("hops", "delay"):
            raise ValueError(f"metric must be 'hops' or 'delay', got {metric!r}")
        self.metric = metric
        self.table: np.ndarray | None = None

    def attach(self, world) -> None:
        super().attach(world)
        cost = world.links.transmission_matrix_s(world.config.packet_bytes)
        if self.metric == "hops":
            cost = np.where(np.isfinite(cost), 1.0, np.inf)
        self.table = next_hop_table(cost)

    def next_hop(self, uav: int, destination: int, now_s: float) -> int | None:
        hop = int(self.table[uav, destination])
        return None if hop < 0 else hop
