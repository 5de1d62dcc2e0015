"""Boyan-Littman Q-routing, run distributed in the simulated UAVs (no service), sans-IO.

J. A. Boyan and M. L. Littman, "Packet routing in dynamically changing networks: a
reinforcement learning approach", NIPS 6, 1994 (the 1993 technical report before it). Each UAV
``x`` keeps ``Q_x(d, y)``: its estimate of the time a packet for ``d`` takes to be delivered
if ``x`` sends it to its neighbour ``y``, the time it waits in ``x``'s queue included.

- Routing: ``x`` sends to the neighbour of least ``Q_x(d, y)`` (greedy, as published).
- Learning: on receiving the packet, ``y`` sends back its own estimate of the rest of the trip,
  ``t = min_z Q_y(d, z)`` (0 when ``y`` is ``d``). With ``q`` the time the packet spent in
  ``x``'s queue and ``s`` its transmission (and propagation) time, ``x`` updates

      Q_x(d, y) <- Q_x(d, y) + eta (q + s + t - Q_x(d, y))

  with ``eta = 0.5``, the value "usually" used in the paper.

Each reply ``t`` is one control message (counted); it crosses the world's control channel
(:mod:`sim.control`: late, and lost with its probability), and ``x`` updates when it arrives.
A packet lost on the hop gets no reply, so ``x`` learns nothing from it: Q-routing as
published sees delay, not loss.

Neighbours: with ``hello_interval_s`` set, each UAV knows its neighbours from hellos
(:class:`sim.control.Hellos`: RFC 5148 jitter, lost after a hold time of 3 intervals), as
link state does, and the hellos are counted; with None it reads the radio's true neighbour set
at no cost (Boyan and Littman's fixed network, where nothing appears or dies).

What is ours: the initial ``Q`` and the tie-break (lowest index). By default every estimate
starts at ``initial_q_s`` = 0, which is optimistic, so every neighbour is tried before one is
preferred (the paper does not fix the initial values). ``initial="zero_load"`` starts instead
from the zero-load delay of each choice (the hop's own time plus the neighbour's shortest
zero-load delay to ``d``), so the first routes are the static shortest paths and learning only
has to find what load changes: the analogue of the project's hop-bound initial Q.
"""

from __future__ import annotations

import math

from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from .control import Q_REPLY_BYTES
from .modes import RoutingMode


@dataclass(frozen=True, slots=True)
class QRoutingConfig:
    """Hyperparameters. ``learning_rate`` is the paper's; ``initial_q_s`` is ours."""

    learning_rate: float = 0.5
    """eta of the update (Boyan and Littman: "usually 0.5")."""
    initial_q_s: float = 0.0
    """Q_x(d, y) before any experience, in seconds, when ``initial`` is "constant"."""
    initial: str = "constant"
    """"constant" (``initial_q_s`` everywhere) or "zero_load" (module docstring)."""

    def __post_init__(self):
        if self.initial not in ("constant", "zero_load"):
            raise ValueError(f"initial must be 'constant' or 'zero_load', got {self.initial!r}")
        if not 0 < self.learning_rate <= 1:
            raise ValueError(f"learning_rate must be in (0, 1], got {self.learning_rate}")
        if self.initial_q_s < 0:
            raise ValueError(f"initial_q_s must be >= 0, got {self.initial_q_s}")


class QRouting(RoutingMode):
    """Distributed Q-routing: one table ``Q_x`` per UAV, learnt from its neighbours' replies.

    ``q_s[x, d, y]`` is ``Q_x(d, y)`` (only entries where ``y`` is a neighbour of ``x`` are
    read).

    Examples
    --------
    >>> from sim.world import FieldWorld, FixedLinks
    >>> world = FieldWorld(FixedLinks(3, [(0, 1), (1, 2)]), QRouting())
    >>> for k in range(20):
    ...     world.send(0, 2, at_s=10.0 * k)
    >>> world.run_until(300.0)
    >>> round(float(world.mode.q_s[0, 2, 1]), 3)   # 1 s at 0, 1 s at 1, queues empty
    2.0
    >>> world.mode.greedy_path(0, 2)
    [0, 1, 2]
    """

    name = "q_routing"

    def __init__(self, config: QRoutingConfig = QRoutingConfig(),
                 hello_interval_s: float | None = None):
        super().__init__()
        self.config = config
        self.hello_interval_s = hello_interval_s
        self.hellos = None
        self.q_s: np.ndarray | None = None

    @property
    def control_messages(self) -> int:
        if self.world is None:
            return 0
        sent = self.world.control.sent
        return sent["q_reply"] + sent["hello"]

    @control_messages.setter
    def control_messages(self, value: int) -> None:
        pass  # counted by the control channel

    def attach(self, world) -> None:
        super().attach(world)
        n = world.n
        if self.hello_interval_s is not None:
            from .control import Hellos

            self.hellos = Hellos(world, self.hello_interval_s)
        if self.config.initial == "constant":
            self.q_s = np.full((n, n, n), self.config.initial_q_s)
            return
        hop_s = world.links.transmission_matrix_s(world.config.packet_bytes)
        finite = np.isfinite(hop_s)
        rows, cols = np.nonzero(finite)
        rest_s = dijkstra(csr_matrix((hop_s[rows, cols], (rows, cols)), shape=hop_s.shape))
        # q_s[x, d, y] = hop_s[x, y] + rest_s[y, d]
        self.q_s = hop_s[:, None, :] + rest_s.T[None, :, :]

    def estimate_s(self, uav: int, destination: int) -> float:
        """``min_z Q_uav(destination, z)``: what ``uav`` replies (0 at the destination)."""
        if uav == destination:
            return 0.0
        nbrs = self.neighbours(uav)
        if not nbrs:
            return float(self.q_s[uav, destination].max())
        return float(self.q_s[uav, destination, list(nbrs)].min())

    def neighbours(self, uav: int) -> tuple[int, ...]:
        """Who ``uav`` believes it can send to: its held hello neighbours, or the radio's."""
        if self.hellos is not None:
            return self.hellos.neighbours(uav)
        return self.world.neighbours(uav)

    def next_hop(self, uav: int, destination: int, now_s: float) -> int | None:
        nbrs = self.neighbours(uav)
        if not nbrs:
            return None
        row = self.q_s[uav, destination]
        return min(nbrs, key=row.__getitem__)

    def on_hop(self, hop, now_s: float) -> None:
        if hop.lost:
            return
        x, y, d = hop.uav, hop.next_hop, hop.destination
        sample = hop.queue_s + hop.transmission_s + hop.propagation_s + self.estimate_s(y, d)
        self.world.control.send("q_reply", lambda t: self._update(x, d, y, sample),
                                size_bytes=Q_REPLY_BYTES)

    def _update(self, x: int, d: int, y: int, sample_s: float) -> None:
        """y's reply reached x: Q_x(d, y) moves towards ``sample_s`` (or starts there, where
        the zero-load start had no link to y)."""
        if not math.isfinite(self.q_s[x, d, y]):
            self.q_s[x, d, y] = sample_s
            return
        self.q_s[x, d, y] += self.config.learning_rate * (sample_s - self.q_s[x, d, y])

    def greedy_path(self, source: int, destination: int, max_hops: int = 64) -> list[int] | None:
        """The path the current tables give (None if it loops or dead-ends within max_hops)."""
        path = [source]
        while path[-1] != destination:
            hop = self.next_hop(path[-1], destination, 0.0)
            if hop is None or hop in path or len(path) > max_hops:
                return None
            path.append(hop)
        return path
