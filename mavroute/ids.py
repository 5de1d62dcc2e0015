"""MAVLink ids, the service's default ids and the flow type, in one place.

Every sysid the project handles is a MAVLink system id (uint8). UAVs are 1..254; 255 is the
ground-station convention and 0 is the broadcast id. The service's own sysid is never a UAV.

The service and the learners work on a fixed index space, one slot per UAV sysid: slot ``i``
is sysid ``i + 1``. Indices never move as UAVs join and leave, which is what lets a learner
warm-start from an earlier Q-table.

Examples
--------
>>> slot(1), SLOT_IDS[slot(254)], is_uav_sysid(SERVICE_SYSID, SERVICE_SYSID)
(0, 254, False)
"""

from __future__ import annotations

MAX_UAV_SYSID = 254
"""UAV sysids run 1..254 (255 is the ground-station convention, 0 is broadcast)."""
SLOTS = MAX_UAV_SYSID
"""Size of the service's fixed index space: one slot per UAV sysid."""
SLOT_IDS: tuple[int, ...] = tuple(range(1, MAX_UAV_SYSID + 1))
"""The sysid of every slot: slot ``i`` is sysid ``i + 1``."""

SERVICE_SYSID = 245
"""Default sysid of ``mavroute serve`` (``--sysid``)."""
SERVICE_COMPID = 191
"""Default component id of ``mavroute serve`` (``--compid``; 191 is MAV_COMP_ID_ONBOARD_COMPUTER)."""
NOTIFIER_SYSID = 250
"""Default sysid of an attack notifier (the simulator's attacker, ``mavroute notice``)."""

Flow = tuple[int, int]
"""A flow: (source sysid, destination sysid)."""


def slot(sysid: int) -> int:
    """Index of ``sysid`` in the fixed index space."""
    return sysid - 1


def is_uav_sysid(sysid: int, own_sysid: int = SERVICE_SYSID) -> bool:
    """True for a sysid that may be a UAV: 1..254 and not the service's own."""
    return 1 <= sysid <= MAX_UAV_SYSID and sysid != own_sysid
