"""The Q-tables the router owns: one per destination, the warm start of every recompute.

Each destination has one Q-table, shared by every flow towards it, and every recompute
warm-starts the learner from it ("a recompute warm-starts the learner from the previous
Q-values"). In the model mode the store keeps the learner's tables as each installed job left
them; in the online mode (``serve --learning online``) the online learner holds them and the
store hands them out as copies. :meth:`QStore.snapshot` and :meth:`QStore.restore` are what a
restart keeps of them.
"""

from __future__ import annotations

import logging

import numpy as np

from ..ids import MAX_UAV_SYSID, SLOT_IDS, is_uav_sysid, slot

logger = logging.getLogger("mavroute.control.router")

ONLINE_TABLE = "online"
"""The ``algorithm`` of a saved online Q-table (``--learning online``)."""


class QStore:
    """destination -> Q-table, for the model's learner or the online one.

    Parameters
    ----------
    online : mavroute.rl.online.OnlineQ or None
        The online learner (it holds the tables), or None for the model mode.
    own_sysid : int
        The service's sysid (never a destination).
    """

    def __init__(self, online, own_sysid: int):
        self.online = online
        self._own_sysid = own_sysid
        self._q: dict[int, object] = {}  # model mode: destination sysid -> Q-table

    def warm(self, destinations) -> dict[int, object]:
        """destination slot -> the Q-table a job for it starts from (online: copies, since the
        job may run in a thread while reports learn)."""
        if self.online is not None:
            return {d: t for d in destinations if (t := self.online.table(d)) is not None}
        return {d: self._q[SLOT_IDS[d]] for d in destinations if SLOT_IDS[d] in self._q}

    def adopt(self, q: dict) -> dict:
        """Keep the Q-tables an installed job learned (destination slot -> table); returns
        those the online learner must adopt instead (its own; empty in the model mode)."""
        if self.online is not None:
            return q
        for d, table in q.items():
            self._q[SLOT_IDS[d]] = table
        return {}

    def forget(self, destination: int) -> None:
        """No flow goes to ``destination`` any more: drop its table."""
        self._q.pop(destination, None)
        if self.online is not None:
            self.online.forget(slot(destination))

    def table(self, destination: int):
        """The model learner's Q-table for ``destination``, or None."""
        return self._q.get(destination)

    def destinations(self) -> list[int]:
        """The destinations that have a Q-table (the warm starts a restart keeps)."""
        if self.online is not None:
            return sorted(SLOT_IDS[d] for d in self.online.q)
        return sorted(self._q)

    def version(self, route_version: int) -> tuple[int, int]:
        """Changes whenever a table may have: a recompute, or (online) a learned report."""
        online = 0 if self.online is None else self.online.counters["online_updates"]
        return route_version, online

    # --- persistence -----------------------------------------------------------------------

    def snapshot(self) -> dict:
        """destination sysid -> ``{"values": ndarray, "destination", "reward", "algorithm"}``
        (online: the learned entries; the rest are primed again)."""
        if self.online is not None:
            return {SLOT_IDS[d]: {"values": self.online.table(d), "destination": d,
                                  "reward": "objective", "algorithm": ONLINE_TABLE}
                    for d in self.online.q}
        return {dest: {"values": np.array(t.values), "destination": t.destination,
                       "reward": t.reward, "algorithm": t.algorithm}
                for dest, t in self._q.items() if hasattr(t, "values")}

    @staticmethod
    def parse(raw: dict) -> dict:
        """The tables of a :meth:`snapshot` as QTables; raises TypeError, ValueError,
        KeyError or AttributeError for a malformed one."""
        from ..rl.mdp import QTable

        return {int(dest): QTable(np.asarray(q["values"], dtype=float), int(q["destination"]),
                                  str(q["reward"]), str(q["algorithm"]))
                for dest, q in raw.items()}

    def restore(self, tables: dict) -> None:
        """Load parsed tables; one of the wrong shape, destination or learning mode is
        skipped with a warning."""
        online = self.online is not None
        for dest, table in tables.items():
            if table.values.shape != (MAX_UAV_SYSID, MAX_UAV_SYSID) or \
                    not is_uav_sysid(dest, self._own_sysid):
                logger.warning("saved Q-table for destination %d skipped: shape %s", dest,
                               table.values.shape)
            elif (table.algorithm == ONLINE_TABLE) != online:
                logger.warning("saved Q-table for destination %d skipped: learned %s, and "
                               "this service learns %s", dest,
                               "online" if table.algorithm == ONLINE_TABLE else "from the model",
                               "online" if online else "from the model")
            elif online:
                try:
                    self.online.restore(slot(dest), table.values)
                except ValueError as exc:
                    logger.warning("saved Q-table for destination %d skipped: %s", dest, exc)
            else:
                self._q[dest] = table
