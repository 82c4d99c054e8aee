"""Database URLs and engines: SQLite (embedded default) or PostgreSQL through psycopg 3.

Accepted URLs:

- `sqlite:///relative/path.db`, `sqlite:////absolute/path.db` (the folder is created), `sqlite://`
  (in memory, tests only);
- `postgresql+psycopg://user[:password]@host[:port]/dbname`; `postgresql://` and `postgres://` are
  taken as psycopg 3 too.

`resolve_url(None)` reads `RISKSCREEN_DB`. Every failure is a `StoreError` subclass whose message
names the URL (password hidden) and the reason: `BadURL` for what cannot be parsed or is not
supported, `Unreachable` for a server that refuses, a database that does not exist, a SQLite file
that is not a database.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from store.config import ENV_URL, StoreConfig
from store.errors import BadURL, Unreachable

SUPPORTED = "sqlite:///PATH or postgresql+psycopg://USER@HOST[:PORT]/DBNAME"


def resolve_url(url: str | None, environ: dict[str, str] | None = None) -> str:
    """The URL given, else `RISKSCREEN_DB`; BadURL when neither is set."""
    environ = os.environ if environ is None else environ
    text = url if url else environ.get(ENV_URL, "")
    text = text.strip()
    if not text:
        raise BadURL(f"no database URL: pass --db URL or set {ENV_URL} ({SUPPORTED})")
    return text


def parse_url(url: str) -> Any:
    """A sqlalchemy URL object, normalised to a supported backend and driver."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        u = make_url(url)
    except ArgumentError:
        raise BadURL(f"{url!r} is not a database URL (expected {SUPPORTED})") from None
    backend, _, driver = u.drivername.partition("+")
    if backend == "postgres":
        backend = "postgresql"
    if backend == "sqlite":
        if driver not in ("", "pysqlite"):
            raise BadURL(f"{safe_url(u)}: SQLite driver {driver!r} is not supported (use sqlite:///PATH)")
        return u.set(drivername="sqlite")
    if backend == "postgresql":
        if driver not in ("", "psycopg"):
            raise BadURL(
                f"{safe_url(u)}: PostgreSQL driver {driver!r} is not supported; riskscreen uses psycopg 3 "
                "(postgresql+psycopg://USER@HOST/DBNAME)"
            )
        if not u.database:
            raise BadURL(f"{safe_url(u)}: no database name (postgresql+psycopg://USER@HOST/DBNAME)")
        return u.set(drivername="postgresql+psycopg")
    raise BadURL(f"{safe_url(u)}: unsupported database {backend!r} (riskscreen stores to {SUPPORTED})")


def safe_url(url: Any) -> str:
    """The URL as text with its password masked (for messages and logs)."""
    try:
        return url.render_as_string(hide_password=True)
    except AttributeError:
        return str(url)


def create_engine(url: str, cfg: StoreConfig | None = None) -> Any:
    """An engine for `url` (not yet connected). SQLite: WAL journal, foreign keys on, busy timeout;
    PostgreSQL: connect and statement timeouts, TCP keepalives (a dead server is noticed)."""
    import sqlalchemy as sa

    cfg = cfg or StoreConfig()
    u = parse_url(url)
    if u.get_backend_name() == "sqlite":
        if u.database and u.database != ":memory:":
            folder = Path(u.database).expanduser().resolve().parent
            try:
                folder.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise Unreachable(
                    f"{safe_url(u)}: cannot create the folder {folder} ({exc.strerror})"
                ) from None
        engine = sa.create_engine(u, connect_args={"timeout": cfg.sqlite_busy_timeout_s})

        @sa.event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA foreign_keys=ON")
            if u.database and u.database != ":memory:":
                cur.execute("PRAGMA journal_mode=WAL")
                cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        return engine
    try:
        import psycopg  # noqa: F401
    except ImportError:
        raise BadURL(
            f"{safe_url(u)}: PostgreSQL needs psycopg 3: pip install 'riskscreen[db]' (or 'psycopg[binary]')"
        ) from None
    connect_args = {
        "connect_timeout": cfg.connect_timeout_s,
        "keepalives": 1,
        "keepalives_idle": 10,
        "keepalives_interval": 5,
        "keepalives_count": 3,
        "options": f"-c statement_timeout={int(cfg.statement_timeout_s * 1000)}",
        "application_name": "riskscreen",
    }
    return sa.create_engine(u, connect_args=connect_args, pool_pre_ping=True)


def unreachable(url: Any, exc: BaseException) -> Unreachable:
    """An Unreachable error whose message is the driver's reason, first line, without noise."""
    orig = getattr(exc, "orig", None) or exc
    reason = str(orig).strip().splitlines()[0] if str(orig).strip() else type(orig).__name__
    hint = ""
    low = reason.lower()
    if "connection refused" in low or "could not connect" in low:
        hint = " (is the server running, and is the host/port right?)"
    elif "does not exist" in low and "database" in low:
        hint = " (create it first, e.g. createdb, or fix the database name)"
    elif "not currently accepting connections" in low:
        hint = " (the database is closed to connections)"
    elif "file is not a database" in low:
        hint = " (the path points at a file that is not a SQLite database)"
    return Unreachable(f"cannot open the database {safe_url(url)}: {reason}{hint}")


def connect_checked(engine: Any) -> Any:
    """`engine.connect()` with driver errors turned into Unreachable."""
    import sqlalchemy as sa

    try:
        conn = engine.connect()
        if engine.dialect.name == "sqlite":
            conn.exec_driver_sql("SELECT count(*) FROM sqlite_master").fetchall()  # reads the header
            conn.rollback()
        return conn
    except (sa.exc.OperationalError, sa.exc.DatabaseError, sa.exc.InterfaceError) as exc:
        raise unreachable(engine.url, exc) from None
