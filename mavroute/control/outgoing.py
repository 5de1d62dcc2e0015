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
