"""The address plan: which IPv4 address stands for which UAV sysid, sans-IO.

A plan is one IPv4 network; UAV sysid ``s`` is the network's address plus ``s``. The default,
``10.77.0.0/24``, makes sysid 7 the address ``10.77.0.7``. The network must hold every UAV
sysid (1..254), so its prefix is /24 or shorter.

Examples
--------
>>> plan = AddressPlan.parse("10.77.0.0/24")
>>> plan.address(7), plan.sysid_of("10.77.0.7"), plan.sysid_of("192.0.2.1")
('10.77.0.7', 7, None)
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass

from ..ids import MAX_UAV_SYSID

DEFAULT_PLAN = "10.77.0.0/24"


@dataclass(frozen=True)
class AddressPlan:
    """UAV sysid ``s`` <-> ``network + s``."""

    network: ipaddress.IPv4Network

    @classmethod
    def parse(cls, text: str) -> "AddressPlan":
        """A plan from ``A.B.C.D/P``; ValueError for anything else or a network too small.

        >>> AddressPlan.parse("10.77.0.0/25")
        Traceback (most recent call last):
        ...
        ValueError: address plan 10.77.0.0/25: holds 128 addresses; sysids 1..254 need a /24 or more
        """
        try:
            network = ipaddress.IPv4Network(text, strict=True)
        except ValueError as exc:
            raise ValueError(f"address plan {text}: expected an IPv4 network A.B.C.D/P "
                             f"with no host bits set ({exc})") from None
        if network.num_addresses < MAX_UAV_SYSID + 2:
            raise ValueError(f"address plan {text}: holds {network.num_addresses} addresses; "
                             f"sysids 1..{MAX_UAV_SYSID} need a /24 or more")
        return cls(network)

    def address(self, sysid: int) -> str:
        """The address of UAV ``sysid`` (1..254)."""
        if not 1 <= sysid <= MAX_UAV_SYSID:
            raise ValueError(f"sysid {sysid} is not a UAV sysid (1..{MAX_UAV_SYSID})")
        return str(self.network.network_address + sysid)

    def sysid_of(self, address: str) -> int | None:
        """The UAV sysid of ``address``, or None when the plan gives it no UAV."""
        try:
            offset = int(ipaddress.IPv4Address(address)) - int(self.network.network_address)
        except ValueError:
            return None
        return offset if 1 <= offset <= MAX_UAV_SYSID else None

    def __str__(self) -> str:
        return str(self.network)
