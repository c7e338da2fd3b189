"""JSON log lines: one object per line, so a log shipper needs no parser of its own.

``ACCESS`` writes one line per request (see ``middleware.Gate``); everything else
(uvicorn's own messages included) goes through the same formatter once ``configure`` ran.
"""

from __future__ import annotations

import json
import logging
import sys
import time

ACCESS = logging.getLogger("llgd.access")
LOG = logging.getLogger("llgd")


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        line = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        line.update(getattr(record, "fields", {}))
        if record.exc_info:
            line["exception"] = self.formatException(record.exc_info)
        return json.dumps(line, default=str)


def configure(level: str) -> None:
    """Route every logger to stderr as JSON at ``level`` (``python -m service`` calls it)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(name).handlers[:] = []
        logging.getLogger(name).propagate = True
