"""``mavroute replay FILE --to udpout:HOST:PORT``: send a log's packets to a running service.

Unlike :mod:`mavroute.replay`, which feeds the log to an engine in this process, this sends
every recorded packet over UDP, in the log's timing (or as fast as possible).
"""

from __future__ import annotations

import asyncio
from os import PathLike

from .link.tlog import read_tlog
from .link.transport import open_udp, parse_endpoint


async def send_log(path: str | PathLike, to: str, speed: float = 1.0, fast: bool = False
                   ) -> dict[str, int]:
    """Send every packet of ``path`` to ``to`` (``udpout:HOST:PORT``), in the log's timing.

    Returns ``{"messages": records read, "sent": datagrams sent, "send_errors": failures}``.
    """
    if parse_endpoint(to).mode != "udpout":
        raise ValueError(f"--to {to!r}: give udpout:HOST:PORT (the service to send to)")
    if not fast and not speed > 0:
        raise ValueError(f"--speed must be > 0, got {speed}")
    reader = read_tlog(path)
    endpoint = await open_udp(to, lambda data, addr: None)
    loop = asyncio.get_running_loop()
    sent = failed = 0
    try:
        first_s = None
        wall_start = loop.time()
        for k, record in enumerate(reader):
            now = record.time_usec / 1e6
            if first_s is None:
                first_s = now
            if not fast:
                ahead_s = (now - first_s) / speed - (loop.time() - wall_start)
                if ahead_s > 0:
                    await asyncio.sleep(ahead_s)
            elif k % 64 == 0:
                await asyncio.sleep(0)  # let the socket drain
            if endpoint.send(record.packet):
                sent += 1
            else:
                failed += 1
        await asyncio.sleep(0)
    finally:
        endpoint.close()
    return {"messages": reader.records + reader.truncated, "sent": sent, "send_errors": failed}
