"""What a simulated UAV reports of the hops it forwarded: ROUTE_HOP_REPORT (61505), sans-IO.

:func:`hop_report` turns a :class:`sim.world.HopRecord` into a :class:`HopReportRecord`
shaped exactly as the message of shared/DESIGN.md (uint64 time_usec; uint32 delay_us; uint8
destination; uint8 next_hop; uint8 lost), with world indices mapped to sysids.
:func:`encode_hop_report` packs one with :meth:`mavroute.link.codec.Codec.encode` once the
dialect has the message (``mavroute.link.events.HopReport``); until then it raises
:class:`HopReportUnavailable`, so nothing sends a report the service could not read.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

ROUTE_HOP_REPORT_MSGID = 61505
UINT32_MAX = 0xFFFFFFFF


class HopReportUnavailable(RuntimeError):
    """The dialect has no ROUTE_HOP_REPORT yet (mavroute.link.events.HopReport is missing)."""


@dataclass(frozen=True, slots=True)
class HopReportRecord:
    """One ROUTE_HOP_REPORT from ``sysid``: the fields of 61505 in their wire order."""

    sysid: int
    time_usec: int
    delay_us: int
    """From the packet's enqueue at ``sysid`` to its receipt at ``next_hop``; 0 when lost."""
    destination: int
    next_hop: int
    lost: int


def hop_report(hop, ids: Sequence[int], epoch_usec: int = 0) -> HopReportRecord:
    """The report UAV ``ids[hop.uav]`` sends for ``hop``; ``epoch_usec`` is world time 0.

    ``delay_us`` saturates at the uint32 maximum (71 minutes) instead of overflowing.

    Examples
    --------
    >>> from sim.world import HopRecord
    >>> hop = HopRecord(2.5, 0, 1, 2, 7, 0.5, 1.0, 0.0, False)
    >>> hop_report(hop, ids=[10, 11, 12])
    HopReportRecord(sysid=10, time_usec=2500000, delay_us=1500000, destination=12, next_hop=11, lost=0)
    """
    return HopReportRecord(
        sysid=int(ids[hop.uav]),
        time_usec=epoch_usec + round(hop.time_s * 1e6),
        delay_us=min(UINT32_MAX, round(hop.delay_s * 1e6)),
        destination=int(ids[hop.destination]),
        next_hop=int(ids[hop.next_hop]),
        lost=int(hop.lost),
    )


def hop_report_event_class():
    """``mavroute.link.events.HopReport``, or None while the dialect does not have it."""
    from mavroute.link import events

    return getattr(events, "HopReport", None)


def encode_hop_report(codec, record: HopReportRecord, compid: int = 1) -> bytes:
    """One ROUTE_HOP_REPORT datagram from ``record.sysid`` through ``codec`` (that UAV's codec).

    The event is built by field name, so it follows whatever order the dialect's class gives.

    Raises
    ------
    HopReportUnavailable
        While mavroute.link.events has no HopReport.
    """
    cls = hop_report_event_class()
    if cls is None:
        raise HopReportUnavailable("ROUTE_HOP_REPORT not in the dialect yet")
    values = dataclasses.asdict(record) | {"compid": compid}
    names = {f.name for f in dataclasses.fields(cls)}
    return codec.encode(cls(**{k: v for k, v in values.items() if k in names}))
