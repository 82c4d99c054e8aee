"""`riskscreen serve --sink URL`: every scored segment persisted to the scenario database.

Scoring never waits on the database. `ResultSink.submit` (called with each request's results)
only puts them in a bounded in-memory queue; one background thread takes them in batches and
upserts them (`store.writer.write_windows`: a segment `<recording>@<start_frame>` is that window,
any other id is recording `<id>` at frame 0; key = (model sha256, recording, start_frame)).

While the database is down (refused, closed, connection lost, timeout) the thread appends the
batches to a spool of JSON-lines files (`--sink-spool`, fsynced), retries the database with a
backoff (0.5 s doubling to 10 s) and, once it answers, replays the spool file by file (one
transaction per file, the file removed after its commit; replaying twice is harmless, the writes
are upserts), new results going straight to the database meanwhile, so the spool only shrinks (a
segment scored again while its older result is still spooled may end with the older one: the
same model's score of the same segment). Spool files are locked (flock) while a process appends
to or replays them, so the processes of `--workers N` can share one folder, and a restarted
server replays what a previous one left. A result is *dropped* (counted, logged) only when the
queue is full or the spool cannot be written either (a full disk): the service keeps serving.

`/metrics`: `riskscreen_sink_rows_total{outcome="written|spooled|replayed|dropped"}`, the queue
depth and rows waiting in the spool. Readiness carries `status()`; liveness never looks at it.
sqlalchemy / psycopg are imported only here, and only when `--sink` is set.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import logging
import os
import queue
import re
import tempfile
import threading
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import orjson

from risk_labels.config import ConfigError
from service.logs import log_event

log = logging.getLogger("riskscreen.service")

SINK_BATCH = 200  # results per database transaction
SPOOL_FILE_ROWS = 1000  # results per spool file (one replay transaction each)
RETRY_MIN_S, RETRY_MAX_S = 0.5, 10.0
POLL_S = 0.05
_PASSWORD = re.compile(r"(://[^:/@\s]+:)[^@\s]*@")

WRITING, SPOOLING, REPLAYING, DROPPING, STOPPED = "writing", "spooling", "replaying", "dropping", "stopped"


def default_spool_dir() -> str:
    return str(Path(tempfile.gettempdir()) / "riskscreen-spool")


def check_url(url: str) -> None:
    """Parse the sink URL at configuration time: ConfigError naming the problem (no connection)."""
    try:
        from store.engine import parse_url
        from store.errors import BadURL
    except ImportError as exc:
        raise ConfigError(
            f"sink: needs the database extra ({exc.name} is missing): pip install 'riskscreen[db]'"
        ) from None
    try:
        parse_url(url)
    except BadURL as exc:
        raise ConfigError(f"sink: {exc}") from None


# ----------------------------------------------------------------------------------------------
# the spool: JSON lines, one {"row": ..., "agents": [...]} per result
# ----------------------------------------------------------------------------------------------


class SpoolError(OSError):
    """The spool cannot be written (full disk, permissions): the message names the file and reason."""


class Spool:
    """Append-only JSON-lines files `<pid>-<seq>.jsonl` in one folder; replayed oldest first."""

    def __init__(self, folder: str | Path, opener: Any = None) -> None:
        self.folder = Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            probe = self.folder / f".probe-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as exc:
            raise SpoolError(
                exc.errno, f"sink spool folder {self.folder}: cannot write there ({exc.strerror})"
            ) from None
        self._open = opener or (lambda p: open(p, "ab"))  # noqa: SIM115 - kept open between appends
        self._fh: Any = None
        self._path: Path | None = None
        self._rows = 0
        self._seq = 0

    def _next_path(self) -> Path:
        self._seq += 1
        return self.folder / f"{time.time_ns():020d}-{os.getpid()}-{self._seq:06d}.jsonl"

    def append(self, lines: Sequence[bytes]) -> None:
        """Write and fsync `lines` (one result each); on failure nothing partial stays behind."""
        if not lines:
            return
        if self._fh is None:
            self._path = self._next_path()
            self._fh = self._open(self._path)
            fcntl.flock(self._fh.fileno(), fcntl.LOCK_EX)
            self._rows = 0
        start = self._fh.tell()
        try:
            self._fh.write(b"".join(line + b"\n" for line in lines))
            self._fh.flush()
            os.fsync(self._fh.fileno())
        except OSError as exc:
            with contextlib.suppress(OSError):
                self._fh.truncate(start)
            raise SpoolError(
                exc.errno,
                f"sink spool {self._path}: cannot write {len(lines)} results ({exc.strerror or exc})",
            ) from None
        self._rows += len(lines)
        if self._rows >= SPOOL_FILE_ROWS:
            self.rotate()

    def rotate(self) -> None:
        """Close the current file (it becomes replayable)."""
        if self._fh is not None:
            with contextlib.suppress(OSError):
                self._fh.close()
            self._fh, self._path = None, None

    def files(self) -> list[Path]:
        return sorted(p for p in self.folder.glob("*.jsonl") if p != self._path)

    def pending_rows(self) -> int:
        n = self._rows if self._fh is not None else 0
        for p in self.files():
            with contextlib.suppress(OSError), open(p, "rb") as fh:
                n += sum(chunk.count(b"\n") for chunk in iter(lambda fh=fh: fh.read(1 << 20), b""))
        return n

    @contextlib.contextmanager
    def claim(self, path: Path) -> Any:
        """Lock one closed spool file for replay; yields its lines, or None when another process
        holds it or it is gone. The caller unlinks it after the replay committed."""
        try:
            fh = open(path, "rb")  # noqa: SIM115
        except FileNotFoundError:
            yield None
            return
        try:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                yield None
                return
            if os.fstat(fh.fileno()).st_nlink == 0:  # replayed and removed by another process
                yield None
                return
            yield fh.read().splitlines()
        finally:
            fh.close()


# ----------------------------------------------------------------------------------------------
# the sink
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class SinkCounts:
    written: int = 0
    spooled: int = 0
    replayed: int = 0
    dropped: int = 0


class ResultSink:
    """Bounded queue -> writer thread -> database, spooling while the database is down."""

    def __init__(
        self,
        url: str,
        *,
        model: dict[str, Any],
        dt: float,
        metrics: Any = None,
        spool_dir: str | Path | None = None,
        queue_segments: int = 10000,
        config: dict[str, Any] | None = None,
        spool_opener: Any = None,
    ) -> None:
        from store.engine import create_engine, safe_url

        check_url(url)
        self.url = url
        self.engine = create_engine(url)
        self.where = safe_url(self.engine.url)
        self.model = model
        self.dt = dt
        self.metrics = metrics
        self.config = config
        self.spool = Spool(spool_dir or default_spool_dir(), spool_opener)
        self.queue: queue.Queue = queue.Queue(maxsize=queue_segments)
        self.counts = SinkCounts()
        self.state = WRITING
        self.last_error: str | None = None
        self.last_db_error: str | None = None
        self._conn: Any = None
        self._run_id: int | None = None
        self._migrated = False
        self._retry_at = 0.0
        self._backoff = RETRY_MIN_S
        self._stop = threading.Event()
        self._spool_after = float("inf")
        self._lock = threading.Lock()
        self._pending = self.spool.pending_rows()
        self._thread = threading.Thread(target=self._main, name="riskscreen-sink", daemon=True)
        if metrics is not None:
            for outcome in ("written", "spooled", "replayed", "dropped"):
                metrics.sink_rows.labels(outcome)

    # -- called by the scoring side (event loop): never blocks ----------------------------------

    def start(self) -> ResultSink:
        self._thread.start()
        log_event("sink_started", database=self.where, spool=str(self.spool.folder), pending=self._pending)
        return self

    def submit(self, results: Iterable[dict[str, Any]]) -> None:
        """Queue decoded results for the database; a full queue drops (and counts) the rest."""
        if self._stop.is_set():
            return
        lost = 0
        for r in results:
            try:
                self.queue.put_nowait(r)
            except queue.Full:
                lost += 1
        if lost:
            self._count("dropped", lost)
            self._error(f"sink queue full ({self.queue.maxsize} results): results dropped (see /metrics)")

    def status(self) -> dict[str, Any]:
        return {
            "state": self.state,
            "database": self.where,
            "queued": self.queue.qsize(),
            "spooled_pending": self._pending,
            **dataclasses.asdict(self.counts),
            "last_error": self.last_error,
        }

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop taking results, write (or spool) what is queued, end the run; waits up to timeout_s."""
        self._spool_after = time.monotonic() + timeout_s / 2  # then the rest goes to the (fast) spool
        self._stop.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            self._error(
                f"sink: still writing after {timeout_s:.0f} s at shutdown; "
                f"{self.queue.qsize()} queued results are lost"
            )
        self.state = STOPPED
        log_event("sink_stopped", **dataclasses.asdict(self.counts), spooled_pending=self._pending)

    # -- bookkeeping ---------------------------------------------------------------------------

    def _count(self, outcome: str, n: int) -> None:
        with self._lock:
            setattr(self.counts, outcome, getattr(self.counts, outcome) + n)
        if self.metrics is not None:
            self.metrics.sink_rows.labels(outcome).inc(n)

    def _error(self, message: str) -> None:
        if message != self.last_error:
            log.warning(orjson.dumps({"event": "sink_error", "error": message}).decode())
        self.last_error = message

    def _gauges(self) -> None:
        if self.metrics is not None:
            self.metrics.sink_queue_depth.set(self.queue.qsize())
            self.metrics.sink_spool_rows.set(self._pending)

    # -- the writer thread ---------------------------------------------------------------------

    def _main(self) -> None:
        try:
            while True:
                batch = self._take()
                if batch:
                    self._handle(batch)
                if self._pending and self._db_due():
                    self._replay_one()
                self._gauges()
                if self._stop.is_set() and self.queue.empty():
                    break
            if self._pending and self._db_due():
                while self._pending and self._replay_one():
                    pass
            if self._conn is not None and self._run_id is not None:
                from store.writer import finish_run

                with contextlib.suppress(Exception):
                    finish_run(self._conn, self._run_id, None)
        finally:
            self.spool.rotate()
            self._gauges()
            self._disconnect()
            self.engine.dispose()

    def _take(self) -> list[dict[str, Any]]:
        batch: list[dict[str, Any]] = []
        try:
            batch.append(self.queue.get(timeout=POLL_S))
        except queue.Empty:
            return batch
        while len(batch) < SINK_BATCH:
            try:
                batch.append(self.queue.get_nowait())
            except queue.Empty:
                break
        return batch

    def _convert(self, results: list[dict[str, Any]]) -> tuple[list[dict], list[list[dict]]]:
        from store.errors import WriteError
        from store.rows import result_rows
        from store.writer import check_rows

        rows, agents = [], []
        for res in results:
            try:
                row, ags = result_rows(res, self.dt)
                r, a = check_rows([row], [ags])
            except (WriteError, KeyError, TypeError, ValueError) as exc:
                self._count("dropped", 1)
                self._error(f"sink: result {res.get('id')!r} cannot be stored ({exc})")
                continue
            rows.extend(r)
            agents.extend(a)
        return rows, agents

    def _handle(self, results: list[dict[str, Any]]) -> None:
        rows, agents = self._convert(results)
        if not rows:
            return
        late = self._stop.is_set() and time.monotonic() > self._spool_after  # shutting down, slow database
        if self._db_due() and not late:  # with a spool still pending too: the spool only shrinks
            outcome = self._write(rows, agents)
            if outcome == "ok":
                self._count("written", len(rows))
            if outcome != "down":
                return
        self._to_spool(rows, agents)

    def _to_spool(self, rows: list[dict], agents: list[list[dict]]) -> None:
        opt = orjson.OPT_SERIALIZE_NUMPY
        lines = [orjson.dumps({"row": r, "agents": a}, option=opt) for r, a in zip(rows, agents, strict=True)]
        try:
            self.spool.append(lines)
        except SpoolError as exc:
            self.state = DROPPING
            self._count("dropped", len(rows))
            self._error(
                f"{exc.strerror}; {len(rows)} results dropped (the database is unavailable: "
                f"{self.last_db_error})"
            )
            return
        self._pending += len(rows)
        self._count("spooled", len(rows))
        if self.state != REPLAYING:
            self.state = SPOOLING

    # -- database ------------------------------------------------------------------------------

    def _db_due(self) -> bool:
        return self._conn is not None or time.monotonic() >= self._retry_at

    def _connect(self) -> Any:
        from store.engine import connect_checked
        from store.migrate import migrate_engine
        from store.writer import RunInfo, start_run

        if self._conn is None:
            if not self._migrated:
                migrate_engine(self.engine)
                self._migrated = True
            self._conn = connect_checked(self.engine)
            if self._run_id is None:
                info = RunInfo(
                    model_sha256=self.model["sha256"],
                    model_path=self.model.get("path"),
                    command="riskscreen serve --sink",
                    config=self._safe_config(),
                )
                self._run_id = start_run(self._conn, info)
        return self._conn

    def _safe_config(self) -> dict[str, Any] | None:
        if self.config is None:
            return None
        return {k: (_PASSWORD.sub(r"\1***@", v) if isinstance(v, str) else v) for k, v in self.config.items()}

    def _disconnect(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(Exception):
                self._conn.invalidate()
            with contextlib.suppress(Exception):
                self._conn.close()
            self._conn = None

    def _write(self, rows: list[dict], agents: list[list[dict]]) -> str:
        """One transaction: "ok"; "down" (database marked down, rows not written); "bad" (rows the
        database refuses: dropped and counted, never spooled, since they can never be written)."""
        from store.errors import StoreError, Unreachable, WriteError
        from store.writer import db_errors, write_windows

        try:
            conn = self._connect()
            with db_errors(self.engine.url, f"writing {len(rows)} results"), conn.begin():
                write_windows(conn, self._run_id, self.model["sha256"], rows, agents)
        except WriteError as exc:
            self._count("dropped", len(rows))
            self._error(f"sink: {exc}; {len(rows)} results dropped")
            return "bad"
        except (Unreachable, StoreError, OSError) as exc:
            self._down(str(exc))
            return "down"
        except Exception as exc:  # noqa: BLE001 - any driver surprise is an outage, never a crash
            self._down(f"{type(exc).__name__}: {exc}")
            return "down"
        if self.state != WRITING and not self._pending:
            log_event("sink_recovered", database=self.where)
            self.state = WRITING
        if self.metrics is not None:
            self.metrics.sink_up.set(1)
        self._backoff = RETRY_MIN_S
        return "ok"

    def _down(self, reason: str) -> None:
        self._disconnect()
        self.last_db_error = reason
        self._retry_at = time.monotonic() + self._backoff
        self._backoff = min(RETRY_MAX_S, self._backoff * 2)
        if self.state == WRITING:
            log_event("sink_database_down", database=self.where, error=reason)
        self.state = SPOOLING
        self._error(f"sink: database unavailable, spooling ({reason})")
        if self.metrics is not None:
            self.metrics.sink_up.set(0)

    def _replay_one(self) -> bool:
        """Replay the oldest closed spool file (rotating the current one first); False on failure."""
        self.spool.rotate()
        for path in self.spool.files():
            with self.spool.claim(path) as lines:
                if lines is None:
                    continue
                rows, agents, bad = [], [], 0
                for line in lines:
                    try:
                        rec = orjson.loads(line)
                        rows.append(rec["row"])
                        agents.append(rec["agents"])
                    except (orjson.JSONDecodeError, KeyError, TypeError):
                        bad += 1
                self.state = REPLAYING
                outcome = self._write(rows, agents) if rows else "ok"
                if outcome == "down":
                    return False
                path.unlink(missing_ok=True)
            self._pending = max(0, self._pending - len(rows) - bad)
            if outcome == "ok":
                self._count("replayed", len(rows))
            if bad:
                self._count("dropped", bad)
                self._error(f"sink spool {path.name}: {bad} unreadable lines skipped")
            if not self._pending:
                self.state = WRITING
                log_event("sink_replayed", database=self.where, replayed=self.counts.replayed)
            return True
        self._pending = self.spool.pending_rows()
        return False


def open_sink(cfg: Any, metrics: Any, runtime: Any) -> ResultSink | None:
    """The sink of a server (None without --sink); raises ConfigError / SpoolError with a clear message."""
    if not cfg.sink:
        return None
    info = runtime.describe()
    model = {"sha256": info.get("sha256"), "path": str(cfg.model)}
    config = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()}
    sink = ResultSink(
        cfg.sink,
        model=model,
        dt=float(runtime.feature_config.dt),
        metrics=metrics,
        spool_dir=cfg.sink_spool or None,
        queue_segments=cfg.sink_queue_segments,
        config=config,
    )
    if metrics is not None:
        metrics.sink_up.set(1)
    return sink.start()
