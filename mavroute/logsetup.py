"""Where the service's log goes and in which form: plain lines or JSON lines.

``plain`` is ``TIME LOGGER LEVEL MESSAGE``, for a person at a terminal or the journal. ``json``
is one object per line with ``time`` (ISO 8601, UTC, milliseconds), ``level``, ``logger`` and
``message`` (and ``exception`` when a traceback is logged), for a log collector.
"""

from __future__ import annotations

import json
import logging
import sys
from datetime import datetime, timezone

LOG_FORMATS = ("plain", "json")
PLAIN_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


class JsonLinesFormatter(logging.Formatter):
    """One JSON object per record, on one line.

    Examples
    --------
    >>> record = logging.LogRecord("mavroute.service", logging.INFO, __file__, 1,
    ...                            "listening on %s", ("udpin:127.0.0.1:14550",), None)
    >>> record.created = 0.0
    >>> print(JsonLinesFormatter().format(record))  # doctest: +NORMALIZE_WHITESPACE
    {"time": "1970-01-01T00:00:00.000Z", "level": "INFO", "logger": "mavroute.service",
     "message": "listening on udpin:127.0.0.1:14550"}
    """

    def format(self, record: logging.LogRecord) -> str:
        moment = datetime.fromtimestamp(record.created, tz=timezone.utc)
        time = f"{moment:%Y-%m-%dT%H:%M:%S}.{moment.microsecond // 1000:03d}Z"
        doc = {"time": time, "level": record.levelname, "logger": record.name,
               "message": record.getMessage()}
        if record.exc_info:
            doc["exception"] = self.formatException(record.exc_info)
        return json.dumps(doc, ensure_ascii=False)


def configure_logging(level: int, log_format: str = "plain", log_file: str | None = None
                      ) -> None:
    """Send the root logger's records at ``level`` and above to stderr or ``log_file``.

    ``log_file`` is appended to. Does nothing when the root logger already has handlers
    (a program embedding the service, or a test harness, owns logging then).

    Raises
    ------
    ValueError
        For a ``log_format`` not in :data:`LOG_FORMATS`.
    OSError
        When ``log_file`` cannot be opened.
    """
    if log_format not in LOG_FORMATS:
        raise ValueError(f"log format {log_format!r}: expected one of {', '.join(LOG_FORMATS)}")
    root = logging.getLogger()
    if root.handlers:
        return
    handler = (logging.FileHandler(log_file, encoding="utf-8") if log_file is not None
               else logging.StreamHandler(sys.stderr))
    handler.setFormatter(JsonLinesFormatter() if log_format == "json"
                         else logging.Formatter(PLAIN_FORMAT))
    root.addHandler(handler)
    root.setLevel(level)
