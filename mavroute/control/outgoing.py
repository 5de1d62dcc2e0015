"""One message the control plane wants sent, and where to."""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass

from ..link.events import AttackAck, RouteUpdate


@dataclass(frozen=True, slots=True)
class Outgoing:
    """One message to send: an event for the codec and the address to send it to."""

    event: RouteUpdate | AttackAck
    address: Hashable
    for_sysid: int | None = None
    """With per-UAV keys, whose key signs it (None: the event's target_system's); a
    HEARTBEAT to an address is signed with the key of the lowest sysid heard there."""
