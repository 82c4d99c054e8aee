"""JSON log lines: one per request (with its request id) and one per lifecycle event."""

from __future__ import annotations

import logging
import sys
import time
from typing import Any

import orjson

ACCESS_LOGGER = "riskscreen.service.access"


class JsonLineFormatter(logging.Formatter):
    """Messages that are already JSON objects pass through with time and level added."""

    def format(self, record: logging.LogRecord) -> str:
        if isinstance(record.msg, JsonFields) and not record.args:
            body = record.msg.fields  # ours: taken as they are, not serialised and parsed back
        else:
            msg = record.getMessage()
            try:
                body = orjson.loads(msg)
                if not isinstance(body, dict):
                    raise ValueError
            except ValueError:  # orjson.JSONDecodeError is a ValueError
                body = {"message": msg}
        line = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
        }
        line.update(body)
        if record.exc_info:
            line["exception"] = self.formatException(record.exc_info)
        return _json_text(line)


class JsonFields:
    """A log message that is a JSON object. JsonLineFormatter takes its fields as they are; any
    other handler sees its JSON text (`str`, made only when asked for)."""

    __slots__ = ("fields",)

    def __init__(self, fields: dict[str, Any]) -> None:
        self.fields = fields

    def __str__(self) -> str:
        return _json_text(self.fields)


def _json_text(value: dict[str, Any]) -> str:
    """One compact JSON line (orjson: this runs for every request, on the event loop)."""
    options = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS  # what json.dumps also accepted
    return orjson.dumps(value, default=str, option=options).decode()


def configure_logging(level: str = "info") -> None:
    """JSON lines on stderr for our loggers; uvicorn's own access log is off (we write ours)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonLineFormatter())
    for name in ("riskscreen", "uvicorn.error"):
        lg = logging.getLogger(name)
        lg.handlers[:] = [handler]
        lg.setLevel(level.upper())
        lg.propagate = False


def log_event(event: str, **fields: Any) -> None:
    logging.getLogger("riskscreen.service").info(JsonFields({"event": event, **fields}))


def log_request(
    *,
    protocol: str,
    method: str,
    request_id: str,
    code: Any,
    seconds: float,
    segments: int,
    error: str | None = None,
) -> None:
    fields: dict[str, Any] = {
        "event": "request",
        "protocol": protocol,
        "method": method,
        "request_id": request_id,
        "code": code,
        "ms": round(1000.0 * seconds, 3),
        "segments": segments,
    }
    if error:
        fields["error"] = error[:500]
    logging.getLogger(ACCESS_LOGGER).info(JsonFields(fields))
