"""What a simulated UAV reports of the hops it forwarded: ROUTE_HOP_REPORT (61505), sans-IO.

:func:`hop_report` turns a :class:`sim.world.HopRecord` into the
:class:`mavroute.link.events.HopReport` event that UAV sends (uint64 time_usec; uint32
delay_us; uint8 destination; uint8 next_hop; uint8 lost), with world indices mapped to
sysids; :func:`encode_hop_report` packs it with that UAV's
:class:`mavroute.link.codec.Codec`.
"""

from __future__ import annotations

from collections.abc import Sequence

from mavroute.link.events import HopReport

UINT32_MAX = 0xFFFFFFFF


def hop_report(hop, ids: Sequence[int], epoch_usec: int = 0, compid: int = 1) -> HopReport:
    """The report UAV ``ids[hop.uav]`` sends for ``hop``; ``epoch_usec`` is world time 0.

    ``delay_us`` saturates at the uint32 maximum (71 minutes) instead of overflowing; a lost
    hop reports 0.

    Examples
    --------
    >>> from sim.world import HopRecord
    >>> hop = HopRecord(2.5, 0, 1, 2, 7, 0.5, 1.0, 0.0, False)
    >>> r = hop_report(hop, ids=[10, 11, 12])
    >>> r.sysid, r.time_usec, r.delay_us, r.destination, r.next_hop, r.lost
    (10, 2500000, 1500000, 12, 11, 0)
    """
    if hop.lost:
        return lost_hop_report(hop.uav, hop.next_hop, hop.destination, hop.time_s, ids,
                               epoch_usec, compid)
    return HopReport(
        sysid=int(ids[hop.uav]),
        compid=compid,
        time_usec=epoch_usec + round(hop.time_s * 1e6),
        delay_us=min(UINT32_MAX, round(hop.delay_s * 1e6)),
        destination=int(ids[hop.destination]),
        next_hop=int(ids[hop.next_hop]),
        lost=0,
    )


def lost_hop_report(uav: int, next_hop: int, destination: int, time_s: float,
                    ids: Sequence[int], epoch_usec: int = 0, compid: int = 1) -> HopReport:
    """The report UAV ``ids[uav]`` sends for a packet to ``destination`` that ``next_hop``
    did not get at world time ``time_s``: lost on the hop, or not sent at all because
    ``next_hop`` is out of its radio range.

    >>> r = lost_hop_report(0, 1, 2, 0.25, ids=[10, 11, 12])
    >>> r.sysid, r.time_usec, r.delay_us, r.destination, r.next_hop, r.lost
    (10, 250000, 0, 12, 11, 1)
    """
    return HopReport(sysid=int(ids[uav]), compid=compid,
                     time_usec=epoch_usec + round(time_s * 1e6), delay_us=0,
                     destination=int(ids[destination]), next_hop=int(ids[next_hop]), lost=1)


def encode_hop_report(codec, report: HopReport) -> bytes:
    """One ROUTE_HOP_REPORT packet of ``report`` through ``codec`` (the sending UAV's codec)."""
    return codec.encode(report)
