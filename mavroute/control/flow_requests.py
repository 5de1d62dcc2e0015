"""Adding and removing flows: the ``--flow`` list, ROUTE_FLOW requests and their refusals.

:class:`FlowRequests` is the router's part for the flow verbs. A flow added makes a recompute
due at once (only that flow); a flow removed withdraws the entries only it used, and the last
flow to a destination drops that destination's Q-table. A request the signing policy refuses,
or one that names an impossible flow, is counted (``flows_refused``) and logged, rate-limited.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable

from ..link.events import ACTION_ADD, FlowRequest, Refused, RouteUpdate
from ..logutil import LogLimiter
from .outgoing import Outgoing
from .schedule import FLOW
from .tables import address

logger = logging.getLogger("mavroute.control.router")


class FlowRequests:
    """The flow verbs over the :class:`~mavroute.control.flows.FlowRegistry`.

    ``changed`` is called on every flow added or removed (a change a restart must not lose).
    """

    def __init__(self, registry, qstore, schedule, nodes, tables, counters: Counter,
                 signing_required: bool, changed: Callable[[], None]):
        self._registry = registry
        self._qstore = qstore
        self._schedule = schedule
        self._nodes = nodes
        self._tables = tables
        self._counters = counters
        self._signing_required = signing_required
        self._changed = changed
        self._warnings = LogLimiter(logger)

    def add(self, source: int, destination: int) -> bool:
        """Start routing source -> destination (computed at the next recompute, at once).

        Returns False when the flow already exists. Raises ValueError for an invalid flow and
        when ``max_flows`` flows are routed already.
        """
        if not self._registry.add(source, destination):
            return False
        self._changed()
        self._counters["flows_added"] += 1
        self._schedule.request(FLOW)
        return True

    def remove(self, source: int, destination: int) -> bool:
        """Stop routing source -> destination. Returns False when there was no such flow.

        The other flows to the destination keep their routes. The entries only this flow
        used are withdrawn: a ROUTE_FLOW remove answers with the withdrawals at once, a call
        here leaves them to the next tick. When no flow to the destination is left, its
        Q-table is dropped.
        """
        if not self._registry.remove(source, destination):
            return False
        self._changed()
        self._counters["flows_removed"] += 1
        if not self._registry.to(destination):
            self._qstore.forget(destination)
        return True

    def on_request(self, request: FlowRequest, where, now: float) -> list[Outgoing]:
        """ROUTE_FLOW from ``where``: add or remove; returns the withdrawals to send, and for
        an add the entry the flow's source already has, if any (:meth:`resend`)."""
        self._nodes.observe(request.sysid, where, now)
        who = f"ROUTE_FLOW (61503) from sysid {request.sysid}"
        if self._signing_required and not request.signed:
            self._refuse(now, "unsigned flow", "%s refused: unsigned", who)
            return []
        try:
            resend = []
            if request.action == ACTION_ADD:
                self.add(request.source, request.destination)
                resend = self.resend(request.source, request.destination)
            else:
                self.remove(request.source, request.destination)
        except ValueError as exc:
            self._refuse(now, "bad flow", "%s refused: %s", who, exc)
        return address(self._tables.take_unsent() + resend, self._nodes, self._counters)

    def resend(self, source: int, destination: int) -> list[RouteUpdate]:
        """The entry ``source`` has for ``destination`` (none: []), to send again at once.

        A UAV asks for a flow when a packet for ``destination`` finds no entry at it: when it
        is on a route already, its entry's pushes and repeats were lost (or it restarted), and
        the next recompute would keep that entry as it is and not push it again. Counted in
        ``flow_resends``."""
        entry = self._tables.entry(destination, source)
        if entry is None:
            return []
        self._counters["flow_resends"] += 1
        return [entry]

    def on_refused(self, event: Refused, now: float) -> None:
        """A ROUTE_FLOW the codec refused (signing)."""
        self._refuse(now, ("refused flow", event.reason), "ROUTE_FLOW (61503) from sysid %d "
                     "refused: %s", event.sysid, event.reason)

    def _refuse(self, now: float, key, *message) -> None:
        self._counters["flows_refused"] += 1
        self._warnings.log(logging.WARNING, key, now, *message)
