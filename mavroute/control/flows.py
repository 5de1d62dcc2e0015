"""The flow registry: which (source, destination) pairs are routed.

A flow's path is not stored here: it is what the next-hop table of its destination gives its
source (:meth:`mavroute.control.tables.NextHopTables.path`), so it cannot disagree with what
the UAVs were sent.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field

from ..ids import MAX_UAV_SYSID, is_uav_sysid
from ..optimum import optimality_gap
from .tables import NextHopTables

logger = logging.getLogger("mavroute.control.router")

DEFAULT_MAX_FLOWS = 128

Flow = tuple[int, int]
"""(source sysid, destination sysid)."""


@dataclass(eq=False)
class FlowState:
    """A flow and its current route (sysids)."""

    source: int
    destination: int
    tables: NextHopTables = field(repr=False)
    delay_s: float = math.inf
    """End-to-end delay of :attr:`path` when it was installed (eq. (6))."""
    optimal_delay_s: float = math.inf
    """Dijkstra's delay at that recompute (``inf`` until measured or when unreachable)."""
    computed: bool = False
    """False until the first recompute that included this flow has been installed."""

    @property
    def key(self) -> Flow:
        return (self.source, self.destination)

    @property
    def path(self) -> list[int] | None:
        """The path the pushed next hops give the source; None when unreachable or not yet
        computed."""
        return self.tables.path(self.source, self.destination)

    @property
    def reachable(self) -> bool:
        return self.path is not None

    @property
    def gap(self) -> float:
        """Optimality gap of the current path against Dijkstra (0.0 is optimal)."""
        if self.path is None:
            return 0.0 if math.isinf(self.optimal_delay_s) else math.inf
        return optimality_gap(self.delay_s, self.optimal_delay_s)


class FlowRegistry:
    """The routed flows, in the order they were added, at most ``max_flows`` of them.

    Parameters
    ----------
    own_sysid : int
        The service's sysid: never a flow's end.
    tables : NextHopTables
        Where each flow's path is read from.
    max_flows : int
        More are refused (a ROUTE_FLOW flood cannot grow the work).

    Attributes
    ----------
    flows : dict
        (source, destination) -> :class:`FlowState`, in the order they were added.
    """

    def __init__(self, own_sysid: int, tables: NextHopTables,
                 max_flows: int = DEFAULT_MAX_FLOWS):
        self.own_sysid = own_sysid
        self.tables = tables
        self.max_flows = max_flows
        self.flows: dict[Flow, FlowState] = {}

    def __len__(self) -> int:
        return len(self.flows)

    def __iter__(self) -> Iterator[FlowState]:
        return iter(self.flows.values())

    def to(self, destination: int) -> list[FlowState]:
        """The flows towards ``destination``, in order."""
        return [f for f in self.flows.values() if f.destination == destination]

    def check(self, source: int, destination: int) -> None:
        """Raise ValueError naming the problem when source -> destination cannot be a flow."""
        for name, node in (("source", source), ("destination", destination)):
            if not is_uav_sysid(node, self.own_sysid):
                raise ValueError(f"flow {source}:{destination}: {name} {node} is not a UAV "
                                 f"sysid (1..{MAX_UAV_SYSID}, not the service's {self.own_sysid})")
        if source == destination:
            raise ValueError(f"flow {source}:{destination}: source and destination are equal")

    def add(self, source: int, destination: int) -> bool:
        """Register source -> destination; False when it exists already.

        Raises ValueError for an invalid flow and when ``max_flows`` flows are routed already.
        """
        self.check(source, destination)
        key = (source, destination)
        if key in self.flows:
            return False
        if len(self.flows) >= self.max_flows:
            raise ValueError(f"flow {source}:{destination}: {len(self.flows)} flows are routed "
                             f"already, the most allowed (--max-flows)")
        self.flows[key] = FlowState(source, destination, self.tables)
        logger.info("flow %d->%d added", source, destination)
        return True

    def remove(self, source: int, destination: int) -> bool:
        """Forget source -> destination (and the table entries only it used); False when there
        was no such flow."""
        flow = self.flows.pop((source, destination), None)
        if flow is None:
            return False
        logger.info("flow %d->%d removed", source, destination)
        remaining = self.to(destination)
        if not remaining:
            self.tables.drop(destination)
        else:
            self.tables.keep(destination, [f.source for f in remaining])
        return True
