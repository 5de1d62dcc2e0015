"""``mavroute replay FILE --to udpout:HOST:PORT``: send a log's packets to a running service.

Unlike :mod:`mavroute.replay`, which feeds the log to an engine in this process, this sends
every recorded packet over UDP, in the log's timing (or as fast as possible). The timing is
the in-process replay's: :class:`~mavroute.link.tlog.LogTimeline`, so a block written late is
sent at once, and a clock jump (a step of more than a minute either way: a flipped timestamp
byte, two logs joined) is not slept through.

Real logs are bursty (a thousand records stamped within a few milliseconds), and a receiver on
the same machine loses datagrams its socket buffer cannot hold while it is busy. So bursts are
paced, in both modes: at most :data:`PACE_DATAGRAMS` datagrams, then a pause of
:data:`PACE_S`, even when more are due. A burst then takes a little longer than recorded.

A connected UDP socket hears the ICMP "port unreachable" of a closed port as
ConnectionRefusedError; nothing then listens at ``--to`` and the send stops with that error.
"""

from __future__ import annotations

import asyncio
from os import PathLike

from .link.tlog import LogTimeline, read_tlog
from .link.transport import open_udp, parse_endpoint

PACE_DATAGRAMS = 8
"""Datagrams sent back to back before a pause of :data:`PACE_S`."""
PACE_S = 0.001
"""The pause after :data:`PACE_DATAGRAMS` datagrams (so at most about 8,000 a second)."""
SETTLE_S = 0.05
"""Wait after the last datagram for a late ICMP error."""


async def send_log(path: str | PathLike, to: str, speed: float = 1.0, fast: bool = False
                   ) -> dict[str, int]:
    """Send every packet of ``path`` to ``to`` (``udpout:HOST:PORT``), in the log's timing.

    Returns
    -------
    dict
        ``{"messages": records the log held, "sent": datagrams handed to the OS,
        "send_errors": failed sends (also those the OS reported after the send),
        "clock_jumps": steps of the log's clock not slept through}``.

    Raises
    ------
    ConnectionRefusedError
        When the OS reports that nothing listens at ``to`` (ICMP port unreachable).
    ValueError
        For an endpoint that is not ``udpout:`` or a speed that is not positive.
    """
    if parse_endpoint(to).mode != "udpout":
        raise ValueError(f"--to {to!r}: give udpout:HOST:PORT (the service to send to)")
    if not fast and not speed > 0:
        raise ValueError(f"--speed must be > 0, got {speed}")
    reader = read_tlog(path)
    endpoint = await open_udp(to, lambda data, addr: None)
    loop = asyncio.get_running_loop()
    sent = failed = 0
    timeline = LogTimeline()
    try:
        wall_start = loop.time()
        back_to_back = 0
        for record in reader:
            log_s = timeline.advance(record.time_usec / 1e6)
            if not fast:
                ahead_s = log_s / speed - (loop.time() - wall_start)
                if ahead_s > 0:
                    await asyncio.sleep(ahead_s)
                    back_to_back = 0
            if back_to_back >= PACE_DATAGRAMS:
                await asyncio.sleep(PACE_S)  # the receiver drains; a late ICMP error lands
                back_to_back = 0
                _check_refused(endpoint, to, sent)
            if endpoint.send(record.packet):
                sent += 1
            else:
                failed += 1
            back_to_back += 1
        await asyncio.sleep(SETTLE_S)
        _check_refused(endpoint, to, sent)
    finally:
        endpoint.close()
    messages = reader.records + reader.truncated
    errors = max(failed, sum(endpoint.send_errors.values()))  # also those reported late
    return {"messages": messages, "sent": sent, "send_errors": errors,
            "clock_jumps": len(timeline.jumps)}


def _check_refused(endpoint, to: str, sent: int) -> None:
    refused = endpoint.send_errors.get("ConnectionRefusedError", 0)
    if refused:
        raise ConnectionRefusedError(
            f"--to {to}: connection refused (ICMP port unreachable) after {sent} datagram(s): "
            f"is a service listening there?")
