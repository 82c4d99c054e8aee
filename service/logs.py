"""JSON log lines: one per request (with its request id) and one per lifecycle event."""

from __future__ import annotations

import logging
import sys
import threading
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


class BatchedLineHandler(logging.StreamHandler):
    """Request lines written in bursts: at most every `flush_s` seconds (or every `max_lines`), one
    write for all of them; any other line (lifecycle events, warnings, errors) is written at once,
    after the request lines before it, so the order stays.

    Why: a server thread that makes a system call gives up the GIL, and while the model thread
    runs Python it gets it back only at the next switch interval (5 ms). A write per request
    line was one such wait per request on the event loop. At exit `logging.shutdown` flushes;
    a killed process loses at most the last `flush_s` of request lines."""

    def __init__(self, stream: Any, flush_s: float, max_lines: int = 512) -> None:
        super().__init__(stream)
        self.flush_s, self.max_lines = flush_s, max_lines
        self._lines: list[str] = []
        self._closed = threading.Event()
        self.flusher: threading.Thread | None = None
        if flush_s > 0:
            self.flusher = threading.Thread(target=self._flush_every, name="riskscreen-log-flush",
                                            daemon=True)
            self.flusher.start()

    def emit(self, record: logging.LogRecord) -> None:  # called with self.lock held
        try:
            line = self.format(record)
        except Exception:  # noqa: BLE001 - logging's own rule: a bad record must not raise
            self.handleError(record)
            return
        self._lines.append(line)
        if (self.flush_s <= 0 or record.name != ACCESS_LOGGER or record.levelno >= logging.WARNING
                or len(self._lines) >= self.max_lines):
            self._write()

    def flush(self) -> None:
        with self.lock:
            self._write()

    def _write(self) -> None:
        if self._lines:
            text = "\n".join(self._lines) + "\n"
            self._lines.clear()
            try:
                self.stream.write(text)
            except Exception:  # noqa: BLE001 - a closed or full stream must not fail a request
                return
        if self.stream and hasattr(self.stream, "flush"):
            try:
                self.stream.flush()
            except Exception:  # noqa: BLE001 - same
                return

    def close(self) -> None:
        self.flush()
        self._closed.set()  # ends the flushing thread
        super().close()

    def _flush_every(self) -> None:
        while not self._closed.wait(self.flush_s):
            if self._lines:
                self.flush()


def configure_logging(level: str = "info", access_flush_ms: float = 0.0) -> None:
    """JSON lines on stderr for our loggers; uvicorn's own access log is off (we write ours).
    `access_flush_ms` > 0 batches request lines (`BatchedLineHandler`).

    A record no longer looks up its caller's file and line, its thread or its process: the
    JSON lines carry none of them, and the caller lookup walked the stack on the event loop for
    every request line (the switches of the logging HOWTO's "Optimization" section)."""
    logging._srcfile = None
    logging.logThreads = logging.logProcesses = logging.logMultiprocessing = False
    handler = BatchedLineHandler(sys.stderr, access_flush_ms / 1000.0)
    handler.setFormatter(JsonLineFormatter())
    for name in ("riskscreen", "uvicorn.error"):
        lg = logging.getLogger(name)
        for old in lg.handlers:
            if isinstance(old, BatchedLineHandler):  # written out, and its thread ended
                old.close()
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
