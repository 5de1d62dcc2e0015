"""The MAVLink boundary: datagrams and logs in, typed events out, and back.

Sans-IO (no asyncio here, importable anywhere)::

    from mavroute.link import Codec, load_signing_key, read_tlog, TlogWriter
    from mavroute.link.events import PositionReport, RouteUpdate, ...

The asyncio UDP transport lives in :mod:`mavroute.link.transport` (import it explicitly).
"""

from .codec import DROP_REASONS, Codec, load_signing_key
from .tlog import TlogFormatError, TlogReader, TlogRecord, TlogWriter, read_tlog

__all__ = [
    "DROP_REASONS",
    "Codec",
    "TlogFormatError",
    "TlogReader",
    "TlogRecord",
    "TlogWriter",
    "load_signing_key",
    "read_tlog",
]
