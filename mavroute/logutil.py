"""Rate-limited logging, so that a flood of hostile packets cannot flood the log too.

Each kind of message (a *key*, such as ``"refused notice"``) is logged at most once per
``interval_s``; the ones in between are counted and the next record says how many were
suppressed. Callers pass ``now`` on their own clock, which keeps sans-IO modules clock-free.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Hashable

DEFAULT_INTERVAL_S = 1.0
MAX_KEYS = 256
"""Keys remembered; the least recently logged is forgotten first (memory stays bounded)."""


class LogLimiter:
    """Log at most one record per key per ``interval_s``.

    Examples
    --------
    >>> import logging
    >>> limiter = LogLimiter(logging.getLogger("doctest"), interval_s=1.0)
    >>> [limiter.log(logging.WARNING, "bad", t, "bad packet") for t in (0.0, 0.1, 0.2, 1.5)]
    [True, False, False, True]
    >>> limiter.suppressed
    2
    """

    def __init__(self, logger: logging.Logger, interval_s: float = DEFAULT_INTERVAL_S,
                 max_keys: int = MAX_KEYS):
        self.logger = logger
        self.interval_s = interval_s
        self.max_keys = max_keys
        self.suppressed = 0
        """Records not logged so far, over every key."""
        self._keys: OrderedDict[Hashable, list] = OrderedDict()  # key -> [last logged s, skipped]

    def __len__(self) -> int:
        """Keys remembered, at most ``max_keys``.

        >>> limiter = LogLimiter(logging.getLogger("doctest"), max_keys=2)
        >>> _ = [limiter.log(logging.DEBUG - 1, k, 0.0, "x") for k in range(3)]  # disabled
        >>> _ = [limiter.log(logging.WARNING, k, 0.0, "x %d", k) for k in range(3)]
        >>> len(limiter)
        2
        """
        return len(self._keys)

    def log(self, level: int, key: Hashable, now: float, msg: str, *args,
            exc_info: bool = False) -> bool:
        """Log ``msg % args`` unless ``key`` was logged less than ``interval_s`` ago.

        ``exc_info`` adds the current exception's traceback, as ``logger.exception`` does.
        Returns True when the record was logged.
        """
        if not self.logger.isEnabledFor(level):
            return False
        state = self._keys.get(key)
        if state is not None and now - state[0] < self.interval_s:
            state[1] += 1
            self.suppressed += 1
            return False
        skipped = state[1] if state is not None else 0
        self._keys[key] = [now, 0]
        self._keys.move_to_end(key)
        while len(self._keys) > self.max_keys:
            self._keys.popitem(last=False)
        if skipped:
            msg = f"{msg} ({skipped} similar suppressed)"
        self.logger.log(level, msg, *args, exc_info=exc_info)
        return True
