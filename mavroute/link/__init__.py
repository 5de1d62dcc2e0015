"""The MAVLink boundary: datagrams and logs in, typed events out, and back.

Sans-IO (no asyncio here, importable anywhere)::

    from mavroute.link import Codec, load_signing_key, read_tlog, TlogWriter
    from mavroute.link.events import PositionReport, RouteUpdate, ...

The names below are loaded on first use (module ``__getattr__``), so that
``import mavroute.link.events`` stays cheap: it does not import the codec, pymavlink or the
generated dialect. The asyncio UDP transport lives in :mod:`mavroute.link.transport`
(import it explicitly).
"""

from __future__ import annotations

import importlib

#: Public name -> the submodule that defines it.
_LAZY = {
    "DROP_REASONS": "codec",
    "Codec": "codec",
    "load_signing_key": "codec",
    "load_signing_keys": "codec",
    "TlogFormatError": "tlog",
    "TlogReader": "tlog",
    "TlogRecord": "tlog",
    "TlogWriter": "tlog",
    "read_tlog": "tlog",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    """Import the submodule that defines ``name`` on first use."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
