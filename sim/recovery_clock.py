"""How long recovery takes: from the attack notice to the recovered next hops at the UAVs.

A flow is *hit* when the chain of next hops its UAVs held at notice time crosses an attacked
UAV. It is *recovered* once the chain from its source reaches the destination and avoids
every attacked UAV, and every UAV of the original path that is still on it holds a recovered
entry: one that arrived after the notice with flag RECOVERED or a route_version newer than
the source held at notice time. A UAV that joins the path may keep an older entry: that is
how the service splices a recovered route onto another flow's route to the same destination
(its "junction"), and the entry is then not re-sent. The recovery time is the arrival of the
last recovered entry on the path, so it does not depend on when anyone looked.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass

from mavroute.link.events import route_version_older

from .routes import RouteEntry, RouteTable, follow_tables


@dataclass
class FlowRecovery:
    """Recovery of one flow after one attack."""

    flow: tuple[int, int]
    hit: bool
    original_path: list[int] | None
    """The chain held at notice time (None when it did not reach the destination)."""
    version_at_notice: int | None
    recovered_path: list[int] | None = None
    recovered_s: float | None = None
    """Monotonic arrival time of the last recovered entry on ``recovered_path``."""
    unreachable_s: float | None = None
    """Arrival time of a post-notice entry at the source saying there is no route left."""

    def latency_s(self, notice_sent_s: float) -> float | None:
        return None if self.recovered_s is None else self.recovered_s - notice_sent_s


class RecoveryClock:
    """Watch the UAVs' tables after an attack notice and time each hit flow's recovery.

    Parameters
    ----------
    notice_sent_s : float
        Monotonic time the first attack notice was sent.
    attacked : collection of int
        The UAVs the notices name.
    flows : iterable of (source, destination)
    tables : mapping sysid -> RouteTable
        The UAVs' tables at notice time (read, not copied: call :meth:`update` as they change).
    """

    def __init__(self, notice_sent_s: float, attacked: Collection[int],
                 flows: Iterable[tuple[int, int]], tables: Mapping[int, RouteTable]):
        self.notice_sent_s = notice_sent_s
        self.attacked = frozenset(attacked)
        self.flows: dict[tuple[int, int], FlowRecovery] = {}
        for source, destination in flows:
            chain = follow_tables(tables, source, destination)
            entry = _entry(tables, source, destination)
            self.flows[(source, destination)] = FlowRecovery(
                (source, destination), hit=bool(self.attacked & set(chain.path)),
                original_path=chain.path if chain.complete else None,
                version_at_notice=None if entry is None else entry.route_version)

    def update(self, tables: Mapping[int, RouteTable]) -> list[tuple[int, int]]:
        """Check every hit flow not yet recovered; return the flows that just recovered."""
        done = []
        for flow, rec in self.flows.items():
            if not rec.hit or rec.recovered_s is not None:
                continue
            source_entry = _entry(tables, *flow)
            if (source_entry is not None and not source_entry.usable
                    and source_entry.received_s >= self.notice_sent_s):
                rec.unreachable_s = source_entry.received_s
            chain = follow_tables(tables, *flow)
            if not chain.complete or self.attacked & set(chain.path):
                continue
            original = set(rec.original_path or ())
            entries = {node: _entry(tables, node, flow[1]) for node in chain.path[:-1]}
            fresh = [e for e in entries.values() if self._is_recovered(e, rec)]
            if fresh and all(self._is_recovered(e, rec) for node, e in entries.items()
                             if node in original):
                rec.recovered_path = chain.path
                rec.recovered_s = max(e.received_s for e in fresh)
                done.append(flow)
        return done

    def _is_recovered(self, entry: RouteEntry | None, rec: FlowRecovery) -> bool:
        if entry is None or entry.received_s < self.notice_sent_s:
            return False
        newer = rec.version_at_notice is None or route_version_older(rec.version_at_notice,
                                                                     entry.route_version)
        return entry.recovered or newer

    @property
    def hit_flows(self) -> list[tuple[int, int]]:
        return [f for f, r in self.flows.items() if r.hit]

    @property
    def complete(self) -> bool:
        """True when every hit flow has recovered or was declared unreachable."""
        return all(r.recovered_s is not None or r.unreachable_s is not None
                   for r in self.flows.values() if r.hit)

    def latencies_s(self) -> dict[tuple[int, int], float | None]:
        """Notice-to-recovered time of each hit flow (None while not recovered)."""
        return {f: r.latency_s(self.notice_sent_s) for f, r in self.flows.items() if r.hit}


def _entry(tables: Mapping[int, RouteTable], node: int, destination: int) -> RouteEntry | None:
    table = tables.get(node)
    return None if table is None else table.entry(destination)
