"""Structured (one JSON object per line) logging for the service. Records never carry image data nor API keys:
they name the caller by its key identity (field ``identity``), which the auth dependency binds to the request's
log context (:func:`bind_identity`) so that every line logged while serving the request carries it."""

from __future__ import annotations

import contextvars
import json
import logging
import sys
import time

_STD = set(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {"message", "asctime"}

_identity: contextvars.ContextVar[str | None] = contextvars.ContextVar("marloc_identity", default=None)


def bind_identity(identity: str | None) -> None:
    """Name ``identity`` (a key identity, never a key) in every record logged from this context on."""
    _identity.set(identity)


def current_identity() -> str | None:
    """The identity bound to this context (None outside an authenticated request)."""
    return _identity.get()


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = {
            "ts": round(time.time(), 3),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        ident = _identity.get()
        if ident is not None:
            out["identity"] = ident
        for k, v in vars(record).items():
            if k not in _STD and not k.startswith("_"):
                out[k] = v if isinstance(v, str | int | float | bool | type(None)) else str(v)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out)


def setup_logging(level: str = "INFO") -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
