"""Writing screened windows: upserts keyed on (model sha256, recording, start_frame), in transactions.

`WindowWriter` takes a *stream of batches* of ranked rows (see `store.rows`): each `write(batch,
agents=None)` buffers the rows and commits every `StoreConfig.batch_windows` windows in one
transaction, windows and their agents together, so a killed process leaves whole transactions
only and a re-run (same model) overwrites instead of duplicating. `close()` commits the rest,
ranks the model's windows and marks the run finished.

On PostgreSQL a transaction COPYs the windows into a temporary table and upserts from it
(`INSERT ... SELECT ... ON CONFLICT DO UPDATE`), then COPYs the agents; on SQLite it is an
`executemany` of the same upsert. Re-written windows get their agents replaced (deleted and
inserted in the same transaction), so a window never mixes agents of two runs.

Rank: `rank_windows` sets `windows.rank` with one `UPDATE ... FROM (SELECT row_number() OVER
(ORDER BY score DESC NULLS LAST, recording, start_frame))` over all windows of the model, at the
end of a run (ranks need the whole set; computing them per batch would rewrite every row each
time). Windows written after that (the service sink, a later partial run) have no or stale ranks
until the next `close()` or `riskscreen db rank`; `store.reader.top_windows` ranks at query time
and is always current.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import functools
import json
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from typing import Any

import sqlalchemy as sa

from store import schema as S
from store.config import StoreConfig, store_config
from store.engine import connect_checked, create_engine, resolve_url, safe_url, unreachable
from store.errors import StoreError, WriteError
from store.migrate import check_schema, migrate_engine
from store.rows import agent_row, batch_rows, window_row, window_rows_from_columns

_UPDATED = ("run_id", *S.WINDOW_VALUES, "extra")
_INSERTED = ("run_id", "model_sha256", "recording", "start_frame", *S.WINDOW_VALUES, "extra")
_AGENT_COLUMNS = (
    "window_id",
    "agent_id",
    "valid",
    "peak_risk",
    "risk",
    "conflict_probability",
    "trajectories",
    "probabilities",
)
_AGENT_KINDS = ("int8", "text", "bool", "float8", "float4[]", "float8", "float4[]", "float4[]")  # binary COPY


@dataclasses.dataclass(frozen=True)
class RunInfo:
    """What produced the windows: the model (its sha256 is part of every window's key) and how."""

    model_sha256: str
    model_path: str | None = None
    command: str | None = None
    config: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        sha = self.model_sha256
        if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
            raise WriteError(f"model_sha256: expected 64 lowercase hex digits, got {sha!r}")


@dataclasses.dataclass
class WriteSummary:
    run_id: int
    windows: int = 0  # window rows written (upserted)
    agents: int = 0
    transactions: int = 0
    seconds: float = 0.0
    ranked: int = 0


@contextlib.contextmanager
def db_errors(url: Any, doing: str) -> Iterator[None]:
    """Driver errors as StoreErrors: a lost / refused connection -> Unreachable, bad data -> WriteError."""
    try:
        yield
    except StoreError:
        raise
    except (sa.exc.OperationalError, sa.exc.InterfaceError) as exc:
        if isinstance(exc, sa.exc.OperationalError) and _is_data_error(exc):
            raise WriteError(f"{doing}: the database refused the data ({_reason(exc)})") from None
        raise unreachable(url, exc) from None
    except (sa.exc.IntegrityError, sa.exc.DataError, sa.exc.ProgrammingError) as exc:
        raise WriteError(f"{doing} in {safe_url(url)}: {_reason(exc)}") from None


def _reason(exc: BaseException) -> str:
    orig = getattr(exc, "orig", None) or exc
    return str(orig).strip().splitlines()[0] if str(orig).strip() else type(orig).__name__


def _is_data_error(exc: BaseException) -> bool:
    text = _reason(exc).lower()
    return "disk" not in text and ("too big" in text or "datatype mismatch" in text)


def _upsert(conn: Any, table: sa.Table) -> Any:
    if conn.dialect.name == "postgresql":
        from sqlalchemy.dialects.postgresql import insert
    else:
        from sqlalchemy.dialects.sqlite import insert
    return insert(table)


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def start_run(conn: Any, run: RunInfo) -> int:
    """A new `screen_runs` row; its id."""
    values = {
        "model_sha256": run.model_sha256,
        "model_path": run.model_path,
        "command": run.command,
        "config": dict(run.config) if run.config is not None else None,
        "started": _now(),
    }
    with conn.begin():
        return int(
            conn.execute(sa.insert(S.screen_runs).values(**values).returning(S.screen_runs.c.id)).scalar()
        )


def finish_run(conn: Any, run_id: int, windows: int | None) -> None:
    with conn.begin():
        conn.execute(
            sa.update(S.screen_runs)
            .where(S.screen_runs.c.id == run_id)
            .values(finished=_now(), windows=windows)
        )


def upsert_recordings(conn: Any, infos: Iterable[Mapping[str, Any]]) -> int:
    """Catalogue rows (name, scenario, path, sha256, frames, agents); a None keeps the stored value."""
    rows = []
    for i, info in enumerate(infos):
        if not info.get("name"):
            raise WriteError(f"recording {i}: name is missing")
        rows.append({c: info.get(c) for c in ("name", "scenario", "path", "sha256", "frames", "agents")})
    if not rows:
        return 0
    stmt = _upsert(conn, S.recordings)
    t = S.recordings.c
    stmt = stmt.on_conflict_do_update(
        index_elements=[t.name],
        set_={
            c: sa.func.coalesce(stmt.excluded[c], t[c])
            for c in ("scenario", "path", "sha256", "frames", "agents")
        },
    )
    conn.execute(stmt, rows)
    return len(rows)


# ----------------------------------------------------------------------------------------------
# one transaction of windows (+ agents)
# ----------------------------------------------------------------------------------------------


def _dedupe(rows: list[dict[str, Any]], agents: list[Any] | None) -> tuple[list[dict], list[Any] | None]:
    """Last row wins for a repeated (recording, start_frame) (one statement cannot upsert a key twice)."""
    last = {(r["recording"], r["start_frame"]): i for i, r in enumerate(rows)}
    if len(last) == len(rows):
        return rows, agents
    keep = sorted(last.values())
    return [rows[i] for i in keep], ([agents[i] for i in keep] if agents is not None else None)


def _stage_table() -> sa.Table:
    cols = [sa.Column(c.name, c.type) for c in S.windows.columns if c.name in _INSERTED]
    return sa.Table(
        "_riskscreen_windows_stage",
        sa.MetaData(),
        *cols,
        prefixes=["TEMPORARY"],
        postgresql_on_commit="DELETE ROWS",
    )


_STAGE = _stage_table()


@contextlib.contextmanager
def driver_errors(statement: str) -> Iterator[None]:
    """psycopg errors raised outside SQLAlchemy (COPY) as the matching SQLAlchemy exceptions."""
    import psycopg

    try:
        yield
    except psycopg.Error as exc:
        raise sa.exc.DBAPIError.instance(statement, None, exc, psycopg.Error) from exc


def pg_copy(conn: Any, table: str, columns: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
    """COPY rows (tuples of Python values) into `table` on the connection's current transaction."""
    statement = f"COPY {table} ({', '.join(columns)}) FROM STDIN"
    raw = conn.connection.driver_connection
    with driver_errors(statement), raw.cursor() as cur, cur.copy(statement) as copy:
        for r in rows:
            copy.write_row(r)


def _window_tuples(
    rows: list[dict], run_id: int, sha: str, order: Sequence[str] = _INSERTED
) -> Iterator[tuple]:
    """Parameter tuples of checked rows in column `order` (`extra` as JSON text)."""
    i_run, i_sha, i_extra = (list(order).index(c) for c in ("run_id", "model_sha256", "extra"))
    for r in rows:
        values = [r.get(c) for c in order]
        values[i_run], values[i_sha] = run_id, sha
        values[i_extra] = json.dumps(values[i_extra]) if values[i_extra] else None
        yield tuple(values)


def _on_conflict_update(stmt: Any) -> Any:
    w = S.windows.c
    return stmt.on_conflict_do_update(
        index_elements=[w.model_sha256, w.recording, w.start_frame],
        set_={**{c: stmt.excluded[c] for c in _UPDATED}, "scored_at": sa.func.now()},
    )


@functools.cache
def _sqlite_upsert() -> tuple[str, tuple[str, ...]]:
    """(SQL, parameter order) of the SQLite upsert, compiled once: executemany then takes plain
    tuples (SQLAlchemy's per-row parameter processing cost more than the insert itself)."""
    from sqlalchemy.dialects import sqlite

    stmt = _on_conflict_update(sqlite.insert(S.windows).values({c: sa.bindparam(c) for c in _INSERTED}))
    compiled = stmt.compile(dialect=sqlite.dialect())
    order = tuple(compiled.positiontup)
    if sorted(order) != sorted(_INSERTED):
        raise RuntimeError(f"unexpected parameters in the compiled SQLite upsert: {order}")
    return str(compiled), order


def _upsert_windows(conn: Any, rows: list[dict], run_id: int, sha: str, want_ids: bool) -> dict[tuple, int]:
    w = S.windows.c
    if conn.dialect.name == "postgresql":
        conn.execute(sa.schema.CreateTable(_STAGE, if_not_exists=True))  # per session; rows go at commit
        pg_copy(conn, _STAGE.name, _INSERTED, _window_tuples(rows, run_id, sha))
        stmt = _on_conflict_update(
            _upsert(conn, S.windows).from_select(
                list(_INSERTED), sa.select(*(_STAGE.c[c] for c in _INSERTED))
            )
        )
        if want_ids:
            res = conn.execute(stmt.returning(w.id, w.recording, w.start_frame))
            return {(rec, sf): i for i, rec, sf in res}
        conn.execute(stmt)
        return {}
    sql, order = _sqlite_upsert()
    conn.exec_driver_sql(sql, list(_window_tuples(rows, run_id, sha, order)))
    if not want_ids:
        return {}
    keys = [(r["recording"], r["start_frame"]) for r in rows]
    q = sa.select(w.id, w.recording, w.start_frame).where(
        w.model_sha256 == sha, sa.tuple_(w.recording, w.start_frame).in_(keys)
    )
    return {(rec, sf): i for i, rec, sf in conn.execute(q)}


def _replace_agents(conn: Any, ids: dict[tuple, int], rows: list[dict], agents: list[list[dict]]) -> int:
    a = S.agent_risk
    window_ids = [ids[(r["recording"], r["start_frame"])] for r in rows]
    conn.execute(sa.delete(a).where(a.c.window_id.in_(window_ids)))
    flat = [{"window_id": wid, **ag} for wid, ags in zip(window_ids, agents, strict=True) for ag in ags]
    if not flat:
        return 0
    if conn.dialect.name == "postgresql":
        from store.pgbinary import copy_stream

        payload = copy_stream(_AGENT_KINDS, (tuple(r[c] for c in _AGENT_COLUMNS) for r in flat))
        statement = f"COPY agent_risk ({', '.join(_AGENT_COLUMNS)}) FROM STDIN (FORMAT binary)"
        raw = conn.connection.driver_connection
        with driver_errors(statement), raw.cursor() as cur, cur.copy(statement) as copy:
            copy.write(payload)
    else:
        conn.execute(sa.insert(a), flat)
    return len(flat)


def write_windows(
    conn: Any,
    run_id: int,
    model_sha256: str,
    rows: list[dict[str, Any]],
    agents: list[list[dict[str, Any]]] | None = None,
) -> tuple[int, int]:
    """Upsert checked window rows (and replace their agents) on `conn`, inside the caller's
    transaction; returns (windows, agents) written."""
    if not rows:
        return 0, 0
    rows, agents = _dedupe(rows, agents)
    ids = _upsert_windows(conn, rows, run_id, model_sha256, want_ids=agents is not None)
    n_agents = _replace_agents(conn, ids, rows, agents) if agents is not None else 0
    return len(rows), n_agents


def check_rows(
    batch: Any, agents: Sequence[Sequence[Mapping[str, Any]]] | None = None, offset: int = 0
) -> tuple[list[dict], list[list[dict]] | None]:
    """Checked window rows and agent rows of one batch (WriteError names the row and column)."""
    if isinstance(batch, Mapping):
        rows = window_rows_from_columns(batch, offset)
    else:
        rows = [window_row(r, f"row {offset + i}") for i, r in enumerate(batch_rows(batch))]
    if agents is None:
        return rows, None
    agents = list(agents)
    if len(agents) != len(rows):
        raise WriteError(f"agents: {len(agents)} lists for {len(rows)} rows (one list per window)")
    return rows, [
        [agent_row(a, f"row {offset + i} agent {j}") for j, a in enumerate(ags or [])]
        for i, ags in enumerate(agents)
    ]


def rank_windows(conn: Any, model_sha256: str) -> int:
    """Set `rank` (1 = riskiest; ties: recording, start_frame; NULL scores last) on every window of
    the model whose rank changed; returns how many rows were updated."""
    w = S.windows
    order = (w.c.score.desc().nulls_last(), w.c.recording, w.c.start_frame)
    ranked = (
        sa.select(w.c.id.label("wid"), sa.func.row_number().over(order_by=order).label("rk"))
        .where(w.c.model_sha256 == model_sha256)
        .subquery()
    )
    stmt = (
        sa.update(w)
        .values(rank=ranked.c.rk)
        .where(w.c.id == ranked.c.wid, w.c.rank.is_distinct_from(ranked.c.rk))
    )
    return conn.execute(stmt).rowcount


# ----------------------------------------------------------------------------------------------
# the writer
# ----------------------------------------------------------------------------------------------


class WindowWriter:
    """Streaming writer of one run's windows. Use as a context manager, or call `close()`.

        with WindowWriter(url, RunInfo(model_sha256=...)) as w:
            for batch in batches:          # columns mapping or list of row dicts
                w.write(batch, agents=None)  # optional: one list of agent dicts per row

    The database is migrated to the current schema on open (a newer one is refused). Rows are
    checked before anything is sent (WriteError names the row and column). Leaving the `with`
    block on an exception commits nothing more and leaves the run unfinished.
    """

    def __init__(
        self,
        url: str | None,
        run: RunInfo,
        *,
        cfg: StoreConfig | None = None,
        engine: Any = None,
        migrate: bool = True,
    ) -> None:
        self.cfg = cfg or store_config()
        self.engine = engine if engine is not None else create_engine(resolve_url(url), self.cfg)
        self._own_engine = engine is None
        self.run = run
        try:
            if migrate:
                migrate_engine(self.engine)
            self.conn = connect_checked(self.engine)
            with db_errors(self.engine.url, "opening the run"):
                if not migrate:
                    check_schema(self.conn)
                    self.conn.commit()
                self.run_id = start_run(self.conn, run)
        except BaseException:
            self._dispose()
            raise
        self.summary = WriteSummary(self.run_id)
        self._rows: list[dict] = []
        self._agents: list[list[dict]] | None = None
        self._seen = 0
        self._closed = False

    # -- input -------------------------------------------------------------------------------

    def add_recordings(self, infos: Iterable[Mapping[str, Any]]) -> int:
        """Catalogue the recordings this run screens (name, scenario, path, sha256, frames, agents)."""
        with db_errors(self.engine.url, "cataloguing recordings"), self.conn.begin():
            return upsert_recordings(self.conn, infos)

    def write(self, batch: Any, agents: Sequence[Sequence[Mapping[str, Any]]] | None = None) -> int:
        """Buffer a batch of ranked rows (and optionally their agents); commit every `batch_windows`.
        Returns the number of rows accepted."""
        if self._closed:
            raise WriteError("write() after close()")
        rows, ags = check_rows(batch, agents, self._seen)
        self._seen += len(rows)
        if ags is not None and self._agents is None and not self._rows:
            self._agents = []
        if (ags is None) != (self._agents is None):
            raise WriteError("agents: give them with every batch of a run or with none")
        self._rows.extend(rows)
        if ags is not None:
            self._agents.extend(ags)
        while len(self._rows) >= self.cfg.batch_windows:
            self._commit(self.cfg.batch_windows)
        return len(rows)

    def flush(self) -> None:
        """Commit whatever is buffered."""
        while self._rows:
            self._commit(len(self._rows))

    def _commit(self, n: int) -> None:
        rows, self._rows = self._rows[:n], self._rows[n:]
        agents = None
        if self._agents is not None:
            agents, self._agents = self._agents[:n], self._agents[n:]
        t0 = time.perf_counter()
        with db_errors(self.engine.url, f"writing {len(rows)} windows"), self.conn.begin():
            nw, na = self._transaction(rows, agents)
        self.summary.windows += nw
        self.summary.agents += na
        self.summary.transactions += 1
        self.summary.seconds += time.perf_counter() - t0

    def _transaction(self, rows: list[dict], agents: list[list[dict]] | None) -> tuple[int, int]:
        """The body of one transaction (a seam for the kill-and-re-run test)."""
        return write_windows(self.conn, self.run_id, self.run.model_sha256, rows, agents)

    # -- end ---------------------------------------------------------------------------------

    def close(self, rank: bool = True) -> WriteSummary:
        """Commit the rest, rank the model's windows (`rank_windows`), mark the run finished."""
        if self._closed:
            return self.summary
        try:
            self.flush()
            t0 = time.perf_counter()
            with db_errors(self.engine.url, "ranking windows"):
                if rank:
                    with self.conn.begin():
                        self.summary.ranked = rank_windows(self.conn, self.run.model_sha256)
                finish_run(self.conn, self.run_id, self.summary.windows)
            self.summary.seconds += time.perf_counter() - t0
        finally:
            self._closed = True
            self._dispose()
        return self.summary

    def abort(self) -> None:
        """Drop what is buffered (committed transactions stay); the run stays unfinished."""
        self._rows, self._agents = [], None
        self._closed = True
        self._dispose()

    def _dispose(self) -> None:
        conn = getattr(self, "conn", None)
        if conn is not None:
            with contextlib.suppress(Exception):
                conn.close()
        if self._own_engine:
            self.engine.dispose()

    def __enter__(self) -> WindowWriter:
        return self

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
