"""Service logging: one JSON object a line (or plain text), each with the request id."""

from __future__ import annotations

import contextvars
import json
import logging
import sys

from .settings import Settings

#: the id of the request being handled (set by :class:`service.middleware.ServiceMiddleware`)
request_id_var: contextvars.ContextVar[str] = contextvars.ContextVar("request_id", default="-")


class JsonFormatter(logging.Formatter):
    """One JSON object a line: ts, level, logger, msg, request_id and any ``extra={"fields": {...}}``."""

    def format(self, record: logging.LogRecord) -> str:
        d = {"ts": round(record.created, 3), "level": record.levelname.lower(), "logger": record.name,
             "msg": record.getMessage(), "request_id": request_id_var.get()}
        d.update(getattr(record, "fields", {}) or {})
        if record.exc_info:
            d["exc"] = self.formatException(record.exc_info)
        return json.dumps(d, default=str)


def configure_logging(settings: Settings) -> None:
    """The ``drape`` logger at DRAPE_LOG_LEVEL, formatted per DRAPE_LOG_FORMAT, on stderr (once)."""
    root = logging.getLogger("drape")
    level = getattr(logging, settings.log_level.upper())
    root.setLevel(level)
    if not any(getattr(h, "_drape", False) for h in root.handlers):
        h = logging.StreamHandler(sys.stderr)
        h._drape = True  # type: ignore[attr-defined]
        root.addHandler(h)
        root.propagate = False
    for h in root.handlers:
        if getattr(h, "_drape", False):
            h.setFormatter(JsonFormatter() if settings.log_format == "json" else
                           logging.Formatter("%(asctime)s %(levelname)s %(name)s %(message)s"))
