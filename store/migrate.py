"""Schema versioning with Alembic, run from Python: `migrate(url)` brings a database to the head.

- An empty database gets the whole schema; an older one is upgraded; the current one is left alone.
- A database stamped with a revision this riskscreen does not know was migrated by a newer version:
  `SchemaTooNew`, nothing is changed.
- A database holding tables of these names but no `alembic_version` is not ours: `SchemaError`.
- On PostgreSQL the migration holds an advisory lock, so a service and a screening job started
  together do not both create the tables.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from store.errors import SchemaError, SchemaTooNew, StoreError

SCRIPT_LOCATION = Path(__file__).resolve().parent / "alembic"
MIGRATION_LOCK_KEY = 0x5253_4442  # pg_advisory_xact_lock key ("RSDB")


def alembic_config(url: str | None = None) -> Any:
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(SCRIPT_LOCATION))
    if url:
        cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def _scripts() -> Any:
    from alembic.script import ScriptDirectory

    return ScriptDirectory.from_config(alembic_config())


def head_revision() -> str:
    return _scripts().get_current_head()


def known_revisions() -> set[str]:
    return {s.revision for s in _scripts().walk_revisions()}


def current_revision(conn: Any) -> str | None:
    from alembic.runtime.migration import MigrationContext

    return MigrationContext.configure(conn).get_current_revision()


def _state(conn: Any) -> tuple[str | None, str]:
    """(current revision, head); raises for a newer or a foreign schema."""
    import sqlalchemy as sa

    from store.engine import safe_url
    from store.schema import TABLES

    rev, head = current_revision(conn), head_revision()
    where = safe_url(conn.engine.url)
    if rev is None:
        present = sorted(set(sa.inspect(conn).get_table_names()) & set(TABLES))
        if present:
            raise SchemaError(
                f"{where} already has table(s) {', '.join(present)} but no riskscreen schema version "
                "(alembic_version): it is not a riskscreen database; use another database or schema"
            )
    elif rev not in known_revisions():
        raise SchemaTooNew(
            f"{where} has schema revision {rev!r}, which this riskscreen does not know (its newest is "
            f"{head!r}): the database was migrated by a newer riskscreen. Upgrade riskscreen, or use "
            "another database; nothing was changed"
        )
    return rev, head


def check_schema(conn: Any) -> str:
    """The current revision if it is the head; SchemaError telling what to do otherwise (read-only)."""
    rev, head = _state(conn)
    if rev != head:
        from store.engine import safe_url

        what = (
            "has no riskscreen schema" if rev is None else f"has schema revision {rev!r}, older than {head!r}"
        )
        raise SchemaError(
            f"{safe_url(conn.engine.url)} {what}: run `riskscreen db migrate --db URL` "
            "(writers migrate by themselves)"
        )
    return rev


def migrate_engine(engine: Any) -> str:
    """Upgrade the database of `engine` to the head revision in one transaction; returns the head."""
    import sqlalchemy as sa
    from alembic import command

    from store.engine import unreachable

    try:
        with engine.begin() as conn:
            if conn.dialect.name == "postgresql":
                conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": MIGRATION_LOCK_KEY})
            rev, head = _state(conn)
            if rev != head:
                cfg = alembic_config()
                cfg.attributes["connection"] = conn
                command.upgrade(cfg, "head")
            return head
    except StoreError:
        raise
    except sa.exc.DBAPIError as exc:
        if isinstance(exc, sa.exc.OperationalError | sa.exc.InterfaceError) or "not a database" in str(exc):
            raise unreachable(engine.url, exc) from None
        from store.engine import safe_url

        raise SchemaError(f"migrating {safe_url(engine.url)} failed: {str(exc.orig).strip()}") from None


def migrate(url: str | None = None) -> str:
    """`riskscreen db migrate`: create or upgrade the schema of `url` (or RISKSCREEN_DB)."""
    from store.engine import create_engine, resolve_url

    engine = create_engine(resolve_url(url))
    try:
        return migrate_engine(engine)
    finally:
        engine.dispose()
