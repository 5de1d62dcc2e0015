"""What a restart keeps of the router: the state of each part, assembled and restored.

:func:`snapshot` gathers the flows, the route version, the notices' sequence memory, the node
table's state and (optionally) the Q-tables; :func:`restore` checks all of it before it
changes anything, then hands each part its own. :mod:`mavroute.state` writes it to disk.
"""

from __future__ import annotations

import logging

from .notices import Notices
from .qstore import QStore
from .tables import UINT32_MAX

logger = logging.getLogger("mavroute.control.router")


def snapshot(router, q: bool = True) -> dict:
    """Flows, Q-tables, route_version, notices and the node table's state, for a restart.

    Everything is plain JSON-able data except the values under ``"q"`` (left out when ``q``
    is False), which are the learner's Q-tables ``{"values": ndarray, ...}`` keyed by
    destination sysid: store them with numpy (:mod:`mavroute.state` does). Only the newest
    :data:`~mavroute.control.notices.NOTICE_PERSIST` seqs of each sender are kept.
    """
    state = {
        "route_version": router.route_version,
        "flows": [[f.source, f.destination] for f in router.flows.values()],
        "notices": router.notices.snapshot(),
        "swarm": router.nodes.snapshot(),
    }
    if q:
        state["q"] = router.qstore.snapshot()
    return state


def restore(router, state: dict) -> None:
    """Load a :func:`snapshot` into ``router``: flows are recomputed at once, warm-started
    from its Q.

    Raises ValueError, before changing anything, for a malformed state. A flow this
    configuration cannot route (e.g. its sysid is now the service's) is skipped with a
    warning, as is a Q-table of the wrong shape.
    """
    try:
        version = int(state.get("route_version", 0))
        flows = [(int(source), int(dest)) for source, dest in state.get("flows", ())]
        notices = Notices.parse(state.get("notices", {}))
        tables = QStore.parse(state.get("q", {}))
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        raise ValueError(f"router state: {exc!r}") from None
    if not 0 <= version <= UINT32_MAX:
        raise ValueError("router state: route_version is out of range")
    router.nodes.restore(state.get("swarm", {}))
    router.tables.route_version = max(router.tables.route_version, version)
    for source, destination in flows:
        try:
            router.add_flow(source, destination)
        except ValueError as exc:
            logger.warning("saved flow skipped: %s", exc)
    router.notices.restore(notices)
    router.qstore.restore(tables)
